"""Track irregularity against its target spectrum, and the curve geometry by hand."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy import integrate, signal
from scipy.interpolate import CubicSpline

from railsim import track
from railsim.params import CurveSettings, TrackSettings

V = 83.0
# explicit, so the closed forms below do not follow changes of the defaults
TRACK = TrackSettings(
    roughness_m=1e-8, psd_form="standard", min_wavelength_m=3.0, max_wavelength_m=150.0
)
CURVE = CurveSettings(
    radius_m=1500.0, cant_rad=math.radians(7.0), straight_m=400.0, transition_m=600.0
)
RATE = 1000.0  # finite-difference factor sinc²(f h) ≥ 0.9975 over the band
DURATION = 1000.0  # time-bandwidth product ≥ 700 in every ratio bin: ≤ 4 % scatter


def _welch(x: np.ndarray, nperseg: int = 8192) -> tuple[np.ndarray, np.ndarray]:
    return signal.welch(x, fs=RATE, nperseg=nperseg)


@pytest.fixture(scope="module")
def standard() -> track.TrackIrregularity:
    return track.irregularity(TRACK, V, DURATION, RATE, [0.0], np.random.default_rng(1))


def _band_ratios(f, p, target, f_low, f_high, n_bins=6):
    """Mean Welch/target ratio in log-spaced bins well inside the band."""
    edges = np.geomspace(2.0 * f_low, 0.9 * f_high, n_bins + 1)
    ratios = []
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        sel = (f >= a) & (f < b)
        ratios.append(np.mean(p[sel] / target[sel]))
    return np.array(ratios)


def test_target_psd_closed_forms() -> None:
    s = TRACK
    f_low, f_high = track.band_hz(s, V)
    assert (f_low, f_high) == pytest.approx((83.0 / 150.0, 83.0 / 3.0))
    f = np.array([0.0, 0.5 * f_low, f_low, 1.0, 10.0, f_high, 1.01 * f_high])
    expected = (2 * np.pi) ** 2 * 1e-8 * 83.0
    np.testing.assert_allclose(
        track.velocity_psd(s, V, f), [0, 0, expected, expected, expected, expected, 0]
    )
    printed = track.velocity_psd(replace(s, psd_form="printed"), V, f)
    # printed / standard = v / f inside the band
    np.testing.assert_allclose(printed[2:6], expected * V / f[2:6])
    assert printed[0] == printed[1] == printed[-1] == 0.0
    # displacement variance = A v ∫ df / f² = A (max_wavelength − min_wavelength)
    var_y, _ = integrate.quad(lambda x: track.displacement_psd(s, V, x), f_low, f_high)
    assert var_y == pytest.approx(1e-8 * 147.0, rel=1e-9)
    assert track.displacement_psd(s, V, np.array([0.0]))[0] == 0.0


def test_welch_matches_target_in_band_and_zero_outside(standard) -> None:
    s = TRACK
    f_low, f_high = track.band_hz(s, V)
    f, p = _welch(standard.velocity_m_s[0])
    target = track.velocity_psd(s, V, f)
    ratios = _band_ratios(f, p, target, f_low, f_high)
    np.testing.assert_allclose(ratios, 1.0, atol=0.10)
    level = (2 * np.pi) ** 2 * 1e-8 * V
    assert np.max(p[f > 1.2 * f_high]) < 1e-4 * level
    f, p = _welch(standard.velocity_m_s[0], nperseg=65536)
    assert np.max(p[(f > 0) & (f < 0.6 * f_low)]) < 1e-2 * level


def test_printed_form_has_one_over_f_shape() -> None:
    s = replace(TRACK, psd_form="printed")
    f_low, f_high = track.band_hz(s, V)
    irr = track.irregularity(s, V, DURATION, RATE, [0.0], np.random.default_rng(2))
    f, p = _welch(irr.velocity_m_s[0])
    target = track.velocity_psd(s, V, f)
    ratios = _band_ratios(f, p, target, f_low, f_high)
    np.testing.assert_allclose(ratios, 1.0, atol=0.10)
    # the shape alone: log-log slope of the Welch estimate over the band is −1
    sel = (f > 2.0 * f_low) & (f < 0.9 * f_high)
    slope = np.polyfit(np.log(f[sel]), np.log(p[sel]), 1)[0]
    assert slope == pytest.approx(-1.0, abs=0.05)


def test_parseval_variances(standard) -> None:
    s = TRACK
    f_low, f_high = track.band_hz(s, V)
    # ∫ S_v df = (2π)² A v (f_high − f_low)
    var_v = (2 * np.pi) ** 2 * 1e-8 * V * (f_high - f_low)
    assert np.mean(standard.velocity_m_s**2) == pytest.approx(var_v, rel=0.03)
    # displacement: dominated by the few lowest lines, so average over seeds
    runs = [
        track.irregularity(s, V, 60.0, 100.0, [0.0], np.random.default_rng(seed))
        for seed in range(40)
    ]
    var_y = np.mean([np.mean(run.displacement_m**2) for run in runs])
    assert var_y == pytest.approx(1e-8 * 147.0, rel=0.05)


def test_velocity_is_finite_difference_of_displacement(standard) -> None:
    np.testing.assert_array_equal(
        standard.velocity_m_s, np.diff(standard.displacement_m, axis=1) * RATE
    )
    assert standard.displacement_m.shape == (1, round(DURATION * RATE) + 1)
    np.testing.assert_allclose(standard.t_s[[0, -1]], [0.0, DURATION])


def test_rear_is_front_delayed_by_whole_steps() -> None:
    k = 108
    irr = track.irregularity(TRACK, V, 20.0, RATE, [0.0, k / RATE], np.random.default_rng(3))
    front, rear = irr.displacement_m
    np.testing.assert_allclose(rear[k:], front[:-k], rtol=0, atol=1e-12 * np.std(front))
    # the first τ of the rear is track the front saw before t = 0, not a wrap of its own run
    assert np.max(np.abs(rear[:k] - front[-k:])) > 0.1 * np.std(front)


def test_rear_is_front_delayed_by_a_fraction_of_a_step() -> None:
    tau = 2 * 4.5 / V  # 0.1084 s = 108.43 steps
    irr = track.irregularity(TRACK, V, 20.0, RATE, [0.0, tau], np.random.default_rng(4))
    front, rear = irr.displacement_m
    t = irr.t_s
    # the band ends at 27.7 Hz ≪ 500 Hz: a cubic spline of the front samples is accurate
    spline = CubicSpline(t, front)
    inner = t >= tau + 0.1
    err = rear[inner] - spline(t[inner] - tau)
    assert np.max(np.abs(err)) < 1e-5 * np.std(front)
    # a shift by the nearest whole step is far off, so the fraction matters
    k = round(tau * RATE)
    assert np.max(np.abs(rear[k:] - front[:-k])) > 1e-2 * np.std(front)


def test_delay_against_the_spectral_sum() -> None:
    """For a grid whose FFT length is known, rebuild the sum Σ Y_k e^{i2πf_k(t−τ)} directly."""
    s = TRACK
    rate, duration, tau = 100.0, 3.0, 0.0337
    irr = track.irregularity(s, V, duration, rate, [0.0, tau], np.random.default_rng(5))
    # the period is set by the resolution floor: 10 periods of the longest wavelength
    M = 1875  # = 3 · 5⁴, the next fast length after ⌈10 · 100 / 0.5533⌉ = 1808
    assert M >= math.ceil(10 * rate * s.max_wavelength_m / V)
    f = np.arange(M // 2 + 1) * rate / M
    z = np.random.default_rng(5).standard_normal((2, f.size))
    Y = np.sqrt(track.displacement_psd(s, V, f) * M / (4 / rate)) * (z[0] + 1j * z[1])
    t = irr.t_s
    for y_i, delay in zip(irr.displacement_m, (0.0, tau), strict=True):
        # real sum over positive lines: y(t) = (2/M) Re Σ_k Y_k e^{i2π f_k (t − τ)}
        phase = np.exp(2j * np.pi * f[None, :] * (t[:, None] - delay))
        direct = (2.0 / M) * np.real(phase @ Y)
        np.testing.assert_allclose(y_i, direct, rtol=0, atol=1e-10 * np.std(direct))


def test_deterministic_per_seed() -> None:
    s = TRACK
    a = track.irregularity(s, V, 5.0, RATE, [0.0, 0.1], np.random.default_rng(7))
    b = track.irregularity(s, V, 5.0, RATE, [0.0, 0.1], np.random.default_rng(7))
    c = track.irregularity(s, V, 5.0, RATE, [0.0, 0.1], np.random.default_rng(8))
    np.testing.assert_array_equal(a.displacement_m, b.displacement_m)
    np.testing.assert_array_equal(a.velocity_m_s, b.velocity_m_s)
    assert not np.allclose(a.displacement_m, c.displacement_m)


def test_zero_roughness_is_flat() -> None:
    irr = track.irregularity(
        replace(TRACK, roughness_m=0.0), V, 1.0, RATE, [0.0], np.random.default_rng(0)
    )
    assert not np.any(irr.displacement_m) and not np.any(irr.velocity_m_s)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"duration_s": 0.0}, "duration_s"),
        ({"internal_rate_hz": -1.0}, "internal_rate_hz"),
        ({"internal_rate_hz": 50.0}, "twice the top of the band"),
        ({"delays_s": []}, "delays_s"),
        ({"delays_s": [0.0, -0.1]}, "delays_s"),
        ({"speed_m_s": 0.0}, "speed_m_s"),
    ],
)
def test_bad_inputs_raise(kwargs, match) -> None:
    args = {
        "settings": TRACK,
        "speed_m_s": V,
        "duration_s": 1.0,
        "internal_rate_hz": RATE,
        "delays_s": [0.0],
        "rng": np.random.default_rng(0),
    }
    with pytest.raises(ValueError, match=match):
        track.irregularity(**(args | kwargs))


def test_irregularity_record_checks_shapes() -> None:
    with pytest.raises(ValueError, match="velocity_m_s"):
        track.TrackIrregularity(100.0, np.zeros((2, 5)), np.zeros((2, 5)))


def test_curve_profile_by_hand() -> None:
    c = CURVE
    t = np.array([-1.0, 2.0, 400.0 / V, 700.0 / V, 1000.0 / V, 1200.0 / V])
    kappa, cant = track.curve_profile(c, V, t)
    np.testing.assert_allclose(kappa, [0, 0, 0, 0.5 / 1500, 1 / 1500, 1 / 1500], atol=1e-15)
    np.testing.assert_allclose(
        cant, [0, 0, 0, math.radians(3.5), math.radians(7), math.radians(7)], atol=1e-15
    )
    # a quarter of the way along the transition
    kappa_q, cant_q = track.curve_profile(c, V, np.array([550.0 / V]))
    assert kappa_q[0] == pytest.approx(0.25 / 1500)
    assert cant_q[0] == pytest.approx(math.radians(1.75))


def test_curve_delay_shifts_by_v_tau() -> None:
    c = CURVE
    tau = 2 * 4.5 / V
    t = np.linspace(0.0, 20.0, 2001)
    kappa_r, cant_r = track.curve_profile(c, V, t, delay_s=tau)
    kappa_f, cant_f = track.curve_profile(c, V, t - tau)
    np.testing.assert_allclose(kappa_r, kappa_f, rtol=0, atol=1e-15)
    np.testing.assert_allclose(cant_r, cant_f, rtol=0, atol=1e-15)
    # the rear enters the transition at s = straight_m, i.e. at t = 400 / v + τ
    t_enter = t[np.argmax(kappa_r > 0)]
    assert t_enter == pytest.approx(400.0 / V + tau, abs=t[1] - t[0])


def test_curve_without_transition_is_a_step() -> None:
    c = replace(CURVE, transition_m=0.0, straight_m=0.0)
    kappa, cant = track.curve_profile(c, V, np.array([-0.1, 0.0, 1.0]))
    np.testing.assert_allclose(kappa, [0, 1 / 1500, 1 / 1500])
    np.testing.assert_allclose(cant, [0, c.cant_rad, c.cant_rad])


def test_curve_profile_bad_inputs_and_straight() -> None:
    with pytest.raises(ValueError, match="delay_s"):
        track.curve_profile(CURVE, V, np.zeros(3), delay_s=-1.0)
    with pytest.raises(ValueError, match="speed_m_s"):
        track.curve_profile(CURVE, -V, np.zeros(3))
    kappa, cant = track.straight_profile(np.zeros((2, 3)))
    assert kappa.shape == cant.shape == (2, 3) and not kappa.any() and not cant.any()
