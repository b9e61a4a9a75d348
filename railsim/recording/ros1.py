"""ROS 1 messages (message encoding ``ros1``, schema encoding ``ros1msg``) into sample columns.

The message class comes from the channel's concatenated ``.msg`` definitions through
``mcap-ros1-support`` (its vendored ``genpy``), each message is deserialised into a new
instance, and the wanted fields are read with one ``operator.attrgetter``. Field paths are the
field names joined with dots (``angular_velocity.z``, ``header.stamp.secs``): every numeric
scalar field, ``time`` and ``duration`` as their ``secs`` and ``nsecs`` (not booleans, strings
or anything inside an array), as for ROS 2. This is the official decoder message by message:
ROS 1 logs are rarer than ROS 2 ones, and serialise without alignment, so the ROS 2 layouts do
not apply as they are.
"""

from __future__ import annotations

import operator
import re
from collections.abc import Collection

import numpy as np
from mcap.records import Channel, Schema

from railsim.recording.blocks import MessageBlock
from railsim.recording.errors import LogError
from railsim.recording.ros2 import find_stamp

#: ROS 1 numeric primitives (``bool`` is left out, as everywhere).
NUMERIC = {
    "byte", "char", "int8", "uint8", "int16", "uint16", "int32", "uint32", "int64", "uint64",
    "float32", "float64",
}  # fmt: skip
TIMES = {"time", "duration"}


def _numeric_fields(message) -> tuple[str, ...]:
    out: list[str] = []

    def visit(value, prefix: str, depth: int) -> None:
        if depth > 32:
            return
        for name, kind in zip(value.__slots__, value._slot_types, strict=True):
            if re.search(r"\[\d*\]$", kind):
                continue
            if kind in NUMERIC:
                out.append(prefix + name)
            elif kind in TIMES:
                out.extend((f"{prefix}{name}.secs", f"{prefix}{name}.nsecs"))
            elif kind not in ("bool", "string"):
                visit(getattr(value, name), f"{prefix}{name}.", depth + 1)

    visit(message, "", 0)
    return tuple(out)


class Ros1Decoder:
    """Decode the ROS 1 messages of one channel into columns (module notes).

    Raises
    ------
    LogError : the schema is not a ``ros1msg`` definition the official decoder reads.
    """

    def __init__(self, where: str, channel: Channel, schema: Schema) -> None:
        from mcap_ros1.decoder import DecoderFactory, dynamic  # the genpy its decoder uses

        self._where = where
        self.topic = channel.topic
        self.type_name = schema.name
        try:
            self._decode = DecoderFactory().decoder_for("ros1", schema)
            kind = dynamic.generate_dynamic(schema.name, schema.data.decode())[schema.name]
            self.fields = _numeric_fields(kind())
        except Exception as exc:  # noqa: BLE001 - whatever genpy raises on a bad definition
            raise LogError(
                f"{where} has message encoding 'ros1' (schema {schema.name!r}), but its schema "
                f"is not a readable ros1msg definition ({type(exc).__name__}: "
                f"{str(exc).splitlines()[0] if str(exc) else 'no detail'})"
            ) from None
        self.stamp = find_stamp(self.fields)

    def decode(
        self, block: MessageBlock, wanted: Collection[str] | None, stamp: bool
    ) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
        """As :meth:`railsim.recording.ros2.Ros2Decoder.decode`."""
        stamp = stamp and self.stamp is not None
        paths = [p for p in (self.fields if wanted is None else wanted) if p in self.fields]
        everything = [*paths, *(self.stamp if stamp else ())]
        n = len(block)
        values = np.empty((n, len(everything)))
        if everything:
            get = operator.attrgetter(*everything)
            one = len(everything) == 1
            data = block.buf.tobytes()
            ends = (block.offsets + block.lengths).tolist()
            for i, (a, b) in enumerate(zip(block.offsets.tolist(), ends, strict=True)):
                try:
                    message = self._decode(data[a:b])
                except Exception:  # noqa: BLE001 - genpy's DeserializationError and friends
                    raise LogError(
                        f"{self._where}: message {int(block.sequence[i])} is not a valid "
                        f"{self.type_name}"
                    ) from None
                values[i] = get(message) if not one else (get(message),)
        columns = {p: values[:, k].copy() for k, p in enumerate(paths)}
        if not stamp:
            return columns, None
        sec, nsec = values[:, -2].astype(np.int64), values[:, -1].astype(np.int64)
        return columns, sec * 1_000_000_000 + nsec
