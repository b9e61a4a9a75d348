"""The EKF's process model on curved track (estimators/ekf.py) against the plant's.

The curving terms the EKF takes from the curvature and cant are checked against the
equilibrium of :func:`railsim.models.model2` on a constant curve (solved from the plant's own
matrices), the suspension channel against the spring force there, and the estimates after
the transition into the published 1500 m, 7° curve against the settled error of straight
track; ``"ekf-random-walk"``, the model without them, fails the last two.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import polars as pl
import pytest

import estimators
from estimators.base import WheelsetSample
from estimators.ekf import N_DYN, STATE_SCALE, EkfSettings, _inputs, _model, _transition
from estimators.lanes import wheelset_block
from railsim.controllers import OracleLqr, make_controller
from railsim.models import BODY_OFFSET, WHEELSET_OFFSET, model2
from railsim.params import NOMINAL_CONTACT, CurveSettings, RunSettings, VehicleParams
from railsim.run import record_run
from railsim.simulate import simulate
from replay.run import Outputs, replay_log

VEHICLE = VehicleParams()
FS = 300.0
CURVE = CurveSettings.published()
KAPPA, CANT = 1.0 / CURVE.radius_m, CURVE.cant_rad


def equilibrium() -> np.ndarray:
    """Model 2's 12 stabilisable states at rest on the constant curve, no torque, level
    irregularity: ``A x + B_d d = 0`` (the track states are 0)."""
    plant = model2(VEHICLE, NOMINAL_CONTACT, NOMINAL_CONTACT)
    d = np.array([KAPPA, KAPPA, CANT, CANT])
    n = 12
    return np.linalg.solve(plant.A[:n, :n], -plant.B_d[:n] @ d)


def ekf_state(x: np.ndarray, wheelset: str) -> tuple[np.ndarray, WheelsetSample]:
    """The EKF's physical ξ of ``wheelset`` at the plant's state ``x`` (F the spring force,
    M, the rates and the track velocity 0), and the sample it measures there."""
    o, b = WHEELSET_OFFSET[wheelset], BODY_OFFSET
    x_a = VEHICLE.body.semi_wheelbase_m * (1.0 if wheelset == "front" else -1.0)
    k_l = VEHICLE.suspension.lateral_stiffness_N_m
    spring = k_l * (x[b + 1] + x_a * x[b + 3] - x[o + 1])
    xi = np.array([x[o], x[o + 1], x[o + 2], x[o + 3], spring, 0.0, 0.0, 0.0, 0.0])
    sample = WheelsetSample(
        t_s=0.0,
        yaw_rate_rad_s=x[o + 2],
        torque_N_m=0.0,
        lateral_displacement_m=x[o + 1],
        lateral_velocity_m_s=x[o],
        yaw_angle_rad=x[o + 3],
        body_lateral_velocity_m_s=x[b],
        body_lateral_displacement_m=x[b + 1],
        body_yaw_rate_rad_s=x[b + 2],
        body_yaw_angle_rad=x[b + 3],
        curvature_1_m=KAPPA,
        cant_rad=CANT,
        axle_position_m=x_a,
    )
    return xi, sample


@pytest.mark.parametrize("wheelset", ["front", "rear"])
def test_the_curving_terms_keep_the_plants_curve_equilibrium_at_rest(wheelset):
    """At the plant's equilibrium on the constant curve, with the true θ, the EKF's
    prediction over a sample does not move ξ: its curving force ``(m v² + 2 f22 x_a) κ −
    m g θ_c`` and moment ``2 f11 l² κ`` are the plant's. The wheelset sits millimetres off
    the track centre there, held by forces of tens of kN; without the curve inputs the
    prediction leaves it at once."""
    x = equilibrium()
    xi, sample = ekf_state(x, wheelset)
    assert abs(xi[1]) > 1e-4 and abs(xi[4]) > 1e4  # a real offset and spring force
    theta = np.ones(3)  # the nominal contact is the reference: θ = 1
    T = 1.0 / FS
    for curve_input, moves in ((True, False), (False, True)):
        settings = EkfSettings(vehicle=VEHICLE, sample_rate_hz=FS, curve_input=curve_input)
        k_l = VEHICLE.suspension.lateral_stiffness_N_m
        _, v = _inputs(sample, k_l, suspension_channel=True)
        scaled = xi / STATE_SCALE[:N_DYN]
        after, _, _ = _transition(_model(settings), theta, scaled, v, T)
        change = np.abs(after - scaled)
        # the measured states in units of their sensor noise (scaled: ~1e-2 of the scale)
        if moves:
            assert np.max(change[:4]) > 1e-2
        else:
            np.testing.assert_allclose(after, scaled, rtol=0.0, atol=1e-9)


@pytest.mark.parametrize("wheelset", ["front", "rear"])
def test_the_suspension_channel_is_the_spring_force_on_level_track(wheelset):
    """``z_F = K_l (b − (y − y_t))`` with b the body's displacement at the axle is the spring
    force ``K_l (y_B + x_a ψ_B − y)`` when the track is level (y_t = ȳ_t = 0); NaN when the
    channel is off."""
    xi, sample = ekf_state(equilibrium(), wheelset)
    k_l = VEHICLE.suspension.lateral_stiffness_N_m
    z, _ = _inputs(sample, k_l, suspension_channel=True)
    assert z[4] == pytest.approx(xi[4], rel=1e-12)
    z_off, _ = _inputs(sample, k_l, suspension_channel=False)
    assert math.isnan(z_off[4])


@pytest.fixture(scope="module")
def tight_curve_errors() -> dict[str, dict[str, float]]:
    """Mean |error| in % of f_wheel and λ of each wheelset, over 14–28 s of a 120 s oracle
    run of Variation A (constant parameters to 30 s) on the 1500 m, 7° curve whose transition
    ends at 12 s, and on straight track; the estimator sees the curve the plant was given."""
    out: dict[str, dict[str, float]] = {}
    for track in ("curved", "straight"):
        s = RunSettings(model=2, track=track, variation="A", seed=3, curve=CURVE)
        res = simulate(s, OracleLqr())
        window = (res.t_s > 14.0) & (res.t_s < 28.0)
        for name in ("ekf", "ekf-random-walk"):
            for i, ws in enumerate(s.wheelsets):
                est = estimators.create(
                    name, vehicle=s.vehicle, sample_rate_hz=FS, sensor_noise=s.noise
                )
                x_a = VEHICLE.body.semi_wheelbase_m * (1.0 if ws == "front" else -1.0)
                block = wheelset_block(
                    res.t_s, res.z, WHEELSET_OFFSET[ws], res.u[:, i], x_a, res.curve[:, i, :]
                )
                e = est.update_samples(block).estimates
                truth = res.truth[:, i]
                f_wheel = 0.5 * (truth[:, 0] + truth[:, 1])
                out[f"{track} {name} {ws}"] = {
                    "f_wheel": 100.0
                    * float(np.mean(np.abs(e.f_wheel_hat_N / f_wheel - 1)[window])),
                    "conicity": 100.0
                    * float(np.mean(np.abs(e.conicity_hat / truth[:, 2] - 1)[window])),
                }
    return out


@pytest.mark.parametrize("wheelset", ["front", "rear"])
def test_after_the_transition_into_the_tight_curve_the_estimates_are_as_on_straight_track(
    tight_curve_errors, wheelset
):
    """After the transition the error is within 0.5 percentage points of the same run's on
    straight track (measured: f_wheel 0.18 % against 0.24 %, λ 0.66 % against 0.42 %); the
    random walks of the curving force and moment leave a bias of several % on the front
    wheelset (measured: 7.7 %)."""
    err = tight_curve_errors
    for parameter in ("f_wheel", "conicity"):
        straight = err[f"straight ekf {wheelset}"][parameter]
        assert err[f"curved ekf {wheelset}"][parameter] < straight + 0.5, parameter
    assert err["curved ekf-random-walk front"]["f_wheel"] > 3.0


def test_a_replay_reproduces_a_self_tuning_ekf_run_on_the_curve(tmp_path):
    """The loop takes the curve from the run's settings, the replay from the log's
    ``/<wheelset>/curve``: the same inputs, so the same estimates, bit for bit."""
    curve = CurveSettings(radius_m=1500.0, cant_rad=0.122173, straight_m=0.0, transition_m=100.0)
    s = RunSettings(model=2, track="curved", duration_s=4.0, seed=5, curve=curve)
    path = tmp_path / "curve.mcap"
    controller = make_controller("self-tuning", estimator="ekf")
    result = record_run(s, controller, path, controller_name="self-tuning")
    out = tmp_path / "est.parquet"
    replay_log(path, estimators=["ekf"], outputs=Outputs(table=out))
    table = pl.read_parquet(out)
    for ws in ("front", "rear"):
        rows = table.filter(pl.col("wheelset") == ws).sort("t_ns")
        recorded = result.records[f"/{ws}/estimate"]
        np.testing.assert_array_equal(rows["f11_hat_N"].to_numpy(), recorded[:, 0])
        np.testing.assert_array_equal(rows["conicity_hat"].to_numpy(), recorded[:, 3])


def test_the_track_velocity_is_the_gauss_markov_process_of_its_settings():
    """Over one sample the EKF's track velocity w_t decays by e^(−T/τ) and gains the variance
    σ² (1 − e^(−2T/τ)) of a first-order Gauss–Markov process (closed form), with
    τ = λ_min / (2π v) and σ² = (1 − s) S0 / (4τ) for the low-frequency PSD S0 of which the
    share s is white on y − y_t; the white model leaves the state alone and puts the whole
    track on y − y_t."""
    settings = EkfSettings(vehicle=VEHICLE, sample_rate_hz=FS)
    tau = settings.track_min_wavelength_m / (2.0 * math.pi * VEHICLE.speed_m_s)
    assert settings.track_velocity_correlation_s == pytest.approx(tau, rel=1e-15)
    T, w = 1.0 / FS, 8
    xi = np.zeros(N_DYN)
    xi[w] = 0.03 / STATE_SCALE[w]  # 3 cm/s, alone
    after, _, Q = _transition(_model(settings), np.ones(3), xi, np.zeros(5), T)
    np.testing.assert_allclose(after[w], xi[w] * math.exp(-T / tau), rtol=1e-12)
    share = settings.track_velocity_white_share
    sigma2 = (1.0 - share) * settings.track_velocity_psd_m2_s / (4.0 * tau)
    np.testing.assert_allclose(
        Q[w, w] * STATE_SCALE[w] ** 2, sigma2 * (1.0 - math.exp(-2.0 * T / tau)), rtol=1e-12
    )
    whole = EkfSettings(vehicle=VEHICLE, sample_rate_hz=FS, track_velocity_white_share=0.0)
    _, _, Q_gm = _transition(_model(whole), np.ones(3), xi, np.zeros(5), T)
    np.testing.assert_allclose(Q_gm[w, w], Q[w, w] / (1.0 - share), rtol=1e-12)
    assert after[1] < 0.0  # y − y_t falls as the track moves out under the wheelset
    white = _model(EkfSettings(vehicle=VEHICLE, sample_rate_hz=FS, track_velocity_model="white"))
    after, _, Q = _transition(white, np.ones(3), xi, np.zeros(5), T)
    assert after[w] == xi[w] and after[1] == 0.0 and Q[w, w] == 0.0 and Q[1, 1] > 0.0
    with pytest.raises(ValueError, match="track_velocity_white_share must be in"):
        EkfSettings(vehicle=VEHICLE, sample_rate_hz=FS, track_velocity_white_share=1.0)
    with pytest.raises(ValueError, match="track_velocity_model must be one of"):
        EkfSettings(vehicle=VEHICLE, sample_rate_hz=FS, track_velocity_model="pink")


def test_the_gauss_markov_track_velocity_removes_the_bias_of_the_white_one():
    """On noise-free data at 110 m/s (0.37 m of track per sample, a third of the 3 m
    wavelength's correlation length) the track as white noise biases λ̂ up by about 2 %, the
    Gauss–Markov state alone leaves a fraction of a percent, and the default's white share
    (0.2 of the PSD) a part of the white model's bias (measured on seed 11, the mean signed
    error over the last 15 s of a 60 s drift: +2.2 %, +0.09 %, +0.75 %)."""
    from railsim.params import SensorNoise
    from replay.engine import Replayer, ReplaySettings, streams_of_run

    vehicle = dataclasses.replace(VEHICLE, speed_m_s=110.0)
    s = RunSettings(
        model=1, variation="B", duration_s=60.0, seed=11, vehicle=vehicle,
        noise=SensorNoise.none(),
    )  # fmt: skip
    result = simulate(s, OracleLqr())
    streams = streams_of_run(result)
    tail = result.t_s >= 45.0
    bias = {}
    for label, name, options in (
        ("white", "ekf-white-track", {}),
        ("state alone", "ekf", {"track_velocity_white_share": 0.0}),
        ("default", "ekf", {}),
    ):
        settings = ReplaySettings(
            estimators=(name,), vehicle=vehicle, sensor_noise=s.noise,
            estimator_options={name: options},
        )  # fmt: skip
        table, _ = Replayer(settings, streams.wheelsets, streams.sample_rate_hz).feed(streams)
        lam = table["conicity_hat"].to_numpy()
        bias[label] = 100.0 * np.mean(lam[tail] / result.truth[tail, 0, 2] - 1.0)
    assert bias["white"] > 1.0, bias
    assert abs(bias["state alone"]) < 0.3, bias
    assert 0.0 < bias["default"] < 0.5 * bias["white"], bias
