"""How well the estimator knows the vehicle: tolerances of the parameters it assumes, and the
interval they add to its standard errors.

Every estimator of the contact parameters assumes the wheelset's m, I, l, r0 and the
suspension's K_l, C_l; in the field they are known to a tolerance, and a wrong one moves the
estimate by a bias that no amount of data removes (``docs/results/envelope``, "Mismatch").
Some of it is exact. The plant's equations hold l and r0 only in ``f11 l²`` and
``f11 λ l / r0`` (:mod:`railsim.models`, Model 1 and Model 2), so the plant with half gauge
l̂, ``f11 (l/l̂)²`` and ``λ l̂/l`` gives the very same measurements as the plant with l, f11 and
λ (and r̂0 with ``λ r̂0/r0`` as r0 with λ): an estimator that assumes l̂ converges to that
plant's contact parameters, whatever it is. Hence the elasticities ``s = d log θ̂ / d log p̂``
(f11, f22, λ) of −2, 0, 1 for l and 0, 0, 1 for r0. The others are measured
(:mod:`analysis.tolerance`): a wrong m goes into f22 nearly one to one (the lateral equation
has no input of known scale, and its inertia term dominates the fit), I, K_l and C_l move
the estimates by much less.

With the true p within ``p̂ (1 ± t)``, the truth lies within ``θ̂ (p/p̂)^s``, at most
``b = (1 − t)^−|s| − 1`` of |θ̂| away (:func:`relative_bounds`; over several parameters the
product of the factors). The estimator's interval then widens by that bound — added to it,
not in quadrature, because the bias is one fixed number, not a second random error::

    half-width = 1.96 se + b |θ̂|,   se_told = se + b |θ̂| / 1.96

(:func:`widened`): the ``*_se`` columns of the replay's table and the bands of its Rerun plots
are then the widened ones (:class:`estimators.lanes.EstimatorBank`). The estimate itself does
not change: a tolerance says how far it can be off, not which way.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from estimators.base import Z95

#: Per vehicle parameter (its path in :class:`railsim.params.VehicleParams`, as
#: ``estimator_vehicle`` and ``railsim replay --vehicle`` name it), the elasticity
#: |d log θ̂ / d log p̂| of (f̂11, f̂22, λ̂): exact for the half gauge and the rolling radius
#: (module notes), else the largest over the built-in estimators of the 95th percentile over
#: the settled samples of the runs of :mod:`analysis.tolerance` (seeds 200–202), rounded up
#: to two digits.
SENSITIVITIES: dict[str, tuple[float, float, float]] = {
    "wheelset.half_gauge_m": (2.0, 0.0, 1.0),
    "wheelset.rolling_radius_m": (0.0, 0.0, 1.0),
    "wheelset.mass_kg": (0.07, 1.14, 0.06),
    "wheelset.yaw_inertia_kg_m2": (0.56, 0.05, 0.38),
    "suspension.lateral_stiffness_N_m": (0.01, 0.17, 0.01),
    "suspension.lateral_damping_N_s_m": (0.07, 0.10, 0.05),
}
#: The parameters whose elasticities follow from the equations, not from runs.
EXACT = ("wheelset.half_gauge_m", "wheelset.rolling_radius_m")
#: A tolerance is a fraction in [0, MAX_TOLERANCE) of the assumed value.
MAX_TOLERANCE = 0.5


class ToleranceError(ValueError):
    """A tolerance that cannot be used: the message names the key and the value."""


def parse_tolerance(key: str, value: object) -> float:
    """A tolerance as a fraction: ``"5%"`` -> 0.05, ``0.05`` or ``"0.05"`` -> 0.05.

    Raises
    ------
    ToleranceError
        For an unknown key, a value that is not a number or a percentage, or one outside
        [0, :data:`MAX_TOLERANCE`).
    """
    if key not in SENSITIVITIES:
        raise ToleranceError(
            f"tolerance {key}: not a parameter the estimators assume; valid: "
            f"{', '.join(SENSITIVITIES)}"
        )
    text = value.strip() if isinstance(value, str) else value
    try:
        if isinstance(text, str) and text.endswith("%"):
            fraction = float(text[:-1]) / 100.0
        elif isinstance(text, bool):
            raise ValueError
        else:
            fraction = float(text)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ToleranceError(
            f"tolerance {key}: {value!r} is not a fraction or a percentage such as '5%'"
        ) from None
    if not (math.isfinite(fraction) and 0.0 <= fraction < MAX_TOLERANCE):
        raise ToleranceError(
            f"tolerance {key}: {value!r} must be at least 0 and below {MAX_TOLERANCE:.0%}"
        )
    return fraction


def check_tolerances(tolerances: Mapping[str, object] | None) -> dict[str, float]:
    """Each tolerance as a fraction (:func:`parse_tolerance`), zeros dropped."""
    out = {key: parse_tolerance(key, value) for key, value in (tolerances or {}).items()}
    return {key: value for key, value in out.items() if value > 0.0}


def parse_tolerances(entries: Sequence[str]) -> dict[str, float]:
    """``KEY=VALUE`` entries (``railsim replay --tolerance``) as fractions; a key may carry
    ``--param``'s ``vehicle.`` prefix; the last of a key wins."""
    out: dict[str, object] = {}
    for entry in entries:
        key, sep, value = entry.partition("=")
        if not sep or not key.strip():
            raise ToleranceError(
                f"tolerance {entry!r}: expected KEY=VALUE, e.g. wheelset.mass_kg=5%"
            )
        out[key.strip().removeprefix("vehicle.")] = value
    return check_tolerances(out)


def relative_bounds(tolerances: Mapping[str, float] | None) -> np.ndarray:
    """(3,) the largest relative distance of the truth from (f̂11, f̂22, λ̂) that the
    tolerances allow: per parameter ``(1 − t)^−|s| − 1``, over several parameters the product
    of ``1 + b`` less 1 (module notes)."""
    factor = np.ones(3)
    for key, t in check_tolerances(tolerances).items():
        factor *= (1.0 - t) ** -np.asarray(SENSITIVITIES[key], dtype=float)
    return factor - 1.0


def widened(standard_errors: np.ndarray, estimates: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    """``se + b |θ̂| / 1.96``: standard errors (..., 3) of (f̂11, f̂22, λ̂) whose 95 % interval
    holds the bias ``bounds`` (:func:`relative_bounds`) allows as well; NaN stays NaN."""
    return np.asarray(standard_errors, dtype=float) + np.asarray(bounds) * np.abs(estimates) / Z95
