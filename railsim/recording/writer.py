"""The recorder: one run to an MCAP file, batch by batch, every chunk flushed as it fills."""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from mcap.writer import CompressionType, Writer

from railsim.outputs import AtomicOutput, interruption
from railsim.recording.format import (
    COLUMNS_SCHEMA_ENCODING,
    COLUMNS_SCHEMA_NAME,
    DEFAULT_CHUNK_SIZE,
    EVENT_SCHEMA,
    EVENT_SCHEMA_NAME,
    FORMAT_METADATA,
    MESSAGE_ENCODING,
    PROFILE,
    SCHEMA_VERSION,
    TOPIC_PATTERN,
    columns_schema,
    encode_columns,
    jsonable,
    media_type,
)
from railsim.topics import EVENTS_TOPIC, group_of

UINT32_MAX = 2**32 - 1
INT64_MAX = 2**63 - 1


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
        The log to create. It is written to ``path + ".partial"`` (created exclusively and
        locked: a second recorder to the same path is refused) and renamed to ``path`` by
        :meth:`close`, so a file already at ``path`` stays as it was until the log is complete.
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
    keep_interrupted : bool
        Leaving the block with KeyboardInterrupt (Ctrl-C, or SIGTERM through
        :func:`railsim.outputs.signals_as_interrupts`) keeps the ``.partial`` log, which
        ``railsim recover`` completes, with a note on the exception saying so; otherwise it is
        removed as on any failure. A killed process always leaves it.

    Raises
    ------
    OSError
        The path cannot be opened for writing (the message names it).
    railsim.outputs.OutputBusyError
        ``path + ".partial"`` exists: another process is writing it, or one was killed.
    ValueError
        A bad metadata value, attachment, profile or chunk size.

    Notes
    -----
    Metadata, attachments and the ``/events`` channel are written at construction, before any
    sample, so they survive a crash. Every batch is a message with ``log_time = publish_time =``
    its first sample's time and a per-channel ``sequence`` counting from 0; nothing depends on
    the wall clock, so the same calls give the same bytes. Use as a context manager: leaving
    the block normally calls :meth:`close`, leaving it with an exception calls :meth:`abort`
    (or keeps the partial log, see ``keep_interrupted``).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        metadata: Mapping[str, Mapping[str, str]] | None = None,
        attachments: Mapping[str, bytes] | None = None,
        profile: str = PROFILE,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        keep_interrupted: bool = False,
    ) -> None:
        records = _checked_metadata(metadata or {})
        blobs = _checked_attachments(attachments or {})
        if not isinstance(profile, str):
            raise ValueError(f"profile must be a str, got {type(profile).__name__}")
        if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size <= 0:
            raise ValueError(f"chunk_size must be a positive int (bytes), got {chunk_size!r}")
        self.path = os.fspath(path)
        self._output = AtomicOutput(self.path, keep_interrupted=keep_interrupted)
        self._state = "open"
        self._topics: dict[str, _TopicState] = {}
        self._group_fields: dict[str, dict[str, str]] = {}
        self._event_sequence = 0
        try:
            self._file = os.fdopen(self._output.fd, "wb", closefd=False)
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
                    create_time=0, log_time=0, name=name, media_type=media_type(name), data=blob
                )
            schema_id = self._writer.register_schema(EVENT_SCHEMA_NAME, "jsonschema", EVENT_SCHEMA)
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
        if not isinstance(topic, str) or not TOPIC_PATTERN.match(topic):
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
            COLUMNS_SCHEMA_NAME, COLUMNS_SCHEMA_ENCODING, columns_schema(topic, names)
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
        if n > UINT32_MAX:
            raise ValueError(f"{topic}: {n} samples in one batch, at most {UINT32_MAX}")
        if t.dtype == np.uint64 and int(t.max()) > INT64_MAX:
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
            sequence=state.sequence & UINT32_MAX,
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
            data = json.dumps(jsonable(event), allow_nan=False, separators=(",", ":"))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"event {kind!r} at {int(t_ns)} ns is not JSON: {exc}") from None
        self._writer.add_message(
            self._events_channel,
            log_time=int(t_ns),
            data=data.encode(),
            publish_time=int(t_ns),
            sequence=self._event_sequence & UINT32_MAX,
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
            self._file.close()
            self._output.commit()
        finally:
            self._file.close()
            self._output.discard()

    def abort(self) -> None:
        """Close the handle without a footer and delete the partial log.

        Idempotent; after :meth:`close` it deletes the finished file too.
        """
        if self._state == "aborted":
            return
        if self._state == "open":
            with contextlib.suppress(OSError, AttributeError):
                self._file.close()
            self._output.discard()
        elif self._state == "closed":
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.path)
        self._state = "aborted"

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: object, tb: object) -> None:
        if exc_type is None:
            self.close()
        elif interruption(exc) is not None and self._state == "open":
            self._state = "interrupted"
            with contextlib.suppress(OSError):
                self._file.close()
            self._output.__exit__(exc_type, exc, tb)
        else:
            self.abort()
            if isinstance(exc, OSError) and not exc.filename:
                # the write that failed (a full disk) names no file: name the log
                reason = exc.strerror or str(exc) or type(exc).__name__
                raise OSError(exc.errno, f"cannot write: {reason}", self.path) from exc

    def _check_open(self) -> None:
        if self._state != "open":
            raise ValueError(f"recorder for {self.path} is {self._state}")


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
