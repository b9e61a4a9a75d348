"""``sweep`` and ``report`` stop on SIGINT and SIGTERM: workers gone, the output as it was.

The command runs as a child process (``python -m railsim.cli``) with two local workers; the
signal goes to that process only, as ``kill`` sends it, or to its whole process group, as a
Ctrl-C at a terminal does (the workers ignore SIGINT, so the parent still decides).
"""

import contextlib
import dataclasses
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest

from analysis.experiments import loads_experiment
from railsim.cli import main
from railsim.outputs import Interrupted

#: Runs long enough that a sweep is surely mid-way when the signal comes (40 runs of 30 s,
#: about 3 s of CPU each).
LONG = """
[experiment]
name = "long"
[defaults]
model = 1
track = "straight"
fs_hz = 300
lf = 3
duration_s = 30
runs = 40
[[cell]]
table = "Table 4"
estimator = "structured-vff-fast"
variation = "A"
"""

#: One short run: a complete report in a few seconds.
SHORT = LONG.replace("duration_s = 30", "duration_s = 2").replace("runs = 40", "runs = 1")

#: How long the tests wait for the workers to start, and for the command to stop, s.
START_TIMEOUT_S = 90.0
STOP_TIMEOUT_S = 10.0
#: CPU time the two workers have used together when the signal is sent, s.
WORKER_CPU_S = 5.0


def _descendants(pid: int) -> list[int]:
    """The processes below ``pid`` (psutil if installed, else the PPid of /proc/*/stat)."""
    try:
        import psutil
    except ImportError:
        pass
    else:
        try:
            return [p.pid for p in psutil.Process(pid).children(recursive=True)]
        except psutil.NoSuchProcess:
            return []
    parent_of = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
            except OSError:
                continue
            parent_of[int(entry)] = int(stat.rsplit(")", 1)[1].split()[1])
    found, frontier = [], [pid]
    while frontier:
        kids = [c for c, p in parent_of.items() if p in frontier]
        found += kids
        frontier = kids
    return found


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def _cpu_s(pid: int) -> float:
    """The CPU time ``pid`` has used, s (0 once it has gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _alive(pid: int) -> bool:
    """Running (a zombie, dead but not yet reaped by its new parent, is not)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return False
    except OSError:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        return True
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def _snapshot(folder: Path) -> dict[str, bytes] | None:
    if not folder.exists():
        return None
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def _leftovers(out: Path) -> list[str]:
    """Temporaries beside ``out`` (``out.tmp``, ``out.old-PID``)."""
    return sorted(p.name for p in out.parent.iterdir() if p.name.startswith(out.name + "."))


@dataclasses.dataclass
class Stopped:
    """What became of an interrupted command."""

    returncode: int | None  # None: still running STOP_TIMEOUT_S after the signal (then killed)
    stderr: str
    seconds: float  # from the signal to the end of the command
    started: list[int]  # the processes below it when the signal was sent
    alive: list[int]  # those still running a while after it ended (then killed)


def _interrupt(args: list[str], signum: int, *, group: bool = False) -> Stopped:
    """Start ``railsim ARGS``, wait until its two workers are into their runs, and send
    ``signum`` to it (to its whole process group, as a Ctrl-C at a terminal, if ``group``).
    Whatever is left running afterwards is killed, so a failing test leaves no process."""
    with tempfile.TemporaryFile("w+") as err:  # not a pipe: an orphan could hold it open
        proc = subprocess.Popen(
            [sys.executable, "-m", "railsim.cli", *args],
            stdout=subprocess.DEVNULL,
            stderr=err,
            text=True,
            start_new_session=group,
        )
        started: list[int] = []
        try:
            deadline = time.monotonic() + START_TIMEOUT_S
            workers: list[int] = []
            while len(workers) < 2 and proc.poll() is None and time.monotonic() < deadline:
                time.sleep(0.1)
                workers = [p for p in _descendants(proc.pid) if "spawn_main" in _cmdline(p)]
            assert len(workers) >= 2, f"no workers started: {proc.poll()=}"
            # the workers are into their runs: past their imports (about 1.5 s of CPU each)
            while sum(map(_cpu_s, workers)) < WORKER_CPU_S and time.monotonic() < deadline:
                time.sleep(0.1)
            assert proc.poll() is None, "the command ended before the signal"
            started = _descendants(proc.pid)
            sent = time.monotonic()
            if group:
                os.killpg(proc.pid, signum)
            else:
                proc.send_signal(signum)
            try:
                proc.wait(timeout=STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                pass
            seconds = time.monotonic() - sent
            returncode = proc.poll()
            # the resource tracker leaves once the parent has gone: give it a moment
            grace = time.monotonic() + 5.0
            while any(_alive(p) for p in started) and time.monotonic() < grace:
                time.sleep(0.1)
            alive = [p for p in started if _alive(p)]
        finally:
            proc.kill()
            for pid in filter(_alive, started):
                with contextlib.suppress(OSError):
                    os.kill(pid, signal.SIGKILL)
            proc.wait()
        err.seek(0)
        return Stopped(returncode, err.read(), seconds, started, alive)


def _check_stopped(result: Stopped, signum: int) -> None:
    name = signal.Signals(signum).name
    assert result.returncode == 128 + signum, result.stderr
    lines = result.stderr.splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith(f"error: interrupted ({name}); "), lines[0]
    assert "Traceback" not in result.stderr and "resource_tracker" not in result.stderr
    assert result.started and result.alive == []


@pytest.fixture
def long_toml(tmp_path: Path) -> Path:
    path = tmp_path / "long.toml"
    path.write_text(LONG)
    return path


def test_sigint_stops_a_sweep_its_workers_and_writes_nothing(tmp_path, long_toml, capsys):
    out = tmp_path / "report"
    args = ["sweep", str(long_toml), "--workers", "2", "--out", str(out), "--quiet"]
    result = _interrupt(args, signal.SIGINT)
    _check_stopped(result, signal.SIGINT)
    line = result.stderr.strip()
    assert " of 40 runs done" in line and line.endswith(f"{out} not written")
    done = int(line.split(" of 40 runs done")[0].rsplit(" ", 1)[1])
    assert 0 <= done < 40
    assert not out.exists()
    assert _leftovers(out) == []
    with capsys.disabled():
        print(f"\nsweep: SIGINT to exit {result.seconds:.2f} s, {done} of 40 runs done")


@pytest.mark.slow
def test_sigterm_stops_a_sweep_and_leaves_the_old_report_as_it_was(tmp_path, long_toml, capsys):
    out = tmp_path / "report"
    out.mkdir()
    (out / "tables.md").write_text("an earlier report\n")
    (out / "figures").mkdir()
    (out / "figures" / "figure.png").write_bytes(bytes(range(256)))
    before = _snapshot(out)
    args = ["sweep", str(long_toml), "--workers", "2", "--out", str(out), "--force", "--quiet"]
    result = _interrupt(args, signal.SIGTERM)
    _check_stopped(result, signal.SIGTERM)
    assert result.stderr.strip().endswith(f"nothing written, {out} as it was")
    assert _snapshot(out) == before
    assert _leftovers(out) == []
    with capsys.disabled():
        print(f"\nsweep: SIGTERM to exit {result.seconds:.2f} s: {result.stderr.strip()}")


@pytest.mark.slow
def test_sigint_stops_the_paper_report_and_leaves_the_old_one(tmp_path, capsys):
    out = tmp_path / "paper"
    out.mkdir()
    (out / "tables.md").write_text("an earlier report\n")
    before = _snapshot(out)
    args = ["report", "paper", "--runs", "2", "--duration", "30", "--workers", "2"]
    args += ["--out", str(out), "--force", "--quiet"]
    result = _interrupt(args, signal.SIGINT)
    _check_stopped(result, signal.SIGINT)
    assert re.search(r" \d+ of \d+ runs done; nothing written", result.stderr), result.stderr
    assert _snapshot(out) == before
    assert _leftovers(out) == []
    with capsys.disabled():
        print(f"\nreport: SIGINT to exit {result.seconds:.2f} s: {result.stderr.strip()}")


@pytest.mark.slow
def test_ctrl_c_to_the_process_group_is_decided_by_the_parent(tmp_path, long_toml, capsys):
    out = tmp_path / "report"
    args = ["sweep", str(long_toml), "--workers", "2", "--out", str(out), "--quiet"]
    result = _interrupt(args, signal.SIGINT, group=True)
    _check_stopped(result, signal.SIGINT)  # no KeyboardInterrupt from a worker
    assert not out.exists() and _leftovers(out) == []
    with capsys.disabled():
        print(f"\nsweep: SIGINT to the group to exit {result.seconds:.2f} s")


def test_an_interrupt_while_the_report_is_written_keeps_the_old_one(tmp_path, monkeypatch):
    import analysis.report
    from analysis.report import write_report

    def interrupted(sweep, out, **kwargs):
        (out / "tables.md").write_text("half a report")
        raise Interrupted(signal.SIGTERM)

    monkeypatch.setattr(analysis.report, "write_outputs", interrupted)
    out = tmp_path / "report"
    out.mkdir()
    (out / "tables.md").write_text("an earlier report\n")
    with pytest.raises(Interrupted) as caught:
        write_report(loads_experiment(SHORT), out, workers=1)
    assert caught.value.__notes__ == ["1 of 1 runs done", f"nothing written, {out} as it was"]
    assert _snapshot(out) == {"tables.md": b"an earlier report\n"}
    assert _leftovers(out) == []


def test_an_interrupted_pool_notes_the_runs_done_and_leaves_no_worker():
    import multiprocessing

    from analysis.sweep import run_sweep

    exp = loads_experiment(SHORT.replace("runs = 1", "runs = 6"))

    def interrupt_after_two(done: int, total: int) -> None:
        if done == 2:
            raise Interrupted(signal.SIGINT)

    with pytest.raises(Interrupted) as caught:
        run_sweep(exp, workers=2, progress=interrupt_after_two)
    assert caught.value.__notes__ == ["2 of 6 runs done"]
    assert multiprocessing.active_children() == []


def _run(args: list[str], capsys) -> tuple[int, str]:
    status = main(args)
    return status, capsys.readouterr().err


@pytest.mark.parametrize("workers", ["0", "-1"])
@pytest.mark.parametrize("command", [["report", "paper"], ["sweep", "EXP"]])
def test_workers_below_one_is_a_usage_error(tmp_path, capsys, command, workers):
    toml = tmp_path / "short.toml"
    toml.write_text(SHORT)
    command = [str(toml) if a == "EXP" else a for a in command]
    status, err = _run([*command, "--workers", workers, "--out", str(tmp_path / "r")], capsys)
    assert status == 2
    assert err == "error: --workers must be 1 or more (default: all cores)\n"
    assert not (tmp_path / "r").exists()


def test_wait_without_a_scheduler_is_a_usage_error(tmp_path, capsys):
    status, err = _run(["report", "paper", "--wait", "--out", str(tmp_path / "r")], capsys)
    assert status == 2 and "--scheduler" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "r").exists()


def test_an_existing_report_is_replaced_only_with_force_and_only_complete(tmp_path, capsys):
    toml = tmp_path / "short.toml"
    toml.write_text(SHORT)
    out = tmp_path / "report"
    out.mkdir()
    (out / "figure_of_an_earlier_report.png").write_bytes(b"stale")
    before = _snapshot(out)
    args = ["sweep", str(toml), "--workers", "1", "--out", str(out), "--quiet"]
    status, err = _run(args, capsys)
    assert status == 2 and err.count("\n") == 1
    assert "exists and is not empty; pass --force" in err
    assert _snapshot(out) == before
    status, err = _run([*args, "--force"], capsys)
    assert status == 0, err
    names = set(_snapshot(out))
    assert "figure_of_an_earlier_report.png" not in names
    assert {"tables.md", "summary.csv", "run_metrics.parquet"} <= names
    assert _leftovers(out) == []


def test_the_paper_report_into_a_non_empty_folder_is_refused_without_force(tmp_path, capsys):
    out = tmp_path / "paper"
    out.mkdir()
    (out / "tables.md").write_text("an earlier report\n")
    status, err = _run(["report", "paper", "--workers", "2", "--out", str(out)], capsys)
    assert status == 2
    refused = f"--out {out} exists and is not empty; pass --force to replace the folder"
    assert err == f"error: {refused}\n"
    assert _snapshot(out) == {"tables.md": b"an earlier report\n"}


@pytest.fixture
def scheduler_without_workers():
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(
        n_workers=0, processes=False, protocol="tcp", host="127.0.0.1", dashboard_address=None
    ) as cluster:
        yield cluster


def _no_worker_sweep(tmp_path, monkeypatch, cluster):
    """(experiment file, scheduler address, output folder) of a sweep sent to ``cluster``,
    with the no-worker timeout at 0.5 s."""
    import analysis.sweep

    monkeypatch.setattr(analysis.sweep, "NO_WORKERS_TIMEOUT_S", 0.5)
    toml = tmp_path / "short.toml"
    toml.write_text(SHORT)
    return toml, cluster.scheduler_address, tmp_path / "r"


def test_a_scheduler_without_workers_fails_in_one_line(
    tmp_path, capsys, monkeypatch, scheduler_without_workers
):
    toml, address, out = _no_worker_sweep(tmp_path, monkeypatch, scheduler_without_workers)
    args = ["sweep", str(toml), "--scheduler", address, "--out", str(out), "--quiet"]
    # in a thread, so that a sweep waiting forever fails the test instead of hanging it
    ended: list[int] = []
    sweep = threading.Thread(target=lambda: ended.append(main(args)), daemon=True)
    sweep.start()
    sweep.join(timeout=60.0)
    assert ended, "the sweep still waits for a worker"
    status, err = ended[0], capsys.readouterr().err
    assert status == 1
    assert err == (
        f"error: scheduler {address}: no workers connected after 0.5 s; "
        "start workers or pass --wait\n"
    )
    assert not out.exists() and _leftovers(out) == []


def test_with_wait_a_sweep_waits_for_a_worker(
    tmp_path, capsys, monkeypatch, scheduler_without_workers
):
    toml, address, out = _no_worker_sweep(tmp_path, monkeypatch, scheduler_without_workers)
    # the worker joins well after the timeout the sweep would fail at without --wait
    joins = threading.Timer(2.0, scheduler_without_workers.scale, (1,))
    joins.start()
    try:
        args = ["sweep", str(toml), "--scheduler", address, "--wait", "--out", str(out), "--quiet"]
        status, err = _run(args, capsys)
    finally:
        joins.cancel()
    assert status == 0, err
    assert err == f"waiting for a worker to connect to scheduler {address} (--wait)\n"
    assert (out / "tables.md").exists()
