"""``railsim report paper`` and ``railsim sweep``: tables, CSV, parquet and figures in a folder."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from pathlib import Path

import polars as pl

from analysis.control_metrics import control_figure, control_markdown
from analysis.experiments import Experiment
from analysis.metrics import cell_metrics
from analysis.paper import paper_values
from analysis.sweep import SweepResult, run_sweep, unique_tasks
from analysis.tables import (
    coverage_frame,
    coverage_markdown,
    identifiability_markdown,
    side_by_side,
    summary_csv_frame,
    tables_markdown,
)
from railsim.outputs import write_parquet


def with_runs(
    experiment: Experiment, runs: int | None, duration_s: float | None = None
) -> Experiment:
    """The experiment with m = ``runs`` seeds (0 … runs−1) and optionally another run length."""
    cells = []
    for c in experiment.cells:
        changes = {}
        if runs is not None:
            changes["seeds"] = tuple(range(runs))
        if duration_s is not None:
            changes["duration_s"] = duration_s
        cells.append(dataclasses.replace(c, **changes))
    return dataclasses.replace(experiment, cells=tuple(cells))


def write_report(
    experiment: Experiment,
    out_dir: str | Path,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    progress: Callable[[int, int], None] | None = None,
    compare_paper: bool = True,
    wait: Callable[[str], None] | None = None,
) -> dict[str, object]:
    """Run the sweep and write ``tables.md``, ``summary.csv``, per-run metrics and figures.

    The report is written into ``out_dir + ".tmp"`` and renamed to ``out_dir`` when complete
    (an existing ``out_dir`` is replaced then): a report folder is complete or absent, and a
    failure or an interrupt leaves what was at ``out_dir`` as it was. An interrupt
    (``KeyboardInterrupt``) goes on with notes saying how many runs were done and what was
    kept (``"3 of 40 runs done"``, ``"nothing written, report as it was"``). ``wait`` is
    :func:`analysis.sweep.run_sweep`'s."""
    from railsim.outputs import AtomicOutput

    swept = False
    start = time.perf_counter()
    try:
        with AtomicOutput(out_dir, directory=True) as folder:
            sweep = run_sweep(
                experiment, workers=workers, scheduler=scheduler, progress=progress, wait=wait
            )
            swept = True
            elapsed = time.perf_counter() - start
            partial = Path(folder.partial)
            written = write_outputs(sweep, partial, compare_paper=compare_paper, elapsed_s=elapsed)
    except KeyboardInterrupt as exc:
        runs = len(unique_tasks(experiment)) if swept else None
        _note_what_was_kept(exc, runs=runs)
        raise
    written = [Path(out_dir) / p.relative_to(partial) for p in written]
    return {"elapsed_s": elapsed, "failures": sweep.failures, "written": written, "sweep": sweep}


def _note_what_was_kept(exc: KeyboardInterrupt, runs: int | None) -> None:
    """The runs done (all ``runs`` when it was writing), first among the interrupt's notes
    (:class:`~railsim.outputs.AtomicOutput` notes what was kept)."""
    notes = getattr(exc, "__notes__", None)
    if notes is None:
        exc.__notes__ = notes = []
    if runs is not None:
        notes.insert(0, f"{runs} of {runs} runs done")


def write_outputs(
    sweep: SweepResult, out: Path, *, compare_paper: bool, elapsed_s: float
) -> list[Path]:
    written: list[Path] = []
    if sweep.run_metrics.is_empty():
        raise RuntimeError(
            "every run failed: "
            + "; ".join(f"{k}/{s}: {e.splitlines()[-1]}" for k, s, e in sweep.failures)
        )
    runs = sweep.run_metrics
    for name, frame in (("run_metrics", runs), ("settling", sweep.settling)):
        frame.write_csv(out / f"{name}.csv")
        write_parquet(frame, out / f"{name}.parquet")
        written += [out / f"{name}.csv", out / f"{name}.parquet"]
    if not sweep.guard.is_empty():
        sweep.guard.write_csv(out / "guard.csv")
        written.append(out / "guard.csv")
    if not sweep.coverage.is_empty():
        write_parquet(sweep.coverage, out / "coverage_runs.parquet")
        written.append(out / "coverage_runs.parquet")
    written += write_tables(
        runs,
        out,
        name=sweep.experiment.name,
        elapsed_s=elapsed_s,
        failures=sweep.failures,
        compare_paper=compare_paper,
        coverage=sweep.coverage,
    )
    from analysis.figures import (
        beyond_figures,
        coverage_figure,
        degradation_figure,
        envelope_figures,
        estimate_figures,
        profile_figure,
    )

    written.append(profile_figure(out / "figure3_profiles.png"))
    written += estimate_figures(sweep, out)
    written += beyond_figures(sweep, out)
    # the noise levels of an envelope sit beside its other conditions: its heat maps show them
    envelope_tables = [c.table for c in sweep.experiment.cells if c.is_envelope]
    noise = degradation_figure(runs.filter(~pl.col("table").is_in(envelope_tables)), out)
    if noise is not None:
        written.append(noise)
    control = control_figure(runs, out / "control.png")
    if control is not None:
        written.append(control)
    envelope = envelope_figures(runs, sweep.experiment, out)
    if envelope:
        written += envelope + write_envelope_table(
            runs, sweep.experiment, out, coverage=sweep.coverage
        )
        calibration = coverage_figure(sweep.coverage, sweep.experiment, out)
        if calibration is not None:
            written.append(calibration)
    return written


def write_envelope_table(
    runs: pl.DataFrame,
    experiment: Experiment,
    out: Path,
    coverage: pl.DataFrame | None = None,
) -> list[Path]:
    """``envelope.csv`` (:func:`analysis.figures.envelope_stats`) and ``envelope.md``: per
    estimator, a row per condition with E_m (%) of f_wheel and λ in Variations A and B; then,
    given the per-run interval ``coverage``, the calibration section of the envelope's cells
    (:func:`envelope_coverage_lines`)."""
    from analysis.figures import ENVELOPE_COLUMNS, envelope_stats

    stats = envelope_stats(runs, experiment)
    stats.drop("order").write_csv(out / "envelope.csv")
    lines = [
        f"# {experiment.name}: E_m over the operating envelope",
        "",
        "E_m in %: the mean of Λ_j over the seeds (and Model 2's wheelsets), min–max in "
        "brackets. Definitions: docs/metrics.md.",
    ]
    wide = stats.with_columns(
        pl.format(
            "{} ({}–{})",
            *(pl.col(c).round_sig_figs(3) for c in ("e_m_pct", "e_m_min_pct", "e_m_max_pct")),
        ).alias("text"),
        (pl.col("parameter") + " " + pl.col("variation")).alias("column"),
    ).pivot("column", index=["estimator", "order", "condition"], values="text")
    columns = [f"{p} {v}" for p, v, _ in ENVELOPE_COLUMNS]
    for estimator in wide["estimator"].unique(maintain_order=True):
        rows = wide.filter(pl.col("estimator") == estimator).sort("order")
        lines += ["", f"## {estimator}", "", "| condition | " + " | ".join(columns) + " |"]
        lines.append("|---" * (len(columns) + 1) + "|")
        for r in rows.iter_rows(named=True):
            cells = [r.get(c) or "—" for c in columns]
            lines.append(f"| {r['condition']} | " + " | ".join(cells) + " |")
    if coverage is not None and not coverage.is_empty():
        lines += envelope_coverage_lines(coverage, experiment)
    (out / "envelope.md").write_text("\n".join(lines) + "\n")
    return [out / "envelope.csv", out / "envelope.md"]


def envelope_coverage_lines(coverage: pl.DataFrame, experiment: Experiment) -> list[str]:
    """The envelope's calibration section: per estimator with standard errors, a row per
    condition (as the E_m tables) with the interval coverage (%) of f11, f22 and λ in each
    variation (:func:`analysis.tables.coverage_frame`: pooled over runs and wheelsets, their
    range in brackets); none when no estimator has standard errors."""
    from analysis.figures import envelope_labels
    from analysis.tables import COVERAGE_TARGET_PCT, coverage_frame

    frame = coverage_frame(coverage)
    if frame.is_empty():
        return []
    frame = frame.join(envelope_labels(experiment), on="cell").filter(
        pl.col("coverage_pct").is_not_null()
    )
    if frame.is_empty():
        return []
    names = {"f11": "f11", "f22": "f22", "conicity": "λ"}
    wide = frame.with_columns(
        pl.format(
            "{} ({}–{})",
            *(pl.col(c).round(1) for c in ("coverage_pct", "run_min_pct", "run_max_pct")),
        ).alias("text"),
        (pl.col("parameter").replace(names) + " " + pl.col("variation")).alias("column"),
    ).pivot("column", index=["estimator", "order", "condition"], values="text")
    variations = sorted(frame["variation"].unique())
    columns = [f"{p} {v}" for v in variations for p in names.values()]
    lo, hi = COVERAGE_TARGET_PCT
    lines = [
        "",
        "## Calibration: interval coverage",
        "",
        "Share (%) of the settled samples (the tail of each constant segment, as for the "
        "steady-state error) whose 95 % interval estimate ± 1.96 se covers the truth, pooled "
        f"over the seeds and wheelsets (their range in brackets); target {lo:g}–{hi:g} %. "
        "Below, the standard errors are too small (or the estimate biased); above, too large. "
        "Estimators without standard errors are left out. Definitions: docs/metrics.md.",
    ]
    for estimator in wide["estimator"].unique(maintain_order=True):
        rows = wide.filter(pl.col("estimator") == estimator).sort("order")
        lines += ["", f"### {estimator}", "", "| condition | " + " | ".join(columns) + " |"]
        lines.append("|---" * (len(columns) + 1) + "|")
        for r in rows.iter_rows(named=True):
            lines.append(
                f"| {r['condition']} | " + " | ".join(r.get(c) or "—" for c in columns) + " |"
            )
    return lines


def write_tables(
    runs: pl.DataFrame,
    out: Path,
    *,
    name: str,
    elapsed_s: float,
    failures: list[tuple[str, int, str]] = (),
    compare_paper: bool = True,
    coverage: pl.DataFrame | None = None,
) -> list[Path]:
    """``summary.csv`` and ``tables.md`` from the per-run metrics (``run_metrics.parquet`` of
    a finished sweep can be rendered again with this); given the per-run interval
    ``coverage`` (:attr:`analysis.sweep.SweepResult.coverage`, ``coverage_runs.parquet``),
    ``coverage.csv`` (:func:`analysis.tables.coverage_frame`) and a calibration section."""
    cells = cell_metrics(runs)
    # the paper's rows of the tables this sweep has cells in (all of them for `report paper`)
    tables = runs.get_column("table").unique().to_list()
    paper = paper_values().filter(pl.col("table").is_in(tables))
    both = side_by_side(cells, paper if compare_paper else paper.clear())
    summary_csv_frame(both).write_csv(out / "summary.csv")
    header = [
        f"# {name}: this project beside the paper",
        "",
        f"{runs['run_id'].n_unique()} runs, wall time {elapsed_s:.1f} s. E_m and steady-state "
        "error in %, difference in percentage points (ours − paper). Definitions: "
        "docs/metrics.md.",
        "",
    ]
    if failures:
        header += (
            ["## Failed runs", ""]
            + [f"- `{k}` seed {s}: {e.splitlines()[-1]}" for k, s, e in failures]
            + [""]
        )
    identifiability = identifiability_markdown(runs)
    control = control_markdown(runs)
    written = [out / "summary.csv", out / "tables.md"]
    calibration = ""
    if coverage is not None and not coverage.is_empty():
        coverage_frame(coverage).write_csv(out / "coverage.csv")
        written.append(out / "coverage.csv")
        calibration = coverage_markdown(coverage)
    (out / "tables.md").write_text(
        "\n".join(header)
        + "\n"
        + tables_markdown(both)
        + (f"\n{identifiability}\n" if identifiability else "")
        + (f"\n{control}\n" if control else "")
        + (f"\n{calibration}\n" if calibration else "")
    )
    return written
