"""Field data in: a CSV table of timestamped signals into a log in the project's format."""

from __future__ import annotations

import os
from collections.abc import Mapping

import numpy as np
import polars as pl

from railsim.recording import Recorder
from railsim.topics import (
    BODY,
    BODY_SIGNALS,
    BODY_STATES,
    REQUIRED_SIGNALS,
    STATES,
    TORQUE,
    TRUTH,
    TRUTH_SIGNALS,
    WHEELSET_SIGNALS,
    WHEELSETS,
    YAW_RATE,
)
from replay.reader import ReplayInputError, split_map_entry


def parse_csv_map(entries: list[str]) -> dict[str, str]:
    """``["yaw_rate=gyro_z", "rear.torque=tq_r"]`` → ``{"front.yaw_rate": "gyro_z", ...}``."""
    return dict(split_map_entry(entry, "COLUMN") for entry in entries)


def import_csv(
    csv: str | os.PathLike,
    out: str | os.PathLike,
    mapping: Mapping[str, str],
    *,
    time_column: str = "t_s",
) -> dict[str, int]:
    """Write ``out`` (MCAP, the project's format) from a CSV file.

    Parameters
    ----------
    csv : the table; one row per sample, a time column in seconds (``t_s``) or integer
        nanoseconds (a column whose name ends in ``_ns``).
    mapping : signal key → CSV column (see :func:`parse_csv_map`); ``front.yaw_rate`` and
        ``front.torque`` are required. Columns not named in the map are kept too, as
        ``/field/<column>`` topics.
    time_column : the time column.

    Returns
    -------
    Samples written per topic.
    """
    try:
        table = pl.read_csv(csv, infer_schema_length=10000)
    except (pl.exceptions.PolarsError, OSError) as exc:
        raise ReplayInputError(f"{csv}: cannot read as CSV ({str(exc).splitlines()[0]})") from None
    if time_column not in table.columns:
        raise ReplayInputError(
            f"{csv}: no time column {time_column!r} (columns: {', '.join(table.columns)}); "
            "name it with --time-column"
        )
    for key, column in mapping.items():
        if column not in table.columns:
            raise ReplayInputError(
                f"--map {key}={column}: no column {column!r} in {csv} "
                f"(columns: {', '.join(table.columns)})"
            )
    for signal in REQUIRED_SIGNALS:
        if f"front.{signal}" not in mapping:
            raise ReplayInputError(f"import-csv needs --map {signal}=COLUMN (the front {signal})")
    if table.height == 0:
        raise ReplayInputError(f"{csv}: the table has no rows")
    t = table[time_column].cast(pl.Float64).to_numpy()
    t_ns = t.astype(np.int64) if time_column.endswith("_ns") else np.round(t * 1e9).astype(np.int64)
    if np.any(np.diff(t_ns) <= 0):
        k = int(np.flatnonzero(np.diff(t_ns) <= 0)[0])
        raise ReplayInputError(
            f"{csv}: time column {time_column!r} is not strictly increasing at row {k + 2}"
        )

    def col(name: str) -> np.ndarray:
        return table[name].cast(pl.Float64).to_numpy()

    counts: dict[str, int] = {}
    metadata = {
        "source": {
            "csv": os.path.basename(os.fspath(csv)),
            "time_column": time_column,
            **{f"map.{k}": v for k, v in mapping.items()},
        }
    }
    with Recorder(out, metadata=metadata) as rec:

        def put(topic: str, columns: dict[str, np.ndarray]) -> None:
            rec.add_topic(topic, list(columns))
            rec.write(topic, t_ns, columns)
            counts[topic] = len(t_ns)

        nan = np.full(len(t_ns), np.nan)
        # the signal of each field of the states topic, in the topic's field order
        state_signals = [
            next(s for s, (spec, f) in WHEELSET_SIGNALS.items() if spec is STATES and f == field)
            for field in STATES.fields
        ]
        for ws in WHEELSETS:
            if f"{ws}.yaw_rate" in mapping:
                put(YAW_RATE.topic(ws), {YAW_RATE.fields[0]: col(mapping[f"{ws}.yaw_rate"])})
            if f"{ws}.torque" in mapping:
                put(TORQUE.topic(ws), {TORQUE.fields[0]: col(mapping[f"{ws}.torque"])})
            if any(f"{ws}.{s}" in mapping for s in state_signals):
                put(
                    STATES.topic(ws),
                    {
                        field: col(mapping[f"{ws}.{s}"]) if f"{ws}.{s}" in mapping else nan
                        for s, field in zip(state_signals, STATES.fields, strict=True)
                    },
                )
            if all(f"{ws}.{s}" in mapping for s in TRUTH_SIGNALS):
                put(
                    TRUTH.topic(ws),
                    {
                        field: col(mapping[f"{ws}.{s}"])
                        for s, field in zip(TRUTH_SIGNALS, TRUTH.fields, strict=True)
                    },
                )
        body = {
            BODY_SIGNALS[s][1]: col(mapping[f"{BODY}.{s}"])
            for s in BODY_SIGNALS
            if f"{BODY}.{s}" in mapping
        }
        if body:
            put(BODY_STATES.topic(BODY), body)
        used = set(mapping.values()) | {time_column}
        for name in table.columns:
            if name not in used and table[name].dtype.is_numeric():
                put(f"/field/{_topic_name(name)}", {name: col(name)})
    return counts


def _topic_name(column: str) -> str:
    return "".join(c if c.isalnum() or c == "_" else "_" for c in column) or "column"
