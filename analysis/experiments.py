"""Declarative experiment definitions: a TOML file of cells, checked before any run starts.

A *cell* is one test condition of the paper: a table, an estimator with its settings, a model,
a variation, a track, a sampling rate, a run length and the m runs (seeds) to average over.
The schema (``docs/metrics.md`` has it with an example)::

    [experiment]                 # optional; name defaults to the file's stem
    name = "paper"
    description = "..."

    [defaults]                   # any cell key but `name`; a cell's own value wins,
    model = 1                    # `overrides` are merged key by key
    fs_hz = 300

    [[cell]]
    table = "Table 2"            # required, str
    name = "LSE, fs sweep"       # optional label
    estimator = "lse"            # required, a registry name (KNOWN_ESTIMATORS by default)
    model = 1                    # 1 | 2
    variation = ["A", "B"]       # "A" | "B"
    track = "straight"           # "straight" | "curved" (curved needs model 2)
    fs_hz = [100, 300, 500]      # > 0
    lf = 3                       # int >= 1 (or in overrides); default 3 for the paper's
                                 # estimators, the estimator's own for the others
    duration_s = 120             # > 0
    runs = 10                    # int >= 1, default 10
    seeds = [0, 1, ...]          # distinct ints >= 0, default range(runs); len == runs
    redesign_hz = 10             # optional, > 0: LQR re-design rate
    noise_scale = 1              # >= 0: sensor noise as a multiple of railsim's SensorNoise
    eps_min_paper = 0.08         # optional, >= 0: the paper's absolute ε_min (lae, lae-vff)
    kappa_paper = 0.08           # optional, >= 0: the paper's absolute κ (lae-vff)
    eps_min_scale = "paper"      # with a *_paper threshold: the estimator maps it to its scaling
    overrides = { mu = 0.99 }    # free-form estimator settings, passed to the registry
    controller = "self-tuning"   # "self-tuning" (default) | "oracle" | "nominal"
    plant = { "vehicle.speed_m_s" = [50, 110] }        # the simulator's settings
    estimator_vehicle = { "wheelset.mass_kg" = "+5%" } # what the estimator assumes
    estimator_tolerance = { "wheelset.mass_kg" = "5%" } # how well it knows it

*The plant* (``plant``, a table; ``[cell.plant]`` after a ``[[cell]]`` reads the same): any
field of :class:`railsim.params.RunSettings` under ``vehicle``, ``track_settings``, ``curve``
and ``noise``, and ``parameter_update_s``, by its dotted path exactly as ``railsim simulate
--param`` takes it (one parser, :func:`railsim.cli.set_param`): ``"vehicle.speed_m_s"``,
``"track_settings.roughness_m"``, ``"track_settings.psd_form"``, ``"curve.radius_m"``,
``"curve.cant_rad"``, ``"noise.yaw_rate_rad_s"``. Quoted dotted keys and nested tables
(``vehicle.speed_m_s = 50`` inside ``[cell.plant]``) are the same key. A ``noise.*`` value is
the channel's standard deviation, set after ``noise_scale`` has scaled the others. The
settings' own validation checks each value; a ``curve.*`` key needs ``track = "curved"`` and
a ``vehicle.body.*`` key model 2 (elsewhere they would change nothing), and a value equal to
the default is dropped (the cell is the default cell).

*The controller*: ``"self-tuning"``, the cell's estimator drives the LQR gain (the paper's
closed loop); ``"oracle"`` or ``"nominal"`` (:func:`railsim.controllers.make_controller`),
the run is made with that controller and the cell's estimator replays it in memory
(:mod:`replay.engine`): the estimate is open-loop.

*Model mismatch* (``estimator_vehicle``, a table): the vehicle parameters the estimator and
the self-tuning controller's LQR design assume, by their path in
:class:`railsim.params.VehicleParams` (``"wheelset.mass_kg"``, ``"suspension.
lateral_stiffness_N_m"``, ``"speed_m_s"``: the ``vehicle.*`` keys of ``plant`` without the
``vehicle.``); a value is absolute (a number) or relative to the plant's (``"+5%"``,
``"-5%"``). Default: the plant's own vehicle. It changes nothing that is simulated. Model 1's
estimators and LQR use ``wheelset.*``, ``suspension.*`` and ``speed_m_s``
(:data:`ASSUMED_VEHICLE_KEYS`); a mismatch on another parameter is refused.

*Tolerance* (``estimator_tolerance``, a table): how well the estimator knows each assumed
vehicle parameter, as a fraction of it (``0.05`` or ``"5%"``; the keys of
:data:`estimators.tolerance.SENSITIVITIES`). The estimator's standard errors widen by the bias
that tolerance allows (:mod:`estimators.tolerance`); nothing simulated or estimated changes.
Default: none, the assumed vehicle taken as exact.

*Sweeps*: ``variation``, ``fs_hz``, ``lf``, ``eps_min``, ``eps_min_paper``, ``noise_scale``
and ``controller`` may be lists, and so may each value of ``plant``, ``estimator_vehicle`` and
``estimator_tolerance``; a cell expands to their product (in that order, then the plant's
keys, the estimator's vehicle's and its tolerances' in their sorted order). ``eps_min`` at
cell level is the same as ``overrides.eps_min``. Known override keys are checked here:
``lf`` int >= 1, ``eps_min`` >= 0 (lae, lae-vff), ``mu`` in (0, 1] (lse, lae), ``kappa`` >= 0,
``mu1``, ``mu2`` in (0, 1] (lae-vff); others pass through to the estimator registry. Any
problem raises :class:`ExperimentError` naming the file, the cell and the key.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import polars as pl

from railsim.params import (
    RunSettings,
    SensorNoise,
    TrackSettings,
    VehicleParams,
    band_top_hz,
    memory_problem,
)
from replay.vehicle import PREFIX
from replay.vehicle import VEHICLE_KEYS as REPLAY_VEHICLE_KEYS

#: the paper's estimators (Table 1), in the paper's order.
PAPER_ESTIMATORS: tuple[str, ...] = ("lse", "lae", "lae-vff")
#: this project's estimators beyond the paper (``docs/structured.md``).
STRUCTURED_ESTIMATORS: tuple[str, ...] = (
    "structured-lse",
    "structured-lae",
    "structured-vff",
    "structured-vff-fast",
    "structured-vff-adaptive",
    "structured-vff-noise",
    "structured-vff-bc",
)
#: registry names accepted by default (a user's file may pass the registry's names).
KNOWN_ESTIMATORS: tuple[str, ...] = (
    *PAPER_ESTIMATORS,
    *STRUCTURED_ESTIMATORS,
    "ekf",
    "ekf-random-walk",
    "ekf-white-track",
    "ekf-slow-walk",
    "fused",
    "fused-single-rate",
)
#: estimators that take the LIF window ``lf``; the paper's default it to 3 (section 3.0),
#: the others to their own default when the cell gives none.
LIF_ESTIMATORS: tuple[str, ...] = (*PAPER_ESTIMATORS, *STRUCTURED_ESTIMATORS)
#: the paper's l_f, for its estimators when a cell gives none.
PAPER_LF = 3
#: keys a cell may give as a list, expanded to the product in this order.
SWEEPABLE: tuple[str, ...] = (
    "variation",
    "fs_hz",
    "lf",
    "eps_min",
    "eps_min_paper",
    "noise_scale",
    "controller",
)
#: values of ``eps_min_scale``: ``"paper"`` = the estimator maps the paper's absolute
#: thresholds (``eps_min_paper``, ``kappa_paper``) to its own signal scaling.
EPS_MIN_SCALES: tuple[str, ...] = ("paper",)
#: defaults of the cell keys that have one (the paper's m = 10, fs = 300 Hz, l_f = 3).
CELL_DEFAULTS: dict[str, Any] = {
    "model": 1,
    "track": "straight",
    "fs_hz": 300.0,
    "duration_s": 120.0,
    "noise_scale": 1.0,
    "runs": 10,
    "controller": "self-tuning",
}
#: override keys this module checks, and the estimators they apply to.
KNOWN_OVERRIDES: dict[str, tuple[str, ...]] = {
    "lf": LIF_ESTIMATORS,
    "eps_min": ("lae", "lae-vff"),
    "mu": ("lse", "lae"),
    "kappa": ("lae-vff",),
    "mu1": ("lae-vff",),
    "mu2": ("lae-vff",),
}
#: the paper's symbols in ``overrides`` -> the estimator registry's setting names.
REGISTRY_NAMES: dict[str, str] = {
    "mu": "forgetting",
    "mu1": "forgetting_fast",
    "mu2": "forgetting_slow",
}
_PAPER_THRESHOLDS: dict[str, tuple[str, ...]] = {
    "eps_min_paper": ("lae", "lae-vff"),
    "kappa_paper": ("lae-vff",),
}
#: values of ``controller``: the cell's estimator in the loop, or a fixed controller whose run
#: the estimator replays.
CONTROLLERS: tuple[str, ...] = ("self-tuning", "oracle", "nominal")
#: the RunSettings fields a ``plant`` key may set, by the first part of its path.
PLANT_ROOTS: tuple[str, ...] = (
    "vehicle",
    "track_settings",
    "curve",
    "noise",
    "parameter_update_s",
)
#: RunSettings fields that are cell keys (or not physical), and what to use instead.
_NOT_PLANT: dict[str, str] = {
    "model": "the cell key 'model'",
    "variation": "the cell key 'variation'",
    "track": "the cell key 'track'",
    "duration_s": "the cell key 'duration_s'",
    "seed": "the cell key 'seeds'",
    "sample_rate_hz": "the cell key 'fs_hz'",
    "internal_rate_hz": "the cell key 'fs_hz' (the plant runs at 10 fs)",
    "block_s": "nothing: it is how samples are handed to the recorder, not physics",
    "faults": "nothing: faults are not an experiment key",
}


#: the paths of ``estimator_vehicle``: those of VehicleParams, the replay's vehicle keys
#: (``railsim simulate --param``'s ``vehicle.*``) without ``vehicle.``.
VEHICLE_KEYS: tuple[str, ...] = tuple(k.removeprefix(f"{PREFIX}.") for k in REPLAY_VEHICLE_KEYS)
#: the vehicle parameters the estimators and the LQR design of each model use
#: (:mod:`railsim.models`: Model 1 is one wheelset on its suspension; Model 2 adds the body,
#: its semi-wheelbase and gravity); a mismatch elsewhere would change nothing.
ASSUMED_VEHICLE_KEYS: dict[int, tuple[str, ...]] = {
    1: tuple(k for k in VEHICLE_KEYS if k.split(".")[0] in ("wheelset", "suspension"))
    + ("speed_m_s",),
    2: VEHICLE_KEYS,
}
_CELL_KEYS = (
    "table",
    "name",
    "estimator",
    "model",
    "variation",
    "track",
    "fs_hz",
    "lf",
    "eps_min",
    "duration_s",
    "runs",
    "seeds",
    "redesign_hz",
    "eps_min_paper",
    "kappa_paper",
    "eps_min_scale",
    "noise_scale",
    "overrides",
    "controller",
    "plant",
    "estimator_vehicle",
    "estimator_tolerance",
)
#: cell keys whose value is a table of dotted keys, merged key by key with the defaults'.
_TABLE_KEYS = ("plant", "estimator_vehicle", "estimator_tolerance")
_TOP_KEYS = ("experiment", "defaults", "cell")
_EXPERIMENT_KEYS = ("name", "description")
#: descriptor columns :func:`with_cell_descriptors` adds, with their types.
DESCRIPTOR_SCHEMA: dict[str, pl.DataType] = {
    "table": pl.String(),
    "cell": pl.String(),
    "estimator": pl.String(),
    "model": pl.Int64(),
    "variation": pl.String(),
    "track": pl.String(),
    "fs_hz": pl.Float64(),
    "lf": pl.Int64(),
    "eps_min_paper": pl.Float64(),
    "kappa_paper": pl.Float64(),
    "duration_s": pl.Float64(),
    "noise_scale": pl.Float64(),
}


#: The cell settings that change what is estimated but not what is simulated.
ESTIMATOR_KEYS = (
    "estimator",
    "lf",
    "overrides",
    "eps_min_paper",
    "kappa_paper",
    "eps_min_scale",
    "estimator_vehicle",
    "estimator_tolerance",
)
#: The plant rate of a sweep's runs, as a multiple of fs (:func:`analysis.sweep.run_task`).
INTERNAL_RATE_FACTOR = 10
#: CPU seconds per simulated sample of one sweep run, by model and estimator family: measured
#: with :func:`analysis.sweep.run_task` on 120 s runs of the paper's cells at 300 Hz, one core
#: of the development machine (µs per sample: Model 1 LSE 7, LAE 7, LAE+VFF 11, structured
#: 250–310, EKF 420; Model 2 LAE+VFF 30, structured 410–470, EKF 750), rounded up. An estimator
#: not listed counts as the EKF, the slowest.
CPU_S_PER_SAMPLE: dict[tuple[int, str], float] = {
    (1, "paper"): 1.2e-5,
    (2, "paper"): 3.0e-5,
    (1, "structured"): 3.2e-4,
    (2, "structured"): 4.8e-4,
    (1, "ekf"): 4.3e-4,
    (2, "ekf"): 7.5e-4,
}
#: Above this many runs, or this much estimated CPU time (s), a sweep starts only when asked
#: (``railsim sweep --yes``); the paper's report (Tables 2–5, about an hour) starts unasked.
MAX_RUNS_UNASKED = 1000
MAX_CPU_S_UNASKED = 2 * 3600.0


class ExperimentError(ValueError):
    """An experiment file that cannot be run: the message names the file, cell and key."""


@dataclass(frozen=True)
class Cell:
    """One test condition: m runs of one estimator on one scenario.

    Attributes
    ----------
    table : the paper table it belongs to, e.g. ``"Table 2"``.
    estimator : estimator registry name (``"lse"``, ``"lae"``, ``"lae-vff"``).
    model : 1 (wheelset) or 2 (two-axle vehicle).
    variation : ``"A"`` (steps) or ``"B"`` (drift).
    track : ``"straight"`` or ``"curved"``.
    fs_hz : sampling rate fs, Hz.
    lf : LIF window length l_f (in sample periods, as in the paper's p = n·l_f + 1).
    duration_s : run length, s.
    seeds : one seed per run; m = ``len(seeds)``.
    overrides : estimator settings as sorted ``(key, value)`` pairs, ``lf`` excluded.
    name : optional label.
    redesign_hz : LQR re-design rate, Hz, or None for the runner's default.
    eps_min_paper, kappa_paper : the paper's absolute thresholds, or None.
    eps_min_scale : how the estimator reads them (``"paper"``), None without them.
    noise_scale : sensor noise as a multiple of :class:`railsim.params.SensorNoise`.
    controller : ``"self-tuning"`` (the estimator in the loop), ``"oracle"`` or ``"nominal"``
        (the estimator replays that controller's run).
    plant : RunSettings fields by dotted path, sorted ``(key, value)`` pairs (none equal to
        the default).
    estimator_vehicle : what the estimator assumes, sorted ``(key, value)`` pairs, a value a
        number or a ``"+5%"`` string relative to the plant's.
    estimator_tolerance : how well it knows them, sorted ``(key, fraction)`` pairs
        (:mod:`estimators.tolerance`; none zero).
    """

    table: str
    estimator: str
    model: int
    variation: str
    track: str
    fs_hz: float
    lf: int | None
    duration_s: float
    seeds: tuple[int, ...]
    overrides: tuple[tuple[str, Any], ...] = ()
    name: str | None = None
    redesign_hz: float | None = None
    eps_min_paper: float | None = None
    kappa_paper: float | None = None
    eps_min_scale: str | None = None
    noise_scale: float = 1.0
    controller: str = "self-tuning"
    plant: tuple[tuple[str, Any], ...] = ()
    estimator_vehicle: tuple[tuple[str, Any], ...] = ()
    estimator_tolerance: tuple[tuple[str, float], ...] = ()
    source: str = field(default="<memory>", compare=False)

    @property
    def runs(self) -> int:
        """m, the number of runs."""
        return len(self.seeds)

    def _content(self) -> dict[str, Any]:
        return {
            "estimator": self.estimator,
            "model": self.model,
            "variation": self.variation,
            "track": self.track,
            "fs_hz": self.fs_hz,
            "lf": self.lf,
            "duration_s": self.duration_s,
            "seeds": list(self.seeds),
            "overrides": [list(kv) for kv in self.overrides],
            "redesign_hz": self.redesign_hz,
            "eps_min_paper": self.eps_min_paper,
            "kappa_paper": self.kappa_paper,
            "eps_min_scale": self.eps_min_scale,
            # only where it differs from 1, so that the paper's run keys stay as they were
            **({} if self.noise_scale == 1.0 else {"noise_scale": self.noise_scale}),
            **({} if self.controller == "self-tuning" else {"controller": self.controller}),
            **({"plant": [list(kv) for kv in self.plant]} if self.plant else {}),
            **(
                {"estimator_vehicle": [list(kv) for kv in self.estimator_vehicle]}
                if self.estimator_vehicle
                else {}
            ),
            **(
                {"estimator_tolerance": [list(kv) for kv in self.estimator_tolerance]}
                if self.estimator_tolerance
                else {}
            ),
        }

    def _slug(self) -> str:
        parts = [
            self.estimator,
            f"m{self.model}",
            self.track,
            self.variation,
            f"fs{self.fs_hz:g}",
        ]
        if self.lf is not None:
            parts.append(f"lf{self.lf}")
        if self.noise_scale != 1.0:
            parts.append(f"noise{self.noise_scale:g}")
        if self.eps_min_paper is not None:
            parts.append(f"eps{self.eps_min_paper:g}")
        if self.controller != "self-tuning":
            parts.append(self.controller)
        return "_".join(parts)

    @property
    def run_key(self) -> str:
        """Stable id of what is simulated and estimated (everything but table and name):
        cells of different tables with the same run_key can share their runs."""
        digest = _digest(self._content())
        return f"{self._slug()}_{digest}"

    @property
    def plant_key(self) -> str:
        """Stable id of what is simulated, whatever is estimated: the :meth:`run_key` content
        without the estimator and its settings (:data:`ESTIMATOR_KEYS`) and the seeds. The
        runs of cells with one plant key and seed differ only through the gains their
        estimators imply (:func:`analysis.sweep.run_group`)."""
        content = {k: v for k, v in self._content().items() if k not in ESTIMATOR_KEYS}
        content.pop("seeds")
        return _digest(content)

    @property
    def key(self) -> str:
        """Stable id of the cell (table + run_key), e.g.
        ``table-2_lse_m1_straight_A_fs300_lf3_1a2b3c4d``."""
        digest = _digest({"table": self.table, **self._content()})
        return f"{_slugify(self.table)}_{self._slug()}_{digest}"

    def estimator_options(self) -> dict[str, Any]:
        """Settings for the estimator registry: ``lf`` (where the cell has one) and the
        overrides."""
        lf = {} if self.lf is None else {"lf": self.lf}
        return {**lf, **dict(self.overrides)}

    def registry_options(self) -> dict[str, Any]:
        """:meth:`estimator_options` with the paper's symbols renamed to the registry's
        settings (:data:`REGISTRY_NAMES`: ``mu`` -> ``forgetting``, ``mu1`` ->
        ``forgetting_fast``, ``mu2`` -> ``forgetting_slow``). The ``*_paper`` thresholds are
        not in it: mapping them to the estimator's scaling is the runner's job."""
        return {REGISTRY_NAMES.get(k, k): v for k, v in self.estimator_options().items()}

    def run_settings(self, seed: int) -> RunSettings:
        """The :class:`railsim.params.RunSettings` of the cell's run with ``seed``: the plant
        at ``10 fs``, the noise scaled, then the ``plant`` keys set as ``railsim simulate
        --param`` sets them."""
        from railsim.cli import set_param

        settings = _base_settings(
            self.model,
            self.variation,
            self.track,
            self.duration_s,
            self.fs_hz,
            self.noise_scale,
            seed,
        )
        for key, value in self.plant:
            settings = set_param(settings, key, value)
        return settings

    def assumed_vehicle(self, plant: VehicleParams) -> VehicleParams:
        """The vehicle the estimator (and the self-tuning LQR) assumes when the plant's is
        ``plant``: ``estimator_vehicle`` applied to it."""
        return assumed_vehicle(plant, self.estimator_vehicle)

    def conditions(self) -> str:
        """What the cell's run has that the default run has not, one ``key = value`` per
        difference (``"vehicle.speed_m_s = 50"``, ``"controller = oracle"``), or
        ``"defaults"``: a row label of the envelope figures."""
        parts = [
            f"{key} = {_label(getattr(self, key))}"
            for key in ("model", "track", "fs_hz", "noise_scale")
            if getattr(self, key) != CELL_DEFAULTS[key]
        ]
        if self.controller != "self-tuning":
            parts.append(f"controller = {self.controller}")
        parts += [f"{key} = {_label(value)}" for key, value in self.plant]
        # an absolute value with "=", a relative one as its change: "wheelset.mass_kg +5%"
        parts += [
            f"assumed {key} {'= ' if _is_number(value) else ''}{_label(value)}"
            for key, value in self.estimator_vehicle
        ]
        parts += [f"tolerance {key} ±{100 * t:.3g}%" for key, t in self.estimator_tolerance]
        return ", ".join(parts) or "defaults"

    @property
    def is_envelope(self) -> bool:
        """Whether the cell sets the plant, the controller or the estimator's vehicle."""
        return bool(
            self.plant
            or self.estimator_vehicle
            or self.estimator_tolerance
            or self.controller != "self-tuning"
        )

    def descriptors(self) -> dict[str, Any]:
        """The cell's descriptor columns (:data:`DESCRIPTOR_SCHEMA`) as a dict."""
        return {
            "table": self.table,
            "cell": self.key,
            "estimator": self.estimator,
            "model": self.model,
            "variation": self.variation,
            "track": self.track,
            "fs_hz": self.fs_hz,
            "lf": self.lf,
            "eps_min_paper": self.eps_min_paper,
            "kappa_paper": self.kappa_paper,
            "duration_s": self.duration_s,
            "noise_scale": self.noise_scale,
        }


@dataclass(frozen=True)
class Experiment:
    """A named, ordered set of cells; cell keys are unique."""

    name: str
    cells: tuple[Cell, ...]
    description: str = ""
    source: str = field(default="<memory>", compare=False)

    def tables(self) -> tuple[str, ...]:
        """The tables, in the order they first appear."""
        return tuple(dict.fromkeys(c.table for c in self.cells))

    def cell(self, key: str) -> Cell:
        """The cell with this key; KeyError if none."""
        for c in self.cells:
            if c.key == key:
                return c
        raise KeyError(key)


def _digest(content: Mapping[str, Any]) -> str:
    return hashlib.sha1(json.dumps(content, sort_keys=True).encode()).hexdigest()[:8]


def _slugify(text: str) -> str:
    return "-".join("".join(ch if ch.isalnum() else " " for ch in text.lower()).split())


class _Where:
    """Where a value comes from, for error messages."""

    def __init__(self, source: str, index: int | None = None, label: str | None = None):
        self.source, self.index, self.label = source, index, label

    def error(self, key: str, problem: str) -> ExperimentError:
        cell = ""
        if self.index is not None:
            cell = f" cell {self.index}" + (f" ({self.label})" if self.label else "")
        elif self.label:
            cell = f" [{self.label}]"
        return ExperimentError(f"{self.source}:{cell} key {key!r}: {problem}")


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _number(
    where: _Where, key: str, value: Any, *, low: float, low_open: bool, high: float | None = None
) -> float:
    if not _is_number(value) or not math.isfinite(value):
        raise where.error(key, f"must be a finite number, got {value!r}")
    bad_low = value <= low if low_open else value < low
    if bad_low or (high is not None and value > high):
        bracket = "(" if low_open else "["
        upper = f"{high:g}]" if high is not None else "∞)"
        raise where.error(key, f"must be in {bracket}{low:g}, {upper}, got {value!r}")
    return float(value)


def _integer(where: _Where, key: str, value: Any, *, low: int) -> int:
    if not isinstance(value, int) or isinstance(value, bool):
        raise where.error(key, f"must be an integer, got {value!r}")
    if value < low:
        raise where.error(key, f"must be >= {low}, got {value!r}")
    return value


def _choice(where: _Where, key: str, value: Any, choices: Sequence[Any]) -> Any:
    if isinstance(value, bool) or value not in choices:
        valid = ", ".join(repr(c) for c in choices)
        raise where.error(key, f"must be one of {valid}, got {value!r}")
    return value


def _string(where: _Where, key: str, value: Any) -> str:
    if not isinstance(value, str) or not value.strip():
        raise where.error(key, f"must be a non-empty string, got {value!r}")
    return value


def _check_override(where: _Where, key: str, value: Any) -> Any:
    name = f"overrides.{key}"
    if key == "lf":
        return _integer(where, name, value, low=1)
    if key in ("eps_min", "kappa"):
        return _number(where, name, value, low=0.0, low_open=False)
    if key in ("mu", "mu1", "mu2"):
        return _number(where, name, value, low=0.0, low_open=True, high=1.0)
    return value


def _build_cell(where: _Where, spec: Mapping[str, Any], estimators: Sequence[str]) -> Cell:
    """One cell from a fully expanded spec (defaults merged, no lists left)."""
    for key in ("table", "estimator", "variation"):
        if key not in spec:
            raise where.error(key, "is required")
    table = _string(where, "table", spec["table"])
    name = None if spec.get("name") is None else _string(where, "name", spec["name"])
    estimator = _choice(where, "estimator", spec["estimator"], estimators)
    model = _choice(where, "model", spec["model"], (1, 2))
    variation = _choice(where, "variation", spec["variation"], ("A", "B"))
    track = _choice(where, "track", spec["track"], ("straight", "curved"))
    if track == "curved" and model != 2:
        raise where.error("track", "'curved' needs model = 2 (Model 1 is tied to ground)")
    fs_hz = _number(where, "fs_hz", spec["fs_hz"], low=0.0, low_open=True)
    duration_s = _number(where, "duration_s", spec["duration_s"], low=0.0, low_open=True)
    problem = run_problem(model, duration_s, fs_hz)
    if problem:
        raise where.error(*problem)
    noise_scale = _number(where, "noise_scale", spec["noise_scale"], low=0.0, low_open=False)
    controller = _choice(where, "controller", spec["controller"], CONTROLLERS)
    try:
        base = _base_settings(model, variation, track, duration_s, fs_hz, noise_scale, 0)
    except ValueError as exc:
        raise where.error("duration_s", str(exc)) from None
    plant, settings = _plant(where, spec["plant"], base)
    if plant:
        problem = run_problem(model, duration_s, fs_hz, settings.vehicle, settings.track_settings)
        if problem:
            raise where.error(*problem)
    estimator_vehicle = _estimator_vehicle(
        where, spec["estimator_vehicle"], settings.vehicle, model
    )
    estimator_tolerance = _estimator_tolerance(where, spec["estimator_tolerance"])

    overrides = dict(spec["overrides"])
    for key, value in overrides.items():
        overrides[key] = _check_override(where, key, value)
        if key in KNOWN_OVERRIDES and estimator not in KNOWN_OVERRIDES[key]:
            raise where.error(f"overrides.{key}", f"does not apply to estimator {estimator!r}")
        if isinstance(value, Mapping | list):
            raise where.error(f"overrides.{key}", f"must be a scalar, got {value!r}")
    if spec.get("lf") is None:
        lf = PAPER_LF if estimator in PAPER_ESTIMATORS else None
    elif estimator not in LIF_ESTIMATORS:
        raise where.error("lf", f"does not apply to estimator {estimator!r}")
    else:
        lf = _integer(where, "lf", spec["lf"], low=1)
    if spec.get("eps_min") is not None:
        if estimator not in KNOWN_OVERRIDES["eps_min"]:
            raise where.error("eps_min", f"does not apply to estimator {estimator!r}")
        overrides["eps_min"] = _check_override(where, "eps_min", spec["eps_min"])

    thresholds: dict[str, float | None] = {}
    for key, applies in _PAPER_THRESHOLDS.items():
        value = spec.get(key)
        if value is not None:
            if estimator not in applies:
                raise where.error(key, f"does not apply to estimator {estimator!r}")
            value = _number(where, key, value, low=0.0, low_open=False)
            absolute = key.removesuffix("_paper")
            if absolute in overrides:
                raise where.error(key, f"conflicts with overrides.{absolute}: give one of them")
        thresholds[key] = value
    has_paper = any(v is not None for v in thresholds.values())
    scale = spec.get("eps_min_scale")
    if scale is not None:
        scale = _choice(where, "eps_min_scale", scale, EPS_MIN_SCALES)
        if not has_paper:
            raise where.error("eps_min_scale", "needs eps_min_paper or kappa_paper")
    elif has_paper:
        scale = "paper"

    redesign = spec.get("redesign_hz")
    if redesign is not None:
        redesign = _number(where, "redesign_hz", redesign, low=0.0, low_open=True)

    seeds_raw = spec.get("seeds")
    runs_raw = spec.get("runs")
    if seeds_raw is None:
        runs = _integer(where, "runs", runs_raw, low=1)
        seeds: tuple[int, ...] = tuple(range(runs))
    else:
        if not isinstance(seeds_raw, list) or not seeds_raw:
            raise where.error("seeds", f"must be a non-empty list of integers, got {seeds_raw!r}")
        seeds = tuple(_integer(where, "seeds", s, low=0) for s in seeds_raw)
        if len(set(seeds)) != len(seeds):
            raise where.error("seeds", f"must be distinct, got {list(seeds)}")
        if spec["_runs_in_entry"] and runs_raw != len(seeds):
            raise where.error("runs", f"is {runs_raw!r} but seeds has {len(seeds)} entries")

    return Cell(
        table=table,
        estimator=estimator,
        model=model,
        variation=variation,
        track=track,
        fs_hz=fs_hz,
        lf=lf,
        duration_s=duration_s,
        seeds=seeds,
        overrides=tuple(sorted(overrides.items())),
        name=name,
        redesign_hz=redesign,
        eps_min_paper=thresholds["eps_min_paper"],
        kappa_paper=thresholds["kappa_paper"],
        eps_min_scale=scale,
        noise_scale=noise_scale,
        controller=controller,
        plant=plant,
        estimator_vehicle=estimator_vehicle,
        estimator_tolerance=estimator_tolerance,
        source=where.source,
    )


def _base_settings(
    model: int,
    variation: str,
    track: str,
    duration_s: float,
    fs_hz: float,
    noise_scale: float,
    seed: int,
) -> RunSettings:
    """A cell's run settings before its ``plant`` keys: the plant at ``10 fs``, the noise
    scaled."""
    return RunSettings(
        model=model,
        variation=variation,
        track=track,
        duration_s=duration_s,
        seed=seed,
        sample_rate_hz=fs_hz,
        internal_rate_hz=fs_hz * INTERNAL_RATE_FACTOR,
        noise=SensorNoise.scaled(noise_scale),
    )


def _label(value: Any) -> str:
    """A value as a label shows it: numbers in ``%g``."""
    return f"{value:g}" if _is_number(value) else str(value)


def _field(obj: Any, path: str) -> Any:
    """The value at a dotted path of nested dataclasses."""
    for name in path.split("."):
        obj = getattr(obj, name)
    return obj


def _plant(
    where: _Where, given: Mapping[str, Any], base: RunSettings
) -> tuple[tuple[tuple[str, Any], ...], RunSettings]:
    """The ``plant`` keys that change ``base`` (each value as its field holds it) and the
    settings they give; each key and value checked by setting it as ``simulate --param``
    does (:func:`railsim.cli.set_param`) and by the settings' own validation."""
    from railsim.cli import ParamError, set_param

    settings, kept = base, []
    for key, value in sorted(given.items()):
        name = f"plant.{key}"
        root = key.split(".")[0]
        if root in _NOT_PLANT:
            raise where.error(name, f"is not a plant key: use {_NOT_PLANT[root]}")
        if root not in PLANT_ROOTS:
            raise where.error(
                name,
                "is not a physical key; valid: "
                + ", ".join(r if r == "parameter_update_s" else f"{r}.*" for r in PLANT_ROOTS)
                + " (the paths railsim simulate --param takes)",
            )
        if root == "curve" and base.track != "curved":
            raise where.error(name, f"needs track = 'curved' (the cell's is {base.track!r})")
        if key.startswith("vehicle.body.") and base.model != 2:
            raise where.error(name, "needs model = 2 (Model 1 has no body)")
        if isinstance(value, Mapping | list):
            raise where.error(name, f"must be a number or a string, got {value!r}")
        try:
            changed = set_param(settings, key, value)
        except ParamError as exc:
            raise where.error(name, str(exc).removeprefix(f"{key}: ")) from None
        except ValueError as exc:
            problem = "is out of range" if _is_number(value) else "is not valid"
            raise where.error(name, f"{value!r} {problem}: {exc}") from None
        if changed != settings:
            kept.append((key, _field(changed, key)))
        settings = changed
    return tuple(kept), settings


def _relative(value: str) -> float | None:
    """``"+5%"`` -> 5.0; None if ``value`` is not a signed or unsigned percentage."""
    text = value.strip()
    if not text.endswith("%"):
        return None
    try:
        pct = float(text[:-1])
    except ValueError:
        return None
    return pct if math.isfinite(pct) else None


def assumed_vehicle(
    plant: VehicleParams, estimator_vehicle: Iterable[tuple[str, Any]]
) -> VehicleParams:
    """``plant`` with the ``estimator_vehicle`` pairs applied: a number replaces the value,
    ``"+5%"`` scales the plant's by 1.05 (:func:`replay.vehicle.build` sets them and the
    parameters' dataclasses validate them)."""
    from replay.vehicle import build

    values: dict[str, float] = {}
    for key, value in estimator_vehicle:
        if isinstance(value, str):
            pct = _relative(value)
            if pct is None:
                raise ValueError(f"{key}: {value!r} is not a number or a percentage")
            values[f"{PREFIX}.{key}"] = _field(plant, key) * (1.0 + pct / 100.0)
        else:
            values[f"{PREFIX}.{key}"] = float(value)
    return build(plant, values) if values else plant


def _estimator_vehicle(
    where: _Where, given: Mapping[str, Any], plant: VehicleParams, model: int
) -> tuple[tuple[str, Any], ...]:
    """The ``estimator_vehicle`` keys that differ from the plant's vehicle, checked: known,
    used by the model's estimators, a number or a percentage, physical."""
    kept = []
    uses = ASSUMED_VEHICLE_KEYS[model]
    for key, value in sorted(given.items()):
        name = f"estimator_vehicle.{key}"
        if key not in VEHICLE_KEYS:
            raise where.error(name, f"is not a vehicle parameter; valid: {', '.join(VEHICLE_KEYS)}")
        if key not in uses:
            raise where.error(
                name,
                f"is not used by Model {model}'s estimators and LQR design (they use: "
                f"{', '.join(uses)})",
            )
        if isinstance(value, str):
            pct = _relative(value)
            if pct is None:
                raise where.error(
                    name, f"must be a number or a change such as '+5%', got {value!r}"
                )
            value = f"{pct:+g}%"
        elif _is_number(value) and math.isfinite(value):
            value = float(value)
        else:
            raise where.error(name, f"must be a number or a change such as '+5%', got {value!r}")
        try:
            vehicle = assumed_vehicle(plant, ((key, value),))
        except ValueError as exc:
            message = str(exc).removeprefix("vehicle: ")
            raise where.error(name, f"{value!r} is out of range: {message}") from None
        if vehicle != plant:
            kept.append((key, value))
    return tuple(kept)


def _estimator_tolerance(where: _Where, given: Mapping[str, Any]) -> tuple[tuple[str, float], ...]:
    """The ``estimator_tolerance`` pairs, checked (:func:`estimators.tolerance.parse_tolerance`),
    zeros dropped."""
    from estimators.tolerance import ToleranceError, parse_tolerance

    kept = []
    for key, value in sorted(given.items()):
        try:
            fraction = parse_tolerance(key, value)
        except ToleranceError as exc:
            message = str(exc).removeprefix(f"tolerance {key}: ")
            raise where.error(f"estimator_tolerance.{key}", message) from None
        if fraction > 0.0:
            kept.append((key, fraction))
    return tuple(kept)


def run_problem(
    model: int,
    duration_s: float,
    fs_hz: float,
    vehicle: VehicleParams | None = None,
    track_settings: TrackSettings | None = None,
) -> tuple[str, str] | None:
    """``(key, problem)`` when a sweep run of this length and rate cannot run, else None: the
    plant rate (``10 fs``) must resolve the track band (of the plant's speed and track, the
    defaults if not given), and the run must fit in memory."""
    top = band_top_hz(vehicle or VehicleParams(), track_settings or TrackSettings())
    if INTERNAL_RATE_FACTOR * fs_hz <= 2.0 * top:
        return (
            "fs_hz",
            f"{fs_hz:g} Hz is too low: the plant runs at {INTERNAL_RATE_FACTOR} fs, which must "
            f"exceed twice the top of the track band ({top:.4g} Hz)",
        )
    too_big = memory_problem(model, duration_s, fs_hz, INTERNAL_RATE_FACTOR * fs_hz)
    if too_big:
        return "duration_s", f"{duration_s:g} s at fs_hz = {fs_hz:g} Hz {too_big}"
    return None


def _family(estimator: str) -> str:
    if estimator in PAPER_ESTIMATORS:
        return "paper"
    if estimator in STRUCTURED_ESTIMATORS:
        return "structured"
    return "ekf"


def sweep_size(experiment: Experiment) -> tuple[int, float]:
    """``(runs, cpu_s)``: the distinct runs of a sweep (cells may share runs) and their
    estimated CPU time in s (:data:`CPU_S_PER_SAMPLE`)."""
    runs: dict[tuple[str, int], float] = {}
    for c in experiment.cells:
        cost = CPU_S_PER_SAMPLE[(c.model, _family(c.estimator))] * c.duration_s * c.fs_hz
        key = c.run_key
        for seed in c.seeds:
            runs.setdefault((key, seed), cost)
    return len(runs), float(sum(runs.values()))


def _check_keys(where: _Where, table: Mapping[str, Any], allowed: Iterable[str]) -> None:
    allowed = tuple(allowed)
    for key in table:
        if key not in allowed:
            raise where.error(key, f"is not a known key; valid: {', '.join(allowed)}")


def expand(
    entry: Mapping[str, Any],
    defaults: Mapping[str, Any] | None = None,
    *,
    source: str = "<memory>",
    index: int = 0,
    estimators: Sequence[str] = KNOWN_ESTIMATORS,
) -> tuple[Cell, ...]:
    """The cells of one ``[[cell]]`` entry: defaults merged, sweeps expanded to their product.

    Parameters
    ----------
    entry : the entry as parsed from TOML.
    defaults : the file's ``[defaults]``; :data:`CELL_DEFAULTS` fill what neither gives.
    source, index : file and entry position, for error messages.
    estimators : accepted estimator names.

    Returns
    -------
    tuple[Cell, ...]
        One cell per combination of the swept values, in :data:`SWEEPABLE` order.

    Raises
    ------
    ExperimentError
        Unknown key, bad type, value out of range, or an inconsistency; the message names the
        file, the entry (index, table) and the key.
    """
    defaults = dict(defaults or {})
    if not isinstance(entry, Mapping):
        raise _Where(source, index).error("cell", f"must be a table, got {entry!r}")
    label = entry.get("table") if isinstance(entry.get("table"), str) else None
    where = _Where(source, index, label)
    _check_keys(where, entry, _CELL_KEYS)
    spec: dict[str, Any] = {**CELL_DEFAULTS, **defaults, **entry}
    overrides: dict[str, Any] = {}
    for table in (defaults, entry):  # the cell's own values win over the defaults'
        level_overrides = table.get("overrides", {})
        if not isinstance(level_overrides, Mapping):
            raise where.error("overrides", f"must be a table, got {level_overrides!r}")
        # lf and eps_min may be given directly or in overrides, not both at one level
        for key in ("lf", "eps_min"):
            if key in table and key in level_overrides:
                raise where.error(key, f"is given both as {key} and as overrides.{key}")
            if key in table or key in level_overrides:
                spec[key] = table[key] if key in table else level_overrides[key]
        overrides.update({k: v for k, v in level_overrides.items() if k not in ("lf", "eps_min")})
    spec["overrides"] = overrides
    for key in _TABLE_KEYS:
        merged: dict[str, Any] = {}
        for table in (defaults, entry):
            level = table.get(key, {})
            if not isinstance(level, Mapping):
                raise where.error(key, f"must be a table, got {level!r}")
            merged.update(_flattened(level))
        spec[key] = merged
    spec["_runs_in_entry"] = "runs" in entry

    # (table or None, key, values): a cell key, or a key of the plant / estimator_vehicle table
    swept: list[tuple[str | None, str, list[Any]]] = []
    candidates = [(None, key, spec.get(key)) for key in SWEEPABLE] + [
        (table, key, value) for table in _TABLE_KEYS for key, value in sorted(spec[table].items())
    ]
    for table, key, value in candidates:
        if isinstance(value, list):
            name = key if table is None else f"{table}.{key}"
            if not value:
                raise where.error(name, "sweep list is empty")
            if len(set(map(repr, value))) != len(value):
                raise where.error(name, f"sweep list has repeated values: {value!r}")
            swept.append((table, key, value))
    for key, value in spec.items():
        if key not in SWEEPABLE and key not in ("seeds", "overrides") and isinstance(value, list):
            raise where.error(key, f"cannot be a list (sweepable: {', '.join(SWEEPABLE)})")
    cells = []
    for combo in itertools.product(*(values for _, _, values in swept)):
        one = {**spec, **{table: dict(spec[table]) for table in _TABLE_KEYS}}
        for (table, key, _), value in zip(swept, combo, strict=True):
            if table is None:
                one[key] = value
            else:
                one[table][key] = value
        cells.append(_build_cell(where, one, estimators))
    return tuple(cells)


def _flattened(table: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """A table of dotted keys: ``{"vehicle": {"speed_m_s": 50}}`` (TOML's ``vehicle.speed_m_s
    = 50``) and ``{"vehicle.speed_m_s": 50}`` (a quoted key) are both
    ``{"vehicle.speed_m_s": 50}``."""
    out: dict[str, Any] = {}
    for name, value in table.items():
        key = f"{prefix}{name}"
        if isinstance(value, Mapping):
            out.update(_flattened(value, key + "."))
        else:
            out[key] = value
    return out


def parse_experiment(
    data: Mapping[str, Any],
    source: str = "<memory>",
    *,
    estimators: Sequence[str] = KNOWN_ESTIMATORS,
) -> Experiment:
    """An :class:`Experiment` from parsed TOML data (see the module docstring).

    Raises
    ------
    ExperimentError
        For any problem, naming ``source``, the cell and the key; also for no cells and for
        two cells with the same key.
    """
    top = _Where(source)
    _check_keys(top, data, _TOP_KEYS)
    meta = data.get("experiment", {})
    if not isinstance(meta, Mapping):
        raise top.error("experiment", f"must be a table, got {meta!r}")
    _check_keys(_Where(source, label="experiment"), meta, _EXPERIMENT_KEYS)
    defaults = data.get("defaults", {})
    if not isinstance(defaults, Mapping):
        raise top.error("defaults", f"must be a table, got {defaults!r}")
    _check_keys(_Where(source, label="defaults"), defaults, [k for k in _CELL_KEYS if k != "name"])
    entries = data.get("cell", [])
    if not isinstance(entries, list) or not entries:
        raise top.error("cell", "needs at least one [[cell]] entry")
    name = meta.get("name", Path(source).stem)
    name = _string(_Where(source, label="experiment"), "name", name)
    description = meta.get("description", "")
    if not isinstance(description, str):
        raise _Where(source, label="experiment").error("description", "must be a string")
    cells: list[Cell] = []
    seen: dict[str, int] = {}
    for index, entry in enumerate(entries):
        if not isinstance(entry, Mapping):
            raise _Where(source, index).error("cell", f"must be a table, got {entry!r}")
        for c in expand(entry, defaults, source=source, index=index, estimators=estimators):
            if c.key in seen:
                raise _Where(source, index, c.table).error(
                    "cell", f"duplicates a cell of entry {seen[c.key]} ({c.key})"
                )
            seen[c.key] = index
            cells.append(c)
    return Experiment(name=name, cells=tuple(cells), description=description, source=source)


def load_experiment(
    path: str | Path, *, estimators: Sequence[str] = KNOWN_ESTIMATORS
) -> Experiment:
    """Read and check an experiment TOML file.

    Parameters
    ----------
    path : the file.
    estimators : accepted estimator names (pass the registry's names to allow your own).

    Raises
    ------
    ExperimentError
        If the file is missing, is not valid TOML, or fails a check; the message names the
        file (and the cell and key).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ExperimentError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise ExperimentError(
            f"{path}: not a text TOML file (not UTF-8 at byte {exc.start})"
        ) from None
    return loads_experiment(text, str(path), estimators=estimators)


def loads_experiment(
    text: str, source: str = "<memory>", *, estimators: Sequence[str] = KNOWN_ESTIMATORS
) -> Experiment:
    """:func:`load_experiment` from TOML text; ``source`` names it in errors."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ExperimentError(f"{source}: not valid TOML: {exc}") from exc
    return parse_experiment(data, source, estimators=estimators)


def paper_experiment() -> Experiment:
    """The paper's Tables 2–5, from the packaged ``analysis/experiments/paper.toml``."""
    resource = resources.files("analysis").joinpath("experiments", "paper.toml")
    return loads_experiment(resource.read_text(encoding="utf-8"), "analysis/experiments/paper.toml")


def with_cell_descriptors(
    frame: pl.LazyFrame | pl.DataFrame, cell: Cell
) -> pl.LazyFrame | pl.DataFrame:
    """``frame`` (an estimates table of the cell's runs) with the cell's descriptor columns
    (:data:`DESCRIPTOR_SCHEMA`) added as literals, typed even when null. An ``estimator``
    column already in the frame (the engine's name) is kept."""
    columns = frame.collect_schema().names()
    return frame.with_columns(
        pl.lit(value, dtype=DESCRIPTOR_SCHEMA[name]).alias(name)
        for name, value in cell.descriptors().items()
        if not (name == "estimator" and name in columns)
    )
