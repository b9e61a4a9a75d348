"""The replay engine: recorded samples through independent estimators and the LQR they imply.

For each requested estimator, the engine runs the very parts the self-tuning controller runs
inside the simulation (:class:`~estimators.selftuning.EstimatorBank`,
:class:`~estimators.selftuning.GainScheduler` and railsim's guard): one independent instance
per wheelset fed (ψ̇, u) and the measured states, a re-design every ``redesign_every`` samples,
and the torque the gain in force would command, ``−K z``, beside the recorded torque. Replaying
a self-tuning run through its own estimator therefore reproduces its recorded estimates.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import polars as pl

from estimators.base import ContactEstimate, WheelsetSample
from estimators.selftuning import (
    DEFAULT_REDESIGN_HZ,
    EstimatorBank,
    GainScheduler,
    axle_positions,
    redesign_every,
)
from estimators.wheelset import information_diagnostics_many
from railsim.control import GainGuard, LqrWeights
from railsim.params import NOMINAL_CONTACT, VehicleParams
from replay.reader import Streams

STATE_SIGNALS = ("lateral_velocity", "lateral_displacement", "yaw_rate", "yaw_angle")


@dataclass(frozen=True)
class ReplaySettings:
    """How a log is replayed.

    Attributes
    ----------
    estimators : registered names, one independent instance of each per wheelset.
    vehicle : known vehicle parameters (from the log's configuration when it has one).
    redesign_hz : LQR re-design rate.
    estimator_options : per estimator name, settings passed to its factory.
    weights : LQR weights (default: the paper's for the model).
    method : LQR design method.
    """

    estimators: tuple[str, ...] = ("lse", "lae", "lae-vff")
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    redesign_hz: float = DEFAULT_REDESIGN_HZ
    estimator_options: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    weights: LqrWeights | None = None
    method: str = "continuous"

    def __post_init__(self) -> None:
        if not self.estimators:
            raise ValueError("ReplaySettings.estimators: give at least one estimator")
        if len(set(self.estimators)) != len(self.estimators):
            raise ValueError(f"ReplaySettings.estimators has duplicates: {self.estimators!r}")


@dataclass
class ReplayResult:
    """The estimates table and the events of a replay."""

    table: pl.DataFrame
    events: list[dict[str, Any]]
    streams: Streams

    @property
    def warnings(self) -> list[str]:
        """Messages of the ``warning`` events (an estimator short of a channel it needs)."""
        return [e["message"] for e in self.events if e["kind"] == "warning"]


def measured_state(streams: Streams) -> np.ndarray:
    """(N, n_s) measured stabilisable state, NaN where a signal is missing."""
    groups = list(streams.wheelsets) + (["body"] if len(streams.wheelsets) == 2 else [])
    cols = []
    for g in groups:
        for s in STATE_SIGNALS:
            key = f"{g}.{s}"
            cols.append(streams.signals.get(key, np.full(len(streams.t_ns), np.nan)))
    return np.column_stack(cols)


def self_paced(
    bank, scheduler, guard, samples, est, gains, implied, diag, z_all
) -> list[tuple[int, str]]:
    """The per-sample path (estimators without ``update_block``): each sample through the
    bank, a re-design on every re-design sample. Fills the arrays in place and returns the
    refusals as (sample index, message)."""
    held = np.full((est.shape[0], 2), np.nan)
    queued = []
    for k, per_wheelset in enumerate(samples):
        K = guard.K
        gains[k] = K
        implied[k] = -(K @ z_all[k])
        estimates = bank.update(per_wheelset)
        for i, x in enumerate(estimates):
            est[i, k] = x
        outcome = scheduler.after_sample(estimates)
        if outcome is not None:
            held = np.array(bank.diagnostics())
            if not outcome[0] and outcome[1] != "estimate not valid":
                queued.append((k, f"gain refused: {outcome[1]}; last good gain kept"))
        diag[:, k] = held
    return queued


def replay_streams(
    streams: Streams,
    settings: ReplaySettings,
    progress: Callable[[int, int], None] | None = None,
) -> ReplayResult:
    """Run every requested estimator over the streams (see the module notes)."""
    model = 1 if len(streams.wheelsets) == 1 else 2
    fs = streams.sample_rate_hz
    N = len(streams.t_ns)
    z_all = measured_state(streams)
    t_s = streams.t_s
    ws_list = streams.wheelsets
    per_ws = {
        ws: {
            "yaw_rate": streams.signals[f"{ws}.yaw_rate"],
            "torque": streams.signals[f"{ws}.torque"],
            **{
                s: streams.signals.get(f"{ws}.{s}")
                for s in ("lateral_displacement", "lateral_velocity", "yaw_angle")
            },
        }
        for ws in ws_list
    }
    nan = np.full(N, np.nan)
    body = {s: streams.signals.get(f"body.{s}", nan) for s in STATE_SIGNALS}
    axles = dict(zip(ws_list, axle_positions(ws_list, settings.vehicle), strict=True))

    def per_sample_inputs() -> list[list[WheelsetSample]]:
        return [
            [
                WheelsetSample(
                    t_s=float(t_s[k]),
                    yaw_rate_rad_s=float(d["yaw_rate"][k]),
                    torque_N_m=float(d["torque"][k]),
                    lateral_displacement_m=float(
                        (
                            d["lateral_displacement"]
                            if d["lateral_displacement"] is not None
                            else nan
                        )[k]
                    ),
                    lateral_velocity_m_s=float(
                        (d["lateral_velocity"] if d["lateral_velocity"] is not None else nan)[k]
                    ),
                    yaw_angle_rad=float((d["yaw_angle"] if d["yaw_angle"] is not None else nan)[k]),
                    body_lateral_velocity_m_s=float(body["lateral_velocity"][k]),
                    body_lateral_displacement_m=float(body["lateral_displacement"][k]),
                    body_yaw_rate_rad_s=float(body["yaw_rate"][k]),
                    body_yaw_angle_rad=float(body["yaw_angle"][k]),
                    axle_position_m=axles[ws],
                )
                for ws, d in per_ws.items()
            ]
            for k in range(N)
        ]

    samples: list[list[WheelsetSample]] | None = None
    frames: list[pl.DataFrame] = []
    events: list[dict[str, Any]] = []
    every = redesign_every(fs, settings.redesign_hz)
    for e_i, name in enumerate(settings.estimators):
        bank = EstimatorBank(
            name, ws_list, settings.vehicle, fs, settings.estimator_options.get(name)
        )
        guard = GainGuard(
            model=model,
            vehicle=settings.vehicle,
            sample_period_s=1.0 / fs,
            weights=settings.weights or LqrWeights.paper(model),
            method=settings.method,
        )
        c = NOMINAL_CONTACT
        guard.propose(((c.f11_N, c.f22_N, c.conicity),) * len(ws_list))
        scheduler = GainScheduler(guard, every)
        n_u, n_s = guard.K.shape
        est = np.empty((len(ws_list), N, 5))
        gains = np.empty((N, n_u, n_s))
        implied = np.empty((N, n_u))
        # identifiability at the re-design rate, held between re-designs
        diag = np.full((len(ws_list), N, 2), np.nan)
        blockwise = all(hasattr(e, "update_block") for e in bank.estimators.values())
        if blockwise:
            # The estimators see only the recorded samples, never the gain: a block-capable
            # estimator takes the whole stream in one call (the same numbers as sample by
            # sample), with P at every re-design sample; the scheduler then visits the
            # re-design samples only.
            snap_diag = []
            for i, ws in enumerate(ws_list):
                out, snaps = bank.estimators[ws].update_block(
                    per_ws[ws]["yaw_rate"], per_ws[ws]["torque"], snapshot_every=every
                )
                est[i] = np.column_stack(out)
                snap_diag.append(information_diagnostics_many(snaps))
            b = 0
            for j, r in enumerate(range(every - 1, N, every)):
                K = guard.K
                gains[b : r + 1] = K
                implied[b : r + 1] = -(z_all[b : r + 1] @ K.T)
                estimates = tuple(
                    ContactEstimate(*(float(v) for v in est[i, r, :4]), bool(est[i, r, 4]))
                    for i in range(len(ws_list))
                )
                scheduler.samples = r
                outcome = scheduler.after_sample(estimates)
                for i in range(len(ws_list)):
                    diag[i, r] = (snap_diag[i][0][j], snap_diag[i][1][j])
                    if b > 0:
                        diag[i, b:r] = diag[i, b - 1]
                if not outcome[0] and outcome[1] != "estimate not valid":
                    events.append(
                        {
                            "t_ns": int(streams.t_ns[r]),
                            "kind": "guard",
                            "wheelset": None,
                            "estimator": name,
                            "message": f"{name}: gain refused: {outcome[1]}; last good gain kept",
                        }
                    )
                if progress is not None and (r + 1) // 30000 > b // 30000:
                    progress(e_i * N + r + 1, len(settings.estimators) * N)
                b = r + 1
            if b < N:
                K = guard.K
                gains[b:] = K
                implied[b:] = -(z_all[b:] @ K.T)
                if b > 0:
                    diag[:, b:] = diag[:, b - 1 : b]
                scheduler.samples = N
        else:
            if samples is None:
                samples = per_sample_inputs()
            refusals = self_paced(bank, scheduler, guard, samples, est, gains, implied, diag, z_all)
            for k, message in refusals:
                events.append(
                    {
                        "t_ns": int(streams.t_ns[k]),
                        "kind": "guard",
                        "wheelset": None,
                        "estimator": name,
                        "message": f"{name}: {message}",
                    }
                )
            if progress is not None:
                progress((e_i + 1) * N, len(settings.estimators) * N)
        for i, ws in enumerate(ws_list):
            cols: dict[str, Any] = {
                "t_s": t_s,
                "t_ns": streams.t_ns,
                "wheelset": [ws] * N,
                "estimator": [name] * N,
                "f11_hat_N": est[i, :, 0],
                "f22_hat_N": est[i, :, 1],
                "f_wheel_hat_N": est[i, :, 2],
                "conicity_hat": est[i, :, 3],
                "valid": est[i, :, 4].astype(bool),
            }
            if streams.has_truth:
                cols["f11_N"] = streams.signals[f"{ws}.f11"]
                cols["f22_N"] = streams.signals[f"{ws}.f22"]
                cols["conicity"] = streams.signals[f"{ws}.conicity"]
            cols["condition_number"] = diag[i, :, 0]
            cols["min_information"] = diag[i, :, 1]
            cols["gain_norm"] = np.linalg.norm(gains[:, i, :], axis=1)
            for c in range(n_s):
                cols[f"k_{c}"] = gains[:, i, c]
            cols["implied_torque_N_m"] = implied[:, i]
            cols["recorded_torque_N_m"] = per_ws[ws]["torque"]
            frames.append(pl.DataFrame(cols))
        for ws in ws_list:
            check = getattr(bank.estimators[ws], "missing_channels", None)
            missing = check() if callable(check) else ()
            if missing:
                events.append(
                    {
                        "t_ns": int(streams.t_ns[-1]),
                        "kind": "warning",
                        "wheelset": ws,
                        "estimator": name,
                        "message": f"{name} ({ws}) needs the channel(s) "
                        f"{', '.join(missing)}, not in the log (map them with --map "
                        f"{ws + '.' if len(ws_list) > 1 else ''}{missing[0]}=TOPIC); "
                        "its estimates stay invalid",
                    }
                )
        events.append(
            {
                "t_ns": int(streams.t_ns[-1]),
                "kind": "summary",
                "wheelset": None,
                "estimator": name,
                "message": f"{name}: {guard.accepted} gains accepted, {guard.refused} refused "
                f"({', '.join(f'{k} {v}' for k, v in guard.refusals.items()) or 'none'}), "
                f"{scheduler.not_ready} re-designs waited for a valid estimate",
            }
        )
    if progress is not None:
        progress(len(settings.estimators) * N, len(settings.estimators) * N)
    return ReplayResult(table=pl.concat(frames, how="vertical"), events=events, streams=streams)


def estimator_settings_from_log(config: Mapping[str, Any] | None) -> dict[str, Any]:
    """Settings of the recorded run that a faithful replay must reuse (vehicle, re-design rate)."""
    out: dict[str, Any] = {}
    if not config:
        return out
    from railsim.run import settings_from_dict

    try:
        out["vehicle"] = settings_from_dict(config["settings"]).vehicle
    except (KeyError, TypeError, ValueError):
        return out
    controller = config.get("controller", {})
    if controller.get("name") == "self-tuning" and "redesign_hz" in controller:
        out["redesign_hz"] = float(controller["redesign_hz"])
    return out
