"""``make bench``: every benchmark, printed and written to ``benchmarks/results.md`` and the
headline figures to ``benchmarks/results.json``.

``python -m benchmarks [--smoke] [--skip-report] [--only NAME ...]``: ``--smoke`` runs tiny
sizes and writes nothing (what ``make test`` runs so that the benchmarks cannot rot);
``--skip-report`` leaves out the end-to-end ``railsim report paper`` (the longest by far);
``--only`` picks benchmarks by name (estimator, lqr, simulate, end_to_end, startup);
results.json then keeps the figures of the others from its previous version, with the date
and machine of the run that measured each under ``kept``, and results.md their sections;
``--report-s SECONDS`` records the wall time of a ``railsim report paper`` run measured
outside (the one that wrote ``docs/results/paper``) as ``report_paper_s``, with
``--skip-report``, and says so in results.md.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from benchmarks import (
    bench_end_to_end,
    bench_estimator,
    bench_lqr,
    bench_simulate,
    bench_startup,
    common,
)

BENCHMARKS = ("estimator", "lqr", "simulate", "end_to_end", "startup")
#: the headline keys of results.json, in order (None where a benchmark was not run).
#: the keys of results.json that describe a run rather than measure something
META = ("machine", "versions", "date", "kept")
HEADLINE_KEYS = (
    "estimator_tick_samples_per_s",
    "padasip_rls_samples_per_s",
    "numpy_loop_samples_per_s",
    "sim_model2_selftuning_x_realtime",
    "forced_response_x_realtime",
    "replay_1h_model2_s",
    "report_paper_s",
    "replay_peak_rss_mb",
    "cli_simulate_1s_wall_s",
    "structured_tick_samples_per_s",
    "ekf_tick_samples_per_s",
    "sim_model2_selftuning_structured_x_realtime",
    "replay_1h_model2_working_s",
    "record_1h_model2_peak_rss_mb",
    "fused_tick_samples_per_s",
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
        "startup": lambda: bench_startup.main(smoke=args.smoke),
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
    partial = set(args.only) != set(BENCHMARKS)
    if partial and os.path.exists("benchmarks/results.md"):
        with open("benchmarks/results.md") as f:
            sections = _merge_sections(f.read(), sections)
        header += [
            f"Only {', '.join(args.only)} ran on {common.today()}; the other sections are "
            "from the previous run.",
            "",
        ]
    if not args.smoke:
        with open("benchmarks/results.md", "w") as f:
            f.write("\n".join(header) + "\n" + "\n\n".join(sections) + "\n")
        results = {key: headline.get(key) for key in HEADLINE_KEYS}
        if partial and os.path.exists("benchmarks/results.json"):
            # a partial run: the figures of the benchmarks not run stay as they were
            with open("benchmarks/results.json") as f:
                previous = json.load(f)
            kept = {k: v for k, v in previous.items() if k not in headline and k not in META}
            results = {k: kept.get(k) if k not in headline else v for k, v in results.items()}
            results |= {k: v for k, v in kept.items() if k not in results}
            # where each kept figure comes from: the run that measured it
            results["kept"] = {
                k: _provenance(previous, k) for k in sorted(kept) if kept[k] is not None
            }
        results |= {k: v for k, v in headline.items() if k not in results}
        results |= {"machine": common.machine(), "versions": versions, "date": common.today()}
        results = {k: v for k, v in results.items() if k != "kept"} | (
            {"kept": results["kept"]} if "kept" in results else {}
        )
        with open("benchmarks/results.json", "w") as f:
            json.dump(results, f, indent=2)
            f.write("\n")
    return 0


def _provenance(previous: dict, key: str) -> dict[str, str]:
    """``{"date", "machine"}`` of the run that measured ``key`` of a previous results.json:
    its own entry under ``kept`` if it was kept there too (also the older form, one date and
    machine for a list of ``keys``), else the previous run's."""
    kept = previous.get("kept") or {}
    if isinstance(kept.get(key), dict):
        return kept[key]
    if key in kept.get("keys", ()):
        return {"date": kept.get("date"), "machine": kept.get("machine")}
    return {"date": previous.get("date"), "machine": previous.get("machine")}


def _merge_sections(previous: str, sections: list[str]) -> list[str]:
    """The ``## `` sections of a previous results.md with those of this run put in place
    (same title) or appended."""
    fresh = {text.splitlines()[0]: text for text in sections}
    merged = []
    for part in previous.split("\n## ")[1:]:
        text = "## " + part.strip("\n")
        merged.append(fresh.pop(text.splitlines()[0], text))
    return merged + list(fresh.values())


if __name__ == "__main__":
    sys.exit(main())
