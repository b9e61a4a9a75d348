"""Under which conditions the paper's estimators reach the paper's accuracy.

In the paper's set-up (Model 1, LQR, random track, sensor noise) the estimators on (ψ̇, u)
leave the truth: the track moment enters the yaw equation as the torque does
(``docs/assumptions.md`` 4, ``docs/estimators.md`` section 9). This measurement takes the
paper's three estimators with the paper's settings (Table 4 cells of
``analysis/experiments/paper.toml``, thresholds mapped by :func:`analysis.sweep.estimator_options`)
and replays each over closed-loop runs (oracle LQR: the loop is stable whatever the estimate
and the estimator only observes) from the paper's set-up towards the easiest one: a probing
torque (:mod:`railsim.probe`) of growing amplitude, no sensor noise, no track. It writes
``conditions.md`` and ``conditions.csv``; run with
``python -m analysis.paper_conditions [--out DIR] [--seeds N] [--duration S]``.

Each estimator is fed the recorded yaw rate and the applied torque (probe included) of the
front wheelset, sample by sample from its initial guess, as a self-tuning controller would
feed it (``update_many``); the metrics are :func:`analysis.metrics.run_metrics` and
:func:`analysis.metrics.cell_metrics` (Λ_j over every sample, E_m over the seeds, the
steady-state error over the last quarter of each constant segment).
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl

import estimators
from analysis.experiments import paper_experiment
from analysis.metrics import TAIL_FRACTION, cell_metrics, run_metrics
from analysis.paper import paper_values
from analysis.sweep import estimator_options
from railsim.controllers import make_controller
from railsim.models import build_model
from railsim.params import (
    CONICITY_RANGE,
    F_WHEEL_RANGE_N,
    ContactParams,
    ProbeSettings,
    RunSettings,
    SensorNoise,
    TrackSettings,
)
from railsim.scenarios import segments
from railsim.simulate import simulate

#: Where the table goes by default.
OUT_DIR = Path("docs/results/paper")
#: The paper's three estimators, in the order of its Table 4.
ESTIMATORS = ("lse", "lae", "lae-vff")
VARIATIONS = ("A", "B")
#: How an estimator meets the steps of Variation A: run over the whole run from its initial
#: guess (as the paper), or restarted from it at each step (told when the truth changes).
MODES = ("run", "restarted")
#: The probe of every probed condition but the multisine one.
PROBE_KIND = "prbs"


@dataclass(frozen=True)
class Condition:
    """One set-up: the track, the sensor noise and the probe of the runs.

    Attributes
    ----------
    key : short name.
    track : the paper's random track (roughness 1e-8 m) or none (roughness 0).
    noise : the default sensor noise or none.
    probe_N_m : amplitude of the probing torque, or None for no probe.
    kind : the probe's kind.
    """

    key: str
    track: bool
    noise: bool
    probe_N_m: float | None
    kind: str = PROBE_KIND

    def describe(self) -> str:
        parts = [
            "track" if self.track else "no track",
            "sensor noise" if self.noise else "noise-free",
            f"{self.kind} ±{self.probe_N_m:g} N m" if self.probe_N_m else "no probe",
        ]
        return ", ".join(parts)

    def settings(self, variation: str, seed: int, duration_s: float) -> RunSettings:
        probe = None if self.probe_N_m is None else ProbeSettings(self.kind, self.probe_N_m)
        return RunSettings(
            model=1,
            variation=variation,
            duration_s=duration_s,
            seed=seed,
            track_settings=TrackSettings() if self.track else TrackSettings(roughness_m=0.0),
            noise=SensorNoise() if self.noise else SensorNoise.none(),
            probe=probe,
        )


#: From the paper's set-up to the easiest, in order.
CONDITIONS = (
    Condition("paper", track=True, noise=True, probe_N_m=None),
    *(Condition(f"probe-{a:g}", True, True, a) for a in (500.0, 1000.0, 2000.0, 5000.0, 1e4)),
    Condition("noise-free", track=True, noise=False, probe_N_m=None),
    Condition("noise-free-probe-2000", track=True, noise=False, probe_N_m=2000.0),
    Condition("no-track", track=False, noise=True, probe_N_m=None),
    Condition("no-track-probe-2000", track=False, noise=True, probe_N_m=2000.0),
    Condition("no-track-multisine-2000", False, True, 2000.0, kind="multisine"),
    Condition("no-track-probe-10000", track=False, noise=True, probe_N_m=1e4),
    Condition("no-track-noise-free-probe-2000", track=False, noise=False, probe_N_m=2000.0),
)


def paper_settings() -> dict[str, dict]:
    """Estimator -> registry settings of its Table 4 cell (Variation A; B has the same)."""
    cells = [c for c in paper_experiment().cells if c.table == "Table 4" and c.variation == "A"]
    return {c.estimator: estimator_options(c) for c in cells}


def open_loop_growth_per_s() -> float:
    """The largest real part of Model 1's open-loop eigenvalues over the corners of the
    paper's parameter ranges, 1/s (positive: the hunting mode is unstable without control)."""
    vehicle = RunSettings().vehicle
    growth = -np.inf
    for f, lam in itertools.product(F_WHEEL_RANGE_N, CONICITY_RANGE):
        plant = build_model(1, vehicle, (ContactParams.wheel(f, lam),))
        growth = max(growth, float(np.linalg.eigvals(plant.A).real.max()))
    return growth


#: The estimate fields, in the order of :class:`estimators.ContactEstimates`.
ESTIMATE_COLUMNS = ("f11_hat_N", "f22_hat_N", "f_wheel_hat_N", "conicity_hat", "valid")
#: The conditions whose constant segments are tabulated one by one.
SEGMENT_CONDITIONS = (
    "paper",
    "probe-10000",
    "no-track-probe-2000",
    "no-track-noise-free-probe-2000",
)


def _estimates(result, name: str, options: dict, restart_at: tuple[int, ...] = ()) -> pl.DataFrame:
    """The estimates of one estimator replayed over the front wheelset of a run; started
    afresh (from its initial guess) at each sample of ``restart_at`` too."""
    s = result.settings
    yaw_rate, torque = result.measured("front")[:, 2], result.u[:, 0]
    edges = [0, *restart_at, s.n_samples]
    parts = []
    for a, b in itertools.pairwise(edges):
        est = estimators.create(name, vehicle=s.vehicle, sample_rate_hz=s.sample_rate_hz, **options)
        out = est.update_many(yaw_rate[a:b], torque[a:b])
        parts.append(np.column_stack([np.asarray(v, dtype=float) for v in out]))
    values = np.concatenate(parts)
    return pl.DataFrame(
        {
            "t_s": result.t_s,
            "wheelset": "front",
            "estimator": name,
            **{c: values[:, j] for j, c in enumerate(ESTIMATE_COLUMNS)},
            "f11_N": result.truth[:, 0, 0],
            "f22_N": result.truth[:, 0, 1],
            "conicity": result.truth[:, 0, 2],
        }
    )


def segment_errors(run: pl.DataFrame, duration_s: float) -> pl.DataFrame:
    """Per estimator, mode and constant segment of Variation A: the MAPE of f_wheel and λ over
    the segment's settled tail (its last :data:`~analysis.metrics.TAIL_FRACTION`)."""
    rows = []
    for i, (a, b) in enumerate(segments("A", duration_s)):
        tail = run.filter(pl.col("t_s") >= b - TAIL_FRACTION * (b - a), pl.col("t_s") < b)
        f_true = (pl.col("f11_N") + pl.col("f22_N")) / 2
        rows.append(
            tail.group_by("estimator", "mode").agg(
                ((pl.col("f_wheel_hat_N") - f_true).abs() / f_true).mean().mul(100).alias("f"),
                ((pl.col("conicity_hat") - pl.col("conicity")).abs() / pl.col("conicity"))
                .mean()
                .mul(100)
                .alias("conicity"),
                pl.col("conicity").first().alias("true_conicity"),
                f_true.first().alias("true_f_wheel_N"),
                pl.lit(i + 1).alias("segment"),
            )
        )
    return pl.concat(rows)


def measure(seeds: int, duration_s: float) -> tuple[pl.DataFrame, pl.DataFrame, pl.DataFrame]:
    """(run metrics, run signals, segments): Λ_j and steady state per condition, variation,
    seed, estimator and parameter; per run the rms of the applied torque, of the probe and of
    the yaw rate, and each estimator's share of valid samples; and for the
    :data:`SEGMENT_CONDITIONS`, Variation A, the settled error of each constant segment, of the
    run-long estimator and of one restarted at each segment's start."""
    options = paper_settings()
    metrics, signals, per_segment = [], [], []
    starts = tuple(
        round(a * RunSettings().sample_rate_hz) for a, _ in segments("A", duration_s)[1:]
    )
    for cond, variation, seed in itertools.product(CONDITIONS, VARIATIONS, range(seeds)):
        result = simulate(cond.settings(variation, seed, duration_s), make_controller("oracle"))
        descriptors = {
            "run_id": pl.lit(f"{cond.key}/{variation}/{seed}"),
            "seed": pl.lit(seed),
            "condition": pl.lit(cond.key),
            "variation": pl.lit(variation),
            "duration_s": pl.lit(duration_s),
        }
        run = pl.concat([_estimates(result, name, options[name]) for name in ESTIMATORS])
        # Variation B has no step: restarted at none, the run-long estimator
        restart_at = starts if variation == "A" else ()
        restarted = pl.concat(
            [_estimates(result, name, options[name], restart_at) for name in ESTIMATORS]
        )
        both = pl.concat(
            [
                run.with_columns(mode=pl.lit("run"), **descriptors),
                restarted.with_columns(mode=pl.lit("restarted"), **descriptors),
            ]
        )
        metrics.append(run_metrics(both, keys=["condition", "variation", "mode"]))
        if cond.key in SEGMENT_CONDITIONS and variation == "A":
            per_segment.append(
                segment_errors(both, duration_s).with_columns(
                    condition=pl.lit(cond.key), seed=pl.lit(seed)
                )
            )
        valid = both.group_by("estimator", "mode").agg(pl.col("valid").mean().alias("valid_share"))
        signals.append(
            valid.with_columns(
                condition=pl.lit(cond.key),
                variation=pl.lit(variation),
                seed=pl.lit(seed),
                torque_rms_N_m=pl.lit(float(np.sqrt(np.mean(result.u[:, 0] ** 2)))),
                probe_rms_N_m=pl.lit(float(np.sqrt(np.mean(result.probe[:, 0] ** 2)))),
                yaw_rate_rms_rad_s=pl.lit(float(np.sqrt(np.mean(result.x[:, 2] ** 2)))),
            )
        )
    return pl.concat(metrics), pl.concat(signals), pl.concat(per_segment)


def table(run_metrics_df: pl.DataFrame, signals: pl.DataFrame) -> pl.DataFrame:
    """One row per condition, variation, estimator and parameter: our E_m and steady state
    beside the paper's Table 4, with the run signals averaged over the seeds."""
    ours = cell_metrics(run_metrics_df, keys=["condition", "variation", "mode"])
    paper = (
        paper_values()
        .filter(pl.col("table") == "Table 4")
        .select(
            "estimator",
            "variation",
            "parameter",
            pl.col("e_m_pct").alias("paper_e_m_pct"),
            pl.col("steady_state_pct").alias("paper_steady_state_pct"),
        )
    )
    per_run = signals.group_by("condition", "variation", "estimator", "mode").agg(
        pl.col("valid_share", "torque_rms_N_m", "probe_rms_N_m", "yaw_rate_rms_rad_s").mean()
    )
    order = pl.DataFrame(
        {"condition": [c.key for c in CONDITIONS], "order": range(len(CONDITIONS))}
    )
    described = pl.DataFrame(
        {"condition": [c.key for c in CONDITIONS], "set_up": [c.describe() for c in CONDITIONS]}
    )
    return (
        ours.join(paper, on=["estimator", "variation", "parameter"], how="left")
        .join(per_run, on=["condition", "variation", "estimator", "mode"], how="left")
        .join(order, on="condition")
        .join(described, on="condition")
        .with_columns(
            reaches_e_m=pl.col("e_m_pct") <= pl.col("paper_e_m_pct"),
            reaches_steady_state=pl.col("paper_steady_state_pct").is_null()
            | (pl.col("steady_state_pct") <= pl.col("paper_steady_state_pct")),
        )
        .with_columns(
            pl.col("reaches_e_m").fill_null(False),
            pl.col("reaches_steady_state").fill_null(False),
        )
        .sort("order", "estimator", "variation", "mode", "parameter")
    )


#: The criteria of :func:`first_reached`: name -> (variations, with the steady state).
CRITERIA = {
    "A_e_m": (("A",), False),
    "A_e_m_steady": (("A",), True),
    "B_e_m": (("B",), False),
    "both_e_m": (VARIATIONS, False),
    "both_e_m_steady": (VARIATIONS, True),
}


def first_reached(frame: pl.DataFrame) -> pl.DataFrame:
    """Per estimator and mode, the first condition (in :data:`CONDITIONS` order) that meets
    each of :data:`CRITERIA`: E_m of f_wheel and λ at most the paper's in the variations
    named, and, with the steady state, the steady-state errors too (where the paper gives
    them); None where no condition does."""
    hit = pl.col("reaches_e_m")
    out = []
    for name, mode in itertools.product(ESTIMATORS, MODES):
        rows = frame.filter(pl.col("estimator") == name, pl.col("mode") == mode)
        first: dict[str, object] = {"estimator": name, "mode": mode}
        for criterion, (variations, steady) in CRITERIA.items():
            ok = hit & pl.col("reaches_steady_state") if steady else hit
            met = (
                rows.filter(pl.col("variation").is_in(variations))
                .group_by("condition", "order")
                .agg(ok.all().alias("met"))
                .filter(pl.col("met"))
                .sort("order")
            )
            first[criterion] = met["condition"][0] if len(met) else None
        out.append(first)
    return pl.DataFrame(out)


def _num(v: float | None) -> str:
    if v is None or not np.isfinite(v):
        return "–"
    return f"{v:.1f}" if abs(v) < 1000 else f"{v:.3g}"


def markdown(
    frame: pl.DataFrame,
    first: pl.DataFrame,
    per_segment: pl.DataFrame,
    seeds: int,
    duration_s: float,
    growth: float,
    options: dict,
    elapsed_s: float,
) -> str:
    """The table as markdown, with how it was made."""
    order = pl.DataFrame(
        {"condition": [c.key for c in CONDITIONS], "order": range(len(CONDITIONS))}
    )
    lines = [
        "# The paper's estimators under easier conditions",
        "",
        "Written by `python -m analysis.paper_conditions` (do not edit; "
        f"{seeds} seeds × {duration_s:g} s × {len(CONDITIONS)} conditions × Variations A and B, "
        f"{elapsed_s:.0f} s on one core).",
        "",
        "Model 1 at 300 Hz, the oracle LQR (designed from the true parameters, so the loop is "
        "stable whatever the estimate and the estimators only observe). Each of the paper's "
        "estimators, with its Table 4 settings, is replayed over the front wheelset's recorded "
        "yaw rate and applied torque (probe included):",
        "",
    ]
    for name in ESTIMATORS:
        settings = ", ".join(f"{k} = {v:g}" for k, v in options[name].items())
        lines.append(f"- `{name}`: {settings}")
    lines += [
        "",
        "E_m is the mean over the seeds of the MAPE of every sample (from the initial guess at "
        "t = 0); the steady state is the MAPE over the last quarter of each constant segment "
        "(docs/metrics.md). The paper's numbers are its Table 4 (steady state for Variation A "
        "only). A PRBS probe is a maximal-length sequence, ±A, held for 1/60 s "
        "(`railsim.probe`). `valid` is the share of samples the estimator marks usable; the "
        "torque is the rms of the applied torque (probe included).",
        "",
        "There is no open-loop condition: without control the wheelset's hunting mode grows at "
        f"up to {growth:.1f} /s over the paper's parameter ranges (largest real part of Model "
        "1's eigenvalues at 83 m/s), so a run without a controller diverges within a second. "
        "The closest to the paper's set-up with a probe and no track is the last condition, "
        "the closed loop with no track, no noise and the probe.",
        "",
        "## First condition that reaches the paper's accuracy",
        "",
        "In the order of the conditions below. E_m: E_m of f_wheel and λ at most the paper's; "
        "+ steady: the steady-state errors too (Variation A, the only one the paper gives); "
        "A, B: in that variation; A and B: in both. `run`: the estimator over the whole run "
        "from its initial "
        "guess, as in the paper; `restarted`: the same estimator restarted from its initial "
        "guess at each step of Variation A (told when the truth changes; Variation B has no "
        "step, so it is the run-long estimator there).",
        "",
        "| estimator | mode | A: E_m | A: E_m + steady | B: E_m | A and B: E_m "
        "| A and B: E_m + steady |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in first.iter_rows(named=True):
        found = " | ".join(f"`{row[c]}`" if row[c] else "none" for c in CRITERIA)
        lines.append(f"| `{row['estimator']}` | {row['mode']} | {found} |")
    lines += ["", "## Conditions", ""]
    lines += ["| # | condition | set-up |", "|---|---|---|"]
    for i, cond in enumerate(CONDITIONS, 1):
        lines.append(f"| {i} | `{cond.key}` | {cond.describe()} |")
    lines += [
        "",
        "## E_m and steady-state error (%)",
        "",
        "The run-long estimator (`run`) as ours / the paper's; the estimator restarted at each "
        "step (`restarted`, Variation A) as ours. `valid` is the run-long estimator's.",
        "",
        "| condition | estimator | var. | E_m f_wheel | E_m λ | steady f_wheel | steady λ "
        "| restarted: E_m f_wheel | E_m λ | steady f_wheel | steady λ | valid "
        "| torque rms (N m) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    cells = {
        (r["condition"], r["estimator"], r["variation"], r["mode"], r["parameter"]): r
        for r in frame.iter_rows(named=True)
    }
    for cond, name, variation in itertools.product(CONDITIONS, ESTIMATORS, VARIATIONS):

        def cell(
            metric: str, mode: str, parameter: str, run: tuple = (cond.key, name, variation)
        ) -> float | None:
            return cells[(*run, mode, parameter)][metric]

        def pair(metric: str, parameter: str) -> str:
            ours, paper = cell(metric, "run", parameter), cell(f"paper_{metric}", "run", parameter)
            return f"{_num(ours)} / {_num(paper)}"

        restarted = " | ".join(
            _num(cell(metric, "restarted", parameter))
            for metric in ("e_m_pct", "steady_state_pct")
            for parameter in ("f_wheel", "conicity")
        )
        lines.append(
            f"| `{cond.key}` | `{name}` | {variation} "
            f"| {pair('e_m_pct', 'f_wheel')} | {pair('e_m_pct', 'conicity')} "
            f"| {pair('steady_state_pct', 'f_wheel')} | {pair('steady_state_pct', 'conicity')} "
            f"| {restarted} | {cell('valid_share', 'run', 'f_wheel'):.2f} "
            f"| {cell('torque_rms_N_m', 'run', 'f_wheel'):.0f} |"
        )
    lines += [
        "",
        "## Per segment, Variation A",
        "",
        "The error over the settled tail (last quarter) of each constant segment, mean over the "
        "seeds, %, of the estimator run over the whole run (as above) and of the same "
        "estimator restarted from its initial guess at each segment's start (told when the "
        "truth steps): whether the excitation suffices on a segment, and whether the "
        "estimator follows the steps. With γ = μ^T and μ = 0.99 per second an estimator "
        "weighs the data of 30 s ago by 0.74.",
        "",
        "| condition | estimator | segment | true f_wheel (MN) | true λ | f_wheel | λ "
        "| f_wheel, restarted | λ, restarted |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    seg = (
        per_segment.group_by("condition", "mode", "estimator", "segment")
        .agg(pl.col("f", "conicity", "true_f_wheel_N", "true_conicity").mean())
        .pivot(
            on="mode",
            index=["condition", "estimator", "segment", "true_f_wheel_N", "true_conicity"],
            values=["f", "conicity"],
        )
        .join(order, on="condition")
        .sort("order", "estimator", "segment")
    )
    for r in seg.iter_rows(named=True):
        lines.append(
            f"| `{r['condition']}` | `{r['estimator']}` | {r['segment']} "
            f"| {r['true_f_wheel_N'] / 1e6:.1f} | {r['true_conicity']:.2f} "
            f"| {_num(r['f_run'])} | {_num(r['conicity_run'])} "
            f"| {_num(r['f_restarted'])} | {_num(r['conicity_restarted'])} |"
        )
    lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m analysis.paper_conditions")
    parser.add_argument("--out", type=Path, default=OUT_DIR, help="directory of the outputs")
    parser.add_argument("--seeds", type=int, default=3, help="seeds per condition (0, 1, ...)")
    parser.add_argument("--duration", type=float, default=120.0, metavar="SECONDS")
    args = parser.parse_args(argv)
    if args.seeds < 1:
        parser.error(f"--seeds must be 1 or more, got {args.seeds}")
    start = time.perf_counter()
    metrics, signals, per_segment = measure(args.seeds, args.duration)
    frame = table(metrics, signals)
    first = first_reached(frame)
    elapsed = time.perf_counter() - start
    args.out.mkdir(parents=True, exist_ok=True)
    frame.drop("order").write_csv(args.out / "conditions.csv")
    text = markdown(
        frame,
        first,
        per_segment,
        args.seeds,
        args.duration,
        open_loop_growth_per_s(),
        paper_settings(),
        elapsed,
    )
    (args.out / "conditions.md").write_text(text)
    print(f"wrote {args.out / 'conditions.md'} and conditions.csv in {elapsed:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
