"""The compiled path of the paper's estimators: LIF, regression, Table 1 update and mapping in
one loop.

:func:`lif_estimator_run` does, per sample, exactly what :class:`~estimators.paper_lif.LifEstimator`
spells out step by step with :func:`~estimators.lif.lif_step`,
:func:`~estimators.paper_lif.regression_from_lif`, :func:`~estimators.algorithms.update` and
:func:`~estimators.paper_lif.contact_arrays`: push ψ̇ and u into their delay lines, form the
scaled (ỹ, φ̃) of Eq. 10, update θ̃ and P, and map θ to (f11, f22, f_wheel, λ). It allocates
nothing per sample, and it is compiled with numba *without* ``fastmath`` (which would let the
compiler reassociate the covariance update and break P's exact symmetry).

The readable reference is :class:`~estimators.paper_lif.ReferenceLifEstimator` (the same steps
as separate Python functions, the Table 1 update run as plain Python):
``tests/test_paper_lif_kernel.py`` checks that both give the same estimates to 1e−12 relative.
"""

from __future__ import annotations

import numba
import numpy as np

from estimators.algorithms import _step_work

#: columns of the ``out`` array of :func:`lif_estimator_run`.
OUT_COLUMNS = ("f11_hat_N", "f22_hat_N", "f_wheel_hat_N", "conicity_hat", "valid")


@numba.njit(cache=True)
def _push(line: np.ndarray, x: float, taps: np.ndarray, out: np.ndarray) -> None:
    """One sample through a bank of FIR taps: ``out = taps @ [x, line]``, then shift ``line``."""
    n_out, length = taps.shape
    for r in range(n_out):
        acc = taps[r, 0] * x
        for j in range(1, length):
            acc += taps[r, j] * line[j - 1]
        out[r] = acc
    for j in range(length - 2, 0, -1):
        line[j] = line[j - 1]
    if length > 1:
        line[0] = x


@numba.njit(cache=True)
def _map(
    theta: np.ndarray,
    scale: np.ndarray,
    mass: float,
    inertia: float,
    half_gauge: float,
    radius: float,
    speed: float,
    damping: float,
    known_b: bool,
    out: np.ndarray,
) -> bool:
    """θ̃ → (f11, f22, f_wheel, λ) into ``out[:4]`` (:func:`~estimators.paper_lif.contact_arrays`);
    returns whether all four are finite and positive."""
    a4 = theta[0] * scale[0]
    a1 = theta[3] * scale[3]
    b4 = theta[5] * scale[5]
    b3 = theta[6] * scale[6]
    lat = b3 * inertia if known_b else b3 / b4
    creep_lat = lat - damping / mass
    yaw = a4 - lat
    f22 = creep_lat * mass * speed / 2.0
    f11 = yaw * inertia * speed / (2.0 * half_gauge**2)
    conicity = a1 * half_gauge * radius / (speed**2 * yaw * creep_lat)
    f_wheel = 0.5 * (f11 + f22)
    out[0] = f11
    out[1] = f22
    out[2] = f_wheel
    out[3] = conicity
    ok = True
    for i in range(4):
        ok = ok and np.isfinite(out[i]) and out[i] > 0.0
    return ok


@numba.njit(cache=True)
def lif_estimator_run(
    yaw_rate: np.ndarray,
    torque: np.ndarray,
    yaw_line: np.ndarray,
    torque_line: np.ndarray,
    yaw_taps: np.ndarray,
    torque_taps: np.ndarray,
    phi_weight: np.ndarray,
    output_scale: float,
    theta: np.ndarray,
    P: np.ndarray,
    counters: np.ndarray,
    algorithm: tuple,
    samples_before: int,
    warmup: int,
    min_updates: int,
    vehicle: tuple,
    theta_scale: np.ndarray,
    known_b: bool,
    out: np.ndarray,
    snapshot_every: int,
    snapshots: np.ndarray,
) -> None:
    """Run N samples; state arrays (lines, θ̃, P, counters) are updated in place.

    Parameters
    ----------
    yaw_rate, torque : (N,) samples.
    yaw_line, torque_line : delay lines (most recent first).
    yaw_taps, torque_taps : (6, L) banks ``[J_5 … J_0]``.
    phi_weight : (8,) ``c / s_y``, the column scaling of φ.
    output_scale : s_y.
    theta, P, counters : the algorithm state (``_unpack`` of an AlgorithmState).
    algorithm : ``(kind, μ_slow, μ_fast, κ, ε_min, exponent, trace_max, p_reset)``.
    samples_before : samples taken before this block.
    warmup, min_updates : the estimate is ready once ``sample > warmup`` and
        ``updates >= min_updates``.
    vehicle : ``(m, I, l, r0, v, C_l)``.
    theta_scale : (8,) c, θ = θ̃ c.
    known_b : the ``"known"`` b normalisation.
    out : (N, 5) estimates after each sample (``valid`` as 0.0 / 1.0).
    snapshot_every, snapshots : when ``snapshot_every`` > 0, P after every sample whose
        1-based index (counted from the first sample ever) is a multiple of it goes to
        ``snapshots[j]``, j = 0, 1, … in order (the caller sizes it).
    """
    kind, mu_slow, mu_fast, kappa, eps_min, exponent, trace_max, p_reset = algorithm
    # γ = μ^T once per block instead of once per sample: passed as μ with the exponent 1, for
    # which pow returns its argument exactly, so the numbers do not change
    gamma_slow = mu_slow**exponent
    gamma_fast = mu_fast**exponent
    mass, inertia, half_gauge, radius, speed, damping = vehicle
    yaw_out = np.empty(yaw_taps.shape[0])
    torque_out = np.empty(torque_taps.shape[0])
    phi = np.empty(8)
    g = np.empty(8)
    new_theta = np.empty(8)
    new_P = np.empty((8, 8))
    work = np.empty((8, 8))
    j_snap = 0
    for k in range(yaw_rate.size):
        _push(yaw_line, yaw_rate[k], yaw_taps, yaw_out)
        _push(torque_line, torque[k], torque_taps, torque_out)
        sample = samples_before + k + 1
        if sample > warmup:
            # Eq. 10: φ = [−J_4 ψ̇ … −J_0 ψ̇, J_4 u, J_3 u, J_2 u] · c / s_y, y = J_5 ψ̇ / s_y
            for i in range(5):
                phi[i] = -yaw_out[i + 1] * phi_weight[i]
            for i in range(3):
                phi[5 + i] = torque_out[i + 1] * phi_weight[5 + i]
            _step_work(
                theta,
                P,
                counters,
                phi,
                yaw_out[0] / output_scale,
                kind,
                gamma_slow,
                gamma_fast,
                kappa,
                eps_min,
                1.0,
                trace_max,
                p_reset,
                g,
                new_theta,
                new_P,
                work,
            )
        ok = _map(
            theta, theta_scale, mass, inertia, half_gauge, radius, speed, damping, known_b, out[k]
        )
        ready = sample > warmup and counters[1] >= min_updates
        out[k, 4] = 1.0 if (ok and ready) else 0.0
        if snapshot_every > 0 and sample % snapshot_every == 0:
            snapshots[j_snap] = P
            j_snap += 1
