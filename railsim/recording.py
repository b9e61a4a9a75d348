"""Record runs to MCAP and read them back: the project's only adapter to the ``mcap`` package.

A log holds, per topic, batches of samples: one MCAP message per batch, encoded as
:data:`MESSAGE_ENCODING` (an integer-nanosecond time column and float64 value columns, see
:func:`encode_columns`), plus a JSON channel ``/events`` with one message per event. Plain
one-sample-per-message JSON channels written by other tools are read too. The byte layout,
topics, units and the crash behaviour are documented in ``docs/log-format.md``.

Writing is :class:`Recorder`; reading is :func:`read_log` (whole topics), :func:`iter_batches`
(streaming), :func:`read_events`, :func:`read_metadata`, :func:`read_attachments`,
:func:`log_info` / :func:`format_info` (like ``mcap info``) and :func:`export_table` (one tidy
polars table). Every reader salvages the complete chunks of a truncated file (a run killed
before :meth:`Recorder.close`) and reports the truncation with a :class:`LogTruncatedWarning`;
every CRC the file carries is checked, and damage raises a one-line :class:`LogError` naming
the byte offset. :func:`recover_log` (like ``mcap recover``) copies what is intact of a
truncated or damaged log into a complete, indexed file.
"""

from __future__ import annotations

import contextlib
import errno
import heapq
import json
import mmap
import os
import re
import struct
import tempfile
import warnings
import zlib
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import IO, TYPE_CHECKING, Any

import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.summary import Summary
from mcap.writer import CompressionType, Writer

if TYPE_CHECKING:
    import polars

SCHEMA_VERSION = 1
"""Version of the log format (topics, fields, units), stored in the metadata record ``railsim``."""

MESSAGE_ENCODING = "railsim.columns.v1"
"""MCAP message encoding of the batched sample channels (byte layout: :func:`encode_columns`)."""

COLUMNS_SCHEMA_NAME = "railsim.Columns"
EVENT_SCHEMA_NAME = "railsim.Event"
EVENTS_TOPIC = "/events"
PROFILE = "railsim"
FORMAT_METADATA = "railsim"
"""The metadata record the recorder writes first (``schema_version``, ``message_encoding``)."""

DEFAULT_CHUNK_SIZE = 256 * 1024
"""Uncompressed chunk size in bytes: the most a killed run loses (see docs/log-format.md)."""

_MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, body length
_FOOTER_RECORD_SIZE = 1 + 8 + 20  # opcode, length, summary_start, summary_offset_start, crc
_CHUNK_MIN_BYTES = 8 + 8 + 8 + 4 + 4 + 8  # a chunk body with empty compression and records
_MAX_RECORD_BYTES = 4 * 2**30  # mcap's default record size limit; longer is damage
_ZSTD_MAX_RATIO = 32 * 1024  # a zstd block holds at most 128 KiB in at least 4 bytes
_GAP_FACTOR = 2.0  # a step longer than this times the typical one is reported as a gap
_HEADER = struct.Struct("<II")  # n_samples, n_fields
_TOPIC_RE = re.compile(r"^(/[^/\s]+)+$")
_UINT32_MAX = 2**32 - 1
_INT64_MAX = 2**63 - 1

# Unit of a field from its name suffix, longest suffix first.
_UNIT_SUFFIXES = (
    ("_rad_s2", "rad/s^2"),
    ("_rad_s", "rad/s"),
    ("_m_s2", "m/s^2"),
    ("_m_s", "m/s"),
    ("_N_m", "N*m"),
    ("_1_m", "1/m"),
    ("_kg_m2", "kg*m^2"),
    ("_rad", "rad"),
    ("_kg", "kg"),
    ("_Hz", "Hz"),
    ("_ns", "ns"),
    ("_N", "N"),
    ("_m", "m"),
    ("_s", "s"),
)

_MEDIA_TYPES = {
    ".json": "application/json",
    ".txt": "text/plain",
    ".md": "text/markdown",
    ".csv": "text/csv",
    ".yaml": "application/yaml",
    ".yml": "application/yaml",
    ".toml": "application/toml",
    ".parquet": "application/vnd.apache.parquet",
    ".png": "image/png",
}


class LogError(Exception):
    """A log that cannot be read: missing, empty, not MCAP, corrupt, or in an unknown encoding.

    The message is one line and names the file and the problem.
    """


class LogTruncatedWarning(UserWarning):
    """The log has no footer (the run was killed); only its complete chunks were read."""


class LogTimingWarning(UserWarning):
    """A topic's sample times are duplicated or go back (or, in :func:`export_table`, a gap).

    The samples are returned anyway, sorted by time; the message names the topic and the time.
    """


def unit_of(field: str) -> str:
    """The SI unit a field name's suffix declares (``"yaw_rate_rad_s"`` -> ``"rad/s"``).

    Returns ``"1"`` for names without a unit suffix (dimensionless, e.g. ``conicity``, or of
    mixed unit, e.g. the gain entries ``k_0_0``).
    """
    for suffix, unit in _UNIT_SUFFIXES:
        if field.endswith(suffix):
            return unit
    return "1"


def group_of(topic: str) -> str:
    """The topic's first path element, its wheelset or group: ``"/front/states"`` -> ``"front"``."""
    return topic.split("/", 2)[1]


def encode_columns(t_ns: np.ndarray, columns: Sequence[np.ndarray]) -> bytes:
    """One :data:`MESSAGE_ENCODING` payload (little-endian, no padding).

    Parameters
    ----------
    t_ns : ndarray, shape (n,), int64
        Sample times, integer nanoseconds.
    columns : sequence of ndarray, each shape (n,), float64
        The values, in the field order of the channel's schema.

    Returns
    -------
    bytes
        ``uint32 n_samples, uint32 n_fields, int64 t_ns[n], float64 values[n_fields][n]``
        (column-major), ``8 + 8 n (1 + n_fields)`` bytes.
    """
    t = np.ascontiguousarray(t_ns, dtype="<i8")
    parts = [_HEADER.pack(t.shape[0], len(columns)), t.tobytes()]
    parts.extend(np.ascontiguousarray(c, dtype="<f8").tobytes() for c in columns)
    return b"".join(parts)


def _columns_schema(topic: str, fields: Sequence[str]) -> bytes:
    """JSON Schema of the decoded batch; ``x-railsim-fields`` fixes the column order."""
    properties: dict[str, Any] = {
        "t_ns": {
            "type": "array",
            "items": {"type": "integer"},
            "description": "sample times, integer nanoseconds",
        }
    }
    for name in fields:
        properties[name] = {"type": "array", "items": {"type": "number"}, "x-unit": unit_of(name)}
    doc = {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": topic,
        "description": (
            f"a batch of samples in message encoding {MESSAGE_ENCODING}: little-endian uint32 "
            "n_samples, uint32 n_fields, int64 t_ns[n_samples], float64 "
            "values[n_fields][n_samples] in the order of x-railsim-fields"
        ),
        "type": "object",
        "properties": properties,
        "required": ["t_ns", *fields],
        "x-railsim-encoding": MESSAGE_ENCODING,
        "x-railsim-fields": list(fields),
    }
    return json.dumps(doc, indent=1).encode()


_EVENT_SCHEMA = json.dumps(
    {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": EVENT_SCHEMA_NAME,
        "description": "one event of a run (re-design, guard refusal, fault); free keys allowed",
        "type": "object",
        "properties": {
            "t_ns": {"type": "integer", "minimum": 0, "description": "event time, integer ns"},
            "kind": {"type": "string", "description": "what happened, e.g. redesign, fault"},
            "wheelset": {"type": ["string", "null"], "description": "front, rear, or null"},
            "message": {"type": "string", "description": "human-readable, one line"},
        },
        "required": ["t_ns", "kind", "wheelset", "message"],
        "additionalProperties": True,
    },
    indent=1,
).encode()


def _jsonable(value: Any) -> Any:
    """Plain JSON values: numpy scalars and arrays converted, NaN and ±inf as None (null)."""
    if isinstance(value, np.ndarray | np.generic):
        value = value.tolist()
    if isinstance(value, float):
        return value if np.isfinite(value) else None
    if isinstance(value, Mapping):
        return {key: _jsonable(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(item) for item in value]
    return value


def _media_type(name: str) -> str:
    return _MEDIA_TYPES.get(os.path.splitext(name)[1].lower(), "application/octet-stream")


@dataclass
class _TopicState:
    channel_id: int
    fields: tuple[str, ...]
    sequence: int = 0
    last_t_ns: int = -1


class Recorder:
    """Write one run to an MCAP file, batch by batch.

    Parameters
    ----------
    path : str or os.PathLike
        The log to create (overwritten if it exists). Opened immediately.
    metadata : mapping of str to mapping of str to str, optional
        Metadata records, ``name -> {key: value}`` (the simulator writes ``run``, with every
        parameter, and ``versions``). The name ``railsim`` is reserved.
    attachments : mapping of str to bytes, optional
        Attachments, ``name -> data`` (e.g. ``config.json``); the media type follows the
        extension.
    profile : str
        The MCAP header profile.
    chunk_size : int
        Uncompressed bytes per chunk. A chunk is written (zstd-compressed) when it is full, so
        a killed process loses at most the chunk in progress.

    Raises
    ------
    OSError
        The path cannot be opened for writing (the message names it).
    ValueError
        A bad metadata value, attachment, profile or chunk size.

    Notes
    -----
    Metadata, attachments and the ``/events`` channel are written at construction, before any
    sample, so they survive a crash. Every batch is a message with ``log_time = publish_time =``
    its first sample's time and a per-channel ``sequence`` counting from 0; nothing depends on
    the wall clock, so the same calls give the same bytes. Use as a context manager: leaving
    the block normally calls :meth:`close`, leaving it with an exception calls :meth:`abort`.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        metadata: Mapping[str, Mapping[str, str]] | None = None,
        attachments: Mapping[str, bytes] | None = None,
        profile: str = PROFILE,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
    ) -> None:
        records = _checked_metadata(metadata or {})
        blobs = _checked_attachments(attachments or {})
        if not isinstance(profile, str):
            raise ValueError(f"profile must be a str, got {type(profile).__name__}")
        if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size <= 0:
            raise ValueError(f"chunk_size must be a positive int (bytes), got {chunk_size!r}")
        self.path = os.fspath(path)
        self._file = _open_for_writing(self.path)
        self._state = "open"
        self._topics: dict[str, _TopicState] = {}
        self._group_fields: dict[str, dict[str, str]] = {}
        self._event_sequence = 0
        try:
            self._writer = Writer(
                self._file,
                chunk_size=chunk_size,
                compression=CompressionType.ZSTD,
                enable_data_crcs=True,
            )
            self._writer.start(profile=profile)
            self._writer.add_metadata(
                FORMAT_METADATA,
                {"schema_version": str(SCHEMA_VERSION), "message_encoding": MESSAGE_ENCODING},
            )
            for name, data in records.items():
                self._writer.add_metadata(name, data)
            for name, blob in blobs.items():
                self._writer.add_attachment(
                    create_time=0, log_time=0, name=name, media_type=_media_type(name), data=blob
                )
            schema_id = self._writer.register_schema(EVENT_SCHEMA_NAME, "jsonschema", _EVENT_SCHEMA)
            self._events_channel = self._writer.register_channel(EVENTS_TOPIC, "json", schema_id)
            self._file.flush()
        except BaseException:
            self.abort()
            raise

    def add_topic(self, topic: str, fields: Sequence[str]) -> None:
        """Declare a topic and its value fields (in payload order).

        Parameters
        ----------
        topic : str
            ``/group/name``; the first element is the wheelset or group (``front``, ``rear``,
            ``body``, ``controller``). ``/events`` is reserved.
        fields : sequence of str
            Field names with unit suffixes (``yaw_rate_rad_s``), unique within the group.

        Raises
        ------
        ValueError
            A malformed or repeated topic, empty or repeated field names, ``t_ns`` as a field,
            or a field already used by another topic of the same group.
        """
        self._check_open()
        if not isinstance(topic, str) or not _TOPIC_RE.match(topic):
            raise ValueError(f"topic must look like '/front/states', got {topic!r}")
        if topic == EVENTS_TOPIC:
            raise ValueError(f"topic {EVENTS_TOPIC} is reserved for write_event()")
        if topic in self._topics:
            raise ValueError(f"topic {topic} was already added")
        if isinstance(fields, str):
            raise ValueError(f"{topic}: fields must be a sequence of names, got the str {fields!r}")
        names = tuple(fields)
        if not names:
            raise ValueError(f"{topic}: fields must not be empty")
        for name in names:
            if not isinstance(name, str) or not name:
                raise ValueError(f"{topic}: field names must be non-empty str, got {name!r}")
        if len(set(names)) != len(names):
            raise ValueError(f"{topic}: repeated field names in {list(names)}")
        if "t_ns" in names:
            raise ValueError(f"{topic}: 't_ns' is the time column, not a field")
        group = self._group_fields.setdefault(group_of(topic), {})
        for name in names:
            if name in group:
                raise ValueError(
                    f"{topic}: field {name!r} is already on {group[name]}; field names must be "
                    f"unique within the group {group_of(topic)!r}"
                )
        schema_id = self._writer.register_schema(
            COLUMNS_SCHEMA_NAME, "jsonschema", _columns_schema(topic, names)
        )
        channel_id = self._writer.register_channel(topic, MESSAGE_ENCODING, schema_id)
        group.update(dict.fromkeys(names, topic))
        self._topics[topic] = _TopicState(channel_id=channel_id, fields=names)

    def write(self, topic: str, t_ns: np.ndarray, columns: Mapping[str, np.ndarray]) -> None:
        """Write one batch of samples of a topic.

        Parameters
        ----------
        topic : str
            A topic declared with :meth:`add_topic`.
        t_ns : ndarray, shape (n,), integer
            Sample times in integer nanoseconds, ``>= 0``, strictly increasing, and after the
            last sample of the topic's previous batch. ``n = 0`` writes nothing.
        columns : mapping of str to ndarray, each shape (n,)
            Exactly the topic's fields; real values (cast to float64, NaN allowed).

        Raises
        ------
        ValueError
            An undeclared topic, missing or unknown fields, a wrong shape or dtype, or times that
            are negative, non-integer or not increasing. The message names the problem.
        """
        self._check_open()
        state = self._topics.get(topic)
        if state is None:
            raise ValueError(f"topic {topic!r} was not added; call add_topic({topic!r}, fields)")
        unknown = [name for name in columns if name not in state.fields]
        if unknown:
            raise ValueError(
                f"{topic}: unknown field(s) {unknown}; the topic's fields are {list(state.fields)}"
            )
        missing = [name for name in state.fields if name not in columns]
        if missing:
            raise ValueError(f"{topic}: missing field(s) {missing}")
        t = np.asarray(t_ns)
        if t.ndim != 1:
            raise ValueError(f"{topic}: t_ns must be 1-D, got shape {t.shape}")
        if not np.issubdtype(t.dtype, np.integer):
            raise ValueError(f"{topic}: t_ns must be integer nanoseconds, got dtype {t.dtype}")
        n = t.shape[0]
        values = []
        for name in state.fields:
            column = np.asarray(columns[name])
            if column.shape != (n,):
                raise ValueError(
                    f"{topic}: field {name!r} has shape {column.shape}, t_ns has shape ({n},)"
                )
            if not (
                np.issubdtype(column.dtype, np.floating) or np.issubdtype(column.dtype, np.integer)
            ):
                raise ValueError(
                    f"{topic}: field {name!r} must be real numbers, got {column.dtype}"
                )
            values.append(column)
        if n == 0:
            return
        if n > _UINT32_MAX:
            raise ValueError(f"{topic}: {n} samples in one batch, at most {_UINT32_MAX}")
        if t.dtype == np.uint64 and int(t.max()) > _INT64_MAX:
            raise ValueError(f"{topic}: t_ns beyond the int64 range")
        t = t.astype(np.int64, copy=False)
        first, last = int(t[0]), int(t[-1])
        if first < 0:
            raise ValueError(f"{topic}: t_ns must be >= 0, got {first}")
        if n > 1 and not np.all(t[1:] > t[:-1]):
            k = int(np.argmax(t[1:] <= t[:-1]))
            raise ValueError(
                f"{topic}: t_ns must be strictly increasing, but t_ns[{k + 1}] = {int(t[k + 1])} "
                f"<= t_ns[{k}] = {int(t[k])}"
            )
        if first <= state.last_t_ns:
            raise ValueError(
                f"{topic}: batch starts at {first} ns, not after the previous batch's last "
                f"sample at {state.last_t_ns} ns"
            )
        self._writer.add_message(
            state.channel_id,
            log_time=first,
            data=encode_columns(t, values),
            publish_time=first,
            sequence=state.sequence & _UINT32_MAX,
        )
        state.sequence += 1
        state.last_t_ns = last
        self._file.flush()

    def write_event(self, t_ns: int, kind: str, **fields: Any) -> None:
        """Write one event to ``/events`` as a JSON object.

        Parameters
        ----------
        t_ns : int
            Event time, integer nanoseconds, ``>= 0`` (the message's log time).
        kind : str
            What happened (``redesign``, ``guard_refusal``, ``fault``, ...).
        **fields
            ``wheelset`` (str or None, default None), ``message`` (str, default ``""``) and any
            free keys with JSON values. Numpy scalars and arrays are converted; NaN and ±inf,
            which JSON cannot hold, are written as null.

        Raises
        ------
        ValueError
            A bad time, kind, wheelset or message, or a value JSON cannot hold (an object).
        """
        self._check_open()
        if isinstance(t_ns, bool) or not isinstance(t_ns, int | np.integer) or t_ns < 0:
            raise ValueError(f"event t_ns must be an int >= 0 (nanoseconds), got {t_ns!r}")
        if not isinstance(kind, str) or not kind:
            raise ValueError(f"event kind must be a non-empty str, got {kind!r}")
        wheelset = fields.pop("wheelset", None)
        message = fields.pop("message", "")
        if wheelset is not None and not isinstance(wheelset, str):
            raise ValueError(f"event wheelset must be a str or None, got {wheelset!r}")
        if not isinstance(message, str):
            raise ValueError(f"event message must be a str, got {message!r}")
        event = {"t_ns": int(t_ns), "kind": kind, "wheelset": wheelset, "message": message}
        event.update(fields)
        try:
            data = json.dumps(_jsonable(event), allow_nan=False, separators=(",", ":"))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"event {kind!r} at {int(t_ns)} ns is not JSON: {exc}") from None
        self._writer.add_message(
            self._events_channel,
            log_time=int(t_ns),
            data=data.encode(),
            publish_time=int(t_ns),
            sequence=self._event_sequence & _UINT32_MAX,
        )
        self._event_sequence += 1
        self._file.flush()

    def close(self) -> None:
        """Write the last chunk, the summary and the footer, and close the file (idempotent)."""
        if self._state != "open":
            return
        self._state = "closed"
        try:
            self._writer.finish()
        finally:
            self._file.close()

    def abort(self) -> None:
        """Close the handle without a footer and delete the file.

        Idempotent; after :meth:`close` it deletes the finished file too.
        """
        if self._state == "aborted":
            return
        if self._state == "open":
            with contextlib.suppress(OSError):
                self._file.close()
        self._state = "aborted"
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: object, tb: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def _check_open(self) -> None:
        if self._state != "open":
            raise ValueError(f"recorder for {self.path} is {self._state}")


def _open_for_writing(path: str) -> IO[bytes]:
    try:
        return open(path, "wb")
    except OSError as exc:
        raise type(exc)(exc.errno, f"cannot open log for writing: {exc.strerror}", path) from None
    except ValueError as exc:
        raise ValueError(f"cannot open log for writing: {path!r}: {exc}") from None


def _checked_metadata(metadata: Mapping[str, Mapping[str, str]]) -> dict[str, dict[str, str]]:
    out: dict[str, dict[str, str]] = {}
    for name, record in metadata.items():
        if not isinstance(name, str) or not name:
            raise ValueError(f"metadata names must be non-empty str, got {name!r}")
        if name == FORMAT_METADATA:
            raise ValueError(f"metadata name {FORMAT_METADATA!r} is reserved for the log format")
        if not isinstance(record, Mapping):
            raise ValueError(f"metadata[{name!r}] must be a mapping of str to str")
        for key, value in record.items():
            if not isinstance(key, str) or not isinstance(value, str):
                raise ValueError(
                    f"metadata[{name!r}][{key!r}] must map str to str, got {type(value).__name__}"
                )
        out[name] = dict(record)
    return out


def _checked_attachments(attachments: Mapping[str, bytes]) -> dict[str, bytes]:
    out: dict[str, bytes] = {}
    for name, data in attachments.items():
        if not isinstance(name, str) or not name:
            raise ValueError(f"attachment names must be non-empty str, got {name!r}")
        if not isinstance(data, bytes | bytearray | memoryview):
            raise ValueError(f"attachment {name!r} must be bytes, got {type(data).__name__}")
        out[name] = bytes(data)
    return out


# ----------------------------------------------------------------------------------------------
# Reading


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


class _ExactReader:
    """Bytes whose short reads raise ``EndOfFile``: a record is decoded whole or not at all."""

    def __init__(self, data: bytes) -> None:
        self._data = data
        self.offset = 0

    def read(self, n: int) -> bytes:
        end = self.offset + n
        if n < 0 or end > len(self._data):
            raise EndOfFile()
        data = self._data[self.offset : end]
        self.offset = end
        return data


class _Damage(Exception):
    """A damaged record (internal): ``offset`` of the record in the file, ``reason`` one line."""

    def __init__(self, offset: int, reason: str) -> None:
        super().__init__(reason)
        self.offset = offset
        self.reason = reason


def _damage_error(path: str, exc: _Damage) -> LogError:
    return LogError(
        f"{path}: damaged at byte {exc.offset}: {exc.reason}; "
        "`railsim recover` copies the intact chunks to a new file"
    )


def _opcode_name(opcode: int) -> str:
    try:
        return Opcode(opcode).name.lower().replace("_", " ")
    except ValueError:
        return f"unknown (opcode 0x{opcode:02x})"


_RECORD_READERS: dict[int, Callable[[ReadDataStream], Any]] = {
    Opcode.HEADER: Header.read,
    Opcode.FOOTER: Footer.read,
    Opcode.SCHEMA: Schema.read,
    Opcode.CHANNEL: Channel.read,
    Opcode.CHUNK: Chunk.read,
    Opcode.MESSAGE_INDEX: MessageIndex.read,
    Opcode.CHUNK_INDEX: ChunkIndex.read,
    Opcode.ATTACHMENT: Attachment.read,
    Opcode.ATTACHMENT_INDEX: AttachmentIndex.read,
    Opcode.STATISTICS: Statistics.read,
    Opcode.METADATA: Metadata.read,
    Opcode.METADATA_INDEX: MetadataIndex.read,
    Opcode.SUMMARY_OFFSET: SummaryOffset.read,
    Opcode.DATA_END: DataEnd.read,
}
_MESSAGE_HEAD_SIZE = 2 + 4 + 8 + 8  # channel id, sequence, log time, publish time
_MESSAGE_HEAD = struct.Struct("<HIQQ")


def _decode_record(opcode: int, body: bytes, offset: int) -> Any:
    """One record from its body, or None for an opcode this reader does not know.

    Raises ``_Damage`` if the body is shorter than its fields say or a string is not UTF-8.
    """
    stream = ReadDataStream(_ExactReader(body))
    try:
        if opcode == Opcode.MESSAGE:
            if len(body) < _MESSAGE_HEAD_SIZE:
                raise EndOfFile()
            return Message.read(stream, len(body))
        reader = _RECORD_READERS.get(opcode)
        record = None if reader is None else reader(stream)
    except (EndOfFile, struct.error, UnicodeDecodeError):
        raise _Damage(offset, f"malformed {_opcode_name(opcode)} record") from None
    if isinstance(record, Attachment):  # the CRC covers every field before it
        (crc,) = struct.unpack_from("<I", body, stream.count - 4)
        computed = zlib.crc32(body[: stream.count - 4])
        if crc and crc != computed:
            raise _Damage(
                offset, f"attachment {record.name!r}: CRC mismatch " + _crcs(crc, computed)
            )
    return record


def _crcs(stored: int, computed: int) -> str:
    return f"(stored 0x{stored:08x}, computed 0x{computed:08x})"


def _decompress(chunk: Chunk, offset: int) -> bytes:
    """The records of a chunk, decompressed and checked against its CRC; raises ``_Damage``."""
    size = chunk.uncompressed_size
    if chunk.compression == "":
        data = chunk.data
    elif chunk.compression == "zstd":
        # a zstd block (at most 128 KiB out) takes at least 4 bytes in: larger claims are damage
        if size > _ZSTD_MAX_RATIO * len(chunk.data) + 1024 or size > _MAX_RECORD_BYTES:
            raise _Damage(
                offset, f"chunk claims {size} bytes from {len(chunk.data)} bytes of zstd data"
            )
        try:
            declared = zstandard.frame_content_size(chunk.data)
            if declared not in (-1, size):
                raise _Damage(
                    offset,
                    f"chunk header says {size} bytes uncompressed, its zstd frame {declared}",
                )
            data = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=size)
        except (zstandard.ZstdError, MemoryError) as exc:
            raise _Damage(offset, f"chunk: zstd data is corrupt ({exc})") from None
    elif chunk.compression == "lz4":
        try:
            import lz4.frame
        except ImportError:
            raise _Damage(offset, "chunk is lz4-compressed; install lz4 to read it") from None
        try:
            data = lz4.frame.decompress(chunk.data)
        except RuntimeError as exc:
            raise _Damage(offset, f"chunk: lz4 data is corrupt ({exc})") from None
    else:
        raise _Damage(offset, f"chunk has unknown compression {chunk.compression!r}")
    if len(data) != size:
        raise _Damage(offset, f"chunk holds {len(data)} bytes, its header says {size}")
    computed = zlib.crc32(data)
    if chunk.uncompressed_crc and computed != chunk.uncompressed_crc:
        raise _Damage(offset, "chunk CRC mismatch " + _crcs(chunk.uncompressed_crc, computed))
    return data


def _chunk_records(chunk: Chunk, offset: int) -> list[Any]:
    """The schema, channel and message records of a chunk; raises ``_Damage``.

    Records of other types inside a chunk are skipped, as the MCAP specification asks.
    """
    data = _decompress(chunk, offset)
    records = []
    pos, size = 0, len(data)
    while pos < size:
        if pos + 9 > size:
            raise _Damage(offset, f"chunk: record header cut at byte {pos} of {size}")
        opcode, length = _RECORD_HEAD.unpack_from(data, pos)
        end = pos + 9 + length
        if end > size:
            raise _Damage(
                offset,
                f"chunk: {_opcode_name(opcode)} record of {length} bytes at byte {pos} "
                f"runs past the chunk's {size} bytes",
            )
        if opcode == Opcode.MESSAGE:
            # the fixed head unpacked at once (what Message.read does field by field)
            if length < _MESSAGE_HEAD_SIZE:
                raise _Damage(offset, "malformed message record")
            channel_id, sequence, log_time, publish_time = _MESSAGE_HEAD.unpack_from(data, pos + 9)
            records.append(
                Message(
                    channel_id=channel_id,
                    sequence=sequence,
                    log_time=log_time,
                    publish_time=publish_time,
                    data=data[pos + 9 + _MESSAGE_HEAD_SIZE : end],
                )
            )
        elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
            records.append(_decode_record(opcode, data[pos + 9 : end], offset))
        pos = end
    return records


class _LogFile:
    """A log opened for reading: magic checked, bytes memory-mapped (every read is bounded)."""

    def __init__(self, path: str) -> None:
        self.path = path
        try:
            file = open(path, "rb")
        except FileNotFoundError:
            raise LogError(f"{path}: no such file") from None
        except IsADirectoryError:
            raise LogError(f"{path}: is a directory, not an MCAP log") from None
        except OSError as exc:
            raise LogError(f"{path}: cannot read: {exc.strerror}") from None
        with file:
            size = os.fstat(file.fileno()).st_size
            head = file.read(len(_MAGIC))
            if size == 0:
                raise LogError(f"{path}: empty file (0 bytes), not an MCAP log")
            if head != _MAGIC:
                if _MAGIC.startswith(head):
                    raise LogError(
                        f"{path}: truncated inside the MCAP magic ({size} bytes), nothing to read"
                    )
                raise LogError(f"{path}: not an MCAP file (bad magic {head!r})")
            try:
                self.buf = mmap.mmap(file.fileno(), 0, access=mmap.ACCESS_READ)
            except (OSError, ValueError) as exc:
                raise LogError(f"{path}: cannot map the file for reading: {exc}") from None
        self.size = len(self.buf)
        footer = self.size - len(_MAGIC) - _FOOTER_RECORD_SIZE
        self.has_footer = (
            footer >= len(_MAGIC)
            and self.buf[footer] == Opcode.FOOTER
            and self.buf[self.size - len(_MAGIC) :] == _MAGIC
        )

    def record_at(self, offset: int) -> tuple[int, int] | None:
        """(opcode, body length) of the record at ``offset``, None if the file ends inside it."""
        if offset + 9 > self.size:
            return None
        opcode, length = _RECORD_HEAD.unpack_from(self.buf, offset)
        return (opcode, length) if offset + 9 + length <= self.size else None

    def release(self, offset: int, length: int) -> None:
        """Let the kernel drop the pages of ``[offset, offset + length)`` (read, not needed
        again soon) so that a long read keeps a flat resident size; a later access reads them
        from the file again, so this never changes what is read."""
        advice = getattr(mmap, "MADV_DONTNEED", None)
        if advice is None:
            return
        page = mmap.PAGESIZE
        lo = (offset // page) * page
        hi = min(self.size, offset + length)
        if hi > lo:
            try:
                self.buf.madvise(advice, lo, hi - lo)
            except (OSError, ValueError):  # advice is only advice
                pass

    def close(self) -> None:
        self.buf.close()

    def __enter__(self) -> _LogFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _Records:
    """The top-level records of a log in file order, decoded, up to the footer or a cut.

    Iterating yields ``(offset, record)`` (``record`` None for an opcode this reader skips) and
    raises ``_Damage`` at the first damaged record. A record that runs past the end of a file
    without a footer is a truncation: iteration stops and ``truncated`` is set. ``end`` is the
    offset after the last complete record. The data-section CRC (``DataEnd``), the summary
    CRC (``Footer``) and attachment CRCs are checked; chunks are returned undecompressed.

    With ``lenient``, damage does not raise: it is noted in ``notes`` and the scan goes on at
    the next chunk record that decompresses and passes its CRC (``resync``); damage in the
    summary section (after ``data_end``) ends the scan, as the summary holds no data.
    """

    def __init__(self, log: _LogFile, *, lenient: bool = False) -> None:
        self._log = log
        self._lenient = lenient
        self.end = len(_MAGIC)
        self.truncated = False
        self.profile: str | None = None
        self.notes: list[tuple[int, str]] = []
        self.skipped_bytes = 0
        self.data_end: int | None = None  # where the data section ends (the DataEnd record)
        self.footer = False

    def __iter__(self) -> Iterator[tuple[int, Any]]:
        log = self._log
        buf, size = log.buf, log.size
        offset = len(_MAGIC)
        crc = zlib.crc32(_MAGIC)
        while True:
            try:
                head = log.record_at(offset)
                if head is None:
                    if offset + 9 <= size:
                        opcode, length = _RECORD_HEAD.unpack_from(buf, offset)
                        if log.has_footer or length > _MAX_RECORD_BYTES:
                            raise _Damage(
                                offset,
                                f"{_opcode_name(opcode)} record of {length} bytes runs past the "
                                f"end of the file ({size} bytes)",
                            )
                    elif log.has_footer:
                        raise _Damage(offset, "the footer is not where the file ends")
                    self.truncated = True
                    return
                opcode, length = head
                end = offset + 9 + length
                name = _opcode_name(opcode)
                if offset == len(_MAGIC) and opcode != Opcode.HEADER:
                    raise _Damage(offset, f"the first record is {name}, not a header")
                known = opcode in _RECORD_READERS or opcode == Opcode.MESSAGE
                if opcode == 0 or (not known and self.profile == PROFILE):
                    # the railsim writer uses no private records; other writers may
                    raise _Damage(offset, f"record with {name} in a {self.profile!r} log")
                body = buf[offset + 9 : end]
                record = _decode_record(opcode, body, offset)
                if isinstance(record, Header):
                    self.profile = record.profile
                elif isinstance(record, DataEnd):
                    self.data_end = end
                    if record.data_section_crc and record.data_section_crc != crc:
                        self._note(
                            _Damage(
                                offset,
                                "data section CRC mismatch: a record before it is damaged "
                                + _crcs(record.data_section_crc, crc),
                            )
                        )
                elif isinstance(record, Footer):
                    self.footer = True
                    tail = buf[end:]
                    if len(tail) < len(_MAGIC) and _MAGIC.startswith(tail):
                        self.truncated = True  # cut inside the closing magic: nothing is lost
                    else:
                        self._check_footer(record, offset, end)
            except _Damage as exc:
                self._note(exc)
                if self.data_end is not None:
                    return
                resumed = self.resync(exc.offset + 1)
                self.skipped_bytes += (size if resumed is None else resumed) - exc.offset
                if resumed is None:
                    return
                offset = resumed
                continue
            crc = zlib.crc32(buf[offset:end], crc)
            self.end = size if isinstance(record, Footer) and not self.truncated else end
            yield offset, record
            if isinstance(record, Footer):
                return
            offset = end

    def _note(self, exc: _Damage) -> None:
        if not self._lenient:
            raise exc
        self.notes.append((exc.offset, exc.reason))

    def _check_footer(self, footer: Footer, offset: int, end: int) -> None:
        if end + len(_MAGIC) != self._log.size or self._log.buf[end:] != _MAGIC:
            raise _Damage(offset, f"footer record, but the file goes on to byte {self._log.size}")
        _check_summary(self._log, footer, offset)

    def resync(self, start: int) -> int | None:
        """The offset of the next chunk record at or after ``start`` that is intact, or None."""
        if not self._lenient:
            return None
        log = self._log
        p = log.buf.find(b"\x06", start)
        while p >= 0:
            head = log.record_at(p)
            if head is not None and head[1] >= _CHUNK_MIN_BYTES:
                try:
                    chunk = _decode_record(Opcode.CHUNK, log.buf[p + 9 : p + 9 + head[1]], p)
                    if chunk.uncompressed_crc:
                        _decompress(chunk, p)
                        return p
                except _Damage:
                    pass
            p = log.buf.find(b"\x06", p + 1)
        return None


class _Scan:
    """Every record of a log in file order, each chunk's records after it; stops at a cut.

    Damage raises a one-line :class:`LogError`.
    """

    def __init__(self, log: _LogFile, *, expand_chunks: bool = True) -> None:
        self._log = log
        self._records = _Records(log)
        self._expand = expand_chunks

    @property
    def truncated(self) -> bool:
        return self._records.truncated

    @property
    def complete_bytes(self) -> int:
        return self._records.end

    def __iter__(self) -> Iterator[Any]:
        try:
            for offset, record in self._records:
                if record is None:
                    continue
                yield record
                if self._expand and isinstance(record, Chunk):
                    yield from _chunk_records(record, offset)
        except _Damage as exc:
            raise _damage_error(self._log.path, exc) from None


def _check_summary(log: _LogFile, footer: Footer, offset: int) -> None:
    """Check the summary start and CRC of the footer at ``offset``; raises ``_Damage``.

    The CRC covers the summary section and the footer up to its ``summary_crc`` field.
    """
    start = footer.summary_start or offset
    if not len(_MAGIC) <= start <= offset:
        raise _Damage(offset, f"footer: summary start {start} is outside the file")
    if footer.summary_crc:
        computed = zlib.crc32(log.buf[start : offset + 9 + 16])
        if computed != footer.summary_crc:
            raise _Damage(offset, "summary CRC mismatch " + _crcs(footer.summary_crc, computed))


def _read_summary(log: _LogFile) -> Summary | None:
    """The summary section of a complete log, CRC-checked, or None if it has none.

    Raises ``_Damage``.
    """
    offset = log.size - len(_MAGIC) - _FOOTER_RECORD_SIZE
    if log.record_at(offset) != (Opcode.FOOTER, _FOOTER_RECORD_SIZE - 9):
        raise _Damage(offset, "malformed footer record")
    footer = _decode_record(Opcode.FOOTER, log.buf[offset + 9 : offset + 9 + 20], offset)
    _check_summary(log, footer, offset)
    start = footer.summary_start
    if start == 0:
        return None
    summary = Summary()
    pos = start
    while pos < offset:
        head = log.record_at(pos)
        if head is None or pos + 9 + head[1] > offset:
            raise _Damage(pos, "summary record runs into the footer")
        opcode, length = head
        record = _decode_record(opcode, log.buf[pos + 9 : pos + 9 + length], pos)
        if isinstance(record, Schema):
            summary.schemas[record.id] = record
        elif isinstance(record, Channel):
            summary.channels[record.id] = record
        elif isinstance(record, ChunkIndex):
            if not (
                len(_MAGIC) <= record.chunk_start_offset
                and record.chunk_start_offset + record.chunk_length <= start
            ):
                raise _Damage(
                    pos,
                    f"chunk index points outside the data section "
                    f"(byte {record.chunk_start_offset})",
                )
            summary.chunk_indexes.append(record)
        elif isinstance(record, Statistics):
            summary.statistics = record
        pos += 9 + length
    return summary


class _Log:
    """An open log: the index of a complete file, or the salvaged messages of a truncated one.

    ``keep(topic)`` says which messages a linear scan holds on to (a truncated or unindexed
    file is read once, into memory, and sorted by log time).
    """

    def __init__(self, path: str | os.PathLike, keep: Callable[[str], bool]) -> None:
        self.path = os.fspath(path)
        self._file = _LogFile(self.path)
        self.size = self._file.size
        self.truncated = False
        self.complete_bytes = self.size
        self.chunks = 0
        self.samples = 0
        self.start_ns: int | None = None
        self.end_ns: int | None = None  # log time of the last message
        self.channels: dict[int, tuple[Channel, Schema | None]] = {}
        self._index: list[ChunkIndex] | None = None
        self._salvaged: list[tuple[Channel, Message]] = []
        try:
            if self._file.has_footer:
                self._open_index()
            if self._index is None:
                self._scan(keep)
        except BaseException:
            self._file.close()
            raise

    def _open_index(self) -> None:
        try:
            summary = _read_summary(self._file)
        except _Damage as exc:
            raise _damage_error(self.path, exc) from None
        if summary is None or not summary.chunk_indexes or not summary.channels:
            return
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
        scan = _Scan(self._file)
        for record in scan:
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                if record.schema_id != 0 and record.schema_id not in schemas:
                    raise LogError(
                        f"{self.path}: channel {record.topic} refers to schema id "
                        f"{record.schema_id}, which is not in the file"
                    )
                self.channels[record.id] = (record, schemas.get(record.schema_id))
            elif isinstance(record, Message):
                entry = self.channels.get(record.channel_id)
                if entry is None:
                    raise LogError(
                        f"{self.path}: message on channel id {record.channel_id}, which is not "
                        "defined before it"
                    )
                if self.start_ns is None or record.log_time < self.start_ns:
                    self.start_ns = record.log_time
                if self.end_ns is None or record.log_time > self.end_ns:
                    self.end_ns = record.log_time
                if entry[0].topic != EVENTS_TOPIC:
                    self.samples += _sample_count(entry[0], record)
                if keep(entry[0].topic):
                    self._salvaged.append((entry[0], record))
            elif isinstance(record, Chunk):
                self.chunks += 1
        self.truncated = scan.truncated
        self.complete_bytes = scan.complete_bytes
        self._salvaged.sort(key=lambda item: item[1].log_time)

    def warn_if_truncated(self) -> None:
        if self.truncated:
            warnings.warn(
                f"{self.path}: truncated log (no footer): read the {self.chunks} complete chunks "
                f"({self.samples} samples) in its first {self.complete_bytes} of {self.size} "
                "bytes",
                LogTruncatedWarning,
                stacklevel=3,  # the caller of the public function
            )

    def messages(
        self, topics: Sequence[str], end_ns: int | None
    ) -> Iterator[tuple[Channel, Message]]:
        """Messages of ``topics`` with ``log_time < end_ns``, in log-time order."""
        if not topics:
            return
        if self._index is not None:
            yield from self._merge_chunks(set(topics), end_ns)
            return
        wanted = set(topics)
        for channel, message in self._salvaged:
            if channel.topic in wanted and (end_ns is None or message.log_time < end_ns):
                yield channel, message

    def _merge_chunks(
        self, topics: set[str], end_ns: int | None
    ) -> Iterator[tuple[Channel, Message]]:
        """Chunks decompressed as the log time reaches their start, messages merged by time.

        Memory holds only the chunks overlapping the current time. Ties keep chunk, then
        file, order.
        """
        wanted = {cid for cid, (ch, _) in self.channels.items() if ch.topic in topics}
        chunks = [
            index
            for index in self._index
            if (end_ns is None or index.message_start_time < end_ns)
            and (not index.message_index_offsets or wanted & index.message_index_offsets.keys())
        ]
        pending: list[tuple[int, int, int, Message]] = []  # (log_time, order, channel id, msg)
        order = 0
        k = 0
        while k < len(chunks) or pending:
            if k < len(chunks) and (not pending or chunks[k].message_start_time <= pending[0][0]):
                for record in self._read_chunk(chunks[k]):
                    if (
                        isinstance(record, Message)
                        and record.channel_id in wanted
                        and (end_ns is None or record.log_time < end_ns)
                    ):
                        heapq.heappush(pending, (record.log_time, order, record.channel_id, record))
                        order += 1
                k += 1
            else:
                _, _, cid, message = heapq.heappop(pending)
                yield self.channels[cid][0], message

    def _read_chunk(self, index: ChunkIndex) -> list[Any]:
        offset = index.chunk_start_offset
        try:
            head = self._file.record_at(offset)
            if head is None or head[0] != Opcode.CHUNK or 9 + head[1] != index.chunk_length:
                raise _Damage(offset, "the chunk index does not point at a chunk record")
            body = self._file.buf[offset + 9 : offset + 9 + head[1]]
            records = _chunk_records(_decode_record(Opcode.CHUNK, body, offset), offset)
            self._file.release(offset, 9 + head[1])
            return records
        except _Damage as exc:
            raise _damage_error(self.path, exc) from None

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> _Log:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _sample_count(channel: Channel, message: Message) -> int:
    """Samples in a message: the batch header's count, 1 for a one-sample JSON message."""
    if channel.message_encoding != MESSAGE_ENCODING or len(message.data) < _HEADER.size:
        return 1
    return _HEADER.unpack_from(message.data)[0]


@dataclass
class _TopicTiming:
    """What :class:`_Timing` keeps of one topic (times in integer ns)."""

    samples: int
    prev_ns: int  # the last sample read
    min_ns: int
    max_ns: int
    duplicated: int = 0
    decreasing: int = 0
    first_bad_ns: int | None = None
    max_step_ns: int = 0
    max_step_at_ns: int = 0


class _Timing:
    """Order and spacing of each topic's sample times, fed batch by batch in read order."""

    def __init__(self) -> None:
        self.topics: dict[str, _TopicTiming] = {}

    def add(self, topic: str, t: np.ndarray) -> None:
        if t.size == 0:
            return
        state = self.topics.get(topic)
        if state is None:
            first = int(t[0])
            state = self.topics[topic] = _TopicTiming(0, first, first, first)
            times = t
        else:  # with the step from the previous batch
            times = np.concatenate((np.array([state.prev_ns], dtype=np.int64), t))
        state.samples += t.size
        if times.size > 1:
            d = np.diff(times)
            bad = d <= 0
            if bad.any():
                state.duplicated += int(np.count_nonzero(d == 0))
                state.decreasing += int(np.count_nonzero(d < 0))
                if state.first_bad_ns is None:
                    state.first_bad_ns = int(times[int(np.argmax(bad)) + 1])
            k = int(np.argmax(d))
            if d[k] > state.max_step_ns:
                state.max_step_ns, state.max_step_at_ns = int(d[k]), int(times[k])
        state.prev_ns = int(t[-1])
        state.min_ns = min(state.min_ns, int(t.min()))
        state.max_ns = max(state.max_ns, int(t.max()))

    def problems(self, path: str, t0_ns: int, *, gaps: bool) -> list[str]:
        """One line per topic whose times are not strictly increasing.

        With ``gaps``, also one line per (well-ordered) topic whose largest step is more than
        twice its typical step, ``(span - largest step) / (samples - 2)``: a sample is missing.
        """
        out = []
        for topic, s in self.topics.items():
            if s.duplicated or s.decreasing:
                kinds = [
                    f"{count} {what}"
                    for count, what in ((s.duplicated, "duplicated"), (s.decreasing, "decreasing"))
                    if count
                ]
                out.append(
                    f"{path}: {topic}: {' and '.join(kinds)} sample times, the first at t = "
                    f"{(s.first_bad_ns - t0_ns) / 1e9:.6f} s (times must be strictly increasing)"
                )
            elif gaps and s.samples >= 3:  # in disordered times, steps say little
                typical = (s.max_ns - s.min_ns - s.max_step_ns) / (s.samples - 2)
                if typical > 0 and s.max_step_ns > _GAP_FACTOR * typical:
                    out.append(
                        f"{path}: {topic}: gap of {s.max_step_ns / 1e9:.6f} s after t = "
                        f"{(s.max_step_at_ns - t0_ns) / 1e9:.6f} s ({s.max_step_ns / typical:.1f} "
                        f"times the typical step of {typical / 1e6:.3f} ms)"
                    )
        return out


class _ColumnsDecoder:
    """Decode :data:`MESSAGE_ENCODING` payloads into (t_ns, {field: values}) views."""

    def __init__(self, path: str, channel: Channel, schema: Schema | None) -> None:
        self.topic = channel.topic
        self._path = path
        where = f"{path}: channel {channel.topic}"
        if schema is None or schema.encoding != "jsonschema":
            raise LogError(f"{where}: encoding {MESSAGE_ENCODING} needs a jsonschema schema")
        try:
            fields = json.loads(schema.data)["x-railsim-fields"]
        except (ValueError, KeyError, TypeError):
            raise LogError(
                f"{where}: schema {schema.name!r} has no 'x-railsim-fields' list"
            ) from None
        if not isinstance(fields, list) or not all(isinstance(f, str) for f in fields):
            raise LogError(f"{where}: 'x-railsim-fields' must be a list of str")
        self.fields: tuple[str, ...] = tuple(fields)

    def __call__(self, message: Message) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        data = message.data
        if len(data) < _HEADER.size:
            raise LogError(
                f"{self._path}: {self.topic} message {message.sequence}: payload size mismatch, "
                f"{len(data)} bytes is shorter than the {_HEADER.size}-byte header"
            )
        n, m = _HEADER.unpack_from(data)
        expected = _HEADER.size + 8 * n * (1 + m)
        if m != len(self.fields) or len(data) != expected:
            raise LogError(
                f"{self._path}: {self.topic} message {message.sequence}: payload size mismatch, "
                f"{len(data)} bytes for {n} samples x {m} fields (expected {expected} bytes, and "
                f"{len(self.fields)} fields per the schema)"
            )
        t = np.frombuffer(data, dtype="<i8", count=n, offset=_HEADER.size)
        columns = {
            name: np.frombuffer(data, dtype="<f8", count=n, offset=_HEADER.size + 8 * n * (1 + j))
            for j, name in enumerate(self.fields)
        }
        return t, columns


def _flatten_numbers(obj: Mapping[str, Any], prefix: str, out: dict[str, float]) -> None:
    for key, value in obj.items():
        name = f"{prefix}{key}"
        if isinstance(value, bool):
            continue
        if isinstance(value, int | float):
            out[name] = float(value)
        elif isinstance(value, Mapping):
            _flatten_numbers(value, name + ".", out)


class _JsonDecoder:
    """Decode one-sample JSON messages: numeric keys (nested ones dotted), time = log_time."""

    fields: tuple[str, ...] = ()

    def __init__(self, path: str, channel: Channel) -> None:
        self.topic = channel.topic
        self._path = path

    def __call__(self, message: Message) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        try:
            obj = json.loads(message.data)
        except (ValueError, RecursionError):
            raise LogError(
                f"{self._path}: {self.topic} message {message.sequence} is not valid JSON"
            ) from None
        if not isinstance(obj, dict):
            raise LogError(
                f"{self._path}: {self.topic} message {message.sequence} is not an object"
            )
        flat: dict[str, float] = {}
        _flatten_numbers(obj, "", flat)
        t = np.array([message.log_time], dtype=np.int64)
        return t, {name: np.array([value]) for name, value in flat.items()}


def _decoder(
    path: str, channel: Channel, schema: Schema | None, hint: str = "; pass topics= to leave it out"
) -> _ColumnsDecoder | _JsonDecoder:
    if channel.message_encoding == MESSAGE_ENCODING:
        return _ColumnsDecoder(path, channel, schema)
    if channel.message_encoding == "json" and (
        schema is None or schema.encoding in ("jsonschema", "")
    ):
        return _JsonDecoder(path, channel)
    schema_encoding = "no schema" if schema is None else f"schema encoding {schema.encoding!r}"
    raise LogError(
        f"{path}: channel {channel.topic} has message encoding {channel.message_encoding!r} "
        f"({schema_encoding}), which this reader does not understand (it reads "
        f"{MESSAGE_ENCODING!r} and 'json'){hint}"
    )


def _topic_list(topics: Sequence[str] | None) -> list[str] | None:
    if topics is None:
        return None
    names = [topics] if isinstance(topics, str) else list(dict.fromkeys(topics))
    if EVENTS_TOPIC in names:
        raise ValueError(f"{EVENTS_TOPIC} holds events, not samples: read it with read_events()")
    return names


def _keep(names: list[str] | None) -> Callable[[str], bool]:
    if names is None:
        return lambda topic: topic != EVENTS_TOPIC
    wanted = set(names)
    return lambda topic: topic in wanted


def _select(log: _Log, names: list[str] | None) -> tuple[list[str], dict[int, Any]]:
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
        cid: _decoder(log.path, *log.channels[cid]) for topic in names for cid in by_topic[topic]
    }
    return names, decoders


def _check_range(start_ns: int | None, end_ns: int | None) -> tuple[int | None, int | None]:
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


def _batches(
    log: _Log,
    names: list[str],
    decoders: Mapping[int, Any],
    start_ns: int | None,
    end_ns: int | None,
    timing: _Timing,
) -> Iterator[tuple[str, np.ndarray, dict[str, np.ndarray]]]:
    """Decoded batches in log-time order, cut to the time range; their times go to ``timing``."""
    for channel, message in log.messages(names, end_ns):
        t, columns = decoders[channel.id](message)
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
            timing.add(channel.topic, t)
            yield channel.topic, t, columns


def _warn_timing(log: _Log, timing: _Timing, *, gaps: bool) -> None:
    for problem in timing.problems(log.path, log.start_ns or 0, gaps=gaps):
        warnings.warn(problem, LogTimingWarning, stacklevel=4)  # the public function's caller


def iter_batches(
    path: str | os.PathLike,
    *,
    topics: Sequence[str] | None = None,
    start_ns: int | None = None,
    end_ns: int | None = None,
) -> Iterator[tuple[str, np.ndarray, dict[str, np.ndarray]]]:
    """Stream ``(topic, t_ns, columns)`` batches in log-time order.

    Parameters
    ----------
    path : str or os.PathLike
    topics : sequence of str, optional
        Topics to read; default every sample topic (all but ``/events``).
    start_ns, end_ns : int, optional
        Keep samples with ``start_ns <= t_ns < end_ns`` (absolute integer nanoseconds).

    Yields
    ------
    topic : str
    t_ns : ndarray, shape (n,), int64
    columns : dict of str to ndarray, each shape (n,), float64
        May be read-only views of the message payload. A one-sample JSON message gives n = 1.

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
    names = _topic_list(topics)
    start_ns, end_ns = _check_range(start_ns, end_ns)
    return _iter_batches(path, names, start_ns, end_ns)


def _iter_batches(
    path: str | os.PathLike, names: list[str] | None, start_ns: int | None, end_ns: int | None
) -> Iterator[tuple[str, np.ndarray, dict[str, np.ndarray]]]:
    with _Log(path, _keep(names)) as log:  # opened at the first next(), closed with the iterator
        log.warn_if_truncated()
        names, decoders = _select(log, names)
        timing = _Timing()
        yield from _batches(log, names, decoders, start_ns, end_ns, timing)
        _warn_timing(log, timing, gaps=False)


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


def _read(
    log: _Log,
    names: list[str] | None,
    start_ns: int | None,
    end_ns: int | None,
    *,
    gaps: bool = False,
) -> dict[str, TopicData]:
    """Whole topics; warns (``LogTimingWarning``) of disordered times and, with ``gaps``, gaps."""
    names, decoders = _select(log, names)
    timing = _Timing()
    parts: dict[str, list[tuple[np.ndarray, dict[str, np.ndarray]]]] = {n: [] for n in names}
    fields: dict[str, dict[str, None]] = {n: {} for n in names}
    for decoder in decoders.values():
        fields[decoder.topic].update(dict.fromkeys(decoder.fields))
    for topic, t, columns in _batches(log, names, decoders, start_ns, end_ns, timing):
        parts[topic].append((t, columns))
        if len(columns) != len(fields[topic]) or not all(k in fields[topic] for k in columns):
            fields[topic].update(dict.fromkeys(columns))
    _warn_timing(log, timing, gaps=gaps)
    return {topic: _concatenate(topic, parts[topic], fields[topic]) for topic in names}


def log_topics(path: str | os.PathLike) -> tuple[list[str], int | None]:
    """The topics of a log and its earliest log time, cheaply: from the summary of a complete
    file (no message is decoded), from one scan of a truncated one. What
    :func:`log_info` gives in full; the readers' errors (:class:`LogError`) apply."""
    with _Log(path, keep=lambda topic: False) as log:
        topics = [channel.topic for channel, _ in log.channels.values()]
        return topics, log.start_ns


def log_time_span(path: str | os.PathLike) -> tuple[int | None, int | None]:
    """The log times of the first and the last message (ns), as cheaply as :func:`log_topics`
    (``None, None`` for a log without messages); the last message of a batched topic holds
    samples up to one batch later."""
    with _Log(path, keep=lambda topic: False) as log:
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
    path: str | os.PathLike,
    *,
    topics: Sequence[str] | None = None,
    start_ns: int | None = None,
    end_ns: int | None = None,
) -> dict[str, TopicData]:
    """Read whole topics: every batch concatenated.

    Parameters
    ----------
    path : str or os.PathLike
    topics : sequence of str, optional
        Topics to read (result in this order); default every sample topic, in file order.
    start_ns, end_ns : int, optional
        Keep samples with ``start_ns <= t_ns < end_ns`` (absolute integer nanoseconds).

    Returns
    -------
    dict of str to TopicData
        One entry per topic, empty arrays if no sample is in range. A one-sample JSON channel
        has its numeric keys as columns (nested objects dotted: ``angular_velocity.z``) and its
        messages' log times as ``t_ns``.

    Raises
    ------
    LogError
        File missing, empty, not MCAP or damaged (a CRC mismatch, a malformed record); a
        requested topic not in the log; a channel in an encoding other than
        :data:`MESSAGE_ENCODING` or one-sample JSON; a payload whose size does not match its
        header.
    ValueError
        Bad ``start_ns``/``end_ns``, or ``/events`` requested (use :func:`read_events`).

    Warns
    -----
    LogTruncatedWarning
        The file has no footer; every complete chunk was read.
    LogTimingWarning
        A topic has duplicated or decreasing sample times (returned sorted by time).
    """
    names = _topic_list(topics)
    start_ns, end_ns = _check_range(start_ns, end_ns)
    with _Log(path, _keep(names)) as log:
        log.warn_if_truncated()
        return _read(log, names, start_ns, end_ns)


def read_events(path: str | os.PathLike) -> list[dict[str, Any]]:
    """The ``/events`` messages, decoded, in time order (``[]`` if the log has no events).

    Raises
    ------
    LogError
        As :func:`read_log`; or ``/events`` is not a JSON channel of objects.
    """
    with _Log(path, lambda topic: topic == EVENTS_TOPIC) as log:
        log.warn_if_truncated()
        channels = [ch for ch, _ in log.channels.values() if ch.topic == EVENTS_TOPIC]
        if not channels:
            return []
        for channel in channels:
            if channel.message_encoding != "json":
                raise LogError(
                    f"{log.path}: {EVENTS_TOPIC} has message encoding "
                    f"{channel.message_encoding!r}, expected 'json'"
                )
        events = []
        for _, message in log.messages([EVENTS_TOPIC], None):
            try:
                event = json.loads(message.data)
            except (ValueError, RecursionError):
                raise LogError(f"{log.path}: event {message.sequence} is not valid JSON") from None
            if not isinstance(event, dict):
                raise LogError(f"{log.path}: event {message.sequence} is not a JSON object")
            events.append(event)
        return events


def read_metadata(path: str | os.PathLike) -> dict[str, dict[str, str]]:
    """The metadata records, ``name -> {key: value}``, including the format record ``railsim``."""
    with _LogFile(os.fspath(path)) as log:
        return {
            record.name: dict(record.metadata)
            for record in _Scan(log, expand_chunks=False)
            if isinstance(record, Metadata)
        }


def read_attachments(path: str | os.PathLike) -> dict[str, bytes]:
    """The attachments, ``name -> data`` (e.g. ``config.json``)."""
    with _LogFile(os.fspath(path)) as log:
        return {
            record.name: bytes(record.data)
            for record in _Scan(log, expand_chunks=False)
            if isinstance(record, Attachment)
        }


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
    timing = _Timing()
    metadata: dict[str, dict[str, str]] = {}
    attachments: list[dict[str, Any]] = []
    compressions: dict[str, int] = {}
    sizes = [0, 0]
    notes: list[str] = []
    with _LogFile(path) as log:
        scan = _Scan(log)
        for record in scan:
            if isinstance(record, Message):
                channel = channels.get(record.channel_id)
                if channel is None:
                    raise LogError(f"{path}: message on undefined channel id {record.channel_id}")
                t = _times(path, channel, record)
                if channel.topic != EVENTS_TOPIC:
                    timing.add(channel.topic, t)
                if channel.message_encoding == "json" and record.channel_id not in counts:
                    notes.extend(_json_problem(path, channel, record))  # its first message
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
            _decoder(path, channel, schemas.get(channel.schema_id), hint="")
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


def _json_problem(path: str, channel: Channel, message: Message) -> list[str]:
    """A one-line problem if a JSON message is not one JSON object, as the readers need."""
    try:
        if isinstance(json.loads(message.data), dict):
            return []
    except (ValueError, RecursionError):
        pass
    return [
        f"{path}: {channel.topic} message {message.sequence} is not a JSON object (the readers "
        "need one object per sample)"
    ]


def _times(path: str, channel: Channel, message: Message) -> np.ndarray:
    """The sample times of a message: the batch's time column, or the JSON message's log time."""
    if channel.message_encoding != MESSAGE_ENCODING:
        return np.array([message.log_time], dtype=np.int64)
    data = message.data
    if len(data) < _HEADER.size:
        raise LogError(f"{path}: {channel.topic} message {message.sequence}: payload size mismatch")
    n, m = _HEADER.unpack_from(data)
    if len(data) != _HEADER.size + 8 * n * (1 + m):
        raise LogError(
            f"{path}: {channel.topic} message {message.sequence}: payload size mismatch, "
            f"{len(data)} bytes for {n} samples x {m} fields"
        )
    return np.frombuffer(data, dtype="<i8", count=n, offset=_HEADER.size).astype(np.int64)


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


def export_table(
    path: str | os.PathLike,
    *,
    topics: Sequence[str] | None = None,
    start_ns: int | None = None,
    end_ns: int | None = None,
) -> polars.DataFrame:
    """One tidy table of the sample topics: a row per (wheelset, sample time).

    Parameters
    ----------
    path, topics, start_ns, end_ns
        As :func:`read_log`.

    Returns
    -------
    polars.DataFrame
        Columns ``t_s`` (float64, seconds since the log's first sample, the ``start_ns`` of
        :func:`log_info`, whatever the range asked for), ``t_ns`` (int64, absolute), ``wheelset``
        (str: the topic's first path element, ``front``/``rear``/``body``/``controller``), then
        one float64 column per field in topic order. The topics of a group are full-outer
        joined on ``t_ns``: null where a topic has no sample at that time (NaN is a recorded
        NaN). Sorted by ``wheelset``, then ``t_ns``. Events are not in the table.

    Raises
    ------
    LogError
        As :func:`read_log`; or two topics of one group share a field name.

    Warns
    -----
    LogTruncatedWarning, LogTimingWarning
        As :func:`read_log`; the timing warning also names a topic's largest gap when it is
        more than twice the topic's typical step (rows are missing there).
    """
    import polars as pl

    names = _topic_list(topics)
    start_ns, end_ns = _check_range(start_ns, end_ns)
    with _Log(path, _keep(names)) as log:
        log.warn_if_truncated()
        data = _read(log, names, start_ns, end_ns, gaps=True)
        t0 = log.start_ns or 0
        where = log.path
    groups: dict[str, list[TopicData]] = {}
    for item in data.values():
        groups.setdefault(group_of(item.topic), []).append(item)
    frames = []
    field_order: dict[str, None] = {}
    for group, items in groups.items():
        owner: dict[str, str] = {}
        frame = None
        for item in items:
            for name in item.columns:
                if name in owner or name in ("t_s", "t_ns", "wheelset"):
                    raise LogError(
                        f"{where}: field {name!r} is on both {owner.get(name, 'the table')} and "
                        f"{item.topic}; export those topics separately (topics=)"
                    )
                owner[name] = item.topic
            field_order.update(dict.fromkeys(item.columns))
            df = pl.DataFrame(
                {"t_ns": pl.Series(item.t_ns, dtype=pl.Int64)}
                | {
                    name: pl.Series(values, dtype=pl.Float64)
                    for name, values in item.columns.items()
                }
            )
            frame = df if frame is None else frame.join(df, on="t_ns", how="full", coalesce=True)
        frames.append(frame.with_columns(pl.lit(group, dtype=pl.String).alias("wheelset")))
    schema = {"t_ns": pl.Int64, "wheelset": pl.String} | dict.fromkeys(field_order, pl.Float64)
    table = pl.concat([pl.DataFrame(schema=schema), *frames], how="diagonal_relaxed")
    return (
        table.with_columns(((pl.col("t_ns") - t0).cast(pl.Float64) / 1e9).alias("t_s"))
        .select("t_s", "t_ns", "wheelset", *field_order)
        .sort("wheelset", "t_ns", maintain_order=True)
    )


def _foxglove_schema(fields: Sequence[str]) -> bytes:
    props: dict[str, Any] = {
        "timestamp": {
            "type": "object",
            "title": "time",
            "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
        }
    }
    for f in fields:
        props[f] = {"type": "number", "description": f"unit: {unit_of(f) or '1'}"}
    return json.dumps({"type": "object", "properties": props}).encode()


def export_foxglove(
    path: str | os.PathLike,
    out: str | os.PathLike,
    *,
    topics: Sequence[str] | None = None,
    start_ns: int | None = None,
    end_ns: int | None = None,
) -> int:
    """Copy a log as one-sample-per-message JSON channels that Foxglove and PlotJuggler plot.

    Each message is ``{"timestamp": {"sec": s, "nsec": ns}, <field>: value, ...}`` with a
    jsonschema schema (the ``timestamp`` field follows Foxglove's time convention), and
    ``log_time = publish_time`` = the sample time. Metadata, attachments and events are copied.

    Returns
    -------
    The number of messages written.
    """
    data = read_log(path, topics=topics, start_ns=start_ns, end_ns=end_ns)
    metadata = {k: v for k, v in read_metadata(path).items() if k != FORMAT_METADATA}
    attachments = read_attachments(path)
    events = read_events(path)
    file = _open_for_writing(os.fspath(out))
    count = 0
    try:
        writer = Writer(file, compression=CompressionType.ZSTD, enable_data_crcs=True)
        writer.start(profile="", library=f"railsim {SCHEMA_VERSION}")
        for name, record in metadata.items():
            writer.add_metadata(name, record)
        for name, blob in attachments.items():
            writer.add_attachment(
                create_time=0, log_time=0, name=name, media_type=_media_type(name), data=blob
            )
        channels = {}
        for topic, td in data.items():
            schema = writer.register_schema(
                topic.strip("/").replace("/", "."), "jsonschema", _foxglove_schema(list(td.columns))
            )
            channels[topic] = writer.register_channel(topic, "json", schema)
        # interleave topics in time order so a reader can stream the file
        order = sorted(
            ((int(t), topic, i) for topic, td in data.items() for i, t in enumerate(td.t_ns)),
        )
        seq: dict[str, int] = {}
        for t, topic, i in order:
            td = data[topic]
            msg = {"timestamp": {"sec": t // 1_000_000_000, "nsec": t % 1_000_000_000}}
            msg.update({f: _jsonable(float(col[i])) for f, col in td.columns.items()})
            s = seq.get(topic, 0)
            writer.add_message(
                channels[topic],
                log_time=t,
                publish_time=t,
                sequence=s,
                data=json.dumps(msg).encode(),
            )
            seq[topic] = s + 1
            count += 1
        if events:
            schema = writer.register_schema(EVENT_SCHEMA_NAME, "jsonschema", _EVENT_SCHEMA)
            ch = writer.register_channel(EVENTS_TOPIC, "json", schema)
            for s, ev in enumerate(events):
                t = int(ev.get("t_ns", 0))
                writer.add_message(
                    ch,
                    log_time=t,
                    publish_time=t,
                    sequence=s,
                    data=json.dumps(_jsonable(ev)).encode(),
                )
                count += 1
        writer.finish()
        file.close()
    except BaseException:
        file.close()
        with contextlib.suppress(OSError):
            os.remove(os.fspath(out))
        raise
    return count


# ----------------------------------------------------------------------------------------------
# Recovery


@dataclass(frozen=True)
class Recovery:
    """What :func:`recover_log` copied.

    Attributes
    ----------
    path, out : str
        The damaged log and the complete copy written.
    truncated : bool
        The input had no footer (the writer did not finish).
    chunks : int
        Chunks of the input whose records were copied (each passed its CRC check).
    skipped_chunks : int
        Chunks left out because they are damaged (CRC mismatch, undecodable).
    messages : int
        Messages copied, ``/events`` included.
    samples : int
        Samples in the copied messages of the sample channels (all but ``/events``).
    channels, metadata, attachments : int
        Channels, metadata records and attachments copied.
    lost_bytes : int
        Input bytes not copied: damaged stretches and the incomplete record at the end (the
        input's indexes and summary are not counted: the copy has new ones).
    notes : tuple of str
        One line per problem found, naming the file and the byte offset.
    """

    path: str
    out: str
    truncated: bool
    chunks: int
    skipped_chunks: int
    messages: int
    samples: int
    channels: int
    metadata: int
    attachments: int
    lost_bytes: int
    notes: tuple[str, ...]


class _Copier:
    """Writes the records a recovery keeps, with schema and channel ids renumbered."""

    def __init__(self, file: IO[bytes], chunk_size: int, fallback: Summary | None) -> None:
        self.writer = Writer(
            file, chunk_size=chunk_size, compression=CompressionType.ZSTD, enable_data_crcs=True
        )
        self.started = False
        self._fallback = fallback
        self._schemas: dict[int, int] = {}  # input id -> output id
        self._channels: dict[int, tuple[int, Channel]] = {}
        self.timing = _Timing()
        self.messages = self.samples = self.orphans = 0
        self.metadata = self.attachments = 0
        self.mismatched: set[str] = set()

    def start(self, profile: str = "", library: str = f"railsim recover {SCHEMA_VERSION}") -> None:
        if not self.started:
            self.writer.start(profile=profile, library=library)
            self.started = True

    def record(self, record: Any) -> None:
        if isinstance(record, Header):
            self.start(record.profile, record.library)
            return
        self.start()
        if isinstance(record, Schema):
            self._schema(record)
        elif isinstance(record, Channel):
            self._channel(record)
        elif isinstance(record, Message):
            self._message(record)
        elif isinstance(record, Metadata):
            self.writer.add_metadata(record.name, dict(record.metadata))
            self.metadata += 1
        elif isinstance(record, Attachment):
            self.writer.add_attachment(
                create_time=record.create_time,
                log_time=record.log_time,
                name=record.name,
                media_type=record.media_type,
                data=record.data,
            )
            self.attachments += 1

    def _schema(self, schema: Schema) -> int:
        if schema.id not in self._schemas and schema.id != 0:
            self._schemas[schema.id] = self.writer.register_schema(
                schema.name, schema.encoding, schema.data
            )
        return self._schemas.get(schema.id, 0)

    def _channel(self, channel: Channel) -> tuple[int, Channel] | None:
        if channel.id in self._channels:
            return self._channels[channel.id]
        schema_id = 0
        if channel.schema_id != 0:
            if channel.schema_id not in self._schemas and self._fallback is not None:
                schema = self._fallback.schemas.get(channel.schema_id)
                if schema is not None:
                    self._schema(schema)
            if channel.schema_id not in self._schemas:
                return None  # its schema was lost: the channel cannot be described
            schema_id = self._schemas[channel.schema_id]
        new = self.writer.register_channel(
            channel.topic, channel.message_encoding, schema_id, dict(channel.metadata)
        )
        self._channels[channel.id] = (new, channel)
        return self._channels[channel.id]

    def _message(self, message: Message) -> None:
        entry = self._channels.get(message.channel_id)
        if entry is None and self._fallback is not None:
            channel = self._fallback.channels.get(message.channel_id)
            entry = None if channel is None else self._channel(channel)
        if entry is None:
            self.orphans += 1
            return
        new, channel = entry
        self.writer.add_message(
            new,
            log_time=message.log_time,
            data=message.data,
            publish_time=message.publish_time,
            sequence=message.sequence,
        )
        self.messages += 1
        if channel.topic == EVENTS_TOPIC:
            return
        try:
            t = _times("", channel, message)
        except LogError:
            self.mismatched.add(channel.topic)
            return
        self.samples += t.size
        self.timing.add(channel.topic, t)

    @property
    def channels(self) -> int:
        return len(self._channels)


def recover_log(
    path: str | os.PathLike,
    out: str | os.PathLike,
    *,
    overwrite: bool = False,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
) -> Recovery:
    """Copy what is intact of a truncated or damaged log into a complete, indexed MCAP file.

    Like ``mcap recover in.mcap -o out.mcap``: the input is read from the start, record by
    record; the header, metadata, attachments, schemas and channels and every message of every
    chunk that passes its CRC check are written again, in file order, with new message and
    chunk indexes, statistics, summary and footer.

    Parameters
    ----------
    path : str or os.PathLike
        The log to recover (e.g. the file of a killed run).
    out : str or os.PathLike
        The file to write. It is written under a temporary name and renamed when complete, so
        a failed recovery leaves nothing.
    overwrite : bool
        Replace ``out`` if it exists.
    chunk_size : int
        Uncompressed bytes per chunk of the copy (zstd-compressed, as the recorder writes).

    Returns
    -------
    Recovery
        What was copied and what was lost.

    Raises
    ------
    LogError
        The input is missing, empty or not MCAP, or holds no complete message.
    FileExistsError
        ``out`` exists and ``overwrite`` is False.
    ValueError
        ``out`` is the input file, or a bad ``chunk_size``.
    OSError
        ``out`` cannot be written.

    Notes
    -----
    What is dropped: the record the file ends inside (a killed writer's last, incomplete
    chunk never reached the disk, so that is the in-progress chunk at most), chunks whose CRC
    does not match or that do not decompress, attachments whose CRC does not match, and, after
    a record whose length or type is damaged, the bytes up to the next chunk that is intact.
    Each is listed in ``notes``; so are sample times that are not strictly increasing and
    gaps, which are copied as they are. Metadata records carry no CRC of their own in MCAP: in
    a truncated file they are copied unchecked. A complete log written by :class:`Recorder`
    with the default chunk size comes out byte for byte the same.
    """
    path, out = os.fspath(path), os.fspath(out)
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size <= 0:
        raise ValueError(f"chunk_size must be a positive int (bytes), got {chunk_size!r}")
    if os.path.exists(out):
        if os.path.exists(path) and os.path.samefile(path, out):
            raise ValueError(f"cannot recover {path} onto itself; write to another file")
        if not overwrite:
            raise FileExistsError(errno.EEXIST, "file exists (overwrite it with --force)", out)
    with _LogFile(path) as log:
        fallback = None
        if log.has_footer:
            with contextlib.suppress(_Damage):
                fallback = _read_summary(log)
        directory = os.path.dirname(os.path.abspath(out))
        fd, tmp = tempfile.mkstemp(
            dir=directory, prefix=f".{os.path.basename(out)}.", suffix=".tmp"
        )
        try:
            with os.fdopen(fd, "wb") as file:
                result = _copy(log, file, path, out, chunk_size, fallback)
                file.flush()
                os.fsync(file.fileno())
            os.replace(tmp, out)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise
    return result


def _copy(
    log: _LogFile, file: IO[bytes], path: str, out: str, chunk_size: int, fallback: Summary | None
) -> Recovery:
    records = _Records(log, lenient=True)
    copier = _Copier(file, chunk_size, fallback)
    chunks = skipped = lost = 0
    damage: list[tuple[int, str]] = []
    summary = False  # past the data section: the copy gets its own summary
    for offset, record in records:
        if summary:
            continue  # read on only for the footer's checks
        if isinstance(record, Chunk):
            try:
                inner = _chunk_records(record, offset)
            except _Damage as exc:
                damage.append((exc.offset, f"{exc.reason}: chunk left out"))
                skipped += 1
                lost += records.end - offset
                continue
            for item in inner:
                copier.record(item)
            chunks += 1
        elif isinstance(record, DataEnd):
            summary = True
        else:
            copier.record(record)
    damage.extend(records.notes)
    notes = [f"{path}: damaged at byte {offset}: {reason}" for offset, reason in sorted(damage)]
    if records.skipped_bytes:
        notes.append(f"{path}: {records.skipped_bytes} bytes skipped after damaged records")
    lost += records.skipped_bytes
    tail = log.size - records.end
    if records.truncated and records.footer:
        notes.append(f"{path}: truncated inside the closing magic, after the footer: nothing lost")
    elif records.truncated:
        lost += tail
        notes.append(
            f"{path}: truncated (no footer): {tail} bytes of an incomplete record after byte "
            f"{records.end} left out"
            if tail
            else f"{path}: truncated (no footer) after the complete record ending at byte "
            f"{records.end}"
        )
    if copier.orphans:
        notes.append(
            f"{path}: {copier.orphans} messages left out: their channel was lost with a damaged "
            "record"
        )
    notes.extend(
        f"{path}: {topic}: payload size mismatch in some messages (copied as is)"
        for topic in sorted(copier.mismatched)
    )
    if copier.messages == 0:
        raise LogError(f"{path}: nothing to recover: no complete message in the file")
    start = min((s.min_ns for s in copier.timing.topics.values()), default=0)
    notes.extend(copier.timing.problems(path, start, gaps=True))
    copier.writer.finish()
    return Recovery(
        path=path,
        out=out,
        truncated=records.truncated,
        chunks=chunks,
        skipped_chunks=skipped,
        messages=copier.messages,
        samples=copier.samples,
        channels=copier.channels,
        metadata=copier.metadata,
        attachments=copier.attachments,
        lost_bytes=lost,
        notes=tuple(notes),
    )
