"""The compiled path of the structured estimator: LIF lines, both regressions, Table 1 updates,
covariance resetting, noise floors and the mapping in one allocation-free loop.

:func:`structured_run` does, per sample, what :func:`estimators.structured.structured_step`
spells out with :class:`~estimators.lif.LifBank`,
:func:`~estimators.structured.regressions_from_lif`,
:func:`~estimators.algorithms.update_scaled` and :func:`~estimators.structured.estimate_of`;
``tests/test_structured_kernel.py`` checks that both give the same estimates to 1e−12
relative on a 16 s run (the FIR sums are taken in index order here, by BLAS in the
reference). Over longer runs the two part at the rounding level: the estimator amplifies a
change in the last bit of one reading to per-cent differences some minutes later, as it does
between two machines (``docs/structured.md``). Each function is a
:func:`railsim.jit.kernel`: compiled by numba *without* ``fastmath`` at its first call, plain
Python inside :func:`railsim.jit.as_python`.

The arguments are grouped: :class:`Constants` (what the settings imply, built once per
settings by :func:`estimators.structured.kernel_constants`), :class:`KernelState` (the
learned state, updated in place; :func:`estimators.structured.kernel_state_of` and
:func:`~estimators.structured.structured_state_of` convert), :class:`Work` (scratch arrays)
and the block of ``IN_*`` columns. Named indices (``TERM_*``, ``COEF_*``, ``ALG_*``,
``FLAG_*``, ``COUNT_*``) replace positional codes.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from estimators.algorithms import (
    _CLAMPED,
    _HELD,
    _RESET,
    _SKIPPED,
    _UPDATED,
    COUNT_RESETS,
    COUNT_UPDATES,
    KIND_LSE,
    AlgorithmConstants,
    StepWork,
    _step_work,
)
from railsim.jit import kernel

# --- input columns of a block (the raw channels, then the axle position)
IN_YAW_RATE, IN_YAW_ANGLE, IN_DISPLACEMENT, IN_TORQUE, IN_LATERAL_VELOCITY = 0, 1, 2, 3, 4
IN_BODY_VELOCITY, IN_BODY_YAW_RATE, IN_AXLE = 5, 6, 7
N_INPUTS = 8
#: raw channels whose non-finite runs are counted (the first seven inputs)
N_CHANNELS = 7

# --- LIF lines (estimators.structured.LINES order)
LINE_YAW_RATE, LINE_YAW_ANGLE, LINE_DISPLACEMENT, LINE_TORQUE, LINE_LATERAL_VELOCITY = 0, 1, 2, 3, 4
LINE_BODY = 5
N_LINES = 6

# --- rows of the LIF outputs each term reads (Constants.term)
TERM_INERTIA = 0  # J_1[ψ̇] (n_y = 1) or J_2[ψ] (n_y ≥ 2)
TERM_TORQUE = 1  # J_0^zoh[u]
TERM_YAW_ANGLE_Y = 2  # J_1[ψ], yaw order
TERM_DISPLACEMENT = 3  # J_0[y − y_t], yaw order
TERM_YAW_ANGLE_L = 4  # J_1[ψ], lateral order
TERM_VELOCITY_2 = 5  # J_2[ẏ]
TERM_VELOCITY_1 = 6  # J_1[ẏ]
TERM_VELOCITY_0 = 7  # J_0[ẏ]
TERM_BODY_1 = 8  # J_1[w_B]
TERM_BODY_0 = 9  # J_0[w_B]
N_TERMS = 10

# --- coefficients (Constants.coef)
COEF_INERTIA = 0  # I
COEF_YAW_SCALE = 1  # s_yaw
COEF_YAW_RATE_TERM = 2  # −2 l²/v
COEF_DISPLACEMENT_TERM = 3  # −2 l/r0
COEF_ONE_YAW = 4  # ΣJ_0[1], yaw order
COEF_MASS = 5  # m
COEF_DAMPING = 6  # C_l
COEF_STIFFNESS = 7  # K_l
COEF_LATERAL_SCALE = 8  # s_lat
COEF_VELOCITY_TERM = 9  # 2/v
COEF_ONE_LATERAL = 10  # ΣJ_0[1], lateral order
COEF_YAW_WEIGHT = 11  # 3 entries: yaw_columns / s_yaw
COEF_LATERAL_WEIGHT = 14  # 3 entries: lateral_columns / s_lat
COEF_YAW_COLUMN = 17  # 3 entries: θ scales of the yaw regression
COEF_LATERAL_COLUMN = 20  # 3 entries: θ scales of the lateral regression
COEF_P0 = 23  # p0
COEF_RESET_FACTOR = 24  # change_reset_factor
COEF_FLOOR_ALPHA = 25  # T / noise_floor_time_s (0: fixed thresholds)
COEF_CALIBRATED_YAW = 26  # calibrated mean |ε| of the yaw regression
COEF_CALIBRATED_LATERAL = 27
COEF_F_LOW, COEF_F_HIGH, COEF_CONICITY_LOW, COEF_CONICITY_HIGH = 28, 29, 30, 31
COEF_MAX_NOISE_SHARE = 32  # estimators.structured.MAX_NOISE_SHARE
COEF_THRESHOLD_SCALE_YAW, COEF_THRESHOLD_SCALE_LATERAL = 33, 34  # fixed threshold factors
N_COEF = 35

# --- Table 1 settings of one regression (Constants.yaw_algorithm / lateral_algorithm)
ALG_KIND, ALG_MU_SLOW, ALG_MU_FAST, ALG_KAPPA, ALG_EPS_MIN = 0, 1, 2, 3, 4
ALG_EXPONENT, ALG_TRACE_MAX, ALG_P_RESET = 5, 6, 7
N_ALG = 8

# --- integer settings (Constants.flags)
FLAG_WARMUP = 0  # samples before every delay line holds only measured data
FLAG_MIN_UPDATES = 1
FLAG_USES_LATERAL = 2
FLAG_N_YAW = 3
FLAG_N_LATERAL = 4
FLAG_CHANGE_RESET_SAMPLES = 5
FLAG_HOLD_IMPLAUSIBLE = 6
FLAG_BIAS_COMPENSATION = 7
FLAG_LATERAL_INTERCEPT = 8  # 1: θ_lat holds c1 after f22
FLAG_LATERAL_MASS_COLUMN = 9  # the θ_lat index of m (estimate_mass), −1 without
N_FLAGS = 10

# --- KernelState.counts
COUNT_SAMPLES_TAKEN = 0  # samples through the delay lines
COUNT_BODY = 1  # 1 when the last sample had an axle position
N_COUNTS = 2

#: columns of the ``out`` array of :func:`structured_run`
OUT_COLUMNS = ("f11_hat_N", "f22_hat_N", "f_wheel_hat_N", "conicity_hat", "valid")
#: columns of the ``se`` array of :func:`structured_run`:
#: :data:`estimators.base.STANDARD_ERROR_FIELDS` (in N, N and dimensionless)


class Constants(NamedTuple):
    """What the settings imply, as arrays the kernel reads.

    Attributes
    ----------
    taps : (R, L_max) FIR taps of every row of every line's bank (zero beyond its bank).
    row_line : (R,) the line of each row.
    line_length : (N_LINES,) taps L of each line's bank (its delay line holds L − 1).
    term : (N_TERMS,) the row each ``TERM_*`` reads.
    coef : (N_COEF,) the ``COEF_*`` numbers.
    yaw_algorithm, lateral_algorithm : (N_ALG,) the ``ALG_*`` numbers of each regression.
    flags : (N_FLAGS,) the ``FLAG_*`` integers.
    noise_yaw, cross_yaw : (3, 3), (3,) Σ_φ and s of the yaw regression
        (``estimators.structured.regressor_noise``, zero-padded), for the bias compensation.
    noise_lateral, cross_lateral : the same for the lateral regression.
    """

    taps: np.ndarray
    row_line: np.ndarray
    line_length: np.ndarray
    term: np.ndarray
    coef: np.ndarray
    yaw_algorithm: np.ndarray
    lateral_algorithm: np.ndarray
    flags: np.ndarray
    noise_yaw: np.ndarray
    cross_yaw: np.ndarray
    noise_lateral: np.ndarray
    cross_lateral: np.ndarray


class KernelState(NamedTuple):
    """The learned state, updated in place (the fields of
    :class:`~estimators.structured.StructuredState` as arrays).

    Attributes
    ----------
    lines : (N_LINES, L_max − 1) delay lines, most recent first.
    theta_yaw, P_yaw, counters_yaw : the yaw regression (``_unpack`` of an AlgorithmState).
    theta_lateral, P_lateral, counters_lateral : the lateral regression.
    counts : (N_COUNTS,) ``COUNT_*``.
    nan_runs : (N_CHANNELS,) consecutive non-finite samples of each raw channel.
    last_valid : (4,) the last valid (f11, f22, f_wheel, λ).
    change_runs : (2,) consecutive large a-priori errors of each regression.
    noise_floor : (2,) ε̂ of each regression.
    bias_weight : (2,) W of each regression (the bias compensation's weight sum).
    score_cov : (2, 3, 3) Ω of each regression (the standard errors' score covariance).
    score_lags : (2, L, 3) the last L discounted scores of each regression.
    """

    lines: np.ndarray
    theta_yaw: np.ndarray
    P_yaw: np.ndarray
    counters_yaw: np.ndarray
    theta_lateral: np.ndarray
    P_lateral: np.ndarray
    counters_lateral: np.ndarray
    counts: np.ndarray
    nan_runs: np.ndarray
    last_valid: np.ndarray
    change_runs: np.ndarray
    noise_floor: np.ndarray
    bias_weight: np.ndarray
    score_cov: np.ndarray
    score_lags: np.ndarray


class Work(NamedTuple):
    """Scratch arrays (allocated once per estimator)."""

    lif: np.ndarray  # (R,) LIF outputs of one sample
    line_in: np.ndarray  # (N_LINES,) the value each line takes
    phi: np.ndarray  # (3,) regressor
    g: np.ndarray  # (3,)
    new_theta: np.ndarray  # (3,)
    new_P: np.ndarray  # (3, 3)
    chol: np.ndarray  # (3, 3)
    theta_yaw: np.ndarray  # (3,) the θ̃ the estimate is made of
    theta_lateral: np.ndarray  # (3,)


def work(n_rows: int) -> Work:
    """Scratch arrays for ``n_rows`` LIF rows."""
    return Work(
        np.empty(n_rows), np.empty(N_LINES), np.empty(3), np.empty(3), np.empty(3),
        np.empty((3, 3)), np.empty((3, 3)), np.empty(3), np.empty(3),
    )  # fmt: skip


@kernel(inline=True)
def _push_lines(c: Constants, s: KernelState, w: Work) -> None:
    """One sample (``w.line_in``) through every line's bank into ``w.lif``, then shift."""
    for r in range(c.taps.shape[0]):
        i = c.row_line[r]
        acc = c.taps[r, 0] * w.line_in[i]
        for j in range(1, c.line_length[i]):
            acc += c.taps[r, j] * s.lines[i, j - 1]
        w.lif[r] = acc
    for i in range(N_LINES):
        for j in range(c.line_length[i] - 2, 0, -1):
            s.lines[i, j] = s.lines[i, j - 1]
        if c.line_length[i] > 1:
            s.lines[i, 0] = w.line_in[i]


@kernel(inline=True)
def _update(
    alg: np.ndarray,
    theta: np.ndarray,
    P: np.ndarray,
    counters: np.ndarray,
    y: float,
    threshold_scale: float,
    w: Work,
    n: int,
    weight: float,
    score_cov: np.ndarray,
    score_lags: np.ndarray,
) -> tuple[float, float]:
    """Table 1 update of one regression (``update_scaled``); returns the a-priori error and
    the bias compensation's W after it (``weight`` before); updates Ω and the score lags
    (``estimators.structured.score_step``) in place."""
    a = AlgorithmConstants(
        int(alg[ALG_KIND]),
        alg[ALG_MU_SLOW],
        alg[ALG_MU_FAST],
        alg[ALG_KAPPA] * threshold_scale,
        alg[ALG_EPS_MIN] * threshold_scale,
        alg[ALG_EXPONENT],
        alg[ALG_TRACE_MAX],
        alg[ALG_P_RESET],
    )
    step = StepWork(w.g[:n], w.new_theta[:n], w.new_P[:n, :n], w.chol[:n, :n])
    trace_before = 0.0
    for i in range(n):
        trace_before += P[i, i]
    eps, gamma, event = _step_work(theta, P, counters, w.phi[:n], y, a, step)
    weight, sample_weight = _bias_weight(alg, weight, event, eps, gamma, w, n, trace_before)
    if event == _RESET:
        score_cov[:, :] = 0.0
        score_lags[:, :] = 0.0
    elif event == _UPDATED or event == _CLAMPED:
        _score_step(score_cov, score_lags, w, n, sample_weight * eps, gamma)
    return eps, weight


@kernel(inline=True)
def _score_step(
    cov: np.ndarray, lags: np.ndarray, w: Work, n: int, scale: float, gamma: float
) -> None:
    """Ω ← γ² Ω + g gᵀ + Σ_l (g d_lᵀ + d_l gᵀ), g = ``scale`` φ, after the lags were
    discounted by γ; then g enters the lags (``estimators.structured.score_step``)."""
    g, total = w.g, w.new_theta  # P_before φ is no longer needed: the weight is taken
    L = lags.shape[0]
    for i in range(n):
        g[i] = scale * w.phi[i]
        total[i] = gamma * lags[L - 1, i] if L > 0 else 0.0  # the one leaving the window
    # discount, sum and shift in one pass: lag q ← γ · lag q−1
    for q in range(L - 1, 0, -1):
        for i in range(n):
            d = gamma * lags[q - 1, i]
            lags[q, i] = d
            total[i] += d
    if L > 0:
        for i in range(n):
            lags[0, i] = g[i]
    for i in range(n):
        for j in range(n):
            cov[i, j] = gamma * gamma * cov[i, j] + g[i] * g[j] + g[i] * total[j]
            cov[i, j] += total[i] * g[j]


@kernel(inline=True)
def _bias_weight(
    alg: np.ndarray,
    weight: float,
    event: int,
    eps: float,
    gamma: float,
    w: Work,
    n: int,
    trace_before: float,
) -> tuple[float, float]:
    """W after one update (``estimators.structured.bias_weight_step``) and the sample's weight
    w_k (0 when it did not update); ``w.g`` holds ``P_before φ`` (the update computes it
    first and does not change it)."""
    if event == _SKIPPED or event == _HELD:
        return weight, 0.0
    if event == _RESET:
        return 0.0, 0.0
    s = 0.0
    gg = 0.0
    for i in range(n):
        s += w.phi[i] * w.g[i]
        gg += w.g[i] * w.g[i]
    if int(alg[ALG_KIND]) == KIND_LSE:
        sample_weight = 1.0
        den = gamma + s
    else:
        sgn = 0.0
        if eps > 0.0:
            sgn = 1.0
        elif eps < 0.0:
            sgn = -1.0
        post = abs(eps - s / gamma * sgn)
        sample_weight = 1.0 / post
        den = gamma * post + s
    weight = gamma * weight + sample_weight
    if event == _CLAMPED:
        weight *= (trace_before - gg / den) / gamma / alg[ALG_TRACE_MAX]
    return weight, sample_weight


@kernel(inline=True)
def _reset_on_change(
    c: Constants, P: np.ndarray, counters: np.ndarray, error: float, run: int, threshold: float
) -> int:
    """Count a large a-priori error; after ``change_reset_samples`` in a row, reset P."""
    if c.flags[FLAG_CHANGE_RESET_SAMPLES] == 0:
        return 0
    run = run + 1 if abs(error) > threshold else 0
    if run >= c.flags[FLAG_CHANGE_RESET_SAMPLES]:
        n = P.shape[0]
        for i in range(n):
            for j in range(n):
                P[i, j] = c.coef[COEF_P0] if i == j else 0.0
        counters[COUNT_RESETS] += 1
        run = 0
    return run


@kernel(inline=True)
def _regression(
    c: Constants,
    alg: np.ndarray,
    theta: np.ndarray,
    P: np.ndarray,
    counters: np.ndarray,
    y: float,
    i: int,
    scale: float,
    calibrated: float,
    s: KernelState,
    w: Work,
    n: int,
) -> None:
    """The ``i``-th regression's update (φ in ``w.phi``), its covariance resetting on a
    change, and with it W, Ω, the lags and the noise floor (``structured_step``)."""
    k = c.coef
    factor = k[COEF_RESET_FACTOR]
    err, s.bias_weight[i] = _update(
        alg, theta, P, counters, y, scale, w, n, s.bias_weight[i], s.score_cov[i],
        s.score_lags[i],
    )  # fmt: skip
    resets = counters[COUNT_RESETS]
    s.change_runs[i] = _reset_on_change(
        c, P, counters, err, s.change_runs[i], factor * calibrated * scale
    )
    if counters[COUNT_RESETS] != resets:
        s.bias_weight[i] = 0.0
        s.score_cov[i] = 0.0
        s.score_lags[i] = 0.0
    alpha = k[COEF_FLOOR_ALPHA]
    if alpha > 0.0 and math.isfinite(err):
        floor = s.noise_floor[i]
        s.noise_floor[i] += alpha * (min(abs(err), factor * floor) - floor)


@kernel(inline=True)
def _regressions(c: Constants, s: KernelState, w: Work) -> None:
    """Both scaled regressions from the LIF outputs and the Table 1 updates (structured_step)."""
    lif, t, k = w.lif, c.term, c.coef
    n_yaw, n_lat = c.flags[FLAG_N_YAW], c.flags[FLAG_N_LATERAL]
    # yaw: (I J[ψ̇ or ψ] − J_0^zoh[u]) / s_yaw
    y_yaw = (k[COEF_INERTIA] * lif[t[TERM_INERTIA]] - lif[t[TERM_TORQUE]]) / k[COEF_YAW_SCALE]
    cols = (
        k[COEF_YAW_RATE_TERM] * lif[t[TERM_YAW_ANGLE_Y]],  # × f11
        k[COEF_DISPLACEMENT_TERM] * lif[t[TERM_DISPLACEMENT]],  # × f11 λ
        k[COEF_ONE_YAW],  # × c0
    )
    for i in range(n_yaw):
        w.phi[i] = cols[i] * k[COEF_YAW_WEIGHT + i]
    # the thresholds' factors: the noise floors before this sample's updates, or fixed
    adaptive = k[COEF_FLOOR_ALPHA] > 0.0
    cal_yaw, cal_lat = k[COEF_CALIBRATED_YAW], k[COEF_CALIBRATED_LATERAL]
    scale0 = s.noise_floor[0] / cal_yaw if adaptive else k[COEF_THRESHOLD_SCALE_YAW]
    scale1 = s.noise_floor[1] / cal_lat if adaptive else k[COEF_THRESHOLD_SCALE_LATERAL]
    _regression(
        c, c.yaw_algorithm, s.theta_yaw, s.P_yaw, s.counters_yaw, y_yaw, 0, scale0, cal_yaw, s,
        w, n_yaw,
    )  # fmt: skip
    if c.flags[FLAG_USES_LATERAL] == 0:
        return
    # lateral, differentiated: m J_2[ẏ] + C_l J_1[ẏ − w_B] + K_l J_0[ẏ − w_B], / s_lat
    y_lat = (
        k[COEF_MASS] * lif[t[TERM_VELOCITY_2]]
        + k[COEF_DAMPING] * (lif[t[TERM_VELOCITY_1]] - lif[t[TERM_BODY_1]])
        + k[COEF_STIFFNESS] * (lif[t[TERM_VELOCITY_0]] - lif[t[TERM_BODY_0]])
    ) / k[COEF_LATERAL_SCALE]
    # × f22
    w.phi[0] = 2.0 * lif[t[TERM_YAW_ANGLE_L]] - k[COEF_VELOCITY_TERM] * lif[t[TERM_VELOCITY_1]]
    if c.flags[FLAG_LATERAL_INTERCEPT] != 0:
        w.phi[1] = k[COEF_ONE_LATERAL]  # × c1
    mass = c.flags[FLAG_LATERAL_MASS_COLUMN]
    if mass >= 0:
        w.phi[mass] = -lif[t[TERM_VELOCITY_2]]  # × m (estimate_mass; COEF_MASS is then 0)
    for i in range(n_lat):
        w.phi[i] *= k[COEF_LATERAL_WEIGHT + i]
    _regression(
        c, c.lateral_algorithm, s.theta_lateral, s.P_lateral, s.counters_lateral, y_lat, 1,
        scale1, cal_lat, s, w, n_lat,
    )  # fmt: skip


@kernel(inline=True)
def _compensation_matrix(
    P: np.ndarray, noise: np.ndarray, weight: float, max_share: float, n: int, M: np.ndarray
) -> bool:
    """M = I − W P Σ_φ into ``M[:n, :n]``; False (M untouched) when the noise holds more than
    ``max_share`` of the information (``estimators.structured.compensation_matrix``)."""
    trace = 0.0
    for i in range(n):
        for j in range(n):
            trace += P[i, j] * noise[j, i]
    if not (weight * trace <= max_share):
        return False
    _product(P, noise, n, M)
    for i in range(n):
        for j in range(n):
            M[i, j] = (1.0 if i == j else 0.0) - weight * M[i, j]
    return True


@kernel(inline=True)
def _product(a: np.ndarray, b: np.ndarray, n: int, out: np.ndarray) -> None:
    """``out[:n, :n] = a[:n, :n] @ b[:n, :n]`` (``out`` distinct from both; the arrays may be
    zero-padded beyond n)."""
    for i in range(n):
        for j in range(n):
            acc = 0.0
            for q in range(n):
                acc += a[i, q] * b[q, j]
            out[i, j] = acc


@kernel(inline=True)
def _solve(M: np.ndarray, B: np.ndarray, n: int, m: int) -> None:
    """``B[:n, :m] ← M⁻¹ B`` by Gauss–Jordan elimination with partial pivoting (M is
    overwritten)."""
    for col in range(n):
        pivot = col
        for r in range(col + 1, n):
            if abs(M[r, col]) > abs(M[pivot, col]):
                pivot = r
        for j in range(n):
            M[col, j], M[pivot, j] = M[pivot, j], M[col, j]
        for j in range(m):
            B[col, j], B[pivot, j] = B[pivot, j], B[col, j]
        d = M[col, col]
        for j in range(n):
            M[col, j] /= d
        for j in range(m):
            B[col, j] /= d
        for r in range(n):
            if r != col:
                f = M[r, col]
                for j in range(n):
                    M[r, j] -= f * M[col, j]
                for j in range(m):
                    B[r, j] -= f * B[col, j]


@kernel(inline=True)
def _compensated(
    theta: np.ndarray,
    P: np.ndarray,
    weight: float,
    noise: np.ndarray,
    cross: np.ndarray,
    max_share: float,
    w: Work,
    out: np.ndarray,
) -> None:
    """``estimators.structured.compensated_theta`` into ``out`` (n,) (``noise``, ``cross``
    zero-padded beyond n); ``w.new_P`` and ``w.chol`` are scratch."""
    n = theta.size
    M, rhs = w.new_P, w.chol
    if not _compensation_matrix(P, noise, weight, max_share, n, M):
        for i in range(n):
            out[i] = theta[i]
        return
    for i in range(n):
        acc = theta[i]
        for j in range(n):
            acc -= weight * P[i, j] * cross[j]
        rhs[i, 0] = acc
    _solve(M, rhs, n, 1)
    for i in range(n):
        out[i] = rhs[i, 0]


@kernel(inline=True)
def _estimated_theta(c: Constants, s: KernelState, w: Work) -> None:
    """θ̃ the estimate is made of into ``w.theta_yaw``, ``w.theta_lateral``
    (``estimators.structured.estimated_theta``)."""
    n_yaw, n_lat = c.flags[FLAG_N_YAW], c.flags[FLAG_N_LATERAL]
    compensate = c.flags[FLAG_BIAS_COMPENSATION] != 0
    share = c.coef[COEF_MAX_NOISE_SHARE]
    if compensate:
        _compensated(
            s.theta_yaw, s.P_yaw, s.bias_weight[0], c.noise_yaw, c.cross_yaw, share, w,
            w.theta_yaw,
        )  # fmt: skip
    else:
        for i in range(n_yaw):
            w.theta_yaw[i] = s.theta_yaw[i]
    if compensate and c.flags[FLAG_USES_LATERAL] != 0:
        _compensated(
            s.theta_lateral, s.P_lateral, s.bias_weight[1], c.noise_lateral, c.cross_lateral,
            share, w, w.theta_lateral,
        )  # fmt: skip
    else:
        for i in range(n_lat):
            w.theta_lateral[i] = s.theta_lateral[i]


@kernel(inline=True)
def _estimate(c: Constants, s: KernelState, w: Work, out: np.ndarray) -> None:
    """The mapping θ̃ → (f11, f22, f_wheel, λ) and ``valid`` into ``out`` (:func:`estimate_of`);
    a valid estimate becomes ``last_valid``."""
    k = c.coef
    _estimated_theta(c, s, w)
    theta_yaw, theta_lateral = w.theta_yaw, w.theta_lateral
    f11 = theta_yaw[0] * k[COEF_YAW_COLUMN]
    conicity = theta_yaw[1] * k[COEF_YAW_COLUMN + 1] / f11 if f11 != 0 else math.nan
    uses_lateral = c.flags[FLAG_USES_LATERAL] != 0
    f22 = theta_lateral[0] * k[COEF_LATERAL_COLUMN] if uses_lateral else f11
    f_wheel = 0.5 * (f11 + f22)
    physical = True
    for x in (f11, f22, f_wheel, conicity):
        physical = physical and math.isfinite(x) and x > 0
    ready = (
        s.counts[COUNT_SAMPLES_TAKEN] > c.flags[FLAG_WARMUP]
        and s.counters_yaw[COUNT_UPDATES] >= c.flags[FLAG_MIN_UPDATES]
    )
    if uses_lateral:
        ready = ready and s.counters_lateral[COUNT_UPDATES] >= c.flags[FLAG_MIN_UPDATES]
    f_lo, f_hi = k[COEF_F_LOW], k[COEF_F_HIGH]
    plausible = (
        f_lo <= f11 <= f_hi
        and f_lo <= f22 <= f_hi
        and k[COEF_CONICITY_LOW] <= conicity <= k[COEF_CONICITY_HIGH]
    )
    valid = physical and ready and plausible
    if (
        not valid
        and ready
        and c.flags[FLAG_HOLD_IMPLAUSIBLE] != 0
        and math.isfinite(s.last_valid[0])
    ):
        for i in range(4):
            out[i] = s.last_valid[i]
        out[4] = 0.0
        return
    out[0], out[1], out[2], out[3] = f11, f22, f_wheel, conicity
    out[4] = 1.0 if valid else 0.0
    if valid:
        for i in range(4):
            s.last_valid[i] = out[i]


@kernel(inline=True)
def _sqrt_or_nan(v: float) -> float:
    """√v, NaN for a negative (or NaN) v."""
    return math.sqrt(v) if v >= 0 else math.nan


@kernel(inline=True)
def _sandwich(
    P: np.ndarray,
    cov: np.ndarray,
    weight: float,
    noise: np.ndarray,
    compensate: bool,
    max_share: float,
    n: int,
    w: Work,
) -> None:
    """C = P Ω P into ``w.chol[:n, :n]``, and with the compensation applied ``M⁻¹ C M⁻ᵀ``
    (``estimators.structured.theta_covariances``); ``w.new_P`` is scratch."""
    T, C = w.new_P, w.chol
    _product(P, cov, n, T)
    _product(T, P, n, C)
    if not compensate:
        return
    # C ← M⁻¹ C M⁻ᵀ: M X = C, then M Y = Xᵀ (C and Y symmetric); M is rebuilt, the solve
    # overwrites it
    for _pass in range(2):
        if not _compensation_matrix(P, noise, weight, max_share, n, T):
            return
        _solve(T, C, n, n)
        for i in range(n):  # transpose C in place
            for j in range(i + 1, n):
                C[i, j], C[j, i] = C[j, i], C[i, j]


@kernel(inline=True)
def _standard_errors(c: Constants, s: KernelState, w: Work, se: np.ndarray) -> None:
    """Delta-method standard errors of (f11, f22, λ) from the sandwich covariances into
    ``se`` (3,) (``estimators.structured.standard_errors_of``); NaN before the warm-up."""
    k = c.coef
    for i in range(3):
        se[i] = math.nan
    if s.counts[COUNT_SAMPLES_TAKEN] <= c.flags[FLAG_WARMUP]:
        return
    n_yaw, n_lat = c.flags[FLAG_N_YAW], c.flags[FLAG_N_LATERAL]
    compensate = c.flags[FLAG_BIAS_COMPENSATION] != 0
    share = k[COEF_MAX_NOISE_SHARE]
    # w.theta_* hold the θ̃ of the estimate: _estimate made them for this sample
    _sandwich(s.P_yaw, s.score_cov[0], s.bias_weight[0], c.noise_yaw, compensate, share, n_yaw, w)
    C = w.chol
    c0, c1 = k[COEF_YAW_COLUMN], k[COEF_YAW_COLUMN + 1]
    t0, t1 = w.theta_yaw[0], w.theta_yaw[1]
    se[0] = abs(c0) * _sqrt_or_nan(C[0, 0])
    if t0 != 0:
        # λ = (c_1 θ_1) / (c_0 θ_0): g = (−θ_1/θ_0², 1/θ_0)
        g0 = -t1 / (t0 * t0)
        g1 = 1.0 / t0
        q = g0 * (C[0, 0] * g0 + C[0, 1] * g1) + g1 * (C[1, 0] * g0 + C[1, 1] * g1)
        se[2] = abs(c1 / c0) * _sqrt_or_nan(q)
    if c.flags[FLAG_USES_LATERAL] == 0:
        se[1] = se[0]
        return
    _sandwich(
        s.P_lateral, s.score_cov[1], s.bias_weight[1], c.noise_lateral, compensate, share,
        n_lat, w,
    )  # fmt: skip
    se[1] = abs(k[COEF_LATERAL_COLUMN]) * _sqrt_or_nan(w.chol[0, 0])


@kernel(inline=True)
def structured_sample(c: Constants, s: KernelState, w: Work, x: np.ndarray, out: np.ndarray):
    """One sample ``x`` (N_INPUTS,) in place of ``structured_step``; estimate into ``out`` (5,)."""
    axle = x[IN_AXLE]
    body = math.isnan(axle)
    for i in range(N_LINES - 1):
        w.line_in[i] = x[i]
    w.line_in[LINE_BODY] = 0.0 if body else x[IN_BODY_VELOCITY] + axle * x[IN_BODY_YAW_RATE]
    _push_lines(c, s, w)
    for i in range(N_CHANNELS):
        s.nan_runs[i] = 0 if math.isfinite(x[i]) else s.nan_runs[i] + 1
    s.counts[COUNT_SAMPLES_TAKEN] += 1
    if s.counts[COUNT_SAMPLES_TAKEN] > c.flags[FLAG_WARMUP]:
        _regressions(c, s, w)
    s.counts[COUNT_BODY] = 0 if body else 1
    _estimate(c, s, w, out)


@kernel
def structured_run(
    c: Constants,
    s: KernelState,
    w: Work,
    block: np.ndarray,
    out: np.ndarray,
    snapshot_every: int,
    snapshots_yaw: np.ndarray,
    snapshots_lateral: np.ndarray,
    se: np.ndarray,
) -> None:
    """A block (N, N_INPUTS) of samples; estimates into ``out`` (N, 5), their standard errors
    (:data:`estimators.base.STANDARD_ERROR_FIELDS`) into ``se`` (N, 3). When
    ``snapshot_every`` > 0, both P after every sample whose 1-based index (counted from the
    first sample ever) is a multiple of it go to ``snapshots_*[j]``, j = 0, 1, … in order."""
    j_snap = 0
    for k in range(block.shape[0]):
        structured_sample(c, s, w, block[k], out[k])
        _standard_errors(c, s, w, se[k])
        if snapshot_every > 0 and s.counts[COUNT_SAMPLES_TAKEN] % snapshot_every == 0:
            snapshots_yaw[j_snap] = s.P_yaw
            snapshots_lateral[j_snap] = s.P_lateral
            j_snap += 1
