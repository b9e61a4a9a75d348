"""The warm-started Newton–Kleinman CARE against scipy's solver, a closed form and the guard.

The reference is scipy's ``solve_continuous_are`` (a Schur method on the Hamiltonian pencil,
independent of the Lyapunov iteration); the grid spans the guard's plausible ranges.
"""

import itertools

import numpy as np
import pytest
import scipy.linalg

from railsim.control import (
    GainGuard,
    GuardSettings,
    LqrWeights,
    care_newton,
    design_lqr,
    state_weight,
)
from railsim.jit import as_python
from railsim.models import build_model
from railsim.params import ContactParams, VehicleParams

VEHICLE = VehicleParams()
T = 1.0 / 300.0
SETTINGS = GuardSettings()
F_LO, F_HI = SETTINGS.f_range_N[0] * 1.05, SETTINGS.f_range_N[1] / 1.05
LAMBDA_LO, LAMBDA_HI = SETTINGS.conicity_range[0] * 1.05, SETTINGS.conicity_range[1] / 1.05
#: (f11, f22, λ) of the front wheelset, across the guard's plausible ranges
GRID = list(
    itertools.product(
        np.geomspace(F_LO, F_HI, 3),
        np.geomspace(F_LO, F_HI, 3),
        np.geomspace(LAMBDA_LO, LAMBDA_HI, 4),
    )
)


def values(model, point):
    """``(f11, f22, λ)`` per wheelset: Model 2's rear wheelset 3 % apart from the front."""
    f11, f22, lam = point
    if model == 1:
        return ((f11, f22, lam),)
    return (f11, f22, lam), (f11 * 0.97, f22 * 1.03, lam * 0.97)


def contacts(model, point):
    return tuple(ContactParams(*v) for v in values(model, point))


def plant(model, point):
    return build_model(model, VEHICLE, contacts(model, point)).reduced()


def care_gain(A, B, Q, R):
    return np.linalg.solve(R, B.T @ scipy.linalg.solve_continuous_are(A, B, Q, R))


def relative(K, K_ref):
    return float(np.max(np.abs(K - K_ref)) / np.max(np.abs(K_ref)))


def test_scalar_integrator_closed_form():
    # ẋ = u, cost ∫ q x² + r u²: P = √(q r), K = √(q / r), from any stabilising K0 > 0
    q, r = 5.0, 0.2
    A, B, Q, R = np.zeros((1, 1)), np.ones((1, 1)), np.full((1, 1), q), np.full((1, 1), r)
    P, K, iterations = care_newton(A, B, Q, R, np.array([[0.3]]))
    assert P[0, 0] == pytest.approx(np.sqrt(q * r), rel=1e-12)
    assert K[0, 0] == pytest.approx(np.sqrt(q / r), rel=1e-12)
    assert 1 < iterations <= 12


@pytest.mark.parametrize("model", [1, 2])
def test_newton_equals_scipy_care_on_the_plausible_grid(model):
    """From the gain of a neighbouring design (+2 % f11, −2 % f22, +3 % λ) Newton–Kleinman
    gives scipy's gain to 1e-9 relative, in a few Lyapunov solves."""
    Q, R = state_weight(model, LqrWeights.paper(model))
    for f11, f22, lam in GRID:
        A, B = plant(model, (f11, f22, lam))
        A0, B0 = plant(model, (f11 * 1.02, f22 * 0.98, lam * 1.03))
        K0 = care_gain(A0, B0, Q, R)
        P, K, iterations = care_newton(A, B, Q, R, K0)
        assert relative(K, care_gain(A, B, Q, R)) <= 1e-9, (f11, f22, lam)
        assert iterations <= 6
        # the stabilising solution: symmetric and A − B K stable
        np.testing.assert_array_equal(P, P.T)
        assert np.max(np.linalg.eigvals(A - B @ K).real) < 0


@pytest.mark.parametrize("model", [1, 2])
def test_python_kernels_give_the_compiled_bits(model):
    """A short run executes the kernels as Python (railsim.jit.as_python): the same gains."""
    Q, R = state_weight(model, LqrWeights.paper(model))
    A, B = plant(model, (5e6, 8e6, 0.2))
    K0 = care_gain(*plant(model, (5.1e6, 7.9e6, 0.21)), Q, R)
    P, K, n = care_newton(A, B, Q, R, K0)
    with as_python():
        P_py, K_py, n_py = care_newton(A, B, Q, R, K0)
    assert n_py == n
    np.testing.assert_array_equal(P_py, P)
    np.testing.assert_array_equal(K_py, K)


def test_a_warm_start_that_does_not_stabilise_falls_back_to_scipy():
    # the gain for the lowest λ does not stabilise the plant with the highest (lowest f11, f22)
    Q, R = state_weight(1, LqrWeights.paper(1))
    K_low = care_gain(*plant(1, (F_LO, F_LO, LAMBDA_LO)), Q, R)
    A, B = plant(1, (F_LO, F_LO, LAMBDA_HI))
    assert np.max(np.linalg.eigvals(A - B @ K_low).real) >= 0
    with pytest.raises(np.linalg.LinAlgError, match="not stable"):
        care_newton(A, B, Q, R, K_low)
    p = build_model(1, VEHICLE, contacts(1, (F_LO, F_LO, LAMBDA_HI)))
    design = design_lqr(p, 1, LqrWeights.paper(1), T, K0=K_low)
    assert design.newton_iterations == 0
    np.testing.assert_array_equal(design.K, design_lqr(p, 1, LqrWeights.paper(1), T).K)
    warm = design_lqr(p, 1, LqrWeights.paper(1), T, K0=design.K * 1.01)
    assert warm.newton_iterations > 0
    assert relative(warm.K, design.K) <= 1e-9


@pytest.mark.parametrize("model", [1, 2])
def test_guard_decisions_are_those_of_scipy_care(model):
    """A walk over the grid (with implausible and non-physical proposals mixed in) through a
    warm-started guard and a guard on scipy's CARE: the same outcomes and gains to 1e-9, with
    both the warm path and the fallback taken. The stability margin is set between two
    sampled spectral radii of the grid so that some designs are refused as unstable."""
    weights = LqrWeights.paper(model)
    radii = sorted(
        design_lqr(
            build_model(model, VEHICLE, contacts(model, p)), model, weights, T
        ).sampled_spectral_radius
        for p in GRID
    )
    half = len(radii) // 2
    margin = 0.5 * (radii[half - 1] + radii[half])
    assert radii[half] - radii[half - 1] > 1e-8  # far wider than the gains differ
    settings = GuardSettings(max_spectral_radius=margin)
    walk = list(GRID)
    walk[5] = (SETTINGS.f_range_N[1] * 1.5, 5e6, 0.2)  # implausible f11
    walk[11] = (5e6, 5e6, float("nan"))  # non-physical
    walk[17] = (5e6, 5e6, SETTINGS.conicity_range[0] / 2)  # implausible conicity
    guards = [
        GainGuard(model, VEHICLE, T, weights, settings=settings, warm_start=warm)
        for warm in (True, False)
    ]
    paths = []
    for point in walk:
        warm, cold = (g.propose(values(model, point)) for g in guards)
        assert warm == cold, point
        if warm.accepted:
            assert relative(guards[0].K, guards[1].K) <= 1e-9, point
            assert guards[1].design.newton_iterations == 0
            paths.append(guards[0].design.newton_iterations > 0)
    assert guards[0].refusals == guards[1].refusals
    assert guards[0].refusals.get("unstable sampled loop", 0) > 0
    assert any(paths[1:]) and not all(paths[1:])  # warm starts and fallbacks both taken
