"""``railsim replay``: a log in, an estimates table and a Rerun recording out."""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import json
import os
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import polars as pl

from estimators import registry
from estimators.structured import REQUIRED_BODY_SIGNALS, REQUIRED_SIGNALS
from estimators.tolerance import check_tolerances
from railsim.outputs import AtomicOutput, write_parquet
from railsim.recording import (
    LogSource,
    LogTruncatedWarning,
    OpenLog,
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
from replay.vehicle import flatten, noise_of, resolve

#: Sensor signal -> its column in the tables and plots (the field it is recorded in).
SENSOR_COLUMNS = {signal: field_of(signal) for signal in SENSOR_SIGNALS}
#: The paper's estimators: replayed by default whatever the log holds (they read ψ̇ and u).
PAPER_ESTIMATORS = ("lse", "lae", "lae-vff")
#: Replayed by default too when the log has every state they read: the fused estimator (the
#: structured regression and the EKF combined, the one that holds across the operating
#: envelope, docs/results/envelope) and the structured estimator tuned for tracking
#: (docs/structured.md).
STATE_ESTIMATORS = ("fused", "structured-vff-fast")
#: Key of the estimates table's (parquet) metadata that holds what the replay assumed.
TABLE_METADATA_KEY = "railsim.replay"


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


def default_estimators(streams: Streams) -> tuple[tuple[str, ...], str]:
    """The estimators a replay runs when none is named, and one line saying why: the paper's
    three always, :data:`STATE_ESTIMATORS` when every wheelset (and, for Model 2, the body)
    has the states they read."""
    needed = [f"{ws}.{s}" for ws in streams.wheelsets for s in REQUIRED_SIGNALS]
    if len(streams.wheelsets) > 1:
        needed += [f"body.{s}" for s in REQUIRED_BODY_SIGNALS]
    missing = [key for key in needed if not streams.has(key)]
    if not missing:
        return PAPER_ESTIMATORS + STATE_ESTIMATORS, (
            f"estimators (default): the paper's {', '.join(PAPER_ESTIMATORS)}, and "
            f"{', '.join(STATE_ESTIMATORS)} as the log has the states they read"
        )
    return PAPER_ESTIMATORS, (
        f"estimators (default): the paper's {', '.join(PAPER_ESTIMATORS)}; "
        f"{', '.join(STATE_ESTIMATORS)} left out: the log has no {', '.join(missing)} "
        "(map them with --map, or name estimators with --estimator)"
    )


def replay_log(
    path: str | os.PathLike,
    *,
    estimators: Sequence[str] | None = None,
    mapping: Mapping[str, Source] | None = None,
    start_s: float | None = None,
    end_s: float | None = None,
    redesign_hz: float | None = None,
    outputs: Outputs = Outputs(),
    progress: Callable[[int, int], None] | None = None,
    window_s: float | None = None,
    time_source: str = "log",
    resample_hz: float | None = None,
    vehicle: Mapping[str, float] | None = None,
    tolerance: Mapping[str, object] | None = None,
) -> ReplayResult:
    """Replay a log through the named estimators and write the outputs.

    The vehicle parameters and the re-design rate come from the log's configuration when it
    has one (a simulated run), otherwise the defaults (a field log, with a ``warning`` event
    naming the defaults used); ``vehicle`` replaces keys of either
    (:mod:`replay.vehicle`: ``{"vehicle.wheelset.mass_kg": 1300.0}``), ``redesign_hz`` the
    re-design rate. Without ``estimators``, :func:`default_estimators` chooses, and a
    ``note`` event says which. ``tolerance`` (``{"wheelset.mass_kg": "5%"}``,
    :mod:`estimators.tolerance`) says how well the vehicle parameters are known: every
    estimator's standard errors widen by the bias it allows.

    With ``window_s`` the log is streamed: read, replayed and written ``window_s`` seconds at
    a time (:func:`replay.reader.iter_streams`, :class:`replay.engine.Replayer`), so memory
    stays flat whatever the log's length; the result then holds no table (it is in the
    outputs), and the parquet table's rows come window by window (estimator, wheelset, time
    within each). The numbers are those of the in-memory replay. The outputs appear only once
    complete: the table and the ``.rrd`` are written to ``NAME.tmp`` and renamed at the
    end (:class:`railsim.outputs.AtomicOutput`); a failure or an interrupt removes them and
    leaves what was at their paths as it was. The table's
    parquet metadata ``railsim.replay`` (JSON) records the vehicle, the estimators, the time
    source, the resample rate and the tolerances used.

    Raises
    ------
    ValueError : an unknown estimator (the message lists the registered ones), a missing
        channel or a bad topic map (see :func:`replay.reader.read_streams`), a bad vehicle
        key or value (:class:`replay.vehicle.VehicleInputError`), a bad tolerance
        (:class:`estimators.tolerance.ToleranceError`).
    """
    for name in estimators or ():
        registry.resolve(name)
    given = dict(vehicle or {})
    tolerances = check_tolerances(tolerance)

    with OpenLog(path) as log:  # opened once for everything the replay reads

        def settings(first: Streams) -> tuple[ReplaySettings, list[dict[str, Any]], dict]:
            # after the first read, so that damage in the samples is named by the sample reader
            from_log = estimator_settings_from_log(log_config(log))
            chosen, source, defaulted = resolve(from_log.pop("vehicle", None), given)
            noise = noise_of(from_log.pop("sensor_noise", None), given)
            if noise is not None:
                from_log["sensor_noise"] = noise
            if redesign_hz is not None:
                from_log["redesign_hz"] = redesign_hz
            notes: list[dict[str, Any]] = []
            names = tuple(estimators) if estimators else None
            if names is None:
                names, why = default_estimators(first)
                notes.append(_event(first, "note", why))
            if defaulted:
                values = ", ".join(f"{k}={v:g}" for k, v in defaulted.items())
                notes.append(
                    _event(
                        first,
                        "warning",
                        f"{log.path} has no vehicle description (no config.json): replaying "
                        f"with the default {values}; give --vehicle FILE.toml or --param "
                        "KEY=VALUE, and --tolerance KEY=FRACTION for how well you know them",
                    )
                )
            record = {
                "vehicle": flatten(chosen),
                "vehicle_source": source,
                "sensor_noise": (
                    dataclasses.asdict(from_log["sensor_noise"])
                    if "sensor_noise" in from_log
                    else None
                ),
                "estimators": list(names),
                "time_source": time_source,
                "resample_hz": resample_hz,
                "sample_rate_hz": first.sample_rate_hz,
                "tolerance": tolerances,
            }
            replay = ReplaySettings(
                estimators=names, vehicle=chosen, tolerance=tolerances, **from_log
            )
            return replay, notes, {TABLE_METADATA_KEY: json.dumps(record)}

        read = {"mapping": mapping, "start_s": start_s, "end_s": end_s}
        read |= {"time_source": time_source, "resample_hz": resample_hz}
        if window_s is not None:
            windows = iter_streams(log, window_s=window_s, **read)
            first = next(windows)
            replay, notes, metadata = settings(first)
            result = _replay_windows(log, replay, first, windows, outputs, progress, metadata)
            result.events[:0] = notes
            return result
        streams = read_streams(log, **read)
        replay, notes, metadata = settings(streams)
        result = replay_streams(streams, replay, progress=progress)
        result.events[:0] = notes
        with contextlib.ExitStack() as stack:
            if outputs.table is not None:
                table = stack.enter_context(AtomicOutput(outputs.table))
                write_parquet(result.table, table.partial, metadata)
            if outputs.rrd is not None or outputs.spawn or outputs.connect:
                write_rerun(log, result, outputs)
        return result


def _event(streams: Streams, kind: str, message: str) -> dict[str, Any]:
    """An event of the replay at its first sample (not tied to a wheelset or estimator)."""
    return {"t_ns": int(streams.t_ns[0]), "kind": kind, "wheelset": None, "message": message}


def _replay_windows(
    log: OpenLog,
    settings: ReplaySettings,
    first: Streams,
    windows: Iterator[Streams],
    outputs: Outputs,
    progress: Callable[[int, int], None] | None,
    metadata: Mapping[str, str],
) -> ReplayResult:
    import pyarrow.parquet as pq

    replayer = Replayer(settings, first.wheelsets, first.sample_rate_hz)
    total = first.total_samples * len(settings.estimators)
    table_output = None
    parquet = None
    rerun = None
    recorded: list[dict[str, Any]] = []
    events: list[dict[str, Any]] = []
    rows = 0
    try:
        table_output = None if outputs.table is None else AtomicOutput(outputs.table)
        partial = None if table_output is None else table_output.partial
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
                        arrow.schema.with_metadata(dict(metadata)),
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
        if table_output is not None:
            table_output.commit()
    except BaseException as exc:
        if parquet is not None:
            parquet.close()
        if table_output is not None:
            table_output.__exit__(type(exc), exc, None)
        if rerun is not None:
            rerun.abort(exc)
        raise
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


def _rerun_estimates(table: pl.DataFrame) -> pl.DataFrame:
    """The estimates' columns the Rerun sink draws, standard errors included (their bands)."""
    from replay.rerun_sink import ESTIMATE_COLUMNS, STANDARD_ERROR_COLUMNS

    errors = [c for c in STANDARD_ERROR_COLUMNS if c in table.columns]
    return table.select(*ESTIMATE_COLUMNS, "implied_torque_N_m", "valid", *errors)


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
        valid=True,
    )


def _send_window(rerun, window: Streams | None, table: pl.DataFrame | None, events) -> None:
    """One window to the Rerun writer (None, None: only the closing events)."""
    if window is None:
        rerun.send(None, None, None, events)
        return
    rerun.send(
        _rerun_estimates(table),
        _truth_frame(table),
        sensors_frame(window),
        events,
    )


def write_rerun(log: OpenLog, result: ReplayResult, outputs: Outputs) -> None:
    """The replay as a Rerun recording (``replay.rerun_sink`` is the only Rerun adapter)."""
    from replay.rerun_sink import RerunSources, write_recording

    table = result.table
    truth = _truth_frame(table)
    estimates = _rerun_estimates(table)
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
