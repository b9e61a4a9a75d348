"""The wheelset regression (Eq. 10), the mapping, LifEstimator, the registry, calibration."""

from __future__ import annotations

import math
import sys
import textwrap
from types import SimpleNamespace

import control
import numpy as np
import pytest
import scipy.linalg
import scipy.signal

import estimators
from estimators import algorithms as al
from estimators import paper_lif as W
from estimators import registry
from estimators.base import ContactEstimate, Estimator, WheelsetSample
from estimators.calibration import a_priori_errors, calibrate_eps_min
from estimators.lif import lif_taps
from railsim import models, params

VEHICLE = params.VehicleParams()
TRUE = params.ContactParams(f11_N=9.0e6, f22_N=6.0e6, conicity=0.4)  # not the initial guess


def simulate_model1(contact, fs, duration_s, seed=0, substeps=4, step_s=0.02, torque_N_m=2000.0):
    """Noise-free Model 1 with y_t = 0, exact zero-order hold at fs·substeps.

    The wheelset is unstable at 83 m/s (poles near +20 ± 58j rad/s), so a fixed LQR
    (Q = diag(5, 10) on y − y_t and ψ, R = 1e−12, designed on the true contact) keeps it
    bounded; the torque ``u_k = r_k − K x_k`` is computed at each sample and held for T, with
    r random steps of ``torque_N_m`` every ``step_s`` (persistent excitation). Without noise
    or track input the feedback adds no bias.
    """
    A, B = models.model1(VEHICLE, contact).reduced()
    C = np.zeros((2, 4))
    C[0, 1] = C[1, 3] = 1.0
    K, _, _ = control.lqr(A, B, C.T @ np.diag([5.0, 10.0]) @ C, 1e-12)
    dt = 1.0 / (fs * substeps)
    M = np.zeros((5, 5))
    M[:4, :4], M[:4, 4:] = A * dt, B * dt
    E = scipy.linalg.expm(M)
    Ad, Bd = E[:4, :4], E[:4, 4]
    n = int(round(duration_s * fs))
    hold = max(1, int(round(step_s * fs)))
    rng = np.random.default_rng(seed)
    r = np.repeat(torque_N_m * rng.standard_normal(n // hold + 1), hold)[:n]
    x = np.zeros(4)
    yaw_rate, torque = np.empty(n), np.empty(n)
    for k in range(n):
        yaw_rate[k] = x[2]
        torque[k] = r[k] - (K @ x)[0]
        for _ in range(substeps):
            x = Ad @ x + Bd * torque[k]
    return yaw_rate, torque


@pytest.fixture(scope="module")
def runs():
    return {fs: simulate_model1(TRUE, fs, 12.0) for fs in (100, 300, 1000)}


def _rel(a, b):
    return abs(a - b) / abs(b)


# --- mapping -------------------------------------------------------------------------------


def test_mapping_round_trip_with_the_closed_form_coefficients():
    rng = np.random.default_rng(0)
    for _ in range(20):
        contact = params.ContactParams(
            f11_N=rng.uniform(5e6, 10e6),
            f22_N=rng.uniform(5e6, 10e6),
            conicity=rng.uniform(0.05, 0.5),
        )
        estimate = W.contact_from_theta(W.theta_from_contact(contact, VEHICLE), VEHICLE)
        assert estimate.valid
        assert estimate.f11_hat_N == pytest.approx(contact.f11_N, rel=1e-12)
        assert estimate.f22_hat_N == pytest.approx(contact.f22_N, rel=1e-12)
        assert estimate.conicity_hat == pytest.approx(contact.conicity, rel=1e-12)
        assert estimate.f_wheel_hat_N == pytest.approx(0.5 * (contact.f11_N + contact.f22_N))


def test_theta_matches_ss2tf_of_model1():
    """θ of Eq. 9 against the transfer function ψ̇/u of the Model 1 state space."""
    model = models.model1(VEHICLE, TRUE)
    num, den = scipy.signal.ss2tf(model.A, model.B_u, np.eye(5)[[2]], np.zeros((1, 1)))
    num, den = np.trim_zeros(np.ravel(num), "f"), np.ravel(den)
    num, den = np.pad(num, (5 - len(num), 0)) / den[0], den / den[0]
    theta = W.theta_from_contact(TRUE, VEHICLE)
    np.testing.assert_allclose(den[1:], theta[:5], rtol=1e-8, atol=1e-6 * theta[3])
    np.testing.assert_allclose(num[:3], theta[5:], rtol=1e-8)
    np.testing.assert_allclose(num[3:], 0.0, atol=1e-5 * theta[7])


def test_mapping_is_blind_to_a_common_scale_error_of_the_b_coefficients():
    theta = W.theta_from_contact(TRUE, VEHICLE)
    scaled = theta.copy()
    scaled[5:] *= 1.3  # e.g. a torque gain error
    a, b = W.contact_from_theta(theta, VEHICLE), W.contact_from_theta(scaled, VEHICLE)
    np.testing.assert_allclose(a[:4], b[:4], rtol=1e-12)


def test_known_inertia_normalisation_round_trips_but_takes_a_gain_error():
    theta = W.theta_from_contact(TRUE, VEHICLE)
    known = W.contact_from_theta(theta, VEHICLE, b_normalisation="known")
    assert known.f22_hat_N == pytest.approx(TRUE.f22_N, rel=1e-12)
    assert known.conicity_hat == pytest.approx(TRUE.conicity, rel=1e-12)
    scaled = theta.copy()
    scaled[5:] *= 1.1
    off = W.contact_from_theta(scaled, VEHICLE, b_normalisation="known")
    assert _rel(off.f22_hat_N, TRUE.f22_N) > 0.1
    with pytest.raises(ValueError, match="got 'guess'"):
        W.contact_from_theta(theta, VEHICLE, b_normalisation="guess")


def test_mapping_flags_unphysical_theta():
    theta = W.theta_from_contact(TRUE, VEHICLE)
    theta[0] = 0.0  # a4 = 0 makes f11 negative
    assert not W.contact_from_theta(theta, VEHICLE).valid
    assert not W.contact_from_theta(np.full(8, np.nan), VEHICLE).valid


# --- scaling and the regression -------------------------------------------------------------


def test_scaling_makes_the_reference_theta_ones():
    settings = W.RegressionSettings(vehicle=VEHICLE)
    scaled = W.scale_theta(W.theta_from_contact(params.NOMINAL_CONTACT, VEHICLE), settings)
    np.testing.assert_allclose(scaled, [1, 1, 1, 1, 0, 1, 1, 1], rtol=1e-14)
    theta = W.theta_from_contact(TRUE, VEHICLE)
    np.testing.assert_allclose(W.unscale_theta(W.scale_theta(theta, settings), settings), theta)
    # |ỹ| = 1 for a 10 Hz yaw rate of amplitude ψ̇_ref, at any fs and l_f
    for fs, lf in ((300, 3), (100, 1), (500, 6)):
        s = W.RegressionSettings(vehicle=VEHICLE, sample_rate_hz=fs, lf=lf)
        t = np.arange(2 * fs) / fs
        y, _ = W.regression(0.1 * np.sin(2 * np.pi * 10 * t), np.zeros_like(t), s)
        amplitude = math.sqrt(2.0) * np.std(y[fs:])  # one second: ten whole periods
        assert amplitude == pytest.approx(1.0, rel=1e-6)


def test_regression_uses_the_lif_operators_of_eq_10():
    settings = W.RegressionSettings(vehicle=VEHICLE)
    rng = np.random.default_rng(1)
    yaw_rate, torque = rng.standard_normal(200), rng.standard_normal(200)
    y, phi = W.regression(yaw_rate, torque, settings)
    T, c, s_y = settings.sample_period_s, W.theta_scale(settings), settings.output_scale
    k = 150
    window = yaw_rate[k::-1][:16]
    assert y[k] == pytest.approx(lif_taps(5, 5, 3, T) @ window / s_y)
    for col, i in enumerate((4, 3, 2, 1, 0)):
        assert phi[k, col] == pytest.approx(-lif_taps(i, 5, 3, T) @ window * c[col] / s_y)
    held = torque[k::-1][:16]
    from estimators.lif import lif_taps_zoh

    for col, i in enumerate((4, 3, 2), start=5):
        assert phi[k, col] == pytest.approx(lif_taps_zoh(i, 5, 3, T) @ held * c[col] / s_y)


def test_equation_error_of_the_true_theta_shrinks_like_T_squared(runs):
    """Noise-free: the only error left is the yaw-rate operator's (trapezoidal, O(T²))."""
    ratios, smooth_ratio = [], None
    for fs, (yaw_rate, torque) in runs.items():
        settings = W.RegressionSettings(vehicle=VEHICLE, sample_rate_hz=fs)
        y, phi = W.regression(yaw_rate, torque, settings)
        errors = a_priori_errors(yaw_rate, torque, TRUE, VEHICLE, fs)
        start = W.warmup_samples(settings)
        ratios.append(np.std(errors) / np.std(y[start:]))
        if fs == 300:
            smooth = a_priori_errors(yaw_rate, torque, TRUE, VEHICLE, fs, torque_operator="smooth")
            smooth_ratio = np.std(smooth) / np.std(y[start:])
    slope = np.polyfit(np.log([1 / 100, 1 / 300, 1 / 1000]), np.log(ratios), 1)[0]
    assert 1.7 < slope < 2.6, (slope, ratios)
    assert ratios[1] < 0.05  # measured 24 %, 3.8 %, 0.35 % of the rms of ỹ
    # treating the held torque as smooth (a = b = 1) adds an equation error of half the rms of
    # ỹ (measured 52 %; 45 % at 1000 Hz: a structural error that does not shrink with T)
    assert smooth_ratio > 10 * ratios[1], (smooth_ratio, ratios[1])


def test_lse_recovers_theta_within_the_operator_error_and_improves_with_fs(runs):
    """LSE with μ = 1 on noise-free data: the contact errors are those of batch least squares
    on the same equations (the operator's own discretisation error) and shrink like T²."""
    errors, ls_errors = {}, {}
    for fs, (yaw_rate, torque) in runs.items():
        settings = W.RegressionSettings(vehicle=VEHICLE, sample_rate_hz=fs)
        y, phi = W.regression(yaw_rate, torque, settings)
        start = W.warmup_samples(settings)
        y, phi = y[start:], phi[start:]
        lse = al.LseSettings(forgetting=1.0, forgetting_per="sample")
        theta0 = W.scale_theta(W.theta_from_contact(params.NOMINAL_CONTACT, VEHICLE), settings)
        state, _ = al.run(al.initial_state(theta0, 1e6), phi, y, lse)
        batch = np.linalg.lstsq(phi, y, rcond=None)[0]
        for out, theta in ((errors, state.theta), (ls_errors, batch)):
            estimate = W.contact_from_theta(W.unscale_theta(theta, settings), VEHICLE)
            out[fs] = np.array(
                [
                    _rel(estimate.f11_hat_N, TRUE.f11_N),
                    _rel(estimate.f22_hat_N, TRUE.f22_N),
                    _rel(estimate.conicity_hat, TRUE.conicity),
                ]
            )
    worst = {fs: e.max() for fs, e in errors.items()}
    # measured: 38 %, 5.0 %, 0.47 %
    assert worst[100] > worst[300] > worst[1000], worst
    assert worst[300] < 0.06 and worst[1000] < 0.006, worst
    assert np.log(worst[300] / worst[1000]) / np.log(1000 / 300) > 1.7  # about T²
    for fs in (300, 1000):
        assert np.abs(errors[fs] - ls_errors[fs]).max() < 0.5 * ls_errors[fs].max() + 1e-3


# --- LifEstimator --------------------------------------------------------------------------


def _estimator(algorithm="lse", **overrides):
    return estimators.create(algorithm, vehicle=VEHICLE, sample_rate_hz=300.0, **overrides)


def test_estimator_streams_like_its_block_form_and_recovers_the_contact(runs):
    yaw_rate, torque = runs[300]
    streaming, block = _estimator(), _estimator()
    assert isinstance(streaming, Estimator) and isinstance(streaming, W.LifEstimator)
    assert not streaming.estimate.valid
    estimates = [
        streaming.update(WheelsetSample(k / 300, w, u))
        for k, (w, u) in enumerate(zip(yaw_rate, torque, strict=True))
    ]
    many = block.update_many(yaw_rate[:1000], torque[:1000])
    more = block.update_many(yaw_rate[1000:], torque[1000:])
    f11 = np.concatenate([many.f11_hat_N, more.f11_hat_N])
    valid = np.concatenate([many.valid, more.valid])
    np.testing.assert_allclose(f11, [e.f11_hat_N for e in estimates], rtol=1e-9)
    np.testing.assert_array_equal(valid, [e.valid for e in estimates])
    np.testing.assert_allclose(block.theta, streaming.theta, rtol=1e-9)
    assert not valid[: W.warmup_samples(streaming.settings.regression)].any() and valid[-1]
    final = streaming.estimate
    assert isinstance(final, ContactEstimate) and final.valid
    # noise-free, 300 Hz, μ = 0.99 per second, 12 s: measured 6 %, 9 %, 0.6 % (the operator
    # error of 300 Hz, and the P0 = 1 prior still holding the poorly excited a2, b2)
    assert _rel(final.f11_hat_N, TRUE.f11_N) < 0.12
    assert _rel(final.f22_hat_N, TRUE.f22_N) < 0.12
    assert _rel(final.conicity_hat, TRUE.conicity) < 0.12
    assert streaming.skipped == streaming.covariance_resets == 0


def test_checkpoint_resumes_exactly_and_reset_starts_over(runs):
    yaw_rate, torque = runs[300]
    whole = _estimator("lae-vff")
    whole.update_many(yaw_rate, torque)
    first = _estimator("lae-vff")
    first.update_many(yaw_rate[:1500], torque[:1500])
    checkpoint = first.get_state()
    first.update_many(np.full(50, 123.0), np.zeros(50))  # changes it after the checkpoint
    resumed = _estimator("lae-vff")
    resumed.set_state(checkpoint)
    resumed.update_many(yaw_rate[1500:], torque[1500:])
    np.testing.assert_array_equal(resumed.theta, whole.theta)
    np.testing.assert_array_equal(resumed.P, whole.P)
    assert resumed.estimate == whole.estimate and resumed.samples == whole.samples
    fresh = _estimator("lae-vff")
    resumed.reset()
    assert resumed.get_state().keys() == fresh.get_state().keys()
    np.testing.assert_array_equal(resumed.theta, fresh.theta)
    assert resumed.samples == 0 and resumed.estimate == fresh.estimate
    with pytest.raises(ValueError, match="shape"):
        fresh.set_state({**checkpoint, "P": np.eye(3)})


def test_non_finite_samples_are_skipped_and_counted(runs):
    yaw_rate, torque = runs[300]
    yaw_rate, torque = yaw_rate[:2000].copy(), torque[:2000].copy()
    yaw_rate[1000] = np.nan
    torque[1500] = np.inf
    estimator = _estimator("lae")
    for k in range(2000):
        estimator.update(WheelsetSample(k / 300, yaw_rate[k], torque[k]))
    length = W.lif_banks(estimator.settings.regression)[0].length
    # each bad sample spoils the n l_f + 1 windows that contain it
    assert estimator.skipped == 2 * length
    assert np.all(np.isfinite(estimator.theta)) and np.all(np.isfinite(estimator.P))
    assert estimator.estimate.valid


def test_estimator_settings_are_validated_and_frozen():
    settings = W.LifEstimatorSettings(algorithm=al.LseSettings(sample_period_s=1 / 300))
    with pytest.raises(AttributeError):
        settings.initial_covariance = 5.0
    with pytest.raises(ValueError, match="must be 1/sample_rate_hz"):
        W.LifEstimatorSettings(algorithm=al.LseSettings(sample_period_s=1 / 100))
    with pytest.raises(ValueError, match="got -1.0"):
        W.LifEstimatorSettings(
            algorithm=al.LseSettings(sample_period_s=1 / 300), initial_covariance=-1.0
        )
    with pytest.raises(ValueError, match="got 'linear'"):
        W.RegressionSettings(torque_operator="linear")
    with pytest.raises(ValueError, match="lf must be an integer >= 1, got 0"):
        W.RegressionSettings(lf=0)


# --- registry ------------------------------------------------------------------------------


def test_builtins_carry_the_papers_settings():
    assert {"lse", "lae", "lae-vff"} <= set(estimators.available())
    lse, lae, vff = (_estimator(name) for name in ("lse", "lae", "lae-vff"))
    for estimator in (lse, lae, vff):
        s = estimator.settings
        assert s.regression.lf == 3 and s.regression.sample_rate_hz == 300.0
        assert s.algorithm.forgetting_per == "second"
        assert s.initial_contact == params.NOMINAL_CONTACT
    assert lse.settings.algorithm.forgetting == 0.99
    assert lae.settings.algorithm.forgetting == 0.99
    assert lae.settings.algorithm.eps_min == registry.DEFAULT_EPS_MIN
    a = vff.settings.algorithm
    assert (a.eps_min, a.kappa, a.forgetting_fast, a.forgetting_slow) == (
        registry.DEFAULT_EPS_MIN,
        registry.DEFAULT_KAPPA,
        0.8,
        0.99,
    )
    tuned = _estimator("lae", eps_min=0.5, lf=6, forgetting_per="sample")
    assert tuned.settings.algorithm.eps_min == 0.5 and tuned.settings.regression.lf == 6


def test_unknown_names_and_settings_raise():
    with pytest.raises(ValueError) as info:
        estimators.create("kalman", vehicle=VEHICLE, sample_rate_hz=300.0)
    assert "'kalman'" in str(info.value)
    for name in ("lse", "lae", "lae-vff"):
        assert name in str(info.value)
    with pytest.raises(ValueError, match="epsilon_min"):
        _estimator("lae", epsilon_min=0.1)
    with pytest.raises(ValueError, match="got -0.5"):
        _estimator("lae", eps_min=-0.5)
    with pytest.raises(ValueError, match="already registered"):
        estimators.register("lse", lambda **kw: None)


VARIANT_MODULE = '''
"""A user variant: LAE+VFF whose estimates are low-pass filtered (docs/estimators.md)."""

from __future__ import annotations

import math

from estimators import create
from estimators.base import ContactEstimate, WheelsetSample


class SmoothedEstimator:
    """First-order low-pass filter on the valid estimates of another estimator."""

    def __init__(self, inner, sample_rate_hz: float, time_constant_s: float) -> None:
        if not time_constant_s > 0:
            raise ValueError(f"time_constant_s must be positive, got {time_constant_s!r}")
        self._inner = inner
        self._alpha = 1.0 - math.exp(-1.0 / (sample_rate_hz * time_constant_s))
        self._smoothed: ContactEstimate | None = None

    @property
    def estimate(self) -> ContactEstimate:
        return self._smoothed if self._smoothed is not None else self._inner.estimate

    def update(self, sample: WheelsetSample) -> ContactEstimate:
        raw = self._inner.update(sample)
        if raw.valid:
            if self._smoothed is None:
                self._smoothed = raw
            else:
                values = [s + self._alpha * (r - s) for s, r in zip(self._smoothed[:4], raw[:4])]
                self._smoothed = ContactEstimate(*values, valid=True)
        return self.estimate

    def reset(self) -> None:
        self._inner.reset()
        self._smoothed = None

    def get_state(self) -> dict:
        smoothed = None if self._smoothed is None else tuple(self._smoothed)
        return {"inner": self._inner.get_state(), "smoothed": smoothed}

    def set_state(self, state: dict) -> None:
        self._inner.set_state(state["inner"])
        smoothed = state["smoothed"]
        self._smoothed = None if smoothed is None else ContactEstimate(*smoothed)


def smoothed_lae_vff(*, vehicle, sample_rate_hz, time_constant_s=1.0, **overrides):
    inner = create("lae-vff", vehicle=vehicle, sample_rate_hz=sample_rate_hz, **overrides)
    return SmoothedEstimator(inner, sample_rate_hz, time_constant_s)
'''


@pytest.fixture
def variant_module(tmp_path, monkeypatch):
    (tmp_path / "my_variants.py").write_text(textwrap.dedent(VARIANT_MODULE))
    monkeypatch.syspath_prepend(str(tmp_path))
    yield "my_variants"
    sys.modules.pop("my_variants", None)
    for name in ("lae-vff-smooth",):
        if name in registry._registry:
            registry.unregister(name)


def test_variant_registered_by_import_path_is_created_by_name(variant_module, runs):
    estimators.register("lae-vff-smooth", f"{variant_module}:smoothed_lae_vff")
    assert "lae-vff-smooth" in estimators.available()
    variant = estimators.create(
        "lae-vff-smooth", vehicle=VEHICLE, sample_rate_hz=300.0, time_constant_s=0.5, eps_min=1.0
    )
    assert isinstance(variant, Estimator) and type(variant).__name__ == "SmoothedEstimator"
    yaw_rate, torque = runs[300]
    for k in range(600):
        estimate = variant.update(WheelsetSample(k / 300, yaw_rate[k], torque[k]))
    assert estimate.valid and math.isfinite(estimate.f_wheel_hat_N)
    # the import path also works directly as a name
    direct = estimators.create(
        f"{variant_module}:smoothed_lae_vff", vehicle=VEHICLE, sample_rate_hz=300.0
    )
    assert type(direct).__name__ == "SmoothedEstimator"
    with pytest.raises(ValueError, match="has no attribute 'nope'"):
        estimators.create(f"{variant_module}:nope", vehicle=VEHICLE, sample_rate_hz=300.0)


def test_entry_point_variants_are_found(monkeypatch):
    def factory(*, vehicle, sample_rate_hz, **overrides):
        return registry.create(
            "lse", vehicle=vehicle, sample_rate_hz=sample_rate_hz, forgetting=0.95
        )

    entry_point = SimpleNamespace(name="plugged-lse", load=lambda: factory)

    def entry_points(group):
        return [entry_point] if group == registry.ENTRY_POINT_GROUP else []

    monkeypatch.setattr(registry.importlib.metadata, "entry_points", entry_points)
    assert "plugged-lse" in estimators.available()
    made = estimators.create("plugged-lse", vehicle=VEHICLE, sample_rate_hz=300.0)
    assert made.settings.algorithm.forgetting == 0.95


def test_factory_must_return_an_estimator():
    registry.register("broken", lambda **kwargs: object())
    try:
        with pytest.raises(TypeError, match="Estimator protocol"):
            estimators.create("broken", vehicle=VEHICLE, sample_rate_hz=300.0)
    finally:
        registry.unregister("broken")


# --- calibration ---------------------------------------------------------------------------


def test_calibrated_eps_min_matches_the_closed_form_for_white_noise(runs):
    """With white yaw-rate noise σ dominating, mean |ε| = √(2/π) σ ‖h‖ / s_y.

    h is the FIR the true θ applies to ψ̇: J_5 + a4 J_4 + … + a0 J_0.
    """
    yaw_rate, torque = runs[300]
    sigma = 2e-3
    noisy = yaw_rate + sigma * np.random.default_rng(9).standard_normal(yaw_rate.size)
    settings = W.RegressionSettings(vehicle=VEHICLE)
    theta = W.theta_from_contact(TRUE, VEHICLE)
    T = settings.sample_period_s
    h = lif_taps(5, 5, 3, T) + sum(
        theta[col] * lif_taps(i, 5, 3, T) for col, i in enumerate((4, 3, 2, 1, 0))
    )
    expected = math.sqrt(2 / math.pi) * sigma * np.linalg.norm(h) / settings.output_scale
    measured = calibrate_eps_min(noisy, torque, TRUE, VEHICLE, 300.0)
    assert measured == pytest.approx(expected, rel=0.05)
    clean = calibrate_eps_min(yaw_rate, torque, TRUE, VEHICLE, 300.0)
    assert clean < 0.1 * measured
    with pytest.raises(ValueError, match="no finite a-priori error"):
        calibrate_eps_min(yaw_rate[:10], torque[:10], TRUE, VEHICLE, 300.0)


def test_default_eps_min_is_the_calibration_of_the_simulator(calibration_run):
    """Re-derives DEFAULT_EPS_MIN as documented in estimators/registry.py (one seed)."""
    from railsim import scenarios

    run = calibration_run
    z, u, fs = run.measured("front"), run.u[:, 0], run.settings.sample_rate_hz
    means = []
    for start_s, end_s in scenarios.segments("A", 120.0):
        i0, i1 = math.ceil(start_s * fs - 1e-9), math.ceil(end_s * fs - 1e-9)
        f11, f22, conicity = run.truth[i0, 0]
        contact = params.ContactParams(f11_N=f11, f22_N=f22, conicity=conicity)
        means.append(calibrate_eps_min(z[i0:i1, 2], u[i0:i1], contact, VEHICLE, fs))
    assert np.mean(means) == pytest.approx(registry.DEFAULT_EPS_MIN, rel=0.05)
