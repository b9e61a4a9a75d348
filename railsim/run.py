"""A recorded run: settings in, MCAP log out, with every parameter as metadata."""

from __future__ import annotations

import dataclasses
import json
import os
import platform
from collections.abc import Callable
from importlib.metadata import PackageNotFoundError, version
from typing import Any

from railsim.controllers import Controller
from railsim.params import RunSettings
from railsim.simulate import RunResult, simulate
from railsim.topics import TORQUE, TRUE_STATES


def settings_dict(settings: RunSettings) -> dict[str, Any]:
    """Every setting and parameter, nested as in the dataclasses (each fault with its kind)."""
    from railsim import faults

    d = dataclasses.asdict(settings)
    d["faults"] = [faults.to_dict(f) for f in settings.faults]
    return d


def flatten(d: dict[str, Any], prefix: str = "") -> dict[str, str]:
    """``{"vehicle.wheelset.mass_kg": "1250.0", ...}``: the MCAP metadata form (strings)."""
    out: dict[str, str] = {}
    for key, value in d.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(flatten(value, name + "."))
        else:
            out[name] = repr(value) if isinstance(value, float) else str(value)
    return out


def settings_from_dict(d: dict[str, Any]) -> RunSettings:
    """Inverse of :func:`settings_dict` (for a configuration read back from a log)."""
    from railsim import faults, params

    def build(cls: type, values: dict[str, Any]) -> Any:
        kwargs = {}
        for f in dataclasses.fields(cls):
            if f.name not in values:
                continue
            v = values[f.name]
            if f.name == "faults" and cls is RunSettings:
                kwargs["faults"] = tuple(faults.from_dict(x) for x in v)
                continue
            sub = {
                "vehicle": params.VehicleParams,
                "wheelset": params.WheelsetParams,
                "suspension": params.SuspensionParams,
                "body": params.BodyParams,
                "track_settings": params.TrackSettings,
                "curve": params.CurveSettings,
                "noise": params.SensorNoise,
                "probe": params.ProbeSettings,
            }.get(f.name)
            kwargs[f.name] = build(sub, v) if sub is not None and isinstance(v, dict) else v
        return cls(**kwargs)

    return build(RunSettings, d)


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for pkg in ("railsim", "numpy", "scipy", "control", "mcap"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "unknown"
    return out


def record_run(
    settings: RunSettings,
    controller: Controller,
    out: str | os.PathLike,
    *,
    controller_name: str,
    controller_options: dict[str, str] | None = None,
    progress: Callable[[int, int], None] | None = None,
    keep: str = "all",
) -> RunResult:
    """Simulate and record to ``out``; a failed run leaves no file behind, an interrupted one
    (KeyboardInterrupt) its partial log ``out + ".partial"``, and either leaves what was at
    ``out`` as it was.

    ``keep`` is :func:`~railsim.simulate.simulate`'s: ``"summary"`` records with one block of
    samples in memory at a time (what ``railsim simulate`` does) and returns the run's
    statistics only; the log is the same either way.

    The log carries the metadata records ``run`` (every setting, flattened), ``controller``
    and ``versions``, and the attachment ``config.json`` (the full configuration, which
    :func:`settings_from_dict` turns back into :class:`RunSettings`).
    """
    from railsim.recording import SCHEMA_VERSION, Recorder

    config = {
        "schema_version": SCHEMA_VERSION,
        "settings": settings_dict(settings),
        "controller": {"name": controller_name, **(controller_options or {})},
        "versions": versions(),
    }
    metadata = {
        "run": flatten(config["settings"]),
        "controller": {k: str(v) for k, v in config["controller"].items()},
        "versions": config["versions"],
    }
    attachments = {"config.json": json.dumps(config, indent=2, sort_keys=True).encode()}
    with Recorder(out, metadata=metadata, attachments=attachments, keep_interrupted=True) as rec:
        return simulate(settings, controller, sink=rec, progress=progress, keep=keep)


def summary(result: RunResult) -> dict[str, float]:
    """A few numbers worth printing after a run (rms of the controlled outputs, peak torque),
    from its statistics (:attr:`~railsim.simulate.RunResult.stats`), kept or not."""
    out: dict[str, float] = {}
    for ws in result.settings.wheelsets:
        true_states = result.stats[TRUE_STATES.topic(ws)]
        torque = result.stats[TORQUE.topic(ws)][TORQUE.fields[0]]
        y, psi = TRUE_STATES.fields[1], TRUE_STATES.fields[3]
        out[f"{ws}_rms_lateral_displacement_mm"] = true_states[y].rms * 1e3
        out[f"{ws}_rms_yaw_angle_mrad"] = true_states[psi].rms * 1e3
        out[f"{ws}_peak_torque_kN_m"] = max(abs(torque.min), abs(torque.max)) / 1e3
    return out
