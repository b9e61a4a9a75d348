"""railsim.jit through the command line: the compile notice and numba's on-disk cache."""

import os
import pickle
import subprocess
import sys
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

from railsim.controllers import control_law
from railsim.jit import as_python
from railsim.simulate import PYTHON_LOOP_MAX_SAMPLES

ROOT = Path(__file__).resolve().parents[1]
NOTICE = "railsim: compiling numba kernels once"
#: long enough for the compiled loop (a shorter run's loop runs as Python and compiles nothing)
DURATION_S = 12.0


def _simulate(out: Path, cache: Path, *extra: str) -> str:
    """``railsim simulate`` in a fresh process with numba's cache in ``cache``; its stderr."""
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache), "PYTHONPATH": str(ROOT)}
    done = subprocess.run(
        [sys.executable, "-m", "railsim.cli", "simulate", "--duration", str(DURATION_S)]
        + ["--seed", "3", "--out", str(out), "--force", *extra],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    return done.stderr


@pytest.mark.slow
def test_compile_notice_once_on_a_cold_cache_and_the_same_bytes_from_the_cache(tmp_path):
    assert DURATION_S * 300 > PYTHON_LOOP_MAX_SAMPLES  # the run compiles its loop
    cache = tmp_path / "numba-cache"
    cache.mkdir()
    cold = _simulate(tmp_path / "cold.mcap", cache)
    assert cold.count(NOTICE) == 1
    assert any(cache.rglob("*.nbi"))  # numba wrote its index where NUMBA_CACHE_DIR points
    warm = _simulate(tmp_path / "warm.mcap", cache)
    assert NOTICE not in warm
    # compiled there, loaded from the cache here: the same log, byte for byte
    assert (tmp_path / "cold.mcap").read_bytes() == (tmp_path / "warm.mcap").read_bytes()


@pytest.mark.slow
def test_quiet_drops_the_compile_notice(tmp_path):
    cache = tmp_path / "numba-cache"
    cache.mkdir()
    assert NOTICE not in _simulate(tmp_path / "x.mcap", cache, "--quiet")


def test_as_python_runs_the_plain_function():
    """Fractions in object arrays: only the Python function can take them (numba cannot type
    an object array), and it gives u = −K z (summed from the float 0.0, so a float)."""
    K = np.array([[Fraction(1, 3), Fraction(-2, 7)]], dtype=object)
    z = np.array([Fraction(3, 5), Fraction(7, 11)], dtype=object)
    with as_python():
        u = control_law(K, z, np.empty(1, dtype=object))
    exact = -(Fraction(1, 3) * Fraction(3, 5) - Fraction(2, 7) * Fraction(7, 11))
    assert u[0] == pytest.approx(float(exact), rel=1e-15)
    with pytest.raises(Exception, match="(?i)object|typ"):
        control_law(K, z, np.empty(1, dtype=object))  # compiled: numba refuses it


def test_a_kernel_pickles_by_reference():
    assert pickle.loads(pickle.dumps(control_law)) is control_law


def test_an_inlined_kernel_gives_the_bits_of_its_python_function():
    """``@kernel(inline=True)`` helpers (the structured kernel's) are inlined into their
    caller by numba and give the same bits as the plain Python functions."""
    from estimators import structured_kernel as K
    from railsim.jit import Kernel

    assert isinstance(K._update, Kernel) and K._update.inline
    assert not K.structured_run.inline
    assert K._update.dispatcher().targetoptions.get("inline") == "always"
    values = np.array([0.3, -2.5, 7.0, 1e-300, np.inf, -0.0])
    got = [K._sqrt_or_nan(float(v)) for v in values]
    with as_python():
        want = [K._sqrt_or_nan(float(v)) for v in values]
    np.testing.assert_array_equal(got, want)
