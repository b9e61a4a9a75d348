"""The fused estimator: the inverse-variance combination of its members, checked against the
closed form worked by hand, against the members run alone, and through its state."""

from __future__ import annotations

import math

import numpy as np
import pytest

import estimators
from estimators.fused import (
    CALIBRATED_NOISE_LEVELS,
    DUAL_RATE_SLOW,
    INTERVAL_SCALES,
    MEMBERS,
    NOISE_EXPONENTS,
    SLOW_INTERVAL_SCALES,
    SLOW_NOISE_EXPONENTS,
    Z95,
    choose_rate,
    fuse,
    interval_scales,
    noise_law,
    noise_level,
)
from estimators.lanes import axle_positions, wheelset_block
from railsim.controllers import make_controller
from railsim.models import WHEELSET_OFFSET
from railsim.params import RunSettings, SensorNoise
from railsim.simulate import simulate


def _one(value):
    return np.array([[value, value, value]], dtype=float)


def test_fuse_is_the_inverse_variance_mean_widened_by_the_disagreement():
    # member 1: 1.00, se 0.05 scaled by 2 -> sigma 0.1; member 2: 1.30, sigma 0.2.
    # weights 100 and 25: mean (100 + 32.5) / 125 = 1.06, variance 1/125 = 0.008;
    # chi2 = 100 (0.06)^2 + 25 (0.24)^2 = 0.36 + 1.44 = 1.8 -> variance 0.0144, se 0.12
    est = [_one(1.0), _one(1.3)]
    se = [_one(0.05), _one(0.2)]
    ok = [np.array([True]), np.array([True])]
    scales = [(2.0, 2.0, 2.0), (1.0, 1.0, 1.0)]
    fused, sigma, count = fuse(est, se, ok, scales, widen=True)
    np.testing.assert_allclose(fused, 1.06, rtol=1e-14)
    np.testing.assert_allclose(sigma, 0.12, rtol=1e-14)
    assert (count == 2).all()
    _, narrow, _ = fuse(est, se, ok, scales, widen=False)
    np.testing.assert_allclose(narrow, math.sqrt(0.008), rtol=1e-14)
    # members that agree within their intervals (chi2 = 0.008 < 1): not widened
    fused, sigma, _ = fuse([_one(1.0), _one(1.02)], se, ok, scales, widen=True)
    np.testing.assert_allclose(fused, 1.004, rtol=1e-14)
    np.testing.assert_allclose(sigma, math.sqrt(0.008), rtol=1e-14)


def test_fuse_takes_the_members_that_count():
    est = [np.array([[1.0, 2.0, 3.0]] * 3), np.array([[1.5, 2.5, 3.5]] * 3)]
    se = [np.full((3, 3), 0.1), np.array([[0.2, np.nan, 0.2]] * 3)]
    ok = [np.array([True, False, False]), np.array([False, True, False])]
    fused, sigma, count = fuse(est, se, ok, [(3.0,) * 3, (1.0,) * 3])
    # sample 0: only member 1 (its scaled interval); sample 1: only member 2, whose f22 has
    # no interval (then member 1's estimate, not valid, and no interval); sample 2: none
    np.testing.assert_array_equal(fused[0], [1.0, 2.0, 3.0])
    np.testing.assert_allclose(sigma[0], [0.3, 0.3, 0.3], rtol=1e-14)
    np.testing.assert_array_equal(fused[1], [1.5, 2.0, 3.5])
    np.testing.assert_allclose(sigma[1, [0, 2]], [0.2, 0.2], rtol=1e-14)
    assert math.isnan(sigma[1, 1]) and np.isnan(sigma[2]).all()
    np.testing.assert_array_equal(fused[2], [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(count, [[1, 1, 1], [1, 0, 1], [0, 0, 0]])


def test_interval_scales_recover_the_factor_an_interval_is_off_by():
    rng = np.random.default_rng(5)
    se = rng.uniform(0.5, 2.0, size=(200_000, 2))
    errors = rng.standard_normal(se.shape) * se * np.array([2.0, 0.5])
    se[:1000, 0] = np.nan  # left out
    c = interval_scales(errors, se)
    np.testing.assert_allclose(c, [2.0, 0.5], rtol=0.02)
    # by construction the scaled interval covers 95 % of the rows
    z = np.abs(errors[1000:, 0]) / (c[0] * se[1000:, 0])
    assert abs(np.mean(z < Z95) - 0.95) < 1e-4
    with pytest.raises(ValueError, match="must be"):
        interval_scales(errors, se[:, :1])


def test_the_noise_level_is_the_geometric_mean_of_the_channels_over_the_simulators():
    assert noise_level(None) == 1.0
    for k in (0.5, 1.0, 2.0):
        assert noise_level(SensorNoise.scaled(k)) == pytest.approx(k, rel=1e-14)
    lo, hi = CALIBRATED_NOISE_LEVELS
    # outside the calibrated levels, the nearer end; a noise-free channel counts as the lowest
    assert noise_level(SensorNoise.none()) == pytest.approx(lo, rel=1e-14)
    assert noise_level(SensorNoise.scaled(10.0)) == pytest.approx(hi, rel=1e-14)
    base = SensorNoise()
    one_channel = SensorNoise(yaw_rate_rad_s=2.0 * base.yaw_rate_rad_s)  # 1 of 4 channels x2
    assert noise_level(one_channel) == pytest.approx(2.0**0.25, rel=1e-14)


def test_the_noise_law_recovers_the_power_law_the_intervals_are_off_by():
    # member intervals off by c nu^gamma (f11: 0.3 nu^0.5; lam: 2 nu^-0.2): the scales measured
    # at each level, and the law through them, give c and gamma back
    rng = np.random.default_rng(8)
    levels = (0.3, 1.0, 3.0)
    want_c, want_g = np.array([0.3, 2.0]), np.array([0.5, -0.2])
    measured = []
    for nu in levels:
        se = rng.uniform(0.5, 2.0, size=(200_000, 2))
        errors = rng.standard_normal(se.shape) * se * want_c * nu**want_g
        measured.append(interval_scales(errors, se))
    c, g = noise_law(levels, np.array(measured))
    np.testing.assert_allclose(c, want_c, rtol=0.02)
    np.testing.assert_allclose(g, want_g, atol=0.02)
    # one level: its scales, no exponent
    c1, g1 = noise_law([1.0], np.array(measured[1:2]))
    np.testing.assert_array_equal(c1, measured[1])
    np.testing.assert_array_equal(g1, [0.0, 0.0])
    with pytest.raises(ValueError, match="must be"):
        noise_law(levels, np.array(measured[:2]))


def test_the_estimator_takes_its_scales_at_the_noise_it_is_told():
    from railsim.params import VehicleParams

    for k, nu in ((3.0, 3.0), (0.5, 0.5), (10.0, 3.0)):
        est = estimators.create(
            "fused",
            vehicle=VehicleParams(),
            sample_rate_hz=300.0,
            sensor_noise=SensorNoise.scaled(k),
        )
        want = [
            [c * nu**g for c, g in zip(INTERVAL_SCALES[m], NOISE_EXPONENTS[m], strict=True)]
            for m in MEMBERS
        ]
        np.testing.assert_allclose(est.interval_scales, want, rtol=1e-14)
    told = estimators.create("fused", vehicle=VehicleParams(), sample_rate_hz=300.0)
    np.testing.assert_allclose(told.interval_scales, [INTERVAL_SCALES[m] for m in MEMBERS])
    # scales given without exponents hold at every noise level
    given = estimators.create(
        "fused",
        vehicle=VehicleParams(),
        sample_rate_hz=300.0,
        sensor_noise=SensorNoise.scaled(3.0),
        scales=((1.0, 2.0, 3.0), (4.0, 5.0, 6.0)),
    )
    assert given.interval_scales == ((1.0, 2.0, 3.0), (4.0, 5.0, 6.0))


@pytest.fixture(scope="module")
def run():
    s = RunSettings(model=2, duration_s=6.0, seed=12, variation="A")
    return s, simulate(s, make_controller("nominal"))


def _blocks(s, r):
    axles = axle_positions(s.wheelsets, s.vehicle)
    return [
        wheelset_block(r.t_s, r.z, WHEELSET_OFFSET[ws], r.u[:, i], axles[i])
        for i, ws in enumerate(s.wheelsets)
    ]


def test_the_estimator_combines_its_members_run_alone(run):
    s, r = run
    noise = SensorNoise.scaled(2.0)
    for block in _blocks(s, r):
        est = estimators.create(
            "fused-single-rate", vehicle=s.vehicle, sample_rate_hz=300.0, sensor_noise=noise
        )
        out = est.update_samples(block, snapshot_every=60)
        alone = [
            estimators.create(
                m, vehicle=s.vehicle, sample_rate_hz=300.0, sensor_noise=noise
            ).update_samples(block, snapshot_every=60)
            for m in MEMBERS
        ]
        want, sigma, _ = fuse(
            [np.column_stack([a.estimates[0], a.estimates[1], a.estimates[3]]) for a in alone],
            [a.standard_errors for a in alone],
            [a.estimates.valid for a in alone],
            # at twice the simulator's noise, the scales of the noise law c 2^gamma
            [
                [c * 2.0**g for c, g in zip(INTERVAL_SCALES[m], NOISE_EXPONENTS[m], strict=True)]
                for m in MEMBERS
            ],
        )
        got = np.column_stack([out.estimates[0], out.estimates[1], out.estimates[3]])
        np.testing.assert_allclose(got, want, rtol=1e-13, atol=0)
        np.testing.assert_allclose(out.standard_errors, sigma, rtol=1e-13, atol=0)
        np.testing.assert_allclose(out.estimates[2], 0.5 * (want[:, 0] + want[:, 1]), rtol=1e-15)
        valid = alone[0].estimates.valid | alone[1].estimates.valid
        np.testing.assert_array_equal(out.estimates.valid, valid)
        assert valid[-1] and not valid[0]
        np.testing.assert_array_equal(out.identifiability, alone[0].identifiability)
        np.testing.assert_allclose(est.standard_errors(), sigma[-1], rtol=1e-13)


def test_the_slow_filter_stands_in_where_it_agrees_with_the_fast_one():
    # fast 1.0, sigma 0.1; the threshold 2 sqrt(0.1^2 + 0.05^2) = 0.2236
    fast = (np.full((4, 3), 1.0), np.full((4, 3), 0.1), np.array([True, True, True, False]))
    slow_est = np.array([[1.1, 1.2, 1.3]] * 4)  # agrees, agrees, disagrees (0.3 > 0.2236)
    slow = (slow_est, np.full((4, 3), 0.05), np.array([True, True, False, True]))
    est, sigma, ok = choose_rate(fast, slow, z=2.0)
    np.testing.assert_array_equal(est[0], [1.1, 1.2, 1.0])
    np.testing.assert_array_equal(sigma[0], [0.05, 0.05, 0.1])
    np.testing.assert_array_equal(est[2], [1.0, 1.0, 1.0])  # the slow filter not valid
    np.testing.assert_array_equal(est[3], [1.0, 1.0, 1.0])  # the fast one not valid
    np.testing.assert_array_equal(ok, fast[2])
    est, _, _ = choose_rate(fast, slow, z=3.0)  # 0.3 <= 3 x 0.1118: agrees
    np.testing.assert_array_equal(est[0], [1.1, 1.2, 1.3])


def test_the_estimator_combines_its_members_and_the_ekfs_slow_filter_run_alone(run):
    s, r = run
    noise = SensorNoise.scaled(2.0)
    block = _blocks(s, r)[0]
    est = estimators.create("fused", vehicle=s.vehicle, sample_rate_hz=300.0, sensor_noise=noise)
    out = est.update_samples(block)

    def alone(name):
        o = estimators.create(
            name, vehicle=s.vehicle, sample_rate_hz=300.0, sensor_noise=noise
        ).update_samples(block)
        e = np.column_stack([o.estimates[0], o.estimates[1], o.estimates[3]])
        return e, o.standard_errors, o.estimates.valid

    def law(c, g):
        return np.array([ci * 2.0**gi for ci, gi in zip(c, g, strict=True)])

    slow_name = DUAL_RATE_SLOW[1]
    (e0, s0, v0), (e1, s1, v1) = alone(MEMBERS[0]), alone(MEMBERS[1])
    e2, s2, v2 = alone(slow_name)
    c0 = law(INTERVAL_SCALES[MEMBERS[0]], NOISE_EXPONENTS[MEMBERS[0]])
    c1 = law(INTERVAL_SCALES[MEMBERS[1]], NOISE_EXPONENTS[MEMBERS[1]])
    c2 = law(SLOW_INTERVAL_SCALES[slow_name], SLOW_NOISE_EXPONENTS[slow_name])
    sig1, sig2 = s1 * c1, s2 * c2
    with np.errstate(invalid="ignore"):
        agree = (v1 & v2)[:, None] & (np.abs(e2 - e1) <= 2.0 * np.sqrt(sig1**2 + sig2**2))
    assert agree.any() and not agree.all()  # the slow filter stands in somewhere, not everywhere
    ekf_est, ekf_sigma = np.where(agree, e2, e1), np.where(agree, sig2, sig1)
    want, sigma, _ = fuse([e0, ekf_est], [s0 * c0, ekf_sigma], [v0, v1], [(1.0,) * 3] * 2)
    got = np.column_stack([out.estimates[0], out.estimates[1], out.estimates[3]])
    np.testing.assert_allclose(got, want, rtol=1e-13, atol=0)
    np.testing.assert_allclose(out.standard_errors, sigma, rtol=1e-13, atol=0)


@pytest.mark.parametrize("name", ["fused", "fused-single-rate"])
def test_a_state_put_back_goes_on_as_the_run_it_came_from(run, name):
    s, r = run
    block = _blocks(s, r)[0]
    n = block.size // 2

    def half(a, b):
        return type(block)(*(c[a:b] if isinstance(c, np.ndarray) else c for c in block))

    whole = estimators.create(name, vehicle=s.vehicle, sample_rate_hz=300.0)
    want = whole.update_samples(block).estimates
    first = estimators.create(name, vehicle=s.vehicle, sample_rate_hz=300.0)
    first.update_samples(half(0, n))
    second = estimators.create(name, vehicle=s.vehicle, sample_rate_hz=300.0)
    second.set_state(first.get_state())
    got = second.update_samples(half(n, block.size)).estimates
    np.testing.assert_allclose(np.array(got)[:4], np.array(want)[:4, n:], rtol=1e-12, atol=0)
    second.reset()
    assert not second.estimate.valid


@pytest.mark.parametrize(
    ("options", "needle"),
    [
        ({"sigma": 1.0}, r"unknown setting\(s\) \['sigma'\] for fused"),
        ({"scales": ((1.0, 1.0),) * 2}, "three positive numbers"),
        ({"scales": ((1.0, 1.0, 1.0),)}, "one .* triple per member"),
        ({"members": ("structured-vff-bc", "lae-vff")}, r"give the scales of member\(s\)"),
        ({"noise_exponents": ((0.5, 0.5, 0.5),)}, "noise_exponents: one .* triple per member"),
        ({"slow": ("ekf-slow-walk",)}, r"slow: one name \(or None\) per member"),
        ({"slow": (None, "ekf")}, r"slow: no calibrated interval scales for \['ekf'\]"),
        ({"slow": DUAL_RATE_SLOW, "agreement_z": 0}, "agreement_z must be a positive number"),
        (
            {"noise_exponents": ((0.5, 0.5, math.nan), (0.0, 0.0, 0.0))},
            "noise_exponents of 'structured-vff-bc' must be three finite numbers",
        ),
        (
            {"members": ("structured-vff-bc", "lae-vff"), "scales": ((1, 1, 1),) * 2},
            "member 'lae-vff' must take blocks of samples and give standard errors",
        ),
    ],
)
def test_bad_settings_are_one_line(options, needle, run):
    s, _ = run
    with pytest.raises(ValueError, match=needle):
        estimators.create("fused", vehicle=s.vehicle, sample_rate_hz=300.0, **options)


def test_the_calibration_takes_the_settled_tails_of_each_segment():
    from analysis.fusion import settled

    t = np.arange(1200) / 10.0  # 120 s at 10 Hz
    a = settled(t, "A", 120.0)  # steps at 30, 60, 90 s: the last 7.5 s of each quarter
    want = np.zeros(1200, dtype=bool)
    for end in (30.0, 60.0, 90.0, 120.0):
        want |= (t >= end - 7.5) & (t < end)
    np.testing.assert_array_equal(a, want)
    assert a.sum() == 300
    np.testing.assert_array_equal(settled(t, "B", 120.0), t >= 90.0)
