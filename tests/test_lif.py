"""LIF operators (Eq. 7) against exact multiple window integrals."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest

from estimators.lif import (
    LifBank,
    euler_frobenius,
    lif_bank_taps,
    lif_filter,
    lif_step,
    lif_taps,
    lif_taps_zoh,
)

N_ORDER, LF = 5, 3


def test_euler_frobenius_are_the_eulerian_numbers():
    expected = {
        0: [1],
        1: [1],
        2: [1, 1],
        3: [1, 4, 1],
        4: [1, 11, 11, 1],
        5: [1, 26, 66, 26, 1],
        6: [1, 57, 302, 302, 57, 1],
    }
    for m, coefficients in expected.items():
        np.testing.assert_array_equal(euler_frobenius(m), coefficients)
    for m in range(1, 9):  # they add up to m!
        assert euler_frobenius(m).sum() == math.factorial(m)


@pytest.mark.parametrize(("lf", "p"), [(1, 6), (3, 16), (6, 31)])
def test_tap_count_is_the_papers_p(lf, p):
    for i in range(N_ORDER + 1):
        assert len(lif_taps(i, N_ORDER, lf, 1 / 300)) == p
        zoh = lif_taps_zoh(i, N_ORDER, lf, 1 / 300)
        # same array length; the held operators read x(k-1) ... x(k - n lf) only
        assert len(zoh) == p
        if i < N_ORDER:
            assert zoh[0] == 0.0 and zoh[-1] != 0.0
    assert lif_bank_taps(N_ORDER, lf, 1 / 300).shape == (N_ORDER + 1, p)


def test_trapezoidal_rule_and_window_difference():
    T = 0.01
    # J_4^5 with lf = 1: one trapezoidal window times (1 - q^-1)^4
    expected = np.convolve([T / 2, T / 2], [1, -4, 6, -4, 1])
    np.testing.assert_allclose(lif_taps(4, 5, 1, T), expected)
    binomial = [1, 0, 0, -5, 0, 0, 10, 0, 0, -10, 0, 0, 5, 0, 0, -1]  # (1 - q^-3)^5
    np.testing.assert_array_equal(lif_taps(5, 5, 3, T), binomial)


def _poly_window_integral(coefficients, i, n, lf, T, t):
    """Exact Γⁿ x⁽ⁱ⁾(t) = (1 − q^(−l_f))ⁱ Γ^(n−i) x for a polynomial x (float arithmetic)."""
    P = np.polynomial.Polynomial
    x = P(coefficients)
    window = lf * T
    for _ in range(n - i):
        antiderivative = x.integ()
        x = antiderivative - antiderivative(P([-window, 1]))
    return sum(math.comb(i, r) * (-1) ** r * x(t - r * window) for r in range(i + 1))


@pytest.mark.parametrize(("a", "b"), [(1, 1), (2, 1), (3, 2)])
def test_smooth_operator_is_exact_on_polynomials_up_to_its_order(a, b):
    """J_i^n x = N_a N_b Γⁿ x⁽ⁱ⁾ for deg x <= a + i, not above.

    The (1 − q^(−l_f))ⁱ part is an exact difference, so the spline of order a sees a polynomial
    of degree deg − i. Even orders are one degree better (superconvergence at the knots, also
    seen as the 4th-order slope of a = 2 on sinusoids).
    """
    T = 0.5  # a coarse grid, so that the error of degree a + i + 1 stands out of rounding
    k = np.arange(60)
    t = k * T
    rng = np.random.default_rng(a)
    normaliser = np.convolve(euler_frobenius(a), euler_frobenius(b))
    for i in range(N_ORDER):
        taps = lif_taps(i, N_ORDER, LF, T, a=a, b=b)
        exact_up_to = a + i + (1 if a % 2 == 0 else 0)
        for degree in range(exact_up_to + 2):
            c = rng.standard_normal(degree + 1)
            x = np.polynomial.Polynomial(c)(t)
            out, _ = lif_filter(x, taps[None, :])
            exact = _poly_window_integral(c, i, N_ORDER, LF, T, t)
            exact = np.convolve(exact, normaliser)[: t.size]
            valid = slice(len(taps) + len(normaliser), None)
            # rounding scale: the sum of |terms| of the FIR sum
            scale = np.convolve(np.abs(x), np.abs(taps))[: t.size][valid].max()
            error = np.abs(out[valid, 0] - exact[valid]).max() / scale
            if degree <= exact_up_to:
                assert error < 1e-14, (i, degree, error)
            else:  # far above rounding
                assert error > 1e-12, (i, degree, error)


@pytest.mark.parametrize(("a", "slope"), [(0, 1.0), (1, 2.0), (2, 4.0), (3, 4.0)])
def test_smooth_operator_converges_on_sinusoids(a, slope):
    """Relative error on a 10 Hz sinusoid against the exact Γⁿ x⁽ⁱ⁾: measured log-log slope."""
    omega, phase = 2 * np.pi * 10.0, 0.3
    periods = np.array([1 / 100, 1 / 200, 1 / 400, 1 / 800, 1 / 1600])
    normaliser = euler_frobenius(a)
    errors = np.empty((periods.size, N_ORDER))
    for row, T in enumerate(periods):
        t = np.arange(int(1.0 / T)) * T
        x = np.sin(omega * t + phase)
        for i in range(N_ORDER):
            out, _ = lif_filter(x, lif_taps(i, N_ORDER, LF, T, a=a, b=1)[None, :])
            # Γⁿ x⁽ⁱ⁾ of e^(jωt) is (jω)^(i−n) (1 − e^(−jω l_f T))ⁿ e^(jωt)
            gain = (1j * omega) ** (i - N_ORDER) * (1 - np.exp(-1j * omega * LF * T)) ** N_ORDER
            exact = np.imag(gain * np.exp(1j * (omega * t + phase)))
            exact = np.convolve(exact, normaliser)[: t.size]
            tail = slice(t.size // 2, None)
            errors[row, i] = np.abs(out[tail, 0] - exact[tail]).max() / np.abs(exact[tail]).max()
    measured = np.polyfit(np.log(periods), np.log(errors), 1)[0]
    np.testing.assert_allclose(measured, slope, atol=0.1)
    if a == 1:  # the paper's operator at fs = 300 Hz is within 1 % on a 10 Hz signal
        T = 1 / 300
        t = np.arange(600) * T
        x = np.sin(omega * t)
        out, _ = lif_filter(x, lif_taps(0, N_ORDER, LF, T)[None, :])
        gain = (1j * omega) ** (-N_ORDER) * (1 - np.exp(-1j * omega * LF * T)) ** N_ORDER
        exact = np.imag(gain * np.exp(1j * omega * t))
        assert np.abs(out[300:, 0] - exact[300:]).max() / np.abs(exact).max() < 0.01


def _held_window_integrals(values, i, n, lf, T, m):
    """Exact Γⁿ x⁽ⁱ⁾(mT) of x held at values[j] over [jT, (j+1)T), in rational arithmetic.

    p^(−k) x(t) = Σ_j x_j [(t − jT)₊^k − (t − (j+1)T)₊^k] / k!, then (1 − q^(−l_f))ⁿ.
    """
    k = n - i

    def integral(t):
        if k == 0:
            j = math.floor(t / T)
            return values[j] if 0 <= j < len(values) else Fraction(0)

        def power(s):
            return s**k if s > 0 else Fraction(0)

        total = sum(x * (power(t - j * T) - power(t - (j + 1) * T)) for j, x in enumerate(values))
        return total / math.factorial(k)

    t = m * T
    return sum(math.comb(n, r) * (-1) ** r * integral(t - r * lf * T) for r in range(n + 1))


def test_zoh_operator_is_exact_on_held_sequences_and_smooth_one_is_far_off():
    rng = np.random.default_rng(7)
    T = Fraction(1, 300)
    ints = rng.integers(-50, 51, size=70)
    values = [Fraction(int(v)) for v in ints]
    x = ints.astype(float)
    m = np.arange(len(values))
    tail = slice(N_ORDER * LF + 2, None)
    smooth_errors = {}
    for i in range(N_ORDER + 1):
        exact = np.array([float(_held_window_integrals(values, i, N_ORDER, LF, T, j)) for j in m])
        out, _ = lif_filter(x, lif_taps_zoh(i, N_ORDER, LF, float(T))[None, :])
        np.testing.assert_allclose(out[:, 0], exact, rtol=1e-12, atol=1e-12 * np.abs(exact).max())
        for a in (0, 1):
            smooth, _ = lif_filter(x, lif_taps(i, N_ORDER, LF, float(T), a=a)[None, :])
            smooth_errors[a, i] = np.linalg.norm(smooth[tail, 0] - exact[tail]) / np.linalg.norm(
                exact[tail]
            )
    # the regressors of the torque (J_4, J_3, J_2): the spline formula is 30-110 % off
    for i in (4, 3, 2):
        assert smooth_errors[0, i] > 0.5, smooth_errors
        assert smooth_errors[1, i] > 0.25, smooth_errors
    # J_n^n is the same point evaluation for both
    assert smooth_errors[0, N_ORDER] == 0.0


def test_streaming_equals_batch_for_random_chunkings():
    rng = np.random.default_rng(3)
    bank = LifBank.smooth(N_ORDER, LF, 1 / 300)
    held = LifBank.held(N_ORDER, LF, 1 / 300)
    x = rng.standard_normal(500)
    for b in (bank, held):
        full, final = b.filter(x)
        assert full.shape == (500, N_ORDER + 1)
        # one sample at a time
        state = b.initial_state()
        rows = []
        for value in x:
            state, out = lif_step(state, value, b.taps)
            rows.append(out)
        np.testing.assert_allclose(np.array(rows), full, rtol=1e-13, atol=1e-15)
        np.testing.assert_array_equal(state, final)
        # random chunks, streaming the state between them
        for _ in range(5):
            cuts = np.sort(rng.choice(np.arange(1, 500), size=rng.integers(1, 30), replace=False))
            state, parts = None, []
            for chunk in np.split(x, cuts):
                out, state = b.filter(chunk, state)
                parts.append(out)
            np.testing.assert_allclose(np.vstack(parts), full, rtol=1e-13, atol=1e-15)
            np.testing.assert_array_equal(state, final)


def test_step_does_not_modify_its_input_state():
    bank = LifBank.smooth(N_ORDER, LF, 1 / 300)
    state = bank.initial_state()
    new_state, _ = bank.step(state, 1.0)
    assert np.all(state == 0.0) and new_state[0] == 1.0


@pytest.mark.parametrize(
    ("call", "fragment"),
    [
        (lambda: lif_taps(6, 5, 3, 0.01), "i must be in 0..n=5, got 6"),
        (lambda: lif_taps(1, 5, 0, 0.01), "lf must be an integer >= 1, got 0"),
        (lambda: lif_taps(1, 5, 3, -0.01), "got -0.01"),
        (lambda: lif_taps(1, 5, 3, 0.01, a=-1), "a must be an integer >= 0, got -1"),
        (lambda: lif_step(np.zeros(3), 1.0, np.ones((2, 16))), "state must have shape (15,)"),
    ],
)
def test_bad_arguments_raise_naming_the_value(call, fragment):
    with pytest.raises(ValueError) as info:
        call()
    assert fragment in str(info.value)
