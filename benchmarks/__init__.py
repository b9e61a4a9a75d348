"""Benchmarks (``make bench``); see ``benchmarks/__main__.py``."""

import os

# one core per measurement: small matrices, and a multi-threaded BLAS or numba only adds noise
for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_name, "1")
