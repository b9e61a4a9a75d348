"""Error metrics of the paper's section 3 (MAPE Λ_j, E_m), steady-state error and settling time.

Every metric is a polars expression over the tidy *estimates table* (one row per sample, per
wheelset, per estimator, per run); the functions here build one lazy query each and collect
it once, at the end. Nothing runs a Python function per row.

Estimates table
---------------
``run_id`` (str), ``t_s`` (float, s), ``wheelset`` (str), ``estimator`` (str), the estimates
``f11_hat_N``, ``f22_hat_N``, ``f_wheel_hat_N``, ``conicity_hat`` (NaN or null where the
estimator has no value) and the truth ``f11_N``, ``f22_N``, ``conicity``, optionally
``f_wheel_N`` (else the truth of f_wheel is ``(f11_N + f22_N) / 2``), plus any cell
descriptors (``table``, ``model``, ``variation``, ``fs_hz``, …) repeated on every row, and
``seed`` if known. The steady-state and settling metrics need the segments of constant truth:
either the columns ``variation`` and ``duration_s`` (segments of
:func:`railsim.scenarios.segments`) or an explicit segment table.

The definitions, with their reasons, are in ``docs/metrics.md``.

References
----------
Selamat, Yusof & Goodall, *Estimation of the wheel-rail contact parameters for a conical
solid-axle railway wheelset using linear integral filter method*, Jurnal Teknologi,
section 3.0 (Λ_j and E_m); ``docs/assumptions.md`` correction 6 (E_m divides by m).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import polars as pl

from analysis.control_metrics import CONTROL_COLUMNS
from estimators.base import STANDARD_ERROR_FIELDS
from railsim.params import VARIATIONS
from railsim.scenarios import segments as scenario_segments

#: parameter name -> (estimate column, truth column). ``f_wheel``'s truth falls back to
#: ``(f11_N + f22_N) / 2`` when ``f_wheel_N`` is absent.
PARAMETERS: dict[str, tuple[str, str]] = {
    "f_wheel": ("f_wheel_hat_N", "f_wheel_N"),
    "conicity": ("conicity_hat", "conicity"),
    "f11": ("f11_hat_N", "f11_N"),
    "f22": ("f22_hat_N", "f22_N"),
}
#: the two parameters ρ the paper reports, f_wheel and λ.
PAPER_PARAMETERS: tuple[str, ...] = ("f_wheel", "conicity")
#: columns that, with the group keys, identify one run of one estimator on one wheelset.
RUN_COLUMNS: tuple[str, ...] = ("run_id", "wheelset", "estimator")
#: descriptor columns used as group keys by default, whichever of them are present.
DESCRIPTOR_COLUMNS: tuple[str, ...] = (
    "experiment",
    "table",
    "cell",
    "model",
    "variation",
    "track",
    "fs_hz",
    "lf",
    "eps_min_paper",
    "kappa_paper",
    "duration_s",
    "redesign_hz",
    "noise_scale",
)
#: default share of each constant segment taken as its settled tail.
TAIL_FRACTION = 0.25
#: default half-width of the settling band, % of the truth.
SETTLING_BAND_PCT = 5.0
#: a sample this close before a segment start (float rounding of ``k / fs``) belongs to the
#: new segment; far below any sampling period.
TIME_TOLERANCE_S = 1e-9

_RUN_METRIC_COLUMNS = ("samples", "missing_samples", "mape_pct", "steady_state_pct")
#: per-run identifiability columns a sweep adds to the run metrics (``analysis.sweep``): run
#: measurements, never cell keys.
IDENTIFIABILITY_COLUMNS = (
    "condition_number_median",
    "condition_number_p95",
    "min_information_median",
)
#: every per-run column a sweep adds: identifiability and control (never cell keys).
RUN_DIAGNOSTIC_COLUMNS = (*IDENTIFIABILITY_COLUMNS, *CONTROL_COLUMNS)
_SEGMENT_COLUMNS = ("segment", "start_s", "end_s")


def _expr(x: str | pl.Expr) -> pl.Expr:
    return pl.col(x) if isinstance(x, str) else x


def ape(est: str | pl.Expr, truth: str | pl.Expr) -> pl.Expr:
    """Absolute percentage error ``|ρ − ρ̂| / ρ × 100`` of every sample.

    Parameters
    ----------
    est, truth : column names or expressions; the estimate ρ̂ and the truth ρ.

    Returns
    -------
    pl.Expr
        Float, in %. Null where the estimate is null; NaN stays NaN (see :func:`mape`).
    """
    est, truth = _expr(est), _expr(truth)
    # |ρ_i − ρ̂_i| / ρ_i × 100 %   (section 3, Λ_j)
    return ((truth - est) / truth).abs() * 100.0


def mape(est: str | pl.Expr, truth: str | pl.Expr) -> pl.Expr:
    """Mean absolute percentage error Λ_j of the samples in the context, in %.

    A NaN estimate is a missing estimate: it is turned into null and left out of the mean
    (a null mean if no sample has an estimate). Count them with :func:`missing`.

    Notes
    -----
    Section 3, (i): ``Λ_j = (1/N) Σ_{i=1}^{N} |ρ_i − ρ̂_i| / ρ_i × 100 %``.
    """
    return ape(_expr(est).fill_nan(None), truth).mean()


def missing(est: str | pl.Expr) -> pl.Expr:
    """Number of samples in the context whose estimate is null or NaN."""
    return _expr(est).fill_nan(None).is_null().sum()


def _lazy(frame: pl.LazyFrame | pl.DataFrame) -> pl.LazyFrame:
    return frame.lazy() if isinstance(frame, pl.DataFrame) else frame


def _prepared(estimates: pl.LazyFrame | pl.DataFrame) -> tuple[pl.LazyFrame, list[str]]:
    """Lazy estimates with ``duration_s`` as Float64 (it joins the segment table), and its
    column names."""
    frame = _lazy(estimates)
    columns = frame.collect_schema().names()
    if "duration_s" in columns:
        frame = frame.with_columns(pl.col("duration_s").cast(pl.Float64))
    return frame, columns


def default_keys(columns: Sequence[str]) -> list[str]:
    """The :data:`DESCRIPTOR_COLUMNS` present in ``columns``, in that order."""
    return [c for c in DESCRIPTOR_COLUMNS if c in columns]


def _check_parameters(parameters: Sequence[str]) -> None:
    unknown = [p for p in parameters if p not in PARAMETERS]
    if unknown or not parameters:
        valid = ", ".join(PARAMETERS)
        raise ValueError(f"unknown parameters {unknown!r} (or none given); valid: {valid}")


def _check_columns(columns: Sequence[str], needed: Sequence[str], what: str) -> None:
    absent = [c for c in needed if c not in columns]
    if absent:
        raise ValueError(f"{what} lacks the columns {absent}; it has {list(columns)}")


def long_estimates(
    estimates: pl.LazyFrame | pl.DataFrame,
    keep: Sequence[str],
    parameters: Sequence[str] = PAPER_PARAMETERS,
) -> pl.LazyFrame:
    """The estimates table in long form: one row per sample and parameter.

    Parameters
    ----------
    estimates : the estimates table (module docstring).
    keep : columns carried along (group keys, run columns, segment columns).
    parameters : names from :data:`PARAMETERS`.

    Returns
    -------
    pl.LazyFrame
        ``keep..., t_s, parameter, estimate, truth, ape_pct``; NaN estimates are null.

    Raises
    ------
    ValueError
        If a parameter is unknown or a needed column is absent.
    """
    _check_parameters(parameters)
    frame = _lazy(estimates)
    columns = frame.collect_schema().names()
    keep = list(dict.fromkeys(k for k in keep if k != "t_s"))
    parts = []
    for p in parameters:
        est, truth = PARAMETERS[p]
        if p == "f_wheel" and truth not in columns:
            _check_columns(columns, [*keep, "t_s", est, "f11_N", "f22_N"], "the estimates table")
            truth_expr = (pl.col("f11_N") + pl.col("f22_N")) / 2.0
        else:
            _check_columns(columns, [*keep, "t_s", est, truth], "the estimates table")
            truth_expr = pl.col(truth)
        parts.append(
            frame.select(
                *keep,
                pl.col("t_s").cast(pl.Float64),
                pl.lit(p).alias("parameter"),
                pl.col(est).cast(pl.Float64).fill_nan(None).alias("estimate"),
                truth_expr.cast(pl.Float64).alias("truth"),
            )
        )
    return pl.concat(parts, how="vertical").with_columns(ape("estimate", "truth").alias("ape_pct"))


def segment_table(variations: Sequence[str] = VARIATIONS) -> pl.DataFrame:
    """The scenarios' constant segments on normalised time ``τ = t / duration``.

    Returns
    -------
    pl.DataFrame
        ``variation, segment, tau_start, tau_end``, from :func:`railsim.scenarios.segments`
        with ``duration = 1``; the scenarios are defined on τ, so segment k of a run of length
        T is ``[tau_start · T, tau_end · T)``, the same product ``step_times`` computes.
    """
    rows = [(v, k, a, b) for v in variations for k, (a, b) in enumerate(scenario_segments(v, 1.0))]
    return pl.DataFrame(
        rows,
        schema={
            "variation": pl.String,
            "segment": pl.Int64,
            "tau_start": pl.Float64,
            "tau_end": pl.Float64,
        },
        orient="row",
    )


def _segments_lazy(
    long: pl.LazyFrame, columns: Sequence[str], segments: pl.DataFrame | None
) -> tuple[pl.LazyFrame, list[str]]:
    """Segment table ``by..., segment, start_s, end_s`` and the columns ``by`` joining it."""
    if segments is None:
        _check_columns(
            columns,
            ["variation", "duration_s"],
            "the estimates table (for segments; or pass segments=)",
        )
        by = ["variation", "duration_s"]
        seg = (
            long.select(pl.col("variation"), pl.col("duration_s").cast(pl.Float64))
            .unique()
            .join(segment_table().lazy(), on="variation", how="inner")
            .select(
                *by,
                "segment",
                (pl.col("tau_start") * pl.col("duration_s")).alias("start_s"),
                (pl.col("tau_end") * pl.col("duration_s")).alias("end_s"),
            )
        )
        return seg, by
    _check_columns(segments.columns, _SEGMENT_COLUMNS, "the segment table")
    by = [c for c in segments.columns if c not in _SEGMENT_COLUMNS]
    _check_columns(columns, by, "the estimates table (join columns of the segment table)")
    seg = segments.lazy().with_columns(
        pl.col("segment").cast(pl.Int64),
        pl.col("start_s").cast(pl.Float64),
        pl.col("end_s").cast(pl.Float64),
    )
    return seg, by


def _segment_join_columns(segments: pl.DataFrame | None) -> list[str]:
    """Estimates columns a sample needs to find its segment."""
    if segments is None:
        return ["variation", "duration_s"]
    return [c for c in segments.columns if c not in _SEGMENT_COLUMNS]


def _with_segments(
    long: pl.LazyFrame, columns: Sequence[str], segments: pl.DataFrame | None
) -> pl.LazyFrame:
    """``long`` with ``segment, start_s, end_s`` of the segment each sample falls in (as-of
    join on the segment start); samples before the first segment are dropped."""
    seg, by = _segments_lazy(long, columns, segments)
    seg = seg.with_columns((pl.col("start_s") - TIME_TOLERANCE_S).alias("_asof_s")).sort("_asof_s")
    # runs share their time grid: assign segments to the distinct times, then join back
    times = (
        long.select(*by, "t_s")
        .unique()
        .sort("t_s")
        .join_asof(
            seg,
            left_on="t_s",
            right_on="_asof_s",
            by=by or None,
            strategy="backward",
            check_sortedness=False,
        )
        .drop("_asof_s")
        .filter(pl.col("segment").is_not_null())
    )
    return long.join(times, on=[*by, "t_s"], how="inner", nulls_equal=True)


def _check_fraction(name: str, value: float) -> None:
    if not (isinstance(value, int | float) and 0.0 < value <= 1.0):
        raise ValueError(f"{name} must be in (0, 1], got {value!r}")


def _in_settled_tail(tail_fraction: float) -> pl.Expr:
    """A sample in its segment's settled tail, ``t ≥ end − tail_fraction · (end − start)``."""
    return (
        pl.col("t_s")
        >= pl.col("end_s")
        - tail_fraction * (pl.col("end_s") - pl.col("start_s"))
        - TIME_TOLERANCE_S
    )


def run_metrics(
    estimates: pl.LazyFrame | pl.DataFrame,
    keys: Sequence[str] | None = None,
    segments: pl.DataFrame | None = None,
    *,
    parameters: Sequence[str] = PAPER_PARAMETERS,
    tail_fraction: float = TAIL_FRACTION,
    skip_s: float = 0.0,
) -> pl.DataFrame:
    """MAPE Λ_j and steady-state error of every run, wheelset, estimator and parameter.

    Parameters
    ----------
    estimates : the estimates table (module docstring), lazy or not.
    keys : descriptor columns to group by besides ``run_id, wheelset, estimator``;
        default :func:`default_keys` of the table's columns. ``seed`` is kept if present.
    segments : segment table ``[by...,] segment, start_s, end_s`` joined on its other
        columns (e.g. ``run_id``); default: built from the rows' ``variation`` and
        ``duration_s`` with :func:`segment_table`.
    parameters : names from :data:`PARAMETERS`; default the paper's f_wheel and conicity.
    tail_fraction : share (0, 1] of each constant segment, at its end, that counts as settled.
    skip_s : samples with ``t_s < skip_s`` are left out of the MAPE (not of the steady state,
        whose tails lie later). Default 0: all N samples, the paper's definition.

    Returns
    -------
    pl.DataFrame
        One row per ``keys..., [seed,] run_id, wheelset, estimator, parameter``, sorted by
        them, with ``samples`` (samples with an estimate in the MAPE), ``missing_samples``
        (null/NaN estimates, left out), ``mape_pct`` (Λ_j, %) and ``steady_state_pct`` (%).

    Raises
    ------
    ValueError
        If a column is absent, a parameter unknown, or ``tail_fraction`` / ``skip_s`` bad.

    Notes
    -----
    Λ_j (section 3, (i)): ``(1/N) Σ_i |ρ_i − ρ̂_i| / ρ_i × 100 %`` over the run's samples with
    ``t_s ≥ skip_s``. The estimators report their initial guess from t = 0, so N is every
    sample of the run; a sample without an estimate (null/NaN) cannot count and is reported in
    ``missing_samples`` instead.

    Steady-state error (not defined by the paper): for every constant segment
    ``[start, end)`` the MAPE over its tail ``t ≥ end − tail_fraction · (end − start)``,
    averaged over the segments with equal weight. Variation B has one segment, the whole run,
    so this is the MAPE over its last ``tail_fraction``. A segment whose tail has no estimate
    is left out of the average.
    """
    _check_fraction("tail_fraction", tail_fraction)
    if not (isinstance(skip_s, int | float) and math.isfinite(skip_s)):
        raise ValueError(f"skip_s must be a finite number of seconds, got {skip_s!r}")
    frame, columns = _prepared(estimates)
    keys = default_keys(columns) if keys is None else list(keys)
    ident = list(dict.fromkeys([*keys, *(["seed"] if "seed" in columns else []), *RUN_COLUMNS]))
    group = [*ident, "parameter"]
    long = long_estimates(frame, [*ident, *_segment_join_columns(segments)], parameters)

    whole = (
        long.filter(pl.col("t_s") >= skip_s)
        .group_by(group)
        .agg(
            pl.col("estimate").is_not_null().sum().cast(pl.Int64).alias("samples"),
            missing("estimate").cast(pl.Int64).alias("missing_samples"),
            mape("estimate", "truth").alias("mape_pct"),
        )
    )
    steady = (
        _with_segments(long, columns, segments)
        .filter(_in_settled_tail(tail_fraction))
        .group_by([*group, "segment"])
        .agg(mape("estimate", "truth").alias("_segment_pct"))
        .group_by(group)
        .agg(pl.col("_segment_pct").mean().alias("steady_state_pct"))
    )
    return (
        whole.join(steady, on=group, how="left", nulls_equal=True)
        .select(*group, *_RUN_METRIC_COLUMNS)
        .sort(group, nulls_last=True)
        .collect()
    )


def settling_times(
    estimates: pl.LazyFrame | pl.DataFrame,
    keys: Sequence[str] | None = None,
    segments: pl.DataFrame | None = None,
    *,
    parameters: Sequence[str] = PAPER_PARAMETERS,
    band_pct: float = SETTLING_BAND_PCT,
) -> pl.DataFrame:
    """Settling time of every constant segment: how long after the segment starts (a step of
    Variation A) the estimate enters the band ``±band_pct`` % of the truth and stays in it
    until the segment ends.

    Parameters
    ----------
    estimates, keys, segments, parameters : as :func:`run_metrics`.
    band_pct : half-width of the band, % of the truth (> 0).

    Returns
    -------
    pl.DataFrame
        One row per ``keys..., [seed,] run_id, wheelset, estimator, parameter, segment``,
        sorted, with ``step_s`` (segment start), ``end_s`` and ``settling_s``: null if the
        estimate is outside the band at the segment's last sample (never settles).

    Raises
    ------
    ValueError
        As :func:`run_metrics`, or if ``band_pct`` is not positive.

    Notes
    -----
    With ``t_out`` the last sample of the segment outside the band (``APE > band_pct``, or no
    estimate), the estimate settles at the first sample after ``t_out`` (at the segment's
    first sample if none is outside), and ``settling_s = t_settle − step_s``. Segment 0 starts
    at t = 0: its settling time is the convergence from the initial guess. For Variation B
    (one segment, drifting truth) it is the time to lock on to the drift for good.
    """
    if not (isinstance(band_pct, int | float) and math.isfinite(band_pct) and band_pct > 0):
        raise ValueError(f"band_pct must be a positive number (%), got {band_pct!r}")
    frame, columns = _prepared(estimates)
    keys = default_keys(columns) if keys is None else list(keys)
    ident = list(dict.fromkeys([*keys, *(["seed"] if "seed" in columns else []), *RUN_COLUMNS]))
    group = [*ident, "parameter", "segment"]
    long = long_estimates(frame, [*ident, *_segment_join_columns(segments)], parameters)
    outside = pl.col("ape_pct").fill_nan(None).is_null() | (pl.col("ape_pct") > band_pct)
    # t_out: the segment's last sample outside the band (-inf if none)
    t_out = pl.when(outside).then(pl.col("t_s")).max().over(group).fill_null(-math.inf)
    return (
        _with_segments(long, columns, segments)
        .with_columns(t_out.alias("_t_out"))
        .group_by(group)
        .agg(
            pl.col("start_s").first().alias("step_s"),
            pl.col("end_s").first(),
            # t_settle: the first sample after t_out (null if t_out is the last sample)
            pl.when(pl.col("t_s") > pl.col("_t_out")).then(pl.col("t_s")).min().alias("_t_in"),
        )
        .with_columns((pl.col("_t_in") - pl.col("step_s")).alias("settling_s"))
        .drop("_t_in")
        .sort(group, nulls_last=True)
        .collect()
    )


def cell_metrics(
    run_metrics_df: pl.DataFrame | pl.LazyFrame, keys: Sequence[str] | None = None
) -> pl.DataFrame:
    """E_m over the m runs of each cell: mean, spread and count of Λ_j, and the mean
    steady-state error.

    Parameters
    ----------
    run_metrics_df : output of :func:`run_metrics`.
    keys : descriptor columns of a cell; ``wheelset, estimator, parameter`` are always added.
        Default: every column of ``run_metrics_df`` that is not a run id (``run_id``, ``seed``),
        a metric or a per-run diagnostic (:data:`RUN_DIAGNOSTIC_COLUMNS`).

    Returns
    -------
    pl.DataFrame
        One row per ``keys..., wheelset, estimator, parameter``, sorted, with ``e_m_pct``
        (``(1/m) Σ_j Λ_j``, docs/assumptions.md correction 6), ``e_m_std_pct`` (sample std,
        ddof = 1; null for one run), ``e_m_min_pct``, ``e_m_max_pct``, ``steady_state_pct``
        (mean over the runs) and ``runs`` (m: runs with a Λ_j).

    Notes
    -----
    Section 3, (ii) with correction 6: ``E_m = (1/m) Σ_{j=1}^{m} Λ_j``.
    """
    frame = _lazy(run_metrics_df)
    columns = frame.collect_schema().names()
    if keys is None:
        skip = {"run_id", "seed", *_RUN_METRIC_COLUMNS, *RUN_DIAGNOSTIC_COLUMNS}
        keys = [c for c in columns if c not in skip]
    group = list(dict.fromkeys([*keys, "wheelset", "estimator", "parameter"]))
    _check_columns(columns, [*group, "run_id", "mape_pct", "steady_state_pct"], "run metrics")
    lam = pl.col("mape_pct").fill_nan(None)
    return (
        frame.group_by(group)
        .agg(
            # E_m = (1/m) Σ_j Λ_j   (section 3, (ii); docs/assumptions.md correction 6)
            lam.mean().alias("e_m_pct"),
            lam.std(ddof=1).alias("e_m_std_pct"),
            lam.min().alias("e_m_min_pct"),
            lam.max().alias("e_m_max_pct"),
            pl.col("steady_state_pct").fill_nan(None).mean().alias("steady_state_pct"),
            lam.count().cast(pl.Int64).alias("runs"),
        )
        .sort(group, nulls_last=True)
        .collect()
    )


def interval_coverage(
    estimates: pl.LazyFrame | pl.DataFrame,
    keys: Sequence[str] | None = None,
    segments: pl.DataFrame | None = None,
    *,
    parameters: Sequence[str] = ("f11", "f22", "conicity"),
    tail_fraction: float = TAIL_FRACTION,
    z: float = 1.96,
) -> pl.DataFrame:
    """Share of the settled samples whose interval ``estimate ± z · se`` covers the truth.

    Parameters
    ----------
    estimates : the estimates table (module docstring) with the standard errors
        ``f11_se_N``, ``f22_se_N``, ``conicity_se`` of the parameters asked for (the replay's
        columns; NaN where the estimator has none).
    keys, segments, tail_fraction : as :func:`run_metrics`; the settled samples are those of
        its steady-state error, the tail ``t ≥ end − tail_fraction · (end − start)`` of each
        constant segment.
    parameters : among ``f11``, ``f22``, ``conicity`` (f_wheel has no standard error).
    z : half-width of the interval in standard errors (1.96: 95 % for a Gaussian error).

    Returns
    -------
    pl.DataFrame
        One row per ``keys..., [seed,] run_id, wheelset, estimator, parameter``, sorted by
        them, with ``samples`` (settled samples with a finite estimate and standard error),
        ``covered`` (of them, those whose interval covers the truth) and ``coverage``
        (``covered / samples``; null when ``samples`` is 0).

    Raises
    ------
    ValueError
        If a column is absent, a parameter has no standard error, or ``tail_fraction`` or
        ``z`` is bad.

    Notes
    -----
    The samples of all segments' tails are pooled (a share of samples, not a mean over
    segments). Consecutive samples are strongly correlated, so the share is that of the time
    the interval covers the truth, not of independent trials.
    """
    se_columns = dict(zip(("f11", "f22", "conicity"), STANDARD_ERROR_FIELDS, strict=True))
    unknown = [p for p in parameters if p not in se_columns]
    if unknown or not parameters:
        raise ValueError(
            f"no standard error for the parameters {unknown!r} (or none given); "
            f"valid: {', '.join(se_columns)}"
        )
    _check_fraction("tail_fraction", tail_fraction)
    if not (isinstance(z, int | float) and math.isfinite(z) and z > 0):
        raise ValueError(f"z must be a positive number, got {z!r}")
    frame, columns = _prepared(estimates)
    keys = default_keys(columns) if keys is None else list(keys)
    ident = list(dict.fromkeys([*keys, *(["seed"] if "seed" in columns else []), *RUN_COLUMNS]))
    group = [*ident, "parameter"]
    keep = list(dict.fromkeys([*ident, *_segment_join_columns(segments)]))
    parts = []
    for p in parameters:
        est, truth = PARAMETERS[p]
        _check_columns(columns, [*keep, "t_s", est, truth, se_columns[p]], "the estimates table")
        parts.append(
            frame.select(
                *keep,
                pl.col("t_s").cast(pl.Float64),
                pl.lit(p).alias("parameter"),
                pl.col(est).cast(pl.Float64).fill_nan(None).alias("estimate"),
                pl.col(truth).cast(pl.Float64).alias("truth"),
                pl.col(se_columns[p]).cast(pl.Float64).fill_nan(None).alias("se"),
            )
        )
    long = pl.concat(parts, how="vertical")
    known = pl.col("estimate").is_not_null() & pl.col("se").is_not_null()
    inside = (pl.col("estimate") - pl.col("truth")).abs() <= z * pl.col("se")
    return (
        _with_segments(long, columns, segments)
        .filter(_in_settled_tail(tail_fraction))
        .group_by(group)
        .agg(
            known.sum().cast(pl.Int64).alias("samples"),
            (known & inside).sum().cast(pl.Int64).alias("covered"),
        )
        .with_columns(
            pl.when(pl.col("samples") > 0)
            .then(pl.col("covered") / pl.col("samples"))
            .otherwise(None)
            .alias("coverage")
        )
        .sort(group, nulls_last=True)
        .collect()
    )
