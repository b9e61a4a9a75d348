"""Controller safety: the self-tuning LQR under adversarial estimates, and a long run.

A fake estimator variant, registered like any user variant, hands the self-tuning LQR a
scripted cycle of estimates (NaN, negative, zero, huge, infinite, out of the plausible range,
valid ones that alternate, and plausible ones whose sampled closed loop is unstable); the gain
that reaches the actuator must only ever change to a gain designed, independently here, from
an estimate that passes every check.
"""

import math

import numpy as np
import pytest

from estimators import registry
from estimators.base import ContactEstimate
from estimators.lanes import GainScheduler
from estimators.selftuning import SelfTuningLqr
from railsim.control import GainGuard, GuardSettings, LqrWeights, design_lqr
from railsim.models import build_model
from railsim.params import ContactParams, RunSettings, VehicleParams
from railsim.simulate import simulate

NAN, INF = math.nan, math.inf
#: (f11, f22, λ, valid) cycled by the fake estimator, one per sample, and the outcome each
#: must get from the guard: a refusal reason, "not valid" (the scheduler's) or "ok".
SCRIPT = (
    ((6.0e6, 6.0e6, 0.20, True), "ok"),
    ((NAN, 7.5e6, 0.275, True), "non-physical estimate"),
    ((7.5e6, 7.5e6, NAN, True), "non-physical estimate"),
    ((-7.5e6, 7.5e6, 0.275, True), "non-physical estimate"),
    ((7.5e6, 7.5e6, 0.0, True), "non-physical estimate"),
    ((0.0, 0.0, 0.275, True), "non-physical estimate"),
    ((INF, 7.5e6, 0.275, True), "non-physical estimate"),
    ((8.0e6, 8.0e6, 0.25, True), "ok"),
    ((1.0e30, 1.0e30, 0.275, True), "implausible f11"),
    ((7.5e6, 3.0e7, 0.275, True), "implausible f22"),
    ((7.5e6, 7.5e6, 2.0, True), "implausible conicity"),
    ((1.0e6, 7.5e6, 0.275, True), "implausible f11"),
    ((7.5e6, 7.5e6, 0.005, True), "implausible conicity"),
    ((7.0e6, 7.0e6, 0.25, False), "not valid"),
    ((6.0e6, 6.0e6, 0.20, True), "ok"),
    # plausible, but the sampled loop of the design plant is unstable at fs = 50 Hz
    ((7.5e6, 7.5e6, 1.0, True), "unstable sampled loop"),
    ((2.5e6, 2.5e6, 0.275, True), "unstable sampled loop"),
    ((8.0e6, 8.0e6, 0.25, True), "ok"),
)
FS = 50.0


class ScriptedEstimator:
    """Returns the next estimate of :data:`SCRIPT` at every update, whatever the sample."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self._k = 0
        self._estimate = ContactEstimate(7.5e6, 7.5e6, 7.5e6, 0.275, False)

    def update(self, sample) -> ContactEstimate:
        (f11, f22, lam, valid), _ = SCRIPT[self._k % len(SCRIPT)]
        self._k += 1
        self._estimate = ContactEstimate(f11, f22, 0.5 * (f11 + f22), lam, valid)
        return self._estimate

    @property
    def estimate(self) -> ContactEstimate:
        return self._estimate

    def get_state(self) -> dict:
        return {"k": self._k}

    def set_state(self, state: dict) -> None:
        self._k = int(state["k"])


def scripted(*, vehicle, sample_rate_hz, **overrides):
    return ScriptedEstimator()


@pytest.fixture
def adversarial():
    registry.register("test-adversarial", scripted)
    yield "test-adversarial"
    registry.unregister("test-adversarial")


def independent_design(model: int, values, settings: RunSettings):
    """The LQR designed here, without the guard, from one (f11, f22, λ) per wheelset."""
    plant = build_model(model, settings.vehicle, tuple(ContactParams(*v) for v in values))
    return design_lqr(plant, model, LqrWeights.paper(model), settings.sample_period_s)


@pytest.mark.parametrize("model", [1, 2])
def test_the_unstable_script_entries_are_unstable_and_the_ok_ones_stable(model):
    """The premise of the adversarial run, checked without the guard."""
    s = RunSettings(model=model, sample_rate_hz=FS, internal_rate_hz=10 * FS)
    n_ws = len(s.wheelsets)
    for (f11, f22, lam, _), outcome in SCRIPT:
        if outcome in ("ok", "unstable sampled loop"):
            rho = independent_design(model, [(f11, f22, lam)] * n_ws, s).sampled_spectral_radius
            assert (rho >= 0.999) == (outcome == "unstable sampled loop"), (f11, lam, rho)


@pytest.mark.parametrize("model", [1, 2])
def test_only_gains_that_passed_the_guard_reach_the_actuator(adversarial, model):
    s = RunSettings(model=model, duration_s=6.0, seed=1, sample_rate_hz=FS, internal_rate_hz=500.0)
    c = SelfTuningLqr(estimator=adversarial, redesign_hz=FS)  # a proposal at every sample
    r = simulate(s, c)
    gains = r.records["/controller/gain"]
    front = r.records["/front/estimate"]
    n = s.n_samples
    outcomes = [SCRIPT[k % len(SCRIPT)][1] for k in range(n)]
    K0 = independent_design(model, [(7.5e6, 7.5e6, 0.275)] * len(s.wheelsets), s).K
    np.testing.assert_allclose(gains[0], K0.ravel(), rtol=1e-9)
    for k in range(n - 1):
        changed = not np.array_equal(gains[k + 1], gains[k])
        if outcomes[k] != "ok":
            assert not changed, (k, outcomes[k])
            continue
        # the estimate proposed at k passed: the gain from k + 1 on is its design
        f11, f22, _, lam, valid = front[k]
        assert valid == 1.0
        design = independent_design(model, [(f11, f22, lam)] * len(s.wheelsets), s)
        assert design.sampled_spectral_radius < 0.999
        # the guard's design is warm-started (Newton–Kleinman), this one scipy's CARE: they
        # agree to 1e-9 relative to the largest gain (scipy's smallest entries are accurate
        # only to about 1e-6 of themselves)
        K = design.K.ravel()
        assert np.max(np.abs(gains[k + 1] - K)) <= 1e-9 * np.max(np.abs(K)), k
    assert np.isfinite(gains).all()
    # the counts match the script, reason by reason (the last sample's proposal included)
    expected: dict[str, int] = {}
    for outcome in outcomes:
        expected[outcome] = expected.get(outcome, 0) + 1
    assert c.guard.accepted == expected.pop("ok") + 1  # + the initial design
    assert c.scheduler.not_ready == expected.pop("not valid")
    assert c.guard.refusals == expected
    # every refusal is an event; a not-valid estimate only the first time
    guard_events = [e for e in r.events if e.kind == "guard"]
    assert len(guard_events) == c.guard.refused + 1
    assert sum(e.kind == "redesign" for e in r.events) == c.guard.accepted
    for reason, count in c.guard.refusals.items():
        assert sum(reason in e.message for e in guard_events) == count


def test_a_configured_plausible_range_refuses_what_the_default_accepts():
    vehicle, T = VehicleParams(), 1 / 300
    narrow = GainGuard(
        model=1,
        vehicle=vehicle,
        sample_period_s=T,
        weights=LqrWeights.paper(1),
        settings=GuardSettings(f_range_N=(6.0e6, 9.0e6), conicity_range=(0.1, 0.4)),
    )
    default = GainGuard(model=1, vehicle=vehicle, sample_period_s=T, weights=LqrWeights.paper(1))
    sched_narrow, sched_default = GainScheduler(narrow, 1), GainScheduler(default, 1)
    for estimate, narrow_reason in (
        (ContactEstimate(5.0e6, 5.0e6, 5.0e6, 0.275, True), "implausible f11"),
        (ContactEstimate(7.5e6, 9.5e6, 8.5e6, 0.275, True), "implausible f22"),
        (ContactEstimate(7.5e6, 7.5e6, 7.5e6, 0.45, True), "implausible conicity"),
    ):
        assert sched_default.after_sample([estimate]) == (True, "ok")
        assert sched_narrow.after_sample([estimate]) == (False, narrow_reason)
    assert narrow.design is None and narrow.refused == 3
    assert sched_narrow.after_sample([ContactEstimate(7.5e6, 7.5e6, 7.5e6, 0.275, True)]) == (
        True,
        "ok",
    )


def test_a_two_minute_self_tuning_run_stays_finite():
    """The short version of the one-hour run of docs/reliability.md."""
    s = RunSettings(model=1, variation="A", duration_s=120.0, seed=7)
    c = SelfTuningLqr(estimator="structured-vff-fast")
    r = simulate(s, c)
    assert np.isfinite(r.x).all() and np.isfinite(r.u).all()
    assert all(np.isfinite(v).all() for v in r.records.values())
    est = c.bank.estimators["front"]
    for a in (est.theta_yaw, est.theta_lateral, est.yaw_state.P, est.lateral_state.P):
        assert np.isfinite(a).all()
    assert est.skipped == 0
    assert c.guard.accepted > 100  # it did follow the estimates
    assert np.abs(r.state("front")[:, 1]).max() < 0.01
    assert np.abs(r.state("front")[:, 3]).max() < 0.01
