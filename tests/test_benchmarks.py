"""The benchmarks run in smoke mode (tiny sizes) so they cannot rot; no timing is asserted."""

import pytest

from benchmarks import bench_end_to_end, bench_estimator, bench_lqr, bench_simulate


def test_simulation_benchmark_smoke():
    text, headline = bench_simulate.main(smoke=True)
    assert "forced_response" in text and "× real time" in text
    assert headline["sim_model2_selftuning_x_realtime"] > 0


def test_estimator_benchmark_smoke():
    text, headline = bench_estimator.main(smoke=True)
    assert "padasip" in text and "numpy" in text
    assert set(headline) >= {
        "estimator_tick_samples_per_s", "padasip_rls_samples_per_s", "numpy_loop_samples_per_s"
    }  # fmt: skip


def test_lqr_benchmark_smoke():
    text, headline = bench_lqr.main(smoke=True)
    # the warm-started Newton iteration lands on scipy's CARE solution
    line = next(ln for ln in text.splitlines() if ln.startswith("Newton"))
    difference = float(line.rsplit(" ", 1)[1].rstrip("."))
    assert difference < 1e-8
    assert all(v > 0 for v in headline.values())


@pytest.mark.slow
def test_end_to_end_benchmark_smoke():
    text, headline = bench_end_to_end.main(smoke=True)
    assert "replay 10 s, parquet + rrd" in text and "sweep of 2 runs" in text
    assert headline["replay_1h_model2_s"] is None  # smoke sizes report no headline


def test_startup_benchmark_smoke():
    from benchmarks import bench_startup

    text, headline = bench_startup.main(smoke=True)
    assert "simulate --duration 1 (warm)" in text and "--help" in text
    assert headline == {"cli_simulate_1s_wall_s": None}  # smoke sizes report no headline


def test_partial_run_keeps_the_other_sections():
    from benchmarks.__main__ import _merge_sections

    previous = "# Benchmarks\n\nheader\n\n## A\n\nold a\n\n## B\n\nold b\n"
    merged = _merge_sections(previous, ["## B\n\nnew b", "## C\n\nnew c"])
    assert merged == ["## A\n\nold a", "## B\n\nnew b", "## C\n\nnew c"]


def test_a_kept_figure_keeps_the_date_and_machine_of_the_run_that_measured_it():
    from benchmarks.__main__ import _provenance

    old_form = {
        "date": "2026-12-20",
        "machine": "B",
        "kept": {"date": "2026-12-16", "machine": "A", "keys": ["report_paper_s"]},
    }
    assert _provenance(old_form, "report_paper_s") == {"date": "2026-12-16", "machine": "A"}
    assert _provenance(old_form, "cli_simulate_1s_wall_s") == {"date": "2026-12-20", "machine": "B"}
    new_form = {"date": "2026-12-21", "machine": "C", "kept": {"x": {"date": "d", "machine": "m"}}}
    assert _provenance(new_form, "x") == {"date": "d", "machine": "m"}
    assert _provenance(new_form, "y") == {"date": "2026-12-21", "machine": "C"}
