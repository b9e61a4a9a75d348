"""The closed-loop simulation: one loop that takes its parts and holds no physics itself.

Plant update
------------
Between two changes of the true parameters the plant ``ẋ = A x + B_u u + B_w w + B_d d`` is
discretised exactly (zero-order hold) at the internal step h = 1/internal_rate, with the torque
held over each controller sample T = M h and the track velocity w and curve inputs d held over
each internal step. Over one sample this is, exactly,

    x_{k+1} = Φ_h^M x_k + Γ_u u_k + Σ_{j<M} Φ_h^{M−1−j} (B_w,h w_{kM+j} + B_d,h d_{kM+j}),

and the exogenous sum is computed for many samples of a segment at once (:data:`EXO_ROWS`), so
the per-sample loop is a matrix-vector product, the sensor read-out and the controller call.

The run goes block by block (``block_s``): the inputs of a block are formed, its samples run
and handed to the sink, and, with ``keep="summary"``, only their statistics are kept, so a
recording holds one block of samples at a time. Every number is the one a whole-run
computation gives (``tests/test_streaming_record.py``).

Everything random comes from one :class:`numpy.random.Generator` seeded with the run's seed:
the track irregularity first, then the sensor noise, so the same settings give the same run.
The spikes of a fault come from a stream of their own (:func:`railsim.faults.fault_rng`).

Sensing and actuation
---------------------
At sample k the controller sees ``z_k = x_k[stab] + n_k`` with the faults of
:mod:`railsim.faults` applied (dropout, spikes and bias are folded into ``n``; a stuck
channel repeats its previous value), and returns its command; a run with a probe
(:mod:`railsim.probe`) adds the probing torque ``p_k`` to it, and the sum is the command
``u_cmd,k`` the actuator gets. The actuator holds the applied torque over the sample: a
non-finite command (``u = −K z`` of a NaN reading) is not applied and the previous applied
torque is held instead; then a torque saturation clips it to ``±limit``. The controller is
given the applied torque of the previous sample, and a controller with an
``applied(t_s, u)`` method is told the applied torque of this sample right after the
actuator. Both loops, the compiled one and the Python one, do exactly this, including the
controllers' prediction of a missing reading (:mod:`railsim.controllers`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

import numpy as np
import scipy.linalg
from threadpoolctl import threadpool_limits

from railsim import faults, scenarios, track
from railsim.controllers import (
    AppliedTorqueObserver,
    BlockGainController,
    Channel,
    Controller,
    Event,
    FixedGainController,
    PredictingController,
    control_law,
    fill_missing,
)
from railsim.jit import as_python, kernel
from railsim.models import (
    BODY_OFFSET,
    WHEELSET_OFFSET,
    LinearModel,
    build_model,
)
from railsim.params import ContactParams, RunSettings, memory_problem
from railsim.probe import probe_signal
from railsim.topics import (
    BODY,
    BODY_STATES,
    BODY_TRUE_STATES,
    CURVE,
    PROBE,
    STATES,
    TORQUE,
    TORQUE_COMMAND,
    TRACK,
    TRUE_STATES,
    TRUTH,
    YAW_RATE,
)

if TYPE_CHECKING:
    import polars


PYTHON_LOOP_MAX_SAMPLES = 3000
"""The longest run (in samples) whose fixed-gain loop :func:`simulate` runs as Python when
the compiled loop is not loaded yet: as Python it costs about as much as numba's start-up."""


class Sink(Protocol):
    """Where a run's samples go (the MCAP recorder satisfies it)."""

    def add_topic(self, topic: str, fields: tuple[str, ...] | list[str]) -> None: ...

    def write(self, topic: str, t_ns: np.ndarray, columns: dict[str, np.ndarray]) -> None: ...

    def write_event(self, t_ns: int, kind: str, **fields: object) -> None: ...


#: What :func:`simulate` keeps of a run: ``"all"`` its samples (:class:`RunResult` arrays),
#: ``"summary"`` only per-field statistics, events and counts (a recording's memory stays flat).
KEEP = ("all", "summary")


class NotKeptError(LookupError):
    """A run's samples were asked for, but the run kept only its summary."""


@dataclass
class Samples:
    """Consecutive samples of a run (K of them), as the loop fills them.

    Attributes
    ----------
    x : (K, n) true state at each sample.
    z : (K, n_s) measured stabilisable state (what the controller saw).
    u : (K, n_u) torque applied over [t_k, t_k + T).
    u_command : (K, n_u) torque commanded: the controller's, plus the probe.
    truth : (K, n_ws, 3) true f11_N, f22_N, conicity of each wheelset.
    track_velocity : (K, n_ws) mean track lateral velocity over the sample (m/s).
    curve : (K, n_ws, 2) curvature (1/m) and cant (rad) at each wheelset.
    probe : (K, n_u) probing torque added to the controller's command (zero without a probe).
    records : controller channels, topic -> (K, n_fields).
    """

    x: np.ndarray
    z: np.ndarray
    u: np.ndarray
    u_command: np.ndarray
    truth: np.ndarray
    track_velocity: np.ndarray
    curve: np.ndarray
    probe: np.ndarray
    records: dict[str, np.ndarray] = field(default_factory=dict)

    @classmethod
    def empty(
        cls, k: int, n: int, n_s: int, n_u: int, n_ws: int, channels: tuple[Channel, ...]
    ) -> Samples:
        return cls(
            x=np.empty((k, n)),
            z=np.empty((k, n_s)),
            u=np.empty((k, n_u)),
            u_command=np.empty((k, n_u)),
            truth=np.empty((k, n_ws, 3)),
            track_velocity=np.empty((k, n_ws)),
            curve=np.empty((k, n_ws, 2)),
            probe=np.empty((k, n_u)),
            records={ch.topic: np.empty((k, len(ch.fields))) for ch in channels},
        )

    def arrays(self) -> list[np.ndarray]:
        """Every array, the records last in topic order (the order :meth:`like` takes)."""
        fixed = [self.x, self.z, self.u, self.u_command, self.truth, self.track_velocity]
        return [*fixed, self.curve, self.probe, *self.records.values()]

    def like(self, arrays: list[np.ndarray]) -> Samples:
        """Samples of the same layout holding ``arrays`` (in the order of :meth:`arrays`)."""
        return Samples(*arrays[:8], records=dict(zip(self.records, arrays[8:], strict=True)))

    def __getitem__(self, rows: slice) -> Samples:
        return self.like([a[rows] for a in self.arrays()])


@dataclass(frozen=True)
class FieldStats:
    """One field of a topic over a run: its values that are not NaN (a missing reading).

    ``count`` values; ``min``, ``max``, ``mean`` and ``rms`` NaN if there are none.
    """

    count: int
    min: float
    max: float
    mean: float
    rms: float


NOT_KEPT = (
    "this run kept only its summary (simulate(..., keep='summary'), what `railsim simulate` "
    "and record_run(..., keep='summary') do): its samples are in the log it wrote "
    "(railsim.recording.read_log); simulate with keep='all' to have them in memory"
)


class _Kept:
    """An array of a run's samples; :class:`NotKeptError` on a run that kept only its summary
    (the field's default)."""

    def __set_name__(self, owner: type, name: str) -> None:
        self.private = "_" + name

    def __get__(self, obj: object, objtype: type | None = None) -> np.ndarray | None:
        if obj is None:
            return None  # the dataclass default: not kept
        value = getattr(obj, self.private)
        if value is None:
            raise NotKeptError(NOT_KEPT)
        return value

    def __set__(self, obj: object, value: object) -> None:
        setattr(obj, self.private, value)


@dataclass(repr=False)
class RunResult:
    """A run: its summary always, its samples at fs if it kept them (``keep="all"``).

    Attributes
    ----------
    settings : the run.
    x : (N, n) true state at each sample.
    z : (N, n_s) measured stabilisable state (what the controller saw).
    u : (N, n_u) torque applied over [t_k, t_k + T).
    truth : (N, n_ws, 3) true f11_N, f22_N, conicity of each wheelset.
    track_velocity : (N, n_ws) mean track lateral velocity over the sample (m/s).
    curve : (N, n_ws, 2) curvature (1/m) and cant (rad) at each wheelset.
    u_command : (N, n_u) torque commanded: the controller's plus the probe, if any (differs
        from ``u`` only under a torque saturation, or where the command was not finite and the
        last torque was held).
    probe : (N, n_u) probing torque added to the controller's command (``settings.probe``,
        :mod:`railsim.probe`; zero without a probe).
    records : controller channels, topic -> (N, n_fields).
    events : controller events, then the fault and actuator events, block by block.
    fault_samples : (n_faults,) samples each fault of ``settings.faults`` changed: dropped,
        spiked, held or biased readings, clipped torques.
    held_commands : (n_u,) samples at which a non-finite command was not applied.
    channels : the controller's channels (the topics and fields of ``records``).
    stats : topic -> field -> :class:`FieldStats` of every topic of :func:`sample_topics`.

    A run that kept only its summary (``keep="summary"``) has no arrays: ``x`` to ``records``
    raise :class:`NotKeptError`. ``t_s`` and ``t_ns`` (sample times, ``round(k·1e9/fs)`` ns)
    are there either way.
    """

    settings: RunSettings
    x: np.ndarray = _Kept()
    z: np.ndarray = _Kept()
    u: np.ndarray = _Kept()
    truth: np.ndarray = _Kept()
    track_velocity: np.ndarray = _Kept()
    curve: np.ndarray = _Kept()
    u_command: np.ndarray = _Kept()
    probe: np.ndarray = _Kept()
    records: dict[str, np.ndarray] = _Kept()
    events: list[Event] = field(default_factory=list)
    fault_samples: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    held_commands: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    channels: tuple[Channel, ...] = ()
    stats: dict[str, dict[str, FieldStats]] = field(default_factory=dict)

    def __repr__(self) -> str:
        s = self.settings
        kept = "samples kept" if self.has_samples else "summary only"
        return (
            f"RunResult(model {s.model}, variation {s.variation}, {s.track} track, "
            f"{s.n_samples} samples, {kept})"
        )

    @property
    def has_samples(self) -> bool:
        """Whether the run kept its samples (``keep="all"``)."""
        return self._x is not None

    @property
    def samples(self) -> Samples:
        """The arrays as :class:`Samples`; :class:`NotKeptError` for a summary-only run."""
        return Samples(
            self.x, self.z, self.u, self.u_command, self.truth, self.track_velocity,
            self.curve, self.probe, self.records,
        )  # fmt: skip

    @property
    def t_s(self) -> np.ndarray:
        return np.arange(self.settings.n_samples) * self.settings.sample_period_s

    @property
    def t_ns(self) -> np.ndarray:
        return sample_times_ns(self.settings)

    def wheelset_index(self, wheelset: str) -> int:
        return self.settings.wheelsets.index(wheelset)

    def state(self, wheelset: str) -> np.ndarray:
        """(N, 4) true [ẏ, y − y_t, ψ̇, ψ] of a wheelset (or ``"body"``)."""
        o = BODY_OFFSET if wheelset == "body" else WHEELSET_OFFSET[wheelset]
        return self.x[:, o : o + 4]

    def measured(self, wheelset: str) -> np.ndarray:
        """(N, 4) measured [ẏ, y − y_t, ψ̇, ψ] of a wheelset (or ``"body"``)."""
        o = BODY_OFFSET if wheelset == "body" else WHEELSET_OFFSET[wheelset]
        return self.z[:, o : o + 4]

    def track_displacement(self, wheelset: str) -> np.ndarray:
        n = self.x.shape[1]
        return self.x[:, n - len(self.settings.wheelsets) + self.wheelset_index(wheelset)]

    def to_polars(self) -> polars.DataFrame:
        """The run as the table ``railsim export`` makes of its recording.

        Returns
        -------
        polars.DataFrame
            What :func:`railsim.recording.export_table` returns for the log of this run
            (:func:`railsim.run.record_run` with the same settings and controller): columns
            ``t_s``, ``t_ns``, ``group``, then one float64 column per field of
            ``docs/log-format.md``, a row per (group, sample), sorted by group then time. The
            same columns and the same numbers, built by the same code
            (:func:`topic_columns`, :func:`railsim.recording.export.tidy_table`), without a
            file. Events are not in the table (:attr:`events`).

        Raises
        ------
        NotKeptError
            For a run that kept only its summary.
        """
        from railsim.recording.export import tidy_table
        from railsim.recording.reader import TopicData

        t_ns = self.t_ns
        data = [
            TopicData(topic, t_ns, columns)
            for topic, columns in topic_columns(self.settings, self.channels, self.samples)
        ]
        return tidy_table(data, start_ns=int(t_ns[0]) if len(t_ns) else 0)


def sample_topics(
    settings: RunSettings, channels: tuple[Channel, ...] = ()
) -> list[tuple[str, tuple[str, ...]]]:
    """Every sample topic of a run and its fields, in the order the recorder declares them.

    Per wheelset: yaw rate, states, torque, the commanded torque (runs with faults), the
    probing torque (runs with a probe), track, truth, true states, the curve (curved track);
    then the body's (Model 2); then the controller's ``channels``. ``docs/log-format.md``
    lists them.
    """
    out = []
    for ws in settings.wheelsets:
        specs = [YAW_RATE, STATES, TORQUE]
        if settings.faults:
            specs.append(TORQUE_COMMAND)
        if settings.probe is not None:
            specs.append(PROBE)
        specs += [TRACK, TRUTH, TRUE_STATES]
        if settings.track == "curved":
            specs.append(CURVE)
        out += [(spec.topic(ws), spec.fields) for spec in specs]
    if settings.model == 2:
        out += [(spec.topic(BODY), spec.fields) for spec in (BODY_STATES, BODY_TRUE_STATES)]
    out += [(ch.topic, tuple(ch.fields)) for ch in channels]
    return out


def topic_columns(
    settings: RunSettings, channels: tuple[Channel, ...], samples: Samples
) -> Iterator[tuple[str, dict[str, np.ndarray]]]:
    """Every topic of :func:`sample_topics` of ``samples``, field by field: what the recorder
    writes of a block and what :meth:`RunResult.to_polars` tabulates."""
    for topic, fields in sample_topics(settings, channels):
        if topic in samples.records:
            values = list(samples.records[topic].T)
        else:
            values = _plant_columns(settings, samples, topic)
        yield topic, dict(zip(fields, values, strict=True))


def _plant_columns(settings: RunSettings, samples: Samples, topic: str) -> list[np.ndarray]:
    """The plant's values of a wheelset or body topic, in the order of its fields."""
    _, group, name = topic.split("/")
    X, Z = samples.x, samples.z
    if group == BODY:
        values = Z if name == BODY_STATES.name else X
        return [values[:, BODY_OFFSET + j] for j in range(len(BODY_STATES.fields))]
    i, o = settings.wheelsets.index(group), WHEELSET_OFFSET[group]
    match name:
        case YAW_RATE.name:
            return [Z[:, o + 2]]
        case STATES.name:
            return [Z[:, o], Z[:, o + 1], Z[:, o + 3]]
        case TORQUE.name:
            return [samples.u[:, i]]
        case TORQUE_COMMAND.name:
            return [samples.u_command[:, i]]
        case PROBE.name:
            return [samples.probe[:, i]]
        case TRACK.name:
            n, n_ws = X.shape[1], len(settings.wheelsets)
            return [X[:, n - n_ws + i], samples.track_velocity[:, i]]
        case TRUTH.name:
            return list(samples.truth[:, i].T)
        case TRUE_STATES.name:
            return [X[:, o + j] for j in range(len(TRUE_STATES.fields))]
        case CURVE.name:
            return list(samples.curve[:, i].T)
    raise ValueError(f"{topic} is not a topic of the simulator")


def contact_schedule(settings: RunSettings) -> tuple[np.ndarray, np.ndarray]:
    """When the plant is re-discretised and the true parameters in force from then on.

    Returns
    -------
    starts : (n_seg,) sample indices at which a new set of true parameters takes effect
        (the first is 0).
    values : (n_seg, n_ws, 3) f11_N, f22_N, conicity per wheelset from each start on.

    Notes
    -----
    The rear wheelset reaches every point of the track 2 l_B / v after the front one, so it
    sees the same profile delayed by that much. Steps (Variation A) take effect at the first
    sample at or after the step time; drift (Variation B) is re-sampled every
    ``parameter_update_s``.
    """
    n, fs = settings.n_samples, settings.sample_rate_hz
    delays = _delays(settings)
    if settings.variation == "A":
        times = [0.0]
        for d in delays:
            times.extend(float(t) + d for t in scenarios.step_times("A", settings.duration_s))
        starts = np.unique(np.ceil(np.asarray(times) * fs - 1e-9).astype(np.int64))
    else:
        every = max(1, round(settings.parameter_update_s * fs))
        starts = np.arange(0, n, every, dtype=np.int64)
    starts = starts[starts < n]
    t = starts / fs
    values = np.empty((len(starts), len(delays), 3))
    for i, d in enumerate(delays):
        f, lam = scenarios.contact_profile(
            settings.variation, np.maximum(t - d, 0.0), settings.duration_s
        )
        values[:, i, 0] = f
        values[:, i, 1] = f
        values[:, i, 2] = lam
    return starts, values


def _delays(settings: RunSettings) -> tuple[float, ...]:
    return (0.0,) if settings.model == 1 else (0.0, settings.vehicle.rear_delay_s)


@dataclass(frozen=True)
class Segment:
    """The exact sampled plant between two parameter changes."""

    Phi: np.ndarray  # Φ_h^M
    Gamma_u: np.ndarray  # torque held over T
    Phi_h: np.ndarray
    B_exo_h: np.ndarray  # [B_w,h, B_d,h] held over h


def discretise(plant: LinearModel, h: float, oversample: int) -> Segment:
    """Exact ZOH discretisation at the internal step h and over one sample M h."""
    n = plant.n_states
    B = plant.B
    M = np.zeros((n + B.shape[1], n + B.shape[1]))
    M[:n, :n] = plant.A
    M[:n, n:] = B
    E = scipy.linalg.expm(M * h)
    Phi_h, B_h = E[:n, :n], E[:n, n:]
    n_u = plant.B_u.shape[1]
    # torque held over M internal steps: Γ_u = Σ_j Φ_h^j B_u,h
    Phi = np.eye(n)
    Gamma_u = np.zeros((n, n_u))
    for _ in range(oversample):
        Gamma_u = Phi_h @ Gamma_u + B_h[:, :n_u]
        Phi = Phi_h @ Phi
    return Segment(Phi=Phi, Gamma_u=Gamma_u, Phi_h=Phi_h, B_exo_h=B_h[:, n_u:])


def exogenous_response(seg: Segment, exo: np.ndarray, oversample: int) -> np.ndarray:
    """Σ_j Φ_h^{M−1−j} B_exo,h e_{kM+j} for every sample of a segment.

    Parameters
    ----------
    exo : (K·M, n_exo) exogenous inputs held over each internal step.

    Returns
    -------
    (K, n) contribution to x_{k+1}.
    """
    K = exo.shape[0] // oversample
    n_exo = seg.B_exo_h.shape[1]
    return exo.reshape(K, oversample * n_exo) @ lifted_exogenous(seg, oversample)


def lifted_exogenous(seg: Segment, oversample: int) -> np.ndarray:
    """(M·n_exo, n): the stacked ``G_j = Φ_h^{M−1−j} B_exo,h``, so that the response of a
    sample is its M internal inputs, one row, times this."""
    n = seg.Phi_h.shape[0]
    G = np.empty((oversample, n, seg.B_exo_h.shape[1]))
    G[-1] = seg.B_exo_h
    for j in range(oversample - 2, -1, -1):
        G[j] = seg.Phi_h @ G[j + 1]
    # Σ_j G_j e_{kM+j} for all k at once: one (K, M·n_exo) × (M·n_exo, n) product
    return G.transpose(0, 2, 1).reshape(oversample * G.shape[2], n)


#: Samples of a segment whose exogenous response is formed at a time, counted from the
#: segment's start. A multiple of 8: BLAS groups the rows of a product so, and a piece of the
#: product then gives the bits of the whole segment's (``tests/test_streaming_record.py``).
EXO_ROWS = 1024


class _TrackInputs:
    """The exogenous inputs of any stretch of samples, from the track displacement at each
    wheelset on the internal grid (:func:`railsim.track.displacement`): the held track
    velocity and, for Model 2, the curve, as the whole run's would give them."""

    def __init__(self, settings: RunSettings, displacement_m: np.ndarray) -> None:
        self.settings, self.y = settings, displacement_m
        self.delays = _delays(settings)

    def _curve(self, j0: int, j1: int, step: int = 1) -> list[tuple[np.ndarray, np.ndarray]]:
        """(curvature, cant) per wheelset at the internal steps ``j0, j0 + step, ... < j1``."""
        s = self.settings
        t = np.arange(j0, j1, step) * (1.0 / s.internal_rate_hz)
        if s.track == "curved":
            return [track.curve_profile(s.curve, s.vehicle.speed_m_s, t, d) for d in self.delays]
        return [track.straight_profile(t) for _ in self.delays]

    def exogenous(self, a: int, b: int) -> np.ndarray:
        """((b − a)·M, n_exo) inputs e held over the internal steps of samples a..b−1."""
        M = self.settings.oversample
        w = track.held_velocity(self.y, self.settings.internal_rate_hz, a * M, b * M).T
        if self.settings.model == 1:
            return w
        c = self._curve(a * M, b * M)
        # d = [1/R_F, 1/R_R, θ_cF, θ_cR]
        d = np.column_stack([c[0][0], c[1][0], c[0][1], c[1][1]])
        return np.hstack([w, d])

    def per_sample(self, a: int, b: int) -> tuple[np.ndarray, np.ndarray]:
        """Mean track velocity over each sample a..b−1, (b − a, n_ws), and the curve at each,
        (b − a, n_ws, 2)."""
        M, n_ws = self.settings.oversample, len(self.delays)
        w = track.held_velocity(self.y, self.settings.internal_rate_hz, a * M, b * M)
        velocity = w.reshape(n_ws, b - a, M).mean(axis=2).T
        curve = np.stack([np.column_stack(c) for c in self._curve(a * M, b * M, M)], axis=1)
        return velocity, curve


class _SegmentResponse:
    """The exogenous response (:func:`exogenous_response`) of one segment, samples ``s0 <= k
    < s1``, formed :data:`EXO_ROWS` samples at a time as the loop reaches them."""

    def __init__(self, seg: Segment, inputs: _TrackInputs, s0: int, s1: int) -> None:
        self.inputs, self.s0, self.s1 = inputs, s0, s1
        self.lifted = lifted_exogenous(seg, inputs.settings.oversample)
        self.c0 = self.c1 = s0
        self.values = np.zeros((0, self.lifted.shape[1]))

    def rows(self, k0: int, k1: int) -> np.ndarray:
        """(k1 − k0, n) response of the samples ``k0 <= k < k1``."""
        M, parts = self.inputs.settings.oversample, []
        while k0 < k1:
            if not self.c0 <= k0 < self.c1:
                self.c0 = self.s0 + (k0 - self.s0) // EXO_ROWS * EXO_ROWS
                self.c1 = min(self.c0 + EXO_ROWS, self.s1)
                e = self.inputs.exogenous(self.c0, self.c1)
                self.values = e.reshape(self.c1 - self.c0, M * e.shape[1]) @ self.lifted
            stop = min(k1, self.c1)
            parts.append(self.values[k0 - self.c0 : stop - self.c0])
            k0 = stop
        return parts[0] if len(parts) == 1 else np.concatenate(parts)


def simulate(
    settings: RunSettings,
    controller: Controller,
    sink: Sink | None = None,
    progress: Callable[[int, int], None] | None = None,
    fast: bool = True,
    keep: str = "all",
) -> RunResult:
    """Run one closed loop and return its samples, or only its summary.

    Parameters
    ----------
    settings : the run.
    controller : anything satisfying :class:`~railsim.controllers.Controller`.
    sink : optional, receives the samples block by block while the run goes (see
        ``docs/log-format.md`` for the topics); a run killed midway leaves every block written.
    progress : optional ``progress(done_samples, total_samples)`` callback, called per block.
    fast : run fixed-gain stretches in the compiled loop: the whole run of a controller whose
        :func:`fixed_gain` is not None (oracle, nominal), and, for a
        :class:`~railsim.controllers.BlockGainController` (the self-tuning LQR), the samples
        between two of its re-designs, after which it takes the block's readings and applied
        torques.
        ``False`` keeps the plain Python loop, the reference the compiled one is tested
        against.
    keep : ``"all"`` (every sample in the result) or ``"summary"`` (per-field statistics,
        events and fault counts only: the run holds one block of samples at a time, for a
        recording whose samples are in its ``sink``).

    Raises
    ------
    ValueError
        If ``keep`` is not one of :data:`KEEP`.

    Notes
    -----
    A run of at most :data:`PYTHON_LOOP_MAX_SAMPLES` samples, in a process that has not
    loaded the compiled loop yet, runs the loop's kernels as plain Python
    (:func:`railsim.jit.as_python`): same bits, and no numba start-up, which costs more than
    such a run.

    What a run holds besides its kept samples: the track displacement at each wheelset on the
    internal grid (8 bytes per wheelset and internal step; its whole-run spectral synthesis
    needs about four times that for one wheelset, :func:`railsim.track.displacement`), and,
    for a run with faults, its sensor noise (:func:`railsim.faults.plan` folds them into it).
    Everything else is formed block by block, with the numbers a whole-run computation gives.
    """
    if keep not in KEEP:
        raise ValueError(f"keep must be one of {KEEP}, got {keep!r}")
    s = settings
    too_big = memory_problem(s.model, s.duration_s, s.sample_rate_hz, s.internal_rate_hz, keep)
    if too_big:
        raise ValueError(
            f"a run of {s.duration_s:g} s at {s.sample_rate_hz:g} Hz that keeps its samples "
            f"(keep='all') {too_big}; keep='summary' streams it to a sink instead"
        )
    python = fast and settings.n_samples <= PYTHON_LOOP_MAX_SAMPLES and not _fixed_gain_loop.loaded
    # one BLAS thread: a threaded product splits its rows otherwise, and the last bits of the
    # exogenous response would depend on the thread count (and a block's on where it starts);
    # on these small matrices threads only cost time
    with threadpool_limits(limits=1, user_api="blas"), as_python(python):
        return _simulate(settings, controller, sink, progress, fast, keep)


def _simulate(
    settings: RunSettings,
    controller: Controller,
    sink: Sink | None,
    progress: Callable[[int, int], None] | None,
    fast: bool,
    keep: str,
) -> RunResult:
    rng = np.random.default_rng(settings.seed)
    vehicle, model = settings.vehicle, settings.model
    n_ws = len(settings.wheelsets)
    N, M, T = settings.n_samples, settings.oversample, settings.sample_period_s
    h = 1.0 / settings.internal_rate_hz

    # Track irregularity (drawn first) on the internal grid; the inputs are formed from it
    # block by block.
    y_t = track.displacement(
        settings.track_settings, vehicle.speed_m_s, N * T, settings.internal_rate_hz,
        _delays(settings), rng,
    )  # fmt: skip
    inputs = _TrackInputs(settings, y_t)

    starts, values = contact_schedule(settings)
    ends = np.append(starts[1:], N)

    # Sensor noise (drawn second: block by block, the numbers of one (N, n_s) draw), with the
    # additive sensor faults folded in: a run with faults draws it whole for that.
    plant0 = build_model(model, vehicle, _contacts(values[0]))
    stab = np.asarray(plant0.stabilisable)
    n_s = len(stab)
    sigma = _noise_vector(settings, n_s)
    noise = rng.standard_normal((N, n_s)) * sigma if settings.faults else None
    plan = faults.plan(
        settings.faults,
        noise if noise is not None else np.empty((N, 0)),
        sample_rate_hz=settings.sample_rate_hz,
        seed=settings.seed,
        z_index=_z_index(settings),
        u_index={ws: i for i, ws in enumerate(settings.wheelsets)},
    )

    n = plant0.n_states
    x = np.zeros(n)
    x[n - n_ws :] = y_t[:, 0]  # wheelsets start centred on the track
    n_u = plant0.B_u.shape[1]

    # the probing torque comes from a stream of its own, so it changes no other number
    probe = probe_signal(settings)

    controller.start(settings)
    channels = tuple(controller.channels)
    block = max(1, round(settings.block_s * settings.sample_rate_hz))
    # the samples the loop fills: the whole run's (keep="all"), or one block at a time
    layout = (n, n_s, n_u, n_ws, channels)
    whole = Samples.empty(N, *layout) if keep == "all" else None
    buffer = Samples.empty(min(block, N), *layout) if whole is None else None
    events: list[Event] = []
    summary = _Summary()
    writer = _BlockWriter(settings, channels, sink) if sink is not None else None
    notes = _FaultEvents(settings, plan, n_u)
    u = np.zeros(n_u)
    z_last = np.zeros(n_s)  # the reading of the previous sample (a stuck channel's)
    clipped = np.zeros(len(plan.limits), dtype=np.int64)
    held = np.zeros(n_u, dtype=np.int64)
    z_used = np.zeros(n_s)  # the reading the compiled control law used last
    n_predicted = np.zeros(1, dtype=np.int64)
    notify = controller.applied if isinstance(controller, AppliedTorqueObserver) else None
    block_gain = controller.block_gain if isinstance(controller, BlockGainController) else None
    # the hooks looked up once (an isinstance on a protocol costs tens of µs)
    has_fixed_gain = isinstance(controller, FixedGainController)
    predicts = isinstance(controller, PredictingController)
    i_seg = -1

    for a in range(0, N, block):
        b = min(a + block, N)
        blk = whole[a:b] if whole is not None else buffer[: b - a]
        X, Z, U, U_cmd, records = blk.x, blk.z, blk.u, blk.u_command, blk.records
        blk.track_velocity[:], blk.curve[:] = inputs.per_sample(a, b)
        blk.probe[:] = probe.block(a, b) if probe is not None else 0.0
        if noise is not None:
            block_noise = noise[a:b]
        else:
            block_noise = rng.standard_normal((b - a, n_s)) * sigma
        k = a
        while k < b:
            if i_seg + 1 < len(starts) and starts[i_seg + 1] == k:
                i_seg += 1
                s0, s1 = int(starts[i_seg]), int(ends[i_seg])
                contacts = _contacts(values[i_seg])
                seg = discretise(build_model(model, vehicle, contacts), h, M)
                response = _SegmentResponse(seg, inputs, s0, s1)
                controller.on_parameters(s0 * T, contacts)
                Phi, Gamma_u = seg.Phi, seg.Gamma_u
            k_end = min(b, s1)
            blk.truth[k - a : k_end - a] = values[i_seg]
            gain = controller.fixed_gain() if fast and has_fixed_gain else None
            blockwise = None
            if gain is None and fast and block_gain is not None:
                # a controller whose gain changes only at its re-designs: compiled between them
                blockwise = block_gain()
                if blockwise is not None:
                    gain, n_fixed = blockwise
                    k_end = min(k_end, k + n_fixed)
            exo = response.rows(k, k_end)
            if gain is not None:
                # compiled path: u = −K z until the next parameter change (oracle, nominal)
                # or the next re-design (self-tuning)
                Phi_p, Gamma_p = _predictor_of(controller) if predicts else _NO_PREDICTOR
                x, u = _fixed_gain_loop(
                    x,
                    u,
                    z_last,
                    z_used,
                    Phi_p,
                    Gamma_p,
                    n_predicted,
                    Phi,
                    Gamma_u,
                    gain,
                    stab,
                    block_noise,
                    blk.probe,
                    exo,
                    X,
                    Z,
                    U,
                    U_cmd,
                    plan.holds,
                    plan.saturation,
                    plan.limits,
                    clipped,
                    held,
                    a,
                    k,
                    k_end,
                )
                if blockwise is not None:
                    values_k = controller.observe_block(
                        np.arange(k, k_end) * T, Z[k - a : k_end - a], U[k - a : k_end - a]
                    )
                    for topic, value in zip(records, values_k, strict=True):
                        records[topic][k - a : k_end - a] = value
            else:
                for j in range(k, k_end):
                    zk = x[stab] + block_noise[j - a]
                    _hold(zk, z_last, plan.holds, j)
                    command = np.asarray(controller.step(j * T, zk, u), dtype=float).reshape(n_u)
                    command = command + blk.probe[j - a]
                    u = _actuate(command, u, plan.saturation, plan.limits, clipped, held, j)
                    if notify is not None:
                        notify(j * T, u.copy())
                    X[j - a] = x
                    Z[j - a] = zk
                    U[j - a] = u
                    U_cmd[j - a] = command
                    z_last[:] = zk
                    for topic, value in zip(records, controller.record(), strict=True):
                        records[topic][j - a] = value
                    # exact ZOH update over one sample
                    x = plant_step(Phi, Gamma_u, x, u, exo[j - k])
            k = k_end
        new_events = controller.drain_events() + notes.between(a, b, U_cmd, clipped)
        new_events.sort(key=lambda ev: ev.t_s)
        events.extend(new_events)
        summary.add(blk)
        if writer is not None:
            writer.flush(a, b, blk, new_events)
        if progress is not None:
            progress(b, N)

    if n_predicted[0] and isinstance(controller, PredictingController):
        controller.predicted += int(n_predicted[0])
    fault_samples = plan.changed.copy()
    np.add.at(fault_samples, plan.saturation_fault, clipped)
    arrays = {} if whole is None else vars(whole)
    return RunResult(
        settings=settings,
        **arrays,
        events=events,
        fault_samples=fault_samples,
        held_commands=held,
        channels=channels,
        stats=summary.stats(settings, channels),
    )


def fixed_gain(controller: Controller) -> np.ndarray | None:
    """The constant gain K of a controller whose law is u = −K z until the next parameter change.

    Controllers opt in as a :class:`~railsim.controllers.FixedGainController`; a controller
    with channels to record or with internal dynamics (the self-tuning LQR) returns None and
    runs sample by sample.
    """
    return controller.fixed_gain() if isinstance(controller, FixedGainController) else None


def predictor(controller: Controller) -> tuple[np.ndarray, np.ndarray]:
    """(Φ, Γ) a fixed-gain controller predicts a missing reading with (``predictor()``);
    empty arrays (no prediction) for a controller without one."""
    if not isinstance(controller, PredictingController):
        return _NO_PREDICTOR
    return _predictor_of(controller)


#: What :func:`predictor` gives for a controller that predicts nothing.
_NO_PREDICTOR = (np.zeros((0, 0)), np.zeros((0, 0)))


def _predictor_of(controller: PredictingController) -> tuple[np.ndarray, np.ndarray]:
    Phi, Gamma = controller.predictor()
    return np.ascontiguousarray(Phi, dtype=float), np.ascontiguousarray(Gamma, dtype=float)


@kernel
def _hold(z, z_last, holds, k):  # pragma: no cover
    """A stuck channel repeats its previous reading: ``z[i] = z_last[i]`` on ``a <= k < b``."""
    for h in range(holds.shape[0]):
        if holds[h, 1] <= k < holds[h, 2]:
            z[holds[h, 0]] = z_last[holds[h, 0]]


@kernel
def _actuate(command, u_prev, saturation, limits, clipped, held, k):  # pragma: no cover
    """The applied torque: a non-finite command holds the previous torque, then the clip."""
    u = command.copy()
    for r in range(u.shape[0]):
        if not np.isfinite(u[r]):
            u[r] = u_prev[r]
            held[r] += 1
    for s in range(saturation.shape[0]):
        r = saturation[s, 0]
        if saturation[s, 1] <= k < saturation[s, 2] and abs(u[r]) > limits[s]:
            u[r] = limits[s] if u[r] > 0 else -limits[s]
            clipped[s] += 1
    return u


@kernel
def _fixed_gain_loop(
    x,
    u,
    z_last,
    z_used,
    Phi_p,
    Gamma_p,
    n_predicted,
    Phi,
    Gamma_u,
    K,
    stab,
    noise,
    probe,
    exo,
    X,
    Z,
    U,
    U_cmd,
    holds,
    saturation,
    limits,
    clipped,
    held,
    base,
    k0,
    k1,
):  # pragma: no cover
    """Samples ``k0 <= k < k1``: ``noise``, ``probe``, ``X``, ``Z``, ``U`` and ``U_cmd`` hold
    the samples from ``base`` on, ``exo`` those from ``k0`` on."""
    n_u, n_s = K.shape[0], stab.shape[0]
    x = x.copy()
    command = np.empty(n_u)
    z = np.empty(n_s)
    zc = np.empty(n_s)
    for k in range(k0, k1):
        for i in range(n_s):
            z[i] = x[stab[i]] + noise[k - base, i]
        _hold(z, z_last, holds, k)
        # the reading the law uses: a missing entry predicted from the design plant
        zc[:] = z
        n_predicted[0] += fill_missing(zc, z_used, Phi_p, Gamma_p, u)
        z_used[:] = zc
        control_law(K, zc, command)
        # the probing torque joins the command before the actuator, as in the Python loop
        for r in range(n_u):
            command[r] += probe[k - base, r]
        u = _actuate(command, u, saturation, limits, clipped, held, k)
        X[k - base] = x
        Z[k - base] = z
        U[k - base] = u
        U_cmd[k - base] = command
        z_last[:] = z
        x = plant_step(Phi, Gamma_u, x, u, exo[k - k0])
    return x, u


@kernel
def plant_step(Phi, Gamma_u, x, u, exo):  # pragma: no cover
    """The exact ZOH update over one sample, ``Φ x + Γ_u u + exo``, summed in index order
    (both loops use it, so they give the same bits)."""
    n = x.shape[0]
    xn = np.empty(n)
    for r in range(n):
        acc = exo[r]
        for c in range(n):
            acc += Phi[r, c] * x[c]
        for c in range(u.shape[0]):
            acc += Gamma_u[r, c] * u[c]
        xn[r] = acc
    return xn


def sample_times_ns(settings: RunSettings) -> np.ndarray:
    """``t_k = round(k·1e9/fs)`` in integer nanoseconds."""
    k = np.arange(settings.n_samples, dtype=np.int64)
    return np.round(k * (1e9 / settings.sample_rate_hz)).astype(np.int64)


def _contacts(vals: np.ndarray) -> tuple[ContactParams, ...]:
    return tuple(ContactParams(float(a), float(b), float(c)) for a, b, c in vals)


def _noise_vector(settings: RunSettings, n_s: int) -> np.ndarray:
    nz = settings.noise
    per = [nz.lateral_velocity_m_s, nz.lateral_displacement_m, nz.yaw_rate_rad_s, nz.yaw_angle_rad]
    return np.array(per * (n_s // 4))


def _z_index(settings: RunSettings) -> dict[str, int]:
    """Fault channel name (``front.yaw_rate``) → index in the measured state z."""
    offsets = {ws: WHEELSET_OFFSET[ws] for ws in settings.wheelsets}
    if settings.model == 2:
        offsets["body"] = BODY_OFFSET
    return {
        f"{part}.{signal}": o + j
        for part, o in offsets.items()
        for j, signal in enumerate(faults.SIGNALS)
    }


class _FaultEvents:
    """The events of a run's faults (start, end) and of its actuator (commands not applied).

    A fault has an event ``fault`` at its first active sample (``phase="start"``) and one at
    the first sample after it (``phase="end"``, with the samples it changed), or at the last
    sample of the run if it is still active then. A run of non-finite torque commands of a
    wheelset has an event ``actuator`` at its first sample and one at the first finite command
    after it.
    """

    def __init__(self, settings: RunSettings, plan: faults.FaultPlan, n_u: int) -> None:
        self.settings, self.plan = settings, plan
        N = settings.n_samples
        marks = []
        for j, (k0, k1) in enumerate(plan.windows):
            marks.append((int(k0), j, "start"))
            marks.append((min(int(k1), N - 1), j, "end"))
        self.marks = sorted(marks)
        self.not_applied_since = [-1] * n_u

    def between(self, a: int, b: int, U_cmd: np.ndarray, clipped: np.ndarray) -> list[Event]:
        """The events of the samples ``a <= k < b`` (after those samples ran), whose commanded
        torques are ``U_cmd``, (b − a, n_u)."""
        s, plan, fs = self.settings, self.plan, self.settings.sample_rate_hz
        out = []
        for k, j, phase in self.marks:
            if not a <= k < b:
                continue
            fault = s.faults[j]
            part = fault.part if fault.part in s.wheelsets else None
            extra: dict[str, float | str] = {
                "fault": fault.kind,
                "channel": fault.channel,
                "phase": phase,
                "spec": faults.to_spec(fault),
            }
            if phase == "start":
                message = f"{fault.kind} on {fault.channel} starts"
            else:
                changed = int(plan.changed[j] + clipped[plan.saturation_fault == j].sum())
                extra["samples"] = changed
                ended = plan.windows[j][1] < s.n_samples
                message = f"{fault.kind} on {fault.channel} " + (
                    f"ends: {changed} samples changed"
                    if ended
                    else f"still active at the end of the run: {changed} samples changed"
                )
            out.append(Event(k / fs, "fault", message, part, extra))
        for r, ws in enumerate(s.wheelsets):
            bad = ~np.isfinite(U_cmd[:, r])
            # samples whose command is finite where the previous one was not, or the reverse
            before = np.concatenate(([self.not_applied_since[r] >= 0], bad[:-1]))
            for c in np.flatnonzero(bad != before):
                k = a + int(c)
                if bad[c]:
                    self.not_applied_since[r] = k
                    message = "torque command not finite: the last applied torque is held"
                    out.append(Event(k / fs, "actuator", message, ws, {"phase": "start"}))
                else:
                    n_held = k - self.not_applied_since[r]
                    self.not_applied_since[r] = -1
                    message = f"torque command finite again after {n_held} samples"
                    extra = {"phase": "end", "samples": n_held}
                    out.append(Event(k / fs, "actuator", message, ws, extra))
        return out


class _BlockWriter:
    """Hands each block of samples to the sink, topic by topic (:func:`topic_columns`)."""

    def __init__(self, settings: RunSettings, channels: tuple[Channel, ...], sink: Sink) -> None:
        self.settings, self.channels, self.sink = settings, channels, sink
        self.t_ns = 1e9 / settings.sample_rate_hz
        for topic, fields in sample_topics(settings, channels):
            sink.add_topic(topic, fields)

    def flush(self, a: int, b: int, samples: Samples, events: list[Event]) -> None:
        """Write the samples ``a <= k < b`` (``samples``) and the events of that block."""
        # t_k = round(k·1e9/fs), as sample_times_ns
        t = np.round(np.arange(a, b, dtype=np.int64) * self.t_ns).astype(np.int64)
        for topic, columns in topic_columns(self.settings, self.channels, samples):
            self.sink.write(topic, t, columns)
        for ev in events:
            self.sink.write_event(
                int(round(ev.t_s * 1e9)),
                ev.kind,
                message=ev.message,
                wheelset=ev.wheelset,
                **ev.extra,
            )


class _Summary:
    """Per array element of :class:`Samples`: the count, min, max, sum and sum of squares of
    its values that are not NaN, block by block."""

    def __init__(self) -> None:
        self.layout: Samples | None = None

    def add(self, block: Samples) -> None:
        arrays = block.arrays()
        # one (K, n_columns) table of every array of the block, so a few calls do them all
        v = np.hstack([a.reshape(len(a), math.prod(a.shape[1:])) for a in arrays])
        if self.layout is None:
            self.layout = block
            self.shapes = [a.shape[1:] for a in arrays]
            self.count = np.zeros(v.shape[1], dtype=np.int64)
            self.lo, self.hi = np.full(v.shape[1], np.inf), np.full(v.shape[1], -np.inf)
            self.total, self.squares = np.zeros(v.shape[1]), np.zeros(v.shape[1])
        missing = np.isnan(v)
        # fmin and fmax skip NaN
        self.lo = np.fmin(self.lo, np.fmin.reduce(v, axis=0))
        self.hi = np.fmax(self.hi, np.fmax.reduce(v, axis=0))
        if missing.any():
            self.count += len(v) - missing.sum(axis=0)
            v = np.where(missing, 0.0, v)
        else:
            self.count += len(v)
        self.total += v.sum(axis=0)
        self.squares += (v * v).sum(axis=0)

    def stats(
        self, settings: RunSettings, channels: tuple[Channel, ...]
    ) -> dict[str, dict[str, FieldStats]]:
        """topic -> field -> :class:`FieldStats`, mapped as :func:`topic_columns` maps samples."""
        if self.layout is None:
            return {}
        edges = np.cumsum([0] + [math.prod(shape) for shape in self.shapes])
        tables = []
        for acc in (self.count, self.lo, self.hi, self.total, self.squares):
            parts = [
                acc[i:j].reshape((1, *shape))
                for i, j, shape in zip(edges[:-1], edges[1:], self.shapes, strict=True)
            ]
            tables.append(dict(topic_columns(settings, channels, self.layout.like(parts))))
        out: dict[str, dict[str, FieldStats]] = {}
        for topic, fields in tables[0].items():
            out[topic] = {}
            for name in fields:
                n, lo, hi, total, squares = (float(t[topic][name][0]) for t in tables)
                out[topic][name] = (
                    FieldStats(int(n), lo, hi, total / n, math.sqrt(squares / n))
                    if n
                    else FieldStats(0, math.nan, math.nan, math.nan, math.nan)
                )
        return out
