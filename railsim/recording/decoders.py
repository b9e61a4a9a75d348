"""Message payloads into sample columns: one decoder per channel, chosen by its encoding.

=====================  ===================================  =====================================
message encoding       schema encoding                      decoder
=====================  ===================================  =====================================
``railsim.columns.v1``  ``railsim.columns.v1`` (``jsonschema`` :class:`ColumnsDecoder`: a batch of
                       in logs written before)                samples per message
``json``               ``jsonschema`` or none               :class:`JsonDecoder`, one sample each
``cdr``                ``ros2msg``                          :class:`~railsim.recording.ros2.
                                                            Ros2Decoder` (ROS 2), one sample each
``protobuf``           ``protobuf``                         :class:`~railsim.recording.protobuf.
                                                            ProtobufDecoder`, one sample each
``ros1``               ``ros1msg``                          :class:`~railsim.recording.ros1.
                                                            Ros1Decoder` (ROS 1), one sample each
=====================  ===================================  =====================================

A decoder takes the messages of its channel a chunk at a time (a
:class:`~railsim.recording.blocks.MessageBlock`) and gives batches ``(key, t_ns, columns)``:
``key`` is the log time the batch is ordered by (its first message's), ``t_ns`` the samples'
times, ``columns`` one float64 array per field path (``angular_velocity.z``). A batched channel
carries each sample's time in its payload; a one-sample channel's time comes from its
**time source** (:data:`TIME_SOURCES`): the message's ``log`` time (when the logger received
it, the default), its ``publish`` time, or the ``header`` stamp the message carries
(``header.stamp``, ``timestamp`` or ``stamp``, with seconds and nanoseconds fields; a channel
whose messages carry none keeps its log times, with a warning).
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Collection, Mapping
from typing import Any, Protocol

import numpy as np
from mcap.records import Channel, Message, Schema

from railsim.recording.blocks import MessageBlock, field, rows
from railsim.recording.errors import LogError, LogTimingWarning
from railsim.recording.format import (
    BATCH_HEADER,
    COLUMNS_SCHEMA_ENCODING,
    LEGACY_SCHEMA_ENCODINGS,
    MESSAGE_ENCODING,
)
from railsim.recording.ros2 import find_stamp

#: Where a one-sample channel's sample times come from (module notes).
TIME_SOURCES = ("log", "publish", "header")
#: The message encodings railsim decodes, with the schema encoding each needs.
DECODED = {
    MESSAGE_ENCODING: COLUMNS_SCHEMA_ENCODING,
    "json": "jsonschema",
    "cdr": "ros2msg",
    "protobuf": "protobuf",
    "ros1": "ros1msg",
}

Batch = tuple[int, np.ndarray, dict[str, np.ndarray]]
"""``(key, t_ns, columns)``: the log time a batch is ordered by, its sample times (int64 ns)
and its columns."""


class Decoder(Protocol):
    """What the readers need of a channel's decoder."""

    topic: str
    #: The channel's field paths as its schema gives them (empty for schema-less JSON).
    fields: tuple[str, ...]
    #: Whether the channel carries each sample's own time (batches; a message stamp).
    stamped: bool

    def batches(
        self, block: MessageBlock, time_source: str, wanted: Collection[str] | None
    ) -> list[Batch]: ...


def check_time_source(time_source: str) -> str:
    if time_source not in TIME_SOURCES:
        raise ValueError(
            f"time_source must be one of {', '.join(TIME_SOURCES)}, got {time_source!r}"
        )
    return time_source


class ColumnsDecoder:
    """Decode :data:`MESSAGE_ENCODING` payloads: one batch per message, its own sample times
    (the time source does not apply)."""

    stamped = True

    def __init__(self, path: str, channel: Channel, schema: Schema | None) -> None:
        self.topic = channel.topic
        self._path = path
        where = f"{path}: channel {channel.topic}"
        if schema is None or schema.encoding not in (
            COLUMNS_SCHEMA_ENCODING,
            *LEGACY_SCHEMA_ENCODINGS,
        ):
            raise LogError(
                f"{where}: encoding {MESSAGE_ENCODING} needs a schema of encoding "
                f"{COLUMNS_SCHEMA_ENCODING!r}"
            )
        try:
            fields = json.loads(schema.data)["x-railsim-fields"]
        except (ValueError, KeyError, TypeError):
            raise LogError(
                f"{where}: schema {schema.name!r} has no 'x-railsim-fields' list"
            ) from None
        if not isinstance(fields, list) or not all(isinstance(f, str) for f in fields):
            raise LogError(f"{where}: 'x-railsim-fields' must be a list of str")
        self.fields: tuple[str, ...] = tuple(fields)

    def batches(
        self, block: MessageBlock, time_source: str, wanted: Collection[str] | None
    ) -> list[Batch]:
        data = block.buf
        m_fields = len(self.fields)
        out = []
        for i in range(len(block)):
            a, size = int(block.offsets[i]), int(block.lengths[i])
            sequence = int(block.sequence[i])
            if size < BATCH_HEADER.size:
                raise LogError(
                    f"{self._path}: {self.topic} message {sequence}: payload size mismatch, "
                    f"{size} bytes is shorter than the {BATCH_HEADER.size}-byte header"
                )
            n, m = BATCH_HEADER.unpack_from(data, a)
            expected = BATCH_HEADER.size + 8 * n * (1 + m)
            if m != m_fields or size != expected:
                raise LogError(
                    f"{self._path}: {self.topic} message {sequence}: payload size mismatch, "
                    f"{size} bytes for {n} samples x {m} fields (expected {expected} bytes, "
                    f"and {m_fields} fields per the schema)"
                )
            head = a + BATCH_HEADER.size
            t = np.frombuffer(data, dtype="<i8", count=n, offset=head)
            columns = {
                name: np.frombuffer(data, dtype="<f8", count=n, offset=head + 8 * n * (1 + j))
                for j, name in enumerate(self.fields)
                if wanted is None or name in wanted
            }
            out.append((int(block.log_time[i]), t, columns))
        return out


def _flatten_numbers(obj: Mapping[str, Any], prefix: str, out: dict[str, float]) -> None:
    # exact type checks: a bool is an int subclass, and these run once per value of a log
    for key, value in obj.items():
        kind = type(value)
        if kind is float or kind is int:
            out[prefix + key] = float(value)
        elif kind is dict or (kind is not bool and isinstance(value, Mapping)):
            _flatten_numbers(value, f"{prefix}{key}.", out)
        elif kind is not bool and kind is not str and isinstance(value, int | float):
            out[prefix + key] = float(value)


_JSON = json.JSONDecoder()


class JsonDecoder:
    """Decode one-sample JSON messages: each a JSON object whose numeric values are the
    sample's fields (nested objects dotted), NaN where a message lacks a key."""

    fields: tuple[str, ...] = ()

    def __init__(self, path: str, channel: Channel) -> None:
        self._path = path
        self.topic = channel.topic
        self.stamp: tuple[str, str] | None = None
        self._looked = False  # whether the first block was looked at for a stamp

    def decode(
        self, block: MessageBlock, wanted: Collection[str] | None, stamp: bool
    ) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
        rows: list[dict[str, float]] = []
        data = block.buf.tobytes()
        ends = (block.offsets + block.lengths).tolist()
        for i, (a, b) in enumerate(zip(block.offsets.tolist(), ends, strict=True)):
            try:
                obj = _JSON.decode(data[a:b].decode())
            except (ValueError, RecursionError):
                obj = None
                problem = "is not valid JSON"
            else:
                problem = "is not an object"
            if not isinstance(obj, dict):
                raise LogError(
                    f"{self._path}: {self.topic} message {int(block.sequence[i])} {problem}"
                )
            flat: dict[str, float] = {}
            _flatten_numbers(obj, "", flat)
            rows.append(flat)
        names: dict[str, None] = {}
        for row in rows:
            names.update(dict.fromkeys(row))
        columns = {
            name: np.array([row.get(name, np.nan) for row in rows], dtype=np.float64)
            for name in names
            if wanted is None or name in wanted
        }
        if stamp and self.stamp is None and not self._looked:
            self.stamp, self._looked = find_stamp(names), True  # from the channel's first block
        if not stamp or self.stamp is None:
            return columns, None
        stamps = np.empty(len(rows), np.int64)
        for i, row in enumerate(rows):
            if not all(p in row for p in self.stamp):
                raise LogError(
                    f"{self._path}: {self.topic} message {int(block.sequence[i])} has no time "
                    f"stamp {self.stamp[0].rsplit('.', 1)[0]} (the messages before it have one) "
                    "for --time-source header"
                )
            sec, nsec = (int(row[p]) for p in self.stamp)
            stamps[i] = sec * 1_000_000_000 + nsec
        return columns, stamps


class OneSampleDecoder:
    """One sample per message (JSON, ROS 2, protobuf): a chunk's messages of the channel are
    one batch, timed by the time source. With ``header``, a channel whose messages carry no
    stamp keeps its log times and says so once (:class:`LogTimingWarning`)."""

    def __init__(self, inner: Any, where: str) -> None:
        self._inner = inner
        self._where = where
        self._warned = False
        self.topic = inner.topic
        self.fields: tuple[str, ...] = inner.fields

    @property
    def stamped(self) -> bool:
        """Whether the messages carry a time stamp (for JSON: known once one is read)."""
        return self._inner.stamp is not None

    @property
    def type_name(self) -> str | None:
        return getattr(self._inner, "type_name", None)

    def batches(
        self, block: MessageBlock, time_source: str, wanted: Collection[str] | None
    ) -> list[Batch]:
        if not len(block):
            return []
        if wanted is not None and not wanted and time_source != "header":
            # times alone (a clock's own read): nothing to decode
            t = block.publish_time if time_source == "publish" else block.log_time
            return [(int(block.log_time[0]), t, {})]
        columns, stamps = self._inner.decode(block, wanted, time_source == "header")
        if stamps is not None:
            t = stamps
        else:
            t = block.publish_time if time_source == "publish" else block.log_time
            if time_source == "header" and not self._warned:
                self._warned = True
                name = getattr(self._inner, "type_name", None) or "its messages"
                warnings.warn(
                    f"{self._where}: {name} carry no time stamp (header.stamp, timestamp or "
                    "stamp): its samples keep their log times (--time-source header)",
                    LogTimingWarning,
                    stacklevel=2,
                )
        return [(int(block.log_time[0]), t, columns)]


def sample_counts(channel: Channel, block: MessageBlock) -> np.ndarray:
    """Samples in each message of a block: a batch's count, 1 for a one-sample message (or a
    batch too short to hold its header, which the decoder then refuses)."""
    counts = np.ones(len(block), np.int64)
    if channel.message_encoding == MESSAGE_ENCODING:
        whole = block.lengths >= BATCH_HEADER.size
        counts[whole] = field(rows(block.buf, block.offsets[whole], 4), 0, "<u4")
    return counts


def sample_times(path: str, channel: Channel, message: Message) -> np.ndarray:
    """The sample times of one message: a batch's time column, else the message's log time."""
    if channel.message_encoding != MESSAGE_ENCODING:
        return np.array([message.log_time], dtype=np.int64)
    data = message.data
    if len(data) < BATCH_HEADER.size:
        raise LogError(f"{path}: {channel.topic} message {message.sequence}: payload size mismatch")
    n, m = BATCH_HEADER.unpack_from(data)
    if len(data) != BATCH_HEADER.size + 8 * n * (1 + m):
        raise LogError(
            f"{path}: {channel.topic} message {message.sequence}: payload size mismatch, "
            f"{len(data)} bytes for {n} samples x {m} fields"
        )
    return np.frombuffer(data, dtype="<i8", count=n, offset=BATCH_HEADER.size).astype(np.int64)


def batch_times(path: str, channel: Channel, block: MessageBlock) -> np.ndarray:
    """The sample times of a block of a batched channel, message after message (no schema
    needed: the batch header says where the time column is)."""
    parts = []
    for i in range(len(block)):
        a, size = int(block.offsets[i]), int(block.lengths[i])
        sequence = int(block.sequence[i])
        if size < BATCH_HEADER.size:
            raise LogError(f"{path}: {channel.topic} message {sequence}: payload size mismatch")
        n, m = BATCH_HEADER.unpack_from(block.buf, a)
        if size != BATCH_HEADER.size + 8 * n * (1 + m):
            raise LogError(
                f"{path}: {channel.topic} message {sequence}: payload size mismatch, "
                f"{size} bytes for {n} samples x {m} fields"
            )
        parts.append(np.frombuffer(block.buf, "<i8", count=n, offset=a + BATCH_HEADER.size))
    return np.concatenate(parts).astype(np.int64) if parts else np.empty(0, np.int64)


def json_problem(path: str, channel: Channel, data: bytes, sequence: int) -> list[str]:
    """A one-line problem if a JSON message is not one JSON object, as the readers need."""
    try:
        if isinstance(json.loads(data), dict):
            return []
    except (ValueError, RecursionError):
        pass
    return [
        f"{path}: {channel.topic} message {sequence} is not a JSON object (the readers "
        "need one object per sample)"
    ]


def _refusal(path: str, channel: Channel, schema: Schema | None) -> str:
    """Why a channel is not decoded, with what to do on the command line."""
    where = f"{path}: channel {channel.topic}"
    encoding = channel.message_encoding
    if schema is None:
        what = (
            f"no schema (its schema id {channel.schema_id} is not in the file)"
            if channel.schema_id
            else "no schema"
        )
    else:
        what = f"schema encoding {schema.encoding!r}"
    needs = DECODED.get(encoding)
    if needs is not None and needs != "jsonschema":
        problem = f"railsim needs its {needs!r} schema to decode it"
    else:
        known = ", ".join(f"{m!r} ({s})" for m, s in DECODED.items())
        problem = f"which railsim does not decode (it decodes {known})"
    return (
        f"{where} has message encoding {encoding!r} ({what}), {problem}; leave it out of "
        "`railsim export` (give --topic for the others) or map the signal to a channel railsim "
        "decodes (`railsim replay --map KEY=TOPIC.FIELD`)"
    )


def decoder_for(path: str, channel: Channel, schema: Schema | None) -> Decoder:
    """The decoder of a channel, from its message and schema encodings (module notes).

    Raises
    ------
    LogError : an encoding railsim does not decode, a missing schema, or a schema it cannot
        read; one line naming the channel, its encodings and what to do on the command line.
    """
    encoding = channel.message_encoding
    where = f"{path}: channel {channel.topic}"
    if encoding == MESSAGE_ENCODING:
        return ColumnsDecoder(path, channel, schema)
    if encoding == "json" and (schema is None or schema.encoding in ("jsonschema", "")):
        return OneSampleDecoder(JsonDecoder(path, channel), where)
    if encoding == "cdr" and schema is not None and schema.encoding == "ros2msg":
        from railsim.recording.ros2 import Ros2Decoder

        return OneSampleDecoder(Ros2Decoder(where, channel, schema), where)
    if encoding == "protobuf" and schema is not None and schema.encoding == "protobuf":
        from railsim.recording.protobuf import ProtobufDecoder

        return OneSampleDecoder(ProtobufDecoder(where, channel, schema), where)
    if encoding == "ros1" and schema is not None and schema.encoding == "ros1msg":
        from railsim.recording.ros1 import Ros1Decoder

        return OneSampleDecoder(Ros1Decoder(where, channel, schema), where)
    raise LogError(_refusal(path, channel, schema))
