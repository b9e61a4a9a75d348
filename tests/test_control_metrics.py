"""Control metrics of a run, against closed forms and the guard's own design."""

import dataclasses

import numpy as np
import pytest

from analysis.control_metrics import (
    CONTROL_COLUMNS,
    control_metrics,
    lqr_cost_per_s,
    min_stability_margin,
    sampled_radius,
)
from railsim.control import GainGuard, LqrWeights, state_weight
from railsim.controllers import make_controller
from railsim.params import ContactParams, RunSettings
from railsim.simulate import simulate


@pytest.fixture(scope="module")
def tuned():
    s = RunSettings(model=2, duration_s=6.0, seed=3)
    return simulate(s, make_controller("self-tuning", estimator="lae-vff"))


def test_the_cost_of_a_state_held_still_is_its_quadratic_form(tuned):
    """x_s and u constant: the cost per second is x_sᵀ Q x_s + uᵀ R u exactly."""
    x = np.zeros_like(tuned.x)
    x[:, 1] = 2e-3  # front y − y_t, 2 mm
    u = np.full_like(tuned.u, 300.0)
    held = dataclasses.replace(tuned, x=x, u=u)
    Q, R = state_weight(2, LqrWeights.paper(2))
    expected = Q[1, 1] * 4e-6 + u[0] @ R @ u[0]
    assert lqr_cost_per_s(held) == pytest.approx(expected, rel=1e-12)


def test_rms_of_a_sine_and_the_peak_torque(tuned):
    t = tuned.t_s
    x = np.zeros_like(tuned.x)
    x[:, 1] = 3e-3 * np.sin(2 * np.pi * 1.0 * t)  # whole periods: RMS = a/√2
    x[:, 3] = 1e-3
    u = np.zeros_like(tuned.u)
    u[10, 1] = -4500.0
    frame = control_metrics(dataclasses.replace(tuned, x=x, u=u))
    front = frame.filter(frame["wheelset"] == "front").row(0, named=True)
    rear = frame.filter(frame["wheelset"] == "rear").row(0, named=True)
    assert front["rms_y_mm"] == pytest.approx(3 / np.sqrt(2), rel=1e-3)
    assert front["rms_psi_mrad"] == pytest.approx(1.0, rel=1e-12)
    assert rear["peak_torque_kN_m"] == pytest.approx(4.5) and front["peak_torque_kN_m"] == 0
    assert tuple(frame.columns) == ("wheelset", *CONTROL_COLUMNS)


def test_the_margin_of_the_true_design_is_the_guards():
    """The gain designed on the true parameters: the margin is 1 − the radius the guard
    computed for that design (two formulations of the same sampled loop)."""
    s = RunSettings(model=2, duration_s=1.0)
    guard = GainGuard(model=2, vehicle=s.vehicle, sample_period_s=1 / s.sample_rate_hz,
                      weights=LqrWeights.paper(2))  # fmt: skip
    c = ContactParams(7.5e6, 7.5e6, 0.2)
    assert guard.propose(((c.f11_N, c.f22_N, c.conicity),) * 2).accepted
    radius = sampled_radius(s, (c, c), guard.K)
    assert radius == pytest.approx(guard.design.sampled_spectral_radius, rel=1e-9)


def test_the_run_margin_is_the_worst_over_the_gains_and_parameters(tuned):
    margin = min_stability_margin(tuned)
    assert 0 < margin < 1
    oracle = simulate(RunSettings(model=2, duration_s=2.0), make_controller("oracle"))
    assert np.isnan(min_stability_margin(oracle))  # no gain recorded


def test_a_sweep_reports_the_control_of_each_cell(tmp_path):
    """Through a real (small) sweep: the columns reach run_metrics and tables.md."""
    import polars as pl

    from analysis.experiments import loads_experiment
    from analysis.report import write_report

    experiment = loads_experiment(
        '[experiment]\nname = "c"\n[defaults]\nmodel = 1\ntrack = "straight"\n'
        'duration_s = 3\nruns = 2\nvariation = "A"\n[[cell]]\ntable = "Table 4"\n'
        'estimator = "lae-vff"\n'
    )
    write_report(experiment, tmp_path / "r", workers=1)
    runs = pl.read_parquet(tmp_path / "r" / "run_metrics.parquet")
    assert set(CONTROL_COLUMNS) <= set(runs.columns)
    assert runs["lqr_cost_per_s"].is_finite().all() and (runs["lqr_cost_per_s"] > 0).all()
    tables = (tmp_path / "r" / "tables.md").read_text()
    assert "## Control" in tables and "min margin" in tables


def test_the_control_figure_draws_every_loop_of_every_condition(tmp_path):
    """One bar per estimator and condition in each panel, at the medians of the table."""
    import matplotlib

    matplotlib.use("Agg")
    import polars as pl

    from analysis.control_metrics import FIGURE_PANELS, control_figure

    rows = []
    for run, (estimator, model, value) in enumerate(
        [("lse", 1, 1.0), ("lse", 1, 3.0), ("ekf", 1, 2.0), ("ekf", 2, 5.0)]
    ):
        rows.append(
            {
                "cell": f"{estimator}-{model}",
                "run_id": f"{estimator}-{model}/{run}",
                "wheelset": "front",
                "estimator": estimator,
                "model": model,
                "track": "straight",
                "variation": "A",
                **{c: value for c, _, _ in FIGURE_PANELS},
                "peak_torque_kN_m": value,
            }
        )
    path = control_figure(pl.DataFrame(rows), tmp_path / "control.png")
    assert path is not None and path.stat().st_size > 0
    assert control_figure(pl.DataFrame({"cell": ["x"]}), tmp_path / "none.png") is None
