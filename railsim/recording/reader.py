"""Reading logs: one opened log shared by everything a command reads, and the reader functions.

:class:`OpenLog` opens a file once: the summary of a complete file (no message is decoded to
open it), or one scan of a truncated or unindexed one; its topics, time span, metadata,
attachments and events are read from it as they are asked for, and the sample readers
(:func:`iter_batches`, :func:`read_log`, …) take it in place of a path, so a command that
reads a log several ways opens and scans it once. Every reader salvages the complete chunks
of a truncated file and says so with a :class:`~railsim.recording.errors.LogTruncatedWarning`.
"""

from __future__ import annotations

import contextlib
import functools
import heapq
import json
import os
import struct
import warnings
from collections.abc import Callable, Collection, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, ChunkIndex, Message, Metadata, Schema
from mcap.summary import Summary

from railsim.recording.blocks import MessageBlock, block_of, chunk_table
from railsim.recording.decoders import (
    Decoder,
    check_time_source,
    decoder_for,
    sample_counts,
)
from railsim.recording.errors import LogError, LogTimingWarning, LogTruncatedWarning
from railsim.recording.records import (
    RECORD_HEAD_SIZE,
    Damage,
    LogFile,
    Records,
    Scan,
    damage_error,
    decode_record,
    read_summary,
)
from railsim.recording.timing import Timing
from railsim.topics import EVENTS_TOPIC


@dataclass(frozen=True, eq=False)
class TopicData:
    """All samples of one topic.

    Attributes
    ----------
    topic : str
    t_ns : ndarray, shape (n,), int64
        Sample times, integer nanoseconds, non-decreasing.
    columns : dict of str to ndarray, each shape (n,), float64
        One array per field (NaN where a JSON message lacked the key).
    """

    topic: str
    t_ns: np.ndarray
    columns: dict[str, np.ndarray]


class OpenLog:
    """A log opened for reading: the index of a complete file, or the salvaged messages of a
    truncated (or unindexed) one, and everything else the file holds, read when asked for.

    Parameters
    ----------
    path : str or os.PathLike
    keep : callable, optional
        ``keep(topic)``: the topics whose messages a scan of a truncated or unindexed file
        holds on to (in memory, sorted by log time); default all of them, ``/events``
        included. A complete, indexed file is read chunk by chunk instead, whatever ``keep``.

    Attributes
    ----------
    path, size : the file and its size in bytes.
    truncated : the file has no footer (its writer was killed); ``complete_bytes`` is where
        its last complete record ends.
    chunks, samples : complete chunks, and samples of the sample channels found by a scan
        (``samples`` is 0 for an indexed file, which is not scanned).
    start_ns, end_ns : log times of the first and the last message (None without messages).
    channels : channel id -> (channel, schema or None).

    Raises
    ------
    LogError : the file is missing, empty, not MCAP or damaged.

    Notes
    -----
    Use as a context manager (or call :meth:`close`): the file stays memory-mapped while open.
    The truncation warning is given once per opened log, by the first reader that uses it.
    """

    def __init__(self, path: str | os.PathLike, keep: Callable[[str], bool] | None = None) -> None:
        self.path = os.fspath(path)
        self._file = LogFile(self.path)
        self.size = self._file.size
        self.truncated = False
        self.complete_bytes = self.size
        self.chunks = 0
        self.samples = 0
        self.start_ns: int | None = None
        self.end_ns: int | None = None  # log time of the last message
        self.channels: dict[int, tuple[Channel, Schema | None]] = {}
        self._summary: Summary | None = None
        self._index: list[ChunkIndex] | None = None
        self._salvaged: list[tuple[int, list[MessageBlock]]] = []  # (first log time, blocks)
        self._scanned_metadata: dict[str, dict[str, str]] | None = None
        self._scanned_attachments: dict[str, bytes] | None = None
        self._events: list[dict[str, Any]] | None = None
        self._warned = False
        try:
            if self._file.has_footer:
                self._open_index()
            if self._index is None:
                self._scan(keep or (lambda topic: True))
        except BaseException:
            self._file.close()
            raise

    def _open_index(self) -> None:
        try:
            summary = read_summary(self._file)
        except Damage as exc:
            raise damage_error(self.path, exc) from None
        if summary is None or not summary.chunk_indexes or not summary.channels:
            return
        self._summary = summary
        self.channels = {
            cid: (channel, summary.schemas.get(channel.schema_id))
            for cid, channel in sorted(summary.channels.items())
        }
        self.chunks = len(summary.chunk_indexes)
        self.start_ns = min(index.message_start_time for index in summary.chunk_indexes)
        self.end_ns = max(index.message_end_time for index in summary.chunk_indexes)
        self._index = sorted(
            summary.chunk_indexes, key=lambda i: (i.message_start_time, i.chunk_start_offset)
        )

    def _scan(self, keep: Callable[[str], bool]) -> None:
        schemas: dict[int, Schema] = {}
        metadata: dict[str, dict[str, str]] = {}
        attachments: dict[str, bytes] = {}
        loose: list[Message] = []  # messages outside chunks, in file order

        def add_channel(record: Channel) -> None:
            if record.schema_id != 0 and record.schema_id not in schemas:
                raise LogError(
                    f"{self.path}: channel {record.topic} refers to schema id "
                    f"{record.schema_id}, which is not in the file"
                )
            self.channels[record.id] = (record, schemas.get(record.schema_id))

        def add_blocks(blocks: list[MessageBlock]) -> None:
            kept = []
            for block in blocks:
                entry = self.channels.get(block.channel_id)
                if entry is None:
                    raise LogError(
                        f"{self.path}: message on channel id {block.channel_id}, which is not "
                        "defined before it"
                    )
                first, last = int(block.log_time.min()), int(block.log_time.max())
                self.start_ns = first if self.start_ns is None else min(self.start_ns, first)
                self.end_ns = last if self.end_ns is None else max(self.end_ns, last)
                if entry[0].topic != EVENTS_TOPIC:
                    self.samples += int(sample_counts(entry[0], block).sum())
                if keep(entry[0].topic):
                    kept.append(block)
            if kept:
                self._salvaged.append((min(int(b.log_time[0]) for b in kept), kept))

        def flush_loose() -> None:
            by_channel: dict[int, list[Message]] = {}
            for message in loose:
                by_channel.setdefault(message.channel_id, []).append(message)
            add_blocks(
                [
                    block_of(cid, sorted(ms, key=lambda m: m.log_time))
                    for cid, ms in by_channel.items()
                ]
            )
            loose.clear()

        records = Records(self._file)
        try:
            for offset, record in records:
                if isinstance(record, Message):
                    if record.channel_id not in self.channels:
                        raise LogError(
                            f"{self.path}: message on channel id {record.channel_id}, which is "
                            "not defined before it"
                        )
                    loose.append(record)
                    continue
                if loose:
                    flush_loose()
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    add_channel(record)
                elif isinstance(record, Chunk):
                    self.chunks += 1
                    table = chunk_table(record, offset)
                    for inner in table.others:
                        if isinstance(inner, Schema):
                            schemas[inner.id] = inner
                        elif isinstance(inner, Channel):
                            add_channel(inner)
                    add_blocks(table.blocks())
                elif isinstance(record, Metadata):
                    metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Attachment):
                    attachments[record.name] = bytes(record.data)
        except Damage as exc:
            raise damage_error(self.path, exc) from None
        if loose:
            flush_loose()
        self.truncated = records.truncated
        self.complete_bytes = records.end
        self._salvaged.sort(key=lambda item: item[0])
        self._scanned_metadata, self._scanned_attachments = metadata, attachments

    @property
    def topics(self) -> list[str]:
        """The channels' topics, each once, in channel-id order (``/events`` included)."""
        return list(dict.fromkeys(channel.topic for channel, _ in self.channels.values()))

    def warn_if_truncated(self) -> None:
        """Warn (:class:`LogTruncatedWarning`) that the file is truncated, once per opened log."""
        if self.truncated and not self._warned:
            self._warned = True
            warnings.warn(
                f"{self.path}: truncated log (no footer): read the {self.chunks} complete chunks "
                f"({self.samples} samples) in its first {self.complete_bytes} of {self.size} "
                "bytes",
                LogTruncatedWarning,
                stacklevel=3,  # the caller of the public function
            )

    @functools.cached_property
    def metadata(self) -> dict[str, dict[str, str]]:
        """The metadata records, ``name -> {key: value}``, the format record ``railsim``
        included."""
        if self._scanned_metadata is None:
            self._read_indexed_records()
        return self._scanned_metadata

    @functools.cached_property
    def attachments(self) -> dict[str, bytes]:
        """The attachments, ``name -> data`` (e.g. ``config.json``), their CRCs checked."""
        if self._scanned_attachments is None:
            self._read_indexed_records()
        return self._scanned_attachments

    def _read_indexed_records(self) -> None:
        """Metadata and attachments of an indexed file, from one scan of its top-level records
        (chunks are not decompressed), which also checks the data section's CRC: damage
        anywhere in the file is found whatever the reader goes on to read."""
        metadata: dict[str, dict[str, str]] = {}
        attachments: dict[str, bytes] = {}
        for record in Scan(self._file, expand_chunks=False):
            if isinstance(record, Metadata):
                metadata[record.name] = dict(record.metadata)
            elif isinstance(record, Attachment):
                attachments[record.name] = bytes(record.data)
        self._scanned_metadata, self._scanned_attachments = metadata, attachments

    def events(self) -> list[dict[str, Any]]:
        """The ``/events`` messages, decoded, in time order (``[]`` if the log has none).

        Raises
        ------
        LogError : ``/events`` is not a JSON channel of objects, or the file is damaged.
        """
        if self._events is None:
            self._events = self._read_events()
        return list(self._events)

    def _read_events(self) -> list[dict[str, Any]]:
        channels = [ch for ch, _ in self.channels.values() if ch.topic == EVENTS_TOPIC]
        if not channels:
            return []
        for channel in channels:
            if channel.message_encoding != "json":
                raise LogError(
                    f"{self.path}: {EVENTS_TOPIC} has message encoding "
                    f"{channel.message_encoding!r}, expected 'json'"
                )
        events = []
        ids = {cid for cid, (ch, _) in self.channels.items() if ch.topic == EVENTS_TOPIC}
        for _, blocks in self.chunk_blocks(ids, None):
            for block in blocks:
                for k in range(len(block)):
                    sequence = int(block.sequence[k])
                    try:
                        event = json.loads(block.payload(k))
                    except (ValueError, RecursionError):
                        raise LogError(f"{self.path}: event {sequence} is not valid JSON") from None
                    if not isinstance(event, dict):
                        raise LogError(f"{self.path}: event {sequence} is not a JSON object")
                    events.append((int(block.log_time[k]), event))
        events.sort(key=lambda item: item[0])
        return [event for _, event in events]

    def chunk_blocks(
        self, channel_ids: Collection[int], end_ns: int | None
    ) -> Iterator[tuple[int, list[MessageBlock]]]:
        """Per chunk, in order of its first log time: that time and the blocks of the
        ``channel_ids`` channels (their messages with ``log_time < end_ns``, sorted by log
        time). An indexed file's chunks are decompressed one by one, their pages released
        after; a salvaged file's come from memory."""
        wanted = set(channel_ids)
        if not wanted:
            return
        if self._index is None:
            for start, blocks in self._salvaged:
                mine = [_before(b, end_ns) for b in blocks if b.channel_id in wanted]
                mine = [b for b in mine if len(b)]
                if mine:
                    yield start, mine
            return
        for index in self._index:
            if end_ns is not None and index.message_start_time >= end_ns:
                continue
            if index.message_index_offsets and not wanted & index.message_index_offsets.keys():
                continue
            blocks = [_before(b, end_ns) for b in self._read_chunk(index).blocks(wanted)]
            blocks = [b for b in blocks if len(b)]
            if blocks:
                yield index.message_start_time, blocks

    def index_times(self, channel_ids: Collection[int]) -> np.ndarray | None:
        """The log times of the messages of ``channel_ids``, from the message indexes of an
        indexed file (no chunk is decompressed), in chunk order; None when the file has no
        such index (it is truncated, unindexed, or its writer left message indexes out).

        An index is trusted only as far as its record's head and its channel id: a reader that
        goes on to read the messages should check them against these times.

        Raises
        ------
        LogError : an index record that is not where the chunk index says, or malformed.
        """
        if self._index is None:
            return None
        wanted = set(channel_ids)
        parts = []
        for index in self._index:
            if not index.message_index_offsets:
                return None
            for cid in wanted & index.message_index_offsets.keys():
                offset = index.message_index_offsets[cid]
                head = self._file.record_at(offset)
                body = offset + RECORD_HEAD_SIZE
                if head is None or head[0] != Opcode.MESSAGE_INDEX or head[1] < 6:
                    raise damage_error(
                        self.path, Damage(offset, "a chunk index points at no message index")
                    )
                channel, length = struct.unpack_from("<HI", self._file.buf, body)
                if channel != cid or 6 + length > head[1] or length % 16:
                    raise damage_error(self.path, Damage(offset, "malformed message index record"))
                entries = np.frombuffer(self._file.buf, "<u8", count=length // 8, offset=body + 6)
                parts.append(entries[0::2].astype(np.int64))
        return np.concatenate(parts) if parts else np.empty(0, np.int64)

    def _read_chunk(self, index: ChunkIndex):
        offset = index.chunk_start_offset
        try:
            head = self._file.record_at(offset)
            if (
                head is None
                or head[0] != Opcode.CHUNK
                or RECORD_HEAD_SIZE + head[1] != index.chunk_length
            ):
                raise Damage(offset, "the chunk index does not point at a chunk record")
            body = self._file.buf[offset + RECORD_HEAD_SIZE : offset + RECORD_HEAD_SIZE + head[1]]
            table = chunk_table(decode_record(Opcode.CHUNK, body, offset), offset)
            self._file.release(offset, RECORD_HEAD_SIZE + head[1])
            return table
        except Damage as exc:
            raise damage_error(self.path, exc) from None

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> OpenLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _before(block: MessageBlock, end_ns: int | None) -> MessageBlock:
    """The messages of ``block`` logged before ``end_ns`` (all for None)."""
    if end_ns is None or int(block.log_time[-1]) < end_ns:
        return block
    return block.take(block.log_time < end_ns)


LogSource = str | os.PathLike | OpenLog
"""A log to read: a path (opened and closed by the reader) or an :class:`OpenLog` (kept open)."""


@contextlib.contextmanager
def opened(source: LogSource, keep: Callable[[str], bool] | None = None) -> Iterator[OpenLog]:
    """The :class:`OpenLog` of ``source``: the one given (left open), or the path opened for
    this read and closed after it (``keep`` as for :class:`OpenLog`)."""
    if isinstance(source, OpenLog):
        yield source
        return
    with OpenLog(source, keep) as log:
        yield log


def topic_list(topics: Sequence[str] | None) -> list[str] | None:
    if topics is None:
        return None
    names = [topics] if isinstance(topics, str) else list(dict.fromkeys(topics))
    if EVENTS_TOPIC in names:
        raise ValueError(f"{EVENTS_TOPIC} holds events, not samples: read it with read_events()")
    return names


def keep_topics(names: list[str] | None) -> Callable[[str], bool]:
    if names is None:
        return lambda topic: topic != EVENTS_TOPIC
    wanted = set(names)
    return lambda topic: topic in wanted


def select_topics(log: OpenLog, names: list[str] | None) -> tuple[list[str], dict[int, Decoder]]:
    """The topics to read (file order unless given) and a decoder per channel id."""
    by_topic: dict[str, list[int]] = {}
    for cid, (channel, _) in log.channels.items():
        by_topic.setdefault(channel.topic, []).append(cid)
    if names is None:
        names = [topic for topic in by_topic if topic != EVENTS_TOPIC]
    missing = [topic for topic in names if topic not in by_topic]
    if missing:
        state = " (truncated, so it may have been lost)" if log.truncated else ""
        raise LogError(
            f"{log.path}: no topic {', '.join(missing)} in this log{state}; "
            f"it has {', '.join(sorted(by_topic)) or 'no topics'}"
        )
    decoders = {
        cid: decoder_for(log.path, *log.channels[cid]) for topic in names for cid in by_topic[topic]
    }
    return names, decoders


def check_range(start_ns: int | None, end_ns: int | None) -> tuple[int | None, int | None]:
    bounds = []
    for name, value in (("start_ns", start_ns), ("end_ns", end_ns)):
        if value is not None and (
            isinstance(value, bool) or not isinstance(value, int | np.integer)
        ):
            raise ValueError(f"{name} must be integer nanoseconds or None, got {value!r}")
        bounds.append(None if value is None else int(value))
    if bounds[0] is not None and bounds[1] is not None and bounds[1] < bounds[0]:
        raise ValueError(f"end_ns ({bounds[1]}) is before start_ns ({bounds[0]})")
    return bounds[0], bounds[1]


#: How much later than its sample time a one-sample message may be logged (its receive
#: latency) when a read is timed by the publish time or the message's own stamp: messages are
#: cut by their log time, so a read to ``end_ns`` takes those logged up to this much later.
LATENESS_NS = 1_000_000_000


def batches(
    log: OpenLog,
    decoders: Mapping[int, Decoder],
    start_ns: int | None,
    end_ns: int | None,
    timing: Timing,
    *,
    time_source: str = "log",
    wanted: Mapping[str, Collection[str] | None] | None = None,
) -> Iterator[tuple[str, int, np.ndarray, dict[str, np.ndarray]]]:
    """Decoded batches ``(topic, key, t_ns, columns)`` in the order of their key (the log time
    of their first message), cut to the time range; their times go to ``timing``.

    Chunks are decoded as the log time reaches their start, so the batches pending at any time
    are those of the chunks overlapping it. ``wanted`` maps a topic to the field paths to
    decode (absent or None: all of them).
    """
    slack = 0 if time_source == "log" else LATENESS_NS
    cut = None if end_ns is None else end_ns + slack
    pending: list[tuple[int, int, str, np.ndarray, dict[str, np.ndarray]]] = []
    order = 0

    def emit(topic: str, t: np.ndarray, columns: dict[str, np.ndarray]):
        if start_ns is not None or end_ns is not None:
            keep = np.ones(t.shape, dtype=bool)
            if start_ns is not None:
                keep &= t >= start_ns
            if end_ns is not None:
                keep &= t < end_ns
            if not keep.all():
                t = t[keep]
                columns = {name: values[keep] for name, values in columns.items()}
        if t.size:
            timing.add(topic, t)
        return t, columns

    for start, blocks in log.chunk_blocks(decoders.keys(), cut):
        while pending and pending[0][0] < start:
            key, _, topic, t, columns = heapq.heappop(pending)
            t, columns = emit(topic, t, columns)
            if t.size:
                yield topic, key, t, columns
        for block in blocks:
            decoder = decoders[block.channel_id]
            fields = None if wanted is None else wanted.get(decoder.topic)
            for key, t, columns in decoder.batches(block, time_source, fields):
                heapq.heappush(pending, (key, order, decoder.topic, t, columns))
                order += 1
    while pending:
        key, _, topic, t, columns = heapq.heappop(pending)
        t, columns = emit(topic, t, columns)
        if t.size:
            yield topic, key, t, columns


def warn_timing(log: OpenLog, timing: Timing, *, gaps: bool) -> None:
    for problem in timing.problems(log.path, log.start_ns or 0, gaps=gaps):
        warnings.warn(problem, LogTimingWarning, stacklevel=4)  # the public function's caller


def iter_batches(
    path: LogSource,
    *,
    topics: Sequence[str] | None = None,
    start_ns: int | None = None,
    end_ns: int | None = None,
    time_source: str = "log",
) -> Iterator[tuple[str, np.ndarray, dict[str, np.ndarray]]]:
    """Stream ``(topic, t_ns, columns)`` batches in log-time order.

    Parameters
    ----------
    path : str, os.PathLike or OpenLog
    topics : sequence of str, optional
        Topics to read; default every sample topic (all but ``/events``).
    start_ns, end_ns : int, optional
        Keep samples with ``start_ns <= t_ns < end_ns`` (absolute integer nanoseconds).
    time_source : ``"log"``, ``"publish"`` or ``"header"``
        Where a one-sample channel's sample times come from (:mod:`~railsim.recording.
        decoders`); the project's batched channels carry their own.

    Yields
    ------
    topic : str
    t_ns : ndarray, shape (n,), int64
    columns : dict of str to ndarray, each shape (n,), float64
        May be read-only views of the message payload. A batch is one message of a batched
        channel, or the messages of a one-sample channel (JSON, ROS 2, protobuf) in one chunk.

    Raises
    ------
    LogError
        See :func:`read_log`.

    Warns
    -----
    LogTruncatedWarning, LogTimingWarning
        See :func:`read_log` (the timing warning comes when the iteration ends).

    Notes
    -----
    Batches come in the order of their messages' log time (a batch's first sample). On a
    complete file, chunks are decompressed as the iteration reaches them, so memory is bounded
    by the chunks overlapping in time; a truncated file is salvaged into memory first.
    """
    names = topic_list(topics)
    start_ns, end_ns = check_range(start_ns, end_ns)
    check_time_source(time_source)
    return _iter_batches(path, names, start_ns, end_ns, time_source)


def _iter_batches(
    path: LogSource,
    names: list[str] | None,
    start_ns: int | None,
    end_ns: int | None,
    time_source: str,
) -> Iterator[tuple[str, np.ndarray, dict[str, np.ndarray]]]:
    # opened at the first next(), closed with the iterator
    with opened(path, keep_topics(names)) as log:
        log.warn_if_truncated()
        _, decoders = select_topics(log, names)
        timing = Timing()
        for topic, _, t, columns in batches(
            log, decoders, start_ns, end_ns, timing, time_source=time_source
        ):
            yield topic, t, columns
        warn_timing(log, timing, gaps=False)


def _concatenate(
    topic: str, parts: list[tuple[np.ndarray, dict[str, np.ndarray]]], fields: dict[str, None]
) -> TopicData:
    if not parts:
        return TopicData(topic, np.empty(0, dtype=np.int64), {f: np.empty(0) for f in fields})
    t = np.concatenate([p[0] for p in parts]).astype(np.int64, copy=False)
    columns = {
        name: np.concatenate(
            [cols[name] if name in cols else np.full(ts.shape, np.nan) for ts, cols in parts]
        ).astype(np.float64, copy=False)
        for name in fields
    }
    if t.size > 1 and np.any(t[1:] < t[:-1]):
        order = np.argsort(t, kind="stable")
        t = t[order]
        columns = {name: values[order] for name, values in columns.items()}
    return TopicData(topic, t, columns)


def read_topics(
    log: OpenLog,
    names: list[str] | None,
    start_ns: int | None,
    end_ns: int | None,
    *,
    gaps: bool = False,
    time_source: str = "log",
) -> dict[str, TopicData]:
    """Whole topics; warns (``LogTimingWarning``) of disordered times and, with ``gaps``, gaps."""
    names, decoders = select_topics(log, names)
    timing = Timing()
    parts: dict[str, list[tuple[np.ndarray, dict[str, np.ndarray]]]] = {n: [] for n in names}
    fields: dict[str, dict[str, None]] = {n: {} for n in names}
    for decoder in decoders.values():
        fields[decoder.topic].update(dict.fromkeys(decoder.fields))
    for topic, _, t, columns in batches(
        log, decoders, start_ns, end_ns, timing, time_source=time_source
    ):
        parts[topic].append((t, columns))
        if len(columns) != len(fields[topic]) or not all(k in fields[topic] for k in columns):
            fields[topic].update(dict.fromkeys(columns))
    warn_timing(log, timing, gaps=gaps)
    return {topic: _concatenate(topic, parts[topic], fields[topic]) for topic in names}


def log_topics(path: LogSource) -> tuple[list[str], int | None]:
    """The topics of a log and its earliest log time, cheaply: from the summary of a complete
    file (no message is decoded), from one scan of a truncated one. What
    :func:`log_info` gives in full; the readers' errors (:class:`LogError`) apply."""
    with opened(path, keep=lambda topic: False) as log:
        return log.topics, log.start_ns


def log_time_span(path: LogSource) -> tuple[int | None, int | None]:
    """The log times of the first and the last message (ns), as cheaply as :func:`log_topics`
    (``None, None`` for a log without messages); the last message of a batched topic holds
    samples up to one batch later."""
    with opened(path, keep=lambda topic: False) as log:
        return log.start_ns, log.end_ns


def concatenate_batches(
    topic: str, parts: Sequence[tuple[np.ndarray, Mapping[str, np.ndarray]]]
) -> TopicData:
    """Batches of one topic (as :func:`iter_batches` yields them) as one :class:`TopicData`:
    the fields of every batch (NaN where a batch lacks one), sorted by time if they were not."""
    fields: dict[str, None] = {}
    for _, columns in parts:
        fields.update(dict.fromkeys(columns))
    return _concatenate(topic, list(parts), fields)


def read_log(
    path: LogSource,
    *,
    topics: Sequence[str] | None = None,
    start_ns: int | None = None,
    end_ns: int | None = None,
    time_source: str = "log",
) -> dict[str, TopicData]:
    """Read whole topics: every batch concatenated.

    Parameters
    ----------
    path : str, os.PathLike or OpenLog
    topics : sequence of str, optional
        Topics to read (result in this order); default every sample topic, in file order.
    start_ns, end_ns : int, optional
        Keep samples with ``start_ns <= t_ns < end_ns`` (absolute integer nanoseconds).
    time_source : ``"log"``, ``"publish"`` or ``"header"``
        As for :func:`iter_batches`.

    Returns
    -------
    dict of str to TopicData
        One entry per topic, empty arrays if no sample is in range. A one-sample channel (JSON,
        ROS 2, protobuf) has its numeric fields as columns (nested ones dotted:
        ``angular_velocity.z``) and its messages' times from ``time_source`` as ``t_ns``.

    Raises
    ------
    LogError
        File missing, empty, not MCAP or damaged (a CRC mismatch, a malformed record); a
        requested topic not in the log; a channel in an encoding railsim does not decode
        (:mod:`~railsim.recording.decoders`) or without the schema it needs; a payload that
        does not decode; ``time_source="header"`` on a channel without a stamp.
    ValueError
        Bad ``start_ns``/``end_ns`` or ``time_source``, or ``/events`` requested (use
        :func:`read_events`).

    Warns
    -----
    LogTruncatedWarning
        The file has no footer; every complete chunk was read.
    LogTimingWarning
        A topic has duplicated or decreasing sample times (returned sorted by time).
    """
    names = topic_list(topics)
    start_ns, end_ns = check_range(start_ns, end_ns)
    check_time_source(time_source)
    with opened(path, keep_topics(names)) as log:
        log.warn_if_truncated()
        return read_topics(log, names, start_ns, end_ns, time_source=time_source)


def read_events(path: LogSource) -> list[dict[str, Any]]:
    """The ``/events`` messages, decoded, in time order (``[]`` if the log has no events).

    Raises
    ------
    LogError
        As :func:`read_log`; or ``/events`` is not a JSON channel of objects.
    """
    with opened(path, lambda topic: topic == EVENTS_TOPIC) as log:
        log.warn_if_truncated()
        return log.events()


def read_metadata(path: LogSource) -> dict[str, dict[str, str]]:
    """The metadata records, ``name -> {key: value}``, including the format record ``railsim``."""
    with opened(path, lambda topic: False) as log:
        return dict(log.metadata)


def read_attachments(path: LogSource) -> dict[str, bytes]:
    """The attachments, ``name -> data`` (e.g. ``config.json``)."""
    with opened(path, lambda topic: False) as log:
        return dict(log.attachments)
