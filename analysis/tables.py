"""Our E_m and steady-state errors next to the paper's Tables 2–5.

:func:`side_by_side` joins :func:`analysis.metrics.cell_metrics` with
:func:`analysis.paper.paper_values`; :func:`summary_csv_frame` gives the flat summary table;
:func:`tables_markdown` renders one markdown section per paper table.
"""

from __future__ import annotations

import polars as pl

from analysis.experiments import KNOWN_ESTIMATORS
from analysis.metrics import PAPER_PARAMETERS, PARAMETERS
from analysis.paper import PAPER_SCHEMA, PAPER_TABLES, paper_values

#: the columns that identify a cell of a paper table, for one parameter.
JOIN_KEYS: tuple[str, ...] = (
    "table",
    "estimator",
    "model",
    "variation",
    "track",
    "wheelset",
    "fs_hz",
    "lf",
    "eps_min_paper",
    "parameter",
)
#: columns of :func:`summary_csv_frame`, in order.
SUMMARY_COLUMNS: tuple[str, ...] = (
    "table",
    "estimator",
    "model",
    "variation",
    "track",
    "wheelset",
    "fs_hz",
    "lf",
    "parameter",
    "runs",
    "e_m_pct",
    "steady_state_pct",
    "paper_e_m_pct",
    "paper_steady_state_pct",
)
_OURS_COLUMNS = (
    "runs",
    "e_m_pct",
    "e_m_std_pct",
    "e_m_min_pct",
    "e_m_max_pct",
    "steady_state_pct",
)
_DESCRIPTORS = ("estimator", "model", "variation", "track", "wheelset", "fs_hz", "lf")
_PARAMETER_LABELS = {"f_wheel": "f_wheel", "conicity": "λ"}


def _keyed(frame: pl.LazyFrame) -> pl.LazyFrame:
    return frame.with_columns(pl.col(k).cast(PAPER_SCHEMA[k]) for k in JOIN_KEYS)


def side_by_side(
    cell_metrics_df: pl.DataFrame | pl.LazyFrame, paper_df: pl.DataFrame | None = None
) -> pl.DataFrame:
    """Ours and the paper's values per cell and parameter, with their differences.

    Parameters
    ----------
    cell_metrics_df : output of :func:`analysis.metrics.cell_metrics` with (at least) the
        :data:`JOIN_KEYS` columns; ``estimator`` holds registry names (``lse``, ``lae``,
        ``lae-vff``), ``eps_min_paper`` the paper's ε_min (null for LSE). A ``cell`` column is
        kept if present.
    paper_df : the paper's values; default :func:`analysis.paper.paper_values`.

    Returns
    -------
    pl.DataFrame
        Full outer join on :data:`JOIN_KEYS` (nulls match nulls), sorted by table (paper order
        first), model, track, variation, parameter and estimator (paper order) and the rest:
        ``JOIN_KEYS..., [cell,] runs, e_m_pct, e_m_std_pct, e_m_min_pct, e_m_max_pct,
        steady_state_pct, paper_e_m_pct, paper_steady_state_pct, paper_note,
        e_m_difference_pp, steady_state_difference_pp`` (ours − paper, percentage points;
        null where either is missing). Every paper cell appears, with or without ours.

    Raises
    ------
    ValueError
        If ``cell_metrics_df`` lacks a join key or a metric column.
    """
    ours = cell_metrics_df.lazy()
    columns = ours.collect_schema().names()
    absent = [c for c in (*JOIN_KEYS, *_OURS_COLUMNS) if c not in columns]
    if absent:
        raise ValueError(f"cell metrics lack the columns {absent}; they have {columns}")
    extra = ["cell"] if "cell" in columns else []
    ours = _keyed(ours.select(*JOIN_KEYS, *extra, *_OURS_COLUMNS))
    paper = _keyed(
        (paper_values() if paper_df is None else paper_df)
        .lazy()
        .select(
            *JOIN_KEYS,
            pl.col("e_m_pct").alias("paper_e_m_pct"),
            pl.col("steady_state_pct").alias("paper_steady_state_pct"),
            pl.col("note").alias("paper_note"),
        )
    )
    ranks = {
        "_table_rank": ("table", list(PAPER_TABLES)),
        "_parameter_rank": ("parameter", list(PARAMETERS)),
        "_estimator_rank": ("estimator", list(KNOWN_ESTIMATORS)),
    }
    return (
        ours.join(paper, on=list(JOIN_KEYS), how="full", coalesce=True, nulls_equal=True)
        .with_columns(
            (pl.col("e_m_pct") - pl.col("paper_e_m_pct")).alias("e_m_difference_pp"),
            (pl.col("steady_state_pct") - pl.col("paper_steady_state_pct")).alias(
                "steady_state_difference_pp"
            ),
            *(
                pl.col(column)
                .replace_strict({v: i for i, v in enumerate(values)}, default=len(values))
                .alias(name)
                for name, (column, values) in ranks.items()
            ),
        )
        .sort(
            [
                "_table_rank",
                "table",
                "model",
                "track",
                "variation",
                "_parameter_rank",
                "parameter",
                "_estimator_rank",
                *JOIN_KEYS,
            ],
            nulls_last=True,
        )
        .drop(ranks)
        .collect()
    )


def estimator_label() -> pl.Expr:
    """``estimator``, with ``" eps_min=<ε_min>"`` appended where the cell has the paper's
    ε_min: the summary's only way to tell Table 3's three LAE columns apart."""
    return (
        pl.when(pl.col("eps_min_paper").is_null())
        .then(pl.col("estimator"))
        .otherwise(pl.format("{} eps_min={}", "estimator", "eps_min_paper"))
    )


def summary_csv_frame(side_by_side_df: pl.DataFrame) -> pl.DataFrame:
    """The summary table: exactly :data:`SUMMARY_COLUMNS`, one row per side-by-side row.

    ``estimator`` is :func:`estimator_label` (e.g. ``"lae eps_min=0.08"``); the paper columns
    are null where the paper has no value.
    """
    return side_by_side_df.with_columns(estimator_label().alias("estimator")).select(
        SUMMARY_COLUMNS
    )


def _fixed(expr: pl.Expr, decimals: int = 2) -> pl.Expr:
    """A float as text with exactly ``decimals`` decimals (null stays null)."""
    scaled = (expr.abs() * 10**decimals).round(0).cast(pl.Int64)
    whole = (scaled // 10**decimals).cast(pl.String)
    frac = (scaled % 10**decimals).cast(pl.String).str.zfill(decimals)
    sign = pl.when((expr < 0) & (scaled > 0)).then(pl.lit("−")).otherwise(pl.lit(""))
    return pl.concat_str(sign, whole, pl.lit("."), frac)


def _as_printed(expr: pl.Expr) -> pl.Expr:
    """A paper value as printed: its own digits, at least two decimals (4.9 -> 4.90)."""
    text = expr.cast(pl.String)
    parts = text.str.split_exact(".", 1)
    return pl.concat_str(
        parts.struct.field("field_0"),
        pl.lit("."),
        parts.struct.field("field_1").fill_null("").str.pad_end(2, "0"),
    )


def markdown_table(frame: pl.DataFrame) -> str:
    """``frame`` as a whole markdown table: every row and column, no types, no shape."""
    with pl.Config(
        tbl_formatting="MARKDOWN",
        tbl_rows=-1,
        tbl_cols=-1,
        tbl_hide_column_data_types=True,
        tbl_hide_dataframe_shape=True,
        fmt_str_lengths=1000,
        tbl_width_chars=-1,
    ):
        return str(frame)


def _section(table: str, rows: pl.DataFrame) -> str:
    constant = [c for c in (*_DESCRIPTORS, "eps_min_paper") if rows.get_column(c).n_unique() == 1]
    varying = [c for c in (*_DESCRIPTORS, "eps_min_paper") if c not in constant]
    shown = rows.select(
        *(pl.col(c).cast(pl.String).str.strip_suffix(".0").fill_null("—") for c in varying),
        pl.col("parameter").replace(_PARAMETER_LABELS),
        pl.col("runs").cast(pl.String).fill_null("—"),
        _fixed(pl.col("e_m_pct")).fill_null("—").alias("E_m ours %"),
        _as_printed(pl.col("paper_e_m_pct")).fill_null("—").alias("E_m paper %"),
        _fixed(pl.col("e_m_difference_pp")).fill_null("—").alias("Δ E_m pp"),
        _fixed(pl.col("steady_state_pct")).fill_null("—").alias("steady ours %"),
        _as_printed(pl.col("paper_steady_state_pct")).fill_null("—").alias("steady paper %"),
        _fixed(pl.col("steady_state_difference_pp")).fill_null("—").alias("Δ steady pp"),
    )
    first = rows.row(0, named=True)
    fixed = [
        f"{c} = {first[c]:g}" if isinstance(first[c], float) else f"{c} = {first[c]}"
        for c in constant
        if first[c] is not None
    ]
    notes = rows.get_column("paper_note").drop_nulls().unique(maintain_order=True).to_list()
    title = PAPER_TABLES.get(table)
    lines = [f"## {table}" + (f": {title}" if title else ""), ""]
    if fixed:
        lines += ["All rows: " + ", ".join(fixed) + ".", ""]
    lines.append(markdown_table(shown))
    if notes:
        lines += [""] + [f"Note: {n}." for n in notes]
    return "\n".join(lines)


#: the table of this project's estimators beside the paper's (``analysis/experiments/paper.toml``).
BEYOND_TABLE = "Beyond the paper"
#: the goal of the structured estimators (issue "Beyond the paper"), %: E_m of f_wheel, E_m of
#: λ, steady-state error of both.
BEYOND_GOAL_PCT = {"f_wheel": 1.0, "conicity": 3.0, "steady_state": 1.0}
_CONDITION = ("model", "track", "variation", "wheelset", "parameter")


def _pair(e_m: pl.Expr, steady: pl.Expr) -> pl.Expr:
    return pl.concat_str(_fixed(e_m).fill_null("—"), pl.lit(" / "), _fixed(steady).fill_null("—"))


def beyond_markdown(side_by_side_df: pl.DataFrame, paper_df: pl.DataFrame | None = None) -> str:
    """The "paper estimators vs structured estimators" section: one row per condition (model,
    track, variation, wheelset) and parameter, the paper's published LAE+VFF (Table 4 for Model
    1, Table 5 for Model 2 on curved track), then ``E_m / steady`` of every estimator of the
    :data:`BEYOND_TABLE` cells, and how many rows each meets :data:`BEYOND_GOAL_PCT` in."""
    rows = side_by_side_df.filter(
        (pl.col("table") == BEYOND_TABLE)
        & pl.col("parameter").is_in(list(PAPER_PARAMETERS))
        & pl.col("runs").is_not_null()
    )
    if rows.is_empty():
        return ""
    paper = (
        (paper_values() if paper_df is None else paper_df)
        .filter((pl.col("estimator") == "lae-vff") & pl.col("table").is_in(["Table 4", "Table 5"]))
        .sort("table")
        .unique(subset=list(_CONDITION), keep="first", maintain_order=True)
        .select(
            *_CONDITION,
            _pair(
                pl.col("e_m_pct").cast(pl.Float64), pl.col("steady_state_pct").cast(pl.Float64)
            ).alias("paper LAE+VFF (published)"),
        )
    )
    present = rows.get_column("estimator").unique().to_list()
    order = [e for e in KNOWN_ESTIMATORS if e in present] + sorted(
        e for e in present if e not in KNOWN_ESTIMATORS
    )
    conditions = (
        rows.select(_CONDITION)
        .unique()
        .sort(
            "model",
            "track",
            "variation",
            "wheelset",
            pl.col("parameter").replace_strict({p: i for i, p in enumerate(PARAMETERS)}),
        )
    )
    table = conditions.join(paper, on=list(_CONDITION), how="left", nulls_equal=True)
    goal_lines = []
    for estimator in order:
        one = rows.filter(pl.col("estimator") == estimator)
        table = table.join(
            one.select(
                *_CONDITION,
                _pair(pl.col("e_m_pct"), pl.col("steady_state_pct")).alias(f"{estimator} (ours)"),
            ),
            on=list(_CONDITION),
            how="left",
            nulls_equal=True,
        )
        met = one.filter(
            (pl.col("e_m_pct") <= pl.col("parameter").replace_strict(BEYOND_GOAL_PCT, default=None))
            & (pl.col("steady_state_pct") <= BEYOND_GOAL_PCT["steady_state"])
        ).height
        goal_lines.append(f"- {estimator}: {met} of {one.height} rows")
    shown = table.with_columns(
        pl.col("model").cast(pl.String),
        pl.col("parameter").replace(_PARAMETER_LABELS),
        pl.all().exclude(_CONDITION).fill_null("—"),
    )
    text = markdown_table(shown)
    goal = BEYOND_GOAL_PCT
    return "\n".join(
        [
            f"## {BEYOND_TABLE}: paper estimators vs structured estimators",
            "",
            "Each cell is `E_m % / steady-state %` over the same seeds and run length as "
            "the paper's Table 4 (estimators: docs/estimators.md, docs/structured.md). The "
            "paper gives its LAE+VFF for Model 1 (Table 4, steady state for Variation A "
            "only) and for Model 2 on curved track, Variation A (Table 5, one value for both "
            "wheelsets).",
            "",
            text,
            "",
            f"Rows meeting the goal (E_m ≤ {goal['f_wheel']:g} % on f_wheel, ≤ "
            f"{goal['conicity']:g} % on λ, steady state ≤ {goal['steady_state']:g} %):",
            "",
            *goal_lines,
        ]
    )


def identifiability_markdown(run_metrics_df: pl.DataFrame) -> str:
    """The identifiability section: per cell and wheelset, the median over the runs of each
    run's median and 95th-percentile condition number of the estimator's information matrix
    and of its median smallest eigenvalue (``docs/structured.md``, "Identifiability"). The
    cells of :data:`BEYOND_TABLE`, else of Table 4, else every cell."""
    needed = ("condition_number_median", "condition_number_p95", "min_information_median")
    if run_metrics_df.is_empty() or any(c not in run_metrics_df.columns for c in needed):
        return ""
    runs = run_metrics_df.unique(subset=["cell", "run_id", "wheelset"], maintain_order=True)
    for table in (BEYOND_TABLE, "Table 4"):
        if (runs["table"] == table).any():
            runs = runs.filter(pl.col("table") == table)
            break
    keys = ["table", "estimator", "model", "track", "variation", "wheelset"]
    stats = (
        runs.group_by(keys, maintain_order=True)
        .agg(
            pl.len().alias("runs"),
            pl.col("condition_number_median").median().alias("cond median"),
            pl.col("condition_number_p95").median().alias("cond p95"),
            pl.col("min_information_median").median().alias("min information"),
        )
        .with_columns(
            pl.col("model").cast(pl.String),
            *(
                pl.col(c).map_elements(lambda v: f"{v:.3g}", return_dtype=pl.String).fill_null("—")
                for c in ("cond median", "cond p95", "min information")
            ),
        )
    )
    text = markdown_table(stats)
    return "\n".join(
        [
            "## Identifiability",
            "",
            "Condition number (λ_max/λ_min) and smallest eigenvalue of each estimator's "
            "information matrix P⁻¹ in its scaled coordinates, sampled at every LQR re-design: "
            "a large condition number or a small information means the data cannot pin every "
            "parameter down. Median over the runs of each run's median (and 95th percentile).",
            "",
            text,
        ]
    )


def tables_markdown(side_by_side_df: pl.DataFrame) -> str:
    """One markdown section per table (Table 2 … Table 5, then any other table of ours).

    Each row is one cell and parameter (the paper's ρ: f_wheel and λ) with our E_m, the
    paper's, the difference in percentage points, and the same for the steady-state error;
    ``—`` where a value is missing. Paper values keep their printed digits.
    """
    frame = side_by_side_df.filter(pl.col("parameter").is_in(list(PAPER_PARAMETERS)))
    present = frame.get_column("table").unique().to_list()
    tables = [t for t in PAPER_TABLES if t in present]
    tables += sorted(t for t in present if t not in PAPER_TABLES and t is not None)
    sections = [
        beyond_markdown(frame)
        if t == BEYOND_TABLE
        else _section(t, frame.filter(pl.col("table") == t))
        for t in tables
    ]
    return "\n\n".join(sections) + "\n"


#: columns of :func:`coverage_frame` that name a cell's row, in order (whichever are present).
COVERAGE_KEYS: tuple[str, ...] = ("table", "cell", "estimator", "model", "variation", "track")
#: the interval coverage the 95 % intervals should reach, %: below, the standard errors are
#: too small (over-confident); above, too large (docs/metrics.md, "Calibration").
COVERAGE_TARGET_PCT = (90.0, 98.0)
_COVERAGE_LABELS = {"f11": "f11", "f22": "f22", "conicity": "λ"}


def coverage_frame(coverage_df: pl.DataFrame) -> pl.DataFrame:
    """Per cell, estimator and parameter, the interval coverage of its runs pooled.

    Parameters
    ----------
    coverage_df : :attr:`analysis.sweep.SweepResult.coverage`: one row per run, wheelset and
        parameter with ``samples``, ``covered``, ``coverage``.

    Returns
    -------
    pl.DataFrame
        :data:`COVERAGE_KEYS` (those present), ``parameter``, ``runs``, ``samples`` and
        ``covered`` (summed over runs and wheelsets), ``coverage_pct`` (``100 · covered /
        samples``: the share of every settled sample of the cell) and ``run_min_pct``,
        ``run_max_pct`` (the range of the runs' and wheelsets' own coverages); the three
        shares null for an estimator without standard errors (no sample), never 0.
    """
    if coverage_df.is_empty():
        return pl.DataFrame()
    keys = [k for k in COVERAGE_KEYS if k in coverage_df.columns]
    group = [*keys, "parameter"]
    samples = pl.col("samples").sum()
    return (
        coverage_df.lazy()
        .group_by(group, maintain_order=True)
        .agg(
            pl.col("run_id").n_unique().cast(pl.Int64).alias("runs"),
            samples.cast(pl.Int64).alias("samples"),
            pl.col("covered").sum().cast(pl.Int64).alias("covered"),
            pl.when(samples > 0)
            .then(100.0 * pl.col("covered").sum() / samples)
            .otherwise(None)
            .alias("coverage_pct"),
            (100.0 * pl.col("coverage").min()).alias("run_min_pct"),
            (100.0 * pl.col("coverage").max()).alias("run_max_pct"),
        )
        .collect()
    )


def coverage_markdown(coverage_df: pl.DataFrame) -> str:
    """The calibration section: per cell and estimator, the interval coverage (%) of f11, f22
    and λ (:func:`coverage_frame`, the runs' range in brackets when there are several), "—"
    for an estimator without standard errors; empty when no estimator of the sweep has any."""
    cells = coverage_frame(coverage_df)
    if cells.is_empty() or cells["coverage_pct"].is_null().all():
        return ""
    keys = [k for k in COVERAGE_KEYS if k in cells.columns and k != "cell"]
    ranged = pl.format(
        "{} ({}–{})",
        *(_fixed(pl.col(c), 1) for c in ("coverage_pct", "run_min_pct", "run_max_pct")),
    )
    text = (
        pl.when(pl.col("coverage_pct").is_null())
        .then(pl.lit("—"))
        .when(pl.col("runs") * pl.col("wheelsets") > 1)
        .then(ranged)
        .otherwise(_fixed(pl.col("coverage_pct"), 1))
    )
    wheelsets = coverage_df.group_by("cell", "parameter").agg(
        pl.col("wheelset").n_unique().alias("wheelsets")
    )
    wide = (
        cells.join(wheelsets, on=["cell", "parameter"], how="left")
        .with_columns(
            text.alias("text"), pl.col("parameter").replace(_COVERAGE_LABELS).alias("column")
        )
        .pivot("column", index=["cell", *keys, "runs"], values="text")
    )
    columns = [c for c in _COVERAGE_LABELS.values() if c in wide.columns]
    shown = wide.select(
        *(pl.col(k).cast(pl.String).fill_null("—") for k in ["cell", *keys]),
        pl.col("runs").cast(pl.String),
        *(pl.col(c).fill_null("—").alias(f"{c} %") for c in columns),
    )
    lo, hi = COVERAGE_TARGET_PCT
    return "\n".join(
        [
            "## Calibration: interval coverage",
            "",
            "Share (%) of the settled samples (the tail of each constant segment, as for the "
            "steady-state error) whose 95 % interval estimate ± 1.96 se covers the truth, "
            f"pooled over the runs and wheelsets (their range in brackets); target {lo:g}–"
            f"{hi:g} %. Below, the standard errors are too small; above, too large. — : the "
            "estimator gives no standard errors. Definitions: docs/metrics.md.",
            "",
            markdown_table(shown),
        ]
    )
