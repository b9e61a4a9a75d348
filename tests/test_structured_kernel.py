"""The compiled structured kernel against the readable reference (estimators/structured_kernel.py).

The reference is :meth:`StructuredEstimator.update`, :func:`estimators.structured.structured_step`
sample by sample (LIF banks, ``regressions_from_lif``, ``update_scaled``, ``estimate_of``); the
kernel is :meth:`StructuredEstimator.update_samples`. Both take the samples a self-tuning run
recorded (its front wheelset, Variation A: steps in the true parameters every quarter), with a
dropout of non-finite readings written in.
"""

from __future__ import annotations

import numpy as np
import pytest

import estimators
from estimators.base import SampleBlockEstimator, WheelsetBlock
from estimators.selftuning import SelfTuningLqr
from railsim.params import RunSettings, VehicleParams
from railsim.simulate import simulate

VEHICLE = VehicleParams()
FS = 300.0
NAMES = (
    "structured-lse",
    "structured-lae",
    "structured-vff",
    "structured-vff-fast",
    "structured-vff-adaptive",
    "structured-vff-noise",
    "structured-vff-bc",
)
#: the dropout: samples [start, stop) of these channels made NaN
DROPOUT = (1500, 1560)
DROPPED = ("yaw_angle_rad", "lateral_velocity_m_s", "body_yaw_rate_rad_s")
RTOL = 1e-12


def recorded_block(model: int) -> WheelsetBlock:
    """The front wheelset's samples of a 16 s self-tuning run (steps at 4, 8 and 12 s), with
    :data:`DROPOUT` written into :data:`DROPPED`."""
    result = simulate(
        RunSettings(model=model, duration_s=16.0, seed=2),
        SelfTuningLqr(estimator="structured-vff-fast"),
    )
    z, i = result.measured("front"), result.wheelset_index("front")
    cols = {
        "lateral_velocity_m_s": z[:, 0],
        "lateral_displacement_m": z[:, 1],
        "yaw_rate_rad_s": z[:, 2],
        "yaw_angle_rad": z[:, 3],
        "torque_N_m": result.u[:, i],
    }
    if model == 2:
        body = result.measured("body")
        cols |= {
            "body_lateral_velocity_m_s": body[:, 0],
            "body_yaw_rate_rad_s": body[:, 2],
            "axle_position_m": result.settings.vehicle.body.semi_wheelbase_m,
        }
    cols = {k: np.array(v, dtype=float) if k != "axle_position_m" else v for k, v in cols.items()}
    a, b = DROPOUT
    for name in DROPPED:
        if name in cols:
            cols[name][a:b] = np.nan
    return WheelsetBlock.of(t_s=result.t_s, **cols)


@pytest.fixture(scope="module")
def blocks() -> dict[int, WheelsetBlock]:
    return {model: recorded_block(model) for model in (1, 2)}


def reference_run(name: str, block: WheelsetBlock):
    """The reference estimator after ``block`` and its estimates, (N, 5), sample by sample."""
    est = estimators.create(name, vehicle=VEHICLE, sample_rate_hz=FS)
    rows = np.array([tuple(est.update(block.sample(k))) for k in range(block.size)], dtype=float)
    return est, rows


def assert_same_estimates(got: np.ndarray, want: np.ndarray) -> None:
    np.testing.assert_array_equal(got[:, 4], want[:, 4])  # valid flags
    np.testing.assert_allclose(got[:, :4], want[:, :4], rtol=RTOL, atol=0.0)


@pytest.mark.parametrize("model", [1, 2])
@pytest.mark.parametrize("name", NAMES)
def test_kernel_gives_the_estimates_and_counters_of_the_reference(blocks, name, model):
    block = blocks[model]
    reference, want = reference_run(name, block)
    compiled = estimators.create(name, vehicle=VEHICLE, sample_rate_hz=FS)
    assert isinstance(compiled, SampleBlockEstimator)
    out = compiled.update_samples(block)
    got = np.column_stack(out.estimates).astype(float)
    # the run exercises what the kernel must reproduce: warm-up, valid estimates, the dropout
    # skipped, and (with covariance resetting) resets after the steps
    assert not want[0, 4] and want[-1, 4]
    assert reference.skipped > 0
    if name == "structured-vff-fast":
        assert reference.covariance_resets > 0
    assert_same_estimates(got, want)
    assert_same_estimates(
        np.array([compiled.estimate], float), np.array([reference.estimate], float)
    )
    for counter in ("samples", "skipped", "covariance_resets", "covariance_clamps"):
        assert getattr(compiled, counter) == getattr(reference, counter), counter
    for regression in ("yaw_state", "lateral_state"):
        a, b = getattr(compiled, regression), getattr(reference, regression)
        assert a[2:] == b[2:], regression  # updates, skipped, held, resets, clamps
        # θ relative to its largest entry (an intercept near 0 has no relative precision)
        scale = np.max(np.abs(b.theta))
        np.testing.assert_allclose(a.theta, b.theta, rtol=0.0, atol=RTOL * scale)
        np.testing.assert_allclose(a.P, b.P, rtol=1e-10, atol=1e-300)
    assert compiled.missing_channels() == reference.missing_channels()


@pytest.mark.parametrize("model", [1, 2])
def test_kernel_with_the_mass_estimated_gives_the_reference(blocks, model):
    """``estimate_mass`` (a third lateral unknown) with the bias compensation: the kernel's
    estimates and θ are the reference's."""
    block = blocks[model]
    kw = {"vehicle": VEHICLE, "sample_rate_hz": FS, "estimate_mass": True}
    reference = estimators.create("structured-vff-bc", **kw)
    want = np.array([tuple(reference.update(block.sample(k))) for k in range(block.size)], float)
    compiled = estimators.create("structured-vff-bc", **kw)
    got = np.column_stack(compiled.update_samples(block).estimates).astype(float)
    assert want[-1, 4] and reference.theta_lateral.size == 3
    assert_same_estimates(got, want)
    np.testing.assert_allclose(compiled.theta_lateral, reference.theta_lateral, rtol=1e-10)


def test_the_algorithm_rows_are_the_kernel_constants_of_the_settings():
    """``Constants.yaw_algorithm`` is ``_args`` of the settings as an array: its ``ALG_*``
    indices are the positions of the fields of ``AlgorithmConstants``."""
    from estimators import structured_kernel as K
    from estimators.algorithms import KIND_LAE_VFF, AlgorithmConstants
    from estimators.structured import kernel_constants

    indices = {
        "kind": K.ALG_KIND,
        "mu_slow": K.ALG_MU_SLOW,
        "mu_fast": K.ALG_MU_FAST,
        "kappa": K.ALG_KAPPA,
        "eps_min": K.ALG_EPS_MIN,
        "exponent": K.ALG_EXPONENT,
        "trace_max": K.ALG_TRACE_MAX,
        "p_reset": K.ALG_P_RESET,
    }
    assert set(indices) == set(AlgorithmConstants._fields) and K.N_ALG == len(indices)
    est = estimators.create("structured-vff-fast", vehicle=VEHICLE, sample_rate_hz=FS)
    vff = est.settings.yaw_algorithm
    row = kernel_constants(est.settings).yaw_algorithm
    assert row[K.ALG_MU_FAST] == vff.forgetting_fast
    assert row[K.ALG_MU_SLOW] == vff.forgetting_slow
    assert row[K.ALG_KAPPA] == vff.kappa and row[K.ALG_EPS_MIN] == vff.eps_min
    assert row[K.ALG_KIND] == KIND_LAE_VFF and row[K.ALG_EXPONENT] == vff.sample_period_s
    assert row[K.ALG_TRACE_MAX] == vff.covariance_trace_max
    assert row[K.ALG_P_RESET] == vff.covariance_reset
    for name, index in indices.items():
        assert AlgorithmConstants._fields[index] == name


def test_the_kernel_sees_a_changed_reference(blocks):
    """The comparison can fail: the reference with another setting differs from the kernel."""
    block = blocks[1]
    _, want = reference_run("structured-vff-fast", block)
    other = estimators.create(
        "structured-vff-fast", vehicle=VEHICLE, sample_rate_hz=FS, change_reset_samples=0
    )
    got = np.column_stack(other.update_samples(block).estimates).astype(float)
    with pytest.raises(AssertionError):
        assert_same_estimates(got, want)


@pytest.mark.parametrize("model", [1, 2])
def test_blocks_cut_anywhere_and_single_samples_carry_the_state(blocks, model):
    """Blocks one after another, and a single reference sample between them, give the
    estimates of one sample-by-sample run: the state goes to and from the kernel intact."""
    name = "structured-vff-adaptive"
    block = blocks[model]
    _, want = reference_run(name, block)
    est = estimators.create(name, vehicle=VEHICLE, sample_rate_hz=FS)
    cuts = [0, 1, 700, 1501, 1502, 2900, block.size]
    rows = []
    for a, b in zip(cuts[:-1], cuts[1:], strict=True):
        if b - a == 1:
            rows.append(np.array([tuple(est.update(block.sample(a)))], dtype=float))
        else:
            part = WheelsetBlock.of(**{f: block.column(f)[a:b] for f in block._fields[:-1]},
                                    axle_position_m=block.axle_position_m)  # fmt: skip
            rows.append(np.column_stack(est.update_samples(part).estimates).astype(float))
    assert_same_estimates(np.concatenate(rows), want)


def test_identifiability_snapshots_are_the_diagnostics_at_those_samples(blocks):
    block = blocks[2]
    every = 450
    reference = estimators.create("structured-vff-fast", vehicle=VEHICLE, sample_rate_hz=FS)
    want = []
    for k in range(block.size):
        reference.update(block.sample(k))
        if (k + 1) % every == 0:
            d = reference.diagnostics()
            want.append((d["condition_number"], d["min_information"]))
    compiled = estimators.create("structured-vff-fast", vehicle=VEHICLE, sample_rate_hz=FS)
    got = compiled.update_samples(block, snapshot_every=every).identifiability
    assert got.shape == (block.size // every, 2)
    np.testing.assert_allclose(got, np.array(want), rtol=1e-8)


def test_an_empty_block_changes_nothing(blocks):
    est = estimators.create("structured-vff-fast", vehicle=VEHICLE, sample_rate_hz=FS)
    before = est.get_state()
    empty = WheelsetBlock.of(yaw_rate_rad_s=np.empty(0), torque_N_m=np.empty(0))
    out = est.update_samples(empty, snapshot_every=30)
    assert out.estimates.valid.size == 0 and out.identifiability.shape == (0, 2)
    after = est.get_state()
    assert before.keys() == after.keys()
    for key, value in before.items():
        np.testing.assert_array_equal(after[key], value)


def test_replay_through_the_kernel_equals_the_replay_sample_by_sample(self_tuning_log, monkeypatch):
    """The replay's block path (the kernel, P snapshots at the re-designs) against its
    per-sample path (the reference, the scheduler at every sample), on a Model 2 log."""
    from estimators import structured as S
    from replay.run import replay_log

    path, _ = self_tuning_log
    names = ["structured-vff-fast", "structured-vff-adaptive"]
    blockwise = replay_log(path, estimators=names)
    monkeypatch.delattr(S.StructuredEstimator, "update_samples")
    assert not isinstance(
        estimators.create(names[0], vehicle=VEHICLE, sample_rate_hz=FS), SampleBlockEstimator
    )
    reference = replay_log(path, estimators=names)
    a, b = blockwise.table, reference.table
    assert a.columns == b.columns and a.height == b.height
    assert a["valid"].to_list() == b["valid"].to_list()
    assert a["valid"].any()
    for column in ("f11_hat_N", "f22_hat_N", "f_wheel_hat_N", "conicity_hat"):
        np.testing.assert_allclose(a[column].to_numpy(), b[column].to_numpy(), rtol=RTOL)
    for column in ("gain_norm", "implied_torque_N_m", "condition_number", "min_information"):
        np.testing.assert_allclose(a[column].to_numpy(), b[column].to_numpy(), rtol=1e-8)
    key = lambda e: (e["t_ns"], e["kind"], e["message"])  # noqa: E731
    assert sorted(map(key, blockwise.events)) == sorted(map(key, reference.events))
