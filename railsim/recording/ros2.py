"""ROS 2 messages (message encoding ``cdr``, schema encoding ``ros2msg``) into sample columns.

Why not only the official decoder: ``mcap-ros2-support`` decodes one message at a time in
Python (tens of µs for a ``sensor_msgs/msg/Imu``), and a one-hour 300 Hz log of ten topics
holds ten million messages. In CDR every primitive is aligned to its own size, counted from the
end of the 4-byte encapsulation header, so a message type without strings or sequences has the
same byte layout in every message, and one with them (the header's ``frame_id``) has the same
layout in every message whose length prefixes are the same. The decoder therefore walks the
schema over one message to find the byte offset of each numeric field (a :class:`Layout`),
checks it against the official decoder on that message, and reads each field of all the
messages of a chunk that share the layout — the same payload length, encapsulation and length
prefixes, compared with numpy — as one gather. A message with another layout gets its own; the
official decoder decodes what the walker does not handle (another encapsulation, ``wstring``)
and, if a layout ever disagreed with it, the whole channel.

Field paths are the message's field names joined with dots (``angular_velocity.z``,
``header.stamp.sec``): every numeric field (integers and floats; not booleans, strings or
anything inside an array or a sequence), as for JSON channels.
"""

from __future__ import annotations

import re
import struct
import warnings
from collections.abc import Collection
from dataclasses import dataclass
from typing import Any

import numpy as np
from mcap.records import Channel, Schema

from railsim.recording.blocks import MessageBlock, field, rows
from railsim.recording.errors import LogDecodeWarning, LogError

#: ROS 2 primitive types: numpy type code and size in bytes (``char`` is read as int8, as the
#: official decoder reads it).
PRIMITIVES = {
    "bool": ("u1", 1),
    "byte": ("u1", 1),
    "char": ("i1", 1),
    "int8": ("i1", 1),
    "uint8": ("u1", 1),
    "int16": ("i2", 2),
    "uint16": ("u2", 2),
    "int32": ("i4", 4),
    "uint32": ("u4", 4),
    "int64": ("i8", 8),
    "uint64": ("u8", 8),
    "float32": ("f4", 4),
    "float64": ("f8", 8),
}
#: The ROS 2 time types, when the schema text does not define them.
BUILTIN_TYPES = {
    "builtin_interfaces/Time": (("sec", "int32"), ("nanosec", "uint32")),
    "builtin_interfaces/Duration": (("sec", "int32"), ("nanosec", "uint32")),
}
CDR_HEAD_SIZE = 4
_TYPE = re.compile(r"^([A-Za-z][\w/]*)(<=\d+)?(?:\[(<=)?(\d*)\])?$")


class Unsupported(Exception):
    """What the layout walker does not handle (the official decoder is asked instead)."""


@dataclass(frozen=True)
class Field:
    """One field of a message definition: ``array`` None (a scalar), -1 (a sequence) or N."""

    name: str
    base: str
    array: int | None


def _normal(name: str) -> str:
    """``sensor_msgs/msg/Imu`` -> ``sensor_msgs/Imu``."""
    parts = name.split("/")
    return f"{parts[0]}/{parts[-1]}" if len(parts) > 1 else name


def parse_definitions(name: str, text: str) -> tuple[str, dict[str, tuple[Field, ...]]]:
    """The root type and every type of a concatenated ``ros2msg`` schema text.

    Returns ``(root, types)``, ``types`` mapping ``pkg/Name`` to its fields in order (constants
    left out). Raises ``ValueError`` naming the line it cannot read.
    """
    root = _normal(name)
    raw: dict[str, list[tuple[str, str]]] = {}
    current = root
    for k, section in enumerate(re.split(r"^={3,}\s*$", text, flags=re.MULTILINE)):
        lines = [line.split("#", 1)[0].strip() for line in section.splitlines()]
        lines = [line for line in lines if line]
        if k > 0:
            if not lines or not lines[0].startswith("MSG:"):
                raise ValueError("a definition after a '===' line does not start with 'MSG:'")
            current = _normal(lines[0][4:].strip())
            lines = lines[1:]
        entries = []
        for line in lines:
            parts = line.split(None, 1)
            if len(parts) < 2:
                raise ValueError(f"cannot read the line {line!r} of {current}")
            if re.match(r"^\w+\s*=", parts[1]):  # a constant
                continue
            entries.append((parts[0], parts[1].split()[0]))
        raw[current] = entries
    types: dict[str, tuple[Field, ...]] = {
        key: tuple(Field(n, base, None) for n, base in fields)
        for key, fields in BUILTIN_TYPES.items()
    }
    for key, entries in raw.items():
        package = key.split("/")[0]
        fields = []
        for type_text, field_name in entries:
            match = _TYPE.match(type_text)
            if match is None:
                raise ValueError(f"cannot read the type {type_text!r} of {key}.{field_name}")
            base, _, bounded, size = match.groups()
            if base not in PRIMITIVES and base not in ("string", "wstring"):
                base = _normal(base) if "/" in base else f"{package}/{base}"
                if base not in raw and base not in types and base.endswith("/Header"):
                    base = "std_msgs/Header"
            if "[" not in type_text:
                array = None
            elif bounded or not size:
                array = -1
            else:
                array = int(size)
            fields.append(Field(field_name, base, array))
        types[key] = tuple(fields)
    for key, fields in types.items():
        for f in fields:
            if (
                f.base not in PRIMITIVES
                and f.base not in ("string", "wstring")
                and (f.base not in types)
            ):
                raise ValueError(f"{key}.{f.name} has the type {f.base}, not defined in the schema")
    if root not in types:
        raise ValueError(f"the schema defines no {root}")
    return root, types


def numeric_fields(root: str, types: dict[str, tuple[Field, ...]]) -> tuple[str, ...]:
    """The dotted paths of the numeric scalar fields (not inside arrays), in message order."""
    out: list[str] = []

    def visit(type_name: str, prefix: str, depth: int) -> None:
        if depth > 32:
            raise ValueError(f"{root}: message types nested more than 32 deep")
        for f in types[type_name]:
            if f.array is not None:
                continue
            path = f"{prefix}{f.name}"
            if f.base in PRIMITIVES:
                if f.base != "bool":
                    out.append(path)
            elif f.base not in ("string", "wstring"):
                visit(f.base, path + ".", depth + 1)

    visit(root, "", 0)
    return tuple(out)


@dataclass(frozen=True)
class Layout:
    """Where the numeric fields of one message are: valid for every payload of ``size`` bytes
    that starts with ``head`` and holds the same uint32 at each ``prefixes`` offset."""

    size: int
    head: bytes
    prefixes: tuple[tuple[int, int], ...]
    leaves: dict[str, tuple[int, str]]  # path -> (offset, numpy dtype with byte order)


def walk(root: str, types: dict[str, tuple[Field, ...]], data: bytes) -> Layout:
    """The :class:`Layout` of the CDR message ``data`` of type ``root``.

    Raises :class:`Unsupported` for what the walker does not read (an encapsulation other
    than plain CDR, ``wstring``) and for a payload that ends inside a field.
    """
    size = len(data)
    if size < CDR_HEAD_SIZE:
        raise Unsupported(f"{size} bytes is shorter than the CDR header")
    if data[0] != 0 or data[1] not in (0, 1):
        raise Unsupported(f"encapsulation 0x{data[0]:02x}{data[1]:02x} is not plain CDR")
    order = "<" if data[1] == 1 else ">"
    u32 = struct.Struct(order + "I")
    pos = CDR_HEAD_SIZE
    leaves: dict[str, tuple[int, str]] = {}
    prefixes: list[tuple[int, int]] = []

    def align(n: int) -> None:
        nonlocal pos
        pad = (pos - CDR_HEAD_SIZE) % n
        if pad:
            pos += n - pad

    def advance(n: int) -> None:
        nonlocal pos
        if pos + n > size:
            raise Unsupported(f"the payload ends at byte {size}, inside a field")
        pos += n

    def count() -> int:
        align(4)
        start = pos
        advance(4)
        (value,) = u32.unpack_from(data, start)
        prefixes.append((start, value))
        return value

    def one(base: str, path: str | None) -> None:
        if base in PRIMITIVES:
            code, width = PRIMITIVES[base]
            if width > 1:
                align(width)
            if path is not None and base != "bool":
                leaves[path] = (pos, (order if width > 1 else "|") + code)
            advance(width)
        elif base == "string":
            advance(count())
        elif base == "wstring":
            raise Unsupported("wstring fields")
        else:
            fields = types[base]
            if not fields:  # an empty message holds one uint8 (the ROS 2 IDL mapping)
                one("uint8", None)
            for f in fields:
                member(f, None if path is None else f"{path}.{f.name}" if path else f.name)

    def member(f: Field, path: str | None) -> None:
        if f.array is None:
            one(f.base, path)
            return
        n = f.array if f.array >= 0 else count()
        if f.base in PRIMITIVES and n:
            width = PRIMITIVES[f.base][1]
            if width > 1:
                align(width)
            advance(n * width)
        else:
            for _ in range(n):
                one(f.base, None)

    one(root, "")
    return Layout(size, bytes(data[:CDR_HEAD_SIZE]), tuple(prefixes), leaves)


def _flat(value: Any, path: str) -> Any:
    for name in path.split("."):
        value = getattr(value, name)
    return value


STAMP_PATHS = ("header.stamp", "timestamp", "stamp")
SECONDS = ("sec", "secs", "seconds")
NANOSECONDS = ("nanosec", "nsec", "nsecs", "nanos")


def find_stamp(fields: Collection[str]) -> tuple[str, str] | None:
    """The (seconds, nanoseconds) field paths of the message's own time stamp: the first of
    ``header.stamp``, ``timestamp``, ``stamp`` that has both, or None."""
    for base in STAMP_PATHS:
        sec = next((f"{base}.{s}" for s in SECONDS if f"{base}.{s}" in fields), None)
        nsec = next((f"{base}.{s}" for s in NANOSECONDS if f"{base}.{s}" in fields), None)
        if sec and nsec:
            return sec, nsec
    return None


class Ros2Decoder:
    """Decode the CDR messages of one channel into columns (module notes).

    Parameters
    ----------
    where : ``"<file>: channel <topic>"``, for the messages.
    channel, schema : the channel and its ``ros2msg`` schema.

    Raises
    ------
    LogError : the schema can be read by neither this module nor the official decoder.
    """

    def __init__(self, where: str, channel: Channel, schema: Schema) -> None:
        from mcap_ros2.decoder import DecoderFactory

        self._where = where
        self.topic = channel.topic
        self.type_name = schema.name
        try:
            text = schema.data.decode()
        except UnicodeDecodeError:
            raise LogError(f"{where}: ros2msg schema {schema.name!r} is not UTF-8 text") from None
        try:
            self._root, self._types = parse_definitions(schema.name, text)
            self.fields = numeric_fields(self._root, self._types)
        except ValueError as exc:
            raise LogError(
                f"{where}: cannot read its ros2msg schema {schema.name!r}: {exc}"
            ) from None
        self._fast = True
        try:
            self._official = DecoderFactory().decoder_for("cdr", schema)
        except Exception:  # noqa: BLE001 - the walker reads it; the oracle is then not there
            self._official = None
        self.stamp = find_stamp(self.fields)
        self._layouts: dict[tuple, Layout] = {}

    def decode(
        self, block: MessageBlock, wanted: Collection[str] | None, stamp: bool
    ) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
        """The ``wanted`` columns (None: every numeric field) of the block's messages, and
        their own time stamps in integer ns when ``stamp`` (None if not asked for, or if the
        message type has none).

        Raises
        ------
        LogError : a message that neither the layout walker nor the official decoder reads.
        """
        n = len(block)
        paths = list(self.fields if wanted is None else wanted)
        stamp = stamp and self.stamp is not None
        columns = {p: np.full(n, np.nan) for p in paths}
        if not paths and not stamp:
            return columns, None
        sec = np.zeros(n, np.int64)
        nsec = np.zeros(n, np.int64)
        pending = np.arange(n)
        while pending.size:
            first = int(pending[0])
            layout = self._layout(block, first) if self._fast else None
            if layout is None:
                self._official_into(block, first, paths, columns, sec, nsec, stamp)
                pending = pending[1:]
                continue
            members, table = self._sharing(block, pending, layout)
            for p in paths:
                if p in layout.leaves:
                    columns[p][members] = field(table, *layout.leaves[p])
            if stamp:
                for out, path in zip((sec, nsec), self.stamp, strict=True):
                    out[members] = field(table, *layout.leaves[path])
            keep = np.ones(pending.size, bool)
            keep[np.searchsorted(pending, members)] = False
            pending = pending[keep]
        return columns, (sec * 1_000_000_000 + nsec) if stamp else None

    def _layout(self, block: MessageBlock, i: int) -> Layout | None:
        """The layout of message ``i``, checked against the official decoder when new; None
        when the walker does not read it (the official decoder then decodes it)."""
        data = block.payload(i)
        try:
            layout = walk(self._root, self._types, data)
        except Unsupported:
            return None
        key = (layout.size, layout.head, layout.prefixes)
        known = self._layouts.get(key)
        if known is not None:
            return known
        if self._official is not None and not self._agrees(layout, data):
            self._fast = False
            warnings.warn(
                f"{self._where}: the fast CDR reader and the official decoder disagree on "
                f"{self.type_name}; decoding the channel with the official decoder (slower)",
                LogDecodeWarning,
                stacklevel=2,
            )
            return None
        self._layouts[key] = layout
        return layout

    def _agrees(self, layout: Layout, data: bytes) -> bool:
        try:
            message = self._official(data)
            for path, (offset, dtype) in layout.leaves.items():
                mine = np.frombuffer(data, dtype=dtype, count=1, offset=offset)[0]
                theirs = _flat(message, path)
                if np.float64(mine).tobytes() != np.float64(theirs).tobytes():
                    return False
        except Exception:  # noqa: BLE001 - the oracle failing where the walker did not
            return False
        return True

    @staticmethod
    def _sharing(
        block: MessageBlock, pending: np.ndarray, layout: Layout
    ) -> tuple[np.ndarray, np.ndarray]:
        """The pending messages (sorted indexes) that share ``layout``, and their payloads as
        the rows of one array (:func:`~railsim.recording.blocks.rows`)."""
        members = pending[block.lengths[pending] == layout.size]
        table = rows(block.buf, block.offsets[members], layout.size)
        ok = np.all(table[:, :CDR_HEAD_SIZE] == np.frombuffer(layout.head, np.uint8), axis=1)
        order = "<" if layout.head[1] == 1 else ">"
        for offset, value in layout.prefixes:
            ok &= field(table, offset, order + "u4") == value
        if ok.all():
            return members, table
        return members[ok], table[ok]

    def _official_into(self, block, i, paths, columns, sec, nsec, stamp) -> None:
        """Message ``i`` through the official decoder."""
        if self._official is None:
            raise LogError(
                f"{self._where}: message {int(block.sequence[i])}: its encoding is not plain CDR "
                "and the official decoder cannot read the schema"
            )
        try:
            message = self._official(block.payload(i))
        except Exception as exc:  # noqa: BLE001 - whatever a damaged payload makes it raise
            raise LogError(
                f"{self._where}: message {int(block.sequence[i])} is not a valid "
                f"{self.type_name} ({type(exc).__name__}: {exc})"
            ) from None
        for p in paths:
            try:
                value = _flat(message, p)
            except AttributeError:
                continue
            if isinstance(value, int | float) and not isinstance(value, bool):
                columns[p][i] = value
        if stamp:
            sec[i], nsec[i] = (int(_flat(message, p)) for p in self.stamp)
