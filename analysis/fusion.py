"""The calibration runs of the fused estimator's interval scales (:mod:`estimators.fused`).

For each condition of ``analysis/experiments/envelope.toml`` without model mismatch (its
``structured-vff-bc`` cells: both variations, the three controllers), with seeds that are
neither the envelope's (100–102) nor the paper's (0–9), the run is simulated as the envelope
makes it (the self-tuning loop with ``structured-vff-bc``, or the cell's fixed controller),
and each member of ``"fused"`` (and the EKF's slow filter, ``"ekf-slow-walk"``) replays it,
told the run's sensor noise. Over the settled tails
(the last quarter of each constant segment, as the steady-state error and the coverage take
them) of every run and wheelset, :func:`estimators.fused.interval_scales` of each member's
(f11, f22, λ) at each noise level of the runs (0.3, 1 and 3 times the simulator's), and
:func:`estimators.fused.noise_law` through them, give the scales at ν = 1 and their
exponents::

    python -m analysis.fusion            # seeds 200-202, both cores; prints the scales

The envelope then judges the fused estimator on its own seeds.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from analysis.metrics import TAIL_FRACTION

#: The seeds of the calibration runs.
SEEDS = (200, 201, 202)
#: The estimators calibrated: the members of ``"fused"`` and their slow filters
#: (:mod:`estimators.fused`).
CALIBRATED = ("structured-vff-bc", "ekf", "ekf-slow-walk")
#: The experiment whose conditions the runs take.
ENVELOPE = os.path.join(os.path.dirname(__file__), "experiments", "envelope.toml")


def calibration_cells(path: str = ENVELOPE) -> list:
    """The cells whose runs calibrate: the envelope's ``structured-vff-bc`` cells without
    model mismatch."""
    from analysis import experiments

    exp = experiments.load_experiment(path)
    return [c for c in exp.cells if c.estimator == "structured-vff-bc" and not c.estimator_vehicle]


def settled(t_s: np.ndarray, variation: str, duration_s: float) -> np.ndarray:
    """(N,) whether each sample lies in a settled tail (``docs/metrics.md``)."""
    from railsim.scenarios import segments

    keep = np.zeros(len(t_s), dtype=bool)
    for start, end in segments(variation, duration_s):
        keep |= (t_s >= end - TAIL_FRACTION * (end - start)) & (t_s < end)
    return keep


#: The estimate columns of (f11, f22, λ) in the replay's table.
ESTIMATE_COLUMNS = ("f11_hat_N", "f22_hat_N", "conicity_hat")


def simulated_run(cell, seed: int):
    """``(result, streams, tail)``: the run of ``cell`` with ``seed`` as the envelope makes it
    (:func:`analysis.sweep._simulated`), its streams for a replay and (N,) its settled tails."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    from analysis import sweep
    from replay.engine import streams_of_run

    output, result = sweep._simulated(cell, seed, False)
    if result is None:
        raise RuntimeError(f"run {cell.key}/{seed} failed: {output.error}")
    tail = settled(result.t_s, result.settings.variation, result.settings.duration_s)
    return result, streams_of_run(result), tail


def replayed(result, streams, estimators: Sequence[str], vehicle=None):
    """The replay's table of ``estimators`` over ``streams``, told the run's sensor noise and
    assuming ``vehicle`` (default: the run's)."""
    from replay.engine import Replayer, ReplaySettings

    settings = ReplaySettings(
        estimators=tuple(estimators),
        vehicle=vehicle or result.settings.vehicle,
        sensor_noise=result.settings.noise,
    )
    return Replayer(settings, streams.wheelsets, streams.sample_rate_hz).feed(streams)[0]


def columns_of(table, name: str, wheelsets, columns: Sequence[str]) -> list[np.ndarray]:
    """Per wheelset, (N, k) ``columns`` of estimator ``name`` in a replay's table."""
    import polars as pl

    return [
        table.filter((pl.col("estimator") == name) & (pl.col("wheelset") == ws))
        .select(*columns)
        .to_numpy()
        for ws in wheelsets
    ]


def member_errors(task: tuple[int, int]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Errors and standard errors of each member over the settled tails of one run:
    member -> ((n, 3) estimate − truth, (n, 3) se), every wheelset stacked; and ``"level"``
    -> the run's noise level (:func:`estimators.fused.noise_level`)."""
    from estimators.base import STANDARD_ERROR_FIELDS
    from estimators.fused import noise_level

    index, seed = task
    result, streams, tail = simulated_run(calibration_cells()[index], seed)
    table = replayed(result, streams, CALIBRATED)
    out: dict = {"level": noise_level(result.settings.noise)}
    for name in CALIBRATED:
        est = columns_of(table, name, streams.wheelsets, ESTIMATE_COLUMNS)
        ses = columns_of(table, name, streams.wheelsets, STANDARD_ERROR_FIELDS)
        out[name] = (
            np.concatenate([(e - result.truth[:, i, :3])[tail] for i, e in enumerate(est)]),
            np.concatenate([s[tail] for s in ses]),
        )
    return out


def calibrate(seeds: Sequence[int] = SEEDS, workers: int = 2, progress=None) -> dict:
    """Member -> {"levels": (L,) the runs' noise levels, "scales": (L, 3) the interval scales
    of (f11, f22, λ) at each, "c": (3,) the noise law's scales at ν = 1, "gamma": (3,) its
    exponents} over the calibration runs."""
    from estimators.fused import interval_scales, noise_law

    tasks = [(i, s) for i in range(len(calibration_cells())) for s in seeds]
    runs = []
    with ProcessPoolExecutor(max_workers=workers) as pool:
        for k, run in enumerate(pool.map(member_errors, tasks), start=1):
            runs.append(run)
            if progress is not None:
                progress(k, len(tasks))
    levels = sorted({round(r["level"], 6) for r in runs})
    out = {}
    for name in CALIBRATED:
        scales = []
        for level in levels:
            at = [r for r in runs if round(r["level"], 6) == level]
            errors = np.concatenate([r[name][0] for r in at])
            ses = np.concatenate([r[name][1] for r in at])
            scales.append(interval_scales(errors, ses))
        c, gamma = noise_law(levels, np.array(scales))
        out[name] = {"levels": np.array(levels), "scales": np.array(scales), "c": c, "gamma": gamma}
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m analysis.fusion", description=__doc__)
    parser.add_argument("--seeds", type=int, nargs="+", default=list(SEEDS))
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args(argv)

    def progress(done: int, total: int) -> None:
        print(f"\r{done}/{total} runs", end="", file=sys.stderr, flush=True)

    fits = calibrate(args.seeds, args.workers, progress)
    print(file=sys.stderr)
    for name, fit in fits.items():
        for level, c in zip(fit["levels"], fit["scales"], strict=True):
            print(f"{name} at noise {level:g}: f11 {c[0]:.3f}, f22 {c[1]:.3f}, conicity {c[2]:.3f}")
        c, g = fit["c"], fit["gamma"]
        print(
            f"{name} law c nu^gamma: c f11 {c[0]:.3f}, f22 {c[1]:.3f}, conicity {c[2]:.3f}; "
            f"gamma f11 {g[0]:.3f}, f22 {g[1]:.3f}, conicity {g[2]:.3f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
