"""What is in a log, like ``mcap info``: one full scan, every CRC checked."""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Mapping
from typing import Any

from mcap.records import Attachment, Channel, Chunk, Header, Message, Metadata, Schema

from railsim.recording.decoders import decoder_for, json_problem, sample_times
from railsim.recording.errors import LogError
from railsim.recording.format import FORMAT_METADATA, MESSAGE_ENCODING
from railsim.recording.records import LogFile, Scan
from railsim.recording.timing import Timing
from railsim.topics import EVENTS_TOPIC


def log_info(path: str | os.PathLike) -> dict[str, Any]:
    """What is in a log, like ``mcap info``; JSON-serialisable.

    Returns
    -------
    dict
        ``path``, ``size_bytes``, ``profile``, ``library``, ``schema_version`` (int, or None if
        the file has no ``railsim`` metadata record), ``truncated`` (no footer),
        ``complete_bytes`` (the bytes up to the last complete record), ``start_ns`` (earliest
        log time: the first sample), ``end_ns`` (latest sample time), ``duration_s``,
        ``messages``, ``samples`` (of the sample channels, all but ``/events``), ``channels``
        (list of ``topic, schema, schema_encoding, message_encoding, fields, messages,
        samples, start_ns, end_ns, rate_hz, duplicated_times, decreasing_times,
        max_step_ns``), ``metadata`` (``name -> {key: value}``), ``attachments`` (list of
        ``name, media_type, size``), ``chunks``, ``compression``, ``compressed_bytes``,
        ``uncompressed_bytes``, ``warnings`` (one line each: the truncation, sample times that
        are not strictly increasing, the largest gap of a topic when it exceeds twice the
        topic's typical step, a channel the readers cannot decode: an unknown encoding, a
        columns schema without its field list, a JSON channel whose first message is not an
        object).

    Raises
    ------
    LogError
        File missing, empty, not MCAP or damaged (a CRC mismatch of a chunk, an attachment,
        the data section or the summary; a malformed record); a batch payload whose size
        does not match.

    Notes
    -----
    The whole file is read (a truncated one up to its last complete record) and every CRC is
    checked. ``rate_hz`` of a channel is its mean sample rate, ``(samples - 1) / (last - first
    sample time)``: for a uniformly sampled channel, exactly its rate; None below two samples.
    """
    path = os.fspath(path)
    header: Header | None = None
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    counts: dict[int, list[int]] = {}  # channel id -> [messages, samples, first t, last t]
    timing = Timing()
    metadata: dict[str, dict[str, str]] = {}
    attachments: list[dict[str, Any]] = []
    compressions: dict[str, int] = {}
    sizes = [0, 0]
    notes: list[str] = []
    with LogFile(path) as log:
        scan = Scan(log)
        for record in scan:
            if isinstance(record, Message):
                channel = channels.get(record.channel_id)
                if channel is None:
                    raise LogError(f"{path}: message on undefined channel id {record.channel_id}")
                t = sample_times(path, channel, record)
                if channel.topic != EVENTS_TOPIC:
                    timing.add(channel.topic, t)
                if channel.message_encoding == "json" and record.channel_id not in counts:
                    notes.extend(json_problem(path, channel, record))  # its first message
                last = int(t[-1]) if t.size else record.log_time
                entry = counts.setdefault(record.channel_id, [0, 0, record.log_time, last])
                entry[0] += 1
                entry[1] += t.size
                entry[2] = min(entry[2], record.log_time)
                entry[3] = max(entry[3], last)
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Chunk):
                name = record.compression or "none"
                compressions[name] = compressions.get(name, 0) + 1
                sizes[0] += len(record.data)
                sizes[1] += record.uncompressed_size
            elif isinstance(record, Metadata):
                metadata[record.name] = dict(record.metadata)
            elif isinstance(record, Attachment):
                attachments.append(
                    {"name": record.name, "media_type": record.media_type, "size": len(record.data)}
                )
            elif isinstance(record, Header):
                header = record
        size = log.size
    channel_rows = []
    for cid, channel in sorted(channels.items()):
        schema = schemas.get(channel.schema_id)
        messages, samples, first, last = counts.get(cid, [0, 0, None, None])
        span = None if first is None else (last - first) / 1e9
        fields: list[str] | None = None
        if channel.message_encoding == MESSAGE_ENCODING and schema is not None:
            with contextlib.suppress(ValueError, KeyError, TypeError):
                fields = list(json.loads(schema.data)["x-railsim-fields"])
        order = timing.topics.get(channel.topic)
        channel_rows.append(
            {
                "topic": channel.topic,
                "schema": "" if schema is None else schema.name,
                "schema_encoding": "" if schema is None else schema.encoding,
                "message_encoding": channel.message_encoding,
                "fields": fields,
                "messages": messages,
                "samples": samples,
                "start_ns": first,
                "end_ns": last,
                "rate_hz": (samples - 1) / span if samples >= 2 and span else None,
                "duplicated_times": 0 if order is None else order.duplicated,
                "decreasing_times": 0 if order is None else order.decreasing,
                "max_step_ns": None if order is None or order.samples < 2 else order.max_step_ns,
            }
        )
    starts = [c[2] for c in counts.values()]
    ends = [c[3] for c in counts.values()]
    start_ns = min(starts) if starts else None
    end_ns = max(ends) if ends else None
    version = metadata.get(FORMAT_METADATA, {}).get("schema_version")
    samples = sum(r["samples"] for r in channel_rows if r["topic"] != EVENTS_TOPIC)
    messages = sum(c[0] for c in counts.values())
    chunks = sum(compressions.values())
    if scan.truncated:
        notes.insert(
            0,
            f"{path}: truncated (no footer): salvaged {chunks} complete chunks, {samples} "
            f"samples in {messages} messages, from the first {scan.complete_bytes} of {size} "
            "bytes",
        )
    notes.extend(timing.problems(path, start_ns or 0, gaps=True))
    for _, channel in sorted(channels.items()):
        try:
            decoder_for(path, channel, schemas.get(channel.schema_id), hint="")
        except LogError as exc:
            notes.append(str(exc))
    return {
        "path": path,
        "size_bytes": size,
        "profile": None if header is None else header.profile,
        "library": None if header is None else header.library,
        "schema_version": int(version) if version is not None and version.isdigit() else None,
        "truncated": scan.truncated,
        "complete_bytes": scan.complete_bytes,
        "start_ns": start_ns,
        "end_ns": end_ns,
        "duration_s": 0.0 if start_ns is None else (end_ns - start_ns) / 1e9,
        "messages": messages,
        "samples": samples,
        "channels": channel_rows,
        "metadata": metadata,
        "attachments": attachments,
        "chunks": chunks,
        "compression": ", ".join(sorted(compressions)) or "none",
        "compressed_bytes": sizes[0],
        "uncompressed_bytes": sizes[1],
        "warnings": notes,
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
    lines.append(f"channels ({len(rows)}):")
    if rows:
        width = max(len(r["topic"]) for r in rows)
        lines.append(
            f"  {'topic':<{width}}  {'messages':>9}  {'samples':>10}  {'rate_hz':>10}  "
            "encoding / schema"
        )
        for r in rows:
            rate = "-" if r["rate_hz"] is None else f"{r['rate_hz']:.3f}"
            lines.append(
                f"  {r['topic']:<{width}}  {r['messages']:>9}  {r['samples']:>10}  {rate:>10}  "
                f"{r['message_encoding']} / {r['schema'] or '-'}"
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
