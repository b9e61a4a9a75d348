"""``make bench``: every benchmark, printed and written to ``benchmarks/results.md`` and the
headline figures to ``benchmarks/results.json``.

``python -m benchmarks [--smoke] [--skip-report] [--only NAME ...]``: ``--smoke`` runs tiny
sizes and writes nothing (what ``make test`` runs so that the benchmarks cannot rot);
``--skip-report`` leaves out the end-to-end ``railsim report paper`` (the longest by far);
``--only`` picks benchmarks by name (estimator, lqr, simulate, end_to_end);
``--report-s SECONDS`` records the wall time of a ``railsim report paper`` run measured
outside (the one that wrote ``docs/results/paper``) as ``report_paper_s``, with
``--skip-report``, and says so in results.md.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from benchmarks import bench_end_to_end, bench_estimator, bench_lqr, bench_simulate, common

BENCHMARKS = ("estimator", "lqr", "simulate", "end_to_end")
#: the headline keys of results.json, in order (None where a benchmark was not run).
HEADLINE_KEYS = (
    "estimator_tick_samples_per_s",
    "padasip_rls_samples_per_s",
    "numpy_loop_samples_per_s",
    "sim_model2_selftuning_x_realtime",
    "forced_response_x_realtime",
    "replay_1h_model2_s",
    "report_paper_s",
    "replay_peak_rss_mb",
)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks")
    parser.add_argument("--smoke", action="store_true")
    parser.add_argument("--skip-report", action="store_true")
    parser.add_argument("--only", nargs="+", choices=BENCHMARKS, default=list(BENCHMARKS))
    parser.add_argument("--report-s", type=float, default=None, metavar="SECONDS")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    sections, headline = [], {}
    runners = {
        "estimator": lambda: bench_estimator.main(smoke=args.smoke),
        "lqr": lambda: bench_lqr.main(smoke=args.smoke),
        "simulate": lambda: bench_simulate.main(smoke=args.smoke),
        "end_to_end": lambda: bench_end_to_end.main(smoke=args.smoke, skip_report=args.skip_report),
    }
    for name in BENCHMARKS:
        if name in args.only:
            text, figures = runners[name]()
            print(text + "\n", flush=True)
            sections.append(text)
            headline.update(figures)
    versions = common.versions()
    header = [
        "# Benchmarks",
        "",
        f"{common.today()}, {common.machine()}; "
        + ", ".join(f"{k} {v}" for k, v in versions.items())
        + ". Written by `make bench` (`python -m benchmarks`).",
        "",
        f"Load average at the end: {', '.join(f'{v:.2f}' for v in os.getloadavg())} "
        f"(on {os.cpu_count()} cores; above 1 the other core was busy, and the numbers are "
        "lower than an idle machine gives).",
        "",
    ]
    if args.report_s is not None:
        headline["report_paper_s"] = args.report_s
        header += [
            f"`railsim report paper` was not run here: its {args.report_s:.0f} s are the wall "
            "time of the run that wrote `docs/results/paper` (`--report-s`).",
            "",
        ]
    elif args.skip_report and "end_to_end" in args.only:
        header += ["`railsim report paper` was not run (`--skip-report`).", ""]
    if not args.smoke:
        with open("benchmarks/results.md", "w") as f:
            f.write("\n".join(header) + "\n" + "\n\n".join(sections) + "\n")
        results = {key: headline.get(key) for key in HEADLINE_KEYS}
        results |= {k: v for k, v in headline.items() if k not in results}
        results |= {"machine": common.machine(), "versions": versions, "date": common.today()}
        with open("benchmarks/results.json", "w") as f:
            json.dump(results, f, indent=2)
            f.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
