"""LQR design against closed forms and python-control, and the guard."""

import control
import numpy as np
import pytest

from railsim.control import (
    GainGuard,
    LqrWeights,
    design_lqr,
    sampled_cost,
    state_weight,
    zoh,
)
from railsim.models import build_model, model1
from railsim.params import NOMINAL_CONTACT, ContactParams, VehicleParams

VEHICLE = VehicleParams()
F_GRID = np.linspace(5e6, 10e6, 4)
LAM_GRID = np.linspace(0.05, 0.5, 5)
T = 1 / 300


def test_scalar_integrator_sampled_cost_closed_form():
    """ẋ = u with held u: Q_d = qT, N_d = qT²/2, R_d = rT + qT³/3."""
    q, r, h = 3.0, 0.5, 0.1
    Phi, Gamma, Qd, Rd, Nd = sampled_cost(
        np.zeros((1, 1)), np.ones((1, 1)), np.array([[q]]), np.array([[r]]), h
    )
    assert Phi[0, 0] == pytest.approx(1.0)
    assert Gamma[0, 0] == pytest.approx(h)
    assert Qd[0, 0] == pytest.approx(q * h)
    assert Nd[0, 0] == pytest.approx(q * h**2 / 2)
    assert Rd[0, 0] == pytest.approx(r * h + q * h**3 / 3)


@pytest.mark.parametrize("model", [1, 2])
def test_continuous_design_matches_python_control(model):
    c = ContactParams.wheel(7.5e6, 0.2)
    plant = build_model(model, VEHICLE, (c,) * model)
    design = design_lqr(plant, model, LqrWeights.paper(model), T, "continuous")
    A, B = plant.reduced()
    Q, R = state_weight(model, LqrWeights.paper(model))
    K, _, E = control.lqr(A, B, Q, R)
    np.testing.assert_allclose(design.K, K, rtol=1e-6)
    np.testing.assert_allclose(
        np.sort_complex(design.continuous_poles), np.sort_complex(E), rtol=1e-6
    )


def test_sampled_design_tends_to_continuous_as_T_shrinks():
    c = ContactParams.wheel(7.5e6, 0.2)
    plant = model1(VEHICLE, c)
    w = LqrWeights.paper(1)
    Kc = design_lqr(plant, 1, w, T, "continuous").K
    errs = [
        np.linalg.norm(design_lqr(plant, 1, w, h, "sampled").K - Kc) / np.linalg.norm(Kc)
        for h in (1e-2, 1e-3, 1e-4)
    ]
    assert errs[0] > errs[1] > errs[2]
    assert errs[2] < 1e-2


@pytest.mark.parametrize("method", ["continuous", "sampled"])
@pytest.mark.parametrize("model", [1, 2])
def test_lqr_stabilises_the_whole_parameter_range(model, method):
    for f in F_GRID:
        for lam in LAM_GRID:
            c = ContactParams.wheel(f, lam)
            plant = build_model(model, VEHICLE, (c,) * model)
            d = design_lqr(plant, model, LqrWeights.paper(model), T, method)
            assert d.continuous_poles.real.max() < 0 or method == "sampled"
            assert d.sampled_spectral_radius < 1.0, (f, lam)


def _applied_radius(K, contact):
    A, B = model1(VEHICLE, contact).reduced()
    Phi, Gamma = zoh(A, B, T)
    return np.abs(np.linalg.eigvals(Phi - Gamma @ K)).max()


def test_a_gain_from_one_corner_destabilises_the_other():
    """Gain must follow the parameters: designed at (5 MN, 0.05), unstable at (10 MN, 0.5)."""
    lo, hi = ContactParams.wheel(5e6, 0.05), ContactParams.wheel(10e6, 0.5)
    K = design_lqr(model1(VEHICLE, lo), 1, LqrWeights.paper(1), T).K
    assert _applied_radius(K, lo) < 1.0
    assert _applied_radius(K, hi) > 1.0


def test_the_mid_range_nominal_gain_holds_over_the_range():
    K = design_lqr(model1(VEHICLE, NOMINAL_CONTACT), 1, LqrWeights.paper(1), T).K
    for f in F_GRID:
        for lam in LAM_GRID:
            assert _applied_radius(K, ContactParams.wheel(f, lam)) < 1.0


def _guard(**kw):
    return GainGuard(model=1, vehicle=VEHICLE, sample_period_s=T, weights=LqrWeights.paper(1), **kw)


@pytest.mark.parametrize(
    "values,reason",
    [
        (((-1e6, 7e6, 0.2),), "non-physical estimate"),
        (((7e6, 7e6, 0.0),), "non-physical estimate"),
        (((np.nan, 7e6, 0.2),), "non-physical estimate"),
        (((7e6, 7e6, 5.0),), "implausible conicity"),
        (((1e9, 7e6, 0.2),), "implausible f11"),
    ],
)
def test_guard_refuses_and_keeps_last_good_gain(values, reason):
    g = _guard()
    ok, _ = g.propose(((7.5e6, 7.5e6, 0.2),))
    assert ok
    K0 = g.K.copy()
    ok, why = g.propose(values)
    assert not ok and why == reason
    np.testing.assert_array_equal(g.K, K0)
    assert g.refused == 1 and g.refusals[reason] == 1
    from railsim.control import Refusal

    # the outcome is typed: the reason is a Refusal member, no text to parse back
    assert g.last.refusal is Refusal(reason) and g.last.message().startswith("gain refused: ")


def test_a_refusal_event_carries_its_reason_as_data():
    """The self-tuning loop's guard events name the Refusal in their data, not only in text."""
    from railsim.control import Refusal
    from railsim.controllers import make_controller
    from railsim.params import RunSettings
    from railsim.simulate import simulate

    controller = make_controller("self-tuning", estimator="lae-vff")
    result = simulate(RunSettings(model=1, duration_s=5.0, seed=1), controller)
    guard = [e for e in result.events if e.kind == "guard"]
    assert guard, "the paper's LAE+VFF is never valid this early: a refusal is logged"
    for e in guard:
        refusal = Refusal(e.extra["refusal"])
        assert e.message == f"gain refused: {refusal}; last good gain kept"


def test_guard_refuses_an_unstable_sampled_loop():
    """At a very low sample rate the continuous design is unstable when held: refused."""
    g = GainGuard(model=1, vehicle=VEHICLE, sample_period_s=0.05, weights=LqrWeights.paper(1))
    ok, why = g.propose(((7.5e6, 7.5e6, 0.2),))
    assert not ok and why == "unstable sampled loop"
    with pytest.raises(RuntimeError):
        g.K  # noqa: B018


def test_the_log_format_doc_lists_every_refusal():
    from pathlib import Path

    from railsim.control import Refusal

    doc = Path(__file__).resolve().parents[1].joinpath("docs", "log-format.md").read_text()
    assert "`guard` (a proposed gain refused by the guard" in doc
    for refusal in Refusal:
        assert f"`{refusal}`" in doc, refusal
