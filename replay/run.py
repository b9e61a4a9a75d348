"""``railsim replay``: a log in, an estimates table and a Rerun recording out."""

from __future__ import annotations

import itertools
import json
import os
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import polars as pl

from estimators import registry
from railsim.recording import (
    LogSource,
    LogTruncatedWarning,
    OpenLog,
    log_time_span,
    read_attachments,
)
from railsim.topics import SENSOR_SIGNALS, field_of
from replay.engine import (
    Replayer,
    ReplayResult,
    ReplaySettings,
    estimator_settings_from_log,
    replay_streams,
)
from replay.reader import Source, Streams, iter_streams, read_streams

#: Sensor signal -> its column in the tables and plots (the field it is recorded in).
SENSOR_COLUMNS = {signal: field_of(signal) for signal in SENSOR_SIGNALS}


@dataclass(frozen=True)
class Outputs:
    """Where a replay writes: a parquet table and, optionally, a Rerun recording."""

    table: str | os.PathLike | None = None
    rrd: str | os.PathLike | None = None
    spawn: bool = False
    connect: str | None = None
    realtime: float | None = None


def log_config(path: LogSource) -> dict | None:
    """The run's ``config.json`` attachment, if the log has one."""
    blob = read_attachments(path).get("config.json")
    if blob is None:
        return None
    try:
        return json.loads(blob)
    except ValueError:
        return None


def replay_log(
    path: str | os.PathLike,
    *,
    estimators: Sequence[str] = ("lse", "lae", "lae-vff"),
    mapping: Mapping[str, Source] | None = None,
    start_s: float | None = None,
    end_s: float | None = None,
    redesign_hz: float | None = None,
    outputs: Outputs = Outputs(),
    progress: Callable[[int, int], None] | None = None,
    window_s: float | None = None,
) -> ReplayResult:
    """Replay a log through the named estimators and write the outputs.

    The vehicle parameters and the re-design rate come from the log's configuration when it
    has one (a simulated run), otherwise the defaults (a field log); ``redesign_hz`` overrides.

    With ``window_s`` the log is streamed: read, replayed and written ``window_s`` seconds at
    a time (:func:`replay.reader.iter_streams`, :class:`replay.engine.Replayer`), so memory
    stays flat whatever the log's length; the result then holds no table (it is in the
    outputs), and the parquet table's rows come window by window (estimator, wheelset, time
    within each). The numbers are those of the in-memory replay. The outputs appear only once
    complete: the table is written to a temporary file renamed at the end.

    Raises
    ------
    ValueError : an unknown estimator (the message lists the registered ones), a missing
        channel or a bad topic map (see :func:`replay.reader.read_streams`).
    """
    for name in estimators:
        registry.resolve(name)

    with OpenLog(path) as log:  # opened once for everything the replay reads

        def settings() -> ReplaySettings:
            # after the first read, so that damage in the samples is named by the sample reader
            from_log = estimator_settings_from_log(log_config(log))
            if redesign_hz is not None:
                from_log["redesign_hz"] = redesign_hz
            return ReplaySettings(estimators=tuple(estimators), **from_log)

        if window_s is not None:
            windows = iter_streams(
                log, mapping=mapping, start_s=start_s, end_s=end_s, window_s=window_s
            )
            first = next(windows)
            return _replay_windows(log, settings(), first, windows, end_s, outputs, progress)
        streams = read_streams(log, mapping=mapping, start_s=start_s, end_s=end_s)
        result = replay_streams(streams, settings(), progress=progress)
        if outputs.table is not None:
            result.table.write_parquet(outputs.table)
        if outputs.rrd is not None or outputs.spawn or outputs.connect:
            write_rerun(log, result, outputs)
        return result


def _replay_windows(
    log: OpenLog,
    settings: ReplaySettings,
    first: Streams,
    windows: Iterator[Streams],
    end_s: float | None,
    outputs: Outputs,
    progress: Callable[[int, int], None] | None,
) -> ReplayResult:
    import pyarrow.parquet as pq

    replayer = Replayer(settings, first.wheelsets, first.sample_rate_hz)
    total = _expected_samples(log, first, end_s) * len(settings.estimators)
    partial = None if outputs.table is None else f"{os.fspath(outputs.table)}.partial"
    parquet = None
    rerun = None
    recorded: list[dict[str, Any]] = []
    events: list[dict[str, Any]] = []
    rows = 0
    try:
        if outputs.rrd is not None or outputs.spawn or outputs.connect:
            rerun = _rerun_writer(log, first, settings.estimators, outputs)
            with warnings.catch_warnings():  # a truncated log: the reader has said so
                warnings.simplefilter("ignore", LogTruncatedWarning)
                recorded = sorted(log.events(), key=lambda e: e["t_ns"])
        for window in itertools.chain((first,), windows):
            table, new_events = replayer.feed(window)
            events += new_events
            rows += table.height
            if partial is not None:
                arrow = table.to_arrow()
                if parquet is None:
                    # dictionaries for the two label columns only: a third faster to
                    # write than pyarrow's default, the numbers unchanged
                    parquet = pq.ParquetWriter(
                        partial,
                        arrow.schema,
                        compression="zstd",
                        use_dictionary=["wheelset", "estimator"],
                    )
                parquet.write_table(arrow)
            if rerun is not None:
                last = int(window.t_ns[-1])
                mine = [e for e in recorded if e["t_ns"] <= last]
                recorded = recorded[len(mine) :]
                _send_window(rerun, window, table, mine + new_events)
            if progress is not None:
                done = replayer.samples * len(settings.estimators)
                progress(min(done, total - 1), total)
        closing = replayer.finish()
        events += closing
        if rerun is not None:
            _send_window(rerun, None, None, recorded + closing)
            rerun.close()
        if parquet is not None:
            parquet.close()
            parquet = None
            os.replace(partial, outputs.table)
    finally:
        if parquet is not None:
            parquet.close()
        if partial is not None and os.path.exists(partial):
            os.remove(partial)
        if rerun is not None:
            rerun.close()
    if progress is not None:
        progress(total, total)
    return ReplayResult(
        table=None,
        events=events,
        streams=None,
        samples=replayer.samples,
        sample_rate_hz=first.sample_rate_hz,
        wheelsets=first.wheelsets,
        has_truth=first.has_truth,
        rows=rows,
    )


def _expected_samples(log: OpenLog, first: Streams, end_s: float | None) -> int:
    """Samples a streamed replay will see, from the log's time span (for the progress bar)."""
    t_first, t_last = log_time_span(log)
    lo = first.t_ns[0]
    hi = t_last if t_last is not None else first.t_ns[-1]
    if end_s is not None:
        hi = min(hi, first.t0_ns + int(round(end_s * 1e9)))
    span = max(0, hi - lo) * 1e-9
    return max(len(first.t_ns), int(round(span * first.sample_rate_hz)) + 1)


def sensors_frame(result: ReplayResult | Streams) -> pl.DataFrame:
    """The sensor signals of a replay (or of one window's streams), one row per (t, wheelset)."""
    s = result if isinstance(result, Streams) else result.streams
    frames = []
    for ws in s.wheelsets:
        cols = {"t_ns": s.t_ns, "wheelset": [ws] * len(s.t_ns)}
        for signal, column in SENSOR_COLUMNS.items():
            if s.has(f"{ws}.{signal}"):
                cols[column] = s.signals[f"{ws}.{signal}"]
        frames.append(pl.DataFrame(cols))
    return pl.concat(frames, how="diagonal")


def _truth_frame(table: pl.DataFrame) -> pl.DataFrame | None:
    if "f11_N" not in table.columns:
        return None
    return table.filter(pl.col("estimator") == table["estimator"][0]).select(
        "t_ns", "wheelset", "f11_N", "f22_N", "conicity"
    )


def _rerun_writer(log: OpenLog, first: Streams, estimators: Sequence[str], outputs: Outputs):
    from replay.rerun_sink import SENSOR_SIGNALS, RecordingWriter

    sensors = sensors_frame(first)
    return RecordingWriter(
        run_name=os.path.splitext(os.path.basename(log.path))[0],
        t0_ns=first.t0_ns,
        wheelsets=list(first.wheelsets),
        estimators=list(estimators),
        signals=[s for s in SENSOR_SIGNALS if s in sensors.columns],
        metadata=dict(log.metadata),
        rrd=outputs.rrd,
        spawn=outputs.spawn,
        connect=outputs.connect,
        realtime=outputs.realtime,
    )


def _send_window(rerun, window: Streams | None, table: pl.DataFrame | None, events) -> None:
    """One window to the Rerun writer (None, None: only the closing events)."""
    from replay.rerun_sink import ESTIMATE_COLUMNS

    if window is None:
        rerun.send(None, None, None, events)
        return
    rerun.send(
        table.select(*ESTIMATE_COLUMNS, "implied_torque_N_m"),
        _truth_frame(table),
        sensors_frame(window),
        events,
    )


def write_rerun(log: OpenLog, result: ReplayResult, outputs: Outputs) -> None:
    """The replay as a Rerun recording (``replay.rerun_sink`` is the only Rerun adapter)."""
    from replay.rerun_sink import ESTIMATE_COLUMNS, RerunSources, write_recording

    table = result.table
    truth = _truth_frame(table)
    estimates = table.select(*ESTIMATE_COLUMNS, "implied_torque_N_m")
    recorded = log.events()
    sources = RerunSources(
        run_name=os.path.splitext(os.path.basename(log.path))[0],
        t0_ns=result.streams.t0_ns,
        estimates=estimates,
        truth=truth,
        sensors=sensors_frame(result),
        events=recorded + result.events,
        metadata=dict(log.metadata),
    )
    write_recording(
        sources,
        rrd=outputs.rrd,
        spawn=outputs.spawn,
        connect=outputs.connect,
        realtime=outputs.realtime,
    )
