"""Sweeps: every (cell, seed) of an experiment as one closed-loop self-tuning run.

A run is the simulation of the cell's model, variation and track with the self-tuning LQR
driven by the estimator under test (as in the paper), kept in memory; the worker returns only
its metrics (and, for the cell's first seed, a thinned trace for the figures). Runs are
independent and deterministic in (cell, seed), so the results are the same whatever the
executor and the number of workers: a local process pool (default, every core) or a Dask
distributed cluster (``scheduler="tcp://HOST:PORT"``, the ``railsim[cluster]`` extra).

An interrupt (Ctrl-C, SIGTERM: a ``KeyboardInterrupt`` in the main thread) stops a sweep
within a couple of seconds: the queued runs are cancelled, the pool's worker processes are
terminated and joined (the workers ignore SIGINT, so only the parent decides), and the
interrupt goes on with a note of how many runs were done.
"""

from __future__ import annotations

import contextlib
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
from analysis.metrics import IDENTIFIABILITY_COLUMNS, run_metrics, settling_times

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
    """What one run gives back: its metrics, settling times and maybe a thinned trace."""

    run_key: str
    seed: int
    metrics: pl.DataFrame | None = None
    settling: pl.DataFrame | None = None
    trace: pl.DataFrame | None = None
    error: str | None = None
    guard: dict[str, int] = field(default_factory=dict)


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


def estimates_frame(result, estimator: str) -> pl.DataFrame:
    """The tidy estimates table of one in-memory run (all wheelsets)."""
    frames = []
    for i, ws in enumerate(result.settings.wheelsets):
        est = result.records[f"/{ws}/estimate"]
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
                }
            )
        )
    return pl.concat(frames)


def identifiability_frame(controller, wheelsets) -> pl.DataFrame:
    """Per wheelset, the median and 95th percentile of the estimator's condition number and
    the median of its smallest information eigenvalue over the run's re-design samples
    (:meth:`estimators.lanes.EstimatorBank.diagnostics`; null for a variant without
    diagnostics)."""

    values = np.array([d for _, d in controller.identifiability], dtype=float)
    values = values.reshape(-1, len(wheelsets), 2)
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


def run_task(task: RunTask, keep_trace: bool = False) -> RunOutput:
    """Simulate one (cell, seed) and measure it; never raises (the error is returned)."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    cell, seed = task.cell, task.seed
    try:
        from estimators.lanes import DEFAULT_REDESIGN_HZ
        from estimators.selftuning import SelfTuningLqr
        from railsim.params import RunSettings, SensorNoise
        from railsim.simulate import simulate

        settings = RunSettings(
            model=cell.model,
            variation=cell.variation,
            track=cell.track,
            duration_s=cell.duration_s,
            seed=seed,
            sample_rate_hz=cell.fs_hz,
            internal_rate_hz=cell.fs_hz * 10,
            noise=SensorNoise.scaled(cell.noise_scale),
        )
        controller = SelfTuningLqr(
            estimator=cell.estimator,
            redesign_hz=cell.redesign_hz or DEFAULT_REDESIGN_HZ,
            estimator_options=estimator_options(cell),
        )
        result = simulate(settings, controller)
        frame = estimates_frame(result, cell.estimator).with_columns(
            pl.lit(f"{cell.run_key}/{seed}").alias("run_id"), pl.lit(seed).alias("seed")
        )
        frame = with_cell_descriptors(frame, cell)
        metrics = (
            run_metrics(frame)
            .join(identifiability_frame(controller, settings.wheelsets), on="wheelset", how="left")
            .join(control_metrics(result), on="wheelset", how="left")
        )
        settling = settling_times(frame)
        trace = frame.gather_every(TRACE_EVERY) if keep_trace else None
        guard = dict(controller.guard.refusals)
        guard["accepted"] = controller.guard.accepted
        guard["not_ready"] = controller.scheduler.not_ready
        return RunOutput(cell.run_key, seed, metrics, settling, trace, guard=guard)
    except Exception:  # noqa: BLE001 - a failed run is reported, the sweep goes on
        return RunOutput(cell.run_key, seed, error=traceback.format_exc(limit=3).strip())


def _run_traced(task: RunTask) -> RunOutput:
    return run_task(task, keep_trace=True)


@dataclass
class SweepResult:
    """Per-run metrics of every cell (cells sharing runs share rows), and what failed."""

    experiment: Experiment
    run_metrics: pl.DataFrame
    settling: pl.DataFrame
    traces: dict[str, pl.DataFrame]
    failures: list[tuple[str, int, str]]
    guard: pl.DataFrame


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
    tasks = unique_tasks(experiment)
    first_seed = {c.run_key: c.seeds[0] for c in experiment.cells}
    traced = [t.seed == first_seed[t.cell.run_key] for t in tasks]
    done = [0]

    def counted(n: int, total: int) -> None:
        done[0] = n
        if progress:
            progress(n, total)

    try:
        if scheduler is not None:
            outputs = _run_dask(tasks, traced, scheduler, counted, wait)
        else:
            outputs = _run_local(tasks, traced, workers or os.cpu_count() or 1, counted)
    except KeyboardInterrupt as exc:
        exc.add_note(f"{done[0]} of {len(tasks)} runs done")
        raise
    by_key: dict[str, list[RunOutput]] = {}
    failures = []
    for out in outputs:
        if out.error is not None:
            failures.append((out.run_key, out.seed, out.error))
        else:
            by_key.setdefault(out.run_key, []).append(out)
    metrics, settling, guards = [], [], []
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
        guard=pl.DataFrame(guards).fill_null(0) if guards else pl.DataFrame(),
    )


def _descriptor_names(frame: pl.DataFrame) -> list[str]:
    from analysis.experiments import DESCRIPTOR_SCHEMA

    return [c for c in DESCRIPTOR_SCHEMA if c in frame.columns and c != "estimator"]


def _run_local(
    tasks: Sequence[RunTask], traced: Sequence[bool], workers: int, progress
) -> list[RunOutput]:
    outputs: list[RunOutput] = []
    if workers <= 1:
        for i, (task, tr) in enumerate(zip(tasks, traced, strict=True)):
            outputs.append(run_task(task, keep_trace=tr))
            if progress:
                progress(i + 1, len(tasks))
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
        # pool could not be stopped
        with _interrupts_deferred():
            futures = [
                pool.submit(_run_traced if tr else run_task, task)
                for task, tr in zip(tasks, traced, strict=True)
            ]
        outputs = _collect(futures, tasks, as_completed, progress)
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


def _collect(futures, tasks, completed, progress) -> list[RunOutput]:
    """Results as they complete; a future that raised (a dead worker) becomes a failed run."""
    task_of = {id(f): t for f, t in zip(futures, tasks, strict=True)}
    outputs: list[RunOutput] = []
    for done, fut in enumerate(completed(futures), 1):
        try:
            outputs.append(fut.result())
        except Exception as exc:  # noqa: BLE001 - a worker that died
            task = task_of[id(fut)]
            outputs.append(
                RunOutput(
                    task.cell.run_key, task.seed, error=f"worker died: {type(exc).__name__}: {exc}"
                )
            )
        if progress:
            progress(done, len(tasks))
    return outputs


def _run_dask(tasks, traced, scheduler: str, progress, wait) -> list[RunOutput]:
    try:
        from distributed import Client
        from distributed import as_completed as dask_completed
    except ImportError:
        raise ValueError(
            "--scheduler needs the cluster extra: pip install 'railsim[cluster]'"
        ) from None
    with Client(scheduler) as client:
        _wait_for_a_worker(client, scheduler, wait)
        futures = [
            client.submit(_run_traced if tr else run_task, task, pure=False)
            for task, tr in zip(tasks, traced, strict=True)
        ]
        try:
            return _collect(futures, tasks, dask_completed, progress)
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
