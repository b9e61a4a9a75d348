"""LQR design for Model 1 and Model 2, with a guard that keeps the last good gain.

The cost of Eq. 12 weighs the lateral displacement relative to the track and the yaw angle of
each wheelset:

    J = ∫ (y_LQᵀ Q y_LQ + uᵀ R u) dt,   y_LQ = [y − y_t, ψ] (Model 1) or
    y_LQ = [y_F − y_tF, ψ_F, y_R − y_tR, ψ_R] (Model 2),

with the paper's weights Q = diag(5, 10), R = 1e−12 (Model 1) and Q = diag(5, 10, 5, 10),
R = diag(1e−12, 1e−12) (Model 2). The control law is u = −K x_s (Eq. 13–14) on the
stabilisable states x_s (all but the track integrators y_t, which no input reaches;
docs/assumptions.md correction 10). The paper's Eq. 15 is the differential Riccati equation;
with slowly varying estimates the algebraic solution at each re-design is used.

Two designs are offered: ``"continuous"`` (the algebraic Riccati equation of the continuous
plant, as in the paper) and ``"sampled"`` (the exact sampled-data equivalent of the same
continuous cost for a torque held over each sample period, from Van Loan's block exponential,
solved with the discrete Riccati equation). Either gain is applied through a zero-order hold
at fs, so the guard checks the *sampled* closed loop.

References
----------
Van Loan, C. F. (1978). Computing integrals involving the matrix exponential. IEEE TAC 23(3).
"""

from __future__ import annotations

import contextlib
import enum
import functools
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import scipy.linalg

from railsim.jit import kernel
from railsim.models import LinearModel, build_model
from railsim.params import F_WHEEL_RANGE_N, ContactParams, VehicleParams

#: Indices, in the stabilisable state, of the outputs y_LQ that Q weighs.
LQ_OUTPUTS = {1: (1, 3), 2: (1, 3, 5, 7)}
PAPER_Q = {1: (5.0, 10.0), 2: (5.0, 10.0, 5.0, 10.0)}
PAPER_R = 1.0e-12
DESIGN_METHODS = ("continuous", "sampled")


@dataclass(frozen=True)
class LqrWeights:
    """Weights of Eq. 12.

    Attributes
    ----------
    q : diagonal of Q, one entry per element of y_LQ (m⁻² for displacements, rad⁻² for angles).
    r : diagonal entry of R for each torque, (N m)⁻².
    """

    q: tuple[float, ...]
    r: float = PAPER_R

    def __post_init__(self) -> None:
        if any(not np.isfinite(v) or v < 0 for v in self.q):
            raise ValueError(f"LqrWeights.q must be non-negative and finite, got {self.q!r}")
        if not (np.isfinite(self.r) and self.r > 0):
            raise ValueError(f"LqrWeights.r must be positive, got {self.r!r}")

    @classmethod
    def paper(cls, model: int) -> LqrWeights:
        """The paper's weights for Model 1 or Model 2."""
        return cls(q=PAPER_Q[model], r=PAPER_R)


@dataclass(frozen=True)
class LqrDesign:
    """A state-feedback gain and the closed loop it gives.

    Attributes
    ----------
    K : (n_u, n_s) gain on the stabilisable states, u = −K x_s.
    A_closed : A − B K of the design plant (1/s); its eigenvalues are
        :attr:`continuous_poles`, computed when asked for (the guard needs only the sampled
        ones).
    sampled_poles : eigenvalues of Φ − Γ K with the torque held over T (dimensionless).
    method : ``"continuous"`` or ``"sampled"``.
    Phi, Gamma : the design plant sampled with the torque held over T,
        ``x_s,k+1 = Φ x_s,k + Γ u_k`` (the controllers predict a missing reading with it).
    newton_iterations : Lyapunov solves of the warm-started Newton–Kleinman iteration that
        gave K; 0 when scipy's Riccati solver did.
    """

    K: np.ndarray
    A_closed: np.ndarray
    sampled_poles: np.ndarray
    method: str
    Phi: np.ndarray
    Gamma: np.ndarray
    newton_iterations: int = 0

    @functools.cached_property
    def continuous_poles(self) -> np.ndarray:
        """Eigenvalues of A − B K of the design plant (1/s)."""
        return np.linalg.eigvals(self.A_closed)

    @property
    def sampled_spectral_radius(self) -> float:
        return float(np.max(np.abs(self.sampled_poles)))


def state_weight(model: int, weights: LqrWeights) -> tuple[np.ndarray, np.ndarray]:
    """``(Q_x, R)`` on the stabilisable states: Q_x = C_LQᵀ Q C_LQ."""
    n_s, n_u = (4, 1) if model == 1 else (12, 2)
    outputs = LQ_OUTPUTS[model]
    if len(weights.q) != len(outputs):
        raise ValueError(
            f"Model {model} needs {len(outputs)} entries of Q (one per y_LQ), got {len(weights.q)}"
        )
    Q = np.zeros((n_s, n_s))
    for idx, q in zip(outputs, weights.q, strict=True):
        Q[idx, idx] = q
    return Q, weights.r * np.eye(n_u)


def zoh(A: np.ndarray, B: np.ndarray, T: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation: Φ = e^{AT}, Γ = ∫₀ᵀ e^{Aτ} dτ B."""
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A
    M[:n, n:] = B
    E = scipy.linalg.expm(M * T)
    return E[:n, :n], E[:n, n:]


def sampled_cost(
    A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, T: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Exact discrete equivalent of ∫ xᵀQx + uᵀRu over one held sample (Van Loan 1978).

    Returns
    -------
    Phi, Gamma, Q_d, R_d, N_d : with the per-sample cost xᵀQ_d x + 2 xᵀN_d u + uᵀR_d u.
    """
    n, m = B.shape
    At = np.zeros((n + m, n + m))
    At[:n, :n] = A
    At[:n, n:] = B
    Qt = scipy.linalg.block_diag(Q, R)
    k = n + m
    M = np.zeros((2 * k, 2 * k))
    M[:k, :k] = -At.T
    M[:k, k:] = Qt
    M[k:, k:] = At
    E = scipy.linalg.expm(M * T)
    G22 = E[k:, k:]
    W = G22.T @ E[:k, k:]
    W = 0.5 * (W + W.T)
    return G22[:n, :n], G22[:n, n:], W[:n, :n], W[n:, n:], W[:n, n:]


def design_lqr(
    plant: LinearModel,
    model: int,
    weights: LqrWeights,
    sample_period_s: float,
    method: str = "continuous",
    K0: np.ndarray | None = None,
) -> LqrDesign:
    """Design the LQR of Eq. 12–14 on the stabilisable states of ``plant``.

    Parameters
    ----------
    plant : the (estimated) model the gain is designed for.
    model : 1 or 2, which fixes the y_LQ of Eq. 12.
    weights : :class:`LqrWeights`, e.g. ``LqrWeights.paper(model)``.
    sample_period_s : T, the period the gain is applied at through a zero-order hold.
    method : ``"continuous"`` (CARE, the paper) or ``"sampled"`` (DARE of the exact
        sampled-data cost).
    K0 : (n_u, n_s) warm start of the continuous design, e.g. the gain of the previous
        design: the CARE is solved by :func:`care_newton` from it when A − B K0 is stable,
        and by scipy's ``solve_continuous_are`` otherwise (or when the iteration fails).
        Ignored by the sampled design.

    Raises
    ------
    ValueError : an unknown method; numpy/scipy ``LinAlgError`` if the Riccati solve fails.
    """
    if method not in DESIGN_METHODS:
        raise ValueError(f"LQR method must be one of {DESIGN_METHODS}, got {method!r}")
    A, B = plant.reduced()
    Q, R = state_weight(model, weights)
    if method == "continuous":
        # Eq. 15 at steady state: AᵀP + PA − P B R⁻¹ Bᵀ P + Q = 0;  K = R⁻¹ Bᵀ P (Eq. 14)
        iterations = 0
        if K0 is not None:
            with contextlib.suppress(np.linalg.LinAlgError):  # not stabilising: scipy's
                _, K, iterations = care_newton(A, B, Q, R, K0)
        if iterations == 0:
            P = scipy.linalg.solve_continuous_are(A, B, Q, R)
            K = np.linalg.solve(R, B.T @ P)
        Phi, Gamma = zoh(A, B, sample_period_s)
    else:
        iterations = 0
        Phi, Gamma, Qd, Rd, Nd = sampled_cost(A, B, Q, R, sample_period_s)
        P = scipy.linalg.solve_discrete_are(Phi, Gamma, Qd, Rd, s=Nd)
        # K = (R_d + Γᵀ P Γ)⁻¹ (Γᵀ P Φ + N_dᵀ)
        K = np.linalg.solve(Rd + Gamma.T @ P @ Gamma, Gamma.T @ P @ Phi + Nd.T)
    return LqrDesign(
        K=K,
        A_closed=A - B @ K,
        sampled_poles=np.linalg.eigvals(Phi - Gamma @ K),
        method=method,
        Phi=Phi,
        Gamma=Gamma,
        newton_iterations=iterations,
    )


def care_newton(
    A: np.ndarray,
    B: np.ndarray,
    Q: np.ndarray,
    R: np.ndarray,
    K0: np.ndarray,
    *,
    rtol: float = 1e-10,
    max_iter: int = 12,
) -> tuple[np.ndarray, np.ndarray, int]:
    """The continuous algebraic Riccati equation by Newton–Kleinman, warm-started at ``K0``.

    Each iteration solves one Lyapunov equation (compiled, see :func:`_lyapunov_symmetric`),

        (A − B K_i)ᵀ P_(i+1) + P_(i+1) (A − B K_i) = −(Q + K_iᵀ R K_i),
        K_(i+1) = R⁻¹ Bᵀ P_(i+1);

    from a stabilising ``K0`` every iterate stabilises and the iteration converges
    quadratically to the stabilising solution (Kleinman 1968), in a few steps from the gain of
    a neighbouring design (a re-design after a small change of the estimates).

    Parameters
    ----------
    A, B : (n, n) and (n, m) plant on the stabilisable states.
    Q, R : (n, n) state and (m, m) input weights of the cost ∫ xᵀQx + uᵀRu dt.
    K0 : (m, n) initial gain; A − B K0 must be stable (every eigenvalue with Re < 0).
    rtol : converged once ``max |P_(i+1) − P_i| <= rtol · max |P_(i+1)|``. The change
        measures the error of P_i; convergence being quadratic, that of P_(i+1) is about its
        square, i.e. at the rounding floor of the Lyapunov solve (1e−13 to 1e−12 relative on
        Model 2, so a tolerance that low would stall).
    max_iter : at most this many Lyapunov solves.

    Returns
    -------
    (P, K, iterations) : the solution, its gain R⁻¹BᵀP and the number of Lyapunov solves.

    Raises
    ------
    numpy.linalg.LinAlgError : ``A − B K0`` is not stable, a non-finite iterate, or no
        convergence within ``max_iter`` solves (the caller falls back to scipy's CARE).

    References
    ----------
    D. L. Kleinman, "On an iterative technique for Riccati equation computations", IEEE TAC
    13(1), 1968.
    """
    A = np.ascontiguousarray(A, dtype=float)
    B = np.ascontiguousarray(B, dtype=float)
    K0 = np.ascontiguousarray(K0, dtype=float)
    if not np.all(np.isfinite(K0)) or np.max(np.linalg.eigvals(A - B @ K0).real) >= 0.0:
        raise np.linalg.LinAlgError("Newton-Kleinman: A - B K0 is not stable")
    Q = np.ascontiguousarray(Q, dtype=float)
    R = np.ascontiguousarray(R, dtype=float)
    R_inv_Bt = np.ascontiguousarray(np.linalg.solve(R, B.T))
    P, K, iterations = _newton_kleinman(A, B, Q, R, R_inv_Bt, K0, rtol, max_iter)
    if iterations < 0:
        raise np.linalg.LinAlgError(
            f"Newton-Kleinman did not converge in {max_iter} Lyapunov solves"
        )
    return P, K, iterations


@kernel
def _lyapunov_symmetric(F, C):  # pragma: no cover
    """The symmetric P with ``Fᵀ P + P F = −C`` (C symmetric), by a direct solve.

    With the row-major vec, ``vec(Fᵀ P + P F) = (Fᵀ ⊗ I + I ⊗ Fᵀ) vec P``; folded onto the
    n(n+1)/2 unknowns P_ij (i ≤ j) and the equations i ≤ j, LAPACK's LU with partial
    pivoting (``gesv``, as numpy calls it) solves them: 78 unknowns for n = 12. Written with
    whole-array operations so that the plain-Python run costs little more than the compiled;
    each coefficient is a sum of at most two entries of F, so it has the same bits either
    way.
    """
    n = F.shape[0]
    m = n * (n + 1) // 2
    rows = np.empty(m, dtype=np.int64)  # flat index i·n + j of each (i ≤ j)
    mirror = np.empty(m, dtype=np.int64)  # flat index j·n + i
    off = np.empty(m)  # 1 off the diagonal, 0 on it
    index = np.empty(n * n, dtype=np.int64)  # flat index -> unknown
    r = 0
    for i in range(n):
        for j in range(i, n):
            rows[r] = i * n + j
            mirror[r] = j * n + i
            off[r] = 1.0 if j > i else 0.0
            index[i * n + j] = r
            index[j * n + i] = r
            r += 1
    Ft = np.ascontiguousarray(F.T)
    full = np.zeros((n, n, n, n))
    for i in range(n):
        full[i, :, i, :] += Ft  # I ⊗ Fᵀ
    for j in range(n):
        full[:, j, :, j] += Ft  # Fᵀ ⊗ I
    lower = full.reshape(n * n, n * n)[rows]
    # the coefficient of P_ij (i < j) is that of vec entry (i, j) plus that of (j, i)
    M = lower[:, rows] + lower[:, mirror] * off
    x = np.linalg.solve(M, -C.ravel()[rows])
    return x[index].reshape(n, n)


@kernel
def _newton_kleinman(A, B, Q, R, R_inv_Bt, K0, rtol, max_iter):  # pragma: no cover
    """The iteration of :func:`care_newton`: ``(P, K, iterations)``, iterations −1 when it
    did not converge or an iterate is not finite."""
    n = A.shape[0]
    K = K0.copy()
    P = np.zeros((n, n))
    for i in range(1, max_iter + 1):
        # Kleinman 1968: F_i = A − B K_i,  C_i = Q + K_iᵀ R K_i
        F = A - B @ K
        C = Q + np.ascontiguousarray(K.T) @ (R @ K)
        # F_iᵀ P_(i+1) + P_(i+1) F_i = −C_i;  K_(i+1) = R⁻¹ Bᵀ P_(i+1)
        P_new = _lyapunov_symmetric(F, C)
        if not np.all(np.isfinite(P_new)):
            return P_new, K, -1
        K = R_inv_Bt @ P_new
        change = np.max(np.abs(P_new - P))
        P = P_new
        if change <= rtol * np.max(np.abs(P)):
            return P, K, i
    return P, K, -1


@dataclass(frozen=True)
class GuardSettings:
    """What the guard accepts before a gain may reach the actuator.

    Attributes
    ----------
    f_range_N : plausible range of f11 and f22; outside it an estimate is refused.
        Default: twice as wide as the paper's [5, 10] MN on each side in ratio, [2.5, 20] MN.
    conicity_range : plausible range of λ. Default [0.01, 1.0].
    max_spectral_radius : the sampled closed loop of the design plant must have every pole
        inside this radius (strictly below 1 gives a stability margin). Default 0.999.
    """

    f_range_N: tuple[float, float] = (F_WHEEL_RANGE_N[0] / 2.0, F_WHEEL_RANGE_N[1] * 2.0)
    conicity_range: tuple[float, float] = (0.01, 1.0)
    max_spectral_radius: float = 0.999

    def __post_init__(self) -> None:
        lo, hi = self.f_range_N
        if not (0 < lo < hi):
            raise ValueError(
                f"GuardSettings.f_range_N must satisfy 0 < lo < hi, got {self.f_range_N!r}"
            )
        lo, hi = self.conicity_range
        if not (0 < lo < hi):
            raise ValueError(
                "GuardSettings.conicity_range must satisfy 0 < lo < hi, "
                f"got {self.conicity_range!r}"
            )
        if not (0 < self.max_spectral_radius <= 1):
            raise ValueError(
                "GuardSettings.max_spectral_radius must be in (0, 1], "
                f"got {self.max_spectral_radius!r}"
            )


class Refusal(enum.StrEnum):
    """Why a proposed gain was refused (the value is the reason as logged and counted)."""

    NOT_VALID = "estimate not valid"
    NON_PHYSICAL = "non-physical estimate"
    IMPLAUSIBLE_F11 = "implausible f11"
    IMPLAUSIBLE_F22 = "implausible f22"
    IMPLAUSIBLE_CONICITY = "implausible conicity"
    RICCATI_FAILED = "riccati failed"
    UNSTABLE = "unstable sampled loop"


class GuardOutcome(NamedTuple):
    """What the guard (or the re-design scheduler) made of a proposal: unpacks as
    ``(accepted, reason)``, ``reason`` being ``"ok"`` or the :class:`Refusal`."""

    accepted: bool
    reason: Refusal | str

    @property
    def refusal(self) -> Refusal | None:
        """The reason of a refusal, None for an accepted gain."""
        return None if self.accepted else Refusal(self.reason)

    def message(self) -> str:
        """The event text of a refusal: ``"gain refused: REASON; last good gain kept"``."""
        return f"gain refused: {self.reason}; last good gain kept"


ACCEPTED = GuardOutcome(True, "ok")


@dataclass
class GainGuard:
    """Designs gains from (estimated) contact parameters and refuses unsafe ones.

    A proposal is refused, and the last good gain kept, when any estimate is non-finite,
    non-positive or outside the plausible ranges, when the Riccati solve fails, or when the
    sampled closed loop of the design plant is not stable within the margin. Every refusal is
    counted by reason.

    With ``warm_start`` (the default) a continuous design starts Newton–Kleinman from the last
    accepted gain (:func:`design_lqr` with ``K0``), which agrees with scipy's CARE to rounding
    and costs a few Lyapunov solves; the first design, and any whose warm start does not
    stabilise the new plant, is scipy's.
    """

    model: int
    vehicle: VehicleParams
    sample_period_s: float
    weights: LqrWeights
    method: str = "continuous"
    settings: GuardSettings = field(default_factory=GuardSettings)
    warm_start: bool = True
    design: LqrDesign | None = None
    accepted: int = 0
    refusals: dict[str, int] = field(default_factory=dict)
    #: the outcome of the last proposal (None before the first)
    last: GuardOutcome | None = None

    def _refuse(self, reason: Refusal) -> GuardOutcome:
        self.refusals[reason.value] = self.refusals.get(reason.value, 0) + 1
        self.last = GuardOutcome(False, reason)
        return self.last

    def check_contacts(self, contacts: tuple[ContactParams, ...]) -> Refusal | None:
        """The reason these estimates are implausible, or None if they are plausible."""
        f_lo, f_hi = self.settings.f_range_N
        c_lo, c_hi = self.settings.conicity_range
        for c in contacts:
            for name, value, lo, hi in (
                ("f11", c.f11_N, f_lo, f_hi),
                ("f22", c.f22_N, f_lo, f_hi),
                ("conicity", c.conicity, c_lo, c_hi),
            ):
                if not (np.isfinite(value) and lo <= value <= hi):
                    return Refusal(f"implausible {name}")
        return None

    def propose(self, values: tuple[tuple[float, float, float], ...]) -> GuardOutcome:
        """Try a design from ``(f11_N, f22_N, conicity)`` per wheelset.

        Returns
        -------
        GuardOutcome : ``(accepted, reason)``, reason ``"ok"`` or the :class:`Refusal`; also
            kept as :attr:`last`.
        """
        for f11, f22, lam in values:
            if not all(np.isfinite(v) and v > 0 for v in (f11, f22, lam)):
                return self._refuse(Refusal.NON_PHYSICAL)
        contacts = tuple(ContactParams(f11, f22, lam) for f11, f22, lam in values)
        reason = self.check_contacts(contacts)
        if reason is not None:
            return self._refuse(reason)
        try:
            plant = build_model(self.model, self.vehicle, contacts)
            K0 = self.design.K if self.warm_start and self.design is not None else None
            design = design_lqr(
                plant, self.model, self.weights, self.sample_period_s, self.method, K0
            )
        except (np.linalg.LinAlgError, ValueError):
            return self._refuse(Refusal.RICCATI_FAILED)
        if not np.all(np.isfinite(design.K)):
            return self._refuse(Refusal.RICCATI_FAILED)
        if design.sampled_spectral_radius >= self.settings.max_spectral_radius:
            return self._refuse(Refusal.UNSTABLE)
        self.design = design
        self.accepted += 1
        self.last = ACCEPTED
        return ACCEPTED

    @property
    def refused(self) -> int:
        return sum(self.refusals.values())

    @property
    def K(self) -> np.ndarray:
        if self.design is None:
            raise RuntimeError("no gain has been accepted yet")
        return self.design.K
