"""``railsim demo``: the README's main job, end to end on one run."""

from __future__ import annotations

import time
from pathlib import Path

import polars as pl

#: the three paper estimators, and this project's structured estimator beside them.
DEMO_ESTIMATORS = ("lse", "lae", "lae-vff", "structured-vff-fast")


def run_demo(out_dir: str | Path = "out", quiet: bool = False, duration_s: float = 60.0) -> int:
    """One Model 2 run with the self-tuning LQR (LAE+VFF) on Variation A, recorded, replayed
    through the three paper estimators and ``structured-vff-fast``, with a Rerun recording,
    the estimates table, a one-run report and a figure in ``out_dir``.

    The folder is written as ``out_dir + ".tmp"`` and renamed when complete (an existing
    ``out_dir`` is replaced then): a failure or an interrupt leaves what was there as it was."""
    from railsim.outputs import AtomicOutput

    with AtomicOutput(out_dir, directory=True) as folder:
        written, elapsed_s = _demo(Path(folder.partial), quiet, duration_s)
    if not quiet:
        for name, what in written:
            path = Path(out_dir) / name
            print(f"wrote {path}: {what.format(path=path)}")
        rrd = Path(out_dir) / "demo.rrd"
        print(f"\nopen it: rerun {rrd}        total {elapsed_s:.1f} s")
        print("the paper's tables: railsim report paper --out report")
    return 0


def _demo(out: Path, quiet: bool, duration_s: float) -> tuple[list[tuple[str, str]], float]:
    """The demo's files written into ``out``: (name, what it is) of each, and the time taken."""
    from analysis.figures import plot_traces
    from analysis.metrics import run_metrics
    from railsim.controllers import make_controller
    from railsim.params import RunSettings
    from railsim.run import record_run, summary
    from replay.run import Outputs, replay_log

    def say(text: str) -> None:
        if not quiet:
            print(text, flush=True)

    log, table, rrd = out / "demo.mcap", out / "demo_estimates.parquet", out / "demo.rrd"
    settings = RunSettings(model=2, variation="A", track="straight", duration_s=duration_s, seed=1)
    t0 = time.perf_counter()
    say(
        f"1/3 simulating {duration_s:g} s of Model 2, Variation A, self-tuning LQR with LAE+VFF ..."
    )
    result = record_run(
        settings,
        make_controller("self-tuning", estimator="lae-vff"),
        log,
        controller_name="self-tuning",
        controller_options={"estimator": "lae-vff"},
    )
    t1 = time.perf_counter()
    say(f"    {t1 - t0:.1f} s; " + ", ".join(f"{k} {v:.3g}" for k, v in summary(result).items()))
    say("2/3 replaying it through " + ", ".join(DEMO_ESTIMATORS) + " (front and rear) ...")
    rep = replay_log(log, estimators=DEMO_ESTIMATORS, outputs=Outputs(table=table, rrd=rrd))
    t2 = time.perf_counter()
    say(f"    {t2 - t1:.1f} s")
    say("3/3 measuring ...")
    frame = rep.table.with_columns(
        pl.lit("demo").alias("run_id"),
        pl.lit("A").alias("variation"),
        pl.lit(float(rep.streams.t_s[-1] + 1 / rep.streams.sample_rate_hz)).alias("duration_s"),
    )
    metrics = run_metrics(frame, keys=["variation", "duration_s"])
    report = out / "demo_report.md"
    with pl.Config(
        tbl_formatting="MARKDOWN",
        tbl_rows=-1,
        float_precision=2,
        tbl_hide_column_data_types=True,
        tbl_hide_dataframe_shape=True,
    ):
        body = str(
            metrics.select("wheelset", "estimator", "parameter", "mape_pct", "steady_state_pct")
        )
    guard = [e["message"] for e in rep.events if e["kind"] == "summary"]
    report.write_text(
        "# railsim demo: one Model 2 run, Variation A\n\n"
        f"Self-tuning LQR driven by LAE+VFF, {duration_s:g} s at 300 Hz, seed 1; replayed through "
        "the three paper estimators and this project's structured-vff-fast "
        "(docs/structured.md). MAPE (Λ) and steady-state error in % (docs/metrics.md).\n\n"
        + body
        + "\n\nLQR guard during the replay:\n\n"
        + "\n".join(f"- {g}" for g in guard)
        + "\n"
    )
    traces = [
        (f"{est} {ws}", rep.table.filter(pl.col("estimator") == est), ws)
        for est in DEMO_ESTIMATORS
        for ws in ("front", "rear")
    ]
    figure = plot_traces(
        out / "demo_estimates.png",
        "railsim demo: estimates against truth (Model 2, Variation A)",
        traces,
    )
    t3 = time.perf_counter()
    say(f"    {t3 - t2:.1f} s\n")
    written = [
        (log.name, "the recorded run (railsim info {path})"),
        (table.name, "the estimates table"),
        (rrd.name, "the Rerun recording"),
        (report.name, "the one-run report"),
        (Path(figure).name, "estimates against truth"),
    ]
    return written, t3 - t0
