"""The compiled estimator path (estimators/paper_lif_kernel.py) against its reference."""

from __future__ import annotations

import numpy as np
import pytest

from estimators import registry
from estimators.base import WheelsetSample
from estimators.paper_lif import LifEstimator, ReferenceLifEstimator
from railsim.controllers import OracleLqr
from railsim.params import RunSettings, VehicleParams
from railsim.simulate import simulate

VEHICLE = VehicleParams()


@pytest.fixture(scope="module")
def runs():
    """Closed-loop data of both models (oracle LQR: the estimators do not steer the run)."""
    out = {}
    for model in (1, 2):
        r = simulate(RunSettings(model=model, duration_s=6.0, seed=4), OracleLqr())
        for ws in r.settings.wheelsets:
            i = r.wheelset_index(ws)
            out[(model, ws)] = (r.measured(ws)[:, 2], r.u[:, i])
    return out


def _pair(name: str, **options):
    fast = registry.create(name, vehicle=VEHICLE, sample_rate_hz=300.0, **options)
    assert type(fast) is LifEstimator
    reference = ReferenceLifEstimator(fast.settings)
    return fast, reference


def _norm_rel(a: np.ndarray, b: np.ndarray) -> float:
    """max |a − b| / max |b|."""
    return float(np.max(np.abs(np.asarray(a) - b)) / np.max(np.abs(b)))


@pytest.mark.parametrize("name", ["lse", "lae", "lae-vff"])
@pytest.mark.parametrize("key", [(1, "front"), (2, "front"), (2, "rear")])
def test_compiled_path_equals_the_reference(runs, name, key):
    yaw, torque = runs[key]
    fast, reference = _pair(name)
    got = fast.update_many(yaw, torque)
    want = reference.update_many(yaw, torque)
    # θ̃ and P agree to about 1e-15 (measured); the estimates to 2.2e-11 at worst (LSE, rear),
    # because the map θ -> λ divides differences of nearly equal coefficients and amplifies
    # the last-bit differences of the two summation orders of the LIF dot products
    assert _norm_rel(fast.theta_scaled, reference.theta_scaled) < 1e-12
    assert _norm_rel(fast.P, reference.P) < 1e-12
    for a, b in zip(got[:4], want[:4], strict=True):
        assert _norm_rel(a, b) < 1e-10
    np.testing.assert_array_equal(got.valid, want.valid)
    assert fast.updates == reference.updates and fast.held == reference.held
    # P stays exactly symmetric on the compiled path
    np.testing.assert_array_equal(fast.P, fast.P.T)


def test_per_sample_and_block_calls_give_identical_numbers(runs):
    yaw, torque = runs[(2, "rear")]
    block, single = _pair("lae-vff")[0], _pair("lae-vff")[0]
    out = block.update_many(yaw[:700], torque[:700])
    rest = block.update_many(yaw[700:], torque[700:])
    per = [
        single.update(WheelsetSample(t_s=k / 300, yaw_rate_rad_s=w, torque_N_m=u))
        for k, (w, u) in enumerate(zip(yaw, torque, strict=True))
    ]
    f11 = np.concatenate([out.f11_hat_N, rest.f11_hat_N])
    np.testing.assert_array_equal(f11, [e.f11_hat_N for e in per])
    np.testing.assert_array_equal(block.P, single.P)


def test_non_finite_samples_are_skipped_on_both_paths(runs):
    yaw, torque = runs[(1, "front")]
    yaw = yaw.copy()
    yaw[400] = np.nan
    torque = torque.copy()
    torque[900] = np.inf
    fast, reference = _pair("lae")
    got, want = fast.update_many(yaw, torque), reference.update_many(yaw, torque)
    assert fast.skipped == reference.skipped > 0
    assert np.isfinite(fast.P).all() and np.isfinite(got.f11_hat_N).all()
    assert _norm_rel(got.f11_hat_N, want.f11_hat_N) < 1e-10


def test_counters_are_read_by_name(runs):
    """The counter properties of the compiled path name the counters of its state: with a
    small trace bound and ε_min, every counter but the resets differs from the others."""
    yaw, torque = runs[(1, "front")]
    yaw = yaw.copy()
    yaw[400:410] = np.nan
    fast = _pair("lae-vff", eps_min=0.3, kappa=0.5, covariance_trace_max=4.0)[0]
    fast.update_many(yaw, torque)
    state = fast.get_state()
    names = ("updates", "skipped", "held", "covariance_resets", "covariance_clamps")
    got = {name: getattr(fast, name) for name in names}
    assert got == {name: state[name] for name in names}
    assert len({got[name] for name in names if name != "covariance_resets"}) == 4
    assert min(got["updates"], got["skipped"], got["held"], got["covariance_clamps"]) > 0
    assert state["samples"] == got["updates"] + got["skipped"] + got["held"]


def test_output_columns_are_the_estimate_fields():
    from estimators import paper_lif_kernel as K
    from estimators.base import ContactEstimate

    assert K.OUT_COLUMNS == ContactEstimate._fields
    named = (K.OUT_F11, K.OUT_F22, K.OUT_F_WHEEL, K.OUT_CONICITY, K.OUT_VALID)
    assert [K.OUT_COLUMNS[i] for i in named] == list(ContactEstimate._fields)


#: a short run with every fault kind the loops treat (dropout, spikes, saturation)
CLOSED_LOOP_FAULTS = (
    "dropout:front.yaw_rate:start=0.8,end=0.9",
    "spike:front.lateral_displacement:rate=10,size=1e-3",
    "saturation:torque:limit=9e3",
)


@pytest.mark.usefixtures("compiled_loop")
@pytest.mark.parametrize("model", [1, 2])
@pytest.mark.parametrize(
    "estimator",
    [n for n in registry.available() if registry.is_builtin(n)],
)
def test_self_tuning_closed_loop_compiled_equals_python_loop(model, estimator):
    """The self-tuning LQR run in the compiled fixed-gain loop between re-designs, the block
    handed to the estimators, against the plain Python loop (``step`` and ``applied`` every
    sample): the same bits, events and re-designs."""
    from railsim import faults as F
    from railsim.controllers import make_controller

    s = RunSettings(
        model=model,
        variation="A",
        duration_s=2.0,
        seed=6,
        faults=tuple(F.parse_spec(t) for t in CLOSED_LOOP_FAULTS),
    )
    ca = make_controller("self-tuning", estimator=estimator)
    cb = make_controller("self-tuning", estimator=estimator)
    a, b = simulate(s, ca, fast=True), simulate(s, cb, fast=False)
    for x, y in ((a.x, b.x), (a.u, b.u), (a.u_command, b.u_command)):
        np.testing.assert_array_equal(x, y)
    assert a.records.keys() == b.records.keys()
    for topic in a.records:
        np.testing.assert_array_equal(a.records[topic], b.records[topic])
    assert [(e.t_s, e.kind, e.message) for e in a.events] == [
        (e.t_s, e.kind, e.message) for e in b.events
    ]
    assert ca.guard.accepted == cb.guard.accepted and ca.predicted == cb.predicted > 0
    assert ca.identifiability == cb.identifiability
    assert (ca.compiled_samples, cb.compiled_samples) == (s.n_samples, 0)
