"""Measure MCAP encodings for railsim logs: JSON one-sample-per-message vs batched columns.

Run ``.venv/bin/python benchmarks/bench_encoding.py`` (about 30 s); it prints markdown
tables that go into ``docs/log-format.md``. Two measurements:

1. one topic of 3 fields, JSON one sample per message (written with mcap's ``Writer`` and
   ``json.dumps``, read with ``make_reader`` + ``json.loads`` and with ``read_log``) against
   the batched ``railsim.columns.v1`` encoding of :mod:`railsim.recording` at several batch sizes;
2. the chunk size, on the full Model 2 topic set (13 topics, 300 Hz, 60 s, 0.1 s batches):
   file size, compression, write and read speed, and how much simulated time one chunk holds
   (what a killed run loses at most).

Times are the best of ``--repeat`` runs (``time.perf_counter``), files in a temporary directory.
This script imports ``mcap`` directly only to write the JSON baseline the way another tool would.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from collections.abc import Callable
from importlib.metadata import version

import numpy as np
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from railsim.recording import DEFAULT_CHUNK_SIZE, Recorder, iter_batches, log_info, read_log

FS_HZ = 300.0
STATES = ("lateral_velocity_m_s", "lateral_displacement_m", "yaw_angle_rad")

# The Model 2 topic set of schema version 1 (curved track), with its fields.
MODEL2_TOPICS: dict[str, tuple[str, ...]] = {}
for _w in ("front", "rear"):
    MODEL2_TOPICS |= {
        f"/{_w}/yaw_rate": ("yaw_rate_rad_s",),
        f"/{_w}/states": STATES,
        f"/{_w}/torque": ("torque_N_m",),
        f"/{_w}/track": ("track_irregularity_m", "track_velocity_m_s"),
        f"/{_w}/truth": ("f11_N", "f22_N", "conicity"),
        f"/{_w}/true_states": (
            "true_lateral_velocity_m_s",
            "true_lateral_displacement_m",
            "true_yaw_rate_rad_s",
            "true_yaw_angle_rad",
        ),
    }
MODEL2_TOPICS["/front/curve"] = ("curvature_1_m", "cant_rad")


def sample_times(n: int, fs: float = FS_HZ) -> np.ndarray:
    """t_k = round(k 1e9 / fs) ns, as the simulator writes them."""
    return np.round(np.arange(n) * (1e9 / fs)).astype(np.int64)


def signals(rng: np.random.Generator, t_ns: np.ndarray, fields: tuple[str, ...]) -> dict:
    """Smooth signals plus sensor-like noise: what compresses like simulator output."""
    t = t_ns / 1e9
    out = {}
    for j, name in enumerate(fields):
        smooth = np.sin(2 * np.pi * (0.5 + j) * t) * 10.0 ** -(j % 4)
        out[name] = smooth + 1e-4 * rng.standard_normal(t.shape)
    return out


def best(fn: Callable[[], object], repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def write_json(path: str, t_ns: np.ndarray, columns: dict) -> None:
    with open(path, "wb") as f:
        writer = Writer(f, compression=CompressionType.ZSTD, chunk_size=DEFAULT_CHUNK_SIZE)
        writer.start(profile="")
        schema = json.dumps(
            {"type": "object", "properties": {k: {"type": "number"} for k in columns}}
        )
        sid = writer.register_schema("states", "jsonschema", schema.encode())
        cid = writer.register_channel("/front/states", "json", sid)
        names = list(columns)
        rows = np.column_stack([columns[k] for k in names]).tolist()
        for k, (t, row) in enumerate(zip(t_ns.tolist(), rows, strict=True)):
            data = json.dumps(dict(zip(names, row, strict=True))).encode()
            writer.add_message(cid, log_time=t, data=data, publish_time=t, sequence=k)
        writer.finish()


def read_json_raw(path: str) -> int:
    n = 0
    with open(path, "rb") as f:
        for _, _, message in make_reader(f).iter_messages():
            json.loads(message.data)
            n += 1
    return n


def write_batched(path: str, topics: dict, data: dict, batch: int, chunk_size: int) -> None:
    with Recorder(path, chunk_size=chunk_size) as rec:
        for topic, fields in topics.items():
            rec.add_topic(topic, fields)
        t_ns = data["t_ns"]
        for lo in range(0, t_ns.size, batch):
            hi = lo + batch
            for topic, fields in topics.items():
                rec.write(topic, t_ns[lo:hi], {k: data[topic][k][lo:hi] for k in fields})


def bench_encodings(tmp: str, n: int, repeat: int) -> list[str]:
    rng = np.random.default_rng(0)
    t_ns = sample_times(n)
    columns = signals(rng, t_ns, STATES)
    rows = [
        "| encoding | samples per message | write samples/s | read samples/s (read_log) "
        "| read samples/s (other) | bytes/sample |",
        "|---|---:|---:|---:|---:|---:|",
    ]

    n_json = min(n, 100_000)
    path = os.path.join(tmp, "json.mcap")
    w = best(
        lambda: write_json(path, t_ns[:n_json], {k: v[:n_json] for k, v in columns.items()}), repeat
    )
    r_log = best(lambda: read_log(path), repeat)
    r_raw = best(lambda: read_json_raw(path), repeat)
    rows.append(
        f"| JSON (`json`, one sample/message) | 1 | {n_json / w:,.0f} | {n_json / r_log:,.0f} "
        f"| {n_json / r_raw:,.0f} (make_reader + json.loads) "
        f"| {os.path.getsize(path) / n_json:.1f} |"
    )

    topic = {"/front/states": STATES}
    for batch in (1, 10, 30, 100, 300, 3000):
        m = min(n, 100_000 if batch == 1 else n)
        sub = {"t_ns": t_ns[:m], "/front/states": {k: v[:m] for k, v in columns.items()}}
        path = os.path.join(tmp, f"batched{batch}.mcap")
        w = best(
            lambda sub=sub, batch=batch, path=path: write_batched(
                path, topic, sub, batch, DEFAULT_CHUNK_SIZE
            ),
            repeat,
        )
        got = read_log(path)["/front/states"]
        assert np.array_equal(got.t_ns, sub["t_ns"]), "round trip failed"
        r_log = best(lambda path=path: read_log(path), repeat)
        r_it = best(lambda path=path: sum(t.size for _, t, _ in iter_batches(path)), repeat)
        rows.append(
            f"| `railsim.columns.v1` | {batch} | {m / w:,.0f} | {m / r_log:,.0f} "
            f"| {m / r_it:,.0f} (iter_batches) | {os.path.getsize(path) / m:.1f} |"
        )
    return rows


def bench_chunks(tmp: str, seconds: float, repeat: int) -> list[str]:
    rng = np.random.default_rng(1)
    n = int(seconds * FS_HZ)
    t_ns = sample_times(n)
    data: dict = {"t_ns": t_ns}
    for topic, fields in MODEL2_TOPICS.items():
        data[topic] = signals(rng, t_ns, fields)
    batch = int(0.1 * FS_HZ)
    raw_per_s = sum(8 * (1 + len(f)) for f in MODEL2_TOPICS.values()) * FS_HZ
    rows = [
        f"Model 2 on curved track: {len(MODEL2_TOPICS)} topics, "
        f"{sum(len(f) for f in MODEL2_TOPICS.values())} fields, {FS_HZ:.0f} Hz, {seconds:.0f} s, "
        f"batches of {batch} samples; {raw_per_s / 1024:.1f} KiB/s of payload before compression.",
        "",
        "| chunk size | chunks | file size | compression | write s | read_log s | "
        "simulated s per chunk (max crash loss) |",
        "|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for chunk_size in (64 * 1024, 256 * 1024, 1024 * 1024, 4 * 1024 * 1024):
        path = os.path.join(tmp, f"chunk{chunk_size}.mcap")
        w = best(
            lambda c=chunk_size, p=path: write_batched(p, MODEL2_TOPICS, data, batch, c), repeat
        )
        r = best(lambda p=path: read_log(p), repeat)
        info = log_info(path)
        ratio = info["uncompressed_bytes"] / info["compressed_bytes"]
        per_chunk = seconds / info["chunks"]
        rows.append(
            f"| {chunk_size // 1024} KiB | {info['chunks']} | "
            f"{info['size_bytes'] / 2**20:.2f} MiB | {ratio:.2f}x | {w:.3f} | {r:.3f} | "
            f"{per_chunk:.1f} |"
        )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=300_000, help="samples for table 1")
    parser.add_argument("--seconds", type=float, default=60.0, help="simulated s for table 2")
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, {platform.processor() or '-'}; "
        f"python {platform.python_version()}, numpy {version('numpy')}, mcap {version('mcap')}, "
        f"zstandard {version('zstandard')}, polars {version('polars')}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        print()
        print("\n".join(bench_encodings(tmp, args.samples, args.repeat)))
        print()
        print("\n".join(bench_chunks(tmp, args.seconds, args.repeat)))


if __name__ == "__main__":
    main()
