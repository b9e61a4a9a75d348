"""Closed-loop simulation speed, as a multiple of real time, beside python-control.

Interleaved repeats in one process, medians reported: a 60 s Model 2 run with the oracle LQR
(the compiled fixed-gain loop), the same run in the plain Python loop, the same run recorded to
MCAP, the self-tuning LQR with LAE+VFF (compiled between re-designs, and in the Python loop)
and with structured-vff-fast, and python-control's ``forced_response`` on the
ZOH-discretised closed loop with fixed gains (the peer).
"""

from __future__ import annotations

import os
import tempfile

import control
import numpy as np

from benchmarks import common
from railsim.control import LqrWeights, design_lqr
from railsim.controllers import make_controller
from railsim.models import model2
from railsim.params import NOMINAL_CONTACT, RunSettings
from railsim.run import record_run
from railsim.simulate import simulate


def forced_response_run(duration_s: float) -> None:
    """The peer: python-control on the ZOH-discretised closed loop, fixed gain, track input."""
    s = RunSettings(model=2, duration_s=duration_s)
    plant = model2(s.vehicle, NOMINAL_CONTACT, NOMINAL_CONTACT)
    K = design_lqr(plant, 2, LqrWeights.paper(2), s.sample_period_s).K
    sysd = control.c2d(plant.statespace(), s.sample_period_s, method="zoh")
    A = sysd.A.copy()
    A[:, :12] -= sysd.B[:, :2] @ K
    closed = control.ss(A, sysd.B[:, 2:4], np.eye(14), np.zeros((14, 2)), dt=s.sample_period_s)
    w = np.random.default_rng(0).normal(0, 0.03, (2, s.n_samples))
    control.forced_response(closed, U=w)


def main(smoke: bool = False) -> tuple[str, dict[str, float]]:
    duration = 2.0 if smoke else 60.0
    repeats = 1 if smoke else 5
    cases = {
        "oracle, compiled loop": lambda: simulate(
            RunSettings(model=2, duration_s=duration), make_controller("oracle")
        ),
        "oracle, Python loop": lambda: simulate(
            RunSettings(model=2, duration_s=duration), make_controller("oracle"), fast=False
        ),
        "oracle, recorded to MCAP": lambda: record_run(
            RunSettings(model=2, duration_s=duration),
            make_controller("oracle"),
            os.path.join(tempfile.gettempdir(), "railsim_bench.mcap"),
            controller_name="oracle",
        ),
        "self-tuning LAE+VFF": lambda: simulate(
            RunSettings(model=2, duration_s=duration),
            make_controller("self-tuning", estimator="lae-vff"),
        ),
        "self-tuning LAE+VFF, Python loop": lambda: simulate(
            RunSettings(model=2, duration_s=duration),
            make_controller("self-tuning", estimator="lae-vff"),
            fast=False,
        ),
        "self-tuning structured-vff-fast": lambda: simulate(
            RunSettings(model=2, duration_s=duration),
            make_controller("self-tuning", estimator="structured-vff-fast"),
        ),
        "python-control forced_response (peer)": lambda: forced_response_run(duration),
    }
    medians = common.interleaved(cases, repeats)
    lines = [
        f"## Closed-loop Model 2, {duration:g} s simulated, median of {repeats} interleaved runs",
        "",
        "| case | wall s | × real time |",
        "|---|---:|---:|",
    ]
    for name, med in medians.items():
        lines.append(f"| {name} | {med:.3f} | {duration / med:,.0f} |")
    headline = {
        "sim_model2_selftuning_x_realtime": duration / medians["self-tuning LAE+VFF"],
        "sim_model2_selftuning_structured_x_realtime": (
            duration / medians["self-tuning structured-vff-fast"]
        ),
        "sim_model2_oracle_x_realtime": duration / medians["oracle, compiled loop"],
        "forced_response_x_realtime": duration / medians["python-control forced_response (peer)"],
    }
    return "\n".join(lines), headline
