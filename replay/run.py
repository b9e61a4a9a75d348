"""``railsim replay``: a log in, an estimates table and a Rerun recording out."""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import polars as pl

from estimators import registry
from railsim.recording import read_attachments, read_events, read_metadata
from replay.engine import ReplayResult, ReplaySettings, estimator_settings_from_log, replay_streams
from replay.reader import Source, read_streams

SENSOR_COLUMNS = {
    "yaw_rate": "yaw_rate_rad_s",
    "lateral_displacement": "lateral_displacement_m",
    "lateral_velocity": "lateral_velocity_m_s",
    "yaw_angle": "yaw_angle_rad",
    "torque": "torque_N_m",
}


@dataclass(frozen=True)
class Outputs:
    """Where a replay writes: a parquet table and, optionally, a Rerun recording."""

    table: str | os.PathLike | None = None
    rrd: str | os.PathLike | None = None
    spawn: bool = False
    connect: str | None = None
    realtime: float | None = None


def log_config(path: str | os.PathLike) -> dict | None:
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
) -> ReplayResult:
    """Replay a log through the named estimators and write the outputs.

    The vehicle parameters and the re-design rate come from the log's configuration when it
    has one (a simulated run), otherwise the defaults (a field log); ``redesign_hz`` overrides.

    Raises
    ------
    ValueError : an unknown estimator (the message lists the registered ones), a missing
        channel or a bad topic map (see :func:`replay.reader.read_streams`).
    """
    for name in estimators:
        registry.resolve(name)
    streams = read_streams(path, mapping=mapping, start_s=start_s, end_s=end_s)
    from_log = estimator_settings_from_log(log_config(path))
    if redesign_hz is not None:
        from_log["redesign_hz"] = redesign_hz
    settings = ReplaySettings(estimators=tuple(estimators), **from_log)
    result = replay_streams(streams, settings, progress=progress)
    if outputs.table is not None:
        result.table.write_parquet(outputs.table)
    if outputs.rrd is not None or outputs.spawn or outputs.connect:
        write_rerun(path, result, outputs)
    return result


def sensors_frame(result: ReplayResult) -> pl.DataFrame:
    s = result.streams
    frames = []
    for ws in s.wheelsets:
        cols = {"t_ns": s.t_ns, "wheelset": [ws] * len(s.t_ns)}
        for signal, column in SENSOR_COLUMNS.items():
            if s.has(f"{ws}.{signal}"):
                cols[column] = s.signals[f"{ws}.{signal}"]
        frames.append(pl.DataFrame(cols))
    return pl.concat(frames, how="diagonal")


def write_rerun(path: str | os.PathLike, result: ReplayResult, outputs: Outputs) -> None:
    """The replay as a Rerun recording (``replay.rerun_sink`` is the only Rerun adapter)."""
    from replay.rerun_sink import ESTIMATE_COLUMNS, RerunSources, write_recording

    table = result.table
    truth = None
    if "f11_N" in table.columns:
        truth = table.filter(pl.col("estimator") == table["estimator"][0]).select(
            "t_ns", "wheelset", "f11_N", "f22_N", "conicity"
        )
    estimates = table.select(*ESTIMATE_COLUMNS, "implied_torque_N_m")
    recorded = read_events(path)
    sources = RerunSources(
        run_name=os.path.splitext(os.path.basename(os.fspath(path)))[0],
        t0_ns=result.streams.t0_ns,
        estimates=estimates,
        truth=truth,
        sensors=sensors_frame(result),
        events=recorded + result.events,
        metadata={k: v for k, v in read_metadata(path).items()},
    )
    write_recording(
        sources,
        rrd=outputs.rrd,
        spawn=outputs.spawn,
        connect=outputs.connect,
        realtime=outputs.realtime,
    )
