"""Field data in: a CSV table of timestamped signals, as data loggers write it, into a log in
the project's format.

Times
-----
The time column holds ISO-8601 times (``2026-05-04T10:15:00.003333Z``; without a zone they
are read as UTC) or numbers in a unit: ``--time-unit s|ms|us|ns``, or, without it, inferred —
from the column's name (``time_ms``, ``t_ns``), from epoch magnitudes (1990–2100), or from
the one unit that gives a sample rate between :data:`RATE_RANGE_HZ` — with a warning saying
which; where two units fit, the unit must be given. A unit whose sample rate falls outside
:data:`RATE_RANGE_HZ` contradicts the data and is refused, naming the unit that fits. Decimal
numbers are converted to integer nanoseconds exactly (digit by digit, not through a float).
A time column that starts below 0 (a pre-trigger) is shifted to start at 0, with a note; the
shift is recorded in the log's ``source`` metadata. Every problem of the time column (empty,
not a number, NaN or infinite, beyond the int64 nanosecond range, not strictly increasing, a
units row) is one line naming the row, in the file's own line numbers.

Values
------
``--skip-rows N`` skips the N rows under the header (a units row); ``--scale KEY=FACTOR``
multiplies a signal's column (``--scale yaw_rate=0.0174533`` for a gyro in deg/s; KEY is a
``--map`` key or a column name); ``--resample HZ`` writes the signals on an even clock, as
``railsim replay --resample`` reads them (``replay.reader``: the states interpolated, the
torque and the truth held).
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Mapping, Sequence

import numpy as np
import polars as pl

from railsim.recording import Recorder
from railsim.recording.timing import clock_step_ns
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
from replay.reader import (
    HELD_SIGNALS,
    MapError,
    ReplayInputError,
    even_clock,
    resample,
    split_map_entry,
)

#: Nanoseconds per time unit.
TIME_UNITS = {"s": 1_000_000_000, "ms": 1_000_000, "us": 1_000, "ns": 1}
#: Sample rates a vehicle's data logger plausibly records at: a time unit that puts the
#: table's mean rate outside is refused (or, when inferring, not taken).
RATE_RANGE_HZ = (10.0, 100_000.0)
#: Epoch seconds of 1990-01-01 and 2100-01-01: a first time in this range, in some unit, is
#: an epoch time in that unit.
EPOCH_RANGE_S = (631_152_000, 4_102_444_800)
#: How much of the file is looked at for binary data.
SNIFF_BYTES = 65536


class FieldDataWarning(UserWarning):
    """A choice made for the user's data (a unit inferred, a start shifted): one line."""


def parse_csv_map(entries: list[str]) -> dict[str, str]:
    """``["yaw_rate=gyro_z", "rear.torque=tq_r"]`` → ``{"front.yaw_rate": "gyro_z", ...}``."""
    return dict(split_map_entry(entry, "COLUMN") for entry in entries)


def parse_scales(entries: Sequence[str]) -> dict[str, float]:
    """``["yaw_rate=0.0174533"]`` → ``{"yaw_rate": 0.0174533}`` (keys resolved later)."""
    out: dict[str, float] = {}
    for entry in entries:
        if "=" not in entry:
            raise ReplayInputError(f"--scale expects KEY=FACTOR, got {entry!r}")
        key, raw = (s.strip() for s in entry.split("=", 1))
        try:
            factor = float(raw)
        except ValueError:
            raise ReplayInputError(f"--scale {entry!r}: {raw!r} is not a number") from None
        if not math.isfinite(factor) or factor == 0:
            raise ReplayInputError(f"--scale {entry!r}: the factor must be finite and not 0")
        out[key] = factor
    return out


def _line(row: int, skip_rows: int) -> int:
    """The file line of data row ``row`` (0-based): after the header and the skipped rows."""
    return row + 2 + skip_rows


def read_table(csv: str | os.PathLike, skip_rows: int, time_column: str) -> pl.DataFrame:
    """The CSV file as a table of strings and numbers, the time column as text (to be read
    digit by digit); refuses what is not a text table."""
    where = os.fspath(csv)
    try:
        with open(csv, "rb") as f:
            head = f.read(SNIFF_BYTES)
    except OSError as exc:
        raise ReplayInputError(f"{where}: cannot read: {exc.strerror}") from None
    nul = head.find(b"\x00")
    if nul >= 0:
        raise ReplayInputError(f"{where}: not a text CSV file (a NUL byte at byte {nul})")
    try:
        head.decode("utf-8")
    except UnicodeDecodeError as exc:
        if exc.start < len(head) - 4:  # not just a character cut by the sniff
            raise ReplayInputError(
                f"{where}: not a UTF-8 text CSV file (byte {exc.start} is 0x{head[exc.start]:02x})"
            ) from None
    try:
        return pl.read_csv(
            csv,
            infer_schema_length=10000,
            skip_rows_after_header=skip_rows,
            schema_overrides={time_column: pl.String},
        )
    except (pl.exceptions.PolarsError, OSError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ReplayInputError(f"{where}: cannot read as CSV ({first[:200]})") from None


def _unit_from_name(column: str) -> str | None:
    for unit in ("ms", "us", "ns", "s"):
        if column.lower().endswith(f"_{unit}"):
            return unit
    return None


def _rate(t_ns: np.ndarray) -> float:
    """Mean sample rate, Hz (``inf`` for a zero span)."""
    span = int(t_ns[-1]) - int(t_ns[0])
    return (t_ns.size - 1) * 1e9 / span if span > 0 else math.inf


def _decimals(text: pl.Series, where: str, skip_rows: int):
    """Numbers as text into (negative, whole part, fraction to 12 digits) as int64 arrays,
    digit by digit, or the float of a number in exponent notation; refuses an empty value,
    text and a non-finite number, naming the line."""
    parts = text.str.extract_groups(r"^([+-]?)(\d*)(?:\.(\d*))?$").struct.unnest()
    sign, whole, frac = (parts[c] for c in parts.columns)
    plain = whole.is_not_null() & ((whole.str.len_chars() > 0) | frac.is_not_null())
    plain &= (whole.str.len_chars() > 0) | (frac.str.len_chars() > 0)
    floats: dict[int, float] = {}
    other = (~plain).arg_true().to_list()
    for k, value in zip(other, text.gather(other).cast(pl.Float64, strict=False), strict=True):
        shown = text[k]
        if shown is None or shown == "":
            raise ReplayInputError(f"{where}: line {_line(k, skip_rows)}: no time")
        if value is None:
            raise ReplayInputError(
                f"{where}: line {_line(k, skip_rows)}: time {shown!r} is neither a number nor "
                "an ISO-8601 time (a units row under the header? give --skip-rows 1)"
            )
        if not math.isfinite(value):
            raise ReplayInputError(
                f"{where}: line {_line(k, skip_rows)}: time {shown!r} is not finite"
            )
        floats[k] = value
    digits = whole.fill_null("").str.replace(r"^$", "0")
    too_long = (digits.str.len_chars() > 18).arg_true().to_list()
    w = digits.str.slice(0, 18).str.to_integer(strict=False).fill_null(0).to_numpy()
    f = frac.fill_null("").str.slice(0, 12).str.pad_end(12, "0").str.to_integer(strict=False)
    negative = (sign.fill_null("") == "-").to_numpy()
    return (
        negative,
        w.astype(np.int64),
        f.fill_null(0).to_numpy().astype(np.int64),
        floats,
        too_long,
    )


def _to_ns(parsed, factor: int) -> tuple[np.ndarray, int | None]:
    """The parsed numbers (:func:`_decimals`) in a unit of ``factor`` ns as int64 ns, and the
    first row beyond the int64 range (None if none)."""
    negative, whole, frac, floats, too_long = parsed
    over = whole > (2**63 - 1) // factor
    for k, value in floats.items():
        over[k] = abs(value) * factor >= 2**63
    for k in too_long:
        over[k] = True
    if over.any():
        return np.empty(0, np.int64), int(np.argmax(over))
    per = 10**12 // factor
    ns = whole * factor + (frac + per // 2) // per
    ns = np.where(negative, -ns, ns)
    for k, value in floats.items():
        ns[k] = round(value * factor)
    return ns, None


def parse_times(
    raw: pl.Series, column: str, unit: str | None, where: str, skip_rows: int
) -> tuple[np.ndarray, str]:
    """The time column as int64 ns, and how it was read (``"ISO-8601"`` or a unit).

    Raises ``ReplayInputError`` (one line naming the line of the file) for a value that is
    not a time and for a unit that contradicts the data; warns (:class:`FieldDataWarning`)
    when it infers the unit.
    """
    if raw.len() == 0:
        raise ReplayInputError(f"{where}: the table has no rows")
    text = raw.cast(pl.String).str.strip_chars()
    iso = text.str.contains(r"^\d{4}-\d{2}-\d{2}[T ]\d").fill_null(False)
    if iso.any():
        if unit is not None:
            raise ReplayInputError(
                f"--time-unit {unit}: the time column {column!r} holds ISO-8601 times, which "
                "carry their own unit; leave --time-unit out"
            )
        if not iso.all():
            k = int((~iso).arg_true()[0])
            raise ReplayInputError(
                f"{where}: line {_line(k, skip_rows)}: time {text[k]!r} is not an ISO-8601 "
                "time like the rows before it"
            )
        stamps = text.str.to_datetime(time_unit="ns", time_zone="UTC", strict=False)
        bad = stamps.is_null()
        if bad.any():
            k = int(bad.arg_true()[0])
            raise ReplayInputError(
                f"{where}: line {_line(k, skip_rows)}: {text[k]!r} is not a valid ISO-8601 time"
            )
        return stamps.dt.epoch("ns").to_numpy().astype(np.int64), "ISO-8601"
    if unit is not None and unit not in TIME_UNITS:
        raise MapError(f"--time-unit must be one of {', '.join(TIME_UNITS)}, got {unit!r}")
    named = _unit_from_name(column)
    if unit is not None and named is not None and unit != named:
        raise MapError(
            f"--time-unit {unit} contradicts the time column's name {column!r} ({named})"
        )
    parsed = _decimals(text, where, skip_rows)
    converted = {u: _to_ns(parsed, f) for u, f in TIME_UNITS.items()}
    by_unit = {u: t for u, (t, over) in converted.items() if over is None}
    lo, hi = RATE_RANGE_HZ
    fits = [u for u, t in by_unit.items() if t.size > 1 and lo <= _rate(t) <= hi]
    chosen, why = unit or named, "given" if unit else "from its name"
    if chosen is None:
        first = by_unit["ns"][0] if "ns" in by_unit else 0
        epoch = [
            u
            for u, f in TIME_UNITS.items()
            if EPOCH_RANGE_S[0] <= first * f / 1e9 <= EPOCH_RANGE_S[1]
        ]
        if len(epoch) == 1:
            chosen, why = epoch[0], "from its epoch magnitude"
        elif len(fits) == 1:
            chosen, why = fits[0], f"the one unit giving {lo:g}-{hi:g} Hz"
        else:
            rates = ", ".join(f"{u}: {_rate(t):.6g} Hz" for u, t in by_unit.items() if t.size > 1)
            raise ReplayInputError(
                f"{where}: the time column {column!r} names no unit and its values do not tell "
                f"it ({rates}); give --time-unit s|ms|us|ns"
            )
        warnings.warn(
            f"{where}: the time column {column!r} read in {chosen} ({why}); give --time-unit "
            "to say otherwise",
            FieldDataWarning,
            stacklevel=2,
        )
    t_ns, over = converted[chosen]
    if over is not None:
        raise ReplayInputError(
            f"{where}: line {_line(over, skip_rows)}: time {text[over]!r} in {chosen} is beyond "
            "the int64 nanosecond range"
        )
    if t_ns.size > 1 and not lo <= _rate(t_ns) <= hi:
        hint = f" ({fits[0]} gives {_rate(by_unit[fits[0]]):.3f} Hz)" if len(fits) == 1 else ""
        raise ReplayInputError(
            f"{where}: the time column {column!r} read in {chosen} ({why}) gives a sample rate "
            f"of {_rate(t_ns):.6g} Hz, outside {lo:g}-{hi:g} Hz: the unit contradicts the "
            f"data{hint}; give the right --time-unit"
        )
    return t_ns, chosen


def _numeric(table: pl.DataFrame, column: str, where: str, skip_rows: int) -> np.ndarray:
    series = table[column]
    if not series.dtype.is_numeric():
        values = series.cast(pl.Float64, strict=False)
        bad = values.is_null() & series.is_not_null()
        if bad.any():
            k = int(bad.arg_true()[0])
            raise ReplayInputError(
                f"{where}: line {_line(k, skip_rows)}: column {column!r} holds {series[k]!r}, "
                "not a number (a units row under the header? give --skip-rows 1)"
            )
        series = values
    return series.cast(pl.Float64).fill_null(np.nan).to_numpy()


def import_csv(
    csv: str | os.PathLike,
    out: str | os.PathLike,
    mapping: Mapping[str, str],
    *,
    time_column: str = "t_s",
    time_unit: str | None = None,
    skip_rows: int = 0,
    scales: Mapping[str, float] | None = None,
    resample_hz: float | None = None,
) -> dict[str, int]:
    """Write ``out`` (MCAP, the project's format) from a CSV file (see the module notes).

    Parameters
    ----------
    csv : the table; one row per sample.
    mapping : signal key → CSV column (see :func:`parse_csv_map`); ``front.yaw_rate`` and
        ``front.torque`` are required. Numeric columns not named in the map are kept too, as
        ``/field/<column>`` topics.
    time_column : the time column.
    time_unit : ``s``, ``ms``, ``us`` or ``ns`` for a numeric time column (None: inferred).
    skip_rows : rows under the header to skip (a units row).
    scales : factor per signal key or column name (``{"yaw_rate": 0.0174533}``).
    resample_hz : write the signals on an even clock at this rate.

    Returns
    -------
    Samples written per topic.

    Raises
    ------
    ReplayInputError : one line naming the file, line, column or option at fault.
    """
    where = os.fspath(csv)
    if isinstance(skip_rows, bool) or not isinstance(skip_rows, int) or skip_rows < 0:
        raise ReplayInputError(f"--skip-rows must be a whole number >= 0, got {skip_rows!r}")
    table = read_table(csv, skip_rows, time_column)
    if time_column not in table.columns:
        raise ReplayInputError(
            f"{where}: no time column {time_column!r} (columns: {', '.join(table.columns)}); "
            "name it with --time-column"
        )
    for key, column in mapping.items():
        if column not in table.columns:
            raise ReplayInputError(
                f"--map {key}={column}: no column {column!r} in {where} "
                f"(columns: {', '.join(table.columns)})"
            )
    for signal in REQUIRED_SIGNALS:
        if f"front.{signal}" not in mapping:
            raise ReplayInputError(f"import-csv needs --map {signal}=COLUMN (the front {signal})")
    factors = _scale_columns(scales or {}, mapping, table.columns)
    t_ns, read_as = parse_times(table[time_column], time_column, time_unit, where, skip_rows)
    steps = np.diff(t_ns)
    if np.any(steps <= 0):
        k = int(np.flatnonzero(steps <= 0)[0]) + 1
        raise ReplayInputError(
            f"{where}: line {_line(k, skip_rows)}: the time column {time_column!r} is not "
            "strictly increasing there"
        )
    shift = 0
    if t_ns[0] < 0:
        shift = -int(t_ns[0])
        t_ns = t_ns + shift
        warnings.warn(
            f"{where}: the time column starts at {-shift / 1e9:.6f} s (a pre-trigger): shifted "
            "to start at 0 (recorded as source.time_shift_ns in the log)",
            FieldDataWarning,
            stacklevel=2,
        )
    values = {
        name: _numeric(table, name, where, skip_rows) * factors.get(name, 1.0)
        for name in dict.fromkeys([*mapping.values(), *table.columns])
        if name != time_column and (name in mapping.values() or table[name].dtype.is_numeric())
    }
    clock = t_ns
    if resample_hz is not None:
        clock = even_clock(t_ns, resample_hz, f"{where}: {time_column}", int(t_ns[0]))
    held = {mapping[k] for k in mapping if k.split(".", 1)[1] in HELD_SIGNALS}
    slack = int(clock_step_ns(t_ns) // 2) if t_ns.size > 1 else 0

    def col(name: str) -> np.ndarray:
        if resample_hz is None:
            return values[name]
        return resample(clock, t_ns, values[name], hold=name in held, slack_ns=slack)

    counts: dict[str, int] = {}
    metadata = {
        "source": {
            "csv": os.path.basename(where),
            "time_column": time_column,
            "time_unit": read_as,
            "time_shift_ns": str(shift),
            "skip_rows": str(skip_rows),
            **{f"map.{k}": v for k, v in mapping.items()},
            **{f"scale.{c}": repr(f) for c, f in factors.items()},
            **({} if resample_hz is None else {"resample_hz": repr(float(resample_hz))}),
        }
    }
    with Recorder(out, metadata=metadata) as rec:

        def put(topic: str, columns: dict[str, np.ndarray]) -> None:
            rec.add_topic(topic, list(columns))
            rec.write(topic, clock, columns)
            counts[topic] = len(clock)

        nan = np.full(len(clock), np.nan)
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
        for name in values:
            if name not in used:
                put(f"/field/{_topic_name(name)}", {name: col(name)})
    return counts


def _scale_columns(
    scales: Mapping[str, float], mapping: Mapping[str, str], columns: Sequence[str]
) -> dict[str, float]:
    """Factors by column: a key is a ``--map`` signal key (``yaw_rate``, ``rear.torque``) or a
    column name."""
    out: dict[str, float] = {}
    for key, factor in scales.items():
        signal = key if "." in key else f"front.{key}"
        if signal in mapping:
            out[mapping[signal]] = factor
        elif key in columns:
            out[key] = factor
        else:
            raise ReplayInputError(
                f"--scale {key}: neither a mapped signal ({', '.join(mapping)}) nor a column "
                f"({', '.join(columns)})"
            )
    return out


def _topic_name(column: str) -> str:
    return "".join(c if c.isalnum() or c == "_" else "_" for c in column) or "column"
