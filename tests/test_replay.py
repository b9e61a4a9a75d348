"""Replay: any log through the estimators, the topic map, field data in and out, Rerun out."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from mcap.writer import Writer

from railsim.cli import main
from railsim.controllers import make_controller
from railsim.params import RunSettings
from railsim.recording import read_log
from railsim.run import record_run
from replay.reader import ReplayInputError, parse_map, read_streams
from replay.run import Outputs, replay_log


def test_replay_reproduces_the_recorded_self_tuning_estimates(self_tuning_log):
    path, result = self_tuning_log
    out = replay_log(path, estimators=["lae-vff"])
    for ws in ("front", "rear"):
        rows = out.table.filter((pl.col("wheelset") == ws) & (pl.col("estimator") == "lae-vff"))
        recorded = result.records[f"/{ws}/estimate"]
        for j, col in enumerate(("f11_hat_N", "f22_hat_N", "f_wheel_hat_N", "conicity_hat")):
            np.testing.assert_array_equal(rows[col].to_numpy(), recorded[:, j])
        # the implied torque of the replayed gain is the torque the controller applied (the
        # replay forms −z Kᵀ for a block of samples, the controller −K z per sample: the same
        # sums in another order, equal to the last bits)
        np.testing.assert_allclose(
            rows["implied_torque_N_m"].to_numpy(),
            rows["recorded_torque_N_m"].to_numpy(),
            rtol=1e-12,
            atol=1e-9,
        )


def test_independent_instances_per_wheelset_and_estimator(self_tuning_log):
    path, _ = self_tuning_log
    out = replay_log(path, estimators=["lse", "lae"])
    counts = out.table.group_by("wheelset", "estimator").len().sort("wheelset", "estimator")
    assert counts["len"].to_list() == [1200] * 4
    assert {"f11_N", "f22_N", "conicity", "gain_norm", "k_0"} <= set(out.table.columns)


def test_time_range(self_tuning_log):
    path, _ = self_tuning_log
    out = replay_log(path, estimators=["lse"], start_s=1.0, end_s=2.5)
    t = out.table["t_s"].to_numpy()
    assert t.min() >= 1.0 - 1e-9 and t.max() < 2.5
    assert out.table.filter(pl.col("wheelset") == "front").height == 450


def _json_log(path: Path, *, truth: bool, rate: float = 300.0, n: int = 900, jitter=None):
    """A field-style log written with the mcap library: JSON, other names, nested fields."""
    rng = np.random.default_rng(0)
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("Imu", "jsonschema", json.dumps({"type": "object"}).encode())
        imu = w.register_channel("/imu/data", "json", sid)
        act = w.register_channel("/actuator/front/torque", "json", sid)
        for k in range(n):
            t = int(round(k * 1e9 / rate)) + (0 if jitter is None else jitter(k))
            gyro = {"angular_velocity": {"x": 0.0, "y": 0.0, "z": float(rng.normal(0, 0.05))}}
            w.add_message(imu, log_time=t, publish_time=t, data=json.dumps(gyro).encode())
            cmd = {"value": float(rng.normal(0, 1e3))}
            w.add_message(act, log_time=t, publish_time=t, data=json.dumps(cmd).encode())
        w.finish()


def test_topic_map_on_a_log_written_with_the_mcap_library(tmp_path):
    log = tmp_path / "field.mcap"
    _json_log(log, truth=False)
    mapping = parse_map(["yaw_rate=/imu/data.angular_velocity.z", "torque=/actuator/front/torque"])
    streams = read_streams(log, mapping=mapping)
    assert streams.wheelsets == ("front",)
    assert streams.sample_rate_hz == pytest.approx(300.0)
    out = replay_log(log, estimators=["lse"], mapping=mapping)
    assert out.table.height == 900
    assert "f11_N" not in out.table.columns  # no truth in the log: no truth columns


def test_missing_channel_names_it_and_lists_the_log(tmp_path):
    log = tmp_path / "field.mcap"
    _json_log(log, truth=False)
    with pytest.raises(ReplayInputError, match="front yaw rate.*/actuator/front/torque"):
        read_streams(log)


def test_uneven_and_duplicated_timestamps_are_refused(tmp_path):
    log = tmp_path / "gap.mcap"
    _json_log(log, truth=False, jitter=lambda k: 50_000_000 if k > 400 else 0)
    mapping = parse_map(["yaw_rate=/imu/data.angular_velocity.z", "torque=/actuator/front/torque"])
    with pytest.raises(ReplayInputError, match="uneven sampling at t = 1.3"):
        read_streams(log, mapping=mapping)


def test_csv_to_mcap_to_replay_round_trip(tmp_path, self_tuning_log):
    path, result = self_tuning_log
    data = read_log(path)
    csv = tmp_path / "field.csv"
    pl.DataFrame(
        {
            "time": data["/front/yaw_rate"].t_ns / 1e9,
            "gyro_z": data["/front/yaw_rate"].columns["yaw_rate_rad_s"],
            "tq": data["/front/torque"].columns["torque_N_m"],
            "speed_kmh": np.full(len(data["/front/yaw_rate"].t_ns), 299.0),
        }
    ).write_csv(csv)
    log = tmp_path / "field.mcap"
    assert (
        main(
            [
                "import-csv",
                str(csv),
                "--time-column",
                "time",
                "--map",
                "yaw_rate=gyro_z",
                "--map",
                "torque=tq",
                "--out",
                str(log),
            ]
        )
        == 0
    )
    got = read_log(log)
    assert "/field/speed_kmh" in got
    out = replay_log(log, estimators=["lae-vff"])
    est = out.table["f_wheel_hat_N"].to_numpy()
    # CSV keeps 15+ significant digits: the estimates match the simulation's to rounding
    np.testing.assert_allclose(est, result.records["/front/estimate"][:, 2], rtol=1e-6)


def test_export_foxglove_one_sample_per_message(tmp_path, self_tuning_log):
    path, _ = self_tuning_log
    out = tmp_path / "plot.mcap"
    assert main(["export-foxglove", str(path), "--out", str(out), "--end", "1"]) == 0
    from mcap.reader import make_reader

    with open(out, "rb") as f:
        reader = make_reader(f)
        n = 0
        for _schema, _channel, message in reader.iter_messages(topics=["/front/yaw_rate"]):
            body = json.loads(message.data)
            assert message.log_time == body["timestamp"]["sec"] * 10**9 + body["timestamp"]["nsec"]
            assert set(body) == {"timestamp", "yaw_rate_rad_s"}
            n += 1
    assert n == 300


def run_cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "railsim.cli", *args], capture_output=True, text=True, timeout=300
    )


def test_rrd_written_by_replay_verifies_and_holds_the_entities(tmp_path, self_tuning_log):
    path, _ = self_tuning_log
    rrd = tmp_path / "run.rrd"
    proc = run_cli(
        "replay",
        str(path),
        "--estimator",
        "lse",
        "--estimator",
        "lae-vff",
        "--rrd",
        str(rrd),
        "--out",
        str(tmp_path / "e.parquet"),
        "--quiet",
    )
    assert proc.returncode == 0, proc.stderr
    rerun = Path(sys.executable).with_name("rerun")
    verify = subprocess.run([str(rerun), "rrd", "verify", str(rrd)], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stderr
    from collections import Counter

    from rerun.chunk import RrdReader

    rows: Counter = Counter()
    for chunk in RrdReader(rrd).stream():
        if not chunk.is_static and "Scalars:scalars" in chunk.to_record_batch().schema.names:
            rows[chunk.entity_path] += chunk.num_rows
    table = pl.read_parquet(tmp_path / "e.parquet")
    for ws in ("front", "rear"):
        mine = table.filter((pl.col("wheelset") == ws) & (pl.col("estimator") == "lae-vff"))
        # every estimate has its valid flag; the estimates drawn are the valid ones
        assert rows[f"/params/valid/{ws}/lae-vff"] == mine.height == 1200
        assert rows[f"/params/f_wheel/{ws}/lae-vff"] == mine["valid"].sum()


def test_replay_rrd_draws_the_interval_bands_of_an_estimator_with_standard_errors(
    tmp_path, self_tuning_log
):
    """structured-lse gives standard errors: its f11 band is estimate ± 1.96 se of the
    estimates file, on the valid samples; lae-vff gives none, so it has no band."""
    from rerun.chunk import RrdReader

    path, _ = self_tuning_log
    rrd, out = tmp_path / "run.rrd", tmp_path / "e.parquet"
    args = ["--estimator", "structured-lse", "--estimator", "lae-vff"]
    proc = run_cli("replay", str(path), *args, "--rrd", str(rrd), "--out", str(out), "--quiet")
    assert proc.returncode == 0, proc.stderr
    got: dict[str, list] = {}
    for chunk in RrdReader(rrd).stream():
        batch = chunk.to_record_batch()
        if chunk.is_static or "Scalars:scalars" not in batch.schema.names:
            continue
        values = [v[0] for v in batch.column("Scalars:scalars").to_pylist()]
        got.setdefault(chunk.entity_path, []).extend(values)
    assert not [e for e in got if "/lae-vff/" in e]
    table = pl.read_parquet(out).filter(
        pl.col("estimator") == "structured-lse",
        pl.col("wheelset") == "front",
        pl.col("valid"),
        pl.col("f11_se_N").is_not_nan(),
    )
    assert table.height > 0
    upper = (table["f11_hat_N"] + 1.96 * table["f11_se_N"]).to_numpy()
    np.testing.assert_allclose(got["/params/f11/front/structured-lse/upper"], upper, rtol=1e-15)


@pytest.mark.parametrize(
    "args,code,needle",
    [
        (["--estimator", "nope", "--out", "x.parquet"], 2, "available: "),
        (["--map", "yaw_rate=/nope", "--out", "x.parquet"], 2, "no topic '/nope'"),
        (["--map", "bogus=/front/yaw_rate", "--out", "x.parquet"], 2, "unknown key"),
        ([], 2, "give --out"),
    ],
)
def test_replay_bad_input_is_one_line(tmp_path, self_tuning_log, args, code, needle):
    path, _ = self_tuning_log
    args = [a if a != "x.parquet" else str(tmp_path / a) for a in args]
    proc = run_cli("replay", str(path), *args, "--quiet")
    assert proc.returncode == code, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], proc.stderr


def test_replay_of_an_empty_log_fails_with_one_line(tmp_path):
    log = tmp_path / "empty.mcap"
    with open(log, "wb") as f:
        w = Writer(f)
        w.start()
        w.finish()
    proc = run_cli("replay", str(log), "--out", str(tmp_path / "e.parquet"), "--quiet")
    assert proc.returncode == 1
    assert "no samples" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


def test_a_structured_estimator_names_the_state_channels_a_field_log_lacks(tmp_path):
    log = tmp_path / "field.mcap"
    _json_log(log, truth=False)
    mapping = parse_map(["yaw_rate=/imu/data.angular_velocity.z", "torque=/actuator/front/torque"])
    out = replay_log(log, estimators=["lae-vff", "structured-vff-fast"], mapping=mapping)
    vehicle, warning = out.warnings  # a field log: the default vehicle, and the channels
    assert "no vehicle description" in vehicle
    assert "structured-vff-fast (front)" in warning and "lateral_velocity" in warning
    assert "yaw_angle" in warning and "--map" in warning
    rows = out.table.filter(pl.col("estimator") == "structured-vff-fast")
    assert not rows["valid"].any()
    # the paper's estimator runs on (u, ψ̇) alone
    assert out.table.filter(pl.col("estimator") == "lae-vff")["valid"].any()


def test_estimates_table_carries_the_identifiability_diagnostic(self_tuning_log):
    out = replay_log(self_tuning_log[0], estimators=["lae-vff", "structured-vff-fast"])
    for (name, ws), rows in out.table.group_by("estimator", "wheelset", maintain_order=True):
        cond = rows["condition_number"].to_numpy()
        info = rows["min_information"].to_numpy()
        # NaN only before the first re-design, then held between re-designs
        first = np.argmax(np.isfinite(cond))
        assert first > 0 and np.isfinite(cond[first:]).all() and (cond[first:] >= 1).all()
        assert (info[first:] > 0).all()
        assert len(np.unique(cond[first:])) > 1, (name, ws)


def _in_order(table: pl.DataFrame, estimators) -> pl.DataFrame:
    order = {name: i for i, name in enumerate(estimators)}
    return (
        table.with_columns(_o=pl.col("estimator").replace_strict(order))
        .sort("_o", "wheelset", "t_ns")
        .drop("_o")
    )


@pytest.mark.parametrize("window_s", [0.35, 1.0, 2.5, 100.0])
def test_windows_put_end_to_end_are_the_whole_log(self_tuning_log, window_s):
    """iter_streams against read_streams: the same clock, the same held signals, with the
    windows' edges inside batches of samples (0.35 s) or on them (1 s), also in a range."""
    from replay.reader import iter_streams

    path, _ = self_tuning_log
    for rng in ((None, None), (0.4, 3.3)):
        whole = read_streams(path, start_s=rng[0], end_s=rng[1])
        parts = list(iter_streams(path, start_s=rng[0], end_s=rng[1], window_s=window_s))
        np.testing.assert_array_equal(np.concatenate([p.t_ns for p in parts]), whole.t_ns)
        assert {p.sample_rate_hz for p in parts} == {whole.sample_rate_hz}
        for key, values in whole.signals.items():
            joined = np.concatenate([p.signals[key] for p in parts])
            np.testing.assert_array_equal(joined, values)


def test_windows_of_a_field_log_hold_values_across_their_edges(tmp_path):
    """One-sample JSON messages, the torque at a tenth of the clock's rate: a window that
    starts between two torque samples holds the last one from the window before."""
    from replay.reader import iter_streams

    log = tmp_path / "field.mcap"
    rng = np.random.default_rng(1)
    with open(log, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("S", "jsonschema", b"{}")
        imu = w.register_channel("/imu", "json", sid)
        act = w.register_channel("/tq", "json", sid)
        for k in range(3000):
            t = int(round(k * 1e9 / 300))
            w.add_message(imu, log_time=t, publish_time=t, data=json.dumps(
                {"z": float(rng.normal())}).encode())  # fmt: skip
            if k % 10 == 3:
                w.add_message(act, log_time=t, publish_time=t, data=json.dumps(
                    {"value": float(k)}).encode())  # fmt: skip
        w.finish()
    mapping = parse_map(["yaw_rate=/imu", "torque=/tq"])
    whole = read_streams(log, mapping=mapping)
    parts = list(iter_streams(log, mapping=mapping, window_s=0.77))
    assert len(parts) > 10
    torque = np.concatenate([p.signals["front.torque"] for p in parts])
    np.testing.assert_array_equal(torque, whole.signals["front.torque"])
    assert np.isnan(torque[:3]).all() and torque[3] == 3.0 and torque[-1] == 2993.0


def test_a_clock_step_across_a_window_edge_is_refused(tmp_path):
    from replay.reader import iter_streams

    log = tmp_path / "gap.mcap"
    _json_log(log, truth=False, jitter=lambda k: 50_000_000 if k >= 600 else 0)
    mapping = parse_map(["yaw_rate=/imu/data.angular_velocity.z", "torque=/actuator/front/torque"])
    with pytest.raises(ReplayInputError, match="uneven sampling at t = 1.99"):
        list(iter_streams(log, mapping=mapping, window_s=2.0))  # the jump is at the edge


@pytest.mark.parametrize("window_s", [0.9, 3.0])
def test_a_streamed_replay_equals_the_replay_in_memory(self_tuning_log, tmp_path, window_s):
    """The same table (rows reordered window by window), the same events, for block and
    per-sample estimators, with the parquet written window by window."""
    path, _ = self_tuning_log
    names = ["lse", "lae-vff", "structured-vff-fast", "ekf"]
    whole = replay_log(path, estimators=names)
    out = tmp_path / "est.parquet"
    streamed = replay_log(path, estimators=names, window_s=window_s, outputs=Outputs(table=out))
    assert streamed.table is None and streamed.rows == whole.table.height
    assert (streamed.samples, streamed.wheelsets) == (len(whole.streams.t_ns), ("front", "rear"))
    from polars.testing import assert_frame_equal

    assert_frame_equal(_in_order(pl.read_parquet(out), names), _in_order(whole.table, names))
    key = lambda e: (e["t_ns"], e["kind"], e["message"])  # noqa: E731
    assert sorted(map(key, streamed.events)) == sorted(map(key, whole.events))
    assert not (tmp_path / "est.parquet.partial").exists()


def test_a_failed_streamed_replay_leaves_no_table(tmp_path):
    log = tmp_path / "gap.mcap"
    _json_log(log, truth=False, jitter=lambda k: 50_000_000 if k > 700 else 0)
    out = tmp_path / "est.parquet"
    mapping = parse_map(["yaw_rate=/imu/data.angular_velocity.z", "torque=/actuator/front/torque"])
    with pytest.raises(ReplayInputError, match="uneven sampling"):
        replay_log(
            log, estimators=["lse"], mapping=mapping, window_s=1.0, outputs=Outputs(table=out)
        )
    assert list(tmp_path.iterdir()) == [log]


def test_replay_reproduces_a_self_tuning_run_with_a_stuck_sensor(tmp_path):
    """The replay keeps a stuck channel from its estimators as the controller does, so it
    reproduces the run's estimates, streamed or not."""
    from railsim import faults as F

    path = tmp_path / "stuck.mcap"
    s = RunSettings(model=2, duration_s=3.0, seed=5, faults=(F.Stuck("front.yaw_rate", 1.0, 2.0),))
    c = make_controller("self-tuning", estimator="structured-vff-fast")
    result = record_run(s, c, path, controller_name="self-tuning")
    assert c.stuck.masked > 250
    for window in (None, 0.8):
        out = tmp_path / "est.parquet"
        replay_log(
            path, estimators=["structured-vff-fast"], window_s=window, outputs=Outputs(table=out)
        )
        table = pl.read_parquet(out)
        for ws in ("front", "rear"):
            rows = table.filter(pl.col("wheelset") == ws).sort("t_ns")
            recorded = result.records[f"/{ws}/estimate"]
            np.testing.assert_array_equal(rows["f11_hat_N"].to_numpy(), recorded[:, 0])
            np.testing.assert_array_equal(rows["conicity_hat"].to_numpy(), recorded[:, 3])


@pytest.mark.parametrize("track", ["straight", "curved"])
def test_the_streams_of_a_run_in_memory_are_those_its_log_gives(tmp_path, track):
    """What the sweep replays without writing a log (``streams_of_run``) is what the log of
    the same run gives, signal for signal: on a curve the EKF's curvature and cant too."""
    from railsim.params import CurveSettings
    from replay.engine import streams_of_run

    curve = CurveSettings(straight_m=20.0, transition_m=100.0)  # into the curve within 2 s
    settings = RunSettings(model=2, track=track, curve=curve, duration_s=2.0, seed=4)
    path = tmp_path / "run.mcap"
    result = record_run(settings, make_controller("oracle"), path, controller_name="oracle")
    memory, logged = streams_of_run(result), read_streams(path)
    assert logged.wheelsets == memory.wheelsets == ("front", "rear")
    np.testing.assert_array_equal(memory.t_ns - memory.t_ns[0], logged.t_ns - logged.t_ns[0])
    assert sorted(memory.signals) == sorted(logged.signals)
    if track == "curved":
        assert {"front.curvature", "front.cant", "rear.curvature", "rear.cant"} <= set(
            memory.signals
        )
        assert np.ptp(memory.signals["front.curvature"]) > 0  # the transition into the curve
    for key, values in memory.signals.items():
        np.testing.assert_allclose(values, logged.signals[key], rtol=1e-6, atol=0, err_msg=key)
