"""Protobuf messages (message and schema encoding ``protobuf``) into sample columns.

The message class comes from the channel's ``FileDescriptorSet`` through
``mcap-protobuf-support``; each message is parsed by protobuf's own (compiled) parser into one
reused instance, and the wanted fields are read with one ``operator.attrgetter``. Field paths
are the field names joined with dots (``angular_velocity.z``, ``timestamp.seconds``): every
numeric scalar field (not booleans, enums, strings, bytes or repeated fields). A proto3 field
that a message leaves out reads as its default, 0, as protobuf defines it.
"""

from __future__ import annotations

import operator
from collections.abc import Collection

import numpy as np
from mcap.records import Channel, Schema

from railsim.recording.blocks import MessageBlock
from railsim.recording.errors import LogError
from railsim.recording.ros2 import find_stamp


def _numeric_fields(descriptor) -> tuple[str, ...]:
    from google.protobuf.descriptor import FieldDescriptor as F

    numeric = {
        F.TYPE_DOUBLE,
        F.TYPE_FLOAT,
        F.TYPE_INT64,
        F.TYPE_UINT64,
        F.TYPE_INT32,
        F.TYPE_FIXED64,
        F.TYPE_FIXED32,
        F.TYPE_UINT32,
        F.TYPE_SFIXED32,
        F.TYPE_SFIXED64,
        F.TYPE_SINT32,
        F.TYPE_SINT64,
    }
    out: list[str] = []

    def visit(d, prefix: str, seen: tuple) -> None:
        for f in d.fields:
            if f.is_repeated:
                continue
            if f.type in numeric:
                out.append(prefix + f.name)
            elif f.type == F.TYPE_MESSAGE and f.message_type.full_name not in seen:
                visit(f.message_type, f"{prefix}{f.name}.", (*seen, f.message_type.full_name))

    visit(descriptor, "", (descriptor.full_name,))
    return tuple(out)


class ProtobufDecoder:
    """Decode the protobuf messages of one channel into columns (module notes).

    Raises
    ------
    LogError : the schema is not a readable ``FileDescriptorSet`` holding the schema's type
        (the message says "<topic> has message encoding 'protobuf'").
    """

    def __init__(self, where: str, channel: Channel, schema: Schema) -> None:
        from mcap_protobuf.decoder import DecoderFactory

        self._where = where
        self.topic = channel.topic
        self.type_name = schema.name
        try:
            decode = DecoderFactory().decoder_for("protobuf", schema)
            self._message = decode(b"")
        except Exception as exc:  # noqa: BLE001 - whatever a damaged descriptor makes it raise
            raise LogError(
                f"{where} has message encoding 'protobuf' (schema {schema.name!r}), but its "
                f"schema is not a readable FileDescriptorSet ({type(exc).__name__}: "
                f"{str(exc).splitlines()[0] if str(exc) else 'no detail'})"
            ) from None
        self.fields = _numeric_fields(self._message.DESCRIPTOR)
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
            message = self._message
            data = block.buf.tobytes()
            ends = (block.offsets + block.lengths).tolist()
            for i, (a, b) in enumerate(zip(block.offsets.tolist(), ends, strict=True)):
                try:
                    message.ParseFromString(data[a:b])
                except Exception:  # noqa: BLE001 - protobuf's DecodeError and friends
                    raise LogError(
                        f"{self._where}: message {int(block.sequence[i])} is not a valid "
                        f"{self.type_name}"
                    ) from None
                values[i] = get(message) if not one else (get(message),)
        columns = {p: values[:, k].copy() for k, p in enumerate(paths)}
        if not stamp:
            return columns, None
        # seconds and nanoseconds are integers well below 2**53, so exact in float64
        sec, nsec = values[:, -2].astype(np.int64), values[:, -1].astype(np.int64)
        return columns, sec * 1_000_000_000 + nsec
