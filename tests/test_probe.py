"""The probing torque (railsim.probe): its signals against their closed-form properties, its
place in the loop (added before the actuator, the same in both loops, recorded as applied),
the command line, and a short probing run where LSE moves toward the truth."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

import estimators
from railsim import faults as F
from railsim import probe as P
from railsim.cli import main
from railsim.controllers import make_controller
from railsim.params import (
    NOMINAL_CONTACT,
    ProbeSettings,
    RunSettings,
    SensorNoise,
    TrackSettings,
)
from railsim.recording import read_log, read_metadata
from railsim.run import record_run, settings_dict, settings_from_dict
from railsim.simulate import simulate
from railsim.topics import PROBE

FS = 300.0
DOC = Path(__file__).resolve().parents[1] / "docs" / "log-format.md"


# --- the signals ----------------------------------------------------------------------------


@pytest.mark.parametrize("bits", [3, 5, 8, 10, 12])
def test_mls_is_maximal_length_with_the_two_valued_autocorrelation(bits):
    """An m-sequence: 2^(n−1) ones per period and, as ±1, autocorrelation L at lag 0 and −1 at
    every other lag (no shorter period)."""
    a = P.mls(bits)
    L = 2**bits - 1
    assert a.shape == (L,) and int(a.sum()) == 2 ** (bits - 1)
    s = 1.0 - 2.0 * a
    # circular autocorrelation by FFT
    r = np.fft.ifft(np.abs(np.fft.fft(s)) ** 2).real
    np.testing.assert_allclose(r[0], L)
    np.testing.assert_allclose(r[1:], -1.0, atol=1e-9)


def test_prbs_levels_clock_and_period():
    probe = ProbeSettings("prbs", 1500.0, clock_s=0.02, register_bits=7)
    table = P.period_table(probe, FS)
    clock = P.clock_samples(probe, FS)
    assert clock == 6 and len(table) == clock * 127
    assert set(np.unique(table)) == {-1500.0, 1500.0}
    # held for whole clock periods: every level change falls on the clock grid
    changes = np.flatnonzero(np.diff(table)) + 1
    assert changes.size and np.all(changes % clock == 0)
    signal = P.ProbeSignal(probe, FS, n_inputs=2, seed=3)
    n = len(table)
    whole = signal.block(0, 3 * n)
    np.testing.assert_array_equal(whole[:n], whole[n : 2 * n])
    np.testing.assert_array_equal(whole[:n], whole[2 * n :])


def test_multisine_peak_is_the_amplitude_and_its_power_lies_on_the_band_lines():
    probe = ProbeSettings("multisine", 800.0, band_low_hz=1.0, band_high_hz=20.0, period_s=4.0)
    table = P.period_table(probe, FS)
    P_, bins = P.multisine_lines(probe, FS)
    assert len(table) == P_ == 1200
    assert np.abs(table).max() == pytest.approx(800.0, rel=1e-12)
    # lines every fs / P = 0.25 Hz from 1 to 20 Hz
    np.testing.assert_array_equal(bins, np.arange(4, 81))
    spectrum = np.abs(np.fft.rfft(table))
    in_band = np.zeros(spectrum.size, dtype=bool)
    in_band[bins] = True
    assert spectrum[~in_band].max() < 1e-9 * spectrum[in_band].max()
    # equal amplitudes on every line
    np.testing.assert_allclose(spectrum[in_band], spectrum[in_band][0], rtol=1e-9)
    # Schroeder's phases keep the crest factor (peak / rms) far below equal phases' √(2F)
    crest = np.abs(table).max() / np.sqrt(np.mean(table**2))
    assert crest < 2.5 < np.sqrt(2 * len(bins))


def test_a_band_without_a_line_is_refused():
    probe = ProbeSettings("multisine", 100.0, band_low_hz=149.99, band_high_hz=149.995)
    with pytest.raises(ValueError, match="holds no line"):
        P.period_table(probe, FS)


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"kind": "sine"}, "kind"),
        ({"amplitude_N_m": -1.0}, "amplitude_N_m"),
        ({"clock_s": 0.0}, "clock_s"),
        ({"register_bits": 40}, "register_bits"),
        ({"band_low_hz": 30.0}, "band_low_hz"),
        ({"seed_offset": -2}, "seed_offset"),
    ],
)
def test_probe_settings_name_a_bad_value(change, match):
    with pytest.raises(ValueError, match=match):
        dataclasses.replace(ProbeSettings("prbs", 100.0), **change)


@pytest.mark.parametrize("kind", ["prbs", "multisine"])
def test_the_signal_is_fixed_by_the_seed_and_any_stretch_is_the_whole_runs(kind):
    probe = ProbeSettings(kind, 1000.0)
    a = P.ProbeSignal(probe, FS, 2, seed=5).block(0, 4000)
    np.testing.assert_array_equal(a, P.ProbeSignal(probe, FS, 2, seed=5).block(0, 4000))
    other_seed = P.ProbeSignal(probe, FS, 2, seed=6).block(0, 4000)
    other_offset = P.ProbeSignal(dataclasses.replace(probe, seed_offset=1), FS, 2, 5)
    assert not np.array_equal(a, other_seed)
    assert not np.array_equal(a, other_offset.block(0, 4000))
    # the two wheelsets get different stretches of the period
    assert not np.array_equal(a[:, 0], a[:, 1])
    signal = P.ProbeSignal(probe, FS, 2, seed=5)
    pieces = [signal.block(k, min(k + 777, 4000)) for k in range(0, 4000, 777)]
    np.testing.assert_array_equal(np.concatenate(pieces), a)


# --- the probe in the loop -----------------------------------------------------------------


def _run(probe=None, **changes):
    settings = RunSettings(duration_s=3.0, seed=4, probe=probe, **changes)
    return simulate(settings, make_controller("oracle"))


def test_a_zero_probe_changes_nothing_and_the_probe_adds_by_superposition():
    """The plant and the oracle's law are linear and the probe draws from its own stream: the
    run with a probe is the run without it plus the probe's response from rest with no track
    and no noise."""
    probe = ProbeSettings("prbs", 2000.0)
    plain = _run()
    zero = _run(ProbeSettings("prbs", 0.0))
    np.testing.assert_array_equal(zero.x, plain.x)
    np.testing.assert_array_equal(zero.u, plain.u)
    probed = _run(probe)
    alone = _run(probe, track_settings=TrackSettings(roughness_m=0.0), noise=SensorNoise.none())
    scale = np.abs(alone.x).max(axis=0)
    # the probe moves every wheelset state (not the track's, the last)
    assert np.all(scale[:4] > 0.0)
    np.testing.assert_allclose(probed.x - plain.x, alone.x, rtol=0, atol=1e-9 * scale.max())
    np.testing.assert_allclose(probed.u - plain.u, alone.u, rtol=0, atol=1e-9 * 2000.0)


@pytest.mark.parametrize("model", [1, 2])
def test_the_compiled_loop_equals_the_python_loop_with_a_probe(model):
    settings = RunSettings(
        model=model,
        duration_s=2.0,
        seed=1,
        block_s=0.3,
        probe=ProbeSettings("multisine" if model == 2 else "prbs", 1500.0),
        faults=(F.TorqueSaturation("torque", 2500.0, 0.5, 1.5),),
    )
    fast = simulate(settings, make_controller("oracle"))
    slow = simulate(settings, make_controller("oracle"), fast=False)
    for name in ("x", "z", "u", "u_command", "probe"):
        np.testing.assert_array_equal(getattr(fast, name), getattr(slow, name), err_msg=name)
    np.testing.assert_array_equal(fast.fault_samples, slow.fault_samples)
    expected = P.probe_signal(settings).block(0, settings.n_samples)
    np.testing.assert_array_equal(fast.probe, expected)


def test_a_saturation_clips_the_command_with_the_probe_in_it():
    limit = 1800.0
    run = _run(ProbeSettings("prbs", 2000.0), faults=(F.TorqueSaturation("front.torque", limit),))
    assert np.abs(run.u).max() == limit
    # the command is the controller's plus the probe: beyond the limit where the probe is
    assert np.abs(run.u_command).max() > limit
    inside = np.abs(run.u_command) <= limit
    np.testing.assert_array_equal(run.u[inside], run.u_command[inside])


def test_the_recorded_probe_is_what_was_applied(tmp_path):
    settings = RunSettings(model=2, duration_s=2.0, seed=7, probe=ProbeSettings("prbs", 900.0))
    out = tmp_path / "probe.mcap"
    run = record_run(settings, make_controller("oracle"), out, controller_name="oracle")
    expected = P.probe_signal(settings).block(0, settings.n_samples)
    log = read_log(out)
    for i, ws in enumerate(settings.wheelsets):
        data = log[PROBE.topic(ws)]
        np.testing.assert_array_equal(data.t_ns, run.t_ns)
        np.testing.assert_array_equal(data.columns["probe_torque_N_m"], expected[:, i])
    meta = read_metadata(out)["run"]
    assert meta["probe.kind"] == "prbs" and float(meta["probe.amplitude_N_m"]) == 900.0
    # the configuration read back is the run's
    assert settings_from_dict(json.loads(json.dumps(settings_dict(settings)))) == settings
    # a run without a probe has no probe topic
    plain = tmp_path / "plain.mcap"
    record_run(RunSettings(duration_s=0.5), make_controller("oracle"), plain, controller_name="o")
    assert PROBE.topic("front") not in read_log(plain)


def test_the_log_format_doc_lists_the_probe_topic():
    text = DOC.read_text()
    section = text[text.index("### Probing torque") :]
    row = next(line for line in section.splitlines() if line.startswith("| `/W/"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[0] == f"`{PROBE.topic('W')}`"
    assert cells[1] == ", ".join(f"`{f}`" for f in PROBE.fields)
    assert cells[2] == "N·m"


# --- the command line ----------------------------------------------------------------------


@pytest.mark.parametrize(
    "value", ["prbs", "prbs:", "prbs:abc", "sine:100", "prbs:-1", "prbs:inf", ":200"]
)
def test_a_bad_probe_is_a_one_line_usage_error(tmp_path, capsys, value):
    out = tmp_path / "x.mcap"
    assert main(["simulate", "--probe", value, "--duration", "0.5", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--probe" in err and repr(value) in err
    assert not out.exists()


def test_a_probe_band_without_a_line_names_the_option(tmp_path, capsys):
    out = tmp_path / "x.mcap"
    argv = ["simulate", "--probe", "multisine:100", "--duration", "0.5", "--out", str(out)]
    argv += ["--param", "probe.band_high_hz=149.995", "--param", "probe.band_low_hz=149.99"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: --probe:") and "holds no line" in err


def test_simulate_probe_records_the_probe(tmp_path):
    out = tmp_path / "p.mcap"
    argv = ["simulate", "--probe", "multisine:700", "--duration", "1", "--quiet"]
    assert main([*argv, "--out", str(out)]) == 0
    values = read_log(out)[PROBE.topic("front")].columns["probe_torque_N_m"]
    assert 0 < np.abs(values).max() <= 700.0


# --- identification ------------------------------------------------------------------------


def _lse_at_end_of_first_segment(settings: RunSettings) -> tuple[float, float, float, float]:
    """(f̂_wheel, λ̂, f_wheel, λ) of LSE (μ = 0.99/s) at the last sample of Variation A's first
    segment (the first quarter of the run)."""
    run = simulate(settings, make_controller("oracle"))
    est = estimators.create("lse", vehicle=settings.vehicle, sample_rate_hz=FS, forgetting=0.99)
    out = est.update_many(run.measured("front")[:, 2], run.u[:, 0])
    k = settings.n_samples // 4 - 1
    assert run.truth[k, 0, 0] == run.truth[0, 0, 0]  # still the first segment
    return out.f_wheel_hat_N[k], out.conicity_hat[k], run.truth[k, 0, 0], run.truth[k, 0, 2]


def test_a_short_probing_run_moves_lse_toward_the_truth():
    """10 s, no track, default sensor noise, the oracle loop (the wheelset is unstable without
    one): with a ±2000 N m PRBS, LSE from the nominal guess (7.5 MN, 0.275) moves toward the
    first segment's truth (10 MN, 0.15) within its 2.5 s; without the probe it moves away."""
    quiet = RunSettings(duration_s=10.0, seed=2, track_settings=TrackSettings(roughness_m=0.0))
    f0, lam0 = NOMINAL_CONTACT.f11_N, NOMINAL_CONTACT.conicity
    f, lam, f_true, lam_true = _lse_at_end_of_first_segment(
        dataclasses.replace(quiet, probe=ProbeSettings("prbs", 2000.0))
    )
    assert abs(f - f_true) < 0.75 * abs(f0 - f_true)
    assert abs(lam - lam_true) < 0.25 * abs(lam0 - lam_true)
    f, lam, _, _ = _lse_at_end_of_first_segment(quiet)
    assert abs(f - f_true) > abs(f0 - f_true) and abs(lam - lam_true) > abs(lam0 - lam_true)
