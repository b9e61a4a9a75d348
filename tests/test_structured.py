"""The structured LIF estimator and the EKF comparator (docs/structured.md)."""

from __future__ import annotations

import math

import numpy as np
import polars as pl
import pytest

import estimators
from estimators import structured as S
from estimators.algorithms import run as run_algorithm
from estimators.base import Estimator, WheelsetSample
from estimators.ekf import EkfEstimator
from estimators.lanes import wheelset_sample
from estimators.selftuning import SelfTuningLqr
from railsim.controllers import OracleLqr, make_controller
from railsim.params import ContactParams, RunSettings, SensorNoise, VehicleParams
from railsim.run import record_run
from railsim.simulate import simulate
from replay.run import replay_log

VEHICLE = VehicleParams()
NAMES = (
    "structured-lse",
    "structured-lae",
    "structured-vff",
    "structured-vff-fast",
    "structured-vff-adaptive",
    "structured-vff-noise",
    "structured-vff-bc",
    "ekf",
)


def scaled_noise(k: float) -> SensorNoise:
    n = SensorNoise()
    return SensorNoise(
        k * n.yaw_rate_rad_s, k * n.lateral_displacement_m, k * n.lateral_velocity_m_s,
        k * n.yaw_angle_rad,
    )  # fmt: skip


def columns(result, wheelset: str = "front") -> dict[str, np.ndarray]:
    """The WheelsetSample fields of one wheelset of a run, as (N,) arrays."""
    i = result.wheelset_index(wheelset)
    z = result.measured(wheelset)
    out = {
        "lateral_velocity_m_s": z[:, 0],
        "lateral_displacement_m": z[:, 1],
        "yaw_rate_rad_s": z[:, 2],
        "yaw_angle_rad": z[:, 3],
        "torque_N_m": result.u[:, i],
    }
    if result.settings.model == 2:
        body = result.measured("body")
        l_b = result.settings.vehicle.body.semi_wheelbase_m
        out |= {
            "body_lateral_velocity_m_s": body[:, 0],
            "body_yaw_rate_rad_s": body[:, 2],
            "axle_position_m": l_b if wheelset == "front" else -l_b,
        }
    return out


def samples(result, wheelset: str = "front") -> list[WheelsetSample]:
    """The samples the self-tuning controller feeds its estimator."""
    o = 0 if wheelset == "front" else 4
    axle = math.nan
    if result.settings.model == 2:
        l_b = result.settings.vehicle.body.semi_wheelbase_m
        axle = l_b if wheelset == "front" else -l_b
    i = result.wheelset_index(wheelset)
    return [
        wheelset_sample(t, z, o, u, axle)
        for t, z, u in zip(result.t_s, result.z, result.u[:, i], strict=True)
    ]


@pytest.fixture(scope="module")
def oracle_runs():
    """Oracle-controlled Variation A runs (4 segments of 3 s), noise-free and noisy."""
    return {
        k: simulate(
            RunSettings(model=model, duration_s=12.0, seed=3, noise=scaled_noise(k)), OracleLqr()
        )
        for k, model in ((0.0, 2), (1.0, 1), (10.0, 1), (100.0, 1))
    }


def segment_fits(result, settings: S.StructuredRegressionSettings, wheelset: str = "front"):
    """Batch least squares of both regressions over each constant segment (edges cut):
    relative errors (f11, λ, f22) per segment, (4, 3)."""
    yy, py, yl, pl_ = S.regressions(columns(result, wheelset), settings)
    n, i = len(yy), result.wheelset_index(wheelset)
    out = []
    for q in range(4):
        s = slice(q * n // 4 + 60, (q + 1) * n // 4 - 30)
        theta_yaw = np.linalg.lstsq(py[s], yy[s], rcond=None)[0]
        theta_lat = np.linalg.lstsq(pl_[s], yl[s], rcond=None)[0]
        est = S.contact_from_theta(theta_yaw, theta_lat, settings)
        f11, f22, lam = result.truth[s.start, i]
        out.append((est.f11_hat_N / f11 - 1, est.conicity_hat / lam - 1, est.f22_hat_N / f22 - 1))
    return np.abs(np.array(out))


def test_registered_names_build_estimators_and_refuse_unknown_settings():
    for name in NAMES:
        assert name in estimators.available()
        est = estimators.create(name, vehicle=VEHICLE, sample_rate_hz=300.0)
        assert isinstance(est, Estimator)
        assert est.required_signals == S.REQUIRED_SIGNALS
        assert not est.estimate.valid
    with pytest.raises(ValueError, match="accepted: .*eps_min_yaw"):
        estimators.create("structured-vff", vehicle=VEHICLE, sample_rate_hz=300.0, eps_min=1.0)
    with pytest.raises(ValueError, match="lf must be an integer"):
        estimators.create("structured-lse", vehicle=VEHICLE, sample_rate_hz=300.0, lf=0)
    paper = estimators.create("structured-vff", vehicle=VEHICLE, sample_rate_hz=300.0)
    alg = paper.settings.yaw_algorithm
    assert (alg.forgetting_fast, alg.forgetting_slow) == (0.8, 0.99)
    assert alg.eps_min == alg.kappa == S.DEFAULT_EPS_MIN_YAW


def test_batch_regressions_are_exact_on_noise_free_closed_loop_data(oracle_runs):
    # Model 2, both wheelsets: the yaw equation and the differentiated lateral equation with
    # the body at the axle hold to the LIF discretisation error (cubic spline, l_f = 10)
    settings = S.StructuredRegressionSettings(vehicle=VEHICLE)
    for ws in ("front", "rear"):
        assert segment_fits(oracle_runs[0.0], settings, ws).max() < 2e-4
    # the paper's trapezoidal rule (a = 1) on the same data is ~100 times worse
    trapezoid = S.StructuredRegressionSettings(vehicle=VEHICLE, spline_order=1)
    assert segment_fits(oracle_runs[0.0], trapezoid).max() > 2e-3


def test_batch_error_grows_with_sensor_noise(oracle_runs):
    settings = S.StructuredRegressionSettings(vehicle=VEHICLE)
    worst = [segment_fits(oracle_runs[k], settings).mean(axis=0) for k in (1.0, 10.0, 100.0)]
    for f11_lam_f22 in np.transpose(worst):
        assert np.all(np.diff(f11_lam_f22) > 0)
    assert worst[0].max() < 0.01  # default noise: below 1 % on 2.6 s of data


def test_streaming_estimator_equals_the_batch_regressions_through_the_same_algorithm(
    oracle_runs,
):
    result = oracle_runs[1.0]
    est = estimators.create("structured-lse", vehicle=VEHICLE, sample_rate_hz=300.0)
    for sample in samples(result):
        est.update(sample)
    yy, py, yl, pl_ = S.regressions(columns(result), est.settings.regression)
    start = S.operators(est.settings.regression).warmup
    s0 = S.initial_structured_state(est.settings)
    yaw, _ = run_algorithm(s0.yaw, py[start:], yy[start:], est.settings.yaw_algorithm)
    lat, _ = run_algorithm(s0.lateral, pl_[start:], yl[start:], est.settings.lateral_algorithm)
    np.testing.assert_allclose(est.yaw_state.theta, yaw.theta, rtol=1e-10)
    np.testing.assert_allclose(est.lateral_state.theta, lat.theta, rtol=1e-10)


@pytest.fixture(scope="module")
def self_tuning_noise_free():
    s = RunSettings(model=1, duration_s=16.0, seed=1, noise=SensorNoise.none())
    # without the LAE dead zone: with ε_min > 0 updates stop once |ε̃| < ε_min (0.2 % left)
    options = {"eps_min_yaw": 0.0, "eps_min_lateral": 0.0}
    return simulate(s, SelfTuningLqr(estimator="structured-vff-fast", estimator_options=options))


def steady_state_errors(result, wheelset: str = "front") -> np.ndarray:
    """Mean APE (f_wheel, λ) over the last quarter of each of the four segments, %."""
    est = result.records[f"/{wheelset}/estimate"]
    truth = result.truth[:, result.wheelset_index(wheelset)]
    ape = np.abs(est[:, [2, 3]] - truth[:, [0, 2]]) / truth[:, [0, 2]] * 100
    n = len(ape)
    return np.mean(
        [ape[(4 * q + 3) * n // 16 : (q + 1) * n // 4].mean(axis=0) for q in range(4)], 0
    )


def test_self_tuning_loop_recovers_the_contact_exactly_without_noise(self_tuning_noise_free):
    # measured 0.0028 % and 0.0016 %: the LIF discretisation at 300 Hz
    f_wheel, conicity = steady_state_errors(self_tuning_noise_free)
    assert f_wheel < 0.01 and conicity < 0.01  # %
    assert self_tuning_noise_free.records["/front/estimate"][-1, 4] == 1.0


def test_accuracy_on_a_short_fixed_seed_run_with_default_noise():
    # measured on this run: steady state 0.71 % (f_wheel) / 0.43 % (λ), whole run 1.08 % /
    # 2.91 % (the 7.5 s segments weigh each step transient four times more than a 120 s run;
    # 1.41 % / 11.8 % before the covariance resetting)
    r = simulate(
        RunSettings(model=1, duration_s=30.0, seed=0),
        SelfTuningLqr(estimator="structured-vff-fast"),
    )
    f_wheel, conicity = steady_state_errors(r)
    assert f_wheel < 1.0 and conicity < 0.7
    est, truth = r.records["/front/estimate"], r.truth[:, 0]
    mape = np.mean(np.abs(est[:, [2, 3]] - truth[:, [0, 2]]) / truth[:, [0, 2]], axis=0) * 100
    assert mape[0] < 1.5 and mape[1] < 4.5


def test_non_finite_samples_are_skipped_counted_and_do_not_reach_theta(oracle_runs):
    result = oracle_runs[1.0]
    est = estimators.create("structured-vff-fast", vehicle=VEHICLE, sample_rate_hz=300.0)
    window = S.operators(est.settings.regression).warmup + 1
    for k, sample in enumerate(samples(result)):
        if k == 600:
            sample = sample._replace(lateral_velocity_m_s=math.nan)
        est.update(sample)
    assert est.lateral_state.skipped == window
    assert est.yaw_state.skipped == 0
    assert np.all(np.isfinite(est.theta_lateral)) and est.estimate.valid
    assert est.missing_channels() == ()


def test_missing_channels_are_named_and_keep_the_estimate_invalid(oracle_runs):
    stream = samples(oracle_runs[1.0])[:200]
    est = estimators.create("structured-vff", vehicle=VEHICLE, sample_rate_hz=300.0)
    for sample in stream:
        est.update(sample._replace(lateral_velocity_m_s=math.nan))
    assert est.missing_channels() == ("lateral_velocity",)
    assert not est.estimate.valid
    # without the lateral equation (f22 = f11) ẏ is not needed
    est = estimators.create(
        "structured-vff", vehicle=VEHICLE, sample_rate_hz=300.0, f22_source="f11"
    )
    for sample in stream:
        e = est.update(sample._replace(lateral_velocity_m_s=math.nan))
    assert est.missing_channels() == () and e.valid and e.f22_hat_N == e.f11_hat_N
    # a Model 2 wheelset (axle position given) also needs the body
    est = estimators.create("structured-lse", vehicle=VEHICLE, sample_rate_hz=300.0)
    for sample in stream:
        est.update(sample._replace(axle_position_m=4.5))
    assert est.missing_channels() == ("body.lateral_velocity", "body.yaw_rate")
    ekf = estimators.create("ekf", vehicle=VEHICLE, sample_rate_hz=300.0)
    for sample in stream:
        ekf.update(sample._replace(yaw_angle_rad=math.nan))
    assert ekf.missing_channels() == ("yaw_angle",)


def test_checkpoint_resumes_bit_identically(oracle_runs):
    stream = samples(oracle_runs[1.0])[:900]
    for name in ("structured-vff-fast", "ekf"):
        a = estimators.create(name, vehicle=VEHICLE, sample_rate_hz=300.0)
        b = estimators.create(name, vehicle=VEHICLE, sample_rate_hz=300.0)
        for sample in stream[:450]:
            a.update(sample)
        b.set_state(a.get_state())
        for sample in stream[450:]:
            assert a.update(sample) == b.update(sample)
        a.reset()
        assert a.get_state().keys() == b.get_state().keys() and not a.estimate.valid
        with pytest.raises(ValueError, match="lacks"):
            b.set_state({})


def test_diagnostics_report_identifiability(oracle_runs):
    stream = samples(oracle_runs[1.0])[:900]
    for name in ("structured-vff-fast", "ekf", "lae-vff"):
        est = estimators.create(name, vehicle=VEHICLE, sample_rate_hz=300.0)
        before = est.diagnostics()
        for sample in stream:
            est.update(sample)
        after = est.diagnostics()
        assert after["condition_number"] >= 1.0 and np.isfinite(after["condition_number"])
        assert after["min_information"] > 0
        if name != "lae-vff":  # the LIF estimator's weakest direction (a2 + 0.8 b2) stays put
            assert after["min_information"] > 10 * before["min_information"]
    assert {"yaw_condition_number", "lateral_min_information"} <= set(after.keys()) | set(
        estimators.create("structured-lse", vehicle=VEHICLE, sample_rate_hz=300.0).diagnostics()
    )


def test_ekf_converges_on_noise_free_data(oracle_runs):
    result = oracle_runs[0.0]
    est = estimators.create("ekf", vehicle=VEHICLE, sample_rate_hz=300.0)
    assert isinstance(est, EkfEstimator)
    errors = []
    n = len(result.t_s)
    for k, sample in enumerate(samples(result, "rear")):
        e = est.update(sample)
        if k % (n // 4) == n // 4 - 1:  # end of each segment
            f11, f22, lam = result.truth[k, 1]
            errors.append((e.f11_hat_N / f11 - 1, e.f22_hat_N / f22 - 1, e.conicity_hat / lam - 1))
    assert np.abs(errors).max() < 0.03 and e.valid


def _ekf_final(stream, **overrides):
    est = estimators.create("ekf", vehicle=VEHICLE, sample_rate_hz=300.0, **overrides)
    for sample in stream:
        est.update(sample)
    assert np.isfinite(est.get_state()["x"]).all() and np.isfinite(est.get_state()["P"]).all()
    return est


@pytest.mark.slow
@pytest.mark.parametrize("size", [0.5, 5.0, 500.0, 1e300])
def test_the_ekf_gate_keeps_yaw_rate_spikes_out(oracle_runs, size):
    """±size rad/s on every 60th ψ̇ reading (5/s, the plant does not see them): the gated EKF
    ends where the EKF of the clean signals ends, and counts each spike as rejected."""
    result = oracle_runs[1.0]
    clean = samples(result)
    spiked = [
        s._replace(yaw_rate_rad_s=s.yaw_rate_rad_s + (size if (k // 60) % 2 else -size))
        if k % 60 == 30
        else s
        for k, s in enumerate(clean)
    ]
    n_spikes = len(clean) // 60
    ref, est = _ekf_final(clean), _ekf_final(spiked)
    # the spikes are rejected, but for a few in the first second, while the filter's spread
    # is still wide (the two filters' own rejections, ~15, also differ by a few)
    assert n_spikes - 6 <= est.rejected - ref.rejected <= n_spikes + 3 and est.recoveries == 0
    for a, b in zip(est.estimate[:4], ref.estimate[:4], strict=True):
        assert abs(a / b - 1) < 2e-3
    if size == 0.5:  # without the gate the same spikes move the estimate by far more
        ungated = _ekf_final(spiked, innovation_gate=math.inf)
        assert abs(ungated.estimate.f11_hat_N / ref.estimate.f11_hat_N - 1) > 0.05


@pytest.mark.slow
@pytest.mark.parametrize("noise", [10.0, 100.0])
def test_the_ekf_gate_widens_with_a_noisier_sensor_than_it_assumes(oracle_runs, noise):
    """Sensors 10× and 100× noisier than the EKF's R: the gate follows the innovations'
    running spread, so it rejects almost nothing and the estimate is the ungated one."""
    stream = samples(oracle_runs[noise])
    gated, ungated = _ekf_final(stream), _ekf_final(stream, innovation_gate=math.inf)
    assert gated.rejected < 0.005 * 4 * len(stream)  # mostly while the spread adapts
    for a, b in zip(gated.estimate[:4], ungated.estimate[:4], strict=True):
        assert abs(a / b - 1) < 0.01


def test_the_ekf_survives_absurd_readings_and_counts_them(oracle_runs):
    """0.1 s of ±1e308 readings: the updates that overflow are refused and x, P kept
    (``recoveries``); the state never becomes non-finite and the filter recovers after."""
    stream = samples(oracle_runs[1.0])[:1800]
    bad = [s._replace(lateral_velocity_m_s=1e308, yaw_rate_rad_s=-1e308) for s in stream[300:330]]
    ref = _ekf_final(stream)
    for gate in (6.0, math.inf):
        est = _ekf_final(stream[:300] + bad + stream[330:], innovation_gate=gate)
        assert est.recoveries > 0 and est.estimate.valid
        assert abs(est.estimate.f_wheel_hat_N / ref.estimate.f_wheel_hat_N - 1) < 0.02
        assert abs(est.estimate.conicity_hat / ref.estimate.conicity_hat - 1) < 0.02


def test_wheelset_sample_carries_the_body_of_model_2():
    z = np.arange(12.0)
    s = wheelset_sample(0.0, z, 4, 5.0, -4.5)
    assert (s.lateral_velocity_m_s, s.yaw_angle_rad, s.torque_N_m) == (4.0, 7.0, 5.0)
    assert (s.body_lateral_velocity_m_s, s.body_yaw_rate_rad_s, s.axle_position_m) == (
        8.0,
        10.0,
        -4.5,
    )
    m1 = wheelset_sample(0.0, z[:4], 0, 5.0, 4.5)
    assert math.isnan(m1.body_lateral_velocity_m_s) and math.isnan(m1.axle_position_m)


def test_replay_reproduces_a_structured_self_tuning_run(tmp_path):
    path = tmp_path / "st.mcap"
    s = RunSettings(model=2, duration_s=3.0, seed=5)
    name = "structured-vff-fast"
    result = record_run(
        s, make_controller("self-tuning", estimator=name), path, controller_name="self-tuning"
    )
    out = replay_log(path, estimators=[name])
    for ws in ("front", "rear"):
        rows = out.table.filter(pl.col("wheelset") == ws)
        recorded = result.records[f"/{ws}/estimate"]
        np.testing.assert_array_equal(rows["f22_hat_N"].to_numpy(), recorded[:, 1])
        np.testing.assert_array_equal(rows["conicity_hat"].to_numpy(), recorded[:, 3])


def test_the_estimators_of_a_saturated_self_tuning_run_see_the_applied_torque(tmp_path):
    """The log's torque is the applied one: a replay through the same estimator reproduces
    the recorded estimates only if the controller fed its estimators the applied torque."""
    from railsim import faults as F

    path = tmp_path / "sat.mcap"
    s = RunSettings(model=1, duration_s=3.0, seed=5, faults=(F.TorqueSaturation("torque", 5e3),))
    name = "structured-vff-fast"
    result = record_run(
        s, make_controller("self-tuning", estimator=name), path, controller_name="self-tuning"
    )
    clipped = np.abs(result.u_command[:, 0]) > 5e3
    assert clipped.sum() > 100  # the saturation was active
    rows = replay_log(path, estimators=[name]).table
    recorded = result.records["/front/estimate"]
    np.testing.assert_array_equal(rows["f11_hat_N"].to_numpy(), recorded[:, 0])
    np.testing.assert_array_equal(rows["conicity_hat"].to_numpy(), recorded[:, 3])


def test_theta_round_trip_and_mapping():
    settings = S.StructuredRegressionSettings(vehicle=VEHICLE)
    c = ContactParams(9.0e6, 6.0e6, 0.4)
    yaw, lat = S.theta_from_contact(c, settings)
    e = S.contact_from_theta(yaw, lat, settings)
    assert e.valid and np.allclose(e[:4], (9.0e6, 6.0e6, 7.5e6, 0.4), rtol=1e-12)
    assert not S.contact_from_theta(-yaw, lat, settings).valid


def test_implausible_estimates_are_not_valid_and_hold_the_last_valid_numbers(oracle_runs):
    stream = samples(oracle_runs[1.0])[900:2700]  # λ = 0.4, then 0.05 from sample 1800
    finals = {}
    for hold in (True, False):
        est = estimators.create(
            "structured-vff-fast",
            vehicle=VEHICLE,
            sample_rate_hz=300.0,
            plausible_conicity=(0.2, 2.0),
            hold_implausible=hold,
        )
        seen_valid = False
        for sample in stream:
            e = est.update(sample)
            seen_valid |= e.valid
        assert seen_valid and not e.valid
        finals[hold] = e.conicity_hat
    assert finals[True] >= 0.2 and abs(finals[False] - 0.05) < 0.005


def test_default_thresholds_are_the_calibration_of_the_simulator(calibration_run):
    # docs/assumptions.md 9: ε_min = mean |ε| of the true θ on a run with known parameters (Model 1,
    # Variation A, oracle LQR, default noise), averaged over the four segments; the defaults
    # are the mean over seeds 0–2 (0.0269, 0.0235): one seed is within 3 %
    r = calibration_run
    settings = S.StructuredRegressionSettings(vehicle=VEHICLE)
    data, n = columns(r), len(r.t_s)
    means = []
    for q in range(4):
        part = {k: v[q * n // 4 : (q + 1) * n // 4] for k, v in data.items()}
        e_yaw, e_lat = S.a_priori_errors(part, ContactParams(*r.truth[q * n // 4, 0]), settings)
        means.append((np.mean(np.abs(e_yaw)), np.mean(np.abs(e_lat))))
    yaw, lateral = np.mean(means, axis=0)
    assert yaw == pytest.approx(S.DEFAULT_EPS_MIN_YAW, rel=0.03)
    assert lateral == pytest.approx(S.DEFAULT_EPS_MIN_LATERAL, rel=0.03)


def test_covariance_resetting_after_a_step_speeds_the_conicity_up():
    # the Variation A step of λ 0.4 -> 0.05 at 15 s (30 s run, 7.5 s segments): with the reset
    # P restarts from p0 I after 10 large errors in a row; measured on this run: one reset per
    # step, and the mean λ error of the second after the step 57 % against 158 % without
    settings = RunSettings(model=1, duration_s=30.0, seed=0)
    with_reset = SelfTuningLqr(estimator="structured-vff-fast")
    without = SelfTuningLqr(
        estimator="structured-vff-fast", estimator_options={"change_reset_samples": 0}
    )
    errors = []
    for controller in (with_reset, without):
        r = simulate(settings, controller)
        est, truth = r.records["/front/estimate"], r.truth[:, 0]
        after = (r.t_s >= 15.0) & (r.t_s < 16.0)
        errors.append(np.mean(np.abs(est[after, 3] / truth[after, 2] - 1)))
        yaw = controller.bank.estimators["front"].yaw_state
        if controller is with_reset:
            assert yaw.covariance_resets >= 3  # one at least per step
        else:
            assert yaw.covariance_resets == 0
    assert errors[0] < 0.5 * errors[1], errors


def test_adaptive_thresholds_follow_the_noise_floor(oracle_runs):
    # the noise floor ε̂ of each regression starts at the calibrated mean |ε| (default noise)
    # and follows the data: ten times the noise raises it, and the fixed-threshold variant
    # keeps its calibration
    floors = {}
    for k in (1.0, 10.0):
        est = estimators.create("structured-vff-adaptive", vehicle=VEHICLE, sample_rate_hz=300.0)
        for sample in samples(oracle_runs[k]):
            est.update(sample)
        floors[k] = est.get_state()["noise_floor"]
        assert np.all(np.isfinite(est.theta_yaw)) and np.all(np.isfinite(est.theta_lateral))
    calibrated = np.array([S.DEFAULT_EPS_MIN_YAW, S.DEFAULT_EPS_MIN_LATERAL])
    assert np.all(floors[10.0] > 3.0 * floors[1.0])
    assert np.all(np.abs(floors[1.0] / calibrated - 1.0) < 0.5)
    fixed = estimators.create("structured-vff-fast", vehicle=VEHICLE, sample_rate_hz=300.0)
    for sample in samples(oracle_runs[10.0])[:600]:
        fixed.update(sample)
    np.testing.assert_array_equal(fixed.get_state()["noise_floor"], calibrated)
