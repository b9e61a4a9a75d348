"""Field logs of a simulated run, written as field systems write them, by the official writer
libraries: ROS 2 (``mcap-ros2-support``), protobuf (``mcap-protobuf-support``), JSON
(``mcap``) and ROS 1 (``mcap-ros1-support``), with a clock of one's choosing (receive-time log
times, jittered or quantised stamps). Used by ``tests/test_fieldlog.py`` and the decoding
benchmark."""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from railsim.recording import read_log
from railsim.topics import BODY_STATES, STATES, TORQUE, WHEELSETS, YAW_RATE

TIME = """================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""
HEADER = (
    """================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
"""
    + TIME
)
VECTOR3 = """================================================================================
MSG: geometry_msgs/Vector3
float64 x
float64 y
float64 z
"""
IMU = (
    """std_msgs/Header header
geometry_msgs/Quaternion orientation
float64[9] orientation_covariance # Row major about x, y, z axes
geometry_msgs/Vector3 angular_velocity
float64[9] angular_velocity_covariance
geometry_msgs/Vector3 linear_acceleration
float64[9] linear_acceleration_covariance
"""
    + HEADER
    + """================================================================================
MSG: geometry_msgs/Quaternion
float64 x 0
float64 y 0
float64 z 0
float64 w 1
"""
    + VECTOR3
)
WRENCH = (
    """std_msgs/Header header
geometry_msgs/Wrench wrench
"""
    + HEADER
    + """================================================================================
MSG: geometry_msgs/Wrench
geometry_msgs/Vector3 force
geometry_msgs/Vector3 torque
"""
    + VECTOR3
)
STATES_MSG = (
    """std_msgs/Header header
float64 lateral_velocity
float64 lateral_displacement
float64 yaw_rate
float64 yaw_angle
"""
    + HEADER
)
#: The state signals of a wheelset (and the body's, with yaw rate) in the field messages.
WHEELSET_STATES = ("lateral_velocity", "lateral_displacement", "yaw_angle")
BODY_STATE_NAMES = ("lateral_velocity", "lateral_displacement", "yaw_rate", "yaw_angle")


@dataclass(frozen=True)
class Run:
    """The signals of a simulated log, per stream: ``t_ns`` and the values."""

    t_ns: np.ndarray
    wheelsets: tuple[str, ...]
    yaw_rate: dict[str, np.ndarray]
    torque: dict[str, np.ndarray]
    states: dict[str, dict[str, np.ndarray]]  # wheelset or "body" -> name -> values


def run_of(path: Path) -> Run:
    """The signals of a simulated (native) log."""
    data = read_log(path)
    wheelsets = tuple(ws for ws in WHEELSETS if YAW_RATE.topic(ws) in data)
    t = data[YAW_RATE.topic("front")].t_ns
    states = {}
    for ws in wheelsets:
        cols = data[STATES.topic(ws)].columns
        states[ws] = dict(zip(WHEELSET_STATES, (cols[f] for f in STATES.fields), strict=True))
    if BODY_STATES.topic("body") in data:
        cols = data[BODY_STATES.topic("body")].columns
        states["body"] = dict(
            zip(BODY_STATE_NAMES, (cols[f] for f in BODY_STATES.fields), strict=True)
        )
    for topic in (YAW_RATE, TORQUE, STATES):
        for ws in wheelsets:
            assert np.array_equal(data[topic.topic(ws)].t_ns, t)  # one clock for all
    return Run(
        t_ns=t,
        wheelsets=wheelsets,
        yaw_rate={ws: data[YAW_RATE.topic(ws)].columns[YAW_RATE.fields[0]] for ws in wheelsets},
        torque={ws: data[TORQUE.topic(ws)].columns[TORQUE.fields[0]] for ws in wheelsets},
        states=states,
    )


def mapping(run: Run) -> list[str]:
    """The ``--map`` entries of the field logs this module writes."""
    out = []
    for ws in run.wheelsets:
        key = "" if ws == "front" else f"{ws}."
        out += [f"{key}yaw_rate=/{ws}/imu.angular_velocity.z", f"{key}torque=/{ws}/wrench"]
        out[-1] += ".wrench.torque.z"
        out += [f"{key}{name}=/{ws}/lateral.{name}" for name in WHEELSET_STATES]
    if "body" in run.states:
        out += [f"body.{name}=/body/lateral.{name}" for name in BODY_STATE_NAMES]
    return out


Clock = Callable[[np.ndarray], np.ndarray]


def _same(t: np.ndarray) -> np.ndarray:
    return t


def _messages(run: Run) -> list[tuple[str, str, int, dict]]:
    """(topic, kind, sample index, values) of every message, kind imu / wrench / states."""
    out = []
    for k in range(run.t_ns.size):
        for ws in run.wheelsets:
            out.append((f"/{ws}/imu", "imu", k, {"z": run.yaw_rate[ws][k]}))
            out.append((f"/{ws}/wrench", "wrench", k, {"z": run.torque[ws][k]}))
            states = {n: v[k] for n, v in run.states[ws].items()}
            out.append((f"/{ws}/lateral", "states", k, states))
        if "body" in run.states:
            body = {n: v[k] for n, v in run.states["body"].items()}
            out.append(("/body/lateral", "states", k, body))
    return out


def _times(run: Run, log_time: Clock, stamp: Clock) -> tuple[dict, dict]:
    """Per topic, the log times and the stamps of its messages."""
    topics = [f"/{ws}/{kind}" for ws in run.wheelsets for kind in ("imu", "wrench", "lateral")]
    topics += ["/body/lateral"] if "body" in run.states else []
    logs = {topic: np.asarray(log_time(run.t_ns), dtype=np.int64) for topic in topics}
    stamps = {topic: np.asarray(stamp(run.t_ns), dtype=np.int64) for topic in topics}
    return logs, stamps


def _in_log_order(run: Run, logs: dict) -> list:
    messages = _messages(run)
    return sorted(messages, key=lambda m: int(logs[m[0]][m[2]]))


def write_ros2(path: Path, run: Run, *, log_time: Clock = _same, stamp: Clock = _same) -> None:
    """sensor_msgs/msg/Imu, geometry_msgs/msg/WrenchStamped and a states message (header and
    float64 fields), by mcap-ros2-support's writer."""
    from mcap_ros2.writer import Writer

    logs, stamps = _times(run, log_time, stamp)
    with open(path, "wb") as f:
        writer = Writer(f)
        schemas = {
            "imu": writer.register_msgdef("sensor_msgs/msg/Imu", IMU),
            "wrench": writer.register_msgdef("geometry_msgs/msg/WrenchStamped", WRENCH),
            "states": writer.register_msgdef("railsim_field/msg/States", STATES_MSG),
        }
        sequence: dict[str, int] = {}
        for topic, kind, k, values in _in_log_order(run, logs):
            t = int(stamps[topic][k])
            header = {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}, "frame_id": "base_link"}
            if kind == "imu":
                body = {
                    "header": header,
                    "angular_velocity": {"x": 0.0, "y": 0.0, "z": values["z"]},
                }
            elif kind == "wrench":
                body = {"header": header, "wrench": {"torque": {"z": values["z"]}}}
            else:
                body = {"header": header, **values}
            s = sequence.get(topic, 0)
            writer.write_message(
                topic, schemas[kind], body, log_time=int(logs[topic][k]), publish_time=t, sequence=s
            )
            sequence[topic] = s + 1
        writer.finish()


def protobuf_classes() -> dict:
    """Message classes built from a FileDescriptorProto: Imu, Wrench and States, each with a
    ``google.protobuf.Timestamp timestamp``."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory, timestamp_pb2

    F = descriptor_pb2.FieldDescriptorProto
    file = descriptor_pb2.FileDescriptorProto(
        name="railsim_field.proto",
        package="railsim_field",
        syntax="proto3",
        dependency=["google/protobuf/timestamp.proto"],
    )

    def message(name: str, fields: list[tuple[str, int, str | None]]) -> None:
        m = file.message_type.add(name=name)
        for number, (field, kind, type_name) in enumerate(fields, start=1):
            f = m.field.add(name=field, number=number, label=F.LABEL_OPTIONAL, type=kind)
            if type_name:
                f.type_name = type_name

    stamp = ("timestamp", F.TYPE_MESSAGE, ".google.protobuf.Timestamp")
    message("Vector3", [(axis, F.TYPE_DOUBLE, None) for axis in "xyz"])
    message("Imu", [stamp, ("angular_velocity", F.TYPE_MESSAGE, ".railsim_field.Vector3")])
    message("Wrench", [stamp, ("torque", F.TYPE_MESSAGE, ".railsim_field.Vector3")])
    message("States", [stamp, *((n, F.TYPE_DOUBLE, None) for n in BODY_STATE_NAMES)])
    pool = descriptor_pool.DescriptorPool()
    pool.AddSerializedFile(timestamp_pb2.DESCRIPTOR.serialized_pb)
    pool.Add(file)
    classes = message_factory.GetMessageClassesForFiles(["railsim_field.proto"], pool)
    return {name.split(".")[-1]: cls for name, cls in classes.items()}


def protobuf_mapping(run: Run) -> list[str]:
    """The ``--map`` entries of :func:`write_protobuf`'s log."""
    return [m.replace(".wrench.torque.z", ".torque.z") for m in mapping(run)]


def write_protobuf(path: Path, run: Run, *, log_time: Clock = _same, stamp: Clock = _same) -> None:
    """The same messages in protobuf, by mcap-protobuf-support's writer."""
    from mcap_protobuf.writer import Writer

    classes = protobuf_classes()
    logs, stamps = _times(run, log_time, stamp)
    with open(path, "wb") as f:
        writer = Writer(f)
        sequence: dict[str, int] = {}
        for topic, kind, k, values in _in_log_order(run, logs):
            t = int(stamps[topic][k])
            if kind == "imu":
                msg = classes["Imu"]()
                msg.angular_velocity.z = values["z"]
            elif kind == "wrench":
                msg = classes["Wrench"]()
                msg.torque.z = values["z"]
            else:
                msg = classes["States"](**{n: float(v) for n, v in values.items()})
            msg.timestamp.seconds, msg.timestamp.nanos = t // 10**9, t % 10**9
            s = sequence.get(topic, 0)
            writer.write_message(
                topic, msg, log_time=int(logs[topic][k]), publish_time=t, sequence=s
            )
            sequence[topic] = s + 1
        writer.finish()


def write_json(path: Path, run: Run, *, log_time: Clock = _same, stamp: Clock = _same) -> None:
    """The same messages as JSON objects (with ``header.stamp``), by mcap's writer."""
    from mcap.writer import Writer

    logs, stamps = _times(run, log_time, stamp)
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start()
        schema = writer.register_schema(
            "railsim_field.Message", "jsonschema", b'{"type": "object"}'
        )
        channels: dict[str, int] = {}
        sequence: dict[str, int] = {}
        for topic, kind, k, values in _in_log_order(run, logs):
            if topic not in channels:
                channels[topic] = writer.register_channel(topic, "json", schema)
            t = int(stamps[topic][k])
            header = {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}}
            if kind == "imu":
                body = {"header": header, "angular_velocity": {"z": float(values["z"])}}
            elif kind == "wrench":
                body = {"header": header, "wrench": {"torque": {"z": float(values["z"])}}}
            else:
                body = {"header": header, **{n: float(v) for n, v in values.items()}}
            s = sequence.get(topic, 0)
            writer.add_message(
                channels[topic],
                log_time=int(logs[topic][k]),
                publish_time=t,
                data=json.dumps(body).encode(),
                sequence=s,
            )
            sequence[topic] = s + 1
        writer.finish()


ROS1_HEADER = """================================================================================
MSG: std_msgs/Header
uint32 seq
time stamp
string frame_id
"""
ROS1_IMU = (
    """Header header
geometry_msgs/Quaternion orientation
float64[9] orientation_covariance
geometry_msgs/Vector3 angular_velocity
float64[9] angular_velocity_covariance
geometry_msgs/Vector3 linear_acceleration
float64[9] linear_acceleration_covariance
"""
    + ROS1_HEADER
    + """================================================================================
MSG: geometry_msgs/Quaternion
float64 x
float64 y
float64 z
float64 w
"""
    + VECTOR3
)
ROS1_WRENCH = (
    "Header header\ngeometry_msgs/Wrench wrench\n"
    + ROS1_HEADER
    + """================================================================================
MSG: geometry_msgs/Wrench
geometry_msgs/Vector3 force
geometry_msgs/Vector3 torque
"""
    + VECTOR3
)
ROS1_STATES = "Header header\n" + "".join(f"float64 {n}\n" for n in BODY_STATE_NAMES) + ROS1_HEADER


def write_ros1(path: Path, run: Run, *, log_time: Clock = _same, stamp: Clock = _same) -> None:
    """The same messages in ROS 1 (``sensor_msgs/Imu``, ``geometry_msgs/WrenchStamped``, a
    states message), by mcap-ros1-support's writer."""
    from mcap_ros1.decoder import dynamic
    from mcap_ros1.writer import Writer

    kinds = {
        "imu": dynamic.generate_dynamic("sensor_msgs/Imu", ROS1_IMU)["sensor_msgs/Imu"],
        "wrench": dynamic.generate_dynamic("geometry_msgs/WrenchStamped", ROS1_WRENCH)[
            "geometry_msgs/WrenchStamped"
        ],
        "states": dynamic.generate_dynamic("railsim_field/States", ROS1_STATES)[
            "railsim_field/States"
        ],
    }
    logs, stamps = _times(run, log_time, stamp)
    with open(path, "wb") as f:
        writer = Writer(f)
        sequence: dict[str, int] = {}
        for topic, kind, k, values in _in_log_order(run, logs):
            msg = kinds[kind]()
            t = int(stamps[topic][k])
            msg.header.stamp.secs, msg.header.stamp.nsecs = t // 10**9, t % 10**9
            if kind == "imu":
                msg.angular_velocity.z = float(values["z"])
            elif kind == "wrench":
                msg.wrench.torque.z = float(values["z"])
            else:
                for name, value in values.items():
                    setattr(msg, name, float(value))
            s = sequence.get(topic, 0)
            writer.write_message(
                topic, msg, log_time=int(logs[topic][k]), publish_time=t, sequence=s
            )
            sequence[topic] = s + 1
        writer.finish()
