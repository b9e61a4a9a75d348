"""Any log into per-wheelset sample streams: topic map, time range, one clock.

Signals
-------
Each wheelset stream has the signals ``yaw_rate`` (rad/s, required), ``torque`` (N m,
required), ``lateral_displacement`` (y − y_t, m), ``lateral_velocity`` (m/s), ``yaw_angle``
(rad), and the truth ``f11``, ``f22`` (N), ``conicity`` when the log has them. The body of
Model 2 has ``body.lateral_velocity`` … ``body.yaw_angle``.

Topic map
---------
By default a signal is read from the project's own topics (``docs/log-format.md``), e.g.
``front.yaw_rate`` from ``/front/yaw_rate`` field ``yaw_rate_rad_s``. A map entry
``KEY=TOPIC[.FIELD.PATH]`` points a signal elsewhere, in Foxglove's message-path style:
``yaw_rate=/imu/gyro_z`` (a topic with one numeric field) or
``rear.torque=/actuator/rear.command.torque`` (a field path inside a structured message). A key
without a wheelset prefix means ``front``.

Timing rule
-----------
The yaw-rate channel of the front wheelset is the clock. Its samples must be strictly
increasing and evenly spaced: a step more than 10 % away from the median step is refused with
a message naming the topic and the time (a gap, a duplicate, a jump back). The sample rate is
1 / median step, rounded to 1 mHz (integer-nanosecond stamps of 300 Hz give 300.00003 Hz).
Every other signal is taken at each clock sample as its latest value at or before that time
(sample and hold, which is exact for the held torque); a signal that has no value yet at a
clock sample is NaN there, and the estimators skip NaN samples.

Windows
-------
:func:`iter_streams` reads the same streams as :func:`read_streams` window by window (clock
samples in ``[w, w + window)``), in one pass over the file with the chunks decompressed as the
time reaches them, so memory holds one window whatever the log's length. The values held
across a window boundary and the clock steps across it are carried over: the windows put end to
end are exactly what :func:`read_streams` returns (the sample rate is that of the first window,
and every later step is checked against its step).
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from railsim.recording import (
    LogSource,
    OpenLog,
    TopicData,
    concatenate_batches,
    iter_batches,
    read_log,
)
from railsim.recording.reader import opened
from railsim.topics import (
    BODY,
    BODY_SIGNALS,
    REQUIRED_SIGNALS,
    TRUTH_SIGNALS,
    WHEELSET_SIGNALS,
    WHEELSETS,
)

#: Largest accepted deviation of a clock step from the median step.
STEP_TOLERANCE = 0.10


class ReplayInputError(ValueError):
    """The log cannot be replayed as asked: the message names the channel and what is wrong."""


@dataclass(frozen=True)
class Source:
    """Where one signal comes from: a topic and a field (dotted path) in it."""

    topic: str
    field: str | None  # None: the topic's only numeric field


@dataclass(frozen=True)
class Streams:
    """The signals of a log on one clock.

    Attributes
    ----------
    t_ns : (N,) int64 clock, absolute.
    t0_ns : the log's first timestamp (the origin of ``t_s`` and of ``--start``/``--end``).
    sample_rate_hz : 1 / median clock step, rounded to 1 mHz.
    wheelsets : wheelsets present (``("front",)`` or ``("front", "rear")``).
    signals : ``"front.yaw_rate"`` → (N,) float64, ``"body.yaw_angle"`` …
    """

    t_ns: np.ndarray
    t0_ns: int
    sample_rate_hz: float
    wheelsets: tuple[str, ...]
    signals: dict[str, np.ndarray]

    @property
    def t_s(self) -> np.ndarray:
        return (self.t_ns - self.t0_ns) / 1e9

    def has(self, key: str) -> bool:
        return key in self.signals

    @property
    def has_truth(self) -> bool:
        return all(self.has(f"{ws}.{s}") for ws in self.wheelsets for s in TRUTH_SIGNALS)

    @property
    def has_body(self) -> bool:
        return all(self.has(f"body.{s}") for s in BODY_SIGNALS)


def split_map_entry(entry: str, what: str) -> tuple[str, str]:
    """``"yaw_rate=X"`` → ``("front.yaw_rate", "X")``, the key checked against the signals.

    Parameters
    ----------
    entry : one ``--map`` value.
    what : what stands right of ``=`` (for the message), e.g. ``"TOPIC[.FIELD]"``.
    """
    if "=" not in entry:
        raise ReplayInputError(f"--map expects KEY={what}, got {entry!r}")
    key, target = (s.strip() for s in entry.split("=", 1))
    if "." not in key:
        key = f"front.{key}"
    group, signal = key.split(".", 1)
    known = BODY_SIGNALS if group == "body" else WHEELSET_SIGNALS
    if group not in (*WHEELSETS, "body") or signal not in known:
        raise ReplayInputError(
            f"--map {entry!r}: unknown key {key!r} (keys: {', '.join(WHEELSET_SIGNALS)}, "
            "with an optional rear. or body. prefix)"
        )
    return key, target


def parse_map(entries: Sequence[str]) -> dict[str, Source]:
    """``["yaw_rate=/imu/gyro_z", "rear.torque=/act/rear.cmd.torque"]`` → sources by key."""
    out: dict[str, Source] = {}
    for entry in entries:
        key, target = split_map_entry(entry, "TOPIC[.FIELD]")
        if not target.startswith("/"):
            raise ReplayInputError(f"--map {entry!r}: the topic must start with '/'")
        out[key] = _split_target(target)
    return out


def _split_target(target: str) -> Source:
    # the topic is everything up to the first '.' after the last '/'
    slash = target.rfind("/")
    dot = target.find(".", slash)
    if dot < 0:
        return Source(target, None)
    return Source(target[:dot], target[dot + 1 :])


def default_sources(topics: Sequence[str]) -> dict[str, Source]:
    """Sources of the project's own log format, for the topics the log has."""
    out: dict[str, Source] = {}
    for ws in WHEELSETS:
        for signal, (spec, field) in WHEELSET_SIGNALS.items():
            if spec.topic(ws) in topics:
                out[f"{ws}.{signal}"] = Source(spec.topic(ws), field)
    for signal, (spec, field) in BODY_SIGNALS.items():
        if spec.topic(BODY) in topics:
            out[f"{BODY}.{signal}"] = Source(spec.topic(BODY), field)
    return out


@dataclass(frozen=True)
class _Plan:
    """What a read needs: the signal sources, the wheelsets, the topics and the range."""

    sources: dict[str, Source]
    wheelsets: tuple[str, ...]
    topics: list[str]
    t0: int
    start_ns: int | None
    end_ns: int | None


def _plan(
    log: OpenLog,
    mapping: Mapping[str, Source] | None,
    start_s: float | None,
    end_s: float | None,
) -> _Plan:
    path, topics, start = log.path, log.topics, log.start_ns
    if not topics or start is None:
        raise ReplayInputError(f"{path}: the log holds no samples")
    t0 = int(start)
    sources = default_sources(topics)
    for key, src in (mapping or {}).items():
        if src.topic not in topics:
            raise ReplayInputError(
                f"--map {key}={src.topic}: no topic {src.topic!r} in {path} "
                f"(topics: {', '.join(sorted(topics))})"
            )
        sources[key] = src
    for signal in REQUIRED_SIGNALS:
        if f"front.{signal}" not in sources:
            raise ReplayInputError(
                f"{path}: no channel for the front {signal.replace('_', ' ')} "
                f"(expected {WHEELSET_SIGNALS[signal][0].topic('front')}, "
                f"or give --map {signal}=TOPIC); "
                f"the log has: {', '.join(sorted(topics))}"
            )
    wheelsets = (
        ("front", "rear") if all(f"rear.{s}" in sources for s in REQUIRED_SIGNALS) else ("front",)
    )
    return _Plan(
        sources=sources,
        wheelsets=wheelsets,
        topics=sorted({src.topic for src in sources.values()}),
        t0=t0,
        start_ns=None if start_s is None else t0 + int(round(start_s * 1e9)),
        end_ns=None if end_s is None else t0 + int(round(end_s * 1e9)),
    )


def read_streams(
    path: LogSource,
    *,
    mapping: Mapping[str, Source] | None = None,
    start_s: float | None = None,
    end_s: float | None = None,
) -> Streams:
    """Read the signals of a log onto the front yaw-rate clock (see the module notes).

    Parameters
    ----------
    path : the log.
    mapping : sources that replace the defaults (:func:`parse_map`).
    start_s, end_s : keep samples with start ≤ t − t0 < end, seconds from the log's start.

    Raises
    ------
    ReplayInputError : a required channel is missing (the message lists what the log has), a
        mapped topic or field is not there, the clock is not usable, or nothing is left.
    LogError : the file is not a readable log.
    """
    with opened(path) as log:
        plan = _plan(log, mapping, start_s, end_s)
        data = read_log(log, topics=plan.topics, start_ns=plan.start_ns, end_ns=plan.end_ns)
        path = log.path
    clock_src = plan.sources["front.yaw_rate"]
    t_ns, _ = _column(data, clock_src, "front.yaw_rate")
    if len(t_ns) < 2:
        raise ReplayInputError(
            f"{path}: fewer than 2 samples of {clock_src.topic} in the selected time range"
        )
    fs = _check_clock(t_ns, clock_src.topic, plan.t0)
    signals: dict[str, np.ndarray] = {}
    for key, src in plan.sources.items():
        ts, values = _column(data, src, key)
        signals[key] = _hold_onto(t_ns, ts, values)
    return Streams(
        t_ns=t_ns, t0_ns=plan.t0, sample_rate_hz=fs, wheelsets=plan.wheelsets, signals=signals
    )


def iter_streams(
    path: LogSource,
    *,
    mapping: Mapping[str, Source] | None = None,
    start_s: float | None = None,
    end_s: float | None = None,
    window_s: float = 60.0,
) -> Iterator[Streams]:
    """:func:`read_streams` window by window (module notes, Windows): each :class:`Streams`
    holds the clock samples of ``window_s`` seconds of log time; empty windows are skipped.

    Raises
    ------
    ReplayInputError, LogError : as :func:`read_streams`, when the window that holds the
        problem is reached (the mapping and the required channels are checked before the
        first window).
    """
    if not (np.isfinite(window_s) and window_s > 0):
        raise ValueError(f"window_s must be a positive number of seconds, got {window_s!r}")
    with opened(path) as log:
        yield from _windows(log, mapping, start_s, end_s, window_s)


def _windows(
    log: OpenLog,
    mapping: Mapping[str, Source] | None,
    start_s: float | None,
    end_s: float | None,
    window_s: float,
) -> Iterator[Streams]:
    path = log.path
    plan = _plan(log, mapping, start_s, end_s)
    window_ns = int(round(window_s * 1e9))
    buffers: dict[str, list[tuple[np.ndarray, dict[str, np.ndarray]]]] = {
        t: [] for t in plan.topics
    }
    state = _WindowState(plan, path)
    edge = (plan.start_ns if plan.start_ns is not None else plan.t0) + window_ns
    for topic, t, columns in iter_batches(
        log, topics=plan.topics, start_ns=plan.start_ns, end_ns=plan.end_ns
    ):
        # batches come in log-time order (a batch's first sample): every sample before `edge`
        # has been seen once a batch starts at or after it
        while t.size and t[0] >= edge:
            window = state.take(buffers, edge)
            if window is not None:
                yield window
            edge += window_ns
        buffers[topic].append((np.asarray(t), {k: np.asarray(v) for k, v in columns.items()}))
    window = state.take(buffers, None)
    if window is not None:
        yield window
    if state.clock_last is None or state.samples < 2:
        clock = plan.sources["front.yaw_rate"].topic
        raise ReplayInputError(
            f"{path}: fewer than 2 samples of {clock} in the selected time range"
        )


class _WindowState:
    """What :func:`iter_streams` carries from one window to the next."""

    def __init__(self, plan: _Plan, path: str) -> None:
        self.plan = plan
        self.path = path
        self.step: float | None = None
        self.fs = 0.0
        self.clock_last: int | None = None
        self.samples = 0
        #: per signal, the last (t_ns, value) before the current window
        self.carry: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    def take(
        self, buffers: dict[str, list[tuple[np.ndarray, dict[str, np.ndarray]]]], edge: int | None
    ) -> Streams | None:
        """The window of samples before ``edge`` (all that is buffered for None); what is at
        or after ``edge`` stays in ``buffers``."""
        data: dict[str, TopicData] = {}
        for topic, parts in buffers.items():
            if not parts:
                continue
            whole = concatenate_batches(topic, parts)
            n = whole.t_ns.size if edge is None else int(np.searchsorted(whole.t_ns, edge))
            head = {k: v[:n] for k, v in whole.columns.items()}
            data[topic] = TopicData(topic, whole.t_ns[:n], head)
            rest = whole.t_ns.size - n
            buffers[topic] = (
                [(whole.t_ns[n:], {k: v[n:] for k, v in whole.columns.items()})] if rest else []
            )
        plan = self.plan
        columns = {key: _column(data, src, key) for key, src in plan.sources.items()}
        clock_src = plan.sources["front.yaw_rate"]
        t_ns, _ = columns["front.yaw_rate"]
        if t_ns.size == 0:
            self._carry(columns)
            return None
        if self.step is None:
            if t_ns.size < 2:
                raise ReplayInputError(
                    f"{self.path}: fewer than 2 samples of {clock_src.topic} in the first "
                    "window; give a longer window"
                )
            self.fs = _check_clock(t_ns, clock_src.topic, plan.t0)
            self.step = float(np.median(np.diff(t_ns)))
        else:
            _check_clock(
                np.concatenate(([self.clock_last], t_ns)), clock_src.topic, plan.t0, self.step
            )
        signals: dict[str, np.ndarray] = {}
        for key, (ts, values) in columns.items():
            before = self.carry.get(key)
            if before is not None:
                ts, values = np.concatenate((before[0], ts)), np.concatenate((before[1], values))
            signals[key] = _hold_onto(t_ns, ts, values)
        self._carry(columns)
        self.clock_last = int(t_ns[-1])
        self.samples += t_ns.size
        return Streams(
            t_ns=t_ns,
            t0_ns=plan.t0,
            sample_rate_hz=self.fs,
            wheelsets=plan.wheelsets,
            signals=signals,
        )

    def _carry(self, columns: Mapping[str, tuple[np.ndarray, np.ndarray]]) -> None:
        """Keep each signal's last (t_ns, value) of this window for the next."""
        for key, (ts, values) in columns.items():
            if ts.size:
                self.carry[key] = (ts[-1:].copy(), values[-1:].copy())


def _column(data, src: Source, key: str) -> tuple[np.ndarray, np.ndarray]:
    topic = data.get(src.topic)
    if topic is None or (topic.t_ns.size == 0 and not topic.columns):
        return np.empty(0, np.int64), np.empty(0)
    fields = list(topic.columns)
    if src.field is None:
        if len(fields) != 1:
            raise ReplayInputError(
                f"{key}: topic {src.topic} has fields {', '.join(fields)}; name one "
                f"(--map {key.split('.', 1)[1]}={src.topic}.FIELD)"
            )
        field = fields[0]
    else:
        field = src.field
        if field not in topic.columns:
            raise ReplayInputError(
                f"{key}: topic {src.topic} has no field {field!r} (fields: {', '.join(fields)})"
            )
    return topic.t_ns, np.asarray(topic.columns[field], dtype=float)


def _check_clock(t_ns: np.ndarray, topic: str, t0: int, step: float | None = None) -> float:
    """The sample rate of the clock ``t_ns``; refuses disorder and uneven steps (against
    ``step`` when given, else the median step)."""
    dt = np.diff(t_ns)
    bad = np.flatnonzero(dt <= 0)
    if bad.size:
        k = bad[0]
        what = "duplicated" if dt[k] == 0 else "non-monotonic"
        raise ReplayInputError(
            f"{topic}: {what} timestamp at t = {(t_ns[k + 1] - t0) / 1e9:.6f} s; "
            "replay needs strictly increasing sample times"
        )
    step = float(np.median(dt)) if step is None else step
    off = np.flatnonzero(np.abs(dt - step) > STEP_TOLERANCE * step)
    if off.size:
        k = off[0]
        raise ReplayInputError(
            f"{topic}: uneven sampling at t = {(t_ns[k] - t0) / 1e9:.6f} s "
            f"(step {dt[k] / 1e6:.3f} ms, median {step / 1e6:.3f} ms); "
            "replay needs evenly spaced samples — resample the log first"
        )
    # integer-ns timestamps make 1/step inexact (300 Hz → 300.00003 Hz): round to 1 mHz
    return round(1e9 / step, 3)


def _hold_onto(clock: np.ndarray, t: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Latest value at or before each clock time (NaN before the first)."""
    if len(t) == 0:
        return np.full(len(clock), np.nan)
    if len(t) == len(clock) and np.array_equal(t, clock):
        return values
    idx = np.searchsorted(t, clock, side="right") - 1
    out = np.where(idx >= 0, values[np.maximum(idx, 0)], np.nan)
    return out
