"""Experiments over physical conditions: plant keys, a fixed controller, model mismatch."""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest
from polars.testing import assert_frame_equal

from analysis.experiments import ExperimentError, loads_experiment
from analysis.sweep import _simulated, run_settings, run_sweep
from railsim.cli import _apply_params
from railsim.params import RunSettings

#: a short cell of the cheapest state estimator (3 s, one seed outside the paper's 0-9)
CELL = """
[[cell]]
table = "Envelope"
estimator = "structured-vff-fast"
variation = "A"
duration_s = 3
seeds = [100]
"""


def _cells(extra: str = "", base: str = CELL):
    return loads_experiment(base + extra, "env.toml").cells


def test_plant_keys_give_the_run_simulate_param_gives():
    """A swept plant key gives the RunSettings ``railsim simulate --param`` builds, and the
    sweep's E_m is the MAPE of that run made by hand (Λ = 100/N Σ |θ̂ − θ| / θ)."""
    from estimators.lanes import DEFAULT_REDESIGN_HZ
    from estimators.selftuning import SelfTuningLqr
    from railsim.simulate import simulate

    cells = _cells(
        'plant = { "vehicle.speed_m_s" = [60, 83], "track_settings.roughness_m" = 4e-8 }'
    )
    assert [c.plant for c in cells] == [
        (("track_settings.roughness_m", 4e-8), ("vehicle.speed_m_s", 60.0)),
        (("track_settings.roughness_m", 4e-8),),  # 83 m/s is the default: dropped
    ]
    cell = cells[0]
    # RunSettings as cmd_simulate builds them (--duration 3 --seed 100 --fs 300)
    by_hand = _apply_params(
        RunSettings(duration_s=3, seed=100, sample_rate_hz=300, internal_rate_hz=3000),
        ["vehicle.speed_m_s=60", "track_settings.roughness_m=4e-8"],
    )
    assert run_settings(cell, 100) == by_hand
    assert by_hand.vehicle.speed_m_s == 60.0 and by_hand.track_settings.roughness_m == 4e-8

    result = simulate(by_hand, SelfTuningLqr("structured-vff-fast", DEFAULT_REDESIGN_HZ))
    est = result.records["/front/estimate"]
    truth = result.truth[:, 0]
    expected = {
        "f_wheel": 100 * np.mean(np.abs(est[:, 2] - truth[:, 0]) / truth[:, 0]),
        "conicity": 100 * np.mean(np.abs(est[:, 3] - truth[:, 2]) / truth[:, 2]),
    }
    sweep = run_sweep(loads_experiment(CELL + f"plant = {_inline(cell.plant)}"), workers=1)
    got = dict(sweep.run_metrics.select("parameter", "mape_pct").iter_rows())
    for parameter, value in expected.items():
        assert got[parameter] == pytest.approx(value, rel=1e-9)


def _inline(pairs) -> str:
    return "{ " + ", ".join(f'"{k}" = {v!r}' for k, v in pairs) + " }"


def test_mismatch_leaves_the_plant_untouched():
    """``estimator_vehicle`` changes the estimates, not the plant: under the oracle controller
    the true states are the same sample for sample, the estimates are not."""
    plain, wrong = _cells(
        'controller = "oracle"\nestimator_vehicle = { "wheelset.mass_kg" = [1250, "+5%"] }'
    )
    assert plain.estimator_vehicle == ()  # 1250 kg is the plant's: no mismatch
    assert wrong.estimator_vehicle == (("wheelset.mass_kg", "+5%"),)
    assert wrong.plant_key == plain.plant_key and wrong.run_key != plain.run_key
    assert run_settings(wrong, 100) == run_settings(plain, 100)
    plant = run_settings(wrong, 100).vehicle
    assert wrong.assumed_vehicle(plant).wheelset.mass_kg == pytest.approx(1.05 * 1250.0)
    assert wrong.assumed_vehicle(plant).wheelset.yaw_inertia_kg_m2 == 700.0

    (out_plain, run_plain), (out_wrong, run_wrong) = (
        _simulated(c, 100, keep_trace=True) for c in (plain, wrong)
    )
    assert out_plain.error is None and out_wrong.error is None
    np.testing.assert_array_equal(run_plain.x, run_wrong.x)
    a = out_plain.trace["f_wheel_hat_N"].to_numpy()
    b = out_wrong.trace["f_wheel_hat_N"].to_numpy()
    assert np.isfinite(a).any() and not np.allclose(a, b, equal_nan=True)


def test_open_loop_estimate_is_the_replay_of_the_controllers_run():
    """A cell with ``controller = "oracle"`` is the oracle's run with the estimator replayed
    over it: its estimates equal those of the replay engine fed the recorded run."""
    from replay.engine import ReplaySettings, replay_streams, streams_of_run

    (cell,) = _cells('controller = "oracle"')
    out, result = _simulated(cell, 100, keep_trace=True)
    assert out.error is None and "/front/estimate" not in result.records
    replayed = replay_streams(
        streams_of_run(result),
        ReplaySettings(estimators=("structured-vff-fast",), vehicle=result.settings.vehicle),
    ).table
    np.testing.assert_array_equal(
        out.trace["f_wheel_hat_N"].to_numpy(), replayed["f_wheel_hat_N"].to_numpy()[::10]
    )


def test_envelope_runs_through_the_sweep_and_writes_its_heat_map(tmp_path):
    from analysis.report import write_report

    experiment = loads_experiment(
        CELL + 'plant = { "vehicle.speed_m_s" = [50, 83] }', "envelope.toml"
    )
    assert [c.conditions() for c in experiment.cells] == ["vehicle.speed_m_s = 50", "defaults"]
    outcome = write_report(experiment, tmp_path / "report", workers=1, compare_paper=False)
    assert outcome["failures"] == []
    runs = outcome["sweep"].run_metrics
    assert runs["cell"].n_unique() == 2 and runs["mape_pct"].is_finite().all()
    figure = tmp_path / "report" / "envelope_structured-vff-fast.png"
    assert figure in outcome["written"]
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the table beside it: E_m of each condition is the mean of its run's Λ (one seed)
    table = pl.read_csv(tmp_path / "report" / "envelope.csv")
    fast = runs.filter(pl.col("parameter") == "f_wheel").sort("cell")["mape_pct"].to_list()
    drawn = table.filter(pl.col("parameter") == "f_wheel")
    assert sorted(drawn["e_m_pct"].to_list()) == pytest.approx(sorted(fast), rel=1e-12)
    assert set(drawn["condition"]) == {"vehicle.speed_m_s = 50", "defaults"}
    # the calibration section: a row per condition, the pooled coverage of the cell's run
    coverage = outcome["sweep"].coverage
    text = (tmp_path / "report" / "envelope.md").read_text()
    section = text[text.index("## Calibration: interval coverage") :]
    assert "### structured-vff-fast" in section
    header = "| condition | f11 A | f22 A | λ A |"
    assert header in section
    for cell, condition in zip(
        [c.key for c in experiment.cells], ["vehicle.speed_m_s = 50", "defaults"], strict=True
    ):
        rows = coverage.filter(pl.col("cell") == cell, pl.col("parameter") == "f11")
        assert rows["samples"].sum() > 0
        share = round(100.0 * rows["covered"].sum() / rows["samples"].sum(), 1)
        line = next(x for x in section.splitlines() if x.startswith(f"| {condition} |"))
        assert line.split("|")[2].strip().startswith(f"{share} ("), line
    # the coverage heat map: what it draws is the coverage of every parameter's runs pooled
    from analysis.figures import coverage_stats

    drawn = coverage_stats(coverage, experiment)
    for cell, condition in zip(
        [c.key for c in experiment.cells], ["vehicle.speed_m_s = 50", "defaults"], strict=True
    ):
        rows = coverage.filter(pl.col("cell") == cell)
        row = drawn.filter(pl.col("condition") == condition)
        assert row["coverage_pct"][0] == pytest.approx(
            100.0 * rows["covered"].sum() / rows["samples"].sum(), rel=1e-12
        )
        by_parameter = rows.group_by("parameter").agg(
            pl.col("covered").sum() / pl.col("samples").sum()
        )
        assert row["lowest_pct"][0] == pytest.approx(100.0 * by_parameter["covered"].min())
    picture = tmp_path / "report" / "coverage.png"
    assert picture in outcome["written"] and picture.read_bytes()[:4] == b"\x89PNG"


def test_no_heat_map_without_envelope_cells(tmp_path):
    from analysis.figures import envelope_figures

    experiment = loads_experiment(CELL)
    assert (
        envelope_figures(run_sweep(experiment, workers=1).run_metrics, experiment, tmp_path) == []
    )


@pytest.mark.parametrize(
    ("extra", "names"),
    [
        ('plant = { "vehicle.speed" = 50 }', ["'plant.vehicle.speed'", "speed_m_s"]),
        ("[cell.plant]\nvehicles.speed_m_s = 50", ["'plant.vehicles.speed_m_s'"]),
        ('plant = { "vehicle.speed_m_s" = -50 }', ["'plant.vehicle.speed_m_s'", "-50"]),
        ('plant = { "vehicle.wheelset.mass_kg" = 0 }', ["'plant.vehicle.wheelset.mass_kg'", "0"]),
        ('plant = { "track_settings.psd_form" = "odd" }', ["psd_form", "'odd'"]),
        ('plant = { "noise.yaw_rate_rad_s" = -1e-4 }', ["noise.yaw_rate_rad_s", "-0.0001"]),
        ('plant = { "vehicle.speed_m_s" = "fast" }', ["'plant.vehicle.speed_m_s'", "'fast'"]),
        ('plant = { "sample_rate_hz" = 500 }', ["'plant.sample_rate_hz'", "fs_hz"]),
        ('plant = { "curve.radius_m" = 1500 }', ["'plant.curve.radius_m'", "curved"]),
        (
            'estimator_vehicle = { "body.mass_kg" = "+5%" }',
            ["'estimator_vehicle.body.mass_kg'", "they use: wheelset.mass_kg"],
        ),
        ('estimator_vehicle = { "wheelset.mass" = 1 }', ["'estimator_vehicle.wheelset.mass'"]),
        (
            'estimator_vehicle = { "wheelset.mass_kg" = "-150%" }',
            ["'estimator_vehicle.wheelset.mass_kg'", "-150%"],
        ),
        ('estimator_vehicle = { "wheelset.mass_kg" = "lots" }', ["mass_kg", "'lots'"]),
        ('controller = "lqr"', ["'controller'", "'lqr'"]),
    ],
)
def test_bad_physical_input_is_one_line_naming_key_and_value(extra, names):
    with pytest.raises(ExperimentError) as caught:
        _cells(extra)
    message = str(caught.value)
    assert "\n" not in message and message.startswith("env.toml: cell 0 (Envelope) key ")
    for name in names:
        assert name in message


def test_the_paper_keeps_its_run_keys():
    """Cells without the new keys have the keys they had before these keys existed."""
    from analysis.experiments import paper_experiment

    cells = {c.key: c for c in paper_experiment().cells}
    assert "table-2_lse_m1_straight_A_fs100_lf3_57bd3318" in cells
    ekf = cells["beyond-the-paper_ekf_m2_curved_B_fs300_ebfc2f19"]
    assert ekf.plant_key == "81556abf"


def test_mismatch_reaches_the_self_tuning_design_and_shared_runs_agree():
    """In the self-tuning loop the assumed vehicle designs the gain, so the closed loop (and
    its true states) moves; the run shared within a group gives the numbers of the run alone."""
    from analysis.sweep import GroupTask, RunTask, run_group, run_task

    plain, wrong = _cells(
        'estimator_vehicle = { "suspension.lateral_stiffness_N_m" = [230000.0, "-5%"] }'
    )
    (_, run_plain), (_, run_wrong) = (_simulated(c, 100, keep_trace=False) for c in (plain, wrong))
    assert run_plain.settings == run_wrong.settings
    assert not np.array_equal(run_plain.x, run_wrong.x)
    shared = run_group(GroupTask((RunTask(plain, 100), RunTask(wrong, 100)), (False, False)))
    for out, cell in zip(shared, (plain, wrong), strict=True):
        alone = run_task(RunTask(cell, 100))
        # to the last bits: polars' aggregations may sum in another order
        assert_frame_equal(out.metrics, alone.metrics, check_exact=False, rel_tol=1e-12, abs_tol=0)


def test_guard_counts_of_a_refusal_first_met_late():
    """A refusal first met after many runs (an envelope's far corner) gets its column, 0 in
    the runs that never met it."""
    from analysis.sweep import guard_frame

    guards = [{"cell": "c", "seed": s, "accepted": 10} for s in range(300)]
    guards.append({"cell": "c", "seed": 300, "accepted": 7, "implausible conicity": 2})
    frame = guard_frame(guards)
    assert frame.height == 301
    assert frame["implausible conicity"].to_list() == [0] * 300 + [2]
