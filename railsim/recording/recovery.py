"""Recovery, like ``mcap recover``: what is intact of a truncated or damaged log, copied into a
complete, indexed file."""

from __future__ import annotations

import contextlib
import errno
import os
from dataclasses import dataclass
from typing import IO, Any

from mcap.records import Attachment, Channel, Chunk, DataEnd, Header, Message, Metadata, Schema
from mcap.summary import Summary
from mcap.writer import CompressionType, Writer

from railsim.outputs import AtomicOutput
from railsim.recording.decoders import sample_times
from railsim.recording.errors import LogError
from railsim.recording.format import DEFAULT_CHUNK_SIZE, SCHEMA_VERSION
from railsim.recording.records import Damage, LogFile, Records, chunk_records, read_summary
from railsim.recording.timing import Timing
from railsim.topics import EVENTS_TOPIC


@dataclass(frozen=True)
class Recovery:
    """What :func:`recover_log` copied.

    Attributes
    ----------
    path, out : str
        The damaged log and the complete copy written.
    truncated : bool
        The input had no footer (the writer did not finish).
    chunks : int
        Chunks of the input whose records were copied (each passed its CRC check).
    skipped_chunks : int
        Chunks left out because they are damaged (CRC mismatch, undecodable).
    messages : int
        Messages copied, ``/events`` included.
    samples : int
        Samples in the copied messages of the sample channels (all but ``/events``).
    channels, metadata, attachments : int
        Channels, metadata records and attachments copied.
    lost_bytes : int
        Input bytes not copied: damaged stretches and the incomplete record at the end (the
        input's indexes and summary are not counted: the copy has new ones).
    notes : tuple of str
        One line per problem found, naming the file and the byte offset.
    """

    path: str
    out: str
    truncated: bool
    chunks: int
    skipped_chunks: int
    messages: int
    samples: int
    channels: int
    metadata: int
    attachments: int
    lost_bytes: int
    notes: tuple[str, ...]


class _Copier:
    """Writes the records a recovery keeps, with schema and channel ids renumbered."""

    def __init__(self, file: IO[bytes], chunk_size: int, fallback: Summary | None) -> None:
        self.writer = Writer(
            file, chunk_size=chunk_size, compression=CompressionType.ZSTD, enable_data_crcs=True
        )
        self.started = False
        self._fallback = fallback
        self._schemas: dict[int, int] = {}  # input id -> output id
        self._channels: dict[int, tuple[int, Channel]] = {}
        self.timing = Timing()
        self.messages = self.samples = self.orphans = 0
        self.metadata = self.attachments = 0
        self.mismatched: set[str] = set()

    def start(self, profile: str = "", library: str = f"railsim recover {SCHEMA_VERSION}") -> None:
        if not self.started:
            self.writer.start(profile=profile, library=library)
            self.started = True

    def record(self, record: Any) -> None:
        if isinstance(record, Header):
            self.start(record.profile, record.library)
            return
        self.start()
        if isinstance(record, Schema):
            self._schema(record)
        elif isinstance(record, Channel):
            self._channel(record)
        elif isinstance(record, Message):
            self._message(record)
        elif isinstance(record, Metadata):
            self.writer.add_metadata(record.name, dict(record.metadata))
            self.metadata += 1
        elif isinstance(record, Attachment):
            self.writer.add_attachment(
                create_time=record.create_time,
                log_time=record.log_time,
                name=record.name,
                media_type=record.media_type,
                data=record.data,
            )
            self.attachments += 1

    def _schema(self, schema: Schema) -> int:
        if schema.id not in self._schemas and schema.id != 0:
            self._schemas[schema.id] = self.writer.register_schema(
                schema.name, schema.encoding, schema.data
            )
        return self._schemas.get(schema.id, 0)

    def _channel(self, channel: Channel) -> tuple[int, Channel] | None:
        if channel.id in self._channels:
            return self._channels[channel.id]
        schema_id = 0
        if channel.schema_id != 0:
            if channel.schema_id not in self._schemas and self._fallback is not None:
                schema = self._fallback.schemas.get(channel.schema_id)
                if schema is not None:
                    self._schema(schema)
            if channel.schema_id not in self._schemas:
                return None  # its schema was lost: the channel cannot be described
            schema_id = self._schemas[channel.schema_id]
        new = self.writer.register_channel(
            channel.topic, channel.message_encoding, schema_id, dict(channel.metadata)
        )
        self._channels[channel.id] = (new, channel)
        return self._channels[channel.id]

    def _message(self, message: Message) -> None:
        entry = self._channels.get(message.channel_id)
        if entry is None and self._fallback is not None:
            channel = self._fallback.channels.get(message.channel_id)
            entry = None if channel is None else self._channel(channel)
        if entry is None:
            self.orphans += 1
            return
        new, channel = entry
        self.writer.add_message(
            new,
            log_time=message.log_time,
            data=message.data,
            publish_time=message.publish_time,
            sequence=message.sequence,
        )
        self.messages += 1
        if channel.topic == EVENTS_TOPIC:
            return
        try:
            t = sample_times("", channel, message)
        except LogError:
            self.mismatched.add(channel.topic)
            return
        self.samples += t.size
        self.timing.add(channel.topic, t)

    @property
    def channels(self) -> int:
        return len(self._channels)


def recover_log(
    path: str | os.PathLike,
    out: str | os.PathLike,
    *,
    overwrite: bool = False,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
) -> Recovery:
    """Copy what is intact of a truncated or damaged log into a complete, indexed MCAP file.

    Like ``mcap recover in.mcap -o out.mcap``: the input is read from the start, record by
    record; the header, metadata, attachments, schemas and channels and every message of every
    chunk that passes its CRC check are written again, in file order, with new message and
    chunk indexes, statistics, summary and footer.

    Parameters
    ----------
    path : str or os.PathLike
        The log to recover (e.g. the file of a killed run).
    out : str or os.PathLike
        The file to write. It is written to ``out + ".partial"`` and renamed when complete
        (:class:`railsim.outputs.AtomicOutput`), so a failed or interrupted recovery leaves
        nothing and what was at ``out`` as it was.
    overwrite : bool
        Replace ``out`` if it exists.
    chunk_size : int
        Uncompressed bytes per chunk of the copy (zstd-compressed, as the recorder writes).

    Returns
    -------
    Recovery
        What was copied and what was lost.

    Raises
    ------
    LogError
        The input is missing, empty or not MCAP, or holds no complete message.
    FileExistsError
        ``out`` exists and ``overwrite`` is False.
    ValueError
        ``out`` is the input file, or a bad ``chunk_size``.
    OSError
        ``out`` cannot be written.

    Notes
    -----
    What is dropped: the record the file ends inside (a killed writer's last, incomplete
    chunk never reached the disk, so that is the in-progress chunk at most), chunks whose CRC
    does not match or that do not decompress, attachments whose CRC does not match, and, after
    a record whose length or type is damaged, the bytes up to the next chunk that is intact.
    Each is listed in ``notes``; so are sample times that are not strictly increasing and
    gaps, which are copied as they are. Metadata records carry no CRC of their own in MCAP: in
    a truncated file they are copied unchecked. A complete log written by :class:`Recorder`
    with the default chunk size comes out byte for byte the same.
    """
    path, out = os.fspath(path), os.fspath(out)
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size <= 0:
        raise ValueError(f"chunk_size must be a positive int (bytes), got {chunk_size!r}")
    if os.path.exists(out):
        if os.path.exists(path) and os.path.samefile(path, out):
            raise ValueError(f"cannot recover {path} onto itself; write to another file")
        if not overwrite:
            raise FileExistsError(errno.EEXIST, "file exists (overwrite it with --force)", out)
    with LogFile(path) as log:
        fallback = None
        if log.has_footer:
            with contextlib.suppress(Damage):
                fallback = read_summary(log)
        with AtomicOutput(out) as output, os.fdopen(output.fd, "wb", closefd=False) as file:
            result = _copy(log, file, path, out, chunk_size, fallback)
    return result


def _copy(
    log: LogFile, file: IO[bytes], path: str, out: str, chunk_size: int, fallback: Summary | None
) -> Recovery:
    records = Records(log, lenient=True)
    copier = _Copier(file, chunk_size, fallback)
    chunks = skipped = lost = 0
    damage: list[tuple[int, str]] = []
    summary = False  # past the data section: the copy gets its own summary
    for offset, record in records:
        if summary:
            continue  # read on only for the footer's checks
        if isinstance(record, Chunk):
            try:
                inner = chunk_records(record, offset)
            except Damage as exc:
                damage.append((exc.offset, f"{exc.reason}: chunk left out"))
                skipped += 1
                lost += records.end - offset
                continue
            for item in inner:
                copier.record(item)
            chunks += 1
        elif isinstance(record, DataEnd):
            summary = True
        else:
            copier.record(record)
    damage.extend(records.notes)
    notes = [f"{path}: damaged at byte {offset}: {reason}" for offset, reason in sorted(damage)]
    if records.skipped_bytes:
        notes.append(f"{path}: {records.skipped_bytes} bytes skipped after damaged records")
    lost += records.skipped_bytes
    tail = log.size - records.end
    if records.truncated and records.footer:
        notes.append(f"{path}: truncated inside the closing magic, after the footer: nothing lost")
    elif records.truncated:
        lost += tail
        notes.append(
            f"{path}: truncated (no footer): {tail} bytes of an incomplete record after byte "
            f"{records.end} left out"
            if tail
            else f"{path}: truncated (no footer) after the complete record ending at byte "
            f"{records.end}"
        )
    if copier.orphans:
        notes.append(
            f"{path}: {copier.orphans} messages left out: their channel was lost with a damaged "
            "record"
        )
    notes.extend(
        f"{path}: {topic}: payload size mismatch in some messages (copied as is)"
        for topic in sorted(copier.mismatched)
    )
    if copier.messages == 0:
        raise LogError(f"{path}: nothing to recover: no complete message in the file")
    start = min((s.min_ns for s in copier.timing.topics.values()), default=0)
    notes.extend(copier.timing.problems(path, start, gaps=True))
    copier.writer.finish()
    return Recovery(
        path=path,
        out=out,
        truncated=records.truncated,
        chunks=chunks,
        skipped_chunks=skipped,
        messages=copier.messages,
        samples=copier.samples,
        channels=copier.channels,
        metadata=copier.metadata,
        attachments=copier.attachments,
        lost_bytes=lost,
        notes=tuple(notes),
    )
