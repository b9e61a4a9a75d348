"""The LIF regression of one wheelset (Eq. 9, 10) and the mapping θ → (f11, f22, λ).

Model 1 seen from the yaw rate ψ̇ and the yaw torque u (Eq. 9, docs/assumptions.md correction 1)::

    (p⁵ + a4 p⁴ + a3 p³ + a2 p² + a1 p + a0) ψ̇ = (b4 p⁴ + b3 p³ + b2 p²) u

Five window integrals (Eq. 6) and the LIF operators ``J_i^5`` (Eq. 7, :mod:`estimators.lif`)
give the regression of Eq. 10::

    y_Γ(k) = J_5^5 ψ̇(k)
    φ_Γ(k) = [−J_4^5 ψ̇ … −J_0^5 ψ̇,  J_4^5 u  J_3^5 u  J_2^5 u](k)
    θ      = [a4 a3 a2 a1 a0  b4 b3 b2]

ψ̇ is a smooth measured signal (spline order ``a``, default 1). The torque is computed at each
sample and held over the sample period, so its operators are the exact zero-order-hold ones
by default (``torque_operator="zoh"``); ``"smooth"`` treats it as a spline of order
``torque_order`` like the paper, to measure the equation error that adds.

Scaling
-------
θ spans about 1e−3 (b4) to 1e8 (a1), which ruins the conditioning of P. Every column is
scaled by a fixed factor from the *reference* contact parameters (default
:data:`railsim.params.NOMINAL_CONTACT`) and the regressand by a fixed reference level::

    ỹ = y_Γ / s_y,   φ̃_j = φ_j c_j / s_y,   θ̃_j = θ_j / c_j,   so   ỹ = φ̃ᵀ θ̃

* ``c_j = |θ_ref,j|``, so the reference θ̃ is ``[1 1 1 1 0 1 1 1]``; ``a0`` (true value 0)
  gets ``c = |a1_ref| · 2π f_ref``, which makes its term as large as the a1 term at f_ref.
* ``s_y = ψ̇_ref · |1 − exp(−j 2π f_ref l_f T)|⁵``: a yaw rate of amplitude ψ̇_ref at f_ref
  gives ``|ỹ| = 1`` whatever fs and l_f (``|1 − e^(−jωl_fT)|⁵`` is the gain of ``J_5^5``).
  Defaults ψ̇_ref = 0.1 rad/s, f_ref = 10 Hz (about the kinematic frequency of the nominal
  wheelset at 83 m/s); at 300 Hz and l_f = 3, ``s_y = 9.02e−3 rad/s``.

Each scaled regressor is then the size of its term of Eq. 10 in units of s_y, and the
equation error ε is in those units too: the unit of ε_min and κ. P is the covariance of θ̃.

Mapping
-------
:func:`contact_from_theta` uses (the choice is measured in ``docs/estimators.md``)::

    lat  = b3 / b4                  = 2 f22/(m v) + C_l/m      (b_normalisation="estimated")
    lat  = b3 · I                                               (b_normalisation="known")
    yaw  = a4 − lat                 = 2 f11 l²/(I v)
    f22  = (lat − C_l/m) m v / 2
    f11  = yaw I v / (2 l²)
    λ    = a1 l r0 / (v² · yaw · (lat − C_l/m))       (= a1 I r0 m / (4 f11 f22 l))
    f_wheel = (f11 + f22) / 2

With the default ``"estimated"`` every output is invariant to a common scale error of the b's
(torque gain, operator gain): b4 enters only through b3/b4 and the known I cancels out of λ.
``"known"`` uses the known I instead: at 300 Hz it halves the f11 and f22 errors when the
torque gain is exact (the LIF bias of b4 is a few per cent), but takes a torque gain error whole
into f22; λ and f_wheel are better or equal with ``"estimated"``. a2 and a3 only add
``K_l/m``-weighted copies of ``yaw``; a2 and b2 are the worst-determined coefficients and the
combinations that use them are 10–100× worse in the measurements.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from estimators import paper_lif_kernel as K
from estimators.algorithms import (
    COUNT_CLAMPS,
    COUNT_HELD,
    COUNT_RESETS,
    COUNT_SKIPPED,
    COUNT_UPDATES,
    AlgorithmState,
    LaeSettings,
    LaeVffSettings,
    LseSettings,
    _args,
    _pack,
    _step_work,
    _unpack,
    initial_state,
    step_work,
)
from estimators.base import ContactEstimate, ContactEstimates, WheelsetSample
from estimators.lif import LifBank
from railsim.models import yaw_rate_transfer_coefficients
from railsim.params import NOMINAL_CONTACT, ContactParams, VehicleParams

#: Model order n of Eq. 9 (the yaw-rate/torque transfer function with its pole at s = 0).
ORDER = 5
#: θ of Eq. 10.
THETA_NAMES = ("a4", "a3", "a2", "a1", "a0", "b4", "b3", "b2")
#: Derivative orders i of the regressors of Eq. 10: ψ̇ uses J_4 … J_0, u uses J_4 … J_2.
YAW_RATE_ORDERS = (4, 3, 2, 1, 0)
TORQUE_ORDERS = (4, 3, 2)
TORQUE_OPERATORS = ("zoh", "smooth")
B_NORMALISATIONS = ("estimated", "known")


@dataclass(frozen=True, kw_only=True)
class RegressionSettings:
    """How ψ̇ and u become (ỹ, φ̃) for one wheelset.

    Attributes
    ----------
    vehicle : known vehicle parameters (m, I, l, r0, v, K_l, C_l).
    sample_rate_hz : fs of ψ̇ and u (the paper: 300 Hz).
    lf : LIF window length factor l_f (the paper: 3).
    yaw_rate_order : spline order ``a`` of the yaw-rate interpolation (the paper: 1).
    torque_operator : ``"zoh"`` (exact for the held torque, default) or ``"smooth"``.
    torque_order : spline order ``b`` of the torque for ``torque_operator="smooth"``.
    reference_contact : contact parameters whose θ fixes the column scales.
    yaw_rate_scale_rad_s : ψ̇_ref, reference yaw-rate amplitude of the regressand scale s_y.
    reference_frequency_hz : f_ref, reference frequency of the scales (default 10 Hz, about
        the kinematic frequency of the nominal wheelset at 83 m/s).
    """

    vehicle: VehicleParams = field(default_factory=VehicleParams)
    sample_rate_hz: float = 300.0
    lf: int = 3
    yaw_rate_order: int = 1
    torque_operator: str = "zoh"
    torque_order: int = 1
    reference_contact: ContactParams = NOMINAL_CONTACT
    yaw_rate_scale_rad_s: float = 0.1
    reference_frequency_hz: float = 10.0

    def __post_init__(self) -> None:
        for name in ("sample_rate_hz", "yaw_rate_scale_rad_s", "reference_frequency_hz"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(
                    f"RegressionSettings.{name} must be a positive finite number, got {value!r}"
                )
        for name, minimum in (("lf", 1), ("yaw_rate_order", 0), ("torque_order", 0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
                raise ValueError(
                    f"RegressionSettings.{name} must be an integer >= {minimum}, got {value!r}"
                )
        if self.torque_operator not in TORQUE_OPERATORS:
            raise ValueError(
                "RegressionSettings.torque_operator must be 'zoh' or 'smooth', "
                f"got {self.torque_operator!r}"
            )

    @property
    def sample_period_s(self) -> float:
        return 1.0 / self.sample_rate_hz

    @property
    def window_s(self) -> float:
        """Length of one integration window, ``l_f T``."""
        return self.lf * self.sample_period_s

    @property
    def output_scale(self) -> float:
        """s_y = ψ̇_ref · |1 − exp(−j 2π f_ref l_f T)|⁵, ψ̇_ref times the gain of J_5^5 at f_ref."""
        omega_window = 2.0 * math.pi * self.reference_frequency_hz * self.window_s
        return self.yaw_rate_scale_rad_s * abs(2.0 * math.sin(omega_window / 2.0)) ** ORDER


def theta_from_contact(contact: ContactParams, vehicle: VehicleParams) -> np.ndarray:
    """Physical θ = [a4 a3 a2 a1 a0 b4 b3 b2] of Eq. 9 (correction 1)."""
    coefficients = yaw_rate_transfer_coefficients(vehicle, contact)
    return np.array([coefficients[name] for name in THETA_NAMES])


def theta_scale(settings: RegressionSettings) -> np.ndarray:
    """Column scales c (8,): ``θ̃ = θ / c`` (see the module docstring)."""
    c = np.abs(theta_from_contact(settings.reference_contact, settings.vehicle))
    a0, a1 = THETA_NAMES.index("a0"), THETA_NAMES.index("a1")
    c[a0] = c[a1] * 2.0 * math.pi * settings.reference_frequency_hz
    return c


def scale_theta(theta: np.ndarray, settings: RegressionSettings) -> np.ndarray:
    """Physical θ → scaled θ̃."""
    return np.asarray(theta, dtype=float) / theta_scale(settings)


def unscale_theta(theta_scaled: np.ndarray, settings: RegressionSettings) -> np.ndarray:
    """Scaled θ̃ → physical θ."""
    return np.asarray(theta_scaled, dtype=float) * theta_scale(settings)


def lif_banks(settings: RegressionSettings) -> tuple[LifBank, LifBank]:
    """The LIF banks ``[J_5 … J_0]`` of ψ̇ and of u.

    The common normaliser of Eq. 7 (``N_b`` of the other signal) is included: for the held
    torque the yaw-rate operators carry ``N_0 = 1`` and the torque ones ``N_a``.
    """
    T, lf, a = settings.sample_period_s, settings.lf, settings.yaw_rate_order
    if settings.torque_operator == "zoh":
        return LifBank.smooth(ORDER, lf, T, a=a, b=0), LifBank.held(ORDER, lf, T, b=a)
    b = settings.torque_order
    return LifBank.smooth(ORDER, lf, T, a=a, b=b), LifBank.smooth(ORDER, lf, T, a=b, b=a)


def warmup_samples(settings: RegressionSettings) -> int:
    """Samples before the LIF delay lines hold only measured data (``L − 1``)."""
    yaw_bank, torque_bank = lif_banks(settings)
    return max(yaw_bank.length, torque_bank.length) - 1


def regression_from_lif(
    yaw_rate_lif: np.ndarray, torque_lif: np.ndarray, settings: RegressionSettings
) -> tuple[np.ndarray, np.ndarray]:
    """Scaled (ỹ, φ̃) of Eq. 10 from the LIF outputs.

    Parameters
    ----------
    yaw_rate_lif : (..., 6) ``[J_5 … J_0] ψ̇`` (rad/s · s^(5−i)).
    torque_lif : (..., 6) ``[J_5 … J_0] u`` (N m · s^(5−i)).
    settings : regression settings.

    Returns
    -------
    y : (...) ``J_5 ψ̇ / s_y``.
    phi : (..., 8) ``[−J_4 ψ̇ … −J_0 ψ̇, J_4 u, J_3 u, J_2 u] · c / s_y``.
    """
    yaw_rate_lif = np.asarray(yaw_rate_lif, dtype=float)
    torque_lif = np.asarray(torque_lif, dtype=float)
    s_y = settings.output_scale
    # column r of a bank is J_(5−r)
    phi = np.concatenate(
        (
            -yaw_rate_lif[..., [ORDER - i for i in YAW_RATE_ORDERS]],
            torque_lif[..., [ORDER - i for i in TORQUE_ORDERS]],
        ),
        axis=-1,
    )
    return yaw_rate_lif[..., 0] / s_y, phi * (theta_scale(settings) / s_y)


def regression(
    yaw_rate_rad_s: np.ndarray, torque_N_m: np.ndarray, settings: RegressionSettings
) -> tuple[np.ndarray, np.ndarray]:
    """Scaled (ỹ, φ̃) of Eq. 10 for a whole record (batch form; zero initial delay lines).

    Parameters
    ----------
    yaw_rate_rad_s : (N,) measured ψ̇ at t = kT.
    torque_N_m : (N,) torque u_k, held over [kT, (k+1)T).
    settings : regression settings.

    Returns
    -------
    y : (N,) and phi : (N, 8). The first :func:`warmup_samples` rows still see the zero
    initial delay lines and do not satisfy Eq. 10.
    """
    yaw_bank, torque_bank = lif_banks(settings)
    yaw_out, _ = yaw_bank.filter(yaw_rate_rad_s)
    torque_out, _ = torque_bank.filter(torque_N_m)
    return regression_from_lif(yaw_out, torque_out, settings)


def _check_normalisation(b_normalisation: str) -> None:
    if b_normalisation not in B_NORMALISATIONS:
        raise ValueError(f"b_normalisation must be 'estimated' or 'known', got {b_normalisation!r}")


def contact_arrays(
    theta: np.ndarray, vehicle: VehicleParams, b_normalisation: str = "estimated"
) -> dict[str, np.ndarray]:
    """The mapping of :func:`contact_from_theta` for many θ at once.

    Parameters
    ----------
    theta : (..., 8) physical θ.
    vehicle : known vehicle parameters.
    b_normalisation : ``"estimated"`` (b3/b4, default) or ``"known"`` (b3 I).

    Returns
    -------
    dict with arrays ``f11_hat_N``, ``f22_hat_N``, ``f_wheel_hat_N``, ``conicity_hat`` (...)
    and the boolean ``valid`` (...): all four finite and positive.
    """
    _check_normalisation(b_normalisation)
    theta = np.asarray(theta, dtype=float)
    a4, a1, b4, b3 = (theta[..., THETA_NAMES.index(name)] for name in ("a4", "a1", "b4", "b3"))
    ws, v = vehicle.wheelset, vehicle.speed_m_s
    m, inertia, l, r0 = ws.mass_kg, ws.yaw_inertia_kg_m2, ws.half_gauge_m, ws.rolling_radius_m
    c_l = vehicle.suspension.lateral_damping_N_s_m
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        # b3/b4 = b3 I = 2 f22/(m v) + C_l/m
        lat = b3 / b4 if b_normalisation == "estimated" else b3 * inertia
        creep_lat = lat - c_l / m  # 2 f22/(m v)
        # a4 − b3/b4 = 2 f11 l²/(I v)
        yaw = a4 - lat
        f22 = creep_lat * m * v / 2.0
        f11 = yaw * inertia * v / (2.0 * l**2)
        # a1 = (2 f11 l λ/(I r0)) (2 f22/m) = (yaw v/(l r0)) λ (creep_lat v)
        conicity = a1 * l * r0 / (v**2 * yaw * creep_lat)
        f_wheel = 0.5 * (f11 + f22)
        out = {
            "f11_hat_N": f11,
            "f22_hat_N": f22,
            "f_wheel_hat_N": f_wheel,
            "conicity_hat": conicity,
        }
        valid = np.ones(np.shape(f11), dtype=bool)
        for value in out.values():
            valid &= np.isfinite(value) & (value > 0)
    out["valid"] = valid
    return out


def contact_from_theta(
    theta: np.ndarray, vehicle: VehicleParams, b_normalisation: str = "estimated"
) -> ContactEstimate:
    """Contact parameters from one *physical* θ (see the module docstring for the choice).

    Parameters
    ----------
    theta : (8,) ``[a4 a3 a2 a1 a0 b4 b3 b2]``.
    vehicle : known vehicle parameters.
    b_normalisation : ``"estimated"`` (b3/b4, default) or ``"known"`` (b3 I).

    Returns
    -------
    :class:`ContactEstimate`; ``valid`` is False when θ is not finite or gives a
    non-positive f11, f22 or λ (the numbers are still returned, for diagnosis).
    """
    theta = np.asarray(theta, dtype=float)
    if theta.shape != (len(THETA_NAMES),):
        raise ValueError(f"theta must have shape ({len(THETA_NAMES)},), got {theta.shape}")
    out = contact_arrays(theta, vehicle, b_normalisation)
    return ContactEstimate(
        float(out["f11_hat_N"]),
        float(out["f22_hat_N"]),
        float(out["f_wheel_hat_N"]),
        float(out["conicity_hat"]),
        bool(out["valid"]),
    )


@dataclass(frozen=True, kw_only=True)
class LifEstimatorSettings:
    """Everything a :class:`LifEstimator` is built from (never changed after construction).

    Attributes
    ----------
    regression : :class:`RegressionSettings` (vehicle, fs, l_f, operators, scaling).
    algorithm : :class:`~estimators.algorithms.LseSettings`, ``LaeSettings`` or
        ``LaeVffSettings``; with ``forgetting_per="second"`` its ``sample_period_s`` must be
        ``1 / regression.sample_rate_hz``.
    initial_contact : initial guess; θ̃0 is its scaled θ (default: the nominal contact).
    initial_covariance : p0, ``P0 = p0 I`` in the scaled coordinates. Default 1: a prior
        standard deviation of the order of 100 % on every coefficient, because the reference
        θ̃ is 1; the strongly excited coefficients forget it within a few samples, the
        poorly excited a2 and b2 within a few seconds.
    min_updates : the estimate is ``valid`` only after this many updates of θ (default 8, the
        number of parameters), once the LIF delay lines are full.
    b_normalisation : mapping θ → contact, ``"estimated"`` (b3/b4, default) or ``"known"``
        (b3 I); see :func:`contact_from_theta`.
    """

    regression: RegressionSettings = field(default_factory=RegressionSettings)
    algorithm: LseSettings | LaeSettings | LaeVffSettings
    initial_contact: ContactParams = NOMINAL_CONTACT
    initial_covariance: float = 1.0
    min_updates: int = len(THETA_NAMES)
    b_normalisation: str = "estimated"

    def __post_init__(self) -> None:
        _check_normalisation(self.b_normalisation)
        if not isinstance(self.regression, RegressionSettings):
            raise ValueError(
                "LifEstimatorSettings.regression must be RegressionSettings, "
                f"got {self.regression!r}"
            )
        if not isinstance(self.algorithm, LseSettings | LaeSettings | LaeVffSettings):
            raise ValueError(
                "LifEstimatorSettings.algorithm must be LseSettings, LaeSettings or "
                "LaeVffSettings, "
                f"got {self.algorithm!r}"
            )
        if not isinstance(self.initial_contact, ContactParams):
            raise ValueError(
                "LifEstimatorSettings.initial_contact must be ContactParams, "
                f"got {self.initial_contact!r}"
            )
        p0 = self.initial_covariance
        if not (isinstance(p0, int | float) and math.isfinite(p0) and p0 > 0):
            raise ValueError(
                f"LifEstimatorSettings.initial_covariance must be positive, got {p0!r}"
            )
        if (
            isinstance(self.min_updates, bool)
            or not isinstance(self.min_updates, int)
            or self.min_updates < 0
        ):
            raise ValueError(
                "LifEstimatorSettings.min_updates must be an integer >= 0, "
                f"got {self.min_updates!r}"
            )
        T_alg = self.algorithm.sample_period_s
        if self.algorithm.forgetting_per == "second" and not math.isclose(
            T_alg, self.regression.sample_period_s, rel_tol=1e-9
        ):
            raise ValueError(
                f"algorithm.sample_period_s ({T_alg!r}) must be 1/sample_rate_hz "
                f"({self.regression.sample_period_s!r})"
            )


def information_diagnostics(P: np.ndarray) -> dict[str, float]:
    """Identifiability from a recursive estimator's P: its information matrix is ``P⁻¹``.

    For LSE, ``P⁻¹ = Σ_j γ^(k−j) φ_j φ_jᵀ + γ^k P0⁻¹``, the forgetting-weighted regressor
    information matrix (in the scaled coordinates of θ̃); for LAE the weights also carry
    ``1/|ε̃_j|``, and a trace clamp or reset of P changes it too.

    Returns
    -------
    ``condition_number`` (λ_max / λ_min of P⁻¹; inf when P is not positive definite) and
    ``min_information`` (λ_min of P⁻¹ = 1 / λ_max(P); 0 when P is not positive definite).
    """
    cond, info = information_diagnostics_many(np.asarray(P, dtype=float)[None])
    return {"condition_number": float(cond[0]), "min_information": float(info[0])}


def information_diagnostics_many(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`information_diagnostics` of a stack of P, (M, n, n): (condition_number,
    min_information), arrays of (M,), with the same conventions (inf and 0 where a P is not
    positive definite)."""
    P = np.asarray(P, dtype=float)
    if P.shape[0] == 0:
        return np.empty(0), np.empty(0)
    eig = np.linalg.eigvalsh(0.5 * (P + np.swapaxes(P, -1, -2)))
    good = np.all(np.isfinite(eig), axis=-1) & (eig[:, 0] > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        cond = np.where(good, eig[:, -1] / eig[:, 0], np.inf)
        info = np.where(good, 1.0 / eig[:, -1], 0.0)
    return cond, info


def _estimate_of_row(row: np.ndarray) -> ContactEstimate:
    """The estimate of one row of the compiled kernel's ``out`` (its ``OUT_*`` columns)."""
    return ContactEstimate(
        float(row[K.OUT_F11]),
        float(row[K.OUT_F22]),
        float(row[K.OUT_F_WHEEL]),
        float(row[K.OUT_CONICITY]),
        bool(row[K.OUT_VALID]),
    )


class LifEstimator:
    """A wheelset estimator: LIF delay lines (Eq. 7) + regression (Eq. 10) + Table 1 algorithm.

    Parameters
    ----------
    settings : :class:`LifEstimatorSettings`.

    Notes
    -----
    One call of :meth:`update` pushes ψ̇ and u into their LIF delay lines, forms (ỹ, φ̃) and
    runs the algorithm's pure update once the delay lines are full. Samples must be evenly
    spaced at ``regression.sample_rate_hz``; ``t_s`` is not used. A non-finite ψ̇ or u
    invalidates every regressor whose window contains it: those updates are skipped (counted in
    :attr:`skipped`) and θ, P never see them. The estimator keeps no history.
    """

    def __init__(self, settings: LifEstimatorSettings) -> None:
        if not isinstance(settings, LifEstimatorSettings):
            raise TypeError(
                f"LifEstimator needs LifEstimatorSettings, got {type(settings).__name__}"
            )
        self._settings = settings
        self._yaw_bank, self._torque_bank = lif_banks(settings.regression)
        self._warmup = warmup_samples(settings.regression)
        self.reset()

    @property
    def settings(self) -> LifEstimatorSettings:
        return self._settings

    def reset(self) -> None:
        """Back to the initial guess, empty delay lines and zero counters."""
        s = self._settings
        theta0 = scale_theta(
            theta_from_contact(s.initial_contact, s.regression.vehicle), s.regression
        )
        self._set_algorithm(initial_state(theta0, s.initial_covariance))
        self._yaw_line = self._yaw_bank.initial_state()
        self._torque_line = self._torque_bank.initial_state()
        self._samples = 0
        self._estimate = self._map(self._algorithm)

    # The algorithm state lives in three arrays the compiled kernel updates in place.
    def _set_algorithm(self, state: AlgorithmState) -> None:
        self._theta, self._P, self._counters = _unpack(state)

    @property
    def _algorithm(self) -> AlgorithmState:
        return _pack(self._theta.copy(), self._P.copy(), self._counters)

    def _map(self, state: AlgorithmState) -> ContactEstimate:
        s = self._settings
        estimate = contact_from_theta(
            unscale_theta(state.theta, s.regression), s.regression.vehicle, s.b_normalisation
        )
        ready = self._samples > self._warmup and state.updates >= self._settings.min_updates
        return estimate._replace(valid=estimate.valid and ready)

    def _kernel_constants(self) -> K.Constants:
        """The :class:`~estimators.paper_lif_kernel.Constants` of the settings (built once)."""
        constants = getattr(self, "_constants", None)
        if constants is None:
            s, reg = self._settings, self._settings.regression
            ws, vehicle = reg.vehicle.wheelset, reg.vehicle
            c = theta_scale(reg)
            constants = K.Constants(
                yaw_taps=np.ascontiguousarray(self._yaw_bank.taps),
                torque_taps=np.ascontiguousarray(self._torque_bank.taps),
                phi_weight=c / reg.output_scale,
                output_scale=float(reg.output_scale),
                theta_scale=c,
                algorithm=_args(s.algorithm),
                vehicle=K.Vehicle(
                    mass=float(ws.mass_kg),
                    inertia=float(ws.yaw_inertia_kg_m2),
                    half_gauge=float(ws.half_gauge_m),
                    radius=float(ws.rolling_radius_m),
                    speed=float(vehicle.speed_m_s),
                    damping=float(vehicle.suspension.lateral_damping_N_s_m),
                ),
                warmup=self._warmup,
                min_updates=s.min_updates,
                known_b=s.b_normalisation == "known",
            )
            self._constants = constants
        return constants

    def _run(
        self, yaw: np.ndarray, torque: np.ndarray, snapshot_every: int = 0
    ) -> tuple[np.ndarray, np.ndarray]:
        """N samples through the compiled kernel: (N, 5) estimates after each, and the P
        snapshots (see :func:`~estimators.paper_lif_kernel.lif_estimator_run`)."""
        out = np.empty((yaw.size, len(K.OUT_COLUMNS)))
        n_snap = 0
        if snapshot_every > 0:
            n_snap = (self._samples + yaw.size) // snapshot_every - self._samples // snapshot_every
        snapshots = np.empty((n_snap, *self._P.shape))
        # the arrays the kernel updates in place (reset and set_state replace them)
        state = K.KernelState(
            self._yaw_line, self._torque_line, self._theta, self._P, self._counters
        )
        K.lif_estimator_run(
            self._kernel_constants(),
            state,
            yaw,
            torque,
            self._samples,
            out,
            snapshot_every,
            snapshots,
        )
        self._samples += yaw.size
        return out, snapshots

    def update(self, sample: WheelsetSample) -> ContactEstimate:
        """Take one sample; return the current estimate."""
        out = self._run(
            np.array([sample.yaw_rate_rad_s], dtype=float),
            np.array([sample.torque_N_m], dtype=float),
        )[0][0]
        self._estimate = _estimate_of_row(out)
        return self._estimate

    def update_many(self, yaw_rate_rad_s: np.ndarray, torque_N_m: np.ndarray) -> ContactEstimates:
        """A block of evenly spaced samples at once; the same numbers as :meth:`update`.

        Parameters
        ----------
        yaw_rate_rad_s, torque_N_m : (N,) samples.

        Returns
        -------
        :class:`ContactEstimates`, the estimate after each sample.
        """
        return self.update_block(yaw_rate_rad_s, torque_N_m)[0]

    def update_block(
        self, yaw_rate_rad_s: np.ndarray, torque_N_m: np.ndarray, snapshot_every: int = 0
    ) -> tuple[ContactEstimates, np.ndarray]:
        """:meth:`update_many`, and P after every sample whose index (counted from the first
        sample since :meth:`reset`, 1-based) is a multiple of ``snapshot_every`` (> 0): what
        the replay needs for the identifiability at each re-design, without a call per block.

        Returns
        -------
        (estimates, snapshots) : snapshots of shape (M, 8, 8), M = 0 when ``snapshot_every``
        is 0.
        """
        yaw = np.asarray(yaw_rate_rad_s, dtype=float).reshape(-1)
        torque = np.asarray(torque_N_m, dtype=float).reshape(-1)
        if yaw.shape != torque.shape:
            raise ValueError(
                f"yaw_rate_rad_s {yaw.shape} and torque_N_m {torque.shape} differ in length"
            )
        if yaw.size == 0:
            empty = np.empty(0)
            return ContactEstimates(empty, empty, empty, empty, np.empty(0, dtype=bool)), np.empty(
                (0, *self._P.shape)
            )
        out, snapshots = self._run(
            np.ascontiguousarray(yaw), np.ascontiguousarray(torque), int(snapshot_every)
        )
        self._estimate = _estimate_of_row(out[-1])
        estimates = ContactEstimates(
            out[:, K.OUT_F11],
            out[:, K.OUT_F22],
            out[:, K.OUT_F_WHEEL],
            out[:, K.OUT_CONICITY],
            out[:, K.OUT_VALID] > 0.5,
        )
        return estimates, snapshots

    @property
    def estimate(self) -> ContactEstimate:
        """The current estimate."""
        return self._estimate

    @property
    def theta(self) -> np.ndarray:
        """Current physical θ = [a4 a3 a2 a1 a0 b4 b3 b2] (a copy)."""
        return unscale_theta(self._algorithm.theta, self._settings.regression)

    @property
    def theta_scaled(self) -> np.ndarray:
        """Current scaled θ̃ (a copy)."""
        return self._algorithm.theta.copy()

    @property
    def P(self) -> np.ndarray:
        """Current covariance matrix of θ̃ (scaled coordinates; a copy)."""
        return self._algorithm.P.copy()

    @property
    def samples(self) -> int:
        """Samples taken since construction or :meth:`reset`."""
        return self._samples

    def diagnostics(self) -> dict[str, float]:
        """Identifiability of θ̃ now: :func:`information_diagnostics` of the 8×8 P."""
        return information_diagnostics(self._P)

    def information_covariance(self) -> np.ndarray:
        """A copy of the P whose :func:`information_diagnostics` is :meth:`diagnostics` (lets
        a caller record it now and decompose many at once later)."""
        return self._P.copy()

    @property
    def updates(self) -> int:
        """Updates of θ and P."""
        return int(self._counters[COUNT_UPDATES])

    @property
    def skipped(self) -> int:
        """Regression samples skipped because they were not finite."""
        return int(self._counters[COUNT_SKIPPED])

    @property
    def held(self) -> int:
        """LAE samples with ``|ε̃| < ε_min`` (θ and P kept)."""
        return int(self._counters[COUNT_HELD])

    @property
    def covariance_resets(self) -> int:
        """Times P was reset (bad denominator or lost positive definiteness)."""
        return int(self._counters[COUNT_RESETS])

    @property
    def covariance_clamps(self) -> int:
        """Times trace(P) was clamped."""
        return int(self._counters[COUNT_CLAMPS])

    def get_state(self) -> dict[str, Any]:
        """A copy of the learned state (arrays and ints; e.g. for ``np.savez``).

        Keys: ``yaw_rate_line``, ``torque_line`` (LIF delay lines), ``lif_samples`` (samples
        taken), and the fields of :class:`~estimators.algorithms.AlgorithmState` (``theta``
        scaled, ``P``, ``samples`` seen by the algorithm, ``updates``, ``skipped``, ``held``,
        ``covariance_resets``, ``covariance_clamps``).
        """
        state: dict[str, Any] = {
            "yaw_rate_line": self._yaw_line.copy(),
            "torque_line": self._torque_line.copy(),
            "lif_samples": self._samples,
        }
        for name, value in self._algorithm._asdict().items():
            state[name] = value.copy() if isinstance(value, np.ndarray) else int(value)
        return state

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`get_state` result (shapes are checked)."""
        expected = {
            "yaw_rate_line": self._yaw_line.shape,
            "torque_line": self._torque_line.shape,
            "theta": self._algorithm.theta.shape,
            "P": self._algorithm.P.shape,
        }
        missing = set(expected) | {"lif_samples"} | set(AlgorithmState._fields)
        missing -= set(state)
        if missing:
            raise ValueError(f"state lacks {sorted(missing)}")
        arrays = {name: np.array(state[name], dtype=float) for name in expected}
        for name, shape in expected.items():
            if arrays[name].shape != shape:
                raise ValueError(
                    f"state[{name!r}] must have shape {shape}, got {arrays[name].shape}"
                )
        counters = {
            name: int(state[name]) for name in AlgorithmState._fields if name not in ("theta", "P")
        }
        self._yaw_line = arrays["yaw_rate_line"]
        self._torque_line = arrays["torque_line"]
        self._samples = int(state["lif_samples"])
        self._set_algorithm(AlgorithmState(theta=arrays["theta"], P=arrays["P"], **counters))
        self._estimate = self._map(self._algorithm)


class ReferenceLifEstimator(LifEstimator):
    """:class:`LifEstimator` spelled out step by step, the oracle of the compiled path.

    Each sample goes through :meth:`LifBank.step` (the LIF delay lines),
    :func:`regression_from_lif` (Eq. 10 with its scaling), the Table 1 update run as plain
    Python (``_step_work.py_func``, the source of the compiled kernel, interpreted) and
    :func:`contact_from_theta`. Slow (tens of µs a sample); for tests and for reading.
    """

    def update(self, sample: WheelsetSample) -> ContactEstimate:
        """Take one sample; return the current estimate."""
        self._yaw_line, yaw_out = self._yaw_bank.step(self._yaw_line, sample.yaw_rate_rad_s)
        self._torque_line, torque_out = self._torque_bank.step(self._torque_line, sample.torque_N_m)
        self._samples += 1
        if self._samples > self._warmup:
            y, phi = regression_from_lif(yaw_out, torque_out, self._settings.regression)
            _step_work.py_func(
                self._theta,
                self._P,
                self._counters,
                phi,
                float(y),
                _args(self._settings.algorithm),
                step_work(self._theta.size),
            )
        self._estimate = self._map(self._algorithm)
        return self._estimate

    def update_many(self, yaw_rate_rad_s: np.ndarray, torque_N_m: np.ndarray) -> ContactEstimates:
        """:meth:`update` sample by sample."""
        rows = [
            self.update(WheelsetSample(t_s=0.0, yaw_rate_rad_s=w, torque_N_m=u))
            for w, u in zip(
                np.asarray(yaw_rate_rad_s, dtype=float),
                np.asarray(torque_N_m, dtype=float),
                strict=True,
            )
        ]
        cols = np.array([r[:4] for r in rows], dtype=float).reshape(-1, 4)
        valid = np.array([r.valid for r in rows], dtype=bool)
        return ContactEstimates(cols[:, 0], cols[:, 1], cols[:, 2], cols[:, 3], valid)
