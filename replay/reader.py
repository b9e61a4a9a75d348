"""Any log into per-wheelset sample streams: topic map, time range, field time, one clock.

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
``KEY=TOPIC[.FIELD.PATH]`` points a signal elsewhere, in Foxglove's message-path style, in
every encoding railsim decodes (the project's own, JSON, ROS 2, protobuf):
``yaw_rate=/imu/gyro_z`` (a topic with one numeric field),
``yaw_rate=/imu/data.angular_velocity.z`` or ``rear.torque=/wrench.wrench.torque.z`` (a field
path inside a structured message). A key without a wheelset prefix means ``front``. A field
path is checked against the channel's schema before anything is read. A key given twice, a
mapped topic or field the log does not have, and a rear signal mapped while the rear lacks
one of its required signals are refused with :class:`MapError` (a usage error).

A wheelset whose yaw rate and torque are never both finite at a clock sample has nothing to
estimate from: the read is refused once the last sample is read.

Field time
----------
``time_source`` says where a one-sample channel's sample times come from: ``log`` (when the
logger received the message, the default), ``publish`` or ``header`` (the stamp the message
carries, ``header.stamp`` / ``timestamp``; a channel whose type has none keeps its log time,
with a warning). The project's batched channels carry each sample's time and ignore it. The
time origin ``t0`` (of ``t_s`` and of the time range) is the log's first log time, or, with
``publish`` or ``header``, the clock's first sample time in that source (a sensor's clock need
not be the logger's).

Clock
-----
The yaw-rate channel of the front wheelset is the clock. Its samples are read first, on their
own (the log times of a one-sample channel from the message indexes of an indexed file, checked
against the messages by the main read): they must be strictly increasing, and the sample rate
is that of the least-squares line through their times
(:func:`railsim.recording.timing.sample_rate_hz`, the rate ``railsim info`` shows), rounded to
1 mHz. Every step must be within 10 % of that line's step: a gap, a
duplicate, a jittered, receive-time or millisecond-quantised stamp is refused with one line
naming the topic, the time and the options that read it (``--time-source``, ``--resample``).
Every other signal is taken at each clock sample as its latest value at or before that time
(sample and hold, exact for the held torque); before its first value it is NaN, and the
estimators skip NaN samples.

Resampling
----------
With ``resample_hz`` the clock is ``t_start + round(j · 1e9 / resample_hz)`` ns, from the
first to the last recorded clock sample, ``t_start`` the least-squares line's time of the first
sample (the first sample's own for an even clock): where only the stamps scatter about the
sampling instants, the even clock falls on the instants, not on the first stamp's error. The
state signals (yaw rate, lateral displacement and velocity, yaw angle, the body's) are
interpolated linearly between their two neighbouring samples (NaN before the first and after
the last); the torque and the truth are held, as the actuator holds its torque between
updates: the latest sample stamped at or before the clock time plus half the recorded clock's
step (a stamp late or early by less than that does not move a torque to another step). A rate
at or below 0, or above the recorded clock's (beyond :data:`RATE_SLACK`, for clock drift), is
refused — resampling would invent samples — and so is a clock with a gap (a step more than
:data:`GAP_FACTOR` times its step): resampling does not fill gaps.

Windows
-------
:func:`iter_streams` reads the same streams as :func:`read_streams` window by window (clock
samples in ``[w, w + window)``), in one pass over the file after the clock's, with the chunks
decompressed as the time reaches them, so memory holds one window whatever the log's length.
The values held across a window boundary are carried over, and a window is cut once the log
time is :data:`WINDOW_SLACK_NS` past its end (so that the late stamps and the right-hand
neighbours of interpolation are in): the windows put end to end are exactly what
:func:`read_streams` returns.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from railsim.recording import LogError, LogSource, OpenLog, TopicData, concatenate_batches
from railsim.recording.decoders import ColumnsDecoder, Decoder, check_time_source
from railsim.recording.reader import (
    LATENESS_NS,
    batches,
    opened,
    select_topics,
    warn_timing,
)
from railsim.recording.timing import Timing, clock_step_ns
from railsim.topics import (
    BODY,
    BODY_SIGNALS,
    REQUIRED_SIGNALS,
    TRUTH_SIGNALS,
    WHEELSET_SIGNALS,
    WHEELSETS,
)

#: Largest accepted deviation of a clock step from the clock's (least-squares) step.
STEP_TOLERANCE = 0.10
#: How far above the recorded clock's rate a resample rate may be (its clock may drift).
RATE_SLACK = 1e-3
#: A clock step longer than this many clock steps is a gap, which resampling does not fill.
GAP_FACTOR = 2.0
#: How far past a window's end the log time must be before the window is cut: the lateness a
#: stamp may have behind its log time (:data:`railsim.recording.reader.LATENESS_NS`), and again
#: as much for the next sample of a signal to interpolate towards.
WINDOW_SLACK_NS = 2 * LATENESS_NS
#: The signals resampling holds (zero-order hold); it interpolates the others.
HELD_SIGNALS = ("torque", *TRUTH_SIGNALS)


class ReplayInputError(ValueError):
    """The log cannot be replayed as asked: the message names the channel and what is wrong."""


class MapError(ReplayInputError):
    """A ``--map`` entry that cannot be used on this log (a usage error): names the entry."""


@dataclass(frozen=True)
class Source:
    """Where one signal comes from: a topic and a field (dotted path) in it."""

    topic: str
    field: str | None  # None: the topic's only numeric field


@dataclass(frozen=True)
class Streams:
    """The signals of a log (or of one window of it) on one clock.

    Attributes
    ----------
    t_ns : (N,) int64 clock, absolute.
    t0_ns : the time origin (module notes, Field time): of ``t_s`` and of ``--start``/``--end``.
    sample_rate_hz : the clock's rate: the recorded clock's least-squares rate rounded to
        1 mHz, or the resample rate.
    wheelsets : wheelsets present (``("front",)`` or ``("front", "rear")``).
    signals : ``"front.yaw_rate"`` → (N,) float64, ``"body.yaw_angle"`` …
    total_samples : clock samples of the whole read (all windows).
    """

    t_ns: np.ndarray
    t0_ns: int
    sample_rate_hz: float
    wheelsets: tuple[str, ...]
    signals: dict[str, np.ndarray]
    total_samples: int = 0

    @property
    def t_s(self) -> np.ndarray:
        return (self.t_ns - self.t0_ns) / 1e9

    def has(self, key: str) -> bool:
        return key in self.signals

    @property
    def has_truth(self) -> bool:
        return all(self.has(f"{ws}.{s}") for ws in self.wheelsets for s in TRUTH_SIGNALS)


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
        if key in out:
            raise ReplayInputError(f"--map {entry!r}: {key} is mapped twice")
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


def check_read(
    start_s: float | None, end_s: float | None, time_source: str, resample_hz: float | None
) -> None:
    """The read settings, each refused with a one-line ``ValueError`` naming it."""
    check_time_source(time_source)
    for name, value in (("start_s", start_s), ("end_s", end_s)):
        if value is not None and not math.isfinite(value):
            raise ValueError(f"{name} must be a finite number of seconds, got {value!r}")
    if resample_hz is not None and not (math.isfinite(resample_hz) and resample_hz > 0):
        raise ReplayInputError(f"--resample must be a positive rate in Hz, got {resample_hz!r}")


@dataclass(frozen=True)
class _Plan:
    """What a read needs: the sources, wheelsets, decoders and fields, the range, the clock."""

    sources: dict[str, Source]
    wheelsets: tuple[str, ...]
    decoders: dict[int, Decoder]
    wanted: dict[str, set[str] | None]
    t0: int
    start_ns: int | None
    end_ns: int | None
    clock: np.ndarray  # the clock samples of the read (recorded or resampled)
    fs: float
    resampled: bool
    time_source: str
    hold_slack_ns: int  # half the recorded clock's step (resampling's hold)
    indexed: np.ndarray | None  # the recorded clock in range, when read from message indexes


def _plan(
    log: OpenLog,
    mapping: Mapping[str, Source] | None,
    start_s: float | None,
    end_s: float | None,
    time_source: str,
    resample_hz: float | None,
) -> _Plan:
    path, topics = log.path, log.topics
    log.warn_if_truncated()
    if not topics or log.start_ns is None:
        raise ReplayInputError(f"{path}: the log holds no samples")
    for key, src in (mapping or {}).items():
        if src.topic not in topics:
            raise MapError(
                f"--map {key}={src.topic}: no topic {src.topic!r} in {path} "
                f"(topics: {', '.join(sorted(topics))})"
            )
    defaults = {k: v for k, v in default_sources(topics).items() if k not in (mapping or {})}
    _, decoders = select_topics(
        log, sorted({src.topic for src in (*defaults.values(), *(mapping or {}).values())})
    )
    # a topic of the project's name whose schema lacks the project's field is someone else's
    sources = {k: v for k, v in defaults.items() if _has_field(v, decoders)}
    sources |= dict(mapping or {})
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
    rear_mapped = sorted(k for k in (mapping or {}) if k.startswith("rear."))
    if rear_mapped and "rear" not in wheelsets:
        missing = [s for s in REQUIRED_SIGNALS if f"rear.{s}" not in sources]
        raise MapError(
            f"--map {rear_mapped[0]}: the rear wheelset also needs "
            + " and ".join(
                f"a {s.replace('_', ' ')} ({WHEELSET_SIGNALS[s][0].topic('rear')} is not in "
                f"{path}; give --map rear.{s}=TOPIC)"
                for s in missing
            )
        )
    used = {src.topic for src in sources.values()}
    decoders = {cid: d for cid, d in decoders.items() if d.topic in used}
    sources = {
        key: _checked_field(key, src, decoders, mapped=key in (mapping or {}))
        for key, src in sources.items()
    }
    wanted: dict[str, set[str] | None] = {}
    for src in sources.values():
        have = wanted.setdefault(src.topic, set())
        if have is not None:
            wanted[src.topic] = None if src.field is None else have | {src.field}
    clock_src = sources["front.yaw_rate"]
    every, indexed = _clock_times(log, decoders, clock_src.topic, time_source)
    if every.size == 0:
        raise ReplayInputError(f"{path}: no sample of {clock_src.topic} in the log")
    t0 = int(log.start_ns) if time_source == "log" else int(every[0])
    start_ns = None if start_s is None else t0 + int(round(start_s * 1e9))
    end_ns = None if end_s is None else t0 + int(round(end_s * 1e9))
    lo = 0 if start_ns is None else int(np.searchsorted(every, start_ns, side="left"))
    hi = every.size if end_ns is None else int(np.searchsorted(every, end_ns, side="left"))
    recorded = every[lo:hi]
    try:
        clock, fs = _clock(recorded, log, clock_src.topic, t0, time_source, resample_hz, decoders)
    except ReplayInputError:
        # a clock refused on its indexes: refused on its messages, or the indexes are damaged
        if indexed and not np.array_equal(
            _clock_times(log, decoders, clock_src.topic, time_source, index=False)[0], every
        ):
            raise _damaged_index(log.path, clock_src.topic) from None
        raise
    return _Plan(
        sources=sources,
        wheelsets=wheelsets,
        decoders=decoders,
        wanted=wanted,
        t0=t0,
        start_ns=start_ns,
        end_ns=end_ns,
        clock=clock,
        fs=fs,
        resampled=resample_hz is not None,
        time_source=time_source,
        hold_slack_ns=int(clock_step_ns(recorded) // 2),
        indexed=recorded if indexed else None,
    )


def _has_field(src: Source, decoders: Mapping[int, Decoder]) -> bool:
    """Whether the channel of ``src`` may have its field: yes unless its schema says no."""
    fields = {f for d in decoders.values() if d.topic == src.topic for f in d.fields}
    return not fields or src.field in fields


def _checked_field(
    key: str, src: Source, decoders: Mapping[int, Decoder], *, mapped: bool = False
) -> Source:
    """``src`` with its field checked against the channel's schema (when it has one) and
    named when the topic has exactly one numeric field; a ``mapped`` source that does not
    fit is a :class:`MapError`."""
    error = MapError if mapped else ReplayInputError
    fields: dict[str, None] = {}
    for decoder in decoders.values():
        if decoder.topic == src.topic:
            fields.update(dict.fromkeys(decoder.fields))
    if not fields:  # a schema-less JSON channel: checked when read
        return src
    short = key.split(".", 1)[1] if key.startswith("front.") else key
    kind = next(
        (
            getattr(d, "type_name", None)
            for d in decoders.values()
            if d.topic == src.topic and getattr(d, "type_name", None)
        ),
        None,
    )
    what = f"{src.topic} ({kind})" if kind else src.topic
    if src.field is None:
        if len(fields) != 1:
            raise error(
                f"{key}: topic {what} has fields {', '.join(fields)}; name one "
                f"(--map {short}={src.topic}.FIELD)"
            )
        return Source(src.topic, next(iter(fields)))
    if src.field not in fields:
        raise error(
            f"--map {short}={src.topic}.{src.field}: {what} has no numeric field "
            f"{src.field!r} (fields: {', '.join(fields)})"
        )
    return src


def _clock_times(
    log: OpenLog,
    decoders: Mapping[int, Decoder],
    topic: str,
    time_source: str,
    index: bool = True,
) -> tuple[np.ndarray, bool]:
    """Every sample time of the clock's topic, sorted (the clock's own read: no columns), and
    whether they come from the message indexes: the log times of a one-sample channel of an
    indexed file are read there, without decompressing a chunk (the main read checks them
    against the messages)."""
    mine = {cid: d for cid, d in decoders.items() if d.topic == topic}
    one_sample = not any(isinstance(d, ColumnsDecoder) for d in mine.values())
    if index and time_source == "log" and one_sample:
        log.attachments  # noqa: B018 - one scan of the top level, its CRC over the indexes too
        indexed = log.index_times(mine)
        if indexed is not None:
            return np.sort(indexed, kind="stable"), True
    with warnings.catch_warnings():  # the main read gives the timing warnings
        warnings.simplefilter("ignore")
        parts = [
            t
            for _, _, t, _ in batches(
                log, mine, None, None, Timing(), time_source=time_source, wanted={topic: ()}
            )
        ]
    if not parts:
        return np.empty(0, np.int64), False
    return np.sort(np.concatenate(parts).astype(np.int64), kind="stable"), False


def _clock(
    t_ns: np.ndarray,
    log: OpenLog,
    topic: str,
    t0: int,
    time_source: str,
    resample_hz: float | None,
    decoders: Mapping[int, Decoder],
) -> tuple[np.ndarray, float]:
    """The replay's clock and rate from the recorded clock samples ``t_ns`` (sorted): refuses
    duplicates and (unless resampling) uneven steps; builds the resampled clock."""
    if t_ns.size < 2:
        raise ReplayInputError(
            f"{log.path}: fewer than 2 samples of {topic} in the selected time range"
        )
    dt = np.diff(t_ns)
    same = np.flatnonzero(dt == 0)
    if same.size:
        raise ReplayInputError(
            f"{topic}: duplicated timestamp at t = {(t_ns[same[0] + 1] - t0) / 1e9:.6f} s; "
            "replay needs strictly increasing sample times"
        )
    if resample_hz is not None:
        return even_clock(t_ns, resample_hz, topic, t0), float(resample_hz)
    step = clock_step_ns(t_ns)
    rate = round(1e9 / step, 3)
    off = np.flatnonzero(np.abs(dt - step) > STEP_TOLERANCE * step)
    if off.size:
        k = off[0]
        options = "--resample HZ interpolates it onto an even clock"
        if time_source != "header" and _offers_stamps(log, decoders, topic):
            options = (
                "--time-source header takes the sample times the messages carry, "
                "--resample HZ interpolates onto an even clock"
            )
        raise ReplayInputError(
            f"{topic}: uneven sampling at t = {(t_ns[k] - t0) / 1e9:.6f} s "
            f"(step {dt[k] / 1e6:.3f} ms, the clock's {step / 1e6:.3f} ms, times from "
            f"{time_source}); replay needs evenly spaced samples: {options}"
        )
    return t_ns, rate


def _offers_stamps(log: OpenLog, decoders: Mapping[int, Decoder], topic: str) -> bool:
    """Whether the messages of ``topic`` carry their own time stamp (a JSON channel's first
    chunk is read to know)."""
    mine = {cid: d for cid, d in decoders.items() if d.topic == topic}
    if any(d.stamped for d in mine.values()):
        return True
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            first = batches(log, mine, None, None, Timing(), time_source="header", wanted={})
            next(first, None)
            first.close()
        except LogError:
            return False
    return any(d.stamped for d in mine.values())


def even_clock(t_ns: np.ndarray, resample_hz: float, what: str, t0: int) -> np.ndarray:
    """The even clock at ``resample_hz`` from the first to the last of the recorded clock
    samples ``t_ns`` (sorted, strictly increasing), ``t_first + round(j · 1e9 / hz)`` ns.

    Raises
    ------
    ReplayInputError : a rate at or below 0 or above the recorded clock's (beyond
        :data:`RATE_SLACK`), or a gap in the recorded clock (a step over :data:`GAP_FACTOR`
        clock steps); ``what`` names the clock, ``t0`` is the origin of the times named.

    Notes
    -----
    The clock starts on the least-squares line through the recorded times at the first sample
    (``t_first`` itself for an even clock, to the nanosecond), so that it falls on the sampling
    instants when only the stamps scatter (jitter, receive latency).
    """
    if not (math.isfinite(resample_hz) and resample_hz > 0):
        raise ReplayInputError(f"--resample must be a positive rate in Hz, got {resample_hz!r}")
    step = clock_step_ns(t_ns)
    rate = round(1e9 / step, 3)
    dt = np.diff(t_ns)
    gap = np.flatnonzero(dt > GAP_FACTOR * step)
    if gap.size:
        k = gap[0]
        raise ReplayInputError(
            f"{what}: gap of {dt[k] / 1e9:.6f} s after t = {(t_ns[k] - t0) / 1e9:.6f} s "
            f"({dt[k] / step:.1f} clock steps): --resample does not fill gaps; replay the "
            "stretches on either side with --start/--end"
        )
    if resample_hz > rate * (1 + RATE_SLACK):
        raise ReplayInputError(
            f"--resample {resample_hz:g}: above the rate of the clock {what}, {rate:.3f} Hz; "
            f"resampling would invent samples (give at most {rate:.3f})"
        )
    # the phase of the least-squares line (its value at the first sample): stamps that scatter
    # about the true sampling instants put the clock on them, not on the first stamp's error
    k = np.arange(t_ns.size, dtype=np.float64)
    rel = (t_ns - t_ns[0]).astype(np.float64)
    phase = int(round(float(np.mean(rel) - step * np.mean(k))))
    start = int(t_ns[0]) + phase
    n = int(math.floor((int(t_ns[-1]) - start) * resample_hz / 1e9 + 1e-9)) + 1
    return start + np.round(np.arange(n) * (1e9 / resample_hz)).astype(np.int64)


def resample(
    clock: np.ndarray, t: np.ndarray, values: np.ndarray, *, hold: bool, slack_ns: int = 0
) -> np.ndarray:
    """``values`` sampled at ``t`` (sorted), on ``clock``: interpolated, or held (module notes,
    Resampling): the latest value stamped at or before each clock time plus ``slack_ns``, NaN
    before the first."""
    if not hold:
        return _interpolate(clock, t, values)
    return _hold_onto(clock + slack_ns if slack_ns else clock, t, values)


def read_streams(
    path: LogSource,
    *,
    mapping: Mapping[str, Source] | None = None,
    start_s: float | None = None,
    end_s: float | None = None,
    time_source: str = "log",
    resample_hz: float | None = None,
) -> Streams:
    """Read the signals of a log onto the front yaw-rate clock (see the module notes).

    Parameters
    ----------
    path : the log.
    mapping : sources that replace the defaults (:func:`parse_map`).
    start_s, end_s : keep samples with start ≤ t − t0 < end, seconds from the time origin.
    time_source : ``"log"``, ``"publish"`` or ``"header"`` (module notes, Field time).
    resample_hz : resample onto an even clock at this rate (module notes, Resampling).

    Raises
    ------
    ReplayInputError : a required channel is missing (the message lists what the log has), a
        mapped topic or field is not there, the clock is not usable, a resample rate is out
        of range, or nothing is left.
    LogError : the file is not a readable log, or a channel read is not decodable.
    """
    check_read(start_s, end_s, time_source, resample_hz)
    with opened(path) as log:
        plan = _plan(log, mapping, start_s, end_s, time_source, resample_hz)
        (whole,) = _windows(log, plan, None)
    return whole


def iter_streams(
    path: LogSource,
    *,
    mapping: Mapping[str, Source] | None = None,
    start_s: float | None = None,
    end_s: float | None = None,
    window_s: float = 60.0,
    time_source: str = "log",
    resample_hz: float | None = None,
) -> Iterator[Streams]:
    """:func:`read_streams` window by window (module notes, Windows): each :class:`Streams`
    holds the clock samples of ``window_s`` seconds; empty windows are skipped.

    Raises
    ------
    ReplayInputError, LogError : as :func:`read_streams`; the mapping, the required channels
        and the clock are checked before the first window, a channel's decoding when the
        window that holds the problem is reached.
    """
    if not (np.isfinite(window_s) and window_s > 0):
        raise ValueError(f"window_s must be a positive number of seconds, got {window_s!r}")
    check_read(start_s, end_s, time_source, resample_hz)
    with opened(path) as log:
        plan = _plan(log, mapping, start_s, end_s, time_source, resample_hz)
        yield from _windows(log, plan, int(round(window_s * 1e9)))


def _windows(log: OpenLog, plan: _Plan, window_ns: int | None) -> Iterator[Streams]:
    """The windows of ``window_ns`` (None: one window, the whole read)."""
    topics = sorted(plan.wanted)
    buffers: dict[str, list[tuple[np.ndarray, dict[str, np.ndarray]]]] = {t: [] for t in topics}
    state = _WindowState(plan, log.path)
    origin = plan.t0 if plan.start_ns is None else plan.start_ns
    edge = None if window_ns is None else origin + window_ns
    timing = Timing()
    lead: int | None = None  # the most a batch's key (log time) ran ahead of its samples
    clock_topic = plan.sources["front.yaw_rate"].topic
    seen = [0, 0]  # clock samples read, and their sum (mod 2**64)
    for topic, key, t, columns in batches(
        log,
        plan.decoders,
        plan.start_ns,
        plan.end_ns,
        timing,
        time_source=plan.time_source,
        wanted=plan.wanted,
    ):
        # batches come in key order: every message logged before `key` has been seen, and
        # with it every sample more than `lead` (plus the slack) before `key`
        if t.size:
            ahead = key - int(t.min())
            lead = ahead if lead is None else max(lead, ahead)
        while edge is not None and lead is not None and key - lead >= edge + WINDOW_SLACK_NS:
            window = state.take(buffers, edge)
            if window is not None:
                yield window
            edge += window_ns
        buffers[topic].append((np.asarray(t), {k: np.asarray(v) for k, v in columns.items()}))
        if topic == clock_topic:
            seen[0] += t.size
            seen[1] = (seen[1] + _checksum(t)) % 2**64
    warn_timing(log, timing, gaps=False)
    if plan.indexed is not None and (
        seen[0] != plan.indexed.size or seen[1] != _checksum(plan.indexed)
    ):
        raise _damaged_index(log.path, clock_topic)
    while state.left:
        window = state.take(buffers, edge)
        if window is not None:
            yield window
        if edge is None:
            break
        edge += window_ns
    state.check_finite()


def _damaged_index(path: str, topic: str) -> LogError:
    return LogError(
        f"{path}: the message indexes of {topic} disagree with its messages: the file is "
        "damaged; `railsim recover` writes it with new indexes"
    )


def _checksum(t_ns: np.ndarray) -> int:
    """The sum of times modulo 2**64 (array sums wrap without a warning)."""
    return int(np.sum(np.ascontiguousarray(t_ns).view(np.uint64), dtype=np.uint64))


class _WindowState:
    """What :func:`iter_streams` carries from one window to the next."""

    def __init__(self, plan: _Plan, path: str) -> None:
        self.plan = plan
        self.path = path
        self.done = 0  # clock samples given out
        #: per signal, the last (t_ns, value) before the current window
        self.carry: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        #: the wheelsets that had a clock sample with a finite yaw rate and torque
        self.finite: set[str] = set()

    def check_finite(self) -> None:
        """Refuse a read in which a wheelset never had a finite yaw rate and torque at once."""
        for ws in self.plan.wheelsets:
            if ws not in self.finite:
                topics = " and ".join(
                    dict.fromkeys(self.plan.sources[f"{ws}.{s}"].topic for s in REQUIRED_SIGNALS)
                )
                raise ReplayInputError(
                    f"{self.path}: no finite yaw-rate/torque sample on {topics}"
                    + (
                        " in the selected time range"
                        if self.plan.start_ns or self.plan.end_ns
                        else ""
                    )
                    + ": nothing to estimate from"
                )

    @property
    def left(self) -> bool:
        return self.done < self.plan.clock.size

    def take(
        self, buffers: dict[str, list[tuple[np.ndarray, dict[str, np.ndarray]]]], edge: int | None
    ) -> Streams | None:
        """The window of clock samples before ``edge`` (all that are left for None); what is
        at or after ``edge`` stays in ``buffers``."""
        plan = self.plan
        data: dict[str, TopicData] = {}
        peeks: dict[str, TopicData] = {}
        for topic, parts in buffers.items():
            if not parts:
                continue
            whole = concatenate_batches(topic, parts)
            n = whole.t_ns.size if edge is None else int(np.searchsorted(whole.t_ns, edge))
            data[topic] = TopicData(
                topic, whole.t_ns[:n], {k: v[:n] for k, v in whole.columns.items()}
            )
            # what resampling looks at past the edge: the next sample (to interpolate
            # towards), and those a hold's slack reaches
            reach = n + 1
            if edge is not None and plan.resampled:
                reach = max(reach, int(np.searchsorted(whole.t_ns, edge + plan.hold_slack_ns)))
            peeks[topic] = TopicData(
                topic, whole.t_ns[n:reach], {k: v[n:reach] for k, v in whole.columns.items()}
            )
            buffers[topic] = (
                [(whole.t_ns[n:], {k: v[n:] for k, v in whole.columns.items()})]
                if whole.t_ns.size > n
                else []
            )
        stop = plan.clock.size if edge is None else int(np.searchsorted(plan.clock, edge))
        clock = plan.clock[self.done : stop]
        columns = {key: _column(data, src, key) for key, src in plan.sources.items()}
        signals: dict[str, np.ndarray] = {}
        if clock.size:
            for key, (ts, values) in columns.items():
                before = self.carry.get(key)
                if before is not None:
                    ts, values = (
                        np.concatenate((before[0], ts)),
                        np.concatenate((before[1], values)),
                    )
                hold = not plan.resampled or key.split(".", 1)[1] in HELD_SIGNALS
                if plan.resampled:
                    after = _column(peeks, plan.sources[key], key)
                    ts, values = np.concatenate((ts, after[0])), np.concatenate((values, after[1]))
                slack = plan.hold_slack_ns if plan.resampled else 0
                signals[key] = resample(clock, ts, values, hold=hold, slack_ns=slack)
        for key, (ts, values) in columns.items():
            if ts.size:
                self.carry[key] = (ts[-1:].copy(), values[-1:].copy())
        if not clock.size:
            return None
        for ws in set(plan.wheelsets) - self.finite:
            yaw, torque = signals[f"{ws}.yaw_rate"], signals[f"{ws}.torque"]
            if np.any(np.isfinite(yaw) & np.isfinite(torque)):
                self.finite.add(ws)
        self.done = stop
        return Streams(
            t_ns=clock,
            t0_ns=plan.t0,
            sample_rate_hz=plan.fs,
            wheelsets=plan.wheelsets,
            signals=signals,
            total_samples=int(plan.clock.size),
        )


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


def _hold_onto(clock: np.ndarray, t: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Latest value at or before each clock time (NaN before the first)."""
    if len(t) == 0:
        return np.full(len(clock), np.nan)
    if len(t) == len(clock) and np.array_equal(t, clock):
        return values
    idx = np.searchsorted(t, clock, side="right") - 1
    out = np.where(idx >= 0, values[np.maximum(idx, 0)], np.nan)
    return out


def _interpolate(clock: np.ndarray, t: np.ndarray, values: np.ndarray) -> np.ndarray:
    """The straight line between the samples on either side of each clock time (the sample
    itself where a clock time is one), NaN outside the samples' span."""
    if len(t) == 0:
        return np.full(len(clock), np.nan)
    if len(t) == len(clock) and np.array_equal(t, clock):
        return values
    base = t[0]  # relative times are exact in float64
    x = (clock - base).astype(np.float64)
    xp = (t - base).astype(np.float64)
    out = np.interp(x, xp, values, left=np.nan, right=np.nan)
    # an exact sample time is the sample, even beside a NaN neighbour
    at = np.searchsorted(t, clock)
    hit = (at < t.size) & (t[np.minimum(at, t.size - 1)] == clock)
    out[hit] = values[at[hit]]
    return out
