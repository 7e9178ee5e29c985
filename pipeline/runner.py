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

import asyncio
import contextlib
import logging
import multiprocessing
import os
from concurrent.futures import Executor, ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Iterator

from sloshplan.errors import SceneError
from sloshplan.jit import available_memory_mb

logger = logging.getLogger(__name__)

LOCAL_DASK = "local"
"""The --scheduler value that starts a Dask LocalCluster on this machine."""
DASK_CONNECT_TIMEOUT_S = 30.0
"""How long to wait for a remote Dask scheduler before giving up (s)."""
WORKER_PEAK_MB = 300.0
"""The memory one worker process is counted at (MB) before a pool on this machine is started:
the peak resident memory of `sloshplan run` on the heaviest reference scenes is 218 MB
(trajectory_2_8), 258 MB (matrix_arc) and 281 MB (experiment_2)."""


@dataclass(frozen=True)
class Runner:
    """An executor, how many jobs it runs at once (`slots`) and a label for progress lines."""

    executor: Executor
    slots: int
    label: str
    own_processes: bool = False  # each job runs in a worker process that runs nothing else (may be ended)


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


def check_local_memory(processes: int, available_mb: float | None = None) -> None:
    """SceneError naming --workers when `processes` workers on this machine, WORKER_PEAK_MB each,
    need more memory than it has available (`jit.available_memory_mb`; unknown: not checked).
    One process is always let through, as `sloshplan run` is."""
    if processes <= 1:
        return
    available = available_memory_mb() if available_mb is None else available_mb
    need = processes * WORKER_PEAK_MB
    if available is None or need <= available:
        return
    fits = int(available // WORKER_PEAK_MB)
    advice = f"use --workers {fits} or fewer" if fits >= 1 else "free some memory first"
    raise SceneError(f"--workers: {processes} worker processes need about {need / 1024:.1f} GB "
                     f"({WORKER_PEAK_MB:.0f} MB each), more than the {available / 1024:.1f} GB this machine "
                     f"has available; {advice}", key="--workers")


@contextlib.contextmanager
def open_runner(workers: int = 2, scheduler: str | None = None, *, quiet: bool = True,
                jobs: int | None = None) -> Iterator[Runner]:
    """A Runner for `workers` local processes, or for Dask at `scheduler` (see the module text).

    `quiet` silences the native stderr of local pool workers; `jobs` (how many will be submitted)
    bounds the processes a local pool starts (it starts them as work arrives). Raises SceneError
    (exit 2) when the processes on this machine would not fit its memory (`check_local_memory`),
    when Dask is asked for and not installed, or when its scheduler cannot be reached.
    """
    check_workers(workers)
    if scheduler is None:
        check_local_memory(min(workers, jobs) if jobs is not None else workers)
    elif scheduler == LOCAL_DASK:
        check_local_memory(workers)  # a LocalCluster starts all its workers at once
    if scheduler is None:
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=quiet_native_stderr if quiet else None)
        try:
            yield Runner(pool, workers, f"{workers} local process{'es' if workers > 1 else ''}", own_processes=True)
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
        return
    with _dask_client(workers, scheduler) as (client, label):
        slots = max(1, sum(client.nthreads().values()))
        # A LocalCluster's workers are this batch's own processes (one thread each): they may be ended.
        yield Runner(client.get_executor(pure=False), slots, f"{label}: {slots} worker thread(s)",
                     own_processes=scheduler == LOCAL_DASK)


def _probe_scheduler(address: str, timeout_s: float) -> None:
    """Open and close one Dask connection to `address` (its handshake included) within
    `timeout_s`, in a thread of its own event loop; raises what it met (TimeoutError past it).
    Client(address, timeout=...) itself waited for ever on a port that answers but is not a Dask
    scheduler (an HTTP server: no reply to the handshake)."""
    from distributed.comm import connect

    async def probe() -> None:
        comm = await asyncio.wait_for(connect(address, timeout=timeout_s), timeout_s)
        await comm.close()

    with ThreadPoolExecutor(1, thread_name_prefix="sloshplan-dask-probe") as pool:
        pool.submit(asyncio.run, probe()).result()


def _remote_client(client_class: Any, scheduler: str) -> Any:
    """A Client of the running scheduler at `scheduler`, or SceneError naming --scheduler."""
    try:
        _probe_scheduler(scheduler, DASK_CONNECT_TIMEOUT_S)
        return client_class(scheduler, timeout=DASK_CONNECT_TIMEOUT_S)
    except Exception as exc:  # noqa: BLE001  a peer that is not a Dask scheduler fails in many ways
        # (an HTTP server's reply read as a frame length asked for exabytes: MemoryError)
        why = str(exc) or f"no Dask handshake within {DASK_CONNECT_TIMEOUT_S:g} s"
        raise SceneError(f"--scheduler {scheduler}: cannot connect to a Dask scheduler "
                         f"({type(exc).__name__}: {why})", key="--scheduler") from None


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
            client, label = _remote_client(Client, scheduler), f"Dask {scheduler}"
    except (OSError, TimeoutError, ValueError) as exc:
        if cluster is not None:
            cluster.close()
        raise SceneError(f"--scheduler {scheduler}: cannot start a Dask LocalCluster "
                         f"({type(exc).__name__}: {exc})", key="--scheduler") from None
    try:
        yield client, label
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
