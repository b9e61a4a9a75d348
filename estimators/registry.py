"""Estimators by name: ``lse``, ``lae``, ``lae-vff`` and any user variant.

:func:`create` looks a name up in this order:

1. the names given to :func:`register` (the built-ins are registered at import);
2. the entry points of the group ``railsim.estimators`` of installed packages
   (``[project.entry-points."railsim.estimators"] my-variant = "my_pkg.variants:make"``);
3. an import path ``"package.module:factory"`` given as the name itself.

A factory is any callable ``factory(*, vehicle, sample_rate_hz, **overrides) -> Estimator``
(:class:`estimators.base.Estimator`). :func:`register` also takes an import path string, loaded
on first use.

User estimators
---------------
An entry point or an import path is user code: resolving the name imports its module (running
whatever the module runs at import, as any Python import does), and the estimator's methods
run inside the replay or the simulation. So that a broken plugin is one line naming it:

* :func:`resolve` refuses a name that does not import (:class:`EstimatorNameError`) and a
  callable whose signature cannot take ``vehicle=`` and ``sample_rate_hz=`` as keywords,
  before it is ever called;
* :func:`create` refuses a returned object that does not implement the protocol, and
  :func:`guarded` wraps a user estimator (:class:`GuardedEstimator`) for the replay and the
  simulation: whatever the import, the factory or a method raises — ``SystemExit`` and other
  ``BaseException`` included, ``KeyboardInterrupt`` excepted — comes out as
  :class:`EstimatorError` ``estimator 'NAME': message``, and so does an ``update`` that
  returns something other than a 5-field estimate.

The built-ins (the names registered by this module) are neither wrapped nor checked.

Defaults of the built-ins (the paper's, with docs/assumptions.md corrections 8 and 9)
-------------------------------------------------------------------------------------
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
import functools
import importlib
import importlib.metadata
import inspect
import numbers
from collections.abc import Callable
from typing import Any

from estimators.algorithms import LaeSettings, LaeVffSettings, LseSettings
from estimators.base import ContactEstimate, Estimator, WheelsetSample
from estimators.paper_lif import (
    THETA_NAMES,
    LifEstimator,
    LifEstimatorSettings,
    RegressionSettings,
)
from railsim.params import SensorNoise, VehicleParams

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


class EstimatorNameError(ValueError):
    """An estimator name that names no usable factory (a usage error): unknown, not
    importable, not callable, or a callable that is not a factory."""


class EstimatorError(RuntimeError):
    """A user estimator failed: its import, its factory or one of its methods raised, or it
    returned something that is not an estimator or an estimate. The message starts with
    ``estimator 'NAME':``."""


class NotAnEstimatorError(EstimatorError, TypeError):
    """A factory returned an object that does not implement the Estimator protocol."""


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
    try:
        module_name, attribute = _split_import_path(path)
    except ValueError as exc:
        raise EstimatorNameError(str(exc)) from None
    try:
        obj: Any = importlib.import_module(module_name)
    except ImportError as exc:
        raise EstimatorNameError(
            f"cannot import {module_name!r} for estimator {path!r}: {exc}"
        ) from exc
    except KeyboardInterrupt:
        raise
    except BaseException as exc:  # noqa: BLE001 - the plugin's failure, as one line naming it
        raise _failure(path, exc, f"importing {module_name}") from exc
    for part in attribute.split("."):
        if not hasattr(obj, part):
            raise EstimatorNameError(
                f"{module_name!r} has no attribute {attribute!r} (from {path!r})"
            )
        obj = getattr(obj, part)
    if not callable(obj):
        raise EstimatorNameError(f"{path!r} is not callable")
    return obj


def _failure(name: str, exc: BaseException, during: str) -> EstimatorError:
    """``estimator 'NAME': message`` for what a user estimator raised."""
    text = str(exc).strip().splitlines()
    message = text[0] if text else ""
    kind = type(exc).__name__
    if isinstance(exc, SystemExit) or not message:
        message = f"{kind}({exc.args[0] if exc.args else ''}) raised {during}"
    else:
        message = f"{message} ({kind}, {during})"
    return EstimatorError(f"estimator {name!r}: {message}")


def takes_sensor_noise(factory: Factory) -> bool:
    """Whether ``factory`` declares a ``sensor_noise`` keyword (:func:`create`)."""
    try:
        parameter = inspect.signature(factory).parameters.get("sensor_noise")
    except (TypeError, ValueError):
        return False
    return parameter is not None and parameter.kind in (
        inspect.Parameter.KEYWORD_ONLY,
        inspect.Parameter.POSITIONAL_OR_KEYWORD,
    )


def _check_factory(name: str, factory: Factory) -> None:
    """Refuse a callable that cannot be called as ``factory(*, vehicle, sample_rate_hz)``.

    A callable whose signature cannot be read is let through: what it returns is checked.
    """
    try:
        signature = inspect.signature(factory)
    except (TypeError, ValueError):
        return
    try:
        signature.bind(vehicle=None, sample_rate_hz=None)
    except TypeError:
        label = name.replace(":", ".") if ":" in name else name
        raise EstimatorNameError(
            f"estimator {name!r}: {label} is not an estimator factory: a factory is called "
            f"as factory(*, vehicle, sample_rate_hz, **settings) and returns an estimator; "
            f"its signature is {label.rsplit('.', 1)[-1]}{signature}"
        ) from None


def _entry_points() -> dict[str, importlib.metadata.EntryPoint]:
    return {ep.name: ep for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)}


def available() -> tuple[str, ...]:
    """Registered names and entry-point names, sorted."""
    return tuple(sorted(set(_registry) | set(_entry_points())))


def is_builtin(name: str) -> bool:
    """Whether ``name`` is one of this module's own estimators (not user code)."""
    return name in _BUILTIN and _registry.get(name) is _BUILTIN[name]


def _resolve(name: str) -> Factory:
    if name in _registry:
        factory = _registry[name]
        if is_builtin(name):
            return _load(factory) if isinstance(factory, str) else factory
        factory = _load(factory) if isinstance(factory, str) else factory
        _check_factory(name, factory)
        return factory
    entry_points = _entry_points()
    if name in entry_points:
        try:
            factory = entry_points[name].load()
        except KeyboardInterrupt:
            raise
        except BaseException as exc:  # noqa: BLE001 - the plugin's failure, named
            raise _failure(name, exc, "loading its entry point") from exc
        _check_factory(name, factory)
        return factory
    if ":" in name:
        factory = _load(name)
        _check_factory(name, factory)
        return factory
    raise EstimatorNameError(
        f"unknown estimator {name!r}; available: {', '.join(available())} "
        "(or an import path 'package.module:factory')"
    )


def create(
    name: str,
    *,
    vehicle: VehicleParams,
    sample_rate_hz: float,
    sensor_noise: SensorNoise | None = None,
    **overrides: Any,
) -> Estimator:
    """Build the estimator called ``name`` for one wheelset.

    Parameters
    ----------
    name : a registered name, an entry point of ``railsim.estimators``, or an import path
        ``"package.module:factory"``.
    vehicle : known vehicle parameters.
    sample_rate_hz : fs of the samples the estimator will get.
    sensor_noise : the noise of the sensors as the run or the log describes it; passed on
        to a factory that declares a ``sensor_noise`` keyword (the ``ekf``); the others
        never see it.
    **overrides : settings passed on to the factory.

    Raises
    ------
    EstimatorNameError : unknown name (the message lists the available ones), a module that
        does not import, or a callable that is not a factory.
    ValueError : a bad setting of a built-in estimator.
    EstimatorError : a user factory raised (anything but ``KeyboardInterrupt``).
    NotAnEstimatorError : the factory did not return an :class:`~estimators.base.Estimator`
        (also a ``TypeError``).
    """
    name = _check_name(name)
    factory = _resolve(name)
    if sensor_noise is not None and takes_sensor_noise(factory):
        overrides["sensor_noise"] = sensor_noise
    if is_builtin(name):
        estimator = factory(vehicle=vehicle, sample_rate_hz=sample_rate_hz, **overrides)
    else:
        try:
            estimator = factory(vehicle=vehicle, sample_rate_hz=sample_rate_hz, **overrides)
        except KeyboardInterrupt:
            raise
        except BaseException as exc:  # noqa: BLE001 - the plugin's failure, named
            raise _failure(name, exc, "in its factory") from exc
    if not isinstance(estimator, Estimator):
        raise NotAnEstimatorError(
            f"estimator {name!r}: the factory returned {type(estimator).__name__}, which does "
            "not implement the Estimator protocol (update, estimate, reset, get_state, "
            "set_state)"
        )
    return estimator


def guarded(name: str, estimator: Estimator) -> Estimator:
    """``estimator`` (made by :func:`create` under ``name``) as the replay and the simulation
    run it: a user estimator wrapped in :class:`GuardedEstimator`, a built-in as it is."""
    return estimator if is_builtin(name) else GuardedEstimator(name, estimator)


def _is_estimate(value: object) -> bool:
    """A 5-field estimate: four real numbers and a truth value."""
    if not isinstance(value, tuple) or len(value) != len(ContactEstimate._fields):
        return False
    *numbers_, valid = value
    real = all(isinstance(v, numbers.Real) and not isinstance(v, bool) for v in numbers_)
    return real and isinstance(valid, bool | numbers.Integral)


class GuardedEstimator:
    """A user estimator whose every call is checked (module notes, User estimators).

    It satisfies the protocol by delegation: the methods and attributes of the wrapped
    estimator, its optional ones too, are reached through it unchanged; what they raise and an
    ``update`` or ``estimate`` that is not an estimate become :class:`EstimatorError`.
    """

    def __init__(self, name: str, estimator: Estimator) -> None:
        self._name = name
        self._inner = estimator

    def _call(self, what: str, method: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
        try:
            return method(*args, **kwargs)
        except (KeyboardInterrupt, EstimatorError):
            raise
        except BaseException as exc:  # noqa: BLE001 - the plugin's failure, named
            raise _failure(self._name, exc, f"in {what}") from exc

    def _estimate(self, value: Any, what: str) -> ContactEstimate:
        if not _is_estimate(value):
            raise EstimatorError(
                f"estimator {self._name!r} (--estimator): {what} returned {repr(value)[:60]}, "
                "not an estimate (f11_hat_N, f22_hat_N, f_wheel_hat_N, conicity_hat, valid)"
            )
        return value

    def update(self, sample: WheelsetSample) -> ContactEstimate:
        return self._estimate(self._call("update", self._inner.update, sample), "update")

    @property
    def estimate(self) -> ContactEstimate:
        value = self._call("estimate", getattr, self._inner, "estimate")
        return self._estimate(value, "estimate")

    def reset(self) -> None:
        self._call("reset", self._inner.reset)

    def get_state(self) -> dict[str, Any]:
        return self._call("get_state", self._inner.get_state)

    def set_state(self, state: dict[str, Any]) -> None:
        self._call("set_state", self._inner.set_state, state)

    def __getattr__(self, attribute: str) -> Any:
        if attribute.startswith("__") or attribute in ("_name", "_inner"):
            raise AttributeError(attribute)
        try:
            value = getattr(self._inner, attribute)
        except AttributeError:
            raise
        except BaseException as exc:  # noqa: BLE001 - the plugin's failure, named
            if isinstance(exc, KeyboardInterrupt):
                raise
            raise _failure(self._name, exc, f"in {attribute}") from exc
        if callable(value) and not isinstance(value, type):
            return functools.wraps(value)(functools.partial(self._call, attribute, value))
        return value


register("lse", _lse)
register("lae", _lae)
register("lae-vff", _lae_vff)
# the structured estimators (docs/structured.md), loaded on first use
register("structured-lse", "estimators.structured:structured_lse")
register("structured-lae", "estimators.structured:structured_lae")
register("structured-vff", "estimators.structured:structured_vff")
register("structured-vff-fast", "estimators.structured:structured_vff_fast")
register("structured-vff-adaptive", "estimators.structured:structured_vff_adaptive")
register("structured-vff-noise", "estimators.structured:structured_vff_noise")
register("structured-vff-bc", "estimators.structured:structured_vff_bc")
register("ekf", "estimators.ekf:ekf")
register("ekf-random-walk", "estimators.ekf:ekf_random_walk")
register("ekf-white-track", "estimators.ekf:ekf_white_track")
register("ekf-slow-walk", "estimators.ekf:ekf_slow_walk")
register("fused", "estimators.fused:fused")
register("fused-single-rate", "estimators.fused:fused_single_rate")
#: The estimators of this module, trusted (neither wrapped nor checked).
_BUILTIN: dict[str, Factory | str] = dict(_registry)


def resolve(name: str) -> Factory:
    """The factory registered (or importable) under ``name``; ValueError listing names if none."""
    return _resolve(_check_name(name))
