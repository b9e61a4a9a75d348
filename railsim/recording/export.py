"""A log out to other tools: one tidy polars table, or a copy that Foxglove plots."""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING, Any

from mcap.writer import CompressionType, Writer

from railsim.outputs import AtomicOutput
from railsim.recording.decoders import check_time_source
from railsim.recording.errors import LogError
from railsim.recording.format import (
    EVENT_SCHEMA,
    EVENT_SCHEMA_NAME,
    FORMAT_METADATA,
    SCHEMA_VERSION,
    jsonable,
    media_type,
)
from railsim.recording.reader import (
    LogSource,
    TopicData,
    check_range,
    keep_topics,
    opened,
    read_log,
    read_topics,
    topic_list,
)
from railsim.topics import EVENTS_TOPIC, group_of, unit_of

if TYPE_CHECKING:
    import polars

#: The entity column of :func:`export_table`: the topic's group (a wheelset, the body, the
#: controller, or a field log's own first path element).
GROUP = "group"


def export_table(
    path: LogSource,
    *,
    topics: Sequence[str] | None = None,
    start_ns: int | None = None,
    end_ns: int | None = None,
    time_source: str = "log",
) -> polars.DataFrame:
    """One tidy table of the sample topics: a row per (group, sample time).

    Parameters
    ----------
    path, topics, start_ns, end_ns, time_source
        As :func:`read_log`.

    Returns
    -------
    polars.DataFrame
        Columns ``t_s`` (float64, seconds since the log's first log time, the ``start_ns`` of
        :func:`log_info`, whatever the range asked for), ``t_ns`` (int64, absolute), ``group``
        (str: the topic's first path element — a wheelset ``front``/``rear``, the ``body``,
        the ``controller``, or a field log's own, ``imu`` for ``/imu/data``), then one float64
        column per field in topic order. The topics of a group are full-outer joined on
        ``t_ns``: null where a topic has no sample at that time (NaN is a recorded NaN).
        Sorted by ``group``, then ``t_ns``. Events are not in the table.

    Raises
    ------
    LogError
        As :func:`read_log`; or two topics of one group share a field name.

    Warns
    -----
    LogTruncatedWarning, LogTimingWarning
        As :func:`read_log`; the timing warning also names a topic's largest gap when it is
        more than twice the topic's typical step (rows are missing there).
    """
    names = topic_list(topics)
    start_ns, end_ns = check_range(start_ns, end_ns)
    check_time_source(time_source)
    with opened(path, keep_topics(names)) as log:
        log.warn_if_truncated()
        data = read_topics(log, names, start_ns, end_ns, gaps=True, time_source=time_source)
        t0 = log.start_ns or 0
        where = log.path
    return tidy_table(data.values(), start_ns=t0, where=str(where))


def tidy_table(
    data: Iterable[TopicData], *, start_ns: int, where: str = "the table"
) -> polars.DataFrame:
    """The table of :func:`export_table` from topics already read (or never written to a
    file: :meth:`railsim.simulate.RunResult.to_polars`).

    Parameters
    ----------
    data : the topics, in the order their fields become columns.
    start_ns : the time ``t_s`` counts from (a log's first log time).
    where : what the error message names (the log's path).

    Raises
    ------
    LogError
        Two topics of one group share a field name.
    """
    import polars as pl

    groups: dict[str, list[TopicData]] = {}
    for item in data:
        groups.setdefault(group_of(item.topic), []).append(item)
    frames = []
    field_order: dict[str, None] = {}
    for group, items in groups.items():
        owner: dict[str, str] = {}
        frame = None
        for item in items:
            for name in item.columns:
                if name in owner or name in ("t_s", "t_ns", GROUP):
                    raise LogError(
                        f"{where}: field {name!r} is on both {owner.get(name, 'the table')} and "
                        f"{item.topic}; export those topics separately (topics=)"
                    )
                owner[name] = item.topic
            field_order.update(dict.fromkeys(item.columns))
            df = pl.DataFrame(
                {"t_ns": pl.Series(item.t_ns, dtype=pl.Int64)}
                | {
                    name: pl.Series(values, dtype=pl.Float64)
                    for name, values in item.columns.items()
                }
            )
            frame = df if frame is None else frame.join(df, on="t_ns", how="full", coalesce=True)
        frames.append(frame.with_columns(pl.lit(group, dtype=pl.String).alias(GROUP)))
    schema = {"t_ns": pl.Int64, GROUP: pl.String} | dict.fromkeys(field_order, pl.Float64)
    table = pl.concat([pl.DataFrame(schema=schema), *frames], how="diagonal_relaxed")
    return (
        table.with_columns(((pl.col("t_ns") - start_ns).cast(pl.Float64) / 1e9).alias("t_s"))
        .select("t_s", "t_ns", GROUP, *field_order)
        .sort(GROUP, "t_ns", maintain_order=True)
    )


def _foxglove_schema(fields: Sequence[str]) -> bytes:
    props: dict[str, Any] = {
        "timestamp": {
            "type": "object",
            "title": "time",
            "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
        }
    }
    for f in fields:
        props[f] = {"type": "number", "description": f"unit: {unit_of(f) or '1'}"}
    return json.dumps({"type": "object", "properties": props}).encode()


def export_foxglove(
    path: LogSource,
    out: str | os.PathLike,
    *,
    topics: Sequence[str] | None = None,
    start_ns: int | None = None,
    end_ns: int | None = None,
) -> int:
    """Copy a log as one-sample-per-message JSON channels that Foxglove and PlotJuggler plot.

    Each message is ``{"timestamp": {"sec": s, "nsec": ns}, <field>: value, ...}`` with a
    jsonschema schema (the ``timestamp`` field follows Foxglove's time convention), and
    ``log_time = publish_time`` = the sample time. Metadata, attachments and events are copied.

    Returns
    -------
    The number of messages written.

    Notes
    -----
    The copy is written to ``out + ".partial"`` and renamed when complete
    (:class:`railsim.outputs.AtomicOutput`): a failure or an interrupt leaves what was at
    ``out`` as it was.
    """
    with opened(path) as log:
        data = read_log(log, topics=topics, start_ns=start_ns, end_ns=end_ns)
        metadata = {k: v for k, v in log.metadata.items() if k != FORMAT_METADATA}
        attachments = dict(log.attachments)
        events = log.events()
    count = 0
    with AtomicOutput(out) as output, os.fdopen(output.fd, "wb", closefd=False) as file:
        writer = Writer(file, compression=CompressionType.ZSTD, enable_data_crcs=True)
        writer.start(profile="", library=f"railsim {SCHEMA_VERSION}")
        for name, record in metadata.items():
            writer.add_metadata(name, record)
        for name, blob in attachments.items():
            writer.add_attachment(
                create_time=0, log_time=0, name=name, media_type=media_type(name), data=blob
            )
        channels = {}
        for topic, td in data.items():
            schema = writer.register_schema(
                topic.strip("/").replace("/", "."), "jsonschema", _foxglove_schema(list(td.columns))
            )
            channels[topic] = writer.register_channel(topic, "json", schema)
        # interleave topics in time order so a reader can stream the file
        order = sorted(
            ((int(t), topic, i) for topic, td in data.items() for i, t in enumerate(td.t_ns)),
        )
        seq: dict[str, int] = {}
        for t, topic, i in order:
            td = data[topic]
            msg = {"timestamp": {"sec": t // 1_000_000_000, "nsec": t % 1_000_000_000}}
            msg.update({f: jsonable(float(col[i])) for f, col in td.columns.items()})
            s = seq.get(topic, 0)
            writer.add_message(
                channels[topic],
                log_time=t,
                publish_time=t,
                sequence=s,
                data=json.dumps(msg).encode(),
            )
            seq[topic] = s + 1
            count += 1
        if events:
            schema = writer.register_schema(EVENT_SCHEMA_NAME, "jsonschema", EVENT_SCHEMA)
            ch = writer.register_channel(EVENTS_TOPIC, "json", schema)
            for s, ev in enumerate(events):
                t = int(ev.get("t_ns", 0))
                writer.add_message(
                    ch,
                    log_time=t,
                    publish_time=t,
                    sequence=s,
                    data=json.dumps(jsonable(ev)).encode(),
                )
                count += 1
        writer.finish()
    return count
