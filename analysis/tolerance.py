"""The runs that measure how far each assumed vehicle parameter moves the estimates: the
sensitivities of :data:`estimators.tolerance.SENSITIVITIES`.

For the envelope's default condition (Model 1, straight track) and its Model 2 curve (both
variations), with seeds that are neither the envelope's (100–102) nor the paper's (0–9),
the run is simulated as the envelope makes it (the self-tuning loop with
``structured-vff-bc``), and each estimator of :data:`MEASURED` replays it twice per vehicle
parameter of :data:`estimators.tolerance.SENSITIVITIES`: assuming the parameter 5 % high and
5 % low, beside the replay that assumes the plant's vehicle. Over the settled tails (the last
quarter of each constant segment, as the steady-state error and the coverage take them)::

    s = log(θ̂_assumed / θ̂_plant) / log(p̂ / p)

per sample, parameter θ ∈ (f11, f22, λ) and vehicle parameter p: the elasticity of the
estimate in the assumed value. Printed: its median and its 95th percentile of |s| per
estimator, and the largest of those percentiles over the estimators — the number the
interval takes (:mod:`estimators.tolerance`)::

    python -m analysis.tolerance          # seeds 200-202, both cores; prints the table

Half gauge and rolling radius have exact elasticities (−2, 0, 1 and 0, 0, 1: the plant with
the assumed value and the contact parameters so changed gives the same measurements); the
runs check them.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from analysis.fusion import ENVELOPE, ESTIMATE_COLUMNS, columns_of, replayed, simulated_run

#: The seeds of the runs.
SEEDS = (200, 201, 202)
#: The estimators measured: the fused estimator, its members and slow filter, and the
#: structured estimator without bias compensation.
MEASURED = ("fused", "structured-vff-bc", "ekf", "ekf-slow-walk", "structured-vff-fast")
#: The relative change of the assumed parameter (both signs).
CHANGE = 0.05
#: The conditions of the envelope's ``structured-vff-bc`` cells the runs take.
CONDITIONS = ("defaults", "model = 2, track = curved")


def measured_cells(path: str = ENVELOPE) -> list:
    """The envelope's ``structured-vff-bc`` cells of :data:`CONDITIONS` (both variations)."""
    from analysis import experiments

    exp = experiments.load_experiment(path)
    return [
        c
        for c in exp.cells
        if c.estimator == "structured-vff-bc"
        and not c.estimator_vehicle
        and c.conditions() in CONDITIONS
    ]


def elasticities(task: tuple[int, int]) -> dict[tuple[str, str], np.ndarray]:
    """(estimator, vehicle key) -> (n, 3) elasticities of (f11, f22, λ) over the settled
    tails of one run, every wheelset and both signs of the change stacked."""
    from analysis.experiments import assumed_vehicle
    from estimators.tolerance import SENSITIVITIES

    index, seed = task
    result, streams, tail = simulated_run(measured_cells()[index], seed)
    plant = result.settings.vehicle

    def estimates(vehicle) -> dict[str, np.ndarray]:
        table = replayed(result, streams, MEASURED, vehicle)
        return {
            name: np.concatenate(
                [e[tail] for e in columns_of(table, name, streams.wheelsets, ESTIMATE_COLUMNS)]
            )
            for name in MEASURED
        }

    nominal = estimates(plant)
    out: dict[tuple[str, str], list[np.ndarray]] = {}
    for key in SENSITIVITIES:
        for sign in (1.0, -1.0):
            changed = estimates(assumed_vehicle(plant, ((key, f"{100 * sign * CHANGE:+g}%"),)))
            for name in MEASURED:
                with np.errstate(divide="ignore", invalid="ignore"):
                    s = np.log(changed[name] / nominal[name]) / np.log1p(sign * CHANGE)
                out.setdefault((name, key), []).append(s)
    return {k: np.concatenate(v) for k, v in out.items()}


def measure(seeds: Sequence[int] = SEEDS, workers: int = 2, progress=None) -> dict:
    """(estimator, vehicle key) -> {"median": (3,), "p95": (3,) of |s|} over the runs, and
    (None, vehicle key) -> {"p95": (3,) the largest over the estimators}."""
    tasks = [(i, s) for i in range(len(measured_cells())) for s in seeds]
    runs = []
    with ProcessPoolExecutor(max_workers=workers) as pool:
        for k, run in enumerate(pool.map(elasticities, tasks), start=1):
            runs.append(run)
            if progress is not None:
                progress(k, len(tasks))
    out: dict = {}
    for name, key in runs[0]:
        s = np.concatenate([r[(name, key)] for r in runs])
        s = s[np.isfinite(s).all(axis=1)]
        out[(name, key)] = {
            "median": np.median(s, axis=0),
            "p95": np.percentile(np.abs(s), 95.0, axis=0),
        }
    for key in {k for _, k in out}:
        out[(None, key)] = {
            "p95": np.max([v["p95"] for (n, k), v in out.items() if k == key and n], axis=0)
        }
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m analysis.tolerance", description=__doc__)
    parser.add_argument("--seeds", type=int, nargs="+", default=list(SEEDS))
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args(argv)

    def progress(done: int, total: int) -> None:
        print(f"\r{done}/{total} runs", end="", file=sys.stderr, flush=True)

    fits = measure(args.seeds, args.workers, progress)
    print(file=sys.stderr)
    keys = sorted({k for _, k in fits})
    for key in keys:
        for name in (*MEASURED, None):
            fit = fits[(name, key)]
            label = name or "largest"
            median = (
                "" if name is None else " median " + " ".join(f"{v:+.3f}" for v in fit["median"])
            )
            p95 = " ".join(f"{v:.3f}" for v in fit["p95"])
            print(f"{key} {label}:{median} |s| p95 {p95}  (f11 f22 conicity)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
