"""Extended Kalman filter: the states of one wheelset and its contact parameters, jointly.

A comparator for the structured LIF estimator (:mod:`estimators.structured`): the same
measured states, the same equations of motion, but an output-error (state-space) fit instead
of an equation-error (regression) fit, with the parameters as random-walk states.

Model (Eq. 1, with the suspension force as a state)
---------------------------------------------------
State ``x = [ẏ, y − y_t, ψ̇, ψ, F, M, Ḟ_c, Ṁ_c, w_t, θ_f11, θ_f22, θ_f11λ]`` with
``f11 = θ_f11 f_ref``, ``f22 = θ_f22 f_ref``, ``f11 λ = θ_f11λ f_ref λ_ref`` (the model is
then bilinear: linear in θ for given states; a parametrisation in λ itself diverged at
λ = 0.05, where f11 and λ are barely separable)::

    m ÿ    = −(2 f22/v + C_l) ẏ + 2 f22 ψ + C_l w_B + F + (m v² + 2 f22 x_a) κ − m g θ_c
    d/dt (y − y_t) = ẏ − w_t,   ẇ_t = −w_t/τ_w + noise   (w_t = ẏ_t: track velocity)
    I ψ̈    = −(2 f11 l λ/r0)(y − y_t) − (2 f11 l²/v) ψ̇ + u + 2 f11 l² κ + M
    Ḟ      = K_l (w_B − ẏ) + Ḟ_c,   Ṁ = Ṁ_c         (+ process noise)
    d/dt Ḟ_c = d/dt Ṁ_c = 0,  θ̇ = 0                  (random walks)

F is the suspension spring force on the wheelset, ``−K_l y`` in Model 1 and
``K_l (y_B + x_a ψ_B − y)`` in Model 2; integrating ``Ḟ`` from the measured ẏ and the body
velocity at the axle ``w_B = ẏ_B + x_a ψ̇_B`` (0 in Model 1) avoids the unmeasured absolute y
and track y_t. The curving terms of Eq. 2 come from the track's curvature κ = 1/R and cant θ_c
at the wheelset, known inputs (``curve_input``; 0 on straight track), and are linear in θ:
``B = B0 + Σ θ_i B_i``. The track velocity w_t is a first-order Gauss–Markov process of the
correlation time ``τ_w = λ_min / (2π v)`` (the shortest track wavelength passed at the speed v:
its spectrum is flat up to about v/λ_min, as the simulator's is up to its cut-off), carrying
``1 − s`` of the low-frequency PSD ``track_velocity_psd_m2_s``, the share
``s = track_velocity_white_share`` (0.2) staying white on ``y − y_t``; taken as white instead (the
``"ekf-white-track"`` variant, as the EKF had it before), the track's increments over one
sample, correlated over 1–2 samples at 300 Hz and 83–110 m/s, bias f11 low and λ high by
about 1–2 % (docs/structured.md, "The track velocity"). M and the rates Ḟ_c, Ṁ_c take what
the model lacks (with
``curve_input=False``, the whole curving force and moment). The torque u, w_B, κ and θ_c are
held over the sample.

Measurement ``z = [ẏ, y − y_t, ψ̇, ψ, z_F] + noise``: ``z_F = K_l (b − (y − y_t))``, with the
body's displacement at the axle ``b = (y_B − ȳ_t) + x_a ψ_B`` (0 in Model 1), is F up to the
track under the wheelset against that under the body, ``K_l (y_t − ȳ_t)`` (``suspension
channel``): it pins F's offset, which on a curve is otherwise one constant with the f22 of the
curving force.

Filter
------
Prediction over one sample with the exact zero-order-hold transition of the linear part for
the current θ, and its exact sensitivity to θ from one block exponential (Van Loan)::

    d/dt [ξ; s_i; v] = [[A, 0, B], [A_i, A, B_i], [0, 0, 0]] [ξ; s_i; v],
    A_i = ∂A/∂θ_i,  B_i = ∂B/∂θ_i

so ``ξ_(k+1) = Φ ξ_k + Γ v_k`` and ``∂ξ_(k+1)/∂θ_i = s_i(T)``. The covariance update is in
Joseph form. States are
scaled internally so that P is well conditioned.

References
----------
R. Labbe, *Kalman and Bayesian Filters in Python* (filterpy), ch. 11 (EKF); C. F. Van Loan,
IEEE TAC 23(3), 1978 (integrals of the matrix exponential).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import scipy.linalg

from estimators import ekf_kernel as K
from estimators.base import (
    STANDARD_ERROR_FIELDS,
    BlockOutput,
    ContactEstimate,
    ContactEstimates,
    KernelBackedState,
    WheelsetBlock,
    WheelsetSample,
)
from estimators.paper_lif import information_diagnostics, information_diagnostics_many
from estimators.structured import REQUIRED_BODY_SIGNALS, REQUIRED_SIGNALS
from railsim.params import NOMINAL_CONTACT, ContactParams, SensorNoise, VehicleParams
from railsim.validate import require_positive

STATE_NAMES = (
    "lateral_velocity",
    "lateral_displacement",
    "yaw_rate",
    "yaw_angle",
    "suspension_force",
    "curving_moment",
    "curving_force_rate",
    "curving_moment_rate",
    "track_velocity",
    "theta_f11",
    "theta_f22",
    "theta_f11_conicity",
)
#: Measured channels, in the order of z (replay names).
MEASURED = (
    "lateral_velocity",
    "lateral_displacement",
    "yaw_rate",
    "yaw_angle",
    "suspension_force",
)
N_MEAS = len(MEASURED)
N_DYN, N_PAR = 9, 3
N = N_DYN + N_PAR
#: Held inputs of the prediction: [u, w_B, κ, θ_c, x_a κ]; the first two must be finite to
#: predict (the curve's are 0 when unknown).
N_INPUTS = 5
#: Models of the track velocity ẏ_t (:class:`EkfSettings` ``track_velocity_model``).
TRACK_VELOCITY_MODELS = ("gauss-markov", "white")
#: Internal scale of each state (units of the physical state per unit of the scaled one).
STATE_SCALE = np.array([1e-2, 1e-3, 1e-2, 1e-3, 1e3, 1e3, 1e3, 1e3, 1e-2, 1.0, 1.0, 1.0])
#: A channel non-finite for this many consecutive samples is reported missing.
MISSING_AFTER_SAMPLES = 30


@dataclass(frozen=True, kw_only=True)
class EkfSettings:
    """Settings of :class:`EkfEstimator` (never changed after construction).

    Attributes
    ----------
    vehicle : known vehicle parameters.
    sample_rate_hz : fs.
    sensor_noise : measurement noise standard deviations (R); default the simulator's.
    track_velocity_psd_m2_s : one-sided PSD of the track velocity ẏ_t, (m/s)²/Hz; default
        ``(2π)² A v`` for A = 1e-8 m, v = 83 m/s (the simulator's track, docs/assumptions.md 5).
        With the Gauss–Markov model, its level at low frequency.
    track_velocity_model : ``"gauss-markov"`` (default): ẏ_t a state, a first-order
        Gauss–Markov process of correlation time ``track_min_wavelength_m / (2π v)``;
        ``"white"``: ẏ_t white process noise on ``y − y_t`` (the state w_t then unused).
    track_min_wavelength_m : the shortest wavelength of the track's irregularity, m (default
        3 m, the simulator's and the band of ``track_difference_std_m``).
    track_velocity_white_share : with the Gauss–Markov model, the share s in [0, 1) of the
        low-frequency PSD taken as white noise on ``y − y_t`` besides the state (default 0.2):
        a floor that lets the state y − y_t follow its measurement where the model is off for
        a while — after a large step of the parameters, the filter's θ far from the truth —
        at the price of part of the white model's bias (docs/structured.md, "The track
        velocity").
    force_walk_N : random-walk intensity of F, N/√s.
    moment_walk_N_m : random-walk intensity of M, N m/√s.
    force_rate_walk_N_s, moment_rate_walk_N_m_s : random-walk intensities of the rates Ḟ_c,
        Ṁ_c (N/s/√s, N m/s/√s): F and M are integrated random walks, so that the ramps of
        the curving force and moment on a transition are followed without lag.
    parameter_walk : random-walk intensity of each scaled θ, 1/√s (default 0.05: 5 % of the
        reference per √s).
    acceleration_noise : white model noise on ẏ and ψ̇ as a fraction of the reference
        (scaled units per √s).
    initial_contact : θ0 (default nominal); ``f_ref``, ``λ_ref`` are those of the nominal
        contact.
    initial_parameter_std : prior standard deviation of each scaled θ (default 0.5).
    min_samples : the estimate is ``valid`` after this many measurement updates (default 30).
    innovation_gate : a measured channel whose innovation exceeds this many standard deviations
        of its spread is left out of the update and counted in ``rejected`` (default 6: one
        false rejection in about 5e8 channel-samples of Gaussian noise); ``math.inf`` turns
        the gate off. The spread is the predicted ``√S_ii`` times ``√max(1, s_i)``, with
        ``s_i`` a running mean of the channel's normalised squared innovation ``y_i² / S_ii``
        (each sample's contribution clipped at the gate): if the sensor is noisier than
        ``sensor_noise`` says, or the model is off for a while, the gate widens with it
        instead of rejecting every sample, while a rare spike moves it little.
    gate_memory_samples : samples of that running mean (an exponential mean with weight
        ``1 / gate_memory_samples``; default 100).
    gate_release_samples : a channel rejected this many samples in a row is taken again (its
        level has changed — a bias step, a released stuck sensor, a parameter step — rather
        than spiked), counted in ``gate_releases`` (default 3: a spike is one sample).
    curve_input : take the track's curvature κ and cant θ_c of each sample
        (:class:`~estimators.base.WheelsetSample` ``curvature_1_m``, ``cant_rad``; NaN:
        straight level track) as known inputs of the prediction, with the curving terms of
        Eq. 2 in closed form: ``(m v² + 2 f22 x_a) κ − m g θ_c`` on the lateral force and
        ``2 f11 l² κ`` on the yaw moment (default True). False: the curve is left to the
        random walks of F, M and their rates (the ``"ekf-random-walk"`` variant).
    suspension_channel : measure F too (default True): the spring force written with the
        measured displacements, ``z_F = K_l (b − (y − y_t))`` with the body's displacement
        at the axle ``b = (y_B − ȳ_t) + x_a ψ_B`` (0 in Model 1), is F up to the unmeasured
        ``K_l (y_t − ȳ_t)`` (``K_l y_t`` in Model 1: the track under the wheelset against
        the track under the body). That error is zero-mean, of standard deviation
        ``K_l track_difference_std_m`` and correlation time ``track_correlation_s``; it is
        taken as white with the variance ``2 σ² τ / T`` per sample (the same power at low
        frequency), so the channel pins the offset of the integrated F over seconds and
        leaves its fast part to the velocities. False: F's offset is known only through the
        dynamics (the ``"ekf-random-walk"`` variant).
    track_difference_std_m : standard deviation σ of ``y_t − ȳ_t``, m (default: that of
        y_t itself, ``√(A (λ_max − λ_min))`` (the integral of ``A v / f²`` over the band) for
        A = 1e-8 m and wavelengths 3–150 m, 1.2 mm: an upper bound of the difference).
    track_correlation_s : its correlation time τ, s (default 0.3 s, ``1/(2π f)`` at the
        band's lower edge v/150 m).
    """

    vehicle: VehicleParams = field(default_factory=VehicleParams)
    sample_rate_hz: float = 300.0
    sensor_noise: SensorNoise = field(default_factory=SensorNoise)
    track_velocity_psd_m2_s: float = (2.0 * math.pi) ** 2 * 1.0e-8 * 83.0
    track_velocity_model: str = "gauss-markov"
    track_min_wavelength_m: float = 3.0
    track_velocity_white_share: float = 0.2
    force_walk_N: float = 100.0
    moment_walk_N_m: float = 10.0
    force_rate_walk_N_s: float = 300.0
    moment_rate_walk_N_m_s: float = 30.0
    parameter_walk: float = 0.05
    acceleration_noise: float = 1.0e-3
    initial_contact: ContactParams = NOMINAL_CONTACT
    initial_parameter_std: float = 0.5
    min_samples: int = 30
    innovation_gate: float = 6.0
    gate_release_samples: int = 3
    gate_memory_samples: int = 100
    curve_input: bool = True
    suspension_channel: bool = True
    track_difference_std_m: float = math.sqrt(1.0e-8 * (150.0 - 3.0))
    track_correlation_s: float = 0.3

    def __post_init__(self) -> None:
        for name in (
            "sample_rate_hz",
            "track_velocity_psd_m2_s",
            "track_min_wavelength_m",
            "force_walk_N",
            "moment_walk_N_m",
            "force_rate_walk_N_s",
            "moment_rate_walk_N_m_s",
            "parameter_walk",
            "acceleration_noise",
            "initial_parameter_std",
            "track_difference_std_m",
            "track_correlation_s",
        ):
            require_positive(self, name)
        share = self.track_velocity_white_share
        if not (isinstance(share, int | float) and 0.0 <= share < 1.0):
            raise ValueError(
                f"EkfSettings.track_velocity_white_share must be in [0, 1), got {share!r}"
            )
        if self.track_velocity_model not in TRACK_VELOCITY_MODELS:
            raise ValueError(
                f"EkfSettings.track_velocity_model must be one of {TRACK_VELOCITY_MODELS}, "
                f"got {self.track_velocity_model!r}"
            )
        for name in ("curve_input", "suspension_channel"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(
                    f"EkfSettings.{name} must be True or False, got {getattr(self, name)!r}"
                )
        if not isinstance(self.sensor_noise, SensorNoise):
            raise ValueError(
                f"EkfSettings.sensor_noise must be SensorNoise, got {self.sensor_noise!r}"
            )
        if not isinstance(self.initial_contact, ContactParams):
            raise ValueError(
                f"EkfSettings.initial_contact must be ContactParams, got {self.initial_contact!r}"
            )
        if (
            isinstance(self.min_samples, bool)
            or not isinstance(self.min_samples, int)
            or (self.min_samples < 0)
        ):
            raise ValueError(
                f"EkfSettings.min_samples must be an integer >= 0, got {self.min_samples!r}"
            )
        gate = self.innovation_gate
        if not (isinstance(gate, int | float) and not math.isnan(gate) and gate > 0):
            raise ValueError(f"EkfSettings.innovation_gate must be positive, got {gate!r}")
        for name in ("gate_release_samples", "gate_memory_samples"):
            n = getattr(self, name)
            if isinstance(n, bool) or not isinstance(n, int) or n < 1:
                raise ValueError(f"EkfSettings.{name} must be an integer >= 1, got {n!r}")

    @property
    def sample_period_s(self) -> float:
        return 1.0 / self.sample_rate_hz

    @property
    def track_velocity_correlation_s(self) -> float:
        """τ_w = λ_min / (2π v): the correlation time of the Gauss–Markov track velocity."""
        return self.track_min_wavelength_m / (2.0 * math.pi * self.vehicle.speed_m_s)


class EkfState(NamedTuple):
    """Learned state: scaled x (12,), its covariance P (12, 12), counters and runs.

    ``skipped`` counts samples that gave no measurement update (every channel missing or
    rejected) or no prediction (non-finite torque or body velocity); ``rejected`` the
    channel-samples the innovation gate left out; ``gate_runs`` the consecutive rejections
    of each measured channel; ``gate_releases`` the times a channel was taken again after
    ``gate_release_samples`` rejections; ``recoveries`` the samples whose update failed
    numerically (singular S, non-finite x or P), after which x and P were kept as they were;
    ``innovation_scale`` the running mean normalised squared innovation of each measured
    channel (the gate's width, :class:`EkfSettings`).
    """

    x: np.ndarray
    P: np.ndarray
    samples: int
    updates: int
    skipped: int
    nan_runs: np.ndarray
    started: int
    rejected: int
    gate_runs: np.ndarray
    gate_releases: int
    recoveries: int
    innovation_scale: np.ndarray


class _Model(NamedTuple):
    A0: np.ndarray  # θ-independent part of A (scaled)
    dA: tuple[np.ndarray, ...]  # building blocks: A = A0 + Σ coefficient_j(θ) · dA_j
    B: np.ndarray  # (8, 5) scaled θ-independent part, inputs [u, w_B, κ, θ_c, x_a κ]
    dB: tuple[np.ndarray, ...]  # ∂B/∂θ, in the order of dA
    Qc: np.ndarray  # (6, 6) continuous process noise intensity of ξ (scaled)
    q_theta: float  # discrete random-walk variance of each scaled θ per sample
    R: np.ndarray  # (5,) measurement variances (scaled)


def _model(settings: EkfSettings) -> _Model:
    veh = settings.vehicle
    ws, v = veh.wheelset, veh.speed_m_s
    m, inertia, l, r0 = ws.mass_kg, ws.yaw_inertia_kg_m2, ws.half_gauge_m, ws.rolling_radius_m
    k_l, c_l = veh.suspension.lateral_stiffness_N_m, veh.suspension.lateral_damping_N_s_m
    f_ref, lam_ref = NOMINAL_CONTACT.f11_N, NOMINAL_CONTACT.conicity
    D = STATE_SCALE[:N_DYN]
    A0 = np.zeros((N_DYN, N_DYN))
    A0[0, 0] = -c_l / m
    A0[0, 4] = 1.0 / m
    A0[1, 0] = 1.0
    A0[2, 5] = 1.0 / inertia
    A0[3, 2] = 1.0
    A0[4, 0] = -k_l
    A0[4, 6] = 1.0  # Ḟ = K_l (w_B − ẏ) + Ḟ_c
    A0[5, 7] = 1.0  # Ṁ = Ṁ_c
    gauss_markov = settings.track_velocity_model == "gauss-markov"
    tau_w = settings.track_velocity_correlation_s
    if gauss_markov:
        A0[1, 8] = -1.0  # d/dt (y − y_t) = ẏ − w_t
        A0[8, 8] = -1.0 / tau_w  # ẇ_t = −w_t / τ_w + noise
    # A = A0 + θ_f11 A_f11 + θ_f22 A_f22 + θ_f11λ A_f11λ (physical units)
    A_f22 = np.zeros((N_DYN, N_DYN))
    A_f22[0, 0] = -2.0 * f_ref / (v * m)
    A_f22[0, 3] = 2.0 * f_ref / m
    A_f11 = np.zeros((N_DYN, N_DYN))
    A_f11[2, 2] = -2.0 * f_ref * l**2 / (v * inertia)
    A_f11lam = np.zeros((N_DYN, N_DYN))
    A_f11lam[2, 1] = -2.0 * f_ref * lam_ref * l / (r0 * inertia)
    # inputs v = [u, w_B, κ, θ_c, x_a κ]: B = B0 + θ_f11 B_f11 + θ_f22 B_f22 (Eq. 2a-2d)
    B = np.zeros((N_DYN, N_INPUTS))
    B[2, 0] = 1.0 / inertia
    B[0, 1] = c_l / m
    B[4, 1] = k_l
    if settings.curve_input:
        g = veh.gravity_m_s2
        B[0, 2] = v**2  # centrifugal: m v²/R
        B[0, 3] = -g  # cant: −m g θ_c
    B_f22 = np.zeros((N_DYN, N_INPUTS))
    B_f11 = np.zeros((N_DYN, N_INPUTS))
    B_f11lam = np.zeros((N_DYN, N_INPUTS))
    if settings.curve_input:
        B_f22[0, 4] = 2.0 * f_ref / m  # creep force of the curving yaw: 2 f22 x_a / R
        B_f11[2, 2] = 2.0 * f_ref * l**2 / inertia  # curving moment 2 f11 l²/R

    def scaled(a: np.ndarray) -> np.ndarray:
        return a * (D[None, :] / D[:, None])

    T = settings.sample_period_s
    q = np.zeros(N_DYN)
    q[0] = q[2] = settings.acceleration_noise**2
    psd = settings.track_velocity_psd_m2_s
    if gauss_markov:
        # of the low-frequency PSD S0, the share 1 − s a Gauss–Markov process (one-sided PSD
        # 4 σ² τ / (1 + (2π f τ)²): the white noise driving ẇ_t has the two-sided intensity
        # 2 σ² / τ = (1 − s) S0 / (2 τ²)), the share s white on y − y_t
        share = settings.track_velocity_white_share
        q[8] = (1.0 - share) * psd / (2.0 * tau_w**2) / D[8] ** 2
        q[1] = share * 0.5 * psd / D[1] ** 2
    else:
        q[1] = 0.5 * psd / D[1] ** 2  # two-sided intensity of ẏ_t
    q[4] = (settings.force_walk_N / D[4]) ** 2
    q[5] = (settings.moment_walk_N_m / D[5]) ** 2
    q[6] = (settings.force_rate_walk_N_s / D[6]) ** 2
    q[7] = (settings.moment_rate_walk_N_m_s / D[7]) ** 2
    nz = settings.sensor_noise
    sigma = np.array(
        [nz.lateral_velocity_m_s, nz.lateral_displacement_m, nz.yaw_rate_rad_s, nz.yaw_angle_rad]
    )
    # a floor keeps S invertible for noise-free data: 1e-3 of the state scale
    R = np.maximum(sigma / D[:4], 1e-3) ** 2
    # the suspension channel: K_l (y_t − ȳ_t), white of the same low-frequency power
    sigma_f = k_l * settings.track_difference_std_m
    r_force = 2.0 * sigma_f**2 * settings.track_correlation_s / T / D[4] ** 2
    R = np.append(R, r_force)
    return _Model(
        A0=scaled(A0),
        dA=(scaled(A_f22), scaled(A_f11), scaled(A_f11lam)),
        B=B / D[:, None],
        dB=(B_f22 / D[:, None], B_f11 / D[:, None], B_f11lam / D[:, None]),
        Qc=np.diag(q),
        q_theta=settings.parameter_walk**2 * T,
        R=R,
    )


def _transition(
    model: _Model, theta: np.ndarray, xi: np.ndarray, v: np.ndarray, T: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact ZOH step of the linear part, its Jacobian (6, 9) w.r.t. [ξ, θ] and the discrete
    process noise (6, 6) of ξ."""
    A_f22, A_f11, A_f11lam = model.dA
    B_f22, B_f11, B_f11lam = model.dB
    # A and B are linear in θ: A = A0 + θ_f11 A_f11 + θ_f22 A_f22 + θ_f11λ A_f11λ, B likewise
    partials = (A_f11, A_f22, A_f11lam)
    input_partials = (B_f11, B_f22, B_f11lam)
    A = model.A0 + sum(t * A_i for t, A_i in zip(theta, partials, strict=True))
    B = model.B + sum(t * B_i for t, B_i in zip(theta, input_partials, strict=True))
    n, n_v = N_DYN, model.B.shape[1]
    size = n * (1 + N_PAR) + n_v
    M = np.zeros((size, size))
    M[:n, :n] = A
    M[:n, size - n_v :] = B
    for i, (A_i, B_i) in enumerate(zip(partials, input_partials, strict=True)):
        r = n * (1 + i)
        M[r : r + n, :n] = A_i
        M[r : r + n, r : r + n] = A
        M[r : r + n, size - n_v :] = B_i
    E = scipy.linalg.expm(M * T)
    w = np.concatenate((xi, np.zeros(n * N_PAR), v))
    out = E @ w
    J = np.zeros((n, N))
    J[:, :n] = E[:n, :n]
    for i in range(N_PAR):
        J[:, n + i] = out[n * (1 + i) : n * (2 + i)]
    # Van Loan: Q_d = ∫_0^T e^(Aτ) Q_c e^(Aᵀτ) dτ from expm([[−A, Q_c], [0, Aᵀ]] T)
    V = np.zeros((2 * n, 2 * n))
    V[:n, :n] = -A
    V[:n, n:] = model.Qc
    V[n:, n:] = A.T
    G = scipy.linalg.expm(V * T)
    Q = G[n:, n:].T @ G[:n, n:]
    return out[:n], J, 0.5 * (Q + Q.T)


def initial_ekf_state(settings: EkfSettings) -> EkfState:
    """x0 = 0 with θ0 of the initial contact; P0 = the measurement variances for the measured
    states, (1 kN)² for F and M, ``initial_parameter_std²`` for θ."""
    c, ref = settings.initial_contact, NOMINAL_CONTACT
    x = np.zeros(N)
    x[N_DYN:] = (
        c.f11_N / ref.f11_N,
        c.f22_N / ref.f11_N,
        c.f11_N * c.conicity / (ref.f11_N * ref.conicity),
    )
    p = np.ones(N)
    p[N_DYN:] = settings.initial_parameter_std**2
    return EkfState(
        x=x,
        P=np.diag(p),
        samples=0,
        updates=0,
        skipped=0,
        nan_runs=np.zeros(len(MEASURED) + 2, dtype=np.int64),
        started=0,
        rejected=0,
        gate_runs=np.zeros(len(MEASURED), dtype=np.int64),
        gate_releases=0,
        recoveries=0,
        innovation_scale=np.ones(len(MEASURED)),
    )


def _inputs(
    sample: WheelsetSample, k_l: float, suspension_channel: bool
) -> tuple[np.ndarray, np.ndarray]:
    z = np.array(
        [
            sample.lateral_velocity_m_s,
            sample.lateral_displacement_m,
            sample.yaw_rate_rad_s,
            sample.yaw_angle_rad,
        ],
        dtype=float,
    )
    x_a = sample.axle_position_m
    if math.isnan(x_a):
        w_b = b = 0.0
    else:
        w_b = sample.body_lateral_velocity_m_s + x_a * sample.body_yaw_rate_rad_s
        b = sample.body_lateral_displacement_m + x_a * sample.body_yaw_angle_rad
    # z_F = K_l (b − (y − y_t)); NaN (not measured) without the suspension channel
    z_force = k_l * (b - z[1]) if suspension_channel else math.nan
    # an unknown curve (NaN) is straight level track; x_a κ is 0 without a body (Model 1)
    kappa = 0.0 if math.isnan(sample.curvature_1_m) else sample.curvature_1_m
    cant = 0.0 if math.isnan(sample.cant_rad) else sample.cant_rad
    x_kappa = 0.0 if math.isnan(x_a) else x_a * kappa
    return np.append(z, z_force), np.array(
        [sample.torque_N_m, w_b, kappa, cant, x_kappa], dtype=float
    )


def ekf_step(
    state: EkfState, sample: WheelsetSample, settings: EkfSettings, model: _Model
) -> EkfState:
    """Measurement update with the sample's states, then prediction over the sample with its
    held torque.

    Non-finite measurements are left out of the update, and so are outliers (the innovation
    gate of :class:`EkfSettings`); a sample with nothing left to update from, or with a
    non-finite torque or body velocity (no prediction), is counted in ``skipped``. An update
    that fails numerically keeps x and P as they were (``recoveries``): nothing non-finite
    ever enters the state.
    """
    z, v = _inputs(
        sample, settings.vehicle.suspension.lateral_stiffness_N_m, settings.suspension_channel
    )
    D = STATE_SCALE[:N_MEAS]
    finite = np.isfinite(z)
    held = v[:2]  # torque and body velocity (the curve inputs are always finite)
    nan_runs = np.where(np.append(finite, np.isfinite(held)), 0, state.nan_runs + 1)
    x, P = state.x, state.P
    samples, updates, started = state.samples + 1, state.updates, state.started
    skipped, rejected, releases = state.skipped, state.rejected, state.gate_releases
    recoveries = state.recoveries
    gate_runs = state.gate_runs.copy()
    scale = state.innovation_scale
    counted = False  # this sample already counted in skipped
    if not started and np.all(finite[:4]):
        # first complete sample: start the measured states (F too, if measured) at their
        # measurements
        x = x.copy()
        x[:N_MEAS] = np.where(finite, z, x[:N_MEAS] * D) / D
        started = 1
    elif started:
        y_all = np.where(finite, z, 0.0) / D - x[:N_MEAS]
        r2 = y_all**2 / (np.diag(P)[:N_MEAS] + model.R)  # normalised squared innovation
        limit = settings.innovation_gate**2 * np.maximum(1.0, scale)
        inlier = finite & (r2 <= limit)
        outlier = finite & ~inlier
        a = 1.0 / settings.gate_memory_samples
        scale = np.where(finite, (1.0 - a) * scale + a * np.minimum(r2, limit), scale)
        release = outlier & (gate_runs + 1 >= settings.gate_release_samples)
        releases += int(np.count_nonzero(release))
        rejected += int(np.count_nonzero(outlier & ~release))
        gate_runs = np.where(outlier & ~release, gate_runs + 1, 0)
        rows = np.flatnonzero(inlier | release)
        updated = None
        if rows.size:
            updated = _measurement_update(x, P, y_all[rows], rows, model.R[rows])
            if updated is None:
                recoveries += 1
            else:
                x, P = updated
                updates += 1
        if not rows.size or updated is None:
            skipped += 1
            counted = True
    if not (started and np.all(np.isfinite(held))):
        if started and not counted:
            skipped += 1  # updated, but no prediction over this sample
        return EkfState(
            x, P, samples, updates, skipped, nan_runs, started, rejected, gate_runs, releases,
            recoveries, scale,
        )  # fmt: skip
    # prediction: x⁻ = f(x, u), P⁻ = F P Fᵀ + Q
    xi, J, Q_dyn = _transition(model, x[N_DYN:], x[:N_DYN], v, settings.sample_period_s)
    F = np.eye(N)
    F[:N_DYN, :] = J
    Q = np.zeros((N, N))
    Q[:N_DYN, :N_DYN] = Q_dyn
    Q[N_DYN:, N_DYN:] = model.q_theta * np.eye(N_PAR)
    x_new = np.concatenate((xi, x[N_DYN:]))
    P_new = F @ P @ F.T + Q
    P_new = 0.5 * (P_new + P_new.T)
    if np.all(np.isfinite(x_new)) and np.all(np.isfinite(P_new)):
        x, P = x_new, P_new
    else:
        recoveries += 1
    return EkfState(
        x, P, samples, updates, skipped, nan_runs, started, rejected, gate_runs, releases,
        recoveries, scale,
    )  # fmt: skip


def _measurement_update(
    x: np.ndarray, P: np.ndarray, y: np.ndarray, rows: np.ndarray, r: np.ndarray
) -> tuple[np.ndarray, np.ndarray] | None:
    """Kalman update of (x, P) with the innovations ``y`` of the measured ``rows`` (Joseph
    form); None if it fails numerically."""
    H = np.zeros((rows.size, N))
    H[np.arange(rows.size), rows] = 1.0
    R = np.diag(r)
    # S = H P⁻ Hᵀ + R
    S = P[np.ix_(rows, rows)] + R
    try:
        # Kalman gain K = P⁻ Hᵀ S⁻¹
        K = np.linalg.solve(S, P[rows, :]).T
    except np.linalg.LinAlgError:
        return None
    # x = x⁻ + K y
    x_new = x + K @ y
    # Joseph form: P = (I − K H) P⁻ (I − K H)ᵀ + K R Kᵀ
    I_KH = np.eye(N) - K @ H
    P_new = I_KH @ P @ I_KH.T + K @ R @ K.T
    if not (np.all(np.isfinite(x_new)) and np.all(np.isfinite(P_new))):
        return None
    return x_new, P_new


def contact_of(state: EkfState, settings: EkfSettings) -> ContactEstimate:
    """(f11, f22, λ) of the state; ``valid`` needs ``min_samples`` updates and positive values."""
    ref = NOMINAL_CONTACT
    f11 = float(state.x[N_DYN] * ref.f11_N)
    f22 = float(state.x[N_DYN + 1] * ref.f11_N)
    lam = float(state.x[N_DYN + 2] / state.x[N_DYN] * ref.conicity) if state.x[N_DYN] else math.nan
    f_wheel = 0.5 * (f11 + f22)
    values = (f11, f22, f_wheel, lam)
    valid = (
        all(math.isfinite(a) and a > 0 for a in values) and state.updates >= settings.min_samples
    )
    return ContactEstimate(f11, f22, f_wheel, lam, valid)


def standard_errors_of(state: EkfState) -> np.ndarray:
    """(3,) delta-method standard errors of (f11 in N, f22 in N, λ) from P_θθ (NaN where
    unknown).

    Notes
    -----
    With θ = (θ_f11, θ_f22, θ_f11λ) and P_θθ their covariance (scaled)::

        se(f11) = f_ref √P_00,   se(f22) = f_ref √P_11,   se(λ) = λ_ref √(gᵀ P_θθ g),
        g = ∂(θ_f11λ / θ_f11)/∂θ = (−θ_f11λ / θ_f11², 0, 1 / θ_f11)

    (f_ref, λ_ref those of the nominal contact, as :func:`contact_of`). The interval is the
    filter's own: it is right if the model and its noise intensities are.
    """
    ref = NOMINAL_CONTACT
    P = state.P[N_DYN:, N_DYN:]
    with np.errstate(invalid="ignore"):
        out = np.full(3, math.nan)
        out[:2] = ref.f11_N * np.sqrt(np.diag(P)[:2])
        t0, t2 = state.x[N_DYN], state.x[N_DYN + 2]
        if t0:
            g = np.array([-t2 / (t0 * t0), 0.0, 1.0 / t0])
            out[2] = ref.conicity * np.sqrt(g @ P @ g)
    return out


def kernel_constants(settings: EkfSettings) -> K.Constants:
    """The :class:`~estimators.ekf_kernel.Constants` of ``settings`` (cached)."""
    return _kernel_constants(settings)


@functools.lru_cache(maxsize=32)
def _kernel_constants(settings: EkfSettings) -> K.Constants:
    model = _model(settings)
    (A_f22, A_f11, A_f11lam), (B_f22, B_f11, B_f11lam) = model.dA, model.dB
    # ∂[A, B]/∂θ in θ order, as _transition's partials
    dA = np.array([np.hstack(p) for p in ((A_f11, B_f11), (A_f22, B_f22), (A_f11lam, B_f11lam))])
    # a power-of-two balance of Z at the initial θ (LAPACK gebal): exact to apply
    theta0 = initial_ekf_state(settings).x[N_DYN:]
    Z = np.zeros((K.N_AUG, K.N_AUG))
    Z[:N_DYN, :] = np.hstack((model.A0, model.B)) + np.tensordot(theta0, dA, axes=1)
    _, (balance, _) = scipy.linalg.matrix_balance(
        Z * settings.sample_period_s, permute=False, separate=True
    )
    if not np.all(np.frexp(balance)[0] == 0.5):
        raise ValueError(f"the balance of Z must be powers of two, got {balance}")
    coef = np.zeros(K.N_COEF)
    coef[K.COEF_T] = settings.sample_period_s
    coef[K.COEF_Q_THETA] = model.q_theta
    coef[K.COEF_GATE] = settings.innovation_gate
    coef[K.COEF_GATE_WEIGHT] = 1.0 / settings.gate_memory_samples
    coef[K.COEF_F_REF] = NOMINAL_CONTACT.f11_N
    coef[K.COEF_CONICITY_REF] = NOMINAL_CONTACT.conicity
    coef[K.COEF_LATERAL_STIFFNESS] = settings.vehicle.suspension.lateral_stiffness_N_m
    flags = np.zeros(K.N_FLAGS, dtype=np.int64)
    flags[K.FLAG_MIN_SAMPLES] = settings.min_samples
    flags[K.FLAG_RELEASE_SAMPLES] = settings.gate_release_samples
    flags[K.FLAG_SUSPENSION_CHANNEL] = int(settings.suspension_channel)
    constants = K.Constants(
        A0=model.A0.copy(),
        dA=dA,
        dA_nonzero=np.argwhere(dA != 0.0).astype(np.int64),
        B=model.B.copy(),
        Qc=model.Qc.copy(),
        balance=np.asarray(balance, dtype=float),
        R=model.R.copy(),
        scale=STATE_SCALE[: len(MEASURED)].copy(),
        coef=coef,
        flags=flags,
    )
    for array in constants:
        array.setflags(write=False)
    return constants


def kernel_state_of(state: EkfState) -> K.KernelState:
    """The arrays the kernel updates in place, from an :class:`EkfState` (copies)."""
    counts = np.array([getattr(state, name) for name in K.COUNT_FIELDS], dtype=np.int64)
    return K.KernelState(
        x=np.array(state.x, dtype=float),
        P=np.array(state.P, dtype=float),
        counts=counts,
        nan_runs=np.array(state.nan_runs, dtype=np.int64),
        gate_runs=np.array(state.gate_runs, dtype=np.int64),
        innovation_scale=np.array(state.innovation_scale, dtype=float),
    )


def ekf_state_of(k: K.KernelState) -> EkfState:
    """The :class:`EkfState` of kernel arrays (copies)."""
    counts = {name: int(k.counts[i]) for i, name in enumerate(K.COUNT_FIELDS)}
    return EkfState(
        x=k.x.copy(),
        P=k.P.copy(),
        nan_runs=k.nan_runs.copy(),
        gate_runs=k.gate_runs.copy(),
        innovation_scale=k.innovation_scale.copy(),
        **counts,
    )


#: the WheelsetSample fields of the kernel inputs, in ``IN_*`` order (the axle comes last)
_INPUT_FIELDS = (
    "lateral_velocity_m_s",
    "lateral_displacement_m",
    "yaw_rate_rad_s",
    "yaw_angle_rad",
    "torque_N_m",
    "body_lateral_velocity_m_s",
    "body_yaw_rate_rad_s",
    "body_lateral_displacement_m",
    "body_yaw_angle_rad",
    "curvature_1_m",
    "cant_rad",
)


def block_inputs(block: WheelsetBlock) -> np.ndarray:
    """The (N, N_INPUTS) kernel input of a block (:mod:`estimators.ekf_kernel` ``IN_*``)."""
    out = np.empty((block.size, K.N_INPUTS))
    for c, name in enumerate(_INPUT_FIELDS):
        out[:, c] = block.column(name)
    out[:, K.IN_AXLE] = block.axle_position_m
    return out


class EkfEstimator(KernelBackedState):
    """Joint state–parameter EKF of one wheelset (module notes); the Estimator protocol.

    Parameters
    ----------
    settings : :class:`EkfSettings`.

    Notes
    -----
    :meth:`update` is the readable reference, :func:`ekf_step` sample by sample (scipy's
    ``expm``). :meth:`update_samples` (:class:`~estimators.base.SampleBlockEstimator`) takes
    a block in one call of the compiled :func:`~estimators.ekf_kernel.ekf_run`: the same
    estimates to rounding (``tests/test_ekf_kernel.py``), and the same state after. The
    self-tuning loop feeds it blocks of one sample.
    """

    required_signals = REQUIRED_SIGNALS
    required_body_signals = REQUIRED_BODY_SIGNALS

    def __init__(self, settings: EkfSettings) -> None:
        if not isinstance(settings, EkfSettings):
            raise TypeError(f"EkfEstimator needs EkfSettings, got {type(settings).__name__}")
        self._settings = settings
        self._model = _model(settings)
        self._constants: K.Constants | None = None  # built at the first block
        self._work: K.Work | None = None
        self.reset()

    # the state in one form or both (KernelBackedState): EkfState, the kernel's arrays
    def _to_python(self, kernel: K.KernelState) -> EkfState:
        return ekf_state_of(kernel)

    def _to_kernel(self, python: EkfState) -> K.KernelState:
        return kernel_state_of(python)

    @property
    def settings(self) -> EkfSettings:
        return self._settings

    def reset(self) -> None:
        self._state = initial_ekf_state(self._settings)
        self._estimate = contact_of(self._state, self._settings)

    def update(self, sample: WheelsetSample) -> ContactEstimate:
        # an overflow is caught by the finiteness checks of ekf_step (``recoveries``)
        with np.errstate(over="ignore", invalid="ignore"):
            self._state = ekf_step(self._state, sample, self._settings, self._model)
        self._estimate = contact_of(self._state, self._settings)
        return self._estimate

    def update_samples(self, block: WheelsetBlock, snapshot_every: int = 0) -> BlockOutput:
        """A block of samples in one compiled call; the numbers of :meth:`update` sample by
        sample (:class:`~estimators.base.SampleBlockEstimator`).

        Parameters
        ----------
        block : the samples (``t_s`` is not used).
        snapshot_every : > 0: the identifiability (:meth:`diagnostics` ``condition_number``,
            ``min_information``) after every sample whose 1-based index since :meth:`reset`
            is a multiple of it; 0: none.
        """
        if self._constants is None:
            self._constants = kernel_constants(self._settings)
            self._work = K.work()
        x = block_inputs(block)
        n = x.shape[0]
        state = self._kernel_state()
        done = int(state.counts[K.COUNT_SAMPLES])
        every = int(snapshot_every)
        m = (done + n) // every - done // every if every > 0 else 0
        snapshots = np.empty((m, N_PAR, N_PAR))
        out = np.empty((n, len(K.OUT_COLUMNS)))
        se = np.empty((n, len(STANDARD_ERROR_FIELDS)))
        K.ekf_run(self._constants, state, self._work, x, out, every, snapshots, se)
        if n:
            self._estimate = ContactEstimate(
                *(float(v) for v in out[-1, :4]), valid=bool(out[-1, 4] > 0.5)
            )
        estimates = ContactEstimates(out[:, 0], out[:, 1], out[:, 2], out[:, 3], out[:, 4] > 0.5)
        return BlockOutput(estimates, np.column_stack(information_diagnostics_many(snapshots)), se)

    @property
    def estimate(self) -> ContactEstimate:
        return self._estimate

    def standard_errors(self) -> np.ndarray:
        """(3,) standard errors of (f̂11 in N, f̂22 in N, λ̂) now (:func:`standard_errors_of`)."""
        return standard_errors_of(self._state)

    @property
    def x(self) -> np.ndarray:
        """Physical state estimate (a copy), ordered as :data:`STATE_NAMES`."""
        return self._state.x * STATE_SCALE

    @property
    def skipped(self) -> int:
        """Samples without a measurement update or without a prediction (see EkfState)."""
        return self._state.skipped

    @property
    def rejected(self) -> int:
        """Channel-samples the innovation gate left out of the update."""
        return self._state.rejected

    @property
    def recoveries(self) -> int:
        """Samples whose update failed numerically; x and P were kept."""
        return self._state.recoveries

    def missing_channels(self) -> tuple[str, ...]:
        """Channels non-finite for the last :data:`MISSING_AFTER_SAMPLES` samples."""
        names = (*MEASURED, "torque", "body")
        out = [
            n
            for n, r in zip(names, self._state.nan_runs, strict=True)
            if r >= MISSING_AFTER_SAMPLES
        ]
        if "body" in out:
            out[out.index("body")] = "body.lateral_velocity"
        if "suspension_force" in out:
            # derived: without y − y_t, or without the body's displacement or yaw angle
            out.remove("suspension_force")
            if self._settings.suspension_channel and "lateral_displacement" not in out:
                out.append("body.lateral_displacement")
        return tuple(out)

    def diagnostics(self) -> dict[str, float]:
        """Condition number and smallest eigenvalue of the parameter information ``P_θθ⁻¹``
        (scaled θ), the filter's counterpart of the regression information."""
        return information_diagnostics(self._state.P[N_DYN:, N_DYN:])

    def information_covariance(self) -> np.ndarray:
        """A copy of the P_θθ whose :func:`information_diagnostics` is :meth:`diagnostics`."""
        return self._state.P[N_DYN:, N_DYN:].copy()

    def get_state(self) -> dict[str, Any]:
        """A copy of every field of :class:`EkfState` (``x`` scaled)."""
        return {
            k: (v.copy() if isinstance(v, np.ndarray) else v)
            for k, v in self._state._asdict().items()
        }

    def set_state(self, state: dict[str, Any]) -> None:
        missing = sorted(set(EkfState._fields) - set(state))
        if missing:
            raise ValueError(f"state lacks {missing}")
        x, P = np.array(state["x"], dtype=float), np.array(state["P"], dtype=float)
        runs = np.array(state["nan_runs"], dtype=np.int64)
        gates = np.array(state["gate_runs"], dtype=np.int64)
        scale = np.array(state["innovation_scale"], dtype=float)
        shapes = ((N,), (N, N), self._state.nan_runs.shape, self._state.gate_runs.shape)
        got = (x.shape, P.shape, runs.shape, gates.shape)
        if got != shapes or scale.shape != gates.shape:
            raise ValueError(
                "state x, P, nan_runs, gate_runs, innovation_scale must have shapes "
                f"{(*shapes, gates.shape)}; got {(*got, scale.shape)}"
            )
        arrays = {"x": x, "P": P, "nan_runs": runs, "gate_runs": gates, "innovation_scale": scale}
        ints = {k: int(state[k]) for k in EkfState._fields if k not in arrays}
        self._state = EkfState(**arrays, **ints)
        self._estimate = contact_of(self._state, self._settings)


#: the overrides the registry factory accepts: every setting but the two it is given.
_FIELDS = {f.name for f in dataclasses.fields(EkfSettings)} - {"vehicle", "sample_rate_hz"}


def ekf(
    *,
    vehicle: VehicleParams,
    sample_rate_hz: float,
    sensor_noise: SensorNoise | None = None,
    **overrides: Any,
) -> EkfEstimator:
    """Registry factory: :class:`EkfEstimator` with :class:`EkfSettings` fields as overrides;
    ``sensor_noise`` (the sensors' noise as the run or the log states it; default the
    simulator's) sets the measurement covariance R."""
    if sensor_noise is not None:
        overrides["sensor_noise"] = sensor_noise
    unknown = set(overrides) - _FIELDS
    if unknown:
        raise ValueError(
            f"unknown setting(s) {sorted(unknown)} for ekf; accepted: {sorted(_FIELDS)}"
        )
    return EkfEstimator(EkfSettings(vehicle=vehicle, sample_rate_hz=sample_rate_hz, **overrides))


def ekf_white_track(
    *,
    vehicle: VehicleParams,
    sample_rate_hz: float,
    sensor_noise: SensorNoise | None = None,
    **overrides: Any,
) -> EkfEstimator:
    """Registry factory of ``"ekf-white-track"``: :func:`ekf` with the track velocity as white
    process noise (``track_velocity_model="white"``), as the EKF had it before; kept for
    comparison (docs/structured.md, "The track velocity")."""
    settings = {"track_velocity_model": "white", **overrides}
    return ekf(
        vehicle=vehicle, sample_rate_hz=sample_rate_hz, sensor_noise=sensor_noise, **settings
    )


def ekf_random_walk(
    *,
    vehicle: VehicleParams,
    sample_rate_hz: float,
    sensor_noise: SensorNoise | None = None,
    **overrides: Any,
) -> EkfEstimator:
    """Registry factory of ``"ekf-random-walk"``: :func:`ekf` with neither the curve inputs
    nor the suspension channel (``curve_input=False``, ``suspension_channel=False``): the
    curving force and moment, and the offset of F, left to the random walks of F, M and their
    rates, as the EKF had them before; kept for comparison (docs/structured.md)."""
    settings = {"curve_input": False, "suspension_channel": False, **overrides}
    return ekf(
        vehicle=vehicle, sample_rate_hz=sample_rate_hz, sensor_noise=sensor_noise, **settings
    )


#: the parameter walk of ``"ekf-slow-walk"`` (a quarter of the default's)
SLOW_PARAMETER_WALK = 0.0125


def ekf_slow_walk(
    *,
    vehicle: VehicleParams,
    sample_rate_hz: float,
    sensor_noise: SensorNoise | None = None,
    **overrides: Any,
) -> EkfEstimator:
    """Registry factory of ``"ekf-slow-walk"``: :func:`ekf` with a quarter of the parameter
    walk (:data:`SLOW_PARAMETER_WALK`): a memory about four times longer, less noise in the
    estimate where the parameters hold and more lag where they move; the slow filter of
    ``"fused"`` (docs/structured.md, "Fusion")."""
    settings = {"parameter_walk": SLOW_PARAMETER_WALK, **overrides}
    return ekf(
        vehicle=vehicle, sample_rate_hz=sample_rate_hz, sensor_noise=sensor_noise, **settings
    )
