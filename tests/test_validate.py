"""The shared positive-number check, and the messages it gives each settings class."""

import math
import re

import pytest

from estimators.algorithms import LaeSettings, LseSettings
from estimators.ekf import EkfSettings
from estimators.structured import StructuredEstimatorSettings, StructuredRegressionSettings
from railsim.cli import main
from railsim.params import RunSettings, VehicleParams, WheelsetParams
from railsim.validate import is_positive, require_positive


@pytest.mark.parametrize("value", [1, 1e-300, 2.5, math.pi])
def test_positive_finite_numbers_pass(value: object) -> None:
    assert is_positive(value)


@pytest.mark.parametrize("value", [0, 0.0, -1e-300, -3, math.inf, math.nan, "1", None, [1.0]])
def test_everything_else_fails(value: object) -> None:
    assert not is_positive(value)


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda: VehicleParams(speed_m_s=-1.0), "VehicleParams.speed_m_s"),
        (lambda: WheelsetParams(mass_kg=0.0), "WheelsetParams.mass_kg"),
        (lambda: RunSettings(duration_s=math.inf), "RunSettings.duration_s"),
        (lambda: LseSettings(sample_period_s=0.0), "LseSettings.sample_period_s"),
        (
            lambda: LaeSettings(eps_min=0.1, sample_period_s=0.01, covariance_reset=-1.0),
            "LaeSettings.covariance_reset",
        ),
        (lambda: EkfSettings(force_walk_N=0.0), "EkfSettings.force_walk_N"),
        (
            lambda: StructuredRegressionSettings(sample_rate_hz=0.0),
            "StructuredRegressionSettings.sample_rate_hz",
        ),
        (
            lambda: StructuredEstimatorSettings(
                yaw_algorithm=LseSettings(sample_period_s=1 / 300),
                lateral_algorithm=LseSettings(sample_period_s=1 / 300),
                initial_covariance=math.nan,
            ),
            "StructuredEstimatorSettings.initial_covariance",
        ),
    ],
)
def test_each_class_names_itself_and_the_field(make, message: str) -> None:
    with pytest.raises(ValueError, match=re.escape(message) + " must be a positive finite number"):
        make()


def test_require_positive_names_the_first_bad_field() -> None:
    class Box:
        good, bad = 1.0, -2.0

    require_positive(Box(), "good")
    with pytest.raises(ValueError, match=r"^Box\.bad must be a positive finite number, got -2\.0$"):
        require_positive(Box(), "good", "bad")


def test_the_cli_option_message_names_the_option(capsys, tmp_path) -> None:
    assert main(["simulate", "--fs", "0", "--out", str(tmp_path / "run.mcap")]) == 2
    assert not (tmp_path / "run.mcap").exists()
    assert "--fs: must be a positive finite number, got '0'" in capsys.readouterr().err
