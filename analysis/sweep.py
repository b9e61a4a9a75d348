"""Sweeps: every (cell, seed) of an experiment as one closed-loop self-tuning run.

A run is the simulation of the cell's model, variation and track with the self-tuning LQR
driven by the estimator under test (as in the paper), kept in memory; a cell with a fixed
``controller`` (``"oracle"``, ``"nominal"``) is simulated with it, and its estimator replays
the run (open loop: :func:`open_loop_task`). The estimator and the self-tuning LQR's design
assume the cell's ``estimator_vehicle`` (:meth:`analysis.experiments.Cell.assumed_vehicle`);
the plant is the cell's own. The worker returns only its metrics (and, for the cell's first
seed, a thinned trace for the figures). Runs are independent and deterministic in (cell,
seed), so the results are the same whatever the executor and the number of workers: a local
process pool (default, every core) or a Dask distributed cluster
(``scheduler="tcp://HOST:PORT"``, the ``railsim[cluster]`` extra).

An interrupt (Ctrl-C, SIGTERM: a ``KeyboardInterrupt`` in the main thread) stops a sweep
within a couple of seconds: the queued runs are cancelled, the pool's worker processes are
terminated and joined (the workers ignore SIGINT, so only the parent decides), and the
interrupt goes on with a note of how many runs were done.
"""

from __future__ import annotations

import contextlib
import dataclasses
import multiprocessing
import os
import signal
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field

import numpy as np
import polars as pl

from analysis.control_metrics import control_metrics
from analysis.experiments import Cell, Experiment, with_cell_descriptors
from analysis.metrics import IDENTIFIABILITY_COLUMNS, interval_coverage, run_metrics, settling_times
from estimators.base import STANDARD_ERROR_FIELDS

#: The paper's ε_min = 0.08 (its Table 3 middle column, used in Table 4) was its calibrated
#: mean a-priori error; ours, at fs = 300 Hz and l_f = 3, is the registry's DEFAULT_EPS_MIN.
#: A paper threshold maps to ours by that ratio ("paper" scale).
PAPER_CALIBRATED_EPS_MIN = 0.08
#: Every how many samples the figure traces keep one.
TRACE_EVERY = 10
#: How long a sweep sent to a Dask scheduler waits for a first worker before it fails, s
#: (unless told to wait).
NO_WORKERS_TIMEOUT_S = 60.0
#: How long an interrupted sweep waits for a terminated worker process before killing it, s.
WORKER_STOP_TIMEOUT_S = 1.0
#: The signals that stop a sweep (the command line raises them as interrupts).
_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class NoWorkersError(RuntimeError):
    """The Dask scheduler has no worker connected, so the sweep would never run."""


@dataclass(frozen=True)
class RunTask:
    cell: Cell
    seed: int


@dataclass
class RunOutput:
    """What one run gives back: its metrics, settling times, interval coverage
    (:func:`analysis.metrics.interval_coverage`) and maybe a thinned trace."""

    run_key: str
    seed: int
    metrics: pl.DataFrame | None = None
    settling: pl.DataFrame | None = None
    trace: pl.DataFrame | None = None
    error: str | None = None
    guard: dict[str, int] = field(default_factory=dict)
    coverage: pl.DataFrame | None = None


def estimator_options(cell: Cell) -> dict:
    """Registry settings of a cell, with the paper's thresholds mapped to our scaling."""
    from estimators.registry import DEFAULT_EPS_MIN

    options = cell.registry_options()
    scale = DEFAULT_EPS_MIN / PAPER_CALIBRATED_EPS_MIN
    if cell.eps_min_paper is not None:
        options["eps_min"] = cell.eps_min_paper * scale
    if cell.kappa_paper is not None:
        options["kappa"] = cell.kappa_paper * scale
    return options


def estimates_frame(
    result,
    estimator: str,
    estimates: np.ndarray | None = None,
    standard_errors: np.ndarray | None = None,
) -> pl.DataFrame:
    """The tidy estimates table of one in-memory run (all wheelsets): the estimates its
    controller recorded, or ``estimates`` (wheelsets, N, ≥ 4) in their place; with
    ``standard_errors`` (wheelsets, N, 3), their columns
    :data:`~estimators.base.STANDARD_ERROR_FIELDS` too."""
    frames = []
    for i, ws in enumerate(result.settings.wheelsets):
        est = result.records[f"/{ws}/estimate"] if estimates is None else estimates[i]
        errors = (
            {}
            if standard_errors is None
            else {c: standard_errors[i, :, j] for j, c in enumerate(STANDARD_ERROR_FIELDS)}
        )
        frames.append(
            pl.DataFrame(
                {
                    "t_s": result.t_s,
                    "wheelset": [ws] * len(result.t_s),
                    "estimator": [estimator] * len(result.t_s),
                    "f11_hat_N": est[:, 0],
                    "f22_hat_N": est[:, 1],
                    "f_wheel_hat_N": est[:, 2],
                    "conicity_hat": est[:, 3],
                    "f11_N": result.truth[:, i, 0],
                    "f22_N": result.truth[:, i, 1],
                    "conicity": result.truth[:, i, 2],
                    **errors,
                }
            )
        )
    return pl.concat(frames)


def identifiability_frame(values: np.ndarray, wheelsets) -> pl.DataFrame:
    """Per wheelset, the median and 95th percentile of the estimator's condition number and
    the median of its smallest information eigenvalue over the run's re-design samples
    (``values``: (re-designs, wheelsets, 2) ``(condition_number, min_information)``, as
    :meth:`estimators.lanes.EstimatorBank.diagnostics`; null for a variant without
    diagnostics)."""

    values = np.asarray(values, dtype=float).reshape(-1, len(wheelsets), 2)
    rows = []
    for i, ws in enumerate(wheelsets):
        cond, info = values[:, i, 0], values[:, i, 1]
        finite = cond[np.isfinite(cond)]
        rows.append(
            {
                "wheelset": ws,
                "condition_number_median": float(np.median(finite)) if finite.size else None,
                "condition_number_p95": float(np.percentile(finite, 95)) if finite.size else None,
                "min_information_median": float(np.nanmedian(info))
                if np.isfinite(info).any()
                else None,
            }
        )
    return pl.DataFrame(
        rows,
        schema={"wheelset": pl.String, **{c: pl.Float64 for c in IDENTIFIABILITY_COLUMNS}},
    )


def run_settings(cell: Cell, seed: int):
    """The :class:`railsim.params.RunSettings` of a cell's run with ``seed``
    (:meth:`analysis.experiments.Cell.run_settings`)."""
    return cell.run_settings(seed)


def _assuming(base: type, vehicle):
    """A subclass of the controller class ``base`` whose design (and estimators) assume
    ``vehicle``: it starts on the run's settings with that vehicle, while the plant runs on
    the run's own."""

    class Assuming(base):
        def start(self, settings) -> None:
            super().start(dataclasses.replace(settings, vehicle=vehicle))

    return Assuming


def _keeping_standard_errors(base: type):
    """A subclass of the self-tuning controller class ``base`` that keeps its estimators'
    standard errors after every sample (``standard_errors``: (wheelsets, N, 3), NaN for an
    estimator without them), which its recorded estimate channels do not hold.

    Every sample reaches the estimators through exactly one :meth:`applied` (sample by
    sample) or :meth:`observe_block` (the compiled loop's blocks), in time order; the bank
    holds the standard errors of its last call."""

    class KeepingStandardErrors(base):
        def start(self, settings) -> None:
            super().start(settings)
            self._error_blocks: list[np.ndarray] = []

        def applied(self, t_s: float, u_applied: np.ndarray) -> None:
            super().applied(t_s, u_applied)
            self._error_blocks.append(self.bank.standard_errors)

        def observe_block(self, t_s, z, u_applied):
            rows = super().observe_block(t_s, z, u_applied)
            self._error_blocks.append(self.bank.standard_errors)
            return rows

        @property
        def standard_errors(self) -> np.ndarray:
            if not self._error_blocks:
                return np.full((len(self.bank.wheelsets), 0, 3), np.nan)
            self._error_blocks = [np.concatenate(self._error_blocks, axis=1)]
            return self._error_blocks[0]

    return KeepingStandardErrors


def run_task(task: RunTask, keep_trace: bool = False) -> RunOutput:
    """Simulate one (cell, seed) and measure it; never raises (the error is returned)."""
    return _simulated(task.cell, task.seed, keep_trace)[0]


def _simulated(cell: Cell, seed: int, keep_trace: bool) -> tuple[RunOutput, object | None]:
    """:func:`run_task`, and the run (None when it failed)."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    try:
        from estimators.lanes import DEFAULT_REDESIGN_HZ
        from estimators.selftuning import SelfTuningLqr
        from railsim.controllers import make_controller
        from railsim.simulate import simulate

        settings = run_settings(cell, seed)
        if cell.controller != "self-tuning":
            result = simulate(settings, make_controller(cell.controller))
            return open_loop_task(cell, seed, result, keep_trace), result
        assumed = cell.assumed_vehicle(settings.vehicle)
        kind = SelfTuningLqr if assumed == settings.vehicle else _assuming(SelfTuningLqr, assumed)
        controller = _keeping_standard_errors(kind)(
            estimator=cell.estimator,
            redesign_hz=cell.redesign_hz or DEFAULT_REDESIGN_HZ,
            estimator_options=estimator_options(cell),
            estimator_tolerance=dict(cell.estimator_tolerance),
        )
        result = simulate(settings, controller)
        estimates = np.stack([result.records[f"/{ws}/estimate"] for ws in settings.wheelsets])
        errors = controller.standard_errors
        if errors.shape[1] != estimates.shape[1]:
            raise RuntimeError(
                f"the controller kept {errors.shape[1]} samples' standard errors for "
                f"{estimates.shape[1]} estimates"
            )
        identifiability = np.array([d for _, d in controller.identifiability], dtype=float)
        guard = dict(controller.guard.refusals)
        guard["accepted"] = controller.guard.accepted
        guard["not_ready"] = controller.scheduler.not_ready
        out = _measured(cell, seed, result, estimates, identifiability, guard, keep_trace, errors)
        return out, result
    except Exception:  # noqa: BLE001 - a failed run is reported, the sweep goes on
        return RunOutput(cell.run_key, seed, error=traceback.format_exc(limit=3).strip()), None


def _measured(
    cell, seed, result, estimates, identifiability, guard, keep_trace, standard_errors
) -> RunOutput:
    """The metrics of one run of ``cell``: ``estimates`` (wheelsets, N, 5) after each sample,
    ``identifiability`` (re-designs, wheelsets, 2), the guard's counts, the standard errors
    (wheelsets, N, 3) after each sample (NaN for an estimator without them)."""
    wheelsets = result.settings.wheelsets
    frame = estimates_frame(result, cell.estimator, estimates, standard_errors).with_columns(
        pl.lit(f"{cell.run_key}/{seed}").alias("run_id"), pl.lit(seed).alias("seed")
    )
    frame = with_cell_descriptors(frame, cell)
    metrics = (
        run_metrics(frame)
        .join(identifiability_frame(identifiability, wheelsets), on="wheelset", how="left")
        .join(control_metrics(result), on="wheelset", how="left")
    )
    settling = settling_times(frame)
    coverage = interval_coverage(frame)
    trace = frame.gather_every(TRACE_EVERY) if keep_trace else None
    return RunOutput(cell.run_key, seed, metrics, settling, trace, guard=guard, coverage=coverage)


#: The estimates table's columns of an estimate, in the order of ``ESTIMATE_FIELDS``.
ESTIMATE_COLUMNS = ("f11_hat_N", "f22_hat_N", "f_wheel_hat_N", "conicity_hat", "valid")
#: The estimates table's columns of the identifiability at the last re-design.
IDENTIFIABILITY_SOURCE = ("condition_number", "min_information")
#: Samples of a shared run replayed before the gains are first compared (an estimator whose
#: gains part from the run's is found out within the first windows); each window after is
#: twice as long.
SHARE_WINDOW_SAMPLES = 600


def replayed_task(cell: Cell, seed: int, result, keep_trace: bool = False) -> RunOutput | None:
    """``cell``'s run with ``seed``, from the run ``result`` of another cell with the same
    plant (:attr:`analysis.experiments.Cell.plant_key`), or None when it cannot be.

    The estimator of ``cell`` replays ``result`` (:class:`replay.engine.Replayer`, the parts
    the self-tuning controller runs); if the gain it implies equals the gain ``result``'s
    controller had in force at every sample, its own closed loop would have applied the same
    torques to the same plant with the same track and noise, so that loop *is* ``result``, and
    its estimates are those of the replay (a replay of a self-tuning run reproduces its
    estimates sample for sample, ``tests/test_replay.py``). The comparison is exact; the
    replay stops at the first window where the gains part (None).
    """
    from railsim.topics import GAIN_TOPIC

    if cell.controller != "self-tuning" or result.settings != run_settings(cell, seed):
        return None
    recorded = result.records.get(GAIN_TOPIC)
    if recorded is None:
        return None
    return _replayed(cell, seed, result, recorded, keep_trace)


def open_loop_task(cell: Cell, seed: int, result, keep_trace: bool = False) -> RunOutput | None:
    """``cell``'s run with ``seed`` from ``result``, the run made with the cell's fixed
    controller (``"oracle"``, ``"nominal"``): the cell's estimator replays it in memory
    (:func:`replay.engine.streams_of_run`, the parts the self-tuning controller runs), its
    gains implied but never applied, so the estimate is open-loop (never None: no gains are
    compared)."""
    if result.settings != run_settings(cell, seed):
        raise ValueError(f"the run is not one of cell {cell.key} with seed {seed}")
    return _replayed(cell, seed, result, None, keep_trace)


def _replayed(cell: Cell, seed: int, result, recorded, keep_trace: bool) -> RunOutput | None:
    """The cell's estimator (assuming its ``estimator_vehicle``) over the run ``result``;
    None at the first window where its gains part from ``recorded`` (None: not compared)."""
    from estimators.lanes import DEFAULT_REDESIGN_HZ
    from replay.engine import Replayer, ReplaySettings, streams_of_run, window_of

    settings = ReplaySettings(
        estimators=(cell.estimator,),
        vehicle=cell.assumed_vehicle(result.settings.vehicle),
        redesign_hz=cell.redesign_hz or DEFAULT_REDESIGN_HZ,
        estimator_options={cell.estimator: estimator_options(cell)},
        sensor_noise=result.settings.noise,  # as the closed loop tells its estimators
        tolerance=dict(cell.estimator_tolerance),
    )
    streams = streams_of_run(result)
    wheelsets = streams.wheelsets
    replayer = Replayer(settings, wheelsets, streams.sample_rate_hz)
    lane = replayer.lanes[0]
    n_u, n_s = lane.guard.K.shape
    N = len(streams.t_ns)
    estimates = np.empty((len(wheelsets), N, 5))
    errors = np.empty((len(wheelsets), N, len(STANDARD_ERROR_FIELDS)))
    diagnostics = np.empty((len(wheelsets), N, 2))
    a, window = 0, SHARE_WINDOW_SAMPLES
    while a < N:
        b, window = min(a + window, N), 2 * window
        table, _ = replayer.feed(window_of(streams, a, b))
        for i, ws in enumerate(wheelsets):
            rows = table.filter(pl.col("wheelset") == ws)
            if recorded is not None:
                gains = rows.select([f"k_{c}" for c in range(n_s)]).to_numpy()
                if not np.array_equal(gains, recorded[a:b].reshape(b - a, n_u, n_s)[:, i]):
                    return None
            estimates[i, a:b] = rows.select(*ESTIMATE_COLUMNS).to_numpy()
            errors[i, a:b] = rows.select(*STANDARD_ERROR_FIELDS).to_numpy()
            diagnostics[i, a:b] = rows.select(*IDENTIFIABILITY_SOURCE).to_numpy()
        a = b
    # the identifiability at each re-design sample, as the controller keeps it
    redesigns = np.arange(lane.every - 1, N, lane.every)
    identifiability = np.swapaxes(diagnostics[:, redesigns], 0, 1)
    guard = dict(lane.guard.refusals)
    guard["accepted"] = lane.guard.accepted
    guard["not_ready"] = lane.scheduler.not_ready
    return _measured(cell, seed, result, estimates, identifiability, guard, keep_trace, errors)


@dataclass(frozen=True)
class GroupTask:
    """The runs of one seed of cells with one plant (:attr:`Cell.plant_key`), done by one
    worker so that they can share simulations (:func:`run_group`); ``traced``: which keep a
    trace for the figures."""

    runs: tuple[RunTask, ...]
    traced: tuple[bool, ...]

    @property
    def size(self) -> int:
        return len(self.runs)


def run_group(group: GroupTask) -> list[RunOutput]:
    """Every run of ``group``, each simulated in its own closed loop only when no run already
    simulated in the group is its closed loop too (:func:`replayed_task`: the estimator's
    replay of that run implies, at every sample, the gain that run had in force); the cells
    with a fixed controller share its one run (:func:`open_loop_task`). The numbers are
    those of :func:`run_task` for each run alone; never raises."""
    simulated: list[object] = []
    outputs = []
    for task, keep_trace in zip(group.runs, group.traced, strict=True):
        out = None
        for result in simulated:
            try:
                if task.cell.controller == "self-tuning":
                    out = replayed_task(task.cell, task.seed, result, keep_trace)
                elif result.settings == run_settings(task.cell, task.seed):
                    # one plant key and seed: the same fixed controller's run
                    out = open_loop_task(task.cell, task.seed, result, keep_trace)
            except Exception:  # noqa: BLE001 - then it runs in its own loop (and fails there)
                out = None
            if out is not None:
                break
        if out is None:
            out, result = _simulated(task.cell, task.seed, keep_trace)
            if result is not None:
                simulated.append(result)
        outputs.append(out)
    return outputs


def group_tasks(experiment: Experiment) -> list[GroupTask]:
    """:func:`unique_tasks` grouped by plant and seed (the first seed of each cell traced)."""
    first_seed = {c.run_key: c.seeds[0] for c in experiment.cells}
    groups: dict[tuple[str, int], list[RunTask]] = {}
    for task in unique_tasks(experiment):
        groups.setdefault((task.cell.plant_key, task.seed), []).append(task)
    return [
        GroupTask(tuple(runs), tuple(t.seed == first_seed[t.cell.run_key] for t in runs))
        for runs in groups.values()
    ]


@dataclass
class SweepResult:
    """Per-run metrics of every cell (cells sharing runs share rows), and what failed.

    ``coverage``: per run, wheelset and parameter (f11, f22, λ) the settled samples with a
    standard error, those whose 95 % interval covers the truth, and their share
    (:func:`analysis.metrics.interval_coverage`; null for an estimator without standard
    errors)."""

    experiment: Experiment
    run_metrics: pl.DataFrame
    settling: pl.DataFrame
    traces: dict[str, pl.DataFrame]
    failures: list[tuple[str, int, str]]
    guard: pl.DataFrame
    coverage: pl.DataFrame = field(default_factory=pl.DataFrame)


def unique_tasks(experiment: Experiment) -> list[RunTask]:
    """One task per distinct (run_key, seed): cells of different tables may share runs."""
    seen: dict[tuple[str, int], RunTask] = {}
    for cell in experiment.cells:
        for seed in cell.seeds:
            seen.setdefault((cell.run_key, seed), RunTask(cell, seed))
    return list(seen.values())


def run_sweep(
    experiment: Experiment,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    progress: Callable[[int, int], None] | None = None,
    wait: Callable[[str], None] | None = None,
) -> SweepResult:
    """Run every task of ``experiment`` and collect the metrics per cell.

    Parameters
    ----------
    experiment : Experiment
        The cells and their seeds.
    workers : int, optional
        Local processes (default: every core); 1 runs in this process.
    scheduler : str, optional
        ``tcp://HOST:PORT`` of a Dask scheduler to run on instead.
    progress : callable, optional
        Called with ``(runs done, runs)`` as runs complete.
    wait : callable, optional
        With a scheduler that has no worker: called once with a one-line message and the
        sweep waits for one. Without it the sweep fails after :data:`NO_WORKERS_TIMEOUT_S`.

    Raises
    ------
    ValueError
        ``workers`` is less than 1, or a scheduler is given without ``distributed``.
    NoWorkersError
        No worker connected to the scheduler in time (and no ``wait``).
    KeyboardInterrupt
        Interrupted: the queued runs are cancelled and the workers stopped; the note
        ``"N of M runs done"`` says how far the sweep got.
    """
    if workers is not None and workers < 1:
        raise ValueError(f"workers must be 1 or more, got {workers}")
    groups = group_tasks(experiment)
    total = sum(g.size for g in groups)
    done = [0]

    def counted(n: int, _total: int) -> None:
        done[0] = n
        if progress:
            progress(n, total)

    try:
        if scheduler is not None:
            outputs = _run_dask(groups, scheduler, counted, wait)
        else:
            outputs = _run_local(groups, workers or os.cpu_count() or 1, counted)
    except KeyboardInterrupt as exc:
        exc.add_note(f"{done[0]} of {total} runs done")
        raise
    by_key: dict[str, list[RunOutput]] = {}
    failures = []
    for out in outputs:
        if out.error is not None:
            failures.append((out.run_key, out.seed, out.error))
        else:
            by_key.setdefault(out.run_key, []).append(out)
    metrics, settling, coverage, guards = [], [], [], []
    traces: dict[str, pl.DataFrame] = {}
    for cell in experiment.cells:
        outs = sorted(by_key.get(cell.run_key, []), key=lambda o: o.seed)
        outs = [o for o in outs if o.seed in cell.seeds]
        for o in outs:
            metrics.append(
                with_cell_descriptors(o.metrics.drop(_descriptor_names(o.metrics)), cell)
            )
            settling.append(
                with_cell_descriptors(o.settling.drop(_descriptor_names(o.settling)), cell)
            )
            coverage.append(
                with_cell_descriptors(o.coverage.drop(_descriptor_names(o.coverage)), cell)
            )
            guards.append(
                {"cell": cell.key, "seed": o.seed, **{k: int(v) for k, v in o.guard.items()}}
            )
            if o.trace is not None:
                traces[cell.key] = with_cell_descriptors(
                    o.trace.drop(_descriptor_names(o.trace)), cell
                )
    return SweepResult(
        experiment=experiment,
        run_metrics=pl.concat(metrics, how="diagonal_relaxed") if metrics else pl.DataFrame(),
        settling=pl.concat(settling, how="diagonal_relaxed") if settling else pl.DataFrame(),
        traces=traces,
        failures=failures,
        guard=guard_frame(guards),
        coverage=pl.concat(coverage, how="diagonal_relaxed") if coverage else pl.DataFrame(),
    )


def guard_frame(guards: Sequence[dict[str, object]]) -> pl.DataFrame:
    """One row per (cell, seed) of the guard's counts; a refusal that a run never met counts
    0 there (the schema from every row: a late run may meet a refusal no earlier one did)."""
    if not guards:
        return pl.DataFrame()
    return pl.DataFrame(guards, infer_schema_length=None).fill_null(0)


def _descriptor_names(frame: pl.DataFrame) -> list[str]:
    from analysis.experiments import DESCRIPTOR_SCHEMA

    return [c for c in DESCRIPTOR_SCHEMA if c in frame.columns and c != "estimator"]


def _run_local(groups: Sequence[GroupTask], workers: int, progress) -> list[RunOutput]:
    outputs: list[RunOutput] = []
    total = sum(g.size for g in groups)
    if workers <= 1:
        for group in groups:
            outputs += run_group(group)
            if progress:
                progress(len(outputs), total)
        return outputs
    # spawn, not fork: polars' and OpenBLAS's thread pools do not survive a fork
    context = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(
        max_workers=workers,
        mp_context=context,
        initializer=_worker_ignores_interrupts,
    )
    try:
        # no interrupt while the pool starts a worker: one started but not yet known to the
        # pool could not be stopped; the largest groups first, so that no worker is left
        # with a long one at the end
        order = sorted(groups, key=lambda g: -g.size)
        with _interrupts_deferred():
            futures = [pool.submit(run_group, group) for group in order]
        outputs = _collect(futures, order, as_completed, progress)
    except BaseException:
        with _signals_ignored():
            _stop_pool(pool)
        raise
    pool.shutdown(wait=True)
    return outputs


def _worker_ignores_interrupts() -> None:
    """Pool initializer: a worker ignores SIGINT (the parent decides) and dies on SIGTERM."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    """Cancel the queued runs and terminate the worker processes (kill them if they linger)."""
    processes = list((pool._processes or {}).values())
    manager = pool._executor_manager_thread
    pool.shutdown(wait=False, cancel_futures=True)
    for p in processes:
        with contextlib.suppress(OSError, ValueError):
            p.terminate()
    deadline = time.monotonic() + WORKER_STOP_TIMEOUT_S
    for p in processes:
        with contextlib.suppress(OSError, ValueError, AssertionError):
            p.join(max(deadline - time.monotonic(), 0.0))
    for p in processes:
        with contextlib.suppress(OSError, ValueError, AssertionError):
            if p.exitcode is None:
                p.kill()
                p.join(WORKER_STOP_TIMEOUT_S)
    # the pool's own thread reaps the workers too: once it is done, every one is known dead
    if manager is not None:
        manager.join(WORKER_STOP_TIMEOUT_S)


@contextlib.contextmanager
def _interrupts_deferred() -> Iterator[None]:
    """SIGINT and SIGTERM received inside the block act when it ends (the main thread only).

    SIGINT is also blocked in this thread, so a worker started inside inherits it blocked
    (the mask is inherited, a handler is not): a Ctrl-C sent to the whole process group while
    the worker starts stays pending until :func:`_worker_ignores_interrupts` discards it.
    """
    received: list[int] = []

    def record(signum: int, frame: object) -> None:
        received.append(signum)

    try:
        previous = {s: signal.signal(s, record) for s in _STOP_SIGNALS}
    except ValueError:  # not the main thread: handlers cannot be set
        previous = {}
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)  # a pending SIGINT is recorded now
        for s, h in previous.items():
            signal.signal(s, h)
        if received:
            signal.raise_signal(received[0])


@contextlib.contextmanager
def _signals_ignored() -> Iterator[None]:
    """SIGINT and SIGTERM ignored inside the block (the main thread only), so a second Ctrl-C
    does not cut the stopping of the workers short."""
    try:
        previous = {s: signal.signal(s, signal.SIG_IGN) for s in _STOP_SIGNALS}
    except ValueError:  # not the main thread: handlers cannot be set
        previous = {}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def _collect(futures, groups, completed, progress) -> list[RunOutput]:
    """Results as they complete; a future that raised (a dead worker) fails its runs."""
    group_of = {id(f): g for f, g in zip(futures, groups, strict=True)}
    total = sum(g.size for g in groups)
    outputs: list[RunOutput] = []
    for fut in completed(futures):
        try:
            outputs += fut.result()
        except Exception as exc:  # noqa: BLE001 - a worker that died
            for task in group_of[id(fut)].runs:
                outputs.append(
                    RunOutput(
                        task.cell.run_key,
                        task.seed,
                        error=f"worker died: {type(exc).__name__}: {exc}",
                    )
                )
        if progress:
            progress(len(outputs), total)
    return outputs


def _run_dask(groups, scheduler: str, progress, wait) -> list[RunOutput]:
    try:
        from distributed import Client
        from distributed import as_completed as dask_completed
    except ImportError:
        raise ValueError(
            "--scheduler needs the cluster extra: pip install 'railsim[cluster]'"
        ) from None
    with Client(scheduler) as client:
        _wait_for_a_worker(client, scheduler, wait)
        futures = [client.submit(run_group, group, pure=False) for group in groups]
        try:
            return _collect(futures, groups, dask_completed, progress)
        except BaseException:
            with _signals_ignored(), contextlib.suppress(Exception):
                client.cancel(futures)
            raise


def _wait_for_a_worker(client, scheduler: str, wait) -> None:
    """Return once a worker is connected; without ``wait``, fail after the timeout."""
    if client.scheduler_info().get("workers"):
        return
    if wait is not None:
        wait(f"waiting for a worker to connect to scheduler {scheduler} (--wait)")
        client.wait_for_workers(1)
        return
    try:
        client.wait_for_workers(1, timeout=NO_WORKERS_TIMEOUT_S)
    except TimeoutError:
        raise NoWorkersError(
            f"scheduler {scheduler}: no workers connected after {NO_WORKERS_TIMEOUT_S:g} s; "
            "start workers or pass --wait"
        ) from None


def trace_arrays(trace: pl.DataFrame, wheelset: str, column: str) -> tuple[np.ndarray, np.ndarray]:
    rows = trace.filter(pl.col("wheelset") == wheelset).sort("t_s")
    return rows["t_s"].to_numpy(), rows[column].to_numpy()
