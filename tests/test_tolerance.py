"""Tolerances of the assumed vehicle (:mod:`estimators.tolerance`): the exact elasticities
against the plant's equations and against an estimator's estimates, the bounds against their
closed forms, the widened interval through the bank, the replay and the CLI, and bad input."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import polars as pl
import pytest

from estimators.lanes import EstimatorBank
from estimators.tolerance import (
    EXACT,
    SENSITIVITIES,
    Z95,
    ToleranceError,
    check_tolerances,
    parse_tolerance,
    parse_tolerances,
    relative_bounds,
    widened,
)
from railsim.controllers import OracleLqr
from railsim.models import model1, model2
from railsim.params import ContactParams, RunSettings, VehicleParams
from railsim.simulate import simulate

VEHICLE = VehicleParams()
FRONT = ContactParams(f11_N=7.0e6, f22_N=6.5e6, conicity=0.2)
REAR = ContactParams(f11_N=8.0e6, f22_N=7.5e6, conicity=0.15)


def _with(vehicle: VehicleParams, **wheelset) -> VehicleParams:
    return dataclasses.replace(vehicle, wheelset=dataclasses.replace(vehicle.wheelset, **wheelset))


def _twin(contact: ContactParams, l_ratio: float, r0_ratio: float) -> ContactParams:
    """The contact parameters of the plant with l̂ = l_ratio l and r̂0 = r0_ratio r0 that
    gives the same measurements: f11 (l/l̂)², λ (l̂/l)(r̂0/r0)."""
    return ContactParams(
        f11_N=contact.f11_N / l_ratio**2,
        f22_N=contact.f22_N,
        conicity=contact.conicity * l_ratio * r0_ratio,
    )


@pytest.mark.parametrize(
    ("l_ratio", "r0_ratio"), [(1.05, 1.0), (0.95, 1.0), (1.0, 1.05), (1.1, 0.9)]
)
def test_half_gauge_and_rolling_radius_have_an_exact_twin_plant(l_ratio, r0_ratio):
    """The plant with the other half gauge or rolling radius and the twin's contact parameters
    has the same matrices, Model 1 and Model 2 (curving and cant inputs too): the same
    measurements, so no estimator can tell them apart, and the elasticities of
    SENSITIVITIES for them are exact."""
    ws = VEHICLE.wheelset
    other = _with(
        VEHICLE,
        half_gauge_m=ws.half_gauge_m * l_ratio,
        rolling_radius_m=ws.rolling_radius_m * r0_ratio,
    )
    a, b = model1(VEHICLE, FRONT), model1(other, _twin(FRONT, l_ratio, r0_ratio))
    for m in ("A", "B_u", "B_w"):
        np.testing.assert_allclose(getattr(b, m), getattr(a, m), rtol=1e-12, atol=0.0)
    a = model2(VEHICLE, FRONT, REAR)
    b = model2(other, _twin(FRONT, l_ratio, r0_ratio), _twin(REAR, l_ratio, r0_ratio))
    for m in ("A", "B_u", "B_w", "B_d"):
        np.testing.assert_allclose(getattr(b, m), getattr(a, m), rtol=1e-12, atol=0.0)
    # and the elasticities of the table are those of the twin
    for key, ratio, position in (
        ("wheelset.half_gauge_m", l_ratio, 0),
        ("wheelset.rolling_radius_m", r0_ratio, 2),
    ):
        if ratio == 1.0:
            continue
        twin = _twin(FRONT, *((ratio, 1.0) if position == 0 else (1.0, ratio)))
        got = np.log([twin.f11_N / FRONT.f11_N, twin.f22_N / FRONT.f22_N,
                      twin.conicity / FRONT.conicity]) / math.log(ratio)  # fmt: skip
        np.testing.assert_allclose(np.abs(got), SENSITIVITIES[key], atol=1e-12)
    assert set(EXACT) == {"wheelset.half_gauge_m", "wheelset.rolling_radius_m"}


def test_an_estimator_assuming_another_half_gauge_converges_to_the_twin():
    """On noise-free data, the EKF told l̂ = 1.05 l settles on the twin plant's f11 (l/l̂)² and
    λ l̂/l — the closed form, not the truth — and leaves f22 alone."""
    from railsim.params import SensorNoise
    from replay.engine import Replayer, ReplaySettings, streams_of_run

    s = RunSettings(model=1, variation="A", duration_s=30.0, seed=5, noise=SensorNoise.none())
    result = simulate(s, OracleLqr())
    streams = streams_of_run(result)
    tail = (result.t_s >= 20.0) & (result.t_s < 30.0)
    ratios = {}
    for label, vehicle in (("plant", VEHICLE), ("wide", _with(VEHICLE, half_gauge_m=0.735))):
        settings = ReplaySettings(estimators=("ekf",), vehicle=vehicle, sensor_noise=s.noise)
        table, _ = Replayer(settings, streams.wheelsets, streams.sample_rate_hz).feed(streams)
        ratios[label] = table.select("f11_hat_N", "f22_hat_N", "conicity_hat").to_numpy()[tail]
    r = np.median(ratios["wide"] / ratios["plant"], axis=0)
    np.testing.assert_allclose(r, [1.05**-2, 1.0, 1.05], rtol=2e-3)


def test_relative_bounds_are_the_closed_forms():
    t = 0.05
    np.testing.assert_allclose(
        relative_bounds({"wheelset.half_gauge_m": t}), [(1 - t) ** -2 - 1, 0.0, (1 - t) ** -1 - 1]
    )
    np.testing.assert_allclose(
        relative_bounds({"wheelset.rolling_radius_m": "5%"}), [0.0, 0.0, 1 / 0.95 - 1]
    )
    # two parameters: the product of the factors
    both = relative_bounds({"wheelset.half_gauge_m": 0.05, "wheelset.rolling_radius_m": 0.02})
    np.testing.assert_allclose(both[2], 1 / (0.95 * 0.98) - 1)
    # the truth at the edge of the tolerance lies inside: θ = θ̂ (p/p̂)^s, p/p̂ in [1 − t, 1 + t]
    s = np.asarray(SENSITIVITIES["wheelset.half_gauge_m"])
    bound = relative_bounds({"wheelset.half_gauge_m": t})
    for edge in (1 - t, 1 + t):
        for sign in (1.0, -1.0):
            assert np.all(np.abs(edge ** (sign * s) - 1.0) <= bound + 1e-15)
    np.testing.assert_array_equal(relative_bounds({}), 0.0)
    np.testing.assert_array_equal(relative_bounds(None), 0.0)


def test_widened_adds_the_bound_to_the_half_width():
    se = np.array([[1.0e5, 2.0e5, 0.004], [np.nan, 1.0, 0.0]])
    est = np.array([[7.0e6, -6.0e6, 0.2], [7.0e6, 6.0e6, 0.2]])
    b = np.array([0.1, 0.05, 0.0])
    out = widened(se, est, b)
    np.testing.assert_allclose(Z95 * out[0], Z95 * se[0] + b * np.abs(est[0]))
    assert math.isnan(out[1, 0])


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("wheelset.mass", "5%", "tolerance wheelset.mass: not a parameter the estimators assume"),
        ("wheelset.mass_kg", "five", "tolerance wheelset.mass_kg: 'five' is not a fraction"),
        ("wheelset.mass_kg", "-1%", "tolerance wheelset.mass_kg: '-1%' must be at least 0"),
        ("wheelset.mass_kg", 0.5, "tolerance wheelset.mass_kg: 0.5 must be at least 0 and below"),
        ("wheelset.mass_kg", float("nan"), "tolerance wheelset.mass_kg: nan must be"),
        ("wheelset.mass_kg", True, "tolerance wheelset.mass_kg: True is not a fraction"),
    ],
)
def test_bad_tolerances_are_named(key, value, message):
    with pytest.raises(ToleranceError, match="^" + message.replace("(", r"\(")):
        parse_tolerance(key, value)


def test_tolerance_entries_parse_as_fractions():
    assert parse_tolerances(["wheelset.mass_kg=5%", "vehicle.wheelset.half_gauge_m=0.01"]) == {
        "wheelset.mass_kg": 0.05,
        "wheelset.half_gauge_m": 0.01,
    }
    assert check_tolerances({"wheelset.mass_kg": 0}) == {}
    with pytest.raises(ToleranceError, match="expected KEY=VALUE"):
        parse_tolerances(["wheelset.mass_kg"])


def test_the_bank_widens_the_standard_errors_and_leaves_the_estimates():
    """The same samples through two banks, one told a tolerance: the estimates are the same
    bits, the standard errors those of the other plus b |θ̂| / 1.96, block by block and
    sample by sample."""
    from estimators.lanes import axle_positions, wheelset_block, wheelset_sample
    from railsim.models import WHEELSET_OFFSET

    s = RunSettings(model=1, variation="A", duration_s=2.0, seed=3)
    result = simulate(s, OracleLqr())
    z, u = result.z, result.u
    tol = {"wheelset.half_gauge_m": 0.05, "wheelset.mass_kg": 0.05}
    banks = [
        EstimatorBank("ekf", ("front",), VEHICLE, s.sample_rate_hz, tolerance=t)
        for t in (None, tol)
    ]
    block = wheelset_block(
        result.t_s[:300], z[:300], WHEELSET_OFFSET["front"], u[:300, 0],
        axle_positions(("front",), VEHICLE)[0],
    )  # fmt: skip
    out = [b.update_blocks([block], standard_errors=True) for b in banks]
    np.testing.assert_array_equal(out[1][0], out[0][0])
    bound = relative_bounds(tol)
    expected = out[0][2] + bound * np.abs(out[0][0][:, :, [0, 1, 3]]) / Z95
    np.testing.assert_allclose(out[1][2], expected, rtol=1e-15)
    assert np.isfinite(out[1][2][0, -1]).all() and (out[1][2][0, -1] > out[0][2][0, -1]).all()
    sample = wheelset_sample(result.t_s[300], z[300], WHEELSET_OFFSET["front"], u[300, 0])
    est = [b.update([sample])[0] for b in banks]
    assert est[0] == est[1]
    values = np.array([est[0].f11_hat_N, est[0].f22_hat_N, est[0].conicity_hat])
    np.testing.assert_allclose(
        banks[1].standard_errors[0, 0], banks[0].standard_errors[0, 0] + bound * values / Z95
    )


@pytest.mark.slow
def test_a_stated_tolerance_covers_a_wrong_half_gauge(tmp_path):
    """A 40 s run replayed by ``railsim replay`` with the estimator's half gauge 5 % off:
    without a tolerance the f11 interval misses the truth in the settled tail (the bias is
    9 %), told ±5 % it covers it; λ likewise. The table's metadata records the tolerance."""
    from railsim.cli import main
    from railsim.run import record_run

    log = tmp_path / "run.mcap"
    settings = RunSettings(model=1, variation="A", duration_s=40.0, seed=8)
    record_run(settings, OracleLqr(), log, controller_name="oracle")
    common = ["replay", str(log), "--estimator", "ekf", "--quiet",
              "--param", "vehicle.wheelset.half_gauge_m=0.735"]  # fmt: skip
    assert main([*common, "--out", str(tmp_path / "plain.parquet")]) == 0
    told = [*common, "--out", str(tmp_path / "told.parquet")]
    told += ["--tolerance", "wheelset.half_gauge_m=5%"]
    assert main(told) == 0
    covered = {}
    for name in ("plain", "told"):
        t = pl.read_parquet(tmp_path / f"{name}.parquet").filter(pl.col("t_s") >= 35.0)
        covered[name] = {
            p: float(((t[est] - t[truth]).abs() <= Z95 * t[se]).mean())
            for p, est, truth, se in (
                ("f11", "f11_hat_N", "f11_N", "f11_se_N"),
                ("conicity", "conicity_hat", "conicity", "conicity_se"),
            )
        }
    assert covered["plain"]["f11"] < 0.1 and covered["told"]["f11"] > 0.9, covered
    assert covered["told"]["conicity"] > 0.9, covered
    import pyarrow.parquet as pq

    meta = pq.read_schema(tmp_path / "told.parquet").metadata[b"railsim.replay"]
    assert json.loads(meta)["tolerance"] == {"wheelset.half_gauge_m": 0.05}


def test_the_cli_names_a_bad_tolerance(tmp_path, capsys, self_tuning_log):
    from railsim.cli import main

    log, _ = self_tuning_log
    code = main(["replay", str(log), "--out", str(tmp_path / "e.parquet"),
                 "--tolerance", "wheelset.gauge=5%"])  # fmt: skip
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: tolerance wheelset.gauge: not a parameter"), err
    assert not (tmp_path / "e.parquet").exists()


def test_a_tolerance_changes_no_run_of_a_sweep():
    """A cell told a tolerance simulates what the cell without it simulates (the plant key),
    and its label says so."""
    from analysis.experiments import expand

    spec = {"table": "t", "estimator": "fused", "variation": "A", "runs": 1,
            "estimator_vehicle": {"wheelset.mass_kg": "+5%"}}  # fmt: skip
    (plain,) = expand(spec)
    (told,) = expand({**spec, "estimator_tolerance": {"wheelset.mass_kg": "5%"}})
    assert told.plant_key == plain.plant_key and told.key != plain.key
    assert told.estimator_tolerance == (("wheelset.mass_kg", 0.05),)
    assert told.conditions().endswith("tolerance wheelset.mass_kg ±5%")


def test_the_docs_give_the_elasticities_of_the_code():
    """docs/metrics.md's table of elasticities ("Tolerances", its last column) and its list of
    the keys a tolerance takes are those of SENSITIVITIES."""
    from pathlib import Path

    text = Path(__file__).resolve().parents[1].joinpath("docs", "metrics.md").read_text()
    section = text.split("### Tolerances", 1)[1].split("\n## ", 1)[0]
    names = {
        "half gauge l": "wheelset.half_gauge_m",
        "rolling radius r0": "wheelset.rolling_radius_m",
        "wheelset mass m": "wheelset.mass_kg",
        "yaw inertia I": "wheelset.yaw_inertia_kg_m2",
        "lateral stiffness K_l": "suspension.lateral_stiffness_N_m",
        "lateral damping C_l": "suspension.lateral_damping_N_s_m",
    }
    rows = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if cells and cells[0] in names:
            values = cells[-1].split("(")[0].replace(" ", "").split(",")
            rows[names[cells[0]]] = tuple(float(v) for v in values)
    assert rows == SENSITIVITIES
    for key in SENSITIVITIES:
        assert f"`{key}`" in text.split("**`estimator_tolerance`**", 1)[1].split("- **", 1)[0]


@pytest.mark.parametrize(
    ("given", "message"),
    [
        ({"wheelset.gauge": "5%"}, "key 'estimator_tolerance.wheelset.gauge': not a parameter"),
        ({"wheelset.mass_kg": "60%"}, "key 'estimator_tolerance.wheelset.mass_kg': '60%' must"),
        ({"wheelset.mass_kg": [0.01, "x"]}, "'estimator_tolerance.wheelset.mass_kg': 'x' is not"),
    ],
)
def test_an_experiment_names_a_bad_tolerance(given, message):
    from analysis.experiments import ExperimentError, expand

    spec = {"table": "t", "estimator": "fused", "variation": "A", "runs": 1}
    with pytest.raises(ExperimentError, match=message.replace("(", r"\(")):
        expand({**spec, "estimator_tolerance": given}, source="env.toml")
