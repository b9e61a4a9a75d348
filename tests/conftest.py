"""Test settings shared by the suite: the hypothesis profiles, and the runs that more than one
test file reads (built once per session; read them, never change them).

``make test`` runs every test; ``pytest -m "not slow"`` leaves out those marked ``slow``
(registered in ``pyproject.toml``), which take several seconds each.

``make test`` runs the property tests with the bounded, deterministic profile ``railsim``;
``make fuzz`` sets ``HYPOTHESIS_PROFILE=fuzz`` for a long random search.
"""

import os

import pytest
from hypothesis import HealthCheck, settings

settings.register_profile("railsim", max_examples=150, deadline=None, derandomize=True)
settings.register_profile(
    "fuzz",
    max_examples=4000,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "railsim"))


@pytest.fixture
def compiled_loop(monkeypatch):
    """``simulate`` runs its fixed-gain loop compiled however short the run (a short run in a
    process without the compiled loop loaded would run it as Python: ``railsim.jit``)."""
    import railsim.simulate

    monkeypatch.setattr(railsim.simulate, "PYTHON_LOOP_MAX_SAMPLES", 0)


@pytest.fixture(scope="session")
def calibration_run():
    """The run the LAE thresholds are calibrated on (docs/assumptions.md 9): Model 1,
    Variation A, 120 s, seed 0, oracle LQR, default noise."""
    from railsim.controllers import OracleLqr
    from railsim.params import RunSettings
    from railsim.simulate import simulate

    return simulate(RunSettings(model=1, variation="A", duration_s=120.0, seed=0), OracleLqr())


@pytest.fixture(scope="session")
def self_tuning_log(tmp_path_factory):
    """A 4 s Model 2 self-tuning (LAE+VFF) run recorded as MCAP: ``(path, RunResult)``."""
    from railsim.controllers import make_controller
    from railsim.params import RunSettings
    from railsim.run import record_run

    path = tmp_path_factory.mktemp("self-tuning") / "st.mcap"
    controller = make_controller("self-tuning", estimator="lae-vff")
    settings = RunSettings(model=2, duration_s=4.0, seed=11)
    return path, record_run(settings, controller, path, controller_name="self-tuning")
