"""Rerun sink: write synthetic sources to an .rrd, verify it headless, read it back."""

import dataclasses
import itertools
import os
import re
import signal
import socket
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from polars.testing import assert_frame_equal
from rerun.chunk import RrdReader

from replay import rerun_sink
from replay.rerun_sink import RecordingWriter, RerunSources, write_recording

RERUN_CLI = Path(sys.executable).with_name("rerun")
T0_NS = 1_700_000_000_000_000_000
DT_NS = 3_333_333  # 300 Hz
N = 300
WHEELSETS = ("front", "rear")
ESTIMATORS = ("LSE", "LAE", "LAE+VFF")
PARAMS = ("f_wheel", "conicity", "f11", "f22")
SIGNALS = ("yaw_rate_rad_s", "lateral_displacement_m", "lateral_velocity_m_s", "yaw_angle_rad")
EVENTS = [
    {"t_ns": T0_NS + 200 * DT_NS, "kind": "guard", "wheelset": "rear", "message": "K refused"},
    {"t_ns": T0_NS + 100 * DT_NS, "kind": "redesign", "wheelset": "front", "message": "K updated"},
    {"t_ns": T0_NS + 250 * DT_NS, "kind": "fault", "wheelset": "", "message": "sensor dropout"},
]
METADATA = {
    "run": {"seed": "7", "scenario": "var_a"},
    "vehicle": {"speed_m_s": "83.3", "note": "a | b"},
}


def _sources(*, truth: bool = True, nan_rows: int = 0) -> RerunSources:
    """2 wheelsets × 3 estimators × N samples; the first ``nan_rows`` LSE conicity are NaN."""
    t = T0_NS + DT_NS * np.arange(N, dtype=np.int64)
    rng = np.random.default_rng(0)
    estimates = pl.concat(
        pl.DataFrame(
            {
                "t_ns": t,
                "wheelset": w,
                "estimator": e,
                "f11_hat_N": 7.5e6 + rng.normal(0, 1e5, N),
                "f22_hat_N": 7.5e6 + rng.normal(0, 1e5, N),
                "f_wheel_hat_N": 7.5e6 + rng.normal(0, 1e5, N),
                "conicity_hat": np.where(
                    (e == "LSE") & (np.arange(N) < nan_rows), np.nan, 0.2 + rng.normal(0, 0.01, N)
                ),
                "gain_norm": 1.0 + rng.random(N),
                "implied_torque_N_m": rng.normal(0, 1e3, N),
            }
        )
        for w in WHEELSETS
        for e in ESTIMATORS
    ).sample(fraction=1.0, shuffle=True, seed=1)  # the sink must sort, not trust the order
    sensors = pl.concat(
        pl.DataFrame({"t_ns": t, "wheelset": w, "torque_N_m": rng.normal(0, 1e3, N)}).with_columns(
            **{s: rng.normal(0, 1e-3, N) for s in SIGNALS}
        )
        for w in WHEELSETS
    )
    truth_frame = pl.concat(
        pl.DataFrame({"t_ns": t[::3], "wheelset": w, "f11_N": 7.5e6, "f22_N": 7.5e6}).with_columns(
            conicity=pl.lit(0.2)
        )
        for w in WHEELSETS
    )
    return RerunSources(
        run_name="synthetic",
        t0_ns=T0_NS,
        estimates=estimates,
        truth=truth_frame if truth else None,
        sensors=sensors,
        events=EVENTS,
        metadata=METADATA,
    )


def _write(tmp_path: Path, sources: RerunSources) -> Path:
    path = tmp_path / "run.rrd"
    write_recording(sources, rrd=path, strict=True)
    return path


def _rows(path: Path) -> tuple[Counter, dict[str, list]]:
    """Temporal rows per entity path, and the static chunks' record batches per path."""
    rows: Counter = Counter()
    static: dict[str, list] = {}
    for chunk in RrdReader(path).stream():
        if chunk.is_static:
            static.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())
        else:
            assert chunk.timeline_names == ["sim_time"]
            rows[chunk.entity_path] += chunk.num_rows
    return rows, static


def _ep(*parts: str) -> str:
    return "/" + "/".join(p.replace("+", "\\+") for p in parts)


def _column(batches: list, name: str) -> list:
    return [v for b in batches if name in b.schema.names for v in b.column(name).to_pylist()]


def test_rrd_verifies_headless(tmp_path):
    path = _write(tmp_path, _sources())
    result = subprocess.run([str(RERUN_CLI), "rrd", "verify", str(path)], capture_output=True)
    assert result.returncode == 0, result.stderr.decode()


def test_entities_hold_every_sample(tmp_path):
    rows, static = _rows(_write(tmp_path, _sources()))
    expected = Counter()
    for w in WHEELSETS:
        for p in PARAMS:
            expected[_ep("params", p, w, "truth")] = len(range(0, N, 3))
            for e in ESTIMATORS:
                expected[_ep("params", p, w, e)] = N
        for e in ESTIMATORS:
            expected[_ep("control", w, "torque", e)] = N
            expected[_ep("control", w, "gain_norm", e)] = N
        expected[_ep("control", w, "torque", "recorded")] = N
        for s in SIGNALS:
            expected[_ep("sensors", w, s)] = N
    expected["/events"] = len(EVENTS)
    assert rows == expected
    for path in expected:
        if path != "/events":
            assert _column(static[path], "SeriesLines:names"), path
    truth_name = _column(static[_ep("params", "conicity", "front", "truth")], "SeriesLines:names")
    lae_name = _column(static[_ep("params", "conicity", "front", "LAE+VFF")], "SeriesLines:names")
    assert truth_name == [["truth"]] and lae_name == [["LAE+VFF"]]


def test_values_and_time_round_trip(tmp_path):
    sources = _sources()
    path = _write(tmp_path, sources)
    want = (
        sources.estimates.filter(pl.col("wheelset") == "rear", pl.col("estimator") == "LAE")
        .sort("t_ns")
        .select("t_ns", "gain_norm")
    )
    entity = _ep("control", "rear", "gain_norm", "LAE")
    chunks = [c.to_record_batch() for c in RrdReader(path).stream() if c.entity_path == entity]
    got = pl.concat(
        pl.DataFrame(
            {
                "sim_time": b.column("sim_time").to_numpy(),
                "value": [v[0] for v in b.column("Scalars:scalars").to_pylist()],
            }
        )
        for b in chunks
        if "sim_time" in b.schema.names
    ).sort("sim_time")
    np.testing.assert_array_equal(
        got["sim_time"].to_numpy().astype(np.int64), want["t_ns"].to_numpy() - T0_NS
    )
    np.testing.assert_array_equal(got["value"].to_numpy(), want["gain_norm"].to_numpy())


def test_events_metadata_properties_and_blueprint(tmp_path):
    path = _write(tmp_path, _sources())
    _, static = _rows(path)
    events = [
        b
        for c in RrdReader(path).stream()
        if c.entity_path == "/events"
        for b in [c.to_record_batch()]
    ]
    levels = [v[0] for v in _column(events, "TextLog:level")]
    texts = [v[0] for v in _column(events, "TextLog:text")]
    assert levels == ["INFO", "WARN", "ERROR"]  # time order: redesign, guard, fault
    assert texts == ["front redesign: K updated", "rear guard: K refused", "fault: sensor dropout"]

    (document,) = _column(static["/run/metadata"], "TextDocument:text")
    assert _column(static["/run/metadata"], "TextDocument:media_type") == [["text/markdown"]]
    assert "## vehicle" in document[0] and "| note | a \\| b |" in document[0]
    assert "| seed | 7 |" in document[0]

    (seed,) = _column(static["/__properties/run"], "seed")
    assert seed == ["7"]
    assert _column(static["/__properties"], "RecordingInfo:name") == [["synthetic"]]
    assert len(RrdReader(path).blueprints()) == 1


def _views(path: Path) -> dict[str, tuple[str, str]]:
    """Blueprint views: display name -> (view class, space origin)."""
    fields: dict[str, dict] = {}
    reader = RrdReader(path)
    for chunk in reader.stream(store=reader.blueprints()[0]):
        if chunk.entity_path.startswith("/view/"):
            batch = chunk.to_record_batch()
            for name in batch.schema.names:
                key = name.split(":")[-1]
                if key in ("class_identifier", "display_name", "space_origin"):
                    fields.setdefault(chunk.entity_path, {})[key] = batch.column(name)[0][0].as_py()
    return {f["display_name"]: (f["class_identifier"], f["space_origin"]) for f in fields.values()}


def test_blueprint_views_point_at_logged_entities(tmp_path):
    path = _write(tmp_path, _sources())
    rows, static = _rows(path)
    views = _views(path)
    assert views["Events"] == ("TextLog", "/events")
    assert views["Run"] == ("TextDocument", "/run/metadata")
    for p in ("f_wheel [N]", "conicity λ [-]", "f11 [N]", "f22 [N]"):
        for w in WHEELSETS:
            assert views[f"{p} — {w}"][0] == "TimeSeries"
    series_views = [o for kind, o in views.values() if kind == "TimeSeries"]
    assert len(series_views) == 4 * 2 + 4 + 2 * 2  # parameters, sensor channels, control
    for origin in series_views:
        assert any(e.startswith(origin + "/") for e in rows), origin
    assert "/run/metadata" in static


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_streams_to_a_grpc_server(tmp_path):
    """A ``rerun --save`` server (a viewer's gRPC endpoint that writes what it receives) gets
    every row that a file recording of the same sources holds."""
    port = _free_port()
    received = tmp_path / "received.rrd"
    server = subprocess.Popen(
        [str(RERUN_CLI), "--save", str(received), "--port", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,  # the CLI wrapper starts the viewer binary as a child
    )
    try:
        for _ in range(200):
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.1).close()
                break
            except OSError:
                time.sleep(0.05)
        write_recording(_sources(), connect=f"rerun+http://127.0.0.1:{port}/proxy", strict=True)
        # the flush confirms what the client sent, not what the server has stored: its
        # ingest runs on its own, and under load the last entities were seen missing when
        # it was interrupted at once
        time.sleep(2.0)
    finally:
        os.killpg(server.pid, signal.SIGINT)  # the server writes out what it holds and exits
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            # seen once under full load: the server had written its file and then hung in its
            # shutdown, ignoring further SIGINTs; what it wrote is still what is checked
            os.killpg(server.pid, signal.SIGKILL)
            server.wait(timeout=30)
    rows, _ = _rows(received)
    # the temporal rows only: the server's file holds the static run document on most runs
    # but not all (1 in 4 under load: the server's shutdown races its write of static chunks);
    # the file sink's static rows are checked above
    assert rows == _rows(_write(tmp_path, _sources()))[0]


def test_unreachable_viewer_fails_fast_before_writing(tmp_path):
    path = tmp_path / "run.rrd"
    url = f"rerun+http://127.0.0.1:{_free_port()}/proxy"
    start = time.monotonic()
    with pytest.raises(ConnectionError, match=re.escape(f"listening at {url}")):
        write_recording(_sources(), rrd=path, connect=url, strict=True)
    assert time.monotonic() - start < 2.0
    assert not path.exists()


def test_no_truth_logs_no_truth_entities(tmp_path):
    rows, static = _rows(_write(tmp_path, _sources(truth=False)))
    assert not [p for p in [*rows, *static] if p.endswith("/truth")]
    assert rows[_ep("params", "f_wheel", "front", "LSE")] == N


def test_long_series_are_cut_into_chunks_without_losing_rows(tmp_path, monkeypatch):
    whole, _ = _rows(_write(tmp_path, _sources()))
    monkeypatch.setattr(rerun_sink, "CHUNK_ROWS", 128)
    path = tmp_path / "chunked.rrd"
    write_recording(_sources(), rrd=path, strict=True)
    cut, _ = _rows(path)
    assert cut == whole
    entity = _ep("params", "f_wheel", "rear", "LAE")
    chunks = [c for c in RrdReader(path).stream() if c.entity_path == entity and not c.is_static]
    assert [c.num_rows for c in chunks] == [128, 128, N - 256]


def test_nan_estimates_are_not_points(tmp_path):
    rows, _ = _rows(_write(tmp_path, _sources(nan_rows=40)))
    assert rows[_ep("params", "conicity", "front", "LSE")] == N - 40
    assert rows[_ep("params", "conicity", "front", "LAE")] == N


def test_realtime_slices_hold_the_same_rows_and_take_their_time(tmp_path):
    sources = _sources()
    all_at_once, _ = _rows(_write(tmp_path, sources))
    path = tmp_path / "paced.rrd"
    start = time.monotonic()
    write_recording(sources, rrd=path, realtime=4.0, strict=True)  # ~1 s of data → ≥ 0.25 s
    elapsed = time.monotonic() - start
    paced, _ = _rows(path)
    assert paced == all_at_once
    assert elapsed >= (N - 1) * DT_NS / 4.0 / 1e9 - 0.05


def test_needs_an_output():
    with pytest.raises(ValueError, match="needs an output"):
        write_recording(_sources())


@pytest.mark.parametrize("realtime", [0.0, -1.0, float("nan")])
def test_rejects_bad_realtime(tmp_path, realtime):
    with pytest.raises(ValueError, match="realtime"):
        write_recording(_sources(), rrd=tmp_path / "x.rrd", realtime=realtime)


def test_missing_column_is_named():
    s = _sources()
    with pytest.raises(ValueError, match="gain_norm"):
        RerunSources(s.run_name, s.t0_ns, s.estimates.drop("gain_norm"), None, s.sensors, [], {})


# --- window by window -------------------------------------------------------------------------


def _window(sources: RerunSources, lo: int, hi: int) -> tuple:
    """The rows of ``sources`` from sample ``lo`` up to (not including) ``hi``: one send."""
    lo_ns, hi_ns = T0_NS + lo * DT_NS, T0_NS + hi * DT_NS

    def cut(frame: pl.DataFrame) -> pl.DataFrame:
        return frame.filter(pl.col("t_ns") >= lo_ns, pl.col("t_ns") < hi_ns)

    truth = None if sources.truth is None else cut(sources.truth)
    events = [e for e in sources.events if lo_ns <= e["t_ns"] < hi_ns]
    return cut(sources.estimates), truth, cut(sources.sensors), events


def _writer(path: Path, sources: RerunSources, **settings) -> RecordingWriter:
    """A writer declared as ``write_recording`` declares it for ``sources`` (estimators in order
    of first appearance, the estimates being shuffled; front before rear), or as ``settings``
    say."""
    estimators = sources.estimates.get_column("estimator").unique(maintain_order=True).to_list()
    declared = {
        "run_name": sources.run_name,
        "t0_ns": sources.t0_ns,
        "wheelsets": list(WHEELSETS),
        "estimators": estimators,
        "signals": list(SIGNALS),
        "metadata": sources.metadata,
        "rrd": path,
        "strict": True,
    }
    return RecordingWriter(**(declared | settings))


def _write_windows(path: Path, sources: RerunSources, cuts: tuple[int, ...]) -> Path:
    """``sources`` cut at the samples ``cuts``, one send per window."""
    with _writer(path, sources) as writer:
        for lo, hi in itertools.pairwise([0, *cuts, N]):
            writer.send(*_window(sources, lo, hi))
    return path


def _seen(path: Path) -> tuple[dict[str, pl.DataFrame], dict[str, dict]]:
    """What a reader of the recording sees: per entity its rows on the timeline (``sim_time`` and
    every component, in time order) and its static components (the last value of each). Row ids
    and the recording's start time differ from one recording to the next and are left out."""
    temporal: dict[str, list[pl.DataFrame]] = {}
    static: dict[str, dict] = {}
    for chunk in RrdReader(path).stream():
        frame = pl.from_arrow(chunk.to_record_batch()).drop(
            "rerun.controls.RowId", "RecordingInfo:start_time", strict=False
        )
        if chunk.is_static:
            static.setdefault(chunk.entity_path, {}).update(frame.tail(1).to_dicts()[0])
        else:
            temporal.setdefault(chunk.entity_path, []).append(frame)
    rows = {e: pl.concat(f).sort("sim_time", maintain_order=True) for e, f in temporal.items()}
    return rows, static


def test_windows_hold_what_one_send_holds(tmp_path):
    # nan_rows=40: the LSE conicity has no point in the first window and starts in the second.
    sources = _sources(nan_rows=40)
    whole = _write(tmp_path, sources)
    whole_rows, whole_static = _seen(whole)
    path = _write_windows(tmp_path / "windows.rrd", sources, cuts=(30, 151, 211))
    rows, static = _seen(path)
    assert sorted(rows) == sorted(whole_rows)
    for entity, frame in whole_rows.items():
        assert_frame_equal(rows[entity], frame, check_row_order=True)
    assert static == whole_static
    assert _views(path) == _views(whole)

    chunks, styles = Counter(), Counter()  # temporal chunks and static rows per entity
    for c in RrdReader(path).stream():
        if c.is_static:
            styles[c.entity_path] += c.num_rows
        else:
            chunks[c.entity_path] += 1
    gain = _ep("control", "front", "gain_norm", "LAE")
    late = _ep("params", "conicity", "front", "LSE")
    assert chunks[gain] == 4 and chunks[late] == 3  # the windows are really there
    assert all(styles[e] == 1 for e in rows if e != "/events")  # one style each, late one too
    result = subprocess.run([str(RERUN_CLI), "rrd", "verify", str(path)], capture_output=True)
    assert result.returncode == 0, result.stderr.decode()


def test_send_after_close_raises(tmp_path):
    sources = _sources()
    path = tmp_path / "closed.rrd"
    writer = _writer(path, sources)
    writer.send(*_window(sources, 0, N))
    writer.close()
    writer.close()  # a second close does nothing
    with pytest.raises(RuntimeError, match="closed"):
        writer.send(*_window(sources, 0, N))
    assert _rows(path)[0] == _rows(_write(tmp_path, sources))[0]


class _Interrupted(Exception):
    pass


def test_error_inside_the_with_block_leaves_the_previous_rrd_as_it_was(tmp_path):
    """A recording of part of a run is not a result: an interrupted or failing writer removes
    its temporary, and a file that was at the path stays byte-identical."""
    sources = _sources()
    path = tmp_path / "interrupted.rrd"
    with _writer(path, sources) as writer:
        writer.send(*_window(sources, 0, 150))
    before = path.read_bytes()
    with pytest.raises(_Interrupted), _writer(path, sources) as writer:
        writer.send(*_window(sources, 0, 300))
        raise _Interrupted
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["interrupted.rrd"]
    result = subprocess.run([str(RERUN_CLI), "rrd", "verify", str(path)], capture_output=True)
    assert result.returncode == 0, result.stderr.decode()  # verify also wants the footer
    rows, static = _rows(path)
    assert rows[_ep("control", "rear", "gain_norm", "LAE")] == 150
    assert rows["/events"] == 1 and "/run/metadata" in static


def test_pacing_runs_on_across_windows(tmp_path):
    """At realtime 1 the second half of the data is due 0.5 s after the first: a window that
    comes late is sent at once to catch up, not paced from its own start."""
    sources = _sources()
    path = tmp_path / "paced.rrd"
    span_s = (N - 1) * DT_NS / 1e9
    start = time.monotonic()
    with _writer(path, sources, realtime=1.0) as writer:
        writer.send(*_window(sources, 0, 150))
        time.sleep(0.4)  # computing the next window took a while
        writer.send(*_window(sources, 150, N))
    elapsed = time.monotonic() - start
    assert span_s - 0.05 <= elapsed < span_s + 0.3  # paced afresh: at least span + 0.4 s
    assert _rows(path)[0] == _rows(_write(tmp_path, sources))[0]


def test_f_wheel_truth_stops_where_f11_and_f22_part(tmp_path):
    sources = _sources()
    # f22 != f11 in the second window only: the third has no f_wheel truth either.
    second = pl.col("t_ns").is_between(T0_NS + 150 * DT_NS, T0_NS + 240 * DT_NS, closed="left")
    truth = sources.truth.with_columns(
        f22_N=pl.when(second).then(pl.col("f22_N") + 1.0).otherwise(pl.col("f22_N"))
    )
    sources = dataclasses.replace(sources, truth=truth)
    rows, _ = _rows(_write_windows(tmp_path / "windows.rrd", sources, cuts=(150, 240)))
    for w in WHEELSETS:
        assert rows[_ep("params", "f_wheel", w, "truth")] == len(range(0, 150, 3))
        assert rows[_ep("params", "f11", w, "truth")] == len(range(0, N, 3))
    whole, _ = _rows(_write(tmp_path, sources))
    assert not [e for e in whole if e.startswith("/params/f_wheel/") and e.endswith("/truth")]


@pytest.mark.parametrize(
    ("change", "declared", "named"),
    [
        (lambda e, t, s: (e.drop("gain_norm"), t, s), {}, "gain_norm"),
        (lambda e, t, s: (e.with_columns(estimator=pl.lit("RLS")), t, s), {}, "RLS"),
        (lambda e, t, s: (e, t, s.with_columns(wheelset=pl.lit("middle"))), {}, "middle"),
        (lambda e, t, s: (e, t.with_columns(wheelset=pl.lit("middle")), s), {}, "middle"),
        (lambda e, t, s: (e, t, s), {"signals": SIGNALS[1:]}, SIGNALS[0]),
    ],
)
def test_a_window_off_the_declaration_is_refused_whole(tmp_path, change, declared, named):
    sources = _sources()
    path = tmp_path / "refused.rrd"
    estimates, truth, sensors, events = _window(sources, 0, N)
    with _writer(path, sources, **declared) as writer:
        with pytest.raises(ValueError, match=re.escape(named)):
            writer.send(*change(estimates, truth, sensors), events)
    rows, static = _rows(path)
    assert not rows and not [e for e in static if e.startswith(("/params", "/sensors"))]


def test_writer_rejects_an_unknown_signal(tmp_path):
    with pytest.raises(ValueError, match="speed_m_s"):
        _writer(tmp_path / "x.rrd", _sources(), signals=["yaw_rate_rad_s", "speed_m_s"])
    assert not (tmp_path / "x.rrd").exists()


def test_a_window_of_events_alone(tmp_path):
    sources = _sources()
    path = tmp_path / "closing.rrd"
    with _writer(path, sources) as writer:
        writer.send(*_window(sources, 0, 150))  # holds the event at sample 100
        writer.send(None, None, None, [EVENTS[2]])  # the closing events only
    rows, _ = _rows(path)
    assert rows["/events"] == 2 and rows[_ep("control", "rear", "gain_norm", "LAE")] == 150


def test_the_run_document_states_the_truth_the_windows_hold(tmp_path):
    sources = _sources()
    empty = tmp_path / "empty.rrd"
    _writer(empty, sources).close()  # no window at all: the document still goes out
    result = subprocess.run([str(RERUN_CLI), "rrd", "verify", str(empty)], capture_output=True)
    assert result.returncode == 0, result.stderr.decode()
    assert "truth: no" in _seen(empty)[1]["/run/metadata"]["TextDocument:text"][0]

    late = tmp_path / "late.rrd"
    with _writer(late, sources) as writer:
        estimates, _, sensors, events = _window(sources, 0, 150)
        writer.send(estimates, None, sensors, events)
        writer.send(*_window(sources, 150, N))
    (document,) = _seen(late)[1]["/run/metadata"]["TextDocument:text"]  # what the viewer shows
    assert "truth: yes" in document
    assert len(_column(_rows(late)[1]["/run/metadata"], "TextDocument:text")) == 2


# --- valid estimates --------------------------------------------------------------------------


def _with_validity(sources: RerunSources) -> tuple[RerunSources, np.ndarray]:
    """``sources`` whose estimates are invalid on samples 0–49, 120–159 and 290–299 (every
    wheelset and estimator), and that validity per sample index."""
    valid = np.ones(N, bool)
    valid[:50] = valid[120:160] = valid[290:] = False
    k = ((sources.estimates["t_ns"] - T0_NS) // DT_NS).to_numpy()
    estimates = sources.estimates.with_columns(valid=pl.Series(valid[k]))
    return dataclasses.replace(sources, estimates=estimates), valid


def _clears(path: Path) -> dict[str, list[int]]:
    """Per entity, the sim_time (ns) of every Clear logged on it."""
    out: dict[str, list[int]] = {}
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch()
        if chunk.is_static or not any("Clear" in n for n in batch.schema.names):
            continue
        times = batch.column("sim_time").cast("int64").to_pylist()
        out.setdefault(chunk.entity_path, []).extend(times)
    return out


def test_invalid_estimates_are_not_drawn_and_break_the_line(tmp_path):
    sources, valid = _with_validity(_sources())
    path = _write(tmp_path, sources)
    rows, _ = _rows(path)
    starts = [DT_NS * k for k in (120, 290)]  # where a valid stretch ends (not at the start)
    clears = _clears(path)
    for w in WHEELSETS:
        for e in ESTIMATORS:
            assert rows[_ep("params", "valid", w, e)] == N
            for p in PARAMS:
                entity = _ep("params", p, w, e)
                assert rows[entity] == valid.sum() + len(starts)  # points, and the clears
                assert sorted(clears[entity]) == starts
            # the control plots draw the gain in force whatever the estimate
            assert rows[_ep("control", w, "gain_norm", e)] == N
    views = _views(path)
    assert all(views[f"estimate valid (1) — {w}"][0] == "TimeSeries" for w in WHEELSETS)
    # a window that starts invalid after a valid one still breaks the line
    windowed = _write_windows(tmp_path / "windows.rrd", sources, (120, 200))
    assert _clears(windowed) == clears


# --- interval bands ---------------------------------------------------------------------------


def _with_standard_errors(sources: RerunSources) -> RerunSources:
    """``sources`` whose LAE estimates have standard errors (the first 30 NaN), LAE+VFF's all
    NaN (an estimator without them), and LSE none at all."""
    k = ((sources.estimates["t_ns"] - T0_NS) // DT_NS).to_numpy()
    rng = np.random.default_rng(2)
    lae = (sources.estimates["estimator"] == "LAE").to_numpy()
    se = {
        c: np.where(lae & (k >= 30), scale * (1.0 + rng.random(len(k))), np.nan)
        for c, scale in zip(rerun_sink.STANDARD_ERROR_COLUMNS, (1e5, 2e5, 0.01), strict=True)
    }
    return dataclasses.replace(sources, estimates=sources.estimates.with_columns(**se))


def _scalars_of(path: Path, entity: str) -> tuple[np.ndarray, np.ndarray]:
    """An entity's (sim_time in ns, value) in time order."""
    t, v = [], []
    for chunk in RrdReader(path).stream():
        if chunk.entity_path != entity or chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        if "Scalars:scalars" not in batch.schema.names:
            continue  # a chunk of clears
        t += batch.column("sim_time").cast("int64").to_pylist()
        v += [x[0] for x in batch.column("Scalars:scalars").to_pylist()]
    order = np.argsort(t, kind="stable")
    return np.asarray(t)[order], np.asarray(v)[order]


def test_standard_error_columns_are_the_estimators_names():
    from estimators.base import STANDARD_ERROR_FIELDS

    assert rerun_sink.STANDARD_ERROR_COLUMNS == STANDARD_ERROR_FIELDS


@pytest.mark.parametrize("cuts", [(), (20, 151)])
def test_bands_are_the_estimate_plus_minus_1_96_se(tmp_path, cuts):
    sources = _with_standard_errors(_sources())
    path = _write_windows(tmp_path / "bands.rrd", sources, cuts)
    rows, static = _rows(path)
    columns = {"f11": ("f11_hat_N", "f11_se_N"), "f22": ("f22_hat_N", "f22_se_N")}
    columns["conicity"] = ("conicity_hat", "conicity_se")
    for w in WHEELSETS:
        want = sources.estimates.filter(pl.col("wheelset") == w, pl.col("estimator") == "LAE")
        want = want.sort("t_ns")
        for p, (estimate, se) in columns.items():
            has_se = want.filter(pl.col(se).is_not_nan())
            lo_ns = has_se["t_ns"].to_numpy() - T0_NS
            for side, sign in (("lower", -1.0), ("upper", 1.0)):
                t, values = _scalars_of(path, _ep("params", p, w, "LAE", side))
                expected = has_se[estimate].to_numpy() + sign * 1.96 * has_se[se].to_numpy()
                np.testing.assert_array_equal(t, lo_ns)  # on the estimate's timeline
                np.testing.assert_allclose(values, expected, rtol=1e-15)
                style = static[_ep("params", p, w, "LAE", side)]
                assert _column(style, "SeriesLines:names") == [[f"LAE 95 % {side}"]]
            assert rows[_ep("params", p, w, "LAE")] == N  # the estimate itself unchanged
    # no band for f_wheel, nor for an estimator whose standard errors are NaN or absent
    bands = {e for e in [*rows, *static] if e.endswith(("/lower", "/upper"))}
    assert len(bands) == len(WHEELSETS) * len(columns) * 2
    assert all("/LAE/" in e and "/f_wheel/" not in e for e in bands)


def test_bands_leave_out_invalid_estimates(tmp_path):
    sources, valid = _with_validity(_with_standard_errors(_sources()))
    path = _write(tmp_path, sources)
    entity = _ep("params", "f11", "front", "LAE", "upper")
    t, _ = _scalars_of(path, entity)
    shown = valid & (np.arange(N) >= 30)
    np.testing.assert_array_equal(t, DT_NS * np.flatnonzero(shown))
    assert sorted(_clears(path)[entity]) == [DT_NS * k for k in (120, 290)]
