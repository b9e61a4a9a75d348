"""What every benchmark shares: interleaved timing, the machine and the versions."""

from __future__ import annotations

import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Mapping
from datetime import date
from importlib.metadata import PackageNotFoundError, version

PACKAGES = (
    "numpy", "scipy", "numba", "control", "slycot", "padasip", "mcap", "polars", "rerun-sdk",
)  # fmt: skip


def versions() -> dict[str, str]:
    """Python and the versions of the packages the benchmarks touch."""
    out = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "not installed"
    return out


def machine() -> str:
    """CPU model, cores and architecture, e.g. ``"AMD EPYC 7B13, 2 cores, x86_64"``."""
    model = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{model or 'unknown CPU'}, {os.cpu_count()} cores, {platform.machine()}"


def today() -> str:
    return date.today().isoformat()


def interleaved(cases: Mapping[str, Callable[[], object]], repeats: int) -> dict[str, float]:
    """Median wall time of each case over ``repeats`` rounds, the cases interleaved within a
    round (so that a change of machine load hits all of them), after one warm-up round."""
    for fn in cases.values():
        fn()
    times: dict[str, list[float]] = {name: [] for name in cases}
    for _ in range(repeats):
        for name, fn in cases.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    return {name: statistics.median(ts) for name, ts in times.items()}


def run_measured(args: list[str]) -> tuple[float, float]:
    """Run ``python -m railsim.cli ARGS`` in a fresh process: (wall s, peak RSS MB) of it.

    The child reports its own peak resident set (``ru_maxrss``) after the command returns.
    """
    code = (
        "import resource, sys; from railsim.cli import main; rc = main(sys.argv[1:]); "
        "print('PEAK_RSS_KB', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, "
        "file=sys.stderr); sys.exit(rc)"
    )
    t0 = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-c", code, *args], capture_output=True, text=True, check=False
    )
    wall = time.perf_counter() - t0
    if done.returncode != 0:
        raise RuntimeError(f"railsim {' '.join(args)} failed: {done.stderr.strip()[-500:]}")
    peak = [ln for ln in done.stderr.splitlines() if ln.startswith("PEAK_RSS_KB")]
    return wall, int(peak[-1].split()[1]) / 1024.0
