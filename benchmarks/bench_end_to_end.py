"""End to end, each command in a fresh process (wall time and peak resident memory):

* recording: ``railsim simulate`` of a Model 2 run with the oracle LQR to MCAP;
* replay: that log through the three paper estimators, front and rear, writing the parquet
  estimates table, and again also writing the ``.rrd`` (for one hour of log, the headline
  ``replay_1h_model2_s``; memory for a 10-minute and a one-hour log, to show it stays flat);
* ``railsim report paper`` (10 seeds per cell, every table; the headline ``report_paper_s``).
  It is the longest benchmark by far; ``--skip-report`` leaves it out.
"""

from __future__ import annotations

import os
import tempfile

from benchmarks import common
from replay.run import STATE_ESTIMATORS

ESTIMATORS = ("lse", "lae", "lae-vff")
#: The estimators that identify the contact, beside the paper's best (what a field user runs:
#: the replay's default state estimators, replay.run.STATE_ESTIMATORS).
WORKING_ESTIMATORS = (*STATE_ESTIMATORS, "lae-vff")


def record(duration_s: float, log: str) -> tuple[float, float]:
    """(wall s, peak RSS MB) of ``railsim simulate`` recording ``duration_s`` of Model 2 with
    the oracle LQR to ``log``, in a fresh process: the command line's recording path
    (``record_1h_model2_peak_rss_mb`` for one hour). Alone:
    ``python -c "from benchmarks.bench_end_to_end import record; print(record(3600, 'x.mcap'))"``.
    """
    return common.run_measured(
        ["simulate", "--model", "2", "--duration", str(duration_s), "--controller", "oracle",
         "--out", log, "--quiet", "--force"]
    )  # fmt: skip


def main(smoke: bool = False, skip_report: bool = False) -> tuple[str, dict[str, float | None]]:
    durations = (5.0, 10.0) if smoke else (600.0, 3600.0)
    rows, headline = [], {}
    with tempfile.TemporaryDirectory() as tmp:
        for duration in durations:
            log = os.path.join(tmp, f"run_{duration:g}.mcap")
            wall, rss = record(duration, log)
            samples = duration * 300.0
            record_rss = rss
            rows.append(
                (f"record {duration:g} s Model 2 (oracle)", wall, rss, f"{samples / wall:,.0f}")
            )
            est = [a for e in ESTIMATORS for a in ("--estimator", e)]
            out = os.path.join(tmp, "est.parquet")
            wall, rss = common.run_measured(
                ["replay", log, *est, "--out", out, "--force", "--quiet"]
            )
            rows.append((f"replay {duration:g} s, parquet", wall, rss, f"{samples / wall:,.0f}"))
            rrd = os.path.join(tmp, "est.rrd")
            wall_rrd, rss_rrd = common.run_measured(
                ["replay", log, *est, "--out", out, "--rrd", rrd, "--force", "--quiet"]
            )
            rows.append(
                (f"replay {duration:g} s, parquet + rrd", wall_rrd, rss_rrd,
                 f"{samples / wall_rrd:,.0f}")
            )  # fmt: skip
        headline["replay_1h_model2_s"] = wall_rrd if not smoke else None
        headline["replay_peak_rss_mb"] = rss_rrd if not smoke else None
        headline["record_1h_model2_peak_rss_mb"] = record_rss if not smoke else None
        working = [a for e in WORKING_ESTIMATORS for a in ("--estimator", e)]
        wall_w, rss_w = common.run_measured(
            ["replay", log, *working, "--out", out, "--rrd", rrd, "--force", "--quiet"]
        )
        rows.append(
            (f"replay {durations[-1]:g} s through {', '.join(WORKING_ESTIMATORS)}, parquet + rrd",
             wall_w, rss_w, f"{durations[-1] * 300.0 / wall_w:,.0f}")
        )  # fmt: skip
        headline["replay_1h_model2_working_s"] = wall_w if not smoke else None
        if not skip_report:
            out_dir = os.path.join(tmp, "report")
            if smoke:
                exp = os.path.join(tmp, "tiny.toml")
                with open(exp, "w") as f:
                    f.write(
                        '[defaults]\nduration_s = 2\nruns = 2\n[[cell]]\ntable = "Table 4"\n'
                        'estimator = "lae-vff"\nvariation = "A"\n'
                    )
                wall, rss = common.run_measured(
                    ["sweep", exp, "--out", out_dir, "--force", "--quiet"]
                )
                rows.append(("sweep of 2 runs of 2 s", wall, rss, "—"))
            else:
                wall, rss = common.run_measured(
                    ["report", "paper", "--out", out_dir, "--force", "--quiet"]
                )
                rows.append(("report paper, 10 seeds per cell", wall, rss, "—"))
                headline["report_paper_s"] = wall
    lines = [
        "## End to end, one fresh process per command",
        "",
        "| command | wall s | peak RSS MB | log samples/s (300 Hz) |",
        "|---|---:|---:|---:|",
    ]
    lines += [f"| {name} | {wall:.2f} | {rss:,.0f} | {rate} |" for name, wall, rss, rate in rows]
    return "\n".join(lines), headline
