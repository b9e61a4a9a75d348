"""Fused estimator: the structured LIF regression and the EKF of one wheelset, combined.

The two estimators read the same samples but fit them differently — an equation-error
regression with variable forgetting (:mod:`estimators.structured`) and an output-error
state-space filter with random-walk parameters (:mod:`estimators.ekf`) — and they fail in
different places of the operating envelope (``docs/results/envelope``): the regression at
low excitation and high sensor noise, the filter at high noise and after the steps of the
tight curve (and, with its former white track velocity, on λ at high speed and low rates).
Each
reports a standard error, so each parameter j ∈ (f11, f22, λ) is their inverse-variance
combination, sample by sample::

    σ_ij = c_ij se_ij                       (member i's interval, calibrated)
    θ̂_j  = Σ_i θ̂_ij / σ_ij²  /  Σ_i 1 / σ_ij²
    σ_j² = 1 / Σ_i 1 / σ_ij²  ×  max(1, χ²_j),   χ²_j = Σ_i (θ̂_ij − θ̂_j)² / σ_ij²

over the members whose estimate is valid and whose interval is finite (one member alone:
its own estimate and calibrated interval; none: the first member's estimate, not valid).
``f̂_wheel = (f̂11 + f̂22) / 2``.

Calibration ``c``: neither member's own interval is right — the regression's (a sandwich
that leaves out the data dependence of the LAE weights and the tracking lag) is about twice
too narrow, the filter's (its random walk keeps P_θθ above the error of a constant
parameter) about four times too wide. ``c_ij`` is the 95th percentile of
``|θ̂_ij − θ_j| / se_ij`` over the settled tails of runs made for it, divided by 1.96
(:func:`interval_scales`; the runs: :mod:`analysis.fusion`, seeds 200–202, apart from the
envelope's and the paper's). With it, each member's interval would cover the truth in 95 %
of those tails, and the weights compare the members' actual errors rather than their claims.

The factor depends on the sensor noise: the filter's error grows faster with the noise than
its P_θθ does (c of λ 0.13, 0.24, 0.46 at 0.3, 1 and 3 times the simulator's noise), the
regression's a little slower. So ``c_ij`` is a power law ``c_ij(ν) = c_ij ν^γ_ij`` of the
noise level ν the estimator is told (:func:`noise_level`: the geometric mean of the channels'
σ over the simulator's), fitted through the scales measured at each level of the calibration
runs (:func:`noise_law`), and taken at the nearer end outside the levels they span
(:data:`CALIBRATED_NOISE_LEVELS`).

The factor ``max(1, χ²)`` (the scale factor of the Particle Data Group's averages; R. T.
Birge, Phys. Rev. 40, 1932) widens the interval when the members disagree by more than
their intervals allow: then at least one of them is biased, and the combined interval must
not claim what neither can.

Two rates of the filter: the EKF's parameter walk sets its memory, short enough to follow
the steps and the drift, and so its estimate carries more noise than a constant parameter
needs — most at high sensor noise. A second EKF with a quarter of the walk
(``"ekf-slow-walk"``, :data:`DUAL_RATE_SLOW`) runs beside it; where both are valid and
agree within their calibrated intervals (:func:`choose_rate`,
``|θ̂_slow − θ̂_fast| ≤ 2 √(σ_fast² + σ_slow²)``) the slow one stands in for the EKF member,
elsewhere — after a step, where it lags — the EKF itself. ``"fused-single-rate"`` is the
fused estimator without it, as it was before.

The members are created by the registry with the same vehicle, sample rate and sensor noise
(the regression's thresholds and bias compensation and the filter's R come from it); each
keeps its own state, and so the estimate after a block is that after the same samples one by
one.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from estimators.base import (
    STANDARD_ERROR_FIELDS,
    Z95,
    BlockOutput,
    ContactEstimate,
    ContactEstimates,
    SampleBlockEstimator,
    WheelsetBlock,
    WheelsetSample,
)
from railsim.params import SensorNoise, VehicleParams

#: The members of ``"fused"``: the regression first (its identifiability is the fused one's).
MEMBERS = ("structured-vff-bc", "ekf")
#: Interval scale c of each member for (f11, f22, λ) at the simulator's sensor noise
#: (noise level ν = 1), and the exponent γ of its noise law ``c ν^γ``: :func:`noise_law` of
#: the :func:`interval_scales` of the calibration runs at ν = 0.3, 1 and 3
#: (:mod:`analysis.fusion`, ``docs/structured.md`` "Fusion").
INTERVAL_SCALES = {
    "structured-vff-bc": (2.247, 2.412, 2.101),
    "ekf": (0.273, 0.445, 0.245),
}
NOISE_EXPONENTS = {
    "structured-vff-bc": (-0.148, -0.198, 0.012),
    "ekf": (0.513, 0.258, 0.561),
}
#: The noise levels the calibration runs span; a level outside is taken at the nearer end
#: (the law is not extrapolated).
CALIBRATED_NOISE_LEVELS = (0.3, 3.0)
#: Per member of ``"fused"``, the slow filter that stands in for it where the two agree
#: (None: the member alone; ``"fused-single-rate"``: none), its interval scales and exponents
#: calibrated as theirs.
DUAL_RATE_SLOW = (None, "ekf-slow-walk")
SLOW_INTERVAL_SCALES = {"ekf-slow-walk": (0.822, 0.513, 0.507)}
SLOW_NOISE_EXPONENTS = {"ekf-slow-walk": (0.111, 0.279, 0.182)}
#: the slow filter stands in where |θ̂_slow − θ̂_fast| ≤ AGREEMENT_Z √(σ_fast² + σ_slow²)
AGREEMENT_Z = 2.0


def interval_scales(errors: np.ndarray, standard_errors: np.ndarray) -> np.ndarray:
    """(P,) interval scale of each of P parameters: the 95th percentile of ``|error| / se``
    over the rows where both are finite and se > 0, divided by :data:`Z95` — the factor by
    which ``se`` must be multiplied for its 95 % interval to cover the truth in 95 % of the
    rows.

    Parameters
    ----------
    errors : (N, P) estimate − truth.
    standard_errors : (N, P) the estimator's standard errors.
    """
    errors = np.asarray(errors, dtype=float)
    se = np.asarray(standard_errors, dtype=float)
    if errors.shape != se.shape or errors.ndim != 2:
        raise ValueError(f"errors {errors.shape} and standard errors {se.shape} must be (N, P)")
    out = np.full(errors.shape[1], math.nan)
    for j in range(errors.shape[1]):
        ok = np.isfinite(errors[:, j]) & np.isfinite(se[:, j]) & (se[:, j] > 0)
        if ok.any():
            out[j] = np.quantile(np.abs(errors[ok, j]) / se[ok, j], 0.95) / Z95
    return out


def noise_level(noise: SensorNoise | None) -> float:
    """The noise level ν of the sensors relative to the simulator's (:class:`SensorNoise`
    defaults): the geometric mean over the channels of ``σ / σ_default``, each ratio first
    taken into :data:`CALIBRATED_NOISE_LEVELS` (so a noise-free channel counts as the lowest
    calibrated level rather than as zero); None (not told): 1."""
    if noise is None:
        return 1.0
    lo, hi = CALIBRATED_NOISE_LEVELS
    default = SensorNoise()
    logs = [
        math.log(min(max(getattr(noise, f.name) / getattr(default, f.name), lo), hi))
        for f in dataclasses.fields(SensorNoise)
        if getattr(default, f.name) > 0
    ]
    return math.exp(sum(logs) / len(logs))


def noise_law(levels: Sequence[float], scales: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The power law ``c(ν) = c_1 ν^γ`` through interval scales measured at noise levels:
    the least-squares line of ``log c`` on ``log ν``, per parameter.

    Parameters
    ----------
    levels : (L,) noise levels ν > 0 (at least one; one level gives γ = 0).
    scales : (L, P) the :func:`interval_scales` at each level.

    Returns
    -------
    (P,) c_1, the scale at ν = 1, and (P,) γ.
    """
    nu = np.asarray(levels, dtype=float)
    c = np.asarray(scales, dtype=float)
    if c.ndim != 2 or c.shape[0] != nu.size or nu.size == 0:
        raise ValueError(f"scales {c.shape} must be (L, P) for {nu.size} noise level(s)")
    if not (np.all(nu > 0) and np.all(np.isfinite(c)) and np.all(c > 0)):
        raise ValueError("noise levels and interval scales must be finite and positive")
    if np.unique(nu).size == 1:
        return np.exp(np.log(c).mean(axis=0)), np.zeros(c.shape[1])
    design = np.column_stack([np.ones(nu.size), np.log(nu)])
    coef = np.linalg.lstsq(design, np.log(c), rcond=None)[0]
    return np.exp(coef[0]), coef[1]


def choose_rate(
    fast: tuple[np.ndarray, np.ndarray, np.ndarray],
    slow: tuple[np.ndarray, np.ndarray, np.ndarray],
    z: float = AGREEMENT_Z,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A member and its slow filter as one: per sample and parameter, the slow filter's
    estimate and calibrated σ where both are valid, both σ finite and they agree,
    ``|θ̂_slow − θ̂_fast| ≤ z √(σ_fast² + σ_slow²)``; the member's own elsewhere (after a step
    the slow filter lags and disagrees, so the member's faster memory counts there).

    Parameters
    ----------
    fast, slow : each (N, 3) estimates, (N, 3) calibrated σ, (N,) valid.
    z : the agreement threshold.

    Returns
    -------
    (N, 3) estimates, (N, 3) σ, and (N,) the member's valid (the slow filter only stands in).
    """
    f_est, f_sig, f_ok = (np.asarray(a) for a in fast)
    s_est, s_sig, s_ok = (np.asarray(a) for a in slow)
    both = (np.asarray(f_ok, dtype=bool) & np.asarray(s_ok, dtype=bool))[:, None]
    with np.errstate(invalid="ignore"):
        agree = both & (np.abs(s_est - f_est) <= z * np.sqrt(f_sig * f_sig + s_sig * s_sig))
    return np.where(agree, s_est, f_est), np.where(agree, s_sig, f_sig), np.asarray(f_ok, bool)


def fuse(
    estimates: Sequence[np.ndarray],
    standard_errors: Sequence[np.ndarray],
    valid: Sequence[np.ndarray],
    scales: Sequence[Sequence[float]],
    widen: bool = True,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The inverse-variance combination of the members' (f11, f22, λ) (module notes).

    Parameters
    ----------
    estimates : per member, (N, 3) f̂11, f̂22, λ̂.
    standard_errors : per member, (N, 3) their standard errors (NaN where unknown).
    valid : per member, (N,) whether its estimate is valid.
    scales : per member, the interval scales c of (f11, f22, λ).
    widen : multiply the variance by max(1, χ²) (module notes).

    Returns
    -------
    (N, 3) fused estimates, (N, 3) their standard errors (NaN where no member counts), and
    (N, 3) the number of members that count.
    """
    first = np.asarray(estimates[0], dtype=float)
    members = []  # per member: estimate, calibrated σ, where it counts
    for est, se, ok, c in zip(estimates, standard_errors, valid, scales, strict=True):
        est = np.asarray(est, dtype=float)
        sigma = np.asarray(se, dtype=float) * np.asarray(c, dtype=float)
        use = np.asarray(ok, dtype=bool)[:, None] & np.isfinite(est) & np.isfinite(sigma)
        use &= sigma > 0
        members.append((est, sigma, use))
    info = np.zeros_like(first)
    weighted = np.zeros_like(first)
    count = np.zeros(first.shape, dtype=np.int64)
    for est, sigma, use in members:
        w = np.zeros_like(first)
        np.divide(1.0, sigma * sigma, out=w, where=use)
        info += w
        weighted += w * np.where(use, est, 0.0)
        count += use
    some = count > 0
    fused = np.where(some, weighted / np.where(some, info, 1.0), first)
    variance = np.full(first.shape, math.nan)
    np.divide(1.0, info, out=variance, where=some)
    if widen:
        chi2 = np.zeros_like(first)
        for est, sigma, use in members:
            d = np.where(use, est - fused, 0.0)
            chi2 += np.where(use, d * d / np.where(use, sigma * sigma, 1.0), 0.0)
        variance = variance * np.maximum(1.0, chi2)
    return fused, np.sqrt(variance), count


@dataclass(frozen=True)
class FusedSettings:
    """Settings of :class:`FusedEstimator` (never changed after construction).

    Attributes
    ----------
    vehicle : known vehicle parameters (both members').
    sample_rate_hz : fs.
    sensor_noise : the sensors' noise as the run or the log states it (both members'); None:
        the simulator's.
    members : registry names of the members, the first one's identifiability the fused one's.
    scales : per member, its interval scales c of (f11, f22, λ) at the noise level ν = 1.
    noise_exponents : per member, the exponents γ of (f11, f22, λ): the scale at the sensors'
        noise level ν (:func:`noise_level`) is ``c ν^γ`` (module notes).
    widen : widen the interval by the members' disagreement (module notes).
    slow : per member, the registry name of a slow filter that stands in for it where the two
        agree (:func:`choose_rate`), or None (default :data:`DUAL_RATE_SLOW`: the EKF's
        ``"ekf-slow-walk"``); empty: none. Its interval scales are those of
        :data:`SLOW_INTERVAL_SCALES` and :data:`SLOW_NOISE_EXPONENTS`.
    agreement_z : the agreement threshold of :func:`choose_rate`.
    """

    vehicle: VehicleParams
    sample_rate_hz: float = 300.0
    sensor_noise: SensorNoise | None = None
    members: tuple[str, ...] = MEMBERS
    scales: tuple[tuple[float, float, float], ...] = tuple(INTERVAL_SCALES[m] for m in MEMBERS)
    noise_exponents: tuple[tuple[float, float, float], ...] = tuple(
        NOISE_EXPONENTS[m] for m in MEMBERS
    )
    widen: bool = True
    slow: tuple[str | None, ...] = DUAL_RATE_SLOW
    agreement_z: float = AGREEMENT_Z

    def __post_init__(self) -> None:
        if len(self.members) < 2:
            raise ValueError(f"FusedSettings.members: give at least two, got {self.members!r}")
        _check_triples("scales", self.scales, self.members, "three positive numbers", 0.0)
        _check_triples(
            "noise_exponents", self.noise_exponents, self.members, "three finite numbers", None
        )
        if self.slow:
            if len(self.slow) != len(self.members):
                raise ValueError(
                    f"FusedSettings.slow: one name (or None) per member, got {len(self.slow)} "
                    f"for {len(self.members)} members"
                )
            unknown = [n for n in self.slow if n is not None and n not in SLOW_INTERVAL_SCALES]
            if unknown:
                raise ValueError(
                    f"FusedSettings.slow: no calibrated interval scales for {unknown}; "
                    f"calibrated: {sorted(SLOW_INTERVAL_SCALES)}"
                )
        z = self.agreement_z
        if not (isinstance(z, int | float) and math.isfinite(z) and z > 0):
            raise ValueError(f"FusedSettings.agreement_z must be a positive number, got {z!r}")
        if not isinstance(self.widen, bool):
            raise ValueError(f"FusedSettings.widen must be True or False, got {self.widen!r}")


def _check_triples(field: str, triples, members, what: str, above: float | None) -> None:
    """One (f11, f22, λ) triple of finite numbers (greater than ``above`` unless None) per
    member in ``FusedSettings.<field>``; ValueError naming the field and member if not."""
    if len(triples) != len(members):
        raise ValueError(
            f"FusedSettings.{field}: one (f11, f22, λ) triple per member, got "
            f"{len(triples)} for {len(members)} members"
        )
    for member, t in zip(members, triples, strict=True):
        t = tuple(t)
        if len(t) != 3 or not all(
            isinstance(v, int | float) and math.isfinite(v) and (above is None or v > above)
            for v in t
        ):
            raise ValueError(f"FusedSettings.{field} of {member!r} must be {what}, got {t!r}")


class FusedEstimator:
    """The members of :class:`FusedSettings` side by side, their estimates combined (module
    notes); the Estimator protocol, and blocks of samples (each member's fastest path).

    Parameters
    ----------
    settings : :class:`FusedSettings`.
    """

    def __init__(self, settings: FusedSettings) -> None:
        from estimators import registry

        self._settings = settings

        def create(name: str):
            return registry.create(
                name,
                vehicle=settings.vehicle,
                sample_rate_hz=settings.sample_rate_hz,
                sensor_noise=settings.sensor_noise,
            )

        self.members = tuple(create(name) for name in settings.members)
        for name, member in zip(settings.members, self.members, strict=True):
            if not (
                isinstance(member, SampleBlockEstimator)
                and callable(getattr(member, "standard_errors", None))
            ):
                raise ValueError(
                    f"fused: member {name!r} must take blocks of samples and give standard errors"
                )
        #: per member, its slow filter's name or None
        self._slow_names = settings.slow or (None,) * len(settings.members)
        self.slow_members = tuple(
            None if name is None else create(name) for name in self._slow_names
        )
        every = self.members + tuple(m for m in self.slow_members if m is not None)
        signals = [getattr(m, "required_signals", ()) for m in every]
        self.required_signals = tuple(dict.fromkeys(s for group in signals for s in group))
        body = [getattr(m, "required_body_signals", ()) for m in every]
        self.required_body_signals = tuple(dict.fromkeys(s for group in body for s in group))
        self._scales = self.interval_scales
        self._slow_scales = self.slow_interval_scales
        self._estimate, self._se = self._combine_now()

    @property
    def settings(self) -> FusedSettings:
        return self._settings

    @property
    def noise_level(self) -> float:
        """The sensors' noise level ν the interval scales are taken at (:func:`noise_level`)."""
        return noise_level(self._settings.sensor_noise)

    @property
    def interval_scales(self) -> tuple[tuple[float, float, float], ...]:
        """Per member, the interval scales ``c ν^γ`` of (f11, f22, λ) at the sensors' noise."""
        s = self._settings
        return _at_level(s.scales, s.noise_exponents, self.noise_level)

    @property
    def slow_interval_scales(self) -> tuple[tuple[float, float, float] | None, ...]:
        """Per member, its slow filter's interval scales at the sensors' noise (None: none)."""
        nu = self.noise_level
        return tuple(
            None
            if name is None
            else _at_level([SLOW_INTERVAL_SCALES[name]], [SLOW_NOISE_EXPONENTS[name]], nu)[0]
            for name in self._slow_names
        )

    def _combine(
        self, estimates, errors, valid, slow=None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(N, 4) f̂11, f̂22, f̂_wheel, λ̂; (N,) valid; (N, 3) standard errors. ``slow``: per
        member None or its slow filter's (estimates, standard errors, valid)."""
        sigmas = [
            np.asarray(e, dtype=float) * np.asarray(c)
            for e, c in zip(errors, self._scales, strict=True)
        ]
        if slow is not None:
            estimates, sigmas, valid = list(estimates), list(sigmas), list(valid)
            for i, (other, c) in enumerate(zip(slow, self._slow_scales, strict=True)):
                if other is None:
                    continue
                s_est, s_se, s_ok = other
                estimates[i], sigmas[i], valid[i] = choose_rate(
                    (estimates[i], sigmas[i], valid[i]),
                    (s_est, np.asarray(s_se, dtype=float) * np.asarray(c), s_ok),
                    self._settings.agreement_z,
                )
        ones = [(1.0, 1.0, 1.0)] * len(sigmas)
        fused, se, _ = fuse(estimates, sigmas, valid, ones, self._settings.widen)
        f_wheel = 0.5 * (fused[:, 0] + fused[:, 1])
        out = np.column_stack([fused[:, 0], fused[:, 1], f_wheel, fused[:, 2]])
        ok = np.logical_or.reduce([np.asarray(v, dtype=bool) for v in valid])
        ok &= np.all(np.isfinite(out) & (out > 0), axis=1)
        return out, ok, se

    def _combine_now(self) -> tuple[ContactEstimate, np.ndarray]:
        now = [_now(m) for m in self.members]
        slow = [None if m is None else _now(m) for m in self.slow_members]
        out, ok, se = self._combine(*zip(*now, strict=True), slow)
        return ContactEstimate(*(float(v) for v in out[0]), valid=bool(ok[0])), se[0]

    def _every(self) -> tuple[Any, ...]:
        return self.members + tuple(m for m in self.slow_members if m is not None)

    def reset(self) -> None:
        for m in self._every():
            m.reset()
        self._estimate, self._se = self._combine_now()

    def update(self, sample: WheelsetSample) -> ContactEstimate:
        for m in self._every():
            m.update(sample)
        self._estimate, self._se = self._combine_now()
        return self._estimate

    def update_samples(self, block: WheelsetBlock, snapshot_every: int = 0) -> BlockOutput:
        """Each member's block (:class:`~estimators.base.SampleBlockEstimator` where it is
        one), combined after each sample; the identifiability is the first member's."""
        outputs = [m.update_samples(block, snapshot_every) for m in self.members]
        mine = [_of_block(o, block.size) for o in outputs]
        slow = [
            None if m is None else _of_block(m.update_samples(block, 0), block.size)
            for m in self.slow_members
        ]
        out, ok, se = self._combine(*zip(*mine, strict=True), slow)
        if block.size:
            self._estimate = ContactEstimate(*(float(v) for v in out[-1]), valid=bool(ok[-1]))
            self._se = se[-1].copy()
        combined = ContactEstimates(out[:, 0], out[:, 1], out[:, 2], out[:, 3], ok)
        return BlockOutput(combined, outputs[0].identifiability, se)

    @property
    def estimate(self) -> ContactEstimate:
        return self._estimate

    def standard_errors(self) -> np.ndarray:
        """(3,) standard errors of the fused (f̂11 in N, f̂22 in N, λ̂) now."""
        return self._se.copy()

    def missing_channels(self) -> tuple[str, ...]:
        """The channels any member (or slow filter) lacks."""
        lacking = [getattr(m, "missing_channels", tuple)() for m in self._every()]
        return tuple(dict.fromkeys(c for group in lacking for c in group))

    def diagnostics(self) -> dict[str, float]:
        """The first member's identifiability (the regression's information)."""
        return self.members[0].diagnostics()

    def _keyed(self) -> list[tuple[str, Any]]:
        """Each member and slow filter with the prefix of its state keys: ``<i>.`` for member
        i, ``s<i>.`` for its slow filter."""
        keyed = [(f"{i}.", m) for i, m in enumerate(self.members)]
        return keyed + [(f"s{i}.", m) for i, m in enumerate(self.slow_members) if m is not None]

    def get_state(self) -> dict[str, Any]:
        """Every member's (and slow filter's) state, its keys prefixed (:meth:`_keyed`)."""
        return {p + k: v for p, m in self._keyed() for k, v in m.get_state().items()}

    def set_state(self, state: dict[str, Any]) -> None:
        for prefix, m in self._keyed():
            m.set_state({k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)})
        self._estimate, self._se = self._combine_now()


def _at_level(scales, exponents, nu: float) -> tuple[tuple[float, float, float], ...]:
    """Each triple of scales c at the noise level ν: ``c ν^γ``."""
    return tuple(
        tuple(c * nu**g for c, g in zip(cs, gs, strict=True))
        for cs, gs in zip(scales, exponents, strict=True)
    )


def _now(member) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A member's estimate now: (1, 3) f̂11, f̂22, λ̂; (1, 3) standard errors; (1,) valid."""
    e = member.estimate
    return (
        np.array([[e.f11_hat_N, e.f22_hat_N, e.conicity_hat]], dtype=float),
        np.asarray(member.standard_errors(), dtype=float)[None, :],
        np.array([e.valid]),
    )


def _of_block(output: BlockOutput, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A member's block output: (n, 3) f̂11, f̂22, λ̂; (n, 3) standard errors; (n,) valid."""
    e = output.estimates
    se = output.standard_errors
    return (
        np.column_stack([e.f11_hat_N, e.f22_hat_N, e.conicity_hat]),
        np.full((n, len(STANDARD_ERROR_FIELDS)), np.nan)
        if se is None
        else np.asarray(se, dtype=float),
        np.asarray(e.valid, dtype=bool),
    )


#: the settings the registry factory takes as overrides
_FIELDS = frozenset(f.name for f in dataclasses.fields(FusedSettings)) - {
    "vehicle",
    "sample_rate_hz",
    "sensor_noise",
}


def fused(
    *,
    vehicle: VehicleParams,
    sample_rate_hz: float,
    sensor_noise: SensorNoise | None = None,
    **overrides: Any,
) -> FusedEstimator:
    """Registry factory of ``"fused"``: :class:`FusedEstimator` with :class:`FusedSettings`
    fields (``members``, ``scales``, ``noise_exponents``, ``widen``, ``slow``,
    ``agreement_z``) as overrides. Scales given without exponents hold at every noise level
    (exponents 0); members given without ``slow`` have no slow filters."""
    unknown = set(overrides) - _FIELDS
    if unknown:
        raise ValueError(
            f"unknown setting(s) {sorted(unknown)} for fused; accepted: {sorted(_FIELDS)}"
        )
    if "members" in overrides:
        overrides["members"] = tuple(overrides["members"])
        overrides.setdefault("slow", ())  # slow filters belong to the default members
        if "scales" not in overrides:
            missing = [m for m in overrides["members"] if m not in INTERVAL_SCALES]
            if missing:
                raise ValueError(f"fused: give the scales of member(s) {missing}")
            overrides["scales"] = tuple(INTERVAL_SCALES[m] for m in overrides["members"])
            if "noise_exponents" not in overrides:
                overrides["noise_exponents"] = tuple(
                    NOISE_EXPONENTS[m] for m in overrides["members"]
                )
    if "scales" in overrides:
        overrides["scales"] = tuple(tuple(float(v) for v in c) for c in overrides["scales"])
        if "noise_exponents" not in overrides:
            overrides["noise_exponents"] = tuple((0.0, 0.0, 0.0) for _ in overrides["scales"])
    if "noise_exponents" in overrides:
        overrides["noise_exponents"] = tuple(
            tuple(float(v) for v in g) for g in overrides["noise_exponents"]
        )
    if "slow" in overrides:
        overrides["slow"] = tuple(overrides["slow"])
    return FusedEstimator(
        FusedSettings(
            vehicle=vehicle, sample_rate_hz=sample_rate_hz, sensor_noise=sensor_noise, **overrides
        )
    )


def fused_single_rate(
    *,
    vehicle: VehicleParams,
    sample_rate_hz: float,
    sensor_noise: SensorNoise | None = None,
    **overrides: Any,
) -> FusedEstimator:
    """Registry factory of ``"fused-single-rate"``: :func:`fused` without the EKF's slow
    filter (``slow=()``), as the fused estimator was before; kept for comparison
    (docs/structured.md, "Fusion")."""
    settings = {"slow": (), **overrides}
    return fused(
        vehicle=vehicle, sample_rate_hz=sample_rate_hz, sensor_noise=sensor_noise, **settings
    )
