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

from railsim import jit
from railsim.recording.records import (
    RECORD_HEAD_SIZE,
    Damage,
    decode_record,
    decompress,
    opcode_name,
)

jit.numba_imported()

MESSAGE_HEAD_SIZE = 2 + 4 + 8 + 8
"""A message record's body before its payload: channel id, sequence, log and publish time."""
# the opcodes the walk tells apart, as plain ints for the compiled code
_MESSAGE, _SCHEMA, _CHANNEL = int(Opcode.MESSAGE), int(Opcode.SCHEMA), int(Opcode.CHANNEL)
_CUT_HEAD, _RUNS_PAST, _SHORT_MESSAGE = 1, 2, 3


@numba.njit(cache=True)
def _uint(data: np.ndarray, at: int, width: int) -> np.uint64:
    """The little-endian unsigned integer of ``width`` bytes at ``at``."""
    value = np.uint64(0)
    for b in range(width):
        value |= np.uint64(data[at + b]) << np.uint64(8 * b)
    return value


@numba.njit(cache=True)
def _count(data: np.ndarray):
    """(records, messages, others, status, position) of the records of ``data``: status 0, or
    a problem code and the offending record's position (the counts then stop there). Others
    are the schema and channel records."""
    size = data.size
    pos = 0
    records = 0
    messages = 0
    others = 0
    while pos < size:
        if pos + RECORD_HEAD_SIZE > size:
            return records, messages, others, _CUT_HEAD, pos
        length = _uint(data, pos + 1, 8)
        if length > np.uint64(size - pos - RECORD_HEAD_SIZE):
            return records, messages, others, _RUNS_PAST, pos
        opcode = data[pos]
        if opcode == _MESSAGE:
            if length < np.uint64(MESSAGE_HEAD_SIZE):
                return records, messages, others, _SHORT_MESSAGE, pos
            messages += 1
        elif opcode == _SCHEMA or opcode == _CHANNEL:
            others += 1
        records += 1
        pos += RECORD_HEAD_SIZE + np.int64(length)
    return records, messages, others, 0, pos


@numba.njit(cache=True)
def _walk(data: np.ndarray, heads: np.ndarray, other: np.ndarray) -> None:
    """The records of ``data`` (checked by :func:`_count`): per message a row of ``heads``
    (channel id, sequence, log time, publish time, payload offset, payload length), per
    schema or channel record a row of ``other`` (opcode, body offset, body length)."""
    size = data.size
    pos = 0
    m = 0
    o = 0
    while pos < size:
        length = np.int64(_uint(data, pos + 1, 8))
        opcode = data[pos]
        body = pos + RECORD_HEAD_SIZE
        if opcode == _MESSAGE:
            heads[m, 0] = np.int64(_uint(data, body, 2))
            heads[m, 1] = np.int64(_uint(data, body + 2, 4))
            heads[m, 2] = np.int64(_uint(data, body + 6, 8))
            heads[m, 3] = np.int64(_uint(data, body + 14, 8))
            heads[m, 4] = body + MESSAGE_HEAD_SIZE
            heads[m, 5] = length - MESSAGE_HEAD_SIZE
            m += 1
        elif opcode == _SCHEMA or opcode == _CHANNEL:
            other[o, 0] = opcode
            other[o, 1] = body
            other[o, 2] = length
            o += 1
        pos = body + length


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
        present, first = np.unique(ids, return_index=True)
        for cid in present[np.argsort(first)].tolist():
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
    _, count, others, status, pos = _count(buf)
    size = buf.size
    if status == _CUT_HEAD:
        raise Damage(offset, f"chunk: record header cut at byte {pos} of {size}")
    if status == _RUNS_PAST:
        opcode = int(buf[pos])
        length = int.from_bytes(data[pos + 1 : pos + RECORD_HEAD_SIZE], "little")
        raise Damage(
            offset,
            f"chunk: {opcode_name(opcode)} record of {length} bytes at byte {pos} "
            f"runs past the chunk's {size} bytes",
        )
    if status == _SHORT_MESSAGE:
        raise Damage(offset, "malformed message record")
    heads = np.empty((count, 6), np.int64)
    other = np.empty((others, 3), np.int64)
    _walk(buf, heads, other)
    columns = heads.T.copy()  # one contiguous row per column
    return ChunkTable(
        buf=buf,
        channel_id=columns[0],
        offsets=columns[4],
        lengths=columns[5],
        log_time=columns[2],
        publish_time=columns[3],
        sequence=columns[1],
        others=[decode_record(int(op), data[a : a + n], offset) for op, a, n in other.tolist()],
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
