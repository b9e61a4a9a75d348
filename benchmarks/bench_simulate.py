"""Closed-loop simulation speed, as a multiple of real time, beside python-control.

Interleaved repeats in one process, medians reported: a 60 s Model 2 run with the oracle LQR
(the compiled fixed-gain loop), the same run in the plain Python loop, the same run recorded to
MCAP, the self-tuning LQR with LAE+VFF, and python-control's ``forced_response`` on the
ZOH-discretised closed loop with fixed gains (the peer).
"""

from __future__ import annotations

import os
import platform
import statistics
import tempfile
import time
from datetime import date
from importlib.metadata import version

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import control  # noqa: E402
import numpy as np  # noqa: E402

from railsim.control import LqrWeights, design_lqr  # noqa: E402
from railsim.controllers import make_controller  # noqa: E402
from railsim.models import model2  # noqa: E402
from railsim.params import NOMINAL_CONTACT, RunSettings  # noqa: E402
from railsim.run import record_run  # noqa: E402
from railsim.simulate import simulate  # noqa: E402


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


def main(smoke: bool = False) -> str:
    duration = 2.0 if smoke else 60.0
    repeats = 1 if smoke else 5
    cases = {
        "oracle, compiled loop": lambda: simulate(RunSettings(model=2, duration_s=duration),
                                                  make_controller("oracle")),
        "oracle, Python loop": lambda: simulate(RunSettings(model=2, duration_s=duration),
                                                make_controller("oracle"), fast=False),
        "oracle, recorded to MCAP": lambda: record_run(
            RunSettings(model=2, duration_s=duration), make_controller("oracle"),
            os.path.join(tempfile.gettempdir(), "railsim_bench.mcap"), controller_name="oracle"),
        "self-tuning LAE+VFF": lambda: simulate(
            RunSettings(model=2, duration_s=duration),
            make_controller("self-tuning", estimator="lae-vff")),
        "python-control forced_response (peer)": lambda: forced_response_run(duration),
    }
    for fn in cases.values():  # warm-up: numba compile, imports
        fn()
    times: dict[str, list[float]] = {k: [] for k in cases}
    for _ in range(repeats):
        for name, fn in cases.items():
            t = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t)
    lines = [
        "# Benchmarks",
        "",
        f"{date.today()}, {platform.machine()} {os.cpu_count()} cores, Python "
        f"{platform.python_version()}, numpy {version('numpy')}, scipy {version('scipy')}, "
        f"numba {version('numba')}, control {version('control')}, mcap {version('mcap')}.",
        "",
        f"## Closed-loop Model 2, {duration:g} s simulated, median of {repeats} interleaved runs",
        "",
        "| case | wall s | × real time |",
        "|---|---:|---:|",
    ]
    for name, ts in times.items():
        med = statistics.median(ts)
        lines.append(f"| {name} | {med:.3f} | {duration / med:,.0f} |")
    return "\n".join(lines)
