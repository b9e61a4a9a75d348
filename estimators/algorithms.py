"""Recursive estimators of Table 1: LSE, LAE and LAE+VFF (corrections 8, 9 of docs/assumptions.md).

Each algorithm is a pure update function ``(state, phi, y, settings) -> (new_state, output)``
(:func:`update` for any of them, or :func:`lae_update`, :func:`lae_vff_update`, which also
check the settings type), and :func:`run` is its batch form over a block of samples (same
kernel, same numbers). The state is an :class:`AlgorithmState` (θ, P and event counters); the
settings are frozen dataclasses (:class:`LseSettings`, :class:`LaeSettings`,
:class:`LaeVffSettings`).

Forgetting
----------
The paper's criteria weight the past with ``μ^(t−τ)``, t in seconds, so the per-sample
forgetting factor is ``γ = μ^T`` (``forgetting_per="second"``, the default): μ = 0.99 keeps
about ``1/(−ln μ) = 99.5 s`` of memory, μ = 0.8 about 4.5 s, at any sample rate.
``forgetting_per="sample"`` uses ``γ = μ`` (μ = 0.99 → 100 samples, 0.33 s at 300 Hz).

Equations
---------
LSE (Table 1)::

    ε_k = y_k − φ_kᵀ θ_(k−1)
    θ_k = θ_(k−1) + P_(k−1) φ_k ε_k / (γ + φ_kᵀ P_(k−1) φ_k)
    P_k = (P_(k−1) − (P_(k−1) φ_k)(P_(k−1) φ_k)ᵀ / (γ + φ_kᵀ P_(k−1) φ_k)) / γ

The covariance update is written with the outer product of ``g = Pφ`` with itself, which
keeps P exactly symmetric; the textbook ``P − g (φᵀP)`` drifts and diverges at 300 Hz with
forgetting < 1 within seconds.

LAE (Table 1, corrected)::

    ε_k = y_k − φ_kᵀ θ_(k−1)                                   a-priori error
    ε̃_k = ε_k − (1/γ_k) φ_kᵀ P_(k−1) φ_k sgn(ε_k)              a-posteriori error (scalar)
    ξ_k = φ_k / |ε̃_k|  if |ε̃_k| >= ε_min, else keep θ and P     IV vector
    θ_k = θ_(k−1) + P_(k−1) ξ_k ε_k / (γ_k + φ_kᵀ P_(k−1) ξ_k)
    P_k = (P_(k−1) − P_(k−1) ξ_k φ_kᵀ P_(k−1) / (γ_k + φ_kᵀ P_(k−1) ξ_k)) / γ_k

Because ``ξ_k`` is ``φ_k`` times a positive scalar, multiplying numerator and denominator by
``|ε̃_k|`` gives the same update as ``g ε / (γ|ε̃| + φᵀg)`` and ``(P − g gᵀ/(γ|ε̃| + φᵀg))/γ``
with ``g = Pφ``: symmetric, and free of the division by a small ``|ε̃|``. The paper's
``ξ = 0`` branch would still divide P by γ (covariance wind-up while nothing is learnt); as in
docs/assumptions.md correction 8 θ *and* P are kept.

LAE+VFF: as LAE with ``μ = μ1 if |ε_k| > κ else μ2`` and ``γ_k = μ^T``.

Guards
------
* A sample with a non-finite φ or y is skipped (``skipped`` counter): θ and P never see it.
* A non-positive or non-finite denominator, or a P that fails a Cholesky test after the
  update, resets P to ``covariance_reset · I`` and keeps θ (``covariance_resets``).
* ``trace(P) > covariance_trace_max`` scales P down to that trace (``covariance_clamps``):
  with forgetting and poor excitation P otherwise grows like ``γ^(−k)``.

References
----------
Selamat, Yusof & Goodall, Table 1; Kowalczuk & Kozłowski (UKACC Control 1998); P. C. Young,
"An instrumental variable method for real-time identification of a noisy process",
Automatica 6 (1970) 271–287.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum
from typing import NamedTuple

import numba
import numpy as np

from railsim import jit
from railsim.validate import require_positive

jit.numba_imported()

FORGETTING_PER = ("second", "sample")

#: Kernel codes of the three algorithms (``AlgorithmConstants.kind``).
KIND_LSE, KIND_LAE, KIND_LAE_VFF = 0, 1, 2
#: Entries of the kernels' ``counters`` array (the integer fields of :class:`AlgorithmState`).
COUNT_SAMPLES, COUNT_UPDATES, COUNT_SKIPPED, COUNT_HELD, COUNT_RESETS, COUNT_CLAMPS = range(6)


class Event(IntEnum):
    """What one update did (``StepOutput.event``)."""

    UPDATED = 0  # θ and P updated
    SKIPPED = 1  # non-finite φ or y: nothing touched
    HELD = 2  # LAE: |ε̃| < ε_min (or φ = 0), θ and P kept
    RESET = 3  # bad denominator or P lost positive definiteness: P reset, θ kept
    CLAMPED = 4  # θ and P updated, then trace(P) clamped


# the Event codes as plain ints, constants of the compiled kernels
_UPDATED, _SKIPPED, _HELD, _RESET, _CLAMPED = (int(e) for e in Event)


class AlgorithmConstants(NamedTuple):
    """What the settings of one algorithm imply for the Table 1 kernel (:func:`_args`).

    Attributes
    ----------
    kind : ``KIND_LSE``, ``KIND_LAE`` or ``KIND_LAE_VFF``.
    mu_slow : μ (LSE, LAE) or μ2 (LAE+VFF).
    mu_fast : μ1 (LAE+VFF); μ for the others.
    kappa : κ (LAE+VFF; 0 for the others).
    eps_min : ε_min (LAE, LAE+VFF; 0 for LSE).
    exponent : γ = μ^exponent: T for ``forgetting_per="second"``, 1 for ``"sample"``.
    trace_max : ``covariance_trace_max``.
    p_reset : ``covariance_reset``.
    """

    kind: int
    mu_slow: float
    mu_fast: float
    kappa: float
    eps_min: float
    exponent: float
    trace_max: float
    p_reset: float


class StepWork(NamedTuple):
    """Scratch arrays of one Table 1 update (overwritten; :func:`step_work`)."""

    g: np.ndarray  # (n,) P φ
    new_theta: np.ndarray  # (n,)
    new_P: np.ndarray  # (n, n)
    L: np.ndarray  # (n, n) Cholesky factor of the positive-definiteness test


def step_work(n: int) -> StepWork:
    """Scratch arrays for ``n`` parameters."""
    return StepWork(np.zeros(n), np.empty(n), np.empty((n, n)), np.zeros((n, n)))


class AlgorithmState(NamedTuple):
    """Learned state of a recursive estimator.

    Attributes
    ----------
    theta : (n_p,) parameter estimate θ.
    P : (n_p, n_p) symmetric positive definite "covariance" matrix.
    samples : samples seen (including skipped ones).
    updates : samples that changed θ and P.
    skipped : samples skipped because φ or y was not finite.
    held : LAE samples with ``|ε̃| < ε_min``: θ and P kept.
    covariance_resets : times P was reset to ``covariance_reset · I``.
    covariance_clamps : times trace(P) was clamped to ``covariance_trace_max``.
    """

    theta: np.ndarray
    P: np.ndarray
    samples: int = 0
    updates: int = 0
    skipped: int = 0
    held: int = 0
    covariance_resets: int = 0
    covariance_clamps: int = 0


class StepOutput(NamedTuple):
    """Output of one update.

    Attributes
    ----------
    error : a-priori error ``ε_k = y_k − φ_kᵀ θ_(k−1)`` (NaN when skipped).
    gamma : per-sample forgetting factor γ_k used (NaN when skipped).
    event : :class:`Event` code.
    """

    error: float
    gamma: float
    event: int


class RunOutput(NamedTuple):
    """Outputs of :func:`run`, one row per sample.

    Attributes
    ----------
    theta : (N, n_p) θ after each sample.
    error : (N,) a-priori errors.
    gamma : (N,) forgetting factors used.
    event : (N,) :class:`Event` codes (int8).
    """

    theta: np.ndarray
    error: np.ndarray
    gamma: np.ndarray
    event: np.ndarray


def _unit_interval(obj: object, name: str) -> None:
    value = getattr(obj, name)
    if not (isinstance(value, int | float) and math.isfinite(value) and 0.0 < value <= 1.0):
        raise ValueError(f"{type(obj).__name__}.{name} must be in (0, 1], got {value!r}")


def _non_negative(obj: object, name: str) -> None:
    value = getattr(obj, name)
    if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0.0):
        raise ValueError(
            f"{type(obj).__name__}.{name} must be a non-negative finite number, got {value!r}"
        )


@dataclass(frozen=True, kw_only=True)
class _CommonSettings:
    """Settings shared by the three algorithms.

    Attributes
    ----------
    forgetting_per : ``"second"`` (γ = μ^T, the paper, default) or ``"sample"`` (γ = μ).
    sample_period_s : T; needed for ``forgetting_per="second"``.
    covariance_trace_max : bound on trace(P); above it P is scaled down (counted).
    covariance_reset : P is reset to this times the identity when it breaks (counted).
    """

    forgetting_per: str = "second"
    sample_period_s: float | None = None
    covariance_trace_max: float = 1.0e6
    covariance_reset: float = 1.0

    def __post_init__(self) -> None:
        name = type(self).__name__
        if self.forgetting_per not in FORGETTING_PER:
            raise ValueError(
                f"{name}.forgetting_per must be 'second' or 'sample', got {self.forgetting_per!r}"
            )
        if self.sample_period_s is None:
            if self.forgetting_per == "second":
                raise ValueError(
                    f"{name}.sample_period_s is needed for forgetting_per='second' (γ = μ^T), "
                    "got None"
                )
        else:
            require_positive(self, "sample_period_s")
        require_positive(self, "covariance_trace_max")
        require_positive(self, "covariance_reset")

    def gamma_of(self, mu: float) -> float:
        """Per-sample forgetting factor of μ: ``μ^T`` or ``μ``."""
        if self.forgetting_per == "second":
            return mu**self.sample_period_s
        return mu

    def _exponent(self) -> float:
        return self.sample_period_s if self.forgetting_per == "second" else 1.0


@dataclass(frozen=True, kw_only=True)
class LseSettings(_CommonSettings):
    """Least-squares error (LSE) with constant forgetting.

    Attributes
    ----------
    forgetting : μ in (0, 1]; the paper uses 0.99. μ = 1: no forgetting.
    (and the fields of the common settings: ``forgetting_per``, ``sample_period_s``,
    ``covariance_trace_max``, ``covariance_reset``)
    """

    forgetting: float = 0.99

    def __post_init__(self) -> None:
        super().__post_init__()
        _unit_interval(self, "forgetting")

    @property
    def gamma(self) -> float:
        """Per-sample forgetting factor γ."""
        return self.gamma_of(self.forgetting)

    def _kernel(self) -> tuple[int, float, float, float, float]:
        return KIND_LSE, self.forgetting, self.forgetting, 0.0, 0.0


@dataclass(frozen=True, kw_only=True)
class LaeSettings(_CommonSettings):
    """Least-absolute error (LAE) with constant forgetting.

    Attributes
    ----------
    forgetting : μ in (0, 1]; the paper uses 0.99.
    eps_min : ε_min >= 0, threshold on ``|ε̃|`` below which θ and P are kept. An absolute
        threshold in the units of the (scaled) equation error: calibrate it
        (:func:`estimators.calibration.calibrate_eps_min`, docs/assumptions.md correction 9).
    """

    forgetting: float = 0.99
    eps_min: float

    def __post_init__(self) -> None:
        super().__post_init__()
        _unit_interval(self, "forgetting")
        _non_negative(self, "eps_min")

    @property
    def gamma(self) -> float:
        """Per-sample forgetting factor γ."""
        return self.gamma_of(self.forgetting)

    def _kernel(self) -> tuple[int, float, float, float, float]:
        return KIND_LAE, self.forgetting, self.forgetting, 0.0, self.eps_min


@dataclass(frozen=True, kw_only=True)
class LaeVffSettings(_CommonSettings):
    """LAE with a variable forgetting factor (LAE+VFF).

    Attributes
    ----------
    eps_min : ε_min >= 0, as in :class:`LaeSettings`.
    kappa : κ >= 0: ``μ = μ1`` when ``|ε_k| > κ``, else ``μ2``.
    forgetting_fast : μ1 in (0, 1], the paper's 0.8 (fast tracking after a change).
    forgetting_slow : μ2 in (0, 1], the paper's 0.99 (smooth steady state).
    """

    eps_min: float
    kappa: float
    forgetting_fast: float = 0.8
    forgetting_slow: float = 0.99

    def __post_init__(self) -> None:
        super().__post_init__()
        _non_negative(self, "eps_min")
        _non_negative(self, "kappa")
        _unit_interval(self, "forgetting_fast")
        _unit_interval(self, "forgetting_slow")

    def _kernel(self) -> tuple[int, float, float, float, float]:
        return KIND_LAE_VFF, self.forgetting_slow, self.forgetting_fast, self.kappa, self.eps_min


AlgorithmSettings = LseSettings | LaeSettings | LaeVffSettings


def initial_state(theta0: np.ndarray, P0: np.ndarray | float) -> AlgorithmState:
    """A fresh :class:`AlgorithmState`.

    Parameters
    ----------
    theta0 : (n_p,) initial estimate.
    P0 : (n_p, n_p) symmetric positive definite matrix, or a positive scalar p0 for ``p0 I``.

    Raises
    ------
    ValueError : non-finite θ0, or P0 not symmetric positive definite.
    """
    theta = np.array(theta0, dtype=float).reshape(-1)
    if not np.all(np.isfinite(theta)):
        raise ValueError(f"theta0 must be finite, got {theta0!r}")
    if np.ndim(P0) == 0:
        p0 = float(P0)
        if not (math.isfinite(p0) and p0 > 0):
            raise ValueError(f"P0 must be a positive finite scalar or an SPD matrix, got {P0!r}")
        P = p0 * np.eye(theta.size)
    else:
        P = np.array(P0, dtype=float)
        if P.shape != (theta.size, theta.size):
            raise ValueError(f"P0 must have shape ({theta.size}, {theta.size}), got {P.shape}")
        if not np.all(np.isfinite(P)) or not np.array_equal(P, P.T) or not _is_spd(P):
            raise ValueError("P0 must be a finite, exactly symmetric, positive definite matrix")
    return AlgorithmState(theta=theta, P=P)


@numba.njit(cache=True)
def _is_spd(P: np.ndarray) -> bool:
    """Cholesky test: True when P (assumed symmetric) is positive definite and finite."""
    return _is_spd_work(P, np.zeros(P.shape))


@numba.njit(cache=True)
def _is_spd_work(P: np.ndarray, L: np.ndarray) -> bool:
    """:func:`_is_spd` with the (n, n) work matrix ``L`` given (it is overwritten)."""
    n = P.shape[0]
    # every entry read below is written first (the lower triangle, column by column)
    for j in range(n):
        s = P[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not (s > 0.0) or not np.isfinite(s):
            return False
        L[j, j] = math.sqrt(s)
        for i in range(j + 1, n):
            t = P[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / L[j, j]
    return True


@numba.njit(cache=True)
def _step_work(
    theta: np.ndarray,
    P: np.ndarray,
    counters: np.ndarray,
    phi: np.ndarray,
    y: float,
    a: AlgorithmConstants,
    w: StepWork,
) -> tuple[float, float, int]:
    """:func:`_step` with its work arrays ``w`` given: the compiled estimator loop allocates
    nothing per sample."""
    g, new_theta, new_P, L = w.g, w.new_theta, w.new_P, w.L
    n = theta.size
    counters[COUNT_SAMPLES] += 1
    # skip non-finite samples: they never reach θ or P
    finite = np.isfinite(y)
    for i in range(n):
        finite = finite and np.isfinite(phi[i])
    if not finite:
        counters[COUNT_SKIPPED] += 1
        return np.nan, np.nan, _SKIPPED
    # Table 1: a-priori prediction error ε_k = y_k − φ_kᵀ θ_(k−1)
    eps = y
    for i in range(n):
        eps -= phi[i] * theta[i]
    # Table 1, LAE+VFF: decide μ (μ1 if |ε_k| > κ else μ2), γ_k = μ^T
    mu = a.mu_slow
    if a.kind == KIND_LAE_VFF and abs(eps) > a.kappa:
        mu = a.mu_fast
    gamma = mu**a.exponent
    # g = P_(k−1) φ_k and s = φ_kᵀ P_(k−1) φ_k
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += P[i, j] * phi[j]
        g[i] = acc
    s = 0.0
    for i in range(n):
        s += phi[i] * g[i]
    if a.kind == KIND_LSE:
        # Table 1, LSE: denominator γ + φᵀ P φ
        den = gamma + s
    else:
        # Table 1, LAE: a-posteriori error ε̃_k = ε_k − (1/γ_k) φᵀ P φ sgn(ε_k)
        sgn = 0.0
        if eps > 0.0:
            sgn = 1.0
        elif eps < 0.0:
            sgn = -1.0
        eps_post = eps - s / gamma * sgn
        # Table 1, LAE: IV vector ξ_k = φ_k / |ε̃_k| if |ε̃_k| >= ε_min, else keep θ and P
        if not np.isfinite(eps_post):
            den = np.nan
        elif abs(eps_post) < a.eps_min or (s == 0.0 and eps_post == 0.0):
            counters[COUNT_HELD] += 1
            return eps, gamma, _HELD
        else:
            # |ε̃| (γ + φᵀ P ξ) = γ |ε̃| + φᵀ P φ
            den = gamma * abs(eps_post) + s
    if not (den > 0.0) or not np.isfinite(den):
        for i in range(n):
            for j in range(n):
                P[i, j] = a.p_reset if i == j else 0.0
        counters[COUNT_RESETS] += 1
        return eps, gamma, _RESET
    # Table 1: generate the estimate θ_k = θ_(k−1) + P ξ ε / (γ + φᵀ P ξ)
    ratio = eps / den
    for i in range(n):
        new_theta[i] = theta[i] + g[i] * ratio
    # Table 1: update the covariance P_k = (P − P ξ φᵀ P / (γ + φᵀ P ξ)) / γ, as (P − g gᵀ/den)/γ
    for i in range(n):
        for j in range(n):
            new_P[i, j] = (P[i, j] - g[i] * g[j] / den) / gamma
    finite = True
    for i in range(n):
        finite = finite and np.isfinite(new_theta[i])
    if not finite or not _is_spd_work(new_P, L):
        for i in range(n):
            for j in range(n):
                P[i, j] = a.p_reset if i == j else 0.0
        counters[COUNT_RESETS] += 1
        return eps, gamma, _RESET
    theta[:] = new_theta
    P[:, :] = new_P
    counters[COUNT_UPDATES] += 1
    # guard: bound trace(P)
    trace = 0.0
    for i in range(n):
        trace += P[i, i]
    if trace > a.trace_max:
        scale = a.trace_max / trace
        for i in range(n):
            for j in range(n):
                P[i, j] *= scale
        counters[COUNT_CLAMPS] += 1
        return eps, gamma, _CLAMPED
    return eps, gamma, _UPDATED


@numba.njit(cache=True)
def _step(
    theta: np.ndarray,
    P: np.ndarray,
    counters: np.ndarray,
    phi: np.ndarray,
    y: float,
    a: AlgorithmConstants,
) -> tuple[float, float, int]:
    """One update of θ, P (in place) and the counters (``COUNT_*``); returns (ε, γ, event)."""
    n = theta.size
    w = StepWork(np.zeros(n), np.empty(n), np.empty((n, n)), np.zeros((n, n)))
    return _step_work(theta, P, counters, phi, y, a, w)


@numba.njit(cache=True)
def _run(
    theta: np.ndarray,
    P: np.ndarray,
    counters: np.ndarray,
    Phi: np.ndarray,
    Y: np.ndarray,
    a: AlgorithmConstants,
    out: RunOutput,
) -> None:
    """:func:`_step` over the rows of ``Phi`` and ``Y``; one row of ``out`` per sample."""
    for k in range(Y.size):
        eps, gamma, event = _step(theta, P, counters, Phi[k], Y[k], a)
        out.theta[k] = theta
        out.error[k] = eps
        out.gamma[k] = gamma
        out.event[k] = event


def _unpack(state: AlgorithmState) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    theta = np.array(state.theta, dtype=float)
    P = np.array(state.P, dtype=float)
    if theta.ndim != 1 or P.shape != (theta.size, theta.size):
        raise ValueError(f"state.theta {theta.shape} and state.P {P.shape} do not match")
    counters = np.array(state[2:], dtype=np.int64)
    return theta, P, counters


def _pack(theta: np.ndarray, P: np.ndarray, counters: np.ndarray) -> AlgorithmState:
    return AlgorithmState(theta, P, *(int(c) for c in counters))


def _args(settings: AlgorithmSettings) -> AlgorithmConstants:
    """The kernel constants of ``settings`` (TypeError for another type)."""
    if not isinstance(settings, LseSettings | LaeSettings | LaeVffSettings):
        raise TypeError(
            f"settings must be LseSettings, LaeSettings or LaeVffSettings, got {settings!r}"
        )
    kind, mu_slow, mu_fast, kappa, eps_min = settings._kernel()
    return AlgorithmConstants(
        kind,
        float(mu_slow),
        float(mu_fast),
        float(kappa),
        float(eps_min),
        float(settings._exponent()),
        float(settings.covariance_trace_max),
        float(settings.covariance_reset),
    )


def _check_phi(phi: np.ndarray, n: int) -> np.ndarray:
    phi = np.asarray(phi, dtype=float)
    if phi.shape != (n,):
        raise ValueError(f"phi must have shape ({n},), got {phi.shape}")
    return phi


def update(
    state: AlgorithmState, phi: np.ndarray, y: float, settings: AlgorithmSettings
) -> tuple[AlgorithmState, StepOutput]:
    """One sample of LSE, LAE or LAE+VFF, chosen by the type of ``settings``.

    Parameters
    ----------
    state : current :class:`AlgorithmState` (not modified).
    phi : (n_p,) regressor φ_k.
    y : regressand y_k.
    settings : :class:`LseSettings`, :class:`LaeSettings` or :class:`LaeVffSettings`.

    Returns
    -------
    new_state : :class:`AlgorithmState` (new arrays).
    output : :class:`StepOutput` (a-priori error, γ, event).
    """
    return update_scaled(state, phi, y, settings, 1.0)


def update_scaled(
    state: AlgorithmState,
    phi: np.ndarray,
    y: float,
    settings: AlgorithmSettings,
    threshold_scale: float,
) -> tuple[AlgorithmState, StepOutput]:
    """:func:`update` with ε_min and κ multiplied by ``threshold_scale`` (> 0) for this sample:
    thresholds that follow a measured noise floor (no effect on LSE; 1 is :func:`update`,
    exactly)."""
    theta, P, counters = _unpack(state)
    phi = _check_phi(phi, theta.size)
    a = _args(settings)
    a = a._replace(kappa=a.kappa * threshold_scale, eps_min=a.eps_min * threshold_scale)
    eps, gamma, event = _step(theta, P, counters, phi, float(y), a)
    return _pack(theta, P, counters), StepOutput(float(eps), float(gamma), int(event))


def lae_update(
    state: AlgorithmState, phi: np.ndarray, y: float, settings: LaeSettings
) -> tuple[AlgorithmState, StepOutput]:
    """Table 1, LAE: one sample. See :func:`update`."""
    if not isinstance(settings, LaeSettings):
        raise TypeError(f"lae_update needs LaeSettings, got {type(settings).__name__}")
    return update(state, phi, y, settings)


def lae_vff_update(
    state: AlgorithmState, phi: np.ndarray, y: float, settings: LaeVffSettings
) -> tuple[AlgorithmState, StepOutput]:
    """Table 1, LAE+VFF: one sample. See :func:`update`."""
    if not isinstance(settings, LaeVffSettings):
        raise TypeError(f"lae_vff_update needs LaeVffSettings, got {type(settings).__name__}")
    return update(state, phi, y, settings)


def run(
    state: AlgorithmState, Phi: np.ndarray, Y: np.ndarray, settings: AlgorithmSettings
) -> tuple[AlgorithmState, RunOutput]:
    """Batch form of :func:`update`: the same kernel over a block of samples.

    Parameters
    ----------
    state : state before the block (not modified).
    Phi : (N, n_p) regressors.
    Y : (N,) regressands.
    settings : algorithm settings.

    Returns
    -------
    new_state : state after the block; feeding the block in chunks gives the same state.
    outputs : :class:`RunOutput` with one row per sample.
    """
    theta, P, counters = _unpack(state)
    Phi = np.ascontiguousarray(Phi, dtype=float)
    Y = np.ascontiguousarray(Y, dtype=float).reshape(-1)
    if Phi.shape != (Y.size, theta.size):
        raise ValueError(f"Phi must have shape ({Y.size}, {theta.size}), got {Phi.shape}")
    out = RunOutput(
        theta=np.empty((Y.size, theta.size)),
        error=np.empty(Y.size),
        gamma=np.empty(Y.size),
        event=np.empty(Y.size, dtype=np.int8),
    )
    _run(theta, P, counters, Phi, Y, _args(settings), out)
    return _pack(theta, P, counters), out
