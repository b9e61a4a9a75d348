"""The closed-loop simulation: exactness, determinism, the compiled path, stability."""

import control
import numpy as np
import pytest

from railsim.controllers import make_controller
from railsim.models import build_model
from railsim.params import ContactParams, RunSettings, SensorNoise, TrackSettings
from railsim.simulate import contact_schedule, simulate


def short(**kw) -> RunSettings:
    base = dict(duration_s=4.0, seed=3)
    base.update(kw)
    return RunSettings(**base)


@pytest.mark.parametrize("model,track", [(1, "straight"), (2, "straight"), (2, "curved")])
def test_sampled_states_match_an_independent_zoh_simulation(model, track):
    """Replay the recorded inputs, segment by segment, through python-control's ZOH c2d."""
    from railsim import track as trk

    s = short(model=model, track=track, variation="A", duration_s=3.0)
    r = simulate(s, make_controller("nominal"))
    starts, values = contact_schedule(s)
    h, M, N = 1 / s.internal_rate_hz, s.oversample, s.n_samples
    delays = (0.0, s.vehicle.rear_delay_s)[: len(s.wheelsets)]
    irr = trk.irregularity(
        s.track_settings,
        s.vehicle.speed_m_s,
        N / s.sample_rate_hz,
        s.internal_rate_hz,
        delays,
        np.random.default_rng(s.seed),
    )
    t_int = np.arange(N * M) * h
    cols = [np.repeat(r.u, M, axis=0), irr.velocity_m_s[:, : N * M].T]
    if model == 2:
        prof = [
            trk.curve_profile(s.curve, s.vehicle.speed_m_s, t_int, d)
            if track == "curved"
            else trk.straight_profile(t_int)
            for d in delays
        ]
        cols.append(np.column_stack([prof[0][0], prof[1][0], prof[0][1], prof[1][1]]))
    U = np.hstack(cols)
    scale = np.abs(r.x).max(axis=0) + 1e-30
    ends = list(starts[1:]) + [N]
    for s0, s1, vals in zip(starts, ends, values, strict=True):
        plant = build_model(model, s.vehicle, tuple(ContactParams(*map(float, v)) for v in vals))
        sysd = control.c2d(plant.statespace(), h, method="zoh")
        # one sample ahead from every recorded state, stepping the internal grid one by one
        # (the open loop is unstable: a long open-loop replay would amplify rounding)
        k = np.arange(s0, min(s1, N - 1))
        x = r.x[k].copy()
        for j in range(M):
            x = x @ sysd.A.T + U[k * M + j] @ sysd.B.T
        np.testing.assert_allclose(r.x[k + 1] / scale, x / scale, atol=1e-10)


def test_track_state_integrates_the_irregularity_exactly():
    s = short(model=2)
    r = simulate(s, make_controller("oracle"))
    from railsim import track as trk

    irr = trk.irregularity(
        s.track_settings,
        s.vehicle.speed_m_s,
        s.n_samples / s.sample_rate_hz,
        s.internal_rate_hz,
        (0.0, s.vehicle.rear_delay_s),
        np.random.default_rng(s.seed),
    )
    for i, ws in enumerate(s.wheelsets):
        np.testing.assert_allclose(
            r.track_displacement(ws),
            irr.displacement_m[i, :: s.oversample][: s.n_samples],
            rtol=0,
            atol=1e-12,
        )


def test_same_seed_same_run_and_different_seed_different_run():
    a = simulate(short(model=2, variation="B"), make_controller("oracle"))
    b = simulate(short(model=2, variation="B"), make_controller("oracle"))
    c = simulate(short(model=2, variation="B", seed=4), make_controller("oracle"))
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.z, b.z)
    assert not np.array_equal(a.x, c.x)


@pytest.mark.usefixtures("compiled_loop")
@pytest.mark.parametrize("model,variation", [(1, "A"), (1, "B"), (2, "A"), (2, "B")])
def test_compiled_loop_equals_python_loop(model, variation):
    s = short(model=model, variation=variation, duration_s=8.0)
    fast = simulate(s, make_controller("oracle"), fast=True)
    ref = simulate(s, make_controller("oracle"), fast=False)
    np.testing.assert_allclose(fast.x, ref.x, rtol=1e-12, atol=1e-12 * np.abs(ref.x).max())
    np.testing.assert_allclose(fast.u, ref.u, rtol=1e-12, atol=1e-12 * np.abs(ref.u).max())


@pytest.mark.usefixtures("compiled_loop")
@pytest.mark.parametrize("model", [1, 2])
def test_kernels_as_python_give_the_compiled_bits(model):
    """The fixed-gain loop run as plain Python (what a short run does before numba is loaded,
    ``railsim.jit``) against the compiled loop: the same bits, faults included."""
    from railsim import faults as F
    from railsim.jit import as_python

    s = RunSettings(
        model=model,
        variation="A",
        duration_s=3.0,
        seed=5,
        faults=(
            F.Dropout("front.yaw_rate", 1.0, 1.1),
            F.Spikes("front.lateral_displacement", 20.0, 1e-3),
            F.Stuck("front.yaw_angle", 2.0, 2.5),
            F.TorqueSaturation("torque", 1.8e4, 0.5, 2.5),
        ),
    )
    compiled = simulate(s, make_controller("oracle"))
    with as_python():
        python = simulate(s, make_controller("oracle"))
    for name in ("x", "z", "u", "u_command", "fault_samples", "held_commands"):
        np.testing.assert_array_equal(getattr(python, name), getattr(compiled, name))
    assert [e.message for e in python.events] == [e.message for e in compiled.events]


def test_no_noise_no_track_stays_at_rest():
    s = short(noise=SensorNoise.none(), track_settings=TrackSettings(roughness_m=0.0))
    r = simulate(s, make_controller("oracle"))
    assert np.abs(r.x).max() == 0.0


@pytest.mark.parametrize("controller", ["oracle", "nominal"])
@pytest.mark.parametrize(
    "model,variation,track",
    [
        (1, "A", "straight"),
        (1, "B", "straight"),
        (2, "A", "straight"),
        (2, "A", "curved"),
    ],
)
def test_closed_loop_stays_bounded_over_the_variations(controller, model, variation, track):
    s = RunSettings(model=model, variation=variation, track=track, duration_s=40.0, seed=1)
    r = simulate(s, make_controller(controller))
    for ws in s.wheelsets:
        st = r.state(ws)
        # the open-loop wheelset would hunt with growing amplitude; closed loop stays at mm / mrad
        assert np.abs(st[:, 1]).max() < 0.05
        assert np.abs(st[:, 3]).max() < 0.05
        assert np.isfinite(r.u).all()


def test_rear_sees_the_parameter_step_later():
    s = short(model=2, duration_s=40.0)
    starts, values = contact_schedule(s)
    front_steps = starts[1:][np.diff(values[:, 0, 2]) != 0]
    rear_steps = starts[1:][np.diff(values[:, 1, 2]) != 0]
    lag = (rear_steps - front_steps) / s.sample_rate_hz
    assert np.all(np.abs(lag - s.vehicle.rear_delay_s) <= 1 / s.sample_rate_hz)


def test_the_controller_hooks_are_declared_protocols_and_a_plain_controller_runs():
    """The built-in controllers declare the hooks the simulator uses; a controller with only
    the Controller methods runs too (in the Python loop), giving the oracle's run when its
    law is the oracle's."""
    from railsim.controllers import (
        AppliedTorqueObserver,
        BlockGainController,
        FixedGainController,
        PredictingController,
        make_controller,
    )

    oracle = make_controller("oracle")
    tuned = make_controller("self-tuning", estimator="lae-vff")
    assert isinstance(oracle, FixedGainController) and isinstance(oracle, PredictingController)
    assert isinstance(tuned, BlockGainController) and isinstance(tuned, AppliedTorqueObserver)
    assert not isinstance(oracle, BlockGainController)

    class Plain:
        """The oracle's law behind the bare Controller protocol: no hook."""

        def __init__(self):
            self.inner = make_controller("oracle")
            self.channels = self.inner.channels

        def start(self, settings):
            self.inner.start(settings)

        def on_parameters(self, t_s, contacts):
            self.inner.on_parameters(t_s, contacts)

        def step(self, t_s, z, u_applied):
            return self.inner.step(t_s, z, u_applied)

        def record(self):
            return self.inner.record()

        def drain_events(self):
            return self.inner.drain_events()

    plain = Plain()
    assert not isinstance(plain, FixedGainController | BlockGainController)
    s = RunSettings(duration_s=3.0, seed=4)
    a, b = simulate(s, plain), simulate(s, make_controller("oracle"))
    np.testing.assert_allclose(a.x, b.x, rtol=1e-9, atol=1e-15)
