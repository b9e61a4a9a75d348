"""Record runs to MCAP and read them back: the project's only adapter to the ``mcap`` package.

A log holds, per topic, batches of samples: one MCAP message per batch, encoded as
:data:`MESSAGE_ENCODING` (an integer-nanosecond time column and float64 value columns, see
:func:`encode_columns`), plus a JSON channel ``/events`` with one message per event. Field logs
are read too, one sample per message: ROS 2 (``cdr``), protobuf and JSON, their sample time
from the log time, the publish time or the message's own stamp. The byte layout, topics,
units, encodings and the crash behaviour are documented in ``docs/log-format.md``; the topics
and fields are :mod:`railsim.topics`.

One job per module:

- :mod:`~railsim.recording.format`: the format's version, the batched-columns payload, schemas;
- :mod:`~railsim.recording.writer`: :class:`Recorder`, a run written batch by batch;
- :mod:`~railsim.recording.records`: the checked record layer (why it parses records itself:
  its docstring), every length, offset and CRC checked, truncated files salvaged;
- :mod:`~railsim.recording.blocks`: a chunk's messages as arrays (one compiled walk);
- :mod:`~railsim.recording.decoders`: payloads into columns, chosen by the channel encoding,
  with :mod:`~railsim.recording.ros2` (CDR, through byte layouts checked against the official
  decoder) and :mod:`~railsim.recording.protobuf`;
- :mod:`~railsim.recording.reader`: :class:`OpenLog` (a log opened once for everything a
  command reads), :func:`read_log`, :func:`iter_batches`, :func:`read_events`,
  :func:`read_metadata`, :func:`read_attachments`;
- :mod:`~railsim.recording.info`: :func:`log_info` / :func:`format_info` (like ``mcap info``);
- :mod:`~railsim.recording.export`: :func:`export_table` (one tidy polars table) and
  :func:`export_foxglove`;
- :mod:`~railsim.recording.recovery`: :func:`recover_log` (like ``mcap recover``).

Every reader salvages the complete chunks of a truncated file (a run killed before
:meth:`Recorder.close`) and reports the truncation with a :class:`LogTruncatedWarning`; every
CRC the file carries is checked, and damage raises a one-line :class:`LogError` naming the
byte offset.

The readers, the export and the recovery (and numba, which the readers use) are imported
on first use of their names, so writing a run does not load them.
"""

import importlib

from railsim.recording.errors import (
    LogDecodeWarning,
    LogError,
    LogTimingWarning,
    LogTruncatedWarning,
)
from railsim.recording.format import (
    COLUMNS_SCHEMA_ENCODING,
    COLUMNS_SCHEMA_NAME,
    DEFAULT_CHUNK_SIZE,
    EVENT_SCHEMA_NAME,
    FORMAT_METADATA,
    MESSAGE_ENCODING,
    PROFILE,
    SCHEMA_VERSION,
    encode_columns,
)
from railsim.recording.writer import Recorder
from railsim.topics import EVENTS_TOPIC, group_of, unit_of

_LAZY = {
    "export_foxglove": "export",
    "export_table": "export",
    "format_info": "info",
    "log_info": "info",
    "LogSource": "reader",
    "OpenLog": "reader",
    "TopicData": "reader",
    "concatenate_batches": "reader",
    "iter_batches": "reader",
    "log_time_span": "reader",
    "log_topics": "reader",
    "read_attachments": "reader",
    "read_events": "reader",
    "read_log": "reader",
    "read_metadata": "reader",
    "Recovery": "recovery",
    "recover_log": "recovery",
}


def __getattr__(name: str) -> object:
    if name not in _LAZY:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


__all__ = [
    "COLUMNS_SCHEMA_ENCODING",
    "COLUMNS_SCHEMA_NAME",
    "DEFAULT_CHUNK_SIZE",
    "EVENTS_TOPIC",
    "EVENT_SCHEMA_NAME",
    "FORMAT_METADATA",
    "MESSAGE_ENCODING",
    "PROFILE",
    "SCHEMA_VERSION",
    "LogDecodeWarning",
    "LogError",
    "LogSource",
    "LogTimingWarning",
    "LogTruncatedWarning",
    "OpenLog",
    "Recorder",
    "Recovery",
    "TopicData",
    "concatenate_batches",
    "encode_columns",
    "export_foxglove",
    "export_table",
    "format_info",
    "group_of",
    "iter_batches",
    "log_info",
    "log_time_span",
    "log_topics",
    "read_attachments",
    "read_events",
    "read_log",
    "read_metadata",
    "recover_log",
    "unit_of",
]
