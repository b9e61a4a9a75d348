"""LQR re-design calls per second on Model 2 (12 stabilisable states, 2 torques).

Cases, interleaved: scipy's ``solve_continuous_are`` alone; python-control's ``lqr`` with
the slycot backend; the compiled warm-started Newton–Kleinman iteration
(:func:`railsim.control.care_newton`, from the gain for 1 % different parameters, as after
one re-design period); railsim's whole ``design_lqr`` (CARE, the ZOH of the plant and both
pole sets) and the guard's ``propose`` (model build, design and stability check), what the
self-tuning loop calls at each re-design, on scipy's CARE and warm-started from its last
gain (proposals alternating between the nominal and the +1 % parameters), for Model 2 and
Model 1.
"""

from __future__ import annotations

import itertools

import control
import numpy as np
import scipy.linalg

from benchmarks import common
from railsim.control import GainGuard, LqrWeights, care_newton, design_lqr, state_weight
from railsim.models import build_model
from railsim.params import NOMINAL_CONTACT, ContactParams, VehicleParams

T = 1.0 / 300.0


def main(smoke: bool = False) -> tuple[str, dict[str, float]]:
    vehicle = VehicleParams()
    weights = LqrWeights.paper(2)
    c = NOMINAL_CONTACT
    near = ContactParams(c.f11_N * 1.01, c.f22_N * 1.01, c.conicity * 1.01)
    plant = build_model(2, vehicle, (c, c))
    plant_near = build_model(2, vehicle, (near, near))
    A, B = plant.reduced()
    A1, B1 = plant_near.reduced()
    Q, R = state_weight(2, weights)
    K_near = np.linalg.solve(R, B1.T @ scipy.linalg.solve_continuous_are(A1, B1, Q, R))
    K_exact = np.linalg.solve(R, B.T @ scipy.linalg.solve_continuous_are(A, B, Q, R))
    _, K_newton, iterations = care_newton(A, B, Q, R, K_near)
    agreement = float(np.max(np.abs(K_newton - K_exact)) / np.max(np.abs(K_exact)))
    calls = 4 if smoke else 200
    cases = {
        "scipy solve_continuous_are": lambda: scipy.linalg.solve_continuous_are(A, B, Q, R),
        "python-control lqr (slycot)": lambda: control.lqr(A, B, Q, R, method="slycot"),
        "Newton-Kleinman, warm start (ours)": lambda: care_newton(A, B, Q, R, K_near),
        "railsim design_lqr (CARE + ZOH + poles)": lambda: design_lqr(plant, 2, weights, T),
        "railsim design_lqr, warm start": lambda: design_lqr(plant, 2, weights, T, K0=K_near),
    }
    for model in (2, 1):
        for warm in (False, True):
            guard = GainGuard(model, vehicle, T, LqrWeights.paper(model), warm_start=warm)
            # one wheelset in Model 1, two in Model 2
            proposals = itertools.cycle(
                [((p.f11_N, p.f22_N, p.conicity),) * model for p in (c, near)]
            )
            name = f"railsim guard propose, Model {model}, {'warm start' if warm else 'scipy CARE'}"
            cases[name] = lambda g=guard, v=proposals: g.propose(next(v))
    medians = common.interleaved(
        {name: (lambda fn=fn: [fn() for _ in range(calls)]) for name, fn in cases.items()},
        1 if smoke else 5,
    )
    rate = {name: calls / t for name, t in medians.items()}
    lines = [
        f"## LQR re-design, Model 2, calls/s (median of interleaved rounds of {calls} calls)",
        "",
        f"Newton–Kleinman from the gain for +1 % parameters: {iterations} Lyapunov "
        f"solves, max relative difference to scipy's CARE {agreement:.1e}.",
        "",
        "| case | calls/s |",
        "|---|---:|",
    ]
    lines += [f"| {name} | {r:,.0f} |" for name, r in rate.items()]
    headline = {
        "lqr_scipy_care_per_s": rate["scipy solve_continuous_are"],
        "lqr_slycot_per_s": rate["python-control lqr (slycot)"],
        "lqr_newton_warm_per_s": rate["Newton-Kleinman, warm start (ours)"],
        "lqr_guard_propose_per_s": rate["railsim guard propose, Model 2, warm start"],
        "lqr_guard_propose_scipy_per_s": rate["railsim guard propose, Model 2, scipy CARE"],
        "lqr_guard_propose_model1_per_s": rate["railsim guard propose, Model 1, warm start"],
    }
    return "\n".join(lines), headline
