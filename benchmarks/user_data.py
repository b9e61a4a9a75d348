"""The user's data against slips of the hand, interrupts and bad input (``docs/reliability.md``).

``python -m benchmarks.reliability_runs user-data`` runs every case of :data:`CASES` as a
fresh ``railsim`` process in a scratch folder and prints one markdown table row per case: the
command, its exit status, the first line it printed on stderr and what the folder holds
afterwards (the inputs byte-identical or not, the files added, changed or removed). Nothing in
the table is written by hand: it is what the commands did on this machine.
"""

from __future__ import annotations

import hashlib
import os
import resource
import shlex
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

#: The scratch folder's inputs, made once: a 2 s Model 2 run and its front channels as CSV.
LOG, CSV, TOML = "a.mcap", "c.csv", "exp.toml"


@dataclass(frozen=True)
class Case:
    """One thing a user does.

    Attributes
    ----------
    group : the table it goes in.
    what : the case, in words.
    argv : the ``railsim`` arguments (run in the scratch folder).
    setup : prepares the folder (an existing output, a link, a FIFO) before the command.
    signal_when : ``(file, bytes, signal)``: once ``file`` holds ``bytes``, the process is
        stopped, sent ``signal`` and continued (so the signal lands mid-write however fast
        the machine is).
    limit_bytes : the largest file the process may write (``RLIMIT_FSIZE``): a full disk.
    """

    group: str
    what: str
    argv: tuple[str, ...]
    setup: Callable[[Path], None] | None = None
    signal_when: tuple[str, int, int] | None = None
    limit_bytes: int | None = None
    children: bool = False


@dataclass
class Outcome:
    status: int
    line: str
    after: str
    seconds: float
    orphans: list[int] = field(default_factory=list)


def _existing(name: str, text: bytes = b"the user's file") -> Callable[[Path], None]:
    return lambda root: (root / name).write_bytes(text)


def _link(name: str, target: str, hard: bool) -> Callable[[Path], None]:
    def make(root: Path) -> None:
        if hard:
            os.link(root / target, root / name)
        else:
            (root / name).symlink_to(target)

    return make


def _fifo(name: str) -> Callable[[Path], None]:
    return lambda root: os.mkfifo(root / name)


def _report_folder(root: Path) -> None:
    (root / "rep").mkdir()
    (root / "rep" / "stale.png").write_bytes(b"the last report's figure")


def _large_log(root: Path) -> None:
    _run(root, ["simulate", "--model", "2", "--duration", "600", "--out", "big.mcap"])


#: The commands that take ``--quiet``.
QUIET = ("simulate", "replay", "report", "sweep", "demo")
CSV_MAP = ("--time-column", "time", "--map", "yaw_rate=gyro", "--map", "torque=tq")
SMALL_SWEEP = ("--runs", "2", "--duration", "30", "--workers", "2")

CASES: tuple[Case, ...] = (
    # an output over an input
    Case(
        "over an input",
        "replay's table over its log",
        ("replay", LOG, "--estimator", "lse", "--out", LOG),
    ),
    Case("over an input", "export over its log", ("export", LOG, "--out", LOG)),
    Case("over an input", "export-foxglove over its log", ("export-foxglove", LOG, "--out", LOG)),
    Case("over an input", "import-csv over its CSV", ("import-csv", CSV, *CSV_MAP, "--out", CSV)),
    Case(
        "over an input",
        "replay's .rrd over its log",
        ("replay", LOG, "--estimator", "lse", "--rrd", LOG),
    ),
    Case(
        "over an input",
        "replay --out X --rrd X",
        ("replay", LOG, "--estimator", "lse", "--out", "x", "--rrd", "x"),
    ),
    Case(
        "over an input",
        "export over its log through a hard link, --force",
        ("export", LOG, "--out", "hard.mcap", "--format", "csv", "--force"),
        setup=_link("hard.mcap", LOG, hard=True),
    ),
    Case(
        "over an input",
        "export over its log through a symbolic link, --force",
        ("export", LOG, "--out", "soft.mcap", "--format", "csv", "--force"),
        setup=_link("soft.mcap", LOG, hard=False),
    ),
    Case("over an input", "recover over its log, --force", ("recover", LOG, "-o", LOG, "--force")),
    # an existing output, a failure, an interrupt
    Case(
        "existing output",
        "simulate over an existing file",
        ("simulate", "--out", "old.mcap"),
        setup=_existing("old.mcap"),
    ),
    Case(
        "existing output",
        "simulate --force, the estimator fails at its first sample",
        (
            "simulate",
            "--out",
            "old.mcap",
            "--force",
            "--controller",
            "self-tuning",
            "--estimator",
            "benchmarks.user_data:failing_estimator",
        ),
        setup=_existing("old.mcap"),
    ),
    Case(
        "existing output",
        "Ctrl-C during simulate --force over an existing file",
        ("simulate", "--duration", "600", "--out", "old.mcap", "--force"),
        setup=_existing("old.mcap"),
        signal_when=("old.mcap.partial", 2_000_000, signal.SIGINT),
    ),
    Case(
        "existing output",
        "SIGTERM during simulate",
        ("simulate", "--duration", "600", "--out", "new.mcap"),
        signal_when=("new.mcap.partial", 2_000_000, signal.SIGTERM),
    ),
    Case(
        "existing output",
        "disk full during export --force over an existing table",
        ("export", "big.mcap", "--out", "old.csv", "--force"),
        setup=lambda root: (_large_log(root), _existing("old.csv")(root)),
        limit_bytes=5_000_000,
    ),
    Case(
        "existing output",
        "Ctrl-C during export --force over an existing table",
        ("export", "big.mcap", "--out", "old.csv", "--force"),
        setup=lambda root: (_large_log(root), _existing("old.csv")(root)),
        signal_when=("old.csv.tmp", 1, signal.SIGINT),
    ),
    Case(
        "existing output",
        "SIGTERM during recover",
        ("recover", "big.mcap", "-o", "fixed.mcap"),
        setup=_large_log,
        signal_when=("fixed.mcap.tmp", 1_000_000, signal.SIGTERM),
    ),
    Case(
        "existing output",
        "Ctrl-C during replay --rrd --force over an existing recording",
        ("replay", "big.mcap", "--estimator", "lse", "--rrd", "old.rrd", "--force"),
        setup=lambda root: (_large_log(root), _existing("old.rrd")(root)),
        signal_when=("old.rrd.tmp", 1, signal.SIGINT),
    ),
    Case(
        "existing output",
        "a device node as the output, --force",
        ("export", LOG, "--out", "/dev/null", "--format", "csv", "--force"),
    ),
    Case(
        "existing output",
        "a FIFO as the output, --force",
        ("export", LOG, "--out", "fifo.csv", "--force"),
        setup=_fifo("fifo.csv"),
    ),
    Case(
        "existing output",
        "report into a folder holding the last report, --force, Ctrl-C",
        ("report", "paper", *SMALL_SWEEP, "--out", "rep", "--force"),
        setup=_report_folder,
        signal_when=("rep.tmp", 1, signal.SIGINT),
        children=True,
    ),
    Case(
        "existing output",
        "SIGTERM during report",
        ("report", "paper", *SMALL_SWEEP, "--out", "rep2"),
        signal_when=("rep2.tmp", 1, signal.SIGTERM),
        children=True,
    ),
)


def _write(name: str, text: str | bytes) -> Callable[[Path], None]:
    def make(root: Path) -> None:
        data = text.encode() if isinstance(text, str) else text
        (root / name).write_bytes(data)

    return make


def _nan_log(root: Path) -> None:
    import numpy as np

    from railsim.recording import Recorder

    t_ns = np.arange(600, dtype=np.int64) * 3_333_333
    nan = np.full(600, np.nan)
    with Recorder(root / "nan.mcap") as rec:
        rec.add_topic("/front/yaw_rate", ["yaw_rate_rad_s"])
        rec.add_topic("/front/torque", ["torque_N_m"])
        rec.write("/front/yaw_rate", t_ns, {"yaw_rate_rad_s": nan})
        rec.write("/front/torque", t_ns, {"torque_N_m": nan})


EXPERIMENT = """[experiment]
name = "big"
[defaults]
model = 1
variation = "A"
track = "straight"
duration_s = {duration}
runs = {runs}
[[cell]]
table = "t"
name = "lse"
estimator = "lse"
"""
REAR_ONLY_MAP = ("--map", "rear.yaw_rate=/front/yaw_rate.yaw_rate_rad_s")


def _model_1_log(root: Path) -> None:
    _run(root, ["simulate", "--model", "1", "--duration", "2", "--out", "m1.mcap"])


NAN_CSV = "time,gyro,tq\n0,0.1,1\nnan,0.2,2\n0.0067,0.3,3\n"

BAD_INPUT: tuple[Case, ...] = (
    Case(
        "bad input",
        "an unknown fault list as a parameter",
        ("simulate", "--param", "faults=garbage", "--out", "x.mcap"),
    ),
    Case(
        "bad input",
        "a structure set as a whole",
        ("simulate", "--param", "vehicle=3", "--out", "x.mcap"),
    ),
    Case(
        "bad input",
        "a dropout without times",
        ("simulate", "--fault", "dropout:front.yaw_rate", "--out", "x.mcap"),
    ),
    Case(
        "bad input",
        "a run too long for memory",
        ("simulate", "--duration", "1e12", "--out", "x.mcap"),
    ),
    Case("bad input", "a rate too high for memory", ("simulate", "--fs", "1e9", "--out", "x.mcap")),
    Case("bad input", "a rate too low", ("simulate", "--fs", "1", "--out", "x.mcap")),
    Case(
        "bad input",
        "a re-design rate of 0",
        ("simulate", "--controller", "self-tuning", "--redesign-hz", "0", "--out", "x.mcap"),
    ),
    Case(
        "bad input",
        "an import path that is not an estimator factory",
        ("replay", LOG, "--estimator", "os:system", "--out", "e.parquet"),
    ),
    Case(
        "bad input",
        "an estimator plugin calling sys.exit(0)",
        (
            "replay",
            LOG,
            "--estimator",
            "benchmarks.user_data:exiting_estimator",
            "--out",
            "e.parquet",
        ),
    ),
    Case(
        "bad input",
        "an estimator plugin returning junk",
        ("replay", LOG, "--estimator", "benchmarks.user_data:junk_estimator", "--out", "e.parquet"),
    ),
    Case(
        "bad input",
        "the same estimator twice",
        ("replay", LOG, "--estimator", "lse", "--estimator", "lse", "--out", "e.parquet"),
    ),
    Case(
        "bad input",
        "a key mapped twice",
        (
            "replay",
            LOG,
            "--map",
            "yaw_rate=/front/yaw_rate.yaw_rate_rad_s",
            "--map",
            "yaw_rate=/rear/yaw_rate.yaw_rate_rad_s",
            "--out",
            "e.parquet",
        ),
    ),
    Case(
        "bad input",
        "a rear yaw rate without a rear torque (a Model 1 log)",
        ("replay", "m1.mcap", *REAR_ONLY_MAP, "--out", "e.parquet"),
        setup=_model_1_log,
    ),
    Case(
        "bad input",
        "a mapped topic the log does not have",
        (
            "replay",
            LOG,
            "--map",
            "yaw_rate=/nope.z",
            "--map",
            "torque=/front/torque.torque_N_m",
            "--out",
            "e.parquet",
        ),
    ),
    Case(
        "bad input",
        "a log whose yaw rate and torque are all NaN",
        ("replay", "nan.mcap", "--estimator", "lse", "--out", "e.parquet"),
        setup=_nan_log,
    ),
    Case("bad input", "--start nan", ("replay", LOG, "--start", "nan", "--out", "e.parquet")),
    Case("bad input", "--end inf", ("replay", LOG, "--end", "inf", "--out", "e.parquet")),
    Case("bad input", "--window 1e300", ("replay", LOG, "--window", "1e300", "--out", "e.parquet")),
    Case("bad input", "--realtime abc", ("replay", LOG, "--realtime", "abc", "--rrd", "e.rrd")),
    Case("bad input", "--realtime nan", ("replay", LOG, "--realtime", "nan", "--rrd", "e.rrd")),
    Case("bad input", "export with an upper-case suffix", ("export", LOG, "--out", "x.CSV")),
    Case("bad input", "export with an unknown suffix", ("export", LOG, "--out", "x.txt")),
    Case("bad input", "an export of no row", ("export", LOG, "--start", "100", "--out", "x.csv")),
    Case(
        "bad input",
        "a CSV with a NaN time",
        ("import-csv", "nan.csv", *CSV_MAP, "--out", "x.mcap"),
        setup=_write("nan.csv", NAN_CSV),
    ),
    Case(
        "bad input",
        "a binary file as CSV",
        ("import-csv", "bin.csv", *CSV_MAP, "--out", "x.mcap"),
        setup=_write("bin.csv", bytes(range(256)) * 64),
    ),
    Case(
        "bad input",
        "a binary file as an experiment",
        ("sweep", "bin.toml", "--out", "s"),
        setup=_write("bin.toml", bytes(range(256)) * 4),
    ),
    Case(
        "bad input",
        "an experiment of 100000 runs",
        ("sweep", "big.toml", "--out", "s"),
        setup=_write("big.toml", EXPERIMENT.format(duration=60, runs=100000)),
    ),
    Case(
        "bad input",
        "an experiment with duration_s = 1e12",
        ("sweep", "long.toml", "--out", "s"),
        setup=_write("long.toml", EXPERIMENT.format(duration="1e12", runs=1)),
    ),
    Case(
        "bad input",
        "a sweep with --duration -5",
        ("sweep", "one.toml", "--duration", "-5", "--out", "s"),
        setup=_write("one.toml", EXPERIMENT.format(duration=10, runs=1)),
    ),
    Case(
        "bad input",
        "a sweep with --workers 0",
        ("sweep", "one.toml", "--workers", "0", "--out", "s"),
        setup=_write("one.toml", EXPERIMENT.format(duration=10, runs=1)),
    ),
    Case(
        "bad input",
        "a sweep into a folder that does not exist",
        ("sweep", "one.toml", "--out", "missing/s"),
        setup=_write("one.toml", EXPERIMENT.format(duration=10, runs=1)),
    ),
    Case("bad input", "report paper --runs 0", ("report", "paper", "--runs", "0", "--out", "r")),
)


def exiting_estimator(**options):
    """An estimator plugin that ends the process as it is built (a case above)."""
    raise SystemExit(0)


def _lse_with_update(update: Callable, options: dict):
    """The ``lse`` estimator with its ``update`` replaced (the plugins of the cases above)."""
    from estimators.registry import resolve

    inner = resolve("lse")(**options)

    class Plugin:
        estimate = inner.estimate

        def update(self, sample):
            return update(sample)

        def reset(self):
            inner.reset()

        def get_state(self):
            return inner.get_state()

        def set_state(self, state):
            inner.set_state(state)

    return Plugin()


def junk_estimator(**options):
    """An estimator whose update returns no estimate (a case above)."""
    return _lse_with_update(lambda sample: "junk", options)


def failing_estimator(**options):
    """An estimator factory whose estimator raises at its first sample (a case above)."""

    def update(sample):
        raise RuntimeError("this estimator always fails")

    return _lse_with_update(update, options)


def _command(argv: Sequence[str]) -> list[str]:
    return [sys.executable, "-m", "railsim.cli", *argv]


def _run(root: Path, argv: Sequence[str]) -> None:
    quiet = ["--quiet"] if argv[0] in QUIET else []
    subprocess.run(_command([*argv, *quiet]), cwd=root, check=True, capture_output=True)


def _snapshot(root: Path) -> dict[str, str]:
    out = {}
    for path in sorted(root.rglob("*")):
        if path.is_symlink():
            out[str(path.relative_to(root))] = "link"
        elif path.is_file():
            out[str(path.relative_to(root))] = hashlib.sha256(path.read_bytes()).hexdigest()
    return out


def _describe(before: dict[str, str], after: dict[str, str]) -> str:
    inputs = [LOG, CSV, TOML]
    kept = all(after.get(n) == before[n] for n in inputs)
    parts = ["inputs byte-identical" if kept else "**an input changed**"]
    added = sorted(set(after) - set(before))
    changed = sorted(n for n in set(before) & set(after) if before[n] != after[n])
    removed = sorted(set(before) - set(after))
    if changed:
        parts.append("changed: " + ", ".join(f"`{n}`" for n in changed))
    if removed:
        parts.append("removed: " + ", ".join(f"`{n}`" for n in removed))
    if added:
        parts.append("new: " + ", ".join(f"`{n}`" for n in added))
    if not (changed or removed or added):
        parts.append("nothing else written")
    return "; ".join(parts)


def _children(pid: int) -> list[int]:
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
            found.append(int(entry.name))
    return found


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def run_case(case: Case, root: Path) -> Outcome:
    """Run one case in ``root`` (which holds the inputs) and say what happened."""
    if case.setup is not None:
        case.setup(root)
    before = _snapshot(root)

    def limit() -> None:
        if case.limit_bytes is not None:
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
            resource.setrlimit(resource.RLIMIT_FSIZE, (case.limit_bytes, case.limit_bytes))

    start = time.monotonic()
    proc = subprocess.Popen(
        _command([*case.argv, "--quiet"] if case.argv[0] in QUIET else case.argv),
        cwd=root,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=limit,
    )
    seen_children: set[int] = set()
    if case.signal_when is not None:
        name, size, signum = case.signal_when
        target = root / name
        while proc.poll() is None:
            if target.exists() and (target.is_dir() or target.stat().st_size >= size):
                if case.children:
                    time.sleep(4.0)  # the workers have started and run for a while
                    seen_children.update(_children(proc.pid))
                proc.send_signal(signal.SIGSTOP)
                proc.send_signal(signum)
                proc.send_signal(signal.SIGCONT)
                start = time.monotonic()
                break
            time.sleep(0.02)
    _, err = proc.communicate(timeout=600)
    seconds = time.monotonic() - start
    time.sleep(0.5)
    lines = [line for line in err.splitlines() if line.strip()]
    line = lines[0] if lines else ""
    if len(lines) > 1:
        line += f" (+{len(lines) - 1} more lines)"
    line = line.replace(str(root) + os.sep, "")
    after = _describe(before, _snapshot(root))
    return Outcome(proc.returncode, line, after, seconds, [p for p in seen_children if _alive(p)])


def _inputs(root: Path) -> None:
    _run(root, ["simulate", "--model", "2", "--duration", "2", "--seed", "3", "--out", LOG])
    import polars as pl

    from railsim.recording import read_log

    data = read_log(root / LOG, topics=["/front/yaw_rate", "/front/torque"])
    t_ns = data["/front/yaw_rate"].t_ns
    pl.DataFrame(
        {
            "time": (t_ns - t_ns[0]) / 1e9,
            "gyro": data["/front/yaw_rate"].columns["yaw_rate_rad_s"],
            "tq": data["/front/torque"].columns["torque_N_m"],
        }
    ).write_csv(root / CSV)
    (root / TOML).write_text('[experiment]\nname = "x"\n')


def user_data(cases: Sequence[Case] | None = None, only: str | None = None) -> str:
    """The table of ``docs/reliability.md`` "The user's data": every case, run now."""
    cases = (*CASES, *BAD_INPUT) if cases is None else cases
    rows: dict[str, list[str]] = {}
    with tempfile.TemporaryDirectory(prefix="railsim-cases-") as scratch:
        pristine = Path(scratch) / "inputs"
        pristine.mkdir()
        _inputs(pristine)
        for i, case in enumerate(cases):
            if only is not None and only not in case.what:
                continue
            root = Path(scratch) / f"case{i}"
            subprocess.run(["cp", "-a", str(pristine), str(root)], check=True)
            outcome = run_case(case, root)
            command = "railsim " + shlex.join(case.argv)
            timing = f" after {outcome.seconds:.1f} s" if case.signal_when else ""
            orphans = f"; **{len(outcome.orphans)} workers left**" if outcome.orphans else ""
            if case.children and not outcome.orphans:
                orphans = "; no worker left"
            rows.setdefault(case.group, []).append(
                f"| {case.what} | `{command}` | {outcome.status}{timing} | "
                f"{outcome.line.replace('|', '/')} | {outcome.after}{orphans} |"
            )
            print(f"  {i + 1}/{len(cases)} {case.what}: {outcome.status}", file=sys.stderr)
            subprocess.run(["rm", "-rf", str(root)], check=True)
    out = []
    for group, lines in rows.items():
        out += [f"**{group}**", "", "| case | command | exit | stderr | afterwards |",
                "|---|---|---:|---|---|", *lines, ""]  # fmt: skip
    return "\n".join(out)
