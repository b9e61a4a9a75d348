"""``make bench``: every benchmark in this folder, results printed and written to results.md."""

from __future__ import annotations

import sys

from benchmarks import bench_simulate


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    smoke = "--smoke" in argv
    text = bench_simulate.main(smoke=smoke)
    print(text)
    if not smoke:
        with open("benchmarks/results.md", "w") as f:
            f.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
