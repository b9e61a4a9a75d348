"""The self-tuning LQR: one estimator per wheelset, an LQR re-designed from their estimates.

It is built from the parts of :mod:`estimators.lanes`, which the replay runs too, so a replay
of a self-tuning run through its own estimator reproduces the recorded estimates sample for
sample: an :class:`~estimators.lanes.EstimatorBank` (one independent estimator instance per
wheelset, fed (ψ̇, u) and the measured states at every sample) and a
:class:`~estimators.lanes.GainScheduler` (every ``redesign_every`` samples, the gain the
latest estimates imply, through railsim's :class:`~railsim.control.GainGuard`).

The controller plugs into railsim through the ``railsim.controllers`` entry point
(``railsim simulate --controller self-tuning --estimator lae-vff``); railsim never imports it.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from estimators import registry
from estimators.lanes import (
    DEFAULT_REDESIGN_HZ,
    DEFAULT_STUCK_AFTER,
    EstimatorBank,
    GainScheduler,
    StuckChannels,
    axle_positions,
    redesign_every,
    wheelset_sample,
)
from estimators.tolerance import check_tolerances
from railsim import track
from railsim.control import GuardOutcome, GuardSettings, LqrWeights, Refusal
from railsim.controllers import Channel, Event, GuardedLqr, control_law
from railsim.models import WHEELSET_OFFSET
from railsim.params import NOMINAL_CONTACT, ContactParams, RunSettings
from railsim.topics import ESTIMATE, GAIN_TOPIC, gain_fields

#: Re-designs whose covariances are kept before they are decomposed in one batch.
IDENTIFIABILITY_BATCH = 256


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
    estimator_tolerance : vehicle parameter -> the fraction of its value it is known to
        (:mod:`estimators.tolerance`): the estimators' standard errors widen by the bias it
        allows; the estimates and the gains do not change.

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
        estimator_tolerance: Mapping[str, object] | None = None,
    ) -> None:
        super().__init__(weights, method, guard, predict_missing)
        self.estimator_tolerance = check_tolerances(estimator_tolerance)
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
        # the track's geometry is known (a line's survey): curvature and cant at each axle
        self._track = settings if settings.track == "curved" else None
        self.bank = EstimatorBank(
            self.estimator_name,
            wheelsets,
            settings.vehicle,
            settings.sample_rate_hz,
            self.estimator_options,
            sensor_noise=settings.noise,
            tolerance=self.estimator_tolerance,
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
        curve = self.curve(np.array([t_s]))
        estimates = self.bank.update(
            [
                wheelset_sample(t_s, z, o, u[i], self.axles[i], tuple(curve[i][0]))
                for i, o in enumerate(self.offsets)
            ]
        )
        self._log_outcome(t_s, self.scheduler.after_sample(estimates))
        self._record = tuple(np.array(e, dtype=float) for e in estimates) + (K.ravel(),)

    def curve(self, t_s: np.ndarray) -> list[np.ndarray]:
        """Per wheelset, the track's (curvature 1/m, cant rad) at the sample times ``t_s``
        (N, 2), as :func:`railsim.track.curve_profile` gives the plant (zeros on straight
        track); the rear wheelset reaches each point ``2 l_B / v`` after the front one."""
        s = self._track
        if s is None:
            return [np.zeros((t_s.size, 2)) for _ in self.offsets]
        # on the simulator's internal grid, t = j h, as it gives the plant (and the log) them
        h = 1.0 / s.internal_rate_hz
        t = np.rint(np.asarray(t_s, dtype=float) * s.internal_rate_hz) * h
        delays = (0.0, s.vehicle.rear_delay_s)
        return [
            np.column_stack(track.curve_profile(s.curve, s.vehicle.speed_m_s, t, d))
            for d in delays[: len(self.offsets)]
        ]

    def _log_outcome(self, t_s: float, outcome: GuardOutcome | None) -> None:
        """On a re-design sample (an outcome), record the identifiability and log it."""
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
        self._identifiability += self.bank.decompose(self._identifiability_raw)
        self._identifiability_raw = []

    def block_gain(self) -> tuple[np.ndarray, int] | None:
        """``(K, n)``: the gain in force and the samples it stays in force for (to the next
        re-design). The simulator may run those samples in its compiled fixed-gain loop and
        hand them to :meth:`observe_block`; the numbers are those of :meth:`step` and
        :meth:`applied` sample by sample."""
        if self._pending is not None:
            return None
        return self.guard.K, self.scheduler.until_redesign()

    def observe_block(
        self, t_s: np.ndarray, z: np.ndarray, u_applied: np.ndarray
    ) -> tuple[np.ndarray, ...]:
        """Samples run with the gain of :meth:`block_gain` (at most its ``n``): feed the
        estimators the measured ``z`` and applied ``u_applied``, re-design if the block ends
        on a re-design sample, and return the channel values of every sample (as
        :meth:`record` per sample)."""
        n = len(t_s)
        K = self.guard.K
        if n < 1 or n > self.scheduler.until_redesign():
            raise ValueError(f"a block must end at or before the next re-design, got {n}")
        if self.stuck is not None:
            z = self.stuck.mask(z)
        rows = self.bank.update_block(
            t_s, z, u_applied, self.offsets, self.axles, self.curve(np.asarray(t_s))
        )
        self.compiled_samples += n
        outcome = self.scheduler.after_block(n, self.bank.estimates)
        self._log_outcome(float(t_s[-1]), outcome)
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
