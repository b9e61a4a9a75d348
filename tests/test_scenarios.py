"""True-parameter profiles: inside the paper's ranges, steps where announced, drift slow."""

from __future__ import annotations

import numpy as np
import pytest

from railsim import scenarios
from railsim.params import CONICITY_RANGE, F_WHEEL_RANGE_N

DURATIONS = (0.5, 7.3, 60.0, 120.0, 1000.0 / 3.0, 3600.0)


@pytest.mark.parametrize("variation", ["A", "B"])
@pytest.mark.parametrize("duration", DURATIONS)
def test_profiles_stay_in_the_stated_ranges(variation, duration) -> None:
    t = np.linspace(-0.1 * duration, 1.1 * duration, 20001)
    f_wheel, conicity = scenarios.contact_profile(variation, t, duration)
    assert f_wheel.shape == conicity.shape == t.shape
    assert F_WHEEL_RANGE_N[0] <= f_wheel.min() and f_wheel.max() <= F_WHEEL_RANGE_N[1]
    assert CONICITY_RANGE[0] <= conicity.min() and conicity.max() <= CONICITY_RANGE[1]


def test_variation_a_data() -> None:
    taus = [tau for tau, _, _ in scenarios.VARIATION_A_SEGMENTS]
    f = np.array([f for _, f, _ in scenarios.VARIATION_A_SEGMENTS])
    lam = np.array([lam for _, _, lam in scenarios.VARIATION_A_SEGMENTS])
    assert taus[0] == 0.0 and np.all(np.diff(taus) > 0) and taus[-1] < 1.0
    # both parameters step at every boundary, in both directions, and reach both range ends
    assert np.all(np.diff(f) != 0) and np.all(np.diff(lam) != 0)
    assert {np.sign(d) for d in np.diff(f)} == {np.sign(d) for d in np.diff(lam)} == {-1, 1}
    assert (f.min(), f.max()) == F_WHEEL_RANGE_N
    assert (lam.min(), lam.max()) == CONICITY_RANGE


@pytest.mark.parametrize("duration", DURATIONS)
def test_variation_a_steps_exactly_at_step_times(duration) -> None:
    steps = scenarios.step_times("A", duration)
    np.testing.assert_allclose(steps, np.array([0.25, 0.5, 0.75]) * duration)
    expected = scenarios.VARIATION_A_SEGMENTS
    for k, t_step in enumerate(steps):
        before = np.nextafter(t_step, -np.inf)
        f, lam = scenarios.contact_profile("A", np.array([before, t_step]), duration)
        assert (f[0], lam[0]) == expected[k][1:]
        assert (f[1], lam[1]) == expected[k + 1][1:]
    # constant in between: on a fine grid the profile changes only at the steps
    t = np.linspace(0.0, duration, 10001)
    f, lam = scenarios.contact_profile("A", t, duration)
    changes = np.flatnonzero((np.diff(f) != 0) | (np.diff(lam) != 0))
    assert len(changes) == len(steps)
    assert np.all((t[changes] < steps) & (steps <= t[changes + 1]))


@pytest.mark.parametrize("duration", DURATIONS)
def test_variation_b_is_continuous_and_slow(duration) -> None:
    assert scenarios.step_times("B", duration).size == 0
    t = np.linspace(0.0, duration, 100001)
    f, lam = scenarios.contact_profile("B", t, duration)
    # largest increment on a 1e-5 grid: a smooth profile gives ~ max slope · 1e-5 · range
    assert np.max(np.abs(np.diff(f))) < 1e-4 * (F_WHEEL_RANGE_N[1] - F_WHEEL_RANGE_N[0])
    assert np.max(np.abs(np.diff(lam))) < 1e-4 * (CONICITY_RANGE[1] - CONICITY_RANGE[0])
    # slow: over the run the rates match the closed forms 2π a / T and π Δλ / (2T)
    dt = t[1] - t[0]
    assert np.max(np.abs(np.diff(f))) / dt == pytest.approx(2 * np.pi * 2.0e6 / duration, rel=1e-3)
    assert np.max(np.abs(np.diff(lam))) / dt == pytest.approx(np.pi * 0.30 / 2 / duration, rel=1e-3)
    # and it spans a good part of both ranges
    assert np.ptp(f) > 0.7 * (F_WHEEL_RANGE_N[1] - F_WHEEL_RANGE_N[0])
    assert np.ptp(lam) > 0.6 * (CONICITY_RANGE[1] - CONICITY_RANGE[0])


@pytest.mark.parametrize("variation", ["A", "B"])
@pytest.mark.parametrize("duration", DURATIONS)
def test_segments_cover_the_run(variation, duration) -> None:
    segs = scenarios.segments(variation, duration)
    assert segs[0][0] == 0.0 and segs[-1][1] == duration
    assert all(a < b for a, b in segs)
    assert all(segs[k][1] == segs[k + 1][0] for k in range(len(segs) - 1))
    assert len(segs) == (4 if variation == "A" else 1)
    if variation == "A":
        # the true parameters are constant on each segment
        for a, b in segs:
            f, lam = scenarios.contact_profile(
                "A", np.linspace(a, np.nextafter(b, a), 50), duration
            )
            assert np.ptp(f) == 0 and np.ptp(lam) == 0


@pytest.mark.parametrize("fn", [scenarios.step_times, scenarios.segments])
def test_bad_variation_raises(fn) -> None:
    with pytest.raises(ValueError, match=r"unknown variation 'C'; valid: 'A', 'B'"):
        fn("C", 10.0)


def test_bad_inputs_to_contact_profile_raise() -> None:
    with pytest.raises(ValueError, match="'a'"):
        scenarios.contact_profile("a", np.zeros(3), 10.0)
    for variation in ("A", "B"):
        with pytest.raises(ValueError, match="duration_s"):
            scenarios.contact_profile(variation, np.zeros(3), 0.0)
