"""Estimators by name: ``lse``, ``lae``, ``lae-vff`` and any user variant.

:func:`create` looks a name up in this order:

1. the names given to :func:`register` (the built-ins are registered at import);
2. the entry points of the group ``railsim.estimators`` of installed packages
   (``[project.entry-points."railsim.estimators"] my-variant = "my_pkg.variants:make"``);
3. an import path ``"package.module:factory"`` given as the name itself.

A factory is any callable ``factory(*, vehicle, sample_rate_hz, **overrides) -> Estimator``
(:class:`estimators.base.Estimator`). :func:`register` also takes an import path string, loaded
on first use.

Defaults of the built-ins (the paper's, with NOTES.md corrections 8 and 9)
--------------------------------------------------------------------------
fs = 300 Hz and l_f = 3 are the paper's; n = 5 is fixed by the model. Forgetting ``γ = μ^T``.

* ``lse``: μ = 0.99.
* ``lae``: μ = 0.99, ε_min = :data:`DEFAULT_EPS_MIN`.
* ``lae-vff``: ε_min = κ = :data:`DEFAULT_EPS_MIN`, μ1 = 0.8, μ2 = 0.99.

The structured estimators (``structured-lse``, ``structured-lae``, ``structured-vff``: the
paper's forgetting; ``structured-vff-fast``: tuned for tracking) and ``ekf`` are registered
by import path (:mod:`estimators.structured`, :mod:`estimators.ekf`, ``docs/structured.md``).

ε_min is the mean a-priori error (:func:`estimators.calibration.calibrate_eps_min`) of runs
with known parameters, θ held at the true θ, in the units of the default regression scaling
(s_y = 9.02e−3 rad/s at 300 Hz, l_f = 3): ``railsim.simulate.simulate`` of Model 1,
Variation A, 120 s, :class:`railsim.controllers.OracleLqr`, default track and sensor noise,
seeds 0–2, the mean over the four constant-parameter segments: 4.39 (segments 3.6, 4.6, 0.47
and 8.9; it grows with f λ), rounded to 4.4. The paper pairs κ with ε_min (both 0.08), so
κ = ε_min. Other fs, l_f, scalings or track levels need their own calibration.
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.metadata
from collections.abc import Callable
from typing import Any

from estimators.algorithms import LaeSettings, LaeVffSettings, LseSettings
from estimators.base import Estimator
from estimators.wheelset import (
    THETA_NAMES,
    LifEstimator,
    LifEstimatorSettings,
    RegressionSettings,
)
from railsim.params import VehicleParams

Factory = Callable[..., Estimator]

#: Entry-point group scanned for user variants.
ENTRY_POINT_GROUP = "railsim.estimators"
#: Paper's sample rate and LIF length factor.
PAPER_SAMPLE_RATE_HZ = 300.0
PAPER_LF = 3
#: Calibrated ε_min and κ for the default scaling at 300 Hz, l_f = 3 (module docstring).
DEFAULT_EPS_MIN = 4.4
DEFAULT_KAPPA = DEFAULT_EPS_MIN
#: Default trace bound, as a multiple of trace(P0).
TRACE_BOUND_FACTOR = 10.0

_registry: dict[str, Factory | str] = {}


def _field_names(cls: type) -> set[str]:
    return {f.name for f in dataclasses.fields(cls)}


_REGRESSION_FIELDS = _field_names(RegressionSettings) - {"vehicle", "sample_rate_hz"}
_ESTIMATOR_FIELDS = _field_names(LifEstimatorSettings) - {"regression", "algorithm"}


def lif_estimator(
    algorithm: type[LseSettings | LaeSettings | LaeVffSettings],
    *,
    vehicle: VehicleParams,
    sample_rate_hz: float,
    **overrides: Any,
) -> LifEstimator:
    """A :class:`LifEstimator` with ``algorithm`` and the paper's defaults, plus overrides.

    Parameters
    ----------
    algorithm : :class:`LseSettings`, :class:`LaeSettings` or :class:`LaeVffSettings`.
    vehicle : known vehicle parameters.
    sample_rate_hz : fs.
    **overrides : any field of the algorithm settings (``forgetting``, ``eps_min``, ``kappa``,
        ``forgetting_fast``, ``forgetting_slow``, ``forgetting_per``,
        ``covariance_trace_max``, ``covariance_reset``), of :class:`RegressionSettings`
        (``lf``, ``torque_operator``, ``yaw_rate_scale_rad_s``, …) or of
        :class:`LifEstimatorSettings` (``initial_contact``, ``initial_covariance``,
        ``min_updates``). By default ``covariance_reset = initial_covariance`` and
        ``covariance_trace_max = 10 · 8 · initial_covariance`` (ten times trace P0).

    Raises
    ------
    ValueError : an override that no settings class has, or an invalid value.
    """
    algorithm_fields = _field_names(algorithm) - {"sample_period_s"}
    unknown = set(overrides) - algorithm_fields - _REGRESSION_FIELDS - _ESTIMATOR_FIELDS
    if unknown:
        accepted = sorted(algorithm_fields | _REGRESSION_FIELDS | _ESTIMATOR_FIELDS)
        raise ValueError(
            f"unknown setting(s) {sorted(unknown)} for {algorithm.__name__}; accepted: {accepted}"
        )
    regression_kw = {"lf": PAPER_LF}
    regression_kw.update({k: v for k, v in overrides.items() if k in _REGRESSION_FIELDS})
    regression = RegressionSettings(vehicle=vehicle, sample_rate_hz=sample_rate_hz, **regression_kw)
    estimator_kw = {k: v for k, v in overrides.items() if k in _ESTIMATOR_FIELDS}
    p0 = estimator_kw.get("initial_covariance", 1.0)
    algorithm_kw: dict[str, Any] = {
        "covariance_reset": p0,
        "covariance_trace_max": TRACE_BOUND_FACTOR * len(THETA_NAMES) * p0,
    }
    if algorithm is LaeSettings:
        algorithm_kw["eps_min"] = DEFAULT_EPS_MIN
    elif algorithm is LaeVffSettings:
        algorithm_kw.update(eps_min=DEFAULT_EPS_MIN, kappa=DEFAULT_KAPPA)
    algorithm_kw.update({k: v for k, v in overrides.items() if k in algorithm_fields})
    algorithm_settings = algorithm(sample_period_s=regression.sample_period_s, **algorithm_kw)
    return LifEstimator(
        LifEstimatorSettings(regression=regression, algorithm=algorithm_settings, **estimator_kw)
    )


def _lse(*, vehicle: VehicleParams, sample_rate_hz: float, **overrides: Any) -> LifEstimator:
    """LIF + LSE (Table 1), μ = 0.99."""
    return lif_estimator(LseSettings, vehicle=vehicle, sample_rate_hz=sample_rate_hz, **overrides)


def _lae(*, vehicle: VehicleParams, sample_rate_hz: float, **overrides: Any) -> LifEstimator:
    """LIF + LAE (Table 1), μ = 0.99, ε_min = DEFAULT_EPS_MIN."""
    return lif_estimator(LaeSettings, vehicle=vehicle, sample_rate_hz=sample_rate_hz, **overrides)


def _lae_vff(*, vehicle: VehicleParams, sample_rate_hz: float, **overrides: Any) -> LifEstimator:
    """LIF + LAE+VFF (Table 1), ε_min = κ = DEFAULT_EPS_MIN, μ1 = 0.8, μ2 = 0.99."""
    return lif_estimator(
        LaeVffSettings, vehicle=vehicle, sample_rate_hz=sample_rate_hz, **overrides
    )


def _check_name(name: object) -> str:
    if not isinstance(name, str) or not name.strip():
        raise ValueError(f"an estimator name must be a non-empty string, got {name!r}")
    return name


def register(name: str, factory: Factory | str, *, replace: bool = False) -> None:
    """Register ``factory`` (a callable, or an import path ``"package.module:factory"``).

    Raises
    ------
    ValueError : empty name, a malformed import path, or a name already taken (unless
        ``replace=True``).
    """
    name = _check_name(name)
    if isinstance(factory, str):
        _split_import_path(factory)
    elif not callable(factory):
        raise ValueError(
            f"factory for {name!r} must be callable or an import path, got {factory!r}"
        )
    if name in _registry and not replace:
        raise ValueError(
            f"estimator {name!r} is already registered; pass replace=True to replace it"
        )
    _registry[name] = factory


def unregister(name: str) -> None:
    """Remove a registered name (ValueError if it is not registered)."""
    if name not in _registry:
        raise ValueError(f"estimator {name!r} is not registered; registered: {sorted(_registry)}")
    del _registry[name]


def _split_import_path(path: str) -> tuple[str, str]:
    module, sep, attribute = path.partition(":")
    if not sep or not module or not attribute:
        raise ValueError(f"an import path must look like 'package.module:factory', got {path!r}")
    return module, attribute


def _load(path: str) -> Factory:
    module_name, attribute = _split_import_path(path)
    try:
        obj: Any = importlib.import_module(module_name)
    except ImportError as exc:
        raise ValueError(f"cannot import {module_name!r} for estimator {path!r}: {exc}") from exc
    for part in attribute.split("."):
        if not hasattr(obj, part):
            raise ValueError(f"{module_name!r} has no attribute {attribute!r} (from {path!r})")
        obj = getattr(obj, part)
    if not callable(obj):
        raise ValueError(f"{path!r} is not callable")
    return obj


def _entry_points() -> dict[str, importlib.metadata.EntryPoint]:
    return {ep.name: ep for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)}


def available() -> tuple[str, ...]:
    """Registered names and entry-point names, sorted."""
    return tuple(sorted(set(_registry) | set(_entry_points())))


def _resolve(name: str) -> Factory:
    if name in _registry:
        factory = _registry[name]
        return _load(factory) if isinstance(factory, str) else factory
    entry_points = _entry_points()
    if name in entry_points:
        return entry_points[name].load()
    if ":" in name:
        return _load(name)
    raise ValueError(
        f"unknown estimator {name!r}; available: {', '.join(available())} "
        "(or an import path 'package.module:factory')"
    )


def create(
    name: str, *, vehicle: VehicleParams, sample_rate_hz: float, **overrides: Any
) -> Estimator:
    """Build the estimator called ``name`` for one wheelset.

    Parameters
    ----------
    name : a registered name, an entry point of ``railsim.estimators``, or an import path
        ``"package.module:factory"``.
    vehicle : known vehicle parameters.
    sample_rate_hz : fs of the samples the estimator will get.
    **overrides : settings passed on to the factory.

    Raises
    ------
    ValueError : unknown name (the message lists the available ones) or a bad setting.
    TypeError : the factory did not return an :class:`~estimators.base.Estimator`.
    """
    factory = _resolve(_check_name(name))
    estimator = factory(vehicle=vehicle, sample_rate_hz=sample_rate_hz, **overrides)
    if not isinstance(estimator, Estimator):
        raise TypeError(
            f"factory of {name!r} returned {type(estimator).__name__}, which does not implement "
            "the Estimator protocol (update, estimate, reset, get_state, set_state)"
        )
    return estimator


register("lse", _lse)
register("lae", _lae)
register("lae-vff", _lae_vff)
# the structured estimators (docs/structured.md), loaded on first use
register("structured-lse", "estimators.structured:structured_lse")
register("structured-lae", "estimators.structured:structured_lae")
register("structured-vff", "estimators.structured:structured_vff")
register("structured-vff-fast", "estimators.structured:structured_vff_fast")
register("structured-vff-adaptive", "estimators.structured:structured_vff_adaptive")
register("ekf", "estimators.ekf:ekf")


def resolve(name: str) -> Factory:
    """The factory registered (or importable) under ``name``; ValueError listing names if none."""
    return _resolve(_check_name(name))
