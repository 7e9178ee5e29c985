"""Test-wide settings."""

import os

# Small LAPACK calls are far slower with several OpenBLAS threads on a loaded 2-core machine.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
