"""Rerun sink: one replay's estimates, truth, sensors, events and metadata as a Rerun recording.

This is the only module of the project that imports ``rerun`` (rerun-sdk 0.41). Everything
else hands it plain numpy / polars data in a :class:`RerunSources`.

Every time series is one entity, sent with ``send_columns`` (one call per ``CHUNK_ROWS`` rows,
never one per sample) on the ``sim_time`` duration timeline: ``sim_time = t_ns - t0_ns`` as
``timedelta64[ns]`` (plain integers would be read as seconds). Each series gets its name,
colour and width once, as a static ``SeriesLines``. The blueprint is built in one place,
:func:`_blueprint`. Entity paths and the layout are documented in ``docs/rerun.md``.
"""

from __future__ import annotations

import socket
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np
import polars as pl
import rerun as rr
import rerun.blueprint as rrb

TIMELINE = "sim_time"
SPAWN_PORT = 9876
SPAWN_URL = f"rerun+http://127.0.0.1:{SPAWN_PORT}/proxy"
#: Most rows per ``send_columns`` call, so per chunk. Chunks of ~130k rows (~3 MB) write 2×
#: faster than one chunk per series (1 h at 300 Hz: 6 s against 14 s) and suit the viewer.
CHUNK_ROWS = 2**17
#: Wall-clock length of one paced slice when ``realtime`` is given, s.
SLICE_WALL_S = 0.1
#: Longest wait for the viewers to take all the data, s. An unreachable viewer is not always
#: reported early: a flush without a bound can then wait forever. (1 h of 300 Hz data, ~58M
#: scalars, takes ~17 s to a local gRPC server.)
GRPC_FLUSH_TIMEOUT_S = 120.0

ESTIMATE_COLUMNS = (
    "t_ns",
    "wheelset",
    "estimator",
    "f11_hat_N",
    "f22_hat_N",
    "f_wheel_hat_N",
    "conicity_hat",
    "gain_norm",
)
TRUTH_COLUMNS = ("t_ns", "wheelset", "f11_N", "f22_N", "conicity")
#: Sensor channel -> plot title.
SENSOR_SIGNALS = {
    "yaw_rate_rad_s": "yaw rate ψ̇ [rad/s]",
    "lateral_displacement_m": "lateral displacement y [m]",
    "lateral_velocity_m_s": "lateral velocity ẏ [m/s]",
    "yaw_angle_rad": "yaw angle ψ [rad]",
}
TORQUE = "torque_N_m"
IMPLIED_TORQUE = "implied_torque_N_m"
EVENT_KEYS = ("t_ns", "kind", "wheelset", "message")
#: TextLog level per event kind; any other kind is INFO.
EVENT_LEVELS = {"guard": "WARN", "warning": "WARN", "fault": "ERROR", "redesign": "INFO"}
WHEELSET_ORDER = ("front", "rear")

TRUTH_COLOR = (230, 230, 230)
#: Estimator colours, in order of first appearance in the estimates (tab10 without grey).
PALETTE = (
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (188, 189, 34),
    (23, 190, 207),
)
TRUTH_WIDTH = 3.0
LINE_WIDTH = 1.5


@dataclass(frozen=True)
class Parameter:
    """One estimated contact parameter: its entity name, columns and plot title."""

    key: str
    estimate: str
    truth: str
    title: str


PARAMETERS = (
    Parameter("f_wheel", "f_wheel_hat_N", "f_wheel_N", "f_wheel [N]"),
    Parameter("conicity", "conicity_hat", "conicity", "conicity λ [-]"),
    Parameter("f11", "f11_hat_N", "f11_N", "f11 [N]"),
    Parameter("f22", "f22_hat_N", "f22_N", "f22 [N]"),
)


@dataclass(frozen=True)
class RerunSources:
    """Everything one replay contributes to a Rerun recording.

    Parameters
    ----------
    run_name : recording name shown in the viewer.
    t0_ns : the log's first timestamp, int ns; ``sim_time = t_ns - t0_ns``.
    estimates : tidy table, one row per (t_ns, wheelset, estimator): ``t_ns`` (int64 ns),
        ``wheelset``, ``estimator`` (str), ``f11_hat_N``, ``f22_hat_N``, ``f_wheel_hat_N`` (N),
        ``conicity_hat`` (-), ``gain_norm`` (-); optional ``implied_torque_N_m`` (N m).
    truth : ``t_ns``, ``wheelset``, ``f11_N``, ``f22_N``, ``conicity``, optional ``f_wheel_N``;
        ``None`` for a field log without truth.
    sensors : ``t_ns``, ``wheelset`` and any of ``yaw_rate_rad_s``, ``lateral_displacement_m``,
        ``lateral_velocity_m_s``, ``yaw_angle_rad``, ``torque_N_m``.
    events : dicts with ``t_ns``, ``kind`` (``"redesign"``, ``"guard"``, ``"fault"``, …),
        ``wheelset`` and ``message``.
    metadata : MCAP metadata records, ``name -> {key: value}``.

    Raises
    ------
    ValueError
        If a required column or event key is missing, naming it.
    """

    run_name: str
    t0_ns: int
    estimates: pl.DataFrame
    truth: pl.DataFrame | None
    sensors: pl.DataFrame
    events: Sequence[Mapping[str, object]]
    metadata: Mapping[str, Mapping[str, str]]

    def __post_init__(self) -> None:
        _require_columns("estimates", self.estimates, ESTIMATE_COLUMNS)
        _require_columns("sensors", self.sensors, ("t_ns", "wheelset"))
        if self.truth is not None:
            _require_columns("truth", self.truth, TRUTH_COLUMNS)
        for i, event in enumerate(self.events):
            missing = [k for k in EVENT_KEYS if k not in event]
            if missing:
                raise ValueError(
                    f"events[{i}] lacks key(s) {missing}; each needs {list(EVENT_KEYS)}"
                )


def _require_columns(table: str, frame: pl.DataFrame, columns: Sequence[str]) -> None:
    missing = [c for c in columns if c not in frame.columns]
    if missing:
        raise ValueError(f"{table} lacks column(s) {missing}; it has {frame.columns}")


@dataclass(frozen=True, eq=False)
class Series:
    """One time-series entity: sorted times (int ns, absolute) and values, with its style."""

    path: str
    t_ns: np.ndarray
    values: np.ndarray
    name: str
    color: tuple[int, int, int]
    width: float


@dataclass(frozen=True, eq=False)
class Events:
    """The event log: sorted times (int ns, absolute), TextLog texts and levels."""

    t_ns: np.ndarray
    text: list[str]
    level: list[str]


def write_recording(
    sources: RerunSources,
    *,
    rrd: str | Path | None = None,
    spawn: bool = False,
    connect: str | None = None,
    application_id: str = "railsim",
    realtime: float | None = None,
    strict: bool = False,
) -> None:
    """Turn one replay into a Rerun recording with its blueprint.

    Parameters
    ----------
    sources : the data, see :class:`RerunSources`.
    rrd : write the recording to this ``.rrd`` file (overwritten); the file is complete, footer
        included, when the function returns.
    spawn : spawn a viewer on port 9876 (or reuse the one there) and stream to it.
    connect : stream to a running viewer or server at this gRPC URL,
        e.g. ``"rerun+http://127.0.0.1:9876/proxy"``.
    application_id : Rerun application id; the blueprint applies to every recording of it.
    realtime : if given, send the data in time-ordered slices of ``SLICE_WALL_S`` wall seconds,
        paced so the viewer fills at ``realtime`` × wall clock (1.0 = wall clock); otherwise
        everything at once.
    strict : raise on any non-loggable data instead of warning (Rerun strict mode).

    Raises
    ------
    ValueError
        If no output is given, or ``realtime`` is not a positive finite number.
    ConnectionError
        If nothing listens at ``connect``, or the spawned viewer did not start listening (no
        display, say), both raised before anything is written; or if a viewer did not take all
        the data within ``GRPC_FLUSH_TIMEOUT_S`` (the ``.rrd``, if any, is still complete).
    """
    if rrd is None and not spawn and connect is None:
        raise ValueError("write_recording needs an output: rrd=PATH, spawn=True or connect=URL")
    if realtime is not None and not (np.isfinite(realtime) and realtime > 0):
        raise ValueError(f"realtime must be a positive rate (1.0 = wall clock), got {realtime!r}")
    if connect is not None:
        _check_listening(connect, "no Rerun viewer or server listening")

    wheelsets = _wheelsets(sources)
    estimators = _estimators(sources)
    colors = {name: PALETTE[i % len(PALETTE)] for i, name in enumerate(estimators)}
    estimates = _groups(sources.estimates, ("wheelset", "estimator"))
    sensors = _groups(sources.sensors, ("wheelset",))
    truth = (
        {} if sources.truth is None else _groups(_with_f_wheel_truth(sources.truth), ("wheelset",))
    )
    series = [
        *_parameter_series(estimates, truth, colors),
        *_sensor_series(sensors, wheelsets),
        *_torque_series(sensors, estimates, colors),
        *_gain_series(estimates, colors),
    ]
    events = _events(sources)
    signals = [s for s in SENSOR_SIGNALS if s in sources.sensors.columns]
    blueprint = _blueprint(wheelsets, signals, follow=realtime is not None)

    with _strict_mode(strict):
        rec = rr.RecordingStream(application_id)
        try:
            if spawn:
                rr.spawn(
                    port=SPAWN_PORT, connect=False, executable_path=_rerun_cli(), recording=rec
                )
                _check_listening(
                    SPAWN_URL, "the spawned Rerun viewer is not listening (no display?)"
                )
            rec.set_sinks(*_sinks(rrd, spawn, connect))
            rec.send_blueprint(blueprint)
            _send_run(rec, sources, wheelsets, estimators, strict)
            for s in series:
                _send_style(rec, s, strict)
            for lo_ns, hi_ns in _slices(sources.t0_ns, series, events, realtime):
                for s in series:
                    _send_series(rec, s, sources.t0_ns, lo_ns, hi_ns, strict)
                _send_events(rec, events, sources.t0_ns, lo_ns, hi_ns, strict)
            _flush(rec, streaming=spawn or connect is not None)
        finally:
            rec.disconnect()


def _flush(rec: rr.RecordingStream, *, streaming: bool) -> None:
    """Wait until every sink has the data. A file always drains; a gRPC sink whose viewer cannot
    be reached may make an unbounded flush wait forever, so bound it and say why it failed."""
    if not streaming:
        rec.flush()
        return
    try:
        rec.flush(timeout_sec=GRPC_FLUSH_TIMEOUT_S)
    except RuntimeError as e:
        raise ConnectionError(f"could not stream the recording to the Rerun viewer: {e}") from e


def _check_listening(url: str, who: str) -> None:
    """Fail fast when nothing accepts connections at ``url``'s host and port."""
    parts = urlsplit(url)
    if parts.hostname is None or parts.port is None:
        return
    try:
        socket.create_connection((parts.hostname, parts.port), timeout=2.0).close()
    except OSError as e:
        raise ConnectionError(f"{who} at {url}: {e}") from e


@contextmanager
def _strict_mode(strict: bool) -> Iterator[None]:
    """Rerun strict mode for the duration of the block (archetype builders read it globally)."""
    if not strict:
        yield
        return
    previous = rr.strict_mode()
    rr.set_strict_mode(True)
    try:
        yield
    finally:
        rr.set_strict_mode(previous)


def _rerun_cli() -> str | None:
    """The ``rerun`` executable next to this interpreter (a venv's bin/), else ``None`` (PATH)."""
    candidate = Path(sys.executable).with_name("rerun")
    return str(candidate) if candidate.exists() else None


def _sinks(rrd: str | Path | None, spawn: bool, connect: str | None) -> list[object]:
    urls = ([SPAWN_URL] if spawn else []) + ([connect] if connect is not None else [])
    sinks: list[object] = [rr.FileSink(Path(rrd))] if rrd is not None else []
    return sinks + [rr.GrpcSink(url) for url in dict.fromkeys(urls)]


# --- what is logged ---------------------------------------------------------------------------


def _wheelsets(sources: RerunSources) -> list[str]:
    """Wheelsets present anywhere: front, rear first, then any others in order of appearance."""
    frames = [sources.estimates, sources.sensors]
    if sources.truth is not None:
        frames.append(sources.truth)
    seen = pl.concat([f.select(pl.col("wheelset").cast(pl.String)) for f in frames])
    found = seen.get_column("wheelset").unique(maintain_order=True).to_list()
    return [w for w in WHEELSET_ORDER if w in found] + [w for w in found if w not in WHEELSET_ORDER]


def _estimators(sources: RerunSources) -> list[str]:
    """Estimator names in order of first appearance (this order fixes their colours)."""
    return sources.estimates.get_column("estimator").unique(maintain_order=True).to_list()


def _path(*parts: str) -> str:
    """An entity path with each part escaped (estimator names such as ``LAE+VFF``)."""
    return str(rr.new_entity_path(list(parts)))


Groups = dict[tuple[str, ...], pl.DataFrame]


def _groups(frame: pl.DataFrame, keys: Sequence[str]) -> Groups:
    """``frame`` split by ``keys`` (in order of appearance), each group sorted by ``t_ns``."""
    parts = frame.partition_by(list(keys), as_dict=True, maintain_order=True)
    return {key: group.sort("t_ns", maintain_order=True) for key, group in parts.items()}


def _column(group: pl.DataFrame, column: str) -> tuple[np.ndarray, np.ndarray]:
    """Times and values of one column, without null/NaN rows (no sample, no point)."""
    valid = group.select("t_ns", column).filter(
        pl.col(column).is_not_null() & pl.col(column).cast(pl.Float64).is_not_nan()
    )
    return (
        valid.get_column("t_ns").cast(pl.Int64).to_numpy(),
        valid.get_column(column).cast(pl.Float64).to_numpy(),
    )


def _series(
    path: str,
    group: pl.DataFrame,
    column: str,
    name: str,
    color: tuple[int, int, int],
    width: float,
) -> list[Series]:
    t_ns, values = _column(group, column)
    return [Series(path, t_ns, values, name, color, width)] if len(t_ns) else []


def _parameter_series(
    estimates: Groups, truth: Groups, colors: Mapping[str, tuple[int, int, int]]
) -> list[Series]:
    """``/params/<parameter>/<wheelset>/<estimator>`` and ``…/truth``."""
    out = []
    for (wheelset, estimator), group in estimates.items():
        for p in PARAMETERS:
            path = _path("params", p.key, wheelset, estimator)
            out += _series(path, group, p.estimate, estimator, colors[estimator], LINE_WIDTH)
    for (wheelset,), group in truth.items():
        for p in PARAMETERS:
            if p.truth in group.columns:
                path = _path("params", p.key, wheelset, "truth")
                out += _series(path, group, p.truth, "truth", TRUTH_COLOR, TRUTH_WIDTH)
    return out


def _with_f_wheel_truth(truth: pl.DataFrame) -> pl.DataFrame:
    """Truth with ``f_wheel_N``: given, or f11 where the paper's f11 = f22 holds on every row."""
    if "f_wheel_N" in truth.columns or not (truth["f11_N"] == truth["f22_N"]).all():
        return truth
    return truth.with_columns(f_wheel_N=pl.col("f11_N"))


def _sensor_series(sensors: Groups, wheelsets: Sequence[str]) -> list[Series]:
    """``/sensors/<wheelset>/<signal>``, one colour per wheelset."""
    out = []
    for (wheelset,), group in sensors.items():
        color = PALETTE[wheelsets.index(wheelset) % len(PALETTE)]
        for signal in (s for s in SENSOR_SIGNALS if s in group.columns):
            path = _path("sensors", wheelset, signal)
            out += _series(path, group, signal, wheelset, color, LINE_WIDTH)
    return out


def _torque_series(
    sensors: Groups, estimates: Groups, colors: Mapping[str, tuple[int, int, int]]
) -> list[Series]:
    """``/control/<wheelset>/torque/recorded`` and the torque each estimator's LQR implies."""
    out = []
    for (wheelset,), group in sensors.items():
        if TORQUE in group.columns:
            path = _path("control", wheelset, "torque", "recorded")
            out += _series(path, group, TORQUE, "recorded", TRUTH_COLOR, TRUTH_WIDTH)
    for (wheelset, estimator), group in estimates.items():
        if IMPLIED_TORQUE in group.columns:
            path = _path("control", wheelset, "torque", estimator)
            out += _series(path, group, IMPLIED_TORQUE, estimator, colors[estimator], LINE_WIDTH)
    return out


def _gain_series(estimates: Groups, colors: Mapping[str, tuple[int, int, int]]) -> list[Series]:
    """``/control/<wheelset>/gain_norm/<estimator>``: ‖K‖ of the LQR each estimate implies."""
    out = []
    for (wheelset, estimator), group in estimates.items():
        path = _path("control", wheelset, "gain_norm", estimator)
        out += _series(path, group, "gain_norm", estimator, colors[estimator], LINE_WIDTH)
    return out


def _events(sources: RerunSources) -> Events:
    """``/events``: ``"<wheelset> <kind>: <message>"`` at the level its kind maps to."""
    ordered = sorted(sources.events, key=lambda e: int(e["t_ns"]))
    return Events(
        t_ns=np.array([int(e["t_ns"]) for e in ordered], dtype=np.int64),
        text=[_event_text(e) for e in ordered],
        level=[EVENT_LEVELS.get(str(e["kind"]), "INFO") for e in ordered],
    )


def _event_text(event: Mapping[str, object]) -> str:
    prefix = f"{event['wheelset']} " if event["wheelset"] else ""
    return f"{prefix}{event['kind']}: {event['message']}"


def _metadata_markdown(
    sources: RerunSources, wheelsets: Sequence[str], estimators: Sequence[str]
) -> str:
    """``/run/metadata``: the run in one line, then one table per MCAP metadata record."""
    lines = [
        f"# {sources.run_name}",
        "",
        f"wheelsets: {', '.join(wheelsets) or '—'} · estimators: {', '.join(estimators) or '—'} · "
        f"truth: {'yes' if sources.truth is not None else 'no'} · t0_ns: {sources.t0_ns}",
    ]
    for name, record in sources.metadata.items():
        lines += ["", f"## {name}", "", "| key | value |", "| --- | --- |"]
        lines += [f"| {_cell(k)} | {_cell(v)} |" for k, v in record.items()]
    return "\n".join(lines) + "\n"


def _cell(value: object) -> str:
    return str(value).replace("|", "\\|").replace("\n", " ")


# --- sending ----------------------------------------------------------------------------------


def _send_run(
    rec: rr.RecordingStream,
    sources: RerunSources,
    wheelsets: Sequence[str],
    estimators: Sequence[str],
    strict: bool,
) -> None:
    """Recording name, one property per metadata record, and the metadata document (static)."""
    rec.send_recording_name(sources.run_name)
    for name, record in sources.metadata.items():
        if record:
            rec.send_property(name, rr.AnyValues(**{str(k): str(v) for k, v in record.items()}))
    document = rr.TextDocument(
        _metadata_markdown(sources, wheelsets, estimators), media_type=rr.MediaType.MARKDOWN
    )
    rec.log("/run/metadata", document, static=True, strict=strict)


def _send_style(rec: rr.RecordingStream, s: Series, strict: bool) -> None:
    style = rr.SeriesLines(names=s.name, colors=[s.color], widths=s.width)
    rec.log(s.path, style, static=True, strict=strict)


def _sim_time(t_ns: np.ndarray, t0_ns: int) -> rr.TimeColumn:
    return rr.TimeColumn(TIMELINE, duration=(t_ns - np.int64(t0_ns)).astype("timedelta64[ns]"))


def _send_series(
    rec: rr.RecordingStream,
    s: Series,
    t0_ns: int,
    lo_ns: int | None,
    hi_ns: int | None,
    strict: bool,
) -> None:
    """The samples with ``lo_ns <= t_ns < hi_ns`` (None: all), one ``send_columns`` call per
    ``CHUNK_ROWS`` of them."""
    i, j = _bounds(s.t_ns, lo_ns, hi_ns)
    for k in range(i, j, CHUNK_ROWS):
        rec.send_columns(
            s.path,
            indexes=[_sim_time(s.t_ns[k : min(k + CHUNK_ROWS, j)], t0_ns)],
            columns=rr.Scalars.columns(scalars=s.values[k : min(k + CHUNK_ROWS, j)]),
            strict=strict,
        )


def _send_events(
    rec: rr.RecordingStream,
    e: Events,
    t0_ns: int,
    lo_ns: int | None,
    hi_ns: int | None,
    strict: bool,
) -> None:
    i, j = _bounds(e.t_ns, lo_ns, hi_ns)
    if i < j:
        rec.send_columns(
            "/events",
            indexes=[_sim_time(e.t_ns[i:j], t0_ns)],
            columns=rr.TextLog.columns(text=e.text[i:j], level=e.level[i:j]),
            strict=strict,
        )


def _bounds(t_ns: np.ndarray, lo_ns: int | None, hi_ns: int | None) -> tuple[int, int]:
    i = 0 if lo_ns is None else int(np.searchsorted(t_ns, lo_ns, side="left"))
    j = len(t_ns) if hi_ns is None else int(np.searchsorted(t_ns, hi_ns, side="left"))
    return i, j


def _slices(
    t0_ns: int, series: Sequence[Series], events: Events, realtime: float | None
) -> Iterator[tuple[int | None, int | None]]:
    """Absolute ``[lo, hi)`` time windows to send, sleeping so window k ends on the wall clock
    at ``(hi - t0) / realtime``; a single unbounded window when ``realtime`` is None."""
    if realtime is None:
        yield None, None
        return
    times = [s.t_ns for s in series if len(s.t_ns)] + ([events.t_ns] if len(events.t_ns) else [])
    if not times:
        return
    first = min(min(int(t[0]) for t in times), t0_ns)
    last = max(int(t[-1]) for t in times)
    step_ns = max(1, round(SLICE_WALL_S * realtime * 1e9))
    start = time.monotonic()
    for lo in range(first, last + 1, step_ns):
        yield lo, lo + step_ns
        delay = start + (lo + step_ns - first) / (realtime * 1e9) - time.monotonic()
        if delay > 0:
            time.sleep(delay)


# --- layout -----------------------------------------------------------------------------------


def _plot(origin: str, name: str, contents: Sequence[str] | None = None) -> rrb.TimeSeriesView:
    """A time-series view whose time axis is linked to every other plot's."""
    return rrb.TimeSeriesView(
        origin=origin,
        contents=list(contents) if contents is not None else "$origin/**",
        name=name,
        axis_x=rrb.TimeAxis(link="LinkToGlobal"),
        plot_legend=rrb.PlotLegend(visible=True),
    )


def _blueprint(wheelsets: Sequence[str], signals: Sequence[str], *, follow: bool) -> rrb.Blueprint:
    """The whole layout.

    Left, in tabs: "Parameters" (f_wheel and conicity, one row each, one plot per wheelset with
    truth and every estimator), "Creep f11 / f22" (the same for f11, f22), "Sensors" (one plot
    per channel, all wheelsets), "Control" (recorded vs implied torque, then gain norm, one plot
    per wheelset). Right: the event log above the run's metadata document. Below: the time
    panel on ``sim_time``, following the newest data when ``follow`` (paced sending).
    """

    def parameter_rows(*keys: str) -> list[rrb.Horizontal]:
        by_key = {p.key: p for p in PARAMETERS}
        return [
            rrb.Horizontal(
                *[_plot(_path("params", k, w), f"{by_key[k].title} — {w}") for w in wheelsets]
            )
            for k in keys
        ]

    def control_row(quantity: str, title: str) -> rrb.Horizontal:
        return rrb.Horizontal(
            *[_plot(_path("control", w, quantity), f"{title} — {w}") for w in wheelsets]
        )

    sensors = [
        _plot("/sensors", SENSOR_SIGNALS[s], [_path("sensors", w, s) for w in wheelsets])
        for s in signals
    ]
    tabs = rrb.Tabs(
        rrb.Vertical(*parameter_rows("f_wheel", "conicity"), name="Parameters"),
        rrb.Vertical(*parameter_rows("f11", "f22"), name="Creep f11 / f22"),
        rrb.Grid(*sensors, name="Sensors"),
        rrb.Vertical(
            control_row("torque", "torque [N m]: recorded vs implied"),
            control_row("gain_norm", "LQR gain norm ‖K‖"),
            name="Control",
        ),
        active_tab=0,
    )
    side = rrb.Vertical(
        rrb.TextLogView(origin="/events", name="Events"),
        rrb.TextDocumentView(origin="/run/metadata", name="Run"),
        row_shares=[3, 2],
    )
    return rrb.Blueprint(
        rrb.Horizontal(tabs, side, column_shares=[3, 1]),
        rrb.TimePanel(timeline=TIMELINE, play_state="following" if follow else None),
        collapse_panels=False,
    )
