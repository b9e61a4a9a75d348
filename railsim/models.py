"""Linear models of the wheelset (Model 1, Eq. 1) and of the two-axle vehicle (Model 2, Eq. 2).

Both are built from the known :class:`~railsim.params.VehicleParams` and the contact
parameters (f11, f22, λ) of each wheelset, with the corrections of ``docs/assumptions.md``
(``+2 f22 ψ`` in the lateral equations, the semi-wheelbase ``l_B`` where ``I_B`` was printed,
the rear wheelset acting at ``−l_B``).

State vectors
-------------
Model 1: ``x = [ẏ, y − y_t, ψ̇, ψ, y_t]``.
Model 2: ``x = [x_F, x_R, x_B, y_tF, y_tR]`` with ``x_F = [ẏ_F, y_F − y_tF, ψ̇_F, ψ_F]``,
``x_R`` likewise and ``x_B = [ẏ_B, y_B − (y_tF + y_tR)/2, ψ̇_B, ψ_B]``.

Inputs
------
``u``: yaw torque on each wheelset (N m). ``w``: lateral track *velocity* ẏ_t at each wheelset
(m/s); the track displacement y_t is a state, the integral of w. Model 2 also has the curve
inputs ``d = [1/R_F, 1/R_R, θ_cF, θ_cR]`` (1/m, rad) at each wheelset.

Names
-----
:data:`MODEL1_STATES`, :data:`MODEL2_STATES` name the states in the order above
(``yaw_rate`` is ψ̇, ``track`` is y_t; Model 2 prefixes ``front_``, ``rear_``, ``body_``), and
:data:`MODEL1_INPUTS`, :data:`MODEL2_INPUTS` the inputs ``[u, w, d]``. The python-control
system of :meth:`LinearModel.statespace` carries them as its state, output and input names.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from railsim.params import ContactParams, VehicleParams

if TYPE_CHECKING:
    import control

#: Indices of the stabilisable states (everything but the track integrators).
MODEL1_STABILISABLE = (0, 1, 2, 3)
MODEL2_STABILISABLE = tuple(range(12))
#: Per-wheelset offset of [ẏ, y − y_t, ψ̇, ψ] in each model's state vector.
WHEELSET_OFFSET = {"front": 0, "rear": 4}
BODY_OFFSET = 8

MODEL1_STATES = ("lateral_velocity", "lateral_displacement", "yaw_rate", "yaw_angle", "track")
MODEL2_STATES = tuple(
    f"{ws}_{name}"
    for ws in ("front", "rear", "body")
    for name in ("lateral_velocity", "lateral_displacement", "yaw_rate", "yaw_angle")
) + ("front_track", "rear_track")
MODEL1_INPUTS = ("torque", "track_velocity")
MODEL2_INPUTS = (
    "front_torque",
    "rear_torque",
    "front_track_velocity",
    "rear_track_velocity",
    "front_curvature",
    "rear_curvature",
    "front_cant",
    "rear_cant",
)


@dataclass(frozen=True)
class LinearModel:
    """Continuous-time ``ẋ = A x + B_u u + B_w w + B_d d``.

    Attributes
    ----------
    A : (n, n)
    B_u : (n, n_u), torque inputs in N m.
    B_w : (n, n_w), track lateral velocity inputs in m/s.
    B_d : (n, n_d), curve inputs (curvature 1/m and cant rad per wheelset); n_d = 0 for Model 1.
    stabilisable : indices of the states the LQR designs on.
    state_names : one name per state.
    input_names : one name per input of ``[u, w, d]`` (the columns of :attr:`B`).
    """

    A: np.ndarray
    B_u: np.ndarray
    B_w: np.ndarray
    B_d: np.ndarray
    stabilisable: tuple[int, ...]
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]

    @property
    def n_states(self) -> int:
        return self.A.shape[0]

    @property
    def B(self) -> np.ndarray:
        """All inputs side by side, ``[B_u, B_w, B_d]``."""
        return np.hstack([self.B_u, self.B_w, self.B_d])

    def statespace(self) -> control.StateSpace:
        """A python-control system ``ẋ = A x + B [u, w, d]``, ``y = x``.

        Its inputs are named :attr:`input_names`, its states and outputs (every state)
        :attr:`state_names`, so ``sys["yaw_rate", "torque"]`` is ψ̇/u of Model 1.
        """
        import control  # imports matplotlib and scipy.signal: ~1 s, only when asked for

        n = self.n_states
        return control.ss(
            self.A,
            self.B,
            np.eye(n),
            np.zeros((n, len(self.input_names))),
            inputs=list(self.input_names),
            outputs=list(self.state_names),
            states=list(self.state_names),
        )

    def reduced(self) -> tuple[np.ndarray, np.ndarray]:
        """``(A, B_u)`` restricted to the stabilisable states (what the LQR sees)."""
        idx = np.asarray(self.stabilisable)
        return self.A[np.ix_(idx, idx)], self.B_u[idx, :]


def _wheelset_coefficients(vehicle: VehicleParams, contact: ContactParams) -> dict[str, float]:
    ws, v = vehicle.wheelset, vehicle.speed_m_s
    return {
        # lateral damping of the wheelset: creep 2 f22 / v plus the suspension C_l
        "c_y": 2.0 * contact.f22_N / v + vehicle.suspension.lateral_damping_N_s_m,
        # gravitational-stiffness-free creep couplings of Eq. 1
        "k_psi": 2.0 * contact.f22_N,  # lateral force per unit yaw angle
        "k_lam": 2.0 * contact.f11_N * ws.half_gauge_m * contact.conicity / ws.rolling_radius_m,
        "c_psi": 2.0 * contact.f11_N * ws.half_gauge_m**2 / v,  # yaw creep damping
        "m_curve": 2.0 * contact.f11_N * ws.half_gauge_m**2,  # yaw moment per unit curvature
    }


def model1(vehicle: VehicleParams, contact: ContactParams) -> LinearModel:
    """Model 1: one wheelset on lateral springs and dampers to ground (Eq. 1, corrected).

    Notes
    -----
    Eq. 1a: ``m ÿ = −(2 f22 / v + C_l) ẏ − K_l y + 2 f22 ψ``.
    Eq. 1b: ``I ψ̈ = −(2 f11 l λ / r0)(y − y_t) − (2 f11 l² / v) ψ̇ + u``.
    """
    m, inertia = vehicle.wheelset.mass_kg, vehicle.wheelset.yaw_inertia_kg_m2
    k_l = vehicle.suspension.lateral_stiffness_N_m
    c = _wheelset_coefficients(vehicle, contact)
    A = np.zeros((5, 5))
    # Eq. 1a, with y = (y − y_t) + y_t
    A[0, 0] = -c["c_y"] / m
    A[0, 1] = -k_l / m
    A[0, 4] = -k_l / m
    A[0, 3] = c["k_psi"] / m
    # d(y − y_t)/dt = ẏ − w
    A[1, 0] = 1.0
    # Eq. 1b
    A[2, 1] = -c["k_lam"] / inertia
    A[2, 2] = -c["c_psi"] / inertia
    A[3, 2] = 1.0
    B_u = np.zeros((5, 1))
    B_u[2, 0] = 1.0 / inertia
    B_w = np.zeros((5, 1))
    B_w[1, 0] = -1.0
    B_w[4, 0] = 1.0
    return LinearModel(
        A, B_u, B_w, np.zeros((5, 0)), MODEL1_STABILISABLE, MODEL1_STATES, MODEL1_INPUTS
    )


def model2(vehicle: VehicleParams, front: ContactParams, rear: ContactParams) -> LinearModel:
    """Model 2: two wheelsets on lateral springs and dampers to a rigid body (Eq. 2, corrected).

    Notes
    -----
    Front wheelset at +l_B, rear at −l_B (sign ``s = ±1``), for each wheelset j:

    ``m ÿ_j = −(2 f22/v + C_l) ẏ_j − K_l y_j + 2 f22 ψ_j + C_l (ẏ_B + s l_B ψ̇_B)
    + K_l (y_B + s l_B ψ_B) + (m v² + s 2 f22 l_B)/R_j − m g θ_cj``   (2a, 2c)

    ``I ψ̈_j = −(2 f11 l λ/r0)(y_j − y_tj) − (2 f11 l²/v) ψ̇_j + u_j + 2 f11 l²/R_j``   (2b, 2d)

    ``m_B ÿ_B = Σ_j [C_l ẏ_j + K_l y_j] − 2 C_l ẏ_B − 2 K_l y_B + (m_B v²/2) Σ_j 1/R_j
    − (m_B g/2) Σ_j θ_cj``   (2e)

    ``I_B ψ̈_B = l_B (C_l ẏ_F + K_l y_F) − l_B (C_l ẏ_R + K_l y_R) − 2 l_B² (C_l ψ̇_B + K_l ψ_B)
    − u_F − u_R``   (2f)

    The sign of ``2 f22 l_B / R`` is + at the front and − at the rear: the printed equations
    carry + on both, which breaks the fore-aft symmetry Model 2 must have (an assumption,
    listed in ``docs/assumptions.md``).
    """
    ws, body = vehicle.wheelset, vehicle.body
    m, inertia = ws.mass_kg, ws.yaw_inertia_kg_m2
    k_l, c_l = vehicle.suspension.lateral_stiffness_N_m, vehicle.suspension.lateral_damping_N_s_m
    l_b, v, g = body.semi_wheelbase_m, vehicle.speed_m_s, vehicle.gravity_m_s2
    A = np.zeros((14, 14))
    B_u = np.zeros((14, 2))
    B_w = np.zeros((14, 2))
    B_d = np.zeros((14, 4))
    # absolute lateral displacements in terms of the state:
    #   y_j = x[o+1] + y_tj,  y_B = x[9] + (y_tF + y_tR)/2
    track = {"front": 12, "rear": 13}
    yb_row = np.zeros(14)
    yb_row[9] = 1.0
    yb_row[12] = yb_row[13] = 0.5
    for j, (name, contact) in enumerate((("front", front), ("rear", rear))):
        o, s = WHEELSET_OFFSET[name], (1.0 if name == "front" else -1.0)
        c = _wheelset_coefficients(vehicle, contact)
        y_row = np.zeros(14)
        y_row[o + 1] = 1.0
        y_row[track[name]] = 1.0
        # Eq. 2a / 2c
        A[o, :] += (-k_l * y_row + k_l * yb_row) / m
        A[o, o] += -c["c_y"] / m
        A[o, o + 3] += c["k_psi"] / m
        A[o, BODY_OFFSET] += c_l / m
        A[o, BODY_OFFSET + 2] += s * c_l * l_b / m
        A[o, BODY_OFFSET + 3] += s * k_l * l_b / m
        B_d[o, j] = (m * v**2 + s * 2.0 * contact.f22_N * l_b) / m
        B_d[o, 2 + j] = -g
        # d(y_j − y_tj)/dt = ẏ_j − w_j
        A[o + 1, o] = 1.0
        B_w[o + 1, j] = -1.0
        # Eq. 2b / 2d
        A[o + 2, o + 1] = -c["k_lam"] / inertia
        A[o + 2, o + 2] = -c["c_psi"] / inertia
        B_u[o + 2, j] = 1.0 / inertia
        B_d[o + 2, j] = c["m_curve"] / inertia
        A[o + 3, o + 2] = 1.0
        # Eq. 2e: the wheelset's pull on the body
        A[BODY_OFFSET, :] += k_l * y_row / body.mass_kg
        A[BODY_OFFSET, o] += c_l / body.mass_kg
        B_d[BODY_OFFSET, j] = v**2 / 2.0
        B_d[BODY_OFFSET, 2 + j] = -g / 2.0
        # Eq. 2f
        A[BODY_OFFSET + 2, :] += s * l_b * k_l * y_row / body.yaw_inertia_kg_m2
        A[BODY_OFFSET + 2, o] += s * l_b * c_l / body.yaw_inertia_kg_m2
        B_u[BODY_OFFSET + 2, j] = -1.0 / body.yaw_inertia_kg_m2
        # track integrators
        B_w[track[name], j] = 1.0
    # Eq. 2e, body terms
    A[BODY_OFFSET, :] += -2.0 * k_l * yb_row / body.mass_kg
    A[BODY_OFFSET, BODY_OFFSET] += -2.0 * c_l / body.mass_kg
    # d(y_B − (y_tF + y_tR)/2)/dt = ẏ_B − (w_F + w_R)/2
    A[BODY_OFFSET + 1, BODY_OFFSET] = 1.0
    B_w[BODY_OFFSET + 1, :] = -0.5
    # Eq. 2f, body terms
    A[BODY_OFFSET + 2, BODY_OFFSET + 2] = -2.0 * l_b**2 * c_l / body.yaw_inertia_kg_m2
    A[BODY_OFFSET + 2, BODY_OFFSET + 3] = -2.0 * l_b**2 * k_l / body.yaw_inertia_kg_m2
    A[BODY_OFFSET + 3, BODY_OFFSET + 2] = 1.0
    return LinearModel(A, B_u, B_w, B_d, MODEL2_STABILISABLE, MODEL2_STATES, MODEL2_INPUTS)


def build_model(
    model: int, vehicle: VehicleParams, contacts: tuple[ContactParams, ...]
) -> LinearModel:
    """Model 1 from one :class:`ContactParams`, Model 2 from (front, rear)."""
    if model == 1:
        (contact,) = contacts
        return model1(vehicle, contact)
    if model == 2:
        front, rear = contacts
        return model2(vehicle, front, rear)
    raise ValueError(f"model must be 1 or 2, got {model!r}")


def yaw_rate_transfer_coefficients(
    vehicle: VehicleParams, contact: ContactParams
) -> dict[str, float]:
    """Closed-form coefficients of Eq. 9 (with correction 1): ψ̇/u of Model 1.

    ``G1(s) = (b4 s⁴ + b3 s³ + b2 s²) / (s⁵ + a4 s⁴ + a3 s³ + a2 s² + a1 s + a0)``.
    """
    ws, v = vehicle.wheelset, vehicle.speed_m_s
    m, inertia, l, r0 = ws.mass_kg, ws.yaw_inertia_kg_m2, ws.half_gauge_m, ws.rolling_radius_m
    k_l, c_l = vehicle.suspension.lateral_stiffness_N_m, vehicle.suspension.lateral_damping_N_s_m
    f11, f22, lam = contact.f11_N, contact.f22_N, contact.conicity
    lat = 2.0 * f22 / (m * v) + c_l / m
    yaw = 2.0 * f11 * l**2 / (inertia * v)
    return {
        "a4": lat + yaw,
        "a3": k_l / m + lat * yaw,
        "a2": (k_l / m) * yaw,
        "a1": (2.0 * f11 * l * lam / (inertia * r0)) * (2.0 * f22 / m),
        "a0": 0.0,
        "b4": 1.0 / inertia,
        "b3": lat / inertia,
        "b2": (k_l / m) / inertia,
    }
