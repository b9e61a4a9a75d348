"""Sweeps end to end: a reduced paper experiment through both executors, same results."""

import dataclasses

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


def test_dask_local_cluster_gives_the_same_results():
    distributed = pytest.importorskip("distributed")
    exp = loads_experiment(SMALL, "small.toml")
    local = run_sweep(exp, workers=1)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  host="127.0.0.1", dashboard_address=None) as cluster:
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


def test_report_writes_every_cell_of_tables_2_to_5_beside_the_paper(tmp_path):
    exp = with_runs(paper_experiment(), 1, duration_s=2.0)
    outcome = write_report(exp, tmp_path, workers=2)
    assert not outcome["failures"]
    text = (tmp_path / "tables.md").read_text()
    for table in ("Table 2", "Table 3", "Table 4", "Table 5"):
        assert f"## {table}" in text
    summary = pl.read_csv(tmp_path / "summary.csv")
    assert summary.columns == [
        "table", "estimator", "model", "variation", "track", "wheelset", "fs_hz", "lf",
        "parameter", "runs", "e_m_pct", "steady_state_pct", "paper_e_m_pct",
        "paper_steady_state_pct",
    ]
    # every published number has a row with our value beside it
    paper = paper_values()
    assert summary["paper_e_m_pct"].drop_nulls().len() >= paper["e_m_pct"].drop_nulls().len()
    assert summary["e_m_pct"].null_count() == 0
    for name in ("run_metrics.csv", "run_metrics.parquet", "figure3_profiles.png",
                 "figure4_table4_variation_A.png", "figure6_table5_models.png"):
        assert (tmp_path / name).exists(), name
