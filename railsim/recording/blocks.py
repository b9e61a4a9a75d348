"""A chunk's messages as arrays: the records walked once, compiled, and grouped by channel.

A field log holds one sample per message (ROS 2, protobuf, JSON): a 300 Hz log of ten topics
has ten million messages an hour, and one Python object per message would cost more than
everything else a replay does. :func:`chunk_table` walks the records of a decompressed chunk in
one compiled loop (every record's length checked against the chunk, as
:func:`~railsim.recording.records.chunk_records` does) and gathers the message heads with
numpy; :class:`MessageBlock` is the messages of one channel of one chunk — their payloads as
offsets into the chunk's bytes, their times as arrays — which the decoders
(:mod:`railsim.recording.decoders`) turn into sample columns at once.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numba
import numpy as np
from mcap.opcode import Opcode
from mcap.records import Chunk, Message

from railsim.recording.records import (
    RECORD_HEAD_SIZE,
    Damage,
    decode_record,
    decompress,
    opcode_name,
)

MESSAGE_HEAD_SIZE = 2 + 4 + 8 + 8
"""A message record's body before its payload: channel id, sequence, log and publish time."""
_CUT_HEAD, _RUNS_PAST, _SHORT_MESSAGE = 1, 2, 3


@numba.njit(cache=True)
def _uint(data: np.ndarray, at: int, width: int) -> np.uint64:
    """The little-endian unsigned integer of ``width`` bytes at ``at``."""
    value = np.uint64(0)
    for b in range(width):
        value |= np.uint64(data[at + b]) << np.uint64(8 * b)
    return value


@numba.njit(cache=True)
def _walk(
    data: np.ndarray,
    opcodes: np.ndarray,
    starts: np.ndarray,
    lengths: np.ndarray,
    heads: np.ndarray,
):
    """Record heads of ``data`` into the arrays (each at least len(data) // 9 + 1 long; for a
    message, ``heads`` gets its channel id, sequence, log and publish time): (records, status,
    position), status 0 or a problem code and the offending record's position."""
    size = data.size
    pos = 0
    k = 0
    while pos < size:
        if pos + 9 > size:
            return k, _CUT_HEAD, pos
        length = _uint(data, pos + 1, 8)
        if length > np.uint64(size - pos - 9):
            return k, _RUNS_PAST, pos
        opcodes[k] = data[pos]
        starts[k] = pos
        lengths[k] = np.int64(length)
        if data[pos] == 5:
            if lengths[k] < 22:  # a message head is 22 bytes
                return k, _SHORT_MESSAGE, pos
            body = pos + 9
            heads[k, 0] = np.int64(_uint(data, body, 2))
            heads[k, 1] = np.int64(_uint(data, body + 2, 4))
            heads[k, 2] = np.int64(_uint(data, body + 6, 8))
            heads[k, 3] = np.int64(_uint(data, body + 14, 8))
        k += 1
        pos += 9 + np.int64(length)
    return k, 0, pos


@numba.njit(cache=True)
def _copy_rows(data: np.ndarray, offsets: np.ndarray, width: int, out: np.ndarray) -> None:
    for i in range(offsets.size):
        a = offsets[i]
        for b in range(width):
            out[i, b] = data[a + b]


def rows(buf: np.ndarray, offsets: np.ndarray, width: int) -> np.ndarray:
    """The ``width`` bytes at each of ``offsets`` as the rows of one (n, width) uint8 array:
    a field at byte ``o`` of every row is then the view ``rows[:, o:o + size]``."""
    out = np.empty((offsets.size, width), np.uint8)
    _copy_rows(buf, offsets, width, out)
    return out


def field(table: np.ndarray, offset: int, dtype: str) -> np.ndarray:
    """The ``dtype`` value at byte ``offset`` of each row of ``table`` (:func:`rows`)."""
    size = np.dtype(dtype).itemsize
    return table[:, offset : offset + size].view(dtype)[:, 0]


@dataclass(frozen=True, eq=False)
class MessageBlock:
    """Messages of one channel, in log-time order, their payloads in one buffer.

    Attributes
    ----------
    channel_id : int
    buf : ndarray of uint8
        The bytes holding the payloads (a decompressed chunk, typically).
    offsets, lengths : ndarray of int64, shape (n,)
        Each payload's first byte in ``buf`` and its length.
    log_time, publish_time : ndarray of int64, shape (n,)
        The messages' MCAP times, integer nanoseconds.
    sequence : ndarray of int64, shape (n,)
    """

    channel_id: int
    buf: np.ndarray
    offsets: np.ndarray
    lengths: np.ndarray
    log_time: np.ndarray
    publish_time: np.ndarray
    sequence: np.ndarray

    def __len__(self) -> int:
        return int(self.offsets.size)

    def payload(self, i: int) -> bytes:
        """The payload of message ``i``."""
        a = int(self.offsets[i])
        return self.buf[a : a + int(self.lengths[i])].tobytes()

    def take(self, keep: np.ndarray) -> MessageBlock:
        """The messages selected by the boolean or index array ``keep``."""
        return MessageBlock(
            self.channel_id,
            self.buf,
            self.offsets[keep],
            self.lengths[keep],
            self.log_time[keep],
            self.publish_time[keep],
            self.sequence[keep],
        )


@dataclass(frozen=True, eq=False)
class ChunkTable:
    """The records of one decompressed chunk: its message heads as arrays, and its schema and
    channel records decoded (writers may put those inside chunks)."""

    buf: np.ndarray
    channel_id: np.ndarray
    offsets: np.ndarray
    lengths: np.ndarray
    log_time: np.ndarray
    publish_time: np.ndarray
    sequence: np.ndarray
    others: list

    def blocks(self, wanted: set[int] | None = None) -> list[MessageBlock]:
        """One :class:`MessageBlock` per channel (of ``wanted``, default all), in order of
        first appearance, each sorted by log time (stable: ties keep file order)."""
        ids = self.channel_id
        out = []
        for cid in dict.fromkeys(ids.tolist()):
            if wanted is not None and cid not in wanted:
                continue
            rows = np.flatnonzero(ids == cid)
            t = self.log_time[rows]
            if t.size > 1 and np.any(t[1:] < t[:-1]):
                rows = rows[np.argsort(t, kind="stable")]
            out.append(
                MessageBlock(
                    int(cid),
                    self.buf,
                    self.offsets[rows],
                    self.lengths[rows],
                    self.log_time[rows],
                    self.publish_time[rows],
                    self.sequence[rows],
                )
            )
        return out


def chunk_table(chunk: Chunk, offset: int) -> ChunkTable:
    """The records of a chunk (decompressed, CRC checked); raises ``Damage``.

    The same checks as :func:`~railsim.recording.records.chunk_records`: every record inside
    the chunk lies within it, and a message record holds at least its head. Records other than
    messages, schemas and channels are skipped, as the MCAP specification asks.
    """
    data = decompress(chunk, offset)
    buf = np.frombuffer(data, dtype=np.uint8)
    room = buf.size // RECORD_HEAD_SIZE + 1
    opcodes = np.empty(room, np.uint8)
    starts = np.empty(room, np.int64)
    lengths = np.empty(room, np.int64)
    heads = np.empty((room, 4), np.int64)
    k, status, pos = _walk(buf, opcodes, starts, lengths, heads)
    size = buf.size
    if status == _CUT_HEAD:
        raise Damage(offset, f"chunk: record header cut at byte {pos} of {size}")
    if status == _RUNS_PAST:
        opcode = int(buf[pos])
        length = int.from_bytes(data[pos + 1 : pos + 9], "little")
        raise Damage(
            offset,
            f"chunk: {opcode_name(opcode)} record of {length} bytes at byte {pos} "
            f"runs past the chunk's {size} bytes",
        )
    if status == _SHORT_MESSAGE:
        raise Damage(offset, "malformed message record")
    opcodes, starts, lengths = opcodes[:k], starts[:k], lengths[:k]
    inner = np.flatnonzero((opcodes == Opcode.SCHEMA) | (opcodes == Opcode.CHANNEL))
    others = [
        decode_record(int(opcodes[j]), data[a : a + int(lengths[j])], offset)
        for j, a in zip(inner.tolist(), (starts[inner] + RECORD_HEAD_SIZE).tolist(), strict=True)
    ]
    messages = opcodes == Opcode.MESSAGE
    heads = heads[:k][messages]
    return ChunkTable(
        buf=buf,
        channel_id=heads[:, 0].copy(),
        offsets=starts[messages] + RECORD_HEAD_SIZE + MESSAGE_HEAD_SIZE,
        lengths=lengths[messages] - MESSAGE_HEAD_SIZE,
        log_time=heads[:, 2].copy(),
        publish_time=heads[:, 3].copy(),
        sequence=heads[:, 1].copy(),
        others=others,
    )


def block_of(channel_id: int, messages: Sequence[Message]) -> MessageBlock:
    """Messages of one channel (records read one by one: a file without chunks, or salvaged
    from a truncated one) as a :class:`MessageBlock`, in the given order."""
    payloads = [bytes(m.data) for m in messages]
    lengths = np.array([len(p) for p in payloads], dtype=np.int64)
    offsets = np.concatenate(([0], np.cumsum(lengths)[:-1])).astype(np.int64)
    return MessageBlock(
        channel_id,
        np.frombuffer(b"".join(payloads), dtype=np.uint8),
        offsets[: lengths.size],
        lengths,
        np.array([m.log_time for m in messages], dtype=np.int64),
        np.array([m.publish_time for m in messages], dtype=np.int64),
        np.array([m.sequence for m in messages], dtype=np.int64),
    )
