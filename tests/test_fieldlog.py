"""Field logs end to end: logs written by the official writer libraries (ROS 2, protobuf, JSON)
replay to the native log's estimates; field clocks (receive-time, jittered, quantised) are
refused without an option and replayed with one; the vehicle and the default estimators of a
field log; CSV as data loggers write it; bad input as one line."""

from __future__ import annotations

import contextlib
import io
import json
import re
import subprocess
import warnings
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow.parquet as pq
import pytest
from mcap.writer import Writer

from railsim.cli import main
from railsim.controllers import make_controller
from railsim.params import RunSettings, SensorNoise
from railsim.recording import log_info, read_log
from railsim.run import record_run
from replay.reader import ReplayInputError, iter_streams, parse_map, read_streams
from replay.run import PAPER_ESTIMATORS, STATE_ESTIMATORS, TABLE_METADATA_KEY, replay_log
from tests import fieldlogs as F

#: Columns of the estimates table that a replay computes (the rest is the input).
ESTIMATE_COLUMNS = (
    "t_ns",
    "f11_hat_N",
    "f22_hat_N",
    "f_wheel_hat_N",
    "conicity_hat",
    "valid",
    "gain_norm",
    "implied_torque_N_m",
    "recorded_torque_N_m",
    "condition_number",
    "min_information",
)
ROUND_TRIP_ESTIMATORS = ["lse", "lae-vff", "structured-vff-fast"]
#: Mean relative difference from the clean replay's estimates allowed after resampling a
#: damaged clock (structured-vff-fast, Model 1, 20 s; docs/replay.md has the measurements).
RESAMPLE_TOLERANCE = {"f_wheel_hat_N": 0.02, "conicity_hat": 0.03}


def _bits(frame: pl.DataFrame, column: str) -> np.ndarray:
    values = frame[column].to_numpy()
    return values.view(np.uint64) if values.dtype == np.float64 else values


def assert_same_estimates(got: pl.DataFrame, want: pl.DataFrame, columns=ESTIMATE_COLUMNS) -> None:
    key = ["estimator", "wheelset", "t_ns"]
    got, want = got.sort(key), want.sort(key)
    assert got.height == want.height
    for column in columns:
        np.testing.assert_array_equal(_bits(got, column), _bits(want, column), column)


@pytest.fixture(scope="module")
def model2(tmp_path_factory):
    """A 4 s Model 2 run and its native replay."""
    path = tmp_path_factory.mktemp("m2") / "native.mcap"
    record_run(
        RunSettings(model=2, duration_s=4.0, seed=3),
        make_controller("oracle"),
        path,
        controller_name="oracle",
    )
    return path, F.run_of(path), replay_log(path, estimators=ROUND_TRIP_ESTIMATORS).table


@pytest.fixture(scope="module")
def model1(tmp_path_factory):
    """A 20 s Model 1 run and its native replay through the structured estimator."""
    path = tmp_path_factory.mktemp("m1") / "native.mcap"
    record_run(
        RunSettings(model=1, duration_s=20.0, seed=0),
        make_controller("oracle"),
        path,
        controller_name="oracle",
    )
    return path, F.run_of(path), replay_log(path, estimators=["structured-vff-fast"]).table


WRITERS = {
    "ros2": (F.write_ros2, F.mapping),
    "protobuf": (F.write_protobuf, F.protobuf_mapping),
    "json": (F.write_json, F.mapping),
    "ros1": (F.write_ros1, F.mapping),
}


@pytest.mark.parametrize("encoding", list(WRITERS))
def test_a_field_log_written_by_the_official_writer_replays_to_the_native_estimates(
    model2, encoding, tmp_path
):
    native, run, clean = model2
    write, entries = WRITERS[encoding]
    path = tmp_path / f"{encoding}.mcap"
    write(path, run)
    out = replay_log(path, estimators=ROUND_TRIP_ESTIMATORS, mapping=parse_map(entries(run)))
    assert out.wheelsets == ("front", "rear") and out.sample_rate_hz == 300.0
    assert_same_estimates(out.table, clean)


def _jitter(seed: int, lo: int, hi: int, base: int = 0):
    return lambda t: t + base + np.random.default_rng(seed).integers(lo, hi + 1, t.size)


def _difference(got: pl.DataFrame, want: pl.DataFrame, column: str) -> float:
    """Mean relative difference of an estimate column, sample by sample."""
    n = min(got.height, want.height)
    a, b = got.sort("t_ns")[column].to_numpy()[:n], want.sort("t_ns")[column].to_numpy()[:n]
    return float(np.nanmean(np.abs(a - b) / np.abs(b)))


def test_receive_times_are_refused_and_the_stamps_replay_the_clean_run(model1, tmp_path):
    """log_time = sample time + 0–1.5 ms latency, header.stamp = sample time."""
    native, run, clean = model1
    path = tmp_path / "receive.mcap"
    F.write_json(path, run, log_time=_jitter(1, 0, 1_500_000))
    mapping = parse_map(F.mapping(run))
    with pytest.raises(ReplayInputError, match="uneven sampling") as refused:
        replay_log(path, estimators=["structured-vff-fast"], mapping=mapping)
    assert "--time-source header" in str(refused.value) and "--resample" in str(refused.value)
    header = replay_log(path, estimators=["structured-vff-fast"], mapping=mapping,
                        time_source="header")  # fmt: skip
    assert_same_estimates(header.table, clean)
    resampled = replay_log(
        path, estimators=["structured-vff-fast"], mapping=mapping, resample_hz=300.0
    ).table
    for column, tolerance in RESAMPLE_TOLERANCE.items():
        assert _difference(resampled, clean, column) < tolerance, column


@pytest.mark.parametrize(
    "clock",
    [
        _jitter(2, -500_000, 500_000, 1_000_000),  # ±0.5 ms on the stamps
        lambda t: (t // 1_000_000) * 1_000_000,  # stamped to whole milliseconds
    ],
    ids=["jittered", "quantised"],
)
def test_a_damaged_clock_is_refused_and_resampled_within_tolerance(model1, tmp_path, clock):
    native, run, clean = model1
    path = tmp_path / "clock.mcap"
    F.write_json(path, run, log_time=clock, stamp=clock)
    mapping = parse_map(F.mapping(run))
    for source in ("log", "header"):
        with pytest.raises(ReplayInputError, match="uneven sampling.*--resample HZ"):
            read_streams(path, mapping=mapping, time_source=source)
    resampled = replay_log(
        path, estimators=["structured-vff-fast"], mapping=mapping, resample_hz=300.0
    ).table
    for column, tolerance in RESAMPLE_TOLERANCE.items():
        assert _difference(resampled, clean, column) < tolerance, column


def test_a_small_jitter_replays_at_the_rate_info_shows(model1, tmp_path):
    """±0.1 ms on the stamps is within the clock's tolerance: the samples replay as they are,
    at the least-squares rate (the median step would say 303 Hz), which info shows too."""
    native, run, clean = model1
    path = tmp_path / "small.mcap"
    clock = _jitter(3, -100_000, 100_000, 1_000_000)
    F.write_json(path, run, log_time=clock, stamp=clock)
    mapping = parse_map(F.mapping(run))
    streams = read_streams(path, mapping=mapping)
    rates = {c["topic"]: c["rate_hz"] for c in log_info(path)["channels"]}
    assert streams.sample_rate_hz == rates["/front/imu"] == 300.0
    out = replay_log(path, estimators=["structured-vff-fast"], mapping=mapping)
    assert_same_estimates(out.table, clean, ESTIMATE_COLUMNS[1:])  # the times are others


def test_resampling_an_even_log_at_its_own_rate_changes_nothing(model2):
    native, _, clean = model2
    out = replay_log(native, estimators=ROUND_TRIP_ESTIMATORS, resample_hz=300.0)
    assert_same_estimates(out.table, clean)


def test_a_streamed_resampled_replay_equals_the_replay_in_memory(model1, tmp_path):
    _, run, _ = model1
    path = tmp_path / "receive.mcap"
    F.write_json(path, run, log_time=_jitter(1, 0, 1_500_000))
    settings = {"mapping": parse_map(F.mapping(run)), "resample_hz": 250.0}
    whole = read_streams(path, **settings)
    parts = list(iter_streams(path, window_s=0.7, **settings))
    assert len(parts) > 20
    np.testing.assert_array_equal(np.concatenate([p.t_ns for p in parts]), whole.t_ns)
    for key, values in whole.signals.items():
        joined = np.concatenate([p.signals[key] for p in parts])
        np.testing.assert_array_equal(joined.view(np.uint64), values.view(np.uint64), key)
    assert whole.sample_rate_hz == 250.0 and np.all(np.diff(whole.t_ns) - 4_000_000 <= 1)


def run_cli(*args: str) -> subprocess.CompletedProcess:
    """``railsim ARGS`` in this process (the console script's ``main``), its output caught."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(list(args))
    return subprocess.CompletedProcess(args, code, out.getvalue(), err.getvalue())


def test_info_lists_encodings_decoding_and_time_sources(model1, tmp_path):
    _, run, _ = model1
    path = tmp_path / "receive.mcap"
    short = F.Run(
        run.t_ns[:600],
        run.wheelsets,
        {"front": run.yaw_rate["front"][:600]},
        {"front": run.torque["front"][:600]},
        {"front": {k: v[:600] for k, v in run.states["front"].items()}},
    )
    F.write_ros2(path, short, log_time=_jitter(1, 0, 1_500_000))
    by_log = log_info(path)
    by_header = log_info(path, time_source="header")
    for info in (by_log, by_header):
        (imu,) = (c for c in info["channels"] if c["topic"] == "/front/imu")
        assert imu["decoded"] and imu["time_sources"] == ["log", "publish", "header"]
        assert imu["message_encoding"] == "cdr" and imu["schema"] == "sensor_msgs/msg/Imu"
        assert "angular_velocity.z" in imu["fields"]
    deviation = {
        i["time_source"]: next(c for c in i["channels"] if c["topic"] == "/front/imu")
        for i in (by_log, by_header)
    }
    assert deviation["log"]["step_deviation"] > 0.1
    # integer-nanosecond stamps of 300 Hz step 3333333 or 3333334 ns: 2e-7 of a step
    assert deviation["header"]["step_deviation"] < 1e-6 and deviation["header"]["rate_hz"] == 300
    proc = run_cli("info", str(path), "--time-source", "header")
    assert proc.returncode == 0, proc.stderr
    assert re.search(r"/front/imu .* 300\.000 +0\.0% +yes +cdr / ros2msg sensor_msgs/msg/Imu "
                     r"+\[log, publish, header\]", proc.stdout)  # fmt: skip


def _one_line_error(proc: subprocess.CompletedProcess, code: int, needle: str) -> None:
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == code, proc.stderr
    assert "Traceback" not in proc.stderr
    errors = [line for line in lines if line.startswith("error: ")]
    assert len(errors) == 1 and re.search(needle, errors[0]), proc.stderr
    assert all(re.match(r"(error|warning): \S", line) for line in lines), proc.stderr


@pytest.fixture(scope="module")
def ros2_log(model2, tmp_path_factory):
    _, run, _ = model2
    path = tmp_path_factory.mktemp("ros2") / "field.mcap"
    F.write_ros2(path, run)
    return path, F.mapping(run)


def _with_foreign_channel(path: Path, encoding: str, schema: bool) -> None:
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("Tq", "flatbuffer", b"\x00") if schema else 0
        tq = w.register_channel("/tq", encoding, sid)
        gyro = w.register_channel("/gyro", "json", 0)
        for k in range(600):
            t = round(k * 1e9 / 300)
            w.add_message(gyro, log_time=t, publish_time=t, data=b'{"z": 0.1}')
            w.add_message(tq, log_time=t, publish_time=t, data=b"\x00\x01\x00\x00")
        w.finish()


@pytest.mark.parametrize(
    "change,code,needle",
    [
        (["--map", "yaw_rate=/front/imu.angular_velocity.q"], 2,
         r"--map yaw_rate=/front/imu\.angular_velocity\.q: /front/imu \(sensor_msgs/msg/Imu\) "
         r"has no numeric field 'angular_velocity\.q'"),
        (["--map", "torque=/front/wrench"], 2, r"topic /front/wrench .* has fields .*name one"),
        (["--resample", "0"], 2, r"--resample: must be a positive finite number, got '0'"),
        (["--resample", "-5"], 2, r"--resample: must be a positive finite number, got '-5'"),
        (["--resample", "301"], 1, r"--resample 301: above the rate of the clock /front/imu, "
         r"300\.000 Hz"),
        (["--time-source", "gps"], 2, r"--time-source: invalid choice: 'gps'"),
        (["--param", "vehicle.wheelset.weight_kg=1"], 2, r"unknown vehicle key "
         r"'vehicle\.wheelset\.weight_kg'"),
        (["--param", "vehicle.wheelset.mass_kg=-3"], 2, r"mass_kg must be a positive"),
        (["--param", "vehicle.speed_m_s=fast"], 2, r"vehicle\.speed_m_s: 'fast' is not a number"),
        (["--vehicle", "/nonexistent.toml"], 2, r"/nonexistent\.toml: cannot read"),
    ],
)  # fmt: skip
def test_bad_field_replay_input_is_one_line_and_writes_nothing(
    ros2_log, tmp_path, change, code, needle
):
    path, entries = ros2_log
    out = tmp_path / "e.parquet"
    # a key is mapped once: the change replaces the entry of its key
    changed = {c.split("=", 1)[0] for c in change[1::2]} if change[0] == "--map" else set()
    kept = [e for e in entries if e.split("=", 1)[0] not in changed]
    args = [a for e in kept for a in ("--map", e)] + change
    proc = run_cli("replay", str(path), *args, "--estimator", "lse", "--out", str(out))
    _one_line_error(proc, code, needle)
    assert not out.exists() and list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "encoding,schema,needle",
    [
        ("flatbuffer", True, r"channel /tq has message encoding 'flatbuffer' \(schema encoding "
         r"'flatbuffer'\), which railsim does not decode .*--map KEY=TOPIC\.FIELD"),
        ("cdr", False, r"channel /tq has message encoding 'cdr' \(no schema\), railsim needs its "
         r"'ros2msg' schema"),
    ],
)  # fmt: skip
def test_a_mapped_channel_railsim_cannot_decode_is_named(tmp_path, encoding, schema, needle):
    path = tmp_path / "foreign.mcap"
    _with_foreign_channel(path, encoding, schema)
    out = tmp_path / "e.parquet"
    proc = run_cli("replay", str(path), "--map", "yaw_rate=/gyro", "--map", "torque=/tq",
                   "--estimator", "lse", "--out", str(out))  # fmt: skip
    _one_line_error(proc, 1, needle)
    assert not out.exists()
    # left unmapped, the channel is ignored (the replay then lacks a torque: another line)
    proc = run_cli("replay", str(path), "--map", "yaw_rate=/gyro", "--estimator", "lse",
                   "--out", str(out))  # fmt: skip
    _one_line_error(proc, 1, r"no channel for the front torque")


def test_the_vehicle_of_a_field_log_is_given_and_recorded(ros2_log, tmp_path):
    path, entries = ros2_log
    mapping = parse_map(entries)
    default = replay_log(path, estimators=["lse"], mapping=mapping)
    (warning,) = default.warnings
    assert "no vehicle description" in warning and "vehicle.wheelset.mass_kg=1250" in warning
    toml = tmp_path / "vehicle.toml"
    toml.write_text("[vehicle]\nspeed_m_s = 60.0\n[vehicle.wheelset]\nmass_kg = 1400.0\n")
    out = tmp_path / "e.parquet"
    proc = run_cli(
        "replay", str(path), *[a for e in entries for a in ("--map", e)], "--estimator", "lse",
        "--vehicle", str(toml), "--param", "vehicle.wheelset.mass_kg=1300", "--out", str(out),
        "--quiet",
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    (line,) = proc.stderr.strip().splitlines()
    assert "vehicle.wheelset.yaw_inertia_kg_m2=700" in line and "wheelset.mass_kg" not in line
    assert "speed_m_s" not in line  # given in the file
    record = json.loads(pq.read_metadata(out).metadata[TABLE_METADATA_KEY.encode()])
    assert record["vehicle"]["vehicle.wheelset.mass_kg"] == 1300.0  # --param over the file
    assert record["vehicle"]["vehicle.speed_m_s"] == 60.0
    assert record["vehicle_source"] == "defaults, given" and record["estimators"] == ["lse"]
    # the gain the estimates imply depends on the vehicle: it is the one used
    table = pl.read_parquet(out)
    assert not np.array_equal(
        table["implied_torque_N_m"].to_numpy(), default.table["implied_torque_N_m"].to_numpy()
    )


def test_the_sensor_noise_of_a_field_log_is_given_and_recorded(ros2_log, tmp_path):
    """A field log states no sensor noise: ``--param noise.*`` (or a ``[noise]`` table)
    gives it to the estimators that take it, and the table records it; a bad value is one
    line before the log is read."""
    path, entries = ros2_log
    maps = [a for e in entries for a in ("--map", e)]
    default = replay_log(path, estimators=["ekf"], mapping=parse_map(entries))
    toml = tmp_path / "sensors.toml"
    toml.write_text("[noise]\nyaw_rate_rad_s = 3e-4\nyaw_angle_rad = 3e-5\n")
    out = tmp_path / "e.parquet"
    proc = run_cli(
        "replay", str(path), *maps, "--estimator", "ekf", "--vehicle", str(toml),
        "--param", "noise.lateral_velocity_m_s=3e-4", "--out", str(out), "--quiet",
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    record = json.loads(pq.read_metadata(out).metadata[TABLE_METADATA_KEY.encode()])
    assert record["sensor_noise"] == {
        "yaw_rate_rad_s": 3e-4,
        "lateral_displacement_m": SensorNoise().lateral_displacement_m,
        "lateral_velocity_m_s": 3e-4,
        "yaw_angle_rad": 3e-5,
    }
    told = pl.read_parquet(out)
    assert not np.array_equal(told["f11_hat_N"].to_numpy(), default.table["f11_hat_N"].to_numpy())
    proc = run_cli(
        "replay", str(path), *maps, "--estimator", "ekf", "--param", "noise.yaw_rate_rad_s=-1",
        "--out", str(tmp_path / "bad.parquet"),
    )  # fmt: skip
    _one_line_error(proc, 2, r"noise: .*yaw_rate_rad_s")
    assert not (tmp_path / "bad.parquet").exists()


def test_a_simulated_log_records_its_own_vehicle(model2, tmp_path):
    native, _, _ = model2
    out = tmp_path / "e.parquet"
    assert main(["replay", str(native), "--estimator", "lse", "--out", str(out), "--quiet"]) == 0
    record = json.loads(pq.read_metadata(out).metadata[TABLE_METADATA_KEY.encode()])
    assert record["vehicle_source"] == "log" and record["vehicle"]["vehicle.speed_m_s"] == 83.0


def test_the_default_estimators_follow_the_signals_of_the_log(tmp_path, model2):
    short = tmp_path / "short.mcap"
    record_run(
        RunSettings(model=2, duration_s=0.5, seed=1),
        make_controller("oracle"),
        short,
        controller_name="oracle",
    )
    out = replay_log(short)
    names = [e["estimator"] for e in out.events if e["kind"] == "summary"]
    assert names == [*PAPER_ESTIMATORS, *STATE_ESTIMATORS]
    (note,) = (e["message"] for e in out.events if e["kind"] == "note")
    assert "fused, structured-vff-fast as the log has the states" in note
    _, run, _ = model2
    lean = tmp_path / "lean.mcap"
    F.write_json(lean, F.Run(run.t_ns[:300], ("front",), {"front": run.yaw_rate["front"][:300]},
                             {"front": run.torque["front"][:300]}, {"front": {}}))  # fmt: skip
    proc = run_cli("replay", str(lean), "--map", "yaw_rate=/front/imu.angular_velocity.z",
                   "--map", "torque=/front/wrench.wrench.torque.z", "--out",
                   str(tmp_path / "e.parquet"))  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "estimators lse, lae, lae-vff" in proc.stdout
    assert "fused, structured-vff-fast left out: the log has no front.lateral_displacement" in (
        proc.stdout
    )


# --- CSV ---------------------------------------------------------------------------------------

N_CSV = 900


def _csv_signals():
    rng = np.random.default_rng(8)
    t_ns = np.round(np.arange(N_CSV) * (1e9 / 300)).astype(np.int64)
    return t_ns, rng.normal(0, 0.05, N_CSV), rng.normal(0, 1e3, N_CSV)


def _import(csv: Path, out: Path, *extra: str) -> subprocess.CompletedProcess:
    return run_cli("import-csv", str(csv), "--map", "yaw_rate=gyro", "--map", "torque=tq",
                   *extra, "--out", str(out))  # fmt: skip


def _table(time_column: str, times: list[str], gyro: np.ndarray, tq: np.ndarray) -> str:
    rows = (f"{s},{float(g)!r},{float(q)!r}" for s, g, q in zip(times, gyro, tq, strict=True))
    return f"{time_column},gyro,tq\n" + "\n".join(rows) + "\n"


def _seconds(t_ns: np.ndarray) -> list[str]:
    return [f"{t // 10**9}.{t % 10**9:09d}" for t in t_ns.tolist()]


@pytest.mark.parametrize(
    "variant",
    ["time_ms", "iso", "units_row_deg_s", "negative_start", "epoch_s", "inferred_s"],
)
def test_csv_as_loggers_write_it_imports_the_same_samples(tmp_path, variant):
    t_ns, gyro, tq = _csv_signals()
    csv, out = tmp_path / "field.csv", tmp_path / "field.mcap"
    extra: list[str] = []
    want_t = t_ns
    lines = []
    if variant == "time_ms":
        lines = ["time_ms,gyro,tq"] + [
            f"{t // 10**6}.{t % 10**6:06d},{float(g)!r},{float(q)!r}"
            for t, g, q in zip(t_ns, gyro, tq, strict=True)
        ]
        extra = ["--time-column", "time_ms"]
    elif variant == "iso":
        stamps = np.datetime64("2026-05-04T10:15:00", "ns") + t_ns.astype("timedelta64[ns]")
        lines = ["stamp,gyro,tq"] + [
            f"{np.datetime_as_string(s, unit='ns')}Z,{float(g)!r},{float(q)!r}"
            for s, g, q in zip(stamps, gyro, tq, strict=True)
        ]
        extra = ["--time-column", "stamp"]
        want_t = stamps.astype(np.int64)
    elif variant == "units_row_deg_s":
        lines = ["t_s,gyro,tq", "s,deg/s,N m"] + [
            f"{s},{float(np.degrees(g))!r},{float(q)!r}"
            for s, g, q in zip(_seconds(t_ns), gyro, tq, strict=True)
        ]
        extra = ["--skip-rows", "1", "--scale", f"yaw_rate={np.pi / 180!r}"]
    elif variant == "negative_start":
        shifted = t_ns - 2_500_000_000
        lines = ["t_s,gyro,tq"] + [
            f"{'-' if t < 0 else ''}{abs(t) // 10**9}.{abs(t) % 10**9:09d},{float(g)!r},"
            f"{float(q)!r}"
            for t, g, q in zip(shifted, gyro, tq, strict=True)
        ]
    elif variant == "epoch_s":
        epoch = t_ns + 1_777_000_000 * 10**9
        lines = ["time,gyro,tq"] + [
            f"{s},{float(g)!r},{float(q)!r}"
            for s, g, q in zip(_seconds(epoch), gyro, tq, strict=True)
        ]
        extra = ["--time-column", "time"]
        want_t = epoch
    elif variant == "inferred_s":
        lines = ["time,gyro,tq"] + [
            f"{s},{float(g)!r},{float(q)!r}"
            for s, g, q in zip(_seconds(t_ns), gyro, tq, strict=True)
        ]
        extra = ["--time-column", "time"]
    csv.write_text("\n".join(lines) + "\n")
    proc = _import(csv, out, *extra)
    assert proc.returncode == 0, proc.stderr
    warned = proc.stderr.strip().splitlines()
    expected = {
        "negative_start": ["starts at -2.500000 s (a pre-trigger): shifted to start at 0"],
        "epoch_s": ["read in s (from its epoch magnitude)"],
        "inferred_s": ["read in s (the one unit giving 10-100000 Hz)"],
    }.get(variant, [])
    assert len(warned) == len(expected) and all(
        w.startswith("warning: ") and e in w for w, e in zip(warned, expected, strict=True)
    ), proc.stderr
    data = read_log(out)
    np.testing.assert_array_equal(data["/front/yaw_rate"].t_ns, want_t)
    yaw = data["/front/yaw_rate"].columns["yaw_rate_rad_s"]
    if variant == "units_row_deg_s":
        np.testing.assert_allclose(yaw, gyro, rtol=1e-15)  # deg → rad: one rounding each way
    else:
        np.testing.assert_array_equal(yaw, gyro)
    np.testing.assert_array_equal(data["/front/torque"].columns["torque_N_m"], tq)


def _bad_csv(kind: str, path: Path) -> list[str]:
    """A CSV with one problem, and the extra options."""
    t_ns, gyro, tq = _csv_signals()
    rows = [
        [s, repr(float(g)), repr(float(q))]
        for s, g, q in zip(_seconds(t_ns), gyro, tq, strict=True)
    ]
    extra: list[str] = []
    if kind == "nan":
        rows[5][0] = "nan"
    elif kind == "inf":
        rows[5][0] = "-inf"
    elif kind == "empty":
        rows[5][0] = ""
    elif kind == "text":
        rows[5][0] = "t+5"
    elif kind == "overflow":
        rows[5][0] = "99999999999999999999"
    elif kind == "not_increasing":
        rows[5][0] = rows[4][0]
    elif kind == "units_row":
        rows.insert(0, ["s", "rad/s", "N m"])
    elif kind == "unit_contradicts":
        extra = ["--time-unit", "ms"]
    if kind == "binary":
        path.write_bytes(bytes(range(256)) * 40)
        return extra
    path.write_text("t_s,gyro,tq\n" + "\n".join(",".join(r) for r in rows) + "\n")
    return extra


@pytest.mark.parametrize(
    "kind,code,needle",
    [
        ("nan", 1, r"line 7: time 'nan' is not finite"),
        ("inf", 1, r"line 7: time '-inf' is not finite"),
        ("empty", 1, r"line 7: no time"),
        ("text", 1, r"line 7: time 't\+5' is neither a number nor an ISO-8601 time"),
        ("overflow", 1, r"line 7: time '99999999999999999999' in s is beyond the int64"),
        ("not_increasing", 1, r"line 7: the time column 't_s' is not strictly increasing"),
        ("units_row", 1, r"line 2: time 's' is neither a number .*give --skip-rows 1"),
        ("unit_contradicts", 2, r"--time-unit ms contradicts the time column's name 't_s'"),
        ("binary", 1, r"not a text CSV file \(a NUL byte at byte 0\)"),
    ],
)
def test_bad_csv_is_one_line_without_numpy_warnings(tmp_path, kind, code, needle):
    csv, out = tmp_path / "bad.csv", tmp_path / "field.mcap"
    extra = _bad_csv(kind, csv)
    proc = _import(csv, out, *extra)
    _one_line_error(proc, code, needle)
    assert "warning" not in proc.stderr and not out.exists()  # numpy's would be printed too


def test_a_unit_that_contradicts_the_data_names_the_unit_that_fits(tmp_path):
    t_ns, gyro, tq = _csv_signals()
    csv, out = tmp_path / "t.csv", tmp_path / "t.mcap"
    csv.write_text(_table("time", _seconds(t_ns), gyro, tq))
    proc = _import(csv, out, "--time-column", "time", "--time-unit", "ms")
    needle = r"read in ms \(given\) gives a sample rate of 300000 Hz, outside 10-100000 Hz: "
    _one_line_error(proc, 1, needle + r"the unit contradicts the data \(s gives 300\.000 Hz\)")
    # an ambiguous column (20 Hz in s, or 20 kHz in ms) needs the unit
    csv.write_text("time,gyro,tq\n" + "\n".join(f"{k * 0.05:.2f},0.1,1.0" for k in range(100)))
    proc = _import(csv, out, "--time-column", "time")
    _one_line_error(proc, 1, r"names no unit and its values do not tell it .*give --time-unit")


def test_csv_resampled_on_import_replays_like_the_replay_resampling(tmp_path, model1):
    """import-csv --resample and replay --resample are the same resampling."""
    _, run, _ = model1
    t = _jitter(2, -500_000, 500_000, 1_000_000)(run.t_ns[:1500])
    csv, out = tmp_path / "j.csv", tmp_path / "j.mcap"
    gyro, tq = run.yaw_rate["front"][:1500], run.torque["front"][:1500]
    csv.write_text(_table("t_s", _seconds(t), gyro, tq))
    proc = _import(csv, out, "--resample", "300")
    assert proc.returncode == 0, proc.stderr
    imported = read_streams(out)
    field = tmp_path / "j_field.mcap"
    F.write_json(field, F.Run(run.t_ns[:1500], ("front",), {"front": gyro}, {"front": tq},
                              {"front": {}}), log_time=lambda _: t)  # fmt: skip
    entries = ["yaw_rate=/front/imu.angular_velocity.z", "torque=/front/wrench.wrench.torque.z"]
    replayed = read_streams(field, mapping=parse_map(entries), resample_hz=300.0)
    np.testing.assert_array_equal(
        imported.t_ns - imported.t_ns[0], replayed.t_ns - replayed.t_ns[0]
    )
    for key in ("front.yaw_rate", "front.torque"):
        np.testing.assert_array_equal(imported.signals[key], replayed.signals[key], key)


def test_no_numpy_warning_escapes_a_field_replay(ros2_log):
    path, entries = ros2_log
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        warnings.simplefilter("ignore", UserWarning)
        replay_log(path, estimators=["lse"], mapping=parse_map(entries))


@pytest.mark.parametrize(
    "byte,bit", [(3, 0x10), (0, 0x01)], ids=["clock refused", "clock passes, sum differs"]
)
def test_a_damaged_message_index_of_a_field_log_is_found(model2, tmp_path, byte, bit):
    """The clock of a one-sample channel is read from the message indexes: a flipped bit there
    is named, not replayed (mcap's writers leave the data section's CRC out by default)."""
    from mcap.reader import make_reader

    _, run, _ = model2
    path = tmp_path / "ros2.mcap"
    F.write_ros2(path, run)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    imu = next(c.id for c in summary.channels.values() if c.topic == "/front/imu")
    offset = summary.chunk_indexes[0].message_index_offsets[imu]
    blob = bytearray(path.read_bytes())
    blob[offset + 9 + 6 + 16 + byte] ^= bit  # the second entry's log time
    path.write_bytes(bytes(blob))
    proc = run_cli("replay", str(path), *[a for e in F.mapping(run) for a in ("--map", e)],
                   "--estimator", "lse", "--out", str(tmp_path / "e.parquet"))  # fmt: skip
    _one_line_error(proc, 1, r"the message indexes of /front/imu disagree with its messages")
    assert not (tmp_path / "e.parquet").exists()
