"""The self-tuning LQR: one estimator per wheelset, an LQR re-designed from their estimates.

The two parts are the engine the replay uses too, so a replay of a self-tuning run through its
own estimator reproduces the recorded estimates sample for sample:

- :class:`EstimatorBank` — one independent estimator instance per wheelset, fed (ψ̇, u) and the
  measured states at every sample;
- :class:`GainScheduler` — every ``redesign_every`` samples, proposes the gain the latest
  estimates imply to railsim's :class:`~railsim.control.GainGuard`, which refuses a
  non-physical estimate or an unstable sampled design and keeps the last good gain.

The controller plugs into railsim through the ``railsim.controllers`` entry point
(``railsim simulate --controller self-tuning --estimator lae-vff``); railsim never imports it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from estimators import registry
from estimators.base import (
    BlockEstimator,
    ContactEstimate,
    CovarianceEstimator,
    DiagnosableEstimator,
    Estimator,
    SampleBlockEstimator,
    WheelsetBlock,
    WheelsetSample,
)
from estimators.paper_lif import information_diagnostics_many
from railsim.control import GainGuard, GuardOutcome, GuardSettings, LqrWeights, Refusal
from railsim.controllers import Channel, Event, GuardedLqr, control_law
from railsim.models import BODY_OFFSET, WHEELSET_OFFSET
from railsim.params import NOMINAL_CONTACT, ContactParams, RunSettings, VehicleParams
from railsim.topics import ESTIMATE, GAIN_TOPIC, gain_fields

#: Re-design rate when none is given. The paper's K(t) follows the estimates continuously but
#: its rate is not stated; the estimates move by well under 1 % in 0.1 s (the fastest memory,
#: μ1 = 0.8, is about 4.5 s), so 10 Hz is used, and ``redesign_hz = fs`` gives per-sample.
DEFAULT_REDESIGN_HZ = 10.0
#: Re-designs whose covariances are kept before they are decomposed in one batch.
IDENTIFIABILITY_BATCH = 256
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
    t_s: float, z: np.ndarray, offset: int, torque: float, axle_position_m: float = math.nan
) -> WheelsetSample:
    """The sample of one wheelset from the measured stabilisable state ``z``.

    ``z`` of Model 2 also holds the body's states (from ``BODY_OFFSET``): they go into the
    sample's ``body_*`` fields, with the axle position ``x_a`` (+l_B front, −l_B rear).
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
        axle_position_m=float(axle_position_m) if has_body else math.nan,
    )


def wheelset_block(
    t_s: np.ndarray, z: np.ndarray, offset: int, torque: np.ndarray, axle_position_m: float
) -> WheelsetBlock:
    """:func:`wheelset_sample` of every row of ``z`` (N, n_s), as one :class:`WheelsetBlock`."""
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


class EstimatorBank:
    """One independent estimator per wheelset, all of the same registered variant."""

    def __init__(
        self,
        name: str,
        wheelsets: Sequence[str],
        vehicle: VehicleParams,
        sample_rate_hz: float,
        options: Mapping[str, Any] | None = None,
    ) -> None:
        self.name = name
        self.wheelsets = tuple(wheelsets)
        self.estimators: dict[str, Estimator] = {
            ws: registry.guarded(
                name,
                registry.create(
                    name, vehicle=vehicle, sample_rate_hz=sample_rate_hz, **dict(options or {})
                ),
            )
            for ws in self.wheelsets
        }
        self._sample_blocks = {
            ws: isinstance(est, SampleBlockEstimator) for ws, est in self.estimators.items()
        }

    def update(self, samples: Sequence[WheelsetSample]) -> tuple[ContactEstimate, ...]:
        """Feed one sample to each wheelset's estimator, in wheelset order.

        A :class:`~estimators.base.SampleBlockEstimator` takes it as a block of one, so that
        sample by sample and block by block give the same bits (its compiled path; its own
        ``update`` is the reference, equal to rounding)."""
        out = []
        for ws, sample in zip(self.wheelsets, samples, strict=True):
            est = self.estimators[ws]
            if self._sample_blocks[ws]:
                est.update_samples(WheelsetBlock.of_sample(sample))
                out.append(est.estimate)
            else:
                out.append(est.update(sample))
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
    ) -> tuple[np.ndarray, ...]:
        """Feed a block of samples (measured ``z`` (N, n_s), applied ``u`` (N, n_u)) to each
        wheelset's estimator; the estimates after each sample, (N, 5) per wheelset as
        :data:`railsim.topics.ESTIMATE_FIELDS`. A :class:`~estimators.base.BlockEstimator` or
        :class:`~estimators.base.SampleBlockEstimator` takes the block in one call (the same
        numbers as sample by sample); any other takes it sample by sample."""
        out = []
        for i, (ws, o) in enumerate(zip(self.wheelsets, offsets, strict=True)):
            est = self.estimators[ws]
            if isinstance(est, BlockEstimator | SampleBlockEstimator):
                if isinstance(est, BlockEstimator):
                    e = est.update_many(z[:, o + 2], u[:, i])
                else:
                    e = est.update_samples(wheelset_block(t_s, z, o, u[:, i], axles[i])).estimates
                rows = np.column_stack(
                    (e.f11_hat_N, e.f22_hat_N, e.f_wheel_hat_N, e.conicity_hat, e.valid)
                ).astype(float)
            else:
                rows = np.array(
                    [
                        est.update(wheelset_sample(float(t), z[j], o, float(u[j, i]), axles[i]))
                        for j, t in enumerate(t_s)
                    ],
                    dtype=float,
                ).reshape(-1, 5)
            out.append(rows)
        return tuple(out)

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
        :func:`diagnostics_of`: per wheelset a copy of P from ``information_covariance()``
        where the estimator has one, else its ``(condition_number, min_information)``."""
        out: list[Any] = []
        for ws in self.wheelsets:
            est = self.estimators[ws]
            if isinstance(est, CovarianceEstimator):
                out.append(est.information_covariance())
            else:
                out.append(self._diagnostics_of(est))
        return tuple(out)

    @staticmethod
    def _diagnostics_of(est: Estimator) -> tuple[float, float]:
        d = est.diagnostics() if isinstance(est, DiagnosableEstimator) else {}
        return (
            float(d.get("condition_number", math.nan)),
            float(d.get("min_information", math.nan)),
        )

    def diagnostics(self) -> tuple[tuple[float, float], ...]:
        """``(condition_number, min_information)`` of each wheelset's estimator, from its
        optional ``diagnostics()`` method (NaN, NaN for a variant without one)."""
        return tuple(self._diagnostics_of(self.estimators[ws]) for ws in self.wheelsets)


def diagnostics_of(
    records: Sequence[tuple[Any, ...]],
) -> list[tuple[tuple[float, float], ...]]:
    """:meth:`EstimatorBank.diagnostics` of each :meth:`EstimatorBank.diagnostics_record`, the
    covariances of one wheelset decomposed in one batch (the same numbers as one at a time)."""
    if not records:
        return []
    n_ws = len(records[0])
    columns = []
    for i in range(n_ws):
        items = [r[i] for r in records]
        if isinstance(items[0], np.ndarray):  # one wheelset: one estimator, one kind
            cond, info = information_diagnostics_many(np.stack(items))
            items = list(zip(cond.tolist(), info.tolist(), strict=True))
        columns.append(items)
    return [tuple(col[j] for col in columns) for j in range(len(records))]


class GainScheduler:
    """Re-design every ``redesign_every`` samples from the latest valid estimates."""

    def __init__(self, guard: GainGuard, redesign_every: int) -> None:
        if redesign_every < 1:
            raise ValueError(f"redesign_every must be ≥ 1 sample, got {redesign_every!r}")
        self.guard = guard
        self.redesign_every = redesign_every
        self.samples = 0
        self.not_ready = 0

    def after_sample(self, estimates: Sequence[ContactEstimate]) -> GuardOutcome | None:
        """Count one sample; on a re-design sample, propose a gain.

        Returns
        -------
        None when this is not a re-design sample, else the :class:`GuardOutcome`
        (``Refusal.NOT_VALID`` when an estimate is not valid: nothing is proposed).
        """
        self.samples += 1
        if self.samples % self.redesign_every:
            return None
        if not all(e.valid for e in estimates):
            self.not_ready += 1
            return GuardOutcome(False, Refusal.NOT_VALID)
        return self.guard.propose(
            tuple((e.f11_hat_N, e.f22_hat_N, e.conicity_hat) for e in estimates)
        )


def redesign_every(sample_rate_hz: float, redesign_hz: float) -> int:
    """Samples between re-designs, ``round(fs / redesign_hz)``, at least 1."""
    if not (np.isfinite(redesign_hz) and redesign_hz > 0):
        raise ValueError(f"redesign_hz must be positive, got {redesign_hz!r}")
    return max(1, round(sample_rate_hz / redesign_hz))


class SelfTuningLqr(GuardedLqr):
    """LQR whose gain follows one estimator per wheelset (the paper's S-T LQR).

    Parameters
    ----------
    estimator : registered estimator name (``lse``, ``lae``, ``lae-vff``, a user variant).
    redesign_hz : re-design rate (default :data:`DEFAULT_REDESIGN_HZ`).
    estimator_options : settings passed to the estimator factory.
    initial : contact parameters of the first design, before any estimate (default nominal).
    weights, method, guard, predict_missing : as for
        :class:`~railsim.controllers.GuardedLqr` (``guard`` sets the plausible ranges).
    stuck_after : a channel that repeats the same value this many samples in a row is stuck
        and its readings reach the estimators as NaN (:class:`StuckChannels`; default 5, None
        turns it off). The control law still uses them.

    Notes
    -----
    At sample k the torque u_k = −K z_k uses the gain in force (a missing reading predicted,
    :mod:`railsim.controllers`); then, once the actuator has applied it (``applied``), each
    estimator takes the measured z_k — never a prediction — and the *applied* torque, and, on
    a re-design sample, the guard tries the gain the new estimates imply for the samples from
    k + 1 on. Fed the applied torque, the estimators see the torque that moved the wheelset
    even when the actuator saturates. A driver that never calls ``applied`` gets the same
    through ``step``'s ``u_applied`` (the previous sample's), one sample later. Estimates are
    recorded on ``/<wheelset>/estimate`` and the gain on ``/controller/gain``; re-designs and
    refusals are events.
    """

    def __init__(
        self,
        estimator: str | None = "lae-vff",
        redesign_hz: float | str = DEFAULT_REDESIGN_HZ,
        estimator_options: Mapping[str, Any] | None = None,
        initial: ContactParams = NOMINAL_CONTACT,
        weights: LqrWeights | None = None,
        method: str = "continuous",
        guard: GuardSettings | None = None,
        predict_missing: bool = True,
        stuck_after: int | None = DEFAULT_STUCK_AFTER,
    ) -> None:
        super().__init__(weights, method, guard, predict_missing)
        if stuck_after is not None:
            StuckChannels(1, stuck_after)  # validate early
        self.stuck_after = stuck_after
        self.estimator_name = estimator or "lae-vff"
        registry.resolve(self.estimator_name)
        self.redesign_hz = float(redesign_hz)
        redesign_every(300.0, self.redesign_hz)  # validate early
        self.estimator_options = dict(estimator_options or {})
        self.initial = initial
        self.channels: tuple[Channel, ...] = ()

    def start(self, settings: RunSettings) -> None:
        super().start(settings)
        wheelsets = settings.wheelsets
        self.offsets = [WHEELSET_OFFSET[ws] for ws in wheelsets]
        self.axles = axle_positions(wheelsets, settings.vehicle)
        self.bank = EstimatorBank(
            self.estimator_name,
            wheelsets,
            settings.vehicle,
            settings.sample_rate_hz,
            self.estimator_options,
        )
        self.scheduler = GainScheduler(
            self.guard, redesign_every(settings.sample_rate_hz, self.redesign_hz)
        )
        c = self.initial
        if not self.redesign(0.0, ((c.f11_N, c.f22_N, c.conicity),) * len(wheelsets)):
            raise ValueError(
                f"the initial parameters {c} are refused by the guard: {self.guard.last.reason}"
            )
        n_u, n_s = self.guard.K.shape
        self.channels = tuple(Channel(ESTIMATE.topic(ws), ESTIMATE.fields) for ws in wheelsets) + (
            Channel(GAIN_TOPIC, gain_fields(n_u, n_s)),
        )
        self._record: tuple[np.ndarray, ...] = ()
        self._identifiability_t: list[float] = []
        self._identifiability: list[tuple[tuple[float, float], ...]] = []
        self._identifiability_raw: list[tuple[Any, ...]] = []
        self._pending: tuple[float, np.ndarray, np.ndarray] | None = None
        n_s = self.guard.K.shape[1]
        self.stuck = None if self.stuck_after is None else StuckChannels(n_s, self.stuck_after)
        #: samples the simulator ran in its compiled loop and handed over in blocks
        self.compiled_samples = 0
        self._counters = self.bank.counters()

    def step(self, t_s: float, z: np.ndarray, u_applied: np.ndarray) -> np.ndarray:
        if self._pending is not None:
            # the driver did not call applied(): the previous sample's torque is u_applied
            self.applied(self._pending[0], u_applied)
        K = self.guard.K
        z = np.array(z, dtype=float)
        # Eq. 13 with the gain in force
        u = control_law(K, self.reading(z, u_applied), np.empty(K.shape[0]))
        self._pending = (t_s, z, K)
        return u

    def applied(self, t_s: float, u_applied: np.ndarray) -> None:
        """The actuator applied ``u_applied`` at the sample of the last :meth:`step`: feed the
        estimators, and re-design when due."""
        if self._pending is None:
            raise RuntimeError("applied() needs a step() first")
        t_s, z, K = self._pending
        self._pending = None
        if self.stuck is not None:
            z = self.stuck.mask(z[None, :])[0]
        u = np.asarray(u_applied, dtype=float).reshape(-1)
        estimates = self.bank.update(
            [wheelset_sample(t_s, z, o, u[i], self.axles[i]) for i, o in enumerate(self.offsets)]
        )
        self._after_estimates(t_s, estimates)
        self._record = tuple(np.array(e, dtype=float) for e in estimates) + (K.ravel(),)

    def _after_estimates(self, t_s: float, estimates: Sequence[ContactEstimate]) -> None:
        """Count the sample; on a re-design sample, propose the gain and log the outcome."""
        outcome = self.scheduler.after_sample(estimates)
        if outcome is not None:
            # identifiability at the re-design rate (decomposed when asked for)
            self._identifiability_t.append(t_s)
            self._identifiability_raw.append(self.bank.diagnostics_record())
            if len(self._identifiability_raw) >= IDENTIFIABILITY_BATCH:
                self._decompose()
            self._log_counters(t_s)
            if outcome.accepted:
                rho = self.guard.design.sampled_spectral_radius
                self._events.append(
                    Event(t_s, "redesign", f"gain accepted, sampled |z|max={rho:.4f}")
                )
            elif outcome.refusal is not Refusal.NOT_VALID or self.scheduler.not_ready == 1:
                self._events.append(
                    Event(t_s, "guard", outcome.message(), extra={"refusal": str(outcome.reason)})
                )

    @property
    def identifiability(self) -> list[tuple[float, tuple[tuple[float, float], ...]]]:
        """``(t_s, ((condition_number, min_information) per wheelset))`` at each re-design
        sample (:meth:`EstimatorBank.diagnostics` then)."""
        self._decompose()
        return list(zip(self._identifiability_t, self._identifiability, strict=True))

    def _decompose(self) -> None:
        """The pending covariances of the identifiability record, decomposed in one batch
        (so that the record holds two numbers per wheelset and re-design, not a P)."""
        self._identifiability += diagnostics_of(self._identifiability_raw)
        self._identifiability_raw = []

    def block_gain(self) -> tuple[np.ndarray, int] | None:
        """``(K, n)``: the gain in force and the samples it stays in force for (to the next
        re-design). The simulator may run those samples in its compiled fixed-gain loop and
        hand them to :meth:`observe_block`; the numbers are those of :meth:`step` and
        :meth:`applied` sample by sample."""
        if self._pending is not None:
            return None
        every = self.scheduler.redesign_every
        return self.guard.K, every - self.scheduler.samples % every

    def observe_block(
        self, t_s: np.ndarray, z: np.ndarray, u_applied: np.ndarray
    ) -> tuple[np.ndarray, ...]:
        """Samples run with the gain of :meth:`block_gain` (at most its ``n``): feed the
        estimators the measured ``z`` and applied ``u_applied``, re-design if the block ends
        on a re-design sample, and return the channel values of every sample (as
        :meth:`record` per sample)."""
        n = len(t_s)
        K = self.guard.K
        every = self.scheduler.redesign_every
        if n < 1 or n > every - self.scheduler.samples % every:
            raise ValueError(f"a block must end at or before the next re-design, got {n}")
        if self.stuck is not None:
            z = self.stuck.mask(z)
        rows = self.bank.update_block(t_s, z, u_applied, self.offsets, self.axles)
        self.compiled_samples += n
        self.scheduler.samples += n - 1
        last = tuple(self.bank.estimates)
        self._after_estimates(float(t_s[-1]), last)
        self._record = tuple(r[-1] for r in rows) + (K.ravel(),)
        return (*rows, np.broadcast_to(K.ravel(), (n, K.size)))

    def _log_counters(self, t_s: float) -> None:
        """An ``estimator`` event per wheelset whose protective counters moved since the last
        re-design (skipped samples, P resets and clamps, gated channels, failed updates)."""
        now = self.bank.counters()
        for ws, before, after in zip(self.bank.wheelsets, self._counters, now, strict=True):
            moved = {k: after[k] - before.get(k, 0) for k in after if after[k] != before.get(k)}
            if moved:
                text = ", ".join(f"{k} +{v}" for k, v in moved.items())
                self._events.append(
                    Event(t_s, "estimator", f"{ws} {self.estimator_name}: {text}", ws, moved)
                )
        self._counters = now

    def record(self) -> tuple[np.ndarray, ...]:
        return self._record

    def fixed_gain(self) -> None:
        """Never fixed: the gain follows the estimates."""
        return None
