"""The self-tuning LQR: one estimator per wheelset, an LQR re-designed from their estimates.

The two parts are the engine the replay uses too, so a replay of a self-tuning run through its
own estimator reproduces the recorded estimates sample for sample:

- :class:`EstimatorBank` — one independent estimator instance per wheelset, fed (ψ̇, u) and the
  measured states at every sample;
- :class:`GainScheduler` — every ``redesign_every`` samples, proposes the gain the latest
  estimates imply to railsim's :class:`~railsim.control.GainGuard`, which refuses a
  non-physical estimate or an unstable sampled design and keeps the last good gain.

The controller plugs into railsim through the ``railsim.controllers`` entry point
(``railsim simulate --controller self-tuning --estimator lae-vff``); railsim never imports it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from estimators import registry
from estimators.base import ContactEstimate, Estimator, WheelsetSample
from railsim.control import GainGuard, LqrWeights
from railsim.controllers import Channel, Event, GuardedLqr
from railsim.models import BODY_OFFSET, WHEELSET_OFFSET
from railsim.params import NOMINAL_CONTACT, ContactParams, RunSettings, VehicleParams

#: Re-design rate when none is given. The paper's K(t) follows the estimates continuously but
#: its rate is not stated; the estimates move by well under 1 % in 0.1 s (the fastest memory,
#: μ1 = 0.8, is about 4.5 s), so 10 Hz is used, and ``redesign_hz = fs`` gives per-sample.
DEFAULT_REDESIGN_HZ = 10.0
ESTIMATE_FIELDS = ("f11_hat_N", "f22_hat_N", "f_wheel_hat_N", "conicity_hat", "valid")


def wheelset_sample(
    t_s: float, z: np.ndarray, offset: int, torque: float, axle_position_m: float = math.nan
) -> WheelsetSample:
    """The sample of one wheelset from the measured stabilisable state ``z``.

    ``z`` of Model 2 also holds the body's states (from ``BODY_OFFSET``): they go into the
    sample's ``body_*`` fields, with the axle position ``x_a`` (+l_B front, −l_B rear).
    """
    has_body = z.shape[0] >= BODY_OFFSET + 4
    body = z[BODY_OFFSET : BODY_OFFSET + 4] if has_body else np.full(4, math.nan)
    return WheelsetSample(
        t_s=t_s,
        yaw_rate_rad_s=float(z[offset + 2]),
        torque_N_m=float(torque),
        lateral_displacement_m=float(z[offset + 1]),
        lateral_velocity_m_s=float(z[offset]),
        yaw_angle_rad=float(z[offset + 3]),
        body_lateral_velocity_m_s=float(body[0]),
        body_lateral_displacement_m=float(body[1]),
        body_yaw_rate_rad_s=float(body[2]),
        body_yaw_angle_rad=float(body[3]),
        axle_position_m=float(axle_position_m) if has_body else math.nan,
    )


def axle_positions(wheelsets: Sequence[str], vehicle: VehicleParams) -> tuple[float, ...]:
    """x_a of each wheelset: NaN for Model 1's single wheelset, ±l_B for Model 2's two."""
    if len(wheelsets) == 1:
        return (math.nan,)
    l_b = vehicle.body.semi_wheelbase_m
    return tuple(l_b if ws == "front" else -l_b for ws in wheelsets)


class EstimatorBank:
    """One independent estimator per wheelset, all of the same registered variant."""

    def __init__(
        self,
        name: str,
        wheelsets: Sequence[str],
        vehicle: VehicleParams,
        sample_rate_hz: float,
        options: Mapping[str, Any] | None = None,
    ) -> None:
        self.name = name
        self.wheelsets = tuple(wheelsets)
        self.estimators: dict[str, Estimator] = {
            ws: registry.create(
                name, vehicle=vehicle, sample_rate_hz=sample_rate_hz, **dict(options or {})
            )
            for ws in self.wheelsets
        }

    def update(self, samples: Sequence[WheelsetSample]) -> tuple[ContactEstimate, ...]:
        """Feed one sample to each wheelset's estimator, in wheelset order."""
        return tuple(
            self.estimators[ws].update(s) for ws, s in zip(self.wheelsets, samples, strict=True)
        )

    @property
    def estimates(self) -> tuple[ContactEstimate, ...]:
        return tuple(self.estimators[ws].estimate for ws in self.wheelsets)

    def diagnostics(self) -> tuple[tuple[float, float], ...]:
        """``(condition_number, min_information)`` of each wheelset's estimator, from its
        optional ``diagnostics()`` method (NaN, NaN for a variant without one)."""
        out = []
        for ws in self.wheelsets:
            method = getattr(self.estimators[ws], "diagnostics", None)
            d = method() if callable(method) else {}
            out.append(
                (
                    float(d.get("condition_number", math.nan)),
                    float(d.get("min_information", math.nan)),
                )
            )
        return tuple(out)


class GainScheduler:
    """Re-design every ``redesign_every`` samples from the latest valid estimates."""

    def __init__(self, guard: GainGuard, redesign_every: int) -> None:
        if redesign_every < 1:
            raise ValueError(f"redesign_every must be ≥ 1 sample, got {redesign_every!r}")
        self.guard = guard
        self.redesign_every = redesign_every
        self.samples = 0
        self.not_ready = 0

    def after_sample(self, estimates: Sequence[ContactEstimate]) -> tuple[bool, str] | None:
        """Count one sample; on a re-design sample, propose a gain.

        Returns
        -------
        None when this is not a re-design sample, else ``(accepted, reason)``.
        """
        self.samples += 1
        if self.samples % self.redesign_every:
            return None
        if not all(e.valid for e in estimates):
            self.not_ready += 1
            return False, "estimate not valid"
        return self.guard.propose(
            tuple((e.f11_hat_N, e.f22_hat_N, e.conicity_hat) for e in estimates)
        )


def redesign_every(sample_rate_hz: float, redesign_hz: float) -> int:
    """Samples between re-designs, ``round(fs / redesign_hz)``, at least 1."""
    if not (np.isfinite(redesign_hz) and redesign_hz > 0):
        raise ValueError(f"redesign_hz must be positive, got {redesign_hz!r}")
    return max(1, round(sample_rate_hz / redesign_hz))


class SelfTuningLqr(GuardedLqr):
    """LQR whose gain follows one estimator per wheelset (the paper's S-T LQR).

    Parameters
    ----------
    estimator : registered estimator name (``lse``, ``lae``, ``lae-vff``, a user variant).
    redesign_hz : re-design rate (default :data:`DEFAULT_REDESIGN_HZ`).
    estimator_options : settings passed to the estimator factory.
    initial : contact parameters of the first design, before any estimate (default nominal).
    weights, method : as for :class:`~railsim.control.GainGuard`.

    Notes
    -----
    At sample k the torque u_k = −K z_k uses the gain in force; then each estimator takes
    (ψ̇_k, u_k) and, on a re-design sample, the guard tries the gain the new estimates imply
    for the samples from k + 1 on. Estimates are recorded on ``/<wheelset>/estimate`` and the
    gain on ``/controller/gain``; re-designs and refusals are events.
    """

    def __init__(
        self,
        estimator: str | None = "lae-vff",
        redesign_hz: float | str = DEFAULT_REDESIGN_HZ,
        estimator_options: Mapping[str, Any] | None = None,
        initial: ContactParams = NOMINAL_CONTACT,
        weights: LqrWeights | None = None,
        method: str = "continuous",
    ) -> None:
        super().__init__(weights, method)
        self.estimator_name = estimator or "lae-vff"
        registry.resolve(self.estimator_name)
        self.redesign_hz = float(redesign_hz)
        redesign_every(300.0, self.redesign_hz)  # validate early
        self.estimator_options = dict(estimator_options or {})
        self.initial = initial
        self.channels: tuple[Channel, ...] = ()

    def start(self, settings: RunSettings) -> None:
        super().start(settings)
        wheelsets = settings.wheelsets
        self.offsets = [WHEELSET_OFFSET[ws] for ws in wheelsets]
        self.axles = axle_positions(wheelsets, settings.vehicle)
        self.bank = EstimatorBank(
            self.estimator_name,
            wheelsets,
            settings.vehicle,
            settings.sample_rate_hz,
            self.estimator_options,
        )
        self.scheduler = GainScheduler(
            self.guard, redesign_every(settings.sample_rate_hz, self.redesign_hz)
        )
        c = self.initial
        if not self.redesign(0.0, ((c.f11_N, c.f22_N, c.conicity),) * len(wheelsets)):
            raise ValueError(f"the initial parameters {c} give no stable LQR design")
        n_u, n_s = self.guard.K.shape
        self.channels = tuple(Channel(f"/{ws}/estimate", ESTIMATE_FIELDS) for ws in wheelsets) + (
            Channel(
                "/controller/gain", tuple(f"k_{r}_{c}" for r in range(n_u) for c in range(n_s))
            ),
        )
        self._record: tuple[np.ndarray, ...] = ()
        #: (t_s, ((condition_number, min_information) per wheelset)) at each re-design sample
        self.identifiability: list[tuple[float, tuple[tuple[float, float], ...]]] = []

    def step(self, t_s: float, z: np.ndarray, u_applied: np.ndarray) -> np.ndarray:
        K = self.guard.K
        # Eq. 13 with the gain in force
        u = -(K @ z)
        estimates = self.bank.update(
            [wheelset_sample(t_s, z, o, u[i], self.axles[i]) for i, o in enumerate(self.offsets)]
        )
        outcome = self.scheduler.after_sample(estimates)
        if outcome is not None:
            # identifiability at the re-design rate (an eigen-decomposition per wheelset)
            self.identifiability.append((t_s, self.bank.diagnostics()))
            ok, reason = outcome
            if ok:
                rho = self.guard.design.sampled_spectral_radius
                self._events.append(
                    Event(t_s, "redesign", f"gain accepted, sampled |z|max={rho:.4f}")
                )
            elif reason != "estimate not valid" or self.scheduler.not_ready == 1:
                self._events.append(
                    Event(t_s, "guard", f"gain refused: {reason}; last good gain kept")
                )
        self._record = tuple(np.array(e, dtype=float) for e in estimates) + (K.ravel(),)
        return u

    def record(self) -> tuple[np.ndarray, ...]:
        return self._record

    def fixed_gain(self) -> None:
        """Never fixed: the gain follows the estimates."""
        return None
