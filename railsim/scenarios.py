"""True contact-parameter profiles: Variation A (steps) and Variation B (slow drift).

The paper's Figure 3 is lost; these are reconstructions (see ``docs/scenarios.md``), defined
once here on normalised time ``τ = t / duration`` so they stretch to any run length. Both stay
inside the ranges the paper states, ``f_wheel = f11 = f22 ∈ [5, 10] MN`` and
``λ ∈ [0.05, 0.5]`` (:data:`~railsim.params.F_WHEEL_RANGE_N`,
:data:`~railsim.params.CONICITY_RANGE`).
"""

from __future__ import annotations

import math

import numpy as np

from railsim.params import VARIATIONS

#: Variation A, a wheelset running from one piece of track onto another: four equal
#: segments ``(τ_start, f_wheel_N, conicity)``, both parameters stepping at every boundary.
VARIATION_A_SEGMENTS: tuple[tuple[float, float, float], ...] = (
    (0.00, 10.0e6, 0.15),
    (0.25, 6.0e6, 0.40),
    (0.50, 5.0e6, 0.05),
    (0.75, 8.0e6, 0.50),
)

#: Variation B, f_wheel(τ) = mean + amplitude · sin(2π τ) in N: one slow cycle of adhesion.
VARIATION_B_F_WHEEL_N: tuple[float, float] = (7.5e6, 2.0e6)
#: Variation B, λ(τ) = start + (end − start) (1 − cos(π τ)) / 2: wear raising the conicity.
VARIATION_B_CONICITY: tuple[float, float] = (0.10, 0.40)


def _check(variation: str, duration_s: float) -> None:
    if variation not in VARIATIONS:
        valid = ", ".join(repr(v) for v in VARIATIONS)
        raise ValueError(f"unknown variation {variation!r}; valid: {valid}")
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"duration_s must be a positive finite number, got {duration_s!r}")


def step_times(variation: str, duration_s: float) -> np.ndarray:
    """Times of the parameter steps of Variation A, in s, inside (0, duration).

    Parameters
    ----------
    variation : ``"A"`` or ``"B"``.
    duration_s : run length in s.

    Returns
    -------
    np.ndarray
        ``τ_start · duration`` of every segment but the first (Variation A); empty for B.

    Raises
    ------
    ValueError
        If the variation is unknown or the duration is not positive.
    """
    _check(variation, duration_s)
    if variation == "B":
        return np.empty(0)
    return np.array([tau for tau, _, _ in VARIATION_A_SEGMENTS[1:]]) * duration_s


def segments(variation: str, duration_s: float) -> list[tuple[float, float]]:
    """Intervals ``(start_s, end_s)`` over which the true parameters are constant (A) or the
    whole run (B); together they cover ``[0, duration]``.

    Parameters and errors as :func:`step_times`.
    """
    edges = np.concatenate(([0.0], step_times(variation, duration_s), [duration_s]))
    return [(float(a), float(b)) for a, b in zip(edges[:-1], edges[1:], strict=True)]


def contact_profile(
    variation: str, t_s: np.ndarray, duration_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """True f_wheel and conicity at times ``t_s`` of a run of length ``duration_s``.

    Parameters
    ----------
    variation : ``"A"`` or ``"B"``.
    t_s : times in s, any shape. Times before 0 take the value at 0, times after the end the
        value at the end.
    duration_s : run length in s.

    Returns
    -------
    f_wheel_N, conicity : np.ndarray
        Same shape as ``t_s``; f11 = f22 = f_wheel in N, λ dimensionless.

    Raises
    ------
    ValueError
        If the variation is unknown or the duration is not positive.

    Notes
    -----
    Variation A takes segment k's values for ``step_times[k−1] ≤ t < step_times[k]``, so the
    new values hold from exactly the step time on. Variation B, with ``τ = t / duration``:
    ``f_wheel(τ) = f̄ + a sin(2π τ)`` and ``λ(τ) = λ_0 + (λ_1 − λ_0)(1 − cos(π τ)) / 2``.
    """
    t = np.asarray(t_s, dtype=float)
    if variation == "A":
        k = np.searchsorted(step_times(variation, duration_s), t, side="right")
        f_wheel = np.array([f for _, f, _ in VARIATION_A_SEGMENTS])[k]
        conicity = np.array([lam for _, _, lam in VARIATION_A_SEGMENTS])[k]
        return f_wheel, conicity
    _check(variation, duration_s)
    tau = np.clip(t / duration_s, 0.0, 1.0)
    f_mean, f_amplitude = VARIATION_B_F_WHEEL_N
    lam_0, lam_1 = VARIATION_B_CONICITY
    # f_wheel(τ) = f̄ + a sin(2π τ)
    f_wheel = f_mean + f_amplitude * np.sin(2.0 * np.pi * tau)
    # λ(τ) = λ_0 + (λ_1 − λ_0)(1 − cos(π τ)) / 2
    conicity = lam_0 + (lam_1 - lam_0) * 0.5 * (1.0 - np.cos(np.pi * tau))
    return f_wheel, conicity
