"""Probing torques: persistently exciting signals added to the controller's command.

Why
---
The estimators identify (f11, f22, λ) from the yaw rate and the torque alone (Eq. 9, 10). In
closed loop on a rough track the torque is the LQR's answer to the track, whose moment enters
the yaw equation as the torque does (``docs/assumptions.md`` 4): the regression then has an
equation error as large as its signal and the estimates leave the truth
(``docs/estimators.md`` section 9). A torque the loop does not compute from the state, known
and rich in frequency, restores the excitation: :class:`~railsim.params.ProbeSettings` adds
one to the command of every wheelset, before the actuator (a saturation still clips the sum).

Design
------
Both kinds are periodic on the sample grid, one period of P samples held in a table, and the
signal of wheelset r at sample k is ``table[(k + s_r) mod P]``. The start points ``s_r`` come
from their own random stream, ``SeedSequence(seed, spawn_key=(PROBE_STREAM, seed_offset))``,
so a probe changes none of the run's other random numbers (track, sensor noise, faults) and a
probe of amplitude 0 gives the run without one. Any stretch of samples is formed on its own,
with the numbers of the whole run: the simulator forms the probe block by block and hands the
same array to its compiled and its Python loop.

* **PRBS**: a maximal-length sequence (m-sequence) of an n-bit linear feedback shift register,
  ``a_k = a_(k−t1) ⊕ a_(k−t2) ⊕ …`` with the taps of a primitive polynomial (:data:`TAPS`),
  period L = 2ⁿ − 1, mapped to ``+A`` (bit 1) and ``−A`` (bit 0) and each bit held for one
  clock period of c samples (P = c L). Its power is A² at every sample, its spectrum is that
  of a random telegraph signal, flat within 3 dB up to about 0.44/clock, and its
  autocorrelation over a period is A² at lag 0 and −A²/L at every other multiple of the clock.
* **Multisine**: ``Σ_i cos(2π f_i t + φ_i)`` over the lines ``f_i = i fs / P`` of the band,
  with Schroeder's phases ``φ_i = −π i (i − 1) / F`` (i = 1 … F, the F lines in the band),
  which keep the crest factor low (about 1.7 for a flat spectrum instead of √(2F) for equal
  phases); scaled so that its largest sample over a period is A. Its power lies exactly on
  the F lines: the band (0.5 to 25 Hz by default) covers the body modes of Model 2 (about
  0.6 Hz), the lateral suspension mode (about 2 Hz) and the kinematic (hunting) mode of the
  wheelset (5 to 17 Hz over the paper's ranges at 83 m/s).

References
----------
Ljung, *System Identification: Theory for the User*, 2nd ed., section 13.3 (PRBS, multisines,
persistent excitation). Schroeder, "Synthesis of low-peak-factor signals and binary sequences
with low autocorrelation", IEEE Trans. Inf. Theory 16 (1970) 85–89. Taps: Alfke, "Efficient
shift registers, LFSR counters, and long pseudo-random sequence generators", Xilinx XAPP 052
(1996), table 3.
"""

from __future__ import annotations

import math

import numpy as np

from railsim.params import ProbeSettings, RunSettings

#: The spawn key of the probe's random stream (the faults' is
#: :data:`railsim.faults.FAULT_STREAM`, 1).
PROBE_STREAM = 2

#: Register length n -> taps (t1, t2, ...) of a primitive polynomial (XAPP 052, table 3).
TAPS: dict[int, tuple[int, ...]] = {
    2: (2, 1),
    3: (3, 2),
    4: (4, 3),
    5: (5, 3),
    6: (6, 5),
    7: (7, 6),
    8: (8, 6, 5, 4),
    9: (9, 5),
    10: (10, 7),
    11: (11, 9),
    12: (12, 6, 4, 1),
    13: (13, 4, 3, 1),
    14: (14, 5, 3, 1),
    15: (15, 14),
    16: (16, 15, 13, 4),
    17: (17, 14),
    18: (18, 11),
    19: (19, 6, 2, 1),
    20: (20, 17),
}


def mls(bits: int) -> np.ndarray:
    """One period of the maximal-length sequence of an n-bit register, (2ⁿ − 1,) of 0 and 1.

    ``a_k = ⊕_t a_(k−t)`` over the taps of :data:`TAPS`, started from n ones.

    Raises
    ------
    ValueError
        If there are no taps for ``bits``.
    """
    if bits not in TAPS:
        raise ValueError(
            f"no maximal-length taps for a {bits}-bit register (have {min(TAPS)}-{max(TAPS)})"
        )
    length = 2**bits - 1
    a = np.ones(length + bits, dtype=np.uint8)
    taps = TAPS[bits]
    for k in range(bits, length + bits):
        # a_k = a_(k−t1) ⊕ a_(k−t2) ⊕ …
        v = 0
        for t in taps:
            v ^= int(a[k - t])
        a[k] = v
    return a[bits:]


def clock_samples(probe: ProbeSettings, sample_rate_hz: float) -> int:
    """The PRBS clock period in samples, ``round(clock_s · fs)``, at least 1."""
    return max(1, round(probe.clock_s * sample_rate_hz))


def multisine_lines(probe: ProbeSettings, sample_rate_hz: float) -> tuple[int, np.ndarray]:
    """(P, i): the multisine period in samples and the DFT bins ``i`` of its lines in the band,
    ``band_low_hz <= i fs / P <= band_high_hz`` and below fs / 2.

    Raises
    ------
    ValueError
        If the band holds no line (below the period's resolution or above Nyquist).
    """
    P = max(2, round(probe.period_s * sample_rate_hz))
    lo = math.ceil(probe.band_low_hz * P / sample_rate_hz - 1e-9)
    hi = math.floor(probe.band_high_hz * P / sample_rate_hz + 1e-9)
    hi = min(hi, (P - 1) // 2)  # strictly below Nyquist
    bins = np.arange(max(lo, 1), hi + 1)
    if bins.size == 0:
        raise ValueError(
            f"ProbeSettings band {probe.band_low_hz:g}-{probe.band_high_hz:g} Hz holds no line "
            f"of a {P}-sample period at {sample_rate_hz:g} Hz (resolution {sample_rate_hz / P:g} "
            f"Hz, Nyquist {sample_rate_hz / 2:g} Hz)"
        )
    return P, bins


def period_table(probe: ProbeSettings, sample_rate_hz: float) -> np.ndarray:
    """One period of the probe's signal on the sample grid, (P,) N m."""
    A = probe.amplitude_N_m
    if probe.kind == "prbs":
        # ±A, each bit held for one clock period
        levels = np.where(mls(probe.register_bits) == 1, A, -A)
        return np.repeat(levels, clock_samples(probe, sample_rate_hz))
    P, bins = multisine_lines(probe, sample_rate_hz)
    F = len(bins)
    i = np.arange(1, F + 1)
    phi = -np.pi * i * (i - 1) / F  # Schroeder's phases
    k = np.arange(P)
    # Σ_i cos(2π bins_i k / P + φ_i), the phase reduced mod P in integers so it stays exact
    s = np.cos(2.0 * np.pi * ((bins[:, None] * k[None, :]) % P) / P + phi[:, None]).sum(axis=0)
    peak = np.abs(s).max()
    return s * (A / peak) if A > 0 else np.zeros(P)


class ProbeSignal:
    """The probing torque of one run, formed for any stretch of samples.

    Parameters
    ----------
    probe : the signal's settings.
    sample_rate_hz : fs, the rate the torque is held at.
    n_inputs : torques (wheelsets) to probe; each gets its own start point in the period.
    seed : the run's seed.
    """

    def __init__(
        self, probe: ProbeSettings, sample_rate_hz: float, n_inputs: int, seed: int
    ) -> None:
        self.probe = probe
        self.table = period_table(probe, sample_rate_hz)
        rng = np.random.default_rng(
            np.random.SeedSequence(seed, spawn_key=(PROBE_STREAM, probe.seed_offset))
        )
        self.shifts = rng.integers(0, len(self.table), size=n_inputs)

    @property
    def period_samples(self) -> int:
        """P, the samples of one period."""
        return len(self.table)

    def block(self, a: int, b: int) -> np.ndarray:
        """(b − a, n_inputs) torque of the samples ``a <= k < b``, N m."""
        k = np.arange(a, b, dtype=np.int64)[:, None] + self.shifts[None, :]
        return self.table[k % len(self.table)]


def probe_signal(settings: RunSettings) -> ProbeSignal | None:
    """The probing torque of a run (one per wheelset), or None for a run without a probe.

    Raises
    ------
    ValueError
        If the multisine band holds no line at the run's rate (:func:`multisine_lines`).
    """
    if settings.probe is None:
        return None
    return ProbeSignal(
        settings.probe, settings.sample_rate_hz, len(settings.wheelsets), settings.seed
    )
