"""Figures of a sweep: Figure 3 (profiles), Figures 4–6 style estimates against truth, the
noise degradation and the operating-envelope heat maps."""

from __future__ import annotations

from pathlib import Path

import polars as pl

from analysis.experiments import Experiment
from analysis.sweep import SweepResult, trace_arrays

PARAMS = (
    ("f_wheel_hat_N", "f11_N", 1e-6, r"$\hat f_{wheel}$ (MN)"),
    ("conicity_hat", "conicity", 1.0, r"$\hat\lambda$ (–)"),
)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def profile_figure(path: Path) -> Path:
    """Figure 3 as reconstructed (railsim.scenarios)."""
    from railsim.plots import plot_scenarios

    plot_scenarios(path)
    return path


def plot_traces(path: Path, title: str, traces: list[tuple[str, pl.DataFrame, str]]) -> Path:
    """Estimates of f_wheel and λ against truth, one line per (label, trace, wheelset)."""
    plt = _pyplot()
    fig, axes = plt.subplots(2, 1, figsize=(10, 6.5), sharex=True, constrained_layout=True)
    truth_drawn = False
    for label, trace, ws in traces:
        for ax, (est, truth, scale, ylabel) in zip(axes, PARAMS, strict=True):
            t, y = trace_arrays(trace, ws, est)
            ax.plot(t, y * scale, label=label, linewidth=1.0)
            ax.set_ylabel(ylabel)
            if not truth_drawn:
                tt, yt = trace_arrays(trace, ws, truth)
                ax.plot(tt, yt * scale, color="k", linewidth=2.0, label="truth")
        truth_drawn = True
    axes[0].set_ylim(0, 15)
    axes[1].set_ylim(0, 1.0)
    for ax in axes:
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8, ncol=2)
    axes[1].set_xlabel("time t (s)")
    fig.suptitle(title)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def estimate_figures(sweep: SweepResult, out: Path) -> list[Path]:
    """Figures 4 and 5 (Table 4 cells, Variation A and B) and 6 (Table 5 cells)."""
    cells = sweep.experiment.cells
    written = []
    for number, variation in ((4, "A"), (5, "B")):
        chosen = [c for c in cells if c.table == "Table 4" and c.variation == variation]
        traces = [
            (c.estimator, sweep.traces[c.key], "front") for c in chosen if c.key in sweep.traces
        ]
        if traces:
            written.append(
                plot_traces(
                    out / f"figure{number}_table4_variation_{variation}.png",
                    f"Figure {number} style: LSE, LAE and LAE+VFF, straight track, "
                    f"Variation {variation} (seed {chosen[0].seeds[0]})",
                    traces,
                )
            )
    chosen = [c for c in cells if c.table == "Table 5"]
    traces = []
    for c in chosen:
        if c.key in sweep.traces:
            wheelsets = ("front",) if c.model == 1 else ("front", "rear")
            traces += [
                (f"Model {c.model} {ws} ({c.track})", sweep.traces[c.key], ws) for ws in wheelsets
            ]
    if traces:
        written.append(
            plot_traces(
                out / "figure6_table5_models.png",
                "Figure 6 style: LAE+VFF on Model 1 and on each wheelset of Model 2",
                traces,
            )
        )
    return written


#: the table of the structured estimators beside the paper's (analysis/experiments/paper.toml).
BEYOND_TABLE = "Beyond the paper"


def beyond_figures(sweep: SweepResult, out: Path) -> list[Path]:
    """One figure per condition of the "Beyond the paper" table with a trace: every
    estimator of that condition against truth (first seed, front wheelset; Model 2: both)."""
    cells = [c for c in sweep.experiment.cells if c.table == BEYOND_TABLE]
    conditions: dict[tuple[int, str, str], list] = {}
    for c in cells:
        if c.key in sweep.traces:
            conditions.setdefault((c.model, c.track, c.variation), []).append(c)
    written = []
    for (model, track, variation), chosen in sorted(conditions.items()):
        wheelsets = ("front",) if model == 1 else ("front", "rear")
        traces = [
            (f"{c.estimator} {ws}" if model == 2 else c.estimator, sweep.traces[c.key], ws)
            for c in chosen
            for ws in wheelsets
        ]
        written.append(
            plot_traces(
                out / f"beyond_model{model}_{track}_variation_{variation}.png",
                f"Paper and structured estimators: Model {model}, {track} track, "
                f"Variation {variation} (seed {chosen[0].seeds[0]})",
                traces,
            )
        )
    return written


def degradation_figure(run_metrics: pl.DataFrame, out: Path) -> Path | None:
    """E_m (mean over seeds, with min–max bars) of f_wheel and λ against ``noise_scale``, one
    line per estimator and variation; None unless the runs have more than one noise level."""
    if "noise_scale" not in run_metrics.columns or run_metrics["noise_scale"].n_unique() < 2:
        return None
    plt = _pyplot()
    stats = (
        run_metrics.filter(pl.col("parameter").is_in(["f_wheel", "conicity"]))
        .group_by("estimator", "variation", "parameter", "noise_scale")
        .agg(
            pl.col("mape_pct").mean().alias("mean"),
            pl.col("mape_pct").min().alias("lo"),
            pl.col("mape_pct").max().alias("hi"),
        )
        .sort("estimator", "variation", "parameter", "noise_scale")
    )
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5), constrained_layout=True)
    for ax, (parameter, label) in zip(
        axes, (("f_wheel", r"$f_{wheel}$"), ("conicity", r"$\lambda$")), strict=True
    ):
        for (estimator, variation), group in stats.filter(
            pl.col("parameter") == parameter
        ).group_by("estimator", "variation", maintain_order=True):
            x = group["noise_scale"].to_numpy()
            # noise 0 is drawn at a tenth of the smallest non-zero level on the log axis
            positive = x[x > 0]
            floor = positive.min() / 10 if positive.size else 0.1
            x = [v if v > 0 else floor for v in x]
            y = group["mean"].to_numpy()
            err = [y - group["lo"].to_numpy(), group["hi"].to_numpy() - y]
            ax.errorbar(x, y, yerr=err, marker="o", capsize=3, label=f"{estimator}, {variation}")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("sensor noise / default (leftmost point: no noise)")
        ax.set_ylabel(f"E_m of {label} (%)")
        ax.grid(True, which="both", alpha=0.3)
    axes[1].legend(fontsize=8)
    fig.suptitle("Accuracy against sensor noise (mean of the seeds, bars min–max)")
    path = out / "noise_degradation.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


#: the envelope figures' columns: (parameter, variation) and their heading.
ENVELOPE_COLUMNS = (
    ("f_wheel", "A", "$f_{wheel}$, A"),
    ("f_wheel", "B", "$f_{wheel}$, B"),
    ("conicity", "A", r"$\lambda$, A"),
    ("conicity", "B", r"$\lambda$, B"),
)


def envelope_labels(experiment: Experiment) -> pl.DataFrame:
    """``cell``, ``condition`` (:meth:`~analysis.experiments.Cell.conditions`) and ``order``
    (the condition's place in the file) of the cells of the tables that have envelope cells."""
    tables = {c.table for c in experiment.cells if c.is_envelope}
    cells = [c for c in experiment.cells if c.table in tables]
    conditions = list(dict.fromkeys(c.conditions() for c in cells))
    return pl.DataFrame(
        {
            "cell": [c.key for c in cells],
            "condition": [c.conditions() for c in cells],
            "order": [conditions.index(c.conditions()) for c in cells],
        },
        schema={"cell": pl.String, "condition": pl.String, "order": pl.Int64},
    )


def envelope_stats(run_metrics: pl.DataFrame, experiment: Experiment) -> pl.DataFrame:
    """E_m of the tables that have envelope cells (:attr:`analysis.experiments.Cell.
    is_envelope`), what the heat maps draw: per estimator, condition
    (:meth:`~analysis.experiments.Cell.conditions`), parameter (f_wheel, λ) and variation,
    ``e_m_pct`` (the mean of Λ_j over the seeds and the wheelsets), ``e_m_min_pct``,
    ``e_m_max_pct`` and ``runs``; ``order`` is the condition's place in the file. Empty
    without envelope cells."""
    labels = envelope_labels(experiment)
    if run_metrics.is_empty() or labels.is_empty():
        return labels.clear()
    lam = pl.col("mape_pct").fill_nan(None)
    return (
        run_metrics.lazy()
        .filter(pl.col("parameter").is_in(["f_wheel", "conicity"]))
        .join(labels.lazy(), on="cell")
        .group_by("estimator", "order", "condition", "parameter", "variation")
        .agg(
            lam.mean().alias("e_m_pct"),
            lam.min().alias("e_m_min_pct"),
            lam.max().alias("e_m_max_pct"),
            pl.col("run_id").n_unique().alias("runs"),
        )
        .sort("estimator", "order", "parameter", "variation")
        .collect()
    )


def envelope_figures(run_metrics: pl.DataFrame, experiment: Experiment, out: Path) -> list[Path]:
    """One heat map per estimator of :func:`envelope_stats`: a row per condition of the
    estimator (in the file's order), a column per parameter and variation, the colour and the
    number E_m (%; a logarithmic scale of the estimator's own range: the estimators' E_m differ
    by orders of magnitude). ``envelope_<estimator>.png``; none without envelope cells."""
    stats = envelope_stats(run_metrics, experiment)
    if stats.is_empty():
        return []
    import matplotlib.colors as mcolors
    import numpy as np

    plt = _pyplot()
    written = []
    for estimator in stats["estimator"].unique(maintain_order=True):
        own = stats.filter(pl.col("estimator") == estimator)
        rows = own["condition"].unique(maintain_order=True).to_list()
        positive = own.filter(pl.col("e_m_pct") > 0)["e_m_pct"]
        if positive.is_empty():
            continue
        low, high = positive.min(), positive.max()
        norm = mcolors.LogNorm(vmin=low, vmax=max(high, 1.001 * low))
        values = np.full((len(rows), len(ENVELOPE_COLUMNS)), np.nan)
        for r in own.iter_rows(named=True):
            column = [(p, v) for p, v, _ in ENVELOPE_COLUMNS].index(
                (r["parameter"], r["variation"])
            )
            if r["e_m_pct"] is not None:
                values[rows.index(r["condition"]), column] = r["e_m_pct"]
        fig, ax = plt.subplots(figsize=(11, 1.6 + 0.3 * len(rows)), constrained_layout=True)
        cmap = plt.get_cmap("viridis").with_extremes(bad="0.85")  # grey: no runs
        image = ax.imshow(np.ma.masked_invalid(values), cmap=cmap, norm=norm, aspect="auto")
        for i in range(len(rows)):
            for j in range(len(ENVELOPE_COLUMNS)):
                v = values[i, j]
                text = "–" if not np.isfinite(v) else f"{v:.3g}"
                dark = np.isfinite(v) and v > 0 and norm(v) < 0.6
                ax.text(
                    j,
                    i,
                    text,
                    ha="center",
                    va="center",
                    fontsize=8,
                    color="white" if dark else "black",
                )
        ax.set_xticks(range(len(ENVELOPE_COLUMNS)), [h for _, _, h in ENVELOPE_COLUMNS])
        ax.xaxis.tick_top()
        ax.set_yticks(range(len(rows)), rows, fontsize=8)
        fig.colorbar(image, ax=ax, label="E_m (%)", shrink=0.8)
        ax.set_title(f"{estimator}: E_m (%) over the operating envelope, mean of the seeds")
        path = out / f"envelope_{estimator}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    return written


def coverage_stats(coverage: pl.DataFrame, experiment: Experiment) -> pl.DataFrame:
    """The interval coverage of the tables that have envelope cells, what
    :func:`coverage_figure` draws: per estimator and condition
    (:meth:`~analysis.experiments.Cell.conditions`), ``coverage_pct`` pooled over the runs,
    wheelsets, parameters (f11, f22, λ) and variations (``100 · covered / samples`` of every
    settled sample), ``lowest_pct`` (the lowest parameter pooled over the runs) and
    ``order``; empty without envelope cells or without an estimator that gives standard
    errors."""
    labels = envelope_labels(experiment)
    if coverage.is_empty() or labels.is_empty():
        return pl.DataFrame()
    per_parameter = (
        coverage.lazy()
        .join(labels.lazy(), on="cell")
        .group_by("estimator", "order", "condition", "parameter")
        .agg(pl.col("samples").sum(), pl.col("covered").sum())
    )
    return (
        per_parameter.group_by("estimator", "order", "condition")
        .agg(
            (100.0 * pl.col("covered").sum() / pl.col("samples").sum()).alias("coverage_pct"),
            (100.0 * pl.col("covered") / pl.col("samples")).min().alias("lowest_pct"),
            pl.col("samples").sum().alias("samples"),
        )
        .filter(pl.col("samples") > 0)
        .sort("order", "estimator")
        .collect()
    )


def coverage_figure(coverage: pl.DataFrame, experiment: Experiment, out: Path) -> Path | None:
    """``coverage.png``: a heat map of :func:`coverage_stats`, a row per condition (in the
    file's order), a column per estimator with standard errors; the number is the pooled
    coverage (%) with the lowest parameter's below it, the colour says where it lies against
    the 90–98 % target (:data:`analysis.tables.COVERAGE_TARGET_PCT`): red below (the interval
    claims more than it holds), green inside, blue above (wider than needed), grey no runs.
    None without envelope cells or standard errors."""
    stats = coverage_stats(coverage, experiment)
    if stats.is_empty():
        return None
    import matplotlib.colors as mcolors
    import numpy as np

    from analysis.tables import COVERAGE_TARGET_PCT

    plt = _pyplot()
    low, high = COVERAGE_TARGET_PCT
    rows = stats.sort("order")["condition"].unique(maintain_order=True).to_list()
    # the estimators in the order the file first names them
    named = list(dict.fromkeys(c.estimator for c in experiment.cells))
    columns = sorted(stats["estimator"].unique().to_list(), key=named.index)
    pooled = np.full((len(rows), len(columns)), np.nan)
    lowest = np.full_like(pooled, np.nan)
    for r in stats.iter_rows(named=True):
        i, j = rows.index(r["condition"]), columns.index(r["estimator"])
        pooled[i, j], lowest[i, j] = r["coverage_pct"], r["lowest_pct"]
    # below the target: reds, darker the lower; inside: green; above: blue
    cmap = mcolors.ListedColormap(["#b2182b", "#ef8a62", "#fddbc7", "#a6dba0", "#92c5de"])
    norm = mcolors.BoundaryNorm([0.0, 50.0, 80.0, low, high, 100.01], cmap.N)
    cmap = cmap.with_extremes(bad="0.85")
    fig, ax = plt.subplots(
        figsize=(
            2.2 + 1.3 * len(columns) + 0.055 * max(len(r) for r in rows),
            1.6 + 0.34 * len(rows),
        ),
        constrained_layout=True,
    )
    image = ax.imshow(np.ma.masked_invalid(pooled), cmap=cmap, norm=norm, aspect="auto")
    for i in range(len(rows)):
        for j in range(len(columns)):
            v = pooled[i, j]
            text = "–" if not np.isfinite(v) else f"{v:.0f} ({lowest[i, j]:.0f})"
            ax.text(j, i, text, ha="center", va="center", fontsize=7.5)
    ax.set_xticks(range(len(columns)), columns, fontsize=8, rotation=20, ha="left")
    ax.xaxis.tick_top()
    ax.set_yticks(range(len(rows)), rows, fontsize=7.5)
    bar = fig.colorbar(image, ax=ax, shrink=0.6, ticks=[0, 50, 80, low, high, 100])
    bar.set_label(f"coverage of the 95 % interval (%), target {low:g}–{high:g}")
    ax.set_title(
        "Interval coverage over the operating envelope: pooled (lowest parameter)", fontsize=10
    )
    path = out / "coverage.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
