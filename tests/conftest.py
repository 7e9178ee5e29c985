"""Test-wide settings."""

import os

# Small LAPACK calls are far slower with several OpenBLAS threads on a loaded 2-core machine.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

# Each test builds new OCPs: compiling their derivatives would cost more than it saves. One test
# (test_refine.py::test_compiled_derivatives_match_the_virtual_machine) turns compilation on.
os.environ.setdefault("SLOSHPLAN_OCP_JIT", "0")

# The tests that compile check what a compile gives: they wait for it within the run's time budget,
# as before runs had a wait for compiles. tests/test_jit.py checks that wait itself.
os.environ.setdefault("SLOSHPLAN_COMPILE_WAIT_S", "inf")
