"""Bias compensation of the structured regressions (estimators/structured.py).

The noise moments of :func:`regressor_noise` are checked against the sample moments of the
regressions of pure sensor noise (Monte Carlo); :func:`bias_weight_step` against the
information matrix of the recursion; :func:`compensated_theta` against a batch least squares
with known noisy regressors; the estimator against its uncompensated twin on a noisy run.
"""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest

import estimators
from estimators import structured as S
from estimators.algorithms import Event, LaeSettings, LaeVffSettings, LseSettings, initial_state
from estimators.algorithms import update as algorithm_update
from estimators.base import WheelsetBlock
from estimators.lanes import wheelset_block
from railsim.controllers import OracleLqr
from railsim.params import RunSettings, SensorNoise, VehicleParams
from railsim.simulate import simulate

VEHICLE = VehicleParams()
FS = 300.0


def noise_columns(noise: SensorNoise, n: int, rng: np.random.Generator, body: bool) -> dict:
    """Readings of a wheelset at rest: nothing but the sensor noise (the torque is exact)."""
    cols = {
        "yaw_rate_rad_s": noise.yaw_rate_rad_s * rng.standard_normal(n),
        "yaw_angle_rad": noise.yaw_angle_rad * rng.standard_normal(n),
        "lateral_displacement_m": noise.lateral_displacement_m * rng.standard_normal(n),
        "lateral_velocity_m_s": noise.lateral_velocity_m_s * rng.standard_normal(n),
        "torque_N_m": np.zeros(n),
    }
    if body:
        cols |= {
            "body_lateral_velocity_m_s": noise.lateral_velocity_m_s * rng.standard_normal(n),
            "body_yaw_rate_rad_s": noise.yaw_rate_rad_s * rng.standard_normal(n),
            "axle_position_m": VEHICLE.body.semi_wheelbase_m,
        }
    return cols


@pytest.mark.parametrize(
    ("yaw_order", "body"), [(1, False), (2, False), (1, True)], ids=["default", "yaw2", "body"]
)
def test_regressor_noise_is_the_sample_moment_of_filtered_noise(yaw_order, body):
    reg = S.StructuredRegressionSettings(vehicle=VEHICLE, sample_rate_hz=FS, yaw_order=yaw_order)
    noise = SensorNoise(3e-4, 2e-5, 5e-4, 4e-5)  # unequal levels: each term its own sensor
    rng = np.random.default_rng(7)
    n = 400_000
    y_yaw, phi_yaw, y_lat, phi_lat = S.regressions(noise_columns(noise, n, rng, body), reg)
    k = S.operators(reg).warmup
    y_yaw, phi_yaw, y_lat, phi_lat = y_yaw[k:], phi_yaw[k:], y_lat[k:], phi_lat[k:]
    want = S.regressor_noise(reg, noise, body)
    m = len(y_yaw)
    # the window sums are correlated over ~2 l_f n samples: about 1e4 independent ones
    tol = 0.05
    got_phi = phi_yaw.T @ phi_yaw / m
    for i in range(2):
        np.testing.assert_allclose(got_phi[i, i], want.yaw_phi[i, i], rtol=tol)
    assert abs(got_phi[0, 1]) < tol * np.sqrt(want.yaw_phi[0, 0] * want.yaw_phi[1, 1])
    np.testing.assert_allclose(y_yaw @ y_yaw / m, want.yaw_y, rtol=tol)
    np.testing.assert_allclose(phi_lat[:, 0] @ phi_lat[:, 0] / m, want.lateral_phi[0, 0], rtol=tol)
    np.testing.assert_allclose(y_lat @ y_lat / m, want.lateral_y, rtol=tol)
    # the intercepts carry no noise
    assert want.yaw_phi[2, 2] == 0 and want.lateral_phi[1, 1] == 0


CHANNEL_NOISE = {
    "yaw_rate_rad_s": "yaw_rate_rad_s",
    "yaw_angle_rad": "yaw_angle_rad",
    "lateral_displacement_m": "lateral_displacement_m",
    "lateral_velocity_m_s": "lateral_velocity_m_s",
    "body_lateral_velocity_m_s": "lateral_velocity_m_s",
    "body_yaw_rate_rad_s": "yaw_rate_rad_s",
}


@pytest.mark.parametrize(
    ("yaw_order", "body", "mass"),
    [(1, False, False), (2, False, False), (1, True, False), (1, True, True)],
    ids=["default", "yaw2", "body", "mass"],
)
def test_regressor_noise_is_the_sum_of_impulse_responses(yaw_order, body, mass):
    """Exactly: white noise of variance σ² on one channel gives the moments ``σ² Σ_k a_k b_k``
    of the responses a, b of two terms to a unit impulse on it — computed here through the
    batch regressions, a second formulation of the taps ``regressor_noise`` reads."""
    reg = S.StructuredRegressionSettings(
        vehicle=VEHICLE, sample_rate_hz=FS, yaw_order=yaw_order, estimate_mass=mass
    )
    noise = SensorNoise(3e-4, 2e-5, 5e-4, 4e-5)
    n = 200
    zero = {name: np.zeros(n) for name in CHANNEL_NOISE} | {"torque_N_m": np.zeros(n)}
    if body:
        zero["axle_position_m"] = VEHICLE.body.semi_wheelbase_m
    else:
        for name in ("body_lateral_velocity_m_s", "body_yaw_rate_rad_s"):
            del zero[name]
    got = {k: 0.0 for k in ("yy", "ly")}
    got["yp"], got["yc"] = np.zeros((reg.n_yaw, reg.n_yaw)), np.zeros(reg.n_yaw)
    got["lp"], got["lc"] = np.zeros((reg.n_lateral, reg.n_lateral)), np.zeros(reg.n_lateral)
    for channel, level in CHANNEL_NOISE.items():
        if channel not in zero:
            continue
        cols = dict(zero)
        cols[channel] = np.zeros(n)
        cols[channel][0] = 1.0
        y_yaw, phi_yaw, y_lat, phi_lat = S.regressions(cols, reg)
        phi_yaw = phi_yaw.copy()
        phi_yaw[:, 2:] = 0.0  # the intercept is not noise
        var = getattr(noise, level) ** 2
        got["yp"] += var * phi_yaw.T @ phi_yaw
        got["yc"] += var * phi_yaw.T @ y_yaw
        got["yy"] += var * y_yaw @ y_yaw
        phi_lat = phi_lat.copy()
        phi_lat[:, 1] = 0.0  # the intercept
        got["lp"] += var * phi_lat.T @ phi_lat
        got["lc"] += var * phi_lat.T @ y_lat
        got["ly"] += var * y_lat @ y_lat
    want = S.regressor_noise(reg, noise, body)
    np.testing.assert_allclose(got["yp"], want.yaw_phi, rtol=1e-10, atol=1e-300)
    np.testing.assert_allclose(got["yc"], want.yaw_cross, rtol=1e-10, atol=1e-20)
    np.testing.assert_allclose(got["yy"], want.yaw_y, rtol=1e-10)
    # (entries at the rounding level of the largest are compared on its scale)
    np.testing.assert_allclose(
        got["lp"], want.lateral_phi, rtol=1e-10, atol=1e-12 * np.abs(want.lateral_phi).max()
    )
    np.testing.assert_allclose(
        got["lc"], want.lateral_cross, rtol=1e-10, atol=1e-12 * np.abs(want.lateral_cross).max()
    )
    np.testing.assert_allclose(got["ly"], want.lateral_y, rtol=1e-10)
    assert want.lateral_cross[0] != 0  # ẏ is in both sides of the lateral regression


@pytest.mark.parametrize("algorithm", ["lse", "lae", "lae-vff"])
def test_bias_weight_is_the_weight_in_the_information_of_the_recursion(algorithm):
    """A recursion started at ``P0 = I`` holds ``P⁻¹ = Γ I + Σ w_k φ_k φ_kᵀ`` (Γ the product
    of the forgetting factors); with unit-norm φ, ``trace(P⁻¹ − Γ I) = Σ w_k`` is W."""
    settings = {
        "lse": LseSettings(forgetting=0.99, sample_period_s=1 / FS),
        "lae": LaeSettings(forgetting=0.99, sample_period_s=1 / FS, eps_min=0.3),
        "lae-vff": LaeVffSettings(sample_period_s=1 / FS, eps_min=0.3, kappa=1.5),
    }[algorithm]
    rng = np.random.default_rng(1)
    state = initial_state(np.zeros(2), 1.0)
    weight, prior = 0.0, 1.0
    for _ in range(600):
        phi = rng.standard_normal(2)
        phi /= np.linalg.norm(phi)
        before = state
        state, out = algorithm_update(state, phi, float(phi @ [1.0, 2.0] + rng.normal()), settings)
        weight = S.bias_weight_step(weight, before.P, phi, out, settings)
        if out.event in (Event.UPDATED, Event.CLAMPED):
            prior *= out.gamma
    assert state.covariance_clamps == 0 and state.covariance_resets == 0
    if algorithm != "lse":
        assert state.held > 0  # held samples leave W as they leave P
    data = np.linalg.inv(state.P) - prior * np.eye(2)
    np.testing.assert_allclose(np.trace(data), weight, rtol=1e-9)


def test_bias_weight_follows_a_clamp_of_the_covariance():
    """A clamp scales P⁻¹ up by trace(P)/t_max: W is scaled with it."""
    settings = LseSettings(forgetting=0.5, sample_period_s=1.0, covariance_trace_max=2.5)
    state = initial_state(np.zeros(2), 1.0)
    weight, prior = 0.0, 1.0
    phi = np.array([1.0, 0.0])
    for _ in range(5):  # φ in one direction: P grows in the other until clamped
        before = state
        state, out = algorithm_update(state, phi, 1.0, settings)
        weight = S.bias_weight_step(weight, before.P, phi, out, settings)
        prior *= out.gamma
        if out.event == Event.CLAMPED:
            prior *= np.trace(np.linalg.inv(state.P)) / np.trace(
                np.linalg.inv(before.P) * out.gamma + np.outer(phi, phi)
            )
    assert state.covariance_clamps > 0
    info = np.linalg.inv(state.P)
    # the direction φ holds the prior and the data, the other the prior only
    np.testing.assert_allclose(info[0, 0] - info[1, 1], weight, rtol=1e-9)


def test_compensated_theta_removes_the_bias_of_a_batch_least_squares():
    """Least squares with regressors observed in white noise of known covariance Σ: the plain
    estimate is attenuated (by 1/(1 + σ²) per unit-variance regressor), the compensated one
    is not."""
    rng = np.random.default_rng(3)
    n, theta = 200_000, np.array([1.0, 0.5, 0.0])
    x = rng.standard_normal((n, 3)) * [1.0, 1.0, 0.0] + [0.0, 0.0, 1.0]
    y = x @ theta + 0.1 * rng.standard_normal(n)
    sigma = np.diag([0.09, 0.04, 0.0])
    phi = x + rng.standard_normal((n, 3)) * np.sqrt(np.diag(sigma))
    P = np.linalg.inv(phi.T @ phi)
    plain = P @ (phi.T @ y)
    np.testing.assert_allclose(plain[:2], theta[:2] / (1 + np.diag(sigma)[:2]), rtol=0.01)
    fixed = S.compensated_theta(plain, P, float(n), sigma, np.zeros(3))
    np.testing.assert_allclose(fixed, theta, atol=0.01)
    # noise more than half the information: left alone
    assert S.compensated_theta(plain, P, float(n) * 20, sigma, np.zeros(3)) is plain


def test_the_calibrated_thresholds_are_the_sensor_noise():
    """The mean |ε| the default sensor noise gives each regression (closed form from the
    taps) is the ε̄ calibrated on simulations, to 3 %; thresholds scale with the noise."""
    reg = S.StructuredRegressionSettings(vehicle=VEHICLE, sample_rate_hz=FS)
    got = S.noise_error(reg, SensorNoise())
    np.testing.assert_allclose(got, [S.DEFAULT_EPS_MIN_YAW, S.DEFAULT_EPS_MIN_LATERAL], rtol=0.03)
    np.testing.assert_allclose(S.noise_error_scale(reg, SensorNoise.scaled(3.0)), 3.0, rtol=1e-12)
    est = estimators.create(
        "structured-vff-noise",
        vehicle=VEHICLE,
        sample_rate_hz=FS,
        sensor_noise=SensorNoise.scaled(3.0),
    )
    np.testing.assert_allclose(est.settings.threshold_scale, 3.0, rtol=1e-12)


def front_block(result) -> WheelsetBlock:
    """The samples of Model 1's wheelset."""
    return wheelset_block(result.t_s, result.z, 0, result.u[:, 0], np.nan)


def test_bias_compensation_removes_most_of_the_bias_at_three_times_the_noise():
    """At 3× the default sensor noise the estimates of f11 are biased low (errors in
    variables); compensated for the told noise, the mean error of f11 after the warm-up of a
    60 s run with steps is under half of it (measured: −0.94 % and +0.45 %)."""
    noise = SensorNoise.scaled(3.0)
    settings = RunSettings(model=1, duration_s=60.0, seed=100, variation="A", noise=noise)
    result = simulate(settings, OracleLqr())
    block = front_block(result)
    truth = result.to_polars().filter(pl.col("group") == "front")["f11_N"].to_numpy()
    settled = result.t_s >= 5.0
    bias = {}
    for name in ("structured-vff-noise", "structured-vff-bc"):
        est = estimators.create(name, vehicle=VEHICLE, sample_rate_hz=FS, sensor_noise=noise)
        f11 = np.asarray(est.update_samples(block).estimates.f11_hat_N)
        bias[name] = float(np.mean(f11[settled] / truth[settled] - 1.0))
    assert bias["structured-vff-noise"] < -0.005, bias
    assert abs(bias["structured-vff-bc"]) < abs(bias["structured-vff-noise"]) / 2, bias


def test_bias_compensation_settings_are_checked():
    with pytest.raises(ValueError, match="threshold_scale must be two positive numbers"):
        estimators.create(
            "structured-vff-fast", vehicle=VEHICLE, sample_rate_hz=FS, threshold_scale=(1.0, 0.0)
        )
    with pytest.raises(ValueError, match="bias_compensation must be True or False"):
        estimators.create(
            "structured-vff-fast", vehicle=VEHICLE, sample_rate_hz=FS, bias_compensation=1
        )
    with pytest.raises(ValueError, match="needs fixed thresholds"):
        estimators.create(
            "structured-vff-adaptive",
            vehicle=VEHICLE,
            sample_rate_hz=FS,
            threshold_scale=(2.0, 2.0),
        )


def test_without_noise_the_compensation_changes_nothing():
    """Told noise-free sensors, the compensated estimator is its uncompensated twin."""
    result = simulate(RunSettings(model=1, duration_s=8.0, seed=3), OracleLqr())
    block = front_block(result)
    quiet = SensorNoise.none()
    kw = {"vehicle": VEHICLE, "sample_rate_hz": FS, "threshold_scale": (1.0, 1.0)}
    a = estimators.create("structured-vff-bc", sensor_noise=quiet, **kw)
    b = estimators.create("structured-vff-fast", **kw)
    for x, y in zip(
        a.update_samples(block).estimates, b.update_samples(block).estimates, strict=True
    ):
        np.testing.assert_array_equal(x, y)
