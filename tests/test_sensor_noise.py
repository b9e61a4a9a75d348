"""Noise the estimator is told about: the sensors' noise of the run (closed loop) or of the
log's configuration (replay) reaches an estimator whose factory declares ``sensor_noise``."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import polars as pl
import pytest

from estimators import registry
from estimators.lanes import EstimatorBank
from railsim.controllers import make_controller
from railsim.params import RunSettings, SensorNoise, VehicleParams
from railsim.run import record_run
from railsim.simulate import simulate
from replay.engine import Replayer, ReplaySettings
from replay.reader import read_streams
from replay.run import TABLE_METADATA_KEY, Outputs, replay_log

NOISY = SensorNoise.scaled(3.0)


@pytest.fixture(scope="module")
def noisy_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("noise") / "noisy.mcap"
    s = RunSettings(model=1, duration_s=40.0, seed=100, noise=NOISY)
    record_run(s, make_controller("oracle"), path, controller_name="oracle")
    return path


def test_the_closed_loop_tells_the_ekf_the_run_s_sensor_noise():
    s = RunSettings(model=1, duration_s=1.0, seed=1, noise=NOISY)
    c = make_controller("self-tuning", estimator="ekf")
    simulate(s, c)
    assert c.bank.estimators["front"].settings.sensor_noise == NOISY


def test_a_replay_takes_the_sensor_noise_from_the_log(noisy_log, tmp_path):
    table = tmp_path / "est.parquet"
    replay_log(noisy_log, estimators=["ekf"], outputs=Outputs(table=table))
    record = json.loads(pl.read_parquet_metadata(table)[TABLE_METADATA_KEY])
    assert record["sensor_noise"] == dataclasses.asdict(NOISY)


def test_an_ekf_told_the_noise_of_a_noisy_log_estimates_better(noisy_log):
    """Measured on this log (3× the default noise, 40 s, oracle loop): the mean |error| of
    f̂_wheel over the second half, told the noise and not."""
    streams = read_streams(noisy_log)
    errors = {}
    for told in (None, NOISY):
        r = Replayer(
            ReplaySettings(estimators=("ekf",), sensor_noise=told), streams.wheelsets, 300.0
        )
        t = r.feed(streams)[0]
        truth = 0.5 * (t["f11_N"] + t["f22_N"])
        err = (t["f_wheel_hat_N"] / truth - 1).abs().to_numpy()
        errors[told] = float(np.mean(err[err.size // 2 :]))
    assert errors[NOISY] < errors[None]


def test_a_factory_without_the_keyword_never_sees_it():
    seen = {}

    def strict(*, vehicle, sample_rate_hz, **overrides):
        seen.update(overrides)
        return registry.create("lae-vff", vehicle=vehicle, sample_rate_hz=sample_rate_hz)

    registry.register("test-strict", strict)
    try:
        registry.create(
            "test-strict", vehicle=VehicleParams(), sample_rate_hz=300.0, sensor_noise=NOISY
        )
    finally:
        registry.unregister("test-strict")
    assert seen == {}
    # the estimator's own settings win over what the run says
    quiet = SensorNoise.scaled(0.5)
    bank = EstimatorBank(
        "ekf", ("front",), VehicleParams(), 300.0, {"sensor_noise": quiet}, sensor_noise=NOISY
    )
    assert bank.estimators["front"].settings.sensor_noise == quiet
