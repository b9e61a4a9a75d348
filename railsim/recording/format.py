"""The project's log format: its version, the batched-columns payload and the schemas.

The byte layout, topics, units and crash behaviour are documented in ``docs/log-format.md``;
the topics and fields themselves are :mod:`railsim.topics`.
"""

from __future__ import annotations

import json
import os
import re
import struct
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from railsim.topics import unit_of

SCHEMA_VERSION = 1
"""Version of the log format (topics, fields, units), stored in the metadata record ``railsim``."""

MESSAGE_ENCODING = "railsim.columns.v1"
"""MCAP message encoding of the batched sample channels (byte layout: :func:`encode_columns`)."""

COLUMNS_SCHEMA_ENCODING = MESSAGE_ENCODING
"""MCAP schema encoding of the batched sample channels: the schema data is a JSON document
(:func:`columns_schema`) whose ``x-railsim-fields`` list names the payload's value columns.
It is the project's own, as the payload is: a generic tool that trusts a ``jsonschema``
schema encoding would try to read the binary payload as JSON (``railsim export-foxglove``
writes the copy such tools read)."""
LEGACY_SCHEMA_ENCODINGS = ("jsonschema",)
"""Schema encodings of batched channels written by earlier versions, still read."""
COLUMNS_SCHEMA_NAME = "railsim.Columns"
EVENT_SCHEMA_NAME = "railsim.Event"
PROFILE = "railsim"
FORMAT_METADATA = "railsim"
"""The metadata record the recorder writes first (``schema_version``, ``message_encoding``)."""

DEFAULT_CHUNK_SIZE = 256 * 1024
"""Uncompressed chunk size in bytes: the most a killed run loses (see docs/log-format.md)."""

BATCH_HEADER = struct.Struct("<II")
"""The head of a batch payload: ``uint32 n_samples, uint32 n_fields``."""
TOPIC_PATTERN = re.compile(r"^(/[^/\s]+)+$")
"""What a topic name looks like: ``/group/name`` (one or more non-empty path elements)."""

MEDIA_TYPES = {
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
    parts = [BATCH_HEADER.pack(t.shape[0], len(columns)), t.tobytes()]
    parts.extend(np.ascontiguousarray(c, dtype="<f8").tobytes() for c in columns)
    return b"".join(parts)


def columns_schema(topic: str, fields: Sequence[str]) -> bytes:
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


EVENT_SCHEMA = json.dumps(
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


def jsonable(value: Any) -> Any:
    """Plain JSON values: numpy scalars and arrays converted, NaN and ±inf as None (null)."""
    if isinstance(value, np.ndarray | np.generic):
        value = value.tolist()
    if isinstance(value, float):
        return value if np.isfinite(value) else None
    if isinstance(value, Mapping):
        return {key: jsonable(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(item) for item in value]
    return value


def media_type(name: str) -> str:
    return MEDIA_TYPES.get(os.path.splitext(name)[1].lower(), "application/octet-stream")
