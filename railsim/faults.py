"""Sensor and actuator faults the simulator injects, as frozen dataclasses.

A sensor fault acts on one measured channel ``<part>.<signal>``: ``part`` is ``front``,
``rear`` (Model 2) or ``body`` (Model 2), ``signal`` one of :data:`SIGNALS`, in SI units
(``front.yaw_rate`` in rad/s). The torque saturation acts on ``torque`` (every wheelset) or
``<wheelset>.torque``. Every fault is active on the samples ``k`` with
``start_s <= k / fs < end_s`` (``end_s = None``: to the end of the run).

==============  ==========================================================================
fault           what the controller sees at an active sample
==============  ==========================================================================
``dropout``     NaN (the sample is lost; the log holds NaN at that time, no sample is
                missing from it)
``spike``       the reading plus ``±size`` on a random ``rate_hz · T`` of the samples
``stuck``       the value delivered at the first active sample, repeated
``bias``        the reading plus ``value``
``saturation``  (actuator) the applied torque is the command clipped to ``±limit_N_m``;
                the command is recorded too (``/<wheelset>/torque_command``)
==============  ==========================================================================

The sensor faults act on the noisy reading ``z = x + n``; ``stuck`` repeats what was delivered
(so a stuck channel also keeps a bias or a spike it had at its first sample), the others add
up. The spike times and signs come from a random stream of their own, child ``(1, i)`` of the
run's seed for the ``i``-th fault (:func:`fault_rng`), so adding a fault changes neither the
track nor the sensor noise of a run.

A spec string (``railsim simulate --fault SPEC``) is ``KIND:CHANNEL:KEY=VALUE,...`` with the
keys of :data:`SPEC_KEYS`, e.g. ``dropout:front.yaw_rate:start=10,end=12``,
``spike:front.yaw_rate:rate=5,size=0.5``, ``saturation:torque:limit=3000``. ``start``
defaults to 0 s; a spike, a bias or a saturation without ``end`` acts to the end of the run,
but a ``dropout`` or a ``stuck`` spec must give ``end`` (:data:`BOUNDED_KINDS`): unbounded,
it would take the channel away for the rest of the run.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any, ClassVar

import numpy as np

#: Measured signals of a wheelset or the body, in the order of the measured state z.
SIGNALS = ("lateral_velocity", "lateral_displacement", "yaw_rate", "yaw_angle")
#: Parts whose signals are measured.
PARTS = ("front", "rear", "body")
#: Spec key → dataclass field, per kind.
SPEC_KEYS: dict[str, dict[str, str]] = {
    "dropout": {"start": "start_s", "end": "end_s"},
    "spike": {"rate": "rate_hz", "size": "size", "start": "start_s", "end": "end_s"},
    "stuck": {"start": "start_s", "end": "end_s"},
    "bias": {"value": "value", "start": "start_s", "end": "end_s"},
    "saturation": {"limit": "limit_N_m", "start": "start_s", "end": "end_s"},
}
#: Kinds whose spec must give ``end``: unbounded, they take the channel away.
BOUNDED_KINDS = ("dropout", "stuck")
#: The stream of :class:`numpy.random.SeedSequence` the faults draw from (the run's own
#: generator is the root sequence of the seed).
FAULT_STREAM = 1


def _finite(
    obj: object, name: str, *, positive: bool = False, minimum: float | None = None
) -> None:
    value = getattr(obj, name)
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    if ok and positive:
        ok = value > 0
    if ok and minimum is not None:
        ok = value >= minimum
    if not ok:
        need = "a positive finite number" if positive else "a finite number"
        if minimum is not None:
            need = f"a finite number >= {minimum:g}"
        raise ValueError(f"{type(obj).__name__}.{name} must be {need}, got {value!r}")


def _check_window(obj: _Window) -> None:
    _finite(obj, "start_s", minimum=0.0)
    if obj.end_s is not None:
        _finite(obj, "end_s")
        if obj.end_s <= obj.start_s:
            raise ValueError(
                f"{type(obj).__name__}.end_s ({obj.end_s!r}) must be after start_s "
                f"({obj.start_s!r})"
            )


def _check_sensor_channel(obj: _Window) -> None:
    part, _, signal = obj.channel.partition(".")
    if part not in PARTS or signal not in SIGNALS:
        raise ValueError(
            f"{type(obj).__name__}.channel must be PART.SIGNAL with PART in {', '.join(PARTS)} "
            f"and SIGNAL in {', '.join(SIGNALS)}, got {obj.channel!r}"
        )


class _Window:
    """The active window shared by every fault (``start_s``, ``end_s``)."""

    kind: ClassVar[str]
    channel: str
    start_s: float
    end_s: float | None

    def samples(self, sample_rate_hz: float, n_samples: int) -> tuple[int, int]:
        """``(k0, k1)``: the fault is active on the samples ``k0 <= k < k1``."""
        k0 = min(n_samples, math.ceil(self.start_s * sample_rate_hz - 1e-9))
        if self.end_s is None:
            return k0, n_samples
        return k0, max(k0, min(n_samples, math.ceil(self.end_s * sample_rate_hz - 1e-9)))

    @property
    def part(self) -> str | None:
        """The wheelset or ``"body"`` the fault acts on; None for ``torque`` (every wheelset)."""
        part, sep, _ = self.channel.partition(".")
        return part if sep else None


@dataclass(frozen=True)
class Dropout(_Window):
    """The channel delivers NaN from ``start_s`` to ``end_s``.

    Attributes
    ----------
    channel : ``<part>.<signal>``, e.g. ``front.yaw_rate``.
    start_s, end_s : active window, s (``end_s = None``: to the end of the run).
    """

    channel: str
    start_s: float = 0.0
    end_s: float | None = None
    kind: ClassVar[str] = "dropout"

    def __post_init__(self) -> None:
        _check_sensor_channel(self)
        _check_window(self)


@dataclass(frozen=True)
class Spikes(_Window):
    """Outliers of ``±size`` on a random fraction ``rate_hz / fs`` of the samples.

    Attributes
    ----------
    channel : ``<part>.<signal>``.
    rate_hz : mean number of spikes per second (each sample is a spike with probability
        ``rate_hz / fs``; at most one per sample).
    size : spike amplitude in the channel's unit (rad/s, m, m/s or rad); the sign is random.
    start_s, end_s : active window, s.
    """

    channel: str
    rate_hz: float
    size: float
    start_s: float = 0.0
    end_s: float | None = None
    kind: ClassVar[str] = "spike"

    def __post_init__(self) -> None:
        _check_sensor_channel(self)
        _finite(self, "rate_hz", positive=True)
        _finite(self, "size", positive=True)
        _check_window(self)


@dataclass(frozen=True)
class Stuck(_Window):
    """The channel repeats the value it delivered at ``start_s`` until ``end_s``.

    Attributes
    ----------
    channel : ``<part>.<signal>``.
    start_s, end_s : active window, s.
    """

    channel: str
    start_s: float = 0.0
    end_s: float | None = None
    kind: ClassVar[str] = "stuck"

    def __post_init__(self) -> None:
        _check_sensor_channel(self)
        _check_window(self)


@dataclass(frozen=True)
class Bias(_Window):
    """A constant ``value`` added to the channel from ``start_s`` (until ``end_s``).

    Attributes
    ----------
    channel : ``<part>.<signal>``.
    value : the offset, in the channel's unit.
    start_s, end_s : active window, s.
    """

    channel: str
    value: float
    start_s: float = 0.0
    end_s: float | None = None
    kind: ClassVar[str] = "bias"

    def __post_init__(self) -> None:
        _check_sensor_channel(self)
        _finite(self, "value")
        _check_window(self)


@dataclass(frozen=True)
class TorqueSaturation(_Window):
    """The applied torque is the command clipped to ``±limit_N_m``.

    Attributes
    ----------
    channel : ``torque`` (every wheelset) or ``<wheelset>.torque``.
    limit_N_m : the largest torque the actuator delivers, N m.
    start_s, end_s : active window, s.
    """

    channel: str
    limit_N_m: float
    start_s: float = 0.0
    end_s: float | None = None
    kind: ClassVar[str] = "saturation"

    def __post_init__(self) -> None:
        if self.channel not in ("torque", "front.torque", "rear.torque"):
            raise ValueError(
                "TorqueSaturation.channel must be 'torque', 'front.torque' or 'rear.torque', "
                f"got {self.channel!r}"
            )
        _finite(self, "limit_N_m", positive=True)
        _check_window(self)


Fault = Dropout | Spikes | Stuck | Bias | TorqueSaturation
KINDS: dict[str, type] = {cls.kind: cls for cls in (Dropout, Spikes, Stuck, Bias, TorqueSaturation)}


def check_faults(faults: object, model: int, duration_s: float) -> None:
    """Raise ValueError naming the first fault that does not fit a run of ``model``.

    A fault must be one of the fault classes, name a part the model has (``rear`` and
    ``body`` need Model 2) and start before the run ends.
    """
    if not isinstance(faults, tuple):
        raise ValueError(f"RunSettings.faults must be a tuple of faults, got {faults!r}")
    for fault in faults:
        if not isinstance(fault, tuple(KINDS.values())):
            raise ValueError(f"RunSettings.faults: {fault!r} is not a fault")
        if fault.part in ("rear", "body") and model != 2:
            raise ValueError(
                f"fault {to_spec(fault)!r}: Model {model} has no {fault.part} "
                "(rear and body need model=2)"
            )
        if fault.start_s >= duration_s:
            raise ValueError(
                f"fault {to_spec(fault)!r} starts at {fault.start_s:g} s, after the run ends "
                f"({duration_s:g} s)"
            )


def to_spec(fault: Fault) -> str:
    """The spec string of a fault (the inverse of :func:`parse_spec`)."""
    parts = []
    for key, name in SPEC_KEYS[fault.kind].items():
        value = getattr(fault, name)
        if value is not None and not (name == "start_s" and value == 0.0):
            text = f"{value:g}"
            parts.append(f"{key}={text if float(text) == value else repr(float(value))}")
    return f"{fault.kind}:{fault.channel}:{','.join(parts)}"


def parse_spec(text: str) -> Fault:
    """A fault from ``KIND:CHANNEL:KEY=VALUE,...``.

    Raises
    ------
    ValueError : one line naming what is wrong (kind, channel, key or value).
    """
    pieces = text.split(":")
    if len(pieces) not in (2, 3) or not pieces[0] or not pieces[1]:
        raise ValueError(f"fault spec must look like KIND:CHANNEL:KEY=VALUE,..., got {text!r}")
    kind, channel = pieces[0].strip(), pieces[1].strip()
    if kind not in SPEC_KEYS:
        raise ValueError(
            f"fault spec {text!r}: unknown kind {kind!r}; kinds: {', '.join(SPEC_KEYS)}"
        )
    keys = SPEC_KEYS[kind]
    values: dict[str, float] = {}
    for item in pieces[2].split(",") if len(pieces) == 3 and pieces[2].strip() else []:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep:
            raise ValueError(f"fault spec {text!r}: {item!r} is not KEY=VALUE")
        if key not in keys:
            raise ValueError(
                f"fault spec {text!r}: unknown key {key!r} for {kind}; keys: {', '.join(keys)}"
            )
        if keys[key] in values:
            raise ValueError(f"fault spec {text!r}: key {key!r} given twice")
        try:
            values[keys[key]] = float(raw)
        except ValueError:
            raise ValueError(
                f"fault spec {text!r}: {key}={raw.strip()!r} is not a number"
            ) from None
    required = [
        key for key, name in keys.items() if name not in values and name not in ("start_s", "end_s")
    ]
    if required:
        raise ValueError(
            f"fault spec {text!r}: {kind} needs {', '.join(k + '=' for k in required)}"
        )
    try:
        fault = KINDS[kind](channel=channel, **values)
    except ValueError as exc:
        raise ValueError(f"fault spec {text!r}: {exc}") from None
    if kind in BOUNDED_KINDS and "end_s" not in values:
        raise ValueError(
            f"fault spec {text!r}: a {kind} needs end= (seconds; start= defaults to 0): an "
            f"unbounded {kind} would take {channel} away for the rest of the run"
        )
    return fault


def to_dict(fault: Fault) -> dict[str, Any]:
    """``{"kind": ..., field: value, ...}``: the form kept in a log's ``config.json``."""
    return {"kind": fault.kind, **{f.name: getattr(fault, f.name) for f in fields(fault)}}


def from_dict(d: Mapping[str, Any]) -> Fault:
    """Inverse of :func:`to_dict`; ValueError naming an unknown kind or field."""
    values = dict(d)
    kind = values.pop("kind", None)
    if kind not in KINDS:
        raise ValueError(f"unknown fault kind {kind!r}; kinds: {', '.join(KINDS)}")
    cls = KINDS[kind]
    unknown = set(values) - {f.name for f in fields(cls)}
    if unknown:
        raise ValueError(f"{cls.__name__} has no field(s) {sorted(unknown)}")
    return cls(**values)


def fault_rng(seed: int, index: int) -> np.random.Generator:
    """The random stream of the ``index``-th fault of a run with ``seed``."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(FAULT_STREAM, index)))


@dataclass(frozen=True)
class FaultPlan:
    """The faults of one run on the sample grid, in the arrays both simulator loops read.

    Attributes
    ----------
    holds : (n_h, 3) int64 rows ``[i, a, b]``: ``z_k[i] = z_(k−1)[i]`` for ``a <= k < b``.
    saturation : (n_sat, 3) int64 rows ``[r, k0, k1]``: torque ``r`` clipped on ``k0 <= k < k1``.
    limits : (n_sat,) the clip level of each saturation row, N m.
    saturation_fault : (n_sat,) index in the run's faults of each saturation row.
    changed : (n_faults,) samples each sensor fault changes (dropped, spiked, held or biased);
        0 for a saturation, whose clipped samples the loop counts.
    windows : (n_faults, 2) ``(k0, k1)`` of each fault.
    """

    holds: np.ndarray
    saturation: np.ndarray
    limits: np.ndarray
    saturation_fault: np.ndarray
    changed: np.ndarray
    windows: np.ndarray


def plan(
    faults: Sequence[Fault],
    noise: np.ndarray,
    *,
    sample_rate_hz: float,
    seed: int,
    z_index: Mapping[str, int],
    u_index: Mapping[str, int],
) -> FaultPlan:
    """Fold the additive faults into ``noise`` (in place) and lay out the others.

    Parameters
    ----------
    faults : the run's faults.
    noise : (N, n_s) sensor noise of the run; dropout (NaN), spikes and biases are added to it,
        so ``z_k = x_k[stab] + noise_k`` is the faulty reading (``x + NaN`` is NaN).
    sample_rate_hz : fs.
    seed : the run's seed (for :func:`fault_rng`).
    z_index : channel name (``front.yaw_rate``) → index in z.
    u_index : wheelset → index in u.

    Returns
    -------
    :class:`FaultPlan`.
    """
    n = noise.shape[0]
    holds, saturation, limits, sat_fault = [], [], [], []
    changed = np.zeros(len(faults), dtype=np.int64)
    windows = np.zeros((len(faults), 2), dtype=np.int64)
    for j, fault in enumerate(faults):
        k0, k1 = fault.samples(sample_rate_hz, n)
        windows[j] = k0, k1
        if isinstance(fault, TorqueSaturation):
            wheelsets = list(u_index) if fault.part is None else [fault.part]
            for ws in wheelsets:
                saturation.append((u_index[ws], k0, k1))
                limits.append(fault.limit_N_m)
                sat_fault.append(j)
            continue
        i = z_index[fault.channel]
        if isinstance(fault, Dropout):
            noise[k0:k1, i] = np.nan
            changed[j] = k1 - k0
        elif isinstance(fault, Bias):
            noise[k0:k1, i] += fault.value
            changed[j] = k1 - k0
        elif isinstance(fault, Spikes):
            rng = fault_rng(seed, j)
            hit = rng.random(k1 - k0) < fault.rate_hz / sample_rate_hz
            sign = np.where(rng.random(k1 - k0) < 0.5, -1.0, 1.0)
            noise[k0:k1, i] += np.where(hit, sign * fault.size, 0.0)
            changed[j] = int(hit.sum())
        else:  # Stuck: the value of sample k0 is repeated on k0 + 1 .. k1 − 1
            holds.append((i, k0 + 1, k1))
            changed[j] = max(0, k1 - k0 - 1)
    return FaultPlan(
        holds=np.array(holds, dtype=np.int64).reshape(-1, 3),
        saturation=np.array(saturation, dtype=np.int64).reshape(-1, 3),
        limits=np.array(limits, dtype=float),
        saturation_fault=np.array(sat_fault, dtype=np.int64),
        changed=changed,
        windows=windows,
    )
