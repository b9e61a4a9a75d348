"""Table 1 algorithms against closed forms, a literal transcription, and long runs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from estimators import algorithms as al

FS = 300.0
T = 1.0 / FS


def _regression(rng, n, p, noise):
    theta = rng.standard_normal(p)
    Phi = rng.standard_normal((n, p))
    return theta, Phi, Phi @ theta + noise * rng.standard_normal(n)


def test_forgetting_is_per_second_by_default():
    s = al.LseSettings(forgetting=0.99, sample_period_s=T)
    assert s.gamma == pytest.approx(0.99 ** (1 / 300))
    # memory 1/(1 − γ) samples ≈ 1/(−ln μ) s ≈ 99.5 s
    assert T / (1 - s.gamma) == pytest.approx(-1 / math.log(0.99), rel=1e-3)
    assert al.LseSettings(forgetting=0.99, forgetting_per="sample").gamma == 0.99
    vff = al.LaeVffSettings(eps_min=0.1, kappa=0.1, sample_period_s=T)
    assert T / (1 - vff.gamma_of(vff.forgetting_fast)) == pytest.approx(4.48, abs=0.01)


@pytest.mark.slow
@pytest.mark.parametrize("mu", [1.0, 0.9])
def test_lse_equals_weighted_least_squares_with_prior(mu):
    """θ_N = argmin γ^N |θ − θ0|²_{P0⁻¹} + Σ γ^(N−k) (y_k − φ_kᵀθ)², in closed form."""
    rng = np.random.default_rng(0)
    theta_true, Phi, Y = _regression(rng, 400, 4, 0.1)
    theta0, p0 = np.zeros(4), 10.0
    settings = al.LseSettings(forgetting=mu, forgetting_per="sample")
    state, out = al.run(al.initial_state(theta0, p0), Phi, Y, settings)
    gamma = settings.gamma
    weights = gamma ** np.arange(Y.size - 1, -1, -1)
    info = gamma**Y.size / p0 * np.eye(4) + (Phi * weights[:, None]).T @ Phi
    rhs = gamma**Y.size / p0 * theta0 + (Phi * weights[:, None]).T @ Y
    np.testing.assert_allclose(state.theta, np.linalg.solve(info, rhs), rtol=1e-9)
    np.testing.assert_allclose(state.P, np.linalg.inv(info), rtol=1e-7, atol=1e-12)
    assert np.array_equal(state.P, state.P.T)
    assert state.updates == Y.size and out.event.tolist() == [al.Event.UPDATED] * Y.size


def _table1_lae(theta, P, phi, y, gamma, eps_min):
    """Table 1, LAE, transcribed literally (with correction 8 of docs/assumptions.md)."""
    eps = y - phi @ theta
    eps_post = eps - (1 / gamma) * (phi @ P @ phi) * np.sign(eps)
    if abs(eps_post) < eps_min:
        return theta, P
    xi = phi / abs(eps_post)
    den = gamma + phi @ P @ xi
    theta = theta + P @ xi * eps / den
    P = (P - np.outer(P @ xi, phi @ P) / den) / gamma
    return theta, P


def test_lae_matches_a_literal_transcription_of_table_1():
    rng = np.random.default_rng(1)
    _, Phi, Y = _regression(rng, 300, 3, 0.2)
    settings = al.LaeSettings(forgetting=0.95, forgetting_per="sample", eps_min=0.05)
    state = al.initial_state(np.zeros(3), 5.0)
    theta, P = state.theta.copy(), state.P.copy()
    held = 0
    for phi, y in zip(Phi, Y, strict=True):
        state, out = al.lae_update(state, phi, y, settings)
        new_theta, new_P = _table1_lae(theta, P, phi, y, settings.gamma, settings.eps_min)
        held += new_theta is theta
        theta, P = new_theta, new_P
        np.testing.assert_allclose(state.theta, theta, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(state.P, P, rtol=1e-8, atol=1e-12)
    assert state.held == held > 0


def test_vff_picks_mu1_on_large_errors():
    settings = al.LaeVffSettings(eps_min=0.0, kappa=0.5, forgetting_per="sample")
    state = al.initial_state(np.zeros(2), 1.0)
    _, small = al.lae_vff_update(state, np.array([1.0, 0.0]), 0.1, settings)
    _, large = al.lae_vff_update(state, np.array([1.0, 0.0]), 2.0, settings)
    assert small.gamma == 0.99 and large.gamma == 0.8


def test_streaming_equals_batch_whatever_the_chunking():
    rng = np.random.default_rng(2)
    _, Phi, Y = _regression(rng, 600, 5, 0.1)
    for settings in (
        al.LseSettings(sample_period_s=T),
        al.LaeSettings(eps_min=0.05, sample_period_s=T),
        al.LaeVffSettings(eps_min=0.05, kappa=0.3, sample_period_s=T),
    ):
        start = al.initial_state(np.zeros(5), 10.0)
        full, out = al.run(start, Phi, Y, settings)
        state = start
        for k in range(Y.size):
            state, step = al.update(state, Phi[k], Y[k], settings)
            assert step.event == out.event[k]
        np.testing.assert_array_equal(state.theta, full.theta)
        np.testing.assert_array_equal(state.P, full.P)
        assert state[2:] == full[2:]
        chunked = start
        for idx in np.array_split(np.arange(Y.size), 7):
            chunked, _ = al.run(chunked, Phi[idx], Y[idx], settings)
        np.testing.assert_array_equal(chunked.theta, full.theta)


def test_update_is_pure():
    state = al.initial_state(np.zeros(2), 1.0)
    new, _ = al.update(state, np.array([1.0, 2.0]), 3.0, al.LseSettings(sample_period_s=T))
    assert np.all(state.theta == 0) and np.array_equal(state.P, np.eye(2))
    assert new.theta is not state.theta and not np.all(new.theta == 0)


def test_lae_ignores_sparse_large_outliers_where_lse_does_not():
    rng = np.random.default_rng(3)
    n, p = 20000, 3
    theta_true = np.array([1.0, -2.0, 0.5])
    Phi = np.column_stack([np.ones(n), rng.standard_normal((n, p - 1))])  # with an intercept
    noise = 0.01 * rng.standard_normal(n)
    Y = Phi @ theta_true + noise
    outliers = rng.random(n) < 0.01
    Y[outliers] += 50.0 * rng.uniform(0.5, 1.0, outliers.sum())  # one-sided, 5000 σ
    start = al.initial_state(np.zeros(p), 10.0)
    eps_min = float(np.mean(np.abs(noise)))  # the paper's calibration
    lse, _ = al.run(start, Phi, Y, al.LseSettings(forgetting=1.0, forgetting_per="sample"))
    lae, _ = al.run(
        start, Phi, Y, al.LaeSettings(forgetting=1.0, forgetting_per="sample", eps_min=eps_min)
    )
    lse_error = np.abs(lse.theta - theta_true).max()
    lae_error = np.abs(lae.theta - theta_true).max()
    assert lse_error > 0.2  # the intercept takes the outliers' mean: measured 0.36
    assert lae_error < 0.01  # measured 3e-4
    assert lae_error < lse_error / 50


def _step_tracking(settings, rng_seed=4):
    """(settling time to 10 % after a parameter step at 60 s, ripple in the steady 30-60 s)."""
    rng = np.random.default_rng(rng_seed)
    n, p = int(150 * FS), 3
    step = int(60 * FS)
    theta_a, theta_b = np.array([1.0, 2.0, -1.0]), np.array([2.0, 1.0, 0.0])
    truth = np.where(np.arange(n)[:, None] < step, theta_a, theta_b)
    Phi = rng.standard_normal((n, p))
    Y = np.einsum("ij,ij->i", Phi, truth) + 0.1 * rng.standard_normal(n)
    _, out = al.run(al.initial_state(theta_a, 1.0), Phi, Y, settings)
    error = np.linalg.norm(out.theta - truth, axis=1) / np.linalg.norm(theta_b - theta_a)
    # first time after which the error stays below 10 %
    still_out = np.maximum.accumulate((error[step:] >= 0.1)[::-1])[::-1]
    settle_s = math.inf if still_out[-1] else np.argmin(still_out) / FS
    ripple = float(np.std(out.theta[int(30 * FS) : step], axis=0).max())
    return settle_s, ripple


def test_vff_tracks_a_step_faster_than_mu2_and_is_smoother_than_mu1():
    eps_min, kappa = 0.08, 0.4  # ε_min = mean |noise| (0.1·√(2/π)); κ = 4 σ
    common = {"sample_period_s": T, "eps_min": eps_min}
    settle_slow, ripple_slow = _step_tracking(al.LaeSettings(forgetting=0.99, **common))
    settle_fast, ripple_fast = _step_tracking(al.LaeSettings(forgetting=0.8, **common))
    settle_vff, ripple_vff = _step_tracking(
        al.LaeVffSettings(kappa=kappa, forgetting_fast=0.8, forgetting_slow=0.99, **common)
    )
    # measured: μ2 alone is still 74 % off 80 s after the step, VFF settles in about 30 s;
    # μ1 alone settles in about 18 s with 2.8 times the ripple of VFF
    assert settle_slow == math.inf and settle_vff < 45.0, (settle_slow, settle_vff)
    assert ripple_vff < ripple_fast / 2, (ripple_vff, ripple_fast)
    assert settle_fast < settle_vff and ripple_slow < ripple_fast  # the trade-off VFF avoids


def test_one_hour_at_300_hz_stays_finite_and_positive_definite():
    """1.08 M samples of an ill-conditioned regression with dead spells (no excitation)."""
    rng = np.random.default_rng(5)
    n, p = int(3600 * FS), 8
    mixing = np.diag(np.logspace(0, -3, p)) @ np.linalg.qr(rng.standard_normal((p, p)))[0]
    Phi = rng.standard_normal((n, p)) @ mixing
    dead = (np.arange(n) // int(60 * FS)) % 10 == 9  # one minute in ten: no excitation
    Phi[dead] *= 1e-9
    theta = rng.standard_normal(p)
    Y = Phi @ theta + 0.01 * rng.standard_normal(n)
    chunks = np.array_split(np.arange(n), 6)
    for settings in (
        al.LseSettings(forgetting=0.99, sample_period_s=T),
        al.LseSettings(forgetting=0.8, sample_period_s=T),
        al.LaeSettings(forgetting=0.99, eps_min=0.008, sample_period_s=T),
        al.LaeVffSettings(eps_min=0.008, kappa=0.04, sample_period_s=T),
    ):
        state = al.initial_state(np.zeros(p), 1.0)
        for idx in chunks:
            state, out = al.run(state, Phi[idx], Y[idx], settings)
            assert np.all(np.isfinite(state.theta)) and np.all(np.isfinite(out.theta))
            assert np.all(np.isfinite(state.P))
            assert np.array_equal(state.P, state.P.T)
            assert np.linalg.eigvalsh(state.P).min() > 0
            assert np.trace(state.P) <= settings.covariance_trace_max * (1 + 1e-12)
        assert state.samples == n and state.skipped == 0
        if isinstance(settings, al.LseSettings):
            assert state.covariance_resets == 0
            # still predicting to the noise level (0.01) in the last ten minutes
            assert np.sqrt(np.mean(out.error[~dead[chunks[-1]]] ** 2)) < 0.0125
            if settings.forgetting == 0.8:  # the dead minutes wind P up to the bound
                assert state.covariance_clamps > 0


def test_non_finite_samples_are_skipped_counted_and_never_reach_theta_or_P():
    rng = np.random.default_rng(6)
    _, Phi, Y = _regression(rng, 500, 4, 0.1)
    bad = np.zeros(500, dtype=bool)
    bad[[3, 50, 51, 200, 499]] = True
    Phi_bad, Y_bad = Phi.copy(), Y.copy()
    Phi_bad[3, 1] = np.nan
    Y_bad[50] = np.inf
    Phi_bad[51, 0] = -np.inf
    Y_bad[200] = np.nan
    Phi_bad[499] = np.nan
    for settings in (
        al.LseSettings(sample_period_s=T),
        al.LaeSettings(eps_min=0.05, sample_period_s=T),
        al.LaeVffSettings(eps_min=0.05, kappa=0.3, sample_period_s=T),
    ):
        start = al.initial_state(np.zeros(4), 10.0)
        dirty, out = al.run(start, Phi_bad, Y_bad, settings)
        clean, _ = al.run(start, Phi[~bad], Y[~bad], settings)
        assert dirty.skipped == bad.sum() and dirty.samples == 500
        assert np.all(out.event[bad] == al.Event.SKIPPED) and np.all(np.isnan(out.error[bad]))
        np.testing.assert_array_equal(dirty.theta, clean.theta)
        np.testing.assert_array_equal(dirty.P, clean.P)


def test_trace_clamp_is_counted():
    settings = al.LseSettings(forgetting=0.5, forgetting_per="sample", covariance_trace_max=100.0)
    state = al.initial_state(np.zeros(2), 1.0)
    for _ in range(20):  # φ = 0: P = P/γ doubles each sample
        state, out = al.update(state, np.zeros(2), 1.0, settings)
    assert state.covariance_clamps > 0 and out.event == al.Event.CLAMPED
    assert np.trace(state.P) == pytest.approx(100.0)
    assert np.all(state.theta == 0)


def test_broken_covariance_is_reset_and_counted():
    settings = al.LseSettings(forgetting_per="sample", covariance_reset=2.0)
    broken = al.AlgorithmState(theta=np.ones(2), P=-np.eye(2))  # γ + φᵀPφ < 0
    state, out = al.update(broken, np.array([1.0, 1.0]), 0.0, settings)
    assert out.event == al.Event.RESET and state.covariance_resets == 1
    np.testing.assert_array_equal(state.P, 2.0 * np.eye(2))
    np.testing.assert_array_equal(state.theta, np.ones(2))
    lae = al.LaeSettings(eps_min=0.0, forgetting_per="sample")
    state, out = al.update(broken, np.array([1.0, 1.0]), 5.0, lae)
    assert out.event == al.Event.RESET and np.all(np.isfinite(state.P))


@pytest.mark.parametrize(
    ("make", "fragment"),
    [
        (
            lambda: al.LseSettings(forgetting=1.5, sample_period_s=T),
            "forgetting must be in (0, 1], got 1.5",
        ),
        (lambda: al.LseSettings(forgetting=0.0, sample_period_s=T), "got 0.0"),
        (lambda: al.LseSettings(forgetting=math.nan, sample_period_s=T), "got nan"),
        (lambda: al.LaeSettings(eps_min=-0.1, sample_period_s=T), "eps_min must be a non-negative"),
        (lambda: al.LaeSettings(eps_min=-0.1, sample_period_s=T), "got -0.1"),
        (lambda: al.LaeVffSettings(eps_min=0.1, kappa=-2.0, sample_period_s=T), "kappa"),
        (lambda: al.LaeVffSettings(eps_min=0.1, kappa=-2.0, sample_period_s=T), "got -2.0"),
        (
            lambda: al.LaeVffSettings(eps_min=0.1, kappa=1, forgetting_fast=2, sample_period_s=T),
            "forgetting_fast must be in (0, 1], got 2",
        ),
        (lambda: al.LseSettings(forgetting_per="minute", sample_period_s=T), "got 'minute'"),
        (lambda: al.LseSettings(), "sample_period_s is needed"),
        (lambda: al.LseSettings(sample_period_s=-1.0), "got -1.0"),
        (lambda: al.LseSettings(sample_period_s=T, covariance_trace_max=0.0), "got 0.0"),
        (
            lambda: al.initial_state(np.zeros(2), np.array([[1.0, 2.0], [2.0, 1.0]])),
            "positive definite",
        ),
        (lambda: al.initial_state(np.zeros(2), -1.0), "got -1.0"),
    ],
)
def test_invalid_settings_raise_naming_the_value(make, fragment):
    with pytest.raises(ValueError) as info:
        make()
    assert fragment in str(info.value)


def test_settings_are_frozen():
    s = al.LseSettings(sample_period_s=T)
    with pytest.raises(AttributeError):
        s.forgetting = 0.5


def test_kernel_constants_are_the_settings_by_name():
    vff = al.LaeVffSettings(
        eps_min=0.1, kappa=0.3, forgetting_fast=0.7, forgetting_slow=0.98, sample_period_s=T,
        covariance_trace_max=7.0, covariance_reset=2.0,
    )  # fmt: skip
    assert al._args(vff) == al.AlgorithmConstants(
        kind=al.KIND_LAE_VFF, mu_slow=0.98, mu_fast=0.7, kappa=0.3, eps_min=0.1, exponent=T,
        trace_max=7.0, p_reset=2.0,
    )  # fmt: skip
    lse = al.LseSettings(forgetting=0.9, forgetting_per="sample")
    a = al._args(lse)
    assert (a.kind, a.mu_slow, a.mu_fast, a.kappa, a.eps_min, a.exponent) == (
        al.KIND_LSE, 0.9, 0.9, 0.0, 0.0, 1.0,
    )  # fmt: skip
    lae = al._args(al.LaeSettings(eps_min=0.2, sample_period_s=T))
    assert (lae.kind, lae.eps_min) == (al.KIND_LAE, 0.2)
    with pytest.raises(TypeError):
        al._args(vff.__dict__)


def test_counter_indices_are_the_state_fields():
    state = al.AlgorithmState(np.zeros(2), np.eye(2), *range(11, 17))
    _, _, counters = al._unpack(state)
    named = {
        "samples": al.COUNT_SAMPLES,
        "updates": al.COUNT_UPDATES,
        "skipped": al.COUNT_SKIPPED,
        "held": al.COUNT_HELD,
        "covariance_resets": al.COUNT_RESETS,
        "covariance_clamps": al.COUNT_CLAMPS,
    }
    assert set(named) == set(al.AlgorithmState._fields[2:])
    for name, index in named.items():
        assert counters[index] == getattr(state, name), name
    assert al._pack(*al._unpack(state))[2:] == state[2:]
