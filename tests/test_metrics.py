"""Metrics against tables computed by hand: APE, Λ_j, E_m, steady state, settling time."""

from __future__ import annotations

import math

import numpy as np
import polars as pl
import pytest
from polars.testing import assert_frame_equal

from analysis import metrics
from railsim import scenarios


def _run(
    f_hat: list[float | None],
    f_true: list[float],
    lam_hat: list[float | None] | None = None,
    lam_true: list[float] | None = None,
    *,
    run_id: str = "r0",
    seed: int = 0,
    dt: float = 1.0,
    variation: str = "B",
    duration_s: float | None = None,
    **descriptors: object,
) -> pl.DataFrame:
    """One run of one estimator on the front wheelset; f11 = f22 = f_wheel truth, split
    unevenly (f11 = 0.8 f, f22 = 1.2 f) so that f_wheel's truth must be their mean."""
    n = len(f_hat)
    lam_hat = lam_hat if lam_hat is not None else [0.2] * n
    lam_true = lam_true if lam_true is not None else [0.2] * n
    frame = pl.DataFrame(
        {
            "run_id": [run_id] * n,
            "seed": [seed] * n,
            "t_s": [k * dt for k in range(n)],
            "wheelset": ["front"] * n,
            "estimator": ["lse"] * n,
            "f11_hat_N": f_hat,
            "f22_hat_N": f_hat,
            "f_wheel_hat_N": f_hat,
            "conicity_hat": lam_hat,
            "f11_N": [0.8 * f for f in f_true],
            "f22_N": [1.2 * f for f in f_true],
            "conicity": lam_true,
            "variation": [variation] * n,
            "duration_s": [duration_s if duration_s is not None else n * dt] * n,
        },
        schema_overrides={"f_wheel_hat_N": pl.Float64, "conicity_hat": pl.Float64},
    )
    return frame.with_columns(pl.lit(v).alias(k) for k, v in descriptors.items())


def _value(frame: pl.DataFrame, column: str, **where: object) -> float | None:
    rows = frame.filter(*(pl.col(k) == v for k, v in where.items()))
    assert rows.height == 1, rows
    return rows.item(0, column)


def test_ape_by_hand() -> None:
    frame = pl.DataFrame({"est": [9.0, 11.0, 12.0, 10.0], "truth": [10.0, 10.0, 10.0, 10.0]})
    got = frame.select(metrics.ape("est", "truth")).to_series().to_list()
    assert got == pytest.approx([10.0, 10.0, 20.0, 0.0])
    assert frame.select(metrics.mape("est", "truth")).item() == pytest.approx(10.0)


def test_mape_of_one_run_by_hand() -> None:
    # truth 10, estimates 9, 11, 12 -> APE 10, 10, 20 -> Λ = 13.33 %;
    # λ truth 0.2, estimates 0.1, 0.2, 0.3 -> APE 50, 0, 50 -> Λ = 33.33 %
    frame = _run([9.0, 11.0, 12.0], [10.0] * 3, [0.1, 0.2, 0.3], [0.2] * 3)
    got = metrics.run_metrics(frame, keys=[])
    assert got.columns == [
        "seed",
        "run_id",
        "wheelset",
        "estimator",
        "parameter",
        "samples",
        "missing_samples",
        "mape_pct",
        "steady_state_pct",
    ]
    assert _value(got, "mape_pct", parameter="f_wheel") == pytest.approx(40.0 / 3.0)
    assert _value(got, "mape_pct", parameter="conicity") == pytest.approx(100.0 / 3.0)
    assert _value(got, "samples", parameter="f_wheel") == 3
    assert _value(got, "missing_samples", parameter="f_wheel") == 0


def test_f_wheel_truth_column_used_when_present() -> None:
    frame = _run([9.0, 11.0, 12.0], [10.0] * 3).with_columns(f_wheel_N=pl.lit(12.0))
    got = metrics.run_metrics(frame, keys=[])
    # APE against 12: 25, 8.33, 0 -> 11.11 %
    assert _value(got, "mape_pct", parameter="f_wheel") == pytest.approx(100.0 / 9.0)


def test_all_parameters_available() -> None:
    frame = _run([9.0, 11.0, 12.0], [10.0] * 3)
    got = metrics.run_metrics(frame, keys=[], parameters=tuple(metrics.PARAMETERS))
    assert sorted(got["parameter"]) == sorted(metrics.PARAMETERS)
    # f11 truth 8: APE 12.5, 37.5, 50 -> 33.33 %
    assert _value(got, "mape_pct", parameter="f11") == pytest.approx(100.0 / 3.0)


def test_e_m_divides_by_the_number_of_runs() -> None:
    # run 0: Λ = 13.33 % over 3 samples; run 1: APE 0,0,0,0,0,60 -> Λ = 10 % over 6 samples.
    # E_m = (13.33 + 10) / 2 = 11.67 %, not the pooled sample mean (40 + 60) / 9 = 11.11 %.
    runs = pl.concat(
        [
            _run([9.0, 11.0, 12.0], [10.0] * 3, run_id="r0", seed=0),
            _run([10.0] * 5 + [16.0], [10.0] * 6, run_id="r1", seed=1),
        ]
    )
    per_run = metrics.run_metrics(runs, keys=["variation"])
    cells = metrics.cell_metrics(per_run)
    row = cells.filter(pl.col("parameter") == "f_wheel").row(0, named=True)
    assert row["e_m_pct"] == pytest.approx((40.0 / 3.0 + 10.0) / 2.0)
    assert row["e_m_std_pct"] == pytest.approx(abs(40.0 / 3.0 - 10.0) / math.sqrt(2.0))
    assert row["e_m_min_pct"] == pytest.approx(10.0)
    assert row["e_m_max_pct"] == pytest.approx(40.0 / 3.0)
    assert row["runs"] == 2
    assert cells.columns == [
        "variation",
        "wheelset",
        "estimator",
        "parameter",
        "e_m_pct",
        "e_m_std_pct",
        "e_m_min_pct",
        "e_m_max_pct",
        "steady_state_pct",
        "runs",
    ]


def test_steady_state_on_two_segments_by_hand() -> None:
    # segment 0 = [0, 4) s, truth 10; segment 1 = [4, 12) s, truth 5; tail fraction 0.5:
    # tail 0 = t in {2, 3}: estimates 11, 10 -> APE 10, 0 -> 5 %;
    # tail 1 = t in {8..11}: estimates 6 -> APE 20 each -> 20 %.
    # steady state = (5 + 20) / 2 = 12.5 % (segments weigh equally; pooled would be 15 %).
    f_hat = [1.0, 2.0, 11.0, 10.0, 1.0, 1.0, 1.0, 1.0, 6.0, 6.0, 6.0, 6.0]
    f_true = [10.0] * 4 + [5.0] * 8
    frame = _run(f_hat, f_true)
    segments = pl.DataFrame(
        {"run_id": ["r0", "r0"], "segment": [0, 1], "start_s": [0.0, 4.0], "end_s": [4.0, 12.0]}
    )
    got = metrics.run_metrics(frame, keys=[], segments=segments, tail_fraction=0.5)
    assert _value(got, "steady_state_pct", parameter="f_wheel") == pytest.approx(12.5)
    assert _value(got, "steady_state_pct", parameter="conicity") == pytest.approx(0.0)


def test_steady_state_default_tail_of_variation_a_and_b() -> None:
    # Variation A, 16 s at 1 Hz: segments [0,4), [4,8), [8,12), [12,16); the last 25 % of each
    # is the sample t = 3, 7, 11, 15. Put APE 10, 20, 30, 40 % there and 0 elsewhere.
    f_true = [10.0] * 16
    f_hat = [10.0] * 16
    for t, ape in ((3, 10.0), (7, 20.0), (11, 30.0), (15, 40.0)):
        f_hat[t] = 10.0 * (1.0 + ape / 100.0)
    frame_a = _run(f_hat, f_true, variation="A", duration_s=16.0)
    got_a = metrics.run_metrics(frame_a, keys=[])
    assert _value(got_a, "steady_state_pct", parameter="f_wheel") == pytest.approx(25.0)
    # Variation B: one segment, the last 25 % of the run = t in {12..15}: APE 0, 0, 0, 40
    frame_b = _run(f_hat, f_true, variation="B", duration_s=16.0)
    got_b = metrics.run_metrics(frame_b, keys=[])
    assert _value(got_b, "steady_state_pct", parameter="f_wheel") == pytest.approx(10.0)


@pytest.mark.parametrize("duration", [1.0, 7.3, 120.0, 1000.0 / 3.0])
def test_segment_table_scales_to_the_scenarios(duration) -> None:
    table = metrics.segment_table()
    for variation in ("A", "B"):
        rows = table.filter(pl.col("variation") == variation).sort("segment")
        got = list(
            zip(
                (rows["tau_start"] * duration).to_list(),
                (rows["tau_end"] * duration).to_list(),
                strict=True,
            )
        )
        assert got == scenarios.segments(variation, duration)


def test_settling_time_by_hand() -> None:
    # segment 0 = [0, 10) s, truth 10: APE 50, 20, 4, 8, 3, 1, 2, 0, 0, 0 %
    #   band 5 %: last outside t = 3 -> settles at t = 4 -> 4 s; band 10 %: last outside t = 1
    #   -> 2 s.
    # segment 1 = [10, 20) s, truth 5: inside except the last sample -> never settles (null).
    seg0 = [5.0, 8.0, 9.6, 10.8, 10.3, 10.1, 9.8, 10.0, 10.0, 10.0]
    seg1 = [5.0] * 9 + [6.0]
    frame = _run(seg0 + seg1, [10.0] * 10 + [5.0] * 10)
    segments = pl.DataFrame({"segment": [0, 1], "start_s": [0.0, 10.0], "end_s": [10.0, 20.0]})
    got = metrics.settling_times(frame, keys=[], segments=segments)
    f = got.filter(pl.col("parameter") == "f_wheel").sort("segment")
    assert f["step_s"].to_list() == [0.0, 10.0]
    assert f["settling_s"].to_list() == [pytest.approx(4.0), None]
    wide = metrics.settling_times(frame, keys=[], segments=segments, band_pct=10.0)
    assert _value(wide, "settling_s", parameter="f_wheel", segment=0) == pytest.approx(2.0)
    # conicity is exact everywhere: settled at each segment's first sample
    lam = got.filter(pl.col("parameter") == "conicity").sort("segment")
    assert lam["settling_s"].to_list() == [0.0, 0.0]


def test_settling_after_steps_of_variation_a() -> None:
    # 8 s at 2 Hz: steps at 2, 4, 6 s. After each step the estimate lags one sample (0.5 s).
    duration, dt = 8.0, 0.5
    t = np.arange(16) * dt
    truth, _ = scenarios.contact_profile("A", t, duration)
    lagged = np.concatenate(([truth[0]], truth[:-1]))
    frame = _run(lagged.tolist(), truth.tolist(), variation="A", duration_s=duration, dt=dt)
    got = metrics.settling_times(frame, keys=[])
    f = got.filter(pl.col("parameter") == "f_wheel").sort("segment")
    assert f["step_s"].to_list() == pytest.approx([0.0, 2.0, 4.0, 6.0])
    assert f["settling_s"].to_list() == pytest.approx([0.0, 0.5, 0.5, 0.5])


def test_sample_rounded_below_a_step_belongs_to_the_new_segment() -> None:
    # duration 4 s: step at 1 s. A sample time 1 - 1e-15 (k / fs rounding) carries the new
    # truth; it must fall in segment 1, not leave segment 0 unsettled.
    truth, _ = scenarios.contact_profile("A", np.arange(8) * 0.5, 4.0)
    estimate = np.where(np.arange(8) < 2, truth, 99.0)  # right before the step, wrong after
    frame = _run(estimate.tolist(), truth.tolist(), variation="A", duration_s=4.0, dt=0.5)
    frame = frame.with_columns(t_s=pl.Series([0.0, 0.5, 1.0 - 1e-15, 1.5, 2.0, 2.5, 3.0, 3.5]))
    got = metrics.settling_times(frame, keys=[])
    f = got.filter(pl.col("parameter") == "f_wheel").sort("segment")
    assert f["settling_s"][0] == 0.0


def test_missing_estimates_are_counted_and_left_out() -> None:
    # NaN and null before the first estimate: left out of Λ (APE 10, 20 -> 15 %), counted
    frame = _run([float("nan"), None, 11.0, 12.0], [10.0] * 4)
    got = metrics.run_metrics(frame, keys=[])
    assert _value(got, "mape_pct", parameter="f_wheel") == pytest.approx(15.0)
    assert _value(got, "samples", parameter="f_wheel") == 2
    assert _value(got, "missing_samples", parameter="f_wheel") == 2
    # a missing estimate is outside the settling band
    segments = pl.DataFrame({"segment": [0], "start_s": [0.0], "end_s": [4.0]})
    settle = metrics.settling_times(
        _run([10.0, float("nan"), 10.0, 10.0], [10.0] * 4), keys=[], segments=segments
    )
    assert _value(settle, "settling_s", parameter="f_wheel") == pytest.approx(2.0)


def test_run_without_estimates_does_not_count_as_a_run() -> None:
    runs = pl.concat(
        [
            _run([9.0, 11.0, 12.0], [10.0] * 3, run_id="r0"),
            _run([float("nan")] * 3, [10.0] * 3, run_id="r1", seed=1),
        ]
    )
    per_run = metrics.run_metrics(runs, keys=[])
    assert _value(per_run, "mape_pct", parameter="f_wheel", run_id="r1") is None
    cells = metrics.cell_metrics(per_run)
    row = cells.filter(pl.col("parameter") == "f_wheel").row(0, named=True)
    assert row["runs"] == 1
    assert row["e_m_pct"] == pytest.approx(40.0 / 3.0)
    assert row["e_m_std_pct"] is None


def test_skip_s_drops_the_initial_transient() -> None:
    frame = _run([0.0, 9.0, 11.0, 12.0], [10.0] * 4)  # APE 100, 10, 10, 20
    got = metrics.run_metrics(frame, keys=[], skip_s=1.0)
    assert _value(got, "mape_pct", parameter="f_wheel") == pytest.approx(40.0 / 3.0)
    default = metrics.run_metrics(frame, keys=[])
    assert _value(default, "mape_pct", parameter="f_wheel") == pytest.approx(35.0)


def _many_runs() -> pl.DataFrame:
    rng = np.random.default_rng(3)
    parts = []
    for table, eps in (("Table 3", 0.08), ("Table 2", None)):
        for j in range(3):
            for variation in ("A", "B"):
                n = 40
                truth, lam = scenarios.contact_profile(variation, np.arange(n) * 0.25, 10.0)
                f_hat = truth * (1 + 0.1 * rng.standard_normal(n))
                lam_hat = lam * (1 + 0.1 * rng.standard_normal(n))
                run = _run(
                    f_hat.tolist(),
                    truth.tolist(),
                    lam_hat.tolist(),
                    lam.tolist(),
                    run_id=f"{table}-{variation}-{j}",
                    seed=j,
                    dt=0.25,
                    variation=variation,
                    duration_s=10.0,
                    table=table,
                )
                parts.append(run.with_columns(pl.lit(eps, dtype=pl.Float64).alias("eps_min_paper")))
    return pl.concat(parts)


def test_group_order_independence_and_lazy_input() -> None:
    frame = _many_runs()
    shuffled = frame.sample(fraction=1.0, shuffle=True, seed=11)
    per_run = metrics.run_metrics(frame)
    assert per_run.height == 2 * 3 * 2 * 2
    assert_frame_equal(per_run, metrics.run_metrics(shuffled))
    assert_frame_equal(per_run, metrics.run_metrics(shuffled.lazy()))
    assert_frame_equal(metrics.cell_metrics(per_run), metrics.cell_metrics(per_run.reverse()))
    assert_frame_equal(metrics.settling_times(frame), metrics.settling_times(shuffled))


def test_null_group_keys_keep_their_steady_state() -> None:
    # Table 2 rows have eps_min_paper = null: the join of MAPE and steady state must match them
    per_run = metrics.run_metrics(_many_runs())
    assert per_run["steady_state_pct"].null_count() == 0
    assert per_run.filter(pl.col("eps_min_paper").is_null()).height == per_run.height // 2
    cells = metrics.cell_metrics(per_run)
    assert cells.height == 2 * 2 * 2
    assert (cells["runs"] == 3).all()


def test_cell_metrics_is_the_mean_of_run_metrics() -> None:
    per_run = metrics.run_metrics(_many_runs())
    cells = metrics.cell_metrics(per_run)
    one = per_run.filter(
        (pl.col("table") == "Table 2")
        & (pl.col("variation") == "A")
        & (pl.col("parameter") == "conicity")
    )
    row = cells.filter(
        (pl.col("table") == "Table 2")
        & (pl.col("variation") == "A")
        & (pl.col("parameter") == "conicity")
    ).row(0, named=True)
    assert row["e_m_pct"] == pytest.approx(float(np.mean(one["mape_pct"].to_numpy())))
    assert row["steady_state_pct"] == pytest.approx(
        float(np.mean(one["steady_state_pct"].to_numpy()))
    )


def test_bad_arguments_raise() -> None:
    frame = _run([9.0, 11.0, 12.0], [10.0] * 3)
    with pytest.raises(ValueError, match="tail_fraction"):
        metrics.run_metrics(frame, keys=[], tail_fraction=0.0)
    with pytest.raises(ValueError, match="band_pct"):
        metrics.settling_times(frame, keys=[], band_pct=-1.0)
    with pytest.raises(ValueError, match="unknown parameters"):
        metrics.run_metrics(frame, keys=[], parameters=("creep",))
    with pytest.raises(ValueError, match="duration_s"):
        metrics.run_metrics(frame.drop("duration_s"), keys=[])
    with pytest.raises(ValueError, match="conicity_hat"):
        metrics.run_metrics(frame.drop("conicity_hat"), keys=[])
