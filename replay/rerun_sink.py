"""Rerun sink: one replay's estimates, truth, sensors, events and metadata as a Rerun recording.

This is the only module of the project that imports ``rerun`` (rerun-sdk 0.41). Everything
else hands it plain numpy / polars data: a whole replay in a :class:`RerunSources` to
:func:`write_recording`, or a streaming replay window by window to a :class:`RecordingWriter`.

Every time series is one entity, sent with ``send_columns`` (one call per window, or per
``CHUNK_ROWS`` rows of it, never one per sample) on the ``sim_time`` duration timeline:
``sim_time = t_ns - t0_ns`` as ``timedelta64[ns]`` (plain integers would be read as seconds).
Each series gets its name, colour and width once, as a static ``SeriesLines``. The blueprint is
built in one place, :func:`_blueprint`. Entity paths and the layout are documented in
``docs/rerun.md``.
"""

from __future__ import annotations

import os
import socket
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from urllib.parse import urlsplit

import numpy as np
import polars as pl
import pyarrow as pa

# Rerun's own log lines (coloured, on stderr) are not ours to show: its failures reach us as
# exceptions, which the commands report in one line naming the file.
os.environ.setdefault("RUST_LOG", "off")
import rerun as rr  # noqa: E402
import rerun.blueprint as rrb  # noqa: E402

from railsim.outputs import AtomicOutput, interruption  # noqa: E402
from railsim.topics import ESTIMATE_FIELDS, TRUTH_FIELDS, WHEELSETS, field_of  # noqa: E402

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

ESTIMATE_COLUMNS = ("t_ns", "wheelset", "estimator", *ESTIMATE_FIELDS[:4], "gain_norm")
#: The optional standard-error columns of the estimates (``estimators.base.STANDARD_ERROR_FIELDS``,
#: which this module does not import): f̂11, f̂22 in N and λ̂.
STANDARD_ERROR_COLUMNS = ("f11_se_N", "f22_se_N", "conicity_se")
#: Half-width of the interval band in standard errors: 95 % for a Gaussian error.
BAND_Z = 1.96
TRUTH_COLUMNS = ("t_ns", "wheelset", *TRUTH_FIELDS)
#: Sensor channel -> plot title.
SENSOR_SIGNALS = {
    field_of("yaw_rate"): "yaw rate ψ̇ [rad/s]",
    field_of("lateral_displacement"): "lateral displacement y [m]",
    field_of("lateral_velocity"): "lateral velocity ẏ [m/s]",
    field_of("yaw_angle"): "yaw angle ψ [rad]",
}
TORQUE = field_of("torque")
#: The estimates' column that says whether an estimate is usable (ESTIMATE_FIELDS' last).
VALID = ESTIMATE_FIELDS[-1]
IMPLIED_TORQUE = "implied_torque_N_m"
EVENT_KEYS = ("t_ns", "kind", "wheelset", "message")
#: TextLog level per event kind; any other kind is INFO.
EVENT_LEVELS = {"guard": "WARN", "warning": "WARN", "fault": "ERROR", "redesign": "INFO"}
WHEELSET_ORDER = WHEELSETS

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
BAND_WIDTH = 1.0
#: Opacity of a band line: the estimator's colour, see-through, so the estimate stays on top.
BAND_ALPHA = 110


@dataclass(frozen=True)
class Parameter:
    """One estimated contact parameter: its entity name, columns and plot title, and the
    column of its standard error (``None``: it has none)."""

    key: str
    estimate: str
    truth: str
    title: str
    se: str | None = None


PARAMETERS = (
    Parameter("f_wheel", "f_wheel_hat_N", "f_wheel_N", "f_wheel [N]"),
    Parameter("conicity", "conicity_hat", "conicity", "conicity λ [-]", STANDARD_ERROR_COLUMNS[2]),
    Parameter("f11", "f11_hat_N", "f11_N", "f11 [N]", STANDARD_ERROR_COLUMNS[0]),
    Parameter("f22", "f22_hat_N", "f22_N", "f22 [N]", STANDARD_ERROR_COLUMNS[1]),
)
#: The two band lines of a parameter with a standard error: (child entity, sign of z·se).
BAND_SIDES = (("lower", -1.0), ("upper", 1.0))


@dataclass(frozen=True)
class RerunSources:
    """Everything one replay contributes to a Rerun recording.

    Parameters
    ----------
    run_name : recording name shown in the viewer.
    t0_ns : the log's first timestamp, int ns; ``sim_time = t_ns - t0_ns``.
    estimates : tidy table, one row per (t_ns, wheelset, estimator): ``t_ns`` (int64 ns),
        ``wheelset``, ``estimator`` (str), ``f11_hat_N``, ``f22_hat_N``, ``f_wheel_hat_N`` (N),
        ``conicity_hat`` (-), ``gain_norm`` (-); optional ``implied_torque_N_m`` (N m),
        ``valid`` (bool: the estimator vouches for the estimate; an invalid one is not drawn)
        and the standard errors ``f11_se_N``, ``f22_se_N`` (N), ``conicity_se`` (-), drawn as
        the 95 % band ``estimate ± 1.96 se`` (NaN: no band point).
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
        _check_tables(self.estimates, self.truth, self.sensors, self.events)


def _check_tables(
    estimates: pl.DataFrame | None,
    truth: pl.DataFrame | None,
    sensors: pl.DataFrame | None,
    events: Sequence[Mapping[str, object]],
) -> None:
    """The column and event-key contracts of :class:`RerunSources` (``None``: no table)."""
    for table, frame, columns in (
        ("estimates", estimates, ESTIMATE_COLUMNS),
        ("sensors", sensors, ("t_ns", "wheelset")),
        ("truth", truth, TRUTH_COLUMNS),
    ):
        if frame is not None:
            _require_columns(table, frame, columns)
    for i, event in enumerate(events):
        missing = [k for k in EVENT_KEYS if k not in event]
        if missing:
            raise ValueError(f"events[{i}] lacks key(s) {missing}; each needs {list(EVENT_KEYS)}")


def _require_columns(table: str, frame: pl.DataFrame, columns: Sequence[str]) -> None:
    missing = [c for c in columns if c not in frame.columns]
    if missing:
        raise ValueError(f"{table} lacks column(s) {missing}; it has {frame.columns}")


@dataclass(frozen=True, eq=False)
class Series:
    """One time-series entity: sorted times (int ns, absolute) and values, with its style.

    The series of one table group share one ``t_ns`` array (the same object) unless NaN rows
    were dropped, so that :func:`_send_slice` makes one time column of it.
    """

    path: str
    t_ns: np.ndarray
    values: np.ndarray
    name: str
    #: RGB, or RGBA for a see-through band line
    color: tuple[int, ...]
    width: float
    #: times (int ns, absolute, sorted) of a ``Clear`` that breaks the line: an estimate's
    #: first invalid sample after valid ones
    clears: np.ndarray = field(default_factory=lambda: np.empty(0, np.int64))


@dataclass(frozen=True, eq=False)
class Events:
    """The event log: sorted times (int ns, absolute), TextLog texts and levels."""

    t_ns: np.ndarray
    text: list[str]
    level: list[str]


class RecordingWriter:
    """Opens the sinks and sends the blueprint and run metadata once; then takes the replay
    window by window.

    Parameters
    ----------
    run_name : recording name shown in the viewer.
    t0_ns : the log's first timestamp, int ns; ``sim_time = t_ns - t0_ns``.
    wheelsets : every wheelset the windows hold, in plot order (it fixes the sensor colours).
    estimators : every estimator the windows hold; the order fixes their colours.
    signals : the sensor channels (keys of ``SENSOR_SIGNALS``) the windows hold; one plot each
        in the "Sensors" tab.
    metadata : MCAP metadata records, ``name -> {key: value}``.
    rrd : write the recording to this ``.rrd`` file: to ``rrd + ".tmp"``, renamed to
        ``rrd`` once complete, footer included, by :meth:`close`; :meth:`abort` (or leaving the
        block with an exception) removes it and leaves what was at ``rrd`` as it was.
    spawn : spawn a viewer on port 9876 (or reuse the one there) and stream to it.
    connect : stream to a running viewer or server at this gRPC URL,
        e.g. ``"rerun+http://127.0.0.1:9876/proxy"``.
    application_id : Rerun application id; the blueprint applies to every recording of it.
    realtime : if given, send the data in time-ordered slices of ``SLICE_WALL_S`` wall seconds,
        paced so the viewer fills at ``realtime`` × wall clock (1.0 = wall clock) from the first
        window on; otherwise each window at once.
    strict : raise on any non-loggable data instead of warning (Rerun strict mode, set during
        each call).
    valid : the estimates carry a ``valid`` column: the layout gets a row of the ``valid``
        flags (the invalid estimates are left out of the plots whether or not).

    Raises
    ------
    ValueError
        If no output is given, ``realtime`` is not a positive finite number, or a signal is not
        a key of ``SENSOR_SIGNALS``.
    ConnectionError
        If nothing listens at ``connect``, or the spawned viewer did not start listening (no
        display, say), both raised before anything is written.

    Notes
    -----
    Windows come in increasing time order; pacing relies on it, the recording does not. Each
    entity's ``SeriesLines`` style is sent once, with the first window that holds the entity.
    The run's metadata document says whether the log has truth, so it goes out with the first
    window (or on :meth:`close` if there was none), and again, static, if truth only turns up
    later.
    Without an ``f_wheel_N`` column the ``f_wheel`` truth is ``f11_N`` as long as every truth
    row so far had ``f11_N == f22_N`` (the paper's f11 = f22); from the first window where they
    differ on there is none, and what was sent before stays.
    """

    def __init__(
        self,
        *,
        run_name: str,
        t0_ns: int,
        wheelsets: Sequence[str],
        estimators: Sequence[str],
        signals: Sequence[str],
        metadata: Mapping[str, Mapping[str, str]],
        rrd: str | Path | None = None,
        spawn: bool = False,
        connect: str | None = None,
        application_id: str = "railsim",
        realtime: float | None = None,
        strict: bool = False,
        valid: bool = False,
    ) -> None:
        if rrd is None and not spawn and connect is None:
            raise ValueError(
                "a Rerun recording needs an output: rrd=PATH, spawn=True or connect=URL"
            )
        if realtime is not None and not (np.isfinite(realtime) and realtime > 0):
            raise ValueError(
                f"realtime must be a positive rate (1.0 = wall clock), got {realtime!r}"
            )
        unknown = [s for s in signals if s not in SENSOR_SIGNALS]
        if unknown:
            raise ValueError(f"signals {unknown} are not among {list(SENSOR_SIGNALS)}")
        if connect is not None:
            _check_listening(connect, "no Rerun viewer or server listening")
        self._t0_ns = int(t0_ns)
        self._wheelsets = list(wheelsets)
        self._estimators = list(estimators)
        self._colors = {name: PALETTE[i % len(PALETTE)] for i, name in enumerate(estimators)}
        self._signals = list(signals)
        self._run_name = run_name
        self._metadata = {name: dict(record) for name, record in metadata.items()}
        self._realtime = realtime
        self._strict = strict
        self._streaming = spawn or connect is not None
        # State: the entities whose style was sent; per (wheelset, estimator), whether the last
        # estimate sent was valid; whether the f_wheel truth still comes from f11; the pacing
        # anchor (a sim time in ns, and the monotonic time in s it was due at); the truth the
        # metadata document states (None: not sent yet).
        self._styled: set[str] = set()
        self._last_valid: dict[tuple[str, ...], bool] = {}
        self._f_wheel_from_f11 = True
        self._anchor: tuple[int, float] | None = None
        self._truth_stated: bool | None = None
        self._output = None if rrd is None else AtomicOutput(rrd)
        try:
            with _strict_mode(strict):
                rec = rr.RecordingStream(application_id)
                try:
                    if spawn:
                        rr.spawn(
                            port=SPAWN_PORT,
                            connect=False,
                            executable_path=_rerun_cli(),
                            recording=rec,
                        )
                        _check_listening(
                            SPAWN_URL, "the spawned Rerun viewer is not listening (no display?)"
                        )
                    partial = None if self._output is None else self._output.partial
                    rec.set_sinks(*_sinks(partial, spawn, connect))
                    rec.send_blueprint(
                        _blueprint(
                            self._wheelsets, self._signals, follow=realtime is not None, valid=valid
                        )
                    )
                    _send_run(rec, run_name, self._metadata)
                except BaseException:
                    rec.disconnect()
                    raise
        except BaseException as exc:
            if self._output is not None:
                self._output.__exit__(type(exc), exc, exc.__traceback__)
            raise
        self._rec: rr.RecordingStream | None = rec

    def send(
        self,
        estimates: pl.DataFrame | None,
        truth: pl.DataFrame | None,
        sensors: pl.DataFrame | None,
        events: Sequence[Mapping[str, object]],
    ) -> None:
        """Send one window; windows come in increasing time order.

        Parameters
        ----------
        estimates, truth, sensors, events : the window's rows, with the columns and keys of
            :class:`RerunSources`; ``None`` for a table without rows in this window (the
            closing events alone, say). Rows need not be sorted; null and NaN values are not
            sent.

        Raises
        ------
        RuntimeError
            If the writer is closed.
        ValueError
            If a required column or event key is missing, or the window holds a wheelset,
            estimator or sensor channel not declared at construction, naming it. Nothing of the
            window is sent then.
        """
        if self._rec is None:
            raise RuntimeError("the RecordingWriter is closed: send() after close()")
        _check_tables(estimates, truth, sensors, events)
        channels = [] if sensors is None else sensors.columns
        undeclared = [s for s in SENSOR_SIGNALS if s in channels and s not in self._signals]
        if undeclared:
            raise ValueError(f"sensors hold {undeclared}, not among signals={self._signals}")
        series, f_wheel_from_f11 = self._series(estimates, truth, sensors)
        log = _events(events)
        self._f_wheel_from_f11 = f_wheel_from_f11
        with _strict_mode(self._strict):
            if self._truth_stated is None or (truth is not None and not self._truth_stated):
                self._send_document(has_truth=truth is not None)
            for s in series:
                if s.path not in self._styled:
                    _send_style(self._rec, s, self._strict)
                    self._styled.add(s.path)
            for lo_ns, hi_ns in self._slices(series, log):
                _send_slice(self._rec, series, log, self._t0_ns, lo_ns, hi_ns, self._strict)

    def close(self) -> None:
        """Wait until every sink has the data, then disconnect (the ``.rrd`` is then complete).
        Closing a closed writer does nothing.

        Raises
        ------
        ConnectionError
            If a viewer did not take all the data within ``GRPC_FLUSH_TIMEOUT_S`` (the
            ``.rrd``, if any, is still complete).
        """
        if self._rec is None:
            return
        try:
            if self._truth_stated is None:
                with _strict_mode(self._strict):
                    self._send_document(has_truth=False)
            try:
                _flush(self._rec, streaming=self._streaming)
            except ConnectionError:
                self._finish()  # a viewer fell behind: the file is complete all the same
                raise
            self._finish()
        except BaseException as exc:
            self.abort(exc)
            if self._output is None or isinstance(exc, (OSError, ConnectionError)):
                raise
            if interruption(exc) is not None:
                raise
            # the file sink's own failures (a full disk) name no file
            raise RuntimeError(f"cannot write {self._output.given}: {exc}") from exc

    def _finish(self) -> None:
        rec, self._rec = self._rec, None
        if rec is not None:
            rec.disconnect()
        if self._output is not None:
            self._output.commit()

    def abort(self, exc: BaseException | None = None) -> None:
        """Disconnect without finishing: the partial ``.rrd`` is removed (idempotent); ``exc``,
        the reason, gets a note saying what was kept."""
        rec, self._rec = self._rec, None
        if rec is not None:
            rec.disconnect()
        if self._output is not None:
            if exc is None:
                self._output.discard()
            else:
                self._output.__exit__(type(exc), exc, exc.__traceback__)

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        if exc is None:
            self.close()
        else:
            self.abort(exc)

    def _send_document(self, *, has_truth: bool) -> None:
        """``/run/metadata``, static: the run, stating ``has_truth``."""
        document = _metadata_markdown(
            self._run_name,
            self._t0_ns,
            has_truth,
            self._metadata,
            self._wheelsets,
            self._estimators,
        )
        markdown = rr.TextDocument(document, media_type=rr.MediaType.MARKDOWN)
        self._rec.log("/run/metadata", markdown, static=True, strict=self._strict)
        self._truth_stated = has_truth

    def _series(
        self,
        estimates: pl.DataFrame | None,
        truth: pl.DataFrame | None,
        sensors: pl.DataFrame | None,
    ) -> tuple[list[Series], bool]:
        """The window's series, and whether the ``f_wheel`` truth still comes from ``f11_N``."""
        derive = truth is not None and "f_wheel_N" not in truth.columns
        from_f11 = self._f_wheel_from_f11 and (
            not derive or bool((truth["f11_N"] == truth["f22_N"]).all())
        )
        if derive and from_f11:
            truth = truth.with_columns(f_wheel_N=pl.col("f11_N"))
        wheelsets = {"wheelset": self._wheelsets}
        est = _groups("estimates", estimates, {**wheelsets, "estimator": self._estimators})
        sens = _groups("sensors", sensors, wheelsets)
        tru = _groups("truth", truth, wheelsets)
        series = [
            *_parameter_series(est, tru, self._colors, self._last_valid),
            *_sensor_series(sens, self._wheelsets),
            *_torque_series(sens, est, self._colors),
            *_gain_series(est, self._colors),
        ]
        return series, from_f11

    def _slices(
        self, series: Sequence[Series], events: Events
    ) -> Iterator[tuple[int | None, int | None]]:
        """One unbounded slice without ``realtime``; else the window's paced slices, on the
        anchor the first window with data set."""
        if self._realtime is None:
            yield None, None
            return
        times = [t for t in (*(s.t_ns for s in series), events.t_ns) if len(t)]
        if not times:
            return
        first = min(int(t[0]) for t in times)
        last = max(int(t[-1]) for t in times)
        if self._anchor is None:
            self._anchor = (min(first, self._t0_ns), time.monotonic())
        yield from _paced(first, last, *self._anchor, self._realtime)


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
    """Turn one replay into a Rerun recording with its blueprint: a :class:`RecordingWriter`
    that takes all of ``sources`` in one window.

    Parameters
    ----------
    sources : the data, see :class:`RerunSources`.
    rrd, spawn, connect, application_id, realtime, strict : as for :class:`RecordingWriter`;
        the ``.rrd`` is complete when the function returns.

    Raises
    ------
    ValueError
        If no output is given, or ``realtime`` is not a positive finite number.
    ConnectionError
        If nothing listens at ``connect``, or the spawned viewer did not start listening (no
        display, say), both raised before anything is written; or if a viewer did not take all
        the data within ``GRPC_FLUSH_TIMEOUT_S`` (the ``.rrd``, if any, is still complete).
    """
    with RecordingWriter(
        run_name=sources.run_name,
        t0_ns=sources.t0_ns,
        wheelsets=_wheelsets(sources),
        estimators=_estimators(sources),
        signals=[s for s in SENSOR_SIGNALS if s in sources.sensors.columns],
        metadata=sources.metadata,
        rrd=rrd,
        spawn=spawn,
        connect=connect,
        application_id=application_id,
        realtime=realtime,
        strict=strict,
        valid=VALID in sources.estimates.columns,
    ) as writer:
        writer.send(sources.estimates, sources.truth, sources.sensors, sources.events)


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
    found = [
        w
        for f in frames
        for w in f.get_column("wheelset").cast(pl.String).unique(maintain_order=True)
    ]
    found = list(dict.fromkeys(found))
    return [w for w in WHEELSET_ORDER if w in found] + [w for w in found if w not in WHEELSET_ORDER]


def _estimators(sources: RerunSources) -> list[str]:
    """Estimator names in order of first appearance (this order fixes their colours)."""
    return sources.estimates.get_column("estimator").unique(maintain_order=True).to_list()


def _path(*parts: str) -> str:
    """An entity path with each part escaped (estimator names such as ``LAE+VFF``)."""
    return str(rr.new_entity_path(list(parts)))


@dataclass(frozen=True, eq=False)
class Group:
    """The rows of one key (a wheelset, or a wheelset and an estimator), sorted by time: their
    times (int ns, absolute, as numpy) and the table."""

    t_ns: np.ndarray
    frame: pl.DataFrame


Groups = dict[tuple[str, ...], Group]


def _groups(table: str, frame: pl.DataFrame | None, keys: Mapping[str, Sequence[str]]) -> Groups:
    """``frame`` split by the ``keys`` columns (groups in order of appearance), each group
    sorted by ``t_ns``; none for no frame.

    Raises
    ------
    ValueError
        If a key column holds a value not among its declared ones, naming it.
    """
    if frame is None:
        return {}
    parts = {
        tuple(str(k) for k in key): group
        for key, group in frame.partition_by(list(keys), as_dict=True, maintain_order=True).items()
    }
    for i, (column, values) in enumerate(keys.items()):
        unknown = sorted({key[i] for key in parts} - set(values))
        if unknown:
            raise ValueError(f"{table} hold {column} {unknown}, not among {list(values)}")
    out = {}
    for key, part in parts.items():
        group = part.sort("t_ns", maintain_order=True)
        out[key] = Group(group.get_column("t_ns").cast(pl.Int64).to_numpy(), group)
    return out


def _series(
    path: str,
    group: Group,
    column: str,
    name: str,
    color: tuple[int, int, int],
    width: float,
    valid: np.ndarray | None = None,
    valid_before: bool = False,
) -> list[Series]:
    """One column of a group, without null/NaN rows (no sample, no point) and, given
    ``valid``, without the invalid ones, with a clear where each invalid stretch starts
    (``valid_before``: whether the sample before the group's first was valid); none if no row
    is left."""
    values = group.frame.get_column(column).cast(pl.Float64).to_numpy()
    t_ns = group.t_ns
    keep = ~np.isnan(values)
    clears = np.empty(0, np.int64)
    if valid is not None:
        keep &= valid
        previous = np.concatenate(([valid_before], valid[:-1]))
        clears = t_ns[~valid & previous]
    if not keep.all():
        t_ns, values = t_ns[keep], values[keep]
    return [Series(path, t_ns, values, name, color, width, clears)] if len(t_ns) else []


def _valid(group: Group) -> np.ndarray | None:
    """The group's ``valid`` column as booleans (a null is not valid), or None without one."""
    if VALID not in group.frame.columns:
        return None
    return group.frame.get_column(VALID).cast(pl.Boolean).fill_null(False).to_numpy()


def _parameter_series(
    estimates: Groups,
    truth: Groups,
    colors: Mapping[str, tuple[int, int, int]],
    last_valid: dict[tuple[str, ...], bool],
) -> list[Series]:
    """``/params/<parameter>/<wheelset>/<estimator>`` (the valid estimates only, when the
    estimates say which are), its band lines ``…/<estimator>/{lower,upper}`` where the
    estimates have standard errors, ``…/truth`` and ``/params/valid/<wheelset>/<estimator>``.
    ``last_valid`` holds, per (wheelset, estimator), whether the last estimate of the window
    before was valid; it is updated."""
    out = []
    for key, group in estimates.items():
        wheelset, estimator = key
        valid = _valid(group)
        before = last_valid.get(key, False)
        if valid is not None and valid.size:
            last_valid[key] = bool(valid[-1])
        group = _with_bands(group)
        color = colors[estimator]
        band_color = (*color, BAND_ALPHA)
        for p in PARAMETERS:
            path = _path("params", p.key, wheelset, estimator)
            out += _series(path, group, p.estimate, estimator, color, LINE_WIDTH, valid, before)
            if _band_column(p, "lower") in group.frame.columns:
                for side, _ in BAND_SIDES:
                    out += _series(
                        _path("params", p.key, wheelset, estimator, side),
                        group,
                        _band_column(p, side),
                        f"{estimator} 95 % {side}",
                        band_color,
                        BAND_WIDTH,
                        valid,
                        before,
                    )
        if valid is not None:
            path = _path("params", VALID, wheelset, estimator)
            out += _series(path, group, VALID, estimator, colors[estimator], LINE_WIDTH)
    for (wheelset,), group in truth.items():
        for p in PARAMETERS:
            if p.truth in group.frame.columns:
                path = _path("params", p.key, wheelset, "truth")
                out += _series(path, group, p.truth, "truth", TRUTH_COLOR, TRUTH_WIDTH)
    return out


def _band_column(p: Parameter, side: str) -> str:
    return f"{p.key}_{side}"


def _with_bands(group: Group) -> Group:
    """The group with ``<parameter>_{lower,upper}`` = estimate ∓/± ``BAND_Z`` · se for each
    parameter whose standard error it has (NaN where either is NaN: no point). A group whose
    standard errors are all NaN or null (an estimator without them) gets no band columns."""
    bands = []
    for p in PARAMETERS:
        if p.se is None or p.se not in group.frame.columns:
            continue
        se = pl.col(p.se).cast(pl.Float64).fill_null(float("nan"))
        if not group.frame.select(se.is_not_nan().any()).item():
            continue
        estimate = pl.col(p.estimate).cast(pl.Float64)
        bands += [
            (estimate + sign * BAND_Z * se).alias(_band_column(p, side))
            for side, sign in BAND_SIDES
        ]
    return Group(group.t_ns, group.frame.with_columns(bands)) if bands else group


def _sensor_series(sensors: Groups, wheelsets: Sequence[str]) -> list[Series]:
    """``/sensors/<wheelset>/<signal>``, one colour per wheelset."""
    out = []
    for (wheelset,), group in sensors.items():
        color = PALETTE[wheelsets.index(wheelset) % len(PALETTE)]
        for signal in (s for s in SENSOR_SIGNALS if s in group.frame.columns):
            path = _path("sensors", wheelset, signal)
            out += _series(path, group, signal, wheelset, color, LINE_WIDTH)
    return out


def _torque_series(
    sensors: Groups, estimates: Groups, colors: Mapping[str, tuple[int, int, int]]
) -> list[Series]:
    """``/control/<wheelset>/torque/recorded`` and the torque each estimator's LQR implies."""
    out = []
    for (wheelset,), group in sensors.items():
        if TORQUE in group.frame.columns:
            path = _path("control", wheelset, "torque", "recorded")
            out += _series(path, group, TORQUE, "recorded", TRUTH_COLOR, TRUTH_WIDTH)
    for (wheelset, estimator), group in estimates.items():
        if IMPLIED_TORQUE in group.frame.columns:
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


def _events(events: Sequence[Mapping[str, object]]) -> Events:
    """``/events``: ``"<wheelset> <kind>: <message>"`` at the level its kind maps to."""
    ordered = sorted(events, key=lambda e: int(e["t_ns"]))
    return Events(
        t_ns=np.array([int(e["t_ns"]) for e in ordered], dtype=np.int64),
        text=[_event_text(e) for e in ordered],
        level=[EVENT_LEVELS.get(str(e["kind"]), "INFO") for e in ordered],
    )


def _event_text(event: Mapping[str, object]) -> str:
    prefix = f"{event['wheelset']} " if event["wheelset"] else ""
    return f"{prefix}{event['kind']}: {event['message']}"


def _metadata_markdown(
    run_name: str,
    t0_ns: int,
    has_truth: bool,
    metadata: Mapping[str, Mapping[str, str]],
    wheelsets: Sequence[str],
    estimators: Sequence[str],
) -> str:
    """``/run/metadata``: the run in one line, then one table per MCAP metadata record."""
    lines = [
        f"# {run_name}",
        "",
        f"wheelsets: {', '.join(wheelsets) or '—'} · estimators: {', '.join(estimators) or '—'} · "
        f"truth: {'yes' if has_truth else 'no'} · t0_ns: {t0_ns}",
    ]
    for name, record in metadata.items():
        lines += ["", f"## {name}", "", "| key | value |", "| --- | --- |"]
        lines += [f"| {_cell(k)} | {_cell(v)} |" for k, v in record.items()]
    return "\n".join(lines) + "\n"


def _cell(value: object) -> str:
    return str(value).replace("|", "\\|").replace("\n", " ")


# --- sending ----------------------------------------------------------------------------------


def _send_run(
    rec: rr.RecordingStream, run_name: str, metadata: Mapping[str, Mapping[str, str]]
) -> None:
    """Recording name, and one property per metadata record."""
    rec.send_recording_name(run_name)
    for name, record in metadata.items():
        if record:
            rec.send_property(name, rr.AnyValues(**{str(k): str(v) for k, v in record.items()}))


def _send_style(rec: rr.RecordingStream, s: Series, strict: bool) -> None:
    style = rr.SeriesLines(names=s.name, colors=[s.color], widths=s.width)
    rec.log(s.path, style, static=True, strict=strict)


def _sim_time(t_ns: np.ndarray, t0_ns: int) -> rr.TimeColumn:
    return rr.TimeColumn(TIMELINE, duration=(t_ns - np.int64(t0_ns)).view("timedelta64[ns]"))


@dataclass(frozen=True, eq=False)
class _Float64s:
    """A float64 array as a Rerun ``ComponentBatchLike``: the arrow array over the numpy
    buffer, without the copy ``rr.components.ScalarBatch`` makes."""

    values: np.ndarray

    def as_arrow_array(self) -> pa.Array:
        return pa.array(self.values, type=pa.float64())


def _scalars(values: np.ndarray, offsets: np.ndarray) -> rr.ComponentColumn:
    """``values`` (float64) as a ``Scalars`` column, one scalar per row given ``offsets`` =
    ``0, 1, …, len(values)`` (int32): what ``rr.Scalars.columns`` builds, without its copies."""
    return rr.ComponentColumn(rr.Scalars.descriptor_scalars(), _Float64s(values), offsets=offsets)


def _send_slice(
    rec: rr.RecordingStream,
    series: Sequence[Series],
    events: Events,
    t0_ns: int,
    lo_ns: int | None,
    hi_ns: int | None,
    strict: bool,
) -> None:
    """The samples with ``lo_ns <= t_ns < hi_ns`` (None: all) of every series, one
    ``send_columns`` call per ``CHUNK_ROWS`` of them, and the events in the same window."""
    # Time column and list offsets per (times array, start, stop): series share them.
    shared: dict[tuple[int, int, int], tuple[rr.TimeColumn, np.ndarray]] = {}
    for s in series:
        i, j = _bounds(s.t_ns, lo_ns, hi_ns)
        for k in range(i, j, CHUNK_ROWS):
            m = min(k + CHUNK_ROWS, j)
            key = (id(s.t_ns), k, m)
            if key not in shared:
                shared[key] = _sim_time(s.t_ns[k:m], t0_ns), np.arange(m - k + 1, dtype=np.int32)
            sim_time, offsets = shared[key]
            rec.send_columns(
                s.path,
                indexes=[sim_time],
                columns=[_scalars(s.values[k:m], offsets)],
                strict=strict,
            )
        i, j = _bounds(s.clears, lo_ns, hi_ns)
        if i < j:
            rec.send_columns(
                s.path,
                indexes=[_sim_time(s.clears[i:j], t0_ns)],
                columns=rr.Clear.columns(is_recursive=np.zeros(j - i, dtype=bool)),
                strict=strict,
            )
    i, j = _bounds(events.t_ns, lo_ns, hi_ns)
    if i < j:
        rec.send_columns(
            "/events",
            indexes=[_sim_time(events.t_ns[i:j], t0_ns)],
            columns=rr.TextLog.columns(text=events.text[i:j], level=events.level[i:j]),
            strict=strict,
        )


def _bounds(t_ns: np.ndarray, lo_ns: int | None, hi_ns: int | None) -> tuple[int, int]:
    i = 0 if lo_ns is None else int(np.searchsorted(t_ns, lo_ns, side="left"))
    j = len(t_ns) if hi_ns is None else int(np.searchsorted(t_ns, hi_ns, side="left"))
    return i, j


def _paced(
    first_ns: int, last_ns: int, anchor_ns: int, anchor_s: float, realtime: float
) -> Iterator[tuple[int, int]]:
    """Absolute ``[lo, hi)`` windows of ``SLICE_WALL_S`` × ``realtime`` covering
    ``first_ns..last_ns`` on a grid from ``anchor_ns``, sleeping after each so that it ends on
    the monotonic clock at ``anchor_s + (hi - anchor_ns) / realtime``."""
    step_ns = max(1, round(SLICE_WALL_S * realtime * 1e9))
    start = anchor_ns + (first_ns - anchor_ns) // step_ns * step_ns
    for lo in range(start, last_ns + 1, step_ns):
        yield lo, lo + step_ns
        delay = anchor_s + (lo + step_ns - anchor_ns) / (realtime * 1e9) - time.monotonic()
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


def _blueprint(
    wheelsets: Sequence[str], signals: Sequence[str], *, follow: bool, valid: bool
) -> rrb.Blueprint:
    """The whole layout.

    Left, in tabs: "Parameters" (f_wheel and conicity, one row each, one plot per wheelset with
    truth and every estimator, and, with ``valid``, a thin row of the estimators' ``valid``
    flags), "Creep f11 / f22" (the same for f11, f22), "Sensors" (one plot per channel, all
    wheelsets), "Control" (recorded vs implied torque, then gain norm, one plot per wheelset).
    Right: the event log above the run's metadata document. Below: the time panel on
    ``sim_time``, following the newest data when ``follow`` (paced sending).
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
    rows = parameter_rows("f_wheel", "conicity")
    if valid:
        rows.append(
            rrb.Horizontal(
                *[_plot(_path("params", VALID, w), f"estimate valid (1) — {w}") for w in wheelsets]
            )
        )
    tabs = rrb.Tabs(
        rrb.Vertical(*rows, name="Parameters", row_shares=[3, 3, 1][: len(rows)]),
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
