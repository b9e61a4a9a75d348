"""The parts every estimator lane shares (estimators.lanes): one scheduler, one bank, the same
decisions in the closed loop, the block replay and the per-sample replay."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from estimators import registry
from estimators.base import ContactEstimate, WheelsetSample
from estimators.lanes import EstimatorBank, GainScheduler, wheelset_block
from railsim.control import GainGuard, LqrWeights, Refusal
from railsim.controllers import make_controller
from railsim.params import NOMINAL_CONTACT, RunSettings, VehicleParams
from railsim.run import record_run
from railsim.simulate import simulate
from replay.engine import Replayer, ReplaySettings
from replay.reader import iter_streams, read_streams


class OnlyUpdate:
    """A user variant that implements the base protocol only (no block method, no
    diagnostics): the registered estimator ``inner`` seen through ``update`` alone."""

    def __init__(self, inner: Any) -> None:
        self._inner = inner

    def update(self, sample: WheelsetSample) -> ContactEstimate:
        return self._inner.update(sample)

    @property
    def estimate(self) -> ContactEstimate:
        return self._inner.estimate

    def reset(self) -> None:
        self._inner.reset()

    def get_state(self) -> dict[str, Any]:
        return self._inner.get_state()

    def set_state(self, state: dict[str, Any]) -> None:
        self._inner.set_state(state)


@pytest.fixture
def only_update():
    """``lae-vff`` registered as a variant with nothing but ``update``."""
    name = "test-only-update"
    registry.register(name, lambda **kw: OnlyUpdate(registry.create("lae-vff", **kw)))
    yield name
    registry.unregister(name)


def _guard(model: int = 1) -> GainGuard:
    """A guard with the nominal design in force, as the controller and the replay start."""
    guard = GainGuard(
        model=model,
        vehicle=VehicleParams(),
        sample_period_s=1 / 300,
        weights=LqrWeights.paper(model),
    )
    c = NOMINAL_CONTACT
    assert guard.propose(((c.f11_N, c.f22_N, c.conicity),)).accepted
    return guard


def _estimates(n: int, seed: int) -> np.ndarray:
    """(1, n, 5) estimates: plausible, some not valid, some non-physical."""
    rng = np.random.default_rng(seed)
    est = np.empty((1, n, 5))
    est[0, :, 0] = rng.uniform(5e6, 9e6, n)
    est[0, :, 1] = rng.uniform(5e6, 9e6, n)
    est[0, :, 2] = 0.5 * (est[0, :, 0] + est[0, :, 1])
    est[0, :, 3] = rng.uniform(0.1, 0.4, n)
    est[0, :, 4] = rng.random(n) > 0.2
    est[0, rng.random(n) < 0.1, 0] = -1.0
    return est


def _as_estimates(rows: np.ndarray) -> list[ContactEstimate]:
    return [ContactEstimate(*map(float, r[:4]), bool(r[4] > 0.5)) for r in rows]


@pytest.mark.parametrize("every", [1, 3, 7])
def test_the_scheduler_decides_the_same_sample_by_sample_in_blocks_and_over_a_block(every):
    est = _estimates(600, seed=every)
    one, blocks, ahead = (GainScheduler(_guard(), every) for _ in range(3))
    gains = []
    for k in range(est.shape[1]):
        one.after_sample(_as_estimates(est[:, k]))
        gains.append(one.guard.K.copy())
    k = 0
    rng = np.random.default_rng(0)
    while k < est.shape[1]:  # blocks of random length that end at or before a re-design
        n = min(int(rng.integers(1, blocks.until_redesign() + 1)), est.shape[1] - k)
        blocks.after_block(n, _as_estimates(est[:, k + n - 1]))
        k += n
    decided = []
    for a, b in ((0, 13), (13, 14), (14, 320), (320, 600)):  # the replay's windows
        decided += [(a + r, o, K) for r, o, K in ahead.over_block(est[:, a:b])]
    expected = one.decisions
    assert len(expected) == est.shape[1] // every
    assert [d.sample for d in expected] == list(range(every - 1, est.shape[1], every))
    assert blocks.decisions == expected and ahead.decisions == expected
    assert [(r, o) for r, o, _ in decided] == [(d.sample, d.outcome) for d in expected]
    # the gain after each decision is the one in force from the next sample on
    for r, _, K in decided:
        np.testing.assert_array_equal(K, gains[r])
    assert one.not_ready == blocks.not_ready == ahead.not_ready > 0
    refusals = {d.outcome.refusal for d in expected}
    assert {None, Refusal.NOT_VALID, Refusal.NON_PHYSICAL} <= refusals
    assert one.samples == blocks.samples == ahead.samples == est.shape[1]


def test_a_block_past_the_next_redesign_is_refused():
    s = GainScheduler(_guard(), 5)
    s.after_block(3, [ContactEstimate(7e6, 7e6, 7e6, 0.2, False)])
    with pytest.raises(ValueError, match=r"1 … 2 samples"):
        s.after_block(3, [ContactEstimate(7e6, 7e6, 7e6, 0.2, False)])
    with pytest.raises(ValueError, match="redesign_every"):
        GainScheduler(_guard(), 0)


@pytest.fixture(scope="module")
def self_tuning_run(tmp_path_factory):
    """A Model 2 self-tuning run with ``structured-vff-fast`` (the simulator runs the stretches
    between re-designs in its compiled loop), and its log."""
    path = tmp_path_factory.mktemp("lanes") / "st.mcap"
    s = RunSettings(model=2, duration_s=6.0, seed=5)
    c = make_controller("self-tuning", estimator="structured-vff-fast")
    record_run(s, c, path, controller_name="self-tuning")
    return path, c


def _replayed(path, name: str, window_s: float | None = None) -> Replayer:
    settings = ReplaySettings(estimators=(name,))
    windows = [read_streams(path)] if window_s is None else iter_streams(path, window_s=window_s)
    replayer = None
    for w in windows:
        replayer = replayer or Replayer(settings, w.wheelsets, w.sample_rate_hz)
        replayer.feed(w)
    return replayer


def test_closed_loop_block_replay_and_per_sample_replay_decide_the_same(self_tuning_run):
    path, controller = self_tuning_run
    closed = controller.scheduler.decisions
    assert controller.compiled_samples > 0  # the loop did run in blocks
    assert sum(d.outcome.accepted for d in closed) > 10
    block = _replayed(path, "structured-vff-fast").lanes[0].scheduler.decisions
    windowed = _replayed(path, "structured-vff-fast", window_s=0.7).lanes[0].scheduler.decisions
    assert block == closed and windowed == closed


def test_a_variant_with_only_update_replays_and_closes_the_loop(self_tuning_run, only_update):
    path, _ = self_tuning_run
    reference = _replayed(path, "lae-vff", window_s=0.7)
    variant = _replayed(path, only_update, window_s=0.7)
    assert variant.lanes[0].scheduler.decisions == reference.lanes[0].scheduler.decisions
    a = reference.lanes[0].bank.estimates
    b = variant.lanes[0].bank.estimates
    assert a == b
    # the closed loop: sample by sample through update, the same run as the built-in's
    s = RunSettings(model=1, duration_s=3.0, seed=8)
    runs = [
        simulate(s, make_controller("self-tuning", estimator=name))
        for name in ("lae-vff", only_update)
    ]
    np.testing.assert_array_equal(runs[0].u, runs[1].u)
    np.testing.assert_array_equal(
        runs[0].records["/front/estimate"], runs[1].records["/front/estimate"]
    )


@pytest.mark.parametrize("name", ["lae-vff", "structured-vff-fast", "ekf"])
def test_the_bank_gives_the_same_estimates_and_identifiability_whichever_way(name):
    """A block estimator in one call, the same through ``update`` alone and sample by sample:
    equal estimates, and the identifiability at every snapshot equal to ``diagnostics()``
    taken sample by sample."""
    s = RunSettings(model=1, duration_s=2.0, seed=3)
    r = simulate(s, make_controller("nominal"))
    vehicle, fs = s.vehicle, s.sample_rate_hz
    blocks = [wheelset_block(r.t_s, r.z, 0, r.u[:, 0], np.nan)]
    n = blocks[0].size
    whole = EstimatorBank(name, ("front",), vehicle, fs)
    est, ident = whole.update_blocks(blocks, snapshot_every=40)
    one = EstimatorBank(name, ("front",), vehicle, fs)
    rows, diag = [], []
    for k in range(n):
        rows.append(np.array(one.update([blocks[0].sample(k)])[0], dtype=float))
        if (k + 1) % 40 == 0:
            diag.append(one.diagnostics()[0])
    np.testing.assert_allclose(est[0], np.array(rows), rtol=1e-12, atol=0)
    np.testing.assert_allclose(ident[0], np.array(diag), rtol=1e-9)
    assert ident[0].shape == (n // 40, 2) and whole.samples == one.samples == n


@pytest.mark.parametrize("name", ["ekf", "structured-lse", "lae-vff"])
def test_the_bank_keeps_the_standard_errors_of_its_last_call_whichever_way(name):
    """``standard_errors`` after ``update`` (one sample) and after ``update_block`` (a block)
    are those ``update_blocks`` returns for the same samples (NaN for an estimator without
    them): what a driver that keeps them, call by call, puts together."""
    s = RunSettings(model=1, duration_s=1.0, seed=4)
    r = simulate(s, make_controller("nominal"))
    vehicle, fs = s.vehicle, s.sample_rate_hz
    blocks = [wheelset_block(r.t_s, r.z, 0, r.u[:, 0], np.nan)]
    _, _, want = EstimatorBank(name, ("front",), vehicle, fs).update_blocks(
        blocks, standard_errors=True
    )
    bank = EstimatorBank(name, ("front",), vehicle, fs)
    assert bank.standard_errors.shape == (1, 0, 3)
    kept = []
    for k in range(50):
        bank.update([blocks[0].sample(k)])
        kept.append(bank.standard_errors)
    bank.update_block(r.t_s[50:], r.z[50:], r.u[50:], [0], [np.nan])
    kept.append(bank.standard_errors)
    got = np.concatenate(kept, axis=1)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=0)
    assert np.isfinite(want).any() == (name != "lae-vff")


#: every estimator the project registers
ALL_ESTIMATORS = tuple(n for n in registry.available() if registry.is_builtin(n))


@pytest.fixture
def reference_of():
    """``reference_of(name)``: ``name`` registered again with nothing but ``update`` (each
    built-in's readable reference path), under a name of its own."""
    names = []

    def register(name: str) -> str:
        ref = f"test-reference-{name}"
        registry.register(ref, lambda **kw: OnlyUpdate(registry.create(name, **kw)))
        names.append(ref)
        return ref

    yield register
    for ref in names:
        registry.unregister(ref)


def _faults():
    from railsim import faults as F

    return (
        F.Dropout("front.yaw_rate", 0.8, 0.9),
        F.Spikes("front.lateral_displacement", rate_hz=4.0, size=0.01, start_s=1.0, end_s=2.0),
        F.TorqueSaturation("front.torque", limit_N_m=15e3, start_s=0.5),
    )


@pytest.mark.parametrize("model", [1, 2])
@pytest.mark.parametrize("name", ALL_ESTIMATORS)
def test_compiled_equals_the_reference_in_the_closed_loop_and_in_replay(
    name, model, reference_of, tmp_path
):
    """Each registered estimator's fastest path (compiled blocks) against its ``update``
    (the reference), in the self-tuning loop and replaying the same log, with faults.

    The paper's estimators give the same bits (the same arithmetic). The structured kernels
    sum their FIR windows in index order where the reference uses BLAS, and the EKF kernel
    computes its exponentials by its own Padé; the estimators amplify those last-bit
    differences (docs/structured.md), most after a dropout or spikes: measured on these runs,
    at most 1.5e−13 relative on Model 1 for all but structured-vff-adaptive (3.2e−11), and up
    to 2.9e−10 on Model 2 (structured-vff), 7.7e−11 for the EKF. Hence 1e−9 here; the
    kernels' own tests hold 1e−12 on fault-free runs. The fused estimator weighs its members
    by their standard errors, whose differences are larger than the estimates' (2.4e−9 on
    Model 2): 1e−8 for it."""
    rtol = 1e-8 if name == "fused" else 1e-9
    s = RunSettings(model=model, duration_s=2.5, seed=6, faults=_faults())
    ref = reference_of(name)
    fast = simulate(s, make_controller("self-tuning", estimator=name))
    slow = simulate(s, make_controller("self-tuning", estimator=ref))
    for ws in s.wheelsets:
        a, b = fast.records[f"/{ws}/estimate"], slow.records[f"/{ws}/estimate"]
        np.testing.assert_array_equal(a[:, 4], b[:, 4])
        np.testing.assert_allclose(a[:, :4], b[:, :4], rtol=rtol, atol=0)
    # replay of one log
    path = tmp_path / "run.mcap"
    record_run(s, make_controller("oracle"), path, controller_name="oracle")
    streams = read_streams(path)
    tables = []
    for n in (name, ref):
        replayer = Replayer(ReplaySettings(estimators=(n,)), streams.wheelsets, 300.0)
        tables.append(replayer.feed(streams)[0])
    for column in ("f11_hat_N", "f22_hat_N", "conicity_hat"):
        np.testing.assert_allclose(tables[0][column], tables[1][column], rtol=rtol, atol=0)
    np.testing.assert_array_equal(tables[0]["valid"], tables[1]["valid"])
