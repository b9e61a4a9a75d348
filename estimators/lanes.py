"""The parts every estimator lane shares: the self-tuning controller in the closed loop and the
replay of a log run the same ones, so that a replay of a self-tuning run through its own
estimator reproduces the recorded estimates and re-designs sample for sample.

- :func:`wheelset_sample`, :func:`wheelset_block` — one wheelset's sample (or block of samples)
  from the measured stabilisable state;
- :class:`StuckChannels` — a channel that repeats the very same value is masked (NaN);
- :class:`EstimatorBank` — one independent estimator instance per wheelset;
- :class:`GainScheduler` — the re-design schedule and its decisions: every ``redesign_every``
  samples it proposes the gain the latest estimates imply to railsim's
  :class:`~railsim.control.GainGuard`, which refuses a non-physical estimate or an unstable
  sampled design and keeps the last good gain. It owns the sample count; sample by sample
  (:meth:`GainScheduler.after_sample`), over a block that ends at or before a re-design
  (:meth:`GainScheduler.after_block`, the closed loop's compiled stretches) and over any block
  whose estimates are known in advance (:meth:`GainScheduler.over_block`, the replay) it makes
  the same decisions.
"""

from __future__ import annotations

import array
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from estimators import registry
from estimators.base import (
    BlockEstimator,
    ContactEstimate,
    CovarianceEstimator,
    DeferredDiagnosticsEstimator,
    DiagnosableEstimator,
    Estimator,
    SampleBlockEstimator,
    SnapshotBlockEstimator,
    WheelsetBlock,
    WheelsetSample,
)
from estimators.paper_lif import information_diagnostics_many
from estimators.tolerance import relative_bounds, widened
from railsim.control import ACCEPTED, GainGuard, GuardOutcome, Refusal
from railsim.models import BODY_OFFSET
from railsim.params import SensorNoise, VehicleParams

#: Re-design rate when none is given. The paper's K(t) follows the estimates continuously but
#: its rate is not stated; the estimates move by well under 1 % in 0.1 s (the fastest memory,
#: μ1 = 0.8, is about 4.5 s), so 10 Hz is used, and ``redesign_hz = fs`` gives per-sample.
DEFAULT_REDESIGN_HZ = 10.0
#: Identical consecutive readings after which a channel counts as stuck (17 ms at 300 Hz).
DEFAULT_STUCK_AFTER = 5
#: The protective actions an estimator may count (attributes of the built-in ones): samples
#: skipped, P reset or its trace clamped, EKF channel-samples gated out and failed updates.
COUNTERS = (
    "skipped",
    "held",
    "covariance_resets",
    "covariance_clamps",
    "rejected",
    "recoveries",
)


def wheelset_sample(
    t_s: float,
    z: np.ndarray,
    offset: int,
    torque: float,
    axle_position_m: float = math.nan,
    curve: tuple[float, float] = (math.nan, math.nan),
) -> WheelsetSample:
    """The sample of one wheelset from the measured stabilisable state ``z``.

    ``z`` of Model 2 also holds the body's states (from ``BODY_OFFSET``): they go into the
    sample's ``body_*`` fields, with the axle position ``x_a`` (+l_B front, −l_B rear).
    ``curve`` is the track's (curvature 1/m, cant rad) at the wheelset, if known.
    """
    has_body = z.shape[0] >= BODY_OFFSET + 4
    body = z[BODY_OFFSET : BODY_OFFSET + 4] if has_body else np.full(4, math.nan)
    return WheelsetSample(
        t_s=t_s,
        yaw_rate_rad_s=float(z[offset + 2]),
        torque_N_m=float(torque),
        lateral_displacement_m=float(z[offset + 1]),
        lateral_velocity_m_s=float(z[offset]),
        yaw_angle_rad=float(z[offset + 3]),
        body_lateral_velocity_m_s=float(body[0]),
        body_lateral_displacement_m=float(body[1]),
        body_yaw_rate_rad_s=float(body[2]),
        body_yaw_angle_rad=float(body[3]),
        curvature_1_m=float(curve[0]),
        cant_rad=float(curve[1]),
        axle_position_m=float(axle_position_m) if has_body else math.nan,
    )


def wheelset_block(
    t_s: np.ndarray,
    z: np.ndarray,
    offset: int,
    torque: np.ndarray,
    axle_position_m: float,
    curve: np.ndarray | None = None,
) -> WheelsetBlock:
    """:func:`wheelset_sample` of every row of ``z`` (N, n_s), as one :class:`WheelsetBlock`;
    ``curve`` (N, 2) the track's (curvature, cant) at the wheelset, if known."""
    has_body = z.shape[1] >= BODY_OFFSET + 4
    columns = {
        "t_s": t_s,
        "yaw_rate_rad_s": z[:, offset + 2],
        "torque_N_m": torque,
        "lateral_displacement_m": z[:, offset + 1],
        "lateral_velocity_m_s": z[:, offset],
        "yaw_angle_rad": z[:, offset + 3],
    }
    if has_body:
        b = BODY_OFFSET
        columns |= {
            "body_lateral_velocity_m_s": z[:, b],
            "body_lateral_displacement_m": z[:, b + 1],
            "body_yaw_rate_rad_s": z[:, b + 2],
            "body_yaw_angle_rad": z[:, b + 3],
            "axle_position_m": axle_position_m,
        }
    if curve is not None:
        columns |= {"curvature_1_m": curve[:, 0], "cant_rad": curve[:, 1]}
    return WheelsetBlock.of(**columns)


def axle_positions(wheelsets: Sequence[str], vehicle: VehicleParams) -> tuple[float, ...]:
    """x_a of each wheelset: NaN for Model 1's single wheelset, ±l_B for Model 2's two."""
    if len(wheelsets) == 1:
        return (math.nan,)
    l_b = vehicle.body.semi_wheelbase_m
    return tuple(l_b if ws == "front" else -l_b for ws in wheelsets)


class StuckChannels:
    """Marks a channel stuck once it has repeated the very same value ``after`` times in a row
    (a live sensor's noise never repeats a float exactly); its readings are then NaN until it
    changes, so that the estimators skip them (a NaN spoils every window that holds it).

    Parameters
    ----------
    n_channels : width of z.
    after : identical consecutive readings that make a channel stuck (≥ 2).
    """

    def __init__(self, n_channels: int, after: int) -> None:
        if isinstance(after, bool) or not isinstance(after, int) or after < 2:
            raise ValueError(f"stuck_after must be an integer >= 2 samples, got {after!r}")
        self.after = after
        self.last = np.full(n_channels, np.nan)
        self.runs = np.zeros(n_channels, dtype=np.int64)
        self.masked = 0  # channel-samples set to NaN

    def mask(self, z: np.ndarray) -> np.ndarray:
        """``z`` (N, n) with the stuck readings as NaN (a copy when any is); the same for a
        block as sample by sample."""
        z = np.asarray(z, dtype=float)
        if z.shape[0] == 0:
            return z
        # same[j] = z[j] == z[j − 1] (NaN never equals: a dropout ends a run)
        same = np.vstack((z[:1] == self.last, z[1:] == z[:-1]))
        if not same.any():  # every reading differs from the one before: every run is 1
            self.runs = np.ones_like(self.runs)
            self.last = z[-1].copy()
            return z
        j = np.arange(z.shape[0])[:, None]
        # run length: 1 + samples since the last change, or carried on from the last block
        changed_at = np.maximum.accumulate(np.where(same, -1, j), axis=0)
        runs = np.where(changed_at < 0, self.runs + j + 1, j - changed_at + 1)
        self.runs = runs[-1].copy()
        self.last = z[-1].copy()
        stuck = runs >= self.after
        if not stuck.any():
            return z
        self.masked += int(np.count_nonzero(stuck))
        return np.where(stuck, np.nan, z)


#: The ways an estimator takes a block (:func:`_way_of`), fastest first.
_SAMPLES, _SNAPSHOTS, _MANY, _UPDATE = "samples", "snapshots", "many", "update"


def _way_of(est: Estimator) -> str:
    """The fastest block method ``est`` declares (estimators.base)."""
    if isinstance(est, SampleBlockEstimator):
        return _SAMPLES
    if isinstance(est, SnapshotBlockEstimator):
        return _SNAPSHOTS
    if isinstance(est, BlockEstimator):
        return _MANY
    return _UPDATE


#: How an estimator's identifiability is kept between re-designs (:func:`_diagnostics_kind`).
_DEFERRED, _COVARIANCE, _NOW = "deferred", "covariance", "now"


def _diagnostics_kind(est: Estimator) -> str:
    if isinstance(est, DeferredDiagnosticsEstimator):
        return _DEFERRED
    if isinstance(est, CovarianceEstimator):
        return _COVARIANCE
    return _NOW


class EstimatorBank:
    """One independent estimator per wheelset, all of the same registered variant, built with
    the vehicle, the rate and the sensors' noise they are told about
    (:func:`estimators.registry.create`). With ``tolerance`` (vehicle parameter -> the
    fraction of its assumed value it is known to, :mod:`estimators.tolerance`), the standard
    errors the bank hands on are widened by the bias those tolerances allow."""

    def __init__(
        self,
        name: str,
        wheelsets: Sequence[str],
        vehicle: VehicleParams,
        sample_rate_hz: float,
        options: Mapping[str, Any] | None = None,
        sensor_noise: SensorNoise | None = None,
        tolerance: Mapping[str, float] | None = None,
    ) -> None:
        self.name = name
        #: (3,) the relative bias bounds of (f̂11, f̂22, λ̂) the tolerances allow, or None
        bounds = relative_bounds(tolerance)
        self.bias_bounds = bounds if bounds.any() else None
        self.wheelsets = tuple(wheelsets)
        # the estimator's own settings win over what the run or the log says
        told = dict(options or {})
        told.setdefault("sensor_noise", sensor_noise)
        self.estimators: dict[str, Estimator] = {
            ws: registry.guarded(
                name,
                registry.create(name, vehicle=vehicle, sample_rate_hz=sample_rate_hz, **told),
            )
            for ws in self.wheelsets
        }
        # what each estimator declares, looked up once (an isinstance on a protocol is slow)
        self._way = {ws: _way_of(est) for ws, est in self.estimators.items()}
        self._diagnostics_kind = {ws: _diagnostics_kind(est) for ws, est in self.estimators.items()}
        self._diagnosable = {
            ws: isinstance(est, DiagnosableEstimator) for ws, est in self.estimators.items()
        }
        #: samples fed since the bank was built
        self.samples = 0
        #: (n_wheelsets, N, 3) standard errors of (f̂11 in N, f̂22 in N, λ̂) after each sample of
        #: the last :meth:`update` (N = 1), :meth:`update_block` or :meth:`update_blocks`; NaN
        #: for an estimator that gives none (a driver that keeps them keeps them: the bank
        #: holds one call's worth)
        self.standard_errors = np.full((len(self.wheelsets), 0, 3), np.nan)

    def update(self, samples: Sequence[WheelsetSample]) -> tuple[ContactEstimate, ...]:
        """Feed one sample to each wheelset's estimator, in wheelset order.

        A :class:`~estimators.base.SampleBlockEstimator` takes it as a block of one, so that
        sample by sample and block by block give the same bits (its compiled path; its own
        ``update`` is the reference, equal to rounding)."""
        out = []
        se = np.full((len(self.wheelsets), 1, 3), np.nan)
        for i, (ws, sample) in enumerate(zip(self.wheelsets, samples, strict=True)):
            est = self.estimators[ws]
            if self._way[ws] is _SAMPLES:
                result = est.update_samples(WheelsetBlock.of_sample(sample))
                if result.standard_errors is not None:
                    se[i] = result.standard_errors
                out.append(est.estimate)
            else:
                out.append(est.update(sample))
        self.samples += 1
        if self.bias_bounds is not None:
            values = np.array([[[e.f11_hat_N, e.f22_hat_N, e.conicity_hat]] for e in out])
            se = widened(se, values, self.bias_bounds)
        self.standard_errors = se
        return tuple(out)

    @property
    def estimates(self) -> tuple[ContactEstimate, ...]:
        return tuple(self.estimators[ws].estimate for ws in self.wheelsets)

    def update_block(
        self,
        t_s: np.ndarray,
        z: np.ndarray,
        u: np.ndarray,
        offsets: Sequence[int],
        axles: Sequence[float],
        curves: Sequence[np.ndarray | None] | None = None,
    ) -> tuple[np.ndarray, ...]:
        """Feed a block of samples (measured ``z`` (N, n_s), applied ``u`` (N, n_u)) to each
        wheelset's estimator; the estimates after each sample, (N, 5) per wheelset as
        :data:`railsim.topics.ESTIMATE_FIELDS` (:meth:`update_blocks`). ``curves``: per
        wheelset the track's (curvature, cant) (N, 2), if known."""
        curves = curves if curves is not None else (None,) * len(offsets)
        blocks = [
            wheelset_block(t_s, z, o, u[:, i], axles[i], curves[i])
            if self._way[ws] in (_SAMPLES, _UPDATE)
            # an estimator that reads ψ̇ and u only: those two columns, without the checks
            else WheelsetBlock(t_s, z[:, o + 2], u[:, i])
            for ws, i, o in zip(self.wheelsets, range(len(offsets)), offsets, strict=True)
        ]
        return tuple(self.update_blocks(blocks)[0])

    def update_blocks(
        self,
        blocks: Sequence[WheelsetBlock],
        snapshot_every: int = 0,
        standard_errors: bool = False,
    ) -> tuple[np.ndarray, list[np.ndarray]] | tuple[np.ndarray, list[np.ndarray], np.ndarray]:
        """Feed each wheelset's estimator its block (all of one length N).

        Each estimator takes it the fastest way it declares: a
        :class:`~estimators.base.SampleBlockEstimator` or
        :class:`~estimators.base.SnapshotBlockEstimator` in one call, a
        :class:`~estimators.base.BlockEstimator` in one call per stretch between snapshots,
        any other sample by sample — the same numbers whichever way.

        Returns
        -------
        (estimates, identifiability) : estimates (n_wheelsets, N, 5) after each sample, as
        :data:`railsim.topics.ESTIMATE_FIELDS`; per wheelset, (M, 2)
        ``(condition_number, min_information)`` after every sample whose 1-based index since
        the bank was built is a multiple of ``snapshot_every`` (M = 0 when it is 0), as
        :meth:`diagnostics` then. With ``standard_errors``, a third value: (n_wheelsets, N, 3)
        standard errors of (f̂11 in N, f̂22 in N, λ̂) after each sample
        (:attr:`~estimators.base.BlockOutput.standard_errors`), NaN for an estimator that
        gives none.
        """
        n = blocks[0].size
        out = np.empty((len(self.wheelsets), n, 5))
        se = np.full((len(self.wheelsets), n, 3), np.nan)
        identifiability = []
        ends = (
            np.arange(snapshot_every - 1 - self.samples % snapshot_every, n, snapshot_every)
            if snapshot_every
            else np.empty(0, dtype=np.int64)
        )
        for i, (ws, block) in enumerate(zip(self.wheelsets, blocks, strict=True)):
            est = self.estimators[ws]
            if block.size != n:
                raise ValueError(f"the blocks differ in length: {block.size} and {n}")
            way = self._way[ws]
            if way is _SAMPLES:
                result = est.update_samples(block, snapshot_every=snapshot_every)
                out[i] = np.column_stack(result.estimates)
                identifiability.append(np.asarray(result.identifiability, dtype=float))
                if result.standard_errors is not None:
                    se[i] = result.standard_errors
                continue
            if way is _SNAPSHOTS:
                e, snaps = est.update_block(
                    block.yaw_rate_rad_s, block.torque_N_m, snapshot_every=snapshot_every
                )
                out[i] = np.column_stack(e)
                identifiability.append(np.column_stack(information_diagnostics_many(snaps)))
                continue
            # in stretches that end on a snapshot, so that diagnostics() is taken there
            values, a = [], 0
            for b in (*(ends + 1).tolist(), n):
                if b > a:
                    out[i, a:b] = self._update_stretch(est, way, block, a, b)
                if len(values) < ends.size:
                    values.append(self._diagnostics_of(ws))
                a = b
            identifiability.append(np.array(values, dtype=float).reshape(-1, 2))
        self.samples += n
        if self.bias_bounds is not None:
            se = widened(se, out[:, :, [0, 1, 3]], self.bias_bounds)
        self.standard_errors = se
        if standard_errors:
            return out, identifiability, se
        return out, identifiability

    @staticmethod
    def _update_stretch(
        est: Estimator, way: str, block: WheelsetBlock, a: int, b: int
    ) -> np.ndarray:
        """Samples ``a:b`` of ``block`` through ``est``; (b − a, 5) estimates."""
        if way is _MANY:
            e = est.update_many(block.yaw_rate_rad_s[a:b], block.torque_N_m[a:b])
            return np.column_stack(e)
        columns = [block.column(name)[a:b] for name in WheelsetSample._fields[:-1]]
        x_a = float(block.axle_position_m)
        return np.array(
            [
                est.update(WheelsetSample(*map(float, values), axle_position_m=x_a))
                for values in zip(*columns, strict=True)
            ],
            dtype=float,
        ).reshape(-1, 5)

    def counters(self) -> tuple[dict[str, int], ...]:
        """The :data:`COUNTERS` each wheelset's estimator has, by name."""
        return tuple(
            {
                name: int(getattr(self.estimators[ws], name))
                for name in COUNTERS
                if isinstance(getattr(self.estimators[ws], name, None), int)
            }
            for ws in self.wheelsets
        )

    def diagnostics_record(self) -> tuple[Any, ...]:
        """What :meth:`diagnostics` needs, taken now and decomposed later by
        :meth:`decompose`: per wheelset the estimator's ``diagnostics_record()`` where it
        defers its diagnostics, a copy of P from ``information_covariance()`` where it has
        one, else its ``(condition_number, min_information)``."""
        out: list[Any] = []
        for ws in self.wheelsets:
            kind = self._diagnostics_kind[ws]
            if kind is _DEFERRED:
                out.append(self.estimators[ws].diagnostics_record())
            elif kind is _COVARIANCE:
                out.append(self.estimators[ws].information_covariance())
            else:
                out.append(self._diagnostics_of(ws))
        return tuple(out)

    def decompose(
        self, records: Sequence[tuple[Any, ...]]
    ) -> list[tuple[tuple[float, float], ...]]:
        """:meth:`diagnostics` at each of ``records`` (:meth:`diagnostics_record`), those of
        one wheelset decomposed in one batch (the same numbers as one at a time)."""
        if not records:
            return []
        columns = []
        for i, ws in enumerate(self.wheelsets):
            items = [r[i] for r in records]
            kind = self._diagnostics_kind[ws]
            if kind is _DEFERRED:
                values = np.asarray(self.estimators[ws].diagnostics_many(items), dtype=float)
                items = [(float(c), float(m)) for c, m in values.reshape(-1, 2)]
            elif kind is _COVARIANCE:
                cond, info = information_diagnostics_many(np.stack(items))
                items = list(zip(cond.tolist(), info.tolist(), strict=True))
            columns.append(items)
        return [tuple(col[j] for col in columns) for j in range(len(records))]

    def _diagnostics_of(self, ws: str) -> tuple[float, float]:
        d = self.estimators[ws].diagnostics() if self._diagnosable[ws] else {}
        return (
            float(d.get("condition_number", math.nan)),
            float(d.get("min_information", math.nan)),
        )

    def diagnostics(self) -> tuple[tuple[float, float], ...]:
        """``(condition_number, min_information)`` of each wheelset's estimator, from its
        optional ``diagnostics()`` method (NaN, NaN for a variant without one)."""
        return tuple(self._diagnostics_of(ws) for ws in self.wheelsets)


#: The outcomes a decision is stored as (its index): accepted, then each refusal.
_OUTCOMES: tuple[Refusal | None, ...] = (None, *Refusal)


@dataclass(frozen=True)
class Decision:
    """What the scheduler decided at one re-design sample.

    Attributes
    ----------
    sample : 0-based index of the re-design sample since the scheduler started; the gain of an
        accepted design is in force from the next sample on.
    outcome : the guard's :class:`~railsim.control.GuardOutcome` (``Refusal.NOT_VALID``: an
        estimate was not valid, nothing was proposed).
    """

    sample: int
    outcome: GuardOutcome


class GainScheduler:
    """Re-design every ``redesign_every`` samples from the latest valid estimates.

    The re-design samples are those whose 1-based count since the start is a multiple of
    ``redesign_every``. The scheduler counts the samples itself, whichever way they come; its
    decisions are kept (:attr:`decisions`, one :class:`Decision` per re-design sample, stored
    in 9 bytes each) and counted in :attr:`not_ready` (re-designs that waited for valid
    estimates).

    Parameters
    ----------
    guard : designs and checks every proposed gain; holds the gain in force.
    redesign_every : samples between re-designs (≥ 1; :func:`redesign_every`).
    """

    def __init__(self, guard: GainGuard, redesign_every: int) -> None:
        if isinstance(redesign_every, bool) or not isinstance(redesign_every, int | np.integer):
            raise TypeError(f"redesign_every must be an integer, got {redesign_every!r}")
        if redesign_every < 1:
            raise ValueError(f"redesign_every must be ≥ 1 sample, got {redesign_every!r}")
        self.guard = guard
        self.redesign_every = int(redesign_every)
        self._samples = 0
        self.not_ready = 0
        self._decided_at = array.array("q")  # sample of each decision
        self._decided = array.array("b")  # its outcome: _OUTCOMES index

    @property
    def samples(self) -> int:
        """Samples counted since the start."""
        return self._samples

    def until_redesign(self) -> int:
        """Samples up to and including the next re-design sample (1 … ``redesign_every``)."""
        return self.redesign_every - self._samples % self.redesign_every

    def redesign_positions(self, n: int) -> np.ndarray:
        """Indices, within the next ``n`` samples, of the re-design samples."""
        return np.arange(self.until_redesign() - 1, n, self.redesign_every)

    def _decide(self, sample: int, estimates: Sequence[ContactEstimate]) -> GuardOutcome:
        if not all(e.valid for e in estimates):
            self.not_ready += 1
            outcome = GuardOutcome(False, Refusal.NOT_VALID)
        else:
            outcome = self.guard.propose(
                tuple((e.f11_hat_N, e.f22_hat_N, e.conicity_hat) for e in estimates)
            )
        self._decided_at.append(sample)
        self._decided.append(_OUTCOMES.index(outcome.refusal))
        return outcome

    @property
    def decisions(self) -> list[Decision]:
        """Every decision so far, in order."""
        return [
            Decision(k, ACCEPTED if c == 0 else GuardOutcome(False, _OUTCOMES[c]))
            for k, c in zip(self._decided_at, self._decided, strict=True)
        ]

    def after_sample(self, estimates: Sequence[ContactEstimate]) -> GuardOutcome | None:
        """Count one sample, whose estimates are ``estimates``; on a re-design sample, propose
        their gain.

        Returns
        -------
        None when this is not a re-design sample, else the :class:`GuardOutcome`
        (``Refusal.NOT_VALID`` when an estimate is not valid: nothing is proposed).
        """
        return self.after_block(1, estimates)

    def after_block(self, n: int, estimates: Sequence[ContactEstimate]) -> GuardOutcome | None:
        """Count ``n`` samples that end at or before the next re-design sample, the last with
        the estimates ``estimates``; if they end on it, propose their gain (as
        :meth:`after_sample` would on its last sample)."""
        if not 1 <= n <= self.until_redesign():
            raise ValueError(
                f"a block must hold 1 … {self.until_redesign()} samples (up to the next "
                f"re-design), got {n}"
            )
        self._samples += n
        if self._samples % self.redesign_every:
            return None
        return self._decide(self._samples - 1, estimates)

    def over_block(self, estimates: np.ndarray) -> list[tuple[int, GuardOutcome, np.ndarray]]:
        """Count a block of samples whose estimates are known in advance (a replay: the
        estimators never see the gain), deciding at each re-design sample in it.

        Parameters
        ----------
        estimates : (n_wheelsets, N, 5) the estimates after each sample, as
            :data:`railsim.topics.ESTIMATE_FIELDS` (f11, f22, f_wheel, λ, valid).

        Returns
        -------
        ``(index in the block, outcome, gain in force after it)`` of each re-design sample, in
        order: the same decisions as :meth:`after_sample` sample by sample.
        """
        n = estimates.shape[1]
        out = []
        for r in self.redesign_positions(n).tolist():
            rows = estimates[:, r]
            # the estimates as the per-sample path sees them (valid: a boolean)
            at = tuple(ContactEstimate(*map(float, row[:4]), bool(row[4] > 0.5)) for row in rows)
            outcome = self._decide(self._samples + r, at)
            out.append((r, outcome, self.guard.K))
        self._samples += n
        return out


def redesign_every(sample_rate_hz: float, redesign_hz: float) -> int:
    """Samples between re-designs, ``round(fs / redesign_hz)``, at least 1."""
    if not (np.isfinite(redesign_hz) and redesign_hz > 0):
        raise ValueError(f"redesign_hz must be positive, got {redesign_hz!r}")
    return max(1, round(sample_rate_hz / redesign_hz))
