"""Recording block by block: the same log and numbers as a run that keeps every sample."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy import fft as sp_fft
from threadpoolctl import threadpool_limits

from railsim import faults as F
from railsim import simulate as S
from railsim import track
from railsim.controllers import make_controller
from railsim.models import build_model
from railsim.params import ContactParams, RunSettings
from railsim.recording import read_log
from railsim.run import record_run, summary

SETTINGS = RunSettings(model=2)
V, TAU = SETTINGS.vehicle.speed_m_s, SETTINGS.vehicle.rear_delay_s


def _whole_run_displacement(duration_s, rate, delays, rng):
    """The spectral synthesis in one piece: every line drawn at once, one transform."""
    s, h = SETTINGS.track_settings, 1.0 / rate
    n_steps = track._n_steps(duration_s, rate)
    f_low, _ = track.band_hz(s, V)
    n_min = max(
        n_steps + 1 + math.ceil(max(delays) * rate),
        math.ceil(track.MIN_PERIODS_OF_LONGEST_WAVELENGTH * rate / f_low),
    )
    M = sp_fft.next_fast_len(n_min, real=True)
    f = sp_fft.rfftfreq(M, h)
    z = rng.standard_normal((2, f.size))
    Y = np.sqrt(track.displacement_psd(s, V, f) * M / (4.0 * h)) * (z[0] + 1j * z[1])
    Y_i = Y[None, :] * np.exp(-2j * np.pi * f[None, :] * np.asarray(delays)[:, None])
    return sp_fft.irfft(Y_i, n=M, axis=-1)[:, : n_steps + 1]


@pytest.mark.parametrize("delays", [(0.0,), (0.0, TAU)])
def test_the_track_in_pieces_is_the_whole_run_synthesis(monkeypatch, delays):
    monkeypatch.setattr(track, "SPECTRUM_CHUNK", 1000)  # many pieces of a short run
    a, b = np.random.default_rng(4), np.random.default_rng(4)
    whole = _whole_run_displacement(30.0, 3000.0, delays, a)
    y = track.displacement(SETTINGS.track_settings, V, 30.0, 3000.0, delays, b)
    np.testing.assert_array_equal(y, whole)
    assert a.standard_normal() == b.standard_normal()  # the run's generator drew as many
    velocity = np.diff(whole, axis=-1) * 3000.0
    edges = [0, 7, 3000, 3001, 45_000, y.shape[1] - 1]
    pieces = [
        track.held_velocity(y, 3000.0, i, j) for i, j in zip(edges[:-1], edges[1:], strict=True)
    ]
    np.testing.assert_array_equal(np.hstack(pieces), velocity)


@pytest.mark.parametrize("model", [1, 2])
def test_the_exogenous_response_in_pieces_has_the_bits_of_the_whole_segment(model):
    contacts = (ContactParams(8e6, 8e6, 0.2),) * model
    seg = S.discretise(build_model(model, SETTINGS.vehicle, contacts), 1 / 3000, 10)
    K = 3 * S.EXO_ROWS + 301  # an odd number of samples, as a segment may have
    n_exo = 1 if model == 1 else 6
    e = np.random.default_rng(1).standard_normal((K * 10, n_exo))
    # with one BLAS thread, as simulate() runs (a threaded product splits its rows otherwise)
    with threadpool_limits(limits=1, user_api="blas"):
        whole = S.exogenous_response(seg, e, 10)
        pieces = [
            S.exogenous_response(seg, e[c * 10 : min(c + S.EXO_ROWS, K) * 10], 10)
            for c in range(0, K, S.EXO_ROWS)
        ]
    np.testing.assert_array_equal(np.vstack(pieces), whole)


CASES = {
    "model 1, faults": (
        RunSettings(
            model=1,
            duration_s=4.0,
            seed=3,
            block_s=0.7,
            faults=(
                F.Dropout("front.yaw_rate", 1.0, 1.5),
                F.Spikes("front.lateral_displacement", 2.0, 1e-3),
                F.Stuck("front.yaw_angle", 2.0, 3.0),
                F.TorqueSaturation("torque", 1.5e4),
            ),
        ),
        "oracle",
    ),
    "model 2, straight, drift": (RunSettings(model=2, variation="B", duration_s=4.0), "oracle"),
    "model 2, curved, faults": (
        RunSettings(
            model=2,
            track="curved",
            duration_s=4.0,
            seed=7,
            faults=(F.Dropout("rear.yaw_rate", 2.0, 2.4), F.TorqueSaturation("front.torque", 2e4)),
        ),
        "nominal",
    ),
    "model 2, curved, self-tuning": (
        RunSettings(model=2, track="curved", duration_s=3.0, seed=2),
        "self-tuning",
    ),
}


@pytest.mark.parametrize("case", CASES)
def test_a_streamed_recording_is_the_recording_of_the_kept_run(tmp_path, case):
    settings, name = CASES[case]
    streamed, kept = tmp_path / "streamed.mcap", tmp_path / "kept.mcap"
    s = record_run(settings, make_controller(name), streamed, controller_name=name, keep="summary")
    k = record_run(settings, make_controller(name), kept, controller_name=name, keep="all")
    assert streamed.read_bytes() == kept.read_bytes()
    assert (
        not s.has_samples
        and k.has_samples
        and [e.t_s for e in s.events] == [e.t_s for e in k.events]
    )
    np.testing.assert_array_equal(s.fault_samples, k.fault_samples)
    log = read_log(streamed)
    columns = dict(S.topic_columns(settings, k.channels, k.samples))
    assert set(columns) <= set(log)
    for topic, fields in columns.items():
        np.testing.assert_array_equal(log[topic].t_ns, k.t_ns)
        for field, values in fields.items():
            np.testing.assert_array_equal(log[topic].columns[field], values, err_msg=topic)


def test_the_noise_drawn_block_by_block_is_the_whole_run_draw():
    """A run with a fault that changes nothing draws its noise in one piece."""
    quiet = RunSettings(model=2, duration_s=3.0, seed=8, block_s=0.4)
    whole = dataclasses.replace(quiet, faults=(F.TorqueSaturation("torque", 1e12),))
    a = S.simulate(quiet, make_controller("oracle"))
    b = S.simulate(whole, make_controller("oracle"))
    for name in ("x", "z", "u"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


def test_a_summary_run_refuses_its_arrays_and_summarises_the_kept_one():
    settings = RunSettings(model=2, duration_s=3.0, faults=(F.Dropout("body.yaw_rate", 1.0, 2.0),))
    brief = S.simulate(settings, make_controller("oracle"), keep="summary")
    full = S.simulate(settings, make_controller("oracle"))
    refused = (
        lambda r: r.x,
        lambda r: r.records,
        lambda r: r.state("front"),
        S.RunResult.to_polars,
    )
    for access in refused:
        with pytest.raises(S.NotKeptError, match="kept only its summary.*keep='all'"):
            access(brief)
    assert len(brief.t_ns) == settings.n_samples
    with pytest.raises(ValueError, match="keep must be one of"):
        S.simulate(settings, make_controller("oracle"), keep="none")
    for topic, fields in S.topic_columns(settings, full.channels, full.samples):
        for field, v in fields.items():
            st = brief.stats[topic][field]
            ok = v[~np.isnan(v)]
            assert (st.count, st.min, st.max) == (len(ok), ok.min(), ok.max())
            assert st.mean == pytest.approx(ok.mean(), rel=1e-9, abs=1e-300)
            assert st.rms == pytest.approx(np.sqrt(np.mean(ok**2)), rel=1e-9)
    assert brief.stats["/body/states"]["yaw_rate_rad_s"].count == settings.n_samples - 300
    for ws in settings.wheelsets:
        s = full.state(ws)
        expected = {
            f"{ws}_rms_lateral_displacement_mm": np.sqrt(np.mean(s[:, 1] ** 2)) * 1e3,
            f"{ws}_rms_yaw_angle_mrad": np.sqrt(np.mean(s[:, 3] ** 2)) * 1e3,
            f"{ws}_peak_torque_kN_m": np.max(np.abs(full.u[:, full.wheelset_index(ws)])) / 1e3,
        }
        got = summary(brief)
        for key, value in expected.items():
            assert got[key] == pytest.approx(value, rel=1e-12)
