"""The replay engine: recorded samples through independent estimators and the LQR they imply.

For each requested estimator, the engine runs the very parts the self-tuning controller runs
inside the simulation (:class:`~estimators.selftuning.EstimatorBank`,
:class:`~estimators.selftuning.GainScheduler` and railsim's guard): one independent instance
per wheelset fed (ψ̇, u) and the measured states, a re-design every ``redesign_every`` samples,
and the torque the gain in force would command, ``−K z``, beside the recorded torque. Replaying
a self-tuning run through its own estimator therefore reproduces its recorded estimates.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import polars as pl

from estimators.base import (
    ChannelCheckedEstimator,
    SampleBlockEstimator,
    WheelsetBlock,
    WheelsetSample,
)
from estimators.paper_lif import information_diagnostics_many
from estimators.selftuning import (
    DEFAULT_REDESIGN_HZ,
    DEFAULT_STUCK_AFTER,
    EstimatorBank,
    GainScheduler,
    StuckChannels,
    axle_positions,
    redesign_every,
)
from railsim.control import GainGuard, LqrWeights, Refusal
from railsim.params import NOMINAL_CONTACT, VehicleParams
from replay.reader import Streams

STATE_SIGNALS = ("lateral_velocity", "lateral_displacement", "yaw_rate", "yaw_angle")


@dataclass(frozen=True)
class ReplaySettings:
    """How a log is replayed.

    Attributes
    ----------
    estimators : registered names, one independent instance of each per wheelset.
    vehicle : known vehicle parameters (from the log's configuration when it has one).
    redesign_hz : LQR re-design rate.
    estimator_options : per estimator name, settings passed to its factory.
    weights : LQR weights (default: the paper's for the model).
    method : LQR design method.
    stuck_after : a state channel that repeats the same value this many samples in a row
        reaches the estimators as NaN, as in the self-tuning LQR
        (:class:`~estimators.selftuning.StuckChannels`; None: off).
    """

    estimators: tuple[str, ...] = ("lse", "lae", "lae-vff")
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    redesign_hz: float = DEFAULT_REDESIGN_HZ
    estimator_options: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    weights: LqrWeights | None = None
    method: str = "continuous"
    stuck_after: int | None = DEFAULT_STUCK_AFTER

    def __post_init__(self) -> None:
        if not self.estimators:
            raise ValueError("ReplaySettings.estimators: give at least one estimator")
        if len(set(self.estimators)) != len(self.estimators):
            raise ValueError(f"ReplaySettings.estimators has duplicates: {self.estimators!r}")


@dataclass
class ReplayResult:
    """The estimates table and the events of a replay.

    A replay streamed window by window (``replay_log(..., window_s=...)``) keeps neither the
    table (it went to the outputs) nor the streams: ``table`` and ``streams`` are None, and
    the counts below say what was replayed.
    """

    table: pl.DataFrame | None
    events: list[dict[str, Any]]
    streams: Streams | None
    samples: int = 0
    sample_rate_hz: float = 0.0
    wheelsets: tuple[str, ...] = ()
    has_truth: bool = False
    rows: int = 0

    def __post_init__(self) -> None:
        if self.streams is not None:
            self.samples = len(self.streams.t_ns)
            self.sample_rate_hz = self.streams.sample_rate_hz
            self.wheelsets = self.streams.wheelsets
            self.has_truth = self.streams.has_truth
        if self.table is not None:
            self.rows = self.table.height

    @property
    def warnings(self) -> list[str]:
        """Messages of the ``warning`` events (an estimator short of a channel it needs)."""
        return [e["message"] for e in self.events if e["kind"] == "warning"]


def measured_state(streams: Streams) -> np.ndarray:
    """(N, n_s) measured stabilisable state, NaN where a signal is missing."""
    groups = list(streams.wheelsets) + (["body"] if len(streams.wheelsets) == 2 else [])
    cols = []
    for g in groups:
        for s in STATE_SIGNALS:
            key = f"{g}.{s}"
            cols.append(streams.signals.get(key, np.full(len(streams.t_ns), np.nan)))
    return np.column_stack(cols)


def self_paced(
    bank, scheduler, guard, samples, est, gains, implied, diag, z_all, held
) -> list[tuple[int, str]]:
    """The per-sample path (estimators without a block method): each sample through the
    bank, a re-design on every re-design sample. Fills the arrays in place (``held``: the
    identifiability of the last re-design, (n_ws, 2), updated in place) and returns the
    refusals as (sample index in the block, message)."""
    queued = []
    for k, per_wheelset in enumerate(samples):
        K = guard.K
        gains[k] = K
        implied[k] = -(K @ z_all[k])
        estimates = bank.update(per_wheelset)
        for i, x in enumerate(estimates):
            est[i, k] = x
        outcome = scheduler.after_sample(estimates)
        if outcome is not None:
            held[:] = np.array(bank.diagnostics())
            if not outcome.accepted and outcome.refusal is not Refusal.NOT_VALID:
                queued.append((k, outcome.message()))
        diag[:, k] = held
    return queued


def _without_stuck(streams: Streams, z_all: np.ndarray, stuck: StuckChannels) -> Streams:
    """The streams with the stuck readings of the measured states ``z_all`` as NaN (the
    recorded torque and the truth untouched)."""
    masked = stuck.mask(z_all)
    if masked is z_all:
        return streams
    groups = list(streams.wheelsets) + (["body"] if len(streams.wheelsets) == 2 else [])
    signals = dict(streams.signals)
    c = 0
    for g in groups:
        for name in STATE_SIGNALS:
            key = f"{g}.{name}"
            if key in signals:
                signals[key] = masked[:, c]
            c += 1
    return dataclasses.replace(streams, signals=signals)


def _per_sample_inputs(streams: Streams, axles: Mapping[str, float]) -> list[list[WheelsetSample]]:
    """The WheelsetSample of every wheelset at every sample of ``streams``."""
    N = len(streams.t_ns)
    nan = np.full(N, np.nan)
    sig = streams.signals
    t_s = streams.t_s
    cols = {
        ws: [
            sig.get(f"{ws}.{s}", nan)
            for s in ("yaw_rate", "torque", "lateral_displacement", "lateral_velocity", "yaw_angle")
        ]
        for ws in streams.wheelsets
    }
    body = [sig.get(f"body.{s}", nan) for s in STATE_SIGNALS]
    return [
        [
            WheelsetSample(
                t_s=float(t_s[k]),
                yaw_rate_rad_s=float(c[0][k]),
                torque_N_m=float(c[1][k]),
                lateral_displacement_m=float(c[2][k]),
                lateral_velocity_m_s=float(c[3][k]),
                yaw_angle_rad=float(c[4][k]),
                body_lateral_velocity_m_s=float(body[0][k]),
                body_lateral_displacement_m=float(body[1][k]),
                body_yaw_rate_rad_s=float(body[2][k]),
                body_yaw_angle_rad=float(body[3][k]),
                axle_position_m=axles[ws],
            )
            for ws, c in cols.items()
        ]
        for k in range(N)
    ]


def _block_inputs(streams: Streams, ws: str, axle_position_m: float) -> WheelsetBlock:
    """Wheelset ``ws``'s samples of ``streams`` as one block (those of
    :func:`_per_sample_inputs`)."""
    sig = streams.signals
    columns = {
        "yaw_rate_rad_s": sig.get(f"{ws}.yaw_rate"),
        "torque_N_m": sig.get(f"{ws}.torque"),
        "lateral_displacement_m": sig.get(f"{ws}.lateral_displacement"),
        "lateral_velocity_m_s": sig.get(f"{ws}.lateral_velocity"),
        "yaw_angle_rad": sig.get(f"{ws}.yaw_angle"),
        "body_lateral_velocity_m_s": sig.get("body.lateral_velocity"),
        "body_lateral_displacement_m": sig.get("body.lateral_displacement"),
        "body_yaw_rate_rad_s": sig.get("body.yaw_rate"),
        "body_yaw_angle_rad": sig.get("body.yaw_angle"),
    }
    n = len(streams.t_ns)
    nan = np.full(n, np.nan)
    columns = {k: nan if v is None else v for k, v in columns.items()}
    return WheelsetBlock.of(t_s=streams.t_s, axle_position_m=axle_position_m, **columns)


class _Lane:
    """One estimator's replay: its bank, guard and scheduler, carried from block to block."""

    def __init__(
        self, name: str, settings: ReplaySettings, wheelsets: tuple[str, ...], fs: float
    ) -> None:
        model = 1 if len(wheelsets) == 1 else 2
        self.name = name
        self.bank = EstimatorBank(
            name, wheelsets, settings.vehicle, fs, settings.estimator_options.get(name)
        )
        self.guard = GainGuard(
            model=model,
            vehicle=settings.vehicle,
            sample_period_s=1.0 / fs,
            weights=settings.weights or LqrWeights.paper(model),
            method=settings.method,
        )
        c = NOMINAL_CONTACT
        self.guard.propose(((c.f11_N, c.f22_N, c.conicity),) * len(wheelsets))
        self.every = redesign_every(fs, settings.redesign_hz)
        self.scheduler = GainScheduler(self.guard, self.every)
        self.blockwise = all(
            isinstance(e, SampleBlockEstimator) or hasattr(e, "update_block")
            for e in self.bank.estimators.values()
        )
        #: identifiability of the last re-design, held until the next (NaN before the first)
        self.held = np.full((len(wheelsets), 2), np.nan)


class Replayer:
    """The replay of a stream that comes in consecutive blocks (the windows of
    :func:`replay.reader.iter_streams`): every estimator's state, gain and re-design count
    carry over from one block to the next, so the blocks' tables put end to end are the table
    of the whole stream replayed at once (tested).

    Parameters
    ----------
    settings : what to replay.
    wheelsets, sample_rate_hz : of the stream (those of its first block).
    """

    def __init__(
        self, settings: ReplaySettings, wheelsets: tuple[str, ...], sample_rate_hz: float
    ) -> None:
        self.settings = settings
        self.wheelsets = tuple(wheelsets)
        self.fs = sample_rate_hz
        self.axles = dict(
            zip(self.wheelsets, axle_positions(self.wheelsets, settings.vehicle), strict=True)
        )
        self.lanes = [
            _Lane(n, settings, self.wheelsets, sample_rate_hz) for n in settings.estimators
        ]
        self.last_t_ns: int | None = None
        self.samples = 0
        self.stuck: StuckChannels | None = None

    def feed(self, streams: Streams) -> tuple[pl.DataFrame, list[dict[str, Any]]]:
        """Replay one block: its estimates table (rows by estimator, then wheelset, then
        time) and the guard's refusals in it."""
        if streams.wheelsets != self.wheelsets:
            raise ValueError(f"a block has wheelsets {streams.wheelsets}, not {self.wheelsets}")
        N = len(streams.t_ns)
        z_all = measured_state(streams)
        if self.settings.stuck_after is not None:
            if self.stuck is None:
                self.stuck = StuckChannels(z_all.shape[1], self.settings.stuck_after)
            # the estimators get the stuck readings as NaN; the implied torque uses them
            streams = _without_stuck(streams, z_all, self.stuck)
        cache: list[list[list[WheelsetSample]]] = []

        def samples() -> list[list[WheelsetSample]]:
            # built once per block, for the first estimator that goes sample by sample
            if not cache:
                cache.append(_per_sample_inputs(streams, self.axles))
            return cache[0]

        frames: list[pl.DataFrame] = []
        events: list[dict[str, Any]] = []
        for lane in self.lanes:
            est, gains, implied, diag, refusals = self._run_lane(lane, streams, z_all, samples)
            for k, message in refusals:
                events.append(
                    {
                        "t_ns": int(streams.t_ns[k]),
                        "kind": "guard",
                        "wheelset": None,
                        "estimator": lane.name,
                        "message": f"{lane.name}: {message}",
                    }
                )
            frames.extend(self._frames(lane.name, streams, est, gains, implied, diag))
        self.samples += N
        self.last_t_ns = int(streams.t_ns[-1])
        return pl.concat(frames, how="vertical"), events

    def _run_lane(
        self,
        lane: _Lane,
        streams: Streams,
        z_all: np.ndarray,
        samples: Callable[[], list[list[WheelsetSample]]],
    ):
        N = len(streams.t_ns)
        n_ws = len(self.wheelsets)
        n_u, n_s = lane.guard.K.shape
        est = np.empty((n_ws, N, 5))
        gains = np.empty((N, n_u, n_s))
        implied = np.empty((N, n_u))
        diag = np.empty((n_ws, N, 2))
        refusals: list[tuple[int, str]] = []
        # every lane has replayed the same samples before this block
        guard, scheduler, every, off = lane.guard, lane.scheduler, lane.every, self.samples
        if lane.blockwise:
            # The estimators see only the recorded samples, never the gain: a block-capable
            # estimator takes the block in one call (the same numbers as sample by sample),
            # with P at every re-design sample; the scheduler then visits the re-design
            # samples only.
            snap_diag = []
            for i, ws in enumerate(self.wheelsets):
                estimator = lane.bank.estimators[ws]
                if isinstance(estimator, SampleBlockEstimator):
                    block = _block_inputs(streams, ws, self.axles[ws])
                    result = estimator.update_samples(block, snapshot_every=every)
                    est[i] = np.column_stack(result.estimates)
                    snap_diag.append(tuple(result.identifiability.T))
                    continue
                out, snaps = estimator.update_block(
                    streams.signals[f"{ws}.yaw_rate"],
                    streams.signals[f"{ws}.torque"],
                    snapshot_every=every,
                )
                est[i] = np.column_stack(out)
                snap_diag.append(information_diagnostics_many(snaps))
            # re-design samples: absolute index r with (r + 1) a multiple of `every`
            first = (every - 1 - off) % every
            redesigns = np.arange(first, N, every)
            valid = np.all(est[:, redesigns, 4] > 0.5, axis=0)
            # GainScheduler.after_sample at each re-design sample: a re-design without valid
            # estimates only counts (not_ready); the others propose their gain to the guard
            scheduler.not_ready += int(np.count_nonzero(~valid))
            switches = [(0, guard.K)]  # (first sample, gain in force from it)
            for j in np.flatnonzero(valid):
                r = int(redesigns[j])
                outcome = guard.propose(
                    tuple((est[i, r, 0], est[i, r, 1], est[i, r, 3]) for i in range(n_ws))
                )
                if outcome.accepted:
                    switches.append((r + 1, guard.K))
                else:
                    refusals.append((r, outcome.message()))
            scheduler.samples = off + N
            for (a, K), (b, _) in zip(switches, [*switches[1:], (N, None)], strict=True):
                if b > a:
                    gains[a:b] = K
                    implied[a:b] = -(z_all[a:b] @ K.T)
            # identifiability: that of the last re-design at or before each sample
            for i in range(n_ws):
                values = np.column_stack(snap_diag[i])  # (len(redesigns), 2)
                values = np.vstack((lane.held[i][None, :], values))
                which = np.searchsorted(redesigns, np.arange(N), side="right")
                diag[i] = values[which]
                lane.held[i] = values[-1]
        else:
            refusals = self_paced(
                lane.bank, scheduler, guard, samples(), est, gains, implied, diag, z_all, lane.held
            )
        return est, gains, implied, diag, refusals

    def _frames(self, name, streams, est, gains, implied, diag) -> list[pl.DataFrame]:
        n_s = gains.shape[2]
        out = []
        t_s = streams.t_s
        for i, ws in enumerate(self.wheelsets):
            cols: dict[str, Any] = {
                "t_s": t_s,
                "t_ns": streams.t_ns,
                "wheelset": ws,  # a literal, repeated (a Python list of N strings is slow)
                "estimator": name,
                "f11_hat_N": est[i, :, 0],
                "f22_hat_N": est[i, :, 1],
                "f_wheel_hat_N": est[i, :, 2],
                "conicity_hat": est[i, :, 3],
                "valid": est[i, :, 4].astype(bool),
            }
            if streams.has_truth:
                cols["f11_N"] = streams.signals[f"{ws}.f11"]
                cols["f22_N"] = streams.signals[f"{ws}.f22"]
                cols["conicity"] = streams.signals[f"{ws}.conicity"]
            cols["condition_number"] = diag[i, :, 0]
            cols["min_information"] = diag[i, :, 1]
            cols["gain_norm"] = np.linalg.norm(gains[:, i, :], axis=1)
            for c in range(n_s):
                cols[f"k_{c}"] = gains[:, i, c]
            cols["implied_torque_N_m"] = implied[:, i]
            cols["recorded_torque_N_m"] = streams.signals[f"{ws}.torque"]
            arrays = {k: v for k, v in cols.items() if not isinstance(v, str)}
            frame = pl.DataFrame(arrays).with_columns(
                pl.lit(ws).alias("wheelset"), pl.lit(name).alias("estimator")
            )
            out.append(frame.select(list(cols)))
        return out

    def finish(self) -> list[dict[str, Any]]:
        """The closing events: a warning per estimator short of a channel it needs, and each
        estimator's summary (gains accepted, refused, re-designs that waited)."""
        events: list[dict[str, Any]] = []
        t_end = self.last_t_ns if self.last_t_ns is not None else 0
        n_ws = len(self.wheelsets)
        for lane in self.lanes:
            name = lane.name
            for ws in self.wheelsets:
                est = lane.bank.estimators[ws]
                missing = est.missing_channels() if isinstance(est, ChannelCheckedEstimator) else ()
                if missing:
                    events.append(
                        {
                            "t_ns": t_end,
                            "kind": "warning",
                            "wheelset": ws,
                            "estimator": name,
                            "message": f"{name} ({ws}) needs the channel(s) "
                            f"{', '.join(missing)}, not in the log (map them with --map "
                            f"{ws + '.' if n_ws > 1 else ''}{missing[0]}=TOPIC); "
                            "its estimates stay invalid",
                        }
                    )
            guard = lane.guard
            refusals = ", ".join(f"{k} {v}" for k, v in guard.refusals.items()) or "none"
            events.append(
                {
                    "t_ns": t_end,
                    "kind": "summary",
                    "wheelset": None,
                    "estimator": name,
                    "message": f"{name}: {guard.accepted} gains accepted, {guard.refused} "
                    f"refused ({refusals}), {lane.scheduler.not_ready} re-designs waited for "
                    "a valid estimate",
                }
            )
        return events


def replay_streams(
    streams: Streams,
    settings: ReplaySettings,
    progress: Callable[[int, int], None] | None = None,
) -> ReplayResult:
    """Run every requested estimator over the streams (see the module notes)."""
    replayer = Replayer(settings, streams.wheelsets, streams.sample_rate_hz)
    table, events = replayer.feed(streams)
    events += replayer.finish()
    if progress is not None:
        n = len(settings.estimators) * len(streams.t_ns)
        progress(n, n)
    return ReplayResult(table=table, events=events, streams=streams)


def estimator_settings_from_log(config: Mapping[str, Any] | None) -> dict[str, Any]:
    """Settings of the recorded run that a faithful replay must reuse (vehicle, re-design rate)."""
    out: dict[str, Any] = {}
    if not config:
        return out
    from railsim.run import settings_from_dict

    try:
        out["vehicle"] = settings_from_dict(config["settings"]).vehicle
    except (KeyError, TypeError, ValueError):
        return out
    controller = config.get("controller", {})
    if controller.get("name") == "self-tuning" and "redesign_hz" in controller:
        out["redesign_hz"] = float(controller["redesign_hz"])
    return out
