"""Validation before work: each bad option, file or plugin is one line on stderr naming it,
exit status 2 (usage) or 1 (failure), and nothing is written."""

import sys
import tracemalloc

import numpy as np
import polars as pl
import pytest

from railsim.cli import main

PLUGINS = """
from estimators.base import ContactEstimate
from estimators.registry import create


class Junk:
    estimate = ContactEstimate(1.0, 1.0, 1.0, 0.1, False)

    def update(self, sample):
        return "junk"

    def reset(self):
        pass

    def get_state(self):
        return {}

    def set_state(self, state):
        pass


class ExitsInUpdate(Junk):
    def update(self, sample):
        raise SystemExit(3)


def junk(*, vehicle, sample_rate_hz, **settings):
    return Junk()


def exits(*, vehicle, sample_rate_hz, **settings):
    raise SystemExit(0)


def exits_in_update(*, vehicle, sample_rate_hz, **settings):
    return ExitsInUpdate()


def boom(*, vehicle, sample_rate_hz, **settings):
    raise RuntimeError("boom in the factory")


def number(*, vehicle, sample_rate_hz, **settings):
    return 42


def wrapped_lse(*, vehicle, sample_rate_hz, **settings):
    return create("lse", vehicle=vehicle, sample_rate_hz=sample_rate_hz, **settings)
"""


@pytest.fixture(scope="module")
def plugins(tmp_path_factory):
    folder = tmp_path_factory.mktemp("plugins")
    (folder / "railsim_test_plugins.py").write_text(PLUGINS)
    (folder / "railsim_test_broken.py").write_text("raise SystemExit(0)\n")
    sys.path.insert(0, str(folder))
    yield "railsim_test_plugins"
    sys.path.remove(str(folder))


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("logs")
    one, two = folder / "m1.mcap", folder / "m2.mcap"
    assert main(["simulate", "--duration", "2", "--out", str(one), "--quiet"]) == 0
    assert main(["simulate", "--model", "2", "--duration", "2", "--out", str(two), "--quiet"]) == 0
    return {"m1": str(one), "m2": str(two), "dir": folder}


def refused(capsys, argv, status, *needles):
    """Run the CLI; assert the exit status and one stderr line holding every needle."""
    capsys.readouterr()
    assert main(argv) == status
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("error: "), err
    for needle in needles:
        assert needle in lines[0], err
    return lines[0]


# --- case 1: --param ------------------------------------------------------------------------


@pytest.mark.parametrize(
    "param,needles",
    [
        ("faults=garbage", ["--param faults", "--fault"]),
        ("vehicle=3", ["--param vehicle", "VehicleParams", "vehicle.speed_m_s"]),
        ("vehicle.wheelset=3", ["--param vehicle.wheelset", "vehicle.wheelset.mass_kg"]),
        ("seed=1.5", ["--param seed", "not an integer"]),
        ("vehicle.speed_m_s=nan", ["--param vehicle.speed_m_s", "finite"]),
        ("vehicle.speed_m_s=fast", ["--param vehicle.speed_m_s", "not a number"]),
        ("nope=1", ["--param nope", "unknown field"]),
        ("track_settings.psd_form=zz", ["psd_form", "'zz'"]),
    ],
)
def test_param_keys_and_values(capsys, tmp_path, param, needles):
    out = tmp_path / "x.mcap"
    refused(capsys, ["simulate", "--param", param, "--out", str(out)], 2, *needles)
    assert not out.exists()


def test_param_given_twice(capsys, tmp_path):
    argv = ["simulate", "--param", "seed=1", "--param", "seed=2", "--out", str(tmp_path / "x")]
    refused(capsys, argv, 2, "--param seed", "twice")


# --- case 2: unbounded faults ---------------------------------------------------------------


@pytest.mark.parametrize(
    "spec,needles",
    [
        ("dropout:front.yaw_rate", ["needs end=", "start= defaults to 0", "front.yaw_rate"]),
        ("dropout:front.yaw_rate:start=0.5", ["needs end="]),
        ("stuck:front.yaw_angle:start=0.1", ["a stuck needs end="]),
    ],
)
def test_dropout_and_stuck_need_an_end(capsys, tmp_path, spec, needles):
    out = tmp_path / "x.mcap"
    refused(capsys, ["simulate", "--fault", spec, "--out", str(out)], 2, "--fault", *needles)
    assert not out.exists()


def test_bounded_dropout_and_unbounded_bias_run(tmp_path):
    out = tmp_path / "x.mcap"
    faults = ["--fault", "dropout:front.yaw_rate:start=0.5,end=0.6"]
    faults += ["--fault", "bias:front.yaw_angle:value=1e-4"]
    assert main(["simulate", "--duration", "1", *faults, "--out", str(out), "--quiet"]) == 0


# --- case 3: numbers, sizes -----------------------------------------------------------------


@pytest.mark.parametrize(
    "args,needles",
    [
        (["--duration", "1e12"], ["--duration 1e+12 s at --fs 300 Hz", "PB of memory", "RAM"]),
        (["--duration", "1", "--fs", "1e9"], ["--fs 1e+09", "of memory"]),
        (["--duration", "nan"], ["--duration", "'nan'"]),
        (["--duration", "inf"], ["--duration", "'inf'"]),
        (["--duration", "-5"], ["--duration", "'-5'"]),
        (["--fs", "1"], ["--fs 1", "track band"]),
        (["--fs", "nan"], ["--fs", "'nan'"]),
        (["--fs", "50", "--internal-rate", "50"], ["--internal-rate 50", "track band"]),
        (["--controller", "self-tuning", "--redesign-hz", "0"], ["--redesign-hz", "'0'"]),
        (["--redesign-hz", "10"], ["--redesign-hz", "self-tuning"]),
        (["--max-radius", "nan"], ["--max-radius"]),
        (["--seed", "-1"], ["--seed"]),
        (["--param", "duration_s=1e12"], ["--duration", "of memory"]),
    ],
)
def test_simulate_numbers(capsys, tmp_path, args, needles):
    out = tmp_path / "x.mcap"
    refused(capsys, ["simulate", *args, "--out", str(out)], 2, *needles)
    assert not out.exists()


@pytest.mark.parametrize(
    "args,needles",
    [
        (["--start", "nan"], ["--start", "'nan'"]),
        (["--end", "inf"], ["--end", "'inf'"]),
        (["--start", "-3"], ["--start", "'-3'"]),
        (["--window", "1e300"], ["--window", "'1e300'"]),
        (["--window", "nan"], ["--window"]),
        (["--realtime", "abc"], ["--realtime", "'abc' is not a number"]),
        (["--realtime", "nan"], ["--realtime", "'nan'"]),
        (["--redesign-hz", "0"], ["--redesign-hz", "'0'"]),
        (["--resample", "0"], ["--resample"]),
    ],
)
def test_replay_numbers(capsys, logs, tmp_path, args, needles):
    out = tmp_path / "e.parquet"
    refused(capsys, ["replay", logs["m1"], *args, "--out", str(out)], 2, *needles)
    assert not out.exists()


def test_export_times(capsys, logs, tmp_path):
    argv = ["export", logs["m1"], "--start", "nan", "--out", str(tmp_path / "e.csv")]
    refused(capsys, argv, 2, "--start")


@pytest.mark.parametrize(
    "args,needles",
    [
        (["report", "paper", "--runs", "0"], ["--runs", "1 or more"]),
        (["sweep", "analysis/experiments/noise.toml", "--duration", "-5"], ["--duration"]),
        (["sweep", "analysis/experiments/noise.toml", "--duration", "1e12"], ["--duration 1e+12"]),
    ],
)
def test_sweep_numbers(capsys, tmp_path, args, needles):
    out = tmp_path / "report"
    refused(capsys, [*args, "--out", str(out), "--quiet"], 2, *needles)
    assert not out.exists()


CELL = """
[[cell]]
table = "T"
estimator = "lse"
variation = "A"
model = 1
track = "straight"
"""


@pytest.mark.parametrize(
    "extra,needles",
    [
        ("fs_hz = 300\nduration_s = 1e12\nruns = 1\n", ["key 'duration_s'", "of memory"]),
        ("fs_hz = 2\nduration_s = 10\nruns = 1\n", ["key 'fs_hz'", "track band"]),
    ],
)
def test_experiment_file_runs_must_fit(capsys, tmp_path, extra, needles):
    path = tmp_path / "exp.toml"
    path.write_text(CELL + extra)
    argv = ["sweep", str(path), "--out", str(tmp_path / "r"), "--quiet"]
    refused(capsys, argv, 2, str(path), *needles)


@pytest.mark.parametrize("keep", ["all", "summary"])
def test_memory_estimate_bounds_the_arrays_and_the_measured_peak(keep):
    from railsim.controllers import make_controller
    from railsim.params import RunSettings, run_memory_bytes
    from railsim.simulate import simulate

    def estimate(duration: float) -> float:
        return run_memory_bytes(2, duration, 300.0, 3000.0, keep)

    # lower bound: the held track velocity alone, one float64 per plant step and wheelset
    assert estimate(100.0) >= 100 * 3000 * 2 * 8
    # the heaviest run (Model 2, curved track, self-tuning) stays under its estimate, and so
    # does what ten more seconds add (the fixed parts cancel)
    peaks = {}
    for duration in (10.0, 20.0):
        settings = RunSettings(model=2, track="curved", duration_s=duration)
        controller = make_controller("self-tuning", estimator="lae-vff")
        tracemalloc.start()
        simulate(settings, controller, keep=keep)
        peaks[duration] = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        assert peaks[duration] <= estimate(duration)
    assert peaks[20.0] - peaks[10.0] <= estimate(20.0) - estimate(10.0)


def test_a_run_that_keeps_its_samples_must_fit_while_its_summary_may():
    from railsim.controllers import make_controller
    from railsim.params import RunSettings, memory_limit_bytes, run_memory_bytes
    from railsim.simulate import simulate

    # a duration whose samples do not fit in memory but whose summary does
    per_s = run_memory_bytes(2, 1.0, 300.0, 3000.0) - run_memory_bytes(2, 0.0, 300.0, 3000.0)
    duration = 1.2 * memory_limit_bytes() / per_s
    assert run_memory_bytes(2, duration, 300.0, 3000.0, "summary") < memory_limit_bytes()
    settings = RunSettings(model=2, duration_s=duration)  # accepted: it can be streamed
    with pytest.raises(ValueError, match=r"keep='all'\) needs .* of memory"):
        simulate(settings, make_controller("oracle"))


# --- case 4: --map ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "maps,needles",
    [
        (["yaw_rate=/front/yaw_rate", "yaw_rate=/front/yaw_rate"], ["mapped twice"]),
        (["rear.yaw_rate=/front/yaw_rate"], ["--map rear.yaw_rate", "torque", "rear.torque="]),
        (["yaw_rate=/nosuch"], ["--map", "'/nosuch'"]),
        (["yaw_rate=/front/yaw_rate.nofield"], ["--map", "'nofield'"]),
    ],
)
def test_map_entries(capsys, logs, tmp_path, maps, needles):
    out = tmp_path / "e.parquet"
    argv = ["replay", logs["m1"], "--out", str(out), "--quiet"]
    for entry in maps:
        argv += ["--map", entry]
    refused(capsys, argv, 2, *needles)
    assert not out.exists()


# --- case 5: a log without a finite sample ---------------------------------------------------


@pytest.mark.parametrize("window", ["60", "0"])
def test_log_with_no_finite_yaw_rate_and_torque(capsys, logs, tmp_path, window):
    csv = tmp_path / "nan.csv"
    t = np.arange(600) / 300.0
    pl.DataFrame({"t_s": t, "yaw_rate": np.full(600, np.nan), "torque": np.ones(600)}).write_csv(
        csv
    )
    log, out = tmp_path / "nan.mcap", tmp_path / "e.parquet"
    maps = ["--map", "yaw_rate=yaw_rate", "--map", "torque=torque"]
    assert main(["import-csv", str(csv), *maps, "--out", str(log)]) == 0
    argv = ["replay", str(log), "--window", window, "--out", str(out), "--quiet"]
    refused(capsys, argv, 1, str(log), "no finite yaw-rate/torque sample on /front/yaw_rate")
    assert not out.exists()


# --- case 6: user estimators ----------------------------------------------------------------


@pytest.mark.parametrize(
    "name,status,needles",
    [
        ("os:system", 2, ["estimator 'os:system'", "os.system is not an estimator factory"]),
        ("PLUG:junk", 1, ["estimator 'PLUG:junk'", "--estimator", "'junk'"]),
        ("PLUG:exits", 1, ["estimator 'PLUG:exits'", "SystemExit(0)"]),
        ("PLUG:exits_in_update", 1, ["estimator 'PLUG:exits_in_update'", "SystemExit(3)"]),
        ("PLUG:boom", 1, ["estimator 'PLUG:boom'", "boom in the factory"]),
        ("PLUG:number", 1, ["estimator 'PLUG:number'", "returned int"]),
        ("railsim_test_broken:make", 1, ["estimator 'railsim_test_broken:make'", "SystemExit"]),
        ("no_such_module_here:make", 2, ["--estimator", "no_such_module_here"]),
    ],
)
def test_user_estimators(capsys, logs, plugins, tmp_path, name, status, needles):
    name = name.replace("PLUG", plugins)
    needles = [n.replace("PLUG", plugins) for n in needles]
    out = tmp_path / "e.parquet"
    argv = ["replay", logs["m1"], "--estimator", name, "--out", str(out), "--quiet"]
    refused(capsys, argv, status, *needles)
    assert not out.exists()


def test_user_estimator_in_simulate(capsys, plugins, tmp_path):
    out = tmp_path / "x.mcap"
    base = ["simulate", "--controller", "self-tuning", "--duration", "1", "--out", str(out)]
    refused(capsys, [*base, "--estimator", "os:system"], 2, "os.system")
    refused(capsys, [*base, "--estimator", f"{plugins}:junk"], 1, "--estimator", "'junk'")


def test_estimator_given_twice(capsys, logs, tmp_path):
    argv = ["replay", logs["m1"], "--estimator", "lae", "--estimator", "lae"]
    refused(capsys, [*argv, "--out", str(tmp_path / "e.parquet")], 2, "--estimator lae", "twice")


def test_a_guarded_user_estimator_gives_the_numbers_of_the_one_it_wraps(logs, plugins, tmp_path):
    tables = []
    for name in ("lse", f"{plugins}:wrapped_lse"):
        out = tmp_path / f"{name.replace(':', '_')}.parquet"
        argv = ["replay", logs["m2"], "--estimator", name, "--out", str(out), "--quiet"]
        assert main(argv) == 0
        tables.append(pl.read_parquet(out).drop("estimator"))
    assert tables[0].equals(tables[1])


def test_estimator_option_help_says_it_runs_code(capsys):
    with pytest.raises(SystemExit):
        main(["replay", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "runs its code" in text


# --- case 7: import-csv ---------------------------------------------------------------------


@pytest.mark.parametrize("bad", ["nan", "inf", "-inf", "1e30"])
def test_csv_time_not_finite(capsys, tmp_path, bad):
    csv = tmp_path / "t.csv"
    csv.write_text(f"t_s,yaw_rate,torque\n0,0.1,1\n{bad},0.2,2\n0.02,0.1,1\n")
    out = tmp_path / "c.mcap"
    maps = ["--map", "yaw_rate=yaw_rate", "--map", "torque=torque"]
    refused(capsys, ["import-csv", str(csv), *maps, "--out", str(out)], 1, str(csv), "line 3")
    assert not out.exists()


def test_csv_binary_file(capsys, tmp_path):
    blob = tmp_path / "blob.csv"
    blob.write_bytes(bytes(range(256)) * 40)
    out = tmp_path / "c.mcap"
    maps = ["--map", "yaw_rate=yaw_rate", "--map", "torque=torque"]
    refused(
        capsys, ["import-csv", str(blob), *maps, "--out", str(out)], 1, f"{blob}: not a text CSV"
    )


# --- case 8: binary TOML ----------------------------------------------------------------------


def test_binary_experiment_and_vehicle_files(capsys, logs, tmp_path):
    blob = tmp_path / "blob.toml"
    blob.write_bytes(b"\xd1\xff\x00\x01" * 100)
    refused(capsys, ["sweep", str(blob), "--out", str(tmp_path / "r")], 2, f"{blob}: not a text")
    argv = ["replay", logs["m1"], "--vehicle", str(blob), "--out", str(tmp_path / "e.parquet")]
    refused(capsys, argv, 2, f"{blob}: not a text")


# --- case 9: large sweeps ---------------------------------------------------------------------


def test_large_sweep_needs_yes(capsys, tmp_path):
    path = tmp_path / "big.toml"
    path.write_text(CELL + "fs_hz = 300\nduration_s = 120\nruns = 100000\n")
    out = tmp_path / "r"
    line = refused(capsys, ["sweep", str(path), "--out", str(out)], 2, "100000 runs", "--yes")
    assert "h of CPU" in line and not out.exists()
    refused(capsys, ["report", "paper", "--runs", "100", "--out", str(out)], 2, "--yes")


def test_sweep_size_counts_each_shared_run_once():
    from analysis.experiments import paper_experiment, sweep_size
    from analysis.sweep import unique_tasks

    experiment = paper_experiment()
    runs, cpu_s = sweep_size(experiment)
    assert runs == len(unique_tasks(experiment)) < sum(c.runs for c in experiment.cells)
    assert cpu_s > 0


def test_the_readme_states_the_sweep_size_limits_and_exit_statuses_of_the_code():
    import signal as sig
    from pathlib import Path

    from analysis.experiments import MAX_CPU_S_UNASKED, MAX_RUNS_UNASKED
    from railsim.outputs import Interrupted

    readme = Path(__file__).resolve().parents[1].joinpath("README.md").read_text()
    assert f"more than {MAX_RUNS_UNASKED} runs or about {MAX_CPU_S_UNASKED / 3600:g} h" in readme
    for signum in (sig.SIGINT, sig.SIGTERM):
        assert f"| {Interrupted(signum).exit_status} | interrupted by {signum.name}" in readme
