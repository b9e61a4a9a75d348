"""The self-tuning LQR: one estimator per wheelset, gains through railsim's guard."""

import numpy as np
import pytest

from estimators.base import ContactEstimate
from estimators.lanes import GainScheduler, redesign_every
from estimators.selftuning import SelfTuningLqr
from railsim.control import GainGuard, LqrWeights
from railsim.controllers import controller_names, make_controller
from railsim.params import RunSettings, VehicleParams
from railsim.simulate import simulate


def test_self_tuning_is_reachable_through_railsim_hook():
    assert "self-tuning" in controller_names()
    assert isinstance(make_controller("self-tuning", estimator="lse"), SelfTuningLqr)


def test_unknown_estimator_is_refused_by_name():
    with pytest.raises(ValueError, match="available: .*lae-vff"):
        make_controller("self-tuning", estimator="nope")


@pytest.mark.parametrize("model", [1, 2])
@pytest.mark.parametrize("variation", ["A", "B"])
# lae-vff identifies nothing in this loop (the initial gain stays); structured-vff-fast
# re-designs at every re-design sample
@pytest.mark.parametrize("estimator", ["lae-vff", "structured-vff-fast"])
def test_self_tuning_closed_loop_stays_stable(model, variation, estimator, monkeypatch):
    accepted = []  # the gain of every design the guard accepted, in order
    propose = GainGuard.propose

    def propose_and_keep(guard, values):
        outcome = propose(guard, values)
        if outcome.accepted:
            accepted.append(guard.K.ravel().copy())
        return outcome

    monkeypatch.setattr(GainGuard, "propose", propose_and_keep)
    s = RunSettings(model=model, variation=variation, duration_s=30.0, seed=2)
    c = make_controller("self-tuning", estimator=estimator)
    r = simulate(s, c)
    for ws in s.wheelsets:
        st = r.state(ws)
        assert np.abs(st[:, 1]).max() < 0.02  # y − y_t within 20 mm
        assert np.abs(st[:, 3]).max() < 0.02  # yaw within 20 mrad
        est = r.records[f"/{ws}/estimate"]
        assert est.shape == (s.n_samples, 5)
    # every gain that was used passed the guard: it is one of the accepted designs
    gains = r.records["/controller/gain"]
    assert gains.shape == (s.n_samples, c.guard.K.size)
    assert len(accepted) == c.guard.accepted >= 1
    designs = np.array(accepted)
    for used in np.unique(gains, axis=0):
        assert (designs == used).all(axis=1).any(), used


def test_a_non_physical_estimate_never_reaches_the_actuator():
    guard = GainGuard(
        model=1, vehicle=VehicleParams(), sample_period_s=1 / 300, weights=LqrWeights.paper(1)
    )
    assert guard.propose(((7.5e6, 7.5e6, 0.275),))[0]
    K0 = guard.K.copy()
    sched = GainScheduler(guard, redesign_every=2)
    bad = [ContactEstimate(-1e6, 7e6, 3e6, 0.2, True)]
    invalid = [ContactEstimate(7e6, 7e6, 7e6, 0.2, False)]
    assert sched.after_sample(bad) is None  # not a re-design sample
    assert sched.after_sample(bad) == (False, "non-physical estimate")
    sched.after_sample(invalid)
    assert sched.after_sample(invalid) == (False, "estimate not valid")
    np.testing.assert_array_equal(guard.K, K0)
    good = [ContactEstimate(6e6, 6e6, 6e6, 0.3, True)]
    sched.after_sample(good)
    assert sched.after_sample(good) == (True, "ok")
    assert not np.array_equal(guard.K, K0)


def test_redesign_rate():
    assert redesign_every(300.0, 10.0) == 30
    assert redesign_every(300.0, 300.0) == 1
    assert redesign_every(300.0, 1000.0) == 1
    with pytest.raises(ValueError, match="redesign_hz"):
        redesign_every(300.0, 0.0)


@pytest.mark.parametrize("estimator", ["structured-vff-fast", "ekf", "lae-vff"])
def test_protective_actions_of_the_estimators_are_logged_as_events(estimator):
    """Skipped samples, P resets and clamps, gated channels: each change is an ``estimator``
    event, and the events add up to the estimators' own counters at the last re-design."""
    from railsim import faults as F

    s = RunSettings(
        duration_s=6.0,
        seed=4,
        faults=(
            F.Dropout("front.yaw_rate", 1.0, 1.2),
            F.Spikes("front.lateral_displacement", 10.0, 1e-3, 2.0, 4.0),
        ),
    )
    c = make_controller("self-tuning", estimator=estimator)
    r = simulate(s, c)
    events = [e for e in r.events if e.kind == "estimator"]
    assert events and all(e.wheelset == "front" for e in events)
    totals: dict[str, int] = {}
    for e in events:
        for k, v in e.extra.items():
            totals[k] = totals.get(k, 0) + v
    last = {k: v for k, v in c._counters[0].items() if v}
    assert totals == last
    if estimator == "ekf":  # the spikes are gated out; the dropout leaves three channels
        assert totals.get("rejected", 0) >= 15  # of the 20 spikes
    else:  # the dropout spoils every regression window that holds it
        assert totals.get("skipped", 0) >= 60


def test_the_plausible_range_is_set_from_the_controller():
    """A conicity range that excludes the run's first λ (0.4) but holds the nominal one: the
    estimates of λ are refused by name, which they are not with the default range."""
    from railsim.control import GuardSettings

    s = RunSettings(duration_s=4.0, seed=4)
    narrow = make_controller(
        "self-tuning",
        estimator="structured-vff-fast",
        guard=GuardSettings(conicity_range=(0.01, 0.3)),
    )
    simulate(s, narrow)
    assert narrow.guard.refusals.get("implausible conicity", 0) > 10
    default = make_controller("self-tuning", estimator="structured-vff-fast")
    simulate(s, default)
    assert "implausible conicity" not in default.guard.refusals
    with pytest.raises(ValueError, match="implausible conicity"):
        simulate(s, make_controller("self-tuning", guard=GuardSettings(conicity_range=(0.5, 1))))


def test_stuck_channels_are_found_the_same_in_blocks_as_sample_by_sample():
    from estimators.lanes import StuckChannels

    rng = np.random.default_rng(0)
    z = rng.normal(size=(200, 3))
    z[20:40, 0] = z[19, 0]  # stuck for 21 samples
    z[50:53, 1] = z[49, 1]  # 4 repeats: not stuck at after=5
    z[100:, 2] = 7.0  # stuck to the end, across block edges
    z[150, 2] = np.nan  # a dropout ends the run
    one, blocks = StuckChannels(3, 5), StuckChannels(3, 5)
    a = np.vstack([one.mask(z[k : k + 1]) for k in range(200)])
    b = np.vstack([blocks.mask(z[k : k + 30]) for k in range(0, 200, 30)])
    np.testing.assert_array_equal(a, b)
    stuck = np.isnan(a) & ~np.isnan(z)
    assert np.flatnonzero(stuck[:, 0]).tolist() == list(range(23, 40))
    assert not stuck[:, 1].any()
    assert np.flatnonzero(stuck[:, 2]).tolist() == list(range(104, 150)) + list(range(155, 200))
    assert one.masked == blocks.masked == stuck.sum()


def test_a_stuck_sensor_is_kept_from_the_estimators():
    """ψ̇ stuck for 5 s (Model 1, seed 0): with the detector the structured estimator skips those
    readings, its f_wheel estimate at the end of the fault is still within 1.5 % of the truth and
    the plant stays bounded; without it the estimator takes the frozen readings and f_wheel is
    off by more than 10 % (whether the loop is then lost depends on the machine's arithmetic,
    so that is not asserted)."""
    from railsim import faults as F

    fault = (F.Stuck("front.yaw_rate", 20.0, 25.0),)
    s = RunSettings(duration_s=60.0, seed=0, faults=fault)
    kept = make_controller("self-tuning", estimator="structured-vff-fast")
    r = simulate(s, kept)
    assert kept.stuck.masked == round(5.0 * 300) - 4
    assert kept.bank.estimators["front"].skipped > 5.0 * 300
    assert np.abs(r.state("front")[:, 1]).max() < 0.01

    short = RunSettings(duration_s=25.0, seed=0, faults=fault)
    errors = {}
    for name, after in (("kept", 5), ("fooled", None)):
        c = make_controller("self-tuning", estimator="structured-vff-fast", stuck_after=after)
        r = simulate(short, c)
        f_true = r.truth[-1, 0, :2].mean()
        est = c.bank.estimators["front"]
        errors[name] = abs(est.estimate.f_wheel_hat_N / f_true - 1.0)
        if after is None:
            assert est.skipped == 0
    assert errors["kept"] < 0.015
    assert errors["fooled"] > 0.10


def test_the_optional_capabilities_are_declared_protocols():
    """The bank asks for identifiability and missing channels through declared protocols:
    the EKF has all three, the structured estimator two, the paper's LSE none of those."""
    from estimators import registry
    from estimators.base import (
        ChannelCheckedEstimator,
        CovarianceEstimator,
        DiagnosableEstimator,
    )
    from railsim.params import VehicleParams

    def make(name):
        return registry.create(name, vehicle=VehicleParams(), sample_rate_hz=300.0)

    ekf, structured = make("ekf"), make("structured-vff-fast")
    for capability in (DiagnosableEstimator, CovarianceEstimator, ChannelCheckedEstimator):
        assert isinstance(ekf, capability)
    assert isinstance(structured, DiagnosableEstimator | ChannelCheckedEstimator)
    assert not isinstance(structured, CovarianceEstimator)
    from estimators.base import WheelsetSample

    for k in range(600):  # ψ̇ and u only: the state channels it needs are missing
        structured.update(WheelsetSample(t_s=k / 300, yaw_rate_rad_s=1e-3, torque_N_m=10.0))
    assert "lateral_displacement" in " ".join(structured.missing_channels())
