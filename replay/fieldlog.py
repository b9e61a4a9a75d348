"""Field data in: a CSV table of timestamped signals into a log in the project's format."""

from __future__ import annotations

import os
from collections.abc import Mapping

import numpy as np
import polars as pl

from railsim.recording import Recorder
from replay.reader import BODY_SIGNALS, REQUIRED, ReplayInputError, split_map_entry

STATE_FIELDS = ("lateral_velocity_m_s", "lateral_displacement_m", "yaw_angle_rad")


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
    for signal in REQUIRED:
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
        for ws in ("front", "rear"):
            if f"{ws}.yaw_rate" in mapping:
                put(f"/{ws}/yaw_rate", {"yaw_rate_rad_s": col(mapping[f"{ws}.yaw_rate"])})
            if f"{ws}.torque" in mapping:
                put(f"/{ws}/torque", {"torque_N_m": col(mapping[f"{ws}.torque"])})
            states = {
                f: (col(mapping[f"{ws}.{s}"]) if f"{ws}.{s}" in mapping else nan)
                for s, f in zip(
                    ("lateral_velocity", "lateral_displacement", "yaw_angle"),
                    STATE_FIELDS,
                    strict=True,
                )
            }
            if any(
                f"{ws}.{s}" in mapping
                for s in ("lateral_velocity", "lateral_displacement", "yaw_angle")
            ):
                put(f"/{ws}/states", states)
            if all(f"{ws}.{s}" in mapping for s in ("f11", "f22", "conicity")):
                put(
                    f"/{ws}/truth",
                    {
                        "f11_N": col(mapping[f"{ws}.f11"]),
                        "f22_N": col(mapping[f"{ws}.f22"]),
                        "conicity": col(mapping[f"{ws}.conicity"]),
                    },
                )
        body = {
            f"{s}{_unit(s)}": col(mapping[f"body.{s}"])
            for s in BODY_SIGNALS
            if f"body.{s}" in mapping
        }
        if body:
            put("/body/states", body)
        used = set(mapping.values()) | {time_column}
        for name in table.columns:
            if name not in used and table[name].dtype.is_numeric():
                put(f"/field/{_topic_name(name)}", {name: col(name)})
    return counts


def _unit(signal: str) -> str:
    return {
        "lateral_velocity": "_m_s",
        "lateral_displacement": "_m",
        "yaw_rate": "_rad_s",
        "yaw_angle": "_rad",
    }[signal]


def _topic_name(column: str) -> str:
    return "".join(c if c.isalnum() or c == "_" else "_" for c in column) or "column"
