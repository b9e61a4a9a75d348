"""The vehicle a replay assumes: from the log's configuration, a TOML file or ``KEY=VALUE``.

The estimators and the LQR use the known vehicle parameters (:class:`railsim.params.
VehicleParams`: masses, inertias, half gauge, rolling radius, suspension, speed). A simulated
run carries them in its ``config.json``; a field log does not. The keys are those of
``railsim simulate --param``, the flattened field names of the run settings
(``vehicle.wheelset.mass_kg``, ``vehicle.speed_m_s``, :data:`VEHICLE_KEYS`); a TOML file holds
the same keys as tables::

    [vehicle]
    speed_m_s = 55.0

    [vehicle.wheelset]
    mass_kg = 1350.0
    rolling_radius_m = 0.46

The sensors' noise (:class:`railsim.params.SensorNoise`, standard deviations at fs) is
described the same way, under ``noise`` (:data:`NOISE_KEYS`: ``noise.yaw_rate_rad_s``, …; a
``[noise]`` table): the estimators that take the sensors' noise (the ``ekf``'s R,
``structured-vff-noise`` and ``structured-vff-bc``'s thresholds and compensation) get it; a
simulated run's log states its own.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
from collections.abc import Mapping, Sequence
from typing import Any

from railsim.params import SensorNoise, VehicleParams

PREFIX = "vehicle"
NOISE_PREFIX = "noise"


class VehicleInputError(ValueError):
    """A vehicle key or value that is not usable: one line naming it."""


def flatten(vehicle: VehicleParams) -> dict[str, float]:
    """``{"vehicle.wheelset.mass_kg": 1250.0, …}``: every parameter under its dotted key."""
    out: dict[str, float] = {}

    def visit(obj: Any, prefix: str) -> None:
        for f in dataclasses.fields(obj):
            value = getattr(obj, f.name)
            if dataclasses.is_dataclass(value):
                visit(value, f"{prefix}.{f.name}")
            else:
                out[f"{prefix}.{f.name}"] = float(value)

    visit(vehicle, PREFIX)
    return out


#: Every key a vehicle has, in field order.
VEHICLE_KEYS = tuple(flatten(VehicleParams()))
#: Every key of the sensors' noise, in field order.
NOISE_KEYS = tuple(f"{NOISE_PREFIX}.{f.name}" for f in dataclasses.fields(SensorNoise))


def _value(key: str, raw: object, where: str) -> float:
    if isinstance(raw, bool):
        raise VehicleInputError(f"{where}{key}: {raw!r} is not a number")
    try:
        value = float(raw)
    except (TypeError, ValueError):
        raise VehicleInputError(f"{where}{key}: {raw!r} is not a number") from None
    if not math.isfinite(value):
        raise VehicleInputError(f"{where}{key}: {raw!r} is not a finite number")
    return value


def _known(key: str, where: str) -> str:
    if key not in VEHICLE_KEYS and key not in NOISE_KEYS:
        raise VehicleInputError(
            f"{where}unknown vehicle key {key!r} (keys: {', '.join(VEHICLE_KEYS + NOISE_KEYS)})"
        )
    return key


def parse_params(entries: Sequence[str]) -> dict[str, float]:
    """``["vehicle.wheelset.mass_kg=1300"]`` → ``{"vehicle.wheelset.mass_kg": 1300.0}``."""
    out: dict[str, float] = {}
    for entry in entries:
        if "=" not in entry:
            raise VehicleInputError(f"--param expects KEY=VALUE, got {entry!r}")
        key, raw = (s.strip() for s in entry.split("=", 1))
        if key in out:
            raise VehicleInputError(f"--param {key}: given twice")
        out[_known(key, "--param ")] = _value(key, raw, "--param ")
    return out


def load_file(path: str | os.PathLike) -> dict[str, float]:
    """The keys of a vehicle TOML file (module notes), flattened."""
    where = f"{os.fspath(path)}: "
    try:
        with open(path, "rb") as f:
            doc = tomllib.load(f)
    except OSError as exc:
        raise VehicleInputError(f"{where}cannot read: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise VehicleInputError(
            f"{where}not a text TOML file (not UTF-8 at byte {exc.start})"
        ) from None
    except tomllib.TOMLDecodeError as exc:
        raise VehicleInputError(f"{where}not TOML: {str(exc).splitlines()[0]}") from None
    out: dict[str, float] = {}

    def visit(table: Mapping[str, Any], prefix: str) -> None:
        for name, value in table.items():
            key = f"{prefix}{name}"
            if isinstance(value, Mapping):
                visit(value, key + ".")
            else:
                out[_known(key, where)] = _value(key, value, where)

    visit(doc, "")
    return out


def build(base: VehicleParams, values: Mapping[str, float]) -> VehicleParams:
    """``base`` with the given keys replaced (validated by the parameters' dataclasses)."""

    def replace(obj: Any, prefix: str) -> Any:
        changes = {}
        for f in dataclasses.fields(obj):
            key = f"{prefix}.{f.name}"
            current = getattr(obj, f.name)
            if dataclasses.is_dataclass(current):
                new = replace(current, key)
                if new is not current:
                    changes[f.name] = new
            elif key in values:
                changes[f.name] = type(current)(values[key])
        return dataclasses.replace(obj, **changes) if changes else obj

    try:
        return replace(base, PREFIX)
    except ValueError as exc:
        raise VehicleInputError(f"vehicle: {exc}") from None


def noise_of(from_log: SensorNoise | None, values: Mapping[str, float]) -> SensorNoise | None:
    """The sensors' noise to replay with: the log's (or the defaults) with the given
    ``noise.*`` keys replaced; None when the log states none and none is given."""
    given = {k.split(".", 1)[1]: v for k, v in values.items() if k in NOISE_KEYS}
    if not given:
        return from_log
    try:
        return dataclasses.replace(from_log if from_log is not None else SensorNoise(), **given)
    except ValueError as exc:
        raise VehicleInputError(f"noise: {exc}") from None


def resolve(
    from_log: VehicleParams | None, given: Mapping[str, float]
) -> tuple[VehicleParams, str, dict[str, float]]:
    """The vehicle to replay with: the log's (or the defaults) with the given keys replaced.

    Returns
    -------
    vehicle, source, defaulted
        ``source`` says where the numbers come from (``log``, ``given``, ``log, given``,
        ``defaults``, ``defaults, given``); ``defaulted`` holds the default values used for
        a log without a vehicle (empty when the log has one or every key was given).
    """
    base = from_log if from_log is not None else VehicleParams()
    vehicle = build(base, given)
    origin = "log" if from_log is not None else "defaults"
    source = f"{origin}, given" if given else origin
    defaulted = (
        {} if from_log is not None else {k: v for k, v in flatten(base).items() if k not in given}
    )
    return vehicle, source, defaulted
