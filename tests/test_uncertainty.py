"""Standard errors of the estimates: the delta method of the EKF (estimators/ekf.py,
ekf_kernel.py) and of the structured LSE (estimators/structured.py, structured_kernel.py), the
replay's columns (replay/engine.py) and their coverage (analysis.metrics.interval_coverage).
"""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest

import estimators
from analysis import metrics
from estimators.base import WheelsetBlock
from estimators.ekf import N_DYN, contact_of, initial_ekf_state, standard_errors_of
from estimators.lanes import axle_positions, wheelset_block
from estimators.structured import contact_from_theta
from estimators.structured import standard_errors_of as structured_standard_errors_of
from railsim.controllers import OracleLqr
from railsim.models import WHEELSET_OFFSET
from railsim.params import ProbeSettings, RunSettings, SensorNoise, VehicleParams
from railsim.simulate import simulate
from replay.engine import ReplaySettings, replay_streams, streams_of_run

VEHICLE = VehicleParams()
FS = 300.0
RTOL = 1e-12


def front_block(result) -> WheelsetBlock:
    """The front wheelset's samples of a run (with the body's, and its axle, on Model 2)."""
    offset = WHEELSET_OFFSET["front"]
    axle = axle_positions(result.settings.wheelsets, result.settings.vehicle)[0]
    i = result.wheelset_index("front")
    return wheelset_block(result.t_s, result.z, offset, result.u[:, i], axle)


def reference_standard_errors(estimator, block: WheelsetBlock) -> np.ndarray:
    """(N, 3) the standard errors of ``estimator``'s reference path (``update``) after each
    sample of ``block``."""
    rows = []
    for k in range(block.size):
        estimator.update(block.sample(k))
        rows.append(estimator.standard_errors())
    return np.array(rows)


def create_ekf(**overrides):
    return estimators.create("ekf", vehicle=VEHICLE, sample_rate_hz=FS, **overrides)


def test_kernel_standard_errors_are_the_reference_ones():
    block = front_block(simulate(RunSettings(model=1, duration_s=1.0, seed=4), OracleLqr()))
    compiled, reference = create_ekf(), create_ekf()
    got = compiled.update_samples(block).standard_errors
    want = reference_standard_errors(reference, block)
    assert got.shape == (block.size, 3) and np.all(np.isfinite(want))
    np.testing.assert_allclose(got, want, rtol=RTOL, atol=0.0)
    # the method on the compiled path's state gives its last row
    np.testing.assert_allclose(compiled.standard_errors(), got[-1], rtol=RTOL, atol=0.0)


def test_delta_method_is_the_numerical_gradient_of_the_mapping():
    """se from the analytic g against a central-difference gradient of contact_of (f11, f22,
    λ as functions of the state's θ), on a random positive definite P_θθ."""
    settings = create_ekf().settings
    state = initial_ekf_state(settings)
    rng = np.random.default_rng(3)
    x = state.x.copy()
    x[N_DYN:] = (0.7, 1.3, 0.4)
    a = rng.normal(size=(3, 3))
    P = state.P.copy()
    P[N_DYN:, N_DYN:] = 1e-3 * (a @ a.T + 0.1 * np.eye(3))
    state = state._replace(x=x, P=P)
    h = 1e-6
    J = np.empty((3, 3))
    for j in range(3):
        step = np.zeros_like(x)
        step[N_DYN + j] = h
        hi = contact_of(state._replace(x=x + step), settings)
        lo = contact_of(state._replace(x=x - step), settings)
        J[:, j] = [(hi[i] - lo[i]) / (2 * h) for i in (0, 1, 3)]  # f11, f22, λ
    want = np.sqrt(np.diag(J @ P[N_DYN:, N_DYN:] @ J.T))
    np.testing.assert_allclose(standard_errors_of(state), want, rtol=1e-7)


def model2_front_block(duration_s: float = 1.0) -> WheelsetBlock:
    """The front wheelset's samples of a Model 2 oracle run, with the body's channels."""
    return front_block(simulate(RunSettings(model=2, duration_s=duration_s, seed=4), OracleLqr()))


def create_structured(name: str):
    return estimators.create(name, vehicle=VEHICLE, sample_rate_hz=FS)


@pytest.mark.parametrize(
    "name",
    ["structured-lse", "structured-lae", "structured-vff-fast", "structured-vff-bc"],
)
def test_structured_kernel_standard_errors_are_the_reference_ones(name):
    block = model2_front_block()
    compiled, reference = create_structured(name), create_structured(name)
    got = compiled.update_samples(block).standard_errors
    want = reference_standard_errors(reference, block)
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
    assert np.isfinite(want[-1]).all() and np.isnan(want[0]).all()  # none before the warm-up
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=0.0)
    for key in ("score_cov", "bias_weight"):
        np.testing.assert_allclose(
            compiled.get_state()[key], reference.get_state()[key], rtol=1e-10, atol=1e-300
        )


@pytest.mark.parametrize("kind", ["lse", "lae-vff"])
def test_score_covariance_is_the_double_sum_of_discounted_scores(kind):
    """Ω of the recursion (``score_step``) against its definition: with the discount
    ``D_(k,i) = Π_(i<j<=k) γ_j`` and the scores ``g_i = w_i φ_i ε_i``,
    ``Ω_k = Σ_(|i−j| <= L) D_(k,i) D_(k,j) g_i g_jᵀ`` over the updating samples."""
    from estimators.algorithms import Event, LaeVffSettings, LseSettings, initial_state, update
    from estimators.structured import sample_weight, score_step

    settings = (
        LseSettings(forgetting=0.9, sample_period_s=0.1)
        if kind == "lse"
        else LaeVffSettings(sample_period_s=0.1, eps_min=0.2, kappa=1.0)
    )
    rng = np.random.default_rng(2)
    L, n = 4, 2
    state = initial_state(np.zeros(n), 1.0)
    cov, lags = np.zeros((n, n)), np.zeros((L, n))
    scores, gammas = [], []
    for _ in range(60):
        phi = rng.standard_normal(n)
        before = state
        state, out = update(state, phi, float(phi @ [1.0, -1.0] + rng.normal()), settings)
        cov, lags = score_step(cov, lags, before.P, phi, out, settings)
        if out.event in (Event.UPDATED, Event.CLAMPED):
            scores.append(sample_weight(before.P, phi, out, settings) * out.error * phi)
            gammas.append(out.gamma)
    assert state.covariance_resets == 0
    if kind != "lse":
        assert state.held > 0
    m = len(scores)
    discount = [np.prod(gammas[i + 1 :]) for i in range(m)]
    want = np.zeros((n, n))
    for i in range(m):
        for j in range(m):
            if abs(i - j) <= L:
                want += discount[i] * discount[j] * np.outer(scores[i], scores[j])
    np.testing.assert_allclose(cov, want, rtol=1e-10)


def test_structured_delta_method_is_the_numerical_gradient_of_the_mapping():
    est = create_structured("structured-lse")
    est.update_samples(model2_front_block(0.5))
    state = est._state
    reg = est.settings.regression
    rng = np.random.default_rng(5)
    a = rng.normal(size=(3, 3))
    P_yaw = 1e-2 * (a @ a.T + 0.1 * np.eye(3))[: state.yaw.theta.size, : state.yaw.theta.size]
    omega = np.zeros((2, 3, 3))
    omega[0] = 2.0 * np.eye(3)
    omega[1] = 0.5 * np.eye(3)
    state = state._replace(yaw=state.yaw._replace(P=P_yaw), score_cov=omega)

    def mapped(theta_yaw, theta_lat):
        c = contact_from_theta(theta_yaw, theta_lat, reg)
        return np.array([c.f11_hat_N, c.f22_hat_N, c.conicity_hat])

    ty, tl = state.yaw.theta, state.lateral.theta
    J_yaw = np.empty((3, ty.size))
    J_lat = np.empty((3, tl.size))
    for J, theta, which in ((J_yaw, ty, 0), (J_lat, tl, 1)):
        for j in range(theta.size):
            h = 1e-6 * max(abs(theta[j]), 1.0)
            step = np.zeros_like(theta)
            step[j] = h
            args_hi = (ty + step, tl) if which == 0 else (ty, tl + step)
            args_lo = (ty - step, tl) if which == 0 else (ty, tl - step)
            J[:, j] = (mapped(*args_hi) - mapped(*args_lo)) / (2 * h)
    n_yaw, n_lat = ty.size, tl.size
    C_yaw = state.yaw.P @ omega[0, :n_yaw, :n_yaw] @ state.yaw.P
    C_lat = state.lateral.P @ omega[1, :n_lat, :n_lat] @ state.lateral.P
    cov = J_yaw @ C_yaw @ J_yaw.T + J_lat @ C_lat @ J_lat.T
    np.testing.assert_allclose(
        structured_standard_errors_of(state, est.settings), np.sqrt(np.diag(cov)), rtol=1e-6
    )


def test_standard_errors_shrink_with_the_run_length():
    """Noise-free, probed run and a nearly constant parameter model (the random walk of θ at
    1e-6 per √s): the information about f11 and f22 grows with the samples, so their standard
    errors fall at every doubling of the length, by at least √4 · 0.75 over a fourfold length
    (1/√T for information growing as T; measured 2.75 and 4.3, since the prior's share also
    shrinks). λ̂'s standard error is left out: it scales with θ̂_f11λ / θ̂_f11², which moves with
    the truth's steps. With the default random walk (5 % per √s) P_θθ settles at a floor
    instead: no such fall."""
    run = RunSettings(
        model=1,
        duration_s=40.0,
        seed=7,
        noise=SensorNoise.none(),
        probe=ProbeSettings(kind="prbs", amplitude_N_m=2000.0),
    )
    streams = streams_of_run(simulate(run, OracleLqr()))
    settings = ReplaySettings(
        estimators=("ekf",), estimator_options={"ekf": {"parameter_walk": 1e-6}}
    )
    table = replay_streams(streams, settings).table
    lengths = (5.0, 10.0, 20.0, 40.0)
    index = [round(T * FS) - 1 for T in lengths]
    se = table.select("f11_se_N", "f22_se_N").to_numpy()[index]
    assert np.all(np.diff(se, axis=0) < 0), se
    assert np.all(se[1] / se[3] > 0.75 * 2.0), se


def test_replay_writes_the_standard_errors():
    run = RunSettings(model=1, duration_s=1.0, seed=5)
    streams = streams_of_run(simulate(run, OracleLqr()))
    names = ("ekf", "structured-lse", "lse")
    table = replay_streams(streams, ReplaySettings(estimators=names)).table
    columns = ("f11_se_N", "f22_se_N", "conicity_se")
    assert set(columns) <= set(table.columns)
    ekf = table.filter(pl.col("estimator") == "ekf").select(columns).to_numpy()
    lse = table.filter(pl.col("estimator") == "lse").select(columns).to_numpy()
    assert np.all(np.isfinite(ekf)) and np.all(ekf > 0)
    structured = table.filter(pl.col("estimator") == "structured-lse").select(columns)
    assert np.all(structured.to_numpy()[-1] > 0)
    assert np.all(np.isnan(lse))  # no standard errors: NaN


def _table(f_hat, se, f_true, lam_se=None) -> pl.DataFrame:
    n = len(f_hat)
    return pl.DataFrame(
        {
            "run_id": ["r0"] * n,
            "t_s": [float(k) for k in range(n)],
            "wheelset": ["front"] * n,
            "estimator": ["ekf"] * n,
            "f11_hat_N": f_hat,
            "f22_hat_N": f_hat,
            "conicity_hat": [0.2] * n,
            "f11_N": f_true,
            "f22_N": f_true,
            "conicity": [0.2] * n,
            "f11_se_N": se,
            "f22_se_N": [float("nan")] * n,
            "conicity_se": lam_se if lam_se is not None else [0.01] * n,
        }
    )


def test_interval_coverage_by_hand():
    # segments [0, 4) and [4, 8), tail fraction 0.5: samples t = 2, 3, 6, 7 are settled.
    #   t=2: 11 ± 1.96·0.5 = [10.02, 11.98] ∌ 10: out; t=3: 11 ± 1.96·1 ∋ 10: in;
    #   t=6: 5 ± 0 = 5 ∋ 5 (truth 5): in; t=7: se NaN: not counted.
    # f11: 2 of 3 covered. f22: no standard error anywhere: 0 samples, coverage null.
    f_hat = [0.0, 0.0, 11.0, 11.0, 0.0, 0.0, 5.0, 5.0]
    se = [1.0, 1.0, 0.5, 1.0, 1.0, 1.0, 0.0, float("nan")]
    f_true = [10.0] * 4 + [5.0] * 4
    frame = _table(f_hat, se, f_true)
    segments = pl.DataFrame(
        {"run_id": ["r0", "r0"], "segment": [0, 1], "start_s": [0.0, 4.0], "end_s": [4.0, 8.0]}
    )
    got = metrics.interval_coverage(frame, keys=[], segments=segments, tail_fraction=0.5)
    rows = {r["parameter"]: r for r in got.iter_rows(named=True)}
    assert (rows["f11"]["samples"], rows["f11"]["covered"]) == (3, 2)
    assert rows["f11"]["coverage"] == pytest.approx(2 / 3)
    assert rows["f22"]["samples"] == 0 and rows["f22"]["coverage"] is None
    assert rows["conicity"]["coverage"] == 1.0
    # a wider z takes in t = 2 too
    wide = metrics.interval_coverage(frame, keys=[], segments=segments, tail_fraction=0.5, z=2.5)
    assert wide.filter(pl.col("parameter") == "f11")["covered"].item() == 3


def test_interval_coverage_refuses_f_wheel():
    frame = _table([1.0], [1.0], [1.0])
    with pytest.raises(ValueError, match="f_wheel"):
        metrics.interval_coverage(frame, keys=[], parameters=("f_wheel",))


def test_block_output_default_keeps_old_callers():
    from estimators.base import BlockOutput

    out = BlockOutput(None, np.empty((0, 2)))
    assert out.standard_errors is None


def _sandwich_z(settings, seed: int, *, moving_average: int, lags_used: int | None = None) -> float:
    """(θ̂_0 − θ_0) / se_0 of a recursion on ``y = φᵀθ + e`` after 1200 samples (φ smooth),
    with e white
    or a moving average of ``moving_average + 1`` white terms (correlated over that many
    lags, as the LIF-filtered equation errors are), se from the sandwich of ``score_step``."""
    from estimators.algorithms import initial_state, update
    from estimators.structured import score_step

    rng = np.random.default_rng(seed)
    theta = np.array([1.0, 0.5])
    state = initial_state(np.zeros(2), 1.0)
    L = moving_average
    cov, lags = np.zeros((2, 2)), np.zeros((L if lags_used is None else lags_used, 2))
    white = rng.standard_normal(1200 + L)
    phi = 3.0 * rng.standard_normal(2)
    for k in range(1200):
        # smooth regressors (an AR(1) of unit variance, as the filtered states are): the
        # errors' correlation then carries over to the scores
        phi = 0.9 * phi + np.sqrt(1 - 0.81) * 3.0 * rng.standard_normal(2)
        e = white[k : k + L + 1].sum() / np.sqrt(L + 1)
        before = state
        state, out = update(state, phi, float(phi @ theta + e), settings)
        cov, lags = score_step(cov, lags, before.P, phi, out, settings)
    C = state.P @ cov @ state.P
    return float((state.theta[0] - theta[0]) / np.sqrt(C[0, 0]))


@pytest.mark.parametrize("moving_average", [0, 5], ids=["white", "correlated"])
def test_the_sandwich_interval_of_least_squares_covers_the_truth_95_percent(moving_average):
    """Monte Carlo over 160 independent runs: the 95 % interval of the recursive least squares
    (μ = 0.99 per second at 300 Hz) covers the true θ in 90–98 % of them, with white and with
    correlated errors; without the lags of Ω the correlated case is overconfident."""
    from estimators.algorithms import LseSettings

    settings = LseSettings(forgetting=0.99, sample_period_s=1 / 300)
    runs = range(160)
    z = np.array([_sandwich_z(settings, s, moving_average=moving_average) for s in runs])
    coverage = float(np.mean(np.abs(z) < 1.96))
    assert 0.90 <= coverage <= 0.98, coverage
    if moving_average:
        z = np.array(
            [_sandwich_z(settings, s, moving_average=moving_average, lags_used=0) for s in runs]
        )
        assert float(np.mean(np.abs(z) < 1.96)) < 0.85


def test_structured_standard_errors_shrink_with_the_run_length():
    """A probed run in its first constant segment (Variation A, 120 s: the first step at
    30 s): the sandwich standard errors of structured-lse fall at every doubling of the
    length, and over an eightfold length by at least 0.75 √8 (1/√T for information growing as
    T; measured 3.2, 2.7 and 2.5 for f11, f22 and λ: the forgetting keeps some of the
    start)."""
    run = RunSettings(
        model=1, duration_s=120.0, seed=7, probe=ProbeSettings(kind="prbs", amplitude_N_m=2000.0)
    )
    streams = streams_of_run(simulate(run, OracleLqr()))
    table = replay_streams(streams, ReplaySettings(estimators=("structured-lse",))).table
    front = table.filter(pl.col("wheelset") == "front")
    index = [round(T * FS) - 1 for T in (3.5, 7.0, 14.0, 28.0)]
    se = front.select("f11_se_N", "f22_se_N", "conicity_se").to_numpy()[index]
    assert np.all(np.diff(se, axis=0) < 0), se
    assert np.all(se[0] / se[-1] > 0.75 * np.sqrt(8.0)), se
