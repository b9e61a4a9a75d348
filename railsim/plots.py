"""Figures of the plant's inputs: the true-parameter profiles (Figure 3) and the track PSD.

matplotlib is imported inside each function, with the non-interactive Agg backend, so
importing this module costs nothing. ``python -m railsim.plots [OUT_DIR]`` rewrites the
figures of ``docs/`` (default ``docs/figures``).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

from railsim import scenarios, track
from railsim.params import CONICITY_RANGE, F_WHEEL_RANGE_N, PAPER_SPEED_M_S, TrackSettings


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_scenarios(path: str | Path, duration_s: float = 120.0) -> None:
    """Figure 3: f_wheel (MN) and λ against time for (a) Variation A and (b) Variation B.

    Parameters
    ----------
    path : output image file (format from its suffix).
    duration_s : run length in s the normalised profiles are stretched to.
    """
    plt = _pyplot()
    t = np.linspace(0.0, duration_s, 4001)
    fig, axes = plt.subplots(2, 2, figsize=(10, 6), sharex=True, constrained_layout=True)
    for col, (variation, title) in enumerate(
        (("A", "(a) Variation A: steps"), ("B", "(b) Variation B: slow drift"))
    ):
        f_wheel, conicity = scenarios.contact_profile(variation, t, duration_s)
        ax_f, ax_l = axes[0, col], axes[1, col]
        ax_f.plot(t, f_wheel / 1e6, color="C0")
        ax_l.plot(t, conicity, color="C1")
        for ax, (low, high) in ((ax_f, np.divide(F_WHEEL_RANGE_N, 1e6)), (ax_l, CONICITY_RANGE)):
            ax.axhspan(low, high, color="0.93", zorder=0, label="range stated in the paper")
            ax.set_ylim(low - 0.08 * (high - low), high + 0.08 * (high - low))
            for t_step in scenarios.step_times(variation, duration_s):
                ax.axvline(t_step, color="0.6", linestyle=":", linewidth=0.8)
            ax.grid(True, alpha=0.3)
        ax_f.set_title(title)
        ax_f.set_ylabel(r"$f_{wheel} = f_{11} = f_{22}$ (MN)")
        ax_l.set_ylabel(r"conicity $\lambda$ (–)")
        ax_l.set_xlabel("time t (s)")
        ax_l.set_xlim(0.0, duration_s)
    axes[0, 0].legend(loc="upper right", fontsize=8)
    fig.suptitle(f"True contact parameters (reconstruction of Figure 3), {duration_s:g} s run")
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_track_psd(
    path: str | Path,
    settings: TrackSettings,
    speed_m_s: float,
    seed: int,
    duration_s: float = 120.0,
    internal_rate_hz: float = 3000.0,
) -> None:
    """Welch PSD of one synthesised irregularity against the target, log-log.

    Left: the held track velocity against :func:`railsim.track.velocity_psd`; right: the
    displacement against :func:`railsim.track.displacement_psd`.

    Parameters
    ----------
    path : output image file.
    settings : irregularity settings.
    speed_m_s : v in m/s.
    seed : seed of the generator the realisation is drawn from.
    duration_s : length of the realisation in s.
    internal_rate_hz : rate of the grid in Hz (the simulator's default is 3 kHz).
    """
    from scipy import signal

    plt = _pyplot()
    irr = track.irregularity(
        settings, speed_m_s, duration_s, internal_rate_hz, (0.0,), np.random.default_rng(seed)
    )
    f_low, f_high = track.band_hz(settings, speed_m_s)
    # segments long enough to put four Welch bins below the band's lower edge
    nperseg = 2 ** math.ceil(math.log2(4.0 * internal_rate_hz / f_low))
    signals = (
        ("velocity", irr.velocity_m_s[0], track.velocity_psd, "(m/s)²/Hz", "m/s"),
        ("displacement", irr.displacement_m[0], track.displacement_psd, "m²/Hz", "mm"),
    )
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5), constrained_layout=True)
    for ax, (name, x, target_psd, unit, rms_unit) in zip(axes, signals, strict=True):
        f, p = signal.welch(x, fs=internal_rate_hz, nperseg=min(nperseg, x.size))
        f_target = np.geomspace(f_low, f_high, 400)
        target = target_psd(settings, speed_m_s, f_target)
        rms = float(np.sqrt(np.mean(x**2)))
        target_rms = float(np.sqrt(np.trapezoid(target, f_target)))
        scale = 1e3 if rms_unit == "mm" else 1.0
        ax.loglog(
            f[1:],
            p[1:],
            color="C0",
            linewidth=0.8,
            label=f"Welch, seed {seed} (rms {rms * scale:.4g} {rms_unit})",
        )
        ax.loglog(
            f_target,
            target,
            "k--",
            linewidth=1.5,
            label=f"target (rms {target_rms * scale:.4g} {rms_unit})",
        )
        for edge in (f_low, f_high):
            ax.axvline(edge, color="0.6", linestyle=":", linewidth=0.8)
        ax.set_ylim(target.min() * 1e-4, target.max() * 30)
        ax.set_xlim(f[1], internal_rate_hz / 2)
        ax.set_xlabel("frequency f (Hz)")
        ax.set_ylabel(f"one-sided PSD ({unit})")
        ax.set_title(f"track lateral {name}")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(loc="lower left", fontsize=8)
    fig.suptitle(
        f"Track irregularity, psd_form={settings.psd_form!r}, A = {settings.roughness_m:g} m, "
        f"v = {speed_m_s:g} m/s, "
        f"band {settings.min_wavelength_m:g}–{settings.max_wavelength_m:g} m "
        f"({f_low:.3g}–{f_high:.3g} Hz), {duration_s:g} s at {internal_rate_hz:g} Hz"
    )
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(out_dir: str | Path = "docs/figures") -> None:
    """Write ``scenarios.png`` and ``track_psd.png`` (defaults, 83 m/s, seed 0) to ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    plot_scenarios(out / "scenarios.png")
    plot_track_psd(out / "track_psd.png", TrackSettings(), PAPER_SPEED_M_S, seed=0)


if __name__ == "__main__":
    main(*sys.argv[1:])
