"""The railsim console script: simulate, info, export, and its bad-input contract."""

import json
import subprocess
import sys

import polars as pl
import pytest

from railsim.cli import main


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "railsim.cli", *args], capture_output=True, text=True, timeout=120
    )


@pytest.fixture(scope="module")
def short_log(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "run.mcap"
    assert (
        main(
            [
                "simulate",
                "--model",
                "2",
                "--duration",
                "2",
                "--seed",
                "5",
                "--out",
                str(out),
                "--quiet",
            ]
        )
        == 0
    )
    return out


def test_simulate_info_json(short_log):
    proc = run_cli("info", str(short_log), "--json")
    assert proc.returncode == 0, proc.stderr
    info = json.loads(proc.stdout)
    topics = {c["topic"]: c for c in info["channels"]}
    for ws in ("front", "rear"):
        for name in ("yaw_rate", "states", "torque", "track", "truth", "true_states"):
            assert topics[f"/{ws}/{name}"]["samples"] == 600
    assert "/body/states" in topics
    assert info["duration_s"] == pytest.approx(599 / 300, abs=1e-6)
    assert info["metadata"]["run"]["model"] == "2"
    assert info["metadata"]["run"]["seed"] == "5"
    assert not info["truncated"]


def test_info_text(short_log):
    proc = run_cli("info", str(short_log))
    assert proc.returncode == 0
    assert "/front/yaw_rate" in proc.stdout


def test_export_table(short_log, tmp_path):
    out = tmp_path / "run.parquet"
    assert main(["export", str(short_log), "--out", str(out)]) == 0
    table = pl.read_parquet(out)
    assert {"t_s", "group", "yaw_rate_rad_s", "torque_N_m", "f11_N", "conicity"} <= set(
        table.columns
    )
    front = table.filter(pl.col("group") == "front")
    assert front.height == 600
    assert front["t_s"].min() == 0.0


def test_same_seed_same_bytes(tmp_path):
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    for p in (a, b):
        assert main(["simulate", "--duration", "1", "--seed", "9", "--out", str(p), "--quiet"]) == 0
    assert a.read_bytes() == b.read_bytes()


@pytest.mark.parametrize(
    "args,needle",
    [
        (["simulate", "--bogus"], "--bogus"),
        (["simulate", "--duration", "0"], "--duration"),
        (["simulate", "--param", "vehicle.wheelset.mass_kg=-3"], "mass_kg"),
        (["simulate", "--param", "vehicle.wheelset.nope=1"], "nope"),
        (["simulate", "--internal-rate", "1000"], "internal_rate_hz"),
        (["simulate", "--controller", "nominal", "--nominal-conicity", "-0.1"], "conicity"),
        (["simulate", "--controller", "nobody"], "nobody"),
        (["simulate", "--track", "curved", "--model", "1"], "curved"),
    ],
)
def test_bad_input_is_one_line_exit_2_and_leaves_no_file(tmp_path, args, needle):
    out = tmp_path / "x.mcap"
    proc = run_cli(*args, "--out", str(out))
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], proc.stderr
    assert "Traceback" not in proc.stderr
    assert not out.exists()


def test_unwritable_output_path(tmp_path):
    proc = run_cli("simulate", "--duration", "1", "--out", str(tmp_path / "missing" / "x.mcap"))
    assert proc.returncode == 2
    assert "does not exist" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


def test_info_on_a_missing_and_a_non_mcap_file(tmp_path):
    proc = run_cli("info", str(tmp_path / "none.mcap"))
    assert proc.returncode == 1 and len(proc.stderr.strip().splitlines()) == 1
    bad = tmp_path / "bad.mcap"
    bad.write_text("not a log")
    proc = run_cli("info", str(bad))
    assert proc.returncode == 1 and "Traceback" not in proc.stderr


def test_simulate_self_tuning_records_estimates_gains_and_events(tmp_path):
    out = tmp_path / "st.mcap"
    assert (
        main(
            [
                "simulate",
                "--controller",
                "self-tuning",
                "--estimator",
                "lae-vff",
                "--duration",
                "3",
                "--out",
                str(out),
                "--quiet",
            ]
        )
        == 0
    )
    from railsim.recording import read_events, read_log

    data = read_log(out)
    est = data["/front/estimate"]
    assert set(est.columns) == {"f11_hat_N", "f22_hat_N", "f_wheel_hat_N", "conicity_hat", "valid"}
    assert len(est.t_ns) == 900
    assert len(data["/controller/gain"].columns) == 4
    kinds = {e["kind"] for e in read_events(out)}
    assert "redesign" in kinds


def test_guard_options_reach_the_controller(tmp_path, capsys):
    from railsim.recording import read_attachments

    out = tmp_path / "g.mcap"
    argv = ["simulate", "--duration", "1", "--out", str(out), "--quiet"]
    assert (
        main(
            argv
            + [
                "--plausible-conicity",
                "0.5",
            ]
        )
        == 2
    )
    assert "--plausible-conicity takes MIN,MAX" in capsys.readouterr().err
    # the run's true λ (0.4) is outside the range: the oracle's first design is refused
    assert main(argv + ["--plausible-conicity", "0.5,1"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.endswith("refused by the guard: implausible conicity") and "\n" not in err
    assert main(argv + ["--plausible-f", "1e6,3e7", "--max-radius", "0.9995", "--no-predict"]) == 0
    options = json.loads(read_attachments(out)["config.json"])["controller"]
    assert "f_range_N=(1000000.0, 30000000.0)" in options["guard"]
    assert options["predict_missing"] == "False"


def test_a_reader_that_goes_away_ends_the_command_quietly(short_log):
    """``railsim info log | head``: the pipe closed before the output is written is the
    SIGPIPE exit (141) with nothing on the standard error, as for other command-line tools."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "railsim.cli", "info", str(short_log)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    proc.stdout.close()  # the reader is gone before the first line
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 141 and err == b"", err
