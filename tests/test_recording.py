"""Tests of railsim.recording: round trips, time ranges, truncation, errors, determinism.

Independent checks come from mcap's own reader and writer (chunk boundaries, JSON channels and
foreign encodings written directly) and from the arrays written.
"""

from __future__ import annotations

import json
import os
import struct
import warnings

import numpy as np
import pytest
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import breakup_chunk
from mcap.writer import Writer

from railsim.recording import (
    EVENTS_TOPIC,
    MESSAGE_ENCODING,
    SCHEMA_VERSION,
    LogError,
    LogTruncatedWarning,
    Recorder,
    TopicData,
    export_table,
    format_info,
    iter_batches,
    log_info,
    read_attachments,
    read_events,
    read_log,
    read_metadata,
    unit_of,
)

TOPICS = {
    "/front/yaw_rate": ("yaw_rate_rad_s",),
    "/front/states": ("lateral_velocity_m_s", "lateral_displacement_m", "yaw_angle_rad"),
    "/rear/torque": ("torque_N_m",),
    "/body/true_states": (
        "true_lateral_velocity_m_s",
        "true_lateral_displacement_m",
        "true_yaw_rate_rad_s",
        "true_yaw_angle_rad",
    ),
}
METADATA = {
    "run": {"vehicle.wheelset.mass_kg": "1250.0", "seed": "7"},
    "versions": {"python": "3.11", "numpy": "2.4"},
}
ATTACHMENTS = {"config.json": b'{"seed": 7}', "notes.bin": bytes(range(256))}


def sample_times(n: int, fs: float, k0: int = 0) -> np.ndarray:
    """t_k = round(k 1e9 / fs) ns, the simulator's sample times."""
    return np.round(np.arange(k0, k0 + n) * (1e9 / fs)).astype(np.int64)


def make_data(seed: int = 0, n: int = 2000, fs: float = 300.0) -> dict[str, TopicData]:
    """Random columns including NaN, ±inf and -0.0, so the bitwise comparison means something."""
    rng = np.random.default_rng(seed)
    t = sample_times(n, fs)
    data = {}
    for topic, fields in TOPICS.items():
        columns = {f: rng.standard_normal(n) * 10.0 ** rng.integers(-6, 6) for f in fields}
        first = columns[fields[0]]
        first[rng.integers(0, n, 5)] = np.nan
        first[1], first[2], first[3] = np.inf, -np.inf, -0.0
        data[topic] = TopicData(topic, t, columns)
    return data


def write_log(path, data, *, seed: int = 0, chunk_size: int = 8192, events: bool = True) -> None:
    """Write ``data`` in batches of random sizes, topics interleaved block by block."""
    rng = np.random.default_rng(seed)
    n = next(iter(data.values())).t_ns.size
    with Recorder(path, metadata=METADATA, attachments=ATTACHMENTS, chunk_size=chunk_size) as rec:
        for topic, item in data.items():
            rec.add_topic(topic, list(item.columns))
        lo = 0
        while lo < n:
            hi = min(n, lo + int(rng.integers(1, 60)))
            for topic, item in data.items():
                rec.write(topic, item.t_ns[lo:hi], {k: v[lo:hi] for k, v in item.columns.items()})
            if events and rng.random() < 0.05:
                rec.write_event(int(item.t_ns[lo]), "redesign", wheelset="front", gain=lo)
            lo = hi


def bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a).view(np.uint64)


def assert_same(got: TopicData, want: TopicData) -> None:
    assert got.topic == want.topic
    assert got.t_ns.dtype == np.int64
    np.testing.assert_array_equal(got.t_ns, want.t_ns)
    assert list(got.columns) == list(want.columns)
    for name, values in want.columns.items():
        assert got.columns[name].dtype == np.float64
        np.testing.assert_array_equal(bits(got.columns[name]), bits(values), err_msg=name)


@pytest.fixture(scope="module")
def data() -> dict[str, TopicData]:
    return make_data()


@pytest.fixture(scope="module")
def log_path(tmp_path_factory, data) -> str:
    path = str(tmp_path_factory.mktemp("logs") / "run.mcap")
    write_log(path, data)
    return path


def test_round_trip_is_bitwise(log_path, data):
    got = read_log(log_path)
    assert list(got) == list(data)
    for topic in data:
        assert_same(got[topic], data[topic])


def test_metadata_and_attachments_round_trip(log_path):
    metadata = read_metadata(log_path)
    assert metadata.pop("railsim") == {
        "schema_version": str(SCHEMA_VERSION),
        "message_encoding": MESSAGE_ENCODING,
    }
    assert metadata == METADATA
    assert read_attachments(log_path) == ATTACHMENTS
    info = log_info(log_path)
    assert {k: v for k, v in info["metadata"].items() if k != "railsim"} == METADATA
    assert info["attachments"] == [
        {"name": "config.json", "media_type": "application/json", "size": 11},
        {"name": "notes.bin", "media_type": "application/octet-stream", "size": 256},
    ]


@pytest.mark.parametrize(
    ("start_ns", "end_ns"),
    [(None, 1_000_000_000), (2_500_000_000, None), (1_234_567_890, 4_000_000_001), (0, 0)],
)
def test_time_range_keeps_half_open_interval(log_path, data, start_ns, end_ns):
    got = read_log(
        log_path, topics=["/front/states", "/rear/torque"], start_ns=start_ns, end_ns=end_ns
    )
    assert list(got) == ["/front/states", "/rear/torque"]
    for topic, item in got.items():
        t = data[topic].t_ns
        keep = (t >= (start_ns or 0)) & (t < (end_ns if end_ns is not None else np.inf))
        want = TopicData(topic, t[keep], {k: v[keep] for k, v in data[topic].columns.items()})
        assert_same(item, want)


def test_iter_batches_in_time_order_and_equal_to_read_log(log_path):
    batches = list(iter_batches(log_path))
    firsts = [int(t[0]) for _, t, _ in batches]
    assert firsts == sorted(firsts)
    whole = read_log(log_path)
    for topic, item in whole.items():
        mine = [(t, c) for name, t, c in batches if name == topic]
        np.testing.assert_array_equal(np.concatenate([t for t, _ in mine]), item.t_ns)
        for field, values in item.columns.items():
            joined = np.concatenate([c[field] for _, c in mine])
            np.testing.assert_array_equal(bits(joined), bits(values))


def test_iter_batches_orders_topics_written_one_after_another(tmp_path):
    """Topic A written for the whole run, then topic B: chunks overlap in time."""
    path = str(tmp_path / "sequential.mcap")
    t = sample_times(3000, 100.0)
    with Recorder(path, chunk_size=2048) as rec:
        for topic in ("/front/torque", "/rear/torque"):
            rec.add_topic(topic, ["torque_N_m"])
            for lo in range(0, t.size, 50):
                rec.write(topic, t[lo : lo + 50], {"torque_N_m": t[lo : lo + 50] * 1.0})
    firsts = [(int(b[0]), name) for name, b, _ in iter_batches(path)]
    assert [f for f, _ in firsts] == sorted(f for f, _ in firsts)
    assert [name for _, name in firsts[:2]] == ["/front/torque", "/rear/torque"]
    assert log_info(path)["chunks"] > 4


def test_log_info_on_known_file(tmp_path):
    path = str(tmp_path / "known.mcap")
    fs, n = 100.0, 1000
    t = sample_times(n, fs)
    with Recorder(
        path, metadata={"run": {"fs_hz": "100"}}, attachments={"config.json": b"{}"}
    ) as rec:
        rec.add_topic("/front/yaw_rate", ["yaw_rate_rad_s"])
        rec.add_topic("/front/truth", ["f11_N", "f22_N", "conicity"])
        for lo in range(0, n, 100):
            s = slice(lo, lo + 100)
            rec.write("/front/yaw_rate", t[s], {"yaw_rate_rad_s": np.zeros(100)})
            rec.write(
                "/front/truth",
                t[s],
                {"f11_N": t[s] * 1.0, "f22_N": t[s] * 2.0, "conicity": t[s] * 0.0},
            )
        rec.write_event(int(t[500]), "guard_refusal", wheelset="front", message="conicity < 0")
    info = log_info(path)
    assert info["profile"] == "railsim"
    assert info["schema_version"] == SCHEMA_VERSION
    assert info["truncated"] is False
    assert info["start_ns"] == 0 and info["end_ns"] == int(t[-1])
    assert info["duration_s"] == pytest.approx(9.99)
    assert info["compression"] == "zstd" and info["chunks"] >= 1
    assert info["messages"] == 21
    rows = {c["topic"]: c for c in info["channels"]}
    assert list(rows) == [EVENTS_TOPIC, "/front/yaw_rate", "/front/truth"]
    for topic in ("/front/yaw_rate", "/front/truth"):
        assert rows[topic]["messages"] == 10
        assert rows[topic]["samples"] == n
        assert rows[topic]["rate_hz"] == pytest.approx(fs, rel=1e-12)
        assert rows[topic]["message_encoding"] == MESSAGE_ENCODING
    assert rows["/front/truth"]["fields"] == ["f11_N", "f22_N", "conicity"]
    assert rows[EVENTS_TOPIC]["messages"] == rows[EVENTS_TOPIC]["samples"] == 1
    json.dumps(info)
    text = format_info(info)
    assert "/front/truth" in text and "config.json" in text and "railsim log format v1" in text


def test_export_table_joins_topics_per_wheelset(tmp_path):
    path = str(tmp_path / "table.mcap")
    n = 400
    t = sample_times(n, 200.0, k0=1000)  # the log does not start at 0
    half = t[::2]
    shifted = t + 2_500_000  # between the samples of t
    with Recorder(path) as rec:
        rec.add_topic("/front/yaw_rate", ["yaw_rate_rad_s"])
        rec.add_topic(
            "/front/states", ["lateral_velocity_m_s", "lateral_displacement_m", "yaw_angle_rad"]
        )
        rec.add_topic("/front/curve", ["curvature_1_m", "cant_rad"])
        rec.add_topic("/rear/yaw_rate", ["yaw_rate_rad_s"])
        rec.add_topic("/rear/torque", ["torque_N_m"])
        rec.write("/front/yaw_rate", t, {"yaw_rate_rad_s": t * 1.0})
        rec.write(
            "/front/states",
            t,
            {
                "lateral_velocity_m_s": t * 2.0,
                "lateral_displacement_m": t * 3.0,
                "yaw_angle_rad": t * 4.0,
            },
        )
        rec.write("/front/curve", half, {"curvature_1_m": half * 1e-9, "cant_rad": half * 0.0})
        rec.write("/rear/yaw_rate", t, {"yaw_rate_rad_s": -t * 1.0})
        rec.write("/rear/torque", shifted, {"torque_N_m": shifted * 1.0})
        rec.write_event(int(t[3]), "fault", wheelset="rear")
    table = export_table(path)
    assert table.columns == [
        "t_s",
        "t_ns",
        "group",
        "yaw_rate_rad_s",
        "lateral_velocity_m_s",
        "lateral_displacement_m",
        "yaw_angle_rad",
        "curvature_1_m",
        "cant_rad",
        "torque_N_m",
    ]
    assert table.height == n + 2 * n  # front: the times of t; rear: t and t shifted
    front = table.filter(table["group"] == "front")
    np.testing.assert_array_equal(front["t_ns"].to_numpy(), t)
    np.testing.assert_array_equal(front["yaw_angle_rad"].to_numpy(), t * 4.0)
    assert front["curvature_1_m"].null_count() == n // 2
    assert front["torque_N_m"].null_count() == n
    rear = table.filter(table["group"] == "rear")
    assert rear["t_ns"].is_sorted()
    assert rear["torque_N_m"].null_count() == n and rear["yaw_rate_rad_s"].null_count() == n
    assert table["group"].to_list() == ["front"] * n + ["rear"] * (2 * n)
    np.testing.assert_allclose(front["t_s"].to_numpy(), (t - t[0]) / 1e9, rtol=0, atol=1e-15)
    ranged = export_table(path, topics=["/front/yaw_rate"], start_ns=int(t[10]), end_ns=int(t[20]))
    assert ranged.columns == ["t_s", "t_ns", "group", "yaw_rate_rad_s"]
    assert ranged.height == 10
    assert ranged["t_s"][0] == pytest.approx(10 / 200.0)  # still since the log's first sample


def complete_chunk_samples(path: str) -> list[tuple[int, int]]:
    """(end offset, samples) of every chunk, read with mcap's own reader."""
    out = []
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        channels = summary.channels
        for index in summary.chunk_indexes:
            f.seek(index.chunk_start_offset + 9)
            chunk = Chunk.read(ReadDataStream(f))
            samples = sum(
                struct.unpack_from("<I", r.data)[0]
                for r in breakup_chunk(chunk)
                if isinstance(r, Message) and channels[r.channel_id].topic != EVENTS_TOPIC
            )
            out.append((index.chunk_start_offset + index.chunk_length, samples))
    return out


def test_truncated_file_salvages_every_complete_chunk(tmp_path, log_path, data):
    blob = open(log_path, "rb").read()
    chunks = complete_chunk_samples(log_path)
    assert len(chunks) > 10
    rng = np.random.default_rng(42)
    cuts = sorted({*rng.integers(9, len(blob) - 1, 20).tolist(), chunks[3][0], len(blob) - 1})
    for cut in cuts:
        path = str(tmp_path / f"cut{cut}.mcap")
        with open(path, "wb") as f:
            f.write(blob[:cut])
        with pytest.warns(LogTruncatedWarning, match="truncated"):
            got = read_log(path)
        recovered = sum(item.t_ns.size for item in got.values())
        assert recovered >= sum(s for end, s in chunks if end <= cut), cut
        for topic, item in got.items():  # what is recovered is the start of each topic, exactly
            k = item.t_ns.size
            want = data[topic]
            assert_same(
                item, TopicData(topic, want.t_ns[:k], {f: v[:k] for f, v in want.columns.items()})
            )
        info = log_info(path)
        assert info["truncated"] is True
        assert (
            sum(c["samples"] for c in info["channels"] if c["topic"] != EVENTS_TOPIC) == recovered
        )
        with pytest.warns(LogTruncatedWarning):
            assert sum(t.size for _, t, _ in iter_batches(path)) == recovered
    path = str(tmp_path / "almost.mcap")
    with open(path, "wb") as f:
        f.write(blob[: len(blob) - 1])
    with pytest.warns(LogTruncatedWarning):
        assert len(read_events(path)) == len(read_events(log_path)) > 0


def test_file_cut_inside_the_header(tmp_path, log_path):
    blob = open(log_path, "rb").read()
    path = str(tmp_path / "tiny.mcap")
    with open(path, "wb") as f:
        f.write(blob[:4])
    with pytest.raises(LogError, match="truncated inside the MCAP magic"):
        read_log(path)
    with open(path, "wb") as f:
        f.write(blob[:20])
    with pytest.warns(LogTruncatedWarning):
        assert read_log(path) == {}
    assert log_info(path)["truncated"] is True


def test_not_mcap_empty_and_missing_files_raise_log_error(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_text("t_ns,yaw_rate_rad_s\n0,0.1\n")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    for fn in (read_log, log_info, read_events, export_table, lambda p: list(iter_batches(p))):
        with pytest.raises(LogError, match=r"bad\.mcap: not an MCAP file \(bad magic"):
            fn(str(bad))
        with pytest.raises(LogError, match=r"empty\.mcap: empty file"):
            fn(str(empty))
        with pytest.raises(LogError, match=r"missing\.mcap: no such file"):
            fn(str(tmp_path / "missing.mcap"))


def test_abort_and_exception_leave_no_file(tmp_path):
    path = tmp_path / "failed.mcap"
    rec = Recorder(path)
    rec.add_topic("/front/torque", ["torque_N_m"])
    rec.write("/front/torque", np.array([0, 1]), {"torque_N_m": np.array([1.0, 2.0])})
    partial = tmp_path / "failed.mcap.tmp"
    assert partial.exists() and not path.exists()  # renamed into place by close() only
    rec.abort()
    assert not path.exists() and not partial.exists()
    with pytest.raises(RuntimeError, match="diverged"):
        with Recorder(path) as rec:
            rec.add_topic("/front/torque", ["torque_N_m"])
            raise RuntimeError("diverged")
    assert not path.exists() and not partial.exists()


def test_unwritable_path_raises_naming_it(tmp_path):
    target = tmp_path / "no" / "such" / "dir" / "run.mcap"
    with pytest.raises(OSError, match="run.mcap") as err:
        Recorder(target)
    assert "\n" not in str(err.value)
    with pytest.raises(OSError, match=str(tmp_path.name)):
        Recorder(tmp_path)  # a directory


def test_write_validates_fields_shapes_and_times(tmp_path):
    with Recorder(tmp_path / "v.mcap") as rec:
        rec.add_topic("/front/states", ["lateral_velocity_m_s", "yaw_angle_rad"])
        ok = {"lateral_velocity_m_s": np.zeros(3), "yaw_angle_rad": np.zeros(3)}
        t = np.array([0, 10, 20])
        with pytest.raises(ValueError, match="unknown field.*'yaw_angle'"):
            rec.write(
                "/front/states", t, {"lateral_velocity_m_s": np.zeros(3), "yaw_angle": np.zeros(3)}
            )
        with pytest.raises(ValueError, match="missing field.*'yaw_angle_rad'"):
            rec.write("/front/states", t, {"lateral_velocity_m_s": np.zeros(3)})
        with pytest.raises(ValueError, match=r"'yaw_angle_rad' has shape \(2,\)"):
            rec.write("/front/states", t, ok | {"yaw_angle_rad": np.zeros(2)})
        with pytest.raises(ValueError, match="integer nanoseconds"):
            rec.write("/front/states", t * 1.0, ok)
        with pytest.raises(ValueError, match="strictly increasing"):
            rec.write("/front/states", np.array([0, 20, 10]), ok)
        with pytest.raises(ValueError, match="not added"):
            rec.write("/rear/states", t, ok)
        rec.write("/front/states", t, ok)
        with pytest.raises(ValueError, match="not after the previous batch"):
            rec.write("/front/states", t + 20, ok)
        with pytest.raises(ValueError, match="already on /front/states"):
            rec.add_topic("/front/true_states", ["yaw_angle_rad"])
        with pytest.raises(ValueError, match="reserved"):
            rec.add_topic(EVENTS_TOPIC, ["x"])
        with pytest.raises(ValueError, match="is not JSON"):
            rec.write_event(5, "fault", value=object())
    with pytest.raises(ValueError, match="closed"):
        rec.write("/front/states", t + 100, ok)


def test_events_round_trip(tmp_path):
    path = tmp_path / "events.mcap"
    with Recorder(path) as rec:
        rec.write_event(
            np.int64(2_000), "fault", wheelset="rear", message="sensor dropout", sensor="yaw"
        )
        rec.write_event(
            1_000, "redesign", wheelset="front", gain=np.array([1.5, -2.0]), n=np.int32(3)
        )
        rec.write_event(3_000, "guard_refusal", f11_hat_N=np.float64("nan"), p={"x": [np.inf]})
    assert read_events(path) == [
        {
            "t_ns": 1_000,
            "kind": "redesign",
            "wheelset": "front",
            "message": "",
            "gain": [1.5, -2.0],
            "n": 3,
        },
        {
            "t_ns": 2_000,
            "kind": "fault",
            "wheelset": "rear",
            "message": "sensor dropout",
            "sensor": "yaw",
        },
        {
            "t_ns": 3_000,
            "kind": "guard_refusal",
            "wheelset": None,
            "message": "",
            "f11_hat_N": None,  # JSON has no NaN
            "p": {"x": [None]},
        },
    ]
    assert read_log(path) == {}
    with pytest.raises(ValueError, match="read_events"):
        read_log(path, topics=[EVENTS_TOPIC])


def write_foreign(path, channels) -> None:
    """A log written with mcap's own Writer.

    ``channels``: ``[(topic, schema encoding, message encoding, schema, [(log_time, data)])]``.
    """
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start(profile="")
        for topic, schema_encoding, message_encoding, schema, messages in channels:
            sid = writer.register_schema(topic.strip("/"), schema_encoding, schema)
            cid = writer.register_channel(topic, message_encoding, sid)
            for k, (log_time, data) in enumerate(messages):
                writer.add_message(
                    cid, log_time=log_time, data=data, publish_time=log_time, sequence=k
                )
        writer.finish()


def test_one_sample_json_channel_reads_with_log_times(tmp_path):
    path = str(tmp_path / "field.mcap")
    times = [1_700_000_000_000_000_000 + 5_000_000 * k for k in range(50)]
    messages = [
        (
            t,
            json.dumps(
                {
                    "speed_m_s": 20.0 + k,
                    "label": "x",
                    "ok": True,
                    "angular_velocity": {"z": -k, "x": 0.5},
                }
            ).encode(),
        )
        for k, t in enumerate(times)
    ]
    write_foreign(path, [("/imu", "jsonschema", "json", b'{"type": "object"}', messages)])
    got = read_log(path)["/imu"]
    np.testing.assert_array_equal(got.t_ns, times)
    assert list(got.columns) == ["speed_m_s", "angular_velocity.z", "angular_velocity.x"]
    np.testing.assert_array_equal(got.columns["angular_velocity.z"], -np.arange(50.0))
    ranged = read_log(path, start_ns=times[10], end_ns=times[20])["/imu"]
    np.testing.assert_array_equal(ranged.t_ns, times[10:20])
    table = export_table(path)
    assert table.columns == [
        "t_s",
        "t_ns",
        "group",
        "speed_m_s",
        "angular_velocity.z",
        "angular_velocity.x",
    ]
    assert table["group"].unique().to_list() == ["imu"]
    assert table["t_s"][-1] == pytest.approx(49 * 0.005)
    assert log_info(path)["channels"][0]["rate_hz"] == pytest.approx(200.0)


def test_unknown_encoding_and_bad_payload_raise_log_error(tmp_path):
    path = str(tmp_path / "proto.mcap")
    write_foreign(path, [("/camera", "protobuf", "protobuf", b"\x0a\x00", [(0, b"\x01\x02")])])
    with pytest.raises(LogError, match="/camera has message encoding 'protobuf'"):
        read_log(path)
    assert log_info(path)["channels"][0]["messages"] == 1  # info still describes it
    path = str(tmp_path / "short.mcap")
    schema = json.dumps({"x-railsim-fields": ["torque_N_m"]}).encode()
    payload = struct.pack("<II", 3, 1) + bytes(8 * 3 + 8 * 2)  # one value short
    write_foreign(path, [("/front/torque", "jsonschema", MESSAGE_ENCODING, schema, [(0, payload)])])
    with pytest.raises(LogError, match="payload size mismatch"):
        read_log(path)
    with pytest.raises(LogError, match="payload size mismatch"):
        log_info(path)
    with pytest.raises(LogError, match="no topic /rear/torque"):
        read_log(path, topics=["/rear/torque"])


def test_hand_written_columns_channel_reads(tmp_path):
    """The documented byte layout, produced without the Recorder, is read back."""
    path = str(tmp_path / "hand.mcap")
    t = np.array([0, 5, 10], dtype="<i8")
    a, b = np.array([1.0, 2.0, 3.0]), np.array([-1.0, -2.0, -3.0])
    payload = struct.pack("<II", 3, 2) + t.tobytes() + a.tobytes() + b.tobytes()
    schema = json.dumps({"x-railsim-fields": ["f11_N", "f22_N"]}).encode()
    write_foreign(path, [("/front/truth", "jsonschema", MESSAGE_ENCODING, schema, [(0, payload)])])
    got = read_log(path)["/front/truth"]
    np.testing.assert_array_equal(got.t_ns, t)
    np.testing.assert_array_equal(got.columns["f22_N"], b)


def test_same_data_gives_identical_bytes(tmp_path, data):
    first, second = tmp_path / "a.mcap", tmp_path / "b.mcap"
    write_log(first, data, seed=3)
    write_log(second, data, seed=3)
    assert first.read_bytes() == second.read_bytes()
    assert os.path.getsize(first) > 10_000


def test_units_from_suffixes():
    assert unit_of("yaw_rate_rad_s") == "rad/s"
    assert unit_of("true_lateral_velocity_m_s") == "m/s"
    assert unit_of("lateral_displacement_m") == "m"
    assert unit_of("torque_N_m") == "N*m"
    assert unit_of("curvature_1_m") == "1/m"
    assert unit_of("f11_hat_N") == "N"
    assert unit_of("conicity") == "1"


def test_warning_is_catchable_by_category(tmp_path, log_path):
    blob = open(log_path, "rb").read()
    path = str(tmp_path / "half.mcap")
    with open(path, "wb") as f:
        f.write(blob[: len(blob) // 2])
    with warnings.catch_warnings():
        warnings.simplefilter("error", LogTruncatedWarning)
        with pytest.raises(LogTruncatedWarning, match=r"half\.mcap"):
            read_log(path)
