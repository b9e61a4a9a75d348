"""Track inputs: the random lateral irregularity (Eq. 3) and the curved-track geometry.

The irregularity is one band-limited Gaussian realisation of the track's lateral displacement
``y_t``, synthesised by the spectral (FFT) method and seen by every wheelset, each delayed by
the time it takes to reach the same point of track (the rear wheelset ``2 l_B / v`` after the
front one, docs/assumptions.md correction 4). The curve is a straight, a clothoid transition with a
linear cant ramp, and a constant-radius canted curve. See ``docs/track.md``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import fft as sp_fft

from railsim.params import CurveSettings, TrackSettings

#: The FFT period holds at least this many periods of the longest wavelength kept, so the
#: frequency spacing is a tenth of the band's lower edge or finer even for short runs.
MIN_PERIODS_OF_LONGEST_WAVELENGTH = 10


@dataclass(frozen=True)
class TrackIrregularity:
    """Lateral track irregularity at each wheelset, on the simulator's internal grid.

    Attributes
    ----------
    internal_rate_hz : 1/h, rate of the grid ``t_j = j h``, j = 0..N.
    displacement_m : (n_wheelsets, N + 1), y_t(t_j) in m at each wheelset.
    velocity_m_s : (n_wheelsets, N), ``(y_t[j+1] − y_t[j]) / h`` in m/s: the track velocity
        held over step j (zero-order-hold input), whose integral over the step is exactly the
        displacement increment.
    """

    internal_rate_hz: float
    displacement_m: np.ndarray
    velocity_m_s: np.ndarray

    def __post_init__(self) -> None:
        if not (math.isfinite(self.internal_rate_hz) and self.internal_rate_hz > 0):
            raise ValueError(
                "TrackIrregularity.internal_rate_hz must be positive, "
                f"got {self.internal_rate_hz!r}"
            )
        if self.displacement_m.ndim != 2 or self.displacement_m.shape[1] < 2:
            raise ValueError(
                "TrackIrregularity.displacement_m must have shape (n_wheelsets, N + 1) with N ≥ 1, "
                f"got {self.displacement_m.shape}"
            )
        n_ws, n_points = self.displacement_m.shape
        if self.velocity_m_s.shape != (n_ws, n_points - 1):
            raise ValueError(
                f"TrackIrregularity.velocity_m_s must have shape {(n_ws, n_points - 1)}, "
                f"got {self.velocity_m_s.shape}"
            )

    @property
    def t_s(self) -> np.ndarray:
        """(N + 1,) grid times ``t_j = j / internal_rate_hz`` in s."""
        return np.arange(self.displacement_m.shape[1]) / self.internal_rate_hz


def band_hz(settings: TrackSettings, speed_m_s: float) -> tuple[float, float]:
    """Temporal frequency band kept, ``(v / max_wavelength, v / min_wavelength)`` in Hz.

    Parameters
    ----------
    settings : the irregularity settings (wavelengths in m).
    speed_m_s : v, forward speed in m/s.

    Raises
    ------
    ValueError
        If ``speed_m_s`` is not a positive finite number.
    """
    if not (math.isfinite(speed_m_s) and speed_m_s > 0):
        raise ValueError(f"speed_m_s must be a positive finite number, got {speed_m_s!r}")
    # f = v n, with n = 1 / wavelength in cycles/m
    return speed_m_s / settings.max_wavelength_m, speed_m_s / settings.min_wavelength_m


def velocity_psd(settings: TrackSettings, speed_m_s: float, f_hz: np.ndarray) -> np.ndarray:
    """One-sided target PSD of the track lateral velocity ẏ_t, in (m/s)²/Hz.

    Parameters
    ----------
    settings : roughness A (m), ``psd_form`` and the wavelength band.
    speed_m_s : v, forward speed in m/s.
    f_hz : temporal frequencies in Hz, any shape.

    Returns
    -------
    np.ndarray
        Same shape as ``f_hz``; zero outside the band ``[v / max_wavelength, v / min_wavelength]``.

    Raises
    ------
    ValueError
        If ``speed_m_s`` is not a positive finite number.

    Notes
    -----
    Standard form (docs/assumptions.md correction 5): the spatial displacement PSD ``S(n) = A / n²``
    becomes ``S_y(f) = S(f / v) / v = A v / f²`` in time, and the velocity PSD is
    ``(2π f)² S_y(f) = (2π)² A v``: white. Printed form (the paper's Eq. 3 as printed):
    ``(2π)² A v² / f``.
    """
    f = np.asarray(f_hz, dtype=float)
    f_low, f_high = band_hz(settings, speed_m_s)
    in_band = (f >= f_low) & (f <= f_high)
    A, v = settings.roughness_m, speed_m_s
    if settings.psd_form == "standard":
        # Eq. 3, standard form: (2π)² A v
        level = np.full(f.shape, (2.0 * np.pi) ** 2 * A * v)
    else:
        # Eq. 3 as printed: (2π)² A v² / f
        level = (2.0 * np.pi) ** 2 * A * v**2 / np.where(in_band, f, 1.0)
    return np.where(in_band, level, 0.0)


def displacement_psd(settings: TrackSettings, speed_m_s: float, f_hz: np.ndarray) -> np.ndarray:
    """One-sided target PSD of the track lateral displacement y_t, in m²/Hz.

    ``velocity_psd / (2π f)²``; zero outside the band (so also at f = 0). Parameters, returns
    and errors as :func:`velocity_psd`.
    """
    f = np.asarray(f_hz, dtype=float)
    s_v = velocity_psd(settings, speed_m_s, f)
    # S_y(f) = S_v(f) / (2π f)²
    return np.where(s_v > 0, s_v / np.where(s_v > 0, 2.0 * np.pi * f, 1.0) ** 2, 0.0)


def _n_steps(duration_s: float, internal_rate_hz: float) -> int:
    """N = ⌈duration · rate⌉, forgiving floating-point excess of a whole number of steps."""
    x = duration_s * internal_rate_hz
    return round(x) if abs(x - round(x)) < 1e-6 else math.ceil(x)


def irregularity(
    settings: TrackSettings,
    speed_m_s: float,
    duration_s: float,
    internal_rate_hz: float,
    delays_s: Sequence[float],
    rng: np.random.Generator,
) -> TrackIrregularity:
    """Synthesise one realisation of the lateral track irregularity, delayed at each wheelset.

    Parameters
    ----------
    settings : roughness A (m), ``psd_form`` and wavelength band of the target PSD.
    speed_m_s : v, forward speed in m/s.
    duration_s : the grid covers ``[0, N h]`` with N = ⌈duration_s / h⌉ steps of
        h = 1 / internal_rate_hz.
    internal_rate_hz : 1/h in Hz; must exceed twice the top of the band.
    delays_s : τ_i ≥ 0 per wheelset in s: wheelset i sees ``y_t(t − τ_i)``. Front: 0; rear of
        Model 2: ``2 l_B / v``.
    rng : the run's generator; it draws ``2 (M // 2 + 1)`` standard normals, the numbers of
        ``rng.standard_normal((2, M // 2 + 1))``.

    Returns
    -------
    TrackIrregularity
        Displacement (n_wheelsets, N + 1) and held velocity (n_wheelsets, N).

    Raises
    ------
    ValueError
        If duration or rate is not positive, the rate does not resolve the band, ``delays_s`` is
        empty or a delay is negative or not finite.

    Notes
    -----
    Spectral method on a periodic grid of M points, M = next fast FFT length of at least
    ``N + 1 + ⌈max τ / h⌉`` (the whole stretch of track seen, ``[−max τ, N h]``, fits in one
    period, so no wheelset sees a stretch twice) and of at least
    ``MIN_PERIODS_OF_LONGEST_WAVELENGTH · max_wavelength / (v h)``. With ``f_k = k / (M h)``
    and ``z_k = a_k + i b_k``, a, b ~ N(0, 1),

    ``Y_k = sqrt(S_y(f_k) M / (4 h)) z_k``,  so ``E|Y_k|² = S_y(f_k) M / (2 h)``

    and the periodogram ``2 |Y_k|² h / M`` has expectation ``S_y(f_k)``: the one-sided PSD of
    ``y = irfft(Y)`` is the target in the band and zero outside it (no DC, nothing at Nyquist),
    and ``E[y²] = Σ_k S_y(f_k) Δf``. Wheelset i gets ``irfft(Y_k e^{−i 2π f_k τ_i})``: the
    band-limited (trigonometric) interpolant of the same realisation evaluated at ``t − τ_i``,
    exact whether or not τ_i is a multiple of h. The held velocity is the finite difference of
    the displacement; its PSD is the target times ``sinc²(f h)`` (``1 − 1.4e-4`` at 27.7 Hz and
    3 kHz). The random numbers drawn depend only on M, so the standard and printed forms with
    the same seed share their phases. The displacement is :func:`displacement`'s, the
    velocity :func:`held_velocity` of it over the whole grid.
    """
    y = displacement(settings, speed_m_s, duration_s, internal_rate_hz, delays_s, rng)
    velocity = held_velocity(y, internal_rate_hz, 0, y.shape[1] - 1)
    return TrackIrregularity(
        internal_rate_hz=internal_rate_hz, displacement_m=y, velocity_m_s=velocity
    )


#: Spectral lines drawn and scaled at a time by :func:`displacement` (bounds its temporaries).
SPECTRUM_CHUNK = 1 << 18


def displacement(
    settings: TrackSettings,
    speed_m_s: float,
    duration_s: float,
    internal_rate_hz: float,
    delays_s: Sequence[float],
    rng: np.random.Generator,
) -> np.ndarray:
    """The displacement of :func:`irregularity`, (n_wheelsets, N + 1) in m, the same numbers.

    Parameters, errors and the method as :func:`irregularity`, which is this and the held
    velocity. What it holds is bounded for a long run: the spectrum is drawn and scaled
    :data:`SPECTRUM_CHUNK` lines at a time (the same random numbers, drawn in the same order:
    the real parts, then the imaginary ones) and each wheelset's delayed copy of it is
    transformed on its own; only the spectrum, one inverse transform and the result are in
    memory at once (about 4 + n_wheelsets times 8 bytes per internal step).
    """
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"duration_s must be a positive finite number, got {duration_s!r}")
    if not (math.isfinite(internal_rate_hz) and internal_rate_hz > 0):
        raise ValueError(
            f"internal_rate_hz must be a positive finite number, got {internal_rate_hz!r}"
        )
    if len(delays_s) == 0:
        raise ValueError("delays_s must hold one delay per wheelset, got none")
    delays = np.asarray(delays_s, dtype=float)
    if not np.all(np.isfinite(delays) & (delays >= 0)):
        raise ValueError(f"delays_s must be non-negative finite numbers, got {list(delays_s)!r}")
    f_low, f_high = band_hz(settings, speed_m_s)
    if f_high >= internal_rate_hz / 2:
        raise ValueError(
            f"internal_rate_hz ({internal_rate_hz}) must exceed twice the top of the band "
            f"({f_high:.4g} Hz = v / min_wavelength_m)"
        )
    h = 1.0 / internal_rate_hz
    n_steps = _n_steps(duration_s, internal_rate_hz)
    n_min = max(
        n_steps + 1 + math.ceil(float(delays.max()) * internal_rate_hz),
        math.ceil(MIN_PERIODS_OF_LONGEST_WAVELENGTH * internal_rate_hz / f_low),
    )
    M = sp_fft.next_fast_len(n_min, real=True)
    n_f = M // 2 + 1
    chunks = [(a, min(a + SPECTRUM_CHUNK, n_f)) for a in range(0, n_f, SPECTRUM_CHUNK)]
    state = rng.bit_generator.state
    y = np.empty((len(delays), n_steps + 1))
    for i, tau in enumerate(delays):
        # the same draws for every wheelset: the run's generator draws them once, the others
        # a copy of it from where it stood
        draw = rng if i == 0 else _generator_at(rng, state)
        Y = np.empty(n_f, dtype=complex)
        # z = a + i b with (a, b) = standard_normal((2, n_f)): the a first, then the b
        for a, b in chunks:
            Y.real[a:b] = draw.standard_normal(b - a)
        for a, b in chunks:
            f = _rfftfreq(M, h, a, b)
            # E|Y_k|² = S_y(f_k) M / (2 h); zero at DC and Nyquist, which lie outside the band
            amp = np.sqrt(displacement_psd(settings, speed_m_s, f) * M / (4.0 * h))
            Y[a:b] = amp * (Y.real[a:b] + 1j * draw.standard_normal(b - a))
            # delay τ_i: Y_k e^{−i 2π f_k τ_i}
            Y[a:b] *= np.exp(-2j * np.pi * f * tau)
        y[i] = sp_fft.irfft(Y, n=M)[: n_steps + 1]
        del Y
    return y


def _generator_at(rng: np.random.Generator, state: dict) -> np.random.Generator:
    """A generator of the same kind as ``rng`` standing at ``state``."""
    bit_generator = type(rng.bit_generator)()
    bit_generator.state = state
    return np.random.Generator(bit_generator)


def _rfftfreq(n: int, d: float, a: int, b: int) -> np.ndarray:
    """``rfftfreq(n, d)[a:b]``, without the others: ``k / (n d)``."""
    return np.arange(a, b) * (1.0 / (n * d))


def held_velocity(
    displacement_m: np.ndarray, internal_rate_hz: float, a: int, b: int
) -> np.ndarray:
    """The track velocity held over the internal steps ``a <= j < b``, ``(y[j+1] − y[j]) / h``.

    Parameters
    ----------
    displacement_m : (n_wheelsets, N + 1) y_t in m (:func:`displacement`).
    internal_rate_hz : 1/h in Hz.
    a, b : steps, ``0 <= a <= b <= N``.

    Returns
    -------
    (n_wheelsets, b − a) in m/s; pieces of the grid give the numbers of the whole.
    """
    y = displacement_m
    return (y[:, a + 1 : b + 1] - y[:, a:b]) * internal_rate_hz


def curve_profile(
    curve: CurveSettings, speed_m_s: float, t_s: np.ndarray, delay_s: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Curvature and cant seen by a wheelset on the straight–transition–curve layout.

    Parameters
    ----------
    curve : radius R (m), cant θc (rad), straight and transition lengths (m).
    speed_m_s : v, forward speed in m/s.
    t_s : times in s, any shape.
    delay_s : τ ≥ 0, the wheelset is at track position ``s = v (t − τ)``.

    Returns
    -------
    curvature_1_m, cant_rad : np.ndarray
        Same shape as ``t_s``.

    Raises
    ------
    ValueError
        If ``speed_m_s`` is not positive or ``delay_s`` is negative or not finite.

    Notes
    -----
    With ``r(s) = clip((s − straight_m) / transition_m, 0, 1)`` (a step at ``straight_m`` if
    ``transition_m`` is 0): curvature ``r(s) / R`` (clothoid: curvature linear in length) and
    cant ``r(s) θc`` (linear ramp). Straight for ``s < straight_m``, including s < 0.
    """
    if not (math.isfinite(speed_m_s) and speed_m_s > 0):
        raise ValueError(f"speed_m_s must be a positive finite number, got {speed_m_s!r}")
    if not (math.isfinite(delay_s) and delay_s >= 0):
        raise ValueError(f"delay_s must be a non-negative finite number, got {delay_s!r}")
    # s = v (t − τ)
    s = speed_m_s * (np.asarray(t_s, dtype=float) - delay_s)
    if curve.transition_m > 0:
        ramp = np.clip((s - curve.straight_m) / curve.transition_m, 0.0, 1.0)
    else:
        ramp = (s >= curve.straight_m).astype(float)
    return ramp / curve.radius_m, ramp * curve.cant_rad


def straight_profile(t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Curvature (1/m) and cant (rad) of straight level track: zeros shaped like ``t_s``."""
    t = np.asarray(t_s, dtype=float)
    return np.zeros(t.shape), np.zeros(t.shape)
