"""Controllers for the closed-loop simulation, and the hook other packages plug into.

A controller sees, at every sample k, the measured stabilisable state ``z_k`` (noisy
[ẏ, y − y_t, ψ̇, ψ] of each wheelset, plus the body's for Model 2) and the torque that was
actually applied at the previous sample, and returns the torque to hold over the next sample.
A controller that defines ``applied(t_s, u)`` is then told the torque the actuator applied at
this sample (after a saturation, or the held torque of a non-finite command): the self-tuning
controller feeds that, not its command, to its estimators.

Missing readings
----------------
A non-finite entry of ``z_k`` (a dropout) would make ``u = −K z`` non-finite, the actuator
would hold the last torque, and the open-loop hunting mode would grow unchecked. The LQR
controllers here replace it by its one-step prediction from the design plant,
``ẑ_k = Φ z_(k−1) + Γ u_(k−1)`` (the sampled model the gain was designed for, with the
reading used at the previous sample and the applied torque), and count the replaced
channel-samples in ``predicted``. Estimators are never given the predictions.
``railsim`` itself ships two: ``oracle`` (LQR from the true parameters, re-designed whenever
they change) and ``nominal`` (LQR from fixed nominal parameters). The self-tuning controller
comes from the ``estimators`` package through the ``railsim.controllers`` entry-point group
(``self-tuning = "estimators.selftuning:SelfTuningLqr"`` in ``pyproject.toml``), loaded by
:func:`make_controller` and :func:`controller_names` only when asked for; no module of
``railsim`` imports ``estimators``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from railsim.control import GainGuard, GuardSettings, LqrWeights
from railsim.jit import kernel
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


# The optional hooks the simulator calls, declared: a controller that implements only
# :class:`Controller` runs everywhere, sample by sample in the Python loop.


@runtime_checkable
class FixedGainController(Protocol):
    """A law u = −K z with K constant until the next parameter change: the simulator may run
    the whole run in its compiled loop."""

    def fixed_gain(self) -> np.ndarray | None:
        """K (n_u, n_z), or None when the gain is not fixed (then the Python loop runs)."""


@runtime_checkable
class PredictingController(Protocol):
    """A controller that predicts a missing reading from its design plant, and counts them."""

    #: channel-samples predicted so far (the simulator adds the compiled loop's).
    predicted: int

    def predictor(self) -> tuple[np.ndarray, np.ndarray]:
        """(Φ, Γ) of the design plant: a missing z[i] is (Φ z_prev + Γ u_prev)[i]."""


@runtime_checkable
class BlockGainController(Protocol):
    """A controller whose gain changes only at its re-designs (the self-tuning LQR): the
    samples between two run in the compiled fixed-gain loop, then :meth:`observe_block`."""

    def block_gain(self) -> tuple[np.ndarray, int] | None:
        """(K, n): the gain in force and for how many samples; None: run sample by sample."""

    def observe_block(
        self, t_s: np.ndarray, z: np.ndarray, u_applied: np.ndarray
    ) -> tuple[np.ndarray, ...]:
        """The block's readings and applied torques; the channel values of every sample."""


@runtime_checkable
class AppliedTorqueObserver(Protocol):
    """A controller told the torque the actuator applied (after saturation), every sample."""

    def applied(self, t_s: float, u_applied: np.ndarray) -> None:
        """The torque applied at ``t_s`` (what the estimators must be fed)."""


@kernel
def fill_missing(z, z_prev, Phi, Gamma, u_prev):  # pragma: no cover
    """Replace each non-finite ``z[i]`` by ``(Φ z_prev + Γ u_prev)[i]``, in place; returns
    the number replaced. An empty Φ replaces nothing."""
    if Phi.shape[0] == 0:
        return 0
    n = 0
    for i in range(z.shape[0]):
        if not np.isfinite(z[i]):
            acc = 0.0
            for c in range(z_prev.shape[0]):
                acc += Phi[i, c] * z_prev[c]
            for c in range(u_prev.shape[0]):
                acc += Gamma[i, c] * u_prev[c]
            z[i] = acc
            n += 1
    return n


@kernel
def control_law(K, z, out):  # pragma: no cover
    """Eq. 13, ``out = −K z``, summed in index order: the compiled loop and the Python loop
    form the torque with this one function, so they give the same bits."""
    for r in range(K.shape[0]):
        acc = 0.0
        for i in range(K.shape[1]):
            acc -= K[r, i] * z[i]
        out[r] = acc
    return out


class GuardedLqr:
    """Shared part of the LQR controllers: a :class:`GainGuard` and ``u = −K z``.

    Parameters
    ----------
    weights : LQR weights (default the paper's for the run's model).
    method : ``"continuous"`` (the paper) or ``"sampled"``.
    guard : what a gain must pass before it reaches the actuator (plausible ranges, spectral
        radius margin); default :class:`~railsim.control.GuardSettings`.
    predict_missing : replace a non-finite reading by its one-step prediction (module notes);
        False passes it through (u becomes non-finite and the actuator holds the last torque).
    """

    channels: tuple[Channel, ...] = ()

    def __init__(
        self,
        weights: LqrWeights | None = None,
        method: str = "continuous",
        guard: GuardSettings | None = None,
        predict_missing: bool = True,
    ) -> None:
        if guard is not None and not isinstance(guard, GuardSettings):
            raise TypeError(f"guard must be GuardSettings, got {type(guard).__name__}")
        self.weights = weights
        self.method = method
        self.guard_settings = guard or GuardSettings()
        self.predict_missing = bool(predict_missing)
        self.guard: GainGuard | None = None
        self._events: list[Event] = []
        self.predicted = 0

    def start(self, settings: RunSettings) -> None:
        self.guard = GainGuard(
            model=settings.model,
            vehicle=settings.vehicle,
            sample_period_s=settings.sample_period_s,
            weights=self.weights or LqrWeights.paper(settings.model),
            method=self.method,
            settings=self.guard_settings,
        )
        self._events = []
        self.predicted = 0
        self._z_prev: np.ndarray | None = None

    def reading(self, z: np.ndarray, u_applied: np.ndarray) -> np.ndarray:
        """The reading the control law uses: ``z`` with its non-finite entries predicted."""
        z = np.array(z, dtype=float)
        if self._z_prev is None:
            self._z_prev = np.zeros_like(z)
        if self.predict_missing and not np.all(np.isfinite(z)):
            Phi, Gamma = self.predictor()
            self.predicted += fill_missing(
                z, self._z_prev, Phi, Gamma, np.asarray(u_applied, dtype=float)
            )
        self._z_prev = z
        return z

    def predictor(self) -> tuple[np.ndarray, np.ndarray]:
        """(Φ, Γ) of the design plant of the gain in force; empty when not predicting."""
        if not self.predict_missing:
            return np.zeros((0, 0)), np.zeros((0, 0))
        return self.guard.design.Phi, self.guard.design.Gamma

    def redesign(self, t_s: float, values: tuple[tuple[float, float, float], ...]) -> bool:
        """Propose a gain from (f11, f22, λ) per wheelset; log the outcome as an event."""
        if self.guard is None:
            raise RuntimeError("start() must be called before redesign()")
        outcome = self.guard.propose(values)
        if outcome.accepted:
            rho = self.guard.design.sampled_spectral_radius
            self._events.append(Event(t_s, "redesign", f"gain accepted, sampled |z|max={rho:.4f}"))
        else:
            self._events.append(
                Event(t_s, "guard", outcome.message(), extra={"refusal": str(outcome.reason)})
            )
        return outcome.accepted

    def on_parameters(self, t_s: float, contacts: tuple[ContactParams, ...]) -> None:
        return None

    def step(self, t_s: float, z: np.ndarray, u_applied: np.ndarray) -> np.ndarray:
        # Eq. 13: u = −K x
        K = self.guard.K
        return control_law(K, self.reading(z, u_applied), np.empty(K.shape[0]))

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
        ok = self.redesign(t_s, tuple((c.f11_N, c.f22_N, c.conicity) for c in contacts))
        if not ok and self.guard.design is None:
            raise ValueError(
                f"the true parameters at t = {t_s:g} s are refused by the guard: "
                f"{self.guard.last.reason}"
            )


class NominalLqr(GuardedLqr):
    """LQR designed once from fixed nominal parameters (default: mid-range)."""

    def __init__(
        self,
        nominal: ContactParams = NOMINAL_CONTACT,
        weights: LqrWeights | None = None,
        method: str = "continuous",
        guard: GuardSettings | None = None,
        predict_missing: bool = True,
    ) -> None:
        super().__init__(weights, method, guard, predict_missing)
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


def controller_names() -> tuple[str, ...]:
    _load_plugins()
    return tuple(sorted(_CONTROLLERS))


def make_controller(name: str, **options: object) -> Controller:
    """A controller by name; an unknown name raises ValueError listing the known ones.

    The plugins (entry points) are loaded only for a name that is not built in: a built-in
    name wins over a plugin's anyway, and loading the self-tuning plugin imports the
    estimators.
    """
    if name not in _CONTROLLERS:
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
