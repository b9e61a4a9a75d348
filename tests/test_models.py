"""Model 1 and Model 2 against closed forms and against each other."""

import dataclasses

import numpy as np
import pytest
import scipy.signal

from railsim.models import model1, model2, yaw_rate_transfer_coefficients
from railsim.params import (
    BodyParams,
    ContactParams,
    SuspensionParams,
    VehicleParams,
    WheelsetParams,
)

GRID = [ContactParams.wheel(f, lam) for f in (5e6, 7.5e6, 10e6) for lam in (0.05, 0.2, 0.5)]
VEHICLE = VehicleParams()


@pytest.mark.parametrize("contact", GRID)
def test_ss2tf_equals_closed_form_eq9(contact):
    sys = model1(VEHICLE, contact).statespace()[2, 0]  # yaw rate / torque
    # scipy's ss2tf (through eigenvalues; python-control's ss2tf with slycot installed would
    # return a minimal realisation without the pole at s = 0)
    num, den = scipy.signal.ss2tf(sys.A, sys.B, sys.C, sys.D)
    num = np.trim_zeros(np.atleast_1d(np.squeeze(num)), "f")
    den = np.atleast_1d(np.squeeze(den))
    num, den = num / den[0], den / den[0]
    c = yaw_rate_transfer_coefficients(VEHICLE, contact)
    expected_den = np.array([1.0, c["a4"], c["a3"], c["a2"], c["a1"], c["a0"]])
    expected_num = np.array([c["b4"], c["b3"], c["b2"], 0.0, 0.0])
    # ss2tf returns the 5th-order form with the extra pole/zero at s = 0
    num = np.concatenate([np.zeros(5 - len(num)), num])
    np.testing.assert_allclose(den, expected_den, rtol=1e-7, atol=1e-9 * np.abs(expected_den).max())
    # ss2tf works through eigenvalues: its coefficients carry ~1e-7 relative rounding, and the
    # zero coefficients come back as noise of that order
    np.testing.assert_allclose(num, expected_num, rtol=1e-6, atol=1e-5 * np.abs(expected_num).max())


def test_a1_uses_rolling_radius_not_speed():
    """Correction 1: a1 = (2 f11 l λ / (I r0)) (2 f22 / m), not ... / (I v)."""
    c = ContactParams.wheel(7e6, 0.3)
    fast = dataclasses.replace(VEHICLE, speed_m_s=120.0)
    assert yaw_rate_transfer_coefficients(VEHICLE, c)["a1"] == pytest.approx(
        yaw_rate_transfer_coefficients(fast, c)["a1"]
    )
    ws = VEHICLE.wheelset
    expected = (
        2
        * 7e6
        * ws.half_gauge_m
        * 0.3
        / (ws.yaw_inertia_kg_m2 * ws.rolling_radius_m)
        * (2 * 7e6 / ws.mass_kg)
    )
    assert yaw_rate_transfer_coefficients(VEHICLE, c)["a1"] == pytest.approx(expected)


@pytest.mark.parametrize("lam", [0.05, 0.2, 0.5])
def test_klingel_kinematic_frequency(lam):
    """Massless, unsuspended wheelset: the kinematic oscillation ω = v sqrt(λ / (r0 l))."""
    tiny = VehicleParams(
        wheelset=WheelsetParams(mass_kg=1e-3, yaw_inertia_kg_m2=1e-3),
        suspension=SuspensionParams(lateral_stiffness_N_m=1e-9, lateral_damping_N_s_m=0.0),
    )
    A = model1(tiny, ContactParams.wheel(7.5e6, lam)).A[:4, :4]
    eig = np.linalg.eigvals(A)
    slow = eig[np.argsort(np.abs(eig))][:2]
    ws, v = tiny.wheelset, tiny.speed_m_s
    wavelength = 2 * np.pi * np.sqrt(ws.rolling_radius_m * ws.half_gauge_m / lam)
    f_klingel = v / wavelength
    assert np.max(np.abs(slow.imag)) / (2 * np.pi) == pytest.approx(f_klingel, rel=1e-3)
    if lam == 0.2:  # worked by hand: 2π √(0.45 · 0.7 / 0.2), 83 m/s over it
        assert wavelength == pytest.approx(7.885, abs=1e-3)
        assert f_klingel == pytest.approx(10.5, abs=0.05)


def test_inertia_lowers_the_kinematic_frequency():
    c = ContactParams.wheel(7.5e6, 0.2)
    eig = np.linalg.eigvals(model1(VEHICLE, c).A[:4, :4])
    hunting = eig[eig.real > 0]
    ws = VEHICLE.wheelset
    f_klingel = VEHICLE.speed_m_s / (
        2 * np.pi * np.sqrt(ws.rolling_radius_m * ws.half_gauge_m / 0.2)
    )
    assert len(hunting) == 2
    assert np.abs(hunting[0].imag) / (2 * np.pi) < f_klingel


@pytest.mark.parametrize("speed", [0.5, 5.0, 20.0, 83.0, 150.0])
@pytest.mark.parametrize("contact", GRID[::2])
def test_unconstrained_wheelset_is_unstable_at_any_speed(speed, contact):
    """No suspension at all: the kinematic (hunting) mode grows at every speed above zero."""
    free = VehicleParams(
        suspension=SuspensionParams(lateral_stiffness_N_m=1e-12, lateral_damping_N_s_m=0.0),
        speed_m_s=speed,
    )
    eig = np.linalg.eigvals(model1(free, contact).A[:4, :4])
    assert eig.real.max() > 0


@pytest.mark.parametrize("contact", GRID)
def test_lateral_springs_alone_do_not_stabilise_at_83_m_s(contact):
    eig = np.linalg.eigvals(model1(VEHICLE, contact).A[:4, :4])
    assert eig.real.max() > 0


@pytest.mark.parametrize("contact", GRID[::3])
def test_model2_with_decoupled_body_behaves_like_model1(contact):
    """Body of huge mass and inertia = ground: each wheelset's ψ̇/u is Model 1's."""
    heavy = dataclasses.replace(VEHICLE, body=BodyParams(mass_kg=1e15, yaw_inertia_kg_m2=1e15))
    m1 = model1(heavy, contact).statespace()
    m2 = model2(heavy, contact, contact).statespace()
    w = 2 * np.pi * np.logspace(-1, 2, 30)
    g1 = m1[2, 0](1j * w)
    for out, inp in ((2, 0), (6, 1)):  # front ψ̇/u_F, rear ψ̇/u_R
        g2 = m2[out, inp](1j * w)
        np.testing.assert_allclose(g2, g1, rtol=1e-6)
    # and the torque on one wheelset does not reach the other
    assert np.max(np.abs(m2[6, 0](1j * w))) < 1e-9 * np.max(np.abs(g1))


def test_model2_fore_aft_symmetry():
    """Swapping front and rear (and l_B → −l_B) maps Model 2 onto itself."""
    c = ContactParams.wheel(6e6, 0.3)
    m = model2(VEHICLE, c, c)
    # permutation: front <-> rear; body lateral kept, body yaw sign flipped
    P = np.zeros((14, 14))
    for i in range(4):
        P[i, 4 + i] = P[4 + i, i] = 1.0
    P[8, 8] = P[9, 9] = 1.0
    P[10, 10] = P[11, 11] = -1.0
    P[12, 13] = P[13, 12] = 1.0
    np.testing.assert_allclose(P @ m.A @ P.T, m.A, atol=1e-9)


def test_model2_body_modes_are_slow():
    """The paper's decoupling argument: body modes well below the wheelset kinematic modes."""
    c = ContactParams.wheel(7.5e6, 0.2)
    eig = np.linalg.eigvals(model2(VEHICLE, c, c).A)
    slow = eig[(np.abs(eig) > 1e-9) & (np.abs(eig) < 20)]
    assert len(slow) == 4
    assert np.abs(slow).max() / (2 * np.pi) < 1.0
