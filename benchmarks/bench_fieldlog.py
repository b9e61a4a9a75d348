"""Measure reading field logs: decoded samples/s per encoding, and a one-hour ROS 2 replay.

Run ``.venv/bin/python -m benchmarks.bench_fieldlog [--hour | --resampling] [--smoke]``; it
prints markdown tables that go into ``docs/log-format.md`` and ``docs/replay.md``. Three
measurements, one per run:

1. one channel of ``sensor_msgs/msg/Imu`` (ROS 2, CDR), the same message in protobuf, in ROS 1
   and in JSON (nested objects), and the project's batched columns (0.1 s batches):
   ``read_log`` of the channel with every numeric field, against the official decoders of the
   mcap family (the ``DecoderFactory`` of ``mcap-ros2-support``, ``mcap-protobuf-support`` and
   ``mcap-ros1-support`` with ``make_reader``, the decoded messages only, no columns built);
2. ``--hour``: a one-hour Model 2 run at 300 Hz as a ROS 2 field log of ten topics
   (``Imu``, ``WrenchStamped`` and a states message per wheelset, the body's states, and three
   topics the replay does not read), ``railsim info`` and ``railsim replay`` of it end to end
   (the paper's three estimators, parquet out), beside the replay of the native log;
3. ``--resampling``: what ``--resample`` costs on damaged field clocks (``docs/replay.md``).

The CDR payloads of the big logs are written from one template message per type encoded by
``mcap-ros2-support`` (its encoder is ~200 µs per message in Python: an hour of ten topics
would take 40 minutes), with the values put at the byte offsets the schema gives; the first
messages are checked against the official decoder. Times are the best of ``--repeat`` runs.
"""

from __future__ import annotations

import argparse
import json
import os
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap.writer import Writer

from benchmarks import common
from railsim.recording import Recorder, read_log
from railsim.recording import ros2 as R
from tests import fieldlogs as F

FS_HZ = 300.0


def _best(fn, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


class CdrTemplate:
    """A message type's payload with the values put at their offsets (fixed layout)."""

    def __init__(self, name: str, text: str, example: dict) -> None:
        from mcap_ros2._dynamic import serialize_dynamic

        self.name, self.text = name, text
        self.data = serialize_dynamic(name, text)[name](example)
        root, types = R.parse_definitions(name, text)
        self.leaves = R.walk(root, types, self.data).leaves

    def payloads(self, columns: dict[str, np.ndarray], t_ns: np.ndarray) -> np.ndarray:
        """(n, size) uint8: one payload per row, the columns at their leaves, ``header.stamp``
        from ``t_ns``."""
        n = t_ns.size
        out = np.tile(np.frombuffer(self.data, np.uint8), (n, 1))
        values = dict(columns)
        if "header.stamp.sec" in self.leaves:
            values["header.stamp.sec"] = t_ns // 10**9
            values["header.stamp.nanosec"] = t_ns % 10**9
        for path, column in values.items():
            offset, dtype = self.leaves[path]
            width = np.dtype(dtype).itemsize
            out[:, offset : offset + width] = (
                np.asarray(column).astype(dtype).view(np.uint8).reshape(n, width)
            )
        return out


IMU = CdrTemplate("sensor_msgs/msg/Imu", F.IMU, {"header": {"frame_id": "imu_link"}})
WRENCH = CdrTemplate("geometry_msgs/msg/WrenchStamped", F.WRENCH, {"header": {"frame_id": "b"}})
STATES = CdrTemplate("railsim_field/msg/States", F.STATES_MSG, {"header": {"frame_id": "b"}})


def write_cdr(path: Path, streams: dict[str, tuple[CdrTemplate, np.ndarray, dict]]) -> int:
    """Topics of CDR messages, interleaved in time order: ``topic -> (template, t_ns,
    columns)``. Returns the messages written."""
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=1024 * 1024)
        w.start(profile="ros2", library="benchmarks/bench_fieldlog")
        order = []
        for topic, (template, t_ns, columns) in streams.items():
            sid = w.register_schema(template.name, "ros2msg", template.text.encode())
            cid = w.register_channel(topic, "cdr", sid)
            order.append((cid, t_ns, template.payloads(columns, t_ns)))
        times = np.concatenate([t for _, t, _ in order])
        which = np.concatenate([np.full(t.size, i) for i, (_, t, _) in enumerate(order)])
        index = np.concatenate([np.arange(t.size) for _, t, _ in order])
        for j in np.lexsort((which, times)):
            cid, t_ns, rows = order[which[j]]
            k = int(index[j])
            t = int(t_ns[k])
            w.add_message(cid, log_time=t, publish_time=t, data=rows[k].tobytes(), sequence=k)
        w.finish()
    return int(times.size)


def _check_against_official(path: Path, count: int = 50) -> None:
    from mcap_ros2.decoder import DecoderFactory

    with open(path, "rb") as f:
        start = make_reader(f).get_summary().statistics.message_start_time
    ours = read_log(path, end_ns=start + 10**9)  # the first second
    seen: dict[str, int] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, _, message in reader.iter_decoded_messages():
            k = seen.get(channel.topic, 0)
            if k >= count:
                continue
            seen[channel.topic] = k + 1
            for name, values in ours[channel.topic].columns.items():
                value = message
                for part in name.split("."):
                    value = getattr(value, part)
                assert struct.pack("<d", values[k]) == struct.pack("<d", float(value)), name


def decode_rates(n: int, repeat: int, tmp: Path) -> list[str]:
    rng = np.random.default_rng(0)
    t_ns = np.round(np.arange(n) * (1e9 / FS_HZ)).astype(np.int64)
    w = rng.normal(size=(3, n))
    a = rng.normal(size=(3, n))
    ros2 = tmp / "imu_ros2.mcap"
    columns = {f"angular_velocity.{c}": w[i] for i, c in enumerate("xyz")}
    columns |= {f"linear_acceleration.{c}": a[i] for i, c in enumerate("xyz")}
    write_cdr(ros2, {"/imu": (IMU, t_ns, columns)})
    _check_against_official(ros2)
    proto = tmp / "imu_protobuf.mcap"
    from mcap_protobuf.writer import Writer as ProtoWriter

    classes = F.protobuf_classes()
    with open(proto, "wb") as f:
        pw = ProtoWriter(f)
        msg = classes["Imu"]()
        for k in range(n):
            msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z = w[:, k]
            msg.timestamp.seconds, msg.timestamp.nanos = divmod(int(t_ns[k]), 10**9)
            pw.write_message("/imu", msg, log_time=int(t_ns[k]), publish_time=int(t_ns[k]))
        pw.finish()
    ros1 = tmp / "imu_ros1.mcap"
    from mcap_ros1.decoder import dynamic
    from mcap_ros1.writer import Writer as Ros1Writer

    imu1 = dynamic.generate_dynamic("sensor_msgs/Imu", F.ROS1_IMU)["sensor_msgs/Imu"]
    with open(ros1, "wb") as f:
        rw = Ros1Writer(f)
        for k in range(n):
            msg = imu1()
            msg.header.stamp.secs, msg.header.stamp.nsecs = divmod(int(t_ns[k]), 10**9)
            msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z = w[:, k]
            rw.write_message("/imu", msg, log_time=int(t_ns[k]))
        rw.finish()
    js = tmp / "imu_json.mcap"
    with open(js, "wb") as f:
        jw = Writer(f)
        jw.start()
        cid = jw.register_channel("/imu", "json", 0)
        for k in range(n):
            t = int(t_ns[k])
            body = {
                "header": {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}},
                "angular_velocity": dict(zip("xyz", w[:, k].tolist(), strict=True)),
                "linear_acceleration": dict(zip("xyz", a[:, k].tolist(), strict=True)),
            }
            jw.add_message(cid, log_time=t, publish_time=t, data=json.dumps(body).encode())
        jw.finish()
    native = tmp / "imu_native.mcap"
    fields = [f"w{c}_rad_s" for c in "xyz"] + [f"a{c}_m_s2" for c in "xyz"]
    with Recorder(native) as rec:
        rec.add_topic("/front/imu", fields)
        for lo in range(0, n, 30):
            rec.write(
                "/front/imu",
                t_ns[lo : lo + 30],
                dict(zip(fields, np.vstack((w, a))[:, lo : lo + 30], strict=True)),
            )

    def official(path: Path, factory) -> None:
        with open(path, "rb") as f:
            for _ in make_reader(f, decoder_factories=[factory]).iter_decoded_messages():
                pass

    from mcap_protobuf.decoder import DecoderFactory as ProtoFactory
    from mcap_ros1.decoder import DecoderFactory as Ros1Factory
    from mcap_ros2.decoder import DecoderFactory as Ros2Factory

    rows = []
    for label, path, topic, baseline in (
        ("ROS 2 (`cdr` / `ros2msg`), `sensor_msgs/msg/Imu`", ros2, "/imu", Ros2Factory),
        ("protobuf, an Imu message (`google.protobuf.Timestamp`, `Vector3`)", proto, "/imu",
         ProtoFactory),
        ("ROS 1 (`ros1` / `ros1msg`), `sensor_msgs/Imu`", ros1, "/imu", Ros1Factory),
        ("JSON (`json`), nested objects", js, "/imu", None),
        ("`railsim.columns.v1`, 30 samples per message", native, "/front/imu", None),
    ):  # fmt: skip
        ours = _best(lambda path=path, topic=topic: read_log(path, topics=[topic]), repeat)
        theirs = (
            f"{n / _best(lambda path=path, b=baseline: official(path, b()), repeat):,.0f}"
            if baseline
            else "-"
        )
        size = os.path.getsize(path) / n
        rows.append(f"| {label} | {n / ours:,.0f} | {theirs} | {size:.1f} |")
    return [
        f"One channel, {n:,} samples at 300 Hz, best of {repeat}; `read_log` of every numeric "
        "field into columns, against the official decoder's `iter_decoded_messages` (objects "
        "only, no columns).",
        "",
        "| encoding | `read_log` samples/s | official decoder messages/s | bytes/sample |",
        "|---|---:|---:|---:|",
        *rows,
    ]


def one_hour(tmp: Path, duration_s: float) -> list[str]:
    """A Model 2 run as a ROS 2 log of ten topics: info and replay wall times."""
    from railsim.controllers import make_controller
    from railsim.params import RunSettings
    from railsim.run import record_run

    native = tmp / "hour_native.mcap"
    start = time.perf_counter()
    record_run(
        RunSettings(model=2, duration_s=duration_s, seed=1),
        make_controller("oracle"),
        native,
        controller_name="oracle",
    )
    simulate_s = time.perf_counter() - start
    run = F.run_of(native)
    t = run.t_ns
    streams: dict[str, tuple[CdrTemplate, np.ndarray, dict]] = {}
    for ws in run.wheelsets:
        streams[f"/{ws}/imu"] = (IMU, t, {"angular_velocity.z": run.yaw_rate[ws]})
        streams[f"/{ws}/wrench"] = (WRENCH, t, {"wrench.torque.z": run.torque[ws]})
        streams[f"/{ws}/lateral"] = (STATES, t, dict(run.states[ws]))
    streams["/body/lateral"] = (STATES, t, dict(run.states["body"]))
    zeros = {"angular_velocity.x": np.zeros(t.size)}
    for extra in ("/cab/imu", "/bogie/imu", "/axlebox/imu"):
        streams[extra] = (IMU, t, zeros)
    field = tmp / "hour_ros2.mcap"
    start = time.perf_counter()
    messages = write_cdr(field, streams)
    write_s = time.perf_counter() - start
    _check_against_official(field, count=20)
    railsim = [sys.executable, "-m", "railsim.cli"]
    mapping = [a for e in F.mapping(run) for a in ("--map", e)]
    estimators = [a for e in ("lse", "lae", "lae-vff") for a in ("--estimator", e)]

    def timed(args: list[str]) -> float:
        start = time.perf_counter()
        subprocess.run([*railsim, *args], check=True, capture_output=True)
        return time.perf_counter() - start

    info_s = timed(["info", str(field)])
    out = str(tmp / "est.parquet")
    replay_s = timed(
        ["replay", str(field), *mapping, *estimators, "--out", out, "--force", "--quiet"]
    )
    native_s = timed(["replay", str(native), *estimators, "--out", out, "--force", "--quiet"])
    size = os.path.getsize(field) / 2**20
    return [
        f"A {duration_s:g} s Model 2 run (simulated in {simulate_s:.1f} s) as a ROS 2 log of "
        f"{len(streams)} topics, {messages:,} messages, {size:.0f} MiB (written in {write_s:.0f} "
        "s from templates); wall times of the console script, one run each:",
        "",
        "| command | s |",
        "|---|---:|",
        f"| `railsim info` (every chunk, CRC and time checked) | {info_s:.1f} |",
        f"| `railsim replay` of the ROS 2 log, lse + lae + lae-vff, parquet | {replay_s:.1f} |",
        f"| `railsim replay` of the native log, the same | {native_s:.1f} |",
    ]


def _jitter(seed: int, lo: int, hi: int, base: int = 0):
    return lambda t: t + base + np.random.default_rng(seed).integers(lo, hi + 1, t.size)


#: The damaged clocks of the resampling measurement: (name, log time, header stamp); a
#: stamp of None is the sample time.
CLOCKS = (
    ("receive time, 0–1.5 ms latency", _jitter(1, 0, 1_500_000), None),
    ("stamps ±0.5 ms", _jitter(2, -500_000, 500_000, 1_000_000), "same"),
    ("stamps ±0.1 ms", _jitter(3, -100_000, 100_000, 1_000_000), "same"),
    ("stamps to whole ms", lambda t: (t // 10**6) * 10**6, "same"),
)


def resample_errors(tmp: Path, duration_s: float) -> list[str]:
    """What ``--resample`` costs: a Model 1 run as JSON field logs with damaged clocks,
    resampled to 300 Hz, against the samples the logger took (the native log, sample by
    sample) and the estimates against the clean replay's."""
    from railsim.controllers import make_controller
    from railsim.params import RunSettings
    from railsim.run import record_run
    from replay.reader import parse_map, read_streams
    from replay.run import replay_log

    native = tmp / "clock_native.mcap"
    record_run(
        RunSettings(model=1, duration_s=duration_s, seed=0),
        make_controller("oracle"),
        native,
        controller_name="oracle",
    )
    run = F.run_of(native)
    clean = read_streams(native)
    estimator = ["structured-vff-fast"]
    clean_table = replay_log(native, estimators=estimator).table
    mapping = parse_map(F.mapping(run))
    rows = []
    for name, log_time, stamp in CLOCKS:
        path = tmp / "clock.mcap"
        F.write_json(path, run, log_time=log_time, stamp=log_time if stamp else (lambda t: t))
        got = read_streams(path, mapping=mapping, resample_hz=FS_HZ)
        n = min(got.t_ns.size, clean.t_ns.size)
        errors = []
        for key in ("front.yaw_rate", "front.lateral_displacement"):
            a, b = got.signals[key][:n], clean.signals[key][:n]
            ok = np.isfinite(a)
            errors.append(np.sqrt(np.mean((a[ok] - b[ok]) ** 2) / np.mean(b[ok] ** 2)))
        torque = got.signals["front.torque"][:n] != clean.signals["front.torque"][:n]
        table = replay_log(path, estimators=estimator, mapping=mapping, resample_hz=FS_HZ).table
        differences = []
        for column in ("f_wheel_hat_N", "conicity_hat"):
            a = table.sort("t_ns")[column].to_numpy()[:n]
            b = clean_table.sort("t_ns")[column].to_numpy()[:n]
            differences.append(float(np.nanmean(np.abs(a - b) / np.abs(b))))
        rows.append(
            f"| {name} | {100 * errors[0]:.2f} | {100 * errors[1]:.2f} | "
            f"{100 * np.mean(torque):.2f} | {100 * differences[0]:.2f} | "
            f"{100 * differences[1]:.2f} |"
        )
    return [
        f"A {duration_s:g} s Model 1 run (oracle LQR, seed 0) written as JSON field logs whose "
        "clocks are damaged as below, `--resample 300`, against the samples the logger took "
        "(RMS error over RMS signal; torque samples held from another step) and the estimates "
        "of `structured-vff-fast` against the clean replay's (mean relative difference):",
        "",
        "| clock | yaw rate % | lateral displacement % | torque samples off % | "
        "f_wheel estimate % | λ estimate % |",
        "|---|---:|---:|---:|---:|---:|",
        *rows,
    ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.bench_fieldlog")
    parser.add_argument("--smoke", action="store_true", help="tiny sizes")
    parser.add_argument("--hour", action="store_true", help="only the one-hour ROS 2 replay")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument(
        "--resampling", action="store_true", help="only the resampling errors (no timing)"
    )
    args = parser.parse_args(argv)
    n = 3_000 if args.smoke else 300_000
    print(
        f"Machine: {common.machine()}; load average {os.getloadavg()[0]:.2f} at the start; "
        f"{', '.join(f'{k} {v}' for k, v in common.versions().items())}.\n",
        flush=True,
    )
    with tempfile.TemporaryDirectory() as tmp:
        if args.resampling:
            lines = resample_errors(Path(tmp), 2.0 if args.smoke else 20.0)
        elif args.hour:
            lines = one_hour(Path(tmp), 10.0 if args.smoke else 3600.0)
        else:
            lines = decode_rates(n, 1 if args.smoke else args.repeat, Path(tmp))
    print("\n".join(lines))
    print(f"\nLoad average at the end: {os.getloadavg()[0]:.2f}.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
