"""Start-up: what a short command costs before and around its work, each in a fresh process.

* ``railsim simulate --duration 1`` (Model 1, oracle LQR), the headline
  ``cli_simulate_1s_wall_s``: the median wall time of 5 runs after one warm-up run, so the
  Python bytecode and numba caches are warm, as on every run after the first of an install;
* ``railsim --help`` for the floor of the interpreter and the parser;
* a 12 s run, long enough for the compiled loop (``railsim.simulate.PYTHON_LOOP_MAX_SAMPLES``):
  loaded from numba's cache, and compiled into an empty cache (``NUMBA_CACHE_DIR``), the
  first run of an install.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time

REPEATS = 5


def wall_s(args: list[str], env: dict[str, str] | None = None) -> float:
    """Wall time of ``python -m railsim.cli ARGS`` in a fresh process."""
    t0 = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-m", "railsim.cli", *args],
        capture_output=True,
        text=True,
        check=False,
        env=env,
    )
    wall = time.perf_counter() - t0
    if done.returncode != 0:
        raise RuntimeError(f"railsim {' '.join(args)} failed: {done.stderr.strip()[-500:]}")
    return wall


def median_wall_s(args: list[str], repeats: int) -> float:
    """The median of ``repeats`` runs after one warm-up run."""
    wall_s(args)
    return statistics.median(wall_s(args) for _ in range(repeats))


def main(smoke: bool = False) -> tuple[str, dict[str, float | None]]:
    repeats = 1 if smoke else REPEATS
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        log = os.path.join(tmp, "x.mcap")

        def simulate(duration: float) -> list[str]:
            return ["simulate", "--duration", f"{duration:g}", "--out", log, "--force", "--quiet"]

        short = median_wall_s(simulate(1.0), repeats)
        rows.append(("simulate --duration 1 (warm)", short))
        rows.append(("--help", median_wall_s(["--help"], repeats)))
        if not smoke:
            rows.append(("simulate --duration 12, compiled loop from the cache",
                         median_wall_s(simulate(12.0), repeats)))  # fmt: skip
            cache = os.path.join(tmp, "numba-cache")
            os.mkdir(cache)
            cold = wall_s(simulate(12.0), env={**os.environ, "NUMBA_CACHE_DIR": cache})
            rows.append(("simulate --duration 12, compiled into an empty cache (once)", cold))
    lines = [
        "## Start-up, one fresh process per command",
        "",
        f"Median of {repeats} runs after a warm-up run, except the one into an empty cache.",
        "",
        "| command | wall s |",
        "|---|---:|",
    ]
    lines += [f"| {name} | {wall:.2f} |" for name, wall in rows]
    return "\n".join(lines), {"cli_simulate_1s_wall_s": None if smoke else short}
