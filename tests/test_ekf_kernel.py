"""The compiled EKF kernel against the readable reference (estimators/ekf_kernel.py).

The reference is :meth:`EkfEstimator.update`, :func:`estimators.ekf.ekf_step` sample by
sample (two ``scipy.linalg.expm`` per sample, numpy's solve); the kernel is
:meth:`EkfEstimator.update_samples` (blockwise Padé exponentials, its own LU). Both take the
front wheelset's samples of short oracle runs of Model 1 and Model 2 with sensor and actuator
faults (a dropout of ψ, spikes on y − y_t, a saturated torque), with a dropout of ẏ and of the
body's yaw rate and a gap in the torque written in; Model 2 runs into a tight curve (the
curvature and cant as inputs, the ramp of the transition and the constant curve) and gives
the body's displacement and yaw angle (the suspension channel). Its torque is not saturated:
on that curve the saturated oracle loop lets the plant diverge.
"""

from __future__ import annotations

import numpy as np
import pytest

import estimators
from estimators import ekf_kernel as EK
from estimators.base import SampleBlockEstimator, WheelsetBlock
from estimators.ekf import N_DYN, EkfEstimator, _model, _transition, kernel_constants
from railsim import faults as F
from railsim.controllers import OracleLqr
from railsim.jit import as_python
from railsim.params import CurveSettings, RunSettings, VehicleParams
from railsim.simulate import simulate

VEHICLE = VehicleParams()
FS = 300.0
FAULTS = (
    "dropout:front.yaw_angle:start=1.0,end=1.2",
    "spike:front.lateral_displacement:rate=20,size=2e-3",
    "saturation:torque:limit=1.5e4",
)
#: samples [start, stop) of these channels made NaN
DROPOUT = (450, 470)
DROPPED = ("lateral_velocity_m_s", "body_yaw_rate_rad_s")
#: samples [start, stop) of a non-finite torque (no prediction)
TORQUE_GAP = (460, 463)
#: the kernel's own Padé and squarings against scipy's expm, over 750 samples of a filter
#: whose Gauss–Markov track velocity is a fast mode (τ_w ≈ 6 ms, 1.7 samples at 300 Hz): the
#: largest differences, about 6e-11 of a column's largest entry, are λ̂ = λ_ref θ_f11λ / θ_f11
#: where the fault-laden start passes θ_f11 near 0 (1e-12 held with the white track velocity)
RTOL = 1e-10
#: Model 2's curve: 1500 m, 7°, reached over 100 m from the start (1.2 s at 83 m/s)
CURVE = CurveSettings(radius_m=1500.0, cant_rad=0.122173, straight_m=0.0, transition_m=100.0)


def recorded_block(model: int) -> WheelsetBlock:
    """The front wheelset's samples of a 2.5 s oracle run with :data:`FAULTS`,
    :data:`DROPOUT` written into :data:`DROPPED` and :data:`TORQUE_GAP` into the torque."""
    result = simulate(
        RunSettings(
            model=model,
            duration_s=2.5,
            seed=4,
            faults=tuple(F.parse_spec(t) for t in (FAULTS if model == 1 else FAULTS[:2])),
            track="curved" if model == 2 else "straight",
            curve=CURVE,
        ),
        OracleLqr(),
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
            "body_lateral_displacement_m": body[:, 1],
            "body_yaw_rate_rad_s": body[:, 2],
            "body_yaw_angle_rad": body[:, 3],
            "curvature_1_m": result.curve[:, i, 0],
            "cant_rad": result.curve[:, i, 1],
        }
    cols = {k: np.array(v, dtype=float) for k, v in cols.items()}
    a, b = DROPOUT
    for name in DROPPED:
        if name in cols:
            cols[name][a:b] = np.nan
    cols["torque_N_m"][slice(*TORQUE_GAP)] = np.nan
    axle = result.settings.vehicle.body.semi_wheelbase_m if model == 2 else np.nan
    return WheelsetBlock.of(t_s=result.t_s, **cols, axle_position_m=axle)


@pytest.fixture(scope="module")
def blocks() -> dict[int, WheelsetBlock]:
    return {model: recorded_block(model) for model in (1, 2)}


def create(**overrides) -> EkfEstimator:
    return estimators.create("ekf", vehicle=VEHICLE, sample_rate_hz=FS, **overrides)


def reference_run(block: WheelsetBlock, est: EkfEstimator | None = None):
    """The reference estimator after ``block`` and its estimates, (N, 5), sample by sample."""
    est = est or create()
    rows = np.array([tuple(est.update(block.sample(k))) for k in range(block.size)], dtype=float)
    return est, rows


def part(block: WheelsetBlock, a: int, b: int) -> WheelsetBlock:
    return WheelsetBlock.of(
        **{f: block.column(f)[a:b] for f in block._fields[:-1]},
        axle_position_m=block.axle_position_m,
    )


def assert_same_estimates(got: np.ndarray, want: np.ndarray) -> None:
    np.testing.assert_array_equal(got[:, 4], want[:, 4])  # valid flags
    # relative to each column's largest entry: λ̂ passes near 0 on the curve's transient
    for c in range(4):
        scale = np.max(np.abs(want[:, c]))
        np.testing.assert_allclose(got[:, c], want[:, c], rtol=RTOL, atol=RTOL * scale)


def assert_same_state(a: EkfEstimator, b: EkfEstimator, rtol: float = RTOL) -> None:
    sa, sb = a.get_state(), b.get_state()
    assert sa.keys() == sb.keys()
    for key in ("x", "P", "innovation_scale"):
        scale = np.max(np.abs(sb[key]))  # relative to the largest entry
        np.testing.assert_allclose(sa[key], sb[key], rtol=0.0, atol=rtol * scale, err_msg=key)
    for key in sa.keys() - {"x", "P", "innovation_scale"}:
        np.testing.assert_array_equal(sa[key], sb[key], err_msg=key)


@pytest.mark.parametrize("model", [1, 2])
def test_kernel_gives_the_estimates_state_and_counters_of_the_reference(blocks, model):
    block = blocks[model]
    reference, want = reference_run(block)
    compiled = create()
    assert isinstance(compiled, SampleBlockEstimator)
    got = np.column_stack(compiled.update_samples(block).estimates).astype(float)
    # the run exercises what the kernel must reproduce: valid estimates, skipped samples
    # (the dropouts), gate rejections (the spikes) and releases
    assert not want[0, 4] and want[:, 4].any()
    assert reference.skipped > 0 and reference.rejected > 0
    assert_same_estimates(got, want)
    assert_same_state(compiled, reference)
    assert compiled.estimate.valid == reference.estimate.valid
    np.testing.assert_allclose(compiled.estimate[:4], reference.estimate[:4], rtol=RTOL)
    assert compiled.missing_channels() == reference.missing_channels()


def test_the_comparison_sees_a_changed_reference(blocks):
    """The comparison can fail: the reference with another gate differs from the kernel."""
    block = blocks[2]
    _, want = reference_run(block)
    other = create(innovation_gate=4.0)
    got = np.column_stack(other.update_samples(block).estimates).astype(float)
    with pytest.raises(AssertionError):
        assert_same_estimates(got, want)


@pytest.mark.parametrize("model", [1, 2])
def test_blocks_cut_anywhere_and_single_samples_carry_the_state(blocks, model):
    """Blocks one after another, single samples of the reference and blocks of one between
    them give the estimates and the state of one sample-by-sample run."""
    block = blocks[model]
    reference, want = reference_run(block)
    est = create()
    cuts = [0, 1, 2, 300, 451, 452, 453, 600, block.size]
    rows = []
    for j, (a, b) in enumerate(zip(cuts[:-1], cuts[1:], strict=True)):
        if b - a == 1 and j % 2 == 0:
            rows.append(np.array([tuple(est.update(block.sample(a)))], dtype=float))
        else:
            rows.append(np.column_stack(est.update_samples(part(block, a, b)).estimates))
    assert_same_estimates(np.concatenate(rows).astype(float), want)
    assert_same_state(est, reference)


def test_state_round_trips_between_the_paths(blocks):
    """get_state after a block, set_state into a fresh estimator, and either path goes on
    as the estimator itself would."""
    block = blocks[2]
    first, rest = part(block, 0, 400), part(block, 400, block.size)
    a = create()
    a.update_samples(first)
    b, c = create(), create()
    b.set_state(a.get_state())
    c.set_state(a.get_state())
    got_a = np.column_stack(a.update_samples(rest).estimates).astype(float)
    got_b = np.column_stack(b.update_samples(rest).estimates).astype(float)
    _, got_c = reference_run(rest, c)
    np.testing.assert_array_equal(got_b, got_a)  # the same kernel from the same state
    assert_same_estimates(got_c, got_a)
    assert_same_state(c, a)


def test_the_kernel_as_python_gives_the_bits_of_the_compiled_kernel(blocks):
    """The kernel's Python functions (``as_python``) and numba's compilation of them, on the
    start of a run and a dropout."""
    block = blocks[2]
    pieces = (part(block, 0, 12), part(block, 448, 460))
    outs = []
    for python in (False, True):
        est = create()
        with as_python(python):
            outs.append([np.column_stack(est.update_samples(p).estimates) for p in pieces])
        outs[-1].append(est.get_state())
    for got, want in zip(outs[1][:2], outs[0][:2], strict=True):
        np.testing.assert_array_equal(got, want)
    for key, value in outs[0][2].items():
        np.testing.assert_array_equal(outs[1][2][key], value, err_msg=key)


@pytest.mark.parametrize(("theta_f22", "squarings"), [(1.0, 0), (10.0, 2), (100.0, 5)])
def test_the_transition_with_many_squarings_is_the_reference(blocks, theta_f22, squarings):
    """A stiffer lateral contact needs more squarings (s = 5: the sensitivities as matrices,
    not as vectors through the sub-steps): ξ⁻, the Jacobian [Φ, ∂ξ⁻/∂θ] and Q_d of the
    kernel against ``estimators.ekf._transition`` (scipy's ``expm`` of the whole matrices).

    Q_d is compared up to s = 2 only: the Van Loan matrix holds ``e^(−AT)``, which grows as
    ``e^(|λ| T)`` with the stiff eigenvalues, and at θ_f22 = 100 neither exponential gives
    Q_d to more than a few digits."""
    est = create()
    est.update_samples(part(blocks[2], 0, 300))
    c, state, w = kernel_constants(est.settings), est._kernel_state(), EK.work()
    state.x[N_DYN + 1] = theta_f22
    d = c.balance
    AB = np.hstack((c.A0, c.B)) + np.tensordot(state.x[N_DYN:], c.dA, axes=1)
    Z = AB * c.coef[EK.COEF_T] * (d[None, :] / d[:N_DYN, None])
    assert EK._squarings(np.max(np.sum(np.abs(Z), axis=0))) == squarings
    # torque, N m; body velocity at the axle, m/s; the front wheelset on a 1500 m, 7° curve
    # (κ 1/m, θ_c rad, x_a κ): the θ-dependent curving inputs enter the sensitivities
    x_a = VEHICLE.body.semi_wheelbase_m
    w.v[:] = (850.0, 0.02, 1.0 / 1500.0, 0.122173, x_a / 1500.0)
    assert EK._transition(c, state, w)
    settings = est.settings
    xi, J, Q = _transition(
        _model(settings), state.x[N_DYN:], state.x[:N_DYN], w.v, settings.sample_period_s
    )
    for got, want in ((w.xi, xi), (w.J, J)) + (((w.dyn[EK.DYN_QD], Q),) if squarings < 4 else ()):
        np.testing.assert_allclose(got, want, rtol=0.0, atol=RTOL * np.max(np.abs(want)))


def test_identifiability_snapshots_are_the_diagnostics_at_those_samples(blocks):
    block = blocks[2]
    every = 97
    reference = create()
    want = []
    for k in range(block.size):
        reference.update(block.sample(k))
        if (k + 1) % every == 0:
            d = reference.diagnostics()
            want.append((d["condition_number"], d["min_information"]))
    compiled = create()
    got = compiled.update_samples(part(block, 0, 500), snapshot_every=every).identifiability
    got2 = compiled.update_samples(part(block, 500, block.size), snapshot_every=every)
    got = np.concatenate((got, got2.identifiability))
    assert got.shape == (block.size // every, 2)
    np.testing.assert_allclose(got, np.array(want), rtol=1e-8)


def test_an_empty_block_changes_nothing():
    est = create()
    before = est.get_state()
    empty = WheelsetBlock.of(yaw_rate_rad_s=np.empty(0), torque_N_m=np.empty(0))
    out = est.update_samples(empty, snapshot_every=30)
    assert out.estimates.valid.size == 0 and out.identifiability.shape == (0, 2)
    after = est.get_state()
    assert before.keys() == after.keys()
    for key, value in before.items():
        np.testing.assert_array_equal(after[key], value)
