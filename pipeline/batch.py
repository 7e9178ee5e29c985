"""The thesis' initial-guess sweep (sec. 3.3.1, table 3.2) and a pluggable batch runner.

The sweep runs on `pipeline.runner`, the runner of `sloshplan batch` (local processes or Dask:
`sloshplan bench --sweep [--workers N] [--scheduler local|tcp://host:8786]`). The scene batch
itself is `pipeline.scene_batch`.

One container at O' on a semicircle of radius r in a plane inclined gamma to the horizontal
(thesis fig. 3.3), for 77 parameter sets (R, r, gamma, eta_limit) x the six initial laws of
``stages.laws``. Every job is a picklable call of `run_job(SweepJob)` on plain numbers, which
builds its path and calls the refinement stage with the initial law as the guess.
"""

from __future__ import annotations

import json
import logging
import math
import time
from concurrent.futures import Future, ProcessPoolExecutor, ThreadPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from sloshplan.stages.artifacts import GeometricPath

logger = logging.getLogger(__name__)

SEMICIRCLE_N_CTRL = 11
"""Control points of the degree-4 B-spline that stands for the semicircle (max error < 1e-6 r)."""
SEMICIRCLE_DEGREE = 4


def semicircle_points_m(radius_m: float, gamma_rad: float, s: np.ndarray) -> np.ndarray:
    """The exact semicircle of thesis fig. 3.3 at s = phi / pi (m), shape (len(s), 3).

    It starts at the origin, ends at (0, 2 r, 0); its diameter lies along world y and its plane is
    turned about that diameter by gamma from the horizontal (gamma = pi/2: a vertical arch).
    """
    phi = math.pi * np.asarray(s, dtype=float)
    lateral = radius_m * np.sin(phi)
    return np.column_stack([lateral * math.cos(gamma_rad), radius_m * (1.0 - np.cos(phi)),
                            lateral * math.sin(gamma_rad)])


def semicircle_control_points_m(radius_m: float, gamma_rad: float, *, n_ctrl: int = SEMICIRCLE_N_CTRL,
                                degree: int = SEMICIRCLE_DEGREE) -> tuple[np.ndarray, np.ndarray]:
    """(knots, control points (m)) of a clamped uniform B-spline fitted to the semicircle.

    Least squares on 2001 samples of the constant-speed parametrisation phi = pi s, end control
    points fixed on the semicircle's ends (so the path starts and ends exactly on them).
    """
    from scipy.interpolate import BSpline

    knots = np.r_[np.zeros(degree), np.linspace(0.0, 1.0, n_ctrl - degree + 1), np.ones(degree)]
    s = np.linspace(0.0, 1.0, 2001)
    target = semicircle_points_m(radius_m, gamma_rad, s)
    basis = BSpline.design_matrix(s, knots, degree).toarray()
    ctrl = np.zeros((n_ctrl, 3))
    ctrl[0], ctrl[-1] = target[0], target[-1]
    rhs = target - np.outer(basis[:, 0], ctrl[0]) - np.outer(basis[:, -1], ctrl[-1])
    ctrl[1:-1] = np.linalg.lstsq(basis[:, 1:-1], rhs, rcond=None)[0]
    return knots, ctrl


def semicircle_path(radius_m: float, gamma_rad: float, *, theta_end_rad: float = 0.0) -> GeometricPath:
    """The sweep's path: the fitted semicircle, yaw 0 -> theta_end_rad (default: no yaw)."""
    knots, ctrl = semicircle_control_points_m(radius_m, gamma_rad)
    return GeometricPath(knots=knots, control_points_m=ctrl, degree=SEMICIRCLE_DEGREE,
                         theta_start_rad=0.0, theta_end_rad=theta_end_rad, kind="path",
                         diagnostics={"semicircle_radius_m": radius_m, "gamma_rad": gamma_rad})


# ---------------------------------------------------------------------------------------------
# The 77 parameter sets
# ---------------------------------------------------------------------------------------------

TABLE_3_2_TOTALS_S: dict[str, float] = {
    "linear": 133.45, "triangular": 134.08, "cubic": 134.66, "poly5": 134.41, "poly7": 134.52,
    "modified_trapezoid": 133.70,
}
"""Thesis table 3.2: sum of the 77 t_end per initial law (s)."""

N_PARAMETER_SETS = 77
SWEEP_BOUNDS = {
    "radius_m": (0.035, 0.060),
    "path_radius_m": (0.2, 0.6),
    "gamma_rad": (0.0, math.pi / 2),
    "eta_limit_m": (0.015, 0.045),
}
"""Our choice: the thesis names the four parameters but not their values. The box is centred on
its worked example (R 49 mm, r 0.4 m, gamma pi/2, eta 30 mm lie inside) and the 77 points are the
unscrambled Halton sequence (bases 2, 3, 5, 7, first point skipped): deterministic, space-filling."""
SWEEP_FILL_HEIGHT_M = 0.08
"""Fill height held at the thesis' 80 mm (the thesis does not vary it)."""
GUESS_DURATION_S = 5.0
"""Every initial law lasts 5 s (thesis sec. 3.3.1)."""

_HALTON_BASES = (2, 3, 5, 7)


def _radical_inverse(i: int, base: int) -> float:
    inv, f = 0.0, 1.0 / base
    while i > 0:
        inv += f * (i % base)
        i //= base
        f /= base
    return inv


@dataclass(frozen=True)
class ParameterSet:
    """One case of the sweep: container radius R, path radius r, plane inclination gamma, limit."""

    index: int
    radius_m: float
    path_radius_m: float
    gamma_rad: float
    eta_limit_m: float
    fill_height_m: float = SWEEP_FILL_HEIGHT_M


def sweep_parameter_sets(n: int = N_PARAMETER_SETS) -> list[ParameterSet]:
    """The sweep's parameter sets (Halton points in SWEEP_BOUNDS)."""
    keys = list(SWEEP_BOUNDS)
    sets = []
    for i in range(n):
        u = [_radical_inverse(i + 1, b) for b in _HALTON_BASES]
        vals = {k: lo + ui * (hi - lo) for k, ui, (lo, hi) in zip(keys, u, SWEEP_BOUNDS.values())}
        sets.append(ParameterSet(index=i, **vals))
    return sets


# ---------------------------------------------------------------------------------------------
# Jobs: picklable, plain parameters
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SweepJob:
    """One refinement of the sweep: a parameter set solved from one initial law."""

    params: ParameterSet
    law: str
    model: str = "Lp"
    verify_model: str = "Lp"
    n_intervals: int = 150
    jerk_weight_s6: float = 1.0e-3
    jerk_max: float = 1000.0
    guess_duration_s: float = GUESS_DURATION_S


def run_job(job: SweepJob) -> dict[str, Any]:
    """Solve one sweep case with the refinement stage from the job's initial law (in a worker)."""
    from sloshplan.errors import SloshplanError
    from sloshplan.stages import slosh
    from sloshplan.stages.artifacts import SloshLimits, TrayLayout
    from sloshplan.stages.laws import initial_law
    from sloshplan.stages.refine import RefineOptions, refine

    p = job.params
    t0 = time.perf_counter()
    out: dict[str, Any] = {"index": p.index, "law": job.law, "params": asdict(p)}
    try:
        path = semicircle_path(p.path_radius_m, p.gamma_rad)
        tray = TrayLayout(np.zeros((1, 2)))
        constants = slosh.container_constants(p.radius_m, p.fill_height_m)
        options = RefineOptions(model=job.model, verify_model=job.verify_model, n_intervals=job.n_intervals,
                                jerk_weight_s6=job.jerk_weight_s6, jerk_max=job.jerk_max,
                                jit="off")  # one problem per job: compiling to C costs more than it saves
        res = refine(path, None, tray, constants, SloshLimits(p.eta_limit_m), options,
                     guess=initial_law(job.law, job.guess_duration_s))
        out.update(ok=True, t_end_s=res.law.t_end_s, rounds=res.rounds, solve_time_s=res.solve_time_s,
                   eta_max_m=res.verification.eta_max_m, status=res.law.status)
    except SloshplanError as exc:
        out.update(ok=False, t_end_s=None, status=f"{type(exc).__name__}: {exc.one_line()}")
    out["wall_s"] = time.perf_counter() - t0
    return out


# ---------------------------------------------------------------------------------------------
# The runner: any concurrent.futures-style executor
# ---------------------------------------------------------------------------------------------

EXECUTORS = ("process", "thread", "serial", "dask", "ray")


class SerialExecutor:
    """Runs each job at submit time in this process (tests, debugging)."""

    def __init__(self, max_workers: int | None = None) -> None:
        pass

    def submit(self, fn: Callable[..., Any], *args: Any) -> Future:
        fut: Future = Future()
        try:
            fut.set_result(fn(*args))
        except BaseException as exc:  # noqa: BLE001 - handed back through the future
            fut.set_exception(exc)
        return fut

    def shutdown(self, wait: bool = True) -> None:
        pass


class RayExecutor:
    """submit() through Ray tasks; each ObjectRef is exposed as a concurrent.futures.Future."""

    def __init__(self, max_workers: int | None = None, address: str | None = None) -> None:
        import ray

        if not ray.is_initialized():
            ray.init(address=address, num_cpus=max_workers, ignore_reinit_error=True)
        self._ray = ray
        self._remote: dict[Callable[..., Any], Any] = {}

    def submit(self, fn: Callable[..., Any], *args: Any) -> Future:
        remote = self._remote.setdefault(fn, self._ray.remote(fn))
        return remote.remote(*args).future()

    def shutdown(self, wait: bool = True) -> None:
        pass


def make_executor(kind: str = "process", workers: int = 2, *, address: str | None = None):
    """An executor with submit(fn, *args) -> Future and shutdown().

    'process' (default, local process pool), 'thread', 'serial', 'dask' (a dask.distributed
    Client at `address`, or a local cluster; needs `pip install distributed`) or 'ray' (needs
    `pip install ray`). Dask and Ray are optional extras, imported only when asked for.
    """
    if kind == "process":
        return ProcessPoolExecutor(max_workers=workers)
    if kind == "thread":
        return ThreadPoolExecutor(max_workers=workers)
    if kind == "serial":
        return SerialExecutor()
    if kind == "dask":
        try:
            from distributed import Client
        except ImportError as exc:
            raise SloshplanImportError("executor 'dask' needs the optional package 'distributed'") from exc
        client = Client(address) if address else Client(n_workers=workers, threads_per_worker=1)
        return client.get_executor()
    if kind == "ray":
        try:
            return RayExecutor(workers, address)
        except ImportError as exc:
            raise SloshplanImportError("executor 'ray' needs the optional package 'ray'") from exc
    raise ValueError(f"unknown executor {kind!r}; choose one of {', '.join(EXECUTORS)}")


class SloshplanImportError(RuntimeError):
    """An optional executor's package is not installed."""


def run_batch(jobs: Sequence[Any], job_fn: Callable[[Any], Any] = run_job, *, executor: Any = "process",
              workers: int = 2, progress: bool = True, description: str = "batch",
              scheduler: str | None = None) -> list[Any]:
    """Run `job_fn(job)` for every job on `executor` (a name of EXECUTORS or an executor object).

    'process' and 'dask' run on `pipeline.runner` (the runner of `sloshplan batch`): spawned local
    processes, or Dask at `scheduler` ('local' or None: a LocalCluster of `workers` processes;
    'tcp://host:8786': a running cluster). Results come back in job order. A job that raises is
    reported as {'ok': False, 'error': ...}. Shows a rich progress bar on stderr when `progress` is set.
    """
    if executor in ("process", "dask"):
        from sloshplan.pipeline.runner import LOCAL_DASK, open_runner

        where = None if executor == "process" else (scheduler or LOCAL_DASK)
        with open_runner(workers, where, jobs=len(jobs)) as runner:
            return _gather(jobs, job_fn, runner.executor, progress, description)
    own = isinstance(executor, str)
    ex = make_executor(executor, workers, address=scheduler) if own else executor
    try:
        return _gather(jobs, job_fn, ex, progress, description)
    finally:
        if own:
            ex.shutdown(wait=True)


def _gather(jobs: Sequence[Any], job_fn: Callable[[Any], Any], ex: Any, progress: bool,
            description: str) -> list[Any]:
    """Submit every job to `ex`, collect the results in job order (a raising job: an error dict)."""
    results: list[Any] = [None] * len(jobs)
    futures = {ex.submit(job_fn, job): k for k, job in enumerate(jobs)}
    bar = None
    if progress:
        from rich.console import Console
        from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn,
                                   TimeElapsedColumn, TimeRemainingColumn)

        bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                       TimeElapsedColumn(), TimeRemainingColumn(), console=Console(stderr=True),
                       transient=False)
        bar.start()
        task = bar.add_task(description, total=len(jobs))
    try:
        for fut in as_completed(futures):
            k = futures[fut]
            try:
                results[k] = fut.result()
            except Exception as exc:  # noqa: BLE001 - a crashed job must not stop the sweep
                logger.warning("job %d failed: %s", k, exc)
                results[k] = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
            if bar is not None:
                bar.advance(task)
    finally:
        if bar is not None:
            bar.stop()
    return results


# ---------------------------------------------------------------------------------------------
# The sweep and its table
# ---------------------------------------------------------------------------------------------


def sweep_jobs(*, n_sets: int = N_PARAMETER_SETS, laws: Sequence[str] | None = None,
               model: str = "Lp", verify_model: str = "Lp") -> list[SweepJob]:
    """Every (parameter set, initial law) pair of the sweep."""
    from sloshplan.stages.laws import INITIAL_LAWS

    return [SweepJob(params=p, law=law, model=model, verify_model=verify_model)
            for p in sweep_parameter_sets(n_sets) for law in (laws or INITIAL_LAWS)]


def summarize_sweep(results: Sequence[Mapping[str, Any]], laws: Sequence[str]) -> dict[str, Any]:
    """Totals per initial law (table 3.2) over the sets every law solved, and the best of six."""
    by_set: dict[int, dict[str, float | None]] = {}
    for r in results:
        if r is None or "index" not in r:
            continue
        by_set.setdefault(int(r["index"]), {})[r["law"]] = r.get("t_end_s") if r.get("ok") else None
    complete = sorted(i for i, row in by_set.items() if all(row.get(law) is not None for law in laws))
    totals = {law: float(sum(by_set[i][law] for i in complete)) for law in laws}
    best = float(sum(min(by_set[i][law] for law in laws) for i in complete))
    spread = [100.0 * (max(by_set[i][law] for law in laws) - min(by_set[i][law] for law in laws))
              / max(by_set[i][law] for law in laws) for i in complete]
    failed = [r for r in results if r is None or not r.get("ok")]
    return {
        "sets": len(by_set), "complete_sets": len(complete), "failed_jobs": len(failed),
        "failures": [r.get("status") or r.get("error") for r in failed][:10] if failed else [],
        "totals_s": totals, "best_of_laws_total_s": best,
        "max_spread_percent": max(spread) if spread else None,
        "sets_where_laws_differ_over_1pct": int(sum(s > 1.0 for s in spread)),
        "thesis_totals_s": {law: TABLE_3_2_TOTALS_S.get(law) for law in laws},
    }


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{v:.3g} %"


def sweep_markdown(summary: Mapping[str, Any], wall_s: float, workers: int, executor: str) -> str:
    """Table 3.2 next to ours, as Markdown."""
    from sloshplan.stages.laws import THESIS_LABELS

    laws = list(summary["totals_s"])
    lines = [
        f"Sweep of thesis sec. 3.3.1: {summary['sets']} parameter sets x {len(laws)} initial laws, "
        f"{summary['complete_sets']} sets solved from every law, {summary['failed_jobs']} failed jobs; "
        f"wall {wall_s:.1f} s on {workers} {executor} workers.",
        "",
        "| initial law | " + " | ".join(THESIS_LABELS.get(k, k) for k in laws) + " | best of six |",
        "|---|" + "---|" * (len(laws) + 1),
        "| thesis t_TOT (s) | " + " | ".join(f"{summary['thesis_totals_s'][k]:.2f}" for k in laws) + " | - |",
        "| ours t_TOT (s) | " + " | ".join(f"{summary['totals_s'][k]:.2f}" for k in laws)
        + f" | {summary['best_of_laws_total_s']:.2f} |",
        "",
        f"Largest spread of t_end across the initial laws in one set: "
        f"{_pct(summary.get('max_spread_percent'))}; sets where the laws differ by more than 1 %: "
        f"{summary.get('sets_where_laws_differ_over_1pct')}. The totals are over our 77 sets, not the "
        "thesis' (which it does not list): compare the spread between laws, not the sums.",
    ]
    return "\n".join(lines) + "\n"


def run_sweep(*, n_sets: int = N_PARAMETER_SETS, laws: Sequence[str] | None = None, workers: int = 2,
              executor: str = "process", model: str = "Lp", verify_model: str = "Lp",
              out_dir: Path | None = None, progress: bool = True,
              job_fn: Callable[[Any], Any] = run_job, scheduler: str | None = None) -> dict[str, Any]:
    """Run the sweep, summarize it against table 3.2, optionally write sweep.json / sweep.md.

    `scheduler` ('local' or a Dask address) runs it on Dask, as `sloshplan batch --scheduler`."""
    from sloshplan.stages.laws import INITIAL_LAWS

    if scheduler is not None:
        executor = "dask"
    laws = tuple(laws or INITIAL_LAWS)
    jobs = sweep_jobs(n_sets=n_sets, laws=laws, model=model, verify_model=verify_model)
    t0 = time.perf_counter()
    results = run_batch(jobs, job_fn, executor=executor, workers=workers, progress=progress,
                        description=f"sweep {n_sets}x{len(laws)}", scheduler=scheduler)
    wall = time.perf_counter() - t0
    summary = summarize_sweep(results, laws)
    summary.update(wall_s=wall, workers=workers, executor=executor, scheduler=scheduler, model=model,
                   verify_model=verify_model,
                   jobs=len(jobs), bounds={k: list(v) for k, v in SWEEP_BOUNDS.items()},
                   fill_height_m=SWEEP_FILL_HEIGHT_M)
    summary["markdown"] = sweep_markdown(summary, wall, workers, executor)
    if out_dir is not None:
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "sweep.json").write_text(json.dumps({**summary, "results": results}, indent=1, default=str))
        (out_dir / "sweep.md").write_text(summary["markdown"])
    return summary


def main(argv: Sequence[str] | None = None) -> int:
    """python -m sloshplan.pipeline.batch [--sets N] [--workers W] [--executor KIND] [-o DIR]"""
    import argparse

    ap = argparse.ArgumentParser(prog="sloshplan-sweep", description=main.__doc__)
    ap.add_argument("--sets", type=int, default=N_PARAMETER_SETS)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--executor", default="process", choices=EXECUTORS)
    ap.add_argument("--scheduler", default=None, help="Dask: 'local' or tcp://host:8786")
    ap.add_argument("--model", default="Lp")
    ap.add_argument("--verify-model", default="Lp")
    ap.add_argument("-o", "--out-dir", type=Path, default=Path("out/sweep"))
    a = ap.parse_args(argv)
    summary = run_sweep(n_sets=a.sets, workers=a.workers, executor=a.executor, model=a.model,
                        verify_model=a.verify_model, out_dir=a.out_dir, scheduler=a.scheduler)
    print(summary["markdown"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
