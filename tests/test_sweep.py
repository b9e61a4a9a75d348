"""Sweeps end to end: a reduced paper experiment through both executors, same results."""

import dataclasses

import numpy as np
import polars as pl
import pytest
from polars.testing import assert_frame_equal

from analysis.experiments import loads_experiment, paper_experiment
from analysis.paper import paper_values
from analysis.report import with_runs, write_report
from analysis.sweep import run_sweep, unique_tasks

SMALL = """
[experiment]
name = "small"
[defaults]
model = 1
track = "straight"
fs_hz = 300
lf = 3
duration_s = 3
runs = 2
[[cell]]
table = "Table 4"
estimator = "lse"
variation = ["A", "B"]
[[cell]]
table = "Table 5"
estimator = "lae-vff"
model = 2
track = "curved"
variation = "A"
"""


def test_local_pool_and_serial_give_identical_results():
    exp = loads_experiment(SMALL, "small.toml")
    serial = run_sweep(exp, workers=1)
    pooled = run_sweep(exp, workers=2)
    assert not serial.failures and not pooled.failures
    assert serial.run_metrics.height == 2 * 2 * 2 + 2 * 2 * 2  # cells × seeds × wheelsets × params
    assert_frame_equal(serial.run_metrics, pooled.run_metrics)


@pytest.mark.slow
def test_dask_local_cluster_gives_the_same_results():
    distributed = pytest.importorskip("distributed")
    exp = loads_experiment(SMALL, "small.toml")
    local = run_sweep(exp, workers=1)
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None
    ) as cluster:
        dask = run_sweep(exp, scheduler=cluster.scheduler_address)
    assert not dask.failures
    assert_frame_equal(dask.run_metrics, local.run_metrics)


def test_a_failing_run_is_reported_and_the_others_kept(monkeypatch):
    exp = loads_experiment(SMALL, "small.toml")
    bad = dataclasses.replace(exp.cells[0], fs_hz=-1.0)  # RunSettings refuses it inside the run
    exp = dataclasses.replace(exp, cells=(bad, *exp.cells[1:]))
    out = run_sweep(exp, workers=1)
    assert len(out.failures) == 2 and "sample_rate_hz" in out.failures[0][2]
    assert out.run_metrics["cell"].n_unique() == 2


def test_cells_sharing_runs_run_once():
    exp = paper_experiment()
    tasks = unique_tasks(exp)
    assert len(tasks) < sum(c.runs for c in exp.cells)


SHARED = """
[experiment]
name = "shared"
[defaults]
model = 1
track = "straight"
fs_hz = 300
duration_s = 8
runs = 1
variation = "A"
[[cell]]
table = "T"
estimator = "lse"
[[cell]]
table = "T"
estimator = "lae"
eps_min_paper = 0.08
eps_min_scale = "paper"
[[cell]]
table = "T"
estimator = "structured-vff-fast"
[[cell]]
table = "T"
estimator = "lse"
fs_hz = 500
"""


def test_a_group_shares_runs_exactly_and_only_where_the_gains_agree(monkeypatch):
    """Cells of one plant and seed share a simulation where the estimator's gains equal the
    run's (the paper's estimators, whose estimates the guard never accepts here), not where
    they differ (the structured estimator drives its own gain); every run's numbers are those
    of the run simulated alone."""
    from analysis import sweep

    exp = loads_experiment(SHARED, "shared.toml")
    groups = sweep.group_tasks(exp)
    assert sorted(g.size for g in groups) == [1, 3]  # fs 500 Hz is another plant
    simulated = []
    original = sweep._simulated

    def counted(cell, seed, keep_trace):
        simulated.append(cell.estimator)
        return original(cell, seed, keep_trace)

    monkeypatch.setattr(sweep, "_simulated", counted)
    grouped = {(o.run_key, o.seed): o for g in groups for o in sweep.run_group(g)}
    assert sorted(simulated) == ["lse", "lse", "structured-vff-fast"]  # lae replayed lse's
    monkeypatch.setattr(sweep, "_simulated", original)
    for g in groups:
        for task, traced in zip(g.runs, g.traced, strict=True):
            alone = sweep.run_task(task, keep_trace=traced)
            shared = grouped[(alone.run_key, alone.seed)]
            assert shared.error is None and alone.error is None
            assert_frame_equal(shared.metrics, alone.metrics)
            assert_frame_equal(shared.settling, alone.settling)
            assert_frame_equal(shared.trace, alone.trace)
            assert shared.guard == alone.guard


@pytest.mark.slow
def test_report_writes_every_cell_of_tables_2_to_5_beside_the_paper(tmp_path):
    exp = with_runs(paper_experiment(), 1, duration_s=2.0)
    outcome = write_report(exp, tmp_path, workers=2)
    assert not outcome["failures"]
    text = (tmp_path / "tables.md").read_text()
    for table in ("Table 2", "Table 3", "Table 4", "Table 5"):
        assert f"## {table}" in text
    summary = pl.read_csv(tmp_path / "summary.csv")
    assert summary.columns == [
        "table",
        "estimator",
        "model",
        "variation",
        "track",
        "wheelset",
        "fs_hz",
        "lf",
        "parameter",
        "runs",
        "e_m_pct",
        "steady_state_pct",
        "paper_e_m_pct",
        "paper_steady_state_pct",
    ]
    # every published number has a row with our value beside it
    paper = paper_values()
    assert summary["paper_e_m_pct"].drop_nulls().len() >= paper["e_m_pct"].drop_nulls().len()
    assert summary["e_m_pct"].null_count() == 0
    for name in (
        "run_metrics.csv",
        "run_metrics.parquet",
        "figure3_profiles.png",
        "figure4_table4_variation_A.png",
        "figure6_table5_models.png",
        "beyond_model2_curved_variation_A.png",
    ):
        assert (tmp_path / name).exists(), name
    assert "## Beyond the paper: paper estimators vs structured estimators" in text
    assert "## Identifiability" in text


NOISE = """
[experiment]
name = "noise"
[defaults]
duration_s = 3
runs = 1
variation = "B"
noise_scale = [0, 10]
[[cell]]
table = "Sensor noise"
estimator = "structured-vff-fast"
"""


def test_noise_sweep_scales_the_sensor_noise_and_draws_the_degradation(tmp_path):
    exp = loads_experiment(NOISE)
    outcome = write_report(exp, tmp_path, workers=1, compare_paper=False)
    assert not outcome["failures"]
    runs = pl.read_parquet(tmp_path / "run_metrics.parquet").filter(
        pl.col("parameter") == "f_wheel"
    )
    by_noise = dict(zip(runs["noise_scale"], runs["mape_pct"], strict=True))
    assert by_noise[10.0] > by_noise[0.0]  # noise costs accuracy
    assert (tmp_path / "noise_degradation.png").exists()
    assert runs["condition_number_median"].null_count() == 0
    assert (runs["condition_number_median"] >= 1.0).all()
    text = (tmp_path / "tables.md").read_text()
    assert "## Identifiability" in text and "## Table 2" not in text


def test_per_run_diagnostics_do_not_split_the_cells():
    from analysis.metrics import cell_metrics

    exp = loads_experiment(SMALL)
    sweep = run_sweep(exp, workers=1)
    assert "condition_number_median" in sweep.run_metrics.columns
    cells = cell_metrics(sweep.run_metrics)
    # one row per cell, wheelset and parameter, over both seeds
    assert (cells["runs"] == 2).all()
    assert cells.select("cell", "wheelset", "parameter").is_unique().all()


def test_demo_writes_every_output_and_the_structured_estimator_tracks(tmp_path):
    from analysis.demo import DEMO_ESTIMATORS, run_demo

    assert run_demo(tmp_path, quiet=True, duration_s=8.0) == 0
    for name in (
        "demo.mcap",
        "demo.rrd",
        "demo_estimates.parquet",
        "demo_report.md",
        "demo_estimates.png",
    ):
        assert (tmp_path / name).stat().st_size > 0, name
    table = pl.read_parquet(tmp_path / "demo_estimates.parquet")
    assert set(table["estimator"]) == set(DEMO_ESTIMATORS)
    report = (tmp_path / "demo_report.md").read_text()
    assert all(est in report for est in DEMO_ESTIMATORS)
    # the structured estimator follows the truth on both wheelsets: the settled second
    # half of the third segment (Variation A over 8 s: steps at 2, 4 and 6 s)
    late = table.filter(
        (pl.col("estimator") == "structured-vff-fast") & pl.col("t_s").is_between(5.0, 5.99)
    )
    error = ((late["f_wheel_hat_N"] - late["f11_N"]).abs() / late["f11_N"]).mean()
    assert error < 0.05  # measured 2.8 % (1 s of data, 1 s after the start of the segment)


CALIBRATION = """
[experiment]
name = "calibration"
[defaults]
model = 1
track = "straight"
fs_hz = 300
duration_s = 4
seeds = [100]
variation = "B"
[[cell]]
table = "Calibration"
estimator = "ekf"
[[cell]]
table = "Calibration"
estimator = "structured-lse"
controller = "oracle"
[[cell]]
table = "Calibration"
estimator = "lae-vff"
"""


def _replayed_coverage(cell, seed: int) -> pl.DataFrame:
    """The cell's run simulated afresh, replayed into its estimator (``replay.engine``, not
    the sweep's loop) and measured with ``interval_coverage``; the closed-loop estimates are
    checked to be the replay's."""
    from analysis.experiments import with_cell_descriptors
    from analysis.metrics import interval_coverage
    from analysis.sweep import estimator_options
    from estimators.selftuning import SelfTuningLqr
    from railsim.controllers import make_controller
    from railsim.simulate import simulate
    from replay.engine import Replayer, ReplaySettings, streams_of_run

    settings = cell.run_settings(seed)
    options = estimator_options(cell)
    if cell.controller == "self-tuning":
        controller = SelfTuningLqr(estimator=cell.estimator, estimator_options=options)
    else:
        controller = make_controller(cell.controller)
    result = simulate(settings, controller)
    streams = streams_of_run(result)
    replay = ReplaySettings(
        estimators=(cell.estimator,),
        vehicle=settings.vehicle,
        estimator_options={cell.estimator: options},
        sensor_noise=settings.noise,
    )
    table, _ = Replayer(replay, streams.wheelsets, streams.sample_rate_hz).feed(streams)
    if cell.controller == "self-tuning":
        recorded = result.records["/front/estimate"][:, :4]
        replayed = table.select("f11_hat_N", "f22_hat_N", "f_wheel_hat_N", "conicity_hat")
        np.testing.assert_array_equal(replayed.to_numpy(), recorded)
    frame = with_cell_descriptors(table, cell).with_columns(
        pl.lit(f"{cell.run_key}/{seed}").alias("run_id"), pl.lit(seed).alias("seed")
    )
    return interval_coverage(frame)


def test_report_measures_the_interval_coverage_of_each_cell(tmp_path):
    from analysis.tables import coverage_frame

    exp = loads_experiment(CALIBRATION, "calibration.toml")
    out = write_report(exp, tmp_path / "report", workers=1, compare_paper=False)
    assert not out["failures"]
    table = pl.read_csv(tmp_path / "report" / "coverage.csv")
    assert table.height == 3 * 3  # cells × (f11, f22, λ)
    assert_frame_equal(table, coverage_frame(out["sweep"].coverage), check_dtypes=False)
    for cell in exp.cells:
        want = _replayed_coverage(cell, 100)
        got = table.filter(pl.col("cell") == cell.key).sort("parameter")
        np.testing.assert_array_equal(got["samples"], want["samples"])
        np.testing.assert_array_equal(got["covered"], want["covered"])
        if cell.estimator == "lae-vff":  # no standard errors: no share, not 0 %
            assert (got["samples"] == 0).all() and got["coverage_pct"].is_null().all()
        else:
            assert (got["samples"] > 0).all()
            np.testing.assert_allclose(got["coverage_pct"], 100 * want["coverage"], rtol=1e-12)
    text = (tmp_path / "report" / "tables.md").read_text()
    section = text[text.index("## Calibration: interval coverage") :]
    rows = {
        cells[2]: cells[-3:]  # estimator: f11, f22, λ
        for line in section.splitlines()
        if line.startswith("| calibration_")
        for cells in [[c.strip() for c in line.strip("|").split("|")]]
    }
    assert rows["lae-vff"] == ["—", "—", "—"]
    ekf = table.filter(pl.col("estimator") == "ekf").sort("parameter")  # conicity, f11, f22
    shown = [f"{v:.1f}" for v in ekf["coverage_pct"]]
    assert rows["ekf"] == [shown[1], shown[2], shown[0]]
