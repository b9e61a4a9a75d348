"""Controllers for the closed-loop simulation, and the hook other packages plug into.

A controller sees, at every sample k, the measured stabilisable state ``z_k`` (noisy
[ẏ, y − y_t, ψ̇, ψ] of each wheelset, plus the body's for Model 2) and the torque that was
actually applied at the previous sample, and returns the torque to hold over the next sample.
``railsim`` itself ships two: ``oracle`` (LQR from the true parameters, re-designed whenever
they change) and ``nominal`` (LQR from fixed nominal parameters). The self-tuning controller
comes from the ``estimators`` package through :func:`register_controller`; ``railsim`` never
imports it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from railsim.control import GainGuard, LqrWeights
from railsim.params import NOMINAL_CONTACT, ContactParams, RunSettings


@dataclass(frozen=True)
class Channel:
    """A topic a controller publishes at fs, and its fields (names with unit suffixes)."""

    topic: str
    fields: tuple[str, ...]


@dataclass
class Event:
    """Something a controller wants logged: a re-design, a guard refusal, a fault."""

    t_s: float
    kind: str
    message: str
    wheelset: str | None = None
    extra: dict[str, float | str] = field(default_factory=dict)


@runtime_checkable
class Controller(Protocol):
    """What the simulator calls. Implementations keep no history: the sink records."""

    #: topics the controller publishes every sample (values returned by :meth:`record`).
    channels: tuple[Channel, ...]

    def start(self, settings: RunSettings) -> None:
        """Called once before the first sample."""

    def on_parameters(self, t_s: float, contacts: tuple[ContactParams, ...]) -> None:
        """The true parameters changed (only an oracle may use this)."""

    def step(self, t_s: float, z: np.ndarray, u_applied: np.ndarray) -> np.ndarray:
        """Torque per wheelset (N m) from the measurement ``z`` and the previous torque."""

    def record(self) -> tuple[np.ndarray, ...]:
        """Values of :attr:`channels` at the last step, one array per channel."""

    def drain_events(self) -> list[Event]:
        """Events since the last call."""


class GuardedLqr:
    """Shared part of the LQR controllers: a :class:`GainGuard` and ``u = −K z``."""

    channels: tuple[Channel, ...] = ()

    def __init__(self, weights: LqrWeights | None = None, method: str = "continuous") -> None:
        self.weights = weights
        self.method = method
        self.guard: GainGuard | None = None
        self._events: list[Event] = []

    def start(self, settings: RunSettings) -> None:
        self.guard = GainGuard(
            model=settings.model,
            vehicle=settings.vehicle,
            sample_period_s=settings.sample_period_s,
            weights=self.weights or LqrWeights.paper(settings.model),
            method=self.method,
        )
        self._events = []

    def redesign(self, t_s: float, values: tuple[tuple[float, float, float], ...]) -> bool:
        """Propose a gain from (f11, f22, λ) per wheelset; log the outcome as an event."""
        if self.guard is None:
            raise RuntimeError("start() must be called before redesign()")
        ok, reason = self.guard.propose(values)
        if ok:
            rho = self.guard.design.sampled_spectral_radius
            self._events.append(Event(t_s, "redesign", f"gain accepted, sampled |z|max={rho:.4f}"))
        else:
            self._events.append(Event(t_s, "guard", f"gain refused: {reason}; last good gain kept"))
        return ok

    def on_parameters(self, t_s: float, contacts: tuple[ContactParams, ...]) -> None:
        return None

    def step(self, t_s: float, z: np.ndarray, u_applied: np.ndarray) -> np.ndarray:
        # Eq. 13: u = −K x
        return -(self.guard.K @ z)

    def fixed_gain(self) -> np.ndarray:
        """u = −K z with this K until the next parameter change (lets the loop run compiled)."""
        return self.guard.K

    def record(self) -> tuple[np.ndarray, ...]:
        return ()

    def drain_events(self) -> list[Event]:
        events, self._events = self._events, []
        return events


class OracleLqr(GuardedLqr):
    """LQR designed from the true parameters, re-designed at every change of them."""

    def on_parameters(self, t_s: float, contacts: tuple[ContactParams, ...]) -> None:
        self.redesign(t_s, tuple((c.f11_N, c.f22_N, c.conicity) for c in contacts))


class NominalLqr(GuardedLqr):
    """LQR designed once from fixed nominal parameters (default: mid-range)."""

    def __init__(
        self,
        nominal: ContactParams = NOMINAL_CONTACT,
        weights: LqrWeights | None = None,
        method: str = "continuous",
    ) -> None:
        super().__init__(weights, method)
        self.nominal = nominal

    def start(self, settings: RunSettings) -> None:
        super().start(settings)
        n = len(settings.wheelsets)
        if not self.redesign(
            0.0, ((self.nominal.f11_N, self.nominal.f22_N, self.nominal.conicity),) * n
        ):
            raise ValueError(f"the nominal parameters {self.nominal} give no stable LQR design")


ControllerFactory = Callable[..., Controller]
_CONTROLLERS: dict[str, ControllerFactory] = {"oracle": OracleLqr, "nominal": NominalLqr}


def register_controller(name: str, factory: ControllerFactory) -> None:
    """Make a controller available by name (the estimators package registers ``self-tuning``)."""
    _CONTROLLERS[name] = factory


def controller_names() -> tuple[str, ...]:
    _load_plugins()
    return tuple(sorted(_CONTROLLERS))


def make_controller(name: str, **options: object) -> Controller:
    """A controller by name; an unknown name raises ValueError listing the known ones."""
    _load_plugins()
    try:
        factory = _CONTROLLERS[name]
    except KeyError:
        raise ValueError(
            f"unknown controller {name!r}; available: {', '.join(sorted(_CONTROLLERS))}"
        ) from None
    return factory(**options)


def _load_plugins() -> None:
    """Controllers registered through the ``railsim.controllers`` entry-point group."""
    from importlib.metadata import entry_points

    for ep in entry_points(group="railsim.controllers"):
        if ep.name not in _CONTROLLERS:
            _CONTROLLERS[ep.name] = ep.load()
