"""The checked record layer: MCAP records read from a memory-mapped file, every length, offset
and CRC checked, a truncated file read up to its last complete record.

Why this module parses records itself rather than using ``mcap.reader``: the readers must
(1) salvage every complete chunk of a file whose writer was killed (no summary, no footer, a
record cut in the middle) and say exactly where it ends; (2) check every CRC the file carries
— chunks, attachments, the data section, the summary — and name the byte offset of damage in
one line, rather than raise whatever a corrupt length makes the parser trip over (a
``MemoryError`` for a length of 2^60, an ``IndexError``, a silent wrong read); (3) never read
past the file or allocate more than a record's stated size, whatever the bytes say. ``mcap``'s
seeking reader trusts the summary and skips CRCs of the records it does not decompress, and its
streaming reader raises on the first cut record. The record *bodies* are still decoded by
``mcap.records`` (``Header.read``, ``Chunk.read``, …), so the wire format is mcap's own.
"""

from __future__ import annotations

import mmap
import os
import struct
import zlib
from collections.abc import Callable, Iterator
from typing import Any

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.summary import Summary

from railsim.recording.errors import LogError
from railsim.recording.format import PROFILE

MAGIC = b"\x89MCAP0\r\n"
"""The MCAP magic at the start and the end of a file."""
RECORD_HEAD = struct.Struct("<BQ")
"""The head of every record: ``uint8 opcode, uint64 body length``."""
RECORD_HEAD_SIZE = RECORD_HEAD.size
"""Bytes of a record's head (9), before its body."""
CHUNK_OPCODE = bytes([Opcode.CHUNK])
"""The first byte of a chunk record, searched for to resume after damage."""
FOOTER_BODY_SIZE = 8 + 8 + 4
"""The footer's body: ``summary_start``, ``summary_offset_start``, ``summary_crc``."""
FOOTER_CRC_OFFSET = 8 + 8
"""Where ``summary_crc`` starts in the footer's body (the CRC covers everything before it)."""
FOOTER_RECORD_SIZE = RECORD_HEAD_SIZE + FOOTER_BODY_SIZE
CHUNK_MIN_BYTES = 8 + 8 + 8 + 4 + 4 + 8
"""A chunk body with empty compression and records: start and end time, uncompressed size and
CRC, the compression string's length, the records' length."""
MAX_RECORD_BYTES = 4 * 2**30
"""mcap's default record size limit; a longer record is damage."""
ZSTD_MAX_RATIO = 32 * 1024
"""A zstd block holds at most 128 KiB in at least 4 bytes: the largest honest expansion."""


class _ExactReader:
    """Bytes whose short reads raise ``EndOfFile``: a record is decoded whole or not at all."""

    def __init__(self, data: bytes) -> None:
        self._data = data
        self.offset = 0

    def read(self, n: int) -> bytes:
        end = self.offset + n
        if n < 0 or end > len(self._data):
            raise EndOfFile()
        data = self._data[self.offset : end]
        self.offset = end
        return data


class Damage(Exception):
    """A damaged record (internal): ``offset`` of the record in the file, ``reason`` one line."""

    def __init__(self, offset: int, reason: str) -> None:
        super().__init__(reason)
        self.offset = offset
        self.reason = reason


def damage_error(path: str, exc: Damage) -> LogError:
    return LogError(
        f"{path}: damaged at byte {exc.offset}: {exc.reason}; "
        "`railsim recover` copies the intact chunks to a new file"
    )


def opcode_name(opcode: int) -> str:
    try:
        return Opcode(opcode).name.lower().replace("_", " ")
    except ValueError:
        return f"unknown (opcode 0x{opcode:02x})"


_RECORD_READERS: dict[int, Callable[[ReadDataStream], Any]] = {
    Opcode.HEADER: Header.read,
    Opcode.FOOTER: Footer.read,
    Opcode.SCHEMA: Schema.read,
    Opcode.CHANNEL: Channel.read,
    Opcode.CHUNK: Chunk.read,
    Opcode.MESSAGE_INDEX: MessageIndex.read,  # known; its entries are not decoded
    Opcode.CHUNK_INDEX: ChunkIndex.read,
    Opcode.ATTACHMENT: Attachment.read,
    Opcode.ATTACHMENT_INDEX: AttachmentIndex.read,
    Opcode.STATISTICS: Statistics.read,
    Opcode.METADATA: Metadata.read,
    Opcode.METADATA_INDEX: MetadataIndex.read,
    Opcode.SUMMARY_OFFSET: SummaryOffset.read,
    Opcode.DATA_END: DataEnd.read,
}
_MESSAGE_HEAD_SIZE = 2 + 4 + 8 + 8  # channel id, sequence, log time, publish time
_MESSAGE_HEAD = struct.Struct("<HIQQ")


def decode_record(opcode: int, body: bytes, offset: int) -> Any:
    """One record from its body, or None for an opcode this reader does not know, and for a
    message index, whose length alone is checked: no reader uses its entries (one per message,
    ten million for an hour of a 300 Hz field log of ten topics), and the data section's CRC
    covers its bytes.

    Raises ``Damage`` if the body is shorter than its fields say or a string is not UTF-8.
    """
    if opcode == Opcode.MESSAGE_INDEX:
        if len(body) < 6 or 6 + struct.unpack_from("<I", body, 2)[0] > len(body):
            raise Damage(offset, f"malformed {opcode_name(opcode)} record")
        return None
    stream = ReadDataStream(_ExactReader(body))
    try:
        if opcode == Opcode.MESSAGE:
            if len(body) < _MESSAGE_HEAD_SIZE:
                raise EndOfFile()
            return Message.read(stream, len(body))
        reader = _RECORD_READERS.get(opcode)
        record = None if reader is None else reader(stream)
    except (EndOfFile, struct.error, UnicodeDecodeError):
        raise Damage(offset, f"malformed {opcode_name(opcode)} record") from None
    if isinstance(record, Attachment):  # the CRC covers every field before it
        (crc,) = struct.unpack_from("<I", body, stream.count - 4)
        computed = zlib.crc32(body[: stream.count - 4])
        if crc and crc != computed:
            raise Damage(
                offset, f"attachment {record.name!r}: CRC mismatch " + _crcs(crc, computed)
            )
    return record


def _crcs(stored: int, computed: int) -> str:
    return f"(stored 0x{stored:08x}, computed 0x{computed:08x})"


def decompress(chunk: Chunk, offset: int) -> bytes:
    """The records of a chunk, decompressed and checked against its CRC; raises ``Damage``."""
    size = chunk.uncompressed_size
    if chunk.compression == "":
        data = chunk.data
    elif chunk.compression == "zstd":
        # a zstd block (at most 128 KiB out) takes at least 4 bytes in: larger claims are damage
        if size > ZSTD_MAX_RATIO * len(chunk.data) + 1024 or size > MAX_RECORD_BYTES:
            raise Damage(
                offset, f"chunk claims {size} bytes from {len(chunk.data)} bytes of zstd data"
            )
        try:
            declared = zstandard.frame_content_size(chunk.data)
            if declared not in (-1, size):
                raise Damage(
                    offset,
                    f"chunk header says {size} bytes uncompressed, its zstd frame {declared}",
                )
            data = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=size)
        except (zstandard.ZstdError, MemoryError) as exc:
            raise Damage(offset, f"chunk: zstd data is corrupt ({exc})") from None
    elif chunk.compression == "lz4":
        try:
            import lz4.frame
        except ImportError:
            raise Damage(offset, "chunk is lz4-compressed; install lz4 to read it") from None
        try:
            data = lz4.frame.decompress(chunk.data)
        except RuntimeError as exc:
            raise Damage(offset, f"chunk: lz4 data is corrupt ({exc})") from None
    else:
        raise Damage(offset, f"chunk has unknown compression {chunk.compression!r}")
    if len(data) != size:
        raise Damage(offset, f"chunk holds {len(data)} bytes, its header says {size}")
    computed = zlib.crc32(data)
    if chunk.uncompressed_crc and computed != chunk.uncompressed_crc:
        raise Damage(offset, "chunk CRC mismatch " + _crcs(chunk.uncompressed_crc, computed))
    return data


def chunk_records(chunk: Chunk, offset: int) -> list[Any]:
    """The schema, channel and message records of a chunk; raises ``Damage``.

    Records of other types inside a chunk are skipped, as the MCAP specification asks.
    """
    data = decompress(chunk, offset)
    records = []
    pos, size = 0, len(data)
    while pos < size:
        if pos + RECORD_HEAD_SIZE > size:
            raise Damage(offset, f"chunk: record header cut at byte {pos} of {size}")
        opcode, length = RECORD_HEAD.unpack_from(data, pos)
        end = pos + RECORD_HEAD_SIZE + length
        if end > size:
            raise Damage(
                offset,
                f"chunk: {opcode_name(opcode)} record of {length} bytes at byte {pos} "
                f"runs past the chunk's {size} bytes",
            )
        if opcode == Opcode.MESSAGE:
            # the fixed head unpacked at once (what Message.read does field by field)
            if length < _MESSAGE_HEAD_SIZE:
                raise Damage(offset, "malformed message record")
            channel_id, sequence, log_time, publish_time = _MESSAGE_HEAD.unpack_from(
                data, pos + RECORD_HEAD_SIZE
            )
            records.append(
                Message(
                    channel_id=channel_id,
                    sequence=sequence,
                    log_time=log_time,
                    publish_time=publish_time,
                    data=data[pos + RECORD_HEAD_SIZE + _MESSAGE_HEAD_SIZE : end],
                )
            )
        elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
            records.append(decode_record(opcode, data[pos + RECORD_HEAD_SIZE : end], offset))
        pos = end
    return records


class LogFile:
    """A log opened for reading: magic checked, bytes memory-mapped (every read is bounded)."""

    def __init__(self, path: str) -> None:
        self.path = path
        try:
            file = open(path, "rb")
        except FileNotFoundError:
            raise LogError(f"{path}: no such file") from None
        except IsADirectoryError:
            raise LogError(f"{path}: is a directory, not an MCAP log") from None
        except OSError as exc:
            raise LogError(f"{path}: cannot read: {exc.strerror}") from None
        with file:
            size = os.fstat(file.fileno()).st_size
            head = file.read(len(MAGIC))
            if size == 0:
                raise LogError(f"{path}: empty file (0 bytes), not an MCAP log")
            if head != MAGIC:
                if MAGIC.startswith(head):
                    raise LogError(
                        f"{path}: truncated inside the MCAP magic ({size} bytes), nothing to read"
                    )
                raise LogError(f"{path}: not an MCAP file (bad magic {head!r})")
            try:
                self.buf = mmap.mmap(file.fileno(), 0, access=mmap.ACCESS_READ)
            except (OSError, ValueError) as exc:
                raise LogError(f"{path}: cannot map the file for reading: {exc}") from None
        self.size = len(self.buf)
        footer = self.size - len(MAGIC) - FOOTER_RECORD_SIZE
        self.has_footer = (
            footer >= len(MAGIC)
            and self.buf[footer] == Opcode.FOOTER
            and self.buf[self.size - len(MAGIC) :] == MAGIC
        )

    def record_at(self, offset: int) -> tuple[int, int] | None:
        """(opcode, body length) of the record at ``offset``, None if the file ends inside it."""
        if offset + RECORD_HEAD_SIZE > self.size:
            return None
        opcode, length = RECORD_HEAD.unpack_from(self.buf, offset)
        return (opcode, length) if offset + RECORD_HEAD_SIZE + length <= self.size else None

    def release(self, offset: int, length: int) -> None:
        """Let the kernel drop the pages of ``[offset, offset + length)`` (read, not needed
        again soon) so that a long read keeps a flat resident size; a later access reads them
        from the file again, so this never changes what is read."""
        advice = getattr(mmap, "MADV_DONTNEED", None)
        if advice is None:
            return
        page = mmap.PAGESIZE
        lo = (offset // page) * page
        hi = min(self.size, offset + length)
        if hi > lo:
            try:
                self.buf.madvise(advice, lo, hi - lo)
            except (OSError, ValueError):  # advice is only advice
                pass

    def close(self) -> None:
        self.buf.close()

    def __enter__(self) -> LogFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Records:
    """The top-level records of a log in file order, decoded, up to the footer or a cut.

    Iterating yields ``(offset, record)`` (``record`` None for an opcode this reader skips) and
    raises ``Damage`` at the first damaged record. A record that runs past the end of a file
    without a footer is a truncation: iteration stops and ``truncated`` is set. ``end`` is the
    offset after the last complete record. The data-section CRC (``DataEnd``), the summary
    CRC (``Footer``) and attachment CRCs are checked; chunks are returned undecompressed.

    With ``lenient``, damage does not raise: it is noted in ``notes`` and the scan goes on at
    the next chunk record that decompresses and passes its CRC (``resync``); damage in the
    summary section (after ``data_end``) ends the scan, as the summary holds no data.
    """

    def __init__(self, log: LogFile, *, lenient: bool = False) -> None:
        self._log = log
        self._lenient = lenient
        self.end = len(MAGIC)
        self.truncated = False
        self.profile: str | None = None
        self.notes: list[tuple[int, str]] = []
        self.skipped_bytes = 0
        self.data_end: int | None = None  # where the data section ends (the DataEnd record)
        self.footer = False

    def __iter__(self) -> Iterator[tuple[int, Any]]:
        log = self._log
        buf, size = log.buf, log.size
        offset = len(MAGIC)
        crc = zlib.crc32(MAGIC)
        while True:
            try:
                head = log.record_at(offset)
                if head is None:
                    if offset + RECORD_HEAD_SIZE <= size:
                        opcode, length = RECORD_HEAD.unpack_from(buf, offset)
                        if log.has_footer or length > MAX_RECORD_BYTES:
                            raise Damage(
                                offset,
                                f"{opcode_name(opcode)} record of {length} bytes runs past the "
                                f"end of the file ({size} bytes)",
                            )
                    elif log.has_footer:
                        raise Damage(offset, "the footer is not where the file ends")
                    self.truncated = True
                    return
                opcode, length = head
                end = offset + RECORD_HEAD_SIZE + length
                name = opcode_name(opcode)
                if offset == len(MAGIC) and opcode != Opcode.HEADER:
                    raise Damage(offset, f"the first record is {name}, not a header")
                known = opcode in _RECORD_READERS or opcode == Opcode.MESSAGE
                if opcode == 0 or (not known and self.profile == PROFILE):
                    # the railsim writer uses no private records; other writers may
                    raise Damage(offset, f"record with {name} in a {self.profile!r} log")
                body = buf[offset + RECORD_HEAD_SIZE : end]
                record = decode_record(opcode, body, offset)
                if isinstance(record, Header):
                    self.profile = record.profile
                elif isinstance(record, DataEnd):
                    self.data_end = end
                    if record.data_section_crc and record.data_section_crc != crc:
                        self._note(
                            Damage(
                                offset,
                                "data section CRC mismatch: a record before it is damaged "
                                + _crcs(record.data_section_crc, crc),
                            )
                        )
                elif isinstance(record, Footer):
                    self.footer = True
                    tail = buf[end:]
                    if len(tail) < len(MAGIC) and MAGIC.startswith(tail):
                        self.truncated = True  # cut inside the closing magic: nothing is lost
                    else:
                        self._check_footer(record, offset, end)
            except Damage as exc:
                self._note(exc)
                if self.data_end is not None:
                    return
                resumed = self.resync(exc.offset + 1)
                self.skipped_bytes += (size if resumed is None else resumed) - exc.offset
                if resumed is None:
                    return
                offset = resumed
                continue
            crc = zlib.crc32(buf[offset:end], crc)
            self.end = size if isinstance(record, Footer) and not self.truncated else end
            yield offset, record
            if isinstance(record, Footer):
                return
            offset = end

    def _note(self, exc: Damage) -> None:
        if not self._lenient:
            raise exc
        self.notes.append((exc.offset, exc.reason))

    def _check_footer(self, footer: Footer, offset: int, end: int) -> None:
        if end + len(MAGIC) != self._log.size or self._log.buf[end:] != MAGIC:
            raise Damage(offset, f"footer record, but the file goes on to byte {self._log.size}")
        check_summary(self._log, footer, offset)

    def resync(self, start: int) -> int | None:
        """The offset of the next chunk record at or after ``start`` that is intact, or None."""
        if not self._lenient:
            return None
        log = self._log
        p = log.buf.find(CHUNK_OPCODE, start)
        while p >= 0:
            head = log.record_at(p)
            if head is not None and head[1] >= CHUNK_MIN_BYTES:
                try:
                    chunk = decode_record(
                        Opcode.CHUNK,
                        log.buf[p + RECORD_HEAD_SIZE : p + RECORD_HEAD_SIZE + head[1]],
                        p,
                    )
                    if chunk.uncompressed_crc:
                        decompress(chunk, p)
                        return p
                except Damage:
                    pass
            p = log.buf.find(CHUNK_OPCODE, p + 1)
        return None


class Scan:
    """Every record of a log in file order, each chunk's records after it; stops at a cut.

    Damage raises a one-line :class:`LogError`.
    """

    def __init__(self, log: LogFile, *, expand_chunks: bool = True) -> None:
        self._log = log
        self._records = Records(log)
        self._expand = expand_chunks

    @property
    def truncated(self) -> bool:
        return self._records.truncated

    @property
    def complete_bytes(self) -> int:
        return self._records.end

    def __iter__(self) -> Iterator[Any]:
        try:
            for offset, record in self._records:
                if record is None:
                    continue
                yield record
                if self._expand and isinstance(record, Chunk):
                    yield from chunk_records(record, offset)
        except Damage as exc:
            raise damage_error(self._log.path, exc) from None


def check_summary(log: LogFile, footer: Footer, offset: int) -> None:
    """Check the summary start and CRC of the footer at ``offset``; raises ``Damage``.

    The CRC covers the summary section and the footer up to its ``summary_crc`` field.
    """
    start = footer.summary_start or offset
    if not len(MAGIC) <= start <= offset:
        raise Damage(offset, f"footer: summary start {start} is outside the file")
    if footer.summary_crc:
        computed = zlib.crc32(log.buf[start : offset + RECORD_HEAD_SIZE + FOOTER_CRC_OFFSET])
        if computed != footer.summary_crc:
            raise Damage(offset, "summary CRC mismatch " + _crcs(footer.summary_crc, computed))


def read_summary(log: LogFile) -> Summary | None:
    """The summary section of a complete log, CRC-checked, or None if it has none.

    Raises ``Damage``.
    """
    offset = log.size - len(MAGIC) - FOOTER_RECORD_SIZE
    if log.record_at(offset) != (Opcode.FOOTER, FOOTER_BODY_SIZE):
        raise Damage(offset, "malformed footer record")
    footer = decode_record(
        Opcode.FOOTER,
        log.buf[offset + RECORD_HEAD_SIZE : offset + RECORD_HEAD_SIZE + FOOTER_BODY_SIZE],
        offset,
    )
    check_summary(log, footer, offset)
    start = footer.summary_start
    if start == 0:
        return None
    summary = Summary()
    pos = start
    while pos < offset:
        head = log.record_at(pos)
        if head is None or pos + RECORD_HEAD_SIZE + head[1] > offset:
            raise Damage(pos, "summary record runs into the footer")
        opcode, length = head
        record = decode_record(
            opcode, log.buf[pos + RECORD_HEAD_SIZE : pos + RECORD_HEAD_SIZE + length], pos
        )
        if isinstance(record, Schema):
            summary.schemas[record.id] = record
        elif isinstance(record, Channel):
            summary.channels[record.id] = record
        elif isinstance(record, ChunkIndex):
            if not (
                len(MAGIC) <= record.chunk_start_offset
                and record.chunk_start_offset + record.chunk_length <= start
            ):
                raise Damage(
                    pos,
                    f"chunk index points outside the data section "
                    f"(byte {record.chunk_start_offset})",
                )
            summary.chunk_indexes.append(record)
        elif isinstance(record, Statistics):
            summary.statistics = record
        pos += RECORD_HEAD_SIZE + length
    return summary
