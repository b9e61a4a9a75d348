"""The closed-loop simulation: one loop that takes its parts and holds no physics itself.

Plant update
------------
Between two changes of the true parameters the plant ``ẋ = A x + B_u u + B_w w + B_d d`` is
discretised exactly (zero-order hold) at the internal step h = 1/internal_rate, with the torque
held over each controller sample T = M h and the track velocity w and curve inputs d held over
each internal step. Over one sample this is, exactly,

    x_{k+1} = Φ_h^M x_k + Γ_u u_k + Σ_{j<M} Φ_h^{M−1−j} (B_w,h w_{kM+j} + B_d,h d_{kM+j}),

and the exogenous sum is computed for a whole segment at once, so the per-sample loop is a
matrix-vector product, the sensor read-out and the controller call.

Everything random comes from one :class:`numpy.random.Generator` seeded with the run's seed:
the track irregularity first, then the sensor noise, so the same settings give the same run.
The spikes of a fault come from a stream of their own (:func:`railsim.faults.fault_rng`).

Sensing and actuation
---------------------
At sample k the controller sees ``z_k = x_k[stab] + n_k`` with the faults of
:mod:`railsim.faults` applied (dropout, spikes and bias are folded into ``n``; a stuck
channel repeats its previous value), and returns the command ``u_cmd,k``. The actuator holds
the applied torque over the sample: a non-finite command (``u = −K z`` of a NaN reading) is
not applied and the previous applied torque is held instead; then a torque saturation clips
it to ``±limit``. The controller is given the applied torque of the previous sample, and a
controller with an ``applied(t_s, u)`` method is told the applied torque of this sample right
after the actuator. Both loops, the compiled one and the Python one, do exactly this,
including the controllers' prediction of a missing reading (:mod:`railsim.controllers`).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

import numpy as np
import scipy.linalg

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
from railsim.params import ContactParams, RunSettings
from railsim.topics import (
    BODY,
    BODY_STATES,
    BODY_TRUE_STATES,
    CURVE,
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


@dataclass
class RunResult:
    """A run's samples at fs, kept in memory.

    Attributes
    ----------
    t_s : (N,) sample times.
    t_ns : (N,) sample times in integer nanoseconds, ``round(k·1e9/fs)``.
    x : (N, n) true state at each sample.
    z : (N, n_s) measured stabilisable state (what the controller saw).
    u : (N, n_u) torque applied over [t_k, t_k + T).
    u_command : (N, n_u) torque commanded by the controller (differs from ``u`` only under a
        torque saturation, or where the command was not finite and the last torque was held).
    truth : (N, n_ws, 3) true f11_N, f22_N, conicity of each wheelset.
    track_velocity : (N, n_ws) mean track lateral velocity over the sample (m/s).
    curve : (N, n_ws, 2) curvature (1/m) and cant (rad) at each wheelset.
    records : controller channels, topic -> (N, n_fields).
    events : controller events, then the fault and actuator events, block by block.
    fault_samples : (n_faults,) samples each fault of ``settings.faults`` changed: dropped,
        spiked, held or biased readings, clipped torques.
    held_commands : (n_u,) samples at which a non-finite command was not applied.
    channels : the controller's channels (the topics and fields of ``records``).
    """

    settings: RunSettings
    t_s: np.ndarray
    t_ns: np.ndarray
    x: np.ndarray
    z: np.ndarray
    u: np.ndarray
    truth: np.ndarray
    track_velocity: np.ndarray
    curve: np.ndarray
    u_command: np.ndarray
    records: dict[str, np.ndarray] = field(default_factory=dict)
    events: list[Event] = field(default_factory=list)
    fault_samples: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    held_commands: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    channels: tuple[Channel, ...] = ()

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
        """
        from railsim.recording.export import tidy_table
        from railsim.recording.reader import TopicData

        data = [
            TopicData(topic, self.t_ns, columns)
            for topic, columns in topic_columns(self, 0, len(self.t_ns))
        ]
        return tidy_table(data, start_ns=int(self.t_ns[0]) if len(self.t_ns) else 0)


def sample_topics(
    settings: RunSettings, channels: tuple[Channel, ...] = ()
) -> list[tuple[str, tuple[str, ...]]]:
    """Every sample topic of a run and its fields, in the order the recorder declares them.

    Per wheelset: yaw rate, states, torque, the commanded torque (runs with faults), track,
    truth, true states, the curve (curved track); then the body's (Model 2); then the
    controller's ``channels``. ``docs/log-format.md`` lists them.
    """
    out = []
    for ws in settings.wheelsets:
        specs = [YAW_RATE, STATES, TORQUE]
        if settings.faults:
            specs.append(TORQUE_COMMAND)
        specs += [TRACK, TRUTH, TRUE_STATES]
        if settings.track == "curved":
            specs.append(CURVE)
        out += [(spec.topic(ws), spec.fields) for spec in specs]
    if settings.model == 2:
        out += [(spec.topic(BODY), spec.fields) for spec in (BODY_STATES, BODY_TRUE_STATES)]
    out += [(ch.topic, tuple(ch.fields)) for ch in channels]
    return out


def topic_columns(result: RunResult, a: int, b: int) -> Iterator[tuple[str, dict[str, np.ndarray]]]:
    """The samples ``a <= k < b`` of every topic of :func:`sample_topics`, field by field:
    what the recorder writes of them and what :meth:`RunResult.to_polars` tabulates."""
    for topic, fields in sample_topics(result.settings, result.channels):
        if topic in result.records:
            values = list(result.records[topic][a:b].T)
        else:
            values = _plant_columns(result, topic, a, b)
        yield topic, dict(zip(fields, values, strict=True))


def _plant_columns(result: RunResult, topic: str, a: int, b: int) -> list[np.ndarray]:
    """The plant's values of a wheelset or body topic, in the order of its fields."""
    _, group, name = topic.split("/")
    X, Z = result.x[a:b], result.z[a:b]
    if group == BODY:
        values = Z if name == BODY_STATES.name else X
        return [values[:, BODY_OFFSET + j] for j in range(len(BODY_STATES.fields))]
    i, o = result.wheelset_index(group), WHEELSET_OFFSET[group]
    match name:
        case YAW_RATE.name:
            return [Z[:, o + 2]]
        case STATES.name:
            return [Z[:, o], Z[:, o + 1], Z[:, o + 3]]
        case TORQUE.name:
            return [result.u[a:b, i]]
        case TORQUE_COMMAND.name:
            return [result.u_command[a:b, i]]
        case TRACK.name:
            n, n_ws = X.shape[1], len(result.settings.wheelsets)
            return [X[:, n - n_ws + i], result.track_velocity[a:b, i]]
        case TRUTH.name:
            return list(result.truth[a:b, i].T)
        case TRUE_STATES.name:
            return [X[:, o + j] for j in range(len(TRUE_STATES.fields))]
        case CURVE.name:
            return list(result.curve[a:b, i].T)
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
    n = seg.Phi_h.shape[0]
    G = np.empty((oversample, n, seg.B_exo_h.shape[1]))
    G[-1] = seg.B_exo_h
    for j in range(oversample - 2, -1, -1):
        G[j] = seg.Phi_h @ G[j + 1]
    # Σ_j G_j e_{kM+j} for all k at once: one (K, M·n_exo) × (M·n_exo, n) product
    n_exo = seg.B_exo_h.shape[1]
    lifted = G.transpose(0, 2, 1).reshape(oversample * n_exo, n)
    return exo.reshape(K, oversample * n_exo) @ lifted


def simulate(
    settings: RunSettings,
    controller: Controller,
    sink: Sink | None = None,
    progress: Callable[[int, int], None] | None = None,
    fast: bool = True,
) -> RunResult:
    """Run one closed loop and return its samples.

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

    Notes
    -----
    A run of at most :data:`PYTHON_LOOP_MAX_SAMPLES` samples, in a process that has not
    loaded the compiled loop yet, runs the loop's kernels as plain Python
    (:func:`railsim.jit.as_python`): same bits, and no numba start-up, which costs more than
    such a run.
    """
    python = fast and settings.n_samples <= PYTHON_LOOP_MAX_SAMPLES and not _fixed_gain_loop.loaded
    with as_python(python):
        return _simulate(settings, controller, sink, progress, fast)


def _simulate(
    settings: RunSettings,
    controller: Controller,
    sink: Sink | None,
    progress: Callable[[int, int], None] | None,
    fast: bool,
) -> RunResult:
    rng = np.random.default_rng(settings.seed)
    vehicle, model = settings.vehicle, settings.model
    n_ws = len(settings.wheelsets)
    N, M, T = settings.n_samples, settings.oversample, settings.sample_period_s
    h = 1.0 / settings.internal_rate_hz
    delays = _delays(settings)

    # Track irregularity (drawn first) and curve inputs, on the internal grid.
    irr = track.irregularity(
        settings.track_settings, vehicle.speed_m_s, N * T, settings.internal_rate_hz, delays, rng
    )
    t_int = np.arange(N * M) * h
    if settings.track == "curved":
        curve_int = [
            track.curve_profile(settings.curve, vehicle.speed_m_s, t_int, d) for d in delays
        ]
    else:
        curve_int = [track.straight_profile(t_int) for _ in delays]
    w_int = irr.velocity_m_s[:, : N * M].T  # (N·M, n_ws)
    if model == 2:
        # d = [1/R_F, 1/R_R, θ_cF, θ_cR]
        d_int = np.column_stack(
            [curve_int[0][0], curve_int[1][0], curve_int[0][1], curve_int[1][1]]
        )
        exo_int = np.hstack([w_int, d_int])
    else:
        exo_int = w_int

    starts, values = contact_schedule(settings)
    ends = np.append(starts[1:], N)

    # Sensor noise (drawn second), with the additive sensor faults folded in.
    plant0 = build_model(model, vehicle, _contacts(values[0]))
    stab = np.asarray(plant0.stabilisable)
    sigma = _noise_vector(settings, len(stab))
    noise = rng.standard_normal((N, len(stab))) * sigma
    plan = faults.plan(
        settings.faults,
        noise,
        sample_rate_hz=settings.sample_rate_hz,
        seed=settings.seed,
        z_index=_z_index(settings),
        u_index={ws: i for i, ws in enumerate(settings.wheelsets)},
    )

    n = plant0.n_states
    x = np.zeros(n)
    x[n - n_ws :] = irr.displacement_m[:, 0]  # wheelsets start centred on the track
    n_u = plant0.B_u.shape[1]

    X = np.empty((N, n))
    Z = np.empty((N, len(stab)))
    U = np.empty((N, n_u))
    U_cmd = np.empty((N, n_u))
    truth = np.empty((N, n_ws, 3))
    controller.start(settings)
    records = {ch.topic: np.empty((N, len(ch.fields))) for ch in controller.channels}
    events: list[Event] = []
    # the arrays the loop fills, and the exogenous inputs per sample, as the result holds them
    result = RunResult(
        settings=settings,
        t_s=np.arange(N) * T,
        t_ns=sample_times_ns(settings),
        x=X,
        z=Z,
        u=U,
        truth=truth,
        track_velocity=irr.velocity_m_s[:, : N * M].reshape(n_ws, N, M).mean(axis=2).T,
        curve=np.stack([np.column_stack([c[0][::M], c[1][::M]]) for c in curve_int], axis=1)[:N],
        u_command=U_cmd,
        records=records,
        events=events,
        channels=tuple(controller.channels),
    )
    writer = _BlockWriter(result, sink) if sink is not None else None
    notes = _FaultEvents(settings, plan, n_u)
    u = np.zeros(n_u)
    z_last = np.zeros(len(stab))  # the reading of the previous sample (a stuck channel's)
    clipped = np.zeros(len(plan.limits), dtype=np.int64)
    held = np.zeros(n_u, dtype=np.int64)
    z_used = np.zeros(len(stab))  # the reading the compiled control law used last
    n_predicted = np.zeros(1, dtype=np.int64)
    notify = controller.applied if isinstance(controller, AppliedTorqueObserver) else None
    block_gain = controller.block_gain if isinstance(controller, BlockGainController) else None
    block = max(1, round(settings.block_s * settings.sample_rate_hz))
    next_flush = block

    for s0, s1, vals in zip(starts, ends, values, strict=True):
        contacts = _contacts(vals)
        seg = discretise(build_model(model, vehicle, contacts), h, M)
        exo = exogenous_response(seg, exo_int[s0 * M : s1 * M], M)
        truth[s0:s1] = vals
        controller.on_parameters(s0 * T, contacts)
        Phi, Gamma_u = seg.Phi, seg.Gamma_u
        k = s0
        while k < s1:
            k_end = min(s1, next_flush)
            gain = fixed_gain(controller) if fast else None
            blockwise = None
            if gain is None and fast and block_gain is not None:
                # a controller whose gain changes only at its re-designs: compiled between them
                blockwise = block_gain()
                if blockwise is not None:
                    gain, n_fixed = blockwise
                    k_end = min(k_end, k + n_fixed)
            if gain is not None:
                # compiled path: u = −K z until the next parameter change (oracle, nominal)
                # or the next re-design (self-tuning)
                Phi_p, Gamma_p = predictor(controller)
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
                    noise,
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
                    s0,
                    k,
                    k_end,
                )
                if blockwise is not None:
                    values = controller.observe_block(
                        np.arange(k, k_end) * T, Z[k:k_end], U[k:k_end]
                    )
                    for topic, value in zip(records, values, strict=True):
                        records[topic][k:k_end] = value
            else:
                for j in range(k, k_end):
                    zk = x[stab] + noise[j]
                    _hold(zk, z_last, plan.holds, j)
                    command = np.asarray(controller.step(j * T, zk, u), dtype=float).reshape(n_u)
                    u = _actuate(command, u, plan.saturation, plan.limits, clipped, held, j)
                    if notify is not None:
                        notify(j * T, u.copy())
                    X[j] = x
                    Z[j] = zk
                    U[j] = u
                    U_cmd[j] = command
                    z_last[:] = zk
                    for topic, value in zip(records, controller.record(), strict=True):
                        records[topic][j] = value
                    # exact ZOH update over one sample
                    x = plant_step(Phi, Gamma_u, x, u, exo[j - s0])
            k = k_end
            if k == next_flush or k == N:
                a = next_flush - block
                new_events = controller.drain_events() + notes.between(a, k, U_cmd, clipped)
                new_events.sort(key=lambda ev: ev.t_s)
                events.extend(new_events)
                if writer is not None:
                    writer.flush(a, k, new_events)
                if progress is not None:
                    progress(k, N)
                next_flush += block

    if n_predicted[0] and isinstance(controller, PredictingController):
        controller.predicted += int(n_predicted[0])
    fault_samples = plan.changed.copy()
    np.add.at(fault_samples, plan.saturation_fault, clipped)
    result.fault_samples = fault_samples
    result.held_commands = held
    return result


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
        return np.zeros((0, 0)), np.zeros((0, 0))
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
    s0,
    k0,
    k1,
):  # pragma: no cover
    n_u, n_s = K.shape[0], stab.shape[0]
    x = x.copy()
    command = np.empty(n_u)
    z = np.empty(n_s)
    zc = np.empty(n_s)
    for k in range(k0, k1):
        for i in range(n_s):
            z[i] = x[stab[i]] + noise[k, i]
        _hold(z, z_last, holds, k)
        # the reading the law uses: a missing entry predicted from the design plant
        zc[:] = z
        n_predicted[0] += fill_missing(zc, z_used, Phi_p, Gamma_p, u)
        z_used[:] = zc
        control_law(K, zc, command)
        u = _actuate(command, u, saturation, limits, clipped, held, k)
        X[k] = x
        Z[k] = z
        U[k] = u
        U_cmd[k] = command
        z_last[:] = z
        x = plant_step(Phi, Gamma_u, x, u, exo[k - s0])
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
        """The events of the samples ``a <= k < b`` (after those samples ran)."""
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
            bad = ~np.isfinite(U_cmd[a:b, r])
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

    def __init__(self, result: RunResult, sink: Sink) -> None:
        self.result, self.sink = result, sink
        for topic, fields in sample_topics(result.settings, result.channels):
            sink.add_topic(topic, fields)

    def flush(self, a: int, b: int, events: list[Event]) -> None:
        t = self.result.t_ns[a:b]
        for topic, columns in topic_columns(self.result, a, b):
            self.sink.write(topic, t, columns)
        for ev in events:
            self.sink.write_event(
                int(round(ev.t_s * 1e9)),
                ev.kind,
                message=ev.message,
                wheelset=ev.wheelset,
                **ev.extra,
            )
