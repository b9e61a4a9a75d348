"""The output policy (railsim.outputs): every command that writes leaves the user's files as they
were unless it completes, never writes over one of its inputs, and never interleaves with a
second copy of itself."""

import hashlib
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from railsim.cli import main
from railsim.outputs import AtomicOutput, OutputBusyError, OutputError, check_outputs
from railsim.recording import OpenLog, Recorder, read_log, recover_log


def run_cli(*args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "railsim.cli", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=180,
        **kw,
    )


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.suffix in (".tmp", ".partial"))


@pytest.fixture(scope="module")
def log(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("outputs") / "run.mcap"
    argv = ["simulate", "--model", "2", "--duration", "2", "--seed", "3", "--out", str(out)]
    assert main([*argv, "--quiet"]) == 0
    return out


@pytest.fixture(scope="module")
def csv(tmp_path_factory, log) -> Path:
    data = read_log(log, topics=["/front/yaw_rate", "/front/torque"])
    t_ns = data["/front/yaw_rate"].t_ns
    path = tmp_path_factory.mktemp("outputs-csv") / "run.csv"
    pl.DataFrame(
        {
            "time": (t_ns - t_ns[0]) / 1e9,
            "gyro": data["/front/yaw_rate"].columns["yaw_rate_rad_s"],
            "tq": data["/front/torque"].columns["torque_N_m"],
        }
    ).write_csv(path)
    return path


def writing_commands(log: Path, csv: Path) -> dict[str, tuple[Path, list]]:
    """command -> (its input, argv with OUT standing for the output)."""
    csv_map = ["--map", "yaw_rate=gyro", "--map", "torque=tq", "--time-column", "time"]
    return {
        "replay --out": (log, ["replay", log, "--estimator", "lse", "--quiet", "--out", "OUT"]),
        "replay --rrd": (log, ["replay", log, "--estimator", "lse", "--quiet", "--rrd", "OUT"]),
        "export": (log, ["export", log, "--out", "OUT"]),
        "export-foxglove": (log, ["export-foxglove", log, "--out", "OUT"]),
        "import-csv": (csv, ["import-csv", csv, *csv_map, "--out", "OUT"]),
        "recover": (log, ["recover", log, "--out", "OUT"]),
    }


COMMANDS = ["replay --out", "replay --rrd", "export", "export-foxglove", "import-csv", "recover"]


@pytest.mark.parametrize("command", COMMANDS)
@pytest.mark.parametrize("how", ["same path", "hard link", "symbolic link"])
def test_an_output_over_the_input_is_refused_and_the_input_kept(command, how, log, csv, tmp_path):
    source, argv = writing_commands(log, csv)[command]
    before = digest(source)
    out = {
        "same path": source,
        "hard link": tmp_path / f"hard{source.suffix}",
        "symbolic link": tmp_path / f"soft{source.suffix}",
    }[how]
    if how == "hard link":
        os.link(source, out)
    elif how == "symbolic link":
        out.symlink_to(source)
    proc = run_cli(*[out if a == "OUT" else a for a in argv], "--force")
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "is the input" in lines[0], proc.stderr
    assert digest(source) == before
    assert leftovers(source.parent) == [] and leftovers(tmp_path) == []


def test_two_outputs_of_one_command_must_differ(log, tmp_path):
    out = tmp_path / "est"
    proc = run_cli("replay", log, "--estimator", "lse", "--out", out, "--rrd", out)
    assert proc.returncode == 2 and "are the same file" in proc.stderr
    assert not out.exists()


@pytest.mark.parametrize("command", COMMANDS)
def test_an_existing_output_is_kept_without_force_and_replaced_with_it(command, log, csv, tmp_path):
    _, argv = writing_commands(log, csv)[command]
    suffix = {"replay --out": ".parquet", "replay --rrd": ".rrd", "export": ".csv"}
    out = tmp_path / f"existing{suffix.get(command, '.mcap')}"
    out.write_bytes(b"the user's file")
    args = [out if a == "OUT" else a for a in argv]
    proc = run_cli(*args)
    assert proc.returncode == 2 and "--force" in proc.stderr, proc.stderr
    assert out.read_bytes() == b"the user's file"
    proc = run_cli(*args, "--force")
    assert proc.returncode == 0, proc.stderr
    assert out.read_bytes() != b"the user's file" and out.stat().st_size > 0
    assert leftovers(tmp_path) == []


@pytest.mark.parametrize("target", ["/dev/null", "fifo", "folder"])
def test_an_output_that_is_not_a_regular_file_is_refused(target, log, tmp_path):
    if target == "fifo":
        target = tmp_path / "fifo"
        os.mkfifo(target)
    elif target == "folder":
        target = tmp_path / "folder"
        target.mkdir()
    proc = run_cli("export", log, "--out", target, "--format", "csv", "--force")
    assert proc.returncode == 2, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and str(target) in proc.stderr
    assert Path("/dev/null").is_char_device()


def test_a_symbolic_link_output_is_followed_and_stays_a_link(log, tmp_path):
    real = tmp_path / "real.parquet"
    real.write_bytes(b"old")
    link = tmp_path / "link.parquet"
    link.symlink_to(real)
    assert main(["export", str(log), "--out", str(link), "--force"]) == 0
    assert link.is_symlink() and pl.read_parquet(real).height > 0


def test_a_failing_simulate_leaves_the_existing_file_as_it_was(tmp_path):
    """An estimator failing on its first sample, after the output is claimed."""
    out = tmp_path / "run.mcap"
    out.write_bytes(b"yesterday's run")
    failing = [
        "simulate", "--duration", "2", "--out", out, "--force",
        "--controller", "self-tuning", "--estimator", "benchmarks.user_data:failing_estimator",
    ]  # fmt: skip
    proc = run_cli(*failing)
    assert proc.returncode == 1, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert out.read_bytes() == b"yesterday's run"
    assert leftovers(tmp_path) == []


def wait_for(path: Path, size: int, proc: subprocess.Popen, timeout_s: float = 120) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists() and path.stat().st_size >= size:
            return
        assert proc.poll() is None, proc.stderr.read()
        time.sleep(0.05)
    raise AssertionError(f"{path} did not reach {size} bytes")


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_an_interrupted_simulate_keeps_a_recoverable_partial_log(signum, tmp_path):
    out = tmp_path / "run.mcap"
    out.write_bytes(b"yesterday's run")
    proc = subprocess.Popen(
        [sys.executable, "-m", "railsim.cli", "simulate", "--duration", "600", "--quiet",
         "--out", str(out), "--force"],
        stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    partial = tmp_path / "run.mcap.partial"
    wait_for(partial, 2_000_000, proc)
    proc.send_signal(signal.SIGSTOP)  # mid-recording, however fast the machine
    proc.send_signal(signum)
    proc.send_signal(signal.SIGCONT)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 128 + signum, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "interrupted" in lines[0] and "railsim recover" in lines[0], err
    assert out.read_bytes() == b"yesterday's run"
    fixed = tmp_path / "fixed.mcap"
    result = recover_log(partial, fixed)
    assert result.messages > 0
    assert read_log(fixed, topics=["/front/yaw_rate"])["/front/yaw_rate"].t_ns.size > 300


def test_two_simulates_to_one_path_one_refused_the_other_complete(tmp_path):
    out = tmp_path / "run.mcap"
    argv = [sys.executable, "-m", "railsim.cli", "simulate", "--duration", "60", "--quiet"]
    first = subprocess.Popen([*argv, "--out", str(out)], stderr=subprocess.PIPE, text=True)
    wait_for(tmp_path / "run.mcap.partial", 1, first)
    first.send_signal(signal.SIGSTOP)  # mid-recording, however fast the machine
    try:
        second = run_cli(*argv[3:], "--out", out, "--force")
    finally:
        first.send_signal(signal.SIGCONT)
    assert second.returncode in (1, 2), second.stderr
    assert "another process is writing" in second.stderr, second.stderr
    assert len(second.stderr.strip().splitlines()) == 1
    _, err = first.communicate(timeout=180)
    assert first.returncode == 0, err
    with OpenLog(out) as opened:
        assert not opened.truncated
    t_ns = read_log(out, topics=["/front/yaw_rate"])["/front/yaw_rate"].t_ns
    assert t_ns.size == 60 * 300 and np.all(np.diff(t_ns) > 0)
    assert leftovers(tmp_path) == []


FULL_DISK_CASES = {
    "export": ["export", "BIG", "--out", "OUT.csv"],
    "replay --out": ["replay", "BIG", "--estimator", "lse", "--out", "OUT.parquet", "--quiet"],
    "replay --rrd": ["replay", "BIG", "--estimator", "lse", "--rrd", "OUT.rrd", "--quiet"],
    "simulate": ["simulate", "--model", "2", "--duration", "300", "--out", "OUT.mcap", "--quiet"],
    "recover": ["recover", "BIG", "-o", "OUT.mcap"],
}


@pytest.mark.parametrize("command", FULL_DISK_CASES)
def test_a_full_disk_fails_naming_the_file_and_keeps_the_old_one(command, big_log, tmp_path):
    """RLIMIT_FSIZE stands in for a full disk: the write fails (EFBIG) part way."""
    argv = [a.replace("BIG", str(big_log)) for a in FULL_DISK_CASES[command]]
    argv = [a.replace("OUT", str(tmp_path / "old")) for a in argv]
    out = Path(next(a for a in argv if a.startswith(str(tmp_path))))
    out.write_bytes(b"the user's file")
    limit = (
        "import resource, signal, sys;"
        "signal.signal(signal.SIGXFSZ, signal.SIG_IGN);"
        "resource.setrlimit(resource.RLIMIT_FSIZE, (2_000_000, 2_000_000));"
        "from railsim.cli import main; sys.exit(main(sys.argv[1:]))"
    )
    proc = subprocess.run(
        [sys.executable, "-c", limit, *argv, "--force"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 1, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and str(out) in lines[0], proc.stderr
    assert out.read_bytes() == b"the user's file"
    assert leftovers(tmp_path) == []


# the policy itself, without the commands


def test_atomic_output_renames_only_when_complete(tmp_path):
    path = tmp_path / "x.bin"
    path.write_bytes(b"old")
    with AtomicOutput(path) as out:
        os.write(out.fd, b"new")
        assert path.read_bytes() == b"old" and Path(out.partial).exists()
    assert path.read_bytes() == b"new" and leftovers(tmp_path) == []
    with pytest.raises(RuntimeError), AtomicOutput(path) as out:
        os.write(out.fd, b"half")
        raise RuntimeError("failed")
    assert path.read_bytes() == b"new" and leftovers(tmp_path) == []


def test_a_second_writer_is_refused_while_the_first_holds_the_temporary(tmp_path):
    path = tmp_path / "x.bin"
    with AtomicOutput(path):
        with pytest.raises(OutputBusyError, match="another process is writing"):
            AtomicOutput(path)
    assert path.exists() and leftovers(tmp_path) == []


def test_a_name_taken_while_writing_is_not_overwritten(tmp_path):
    path = tmp_path / "x.bin"
    out = AtomicOutput(path)
    os.write(out.fd, b"mine")
    path.write_bytes(b"someone else's")
    with pytest.raises(OutputBusyError, match="kept as"):
        out.commit()
    assert path.read_bytes() == b"someone else's"
    assert Path(out.partial).read_bytes() == b"mine"


def test_a_temporary_left_by_a_killed_writer_is_named(tmp_path):
    path = tmp_path / "x.bin"
    (tmp_path / "x.bin.tmp").write_bytes(b"")
    with pytest.raises(OutputBusyError, match="left by a killed write"):
        AtomicOutput(path)


def test_an_interrupted_recording_keeps_its_partial_log(tmp_path):
    path = tmp_path / "run.mcap"
    with pytest.raises(KeyboardInterrupt) as info:
        with Recorder(path, keep_interrupted=True) as rec:
            rec.add_topic("/front/torque", ["torque_N_m"])
            rec.write("/front/torque", np.array([0, 1]), {"torque_N_m": np.array([1.0, 2.0])})
            raise KeyboardInterrupt
    assert not path.exists() and (tmp_path / "run.mcap.partial").exists()
    assert "railsim recover" in " ".join(info.value.__notes__)


def test_folder_outputs(tmp_path):
    folder = tmp_path / "report"
    folder.mkdir()
    (folder / "stale.png").write_bytes(b"old figure")
    inside = folder / "exp.toml"
    inside.write_text("")
    with pytest.raises(OutputError, match="holds the input"):
        check_outputs({"--out": folder}, [inside], force=True, folder=True)
    with pytest.raises(OutputError, match="--force"):
        check_outputs({"--out": folder}, [], folder=True)
    with AtomicOutput(folder, directory=True) as out:
        (Path(out.partial) / "tables.md").write_text("new")
        assert (folder / "stale.png").exists()
    assert sorted(p.name for p in folder.iterdir()) == ["tables.md"]
    with pytest.raises(RuntimeError), AtomicOutput(folder, directory=True) as out:
        (Path(out.partial) / "half.md").write_text("half")
        raise RuntimeError("failed")
    assert sorted(p.name for p in folder.iterdir()) == ["tables.md"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report"]


def test_signals_reach_the_main_thread_as_interrupts():
    from railsim.outputs import Interrupted, signals_as_interrupts

    with pytest.raises(Interrupted) as info, signals_as_interrupts():
        threading.Timer(0.05, os.kill, (os.getpid(), signal.SIGTERM)).start()
        time.sleep(5)
    assert info.value.exit_status == 143


@pytest.fixture(scope="module")
def big_log(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("outputs-big") / "big.mcap"
    argv = ["simulate", "--model", "2", "--duration", "600", "--out", str(out), "--quiet"]
    assert main(argv) == 0
    return out


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_an_interrupted_export_leaves_the_previous_table_and_no_temporary(
    signum, suffix, big_log, tmp_path
):
    """The signal lands while the table is written (polars catches SIGINT itself)."""
    out = tmp_path / f"old{suffix}"
    out.write_bytes(b"the user's table")
    proc = subprocess.Popen(
        [sys.executable, "-m", "railsim.cli", "export", str(big_log), "--out", str(out), "--force"],
        stderr=subprocess.PIPE,
        text=True,
    )
    wait_for(tmp_path / f"old{suffix}.tmp", 0, proc)
    proc.send_signal(signal.SIGSTOP)
    proc.send_signal(signum)
    proc.send_signal(signal.SIGCONT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + signum, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and f"{out} as it was" in lines[0], err
    assert out.read_bytes() == b"the user's table" and leftovers(tmp_path) == []
