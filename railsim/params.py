"""Physical parameters and run settings, as frozen dataclasses in SI units.

Every value the paper does not state (its appendix table was lost) is an *assumption*: it is
marked so in its docstring and listed in ``docs/assumptions.md``. Change any of them with
:func:`dataclasses.replace`; validation happens in ``__post_init__`` and names the bad value.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field, fields

from railsim.faults import Fault, check_faults
from railsim.validate import require_positive

#: Operating speed stated in the paper (about 300 km/h).
PAPER_SPEED_M_S = 83.0
#: Ranges of the true parameters stated in the paper's text.
F_WHEEL_RANGE_N = (5.0e6, 10.0e6)
CONICITY_RANGE = (0.05, 0.5)


def _non_negative(obj: object, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
            raise ValueError(
                f"{type(obj).__name__}.{name} must be a non-negative finite number, got {value!r}"
            )


@dataclass(frozen=True)
class WheelsetParams:
    """Rigid conical solid-axle wheelset.

    Attributes
    ----------
    mass_kg : m, wheelset mass. Assumption (unconfirmed, docs/assumptions.md): 1250 kg.
    yaw_inertia_kg_m2 : I, yaw moment of inertia. Assumption: 700 kg m².
    half_gauge_m : l, half the lateral distance between the contact points. Assumption: 0.7 m.
    rolling_radius_m : r0, centred rolling radius. Assumption: 0.45 m.
    """

    mass_kg: float = 1250.0
    yaw_inertia_kg_m2: float = 700.0
    half_gauge_m: float = 0.7
    rolling_radius_m: float = 0.45

    def __post_init__(self) -> None:
        require_positive(self, "mass_kg", "yaw_inertia_kg_m2", "half_gauge_m", "rolling_radius_m")


@dataclass(frozen=True)
class SuspensionParams:
    """Lateral suspension of each wheelset (to ground in Model 1, to the body in Model 2).

    Attributes
    ----------
    lateral_stiffness_N_m : K_l. Assumption: 2.3e5 N/m, a typical primary lateral stiffness.
    lateral_damping_N_s_m : C_l. Assumption: 1.0e4 N s/m; small beside the creep damping
        2 f22 / v (about 1.8e5 N s/m at 7.5 MN and 83 m/s).
    """

    lateral_stiffness_N_m: float = 2.3e5
    lateral_damping_N_s_m: float = 1.0e4

    def __post_init__(self) -> None:
        require_positive(self, "lateral_stiffness_N_m")
        _non_negative(self, "lateral_damping_N_s_m")


@dataclass(frozen=True)
class BodyParams:
    """Vehicle body of the two-axle vehicle (Model 2).

    Attributes
    ----------
    mass_kg : m_B. Assumption: 30 000 kg (lateral body mode near 0.6 Hz with the default K_l).
    yaw_inertia_kg_m2 : I_B. Assumption: 5.0e5 kg m² (yaw body mode near 0.7 Hz).
    semi_wheelbase_m : l_B, half the distance between the wheelsets. Assumption: 4.5 m, so the
        rear wheelset sees the front irregularity 2 l_B / v = 0.108 s later at 83 m/s.
    """

    mass_kg: float = 30000.0
    yaw_inertia_kg_m2: float = 5.0e5
    semi_wheelbase_m: float = 4.5

    def __post_init__(self) -> None:
        require_positive(self, "mass_kg", "yaw_inertia_kg_m2", "semi_wheelbase_m")


@dataclass(frozen=True)
class VehicleParams:
    """Everything fixed and known about the vehicle: the estimators may use all of it.

    Attributes
    ----------
    wheelset : :class:`WheelsetParams` (front and rear are identical).
    suspension : :class:`SuspensionParams`.
    body : :class:`BodyParams` (used by Model 2 only).
    speed_m_s : v, forward speed; 83 m/s as in the paper.
    gravity_m_s2 : g; 9.8 m/s² as in the paper's appendix.
    """

    wheelset: WheelsetParams = field(default_factory=WheelsetParams)
    suspension: SuspensionParams = field(default_factory=SuspensionParams)
    body: BodyParams = field(default_factory=BodyParams)
    speed_m_s: float = PAPER_SPEED_M_S
    gravity_m_s2: float = 9.8

    def __post_init__(self) -> None:
        require_positive(self, "speed_m_s", "gravity_m_s2")

    @property
    def rear_delay_s(self) -> float:
        """Time by which the rear wheelset lags the front one on the same track, 2 l_B / v."""
        return 2.0 * self.body.semi_wheelbase_m / self.speed_m_s


@dataclass(frozen=True)
class ContactParams:
    """Wheel-rail contact parameters of one wheelset: the unknowns being estimated.

    Attributes
    ----------
    f11_N : longitudinal creep coefficient.
    f22_N : lateral creep coefficient.
    conicity : λ, effective conicity (dimensionless, rad/rad).
    """

    f11_N: float
    f22_N: float
    conicity: float

    def __post_init__(self) -> None:
        require_positive(self, "f11_N", "f22_N", "conicity")

    @classmethod
    def wheel(cls, f_wheel_N: float, conicity: float) -> ContactParams:
        """The paper's convention f11 = f22 = f_wheel."""
        return cls(f11_N=f_wheel_N, f22_N=f_wheel_N, conicity=conicity)


#: Nominal contact parameters: the middle of the paper's ranges. Used by the ``nominal``
#: controller and as the estimators' initial guess.
NOMINAL_CONTACT = ContactParams.wheel(
    0.5 * (F_WHEEL_RANGE_N[0] + F_WHEEL_RANGE_N[1]), 0.5 * (CONICITY_RANGE[0] + CONICITY_RANGE[1])
)


@dataclass(frozen=True)
class SensorNoise:
    """Standard deviation of the white noise added to each measured signal at fs.

    Assumptions (small, MEMS-gyro and displacement-transducer grade):
    yaw rate 1e-4 rad/s, lateral displacement 1e-5 m, lateral velocity 1e-4 m/s,
    yaw angle 1e-5 rad. The torque is the controller's own command and is not noisy.
    """

    yaw_rate_rad_s: float = 1.0e-4
    lateral_displacement_m: float = 1.0e-5
    lateral_velocity_m_s: float = 1.0e-4
    yaw_angle_rad: float = 1.0e-5

    def __post_init__(self) -> None:
        _non_negative(self, *(f.name for f in fields(self)))

    @classmethod
    def none(cls) -> SensorNoise:
        return cls(0.0, 0.0, 0.0, 0.0)

    @classmethod
    def scaled(cls, factor: float) -> SensorNoise:
        """The default noise with every standard deviation multiplied by ``factor`` (>= 0)."""
        base = cls()
        return cls(*(factor * getattr(base, f.name) for f in fields(cls)))


@dataclass(frozen=True)
class TrackSettings:
    """Random lateral track irregularity.

    The track's lateral displacement has the spatial PSD ``S(n) = A / n²`` (n in cycles/m),
    so at speed v its lateral *velocity* is white with one-sided PSD ``(2π)² A v`` in
    (m/s)²/Hz (docs/assumptions.md correction 5, ``psd_form="standard"``).
    ``psd_form="printed"`` uses the paper's printed Eq. 3, ``(2π)² A v² / f``, which is not
    dimensionally consistent with A in metres and is kept only to reproduce the paper's text.

    Attributes
    ----------
    roughness_m : A_lat. Assumption: 1e-8 m (docs/assumptions.md: "1e-8 m order"); about 1.2 mm rms
        displacement over the default band at 83 m/s.
    psd_form : ``"standard"`` (default) or ``"printed"``.
    min_wavelength_m, max_wavelength_m : the band kept, 3 m to 150 m (the EN 13848-5 D1-D3
        wavelength ranges); 0.55 Hz to 27.7 Hz at 83 m/s. Outside the band the PSD is zero.
    """

    roughness_m: float = 1.0e-8
    psd_form: str = "standard"
    min_wavelength_m: float = 3.0
    max_wavelength_m: float = 150.0

    def __post_init__(self) -> None:
        _non_negative(self, "roughness_m")
        require_positive(self, "min_wavelength_m", "max_wavelength_m")
        if self.psd_form not in ("standard", "printed"):
            raise ValueError(
                f"TrackSettings.psd_form must be 'standard' or 'printed', got {self.psd_form!r}"
            )
        if self.min_wavelength_m >= self.max_wavelength_m:
            raise ValueError(
                f"TrackSettings.min_wavelength_m ({self.min_wavelength_m}) must be below "
                f"max_wavelength_m ({self.max_wavelength_m})"
            )


@dataclass(frozen=True)
class CurveSettings:
    """The curved-track scenario: straight, transition (clothoid, linear cant), full curve.

    Attributes
    ----------
    radius_m : R of the constant-radius section. Assumption: 5000 m, a radius a 300 km/h line
        uses. The notes' published choice, 1500 m with 7°, is kept as :meth:`published`: at
        83 m/s it has a cant deficiency v²/R − g θc of 3.4 m/s², over three times what
        high-speed lines allow (about 1 m/s²), so it is not the default.
    cant_rad : θc of the constant-radius section. Assumption: 150 mm of cant over a 1.5 m
        contact-point spacing, asin(0.1) = 5.74°; cant deficiency 0.40 m/s² at 83 m/s.
    straight_m : length of straight before the transition.
    transition_m : length over which curvature and cant rise linearly to their full values.
    """

    radius_m: float = 5000.0
    cant_rad: float = math.asin(0.1)
    straight_m: float = 400.0
    transition_m: float = 600.0

    def __post_init__(self) -> None:
        require_positive(self, "radius_m")
        _non_negative(self, "cant_rad", "straight_m", "transition_m")

    @classmethod
    def published(cls) -> CurveSettings:
        """The published 1500 m, 7° curve (``docs/assumptions.md``, "The curve")."""
        return cls(radius_m=1500.0, cant_rad=math.radians(7.0))


#: The kinds of probing signal (:mod:`railsim.probe`).
PROBE_KINDS = ("prbs", "multisine")
#: Register lengths of the maximal-length sequences :mod:`railsim.probe` has taps for.
PRBS_BITS = range(2, 21)


@dataclass(frozen=True)
class ProbeSettings:
    """A persistently exciting torque added to the controller's command (:mod:`railsim.probe`).

    Attributes
    ----------
    kind : ``"prbs"`` (a maximal-length binary sequence, ±amplitude, held for a clock period)
        or ``"multisine"`` (equal-amplitude sines over a band, Schroeder phases).
    amplitude_N_m : A; the PRBS levels are ±A, the multisine peak is A. 0 adds nothing (the
        run is the one without a probe) but records the channel.
    clock_s : PRBS clock period, rounded to a whole number of samples (at least one). Default
        1/60 s, 5 samples at 300 Hz: the spectrum is flat within 3 dB up to 0.44/clock = 26 Hz,
        above the wheelset's kinematic (hunting) mode (5 to 17 Hz over the paper's ranges).
    register_bits : n, PRBS register length; the sequence repeats after 2ⁿ − 1 clock periods
        (1023 × 1/60 s = 17 s by default).
    band_low_hz, band_high_hz : multisine band; default 0.5 Hz to 25 Hz, the body modes of
        Model 2 (about 0.6 Hz), the lateral suspension mode (about 2 Hz) and the hunting mode.
    period_s : multisine period, rounded to whole samples; its lines are the multiples of
        1/period in the band (0.1 Hz apart by default).
    seed_offset : picks another signal for the same run seed: each wheelset's signal is the
        same period started at a point drawn from ``(seed, seed_offset)``.
    """

    kind: str
    amplitude_N_m: float
    clock_s: float = 1.0 / 60.0
    register_bits: int = 10
    band_low_hz: float = 0.5
    band_high_hz: float = 25.0
    period_s: float = 10.0
    seed_offset: int = 0

    def __post_init__(self) -> None:
        if self.kind not in PROBE_KINDS:
            raise ValueError(
                f"ProbeSettings.kind must be one of {', '.join(PROBE_KINDS)}, got {self.kind!r}"
            )
        _non_negative(self, "amplitude_N_m")
        require_positive(self, "clock_s", "band_low_hz", "band_high_hz", "period_s")
        if self.band_low_hz >= self.band_high_hz:
            raise ValueError(
                f"ProbeSettings.band_low_hz ({self.band_low_hz}) must be below band_high_hz "
                f"({self.band_high_hz})"
            )
        if not isinstance(self.register_bits, int) or self.register_bits not in PRBS_BITS:
            raise ValueError(
                f"ProbeSettings.register_bits must be an integer from {PRBS_BITS.start} to "
                f"{PRBS_BITS.stop - 1}, got {self.register_bits!r}"
            )
        if not isinstance(self.seed_offset, int) or self.seed_offset < 0:
            raise ValueError(
                f"ProbeSettings.seed_offset must be a non-negative integer, got "
                f"{self.seed_offset!r}"
            )


#: Bytes a run holds per plant step (internal rate) and per controller sample, by model, and
#: a fixed part: the peak traced by :mod:`tracemalloc` over :func:`railsim.simulate.simulate`.
#: Oracle controller, 60 s at 300 Hz, plant at 3, 6 and 12 kHz: Model 1 40 B per step + 212 B
#: per sample, Model 2 152 B + 503 B. The self-tuning controller (LAE+VFF or EKF, 15 s and
#: 30 s) adds its records: 676 B per sample in all at 3 kHz for Model 1 on straight track,
#: 2271 B for Model 2 on curved track, plus about 0.6 MB. Kept here with a quarter more.
RUN_BYTES_PER_STEP = {1: 55, 2: 210}
RUN_BYTES_PER_SAMPLE = {1: 300, 2: 800}
RUN_BYTES_FIXED = 16e6
#: The same for a run that keeps only its summary (``simulate(..., keep="summary")``, what
#: ``railsim simulate`` does): the track at the plant rate and the transients of its inverse
#: FFT remain, nothing per sample. Peak RSS of ``railsim simulate --model 2`` (oracle, 300 Hz,
#: plant at 3 kHz): 269 MB for 10 min, 502 MB for 1 h, 26 B per step above a fixed 222 MB
#: (the interpreter and its imports, not counted here); Model 1 has one track line of two.
#: Kept here with a quarter more.
STREAMED_BYTES_PER_STEP = {1: 20, 2: 33}


def run_memory_bytes(
    model: int,
    duration_s: float,
    sample_rate_hz: float,
    internal_rate_hz: float,
    keep: str = "all",
) -> float:
    """Estimated peak memory of one simulated run, bytes (:data:`RUN_BYTES_PER_STEP`, or
    :data:`STREAMED_BYTES_PER_STEP` for a run that keeps only its summary).

    ``N (M b_step + b_sample) + b_fixed`` with N = duration · fs samples and M = internal
    rate / fs plant steps per sample; a float, so that an absurd duration gives a number, not
    an overflow.
    """
    samples = duration_s * sample_rate_hz
    steps = internal_rate_hz / sample_rate_hz
    if keep == "summary":
        return samples * steps * STREAMED_BYTES_PER_STEP[model] + RUN_BYTES_FIXED
    per_sample = steps * RUN_BYTES_PER_STEP[model] + RUN_BYTES_PER_SAMPLE[model]
    return samples * per_sample + RUN_BYTES_FIXED


def memory_limit_bytes() -> float:
    """The most one run may need: half of this machine's physical memory (inf if unknown)."""
    try:
        return 0.5 * os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):
        return math.inf


def format_bytes(n: float) -> str:
    """``2.4e15`` → ``"2.4 PB"`` (decimal prefixes)."""
    for unit in ("B", "kB", "MB", "GB", "TB", "PB", "EB"):
        if n < 999.5 or unit == "EB":
            return f"{n:.3g} {unit}"
        n /= 1000.0
    raise AssertionError("unreachable")


def memory_problem(
    model: int,
    duration_s: float,
    sample_rate_hz: float,
    internal_rate_hz: float,
    keep: str = "all",
) -> str | None:
    """``"needs 2.4 PB of memory (limit: ...)"`` when a run does not fit in memory, else None
    (``keep`` as for :func:`railsim.simulate.simulate`)."""
    need = run_memory_bytes(model, duration_s, sample_rate_hz, internal_rate_hz, keep)
    limit = memory_limit_bytes()
    if need <= limit:
        return None
    return (
        f"needs {format_bytes(need)} of memory (limit: half of this machine's RAM, "
        f"{format_bytes(limit)})"
    )


def band_top_hz(vehicle: VehicleParams, track_settings: TrackSettings) -> float:
    """The highest frequency of the track irregularity at the vehicle's speed, v / λ_min, Hz."""
    return vehicle.speed_m_s / track_settings.min_wavelength_m


MODELS = (1, 2)
VARIATIONS = ("A", "B")
TRACKS = ("straight", "curved")


@dataclass(frozen=True)
class RunSettings:
    """One closed-loop run.

    Attributes
    ----------
    model : 1 (wheelset on springs to ground, 5 states) or 2 (two-axle vehicle, 14 states).
    variation : true-parameter profile, ``"A"`` (steps) or ``"B"`` (slow drift).
    track : ``"straight"`` or ``"curved"`` (curved needs Model 2: Model 1 is tied to ground).
    duration_s : length of the run.
    seed : seed of the run's single :class:`numpy.random.Generator`.
    sample_rate_hz : fs, rate of the sensors and the controller (paper: 300 Hz).
    internal_rate_hz : rate of the exact zero-order-hold plant update; an integer multiple of
        fs. The track velocity is held over each internal step.
    parameter_update_s : how often a drifting true parameter (Variation B) is re-sampled and
        the plant re-discretised; steps (Variation A) are applied at their exact sample.
    block_s : samples are handed to the sink in blocks of this length (the recorder writes one
        message per topic and block).
    faults : sensor and actuator faults injected into the run (:mod:`railsim.faults`).
    probe : a probing torque added to the controller's command before the actuator
        (:class:`ProbeSettings`, :mod:`railsim.probe`), or None.
    """

    model: int = 1
    variation: str = "A"
    track: str = "straight"
    duration_s: float = 120.0
    seed: int = 0
    sample_rate_hz: float = 300.0
    internal_rate_hz: float = 3000.0
    parameter_update_s: float = 0.1
    block_s: float = 1.0
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    track_settings: TrackSettings = field(default_factory=TrackSettings)
    curve: CurveSettings = field(default_factory=CurveSettings)
    noise: SensorNoise = field(default_factory=SensorNoise)
    faults: tuple[Fault, ...] = ()
    probe: ProbeSettings | None = None

    def __post_init__(self) -> None:
        if self.probe is not None and not isinstance(self.probe, ProbeSettings):
            raise ValueError(
                f"RunSettings.probe must be ProbeSettings or None, got {type(self.probe).__name__}"
            )
        if self.model not in MODELS:
            raise ValueError(f"RunSettings.model must be 1 or 2, got {self.model!r}")
        if self.variation not in VARIATIONS:
            raise ValueError(f"RunSettings.variation must be 'A' or 'B', got {self.variation!r}")
        if self.track not in TRACKS:
            raise ValueError(
                f"RunSettings.track must be 'straight' or 'curved', got {self.track!r}"
            )
        if self.track == "curved" and self.model == 1:
            raise ValueError(
                "RunSettings.track='curved' needs model=2: Model 1 is a wheelset tied to ground"
            )
        require_positive(
            self,
            "duration_s",
            "sample_rate_hz",
            "internal_rate_hz",
            "parameter_update_s",
            "block_s",
        )
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"RunSettings.seed must be a non-negative integer, got {self.seed!r}")
        ratio = self.internal_rate_hz / self.sample_rate_hz
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError(
                f"RunSettings.internal_rate_hz ({self.internal_rate_hz}) must be an integer "
                f"multiple of sample_rate_hz ({self.sample_rate_hz})"
            )
        if self.n_samples < 2:
            raise ValueError(
                f"RunSettings.duration_s ({self.duration_s}) gives fewer than 2 samples"
            )
        # the least a run of these settings needs (its summary); simulate(keep="all")
        # checks what it keeps
        too_big = memory_problem(
            self.model, self.duration_s, self.sample_rate_hz, self.internal_rate_hz, "summary"
        )
        if too_big:
            raise ValueError(
                f"RunSettings.duration_s ({self.duration_s:g} s) at sample_rate_hz "
                f"({self.sample_rate_hz:g} Hz) {too_big}"
            )
        check_faults(self.faults, self.model, self.duration_s)

    @property
    def oversample(self) -> int:
        """Internal steps per controller sample."""
        return round(self.internal_rate_hz / self.sample_rate_hz)

    @property
    def sample_period_s(self) -> float:
        return 1.0 / self.sample_rate_hz

    @property
    def n_samples(self) -> int:
        """Number of controller samples, at t = 0, T, ..., (n-1) T."""
        return int(math.floor(self.duration_s * self.sample_rate_hz + 1e-9))

    @property
    def wheelsets(self) -> tuple[str, ...]:
        return ("front",) if self.model == 1 else ("front", "rear")
