"""Experiment files, the paper's published values, and the side-by-side tables."""

from __future__ import annotations

import polars as pl
import pytest

from analysis import experiments
from analysis.experiments import ExperimentError, load_experiment, paper_experiment
from analysis.paper import PAPER_TABLES, paper_values
from analysis.tables import SUMMARY_COLUMNS, side_by_side, summary_csv_frame, tables_markdown

# Every number of docs/assumptions.md "Results the paper reports", copied by hand.
PRINTED_NUMBERS = {
    "Table 2": [16.97, 13.85, 13.54, 10.98, 13.63, 6.35, 48.04, 31.22, 20.24, 27.41, 19.68,
                17.04, 15.61, 20.33, 24.61, 16.77, 28.02, 23.23, 36.37, 32.61],
    "Table 3": [14.24, 3.92, 23.39, 11.22, 10.24, 14.49, 33.119, 16.30, 85.62, 29.97, 23.10,
                75.39],
    "Table 4": [13.54, 8.53, 20.24, 5.48, 10.98, 27.41, 3.92, 7.65, 16.30, 10.88, 10.24, 23.10,
                4.90, 7.35, 12.31, 3.64, 3.84, 16.78],
    "Table 5": [4.90, 7.35, 4.80, 7.29, 12.31, 3.64, 12.24, 3.42],
}  # fmt: skip
CELL_DESCRIPTORS = ("table", "estimator", "model", "variation", "track", "fs_hz", "lf")


def _write(tmp_path, text: str):
    path = tmp_path / "exp.toml"
    path.write_text(text, encoding="utf-8")
    return path


BASE = """
[defaults]
duration_s = 10
runs = 2

[[cell]]
table = "T"
estimator = "lae"
variation = "A"
"""


# ---- paper.toml ---------------------------------------------------------------------------


def test_paper_toml_has_every_cell_of_tables_2_to_5() -> None:
    exp = paper_experiment()
    assert exp.name == "paper"
    assert exp.tables() == (*PAPER_TABLES, "Beyond the paper")
    count = {t: sum(c.table == t for c in exp.cells) for t in PAPER_TABLES}
    # Table 2: 5 (fs, l_f) columns x 2 variations; Table 3: 3 eps_min x 2; Table 4: 3 x 2;
    # Table 5: Model 1 straight, Model 2 curved
    assert count == {"Table 2": 10, "Table 3": 6, "Table 4": 6, "Table 5": 2}
    t2 = {(c.fs_hz, c.lf, c.variation) for c in exp.cells if c.table == "Table 2"}
    assert t2 == {
        (fs, lf, v)
        for fs, lf in ((300.0, 1), (300.0, 3), (300.0, 6), (100.0, 3), (500.0, 3))
        for v in "AB"
    }
    t3 = {(c.eps_min_paper, c.variation) for c in exp.cells if c.table == "Table 3"}
    assert t3 == {(e, v) for e in (0.8, 0.08, 0.008) for v in "AB"}
    assert all(c.eps_min_scale == "paper" for c in exp.cells if c.table == "Table 3")
    t4 = {(c.estimator, c.variation) for c in exp.cells if c.table == "Table 4"}
    assert t4 == {(e, v) for e in experiments.PAPER_ESTIMATORS for v in "AB"}
    t5 = {(c.model, c.track, c.variation) for c in exp.cells if c.table == "Table 5"}
    assert t5 == {(1, "straight", "A"), (2, "curved", "A")}
    assert all(c.runs == 10 and c.seeds == tuple(range(10)) for c in exp.cells)
    assert len({c.key for c in exp.cells}) == len(exp.cells)


def test_paper_cells_and_paper_values_match_one_to_one() -> None:
    exp = paper_experiment()
    cells = {
        (c.table, c.estimator, c.model, c.variation, c.track, c.fs_hz, c.lf, c.eps_min_paper)
        for c in exp.cells
        if c.table in PAPER_TABLES
    }
    values = {
        tuple(r) for r in paper_values().select(*CELL_DESCRIPTORS, "eps_min_paper").iter_rows()
    }
    assert cells == values


def test_paper_settings_of_table_4() -> None:
    exp = paper_experiment()
    by = {(c.table, c.estimator, c.variation): c for c in exp.cells}
    assert by["Table 4", "lse", "A"].estimator_options() == {"lf": 3, "mu": 0.99}
    lae = by["Table 4", "lae", "A"]
    assert lae.eps_min_paper == 0.08  # printed 0.02, numbers of 0.08 (docs/assumptions.md 9)
    vff = by["Table 4", "lae-vff", "B"]
    assert (vff.eps_min_paper, vff.kappa_paper) == (0.08, 0.08)
    assert vff.estimator_options() == {"lf": 3, "mu1": 0.8, "mu2": 0.99}
    assert vff.registry_options() == {"lf": 3, "forgetting_fast": 0.8, "forgetting_slow": 0.99}
    # the same runs serve Table 2 (300 Hz, l_f = 3) and Table 4's LSE; Table 4's and Table 5's
    # LAE+VFF on Model 1
    t2 = next(c for c in exp.cells if c.table == "Table 2" and c.fs_hz == 300 and c.lf == 3)
    assert (
        t2.run_key == by["Table 4", "lse", t2.variation].run_key
        and t2.key != by["Table 4", "lse", t2.variation].key
    )
    t5 = next(c for c in exp.cells if c.table == "Table 5" and c.model == 1)
    assert t5.run_key == by["Table 4", "lae-vff", "A"].run_key


def test_keys_are_stable_and_change_with_content(tmp_path) -> None:
    a = load_experiment(_write(tmp_path, BASE)).cells[0]
    b = load_experiment(_write(tmp_path, BASE)).cells[0]
    assert a.key == b.key and a == b
    c = load_experiment(_write(tmp_path, BASE.replace("duration_s = 10", "duration_s = 20")))
    assert c.cells[0].key != a.key
    assert a.key.startswith("t_lae_m1_straight_A_fs300_lf3_")


# ---- schema -------------------------------------------------------------------------------


def test_sweeps_expand_to_the_product(tmp_path) -> None:
    text = BASE.replace(
        'variation = "A"', 'variation = ["A", "B"]\nfs_hz = [100, 300]\neps_min_paper = [1, 0.1]'
    )
    exp = load_experiment(_write(tmp_path, text))
    got = [(c.variation, c.fs_hz, c.eps_min_paper) for c in exp.cells]
    assert got == [(v, fs, e) for v in ("A", "B") for fs in (100.0, 300.0) for e in (1.0, 0.1)]
    assert all(c.duration_s == 10.0 and c.seeds == (0, 1) for c in exp.cells)
    assert all(c.eps_min_scale == "paper" for c in exp.cells)


def test_defaults_and_overrides_merge(tmp_path) -> None:
    text = """
[defaults]
lf = 6
overrides = { mu = 0.95, custom = "x" }

[[cell]]
table = "T"
estimator = "lae"
variation = "B"
eps_min = [0.1, 0.2]
overrides = { mu = 0.99 }

[[cell]]
table = "T"
estimator = "lse"
variation = "B"
overrides = { lf = 2 }
seeds = [5, 7]
"""
    exp = load_experiment(_write(tmp_path, text))
    first, second, third = exp.cells
    assert first.estimator_options() == {"lf": 6, "mu": 0.99, "custom": "x", "eps_min": 0.1}
    assert second.estimator_options()["eps_min"] == 0.2
    assert third.estimator_options() == {"lf": 2, "mu": 0.95, "custom": "x"}
    assert third.seeds == (5, 7) and third.runs == 2


@pytest.mark.parametrize(
    ("edit", "key", "problem"),
    [
        (('variation = "A"', 'variation = "A"\ncolour = "red"'), "colour", "not a known key"),
        (('variation = "A"', 'variation = "A"\nfs_hz = -300'), "fs_hz", "must be in"),
        (('variation = "A"', 'variation = "A"\nfs_hz = true'), "fs_hz", "finite number"),
        (('variation = "A"', 'variation = "A"\nlf = 0'), "lf", ">= 1"),
        (('variation = "A"', 'variation = "A"\nlf = 3.0'), "lf", "integer"),
        (("runs = 2", 'runs = "ten"'), "runs", "integer"),
        (("duration_s = 10", "duration_s = 0"), "duration_s", "must be in"),
        (('variation = "A"', 'variation = "C"'), "variation", "one of"),
        (('variation = "A"', 'variation = ["A", "A"]'), "variation", "repeated"),
        (('variation = "A"', 'variation = []'), "variation", "empty"),
        (('variation = "A"', 'variation = "A"\ntrack = "curved"'), "track", "model = 2"),
        (('estimator = "lae"', 'estimator = "rls"'), "estimator", "one of"),
        (('variation = "A"', 'variation = "A"\noverrides = { mu = 1.5 }'), "overrides.mu", "(0"),
        (('variation = "A"', 'variation = "A"\noverrides = { eps_min = -1 }'), "overrides.eps_min",
         "must be in"),
        (('variation = "A"', 'variation = "A"\noverrides = { mu1 = 0.8 }'), "overrides.mu1",
         "does not apply"),
        (('variation = "A"', 'variation = "A"\noverrides = { kappa = "big" }'),
         "overrides.kappa", "finite number"),
        (('variation = "A"', 'variation = "A"\nlf = 3\noverrides = { lf = 6 }'), "lf", "both"),
        (('variation = "A"', 'variation = "A"\neps_min_paper = 0.1\noverrides = { eps_min = 1 }'),
         "eps_min_paper", "conflicts"),
        (('variation = "A"', 'variation = "A"\nkappa_paper = 0.1'), "kappa_paper",
         "does not apply"),
        (('variation = "A"', 'variation = "A"\neps_min_scale = "paper"'), "eps_min_scale",
         "needs"),
        (('variation = "A"', 'variation = "A"\neps_min_paper = 0.1\neps_min_scale = "own"'),
         "eps_min_scale", "one of"),
        (('variation = "A"', 'variation = "A"\nseeds = [1, 1]'), "seeds", "distinct"),
        (('variation = "A"', 'variation = "A"\nruns = 3\nseeds = [1, 2]'), "runs", "seeds"),
        (('variation = "A"', 'variation = "A"\nmodel = [1, 2]'), "model", "cannot be a list"),
        (('variation = "A"', 'variation = "A"\nredesign_hz = -1'), "redesign_hz", "must be in"),
        (('table = "T"\n', ""), "table", "required"),
    ],
)  # fmt: skip
def test_bad_cells_raise_naming_key_file_and_cell(tmp_path, edit, key, problem) -> None:
    path = _write(tmp_path, BASE.replace(*edit))
    with pytest.raises(ExperimentError) as info:
        load_experiment(path)
    message = str(info.value)
    assert str(path) in message
    assert "cell 0" in message
    assert repr(key) in message
    assert problem in message


@pytest.mark.parametrize(
    ("text", "key"),
    [
        (BASE + "\n[extra]\nx = 1\n", "extra"),
        (BASE.replace("[defaults]", "[defaults]\nname = 'x'"), "name"),
        (BASE.replace("[defaults]", "[defaults]\nfoo = 1"), "foo"),
        ("[defaults]\nruns = 1\n", "cell"),
        ("[experiment]\nname = 'x'\nowner = 'me'\n" + BASE, "owner"),
    ],
)
def test_bad_files_raise_naming_key_and_file(tmp_path, text, key) -> None:
    path = _write(tmp_path, text)
    with pytest.raises(ExperimentError) as info:
        load_experiment(path)
    assert str(path) in str(info.value) and repr(key) in str(info.value)


def test_duplicate_cells_invalid_toml_and_missing_file_raise(tmp_path) -> None:
    with pytest.raises(ExperimentError, match="duplicates a cell of entry 0"):
        load_experiment(_write(tmp_path, BASE + BASE.split("\n", 5)[5]))
    with pytest.raises(ExperimentError, match="not valid TOML"):
        load_experiment(_write(tmp_path, "[[cell]\n"))
    with pytest.raises(ExperimentError, match="cannot read"):
        load_experiment(tmp_path / "absent.toml")


def test_custom_estimator_names_can_be_allowed(tmp_path) -> None:
    path = _write(tmp_path, BASE.replace('"lae"', '"my-rls"'))
    with pytest.raises(ExperimentError, match="estimator"):
        load_experiment(path)
    exp = load_experiment(path, estimators=("lse", "my-rls"))
    assert exp.cells[0].estimator == "my-rls"


def test_with_cell_descriptors_types_even_null_columns() -> None:
    cell = next(c for c in paper_experiment().cells if c.estimator == "lse")
    frame = pl.DataFrame({"t_s": [0.0, 1.0], "estimator": ["lse", "lse"]})
    got = experiments.with_cell_descriptors(frame, cell)
    assert got.schema["eps_min_paper"] == pl.Float64
    assert got["eps_min_paper"].null_count() == 2
    assert got["cell"].to_list() == [cell.key] * 2
    assert got.schema["fs_hz"] == pl.Float64 and got.schema["lf"] == pl.Int64


# ---- the paper's values -------------------------------------------------------------------


def test_paper_values_hold_every_printed_number() -> None:
    values = paper_values()
    assert values.height == 50
    for table, numbers in PRINTED_NUMBERS.items():
        rows = values.filter(pl.col("table") == table)
        got = sorted(
            set(rows["e_m_pct"].to_list()) | set(rows["steady_state_pct"].drop_nulls().to_list())
        )
        assert got == sorted(set(numbers)), table
    unique = values.unique(subset=[c for c in values.columns if c != "wheelset"])
    count = unique["e_m_pct"].count() + unique["steady_state_pct"].count()
    assert count == sum(len(n) for n in PRINTED_NUMBERS.values()) == 58


def _paper(**where: object) -> dict:
    rows = paper_values().filter(*(pl.col(k) == v for k, v in where.items()))
    assert rows.height == 1, rows
    return rows.row(0, named=True)


def test_paper_values_spot_checks() -> None:
    assert _paper(table="Table 2", fs_hz=300.0, lf=1, variation="A", parameter="conicity")[
        "e_m_pct"
    ] == pytest.approx(48.04)
    assert _paper(table="Table 2", fs_hz=500.0, lf=3, variation="B", parameter="f_wheel")[
        "e_m_pct"
    ] == pytest.approx(16.77)
    assert _paper(table="Table 3", eps_min_paper=0.8, variation="A", parameter="conicity")[
        "e_m_pct"
    ] == pytest.approx(33.119)
    lse_a = _paper(table="Table 4", estimator="lse", variation="A", parameter="f_wheel")
    assert (lse_a["e_m_pct"], lse_a["steady_state_pct"]) == (13.54, 8.53)
    lae_b = _paper(table="Table 4", estimator="lae", variation="B", parameter="conicity")
    assert (lae_b["e_m_pct"], lae_b["steady_state_pct"]) == (23.10, None)
    rear = _paper(table="Table 5", model=2, wheelset="rear", parameter="conicity")
    assert (rear["e_m_pct"], rear["steady_state_pct"], rear["track"]) == (12.24, 3.42, "curved")
    model1 = _paper(table="Table 5", model=1, parameter="f_wheel")
    assert (model1["e_m_pct"], model1["steady_state_pct"], model1["wheelset"]) == (
        4.90,
        7.35,
        "front",
    )


def test_paper_values_repeat_where_the_paper_repeats() -> None:
    values = paper_values()
    # docs/assumptions.md 9: Table 4's LAE equals Table 3's eps_min = 0.08 column
    t3 = values.filter((pl.col("table") == "Table 3") & (pl.col("eps_min_paper") == 0.08))
    t4 = values.filter((pl.col("table") == "Table 4") & (pl.col("estimator") == "lae"))
    cols = ["variation", "parameter", "e_m_pct"]
    assert t3.select(cols).sort(cols).equals(t4.select(cols).sort(cols))
    # Table 5 column 1 equals Table 4's LAE+VFF, Variation A
    t5 = values.filter((pl.col("table") == "Table 5") & (pl.col("model") == 1))
    t4v = values.filter(
        (pl.col("table") == "Table 4") & (pl.col("estimator") == "lae-vff")
        & (pl.col("variation") == "A")
    )  # fmt: skip
    cols = ["parameter", "e_m_pct", "steady_state_pct"]
    assert t5.select(cols).sort(cols).equals(t4v.select(cols).sort(cols))


# ---- side by side -------------------------------------------------------------------------


def _fake_cell_metrics() -> pl.DataFrame:
    """Ours = paper + 1.25 pp (steady state: 2.5 %) for every paper cell, plus one cell of
    ours the paper does not have (f11)."""
    paper = paper_values()
    ours = paper.select(
        "table", "estimator", "model", "variation", "track", "wheelset", "fs_hz", "lf",
        "eps_min_paper", "parameter",
        (pl.col("e_m_pct") + 1.25).alias("e_m_pct"),
        pl.lit(0.5).alias("e_m_std_pct"),
        pl.col("e_m_pct").alias("e_m_min_pct"),
        (pl.col("e_m_pct") + 2.5).alias("e_m_max_pct"),
        pl.lit(2.5).alias("steady_state_pct"),
        pl.lit(10, dtype=pl.Int64).alias("runs"),
    )  # fmt: skip
    extra = ours.head(1).with_columns(parameter=pl.lit("f11"))
    # the lead's frames may carry ints for fs_hz and a different column order
    return pl.concat([ours, extra]).with_columns(pl.col("fs_hz").cast(pl.Int64)).reverse()


def test_side_by_side_has_every_paper_cell_next_to_ours() -> None:
    both = side_by_side(_fake_cell_metrics())
    assert both.height == 51
    matched = both.filter(pl.col("paper_e_m_pct").is_not_null())
    assert matched.height == 50
    assert (matched["e_m_difference_pp"] - 1.25).abs().max() < 1e-9
    with_ss = matched.filter(pl.col("paper_steady_state_pct").is_not_null())
    assert with_ss.height == 6 + 6  # Table 4 Var A (3 estimators x 2) + Table 5 (6 rows)
    assert (
        with_ss["steady_state_difference_pp"] - (2.5 - with_ss["paper_steady_state_pct"])
    ).abs().max() < 1e-9
    assert both.filter(pl.col("parameter") == "f11")["paper_e_m_pct"].null_count() == 1
    assert both["table"].unique(maintain_order=True).to_list()[:4] == list(PAPER_TABLES)


def test_side_by_side_keeps_paper_cells_we_do_not_have() -> None:
    ours = _fake_cell_metrics().filter(pl.col("table") != "Table 3")
    both = side_by_side(ours)
    t3 = both.filter(pl.col("table") == "Table 3")
    assert t3.height == 12 and t3["e_m_pct"].null_count() == 12
    assert t3["paper_e_m_pct"].null_count() == 0


def test_side_by_side_needs_the_join_keys() -> None:
    with pytest.raises(ValueError, match="eps_min_paper"):
        side_by_side(_fake_cell_metrics().drop("eps_min_paper"))


def test_summary_csv_frame_columns_and_labels() -> None:
    summary = summary_csv_frame(side_by_side(_fake_cell_metrics()))
    assert tuple(summary.columns) == SUMMARY_COLUMNS
    assert summary.height == 51
    t3 = summary.filter(pl.col("table") == "Table 3")
    assert set(t3["estimator"]) == {"lae eps_min=0.8", "lae eps_min=0.08", "lae eps_min=0.008"}
    assert set(summary.filter(pl.col("table") == "Table 2")["estimator"]) == {"lse"}
    # no two summary rows describe the same cell
    keys = list(SUMMARY_COLUMNS[:9])
    assert summary.select(keys).unique().height == summary.height


def test_tables_markdown_shows_every_paper_value_beside_ours() -> None:
    text = tables_markdown(side_by_side(_fake_cell_metrics()))
    for table, title in PAPER_TABLES.items():
        assert f"## {table}: {title}" in text
    sections = {}
    for block in text.split("## ")[1:]:
        sections[block.split(":", 1)[0]] = block
    assert list(sections) == list(PAPER_TABLES)
    for row in paper_values().iter_rows(named=True):
        lines = [ln for ln in sections[row["table"]].splitlines() if ln.startswith("| ")]
        ours, paper = row["e_m_pct"] + 1.25, row["e_m_pct"]
        printed = f"{paper:.3f}" if row["e_m_pct"] == 33.119 else f"{paper:.2f}"
        want = f"| {ours:.2f} "
        hits = [ln for ln in lines if want in ln and f"| {printed} " in ln and "| 1.25 " in ln]
        assert hits, (row, want, printed)
        if row["steady_state_pct"] is not None:
            ss = f"| {row['steady_state_pct']:.2f} "
            diff = 2.5 - row["steady_state_pct"]
            diff_text = f"{abs(diff):.2f}" if diff >= 0 else f"−{abs(diff):.2f}"
            assert any(ss in ln and f"| {diff_text} " in ln for ln in hits), row
    assert "| λ " in text and "| f_wheel " in text
    assert "printed eps_min = 0.02" in text
    assert "| 33.119 " in text


# ---- estimators beyond the paper, noise levels -------------------------------------------


def test_lf_defaults_to_the_papers_3_only_for_the_papers_estimators(tmp_path) -> None:
    text = BASE.replace('estimator = "lae"', 'estimator = "structured-vff-fast"')
    cell = load_experiment(_write(tmp_path, text)).cells[0]
    assert cell.lf is None and "lf" not in cell.registry_options()
    assert "_lf" not in cell.key
    given = load_experiment(_write(tmp_path, text + "lf = 10\n")).cells[0]
    assert given.lf == 10 and given.registry_options()["lf"] == 10
    assert load_experiment(_write(tmp_path, BASE)).cells[0].registry_options()["lf"] == 3
    ekf = BASE.replace('estimator = "lae"', 'estimator = "ekf"') + "lf = 3\n"
    with pytest.raises(ExperimentError, match="lf.*does not apply to estimator 'ekf'"):
        load_experiment(_write(tmp_path, ekf))


def test_noise_scale_sweeps_and_leaves_the_default_keys_alone(tmp_path) -> None:
    plain = load_experiment(_write(tmp_path, BASE)).cells[0]
    one = load_experiment(_write(tmp_path, BASE + "noise_scale = 1\n")).cells[0]
    assert one.run_key == plain.run_key and one.noise_scale == 1.0
    swept = load_experiment(_write(tmp_path, BASE + "noise_scale = [0, 3]\n")).cells
    assert [c.noise_scale for c in swept] == [0.0, 3.0]
    assert len({c.run_key for c in (plain, *swept)}) == 3
    assert "noise3" in swept[1].key
    assert swept[1].descriptors()["noise_scale"] == 3.0
    with pytest.raises(ExperimentError, match="noise_scale"):
        load_experiment(_write(tmp_path, BASE + "noise_scale = -1\n"))


def test_packaged_noise_experiment_loads() -> None:
    from importlib import resources

    text = resources.files("analysis").joinpath("experiments", "noise.toml").read_text()
    exp = experiments.loads_experiment(text, "noise.toml")
    assert {c.estimator for c in exp.cells} == {
        "structured-vff-fast",
        "structured-vff-adaptive",
        "ekf",
        "lae-vff",
    }
    assert sorted({c.noise_scale for c in exp.cells}) == [0.0, 0.3, 1.0, 3.0, 10.0, 30.0]


def test_beyond_table_cells_cover_every_model_track_and_variation() -> None:
    cells = [c for c in paper_experiment().cells if c.table == "Beyond the paper"]
    conditions = {(1, "straight"), (2, "straight"), (2, "curved")}
    for estimator in ("lae-vff", "structured-vff", "structured-vff-fast", "ekf", "fused"):
        got = {(c.model, c.track, c.variation) for c in cells if c.estimator == estimator}
        assert got == {(m, t, v) for m, t in conditions for v in "AB"}, estimator
    # the paper's estimator keeps its Table 4 runs (same run keys, shared)
    table4 = {c.run_key for c in paper_experiment().cells if c.table == "Table 4"}
    ours = {c.run_key for c in cells if c.estimator == "lae-vff" and c.model == 1}
    assert ours <= table4
    assert all(c.lf is None for c in cells if c.estimator != "lae-vff")


def test_beyond_markdown_puts_the_published_lae_vff_beside_each_estimator() -> None:
    from analysis.tables import BEYOND_TABLE, beyond_markdown

    rows = []
    for estimator, e_m, steady in (("lae-vff", 120.0, 110.0), ("structured-vff-fast", 0.5, 0.4)):
        for model, track in ((1, "straight"), (2, "curved")):
            for ws in ("front",) if model == 1 else ("front", "rear"):
                for parameter, scale in (("f_wheel", 1.0), ("conicity", 5.0)):
                    rows.append(
                        {
                            "table": BEYOND_TABLE, "estimator": estimator, "model": model,
                            "variation": "A", "track": track, "wheelset": ws,
                            "parameter": parameter, "runs": 10, "e_m_pct": e_m * scale,
                            "steady_state_pct": steady,
                        }
                    )  # fmt: skip
    text = beyond_markdown(pl.DataFrame(rows))
    lines = [ln for ln in text.splitlines() if ln.startswith("| 1 ") or ln.startswith("| 2 ")]
    assert len(lines) == 6
    m1_f = next(ln for ln in lines if "| 1 " in ln and "f_wheel" in ln)
    assert "| 4.90 / 7.35 " in m1_f and "| 120.00 / 110.00 " in m1_f and "| 0.50 / 0.40 " in m1_f
    m2_rear_lam = next(ln for ln in lines if "rear" in ln and "λ" in ln)
    assert "| 12.24 / 3.42 " in m2_rear_lam and "| 2.50 / 0.40 " in m2_rear_lam
    # f_wheel 0.5 % and λ 2.5 % with 0.4 % steady state meet the goal; LAE+VFF does not
    assert "- structured-vff-fast: 6 of 6 rows" in text
    assert "- lae-vff: 0 of 6 rows" in text


def test_the_estimators_an_experiment_takes_by_default_are_the_registered_built_ins() -> None:
    from analysis.experiments import KNOWN_ESTIMATORS
    from estimators import registry

    builtins = {n for n in registry.available() if registry.is_builtin(n)}
    assert set(KNOWN_ESTIMATORS) == builtins
    assert len(KNOWN_ESTIMATORS) == len(builtins)
