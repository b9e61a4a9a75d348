"""The replay engine: recorded samples through independent estimators and the LQR they imply.

For each requested estimator, the engine runs the very parts the self-tuning controller runs
inside the simulation (:class:`~estimators.lanes.EstimatorBank`,
:class:`~estimators.lanes.GainScheduler` and railsim's guard): one independent instance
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

from estimators.base import STANDARD_ERROR_FIELDS, ChannelCheckedEstimator, WheelsetBlock
from estimators.lanes import (
    DEFAULT_REDESIGN_HZ,
    DEFAULT_STUCK_AFTER,
    EstimatorBank,
    GainScheduler,
    StuckChannels,
    axle_positions,
    redesign_every,
)
from estimators.tolerance import check_tolerances
from railsim.control import GainGuard, LqrWeights, Refusal
from railsim.models import BODY_OFFSET, WHEELSET_OFFSET
from railsim.params import NOMINAL_CONTACT, SensorNoise, VehicleParams
from railsim.topics import STATE_SIGNALS, TRUTH_SIGNALS
from replay.reader import Streams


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
    sensor_noise : the sensors' noise, as the log's configuration states it (None: not
        stated; each estimator then assumes its own default); an estimator whose factory
        declares ``sensor_noise`` is built with it (the ``ekf``'s measurement covariance).
    stuck_after : a state channel that repeats the same value this many samples in a row
        reaches the estimators as NaN, as in the self-tuning LQR
        (:class:`~estimators.lanes.StuckChannels`; None: off).
    tolerance : vehicle parameter -> the fraction of its value in ``vehicle`` it is known to
        (:mod:`estimators.tolerance`); every estimator's standard errors widen by the bias
        they allow. Empty: the vehicle is taken as exact.
    """

    estimators: tuple[str, ...] = ("lse", "lae", "lae-vff")
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    redesign_hz: float = DEFAULT_REDESIGN_HZ
    estimator_options: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    weights: LqrWeights | None = None
    method: str = "continuous"
    stuck_after: int | None = DEFAULT_STUCK_AFTER
    sensor_noise: SensorNoise | None = None
    tolerance: Mapping[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "tolerance", check_tolerances(self.tolerance))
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


def streams_of_run(result) -> Streams:
    """The streams a log of the in-memory run ``result`` (a
    :class:`railsim.simulate.RunResult`) gives: the measured states ``z``, the applied torques,
    the true parameters and, on curved track, the curve at each wheelset, on the run's clock
    (t0 = 0)."""
    signals: dict[str, np.ndarray] = {}
    wheelsets = tuple(result.settings.wheelsets)
    groups = [(ws, WHEELSET_OFFSET[ws]) for ws in wheelsets]
    if result.z.shape[1] >= BODY_OFFSET + len(STATE_SIGNALS):
        groups.append(("body", BODY_OFFSET))
    for group, offset in groups:
        for j, name in enumerate(STATE_SIGNALS):
            signals[f"{group}.{name}"] = result.z[:, offset + j]
    for i, ws in enumerate(wheelsets):
        signals[f"{ws}.torque"] = result.u[:, i]
        for j, name in enumerate(TRUTH_SIGNALS):
            signals[f"{ws}.{name}"] = result.truth[:, i, j]
        if result.settings.track == "curved":  # as the log's curve topic, curved track only
            signals[f"{ws}.curvature"] = result.curve[:, i, 0]
            signals[f"{ws}.cant"] = result.curve[:, i, 1]
    n = len(result.t_ns)
    return Streams(
        t_ns=np.asarray(result.t_ns, dtype=np.int64),
        t0_ns=0,
        sample_rate_hz=float(result.settings.sample_rate_hz),
        wheelsets=wheelsets,
        signals=signals,
        total_samples=n,
    )


def window_of(streams: Streams, a: int, b: int) -> Streams:
    """Samples ``a:b`` of ``streams`` (views, not copies)."""
    return dataclasses.replace(
        streams,
        t_ns=streams.t_ns[a:b],
        signals={k: v[a:b] for k, v in streams.signals.items()},
    )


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


def _block_inputs(streams: Streams, ws: str, axle_position_m: float) -> WheelsetBlock:
    """Wheelset ``ws``'s samples of ``streams`` as one block."""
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
        "curvature_1_m": sig.get(f"{ws}.curvature"),
        "cant_rad": sig.get(f"{ws}.cant"),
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
            name,
            wheelsets,
            settings.vehicle,
            fs,
            settings.estimator_options.get(name),
            sensor_noise=settings.sensor_noise,
            tolerance=settings.tolerance,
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
        blocks = [_block_inputs(streams, ws, self.axles[ws]) for ws in self.wheelsets]
        frames: list[pl.DataFrame] = []
        events: list[dict[str, Any]] = []
        for lane in self.lanes:
            est, gains, implied, diag, refusals = self._run_lane(lane, blocks, z_all)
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

    def _run_lane(self, lane: _Lane, blocks: list[WheelsetBlock], z_all: np.ndarray):
        """One estimator's block: the estimates of every sample first (the estimators see only
        the recorded samples, never the gain), then the scheduler's decisions at the
        re-design samples in it, then the gain in force and the torque it implies at each
        sample."""
        N = z_all.shape[0]
        n_ws = len(self.wheelsets)
        n_u, n_s = lane.guard.K.shape
        gains = np.empty((N, n_u, n_s))
        implied = np.empty((N, n_u))
        diag = np.empty((n_ws, N, 2))
        est, identifiability, se = lane.bank.update_blocks(
            blocks, snapshot_every=lane.every, standard_errors=True
        )
        redesigns = lane.scheduler.redesign_positions(N)
        switches = [(0, lane.guard.K)]  # (first sample, gain in force from it)
        refusals: list[tuple[int, str]] = []
        for r, outcome, K in lane.scheduler.over_block(est):
            if outcome.accepted:
                switches.append((r + 1, K))
            elif outcome.refusal is not Refusal.NOT_VALID:
                refusals.append((r, outcome.message()))
        for (a, K), (b, _) in zip(switches, [*switches[1:], (N, None)], strict=True):
            if b > a:
                gains[a:b] = K
                implied[a:b] = -(z_all[a:b] @ K.T)
        # identifiability: that of the last re-design at or before each sample
        which = np.searchsorted(redesigns, np.arange(N), side="right")
        for i in range(n_ws):
            values = np.vstack((lane.held[i][None, :], identifiability[i]))
            diag[i] = values[which]
            lane.held[i] = values[-1]
        # the standard errors ride along as columns 5–7 of the estimates (for _frames)
        return np.concatenate((est, se), axis=2), gains, implied, diag, refusals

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
                **{name: est[i, :, 5 + j] for j, name in enumerate(STANDARD_ERROR_FIELDS)},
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
        run = settings_from_dict(config["settings"])
    except (KeyError, TypeError, ValueError):
        return out
    out["vehicle"] = run.vehicle
    if "noise" in config["settings"]:
        out["sensor_noise"] = run.noise
    controller = config.get("controller", {})
    if controller.get("name") == "self-tuning" and "redesign_hz" in controller:
        out["redesign_hz"] = float(controller["redesign_hz"])
    return out
