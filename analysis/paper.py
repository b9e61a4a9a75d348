"""The paper's published results, Tables 2–5, as one tidy table.

Every number of Tables 2, 3, 4 and 5 of Selamat, Yusof & Goodall (section 3.0), as listed in
``docs/assumptions.md`` "Results the paper reports", with the descriptors of the cell it belongs to.
Interpretations (see ``docs/metrics.md``):

- **Model 1** has one wheelset; it is called ``"front"`` here, as in the simulator.
- **Table 2** prints the column (fs = 300 Hz, l_f = 3) twice, once in each half; it is one
  cell here.
- **Table 4** prints ε_min = 0.02 for LAE, but its numbers equal Table 3's ε_min = 0.08 column
  (docs/assumptions.md 9): the cell carries ``eps_min_paper = 0.08`` and says so in ``note``.
- **Table 5** headers read "On straight track | On curved track", the caption and the text say
  Model 1 is compared with Model 2. Column 1 repeats Table 4's LAE+VFF, Variation A numbers
  exactly, so it is Model 1 on straight track; column 2 is Model 2 on curved track. The paper
  gives one value per quantity for Model 2, whose two wheelsets were estimated separately and
  "produced similar" values: the value is attached to both ``front`` and ``rear``, so each of
  our wheelsets is compared with it.
- Variation A, fs = 300 Hz and l_f = 3 wherever a table does not vary them ("the combination
  fs = 300 Hz and l_f = 3 were used throughout this paper"); Tables 2–4 are Model 1 on
  straight track.

References
----------
Selamat, Yusof & Goodall, Jurnal Teknologi, Tables 2–5 and the text around them.
"""

from __future__ import annotations

import polars as pl

#: columns of :func:`paper_values`, with their types.
PAPER_SCHEMA: dict[str, pl.DataType] = {
    "table": pl.String(),
    "estimator": pl.String(),
    "model": pl.Int64(),
    "variation": pl.String(),
    "track": pl.String(),
    "wheelset": pl.String(),
    "fs_hz": pl.Float64(),
    "lf": pl.Int64(),
    "eps_min_paper": pl.Float64(),
    "kappa_paper": pl.Float64(),
    "parameter": pl.String(),
    "e_m_pct": pl.Float64(),
    "steady_state_pct": pl.Float64(),
    "note": pl.String(),
}

#: the paper's tables in order, with a title each.
PAPER_TABLES: dict[str, str] = {
    "Table 2": "Effects of l_f and f_s on parameter estimates (LSE)",
    "Table 3": "Effect of ε_min for LAE on estimates",
    "Table 4": "LSE, LAE and LAE + VFF methods performances",
    "Table 5": "E_m produced by the same LAE + VFF estimator used on Models 1 and 2",
}

_TABLE4_LAE_NOTE = (
    "printed eps_min = 0.02; the numbers equal Table 3's eps_min = 0.08 (docs/assumptions.md 9)"
)

# Table 2, LSE: (fs_hz, lf) -> (f_wheel A, f_wheel B, conicity A, conicity B), E10 in %.
_TABLE2: dict[tuple[float, int], tuple[float, float, float, float]] = {
    (300.0, 1): (16.97, 13.85, 48.04, 31.22),
    (300.0, 3): (13.54, 10.98, 20.24, 27.41),
    (300.0, 6): (13.63, 6.35, 19.68, 17.04),
    (100.0, 3): (15.61, 20.33, 28.02, 23.23),
    (500.0, 3): (24.61, 16.77, 36.37, 32.61),
}
# Table 3, LAE: eps_min -> (f_wheel A, f_wheel B, conicity A, conicity B), E10 in %.
_TABLE3: dict[float, tuple[float, float, float, float]] = {
    0.8: (14.24, 11.22, 33.119, 29.97),
    0.08: (3.92, 10.24, 16.30, 23.10),
    0.008: (23.39, 14.49, 85.62, 75.39),
}
# Table 4: estimator -> (eps_min, kappa, (f A E10, f A steady), (λ A E10, λ A steady),
# f B E10, λ B E10), in %.
_TABLE4: dict[
    str, tuple[float | None, float | None, tuple[float, float], tuple[float, float], float, float]
] = {
    "lse": (None, None, (13.54, 8.53), (20.24, 5.48), 10.98, 27.41),
    "lae": (0.08, None, (3.92, 7.65), (16.30, 10.88), 10.24, 23.10),
    "lae-vff": (0.08, 0.08, (4.90, 7.35), (12.31, 3.64), 3.84, 16.78),
}
# Table 5, LAE+VFF, Variation A: (model, track) -> ((f E10, f steady), (λ E10, λ steady)).
_TABLE5: dict[tuple[int, str], tuple[tuple[float, float], tuple[float, float]]] = {
    (1, "straight"): ((4.90, 7.35), (12.31, 3.64)),
    (2, "curved"): ((4.80, 7.29), (12.24, 3.42)),
}


def _row(
    table: str,
    estimator: str,
    variation: str,
    parameter: str,
    e_m_pct: float,
    steady_state_pct: float | None = None,
    *,
    model: int = 1,
    track: str = "straight",
    wheelset: str = "front",
    fs_hz: float = 300.0,
    lf: int = 3,
    eps_min_paper: float | None = None,
    kappa_paper: float | None = None,
    note: str | None = None,
) -> dict[str, object]:
    return {
        "table": table,
        "estimator": estimator,
        "model": model,
        "variation": variation,
        "track": track,
        "wheelset": wheelset,
        "fs_hz": fs_hz,
        "lf": lf,
        "eps_min_paper": eps_min_paper,
        "kappa_paper": kappa_paper,
        "parameter": parameter,
        "e_m_pct": e_m_pct,
        "steady_state_pct": steady_state_pct,
        "note": note,
    }


def _rows() -> list[dict[str, object]]:
    rows = []
    for (fs_hz, lf), (f_a, f_b, lam_a, lam_b) in _TABLE2.items():
        for variation, parameter, value in (
            ("A", "f_wheel", f_a),
            ("B", "f_wheel", f_b),
            ("A", "conicity", lam_a),
            ("B", "conicity", lam_b),
        ):
            rows.append(_row("Table 2", "lse", variation, parameter, value, fs_hz=fs_hz, lf=lf))
    for eps, (f_a, f_b, lam_a, lam_b) in _TABLE3.items():
        for variation, parameter, value in (
            ("A", "f_wheel", f_a),
            ("B", "f_wheel", f_b),
            ("A", "conicity", lam_a),
            ("B", "conicity", lam_b),
        ):
            rows.append(_row("Table 3", "lae", variation, parameter, value, eps_min_paper=eps))
    for estimator, (eps, kappa, f_a, lam_a, f_b, lam_b) in _TABLE4.items():
        common = {
            "eps_min_paper": eps,
            "kappa_paper": kappa,
            "note": _TABLE4_LAE_NOTE if estimator == "lae" else None,
        }
        rows += [
            _row("Table 4", estimator, "A", "f_wheel", *f_a, **common),
            _row("Table 4", estimator, "A", "conicity", *lam_a, **common),
            _row("Table 4", estimator, "B", "f_wheel", f_b, **common),
            _row("Table 4", estimator, "B", "conicity", lam_b, **common),
        ]
    for (model, track), (f, lam) in _TABLE5.items():
        wheelsets = ("front",) if model == 1 else ("front", "rear")
        note = None if model == 1 else "one value for Model 2, compared with each wheelset"
        for wheelset in wheelsets:
            common = {
                "model": model,
                "track": track,
                "wheelset": wheelset,
                "eps_min_paper": 0.08,
                "kappa_paper": 0.08,
                "note": note,
            }
            rows += [
                _row("Table 5", "lae-vff", "A", "f_wheel", *f, **common),
                _row("Table 5", "lae-vff", "A", "conicity", *lam, **common),
            ]
    return rows


def paper_values() -> pl.DataFrame:
    """Every E_10 and steady-state error the paper reports in Tables 2–5.

    Returns
    -------
    pl.DataFrame
        Columns :data:`PAPER_SCHEMA`: one row per table, estimator, model, variation, track,
        wheelset, fs_hz, lf, eps_min_paper and parameter (``f_wheel`` or ``conicity``), with
        ``e_m_pct`` (E_10, %) and ``steady_state_pct`` (%, null where the paper gives none).
        ``eps_min_paper`` / ``kappa_paper`` are the paper's absolute thresholds (null for LSE).
        50 rows: Table 2 20, Table 3 12, Table 4 12, Table 5 6 (Model 2 twice, front and rear).
    """
    return pl.DataFrame(_rows(), schema=PAPER_SCHEMA)
