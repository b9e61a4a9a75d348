"""Structured estimator: the LIF-filtered equations of motion of one wheelset, linear in f11,
f11·λ and f22, on the recursive algorithms of Table 1.

The paper's estimators fit the 8 coefficients of the ψ̇/u transfer function, in which the
track enters like the torque (docs/assumptions.md 4). With the lateral states measured, each
equation of motion of the wheelset is itself a regression with *no* unmeasured input and only
one or two physical unknowns.

Yaw (Eq. 1b, 2b, 2d; the same in Model 1 and Model 2)::

    I ψ̈ − u = f11 · (−2 l²/v) ψ̇ + (f11 λ) · (−2 l/r0)(y − y_t) + c0,    c0 = 2 f11 l²/R

y − y_t is measured, so nothing is unmeasured: θ_yaw = [f11, f11 λ, c0] (c0, the curving
moment, is 0 on straight track and constant on a constant curve: an intercept).

Lateral (Eq. 1a, 2a, 2c) *differentiated once*, because the absolute y (and with it the
track force K_l y_t) is not measured but ẏ is::

    m y⃛ + C_l ÿ + K_l ẏ − C_l ẅ_B − K_l w_B = f22 · (2 ψ̇ − (2/v) ÿ) + c1

with ``w_B = ẏ_B + x_a ψ̇_B`` the body's lateral velocity at the axle (x_a = +l_B front,
−l_B rear; ``w_B = 0`` for Model 1's wheelset on springs to ground) and c1 the rate of change
of the curving forces (0 on straight track and on a constant curve, constant on a clothoid
transition): θ_lat = [f22, c1]. Differentiating removes the unmeasured ``K_l y_t`` exactly
(about 5 % of the lateral force balance; measured in ``docs/structured.md``).

LIF operators
-------------
Γⁿ (n window integrals of length ``l_f T``, Eq. 6) turns each equation into an algebraic one,
``Γⁿ p^i x = J_i^n x`` (:mod:`estimators.lif`). The terms are chosen so that every
derivative is an exact difference of a measured signal and only smooth signals are
integrated. With the yaw order n_y (default 1) and the lateral order n_l ≥ 2 (default 2)::

    yaw      I J_1[ψ̇] − J_0^zoh[u] = f11 (−2l²/v) J_1[ψ] + f11λ (−2l/r0) J_0[y − y_t] + c0 J_0[1]
    lateral  m J_2[ẏ] + C_l J_1[ẏ] + K_l J_0[ẏ] − C_l J_1[w_B] − K_l J_0[w_B]
                 = f22 (2 J_1[ψ] − (2/v) J_1[ẏ]) + c1 J_0[1]

(for n_y ≥ 2 the inertia term is ``I J_2[ψ]``). ``J_n^n = N_a (1 − q^(−l_f))^n`` is an exact
difference; ψ̇ is only differenced, never integrated, because ψ̈ jumps with the held torque
at every sample; y − y_t, ẏ, w_B and ψ are integrated with the spline of order
``spline_order`` (default 3: cubic; error O(T⁴) against O(T²) for the trapezoidal a = 1); the
torque uses the exact zero-order-hold operator with the common normaliser N_a
(:func:`~estimators.lif.lif_taps_zoh` with ``b = a``).

Scaling
-------
Each equation is divided by its reference level, so that the a-priori error ε (the unit of
ε_min and κ) reads as a window-averaged moment or force::

    yaw      s_yaw = M_ref · ΣJ_0^(n_y)[1],        θ̃_yaw = [f11/f_ref, f11λ/(f_ref λ_ref), c0/M_ref]
    lateral  s_lat = F_ref ω_ref · ΣJ_0^(n_l)[1],  θ̃_lat = [f22/f_ref, c1/(F_ref ω_ref)]

(``ΣJ_0^n[1] = N_a(1) (l_f T)^n``, the gain of the operator on a constant; ``M_ref = 1 kN m``,
``F_ref = 1 kN``, ``ω_ref = 2π · 10 Hz``, ``f_ref``, ``λ_ref`` of the nominal contact): ε_yaw
is in kN m, ε_lat in kN at 10 Hz, and the nominal θ̃ is ``[1, 1, 0]`` and ``[1, 0]``.

Mapping
-------
``f11 = θ̃_yaw,0 f_ref``, ``λ = λ_ref θ̃_yaw,1 / θ̃_yaw,0``, ``f22 = θ̃_lat,0 f_ref`` (or
``f22 = f11`` with ``f22_source="f11"``, when ẏ is not measured), ``f_wheel = (f11 + f22)/2``.

References
----------
Selamat, Yusof & Goodall, Eq. 1, 2, 6, 7 and Table 1 (``paper/``, corrections 2, 4,
7, 8 of docs/assumptions.md); Kowalczuk & Kozłowski, UKACC Control 1998 (the spline
integration operators).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from estimators import structured_kernel as K
from estimators.algorithms import (
    AlgorithmState,
    Event,
    LaeSettings,
    LaeVffSettings,
    LseSettings,
    StepOutput,
    _args,
    _pack,
    _unpack,
    initial_state,
    update_scaled,
)
from estimators.base import (
    STANDARD_ERROR_FIELDS,
    BlockOutput,
    ContactEstimate,
    ContactEstimates,
    KernelBackedState,
    WheelsetBlock,
    WheelsetSample,
)
from estimators.lif import LifBank, lif_taps, lif_taps_zoh
from estimators.paper_lif import information_diagnostics, information_diagnostics_many
from railsim.params import NOMINAL_CONTACT, ContactParams, SensorNoise, VehicleParams
from railsim.validate import require_positive

AlgorithmSettings = LseSettings | LaeSettings | LaeVffSettings

#: Signals the structured estimator reads, named as the replay streams name them
#: (``replay.reader``): a log without one of them cannot feed it.
REQUIRED_SIGNALS = ("yaw_rate", "torque", "lateral_displacement", "lateral_velocity", "yaw_angle")
#: Body signals it also reads for a Model 2 wheelset (replay keys ``body.<name>``).
REQUIRED_BODY_SIGNALS = ("lateral_velocity", "yaw_rate")
#: Raw input channels, in the order of :attr:`StructuredState.nan_runs`.
CHANNELS = (
    "yaw_rate",
    "yaw_angle",
    "lateral_displacement",
    "torque",
    "lateral_velocity",
    "body.lateral_velocity",
    "body.yaw_rate",
)
#: LIF delay lines: the signals that are filtered (``body`` is w_B = ẏ_B + x_a ψ̇_B).
LINES = ("yaw_rate", "yaw_angle", "lateral_displacement", "torque", "lateral_velocity", "body")
YAW_THETA = ("f11", "f11_conicity", "curving_moment")
LATERAL_THETA = ("f22", "curving_force_rate")
F22_SOURCES = ("lateral", "f11")

#: ε_min (LAE, LAE+VFF) and κ (LAE+VFF) of each regression, in its scaled units (kN m for the
#: yaw equation, kN at 10 Hz for the lateral one): the mean |ε| of the true θ
#: (docs/assumptions.md 9), measured in ``docs/structured.md`` (section "Thresholds").
DEFAULT_EPS_MIN_YAW = 0.027
DEFAULT_EPS_MIN_LATERAL = 0.024
#: ``structured-vff-fast``: μ1 per second (γ1 = μ1^T = 0.858 at 300 Hz, a 22 ms memory), so
#: that the old data is forgotten within a few samples once |ε| > κ after a change.
FAST_FORGETTING = 1.0e-20
#: ``structured-vff-fast`` thresholds: ε_min = 0.3 ε̄, κ = 2 ε̄ with ε̄ the calibrated mean
#: |ε| of each regression (measured in ``docs/structured.md``, section "Tuning").
#: ``structured-vff-fast``: P is reset after this many consecutive a-priori errors above
#: ``change_reset_factor`` (6) times the calibrated mean |ε| (a step in the contact). Measured
#: in ``docs/structured.md`` ("Tuning"): λ E_m on Model 1, Variation A, seed 0 went from 2.38 %
#: to 1.01 %, on Model 2 curved from 4.00 % to 0.83 % (front), Variation B unchanged.
FAST_CHANGE_RESET_SAMPLES = 10
FAST_THRESHOLDS = {
    "eps_min_yaw": 0.008,
    "eps_min_lateral": 0.007,
    "kappa_yaw": 0.054,
    "kappa_lateral": 0.048,
}


def _integer(cls: str, name: str, value: object, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{cls}.{name} must be an integer >= {minimum}, got {value!r}")


@dataclass(frozen=True, kw_only=True)
class StructuredRegressionSettings:
    """How the samples of one wheelset become the yaw and lateral regressions.

    Attributes
    ----------
    vehicle : known vehicle parameters (m, I, l, r0, v, K_l, C_l, l_B).
    sample_rate_hz : fs of the samples.
    lf : window length factor l_f; default 10 (33 ms at 300 Hz). The paper's 3 suits its
        5-fold integration; for these 1- and 2-fold ones a short window leaves the differences
        of the noisy states small beside their noise (measured in ``docs/structured.md``).
    spline_order : interpolation order a of the integrated signals (default 3, cubic).
    yaw_order : n_y >= 1, window integrations of the yaw equation (default 1).
    lateral_order : n_l >= 2, window integrations of the differentiated lateral equation.
    intercept : True (default): the curving offsets c0, c1 are estimated; False: they are 0.
    f22_source : ``"lateral"`` (default, the lateral equation) or ``"f11"`` (f22 = f11, the
        paper's convention, for data without ẏ).
    reference_contact : f_ref = its f11, λ_ref = its conicity (the θ̃ scales).
    moment_scale_N_m : M_ref, unit of the yaw equation error (1 kN m).
    force_scale_N : F_ref, unit of the lateral equation error at ``reference_frequency_hz``.
    reference_frequency_hz : f_ref of the lateral scale, ω_ref = 2π f_ref (10 Hz).
    estimate_mass : False (default): the wheelset mass m is the vehicle's. True: m is a
        third unknown of the lateral regression (its term ``m J_2[ẏ]`` moves to the
        regressor, θ_lat = [f22, c1, m]), so that f22 does not take up an error in the
        assumed mass; the vehicle's m is its initial value and scale.
    """

    vehicle: VehicleParams = field(default_factory=VehicleParams)
    sample_rate_hz: float = 300.0
    lf: int = 10
    spline_order: int = 3
    yaw_order: int = 1
    lateral_order: int = 2
    intercept: bool = True
    f22_source: str = "lateral"
    reference_contact: ContactParams = NOMINAL_CONTACT
    moment_scale_N_m: float = 1.0e3
    force_scale_N: float = 1.0e3
    reference_frequency_hz: float = 10.0
    estimate_mass: bool = False

    def __post_init__(self) -> None:
        name = type(self).__name__
        for attr in (
            "sample_rate_hz",
            "moment_scale_N_m",
            "force_scale_N",
            "reference_frequency_hz",
        ):
            require_positive(self, attr)
        _integer(name, "lf", self.lf, 1)
        _integer(name, "spline_order", self.spline_order, 0)
        _integer(name, "yaw_order", self.yaw_order, 1)
        _integer(name, "lateral_order", self.lateral_order, 2)
        if not isinstance(self.estimate_mass, bool):
            raise ValueError(
                f"{name}.estimate_mass must be True or False, got {self.estimate_mass!r}"
            )
        if not isinstance(self.intercept, bool):
            raise ValueError(f"{name}.intercept must be True or False, got {self.intercept!r}")
        if self.f22_source not in F22_SOURCES:
            raise ValueError(
                f"{name}.f22_source must be 'lateral' or 'f11', got {self.f22_source!r}"
            )
        if not isinstance(self.vehicle, VehicleParams):
            raise ValueError(f"{name}.vehicle must be VehicleParams, got {self.vehicle!r}")
        if not isinstance(self.reference_contact, ContactParams):
            raise ValueError(
                f"{name}.reference_contact must be ContactParams, got {self.reference_contact!r}"
            )

    @property
    def sample_period_s(self) -> float:
        return 1.0 / self.sample_rate_hz

    @property
    def uses_lateral(self) -> bool:
        """Whether f22 comes from the lateral equation."""
        return self.f22_source == "lateral"

    @property
    def n_yaw(self) -> int:
        """Parameters of the yaw regression."""
        return 3 if self.intercept else 2

    @property
    def n_lateral(self) -> int:
        """Parameters of the lateral regression."""
        return 1 + int(self.intercept) + int(self.estimate_mass)


class Operators(NamedTuple):
    """The LIF banks and fixed scales of a :class:`StructuredRegressionSettings`.

    Attributes
    ----------
    banks : one :class:`~estimators.lif.LifBank` per entry of :data:`LINES`; its rows are
        named in ``rows``.
    rows : per line, the names of the bank's rows (``"J1y"``: J_1 of the yaw order,
        ``"J0l"``: J_0 of the lateral order, …).
    one_yaw, one_lateral : ``ΣJ_0^n[1]`` of each order (the operator on a constant).
    yaw_scale, lateral_scale : s_yaw, s_lat.
    yaw_columns, lateral_columns : θ scales (θ = θ̃ · scale).
    warmup : samples before every delay line holds only measured data.
    """

    banks: tuple[LifBank, ...]
    rows: tuple[tuple[str, ...], ...]
    one_yaw: float
    one_lateral: float
    yaw_scale: float
    lateral_scale: float
    yaw_columns: np.ndarray
    lateral_columns: np.ndarray
    warmup: int


def _bank(rows: list[np.ndarray]) -> LifBank:
    length = max(len(r) for r in rows)
    taps = np.zeros((len(rows), length))
    for i, r in enumerate(rows):
        taps[i, : len(r)] = r
    return LifBank(taps)


@functools.lru_cache(maxsize=32)
def operators(settings: StructuredRegressionSettings) -> Operators:
    """Banks and scales of ``settings`` (cached: settings are frozen).

    Every smooth signal uses :func:`~estimators.lif.lif_taps` with ``a = spline_order`` and
    ``b = 0``, the held torque :func:`~estimators.lif.lif_taps_zoh` with ``b = spline_order``,
    so that all terms of an equation carry the same normaliser ``N_a`` (Eq. 7).
    """
    T, lf, a = settings.sample_period_s, settings.lf, settings.spline_order
    ny, nl = settings.yaw_order, settings.lateral_order

    def smooth(i: int, n: int) -> np.ndarray:
        return lif_taps(i, n, lf, T, a=a, b=0)

    spec: dict[str, dict[str, np.ndarray]] = {
        "yaw_rate": {"J1y": smooth(1, ny)} if ny == 1 else {},
        "yaw_angle": {"J1y": smooth(1, ny), "J1l": smooth(1, nl)}
        | ({"J2y": smooth(2, ny)} if ny >= 2 else {}),
        "lateral_displacement": {"J0y": smooth(0, ny)},
        "torque": {"J0y": lif_taps_zoh(0, ny, lf, T, b=a)},
        "lateral_velocity": {"J2l": smooth(2, nl), "J1l": smooth(1, nl), "J0l": smooth(0, nl)},
        "body": {"J1l": smooth(1, nl), "J0l": smooth(0, nl)},
    }
    banks, rows = [], []
    for line in LINES:
        entries = spec[line] or {"J0y": smooth(0, ny)}  # an unused line keeps a valid bank
        banks.append(_bank(list(entries.values())))
        rows.append(tuple(entries))
    one_yaw, one_lateral = float(np.sum(smooth(0, ny))), float(np.sum(smooth(0, nl)))
    c = settings.reference_contact
    omega_ref = 2.0 * math.pi * settings.reference_frequency_hz
    yaw_columns = np.array([c.f11_N, c.f11_N * c.conicity, settings.moment_scale_N_m])
    lateral_columns = np.array(
        [c.f11_N]
        + ([settings.force_scale_N * omega_ref] if settings.intercept else [])
        + ([settings.vehicle.wheelset.mass_kg] if settings.estimate_mass else [])
    )
    return Operators(
        banks=tuple(banks),
        rows=tuple(rows),
        one_yaw=one_yaw,
        one_lateral=one_lateral,
        yaw_scale=settings.moment_scale_N_m * one_yaw,
        lateral_scale=settings.force_scale_N * omega_ref * one_lateral,
        yaw_columns=yaw_columns[: settings.n_yaw],
        lateral_columns=lateral_columns,
        warmup=max(b.length for b in banks) - 1,
    )


def _row(outputs: dict[str, np.ndarray], ops: Operators, line: str, row: str) -> np.ndarray:
    i = LINES.index(line)
    return outputs[line][..., ops.rows[i].index(row)]


def regressions_from_lif(
    outputs: dict[str, np.ndarray], settings: StructuredRegressionSettings
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Scaled yaw and lateral regressions from the LIF outputs of every line.

    Parameters
    ----------
    outputs : line name (:data:`LINES`) → (..., rows) bank outputs.
    settings : regression settings.

    Returns
    -------
    y_yaw (...), phi_yaw (..., n_yaw), y_lat (...), phi_lat (..., n_lateral); the lateral
    ones are NaN when ``f22_source="f11"``.
    """
    ops = operators(settings)
    veh = settings.vehicle
    ws, v = veh.wheelset, veh.speed_m_s
    m, inertia, l, r0 = ws.mass_kg, ws.yaw_inertia_kg_m2, ws.half_gauge_m, ws.rolling_radius_m
    k_l, c_l = veh.suspension.lateral_stiffness_N_m, veh.suspension.lateral_damping_N_s_m
    r = functools.partial(_row, outputs, ops)
    # yaw: I J_1[ψ̇] (n_y = 1) or I J_2[ψ] (n_y ≥ 2), minus the held torque J_0^zoh[u]
    inertia_term = r("yaw_rate", "J1y") if settings.yaw_order == 1 else r("yaw_angle", "J2y")
    y_yaw = (inertia * inertia_term - r("torque", "J0y")) / ops.yaw_scale
    shape = np.shape(y_yaw)
    yaw_cols = [
        -(2.0 * l**2 / v) * r("yaw_angle", "J1y"),  # × f11
        -(2.0 * l / r0) * r("lateral_displacement", "J0y"),  # × f11 λ
        np.full(shape, ops.one_yaw),  # × c0
    ][: settings.n_yaw]
    phi_yaw = np.stack(yaw_cols, axis=-1) * (ops.yaw_columns / ops.yaw_scale)
    if not settings.uses_lateral:
        nan = np.full(shape, np.nan)
        return y_yaw, phi_yaw, nan, np.full(shape + (settings.n_lateral,), np.nan)
    # lateral, differentiated: m J_2[ẏ] + C_l J_1[ẏ] + K_l J_0[ẏ] − C_l J_1[w_B] − K_l J_0[w_B]
    # (with estimate_mass the m J_2[ẏ] term is the regressor −J_2[ẏ] × m)
    y_lat = (
        (0.0 if settings.estimate_mass else m) * r("lateral_velocity", "J2l")
        + c_l * (r("lateral_velocity", "J1l") - r("body", "J1l"))
        + k_l * (r("lateral_velocity", "J0l") - r("body", "J0l"))
    ) / ops.lateral_scale
    lat_cols = [2.0 * r("yaw_angle", "J1l") - (2.0 / v) * r("lateral_velocity", "J1l")]  # × f22
    if settings.intercept:
        lat_cols.append(np.full(shape, ops.one_lateral))  # × c1
    if settings.estimate_mass:
        lat_cols.append(-r("lateral_velocity", "J2l"))  # × m
    phi_lat = np.stack(lat_cols, axis=-1) * (ops.lateral_columns / ops.lateral_scale)
    return y_yaw, phi_yaw, y_lat, phi_lat


class RegressorNoise(NamedTuple):
    """Second moments of the sensor noise in the scaled regressions of one sample.

    With white sensor noise ``n`` (standard deviations of a
    :class:`~railsim.params.SensorNoise`) each LIF output is ``J[x + n] = J[x] + Σ_i h_i n_(k−i)``
    with the taps ``h`` of its row, so the noise parts of the regressor φ̃ and of the dependent
    ỹ of one sample have the covariance ``Σ`` (``phi``), the cross-covariance ``s``
    (``cross``) and the variance ``y`` from dot products of taps: ``σ² h_a · h_b`` for two
    terms reading one sensor. The torque is the controller's own command and carries no
    sensor noise; what the feedback of noisy states puts into it is left out (measured in
    ``docs/structured.md``, "Noise bias").

    Attributes
    ----------
    yaw_phi, yaw_cross, yaw_y : (n_yaw, n_yaw), (n_yaw,), scalar: the yaw regression.
    lateral_phi, lateral_cross, lateral_y : the lateral regression (zeros when it is not used).
    """

    yaw_phi: np.ndarray
    yaw_cross: np.ndarray
    yaw_y: float
    lateral_phi: np.ndarray
    lateral_cross: np.ndarray
    lateral_y: float


@functools.lru_cache(maxsize=32)
def regressor_noise(
    settings: StructuredRegressionSettings, noise: SensorNoise, body: bool = False
) -> RegressorNoise:
    """The :class:`RegressorNoise` of ``settings`` for the sensor noise ``noise``.

    ``body``: a Model 2 wheelset, whose lateral equation also reads the body's lateral
    velocity and yaw rate (at the axle position of ``settings.vehicle``'s front wheelset:
    ``+l_B``; the rear's ``−l_B`` gives the same variance), assumed measured with the
    wheelset's noise levels.
    """
    ops = operators(settings)
    veh = settings.vehicle
    ws, v = veh.wheelset, veh.speed_m_s
    l, r0 = ws.half_gauge_m, ws.rolling_radius_m
    m, inertia = ws.mass_kg, ws.yaw_inertia_kg_m2
    k_l, c_l = veh.suspension.lateral_stiffness_N_m, veh.suspension.lateral_damping_N_s_m
    length = max(b.length for b in ops.banks)
    sigma = {
        "yaw_rate": noise.yaw_rate_rad_s,
        "yaw_angle": noise.yaw_angle_rad,
        "lateral_displacement": noise.lateral_displacement_m,
        "lateral_velocity": noise.lateral_velocity_m_s,
        # w_B = ẏ_B + x_a ψ̇_B, the body's sensors with the wheelset's noise levels
        "body": math.hypot(
            noise.lateral_velocity_m_s, veh.body.semi_wheelbase_m * noise.yaw_rate_rad_s
        )
        if body
        else 0.0,
    }

    def taps(line: str, row: str) -> np.ndarray:
        i = LINES.index(line)
        h = ops.banks[i].taps[ops.rows[i].index(row)]
        return np.concatenate((h, np.zeros(length - h.size)))

    Term = dict[str, np.ndarray]  # the taps each noisy line contributes to one term

    def moment(a: Term, b: Term) -> float:
        return float(sum(sigma[x] ** 2 * (a[x] @ b[x]) for x in a.keys() & b.keys()))

    def moments(y: Term, phi: list[Term]) -> tuple[np.ndarray, np.ndarray, float]:
        n = len(phi)
        cov = np.array([[moment(phi[i], phi[j]) for j in range(n)] for i in range(n)])
        cross = np.array([moment(p, y) for p in phi])
        return cov.reshape(n, n), cross, moment(y, y)

    # yaw (regressions_from_lif): ỹ = (I J[ψ̇ or ψ] − J[u]) / s_yaw (the torque is exact),
    # φ̃ = [(−2l²/v) J[ψ], (−2l/r0) J[y − y_t], 1] · yaw_columns / s_yaw
    wy = ops.yaw_columns / ops.yaw_scale
    if settings.yaw_order == 1:
        y_yaw = {"yaw_rate": inertia * taps("yaw_rate", "J1y") / ops.yaw_scale}
    else:
        y_yaw = {"yaw_angle": inertia * taps("yaw_angle", "J2y") / ops.yaw_scale}
    phi_yaw = [
        {"yaw_angle": -(2.0 * l**2 / v) * taps("yaw_angle", "J1y") * wy[0]},
        {"lateral_displacement": -(2.0 * l / r0) * taps("lateral_displacement", "J0y") * wy[1]},
        {},
    ][: settings.n_yaw]
    yaw_phi, yaw_cross, yaw_y = moments(y_yaw, phi_yaw)
    n_lat = settings.n_lateral
    lateral_phi, lateral_cross, lateral_y = np.zeros((n_lat, n_lat)), np.zeros(n_lat), 0.0
    if settings.uses_lateral:
        # ỹ = (m J_2 + C_l J_1 + K_l J_0)[ẏ] − (C_l J_1 + K_l J_0)[w_B], / s_lat (no m J_2
        # with estimate_mass); φ̃ = [2 J[ψ] − (2/v) J_1[ẏ], 1, −J_2[ẏ]] · lateral_columns / s_lat
        wl = ops.lateral_columns / ops.lateral_scale
        mass = 0.0 if settings.estimate_mass else m
        y_lat = {
            "lateral_velocity": (
                mass * taps("lateral_velocity", "J2l")
                + c_l * taps("lateral_velocity", "J1l")
                + k_l * taps("lateral_velocity", "J0l")
            )
            / ops.lateral_scale,
            "body": -(c_l * taps("body", "J1l") + k_l * taps("body", "J0l")) / ops.lateral_scale,
        }
        columns = [
            {
                "yaw_angle": 2.0 * taps("yaw_angle", "J1l") * wl[0],
                "lateral_velocity": -(2.0 / v) * taps("lateral_velocity", "J1l") * wl[0],
            }
        ]
        if settings.intercept:
            columns.append({})
        if settings.estimate_mass:
            columns.append({"lateral_velocity": -taps("lateral_velocity", "J2l") * wl[-1]})
        lateral_phi, lateral_cross, lateral_y = moments(y_lat, columns)
    return RegressorNoise(yaw_phi, yaw_cross, yaw_y, lateral_phi, lateral_cross, lateral_y)


def noise_error(settings: StructuredRegressionSettings, noise: SensorNoise) -> np.ndarray:
    """(yaw, lateral) mean |ε| that the sensor noise alone gives each regression at the
    reference contact on straight track: ``√(2/π) σ_ε`` of a Gaussian ε with
    ``σ_ε² = σ_y² − 2 θ̃ᵀ s + θ̃ᵀ Σ_φ θ̃`` (:func:`regressor_noise`, Model 1).

    For the default sensor noise this is 0.0264 kN m and 0.0246 kN, against the ε̄ of
    0.027 and 0.024 calibrated on simulations (:data:`DEFAULT_EPS_MIN_YAW`,
    :data:`DEFAULT_EPS_MIN_LATERAL`): the calibrated thresholds are the sensor noise's.
    """
    n = regressor_noise(settings, noise)
    yaw, lateral = theta_from_contact(settings.reference_contact, settings)
    var_yaw = n.yaw_y - 2.0 * yaw @ n.yaw_cross + yaw @ n.yaw_phi @ yaw
    var_lat = n.lateral_y - 2.0 * lateral @ n.lateral_cross + lateral @ n.lateral_phi @ lateral
    return np.sqrt(2.0 / math.pi * np.array([var_yaw, var_lat]))


def noise_error_scale(
    settings: StructuredRegressionSettings, noise: SensorNoise
) -> tuple[float, float]:
    """(yaw, lateral) :func:`noise_error` of ``noise`` over that of the default sensor noise:
    the factor by which thresholds calibrated for the default noise carry over to ``noise``,
    at least :data:`MIN_THRESHOLD_SCALE` (1 for the lateral regression when it is not used)."""
    told, default = noise_error(settings, noise), noise_error(settings, SensorNoise())
    ratio = np.maximum(told / default, MIN_THRESHOLD_SCALE)
    return (float(ratio[0]), float(ratio[1]) if settings.uses_lateral else 1.0)


#: :func:`noise_error_scale` never scales the thresholds below this: noise-free data still
#: have the equation error of the discretisation, measured on the oracle loop (Model 1,
#: Variation A, seed 0, first segment) at a mean |ε| of 3.5e−5 kN m and 1.4e−4 kN, 0.13 %
#: and 0.6 % of the calibrated ε̄ (``docs/structured.md``, "Noise bias").
MIN_THRESHOLD_SCALE = 0.01


def line_inputs(sample: WheelsetSample) -> tuple[float, ...]:
    """The value each LIF line takes from one sample (:data:`LINES` order).

    The body line is ``w_B = ẏ_B + x_a ψ̇_B`` when the sample has an axle position (Model 2),
    else 0 (Model 1: the suspension is tied to ground).
    """
    if math.isnan(sample.axle_position_m):
        body = 0.0
    else:
        body = (
            sample.body_lateral_velocity_m_s + sample.axle_position_m * sample.body_yaw_rate_rad_s
        )
    return (
        sample.yaw_rate_rad_s,
        sample.yaw_angle_rad,
        sample.lateral_displacement_m,
        sample.torque_N_m,
        sample.lateral_velocity_m_s,
        body,
    )


def _channel_values(sample: WheelsetSample) -> tuple[float, ...]:
    return (
        sample.yaw_rate_rad_s,
        sample.yaw_angle_rad,
        sample.lateral_displacement_m,
        sample.torque_N_m,
        sample.lateral_velocity_m_s,
        sample.body_lateral_velocity_m_s,
        sample.body_yaw_rate_rad_s,
    )


def regressions(
    columns: dict[str, np.ndarray], settings: StructuredRegressionSettings
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Batch form: the scaled regressions of a whole record (zero initial delay lines).

    Parameters
    ----------
    columns : (N,) arrays named by :class:`~estimators.base.WheelsetSample` fields
        (``yaw_rate_rad_s``, ``torque_N_m``, ``lateral_displacement_m``,
        ``lateral_velocity_m_s``, ``yaw_angle_rad``; for Model 2 also
        ``body_lateral_velocity_m_s``, ``body_yaw_rate_rad_s`` and a scalar or (N,)
        ``axle_position_m``).
    settings : regression settings.

    Returns
    -------
    As :func:`regressions_from_lif`, (N, …); the first ``operators(settings).warmup`` rows
    still see the zero initial delay lines.
    """
    n = len(columns["yaw_rate_rad_s"])
    nan = np.full(n, np.nan)

    def col(name: str) -> np.ndarray:
        return np.broadcast_to(np.asarray(columns.get(name, nan), dtype=float), (n,))

    axle = col("axle_position_m")
    body = np.where(
        np.isnan(axle), 0.0, col("body_lateral_velocity_m_s") + axle * col("body_yaw_rate_rad_s")
    )
    signals = {
        "yaw_rate": col("yaw_rate_rad_s"),
        "yaw_angle": col("yaw_angle_rad"),
        "lateral_displacement": col("lateral_displacement_m"),
        "torque": col("torque_N_m"),
        "lateral_velocity": col("lateral_velocity_m_s"),
        "body": body,
    }
    ops = operators(settings)
    outputs = {line: ops.banks[i].filter(signals[line])[0] for i, line in enumerate(LINES)}
    return regressions_from_lif(outputs, settings)


def a_priori_errors(
    columns: dict[str, np.ndarray],
    contact: ContactParams,
    settings: StructuredRegressionSettings,
) -> tuple[np.ndarray, np.ndarray]:
    """Scaled errors ``ε = ỹ − φ̃ᵀ θ̃_true`` of both regressions with θ at the true contact
    (straight track: intercepts 0), after the warm-up: the paper's calibration of ε_min and κ
    (docs/assumptions.md 9). ``columns`` as for :func:`regressions`; returns (ε_yaw, ε_lat)."""
    y_yaw, phi_yaw, y_lat, phi_lat = regressions(columns, settings)
    theta_yaw, theta_lat = theta_from_contact(contact, settings)
    start = operators(settings).warmup
    return (
        y_yaw[start:] - phi_yaw[start:] @ theta_yaw,
        y_lat[start:] - phi_lat[start:] @ theta_lat,
    )


def theta_from_contact(
    contact: ContactParams, settings: StructuredRegressionSettings
) -> tuple[np.ndarray, np.ndarray]:
    """Scaled (θ̃_yaw, θ̃_lat) of a contact on straight track (intercepts 0)."""
    ops = operators(settings)
    yaw = np.array([contact.f11_N, contact.f11_N * contact.conicity, 0.0])[: settings.n_yaw]
    lateral = [contact.f22_N] + ([0.0] if settings.intercept else [])
    if settings.estimate_mass:
        lateral.append(settings.vehicle.wheelset.mass_kg)
    return yaw / ops.yaw_columns, np.array(lateral) / ops.lateral_columns


def contact_from_theta(
    theta_yaw: np.ndarray, theta_lateral: np.ndarray, settings: StructuredRegressionSettings
) -> ContactEstimate:
    """The mapping of the module notes; ``valid`` is False for non-finite or non-positive."""
    ops = operators(settings)
    f11 = float(theta_yaw[0] * ops.yaw_columns[0])
    with np.errstate(divide="ignore", invalid="ignore"):
        conicity = float(theta_yaw[1] * ops.yaw_columns[1] / f11) if f11 != 0 else math.nan
    if settings.uses_lateral:
        f22 = float(theta_lateral[0] * ops.lateral_columns[0])
    else:
        f22 = f11
    f_wheel = 0.5 * (f11 + f22)
    values = (f11, f22, f_wheel, conicity)
    valid = all(math.isfinite(x) and x > 0 for x in values)
    return ContactEstimate(f11, f22, f_wheel, conicity, valid)


@dataclass(frozen=True, kw_only=True)
class StructuredEstimatorSettings:
    """Everything a :class:`StructuredEstimator` is built from (never changed afterwards).

    Attributes
    ----------
    regression : :class:`StructuredRegressionSettings`.
    yaw_algorithm, lateral_algorithm : Table 1 settings of each regression
        (:class:`~estimators.algorithms.LseSettings`, ``LaeSettings`` or ``LaeVffSettings``);
        with ``forgetting_per="second"`` their ``sample_period_s`` must be 1/fs.
    initial_contact : initial guess (default the nominal contact; intercepts start at 0).
    initial_covariance : p0, ``P0 = p0 I`` in the scaled coordinates (1: a prior standard
        deviation of about 100 % of the reference values).
    min_updates : the estimate is ``valid`` only after this many updates of each regression
        in use, once the delay lines hold only measured data (default 30, 0.1 s at 300 Hz).
    plausible_f_N, plausible_conicity : ranges outside which an estimate is implausible and
        not ``valid`` (default [0.5, 50] MN and [0.005, 2]: a decade around the paper's ranges;
        they only catch the ratio λ = f11λ/f11 blowing up while f11 passes near 0 after a step).
    hold_implausible : True (default): while the estimate is not valid after the warm-up, the
        last valid numbers are reported (with ``valid=False``), as the controller's guard keeps
        the last good gain; False: the raw numbers are reported.
    change_reset_samples : covariance resetting on a change (Goodwin & Sin, 1984): when a
        regression's a-priori error stays above ``change_reset_factor`` times its calibrated
        mean |ε| (:data:`DEFAULT_EPS_MIN_YAW`, :data:`DEFAULT_EPS_MIN_LATERAL`) for this many
        consecutive updates, its P is reset to ``p0 I`` (counted in ``covariance_resets``), so
        that the data after a step in the parameters is not weighed against the data before
        it. 0 (default) turns it off; ``structured-vff-fast`` uses 10 (33 ms at 300 Hz).
    change_reset_factor : the threshold of ``change_reset_samples``, in calibrated mean |ε|
        (default 6, three times the κ of ``structured-vff-fast``).
    noise_floor_time_s : 0 (default): the thresholds (ε_min, κ, the reset threshold) are the
        fixed numbers calibrated for the default sensor noise. > 0: they follow the noise of
        the data: each regression tracks its noise floor ε̂, an exponentially weighted mean of
        ``min(|ε|, change_reset_factor · ε̂)`` with this time constant (the clip keeps a step
        in the parameters from raising it), starting at the calibrated mean |ε|, and every
        threshold is scaled by ε̂ / (calibrated mean |ε|). ``structured-vff-adaptive`` uses 5 s.
    sensor_noise : the noise of the sensors (default the simulator's), for
        ``bias_compensation``.
    bias_compensation : False (default): the estimate is θ of the recursion. True: θ
        corrected for the errors-in-variables bias of the noisy regressors (bias-compensated
        least squares, :func:`compensated_theta`): the recursion's weighted normal equations
        ``P⁻¹ θ = Σ w φ y`` hold ``W Σ_φ`` of noise in ``P⁻¹`` and ``W s`` in the right-hand
        side (``W = Σ w``, the weights of the recursion, ``bias_weight`` of the state; Σ_φ,
        s of :func:`regressor_noise` for ``sensor_noise``), which are taken out.
    threshold_scale : (yaw, lateral) factors of the fixed thresholds (ε_min, κ and the
        reset threshold) of each regression; (1, 1) by default. ``structured-vff-bc`` sets
        them to :func:`noise_error_scale` of ``sensor_noise``.
    """

    regression: StructuredRegressionSettings = field(default_factory=StructuredRegressionSettings)
    yaw_algorithm: AlgorithmSettings
    lateral_algorithm: AlgorithmSettings
    initial_contact: ContactParams = NOMINAL_CONTACT
    initial_covariance: float = 1.0
    min_updates: int = 30
    plausible_f_N: tuple[float, float] = (0.5e6, 50.0e6)
    plausible_conicity: tuple[float, float] = (0.005, 2.0)
    hold_implausible: bool = True
    change_reset_samples: int = 0
    change_reset_factor: float = 6.0
    noise_floor_time_s: float = 0.0
    sensor_noise: SensorNoise = field(default_factory=SensorNoise)
    bias_compensation: bool = False
    threshold_scale: tuple[float, float] = (1.0, 1.0)

    def __post_init__(self) -> None:
        name = type(self).__name__
        if not isinstance(self.sensor_noise, SensorNoise):
            raise ValueError(f"{name}.sensor_noise must be SensorNoise, got {self.sensor_noise!r}")
        scales = self.threshold_scale
        if not (
            isinstance(scales, tuple)
            and len(scales) == 2
            and all(isinstance(x, int | float) and math.isfinite(x) and x > 0 for x in scales)
        ):
            raise ValueError(f"{name}.threshold_scale must be two positive numbers, got {scales!r}")
        if self.noise_floor_time_s > 0 and scales != (1.0, 1.0):
            raise ValueError(
                f"{name}.threshold_scale needs fixed thresholds (noise_floor_time_s = 0)"
            )
        if not isinstance(self.bias_compensation, bool):
            raise ValueError(
                f"{name}.bias_compensation must be True or False, got {self.bias_compensation!r}"
            )
        for attr in ("plausible_f_N", "plausible_conicity"):
            lo, hi = getattr(self, attr)
            if not (0 <= lo < hi):
                raise ValueError(
                    f"{name}.{attr} must satisfy 0 <= lo < hi, got {getattr(self, attr)!r}"
                )
        if not isinstance(self.hold_implausible, bool):
            raise ValueError(
                f"{name}.hold_implausible must be True or False, got {self.hold_implausible!r}"
            )
        if not isinstance(self.regression, StructuredRegressionSettings):
            raise ValueError(
                f"{name}.regression must be StructuredRegressionSettings, got {self.regression!r}"
            )
        for attr in ("yaw_algorithm", "lateral_algorithm"):
            alg = getattr(self, attr)
            if not isinstance(alg, LseSettings | LaeSettings | LaeVffSettings):
                raise ValueError(
                    f"{name}.{attr} must be LseSettings, LaeSettings or LaeVffSettings, got {alg!r}"
                )
            if alg.forgetting_per == "second" and not math.isclose(
                alg.sample_period_s, self.regression.sample_period_s, rel_tol=1e-9
            ):
                raise ValueError(
                    f"{name}.{attr}.sample_period_s ({alg.sample_period_s!r}) must be "
                    f"1/sample_rate_hz ({self.regression.sample_period_s!r})"
                )
        if not isinstance(self.initial_contact, ContactParams):
            raise ValueError(
                f"{name}.initial_contact must be ContactParams, got {self.initial_contact!r}"
            )
        require_positive(self, "initial_covariance")
        _integer(name, "min_updates", self.min_updates, 0)
        _integer(name, "change_reset_samples", self.change_reset_samples, 0)
        require_positive(self, "change_reset_factor")
        if not (isinstance(self.noise_floor_time_s, int | float) and self.noise_floor_time_s >= 0):
            raise ValueError(
                f"{name}.noise_floor_time_s must be >= 0, got {self.noise_floor_time_s!r}"
            )


class StructuredState(NamedTuple):
    """Learned state of a :class:`StructuredEstimator`.

    Attributes
    ----------
    lines : one LIF delay line per entry of :data:`LINES`.
    yaw, lateral : :class:`~estimators.algorithms.AlgorithmState` of each regression.
    samples : samples taken.
    nan_runs : (len(CHANNELS),) consecutive non-finite samples of each raw channel, up to now.
    body : 1 when the last sample had an axle position (a Model 2 wheelset), else 0.
    last_valid : (4,) the last valid (f11, f22, f_wheel, λ), NaN before the first one.
    change_runs : (2,) consecutive updates of the yaw and lateral regression with a large
        a-priori error (``change_reset_samples``).
    noise_floor : (2,) ε̂ of the yaw and lateral regression (``noise_floor_time_s``).
    bias_weight : (2,) W of the yaw and lateral regression, the forgetting-weighted sum of the
        recursion's sample weights (:func:`bias_weight_step`; 0 after a reset of P).
    score_cov : (2, 3, 3) Ω of each regression (zero-padded to 3): the forgetting-weighted
        covariance of the scores ``w φ ε`` the recursion has summed, with their correlation
        over the LIF window (:func:`score_step`; 0 after a reset of P).
    score_lags : (2, L, 3) the last L scores of each regression, most recent first,
        discounted by the forgetting since (:func:`score_step`).
    """

    lines: tuple[np.ndarray, ...]
    yaw: AlgorithmState
    lateral: AlgorithmState
    samples: int
    nan_runs: np.ndarray
    body: int
    last_valid: np.ndarray
    change_runs: np.ndarray
    noise_floor: np.ndarray
    bias_weight: np.ndarray
    score_cov: np.ndarray
    score_lags: np.ndarray


def initial_structured_state(settings: StructuredEstimatorSettings) -> StructuredState:
    """Empty delay lines, θ̃0 from the initial contact, ``P0 = p0 I``, zero counters."""
    ops = operators(settings.regression)
    yaw0, lateral0 = theta_from_contact(settings.initial_contact, settings.regression)
    p0 = settings.initial_covariance
    return StructuredState(
        lines=tuple(bank.initial_state() for bank in ops.banks),
        yaw=initial_state(yaw0, p0),
        lateral=initial_state(lateral0, p0),
        samples=0,
        nan_runs=np.zeros(len(CHANNELS), dtype=np.int64),
        body=0,
        last_valid=np.full(4, np.nan),
        change_runs=np.zeros(2, dtype=np.int64),
        noise_floor=np.array([DEFAULT_EPS_MIN_YAW, DEFAULT_EPS_MIN_LATERAL]),
        bias_weight=np.zeros(2),
        score_cov=np.zeros((2, 3, 3)),
        score_lags=np.zeros((2, score_lag_count(settings.regression), 3)),
    )


def score_lag_count(settings: StructuredRegressionSettings) -> int:
    """L, the lags over which the equation errors of one regression are correlated: every
    term is a FIR filter of at most ``warmup + 1`` taps of white sensor noise, so two errors
    more than ``warmup`` samples apart share none of it."""
    return operators(settings).warmup


def sample_weight(P_before: np.ndarray, phi: np.ndarray, step: StepOutput, settings) -> float:
    """w_k of an updating sample (:func:`bias_weight_step`): 1 (LSE) or 1/|ε̃_k| (LAE)."""
    if isinstance(settings, LseSettings):
        return 1.0
    s = float(phi @ P_before @ phi)
    eps = step.error
    sgn = 1.0 if eps > 0 else (-1.0 if eps < 0 else 0.0)
    return 1.0 / abs(eps - s / step.gamma * sgn)


def score_step(
    cov: np.ndarray,
    lags: np.ndarray,
    P_before: np.ndarray,
    phi: np.ndarray,
    step: StepOutput,
    settings: AlgorithmSettings,
) -> tuple[np.ndarray, np.ndarray]:
    """Ω and the lag buffer (n, n), (L, n) after one update of a regression.

    The recursion's estimate is ``θ̂_k = θ + P_k (Γ_k P_0⁻¹ (θ_0 − θ) + S_k)`` with the
    discounted sum of scores ``S_k = γ_k S_(k−1) + w_k φ_k e_k`` (e the equation error at the
    true θ, estimated by the a-priori ε). The errors are correlated over L lags (a FIR filter
    of white noise), so ``Ω_k = γ_k² Ω_(k−1) + g_k g_kᵀ + Σ_(l=1..L) (g_k d_lᵀ + d_l g_kᵀ)``
    with ``g_k = w_k φ_k ε_k`` and ``d_l`` the score l updates back, discounted by the
    forgetting since (the truncated, unweighted long-run covariance: the correlation is
    exactly zero beyond L). ``P Ω P`` is then the sandwich covariance of θ̂. A skipped or held
    sample changes nothing, a reset of P clears both.
    """
    event = step.event
    if event in (Event.SKIPPED, Event.HELD):
        return cov, lags
    if event == Event.RESET:
        return np.zeros_like(cov), np.zeros_like(lags)
    gamma = step.gamma
    g = sample_weight(P_before, phi, step, settings) * step.error * phi
    lags = gamma * lags
    cross = g[:, None] * lags.sum(axis=0)[None, :]
    cov = gamma**2 * cov + np.outer(g, g) + cross + cross.T
    lags = np.concatenate((g[None, :], lags[:-1]))
    return cov, lags


def bias_weight_step(
    weight: float,
    P_before: np.ndarray,
    phi: np.ndarray,
    step: StepOutput,
    settings: AlgorithmSettings,
) -> float:
    """W after one Table 1 update of a regression whose P was ``P_before``.

    Every algorithm of Table 1 is a recursive *weighted* least squares:
    ``P_k⁻¹ = γ_k P_(k−1)⁻¹ + w_k φ_k φ_kᵀ`` with ``w_k = 1`` (LSE) or ``1/|ε̃_k|`` (LAE,
    LAE+VFF; ``den = γ|ε̃| + φᵀPφ`` in :mod:`estimators.algorithms`). W follows the same
    weights, ``W_k = γ_k W_(k−1) + w_k``, so that ``W Σ_φ`` is the noise the data put into
    ``P⁻¹``. A skipped or held sample leaves it; a reset of P (to ``p0 I``: no data) sets it
    to 0; a clamp of trace(P) to ``t_max`` multiplies ``P⁻¹``, and W with it, by
    ``trace(P_unclamped) / t_max``.
    """
    event = step.event
    if event in (Event.SKIPPED, Event.HELD):
        return weight
    if event == Event.RESET:
        return 0.0
    gamma = step.gamma
    g = P_before @ phi
    w = sample_weight(P_before, phi, step, settings)
    weight = gamma * weight + w
    if event == Event.CLAMPED:
        den = gamma / w + float(phi @ g)  # γ + φᵀPφ (LSE), γ|ε̃| + φᵀPφ (LAE)
        unclamped = (float(np.trace(P_before)) - float(g @ g) / den) / gamma
        weight *= unclamped / settings.covariance_trace_max
    return weight


#: :func:`compensated_theta`: the largest share of the information the noise may hold.
MAX_NOISE_SHARE = 0.5


def compensation_matrix(P: np.ndarray, weight: float, noise_phi: np.ndarray) -> np.ndarray | None:
    """M = I − W P Σ_φ of the bias compensation, or None when the noise is more than
    :data:`MAX_NOISE_SHARE` of the information (``trace(W P Σ_φ)`` bounds the eigenvalues of
    the product of the two positive semi-definite matrices): the correction would then
    amplify the noise more than it removes bias."""
    A = weight * (P @ noise_phi)
    if not (np.trace(A) <= MAX_NOISE_SHARE):
        return None
    return np.eye(P.shape[0]) - A


def compensated_theta(
    theta: np.ndarray, P: np.ndarray, weight: float, noise_phi: np.ndarray, cross: np.ndarray
) -> np.ndarray:
    """θ of the bias-compensated normal equations ``(P⁻¹ − W Σ_φ) θ = P⁻¹ θ̂ − W s``:
    ``θ = (I − W P Σ_φ)⁻¹ (θ̂ − W P s)``.

    ``theta`` unchanged where :func:`compensation_matrix` declines.
    """
    M = compensation_matrix(P, weight, noise_phi)
    if M is None:
        return theta
    return np.linalg.solve(M, theta - weight * (P @ cross))


def _reset_on_change(
    alg: AlgorithmState, error: float, run: int, threshold: float, settings
) -> tuple[AlgorithmState, int]:
    """Count a large a-priori error; after ``change_reset_samples`` in a row, reset P."""
    if settings.change_reset_samples == 0:
        return alg, 0
    run = run + 1 if abs(error) > threshold else 0
    if run >= settings.change_reset_samples:
        n = alg.theta.size
        alg = alg._replace(
            P=settings.initial_covariance * np.eye(n), covariance_resets=alg.covariance_resets + 1
        )
        run = 0
    return alg, run


def structured_step(
    state: StructuredState, sample: WheelsetSample, settings: StructuredEstimatorSettings
) -> tuple[StructuredState, ContactEstimate]:
    """One sample: push it into the delay lines, update both regressions, map to the contact.

    A non-finite value spoils the regressions whose windows contain it: the algorithms skip
    them (counted in their ``skipped``) and θ, P never see them.
    """
    reg = settings.regression
    ops = operators(reg)
    outputs: dict[str, np.ndarray] = {}
    lines = []
    for bank, line, name, x in zip(ops.banks, state.lines, LINES, line_inputs(sample), strict=True):
        new_line, out = bank.step(line, x)
        lines.append(new_line)
        outputs[name] = out
    finite = np.isfinite(np.asarray(_channel_values(sample), dtype=float))
    nan_runs = np.where(finite, 0, state.nan_runs + 1)
    samples = state.samples + 1
    algorithms = [state.yaw, state.lateral]
    runs, floor = state.change_runs, state.noise_floor
    weight, score_cov, score_lags = state.bias_weight, state.score_cov, state.score_lags
    if samples > ops.warmup:
        weight, score_cov, score_lags = weight.copy(), score_cov.copy(), score_lags.copy()
        y_yaw, phi_yaw, y_lat, phi_lat = regressions_from_lif(outputs, reg)
        factor = settings.change_reset_factor
        adaptive = settings.noise_floor_time_s > 0
        alpha = reg.sample_period_s / settings.noise_floor_time_s if adaptive else 0.0
        calibrated = (DEFAULT_EPS_MIN_YAW, DEFAULT_EPS_MIN_LATERAL)
        scale = floor / np.array(calibrated) if adaptive else np.array(settings.threshold_scale)
        new_floor, new_runs = floor.copy(), [int(r) for r in runs]
        regressions = [(phi_yaw, y_yaw, settings.yaw_algorithm)]
        if reg.uses_lateral:
            regressions.append((phi_lat, y_lat, settings.lateral_algorithm))
        for i, (phi, y, alg_settings) in enumerate(regressions):
            before, n = algorithms[i], phi.size
            alg, out = update_scaled(before, phi, float(y), alg_settings, scale[i])
            weight[i] = bias_weight_step(weight[i], before.P, phi, out, alg_settings)
            score_cov[i, :n, :n], score_lags[i, :, :n] = score_step(
                score_cov[i, :n, :n], score_lags[i, :, :n], before.P, phi, out, alg_settings
            )
            alg, new_runs[i] = _reset_on_change(
                alg, out.error, new_runs[i], factor * calibrated[i] * scale[i], settings
            )
            if alg.covariance_resets != before.covariance_resets:
                weight[i] = 0.0
                score_cov[i], score_lags[i] = 0.0, 0.0
            if adaptive and math.isfinite(out.error):
                new_floor[i] += alpha * (min(abs(out.error), factor * floor[i]) - floor[i])
            algorithms[i] = alg
        runs = np.array(new_runs, dtype=np.int64)
        floor = new_floor
    yaw, lateral = algorithms
    new = StructuredState(
        lines=tuple(lines),
        yaw=yaw,
        lateral=lateral,
        samples=samples,
        nan_runs=nan_runs,
        body=int(not math.isnan(sample.axle_position_m)),
        last_valid=state.last_valid,
        change_runs=runs,
        noise_floor=floor,
        bias_weight=weight,
        score_cov=score_cov,
        score_lags=score_lags,
    )
    estimate = estimate_of(new, settings)
    if estimate.valid:
        new = new._replace(last_valid=np.array(estimate[:4], dtype=float))
    return new, estimate


def theta_covariances(
    state: StructuredState, settings: StructuredEstimatorSettings
) -> tuple[np.ndarray, np.ndarray]:
    """The sandwich covariances ``P Ω P`` of (θ̃_yaw, θ̃_lat) (:func:`score_step`), of the
    compensated θ̃ with ``bias_compensation`` (``M⁻¹ P Ω P M⁻ᵀ``, M = I − W P Σ_φ, where the
    compensation is applied)."""
    reg = settings.regression
    out = []
    noise = regressor_noise(reg, settings.sensor_noise) if settings.bias_compensation else None
    for i, (alg, n) in enumerate(((state.yaw, reg.n_yaw), (state.lateral, reg.n_lateral))):
        P = alg.P
        C = P @ state.score_cov[i, :n, :n] @ P
        if noise is not None:
            sigma = noise.yaw_phi if i == 0 else noise.lateral_phi
            M = compensation_matrix(P, float(state.bias_weight[i]), sigma)
            if M is not None:
                M_inv = np.linalg.inv(M)
                C = M_inv @ C @ M_inv.T
        out.append(C)
    return out[0], out[1]


def standard_errors_of(state: StructuredState, settings: StructuredEstimatorSettings) -> np.ndarray:
    """(3,) standard errors of (f11 in N, f22 in N, λ) of the current estimate (NaN before
    the warm-up).

    Notes
    -----
    θ̃ of each regression has the sandwich covariance C of :func:`theta_covariances`
    (the recursion's weights, forgetting and the correlation of the equation errors over the
    LIF window included; any algorithm of Table 1), mapped through
    :func:`contact_from_theta` by the delta method: with ``c`` the column scales,
    ``f11 = c_0 θ̃_0``, ``λ = c_1 θ̃_1 / (c_0 θ̃_0)``, ``f22 = c'_0 θ̃'_0``::

        se(f11) = c_0 √C_00,   se(f22) = c'_0 √C'_00,
        se(λ) = (c_1 / c_0) √(gᵀ C g),   g = (−θ̃_1 / θ̃_0², 1 / θ̃_0)

    at the θ̃ the estimate is made of (f22 = f11 when the lateral regression is not used).
    What this leaves out: a bias (the feedback of the sensor noise through the controller,
    a wrong vehicle parameter; ``docs/structured.md``), and the equation error is taken at
    the a-priori ε.
    """
    reg = settings.regression
    ops = operators(reg)
    out = np.full(3, math.nan)
    if state.samples <= ops.warmup:
        return out
    C_yaw, C_lat = theta_covariances(state, settings)
    t, _ = estimated_theta(state, settings)
    with np.errstate(invalid="ignore", divide="ignore"):
        c0, c1 = ops.yaw_columns[0], ops.yaw_columns[1]
        out[0] = abs(c0) * _sqrt_or_nan(C_yaw[0, 0])
        if t[0] != 0:
            g = np.array([-t[1] / (t[0] * t[0]), 1.0 / t[0]])
            out[2] = abs(c1 / c0) * _sqrt_or_nan(g @ C_yaw[:2, :2] @ g)
        if not reg.uses_lateral:
            out[1] = out[0]
        else:
            out[1] = abs(ops.lateral_columns[0]) * _sqrt_or_nan(C_lat[0, 0])
    return out


def _sqrt_or_nan(v: float) -> float:
    return math.sqrt(v) if v >= 0 else math.nan


def _plausible(estimate: ContactEstimate, settings: StructuredEstimatorSettings) -> bool:
    (f_lo, f_hi), (c_lo, c_hi) = settings.plausible_f_N, settings.plausible_conicity
    f_ok = all(f_lo <= f <= f_hi for f in (estimate.f11_hat_N, estimate.f22_hat_N))
    return f_ok and c_lo <= estimate.conicity_hat <= c_hi


def estimated_theta(
    state: StructuredState, settings: StructuredEstimatorSettings
) -> tuple[np.ndarray, np.ndarray]:
    """(θ̃_yaw, θ̃_lat) the estimate is made of: the recursion's, or with
    ``bias_compensation`` their :func:`compensated_theta`."""
    yaw, lateral = state.yaw.theta, state.lateral.theta
    if not settings.bias_compensation:
        return yaw, lateral
    # the body's sensors enter the lateral ỹ only, not Σ_φ or s
    noise = regressor_noise(settings.regression, settings.sensor_noise)
    W = state.bias_weight
    yaw = compensated_theta(yaw, state.yaw.P, float(W[0]), noise.yaw_phi, noise.yaw_cross)
    if settings.regression.uses_lateral:
        lateral = compensated_theta(
            lateral, state.lateral.P, float(W[1]), noise.lateral_phi, noise.lateral_cross
        )
    return yaw, lateral


def estimate_of(state: StructuredState, settings: StructuredEstimatorSettings) -> ContactEstimate:
    """The contact estimate a state implies.

    ``valid`` needs the warm-up, ``min_updates`` updates of each regression in use and a
    physical, plausible estimate; after the warm-up an estimate that is not valid reports the
    last valid numbers when ``hold_implausible`` (see :class:`StructuredEstimatorSettings`).
    """
    reg = settings.regression
    estimate = contact_from_theta(*estimated_theta(state, settings), reg)
    ready = state.samples > operators(reg).warmup and state.yaw.updates >= settings.min_updates
    if reg.uses_lateral:
        ready = ready and state.lateral.updates >= settings.min_updates
    valid = estimate.valid and ready and _plausible(estimate, settings)
    if not valid and ready and settings.hold_implausible and np.isfinite(state.last_valid[0]):
        return ContactEstimate(*(float(v) for v in state.last_valid), valid=False)
    return estimate._replace(valid=valid)


def needed_channels(settings: StructuredRegressionSettings, body: bool) -> tuple[str, ...]:
    """The raw channels (:data:`CHANNELS`) the regressions in use read."""
    needed = ["yaw_rate", "yaw_angle", "lateral_displacement", "torque"]
    if settings.yaw_order >= 2:
        needed.remove("yaw_rate")
    if settings.uses_lateral:
        needed.append("lateral_velocity")
        if body:
            needed += ["body.lateral_velocity", "body.yaw_rate"]
    return tuple(needed)


def kernel_constants(settings: StructuredEstimatorSettings) -> K.Constants:
    """The :class:`~estimators.structured_kernel.Constants` of ``settings`` (cached)."""
    return _kernel_constants(settings)


@functools.lru_cache(maxsize=32)
def _kernel_constants(settings: StructuredEstimatorSettings) -> K.Constants:
    reg = settings.regression
    ops = operators(reg)
    veh = reg.vehicle
    ws, v = veh.wheelset, veh.speed_m_s
    l, r0 = ws.half_gauge_m, ws.rolling_radius_m
    length = max(b.length for b in ops.banks)
    taps, row_line, offsets = [], [], []
    for i, bank in enumerate(ops.banks):
        offsets.append(len(taps))
        for row in bank.taps:
            taps.append(np.concatenate((row, np.zeros(length - row.size))))
            row_line.append(i)

    def row(line: str, name: str) -> int:
        i = LINES.index(line)
        names = ops.rows[i]
        return offsets[i] + names.index(name) if name in names else 0

    term = np.zeros(K.N_TERMS, dtype=np.int64)
    term[K.TERM_INERTIA] = row("yaw_rate", "J1y") if reg.yaw_order == 1 else row("yaw_angle", "J2y")
    term[K.TERM_TORQUE] = row("torque", "J0y")
    term[K.TERM_YAW_ANGLE_Y] = row("yaw_angle", "J1y")
    term[K.TERM_DISPLACEMENT] = row("lateral_displacement", "J0y")
    term[K.TERM_YAW_ANGLE_L] = row("yaw_angle", "J1l")
    term[K.TERM_VELOCITY_2] = row("lateral_velocity", "J2l")
    term[K.TERM_VELOCITY_1] = row("lateral_velocity", "J1l")
    term[K.TERM_VELOCITY_0] = row("lateral_velocity", "J0l")
    term[K.TERM_BODY_1] = row("body", "J1l")
    term[K.TERM_BODY_0] = row("body", "J0l")
    coef = np.zeros(K.N_COEF)
    coef[K.COEF_INERTIA] = ws.yaw_inertia_kg_m2
    coef[K.COEF_YAW_SCALE] = ops.yaw_scale
    coef[K.COEF_YAW_RATE_TERM] = -(2.0 * l**2 / v)
    coef[K.COEF_DISPLACEMENT_TERM] = -(2.0 * l / r0)
    coef[K.COEF_ONE_YAW] = ops.one_yaw
    coef[K.COEF_MASS] = 0.0 if reg.estimate_mass else ws.mass_kg
    coef[K.COEF_DAMPING] = veh.suspension.lateral_damping_N_s_m
    coef[K.COEF_STIFFNESS] = veh.suspension.lateral_stiffness_N_m
    coef[K.COEF_LATERAL_SCALE] = ops.lateral_scale
    coef[K.COEF_VELOCITY_TERM] = 2.0 / v
    coef[K.COEF_ONE_LATERAL] = ops.one_lateral
    n_yaw, n_lat = reg.n_yaw, reg.n_lateral
    coef[K.COEF_YAW_WEIGHT : K.COEF_YAW_WEIGHT + n_yaw] = ops.yaw_columns / ops.yaw_scale
    coef[K.COEF_LATERAL_WEIGHT : K.COEF_LATERAL_WEIGHT + n_lat] = (
        ops.lateral_columns / ops.lateral_scale
    )
    coef[K.COEF_YAW_COLUMN : K.COEF_YAW_COLUMN + n_yaw] = ops.yaw_columns
    coef[K.COEF_LATERAL_COLUMN : K.COEF_LATERAL_COLUMN + n_lat] = ops.lateral_columns
    coef[K.COEF_P0] = settings.initial_covariance
    coef[K.COEF_RESET_FACTOR] = settings.change_reset_factor
    if settings.noise_floor_time_s > 0:
        coef[K.COEF_FLOOR_ALPHA] = reg.sample_period_s / settings.noise_floor_time_s
    coef[K.COEF_CALIBRATED_YAW] = DEFAULT_EPS_MIN_YAW
    coef[K.COEF_CALIBRATED_LATERAL] = DEFAULT_EPS_MIN_LATERAL
    (coef[K.COEF_F_LOW], coef[K.COEF_F_HIGH]) = settings.plausible_f_N
    (coef[K.COEF_CONICITY_LOW], coef[K.COEF_CONICITY_HIGH]) = settings.plausible_conicity
    flags = np.zeros(K.N_FLAGS, dtype=np.int64)
    flags[K.FLAG_WARMUP] = ops.warmup
    flags[K.FLAG_MIN_UPDATES] = settings.min_updates
    flags[K.FLAG_USES_LATERAL] = int(reg.uses_lateral)
    flags[K.FLAG_N_YAW] = n_yaw
    flags[K.FLAG_N_LATERAL] = n_lat
    flags[K.FLAG_CHANGE_RESET_SAMPLES] = settings.change_reset_samples
    flags[K.FLAG_HOLD_IMPLAUSIBLE] = int(settings.hold_implausible)
    flags[K.FLAG_BIAS_COMPENSATION] = int(settings.bias_compensation)
    coef[K.COEF_THRESHOLD_SCALE_YAW], coef[K.COEF_THRESHOLD_SCALE_LATERAL] = (
        settings.threshold_scale
    )
    coef[K.COEF_MAX_NOISE_SHARE] = MAX_NOISE_SHARE
    flags[K.FLAG_LATERAL_MASS_COLUMN] = n_lat - 1 if reg.estimate_mass else -1
    flags[K.FLAG_LATERAL_INTERCEPT] = int(reg.intercept)
    # the body's sensors enter the lateral ỹ only, not Σ_φ or s: one set for both models
    noise = regressor_noise(reg, settings.sensor_noise)
    constants = K.Constants(
        taps=np.array(taps),
        row_line=np.array(row_line, dtype=np.int64),
        line_length=np.array([b.length for b in ops.banks], dtype=np.int64),
        term=term,
        coef=coef,
        yaw_algorithm=np.array(_args(settings.yaw_algorithm), dtype=float),
        lateral_algorithm=np.array(_args(settings.lateral_algorithm), dtype=float),
        flags=flags,
        noise_yaw=_padded(noise.yaw_phi, (3, 3)),
        cross_yaw=_padded(noise.yaw_cross, (3,)),
        noise_lateral=_padded(noise.lateral_phi, (3, 3)),
        cross_lateral=_padded(noise.lateral_cross, (3,)),
    )
    for array in constants:
        array.setflags(write=False)
    return constants


def _padded(a: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    out = np.zeros(shape)
    out[tuple(slice(0, n) for n in a.shape)] = a
    return out


def kernel_state_of(state: StructuredState) -> K.KernelState:
    """The arrays the kernel updates in place, from a :class:`StructuredState` (copies)."""
    length = max(line.size for line in state.lines) + 1
    lines = np.zeros((len(LINES), length - 1))
    for i, line in enumerate(state.lines):
        lines[i, : line.size] = line
    yaw, lateral = _unpack(state.yaw), _unpack(state.lateral)
    return K.KernelState(
        lines, *yaw, *lateral,
        np.array([state.samples, state.body], dtype=np.int64),
        np.array(state.nan_runs, dtype=np.int64),
        np.array(state.last_valid, dtype=float),
        np.array(state.change_runs, dtype=np.int64),
        np.array(state.noise_floor, dtype=float),
        np.array(state.bias_weight, dtype=float),
        np.array(state.score_cov, dtype=float),
        np.array(state.score_lags, dtype=float),
    )  # fmt: skip


def structured_state_of(k: K.KernelState, settings: StructuredEstimatorSettings) -> StructuredState:
    """The :class:`StructuredState` of kernel arrays (copies)."""
    ops = operators(settings.regression)
    return StructuredState(
        lines=tuple(k.lines[i, : b.length - 1].copy() for i, b in enumerate(ops.banks)),
        yaw=_pack(k.theta_yaw.copy(), k.P_yaw.copy(), k.counters_yaw),
        lateral=_pack(k.theta_lateral.copy(), k.P_lateral.copy(), k.counters_lateral),
        samples=int(k.counts[K.COUNT_SAMPLES_TAKEN]),
        nan_runs=k.nan_runs.copy(),
        body=int(k.counts[K.COUNT_BODY]),
        last_valid=k.last_valid.copy(),
        change_runs=k.change_runs.copy(),
        noise_floor=k.noise_floor.copy(),
        bias_weight=k.bias_weight.copy(),
        score_cov=k.score_cov.copy(),
        score_lags=k.score_lags.copy(),
    )


def block_inputs(block: WheelsetBlock) -> np.ndarray:
    """The (N, N_INPUTS) kernel input of a block (:mod:`estimators.structured_kernel` ``IN_*``)."""
    out = np.empty((block.size, K.N_INPUTS))
    for c, name in enumerate(_INPUT_FIELDS):
        out[:, c] = block.column(name)
    out[:, K.IN_AXLE] = block.axle_position_m
    return out


#: the WheelsetSample fields of the kernel inputs, in ``IN_*`` order (the axle comes last)
_INPUT_FIELDS = (
    "yaw_rate_rad_s",
    "yaw_angle_rad",
    "lateral_displacement_m",
    "torque_N_m",
    "lateral_velocity_m_s",
    "body_lateral_velocity_m_s",
    "body_yaw_rate_rad_s",
)


def identifiability_pair(
    P_yaw: np.ndarray, P_lateral: np.ndarray, uses_lateral: bool
) -> np.ndarray:
    """(M, 2) ``(condition_number, min_information)`` of stacks of both P, (M, n, n): the worst
    of the regressions in use (:meth:`StructuredEstimator.diagnostics`)."""
    yaw_cond, yaw_min = information_diagnostics_many(P_yaw)
    if not uses_lateral:
        return np.column_stack((yaw_cond, yaw_min))
    lat_cond, lat_min = information_diagnostics_many(P_lateral)
    return np.column_stack(
        (np.nanmax([yaw_cond, lat_cond], axis=0), np.nanmin([yaw_min, lat_min], axis=0))
    )


class StructuredEstimator(KernelBackedState):
    """Yaw and lateral equations of one wheelset (module notes) on Table 1 algorithms.

    Parameters
    ----------
    settings : :class:`StructuredEstimatorSettings`.

    Notes
    -----
    Same protocol as :class:`~estimators.paper_lif.LifEstimator`: samples evenly spaced at fs
    (``t_s`` is not used), no history, ``get_state``/``set_state`` for checkpoints. It needs the
    signals of :attr:`required_signals` (and, on a Model 2 wheelset, the body's
    :attr:`required_body_signals`); a channel that stays non-finite for a whole LIF window is
    reported by :meth:`missing_channels` while the estimate stays ``valid=False``.

    :meth:`update` is the readable reference, :func:`structured_step`, sample by sample.
    :meth:`update_samples` (:class:`~estimators.base.SampleBlockEstimator`) takes a block in
    one call of the compiled :func:`~estimators.structured_kernel.structured_run`: the same
    estimates to rounding (``tests/test_structured_kernel.py``), and the same state after.
    """

    required_signals = REQUIRED_SIGNALS
    required_body_signals = REQUIRED_BODY_SIGNALS

    def __init__(self, settings: StructuredEstimatorSettings) -> None:
        if not isinstance(settings, StructuredEstimatorSettings):
            raise TypeError(
                f"StructuredEstimator needs StructuredEstimatorSettings, got "
                f"{type(settings).__name__}"
            )
        self._settings = settings
        self._constants: K.Constants | None = None  # built at the first block
        self.reset()

    # the state in one form or both (KernelBackedState): StructuredState, the kernel's arrays
    def _to_python(self, kernel: K.KernelState) -> StructuredState:
        return structured_state_of(kernel, self._settings)

    def _to_kernel(self, python: StructuredState) -> K.KernelState:
        return kernel_state_of(python)

    @property
    def settings(self) -> StructuredEstimatorSettings:
        return self._settings

    def reset(self) -> None:
        """Back to the initial guess, empty delay lines and zero counters."""
        self._state = initial_structured_state(self._settings)
        self._estimate = estimate_of(self._state, self._settings)

    def update(self, sample: WheelsetSample) -> ContactEstimate:
        """Take one sample; return the current estimate."""
        self._state, self._estimate = structured_step(self._state, sample, self._settings)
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
            self._work = K.work(self._constants.taps.shape[0])
        x = block_inputs(block)
        n = x.shape[0]
        state = self._kernel_state()
        done = int(state.counts[K.COUNT_SAMPLES_TAKEN])
        every = int(snapshot_every)
        m = (done + n) // every - done // every if every > 0 else 0
        snaps_yaw = np.empty((m, *state.P_yaw.shape))
        snaps_lat = np.empty((m, *state.P_lateral.shape))
        out = np.empty((n, 5))
        se = np.empty((n, len(STANDARD_ERROR_FIELDS)))
        K.structured_run(
            self._constants, state, self._work, x, out, every, snaps_yaw, snaps_lat, se
        )
        if n:
            self._estimate = ContactEstimate(
                *(float(v) for v in out[-1, :4]), valid=bool(out[-1, 4] > 0.5)
            )
        estimates = ContactEstimates(out[:, 0], out[:, 1], out[:, 2], out[:, 3], out[:, 4] > 0.5)
        uses_lateral = self._settings.regression.uses_lateral
        return BlockOutput(estimates, identifiability_pair(snaps_yaw, snaps_lat, uses_lateral), se)

    def standard_errors(self) -> np.ndarray:
        """(3,) standard errors of (f̂11 in N, f̂22 in N, λ̂) of the current θ̃
        (:func:`standard_errors_of`)."""
        return standard_errors_of(self._state, self._settings)

    @property
    def estimate(self) -> ContactEstimate:
        return self._estimate

    @property
    def theta_yaw(self) -> np.ndarray:
        """Physical [f11, f11 λ, c0 (N m)] (c0 only with the intercept)."""
        return self._state.yaw.theta * operators(self._settings.regression).yaw_columns

    @property
    def theta_lateral(self) -> np.ndarray:
        """Physical [f22, c1 (N/s), m (kg)] (c1 only with the intercept, m only with
        ``estimate_mass``)."""
        return self._state.lateral.theta * operators(self._settings.regression).lateral_columns

    @property
    def samples(self) -> int:
        return self._state.samples

    @property
    def skipped(self) -> int:
        """Regression updates skipped because a window held a non-finite sample (both)."""
        return self._state.yaw.skipped + self._state.lateral.skipped

    @property
    def covariance_resets(self) -> int:
        """Times P was reset (both regressions)."""
        return self._state.yaw.covariance_resets + self._state.lateral.covariance_resets

    @property
    def covariance_clamps(self) -> int:
        """Times the trace of P was clamped (both regressions)."""
        return self._state.yaw.covariance_clamps + self._state.lateral.covariance_clamps

    @property
    def yaw_state(self) -> AlgorithmState:
        return self._state.yaw

    @property
    def lateral_state(self) -> AlgorithmState:
        return self._state.lateral

    def missing_channels(self) -> tuple[str, ...]:
        """Needed channels non-finite over the last whole LIF window (replay names)."""
        window = operators(self._settings.regression).warmup + 1
        needed = needed_channels(self._settings.regression, bool(self._state.body))
        runs = dict(zip(CHANNELS, self._state.nan_runs, strict=True))
        return tuple(c for c in needed if runs[c] >= window)

    def diagnostics(self) -> dict[str, float]:
        """Identifiability of each regression: condition number and smallest eigenvalue of its
        information matrix ``P⁻¹`` (scaled units; see :func:`information_diagnostics`).

        Keys ``yaw_condition_number``, ``yaw_min_information``, ``lateral_condition_number``,
        ``lateral_min_information`` (NaN when f22 = f11), and ``condition_number`` /
        ``min_information``: the worst of the regressions in use.
        """
        yaw = information_diagnostics(self._state.yaw.P)
        yaw_cond, yaw_min = yaw["condition_number"], yaw["min_information"]
        out = {"yaw_condition_number": yaw_cond, "yaw_min_information": yaw_min}
        if self._settings.regression.uses_lateral:
            lat = information_diagnostics(self._state.lateral.P)
            lat_cond, lat_min = lat["condition_number"], lat["min_information"]
        else:
            lat_cond, lat_min = math.nan, math.nan
        out |= {"lateral_condition_number": lat_cond, "lateral_min_information": lat_min}
        out["condition_number"] = float(np.nanmax([yaw_cond, lat_cond]))
        out["min_information"] = float(np.nanmin([yaw_min, lat_min]))
        return out

    def diagnostics_record(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of both P: what :meth:`diagnostics` needs (decomposed later, in batches, by
        :meth:`diagnostics_many`)."""
        if self._python is None:  # the kernel's state is the current one
            return self._kernel.P_yaw.copy(), self._kernel.P_lateral.copy()
        return self._python.yaw.P.copy(), self._python.lateral.P.copy()

    def diagnostics_many(self, records) -> np.ndarray:
        """(M, 2) ``condition_number``, ``min_information`` of :meth:`diagnostics` at each
        :meth:`diagnostics_record` (:func:`identifiability_pair`)."""
        if not records:
            return np.empty((0, 2))
        yaw = np.stack([r[0] for r in records])
        lateral = np.stack([r[1] for r in records])
        return identifiability_pair(yaw, lateral, self._settings.regression.uses_lateral)

    def get_state(self) -> dict[str, Any]:
        """A copy of the learned state: ``line_<name>`` delay lines, ``yaw_<field>`` and
        ``lateral_<field>`` (:class:`~estimators.algorithms.AlgorithmState` fields),
        ``samples``, ``nan_runs``, ``body``, ``last_valid``, ``change_runs``, ``noise_floor``,
        ``bias_weight``, ``score_cov``, ``score_lags``."""
        s = self._state
        out: dict[str, Any] = {
            f"line_{n}": line.copy() for n, line in zip(LINES, s.lines, strict=True)
        }
        for prefix, alg in (("yaw", s.yaw), ("lateral", s.lateral)):
            for name, value in alg._asdict().items():
                out[f"{prefix}_{name}"] = (
                    value.copy() if isinstance(value, np.ndarray) else int(value)
                )
        out |= {
            "samples": s.samples,
            "nan_runs": s.nan_runs.copy(),
            "body": s.body,
            "last_valid": s.last_valid.copy(),
            "change_runs": s.change_runs.copy(),
            "noise_floor": s.noise_floor.copy(),
            "bias_weight": s.bias_weight.copy(),
            "score_cov": s.score_cov.copy(),
            "score_lags": s.score_lags.copy(),
        }
        return out

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`get_state` result (keys and shapes are checked; a state saved
        without ``bias_weight``, ``score_cov`` or ``score_lags`` restarts them)."""
        lags = score_lag_count(self._settings.regression)
        state = {
            "bias_weight": np.zeros(2),
            "score_cov": np.zeros((2, 3, 3)),
            "score_lags": np.zeros((2, lags, 3)),
        } | dict(state)
        current = self.get_state()
        missing = sorted(set(current) - set(state))
        if missing:
            raise ValueError(f"state lacks {missing}")
        arrays = {}
        for key, value in current.items():
            if isinstance(value, np.ndarray):
                arr = np.array(state[key], dtype=value.dtype)
                if arr.shape != value.shape:
                    raise ValueError(
                        f"state[{key!r}] must have shape {value.shape}, got {arr.shape}"
                    )
                arrays[key] = arr

        def algorithm(prefix: str) -> AlgorithmState:
            return AlgorithmState(
                **{
                    name: arrays[f"{prefix}_{name}"]
                    if name in ("theta", "P")
                    else int(state[f"{prefix}_{name}"])
                    for name in AlgorithmState._fields
                }
            )

        self._state = StructuredState(
            lines=tuple(arrays[f"line_{n}"] for n in LINES),
            yaw=algorithm("yaw"),
            lateral=algorithm("lateral"),
            samples=int(state["samples"]),
            nan_runs=arrays["nan_runs"],
            body=int(state["body"]),
            last_valid=arrays["last_valid"],
            change_runs=arrays["change_runs"],
            noise_floor=arrays["noise_floor"],
            bias_weight=arrays["bias_weight"],
            score_cov=arrays["score_cov"],
            score_lags=arrays["score_lags"],
        )
        self._estimate = estimate_of(self._state, self._settings)


# ---------------------------------------------------------------------------------------------
# Factories for the registry

_REGRESSION_FIELDS = {f.name for f in dataclasses.fields(StructuredRegressionSettings)} - {
    "vehicle",
    "sample_rate_hz",
}
_ESTIMATOR_FIELDS = {
    "initial_contact",
    "initial_covariance",
    "min_updates",
    "plausible_f_N",
    "plausible_conicity",
    "hold_implausible",
    "change_reset_samples",
    "change_reset_factor",
    "noise_floor_time_s",
    "sensor_noise",
    "bias_compensation",
    "threshold_scale",
}
_THRESHOLDS = ("eps_min_yaw", "kappa_yaw", "eps_min_lateral", "kappa_lateral")
#: trace(P) bound of the registry's settings: ten times trace(P0), as for the LIF estimators.
TRACE_BOUND_FACTOR = 10.0


def structured_estimator(
    algorithm: type[LseSettings] | type[LaeSettings] | type[LaeVffSettings],
    *,
    vehicle: VehicleParams,
    sample_rate_hz: float,
    **overrides: Any,
) -> StructuredEstimator:
    """A :class:`StructuredEstimator` with ``algorithm`` on both regressions.

    Parameters
    ----------
    algorithm : :class:`~estimators.algorithms.LseSettings`, ``LaeSettings`` or
        ``LaeVffSettings``.
    vehicle, sample_rate_hz : known vehicle parameters and fs.
    **overrides : fields of :class:`StructuredRegressionSettings` (``lf``, ``spline_order``,
        ``intercept``, ``f22_source``, …), of :class:`StructuredEstimatorSettings`
        (``initial_contact``, ``initial_covariance``, ``min_updates``, ``plausible_*``,
        ``hold_implausible``), of the algorithm
        settings applied to both regressions (``forgetting``, ``forgetting_fast``,
        ``forgetting_slow``, ``forgetting_per``, ``covariance_*``), and the thresholds of
        each regression ``eps_min_yaw``, ``kappa_yaw``, ``eps_min_lateral``,
        ``kappa_lateral`` (LAE: ε_min; LAE+VFF: ε_min and κ; defaults
        :data:`DEFAULT_EPS_MIN_YAW`, :data:`DEFAULT_EPS_MIN_LATERAL`, κ = ε_min).

    Raises
    ------
    ValueError : an unknown override (the message lists the accepted ones) or a bad value.
    """
    algorithm_fields = {f.name for f in dataclasses.fields(algorithm)} - {
        "sample_period_s",
        "eps_min",
        "kappa",
    }
    thresholds = {
        LseSettings: (),
        LaeSettings: ("eps_min_yaw", "eps_min_lateral"),
        LaeVffSettings: _THRESHOLDS,
    }[algorithm]
    accepted = algorithm_fields | _REGRESSION_FIELDS | _ESTIMATOR_FIELDS | set(thresholds)
    unknown = set(overrides) - accepted
    if unknown:
        raise ValueError(
            f"unknown setting(s) {sorted(unknown)} for the structured {algorithm.__name__} "
            f"estimator; accepted: {sorted(accepted)}"
        )
    regression = StructuredRegressionSettings(
        vehicle=vehicle,
        sample_rate_hz=sample_rate_hz,
        **{k: v for k, v in overrides.items() if k in _REGRESSION_FIELDS},
    )
    estimator_kw = {k: v for k, v in overrides.items() if k in _ESTIMATOR_FIELDS}
    p0 = estimator_kw.get("initial_covariance", 1.0)

    def settings_of(n_p: int, eps_default: float, which: str) -> AlgorithmSettings:
        kw: dict[str, Any] = {
            "covariance_reset": p0,
            "covariance_trace_max": TRACE_BOUND_FACTOR * n_p * p0,
        }
        if algorithm is not LseSettings:
            kw["eps_min"] = overrides.get(f"eps_min_{which}", eps_default)
        if algorithm is LaeVffSettings:
            kw["kappa"] = overrides.get(f"kappa_{which}", kw["eps_min"])
        kw.update({k: v for k, v in overrides.items() if k in algorithm_fields})
        return algorithm(sample_period_s=regression.sample_period_s, **kw)

    return StructuredEstimator(
        StructuredEstimatorSettings(
            regression=regression,
            yaw_algorithm=settings_of(regression.n_yaw, DEFAULT_EPS_MIN_YAW, "yaw"),
            lateral_algorithm=settings_of(regression.n_lateral, DEFAULT_EPS_MIN_LATERAL, "lateral"),
            **estimator_kw,
        )
    )


def structured_lse(*, vehicle: VehicleParams, sample_rate_hz: float, **overrides: Any):
    """Structured regressions + LSE (Table 1), μ = 0.99 (the paper's)."""
    return structured_estimator(
        LseSettings, vehicle=vehicle, sample_rate_hz=sample_rate_hz, **overrides
    )


def structured_lae(*, vehicle: VehicleParams, sample_rate_hz: float, **overrides: Any):
    """Structured regressions + LAE (Table 1), μ = 0.99, ε_min of each regression."""
    return structured_estimator(
        LaeSettings, vehicle=vehicle, sample_rate_hz=sample_rate_hz, **overrides
    )


def structured_vff(*, vehicle: VehicleParams, sample_rate_hz: float, **overrides: Any):
    """Structured regressions + LAE+VFF (Table 1), μ1 = 0.8, μ2 = 0.99, κ = ε_min."""
    return structured_estimator(
        LaeVffSettings, vehicle=vehicle, sample_rate_hz=sample_rate_hz, **overrides
    )


def structured_vff_fast(*, vehicle: VehicleParams, sample_rate_hz: float, **overrides: Any):
    """Structured regressions + LAE+VFF tuned for fast tracking (not the paper's settings):
    μ1 = :data:`FAST_FORGETTING`, μ2 = 0.99, ε_min and κ of :data:`FAST_THRESHOLDS`, and
    covariance resetting after :data:`FAST_CHANGE_RESET_SAMPLES` large errors in a row."""
    settings = {
        "forgetting_fast": FAST_FORGETTING,
        "change_reset_samples": FAST_CHANGE_RESET_SAMPLES,
        **FAST_THRESHOLDS,
    }
    settings.update(overrides)
    return structured_estimator(
        LaeVffSettings, vehicle=vehicle, sample_rate_hz=sample_rate_hz, **settings
    )


#: ``structured-vff-adaptive``: time constant of the noise floor its thresholds follow.
ADAPTIVE_NOISE_FLOOR_S = 5.0


def structured_vff_adaptive(*, vehicle: VehicleParams, sample_rate_hz: float, **overrides: Any):
    """``structured-vff-fast`` whose thresholds follow the noise floor of the data
    (``noise_floor_time_s`` = :data:`ADAPTIVE_NOISE_FLOOR_S`) instead of the fixed calibration
    for the default sensor noise."""
    settings = {"noise_floor_time_s": ADAPTIVE_NOISE_FLOOR_S}
    settings.update(overrides)
    return structured_vff_fast(vehicle=vehicle, sample_rate_hz=sample_rate_hz, **settings)


def structured_vff_bc(
    *,
    vehicle: VehicleParams,
    sample_rate_hz: float,
    sensor_noise: SensorNoise | None = None,
    **overrides: Any,
):
    """``structured-vff-noise`` with its estimates corrected for the errors-in-variables bias
    of the noisy regressors (``bias_compensation``) for the same told noise."""
    settings: dict[str, Any] = {"bias_compensation": True}
    settings.update(overrides)
    return structured_vff_noise(
        vehicle=vehicle, sample_rate_hz=sample_rate_hz, sensor_noise=sensor_noise, **settings
    )


def structured_vff_noise(
    *,
    vehicle: VehicleParams,
    sample_rate_hz: float,
    sensor_noise: SensorNoise | None = None,
    **overrides: Any,
):
    """``structured-vff-fast`` whose thresholds are scaled from the default sensor noise to
    the noise the run or the log states (``sensor_noise``, default the simulator's):
    ``threshold_scale`` = :func:`noise_error_scale`."""
    noise = SensorNoise() if sensor_noise is None else sensor_noise
    reg_kw = {k: v for k, v in overrides.items() if k in _REGRESSION_FIELDS}
    reg = StructuredRegressionSettings(vehicle=vehicle, sample_rate_hz=sample_rate_hz, **reg_kw)
    settings: dict[str, Any] = {
        "sensor_noise": noise,
        "threshold_scale": noise_error_scale(reg, noise),
    }
    settings.update(overrides)
    return structured_vff_fast(vehicle=vehicle, sample_rate_hz=sample_rate_hz, **settings)
