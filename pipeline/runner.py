"""Where batch jobs run: a local process pool, or a Dask cluster (the optional `sloshplan[dask]`).

`open_runner(workers, scheduler)` yields a `Runner`: a `concurrent.futures.Executor` (submit a
picklable function of plain data, get a Future), how many jobs run at once, and a label. The scene
batch (`pipeline.scene_batch`) and the thesis sweep (`pipeline.batch`) both run on it.

- scheduler None: `workers` local processes (spawned, so they never inherit a parent's threads),
  sharing this machine's on-disk compile cache;
- scheduler "local": a Dask `LocalCluster` of `workers` processes, one thread each;
- scheduler "tcp://host:8786" (any Dask address): a running Dask cluster; the functions must be
  importable on its workers (sloshplan installed there, same version).
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
from concurrent.futures import Executor, ProcessPoolExecutor
from dataclasses import dataclass
from typing import Any, Iterator

from sloshplan.errors import SceneError

logger = logging.getLogger(__name__)

LOCAL_DASK = "local"
"""The --scheduler value that starts a Dask LocalCluster on this machine."""
DASK_CONNECT_TIMEOUT_S = 30.0
"""How long to wait for a remote Dask scheduler before giving up (s)."""


@dataclass(frozen=True)
class Runner:
    """An executor, how many jobs it runs at once (`slots`) and a label for progress lines."""

    executor: Executor
    slots: int
    label: str


def quiet_native_stderr() -> None:
    """Pool initializer: send this worker's file descriptor 2 (solver chatter from C++) to
    /dev/null, so it does not tear the parent's progress bar. Errors travel back as results."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, 2)
        os.close(devnull)
    except OSError:
        pass


def check_workers(workers: int) -> int:
    """`workers` if >= 1, else SceneError (bad input, exit 2)."""
    if not isinstance(workers, int) or workers < 1:
        raise SceneError(f"--workers must be a whole number >= 1 (got {workers!r})", key="--workers")
    return workers


@contextlib.contextmanager
def open_runner(workers: int = 2, scheduler: str | None = None, *, quiet: bool = True) -> Iterator[Runner]:
    """A Runner for `workers` local processes, or for Dask at `scheduler` (see the module text).

    `quiet` silences the native stderr of local pool workers. Raises SceneError (exit 2) when
    Dask is asked for and not installed, or its scheduler cannot be reached.
    """
    check_workers(workers)
    if scheduler is None:
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=quiet_native_stderr if quiet else None)
        try:
            yield Runner(pool, workers, f"{workers} local process{'es' if workers > 1 else ''}")
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
        return
    with _dask_client(workers, scheduler) as (client, label):
        slots = max(1, sum(client.nthreads().values()))
        yield Runner(client.get_executor(pure=False), slots, f"{label}: {slots} worker thread(s)")


@contextlib.contextmanager
def _dask_client(workers: int, scheduler: str) -> Iterator[tuple[Any, str]]:
    """A connected dask.distributed Client (and its LocalCluster for 'local'), closed afterwards."""
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise SceneError("--scheduler needs Dask: pip install 'sloshplan[dask]'", key="--scheduler") from None
    cluster = None
    try:
        if scheduler == LOCAL_DASK:
            cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                   dashboard_address=None)
            client, label = Client(cluster), f"Dask LocalCluster ({workers} processes)"
        else:
            client, label = Client(scheduler, timeout=DASK_CONNECT_TIMEOUT_S), f"Dask {scheduler}"
    except (OSError, TimeoutError, ValueError) as exc:
        if cluster is not None:
            cluster.close()
        raise SceneError(f"--scheduler {scheduler}: cannot connect to a Dask scheduler "
                         f"({type(exc).__name__}: {exc})", key="--scheduler") from None
    try:
        yield client, label
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
