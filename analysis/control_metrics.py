"""What a run's control did: the LQR cost, the tracking and the torque, and how close the
loop came to instability (docs/metrics.md, "Control").

Per wheelset of one run (:func:`control_metrics`):

- ``lqr_cost_per_s``: the paper's cost (Eq. 12, its weights, :func:`railsim.control.
  state_weight`) per second of run, ``mean_k (x_s,kᵀ Q x_s,k + u_kᵀ R u_k)`` over the samples,
  on the true stabilisable states ``x_s`` and the applied torques (the whole vehicle's: the
  same in the rows of both wheelsets);
- ``rms_y_mm``, ``rms_psi_mrad``: RMS of the true y − y_t and ψ of the wheelset;
- ``peak_torque_kN_m``: the largest |u| applied at the wheelset;
- ``min_stability_margin``: 1 − the largest sampled spectral radius of the true plant under
  the gain in force, over the run (the vehicle's; from the gain the controller records, so
  NaN for a controller that records none). Below 0 the true loop was unstable for a while.
"""

from __future__ import annotations

import numpy as np
import polars as pl

from railsim.control import LqrWeights, state_weight, zoh
from railsim.models import (
    MODEL1_STABILISABLE,
    MODEL2_STABILISABLE,
    WHEELSET_OFFSET,
    build_model,
)
from railsim.params import ContactParams
from railsim.topics import GAIN_TOPIC

#: The columns :func:`control_metrics` adds to a run's per-wheelset metrics.
CONTROL_COLUMNS = (
    "lqr_cost_per_s",
    "rms_y_mm",
    "rms_psi_mrad",
    "peak_torque_kN_m",
    "min_stability_margin",
)


def lqr_cost_per_s(result, weights: LqrWeights | None = None) -> float:
    """The paper's quadratic cost per second of the run (true states, applied torques)."""
    model = result.settings.model
    Q, R = state_weight(model, weights or LqrWeights.paper(model))
    x_s = result.x[:, list(MODEL1_STABILISABLE if model == 1 else MODEL2_STABILISABLE)]
    stage = np.einsum("ki,ij,kj->k", x_s, Q, x_s) + np.einsum("ki,ij,kj->k", result.u, R, result.u)
    return float(np.mean(stage))


def sampled_radius(settings, contacts: tuple[ContactParams, ...], K: np.ndarray) -> float:
    """max |eig(Φ − Γ K)| of the true plant with ``contacts`` under the gain ``K``."""
    Phi, Gamma = _sampled_plant(settings, contacts)
    return float(np.max(np.abs(np.linalg.eigvals(Phi - Gamma @ K))))


def min_stability_margin(result) -> float:
    """1 − the largest sampled spectral radius of the true loop over the run (NaN without a
    recorded gain). Each distinct (true parameters, gain) pair is evaluated once, the sampled
    plant of each distinct true parameters once, and the eigenvalues in one batch (the same
    numbers as :func:`sampled_radius` one pair at a time)."""
    gains = result.records.get(GAIN_TOPIC)
    if gains is None or len(gains) == 0:
        return float("nan")
    n_u = result.u.shape[1]
    truth = result.truth.reshape(len(result.truth), -1)
    both = np.concatenate([truth, gains], axis=1)
    change = np.ones(len(both), dtype=bool)
    change[1:] = np.any(both[1:] != both[:-1], axis=1)
    plants: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}
    loops = []
    for k in np.flatnonzero(change):
        key = truth[k].tobytes()
        if key not in plants:
            contacts = tuple(ContactParams(*row) for row in result.truth[k])
            plants[key] = _sampled_plant(result.settings, contacts)
        Phi, Gamma = plants[key]
        loops.append(Phi - Gamma @ gains[k].reshape(n_u, -1))
    radii = np.max(np.abs(np.linalg.eigvals(np.stack(loops))), axis=1)
    return 1.0 - max(0.0, float(np.max(radii)))


def _sampled_plant(settings, contacts: tuple[ContactParams, ...]) -> tuple[np.ndarray, np.ndarray]:
    """(Φ, Γ) of the true plant with ``contacts``, the torque held over a sample."""
    plant = build_model(settings.model, settings.vehicle, contacts)
    A, B = plant.reduced()
    return zoh(A, B, 1.0 / settings.sample_rate_hz)


def control_metrics(result, weights: LqrWeights | None = None) -> pl.DataFrame:
    """One row per wheelset of ``result`` with the columns of :data:`CONTROL_COLUMNS`."""
    cost = lqr_cost_per_s(result, weights)
    margin = min_stability_margin(result)
    rows = []
    for i, ws in enumerate(result.settings.wheelsets):
        o = WHEELSET_OFFSET[ws]
        y, psi = result.x[:, o + 1], result.x[:, o + 3]
        rows.append(
            {
                "wheelset": ws,
                "lqr_cost_per_s": cost,
                "rms_y_mm": float(np.sqrt(np.mean(y**2))) * 1e3,
                "rms_psi_mrad": float(np.sqrt(np.mean(psi**2))) * 1e3,
                "peak_torque_kN_m": float(np.max(np.abs(result.u[:, i]))) / 1e3,
                "min_stability_margin": margin,
            }
        )
    return pl.DataFrame(rows)


def control_markdown(run_metrics: pl.DataFrame) -> str:
    """The report's "Control" section: per cell and wheelset, the median over the runs of
    each column of :data:`CONTROL_COLUMNS` ("" when the runs have none)."""
    from analysis.tables import markdown_table

    if run_metrics.is_empty() or any(c not in run_metrics.columns for c in CONTROL_COLUMNS):
        return ""
    keys = [
        k
        for k in ("table", "estimator", "model", "track", "variation", "wheelset")
        if k in run_metrics.columns
    ]
    runs = run_metrics.unique(subset=["cell", "run_id", "wheelset"], maintain_order=True)
    stats = (
        runs.group_by(keys, maintain_order=True)
        .agg(pl.len().alias("runs"), *(pl.col(c).median() for c in CONTROL_COLUMNS))
        .with_columns(
            *(pl.col(k).cast(pl.String) for k in keys),
            *(
                pl.col(c).map_elements(lambda v: f"{v:.4g}", return_dtype=pl.String).fill_null("—")
                for c in CONTROL_COLUMNS
            ),
        )
        .rename(
            {
                "lqr_cost_per_s": "LQR cost / s",
                "rms_y_mm": "RMS y − y_t mm",
                "rms_psi_mrad": "RMS ψ mrad",
                "peak_torque_kN_m": "peak |u| kN m",
                "min_stability_margin": "min margin",
            }
        )
    )
    return (
        "## Control\n\nWhat each loop did (median over the runs): the paper's LQR cost per "
        "second on the true states, the RMS of the true y − y_t and ψ, the peak torque, and the "
        "smallest stability margin 1 − ρ of the true sampled loop under the gain in force "
        '(docs/metrics.md, "Control").\n\n' + markdown_table(stats)
    )


#: The panels of :func:`control_figure`: column, axis label, scale
#: (a loop that went unstable is orders of magnitude off: the first three on a log scale)
FIGURE_PANELS = (
    ("lqr_cost_per_s", "LQR cost per s (Eq. 12)", 1.0),
    ("rms_y_mm", "rms y − y_t (mm)", 1.0),
    ("rms_psi_mrad", "rms ψ (mrad)", 1.0),
    ("min_stability_margin", "smallest stability margin", 1.0),
)
_LOG_PANELS = ("lqr_cost_per_s", "rms_y_mm", "rms_psi_mrad")


def control_figure(run_metrics: pl.DataFrame, path) -> object | None:
    """What each loop's control did, one bar per estimator (or controller) and condition:
    the median over the runs of each column of :data:`FIGURE_PANELS`, the conditions (model,
    track, variation) side by side; a dashed line at each condition's best loop. None when
    the runs have no control columns."""
    from analysis.figures import _pyplot

    if run_metrics.is_empty() or any(c not in run_metrics.columns for c, _, _ in FIGURE_PANELS):
        return None
    conditions = [k for k in ("model", "track", "variation") if k in run_metrics.columns]
    runs = run_metrics.unique(subset=["cell", "run_id", "wheelset"], maintain_order=True)
    # a loop: the estimator, and the controller where the runs have more than one
    lanes = "loop"
    if "controller" in runs.columns and runs["controller"].n_unique() > 1:
        label = pl.concat_str([pl.col("controller"), pl.col("estimator")], separator=": ")
    else:
        label = pl.col("estimator")
    runs = runs.with_columns(label.alias(lanes))
    stats = (
        runs.filter(pl.col("wheelset") == runs["wheelset"][0])  # the vehicle's, once per run
        .group_by([lanes, *conditions], maintain_order=True)
        .agg(*(pl.col(c).median() for c, _, _ in FIGURE_PANELS))
        .sort(conditions)
    )
    keys = stats.select(conditions).unique(maintain_order=True).rows()
    names = stats[lanes].unique(maintain_order=True).to_list()
    plt = _pyplot()
    fig, axes = plt.subplots(
        len(FIGURE_PANELS), 1, figsize=(max(8, 1.2 * len(keys) * len(names) / 3), 10),
        sharex=True,
        constrained_layout=True,
    )  # fmt: skip
    width = 0.8 / max(len(names), 1)
    for ax, (column, label, scale) in zip(axes, FIGURE_PANELS, strict=True):
        for j, name in enumerate(names):
            rows = stats.filter(pl.col(lanes) == name)
            by_key = {tuple(r[:-1]): r[-1] for r in rows.select([*conditions, column]).rows()}
            xs = [i + j * width for i, k in enumerate(keys) if k in by_key]
            ys = [by_key[k] * scale for k in keys if k in by_key]
            ax.bar(xs, ys, width=width, label=str(name))
        for i, k in enumerate(keys):
            values = stats.filter(
                pl.all_horizontal([pl.col(c) == v for c, v in zip(conditions, k, strict=True)])
            )[column].drop_nulls()
            if values.len():
                best = values.max() if column == "min_stability_margin" else values.min()
                ax.hlines(best * scale, i - 0.1, i + 0.9, colors="k", linestyles="dashed")
        ax.set_ylabel(label)
        if column in _LOG_PANELS:
            ax.set_yscale("log")
        ax.grid(True, axis="y", alpha=0.3)
    axes[-1].set_xticks([i + 0.4 - width / 2 for i in range(len(keys))])
    labels = [
        " ".join(f"m{v}" if c == "model" else str(v) for c, v in zip(conditions, k, strict=True))
        for k in keys
    ]
    axes[-1].set_xticklabels(labels, rotation=30, ha="right")
    axes[0].legend(fontsize=7, ncol=min(len(names), 5), loc="upper left")
    fig.suptitle(
        "The control: each loop's cost, tracking and margin (median over runs; dashed: the best)"
    )
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
