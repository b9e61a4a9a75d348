"""The decoders of field encodings against the official decoders of the mcap family: the fast
CDR reader against mcap-ros2-support's, protobuf against the message's own attributes, and the
compiled chunk walker against the record-by-record one."""

from __future__ import annotations

import json
import re
import warnings

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer as McapWriter
from mcap_ros2.decoder import DecoderFactory
from mcap_ros2.writer import Writer as Ros2Writer

from railsim.recording import LogError, log_info, read_log
from railsim.recording import ros2 as R
from railsim.recording.blocks import chunk_table
from railsim.recording.errors import LogDecodeWarning
from railsim.recording.records import chunk_records
from railsim.recording.timing import clock_step_ns, sample_rate_hz
from tests import fieldlogs as F

#: A type with strings and sequences before the numbers: its layout moves with their lengths.
MIXED = """string name
float64[] samples
int32 count
string[2] labels
float32 gain
uint8 flag
bool on
int16[3] taps
geometry_msgs/Vector3 offset
uint64 big
float64 value
char c
================================================================================
MSG: geometry_msgs/Vector3
float64 x
float64 y
float64 z
"""


def _flat(message, prefix=""):
    """The numeric scalar attributes of an official decoded message, dotted."""
    out = {}
    for name in message.__slots__:
        value = getattr(message, name)
        if isinstance(value, bool) or isinstance(value, list | bytes | str):
            continue
        if isinstance(value, int | float):
            out[prefix + name] = float(value)
        else:
            out |= _flat(value, f"{prefix}{name}.")
    return out


def _official(path) -> dict[str, dict[str, list[float]]]:
    """topic -> field -> values, through mcap-ros2-support's decoder."""
    out: dict[str, dict[str, list[float]]] = {}
    with open(path, "rb") as f:
        for _, channel, _, decoded in make_reader(
            f, decoder_factories=[DecoderFactory()]
        ).iter_decoded_messages():
            for name, value in _flat(decoded).items():
                out.setdefault(channel.topic, {}).setdefault(name, []).append(value)
    return out


def _bits(a) -> np.ndarray:
    return np.asarray(a, dtype=np.float64).view(np.uint64)


def _write_mixed(path, n: int, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    specials = [np.nan, np.inf, -np.inf, -0.0, 5e-324, 1e308]
    with open(path, "wb") as f:
        w = Ros2Writer(f, chunk_size=4096)  # many chunks
        mixed = w.register_msgdef("railsim_test/msg/Mixed", MIXED)
        imu = w.register_msgdef("sensor_msgs/msg/Imu", F.IMU)
        for k in range(n):
            t = 1_700_000_000_000_000_000 + k * 3_333_333
            stamp = {"sec": t // 10**9, "nanosec": t % 10**9}
            value = specials[k % len(specials)] if k % 7 == 0 else float(rng.normal())
            w.write_message(
                "/mixed",
                mixed,
                {
                    "name": "x" * int(rng.integers(0, 9)),
                    "samples": list(rng.normal(size=int(rng.integers(0, 4)))),
                    "count": int(rng.integers(-(2**31), 2**31)),
                    "labels": ["a" * int(rng.integers(0, 3)), "bc"],
                    "gain": float(np.float32(rng.normal())),
                    "flag": int(rng.integers(0, 256)),
                    "on": bool(k % 2),
                    "taps": [1, 2, 3],
                    "offset": {"x": float(rng.normal()), "y": -0.0, "z": value},
                    "big": int(rng.integers(0, 2**62)),
                    "value": value,
                    "c": int(rng.integers(-128, 128)),
                },
                log_time=t,
            )
            w.write_message(
                "/imu",
                imu,
                {
                    "header": {"stamp": stamp, "frame_id": "imu" if k % 5 else "imu_link_2"},
                    "angular_velocity": {"x": value, "y": float(rng.normal()), "z": -value},
                    "linear_acceleration": {"z": 9.81},
                },
                log_time=t + 500_000,
            )
        w.finish()


def test_the_fast_cdr_reader_equals_the_official_decoder_on_every_field(tmp_path):
    """Strings and sequences of random lengths before the numbers, NaN, ±inf, −0.0 and
    subnormals, int64 and uint64, several chunks: every numeric field, bit for bit."""
    path = tmp_path / "mixed.mcap"
    _write_mixed(path, 600)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the layouts agree with the official decoder
        got = read_log(path)
    want = _official(path)
    for topic, fields in want.items():
        assert set(got[topic].columns) == set(fields), topic
        for name, values in fields.items():
            np.testing.assert_array_equal(_bits(got[topic].columns[name]), _bits(values), name)
    stamped = read_log(path, topics=["/imu"], time_source="header")["/imu"].t_ns
    assert stamped[0] == 1_700_000_000_000_000_000 and np.all(np.diff(stamped) == 3_333_333)
    np.testing.assert_array_equal(read_log(path)["/imu"].t_ns, stamped + 500_000)


def test_a_layout_that_disagrees_with_the_official_decoder_hands_the_channel_over(
    tmp_path, monkeypatch
):
    path = tmp_path / "mixed.mcap"
    _write_mixed(path, 50)
    walk = R.walk

    def wrong(root, types, data):
        layout = walk(root, types, data)
        offset, dtype = layout.leaves["value"]
        return R.Layout(layout.size, layout.head, layout.prefixes, layout.leaves | {
            "value": (offset - 4, dtype)})  # fmt: skip

    monkeypatch.setattr(R, "walk", wrong)
    with pytest.warns(LogDecodeWarning, match="/mixed: the fast CDR reader and the official"):
        got = read_log(path, topics=["/mixed"])
    want = _official(path)["/mixed"]
    np.testing.assert_array_equal(_bits(got["/mixed"].columns["value"]), _bits(want["value"]))


def test_numeric_fields_of_the_schema_are_those_the_official_decoder_gives(tmp_path):
    path = tmp_path / "mixed.mcap"
    _write_mixed(path, 3)
    want = _official(path)
    for name, text in (("sensor_msgs/msg/Imu", F.IMU), ("railsim_test/msg/Mixed", MIXED)):
        root, types = R.parse_definitions(name, text)
        topic = "/imu" if "Imu" in name else "/mixed"
        assert list(R.numeric_fields(root, types)) == list(want[topic])
    root, types = R.parse_definitions("sensor_msgs/msg/Imu", F.IMU)
    assert R.find_stamp(R.numeric_fields(root, types)) == (
        "header.stamp.sec",
        "header.stamp.nanosec",
    )


@pytest.mark.parametrize(
    "text,problem",
    [
        ("float64 x\n===\nfloat64 y\n", "does not start with 'MSG:'"),
        ("float64\n", "cannot read the line"),
        ("geometry_msgs/Point p\n", "not defined in the schema"),
        ("float64[x] v\n", "cannot read the type"),
    ],
)
def test_a_schema_the_parser_cannot_read_is_one_line(text, problem):
    with pytest.raises(ValueError, match=problem):
        R.parse_definitions("pkg/msg/T", text)


def test_constants_defaults_bounds_and_comments_are_parsed():
    root, types = R.parse_definitions(
        "pkg/msg/T",
        "uint8 MODE_A=1 # a constant\nint32 K = 3\nfloat64 x 1.5\nstring<=8 name\n"
        "float32[<=4] short\nint8[2] pair\n",
    )
    assert [(f.name, f.base, f.array) for f in types[root]] == [
        ("x", "float64", None),
        ("name", "string", None),
        ("short", "float32", -1),
        ("pair", "int8", 2),
    ]


def _proto_log(path, values):
    from mcap_protobuf.writer import Writer

    classes = F.protobuf_classes()
    with open(path, "wb") as f:
        w = Writer(f)
        for k, v in enumerate(values):
            msg = classes["States"](lateral_velocity=v, yaw_angle=-v)
            msg.timestamp.seconds, msg.timestamp.nanos = 1_700_000_000 + k, 123
            w.write_message("/s", msg, log_time=k * 10**9, publish_time=k * 10**9 + 7)
        w.finish()


def test_protobuf_fields_stamps_and_times(tmp_path):
    path = tmp_path / "p.mcap"
    values = [0.5, -0.0, np.nan, np.inf, 0.0, 1e-300]
    _proto_log(path, values)
    got = read_log(path)["/s"]
    np.testing.assert_array_equal(_bits(got.columns["lateral_velocity"]), _bits(values))
    np.testing.assert_array_equal(_bits(got.columns["yaw_angle"]), _bits([-v for v in values]))
    assert set(got.columns) >= {"timestamp.seconds", "timestamp.nanos", "yaw_rate"}
    header = read_log(path, time_source="header")["/s"].t_ns
    np.testing.assert_array_equal(header, (1_700_000_000 + np.arange(6)) * 10**9 + 123)
    publish = read_log(path, time_source="publish")["/s"].t_ns
    np.testing.assert_array_equal(publish, np.arange(6) * 10**9 + 7)


def _foreign(path, message_encoding, schema_encoding, schema=b"", payload=b"{}"):
    with open(path, "wb") as f:
        w = McapWriter(f)
        w.start()
        sid = w.register_schema("T", schema_encoding, schema) if schema_encoding else 0
        cid = w.register_channel("/x", message_encoding, sid)
        w.add_message(cid, log_time=0, publish_time=0, data=payload)
        w.finish()


@pytest.mark.parametrize(
    "message,schema,needle",
    [
        ("flatbuffer", "flatbuffer", "'flatbuffer' \\(schema encoding 'flatbuffer'\\), which "
         "railsim does not decode"),
        ("cdr", None, "'cdr' \\(no schema\\), railsim needs its 'ros2msg' schema"),
        ("protobuf", None, "'protobuf' \\(no schema\\), railsim needs its 'protobuf' schema"),
        ("cdr", "ros2idl", "schema encoding 'ros2idl'"),
    ],
)  # fmt: skip
def test_an_encoding_railsim_does_not_decode_is_named_with_what_to_do(
    tmp_path, message, schema, needle
):
    path = tmp_path / "x.mcap"
    _foreign(path, message, schema)
    with pytest.raises(LogError, match=needle) as caught:
        read_log(path)
    text = str(caught.value)
    assert "\n" not in text and "--topic" in text and "--map" in text and "topics=" not in text
    info = log_info(path)
    (row,) = info["channels"]
    assert row["decoded"] is False and re.search(needle, info["warnings"][0])


def test_a_damaged_cdr_payload_is_a_log_error(tmp_path):
    path = tmp_path / "cut.mcap"
    text = "float64 a\nfloat64 b\n"
    with open(path, "wb") as f:
        w = McapWriter(f)
        w.start()
        sid = w.register_schema("pkg/msg/T", "ros2msg", text.encode())
        cid = w.register_channel("/t", "cdr", sid)
        w.add_message(cid, log_time=0, publish_time=0, data=b"\x00\x01\x00\x00" + b"\x00" * 12)
        w.finish()
    with pytest.raises(LogError, match="/t: message 0 is not a valid pkg/msg/T"):
        read_log(path)


def test_the_compiled_chunk_walker_finds_what_the_record_reader_finds(tmp_path):
    path = tmp_path / "mixed.mcap"
    _write_mixed(path, 200)
    from mcap.records import Chunk, Message

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        for index in summary.chunk_indexes:
            f.seek(index.chunk_start_offset + 9)
            from mcap.data_stream import ReadDataStream

            chunk = Chunk.read(ReadDataStream(f))
            table = chunk_table(chunk, index.chunk_start_offset)
            messages = [r for r in chunk_records(chunk, index.chunk_start_offset)
                        if isinstance(r, Message)]  # fmt: skip
            assert table.channel_id.tolist() == [m.channel_id for m in messages]
            assert table.log_time.tolist() == [m.log_time for m in messages]
            assert table.publish_time.tolist() == [m.publish_time for m in messages]
            assert table.sequence.tolist() == [m.sequence for m in messages]
            for k, m in enumerate(messages):
                a, n = int(table.offsets[k]), int(table.lengths[k])
                assert table.buf[a : a + n].tobytes() == m.data


def test_the_clock_step_is_the_least_squares_line_of_a_second_formulation():
    rng = np.random.default_rng(4)
    t = np.round(np.arange(5000) * 1e9 / 300 + rng.uniform(-2e5, 2e5, 5000)).astype(np.int64)
    slope = np.polyfit(np.arange(t.size), (t - t[0]).astype(float), 1)[0]
    assert clock_step_ns(t) == pytest.approx(slope, rel=1e-12)
    # integer-ns times of an even 300 Hz clock give exactly 300 Hz after rounding to 1 mHz
    assert sample_rate_hz(np.round(np.arange(10**6) * (1e9 / 300)).astype(np.int64)) == 300.0
    quantised = (np.round(np.arange(3000) * (1e9 / 300)).astype(np.int64) // 10**6) * 10**6
    assert sample_rate_hz(quantised) == pytest.approx(300.0, abs=0.01)  # the median says 333.3


def test_json_stamps_from_the_message(tmp_path):
    path = tmp_path / "j.mcap"
    with open(path, "wb") as f:
        w = McapWriter(f)
        w.start()
        cid = w.register_channel("/j", "json", 0)
        for k in range(3):
            body = {"timestamp": {"sec": 10 + k, "nsec": 5}, "v": k}
            w.add_message(cid, log_time=k, publish_time=k, data=json.dumps(body).encode())
        w.finish()
    t = read_log(path, time_source="header")["/j"].t_ns
    np.testing.assert_array_equal(t, (10 + np.arange(3)) * 10**9 + 5)
