"""The topic catalogue: every topic, field and unit of railsim's logs, in one place.

The simulator writes these topics, the controllers publish theirs, the replay reads them by
signal key and the exporters and sinks name their columns after the fields; all of them import
the names from here, and ``tests/test_topics.py`` checks ``docs/log-format.md`` against this
module. A topic is ``/<group>/<name>``: the group is a wheelset (``front``, ``rear``), the
vehicle ``body`` or the ``controller``; a field name carries its SI unit as a suffix
(:func:`unit_of`) and is unique within its group.

Replay signal keys
------------------
The replay reads each wheelset's signals by key (``front.yaw_rate``, ``rear.torque``,
``body.yaw_angle``): :data:`WHEELSET_SIGNALS` and :data:`BODY_SIGNALS` say which topic and field
of the project's own logs a key comes from by default; ``--map KEY=TOPIC.FIELD`` points it
elsewhere (``replay.reader``).
"""

from __future__ import annotations

from dataclasses import dataclass

#: The wheelsets, front first (Model 1 has only the front one).
WHEELSETS = ("front", "rear")
#: The group of the vehicle body's topics (Model 2).
BODY = "body"
#: The group of the controller's topics.
CONTROLLER = "controller"
#: The events channel (JSON, one object per event; not a sample topic).
EVENTS_TOPIC = "/events"

#: Unit of a field from its name suffix, longest suffix first.
UNIT_SUFFIXES = (
    ("_rad_s2", "rad/s^2"),
    ("_rad_s", "rad/s"),
    ("_m_s2", "m/s^2"),
    ("_m_s", "m/s"),
    ("_N_m", "N*m"),
    ("_1_m", "1/m"),
    ("_kg_m2", "kg*m^2"),
    ("_rad", "rad"),
    ("_kg", "kg"),
    ("_Hz", "Hz"),
    ("_ns", "ns"),
    ("_N", "N"),
    ("_m", "m"),
    ("_s", "s"),
)


def unit_of(field: str) -> str:
    """The SI unit a field name's suffix declares (``"yaw_rate_rad_s"`` -> ``"rad/s"``).

    Returns ``"1"`` for names without a unit suffix (dimensionless, e.g. ``conicity``, or of
    mixed unit, e.g. the gain entries ``k_0_0``).
    """
    for suffix, unit in UNIT_SUFFIXES:
        if field.endswith(suffix):
            return unit
    return "1"


def group_of(topic: str) -> str:
    """The topic's first path element, its wheelset or group: ``"/front/states"`` -> ``"front"``."""
    return topic.split("/", 2)[1]


@dataclass(frozen=True)
class TopicSpec:
    """One topic of the project's logs.

    Attributes
    ----------
    name : the topic's last path element (``"states"``); the topic is ``/<group>/<name>``.
    fields : the value fields, in payload order, with unit suffixes.
    """

    name: str
    fields: tuple[str, ...]

    def topic(self, group: str) -> str:
        """``/<group>/<name>``."""
        return f"/{group}/{self.name}"


#: The body states and the wheelset states of the stabilisable state z, in the order of z.
STATE_FIELDS = ("lateral_velocity_m_s", "lateral_displacement_m", "yaw_rate_rad_s", "yaw_angle_rad")
#: The noise-free plant states, named after :data:`STATE_FIELDS`.
TRUE_STATE_FIELDS = tuple(f"true_{f}" for f in STATE_FIELDS)
#: The fields of an estimate, ``valid`` last (1 when the estimator says its numbers are usable).
ESTIMATE_FIELDS = ("f11_hat_N", "f22_hat_N", "f_wheel_hat_N", "conicity_hat", "valid")
#: The true contact parameters.
TRUTH_FIELDS = ("f11_N", "f22_N", "conicity")

# Topics of each wheelset (``/<wheelset>/<name>``): the measured yaw rate; the measured states
# (displacement relative to the track, y − y_t); the applied torque; the commanded torque (runs
# with faults: before the actuator held a non-finite command or saturated it); the track input
# y_t and its rate; the true contact parameters; the noise-free plant states; the curve (curved
# track only); the estimate of a self-tuning controller's estimator.
YAW_RATE = TopicSpec("yaw_rate", ("yaw_rate_rad_s",))
STATES = TopicSpec("states", ("lateral_velocity_m_s", "lateral_displacement_m", "yaw_angle_rad"))
TORQUE = TopicSpec("torque", ("torque_N_m",))
TORQUE_COMMAND = TopicSpec("torque_command", ("commanded_torque_N_m",))
TRACK = TopicSpec("track", ("track_irregularity_m", "track_velocity_m_s"))
TRUTH = TopicSpec("truth", TRUTH_FIELDS)
TRUE_STATES = TopicSpec("true_states", TRUE_STATE_FIELDS)
CURVE = TopicSpec("curve", ("curvature_1_m", "cant_rad"))
ESTIMATE = TopicSpec("estimate", ESTIMATE_FIELDS)
#: The wheelset topics the simulator writes, in the order it declares them.
WHEELSET_TOPICS = (YAW_RATE, STATES, TORQUE, TORQUE_COMMAND, TRACK, TRUTH, TRUE_STATES, CURVE)
#: The probing torque added to a wheelset's command before the actuator (runs with a probe,
#: :mod:`railsim.probe`; ``docs/log-format.md`` lists it apart, under "Probing torque").
PROBE = TopicSpec("probe", ("probe_torque_N_m",))

# Topics of the vehicle body (Model 2, ``/body/<name>``): measured and noise-free states.
BODY_STATES = TopicSpec("states", STATE_FIELDS)
BODY_TRUE_STATES = TopicSpec("true_states", TRUE_STATE_FIELDS)
BODY_TOPICS = (BODY_STATES, BODY_TRUE_STATES)

#: The controller's gain, ``/controller/gain``: its fields are :func:`gain_fields`.
GAIN_TOPIC = f"/{CONTROLLER}/gain"


def gain_fields(n_inputs: int, n_states: int) -> tuple[str, ...]:
    """``k_<r>_<c>``: entry r, c of the LQR gain K (u = −K z), row by row."""
    return tuple(f"k_{r}_{c}" for r in range(n_inputs) for c in range(n_states))


#: Replay signal key of a wheelset -> (topic spec, field) it is read from by default.
WHEELSET_SIGNALS = {
    "yaw_rate": (YAW_RATE, "yaw_rate_rad_s"),
    "torque": (TORQUE, "torque_N_m"),
    "lateral_displacement": (STATES, "lateral_displacement_m"),
    "lateral_velocity": (STATES, "lateral_velocity_m_s"),
    "yaw_angle": (STATES, "yaw_angle_rad"),
    "f11": (TRUTH, "f11_N"),
    "f22": (TRUTH, "f22_N"),
    "conicity": (TRUTH, "conicity"),
    # the track's geometry at the wheelset (curved track only): an input the EKF takes
    "curvature": (CURVE, "curvature_1_m"),
    "cant": (CURVE, "cant_rad"),
}
#: Replay signal key of the body -> (topic spec, field).
BODY_SIGNALS = {
    "lateral_velocity": (BODY_STATES, "lateral_velocity_m_s"),
    "lateral_displacement": (BODY_STATES, "lateral_displacement_m"),
    "yaw_rate": (BODY_STATES, "yaw_rate_rad_s"),
    "yaw_angle": (BODY_STATES, "yaw_angle_rad"),
}
#: The signals every wheelset stream needs (the front ones at least).
REQUIRED_SIGNALS = ("yaw_rate", "torque")
#: The truth signals of a wheelset, in the order of :data:`TRUTH_FIELDS`.
TRUTH_SIGNALS = ("f11", "f22", "conicity")
#: The state signals of a wheelset or the body, in the order of :data:`STATE_FIELDS`.
STATE_SIGNALS = ("lateral_velocity", "lateral_displacement", "yaw_rate", "yaw_angle")
#: The measured signals a replay shows beside its estimates, as columns named after their fields.
SENSOR_SIGNALS = ("yaw_rate", "lateral_displacement", "lateral_velocity", "yaw_angle", "torque")


def field_of(signal: str) -> str:
    """The field (column) name of a wheelset signal: ``"yaw_rate"`` -> ``"yaw_rate_rad_s"``."""
    return WHEELSET_SIGNALS[signal][1]
