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
before :meth:`Recorder.close`) and reports the truncation with a :class:`LogTruncatedWarning`.
"""

from __future__ import annotations

import contextlib
import heapq
import json
import os
import re
import struct
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import IO, TYPE_CHECKING, Any

import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile, McapError
from mcap.reader import SeekingReader
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    ChunkIndex,
    Header,
    Message,
    Metadata,
    Schema,
)
from mcap.stream_reader import StreamReader, breakup_chunk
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
_FOOTER_OPCODE = 0x02
_FOOTER_RECORD_SIZE = 1 + 8 + 20  # opcode, length, summary_start, summary_offset_start, crc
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

# What a corrupt (not merely truncated) file raises inside mcap; turned into LogError.
_CORRUPT = (McapError, ValueError, struct.error, zstandard.ZstdError)


class LogError(Exception):
    """A log that cannot be read: missing, empty, not MCAP, corrupt, or in an unknown encoding.

    The message is one line and names the file and the problem.
    """


class LogTruncatedWarning(UserWarning):
    """The log has no footer (the run was killed); only its complete chunks were read."""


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
    """A file whose short reads raise ``EndOfFile``: a record cut by truncation is never decoded."""

    def __init__(self, file: IO[bytes]) -> None:
        self._file = file
        self.offset = 0

    def read(self, n: int = -1) -> bytes:
        data = self._file.read(n)
        if n >= 0 and len(data) < n:
            raise EndOfFile()
        self.offset += len(data)
        return data


class _Scan:
    """Every record in file order, the records of each chunk after it; stops at a truncation."""

    def __init__(self, file: IO[bytes], path: str, *, expand_chunks: bool = True) -> None:
        file.seek(0)
        self._exact = _ExactReader(file)
        self._path = path
        self._expand = expand_chunks
        self.complete_bytes = 0
        self.truncated = False

    def __iter__(self) -> Iterator[Any]:
        records = StreamReader(self._exact, emit_chunks=True, validate_crcs=True).records
        try:
            for record in records:
                self.complete_bytes = self._exact.offset
                yield record
                if self._expand and isinstance(record, Chunk):
                    yield from breakup_chunk(record, validate_crc=True)
        except EndOfFile:
            self.truncated = True
        except _CORRUPT as exc:
            raise LogError(
                f"{self._path}: corrupt record after byte {self.complete_bytes}: {exc}"
            ) from None


def _open_log_file(path: str) -> tuple[IO[bytes], int]:
    """Open for reading and check the magic, or raise a one-line :class:`LogError`."""
    try:
        file = open(path, "rb")
    except FileNotFoundError:
        raise LogError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise LogError(f"{path}: is a directory, not an MCAP log") from None
    except OSError as exc:
        raise LogError(f"{path}: cannot read: {exc.strerror}") from None
    size = os.fstat(file.fileno()).st_size
    head = file.read(len(_MAGIC))
    if size == 0:
        file.close()
        raise LogError(f"{path}: empty file (0 bytes), not an MCAP log")
    if head != _MAGIC:
        file.close()
        if _MAGIC.startswith(head):
            raise LogError(
                f"{path}: truncated inside the MCAP magic ({size} bytes), nothing to read"
            )
        raise LogError(f"{path}: not an MCAP file (bad magic {head!r})")
    file.seek(0)
    return file, size


def _has_footer(file: IO[bytes], size: int) -> bool:
    if size < 2 * len(_MAGIC) + _FOOTER_RECORD_SIZE:
        return False
    file.seek(size - len(_MAGIC) - _FOOTER_RECORD_SIZE)
    tail = file.read(_FOOTER_RECORD_SIZE + len(_MAGIC))
    file.seek(0)
    return tail[0] == _FOOTER_OPCODE and tail[-len(_MAGIC) :] == _MAGIC


class _Log:
    """An open log: the index of a complete file, or the salvaged messages of a truncated one.

    ``keep(topic)`` says which messages a linear scan holds on to (a truncated or unindexed
    file is read once, into memory, and sorted by log time).
    """

    def __init__(self, path: str | os.PathLike, keep: Callable[[str], bool]) -> None:
        self.path = os.fspath(path)
        self.file, self.size = _open_log_file(self.path)
        self.truncated = False
        self.complete_bytes = self.size
        self.chunks = 0
        self.start_ns: int | None = None
        self.channels: dict[int, tuple[Channel, Schema | None]] = {}
        self._index: list[ChunkIndex] | None = None
        self._salvaged: list[tuple[Channel, Message]] = []
        try:
            if _has_footer(self.file, self.size):
                self._open_index()
            if self._index is None:
                self._scan(keep)
        except BaseException:
            self.file.close()
            raise

    def _open_index(self) -> None:
        reader = SeekingReader(self.file, validate_crcs=True)
        try:
            summary = reader.get_summary()
        except (*_CORRUPT, EndOfFile) as exc:
            raise LogError(f"{self.path}: corrupt summary section: {exc}") from None
        if summary is None or not summary.chunk_indexes or not summary.channels:
            return
        self.channels = {
            cid: (channel, summary.schemas.get(channel.schema_id))
            for cid, channel in sorted(summary.channels.items())
        }
        self.chunks = len(summary.chunk_indexes)
        self.start_ns = min(index.message_start_time for index in summary.chunk_indexes)
        self._index = sorted(
            summary.chunk_indexes, key=lambda i: (i.message_start_time, i.chunk_start_offset)
        )

    def _scan(self, keep: Callable[[str], bool]) -> None:
        schemas: dict[int, Schema] = {}
        scan = _Scan(self.file, self.path)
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
                f"in its first {self.complete_bytes} of {self.size} bytes",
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
        try:
            self.file.seek(index.chunk_start_offset + 1 + 8)  # opcode, record length
            return breakup_chunk(Chunk.read(ReadDataStream(self.file)), validate_crc=True)
        except (*_CORRUPT, EndOfFile) as exc:
            raise LogError(
                f"{self.path}: corrupt chunk at byte {index.chunk_start_offset}: {exc}"
            ) from None

    def close(self) -> None:
        self.file.close()

    def __enter__(self) -> _Log:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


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
        except ValueError:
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


def _decoder(path: str, channel: Channel, schema: Schema | None) -> _ColumnsDecoder | _JsonDecoder:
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
        f"{MESSAGE_ENCODING!r} and 'json'); pass topics= to leave it out"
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
) -> Iterator[tuple[str, np.ndarray, dict[str, np.ndarray]]]:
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
            yield channel.topic, t, columns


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
        yield from _batches(log, names, decoders, start_ns, end_ns)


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
    log: _Log, names: list[str] | None, start_ns: int | None, end_ns: int | None
) -> dict[str, TopicData]:
    names, decoders = _select(log, names)
    parts: dict[str, list[tuple[np.ndarray, dict[str, np.ndarray]]]] = {n: [] for n in names}
    fields: dict[str, dict[str, None]] = {n: {} for n in names}
    for decoder in decoders.values():
        fields[decoder.topic].update(dict.fromkeys(decoder.fields))
    for topic, t, columns in _batches(log, names, decoders, start_ns, end_ns):
        parts[topic].append((t, columns))
        if len(columns) != len(fields[topic]) or not all(k in fields[topic] for k in columns):
            fields[topic].update(dict.fromkeys(columns))
    return {topic: _concatenate(topic, parts[topic], fields[topic]) for topic in names}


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
        File missing, empty, not MCAP or corrupt; a requested topic not in the log; a channel
        in an encoding other than :data:`MESSAGE_ENCODING` or one-sample JSON; a payload whose
        size does not match its header.
    ValueError
        Bad ``start_ns``/``end_ns``, or ``/events`` requested (use :func:`read_events`).

    Warns
    -----
    LogTruncatedWarning
        The file has no footer; every complete chunk was read.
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
            except ValueError:
                raise LogError(f"{log.path}: event {message.sequence} is not valid JSON") from None
            if not isinstance(event, dict):
                raise LogError(f"{log.path}: event {message.sequence} is not a JSON object")
            events.append(event)
        return events


def read_metadata(path: str | os.PathLike) -> dict[str, dict[str, str]]:
    """The metadata records, ``name -> {key: value}``, including the format record ``railsim``."""
    path = os.fspath(path)
    file, _ = _open_log_file(path)
    with file:
        return {
            record.name: dict(record.metadata)
            for record in _Scan(file, path, expand_chunks=False)
            if isinstance(record, Metadata)
        }


def read_attachments(path: str | os.PathLike) -> dict[str, bytes]:
    """The attachments, ``name -> data`` (e.g. ``config.json``)."""
    path = os.fspath(path)
    file, _ = _open_log_file(path)
    with file:
        return {
            record.name: bytes(record.data)
            for record in _Scan(file, path, expand_chunks=False)
            if isinstance(record, Attachment)
        }


def log_info(path: str | os.PathLike) -> dict[str, Any]:
    """What is in a log, like ``mcap info``; JSON-serialisable.

    Returns
    -------
    dict
        ``path``, ``size_bytes``, ``profile``, ``library``, ``schema_version`` (int, or None if
        the file has no ``railsim`` metadata record), ``truncated`` (no footer), ``start_ns``
        (earliest log time: the first sample), ``end_ns`` (latest sample time), ``duration_s``,
        ``messages``, ``channels`` (list of ``topic, schema, schema_encoding,
        message_encoding, fields, messages, samples, start_ns, end_ns, rate_hz``), ``metadata``
        (``name -> {key: value}``), ``attachments`` (list of ``name, media_type, size``),
        ``chunks``, ``compression``, ``compressed_bytes``, ``uncompressed_bytes``.

    Raises
    ------
    LogError
        File missing, empty, not MCAP or corrupt; a batch payload whose size does not match.

    Notes
    -----
    The whole file is read (a truncated one up to its last complete record). ``rate_hz`` of a
    channel is its mean sample rate, ``(samples - 1) / (last - first sample time)``: for a
    uniformly sampled channel, exactly its rate; None below two samples.
    """
    path = os.fspath(path)
    file, size = _open_log_file(path)
    header: Header | None = None
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    counts: dict[int, list[int]] = {}  # channel id -> [messages, samples, first t, last t]
    metadata: dict[str, dict[str, str]] = {}
    attachments: list[dict[str, Any]] = []
    compressions: dict[str, int] = {}
    sizes = [0, 0]
    with file:
        scan = _Scan(file, path)
        for record in scan:
            if isinstance(record, Message):
                channel = channels.get(record.channel_id)
                if channel is None:
                    raise LogError(f"{path}: message on undefined channel id {record.channel_id}")
                samples, last = _extent(path, channel, record)
                entry = counts.setdefault(record.channel_id, [0, 0, record.log_time, last])
                entry[0] += 1
                entry[1] += samples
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
    channel_rows = []
    for cid, channel in sorted(channels.items()):
        schema = schemas.get(channel.schema_id)
        messages, samples, first, last = counts.get(cid, [0, 0, None, None])
        span = None if first is None else (last - first) / 1e9
        fields: list[str] | None = None
        if channel.message_encoding == MESSAGE_ENCODING and schema is not None:
            with contextlib.suppress(ValueError, KeyError, TypeError):
                fields = list(json.loads(schema.data)["x-railsim-fields"])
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
            }
        )
    starts = [c[2] for c in counts.values()]
    ends = [c[3] for c in counts.values()]
    start_ns = min(starts) if starts else None
    end_ns = max(ends) if ends else None
    version = metadata.get(FORMAT_METADATA, {}).get("schema_version")
    return {
        "path": path,
        "size_bytes": size,
        "profile": None if header is None else header.profile,
        "library": None if header is None else header.library,
        "schema_version": int(version) if version is not None and version.isdigit() else None,
        "truncated": scan.truncated,
        "start_ns": start_ns,
        "end_ns": end_ns,
        "duration_s": 0.0 if start_ns is None else (end_ns - start_ns) / 1e9,
        "messages": sum(c[0] for c in counts.values()),
        "channels": channel_rows,
        "metadata": metadata,
        "attachments": attachments,
        "chunks": sum(compressions.values()),
        "compression": ", ".join(sorted(compressions)) or "none",
        "compressed_bytes": sizes[0],
        "uncompressed_bytes": sizes[1],
    }


def _extent(path: str, channel: Channel, message: Message) -> tuple[int, int]:
    """(samples, last sample time) of a message, from the batch header and time column."""
    if channel.message_encoding != MESSAGE_ENCODING:
        return 1, message.log_time
    data = message.data
    if len(data) < _HEADER.size:
        raise LogError(f"{path}: {channel.topic} message {message.sequence}: payload size mismatch")
    n, m = _HEADER.unpack_from(data)
    if len(data) != _HEADER.size + 8 * n * (1 + m):
        raise LogError(
            f"{path}: {channel.topic} message {message.sequence}: payload size mismatch, "
            f"{len(data)} bytes for {n} samples x {m} fields"
        )
    if n == 0:
        return 0, message.log_time
    (last,) = struct.unpack_from("<q", data, _HEADER.size + 8 * (n - 1))
    return n, last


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
        f"truncated:   {'yes (no footer; complete chunks only)' if info['truncated'] else 'no'}",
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
    """
    import polars as pl

    names = _topic_list(topics)
    start_ns, end_ns = _check_range(start_ns, end_ns)
    with _Log(path, _keep(names)) as log:
        log.warn_if_truncated()
        data = _read(log, names, start_ns, end_ns)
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
            writer.add_attachment(create_time=0, log_time=0, name=name,
                                  media_type=_media_type(name), data=blob)
        channels = {}
        for topic, td in data.items():
            schema = writer.register_schema(topic.strip("/").replace("/", "."), "jsonschema",
                                            _foxglove_schema(list(td.columns)))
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
            writer.add_message(channels[topic], log_time=t, publish_time=t, sequence=s,
                               data=json.dumps(msg).encode())
            seq[topic] = s + 1
            count += 1
        if events:
            schema = writer.register_schema(EVENT_SCHEMA_NAME, "jsonschema", _EVENT_SCHEMA)
            ch = writer.register_channel(EVENTS_TOPIC, "json", schema)
            for s, ev in enumerate(events):
                t = int(ev.get("t_ns", 0))
                writer.add_message(ch, log_time=t, publish_time=t, sequence=s,
                                   data=json.dumps(_jsonable(ev)).encode())
                count += 1
        writer.finish()
        file.close()
    except BaseException:
        file.close()
        with contextlib.suppress(OSError):
            os.remove(os.fspath(out))
        raise
    return count
