"""Estimator tick: samples per second of one wheelset estimator, ours beside its peers.

Ours: the compiled path of ``lae-vff`` (:mod:`estimators.paper_lif_kernel`: LIF update, Table 1
update and mapping per sample), as a block (``update_many``) and sample by sample (``update``,
one call per sample, as the self-tuning loop uses it), and the step-by-step Python reference.
Peers: padasip's ``FilterRLS`` (plain RLS, n = 8) and a straightforward numpy per-sample RLS
loop on the same regressors. One core (BLAS and numba threads 1); the data are the
measured yaw rate and torque of an oracle-controlled Model 1 run.
"""

from __future__ import annotations

import numpy as np
import padasip

import estimators
from benchmarks import common
from estimators.base import WheelsetSample
from estimators.paper_lif import ReferenceLifEstimator, regression
from railsim.controllers import OracleLqr
from railsim.params import RunSettings, VehicleParams
from railsim.simulate import simulate

VEHICLE = VehicleParams()


def data(duration_s: float) -> tuple[np.ndarray, np.ndarray]:
    r = simulate(RunSettings(model=1, duration_s=duration_s, seed=0), OracleLqr())
    return np.ascontiguousarray(r.measured("front")[:, 2]), np.ascontiguousarray(r.u[:, 0])


def numpy_rls(phi: np.ndarray, y: np.ndarray, mu: float = 0.99) -> np.ndarray:
    """Textbook RLS with forgetting, one sample at a time in numpy (the second peer)."""
    n = phi.shape[1]
    theta, P = np.zeros(n), np.eye(n)
    for k in range(y.size):
        x = phi[k]
        g = P @ x
        den = mu + x @ g
        theta = theta + g * ((y[k] - x @ theta) / den)
        P = (P - np.outer(g, g) / den) / mu
    return theta


def main(smoke: bool = False) -> tuple[str, dict[str, float]]:
    yaw, torque = data(5.0 if smoke else 120.0)
    n = yaw.size
    reps = 1 if smoke else 5
    big = 3 if smoke else 30  # the block case runs on this many copies of the record
    yaw_big, torque_big = np.tile(yaw, big), np.tile(torque, big)
    settings = estimators.create("lae-vff", vehicle=VEHICLE, sample_rate_hz=300.0).settings
    y, phi = regression(yaw, torque, settings.regression)
    n_peer = min(n, 600 if smoke else 20_000)
    samples = [
        WheelsetSample(t_s=k / 300, yaw_rate_rad_s=w, torque_N_m=u)
        for k, (w, u) in enumerate(zip(yaw[:n_peer], torque[:n_peer], strict=True))
    ]

    def block() -> None:
        estimators.create("lae-vff", vehicle=VEHICLE, sample_rate_hz=300.0).update_many(
            yaw_big, torque_big
        )

    def per_sample() -> None:
        est = estimators.create("lae-vff", vehicle=VEHICLE, sample_rate_hz=300.0)
        for s in samples:
            est.update(s)

    def reference() -> None:
        est = ReferenceLifEstimator(settings)
        for s in samples[: n_peer // 10]:
            est.update(s)

    def padasip_rls() -> None:
        padasip.filters.FilterRLS(n=8, mu=0.99, w="zeros").run(y[:n_peer], phi[:n_peer])

    def numpy_loop() -> None:
        numpy_rls(phi[:n_peer], y[:n_peer])

    sizes = {
        "ours, compiled, block (update_many)": yaw_big.size,
        "ours, compiled, one call per sample (update)": n_peer,
        "ours, Python reference (ReferenceLifEstimator)": n_peer // 10,
        "padasip FilterRLS (peer)": n_peer,
        "numpy per-sample RLS loop (peer)": n_peer,
    }
    medians = common.interleaved(
        dict(zip(sizes, (block, per_sample, reference, padasip_rls, numpy_loop), strict=True)),
        reps,
    )
    rate = {name: sizes[name] / medians[name] for name in sizes}
    ours = rate["ours, compiled, block (update_many)"]
    pad = rate["padasip FilterRLS (peer)"]
    lines = [
        f"## Estimator tick, one core, median of {reps} interleaved rounds",
        "",
        "LAE+VFF, l_f = 3, 300 Hz: LIF update + Table 1 update + mapping per sample for ours; "
        "the RLS update alone (8 regressors) for the peers.",
        "",
        "| case | samples | samples/s | × padasip |",
        "|---|---:|---:|---:|",
    ]
    for name, r in rate.items():
        lines.append(f"| {name} | {sizes[name]:,} | {r:,.0f} | {r / pad:.1f} |")
    working_lines, working = working_ticks(smoke, reps)
    lines += ["", *working_lines]
    headline = {
        **working,
        "estimator_tick_samples_per_s": ours,
        "estimator_update_call_samples_per_s": rate["ours, compiled, one call per sample (update)"],
        "padasip_rls_samples_per_s": pad,
        "numpy_loop_samples_per_s": rate["numpy per-sample RLS loop (peer)"],
    }
    return "\n".join(lines), headline


#: The estimators that identify the contact (docs/structured.md), timed as users run them.
WORKING = {
    "structured-vff-fast": "structured_tick_samples_per_s",
    "ekf": "ekf_tick_samples_per_s",
    "fused": "fused_tick_samples_per_s",
}


def working_ticks(smoke: bool, reps: int) -> tuple[list[str], dict[str, float]]:
    """Samples/s of the structured estimator and the EKF on the front wheelset of an oracle
    Model 2 run (every state measured), one ``update`` call per sample, as replay and the
    self-tuning loop feed them, and the compiled block where the estimator has one."""
    from estimators.base import SampleBlockEstimator, WheelsetBlock
    from estimators.lanes import axle_positions, wheelset_sample
    from railsim.models import WHEELSET_OFFSET

    duration = 2.0 if smoke else 20.0
    r = simulate(RunSettings(model=2, duration_s=duration, seed=0), OracleLqr())
    x_a = axle_positions(r.settings.wheelsets, VEHICLE)[0]
    offset = WHEELSET_OFFSET["front"]
    samples = [
        wheelset_sample(float(t), r.z[k], offset, float(r.u[k, 0]), x_a)
        for k, t in enumerate(r.t_s)
    ]

    columns = {
        name: np.array([getattr(s, name) for s in samples], dtype=float)
        for name in WheelsetSample._fields
        if name != "axle_position_m"
    }
    block = WheelsetBlock.of(**columns, axle_position_m=x_a)

    def per_sample(name: str):
        def run() -> None:
            est = estimators.create(name, vehicle=VEHICLE, sample_rate_hz=300.0)
            for sample in samples:
                est.update(sample)

        return run

    def blockwise(name: str):
        def run() -> None:
            est = estimators.create(name, vehicle=VEHICLE, sample_rate_hz=300.0)
            est.update_samples(block)

        return run

    cases = {}
    for name in WORKING:
        est = estimators.create(name, vehicle=VEHICLE, sample_rate_hz=300.0)
        if isinstance(est, SampleBlockEstimator):
            cases[f"`{name}`, compiled block (update_samples)"] = (name, blockwise(name))
        cases[f"`{name}`, one call per sample (update)"] = (name, per_sample(name))
    medians = common.interleaved({case: run for case, (_, run) in cases.items()}, reps)
    lines = [
        f"### The estimators that identify, median of {reps} rounds",
        "",
        f"Front wheelset of an oracle Model 2 run ({duration:g} s, every state measured); the "
        "headline figure of each is its fastest path (what replay and the self-tuning loop use).",
        "",
        "| estimator, path | samples | samples/s |",
        "|---|---:|---:|",
    ]
    figures: dict[str, float] = {}
    for case, (name, _) in cases.items():
        rate = len(samples) / medians[case]
        lines.append(f"| {case} | {len(samples):,} | {rate:,.0f} |")
        figures[WORKING[name]] = max(figures.get(WORKING[name], 0.0), rate)
    return lines, figures
