"""The compiled path of the EKF: gate, measurement update, exact ZOH prediction with its
θ-sensitivity and the Van Loan process noise, recoveries and counters in one allocation-free
loop.

:func:`ekf_run` does, per sample, what :func:`estimators.ekf.ekf_step` spells out with
``scipy.linalg.expm`` and numpy; ``tests/test_ekf_kernel.py`` checks that both give the same
estimates, x, P and counters to 1e−12 relative. Each function is a :func:`railsim.jit.kernel`:
compiled by numba *without* ``fastmath`` at its first call, plain Python inside
:func:`railsim.jit.as_python`.

The exponentials
----------------
The reference takes two dense exponentials per sample: the (8·4 + 5)-square block matrix of
the transition and its θ-sensitivities, and the 16-square Van Loan matrix. Here both come
from the same scaling and squaring with the [13/13] Padé approximant (Higham 2005; the
threshold θ₁₃ = 4.74 of Al-Mohy & Higham 2009 for the Fréchet derivative), evaluated on the
blocks:

* the 13-square ``Z = [[A, B], [0, 0]] T`` gives ``r(Z)`` and, by ``s`` squarings,
  ``e^(ZT) = [[Φ, Γ], [0, I]]``;
* the sensitivity blocks of the large matrix ``M`` (``Z`` on the diagonal,
  ``E_i = ∂[A, B]/∂θ_i T`` below it: B is linear in θ too) are the Fréchet derivatives of the
  exponential at ``Z`` in the directions ``E_i``, and only their product with
  ``w = [ξ; v]`` is needed: ``r(M) [w; 0]`` is taken with matrix–vector products by ``M``
  and block forward substitution with the LU factors of ``q(Z)``, once per ``2^s``
  sub-step (``e^M = (e^(M/2^s))^(2^s)``; beyond :data:`MAX_VECTOR_SQUARINGS` squarings, as
  matrices formed column by column and squared);
* the Van Loan matrix ``[[−A, Q_c], [0, Aᵀ]] T`` is block upper triangular: its Padé
  approximant is evaluated with 8-square blocks (the off-diagonal block by the product rule,
  as the Fréchet derivative of Al-Mohy & Higham) and squared blockwise.

The matrices are first balanced by a fixed power-of-two diagonal (``Constants.balance``; exact),
which brings ‖Z‖₁ from 4 to about 1 at the nominal contact. The degree is 13 and
``s = max(0, ⌈log₂(‖·‖₁ / θ₁₃)⌉)`` for every step size, so the result is the exponential to
rounding, as ``scipy.linalg.expm`` gives it, not an approximation of order T^k.

The arguments are grouped: :class:`Constants` (what the settings imply, built once per
settings by :func:`estimators.ekf.kernel_constants`), :class:`KernelState` (the learned
state, updated in place), :class:`Work` (scratch arrays) and the block of ``IN_*`` columns.
Named indices (``IN_*``, ``COEF_*``, ``FLAG_*``, ``COUNT_*``, ``RUN_*``) replace positional
codes.

References
----------
N. J. Higham, SIAM J. Matrix Anal. Appl. 26(4), 2005 (scaling and squaring); A. H. Al-Mohy
and N. J. Higham, SIAM J. Matrix Anal. Appl. 30(4), 2009 (Fréchet derivative, Algorithm
6.4); C. F. Van Loan, IEEE TAC 23(3), 1978.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from railsim.jit import kernel

# --- input columns of a block
IN_LATERAL_VELOCITY, IN_DISPLACEMENT, IN_YAW_RATE, IN_YAW_ANGLE = 0, 1, 2, 3  # z, in order
IN_TORQUE, IN_BODY_VELOCITY, IN_BODY_YAW_RATE = 4, 5, 6
IN_BODY_DISPLACEMENT, IN_BODY_YAW_ANGLE, IN_CURVATURE, IN_CANT, IN_AXLE = 7, 8, 9, 10, 11
N_INPUTS = 12

# --- sizes (estimators.ekf: N_DYN, N_PAR, N; measured channels, the last the suspension force
# z_F; inputs [u, w_B, κ, θ_c, x_a κ], of which the first N_HELD must be finite to predict, the
# curve's being 0 when unknown)
N_DYN, N_PAR, N_MEAS, N_U, N_HELD = 9, 3, 5, 5, 2
MEAS_FORCE = 4
N = N_DYN + N_PAR
N_AUG = N_DYN + N_U  # ξ and the held inputs
#: slots of KernelState.nan_runs after the measured channels
RUN_TORQUE, RUN_BODY = 5, 6
N_RUNS = 7

# --- Constants.coef
COEF_T = 0  # sample period, s
COEF_Q_THETA = 1  # random-walk variance of each scaled θ per sample
COEF_GATE = 2  # innovation gate, standard deviations (inf: off)
COEF_GATE_WEIGHT = 3  # 1 / gate_memory_samples
COEF_F_REF = 4  # f_ref, N
COEF_CONICITY_REF = 5  # λ_ref
COEF_LATERAL_STIFFNESS = 6  # K_l, N/m (z_F)
N_COEF = 7

# --- Constants.flags
FLAG_MIN_SAMPLES = 0
FLAG_RELEASE_SAMPLES = 1
FLAG_SUSPENSION_CHANNEL = 2  # 1: z_F is measured (EkfSettings.suspension_channel)
N_FLAGS = 3

# --- KernelState.counts (the integer fields of estimators.ekf.EkfState)
COUNT_SAMPLES, COUNT_UPDATES, COUNT_SKIPPED, COUNT_STARTED = 0, 1, 2, 3
COUNT_REJECTED, COUNT_RELEASES, COUNT_RECOVERIES = 4, 5, 6
N_COUNTS = 7
#: EkfState field of each COUNT_* slot
COUNT_FIELDS = (
    "samples", "updates", "skipped", "started", "rejected", "gate_releases", "recoveries",
)  # fmt: skip

#: columns of the ``out`` array of :func:`ekf_run`
OUT_COLUMNS = ("f11_hat_N", "f22_hat_N", "f_wheel_hat_N", "conicity_hat", "valid")
#: columns of the ``se`` array of :func:`ekf_run`:
#: :data:`estimators.base.STANDARD_ERROR_FIELDS` (in N, N and dimensionless)

#: [13/13] Padé coefficients of the exponential, b_0 … b_13 (Higham 2005, Table 2.3 of
#: scipy's ``expm``)
PADE = np.array((
    64764752532480000.0, 32382376266240000.0, 7771770303897600.0, 1187353796428800.0,
    129060195264000.0, 10559470521600.0, 670442572800.0, 33522128640.0, 1323241920.0,
    40840800.0, 960960.0, 16380.0, 182.0, 1.0,
))  # fmt: skip
#: ‖X‖₁ up to which r₁₃ gives e^X and its Fréchet derivative to unit roundoff (Al-Mohy &
#: Higham 2009, Table 6.1)
THETA_13 = 4.74
#: up to this many squarings the sensitivities are carried as vectors through the 2^s
#: sub-steps; beyond, as matrices through the squarings
MAX_VECTOR_SQUARINGS = 3


class Constants(NamedTuple):
    """What the settings imply (scaled units, as :func:`estimators.ekf._model`).

    Attributes
    ----------
    A0 : (N_DYN, N_DYN) θ-independent part of A.
    dA : (N_PAR, N_DYN, N_AUG) ∂[A, B]/∂θ in θ order (f11, f22, f11 λ): B is linear in θ
        too (the curving terms of the curve inputs).
    dA_nonzero : (n, 3) the (p, i, j) of the non-zero entries of dA (each ∂[A, B]/∂θ has one
        to three).
    B : (N_DYN, N_U) θ-independent part of the input matrix.
    Qc : (N_DYN, N_DYN) continuous process noise intensity of ξ.
    balance : (N_AUG,) powers of two ``d``: the exponentials are taken of the balanced
        ``D⁻¹ Z D`` (D = diag d), whose norm is some four times smaller (fewer squarings);
        scaling by a power of two is exact, so this changes the result by rounding only.
    R : (N_MEAS,) measurement variances.
    scale : (N_MEAS,) state scale of the measured channels.
    coef : (N_COEF,) the ``COEF_*`` numbers.
    flags : (N_FLAGS,) the ``FLAG_*`` integers.
    """

    A0: np.ndarray
    dA: np.ndarray
    dA_nonzero: np.ndarray
    B: np.ndarray
    Qc: np.ndarray
    balance: np.ndarray
    R: np.ndarray
    scale: np.ndarray
    coef: np.ndarray
    flags: np.ndarray


class KernelState(NamedTuple):
    """The learned state, updated in place (the fields of :class:`estimators.ekf.EkfState`).

    Attributes
    ----------
    x : (N,) scaled state.
    P : (N, N) its covariance.
    counts : (N_COUNTS,) ``COUNT_*``.
    nan_runs : (N_RUNS,) consecutive non-finite samples of z, the torque and the body.
    gate_runs : (N_MEAS,) consecutive rejections of each measured channel.
    innovation_scale : (N_MEAS,) running mean normalised squared innovation.
    """

    x: np.ndarray
    P: np.ndarray
    counts: np.ndarray
    nan_runs: np.ndarray
    gate_runs: np.ndarray
    innovation_scale: np.ndarray


# --- slots of Work.aug (N_AUG-square matrices)
AUG_Z, AUG_Z2, AUG_Z4, AUG_Z6, AUG_W1, AUG_Z1, AUG_W, AUG_U, AUG_V = 0, 1, 2, 3, 4, 5, 6, 7, 8
AUG_Q, AUG_R, AUG_TMP, AUG_ZT = 9, 10, 11, 12
N_AUG_SLOTS = 13
# --- slots of Work.dyn (N_DYN-square matrices; the Van Loan blocks X = −AT, Y = AᵀT, C = Q_c T)
DYN_A, DYN_X, DYN_X2, DYN_X4, DYN_X6, DYN_XW1, DYN_XZ1, DYN_XW, DYN_XU, DYN_XV = range(10)
DYN_Y, DYN_Y2, DYN_Y4, DYN_Y6, DYN_YW1, DYN_YZ1, DYN_YW, DYN_YU, DYN_YV = range(10, 19)
DYN_C, DYN_M2, DYN_M4, DYN_M6, DYN_L1, DYN_L2, DYN_LW, DYN_LU, DYN_LV = range(19, 28)
DYN_QX, DYN_QY, DYN_RX, DYN_RY, DYN_RC, DYN_TMP, DYN_TMP2, DYN_QD = range(28, 36)
N_DYN_SLOTS = 36
# --- slots of Work.big (N, N matrices)
BIG_F, BIG_T1, BIG_T2 = 0, 1, 2
N_BIG_SLOTS = 3


class Work(NamedTuple):
    """Scratch arrays (allocated once per estimator)."""

    aug: np.ndarray  # (N_AUG_SLOTS, N_AUG, N_AUG)
    dyn: np.ndarray  # (N_DYN_SLOTS, N_DYN, N_DYN)
    big: np.ndarray  # (N_BIG_SLOTS, N, N)
    piv_aug: np.ndarray  # (N_AUG,) pivots of the LU factors of q(Z)
    piv_dyn: np.ndarray  # (2, N_DYN) pivots of q(X), q(Y)
    vec: np.ndarray  # (4, 1 + N_PAR, N_AUG) [a; s_1; s_2; s_3] of a sub-step, p(M) of it,
    # the q(M) part, and scratch
    dE: np.ndarray  # (n,) the non-zero entries of E_i / 2^s (Constants.dA_nonzero)
    J: np.ndarray  # (N_DYN, N) Jacobian of the transition w.r.t. [ξ, θ]
    xi: np.ndarray  # (N_DYN,) predicted ξ
    y: np.ndarray  # (N_MEAS,) innovations, then those of the rows taken
    rows: np.ndarray  # (N_MEAS,) measured rows taken in the update
    S: np.ndarray  # (N_MEAS, N_MEAS) innovation covariance, then its LU factors
    piv_S: np.ndarray  # (N_MEAS,)
    K: np.ndarray  # (N_MEAS, N) Kᵀ
    x_new: np.ndarray  # (N,)
    col: np.ndarray  # (N_MEAS,) one column of Kᵀ
    z: np.ndarray  # (N_MEAS,)
    v: np.ndarray  # (N_U,)
    L: np.ndarray  # (N_PAR, N_AUG, N_AUG) Fréchet derivatives, when s > MAX_VECTOR_SQUARINGS
    xi_v: np.ndarray  # (N_AUG,) w = [ξ; v]


def work() -> Work:
    """Scratch arrays of one estimator."""
    return Work(
        np.zeros((N_AUG_SLOTS, N_AUG, N_AUG)), np.zeros((N_DYN_SLOTS, N_DYN, N_DYN)),
        np.zeros((N_BIG_SLOTS, N, N)), np.zeros(N_AUG, dtype=np.int64),
        np.zeros((2, N_DYN), dtype=np.int64), np.zeros((4, 1 + N_PAR, N_AUG)),
        np.zeros(N_PAR * N_DYN * N_AUG), np.zeros((N_DYN, N)),
        np.zeros(N_DYN), np.zeros(N_MEAS), np.zeros(N_MEAS, dtype=np.int64),
        np.zeros((N_MEAS, N_MEAS)), np.zeros(N_MEAS, dtype=np.int64), np.zeros((N_MEAS, N)),
        np.zeros(N), np.zeros(N_MEAS), np.zeros(N_MEAS), np.zeros(N_U),
        np.zeros((N_PAR, N_AUG, N_AUG)), np.zeros(N_AUG),
    )  # fmt: skip


# ---------------------------------------------------------------------------------------------
# Small dense linear algebra (loops in a fixed order; no BLAS, no allocation)


@kernel
def _matmul(a: np.ndarray, b: np.ndarray, out: np.ndarray) -> None:
    """out = a @ b (``out`` distinct from both)."""
    out[:, :] = 0.0
    _matmul_add(a, b, out)


@kernel
def _matmul_add(a: np.ndarray, b: np.ndarray, out: np.ndarray) -> None:
    """out += a @ b (``out`` distinct from both)."""
    m, p = a.shape[1], b.shape[1]
    for i in range(a.shape[0]):
        for k in range(m):
            aik = a[i, k]
            if aik != 0.0:
                for j in range(p):
                    out[i, j] += aik * b[k, j]


@kernel
def _times_transpose(a: np.ndarray, b: np.ndarray, out: np.ndarray) -> None:
    """out = a @ bᵀ (square, ``out`` distinct from both), row by row as sums of the rows of
    bᵀ: each entry sums in the order of k, without a chain of dependent additions."""
    n = a.shape[0]
    for i in range(n):
        for j in range(n):
            out[i, j] = 0.0
        for k in range(n):
            aik = a[i, k]
            for j in range(n):
                out[i, j] += aik * b[j, k]


@kernel
def _norm1(a: np.ndarray) -> float:
    """‖a‖₁, the largest column sum of |a| (NaN if an entry is NaN)."""
    best = 0.0
    for j in range(a.shape[1]):
        col = 0.0
        for i in range(a.shape[0]):
            col += abs(a[i, j])
        if not col <= best:
            best = col
    return best


@kernel
def _squarings(norm: float) -> int:
    """s of the scaling and squaring for ‖X‖₁ = ``norm`` (−1 if it is not finite)."""
    if not math.isfinite(norm):
        return -1
    if norm <= THETA_13:
        return 0
    return int(math.ceil(math.log2(norm / THETA_13)))


@kernel
def _lu(a: np.ndarray, piv: np.ndarray, n: int) -> bool:
    """LU factors of a[:n, :n] in place, partial pivoting (LAPACK getrf); False on a zero
    pivot (``numpy.linalg.solve`` raises then)."""
    for k in range(n):
        p, best = k, abs(a[k, k])
        for i in range(k + 1, n):
            if abs(a[i, k]) > best:
                p, best = i, abs(a[i, k])
        piv[k] = p
        if not best > 0.0:
            return False
        if p != k:
            for j in range(n):
                a[k, j], a[p, j] = a[p, j], a[k, j]
        for i in range(k + 1, n):
            f = a[i, k] / a[k, k]
            a[i, k] = f
            if f != 0.0:
                for j in range(k + 1, n):
                    a[i, j] -= f * a[k, j]
    return True


@kernel
def _lu_solve(lu: np.ndarray, piv: np.ndarray, b: np.ndarray, n: int) -> None:
    """b[:n] ← (LU)⁻¹ b[:n] for a vector ``b`` (factors of :func:`_lu`)."""
    for k in range(n):
        p = piv[k]
        if p != k:
            b[k], b[p] = b[p], b[k]
    for i in range(n):
        acc = b[i]
        for j in range(i):
            acc -= lu[i, j] * b[j]
        b[i] = acc
    for i in range(n - 1, -1, -1):
        acc = b[i]
        for j in range(i + 1, n):
            acc -= lu[i, j] * b[j]
        b[i] = acc / lu[i, i]


@kernel
def _lu_solve_matrix(lu: np.ndarray, piv: np.ndarray, b: np.ndarray) -> None:
    """b ← (LU)⁻¹ b, column by column (b square, of the size of ``lu``)."""
    n = lu.shape[0]
    for k in range(n):
        p = piv[k]
        if p != k:
            for j in range(b.shape[1]):
                b[k, j], b[p, j] = b[p, j], b[k, j]
    for i in range(n):
        for j in range(i):
            f = lu[i, j]
            if f != 0.0:
                for c in range(b.shape[1]):
                    b[i, c] -= f * b[j, c]
    for i in range(n - 1, -1, -1):
        for j in range(i + 1, n):
            f = lu[i, j]
            if f != 0.0:
                for c in range(b.shape[1]):
                    b[i, c] -= f * b[j, c]
        d = lu[i, i]
        for c in range(b.shape[1]):
            b[i, c] = b[i, c] / d


@kernel
def _pade_even(
    X: np.ndarray,
    X2: np.ndarray,
    X4: np.ndarray,
    X6: np.ndarray,
    W1: np.ndarray,
    Z1: np.ndarray,
    W: np.ndarray,
    U: np.ndarray,
    V: np.ndarray,
) -> None:
    """The powers and the odd (U) and even (V) parts of the [13/13] Padé approximant
    ``r(X) = (V − U)⁻¹ (V + U)`` (Higham 2005, Algorithm 2.3)::

        W1 = b13 X⁶ + b11 X⁴ + b9 X²,  W = X⁶ W1 + b7 X⁶ + b5 X⁴ + b3 X² + b1 I,  U = X W
        Z1 = b12 X⁶ + b10 X⁴ + b8 X²,  V = X⁶ Z1 + b6 X⁶ + b4 X⁴ + b2 X² + b0 I
    """
    b = PADE
    _matmul(X, X, X2)
    _matmul(X2, X2, X4)
    _matmul(X2, X4, X6)
    n = X.shape[0]
    for i in range(n):
        for j in range(n):
            W1[i, j] = b[13] * X6[i, j] + b[11] * X4[i, j] + b[9] * X2[i, j]
            Z1[i, j] = b[12] * X6[i, j] + b[10] * X4[i, j] + b[8] * X2[i, j]
            W[i, j] = b[7] * X6[i, j] + b[5] * X4[i, j] + b[3] * X2[i, j]
            V[i, j] = b[6] * X6[i, j] + b[4] * X4[i, j] + b[2] * X2[i, j]
        W[i, i] += b[1]
        V[i, i] += b[0]
    _matmul_add(X6, W1, W)
    _matmul(X, W, U)
    _matmul_add(X6, Z1, V)


@kernel
def _pade_quotient(U: np.ndarray, V: np.ndarray, q: np.ndarray, r: np.ndarray, piv) -> bool:
    """``q ← LU factors of V − U``, ``r ← (V − U)⁻¹ (V + U)``; False if V − U is singular."""
    n = U.shape[0]
    for i in range(n):
        for j in range(n):
            q[i, j] = V[i, j] - U[i, j]
            r[i, j] = V[i, j] + U[i, j]
    if not _lu(q, piv, n):
        return False
    _lu_solve_matrix(q, piv, r)
    return True


# ---------------------------------------------------------------------------------------------
# The transition


@kernel
def _m_times(c: Constants, w: Work, src: np.ndarray, dst: np.ndarray) -> None:
    """dst = M src for the scaled block matrix M (``Z`` on the diagonal, ``E_i`` below it),
    src and dst (1 + N_PAR, N_AUG): ``dst_0 = Z a``, ``dst_i = E_i a + Z s_i`` (the input
    rows of Z are 0, and so are the input entries of s_i). Column by column, from Zᵀ: each
    entry sums in the order of j, as a dot product would, but the entries of a column go
    side by side (no chain of dependent additions)."""
    ZT = w.aug[AUG_ZT]
    for blk in range(1 + N_PAR):
        for i in range(N_AUG):
            dst[blk, i] = 0.0
    for j in range(N_AUG):
        a = src[0, j]
        for i in range(N_DYN):
            dst[0, i] += ZT[j, i] * a
    for blk in range(1, 1 + N_PAR):
        for j in range(N_DYN):
            a = src[blk, j]
            for i in range(N_DYN):
                dst[blk, i] += ZT[j, i] * a
    nz = c.dA_nonzero
    for k in range(nz.shape[0]):
        p, i, j = nz[k, 0], nz[k, 1], nz[k, 2]
        dst[1 + p, i] += w.dE[k] * src[0, j]


@kernel
def _horner(c: Constants, w: Work, x: np.ndarray, out: np.ndarray, sign: float) -> None:
    """out = Σ_k (sign)^k b_k M^k x (Horner): p(M) x for sign = 1, q(M) x for sign = −1."""
    b = PADE
    tmp = w.vec[3]
    for blk in range(1 + N_PAR):
        for i in range(N_AUG):
            out[blk, i] = sign * b[13] * x[blk, i]  # (sign)^13 = sign
    for k in range(12, -1, -1):
        _m_times(c, w, out, tmp)
        ck = b[k] if k % 2 == 0 else sign * b[k]
        for blk in range(1 + N_PAR):
            for i in range(N_AUG):
                out[blk, i] = tmp[blk, i] + ck * x[blk, i]


@kernel
def _sensitivity_step(c: Constants, w: Work) -> None:
    """w.vec[0] ← r(M) w.vec[0] with the Padé approximant of the scaled M, by block forward
    substitution: ``q(M) y = p(M) x`` with ``q(M) = [[q(Z), 0], [Lq_i, q(Z)]]``."""
    x, px, qy = w.vec[0], w.vec[1], w.vec[2]
    _horner(c, w, x, px, 1.0)
    # y_0 = q(Z)⁻¹ (p x)_0
    for i in range(N_AUG):
        x[0, i] = px[0, i]
        for blk in range(1, 1 + N_PAR):
            x[blk, i] = 0.0
    _lu_solve(w.aug[AUG_Q], w.piv_aug, x[0], N_AUG)
    # (q(M) [y_0; 0])_i = Lq_i y_0
    _horner(c, w, x, qy, -1.0)
    # y_i = q(Z)⁻¹ ((p x)_i − Lq_i y_0)
    for blk in range(1, 1 + N_PAR):
        for i in range(N_AUG):
            x[blk, i] = px[blk, i] - qy[blk, i]
        _lu_solve(w.aug[AUG_Q], w.piv_aug, x[blk], N_AUG)


@kernel
def _sensitivity_matrices(c: Constants, w: Work, sq: int) -> None:
    """Many squarings: the Fréchet derivatives ``L_i`` of r at the scaled Z as matrices (the
    blocks of r(M) applied to each unit vector), squared with r(Z) as
    ``[[R, 0], [L_i, R]]² = [[R², 0], [L_i R + R L_i, R²]]``, then applied to ``w.vec[0]``."""
    vec, R, tmp = w.vec[0], w.aug[AUG_R], w.aug[AUG_TMP]
    wv = w.xi_v
    wv[:] = vec[0]
    for j in range(N_AUG):
        vec[:, :] = 0.0
        vec[0, j] = 1.0
        _sensitivity_step(c, w)
        for p in range(N_PAR):
            for i in range(N_AUG):
                w.L[p, i, j] = vec[1 + p, i]
    for _ in range(sq):
        for p in range(N_PAR):
            _matmul(w.L[p], R, tmp)
            _matmul_add(R, w.L[p], tmp)
            w.L[p, :, :] = tmp
        _matmul(R, R, tmp)
        R[:, :] = tmp
    for p in range(N_PAR):
        for i in range(N_AUG):
            acc = 0.0
            for j in range(N_AUG):
                acc += w.L[p, i, j] * wv[j]
            vec[1 + p, i] = acc


@kernel
def _van_loan(c: Constants, w: Work, T: float) -> bool:
    """Q_d = ∫_0^T e^(Aτ) Q_c e^(Aᵀτ) dτ into ``w.dyn[DYN_QD]`` (the balanced D⁻¹ A D in
    ``w.dyn[DYN_A]``), from ``G = exp([[−A, Q_c], [0, Aᵀ]] T)`` as ``Q_d = G_22ᵀ G_12``, the
    balanced way: ``Q_d = D Q_d' D`` with Q_d' of D⁻¹ A D and D⁻¹ Q_c D⁻¹; False if it
    fails."""
    d = w.dyn
    A = d[DYN_A]
    X, Y, C = d[DYN_X], d[DYN_Y], d[DYN_C]
    norm = _norm1(A) * T
    norm_inf = 0.0
    for i in range(N_DYN):
        row = 0.0
        for j in range(N_DYN):
            row += abs(A[i, j])
        norm_inf = max(norm_inf, row)
    s = _squarings(max(norm, norm_inf * T))
    if s < 0:
        return False
    h = T / 2.0**s
    for i in range(N_DYN):
        for j in range(N_DYN):
            X[i, j] = -(A[i, j] * h)
            Y[i, j] = A[j, i] * h
            C[i, j] = c.Qc[i, j] * h / (c.balance[i] * c.balance[j])
    _pade_even(X, d[DYN_X2], d[DYN_X4], d[DYN_X6], d[DYN_XW1], d[DYN_XZ1], d[DYN_XW],
               d[DYN_XU], d[DYN_XV])  # fmt: skip
    _pade_even(Y, d[DYN_Y2], d[DYN_Y4], d[DYN_Y6], d[DYN_YW1], d[DYN_YZ1], d[DYN_YW],
               d[DYN_YU], d[DYN_YV])  # fmt: skip
    # the upper blocks by the product rule: (PQ)_12 = P_11 Q_12 + P_12 Q_22
    M2, M4, M6 = d[DYN_M2], d[DYN_M4], d[DYN_M6]
    _matmul(X, C, M2)
    _matmul_add(C, Y, M2)  # (X²)_12
    _matmul(d[DYN_X2], M2, M4)
    _matmul_add(M2, d[DYN_Y2], M4)  # (X⁴)_12
    _matmul(d[DYN_X4], M2, M6)
    _matmul_add(M4, d[DYN_Y2], M6)  # (X⁶)_12
    b = PADE
    L1, L2, LW, LU, LV = d[DYN_L1], d[DYN_L2], d[DYN_LW], d[DYN_LU], d[DYN_LV]
    for i in range(N_DYN):
        for j in range(N_DYN):
            L1[i, j] = b[13] * M6[i, j] + b[11] * M4[i, j] + b[9] * M2[i, j]  # (W1)_12
            LW[i, j] = b[7] * M6[i, j] + b[5] * M4[i, j] + b[3] * M2[i, j]
            L2[i, j] = b[12] * M6[i, j] + b[10] * M4[i, j] + b[8] * M2[i, j]  # (Z1)_12
            LV[i, j] = b[6] * M6[i, j] + b[4] * M4[i, j] + b[2] * M2[i, j]
    _matmul_add(d[DYN_X6], L1, LW)
    _matmul_add(M6, d[DYN_YW1], LW)  # (W)_12
    _matmul(X, LW, LU)
    _matmul_add(C, d[DYN_YW], LU)  # (U)_12
    _matmul_add(d[DYN_X6], L2, LV)
    _matmul_add(M6, d[DYN_YZ1], LV)  # (V)_12
    QX, QY, RX, RY, RC = d[DYN_QX], d[DYN_QY], d[DYN_RX], d[DYN_RY], d[DYN_RC]
    if not _pade_quotient(d[DYN_YU], d[DYN_YV], QY, RY, w.piv_dyn[1]):
        return False
    if s == 0:
        # R_X is needed only for squaring; the LU factors of q(X) are
        for i in range(N_DYN):
            for j in range(N_DYN):
                QX[i, j] = d[DYN_XV][i, j] - d[DYN_XU][i, j]
        if not _lu(QX, w.piv_dyn[0], N_DYN):
            return False
    elif not _pade_quotient(d[DYN_XU], d[DYN_XV], QX, RX, w.piv_dyn[0]):
        return False
    # r_12 = q_11⁻¹ (p_12 − q_12 r_22), p_12 = V_12 + U_12, q_12 = V_12 − U_12
    tmp = d[DYN_TMP]
    for i in range(N_DYN):
        for j in range(N_DYN):
            RC[i, j] = LV[i, j] + LU[i, j]
            tmp[i, j] = LV[i, j] - LU[i, j]
    for i in range(N_DYN):
        for k in range(N_DYN):
            f = tmp[i, k]
            if f != 0.0:
                for j in range(N_DYN):
                    RC[i, j] -= f * RY[k, j]
    _lu_solve_matrix(QX, w.piv_dyn[0], RC)
    tmp2 = d[DYN_TMP2]
    for _ in range(s):
        # [[R_X, R_C], [0, R_Y]]²
        _matmul(RX, RC, tmp)
        _matmul_add(RC, RY, tmp)
        RC[:, :] = tmp
        _matmul(RX, RX, tmp2)
        RX[:, :] = tmp2
        _matmul(RY, RY, tmp2)
        RY[:, :] = tmp2
    # Q_d = G_22ᵀ G_12
    Q = d[DYN_QD]
    for i in range(N_DYN):
        for j in range(N_DYN):
            acc = 0.0
            for k in range(N_DYN):
                acc += RY[k, i] * RC[k, j]
            tmp[i, j] = acc
    for i in range(N_DYN):
        for j in range(N_DYN):
            Q[i, j] = 0.5 * (tmp[i, j] + tmp[j, i]) * (c.balance[i] * c.balance[j])
    return True


@kernel
def _transition(c: Constants, s: KernelState, w: Work) -> bool:
    """The exact ZOH step of ξ = x[:N_DYN] with the inputs ``w.v`` into ``w.xi``, its Jacobian
    w.r.t. [ξ, θ] into ``w.J`` and Q_d into ``w.dyn[DYN_QD]`` (``estimators.ekf._transition``);
    False if an exponential fails (non-finite or singular)."""
    T = c.coef[COEF_T]
    theta = s.x[N_DYN:]
    d = c.balance
    A = w.dyn[DYN_A]
    # A = A0 + θ_f11 A_f11 + θ_f22 A_f22 + θ_f11λ A_f11λ, balanced: D⁻¹ A D
    for i in range(N_DYN):
        for j in range(N_DYN):
            acc = 0.0
            for p in range(N_PAR):
                acc += theta[p] * c.dA[p, i, j]
            A[i, j] = (c.A0[i, j] + acc) * (d[j] / d[i])
    # Z = D⁻¹ [[A, B], [0, 0]] D T, scaled by 2^−s; B = B0 + Σ θ_p ∂B/∂θ_p
    Z = w.aug[AUG_Z]
    for i in range(N_AUG):
        for j in range(N_AUG):
            Z[i, j] = 0.0
    for i in range(N_DYN):
        for j in range(N_DYN):
            Z[i, j] = A[i, j] * T
        for j in range(N_U):
            acc = 0.0
            for p in range(N_PAR):
                acc += theta[p] * c.dA[p, i, N_DYN + j]
            Z[i, N_DYN + j] = (c.B[i, j] + acc) * T * (d[N_DYN + j] / d[i])
    sq = _squarings(_norm1(Z))
    if sq < 0:
        return False
    scale = 1.0 / 2.0**sq
    for i in range(N_DYN):
        for j in range(N_AUG):
            Z[i, j] *= scale
    nz = c.dA_nonzero
    for k in range(nz.shape[0]):
        p, i, j = nz[k, 0], nz[k, 1], nz[k, 2]
        w.dE[k] = c.dA[p, i, j] * T * scale * (d[j] / d[i])
    ZT = w.aug[AUG_ZT]
    for i in range(N_AUG):
        for j in range(N_AUG):
            ZT[j, i] = Z[i, j]
    a = w.aug
    _pade_even(Z, a[AUG_Z2], a[AUG_Z4], a[AUG_Z6], a[AUG_W1], a[AUG_Z1], a[AUG_W], a[AUG_U],
               a[AUG_V])  # fmt: skip
    if not _pade_quotient(a[AUG_U], a[AUG_V], a[AUG_Q], a[AUG_R], w.piv_aug):
        return False
    # sensitivities: [ξ; s_i](T) = (r(M))^(2^s) [w; 0], w = [ξ; v]
    vec = w.vec[0]
    for blk in range(1 + N_PAR):
        for i in range(N_AUG):
            vec[blk, i] = 0.0
    for i in range(N_DYN):
        vec[0, i] = s.x[i] / d[i]
    for j in range(N_U):
        vec[0, N_DYN + j] = w.v[j] / d[N_DYN + j]
    R, tmp = a[AUG_R], a[AUG_TMP]
    if sq <= MAX_VECTOR_SQUARINGS:
        for _ in range(2**sq):
            _sensitivity_step(c, w)
        # e^(ZT) = r(Z)^(2^s): Φ, Γ
        for _ in range(sq):
            _matmul(R, R, tmp)
            R[:, :] = tmp
    else:
        _sensitivity_matrices(c, w, sq)
    # x⁻ = Φ ξ + Γ v; J = [Φ, s_1, s_2, s_3] (D e^(D⁻¹ZD) D⁻¹ = e^Z)
    for i in range(N_DYN):
        acc = 0.0
        for j in range(N_DYN):
            phi = R[i, j] * (d[i] / d[j])
            acc += phi * s.x[j]
            w.J[i, j] = phi
        for j in range(N_U):
            acc += R[i, N_DYN + j] * (d[i] / d[N_DYN + j]) * w.v[j]
        w.xi[i] = acc
        for p in range(N_PAR):
            w.J[i, N_DYN + p] = vec[1 + p, i] * d[i]
    return _van_loan(c, w, T)


# ---------------------------------------------------------------------------------------------
# One sample


@kernel
def _all_finite(a: np.ndarray) -> bool:
    for v in a.flat:
        if not math.isfinite(v):
            return False
    return True


@kernel
def _measurement_update(c: Constants, s: KernelState, w: Work, n: int) -> bool:
    """Joseph-form update of x, P with the innovations ``w.y[:n]`` of ``w.rows[:n]``
    (``estimators.ekf._measurement_update``); False, x and P untouched, if it fails."""
    P, S, K = s.P, w.S, w.K
    rows = w.rows
    # S = H P⁻ Hᵀ + R
    for a in range(n):
        for b in range(n):
            S[a, b] = P[rows[a], rows[b]]
        S[a, a] += c.R[rows[a]]
    if not _lu(S, w.piv_S, n):
        return False
    # Kalman gain K = P⁻ Hᵀ S⁻¹: Kᵀ = S⁻¹ H P⁻ (P symmetric), column by column
    col = w.col
    for j in range(N):
        for a in range(n):
            col[a] = P[rows[a], j]
        _lu_solve(S, w.piv_S, col, n)
        for a in range(n):
            K[a, j] = col[a]
    # x = x⁻ + K y
    for i in range(N):
        acc = 0.0
        for a in range(n):
            acc += K[a, i] * w.y[a]
        w.x_new[i] = s.x[i] + acc
    # Joseph form: P = (I − K H) P⁻ (I − K H)ᵀ + K R Kᵀ
    F, T1, T2 = w.big[BIG_F], w.big[BIG_T1], w.big[BIG_T2]
    for i in range(N):
        for j in range(N):
            F[i, j] = 1.0 if i == j else 0.0
        for a in range(n):
            F[i, rows[a]] -= K[a, i]
    _matmul(F, P, T1)
    _times_transpose(T1, F, T2)
    for i in range(N):
        for j in range(N):
            kr = 0.0
            for a in range(n):
                kr += K[a, i] * c.R[rows[a]] * K[a, j]
            T2[i, j] = T2[i, j] + kr
    if not (_all_finite(w.x_new) and _all_finite(T2)):
        return False
    s.x[:] = w.x_new
    P[:, :] = T2
    return True


@kernel
def _predict(c: Constants, s: KernelState, w: Work) -> bool:
    """x⁻ = f(x, u), P⁻ = F P Fᵀ + Q; False, x and P untouched, if it fails."""
    if not _transition(c, s, w):
        return False
    F, T1, T2 = w.big[BIG_F], w.big[BIG_T1], w.big[BIG_T2]
    for i in range(N):
        for j in range(N):
            F[i, j] = w.J[i, j] if i < N_DYN else (1.0 if i == j else 0.0)
    _matmul(F, s.P, T1)
    _times_transpose(T1, F, T2)
    Qd = w.dyn[DYN_QD]
    q_theta = c.coef[COEF_Q_THETA]
    for i in range(N):
        for j in range(N):
            if i < N_DYN and j < N_DYN:
                T2[i, j] += Qd[i, j]
            elif i == j:
                T2[i, j] += q_theta
    for i in range(N):
        for j in range(i + 1):
            v = 0.5 * (T2[i, j] + T2[j, i])
            T2[i, j] = v
            T2[j, i] = v
    for i in range(N_DYN):
        w.x_new[i] = w.xi[i]
    for i in range(N_DYN, N):
        w.x_new[i] = s.x[i]
    if not (_all_finite(w.x_new) and _all_finite(T2)):
        return False
    s.x[:] = w.x_new
    s.P[:, :] = T2
    return True


@kernel
def _estimate(c: Constants, s: KernelState, out: np.ndarray) -> None:
    """(f11, f22, f_wheel, λ, valid) of the state into ``out`` (``estimators.ekf.contact_of``)."""
    f_ref = c.coef[COEF_F_REF]
    f11 = s.x[N_DYN] * f_ref
    f22 = s.x[N_DYN + 1] * f_ref
    lam = s.x[N_DYN + 2] / s.x[N_DYN] * c.coef[COEF_CONICITY_REF] if s.x[N_DYN] else math.nan
    f_wheel = 0.5 * (f11 + f22)
    physical = True
    for v in (f11, f22, f_wheel, lam):
        physical = physical and math.isfinite(v) and v > 0
    out[0], out[1], out[2], out[3] = f11, f22, f_wheel, lam
    valid = physical and s.counts[COUNT_UPDATES] >= c.flags[FLAG_MIN_SAMPLES]
    out[4] = 1.0 if valid else 0.0


@kernel
def _sqrt_or_nan(v: float) -> float:
    """√v, NaN for a negative (or NaN) v."""
    return math.sqrt(v) if v >= 0 else math.nan


@kernel
def _standard_errors(c: Constants, s: KernelState, se: np.ndarray) -> None:
    """Delta-method standard errors of (f11, f22, λ) from P_θθ into ``se`` (3,)
    (``estimators.ekf.standard_errors_of``)."""
    f_ref = c.coef[COEF_F_REF]
    i0, i1, i2 = N_DYN, N_DYN + 1, N_DYN + 2  # θ_f11, θ_f22, θ_f11λ
    se[0] = f_ref * _sqrt_or_nan(s.P[i0, i0])
    se[1] = f_ref * _sqrt_or_nan(s.P[i1, i1])
    t0, t2 = s.x[i0], s.x[i2]
    if t0 == 0:
        se[2] = math.nan
        return
    # λ = λ_ref θ_f11λ / θ_f11: g = ∂(θ_f11λ / θ_f11)/∂(θ_f11, θ_f11λ) = (−θ_f11λ/θ_f11², 1/θ_f11)
    g0 = -t2 / (t0 * t0)
    g2 = 1.0 / t0
    var = g0 * g0 * s.P[i0, i0] + 2.0 * g0 * g2 * s.P[i0, i2] + g2 * g2 * s.P[i2, i2]
    se[2] = c.coef[COEF_CONICITY_REF] * _sqrt_or_nan(var)


@kernel
def ekf_sample(c: Constants, s: KernelState, w: Work, inp: np.ndarray, out: np.ndarray) -> None:
    """One sample ``inp`` (N_INPUTS,) in place of ``ekf_step``; estimate into ``out`` (5,)."""
    cnt = s.counts
    z, v = w.z, w.v
    for i in range(MEAS_FORCE):
        z[i] = inp[IN_LATERAL_VELOCITY + i]
    axle = inp[IN_AXLE]
    # z_F = K_l (b − (y − y_t)), b the body's displacement at the axle (0 without a body)
    b = 0.0 if math.isnan(axle) else inp[IN_BODY_DISPLACEMENT] + axle * inp[IN_BODY_YAW_ANGLE]
    z[MEAS_FORCE] = math.nan
    if c.flags[FLAG_SUSPENSION_CHANNEL] != 0:
        z[MEAS_FORCE] = c.coef[COEF_LATERAL_STIFFNESS] * (b - z[IN_DISPLACEMENT])
    v[0] = inp[IN_TORQUE]
    v[1] = 0.0 if math.isnan(axle) else inp[IN_BODY_VELOCITY] + axle * inp[IN_BODY_YAW_RATE]
    # an unknown curve (NaN) is straight level track; x_a κ is 0 without a body (Model 1)
    kappa = inp[IN_CURVATURE]
    v[2] = 0.0 if math.isnan(kappa) else kappa
    v[3] = 0.0 if math.isnan(inp[IN_CANT]) else inp[IN_CANT]
    v[4] = 0.0 if math.isnan(axle) else axle * v[2]
    all_z = True  # of the states' channels (z_F is not needed to start)
    for i in range(N_MEAS):
        ok = math.isfinite(z[i])
        if i < MEAS_FORCE:
            all_z = all_z and ok
        s.nan_runs[i] = 0 if ok else s.nan_runs[i] + 1
    finite_v = True
    for j in range(N_HELD):
        ok = math.isfinite(v[j])
        finite_v = finite_v and ok
        s.nan_runs[RUN_TORQUE + j] = 0 if ok else s.nan_runs[RUN_TORQUE + j] + 1
    cnt[COUNT_SAMPLES] += 1
    counted = False  # this sample already counted in skipped
    if cnt[COUNT_STARTED] == 0 and all_z:
        # first complete sample: start the measured states (F too, if measured) at their
        # measurements
        for i in range(N_MEAS):
            if math.isfinite(z[i]):
                s.x[i] = z[i] / c.scale[i]
        cnt[COUNT_STARTED] = 1
    elif cnt[COUNT_STARTED] != 0:
        gate = c.coef[COEF_GATE]
        a = c.coef[COEF_GATE_WEIGHT]
        n = 0
        for i in range(N_MEAS):
            finite = math.isfinite(z[i])
            y = (z[i] if finite else 0.0) / c.scale[i] - s.x[i]
            r2 = y**2 / (s.P[i, i] + c.R[i])  # normalised squared innovation
            limit = gate**2 * max(1.0, s.innovation_scale[i])
            inlier = finite and r2 <= limit
            outlier = finite and not inlier
            if finite:
                s.innovation_scale[i] = (1.0 - a) * s.innovation_scale[i] + a * min(r2, limit)
            release = outlier and s.gate_runs[i] + 1 >= c.flags[FLAG_RELEASE_SAMPLES]
            if release:
                cnt[COUNT_RELEASES] += 1
            if outlier and not release:
                cnt[COUNT_REJECTED] += 1
                s.gate_runs[i] += 1
            else:
                s.gate_runs[i] = 0
            if inlier or release:
                w.rows[n] = i
                w.y[n] = y
                n += 1
        updated = False
        if n > 0:
            updated = _measurement_update(c, s, w, n)
            if updated:
                cnt[COUNT_UPDATES] += 1
            else:
                cnt[COUNT_RECOVERIES] += 1
        if not updated:
            cnt[COUNT_SKIPPED] += 1
            counted = True
    if not (cnt[COUNT_STARTED] != 0 and finite_v):
        if cnt[COUNT_STARTED] != 0 and not counted:
            cnt[COUNT_SKIPPED] += 1  # updated, but no prediction over this sample
    elif not _predict(c, s, w):
        cnt[COUNT_RECOVERIES] += 1
    _estimate(c, s, out)


@kernel
def ekf_run(
    c: Constants,
    s: KernelState,
    w: Work,
    block: np.ndarray,
    out: np.ndarray,
    snapshot_every: int,
    snapshots: np.ndarray,
    se: np.ndarray,
) -> None:
    """A block (n, N_INPUTS) of samples; estimates into ``out`` (n, 5), their standard errors
    (:data:`estimators.base.STANDARD_ERROR_FIELDS`) into ``se`` (n, 3). When
    ``snapshot_every`` > 0, P_θθ after every sample whose 1-based index (counted from the
    first sample ever) is a multiple of it goes to ``snapshots[j]``, j = 0, 1, … in order."""
    j_snap = 0
    for k in range(block.shape[0]):
        ekf_sample(c, s, w, block[k], out[k])
        _standard_errors(c, s, se[k])
        if snapshot_every > 0 and s.counts[COUNT_SAMPLES] % snapshot_every == 0:
            snapshots[j_snap] = s.P[N_DYN:, N_DYN:]
            j_snap += 1
