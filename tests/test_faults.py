"""Sensor and actuator faults: specs, settings round trip, both simulator loops, the log, and
the estimators fed faulty signals."""

import dataclasses
import json
import math

import numpy as np
import pytest

from railsim import faults as F
from railsim.controllers import make_controller
from railsim.models import MODEL1_STABILISABLE, MODEL2_STABILISABLE, WHEELSET_OFFSET
from railsim.params import RunSettings, SensorNoise
from railsim.run import record_run, settings_dict, settings_from_dict
from railsim.simulate import simulate

FS = 300.0


def k_of(t_s: float) -> int:
    return math.ceil(t_s * FS - 1e-9)


def test_the_documented_specs_parse_to_the_faults():
    assert F.parse_spec("dropout:front.yaw_rate:start=10,end=12") == F.Dropout(
        "front.yaw_rate", 10.0, 12.0
    )
    assert F.parse_spec("spike:front.yaw_rate:rate=5,size=0.5") == F.Spikes(
        "front.yaw_rate", 5.0, 0.5
    )
    assert F.parse_spec("stuck:front.lateral_displacement:start=20,end=25") == F.Stuck(
        "front.lateral_displacement", 20.0, 25.0
    )
    assert F.parse_spec("bias:rear.yaw_angle:start=30,value=1e-3") == F.Bias(
        "rear.yaw_angle", 1e-3, 30.0
    )
    assert F.parse_spec("saturation:torque:limit=3000") == F.TorqueSaturation("torque", 3000.0)


@pytest.mark.parametrize(
    "fault",
    [
        F.Dropout("body.yaw_angle", 1.5, 4.0),
        F.Spikes("rear.lateral_velocity", 2.5, 1e-3, start_s=0.25, end_s=7.0),
        F.Stuck("front.yaw_rate", 0.0, 3.0),
        F.Bias("front.lateral_displacement", -2e-3, 4.0, 9.0),
        F.TorqueSaturation("rear.torque", 1.5e4, 2.0),
    ],
)
def test_spec_and_dict_forms_round_trip(fault):
    assert F.parse_spec(F.to_spec(fault)) == fault
    assert F.from_dict(json.loads(json.dumps(F.to_dict(fault)))) == fault


@pytest.mark.parametrize(
    "spec,match",
    [
        ("dropout", "KIND:CHANNEL"),
        ("glitch:front.yaw_rate:start=1", "unknown kind 'glitch'"),
        ("dropout:front.roll:start=1", "got 'front.roll'"),
        ("dropout:front.yaw_rate:begin=1", "unknown key 'begin'"),
        ("dropout:front.yaw_rate:start", "'start' is not KEY=VALUE"),
        ("dropout:front.yaw_rate:start=soon", "start='soon' is not a number"),
        ("dropout:front.yaw_rate:start=1,start=2", "key 'start' given twice"),
        ("dropout:front.yaw_rate:start=5,end=2", r"end_s \(2.0\) must be after start_s"),
        ("spike:front.yaw_rate:rate=5", "spike needs size="),
        ("spike:front.yaw_rate:rate=0,size=1", "rate_hz must be a positive"),
        ("bias:front.yaw_angle:value=nan", "value must be a finite number, got nan"),
        ("saturation:front.yaw_rate:limit=10", "channel must be 'torque'"),
        ("saturation:torque:limit=-3", "limit_N_m must be a positive finite number, got -3.0"),
        ("stuck:front.yaw_rate:start=-1", "start_s must be a finite number >= 0"),
    ],
)
def test_a_bad_spec_is_refused_naming_what_is_wrong(spec, match):
    with pytest.raises(ValueError, match=match):
        F.parse_spec(spec)


def test_run_settings_refuse_faults_the_run_cannot_have():
    with pytest.raises(ValueError, match="Model 1 has no rear"):
        RunSettings(model=1, faults=(F.Bias("rear.yaw_angle", 1e-3),))
    with pytest.raises(ValueError, match="Model 1 has no body"):
        RunSettings(model=1, faults=(F.Dropout("body.yaw_rate"),))
    with pytest.raises(ValueError, match="starts at 50 s, after the run ends"):
        RunSettings(duration_s=20.0, faults=(F.Dropout("front.yaw_rate", 50.0),))
    with pytest.raises(ValueError, match="must be a tuple of faults"):
        RunSettings(faults=[F.Dropout("front.yaw_rate")])
    RunSettings(model=2, faults=(F.Bias("rear.yaw_angle", 1e-3), F.Dropout("body.yaw_rate")))


def test_settings_with_faults_round_trip_through_the_log_config():
    s = RunSettings(
        model=2,
        duration_s=5.0,
        faults=(
            F.Dropout("front.yaw_rate", 1.0, 1.2),
            F.Spikes("body.yaw_rate", 3.0, 0.01),
            F.TorqueSaturation("torque", 2e4),
        ),
    )
    back = settings_from_dict(json.loads(json.dumps(settings_dict(s))))
    assert back == s
    assert settings_from_dict(json.loads(json.dumps(settings_dict(RunSettings())))).faults == ()


#: Every fault kind, at times where the plant survives them (the dropouts are short).
MIXED = (
    F.Dropout("front.yaw_rate", 1.0, 1.1),
    F.Spikes("front.lateral_displacement", 20.0, 1e-3),
    F.Stuck("front.yaw_angle", 2.0, 2.5),
    F.Bias("front.lateral_velocity", 1e-3, 3.0),
    F.TorqueSaturation("torque", 1.8e4, 0.5, 6.0),
)


@pytest.mark.usefixtures("compiled_loop")
@pytest.mark.parametrize("predict", [True, False], ids=["predicted", "held"])
@pytest.mark.parametrize("model", [1, 2])
def test_compiled_loop_equals_python_loop_with_faults(model, predict):
    s = RunSettings(model=model, variation="A", duration_s=8.0, seed=3, faults=MIXED)
    c_fast = make_controller("oracle", predict_missing=predict)
    c_ref = make_controller("oracle", predict_missing=predict)
    fast = simulate(s, c_fast, fast=True)
    ref = simulate(s, c_ref, fast=False)
    dropout = k_of(1.1) - k_of(1.0)
    if predict:
        # the dropped ψ̇ is predicted from the design plant: every command is finite
        assert c_fast.predicted == c_ref.predicted == dropout
        assert fast.held_commands.max() == 0
    else:
        # the NaN reading makes the command NaN: the actuator holds the last torque
        assert c_fast.predicted == c_ref.predicted == 0
        assert fast.held_commands.min() == dropout
    # torques clipped
    assert fast.fault_samples[-1] > 0
    np.testing.assert_array_equal(fast.fault_samples, ref.fault_samples)
    np.testing.assert_array_equal(fast.held_commands, ref.held_commands)
    for a, b in (
        (fast.x, ref.x),
        (fast.u, ref.u),
        (fast.z, ref.z),
        (fast.u_command, ref.u_command),
    ):
        scale = np.nanmax(np.abs(b))
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * scale, equal_nan=True)
    assert [(e.t_s, e.kind, e.message) for e in fast.events if e.kind != "redesign"] == [
        (e.t_s, e.kind, e.message) for e in ref.events if e.kind != "redesign"
    ]


def test_a_fault_changes_neither_the_track_nor_the_noise():
    base = RunSettings(model=2, duration_s=6.0, seed=5)
    faulty = RunSettings(
        model=2, duration_s=6.0, seed=5, faults=(F.Spikes("front.yaw_rate", 10.0, 0.2, 3.0),)
    )
    a = simulate(base, make_controller("oracle"))
    b = simulate(faulty, make_controller("oracle"))
    for ws in base.wheelsets:
        np.testing.assert_array_equal(a.track_displacement(ws), b.track_displacement(ws))
    k0 = k_of(3.0)
    np.testing.assert_array_equal(a.x[:k0], b.x[:k0])
    np.testing.assert_array_equal(a.z[:k0], b.z[:k0])
    # after the fault starts, the other channels carry the same noise: z − x is unchanged
    stab = np.arange(a.z.shape[1])
    others = stab != WHEELSET_OFFSET["front"] + 2
    np.testing.assert_allclose(
        (b.z - b.x[:, stab])[:, others], (a.z - a.x[:, stab])[:, others], rtol=0, atol=1e-12
    )


def reading_error(r, channel: str) -> np.ndarray:
    """z − x of one channel (the fault's effect when the run has no sensor noise)."""
    part, signal = channel.split(".")
    i = WHEELSET_OFFSET[part] + F.SIGNALS.index(signal)
    return r.z[:, i] - r.x[:, i], r.z[:, i], r.x[:, i]


def quiet(**kw) -> RunSettings:
    return RunSettings(model=1, duration_s=20.0, seed=2, noise=SensorNoise.none(), **kw)


def test_dropout_delivers_nan_and_the_actuator_holds_the_last_torque():
    r = simulate(
        quiet(faults=(F.Dropout("front.yaw_rate", 4.0, 4.2),)),
        make_controller("oracle", predict_missing=False),
    )
    err, z, _ = reading_error(r, "front.yaw_rate")
    k0, k1 = k_of(4.0), k_of(4.2)
    assert np.isnan(z[k0:k1]).all() and np.isfinite(np.delete(z, np.s_[k0:k1])).all()
    assert np.isnan(r.u_command[k0:k1]).all()
    np.testing.assert_array_equal(r.u[k0:k1], np.repeat(r.u[k0 - 1 : k0], k1 - k0, axis=0))
    np.testing.assert_array_equal(r.fault_samples, [k1 - k0])
    np.testing.assert_array_equal(r.held_commands, [k1 - k0])
    kinds = [(e.kind, e.extra.get("phase"), round(e.t_s * FS)) for e in r.events]
    assert ("fault", "start", k0) in kinds and ("fault", "end", k1) in kinds
    assert ("actuator", "start", k0) in kinds and ("actuator", "end", k1) in kinds


@pytest.mark.parametrize("model", [1, 2])
def test_a_missing_reading_is_predicted_from_the_design_plant(model):
    """During a dropout the command follows the one from the true state closely (the one-step
    prediction uses the other channels at every sample), and the plant stays bounded."""
    s = RunSettings(
        model=model, duration_s=6.0, seed=2, faults=(F.Dropout("front.yaw_rate", 2.0, 4.0),)
    )
    c = make_controller("oracle")
    r = simulate(s, c)
    k0, k1 = k_of(2.0), k_of(4.0)
    assert c.predicted == k1 - k0 and r.held_commands.max() == 0
    K = c.guard.K
    stab = np.array(MODEL1_STABILISABLE if model == 1 else MODEL2_STABILISABLE)
    ideal = -(r.x[:, stab] @ K.T)  # the command from the true (noise-free) state
    err = np.abs(r.u_command[k0:k1] - ideal[k0:k1]).max()
    # compare with what the sensor noise alone does outside the dropout
    noise_err = np.abs(r.u_command[:k0] - ideal[:k0]).max()
    assert err < 3 * noise_err
    # bounded: the states stay as large as they are without the fault
    clean = simulate(dataclasses.replace(s, faults=()), make_controller("oracle"))
    assert np.abs(r.x).max() < 1.5 * np.abs(clean.x).max()


def test_spikes_are_of_the_given_size_rate_and_seed():
    spikes = F.Spikes("front.yaw_rate", 5.0, 0.5, start_s=2.0)
    r = simulate(quiet(faults=(spikes,)), make_controller("oracle"))
    err, _, x = reading_error(r, "front.yaw_rate")
    hit = np.abs(err) > 0.25
    np.testing.assert_allclose(np.abs(err[hit]), 0.5, rtol=0, atol=1e-12)
    assert np.abs(err[~hit]).max() <= 1e-15 * max(1.0, np.abs(x).max())
    assert not hit[: k_of(2.0)].any()
    n = int(hit.sum())
    assert n == r.fault_samples[0]
    # Bernoulli(5/300) over 5400 samples: mean 90, sd 9.4
    assert 50 < n < 130
    assert 0.3 < np.mean(err[hit] > 0) < 0.7
    again = simulate(quiet(faults=(spikes,)), make_controller("oracle"))
    np.testing.assert_array_equal(r.z, again.z)
    other = simulate(
        RunSettings(model=1, duration_s=20.0, seed=3, noise=SensorNoise.none(), faults=(spikes,)),
        make_controller("oracle"),
    )
    assert not np.array_equal(hit, np.abs(reading_error(other, "front.yaw_rate")[0]) > 0.25)


def test_stuck_repeats_the_value_of_its_first_sample():
    r = simulate(
        quiet(faults=(F.Stuck("front.lateral_displacement", 5.0, 7.0),)), make_controller("oracle")
    )
    _, z, x = reading_error(r, "front.lateral_displacement")
    k0, k1 = k_of(5.0), k_of(7.0)
    assert np.all(z[k0:k1] == x[k0])
    assert np.ptp(x[k0:k1]) > 1e-4  # the true displacement kept moving
    np.testing.assert_array_equal(z[k1:], x[k1:])
    assert r.fault_samples[0] == k1 - k0 - 1


def test_bias_adds_its_value_from_its_start():
    r = simulate(quiet(faults=(F.Bias("front.yaw_angle", 1e-3, 12.0),)), make_controller("oracle"))
    err, _, _ = reading_error(r, "front.yaw_angle")
    k0 = k_of(12.0)
    np.testing.assert_allclose(err[k0:], 1e-3, rtol=1e-9)
    assert np.all(err[:k0] == 0.0)
    assert r.fault_samples[0] == r.settings.n_samples - k0


def test_saturation_clips_the_applied_torque_and_keeps_the_command():
    s = quiet(faults=(F.TorqueSaturation("torque", 3.0e3, 3.0, 3.5),))
    r = simulate(s, make_controller("oracle"))
    k0, k1 = k_of(3.0), k_of(3.5)
    np.testing.assert_array_equal(r.u[k0:k1], np.clip(r.u_command[k0:k1], -3e3, 3e3))
    np.testing.assert_array_equal(
        np.delete(r.u, np.s_[k0:k1]), np.delete(r.u_command, np.s_[k0:k1])
    )
    clipped = int((np.abs(r.u_command[k0:k1]) > 3e3).sum())
    assert clipped > 0 and r.fault_samples[0] == clipped


def test_a_recorded_run_logs_the_faults_and_the_commanded_torque(tmp_path):
    from railsim.recording import read_attachments, read_events, read_log

    s = RunSettings(
        model=1,
        duration_s=4.0,
        faults=(F.Dropout("front.yaw_rate", 1.0, 1.1), F.TorqueSaturation("torque", 1.5e4)),
    )
    out = tmp_path / "run.mcap"
    r = record_run(s, make_controller("oracle"), out, controller_name="oracle")
    config = json.loads(read_attachments(out)["config.json"])
    assert settings_from_dict(config["settings"]) == s
    faults_logged = [e for e in read_events(out) if e["kind"] == "fault"]
    assert [(e["spec"], e["phase"], e["t_ns"]) for e in faults_logged] == [
        ("saturation:torque:limit=15000", "start", 0),
        ("dropout:front.yaw_rate:start=1,end=1.1", "start", 1_000_000_000),
        ("dropout:front.yaw_rate:start=1,end=1.1", "end", 1_100_000_000),
        ("saturation:torque:limit=15000", "end", int(r.t_ns[-1])),
    ]
    assert faults_logged[2]["samples"] == 30
    log = read_log(out, topics=["/front/yaw_rate", "/front/torque", "/front/torque_command"])
    np.testing.assert_array_equal(log["/front/yaw_rate"].columns["yaw_rate_rad_s"], r.z[:, 2])
    np.testing.assert_array_equal(log["/front/torque"].columns["torque_N_m"], r.u[:, 0])
    np.testing.assert_array_equal(
        log["/front/torque_command"].columns["commanded_torque_N_m"], r.u_command[:, 0]
    )
    assert np.isnan(log["/front/yaw_rate"].columns["yaw_rate_rad_s"][300:330]).all()


def estimator_arrays(est) -> tuple[np.ndarray, ...]:
    """θ and P of an estimator of any built-in kind."""
    if hasattr(est, "theta_yaw"):
        return est.theta_yaw, est.theta_lateral, est.yaw_state.P, est.lateral_state.P
    if hasattr(est, "x"):
        state = est.get_state()
        return state["x"], state["P"]
    return est.theta, est.P


@pytest.fixture(scope="module")
def faulty_signals():
    """An oracle run (Model 1, 14 s) with every sensor fault in turn, as the log holds it."""
    s = RunSettings(
        model=1,
        duration_s=14.0,
        seed=4,
        faults=(
            F.Dropout("front.yaw_rate", 3.0, 3.1),
            F.Dropout("front.lateral_displacement", 4.0, 4.1),
            F.Spikes("front.yaw_rate", 10.0, 0.5, 5.0, 7.0),
            F.Spikes("front.lateral_displacement", 10.0, 1e-3, 7.0, 9.0),
            F.Stuck("front.yaw_rate", 9.0, 10.0),
            F.Stuck("front.lateral_velocity", 10.0, 11.0),
            F.Bias("front.yaw_angle", 1e-3, 11.0),
        ),
    )
    r = simulate(s, make_controller("oracle"))
    assert np.abs(r.state("front")[:, 1]).max() < 0.01  # the plant survived them
    return r


@pytest.mark.parametrize("name", ["lse", "lae", "lae-vff", "structured-vff-fast", "ekf"])
def test_estimators_fed_faulty_signals_keep_finite_theta_and_P(faulty_signals, name):
    from estimators import create
    from estimators.lanes import wheelset_sample

    r = faulty_signals
    est = create(name, vehicle=r.settings.vehicle, sample_rate_hz=FS)
    for k in range(r.settings.n_samples):
        est.update(wheelset_sample(float(r.t_s[k]), r.z[k], 0, float(r.u[k, 0])))
        if k % 150 == 149:
            assert all(np.isfinite(a).all() for a in estimator_arrays(est)), (name, k)
    assert all(np.isfinite(a).all() for a in estimator_arrays(est))
    assert np.isfinite(est.estimate[:4]).all()
    # a dropped yaw-rate sample spoils every regression window that holds it
    if name != "ekf":
        assert est.skipped >= k_of(3.1) - k_of(3.0)


def test_cli_simulate_takes_repeatable_faults(tmp_path, capsys):
    from railsim.cli import main
    from railsim.recording import read_attachments

    out = tmp_path / "run.mcap"
    argv = ["simulate", "--duration", "3", "--out", str(out), "--quiet"]
    faults = ["--fault", "dropout:front.yaw_rate:start=1,end=1.2"]
    faults += ["--fault", "saturation:torque:limit=2e4"]
    assert main(argv + faults) == 0
    config = json.loads(read_attachments(out)["config.json"])
    assert settings_from_dict(config["settings"]).faults == (
        F.Dropout("front.yaw_rate", 1.0, 1.2),
        F.TorqueSaturation("torque", 2e4),
    )


@pytest.mark.parametrize(
    "spec,message",
    [
        ("dropout:front.yaw_rate:start=1,end=x", "end='x' is not a number"),
        ("spike:front.yaw_rate:rate=5", "spike needs size="),
        ("bias:rear.yaw_angle:value=1e-3", "Model 1 has no rear"),
        ("stuck:front.yaw_rate:start=9,end=10", "starts at 9 s, after the run ends"),
    ],
)
def test_cli_refuses_a_bad_fault_in_one_line(tmp_path, capsys, spec, message):
    from railsim.cli import main

    out = tmp_path / "run.mcap"
    code = main(["simulate", "--duration", "3", "--out", str(out), "--quiet", "--fault", spec])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("error: ") and message in err
    assert not out.exists()
