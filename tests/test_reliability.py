"""Reliability of recording and reading: killed runs, damaged files, fuzzed bytes.

Independent checks: a same-seed run that was not killed (the simulator is deterministic given
the seed and the duration), mcap's own reader (chunk boundaries, sample counts of the complete
chunks, the summary of a recovered file), and byte offsets taken from mcap's chunk index.
"""

from __future__ import annotations

import json
import os
import re
import signal
import struct
import subprocess
import sys
import time
import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zstandard
from hypothesis import event, given
from hypothesis import strategies as st
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import Writer

from railsim.cli import main
from railsim.recording import (
    DEFAULT_CHUNK_SIZE,
    EVENTS_TOPIC,
    MESSAGE_ENCODING,
    LogError,
    LogTimingWarning,
    LogTruncatedWarning,
    Recorder,
    encode_columns,
    export_table,
    iter_batches,
    log_info,
    read_attachments,
    read_events,
    read_log,
    read_metadata,
    recover_log,
)
from replay.reader import ReplayInputError, read_streams

MAGIC = b"\x89MCAP0\r\n"
FIELDS = {
    "/front/yaw_rate": ("yaw_rate_rad_s",),
    "/front/torque": ("torque_N_m",),
    "/front/states": ("lateral_velocity_m_s", "lateral_displacement_m", "yaw_angle_rad"),
}


def bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.uint64)


def complete_chunk_samples(path: Path) -> dict[str, int]:
    """Samples per topic in the complete chunks of a (truncated) file, read with mcap's reader."""
    counts: dict[str, int] = {}
    topics: dict[int, str] = {}
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, validate_crcs=True).records:
                if isinstance(record, Channel):
                    topics[record.id] = record.topic
                elif isinstance(record, Message) and topics[record.channel_id] != EVENTS_TOPIC:
                    (n,) = struct.unpack_from("<I", record.data)
                    counts[topics[record.channel_id]] = counts.get(topics[record.channel_id], 0) + n
        except (EndOfFile, ValueError, struct.error, zstandard.ZstdError):
            pass  # the record the file ends inside
    return counts


# ----------------------------------------------------------------------------------------------
# kill -9 during a run

KILL_AFTER_BYTES = (600_000, 4_000_000, 16_000_000)  # about 4, 28 and 110 chunks
KILL_DURATION_S = "3600"
KILL_SEED = "11"


def simulate_command(out: Path) -> list[str]:
    return [
        sys.executable,
        "-m",
        "railsim.cli",
        "simulate",
        "--model",
        "1",
        "--duration",
        KILL_DURATION_S,
        "--seed",
        KILL_SEED,
        "--out",
        str(out),
        "--quiet",
    ]


@pytest.fixture(scope="module")
def killed(tmp_path_factory) -> Iterator[dict]:
    """Runs killed with SIGKILL once their file has grown past each size, and a full run."""
    root = tmp_path_factory.mktemp("killed")
    full = root / "full.mcap"
    reference = subprocess.Popen(simulate_command(full), stderr=subprocess.PIPE)
    runs = {}
    for size in KILL_AFTER_BYTES:
        out = root / f"killed_{size}.mcap"  # the recording is written (and left) as .partial
        runs[size] = (
            root / f"killed_{size}.mcap.partial",
            subprocess.Popen(simulate_command(out), stderr=subprocess.PIPE),
        )
    pending = dict(runs)
    deadline = time.monotonic() + 120
    while pending and time.monotonic() < deadline:
        for size, (out, proc) in list(pending.items()):
            if proc.poll() is not None:  # ended by itself: the assertion below reports it
                del pending[size]
            elif out.exists() and out.stat().st_size > size:
                proc.send_signal(signal.SIGKILL)
                proc.wait()
                del pending[size]
        time.sleep(0.002)
    assert reference.wait(timeout=120) == 0, reference.stderr.read()
    for _, proc in runs.values():
        assert proc.returncode == -signal.SIGKILL, "the run ended before it was killed"
    yield {"full": full, "runs": {size: out for size, (out, _) in runs.items()}}
    for path in [*root.glob("*.mcap"), *root.glob("*.partial")]:  # 120 MB in all
        path.unlink()


@pytest.fixture(scope="module")
def reference(killed) -> dict:
    return read_log(killed["full"])


@pytest.mark.slow
@pytest.mark.parametrize("size", KILL_AFTER_BYTES)
def test_info_on_a_killed_run_reports_the_truncation(killed, size):
    path = killed["runs"][size]
    proc = subprocess.run(
        [sys.executable, "-m", "railsim.cli", "info", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""
    counts = complete_chunk_samples(path)
    line = next(s for s in proc.stdout.splitlines() if s.startswith("truncated:"))
    assert line.startswith("truncated:   yes (no footer): salvaged ")
    assert f"{sum(counts.values())} samples" in line
    info = log_info(path)
    assert info["truncated"] is True and info["chunks"] >= 3
    assert {c["topic"]: c["samples"] for c in info["channels"] if c["topic"] != EVENTS_TOPIC} == (
        counts
    )


@pytest.mark.slow
@pytest.mark.parametrize("size", KILL_AFTER_BYTES)
def test_recover_a_killed_run_keeps_every_sample_of_its_complete_chunks(
    killed, reference, size, tmp_path, capsys
):
    path = killed["runs"][size]
    fixed = tmp_path / "fixed.mcap"
    assert main(["recover", str(path), "-o", str(fixed)]) == 0
    err = capsys.readouterr().err.splitlines()
    assert err and all(line.startswith("warning: ") for line in err)
    assert any("truncated (no footer)" in line for line in err)
    held = complete_chunk_samples(path)  # what the complete chunks of the killed file hold
    got = read_log(fixed)
    assert set(got) == set(held)
    for topic, item in got.items():
        n = item.t_ns.size
        assert n >= 0.99 * held[topic], topic
        want = reference[topic]
        np.testing.assert_array_equal(item.t_ns, want.t_ns[:n])
        for field, values in item.columns.items():
            np.testing.assert_array_equal(bits(values), bits(want.columns[field][:n]), field)
    # a complete, indexed MCAP: footer, summary, chunk indexes, statistics, metadata, attachment
    with open(fixed, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and len(summary.chunk_indexes) >= 1
    messages = sum(1 for _ in iter_batches(fixed)) + len(read_events(fixed))
    assert summary.statistics.message_count == messages
    assert {i.name for i in summary.metadata_indexes} == {
        "railsim",
        "run",
        "controller",
        "versions",
    }
    assert [i.name for i in summary.attachment_indexes] == ["config.json"]
    assert read_metadata(fixed) == read_metadata(path)
    assert read_attachments(fixed) == read_attachments(killed["full"])
    assert log_info(fixed)["truncated"] is False


@pytest.mark.slow
def test_recover_refuses_an_existing_output_unless_forced(killed, tmp_path, capsys):
    path = killed["runs"][KILL_AFTER_BYTES[0]]
    fixed = tmp_path / "fixed.mcap"
    fixed.write_bytes(b"keep me")
    assert main(["recover", str(path), "--out", str(fixed)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "exists; pass --force" in err[0]
    assert fixed.read_bytes() == b"keep me"
    assert main(["recover", str(path), "--out", str(fixed), "--force"]) == 0
    assert log_info(fixed)["truncated"] is False
    assert main(["recover", str(path), "-o", str(path), "--force"]) == 2
    assert "is the input" in capsys.readouterr().err


@pytest.mark.slow
def test_replay_reads_a_killed_run_directly(killed, tmp_path, capsys):
    path = killed["runs"][KILL_AFTER_BYTES[1]]
    out = tmp_path / "est.parquet"
    args = ["replay", str(path), "--estimator", "lse", "--end", "5", "--out", str(out), "--quiet"]
    assert main(args) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("warning: ") and "truncated" in err[0], err
    assert out.exists()


MODEL_1_TOPICS = {
    "/front/yaw_rate": ("yaw_rate_rad_s",),
    "/front/states": ("lateral_velocity_m_s", "lateral_displacement_m", "yaw_angle_rad"),
    "/front/torque": ("torque_N_m",),
    "/front/track": ("track_irregularity_m", "track_velocity_m_s"),
    "/front/truth": ("f11_N", "f22_N", "conicity"),
    "/front/true_states": tuple(
        f"true_{f}"
        for f in (
            "lateral_velocity_m_s",
            "lateral_displacement_m",
            "yaw_rate_rad_s",
            "yaw_angle_rad",
        )
    ),
}
BATCH = 300  # samples per message, as the simulator writes a 1 s block at 300 Hz
SELF_KILL = """
import os, signal, sys
import numpy as np
from railsim.recording import Recorder
from tests.test_reliability import BATCH, MODEL_1_TOPICS, batch_values
path, batches = sys.argv[1], int(sys.argv[2])
with Recorder(path, keep_interrupted=True) as rec:
    for topic, fields in MODEL_1_TOPICS.items():
        rec.add_topic(topic, fields)
    for b in range(batches):
        t, values = batch_values(b)
        for topic, fields in MODEL_1_TOPICS.items():
            rec.write(topic, t, values[topic])
    os.kill(os.getpid(), signal.SIGKILL)
"""


def batch_values(b: int) -> tuple[np.ndarray, dict]:
    """Batch ``b`` of every topic: times at 300 Hz and values that depend on b only."""
    rng = np.random.default_rng(b)
    t = np.round(np.arange(b * BATCH, (b + 1) * BATCH) * (1e9 / 300)).astype(np.int64)
    return t, {
        topic: {f: rng.standard_normal(BATCH) for f in fields}
        for topic, fields in MODEL_1_TOPICS.items()
    }


@pytest.mark.parametrize("batches", [7, 20, 33])
def test_a_writer_killed_after_known_writes_loses_at_most_the_chunk_in_progress(batches, tmp_path):
    path, fixed = tmp_path / "killed.mcap.partial", tmp_path / "fixed.mcap"
    proc = subprocess.run(
        [sys.executable, "-c", SELF_KILL, str(tmp_path / "killed.mcap"), str(batches)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=Path(__file__).parent.parent,
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    result = recover_log(path, fixed)
    got = read_log(fixed)
    held = complete_chunk_samples(path)
    # one chunk holds this many batches of all topics (message records of 31 bytes + payload)
    per_batch = sum(31 + 8 + 8 * BATCH * (1 + len(f)) for f in MODEL_1_TOPICS.values())
    per_chunk = -(-DEFAULT_CHUNK_SIZE // per_batch)
    for topic in MODEL_1_TOPICS:
        n = got[topic].t_ns.size
        assert n == held[topic]  # every sample of every complete chunk
        assert batches * BATCH - n <= per_chunk * BATCH  # the chunk in progress, at most
        for b in range(n // BATCH):
            t, values = batch_values(b)
            s = slice(b * BATCH, (b + 1) * BATCH)
            np.testing.assert_array_equal(got[topic].t_ns[s], t)
            for field, want in values[topic].items():
                np.testing.assert_array_equal(bits(got[topic].columns[field][s]), bits(want))
    assert result.truncated and result.lost_bytes == path.stat().st_size - result_end(path)


def result_end(path: Path) -> int:
    """Where the last complete record of a truncated file ends, by mcap's reader."""
    with open(path, "rb") as f:
        stream = StreamReader(f)
        end = 8
        try:
            for _ in stream.records:
                end = f.tell()
        except (EndOfFile, ValueError, struct.error, zstandard.ZstdError):
            pass
    return end


# ----------------------------------------------------------------------------------------------
# damaged input, command by command


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    """A 4 s Model 1 run, copied into 16 KiB chunks so that a cut or a flip hits one of many."""
    root = tmp_path_factory.mktemp("damaged")
    run = root / "run.mcap"
    assert main(["simulate", "--duration", "4", "--seed", "2", "--out", str(run), "--quiet"]) == 0
    path = root / "base.mcap"
    recover_log(run, path, chunk_size=16 * 1024)
    return path


def chunk_indexes(path: Path) -> list:
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    return sorted(summary.chunk_indexes, key=lambda i: i.chunk_start_offset)


def flipped(blob: bytes, offset: int, bit: int = 0) -> bytes:
    out = bytearray(blob)
    out[offset] ^= 1 << bit
    return bytes(out)


def write_columns(path: Path, topics: dict, schema_encoding="jsonschema", encodings=None) -> None:
    """A log written with mcap's Writer, not the Recorder (which refuses bad times).

    ``topics``: ``{topic: (t_ns, {field: values})}``, written in batches of 30 samples;
    ``encodings`` maps a topic to ``(message encoding, schema encoding, schema, payload(t,
    columns))`` to write it some other way.
    """
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start(profile="railsim")
        ids = {}
        for topic, (_, columns) in topics.items():
            message, schema_enc, schema, _ = (encodings or {}).get(
                topic,
                (
                    MESSAGE_ENCODING,
                    schema_encoding,
                    json.dumps({"x-railsim-fields": list(columns)}).encode(),
                    None,
                ),
            )
            sid = writer.register_schema(topic.strip("/"), schema_enc, schema)
            ids[topic] = writer.register_channel(topic, message, sid)
        n = max(t.size for t, _ in topics.values())
        for lo in range(0, n, 30):
            for topic, (t, columns) in topics.items():
                s = slice(lo, lo + 30)
                if t[s].size == 0:
                    continue
                encode = (encodings or {}).get(topic, (None, None, None, None))[3]
                data = (
                    encode(t[s], {k: v[s] for k, v in columns.items()})
                    if encode
                    else encode_columns(t[s], [v[s] for v in columns.values()])
                )
                writer.add_message(
                    ids[topic],
                    log_time=int(t[s][0]),
                    publish_time=int(t[s][0]),
                    data=data,
                    sequence=lo // 30,
                )
        writer.finish()


def base_topics(base: Path) -> dict:
    data = read_log(base, topics=list(FIELDS))
    return {topic: (item.t_ns.copy(), dict(item.columns)) for topic, item in data.items()}


def with_yaw_rate_times(topics: dict, k: int, times: list[int]) -> dict:
    """``topics`` with the yaw-rate sample times from index ``k`` on replaced by ``times``."""
    t, columns = topics["/front/yaw_rate"]
    t = t.copy()
    t[k : k + len(times)] = times
    return topics | {"/front/yaw_rate": (t, columns)}


def drop_samples(topics: dict, lo: int, hi: int) -> dict:
    """``topics`` without their samples ``lo`` to ``hi - 1``: a gap in every topic."""
    return {
        topic: (np.delete(t, slice(lo, hi)), {k: np.delete(v, slice(lo, hi)) for k, v in c.items()})
        for topic, (t, c) in topics.items()
    }


def silent_flip(blob: bytes, index) -> int:
    """An offset in a chunk's zstd data where a flipped bit still decompresses (to other bytes)."""
    start = index.chunk_start_offset
    data = bytearray(
        blob[start + index.chunk_length - index.compressed_size : start + index.chunk_length]
    )
    for k in range(len(data) - 1, 0, -1):
        data[k] ^= 1
        try:
            zstandard.decompress(bytes(data), index.uncompressed_size)
            return start + index.chunk_length - index.compressed_size + k
        except zstandard.ZstdError:
            data[k] ^= 1
    raise AssertionError("no silent flip in this chunk")


def make_fault(name: str, base: Path, path: Path) -> None:
    blob = base.read_bytes()
    chunks = chunk_indexes(base)
    third = chunks[2]
    if name == "cut in magic":
        path.write_bytes(blob[:5])
    elif name == "cut in header":
        path.write_bytes(blob[:20])
    elif name == "cut inside a chunk":
        path.write_bytes(blob[: third.chunk_start_offset + third.chunk_length // 2])
    elif name == "cut after a chunk":
        path.write_bytes(blob[: chunks[5].chunk_start_offset])
    elif name == "cut in closing magic":
        path.write_bytes(blob[:-3])
    elif name == "flip in chunk CRC":  # the uncompressed_crc field of the third chunk
        path.write_bytes(flipped(blob, third.chunk_start_offset + 9 + 24, 3))
    elif name == "flip in chunk data":
        path.write_bytes(flipped(blob, third.chunk_start_offset + third.chunk_length - 40, 5))
    elif name == "flip that zstd misses":  # the chunk decompresses: only its CRC tells
        path.write_bytes(flipped(blob, silent_flip(blob, third), 0))
    elif name == "flip in chunk length":  # the record length of the third chunk, high byte
        path.write_bytes(flipped(blob, third.chunk_start_offset + 1 + 6, 0))
    elif name == "flip in message index":  # inside the first entry's log time
        offset = min(third.message_index_offsets.values())
        path.write_bytes(flipped(blob, offset + 9 + 2 + 4 + 3, 1))
    elif name == "flip in summary":
        with open(base, "rb") as f:
            f.seek(-(8 + 29) + 9, os.SEEK_END)
            (summary_start,) = struct.unpack("<Q", f.read(8))
        # a letter of the first schema's name: the record still parses, its CRC does not
        path.write_bytes(flipped(blob, summary_start + 9 + 2 + 4 + 1, 2))
    elif name == "not MCAP":
        path.write_text("t_s,yaw_rate_rad_s\n0.0,0.1\n")
    elif name == "empty":
        path.write_bytes(b"")
    elif name == "yaw rate in protobuf":
        write_columns(
            path,
            base_topics(base),
            encodings={
                "/front/yaw_rate": ("protobuf", "protobuf", b"\x0a\x03abc", lambda t, c: b"\x08")
            },
        )
    elif name == "yaw rate as JSON arrays":
        write_columns(
            path,
            base_topics(base),
            encodings={
                "/front/yaw_rate": ("json", "jsonschema", b"{}", lambda t, c: b"[1.0, 2.0]")
            },
        )
    elif name == "decreasing times":  # samples 600 and 601 swap their times
        t = base_topics(base)["/front/yaw_rate"][0]
        write_columns(path, with_yaw_rate_times(base_topics(base), 600, [t[601], t[600]]))
    elif name == "duplicated times":  # sample 601 gets the time of sample 600
        t = base_topics(base)["/front/yaw_rate"][0]
        write_columns(path, with_yaw_rate_times(base_topics(base), 601, [t[600]]))
    elif name == "gap":
        write_columns(path, drop_samples(base_topics(base), 600, 660))
    else:
        raise AssertionError(name)


# fault -> {command: (exit status, text the output must hold)}
OK_TRUNCATED = {
    "info": (0, "truncated:   yes \\(no footer\\)"),
    "export": (0, "warning: .*truncated log"),
    "replay": (0, "warning: .*truncated log"),
    "recover": (0, "warning: .*truncated"),
}
FAULTS = {
    "cut in magic": dict.fromkeys(
        ("info", "export", "replay", "recover"), (1, "error: .*truncated inside the MCAP magic")
    ),
    "cut in header": {
        "info": (1, "error: .*before its first complete chunk: no message to read"),
        "export": (1, "error: .*no sample to export"),
        "replay": (1, "error: .*the log holds no samples"),
        "recover": (1, "error: .*nothing to recover"),
    },
    "cut inside a chunk": OK_TRUNCATED,
    "cut after a chunk": OK_TRUNCATED,
    "cut in closing magic": OK_TRUNCATED,
    "flip in chunk CRC": {
        "info": (1, "error: .*damaged at byte \\d+: chunk CRC mismatch"),
        "export": (1, "error: .*damaged at byte \\d+: chunk CRC mismatch"),
        "replay": (1, "error: .*damaged at byte \\d+: chunk CRC mismatch"),
        "recover": (0, "warning: .*chunk CRC mismatch .*chunk left out"),
    },
    "flip in chunk data": {
        "info": (1, "error: .*damaged at byte \\d+: chunk( CRC mismatch|: zstd data is corrupt)"),
        "export": (1, "error: .*damaged at byte \\d+: chunk( CRC mismatch|: zstd data is corrupt)"),
        "replay": (1, "error: .*damaged at byte \\d+: chunk( CRC mismatch|: zstd data is corrupt)"),
        "recover": (0, "warning: .*(CRC mismatch|zstd data is corrupt).*chunk left out"),
    },
    "flip that zstd misses": {
        "info": (1, "error: .*damaged at byte \\d+: chunk CRC mismatch \\(stored 0x"),
        "export": (1, "error: .*damaged at byte \\d+: chunk CRC mismatch"),
        "replay": (1, "error: .*damaged at byte \\d+: chunk CRC mismatch"),
        "recover": (0, "warning: .*chunk CRC mismatch .*chunk left out"),
    },
    "flip in chunk length": {
        "info": (1, "error: .*damaged at byte \\d+: chunk record of \\d+ bytes runs past the end"),
        "export": (1, "error: .*damaged at byte \\d+: the chunk index does not point at a chunk"),
        # replay reads through the index, as export does
        "replay": (1, "error: .*damaged at byte \\d+: the chunk index does not point at a chunk"),
        "recover": (0, "warning: .*bytes skipped after damaged records"),
    },
    "flip in message index": {
        "info": (1, "error: .*data section CRC mismatch"),
        "export": (0, "wrote .*rows"),  # the index path does not read message indexes
        "replay": (1, "error: .*data section CRC mismatch"),
        "recover": (0, "warning: .*data section CRC mismatch"),
    },
    "flip in summary": {
        "info": (1, "error: .*summary CRC mismatch"),
        "export": (1, "error: .*summary CRC mismatch"),
        "replay": (1, "error: .*summary CRC mismatch"),
        "recover": (0, "warning: .*summary CRC mismatch"),
    },
    "not MCAP": dict.fromkeys(
        ("info", "export", "replay", "recover"), (1, "error: .*not an MCAP file \\(bad magic")
    ),
    "empty": dict.fromkeys(("info", "export", "replay", "recover"), (1, "error: .*empty file")),
    "yaw rate in protobuf": {
        "info": (0, "warning: .*/front/yaw_rate has message encoding 'protobuf'"),
        "export": (1, "error: .*/front/yaw_rate has message encoding 'protobuf'"),
        "replay": (1, "error: .*/front/yaw_rate has message encoding 'protobuf'"),
        "recover": (0, "wrote .*"),
    },
    "yaw rate as JSON arrays": {
        "info": (0, "warning: .*/front/yaw_rate message 0 is not a JSON object"),
        "export": (1, "error: .*/front/yaw_rate message 0 is not an object"),
        "replay": (1, "error: .*/front/yaw_rate message 0 is not an object"),
        "recover": (0, "wrote .*"),
    },
    "decreasing times": {
        "info": (0, "warning: .*/front/yaw_rate: 1 decreasing sample times, the first at t = 2"),
        "export": (0, "warning: .*/front/yaw_rate: 1 decreasing sample times"),
        "replay": (0, "warning: .*/front/yaw_rate: 1 decreasing sample times"),  # sorted
        "recover": (0, "warning: .*/front/yaw_rate: 1 decreasing sample times"),
    },
    "duplicated times": {
        "info": (0, "warning: .*/front/yaw_rate: 1 duplicated sample times, the first at t = 2"),
        "export": (0, "warning: .*/front/yaw_rate: 1 duplicated sample times"),
        "replay": (1, "error: /front/yaw_rate: duplicated timestamp at t = 2"),
        "recover": (0, "warning: .*/front/yaw_rate: 1 duplicated sample times"),
    },
    "gap": {
        "info": (0, "warning: .*/front/yaw_rate: gap of 0.203333 s after t = 1.996667 s"),
        "export": (0, "warning: .*/front/yaw_rate: gap of 0.203333 s"),
        "replay": (1, "error: /front/yaw_rate: uneven sampling at t = 1.996667 s"),
        "recover": (0, "warning: .*/front/yaw_rate: gap of 0.203333 s"),
    },
}


def command(name: str, path: Path, out: Path) -> list[str]:
    if name == "info":
        return ["info", str(path)]
    if name == "export":
        return ["export", str(path), "--out", str(out.with_suffix(".parquet"))]
    if name == "replay":
        parquet = str(out.with_suffix(".parquet"))
        return ["replay", str(path), "--estimator", "lse", "--out", parquet, "--quiet"]
    return ["recover", str(path), "-o", str(out.with_suffix(".mcap"))]


@pytest.mark.parametrize("fault", list(FAULTS))
def test_damaged_input_gives_one_line_messages_and_the_right_exit(fault, base, tmp_path, capsys):
    path = tmp_path / "damaged.mcap"
    make_fault(fault, base, path)
    for name, (status, needle) in FAULTS[fault].items():
        out = tmp_path / f"out_{name}"
        rc = main(command(name, path, out))
        captured = capsys.readouterr()
        where = f"{fault} / {name}: rc {rc}\n{captured.out[-2000:]}\n{captured.err}"
        assert rc == status, where
        assert "Traceback" not in captured.err, where
        lines = captured.err.splitlines()
        assert all(re.match(r"(error|warning): \S", line) for line in lines), where
        assert sum(line.startswith("error: ") for line in lines) == (status != 0), where
        assert re.search(needle, captured.out + captured.err), where
        written = out.with_suffix(".mcap" if name == "recover" else ".parquet")
        if name in ("export", "recover", "replay"):
            assert written.exists() == (status == 0), where
        if name == "recover" and status == 0:
            assert log_info(written)["truncated"] is False


def test_recover_leaves_out_only_the_damaged_chunk(base, tmp_path):
    chunks = chunk_indexes(base)
    path, out = tmp_path / "flip.mcap", tmp_path / "fixed.mcap"
    make_fault("flip in chunk CRC", base, path)
    with open(base, "rb") as f:
        topics = {cid: c.topic for cid, c in make_reader(f).get_summary().channels.items()}
        f.seek(chunks[2].chunk_start_offset + 9)
        lost = [r for r in breakup_chunk(Chunk.read(ReadDataStream(f))) if isinstance(r, Message)]
    result = recover_log(path, out)
    total = len(read_events(base)) + sum(1 for _ in iter_batches(base))
    assert result.skipped_chunks == 1 and result.chunks == len(chunks) - 1
    assert lost and result.messages == total - len(lost)
    assert any("chunk CRC mismatch" in note and "chunk left out" in note for note in result.notes)
    got, want = read_log(out), read_log(base)
    for topic, item in want.items():  # every sample but those of the third chunk's messages
        gone = [
            np.frombuffer(m.data, "<i8", struct.unpack_from("<I", m.data)[0], 8)
            for m in lost
            if topics[m.channel_id] == topic
        ]
        keep = ~np.isin(item.t_ns, np.concatenate([np.empty(0, np.int64), *gone]))
        np.testing.assert_array_equal(got[topic].t_ns, item.t_ns[keep])
        for field, values in item.columns.items():
            np.testing.assert_array_equal(bits(got[topic].columns[field]), bits(values[keep]))


def test_recover_resyncs_after_a_damaged_record_length(base, tmp_path):
    path, out = tmp_path / "length.mcap", tmp_path / "fixed.mcap"
    make_fault("flip in chunk length", base, path)
    result = recover_log(path, out)
    assert result.chunks == len(chunk_indexes(base)) - 1
    assert result.lost_bytes >= chunk_indexes(base)[2].chunk_length
    assert log_info(out)["truncated"] is False


def test_recover_of_a_complete_log_gives_the_same_bytes(tmp_path):
    run = tmp_path / "run.mcap"
    assert main(["simulate", "--duration", "3", "--seed", "4", "--out", str(run), "--quiet"]) == 0
    out = tmp_path / "copy.mcap"
    result = recover_log(run, out)
    assert result.notes == () and result.lost_bytes == 0 and not result.truncated
    assert out.read_bytes() == run.read_bytes()


def test_recover_of_nothing_leaves_no_file(base, tmp_path):
    path, out = tmp_path / "header.mcap", tmp_path / "fixed.mcap"
    make_fault("cut in header", base, path)
    with pytest.raises(LogError, match="nothing to recover"):
        recover_log(path, out)
    assert not out.exists() and os.listdir(tmp_path) == ["header.mcap"]
    with pytest.raises(FileExistsError):
        recover_log(base, path)


def test_info_json_has_truncation_samples_and_warnings(base, tmp_path, capsys):
    path = tmp_path / "cut.mcap"
    make_fault("cut inside a chunk", base, path)
    assert main(["info", str(path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    held = complete_chunk_samples(path)
    assert info["truncated"] is True and info["samples"] == sum(held.values())
    assert info["complete_bytes"] < info["size_bytes"] == path.stat().st_size
    assert len(info["warnings"]) == 1 and "truncated (no footer)" in info["warnings"][0]


def test_deeply_nested_json_is_a_log_error(tmp_path):
    path = tmp_path / "deep.mcap"
    write_columns(
        path,
        {"/imu": (np.array([0], dtype=np.int64), {"x": np.zeros(1)})},
        encodings={"/imu": ("json", "jsonschema", b"{}", lambda t, c: b"[" * 100_000)},
    )
    with pytest.raises(LogError, match="/imu message 0 is not valid JSON"):
        read_log(path)
    assert "is not a JSON object" in log_info(path)["warnings"][0]


def test_readers_warn_of_disordered_times_by_category(base, tmp_path):
    path = tmp_path / "dup.mcap"
    make_fault("duplicated times", base, path)
    with pytest.warns(LogTimingWarning, match="/front/yaw_rate: 1 duplicated"):
        data = read_log(path)
    t = data["/front/yaw_rate"].t_ns
    assert t.size == 1200 and np.all(np.diff(t) >= 0) and np.count_nonzero(np.diff(t) == 0) == 1
    with pytest.warns(LogTimingWarning, match="duplicated"):
        list(iter_batches(path))
    gap = tmp_path / "gap.mcap"
    make_fault("gap", base, gap)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        read_log(gap)  # a gap is not a format violation: read_log says nothing
    with pytest.warns(LogTimingWarning, match="gap of 0.203333 s"):
        export_table(gap)


# ----------------------------------------------------------------------------------------------
# fuzzing: arbitrary damage gives LogError (or a truncation warning), never another exception


def small_log(path: Path) -> None:
    t = np.round(np.arange(600) * (1e9 / 300)).astype(np.int64)
    rng = np.random.default_rng(0)
    with Recorder(
        path, metadata={"run": {"seed": "0"}}, attachments={"config.json": b"{}"}, chunk_size=2048
    ) as rec:
        for topic, fields in FIELDS.items():
            rec.add_topic(topic, fields)
        for lo in range(0, 600, 30):
            for topic, fields in FIELDS.items():
                rec.write(topic, t[lo : lo + 30], {f: rng.standard_normal(30) for f in fields})
            if lo % 120 == 0:
                rec.write_event(int(t[lo]), "redesign", wheelset="front")


@pytest.fixture(scope="module")
def fuzz_dir(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("fuzz")
    small_log(root / "base.mcap")
    return root


BASE_SIZE = 40_000  # larger than the small log: offsets are taken modulo the blob's size

mutations = st.one_of(
    st.tuples(st.just("cut"), st.integers(0, BASE_SIZE)),
    st.tuples(st.just("flip"), st.integers(0, BASE_SIZE), st.integers(0, 7)),
    st.tuples(st.just("set"), st.integers(0, BASE_SIZE), st.binary(min_size=1, max_size=8)),
    st.tuples(st.just("insert"), st.integers(0, BASE_SIZE), st.binary(min_size=1, max_size=16)),
    st.tuples(st.just("delete"), st.integers(0, BASE_SIZE), st.integers(1, 64)),
)


def mutate(blob: bytes, steps: list[tuple]) -> bytes:
    out = bytearray(blob)
    for kind, offset, *arg in steps:
        k = offset % (len(out) + 1)
        if kind == "cut":
            del out[k:]
        elif kind == "flip" and k < len(out):
            out[k] ^= 1 << arg[0]
        elif kind == "set":
            out[k : k + len(arg[0])] = arg[0]
        elif kind == "insert":
            out[k:k] = arg[0]
        elif kind == "delete":
            del out[k : k + arg[0]]
    return bytes(out)


blobs = st.one_of(  # half damaged logs, half bytes that never were one (with or without magic)
    st.tuples(st.just("mutated"), st.lists(mutations, min_size=1, max_size=4)),
    st.tuples(st.sampled_from(["random", "magic+random"]), st.binary(max_size=600)),
)


def materialise(fuzz_dir: Path, spec: tuple) -> Path:
    kind, arg = spec
    base = (fuzz_dir / "base.mcap").read_bytes()
    blob = mutate(base, arg) if kind == "mutated" else (MAGIC if kind != "random" else b"") + arg
    path = fuzz_dir / "mutated.mcap"
    path.write_bytes(blob)
    return path


def only_documented_warnings(caught) -> None:
    for w in caught:
        assert issubclass(w.category, LogTruncatedWarning | LogTimingWarning), w


READERS = {
    "log_info": log_info,
    "read_log": read_log,
    "iter_batches": lambda p: list(iter_batches(p)),
    "read_events": read_events,
    "read_metadata": read_metadata,
    "read_attachments": read_attachments,
    "export_table": export_table,
}


@given(spec=blobs)
def test_fuzz_readers_raise_only_log_errors(fuzz_dir, spec):
    path = materialise(fuzz_dir, spec)
    for name, reader in READERS.items():
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                reader(path)
                event(f"{name}: read")
            except LogError as exc:
                assert "\n" not in str(exc) and str(path) in str(exc), name
                event(f"{name}: LogError")
        only_documented_warnings(caught)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            read_streams(path)
        except (LogError, ReplayInputError):
            pass
    only_documented_warnings(caught)


@given(spec=blobs)
def test_fuzz_recover_writes_a_complete_log_or_refuses(fuzz_dir, spec):
    path = materialise(fuzz_dir, spec)
    out = fuzz_dir / "recovered.mcap"
    try:
        result = recover_log(path, out, overwrite=True)
    except LogError as exc:
        assert "\n" not in str(exc)
        event("recover: LogError")
        return
    event(f"recover: wrote, {'damage noted' if result.notes else 'intact'}")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the copy is complete: no truncation, no damage
        info = log_info(out)
        read_log(out)
    assert info["truncated"] is False and info["messages"] == result.messages


@given(cut=st.integers(len(MAGIC), BASE_SIZE))
def test_fuzz_recover_of_a_cut_log_holds_what_the_readers_salvage(fuzz_dir, cut):
    blob = (fuzz_dir / "base.mcap").read_bytes()[:cut]
    path, out = fuzz_dir / "cut.mcap", fuzz_dir / "cut_fixed.mcap"
    path.write_bytes(blob)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", LogTruncatedWarning)
        salvaged = read_log(path)
    try:
        recover_log(path, out, overwrite=True)
    except LogError:
        assert sum(item.t_ns.size for item in salvaged.values()) == 0
        return
    got = read_log(out)
    for topic, item in salvaged.items():
        np.testing.assert_array_equal(got[topic].t_ns, item.t_ns)
        for field, values in item.columns.items():
            np.testing.assert_array_equal(bits(got[topic].columns[field]), bits(values))
