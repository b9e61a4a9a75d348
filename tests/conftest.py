"""Test settings shared by the suite: the hypothesis profiles.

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
