"""What is in a log, like ``mcap info``: one full scan, every CRC checked."""

from __future__ import annotations

import contextlib
import json
import os
import warnings
from collections.abc import Mapping
from typing import Any

import numpy as np
from mcap.records import Attachment, Channel, Chunk, Header, Message, Metadata, Schema

from railsim.recording.blocks import MessageBlock, block_of, chunk_table
from railsim.recording.decoders import (
    DECODED,
    batch_times,
    check_time_source,
    decoder_for,
    json_problem,
    sample_counts,
)
from railsim.recording.errors import LogError, LogTimingWarning
from railsim.recording.format import FORMAT_METADATA, MESSAGE_ENCODING
from railsim.recording.records import Damage, LogFile, Records, damage_error
from railsim.recording.timing import Timing, sample_rate_hz, step_deviation
from railsim.topics import EVENTS_TOPIC


class _Channel:
    """What :func:`log_info` gathers of one channel while it scans."""

    def __init__(self, channel: Channel, schema: Schema | None, path: str) -> None:
        self.channel = channel
        self.schema = schema
        self.messages = 0
        self.samples = 0
        self.first: int | None = None  # log time of the first message
        self.last: int | None = None  # the latest sample time
        self.times: list[np.ndarray] = []  # sample times in the chosen time source
        self.problem: str | None = None  # why railsim does not decode it
        self.note: str | None = None  # why its header times could not be taken
        self.decoder: Any = None
        self.stamped = False
        self.where = f"{path}: channel {channel.topic}"
        try:
            self.decoder = decoder_for(path, channel, schema)
        except LogError as exc:
            self.problem = str(exc)


def log_info(path: str | os.PathLike, *, time_source: str = "log") -> dict[str, Any]:
    """What is in a log, like ``mcap info``; JSON-serialisable.

    Parameters
    ----------
    path : the log.
    time_source : ``"log"``, ``"publish"`` or ``"header"``: the sample times the rates and
        steps of the one-sample channels are computed from (as ``railsim replay
        --time-source`` reads them; :mod:`~railsim.recording.decoders`).

    Returns
    -------
    dict
        ``path``, ``size_bytes``, ``profile``, ``library``, ``schema_version`` (int, or None if
        the file has no ``railsim`` metadata record), ``truncated`` (no footer),
        ``complete_bytes`` (the bytes up to the last complete record), ``start_ns`` (earliest
        log time: the first sample), ``end_ns`` (latest sample time), ``duration_s``,
        ``messages``, ``samples`` (of the sample channels, all but ``/events``),
        ``time_source``, ``channels`` (list of ``topic, schema, schema_encoding,
        message_encoding, decoded`` (railsim decodes it), ``time_sources`` (those the channel
        offers: ``log`` and ``publish`` for every one-sample channel, ``header`` when its
        messages carry a stamp; ``payload`` for a batched channel), ``fields``, ``messages``,
        ``samples``, ``start_ns, end_ns, rate_hz, step_deviation, duplicated_times,
        decreasing_times, max_step_ns``), ``metadata`` (``name -> {key: value}``),
        ``attachments`` (list of ``name, media_type, size``), ``chunks``, ``compression``,
        ``compressed_bytes``, ``uncompressed_bytes``, ``warnings`` (one line each: the
        truncation, sample times that are not strictly increasing, the largest gap of a topic
        when it exceeds twice the topic's typical step, a channel the readers cannot decode:
        an unknown encoding, a missing or unreadable schema, a JSON channel whose first message
        is not an object).

    Raises
    ------
    LogError
        File missing, empty, not MCAP or damaged (a CRC mismatch of a chunk, an attachment,
        the data section or the summary; a malformed record); a batch payload whose size
        does not match.
    ValueError
        An unknown ``time_source``.

    Notes
    -----
    The whole file is read (a truncated one up to its last complete record) and every CRC is
    checked. ``rate_hz`` of a channel is the rate of the least-squares line through its
    sample times against the sample index, rounded to 1 mHz
    (:func:`~railsim.recording.timing.sample_rate_hz`): the rate ``railsim replay`` takes for
    its clock; None below two samples. ``step_deviation`` is the largest distance of a step
    from that line's step, as a fraction of it: 0 for an even clock, 0.2 for 300 Hz stamped
    to whole milliseconds (replay refuses a clock beyond 0.1 unless it resamples it).
    """
    path = os.fspath(path)
    check_time_source(time_source)
    header: Header | None = None
    schemas: dict[int, Schema] = {}
    channels: dict[int, _Channel] = {}
    timing = Timing()
    metadata: dict[str, dict[str, str]] = {}
    attachments: list[dict[str, Any]] = []
    compressions: dict[str, int] = {}
    sizes = [0, 0]
    notes: list[str] = []
    loose: list[Message] = []

    def add_channel(record: Channel) -> None:
        if record.id not in channels:
            channels[record.id] = _Channel(record, schemas.get(record.schema_id), path)

    def add_block(block: MessageBlock) -> None:
        entry = channels.get(block.channel_id)
        if entry is None:
            raise LogError(f"{path}: message on undefined channel id {block.channel_id}")
        channel = entry.channel
        if channel.message_encoding == MESSAGE_ENCODING:
            t = batch_times(path, channel, block)
        elif channel.topic == EVENTS_TOPIC:
            t = block.log_time
        else:
            if channel.message_encoding == "json" and entry.messages == 0:
                problem = json_problem(path, channel, block.payload(0), int(block.sequence[0]))
                entry.problem = entry.problem or (problem[0] if problem else None)
            t = _one_sample_times(entry, block, time_source)
        if channel.topic != EVENTS_TOPIC:
            timing.add(channel.topic, t)
            entry.times.append(t)
        entry.messages += len(block)
        entry.samples += int(sample_counts(channel, block).sum())
        first = int(block.log_time.min())
        last = int(t.max()) if t.size else int(block.log_time.max())
        entry.first = first if entry.first is None else min(entry.first, first)
        entry.last = last if entry.last is None else max(entry.last, last)

    def flush_loose() -> None:
        by_channel: dict[int, list[Message]] = {}
        for message in loose:
            by_channel.setdefault(message.channel_id, []).append(message)
        for cid, messages in by_channel.items():
            add_block(block_of(cid, messages))
        loose.clear()

    with LogFile(path) as log:
        records = Records(log)
        try:
            for offset, record in records:
                if isinstance(record, Message):
                    loose.append(record)
                    continue
                if loose:
                    flush_loose()
                if isinstance(record, Channel):
                    add_channel(record)
                elif isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Chunk):
                    name = record.compression or "none"
                    compressions[name] = compressions.get(name, 0) + 1
                    sizes[0] += len(record.data)
                    sizes[1] += record.uncompressed_size
                    table = chunk_table(record, offset)
                    for inner in table.others:
                        if isinstance(inner, Schema):
                            schemas[inner.id] = inner
                        else:
                            add_channel(inner)
                    for block in table.blocks():
                        add_block(block)
                elif isinstance(record, Metadata):
                    metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Attachment):
                    attachments.append(
                        {
                            "name": record.name,
                            "media_type": record.media_type,
                            "size": len(record.data),
                        }
                    )
                elif isinstance(record, Header):
                    header = record
        except Damage as exc:
            raise damage_error(path, exc) from None
        if loose:
            flush_loose()
        size = log.size
    channel_rows = [_row(entry, timing, time_source) for _, entry in sorted(channels.items())]
    starts = [e.first for e in channels.values() if e.first is not None]
    ends = [e.last for e in channels.values() if e.last is not None]
    start_ns = min(starts) if starts else None
    end_ns = max(ends) if ends else None
    version = metadata.get(FORMAT_METADATA, {}).get("schema_version")
    samples = sum(r["samples"] for r in channel_rows if r["topic"] != EVENTS_TOPIC)
    messages = sum(e.messages for e in channels.values())
    chunks = sum(compressions.values())
    if records.truncated:
        notes.insert(
            0,
            f"{path}: truncated (no footer): salvaged {chunks} complete chunks, {samples} "
            f"samples in {messages} messages, from the first {records.end} of {size} "
            "bytes",
        )
    notes.extend(timing.problems(path, start_ns or 0, gaps=True))
    for _, entry in sorted(channels.items()):
        notes.extend(n for n in (entry.problem, entry.note) if n is not None)
    return {
        "path": path,
        "size_bytes": size,
        "profile": None if header is None else header.profile,
        "library": None if header is None else header.library,
        "schema_version": int(version) if version is not None and version.isdigit() else None,
        "truncated": records.truncated,
        "complete_bytes": records.end,
        "start_ns": start_ns,
        "end_ns": end_ns,
        "duration_s": 0.0 if start_ns is None else (end_ns - start_ns) / 1e9,
        "messages": messages,
        "samples": samples,
        "time_source": time_source,
        "channels": channel_rows,
        "metadata": metadata,
        "attachments": attachments,
        "chunks": chunks,
        "compression": ", ".join(sorted(compressions)) or "none",
        "compressed_bytes": sizes[0],
        "uncompressed_bytes": sizes[1],
        "warnings": notes,
    }


def _one_sample_times(entry: _Channel, block: MessageBlock, time_source: str) -> np.ndarray:
    """A one-sample block's times in ``time_source``; the log times where the channel has no
    stamp (noted once) or cannot be decoded."""
    decoder = entry.decoder
    if decoder is not None and (time_source == "header" or entry.messages == 0):
        probe = block if time_source == "header" else block.take(np.arange(1))
        try:
            with warnings.catch_warnings():  # noted below instead
                warnings.simplefilter("ignore", LogTimingWarning)
                t = decoder.batches(probe, "header", ())[0][1]
        except LogError as exc:
            entry.note = entry.note or str(exc)
            t = None
        entry.stamped = decoder.stamped
        if time_source == "header":
            if not entry.stamped and entry.note is None:
                entry.note = (
                    f"{entry.where}: its messages carry no time stamp; its times are its log "
                    "times (--time-source header)"
                )
            if t is not None:
                return t
    return block.publish_time if time_source == "publish" else block.log_time


def _row(entry: _Channel, timing: Timing, time_source: str) -> dict[str, Any]:
    channel, schema = entry.channel, entry.schema
    fields: list[str] | None = None
    if channel.message_encoding == MESSAGE_ENCODING and schema is not None:
        with contextlib.suppress(ValueError, KeyError, TypeError):
            fields = list(json.loads(schema.data)["x-railsim-fields"])
    elif entry.decoder is not None and entry.decoder.fields:
        fields = list(entry.decoder.fields)
    times = np.sort(np.concatenate(entry.times)) if entry.times else np.empty(0, np.int64)
    order = timing.topics.get(channel.topic)
    spread = times.size >= 2 and times[-1] > times[0]
    if channel.message_encoding == MESSAGE_ENCODING:
        sources = ["payload"]
    else:
        sources = ["log", "publish"] + (["header"] if entry.stamped else [])
    return {
        "topic": channel.topic,
        "schema": "" if schema is None else schema.name,
        "schema_encoding": "" if schema is None else schema.encoding,
        "message_encoding": channel.message_encoding,
        "decoded": entry.problem is None and channel.message_encoding in DECODED,
        "time_sources": sources,
        "fields": fields,
        "messages": entry.messages,
        "samples": entry.samples,
        "start_ns": entry.first,
        "end_ns": entry.last,
        "rate_hz": sample_rate_hz(times) if spread else None,
        "step_deviation": step_deviation(times) if spread else None,
        "duplicated_times": 0 if order is None else order.duplicated,
        "decreasing_times": 0 if order is None else order.decreasing,
        "max_step_ns": None if order is None or order.samples < 2 else order.max_step_ns,
    }


def _human_bytes(n: int) -> str:
    size = float(n)
    for unit in ("B", "KiB", "MiB", "GiB"):
        if size < 1024 or unit == "GiB":
            return f"{n} B" if unit == "B" else f"{size:.2f} {unit}"
        size /= 1024
    return f"{n} B"


def format_info(info: Mapping[str, Any]) -> str:
    """Human-readable text of :func:`log_info`, laid out like ``mcap info``."""

    def seconds(ns: int | None) -> str:
        return "-" if ns is None else f"{ns / 1e9:.9f} s ({ns} ns)"

    version = info["schema_version"]
    truncation = (
        f"yes (no footer): salvaged {info['chunks']} complete chunks, {info['samples']} samples "
        f"in {info['messages']} messages, from the first {info['complete_bytes']} of "
        f"{info['size_bytes']} bytes; `railsim recover` writes a complete copy"
        if info["truncated"]
        else "no"
    )
    ratio = (
        f", {info['uncompressed_bytes'] / info['compressed_bytes']:.2f}x"
        if info["compressed_bytes"]
        else ""
    )
    lines = [
        f"path:        {info['path']}",
        f"size:        {_human_bytes(info['size_bytes'])} ({info['size_bytes']} bytes)",
        f"profile:     {info['profile']}",
        f"library:     {info['library']}",
        f"format:      {'-' if version is None else f'railsim log format v{version}'}",
        f"truncated:   {truncation}",
        f"start:       {seconds(info['start_ns'])}",
        f"end:         {seconds(info['end_ns'])}",
        f"duration:    {info['duration_s']:.3f} s",
        f"messages:    {info['messages']}",
        f"chunks:      {info['chunks']} ({info['compression']}{ratio})",
    ]
    rows = info["channels"]
    lines.append(f"channels ({len(rows)}), times from {info['time_source']} (one-sample channels):")
    if rows:
        width = max(len(r["topic"]) for r in rows)
        lines.append(
            f"  {'topic':<{width}}  {'messages':>9}  {'samples':>10}  {'rate_hz':>10}  "
            f"{'step dev':>8}  decoded  encoding / schema  [time sources]"
        )
        for r in rows:
            rate = "-" if r["rate_hz"] is None else f"{r['rate_hz']:.3f}"
            spread = "-" if r["step_deviation"] is None else f"{100 * r['step_deviation']:.1f}%"
            lines.append(
                f"  {r['topic']:<{width}}  {r['messages']:>9}  {r['samples']:>10}  {rate:>10}  "
                f"{spread:>8}  {'yes' if r['decoded'] else 'no':<7}  "
                f"{r['message_encoding']} / {r['schema_encoding'] or '-'} "
                f"{r['schema'] or '-'}  [{', '.join(r['time_sources'])}]"
            )
    lines.append(f"attachments ({len(info['attachments'])}):")
    lines.extend(
        f"  {a['name']}  {a['media_type']}  {_human_bytes(a['size'])}" for a in info["attachments"]
    )
    lines.append(f"metadata ({len(info['metadata'])}):")
    for name, record in info["metadata"].items():
        lines.append(f"  {name} ({len(record)} keys)")
        lines.extend(f"    {key}: {value}" for key, value in record.items())
    lines.append(f"warnings ({len(info['warnings'])}):")
    lines.extend(f"  warning: {text}" for text in info["warnings"])
    return "\n".join(lines)
