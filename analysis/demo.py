"""``railsim demo``: the README's main job."""

from __future__ import annotations

import time
from pathlib import Path


def run_demo(out_dir: str | Path = "out", quiet: bool = False) -> int:
    """One Model 2 run on Variation A with the oracle LQR, recorded to ``out_dir/demo.mcap``."""
    from railsim.recording import format_info, log_info

    from railsim.controllers import make_controller
    from railsim.params import RunSettings
    from railsim.run import record_run, summary

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    log = out / "demo.mcap"
    settings = RunSettings(model=2, variation="A", track="straight", duration_s=60.0, seed=1)
    start = time.perf_counter()
    result = record_run(settings, make_controller("oracle"), log, controller_name="oracle")
    elapsed = time.perf_counter() - start
    if not quiet:
        print(
            f"simulated {settings.duration_s:g} s of Model 2 (Variation A, oracle LQR) "
            f"in {elapsed:.2f} s"
        )
        print(f"wrote {log}")
        print("  " + ", ".join(f"{k} {v:.3g}" for k, v in summary(result).items()))
        print(format_info(log_info(log)))
        print(f"next: railsim export {log} --out {out / 'demo.parquet'}")
    return 0
