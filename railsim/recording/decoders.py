"""Message payloads into sample columns: one decoder per channel, chosen by its encoding."""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any

import numpy as np
from mcap.records import Channel, Message, Schema

from railsim.recording.errors import LogError
from railsim.recording.format import (
    BATCH_HEADER,
    COLUMNS_SCHEMA_ENCODING,
    LEGACY_SCHEMA_ENCODINGS,
    MESSAGE_ENCODING,
)


def sample_count(channel: Channel, message: Message) -> int:
    """Samples in a message: the batch header's count, 1 for a one-sample JSON message."""
    if channel.message_encoding != MESSAGE_ENCODING or len(message.data) < BATCH_HEADER.size:
        return 1
    return BATCH_HEADER.unpack_from(message.data)[0]


class ColumnsDecoder:
    """Decode :data:`MESSAGE_ENCODING` payloads into (t_ns, {field: values}) views."""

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

    def __call__(self, message: Message) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        data = message.data
        if len(data) < BATCH_HEADER.size:
            raise LogError(
                f"{self._path}: {self.topic} message {message.sequence}: payload size mismatch, "
                f"{len(data)} bytes is shorter than the {BATCH_HEADER.size}-byte header"
            )
        n, m = BATCH_HEADER.unpack_from(data)
        expected = BATCH_HEADER.size + 8 * n * (1 + m)
        if m != len(self.fields) or len(data) != expected:
            raise LogError(
                f"{self._path}: {self.topic} message {message.sequence}: payload size mismatch, "
                f"{len(data)} bytes for {n} samples x {m} fields (expected {expected} bytes, and "
                f"{len(self.fields)} fields per the schema)"
            )
        t = np.frombuffer(data, dtype="<i8", count=n, offset=BATCH_HEADER.size)
        columns = {
            name: np.frombuffer(
                data, dtype="<f8", count=n, offset=BATCH_HEADER.size + 8 * n * (1 + j)
            )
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


class JsonDecoder:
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


def decoder_for(
    path: str, channel: Channel, schema: Schema | None, hint: str = "; pass topics= to leave it out"
) -> ColumnsDecoder | JsonDecoder:
    if channel.message_encoding == MESSAGE_ENCODING:
        return ColumnsDecoder(path, channel, schema)
    if channel.message_encoding == "json" and (
        schema is None or schema.encoding in ("jsonschema", "")
    ):
        return JsonDecoder(path, channel)
    schema_encoding = "no schema" if schema is None else f"schema encoding {schema.encoding!r}"
    raise LogError(
        f"{path}: channel {channel.topic} has message encoding {channel.message_encoding!r} "
        f"({schema_encoding}), which this reader does not understand (it reads "
        f"{MESSAGE_ENCODING!r} and 'json'){hint}"
    )


def json_problem(path: str, channel: Channel, message: Message) -> list[str]:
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


def sample_times(path: str, channel: Channel, message: Message) -> np.ndarray:
    """The sample times of a message: the batch's time column, or the JSON message's log time."""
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
