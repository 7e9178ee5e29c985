"""The on-disk compile cache under concurrency: several processes asking for the same library at
once compile it once, and every one of them loads a complete library."""

from __future__ import annotations

import multiprocessing as mp
import shutil

import casadi as ca
import numpy as np
import pytest

from sloshplan.jit import compiled_library

N_PROCESSES = 3
TAG = "sloshplan_cachetest"


def _test_function() -> ca.Function:
    """A small CasADi function whose C takes a noticeable moment to compile (~0.1-0.5 s)."""
    x = ca.SX.sym("x", 8)
    y = x
    for k in range(30):
        y = ca.sin(y) * ca.cos(y[::-1]) + 0.01 * k * y
    return ca.Function("cachetest_f", [x], [ca.sum1(y)])


def _source() -> str:
    cg = ca.CodeGenerator(TAG, {"with_header": False})
    cg.add(_test_function())
    return cg.dump()


def _worker(cache_dir: str, barrier, queue) -> None:  # runs in a spawned process
    import os

    os.environ["SLOSHPLAN_CACHE_DIR"] = cache_dir
    source = _source()
    barrier.wait()  # every process asks at the same moment
    library, hit = compiled_library(source, TAG)
    f = ca.external("cachetest_f", str(library))
    queue.put((str(library), hit, float(f(np.linspace(0.0, 1.0, 8)))))


@pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")
def test_processes_compiling_the_same_shape_at_once_compile_it_once(tmp_path):
    ctx = mp.get_context("spawn")
    barrier, queue = ctx.Barrier(N_PROCESSES), ctx.Queue()
    procs = [ctx.Process(target=_worker, args=(str(tmp_path), barrier, queue)) for _ in range(N_PROCESSES)]
    for p in procs:
        p.start()
    results = [queue.get(timeout=120) for _ in procs]
    for p in procs:
        p.join(timeout=60)
        assert p.exitcode == 0
    libraries = {r[0] for r in results}
    assert len(libraries) == 1
    assert sorted(r[1] for r in results) == [False] + [True] * (N_PROCESSES - 1)  # one compile
    expected = float(_test_function()(np.linspace(0.0, 1.0, 8)))
    for _, _, value in results:
        assert value == pytest.approx(expected, rel=1e-12)
    # Nothing half-built is left: one library, its (empty) lock file, no build folders.
    names = sorted(p.name for p in tmp_path.iterdir())
    assert [n for n in names if n.endswith(".so")] == [libraries.pop().rsplit("/", 1)[-1]]
    assert not [n for n in names if n.startswith("build-")]
