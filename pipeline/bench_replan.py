"""Benchmarks of a plan's cost around the solve: the same scene again, the scene with its goal moved,
and `Planner.replan` over a series of goal moves (issue 10). Ratios within one process only."""

from __future__ import annotations

import contextlib
import logging
import os
import statistics
import time
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

import numpy as np

from sloshplan import jit

logger = logging.getLogger(__name__)

GOAL_MOVE_M = (0.02, 0.0, 0.0)
"""The moved-goal run: the last control point (or point) 2 cm along x."""
REPLAN_MOVES = 12
REPLAN_MOVE_RANGE_M = (0.01, 0.05)
WALK_DRAWS = 1000
"""Directions drawn at most per step of the walk series (`goal_walk`)."""


def goal_of(scene: Any) -> np.ndarray:
    """The scene's goal (m): its last control point, or its last point."""
    m = scene.motion
    return np.asarray((m.control_points_m or m.points_m)[-1], dtype=float)


def _wall(runner: Callable[[Any], Any], scene: Any) -> tuple[float, Any]:
    t0 = time.perf_counter()
    result = runner(scene)
    return time.perf_counter() - t0, result


def moved_goal_record(scene: Any, runner: Callable[[Any], Any], cold_wall_s: float | None = None) -> dict[str, Any]:
    """Wall of the identical scene run again (warm) and of the scene with its goal moved 2 cm."""
    from sloshplan.pipeline.planner import moved_goal

    warm_s, warm = _wall(runner, scene)
    moved_s, moved = _wall(runner, moved_goal(scene, goal_of(scene) + np.asarray(GOAL_MOVE_M)))
    ref = moved.refinement
    return {"cold_wall_s": cold_wall_s, "warm_wall_s": warm_s, "moved_wall_s": moved_s,
            "moved_over_warm": moved_s / warm_s if warm_s > 0 else None,
            "moved_t_end_s": None if ref is None else ref.law.t_end_s,
            "moved_passed": None if ref is None else bool(ref.verification.passed),
            "moved_ocp_build": None if ref is None else (ref.build or {}).get("ocp_build"),
            "warm_ocp_build": None if warm.refinement is None else (warm.refinement.build or {}).get("ocp_build")}


def goal_moves(n: int, seed: int = 0) -> list[np.ndarray]:
    """n goal displacements of 1 to 5 cm in random directions (fixed seed)."""
    rng = np.random.default_rng(seed)
    lo, hi = REPLAN_MOVE_RANGE_M
    out = []
    for k in range(n):
        d = rng.standard_normal(3)
        out.append(d / np.linalg.norm(d) * (lo + (hi - lo) * k / max(n - 1, 1)))
    return out


def goal_walk(start: np.ndarray, n: int, seed: int = 1) -> list[np.ndarray]:
    """n goal offsets from the first goal, as a target wandering on a conveyor: each 1 to 5 cm
    (spread evenly, random direction) from the one before, starting at `start`, and all within
    5 cm of the first goal (a direction that would leave that ball is drawn again)."""
    rng = np.random.default_rng(seed)
    lo, hi = REPLAN_MOVE_RANGE_M
    steps = [lo + (hi - lo) * k / max(n - 1, 1) for k in range(n)]
    rng.shuffle(steps)
    out, here = [], np.asarray(start, dtype=float)
    for step in steps:
        for _ in range(WALK_DRAWS):
            d = rng.standard_normal(3)
            nxt = here + d / np.linalg.norm(d) * step
            if np.linalg.norm(nxt) <= hi:
                break
        else:
            raise RuntimeError(f"no direction keeps a {step:.3f} m step within {hi} m of the first goal")
        out.append(nxt)
        here = nxt
    return out


def _breakdown(r: Any) -> dict[str, float | None]:
    """Where one re-plan's wall went (s): IK (joints stage), OCP solves, NL check, friction check
    (of the last round), the rest."""
    ref = r.pipeline.refinement
    stages = {x.name: x.wall_s for x in r.pipeline.records}
    check = None if r.verification is None else r.verification.diagnostics.get("wall_s")
    friction = None if ref is None or ref.friction is None else ref.friction.diagnostics.get("wall_s")
    parts = {"ik_s": stages.get("joints"), "solve_s": r.solve_time_s, "nl_check_s": check, "friction_s": friction}
    parts["other_s"] = r.wall_s - sum(v for v in parts.values() if v is not None)
    return parts


def _replan_row(r: Any, move_m: float) -> dict[str, Any]:
    ref = r.pipeline.refinement
    return {"move_m": move_m, "ok": r.ok, "wall_s": r.wall_s, "solve_time_s": r.solve_time_s, "t_end_s": r.t_end_s,
            "passed": bool(r.verification.passed) if r.verification is not None else False,
            "iterations": [h["iterations"] for h in ref.history] if ref is not None else None,
            "stages_s": {x.name: x.wall_s for x in r.pipeline.records}, "breakdown_s": _breakdown(r),
            "error": None if r.ok else r.error.one_line(), "from_scratch": getattr(r, "warm_failure", None) is not None}


def _median(rows: Sequence[Mapping[str, Any]], get: Callable[[Mapping[str, Any]], Any]) -> float | None:
    values = [v for v in map(get, rows) if v is not None]
    return statistics.median(values) if values else None


def _medians(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The medians over re-plan rows that planned: wall, OCP solve, iterations, each part."""
    ok = [r for r in rows if r["ok"]]
    parts = ("ik_s", "solve_s", "nl_check_s", "friction_s", "other_s")
    return {"all_verified": bool(rows) and all(r["passed"] for r in rows),
            "median_wall_s": _median(ok, lambda r: r["wall_s"]),
            "median_solve_s": _median(ok, lambda r: r["solve_time_s"]),
            "median_iterations": _median(ok, lambda r: sum(r["iterations"])),
            "median_breakdown_s": {p: _median(ok, lambda r, p=p: r["breakdown_s"][p]) for p in parts}}


def bench_replanner(scene_file: Path, *, moves: int = REPLAN_MOVES) -> dict[str, Any]:
    """`Planner.plan` once, then `replan` over `moves` goal moves of 1-5 cm from the first goal
    (each started from the plan before it): walls, solves, iterations, checks, where the wall
    went, and the machine's load averages (1, 5, 15 min) before and after. Then the "walk": as
    many re-plans, each goal 1-5 cm from the one before (`goal_walk`; its rows' move_m is that step)."""
    from sloshplan.pipeline.bench import BACKGROUND_COMPILES_WAIT_S
    from sloshplan.pipeline.planner import Planner
    from sloshplan.pipeline.run import planned_while_compiling

    load_before = os.getloadavg() if hasattr(os, "getloadavg") else None
    cold_wall = None
    for _ in range(2):  # a first plan on the virtual machine while the shape compiled: again, on the library
        t0 = time.perf_counter()
        planner = Planner.from_scene(scene_file)
        first = planner.plan()
        first_wall = time.perf_counter() - t0
        if cold_wall is not None or not (first.ok and planned_while_compiling(first.pipeline)
                                         and jit.wait_for_compiles(BACKGROUND_COMPILES_WAIT_S)):
            break
        cold_wall = first_wall
    goal0 = goal_of(planner.scene)
    offsets = goal_moves(moves)
    rows = [_replan_row(planner.replan(goal0 + d), float(np.linalg.norm(d))) for d in offsets]
    walk, here = [], offsets[-1] if offsets else np.zeros(3)
    for d in goal_walk(here, moves):
        walk.append(_replan_row(planner.replan(goal0 + d), float(np.linalg.norm(d - here))))
        here = d
    build = (first.pipeline.refinement.build or {}) if first.ok else {}
    return {"scene": scene_file.stem, "first_plan_wall_s": first_wall, "first_t_end_s": first.t_end_s,
            "cold_first_plan_wall_s": cold_wall,
            "first_ocp_build": build.get("ocp_build"), "first_ocp_build_wall_s": build.get("ocp_build_wall_s"),
            "moves": rows, "series": 1, **_medians(rows), "walk": {"moves": walk, **_medians(walk)},
            "load_average": {"before": load_before, "after": os.getloadavg() if hasattr(os, "getloadavg") else None}}


def _merged(records: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Several series of one build as one record: the first series' first plan, every series'
    re-plans, the medians over all of them, the load averages before the first and after the last."""
    rows = [m for r in records for m in r["moves"]]
    walk = [m for r in records for m in r.get("walk", {}).get("moves", [])]
    load = {"before": records[0]["load_average"]["before"], "after": records[-1]["load_average"]["after"]}
    return {**records[0], "moves": rows, "series": len(records), **_medians(rows),
            "walk": {"moves": walk, **_medians(walk)}, "load_average": load}


@contextlib.contextmanager
def native_builds(enabled: bool) -> Iterator[None]:
    """Inside: native builds (`sloshplan prepare`) are loaded where they exist (enabled) or never.
    The problems refine and the NL check keep in memory are dropped on entry and on exit, so the
    libraries are loaded again as a new process would load them."""
    from sloshplan.stages import refine, verify

    before = os.environ.get(jit.NATIVE_ENV)
    os.environ[jit.NATIVE_ENV] = "1" if enabled else "0"
    refine.clear_compiled()
    verify.clear_compiled()
    try:
        yield
    finally:
        if before is None:
            os.environ.pop(jit.NATIVE_ENV, None)
        else:
            os.environ[jit.NATIVE_ENV] = before
        refine.clear_compiled()
        verify.clear_compiled()


NATIVE_SERIES = 2
"""bench --full runs the re-plan series this many times with each build, alternating (-O1, native,
-O1, native): one series of 12 re-plans on a shared machine is within its noise of the other
build's (the first bench --full with native builds, 9fde70c, one series each: the same median
OCP solve, 0.164 s, while the native build was faster on 9 of the 12 moves)."""


def bench_replan_builds(scene_file: Path, *, moves: int = REPLAN_MOVES, series: int = NATIVE_SERIES
                        ) -> tuple[dict[str, Any], dict[str, Any]]:
    """The re-plan bench with the -O1 libraries a run compiles and with native builds (after
    `sloshplan prepare` of the scene, built first if this machine has none), `series` times each,
    alternating, in this process. Returns both records (the moves of every series, medians over
    them); the native one also holds what the preparation cost ("prepare") and the median, over
    the moves, of its OCP solve over the -O1 build's solve of the same move in the same round
    ("solve_ratio_median")."""
    from sloshplan.pipeline.prepare import prepare

    with native_builds(True):
        t0 = time.perf_counter()
        done = prepare([scene_file])
        prep = {"wall_s": time.perf_counter() - t0,
                "builds": [{"tag": b.tag, "library": b.path.name, "compiled": b.compiled, "wall_s": b.wall_s}
                           for b in done.builds]}
    o1_runs, native_runs = [], []
    for _ in range(series):
        with native_builds(False):
            o1_runs.append(bench_replanner(scene_file, moves=moves))
        with native_builds(True):
            native_runs.append(bench_replanner(scene_file, moves=moves))
    o1, native = _merged(o1_runs), _merged(native_runs)
    ratios = [n["solve_time_s"] / o["solve_time_s"] for n, o in zip(native["moves"], o1["moves"])
              if n["ok"] and o["ok"] and o["solve_time_s"]]
    native.update(prepare=prep, solve_ratio_median=statistics.median(ratios) if ratios else None)
    return o1, native


def _f(v: Any, spec: str = ".3f") -> str:
    return "-" if v is None else format(v, spec)


def moved_goal_markdown(records: Sequence[Mapping[str, Any]]) -> list[str]:
    """The cold / warm / moved-goal table (one row per scene that has the record)."""
    rows = [r for r in records if r.get("replan")]
    if not rows:
        return []
    out = ["## Cold, warm and moved-goal runs (issue 10)", "",
           "Cold: the scene's first run in this process (its OCP problem compiled to C if its shape is new and "
           "the compile fits the run's time budget, else loaded from the disk cache; a compile past the budget "
           "goes on in the background while the run plans on the virtual machine, and the bench waits for it "
           "before the other runs). Warm: the identical scene again. Moved: the goal (last control point) "
           "moved 2 cm along x; the problem has the same shape, so it is not compiled again.", "",
           "| scene | cold (s) | OCP problem, cold | warm (s) | moved goal (s) | moved / warm | moved t_end (s) | verified |",
           "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        m = r["replan"]
        out.append(f"| {r['scene']} | {_f(m.get('cold_wall_s'), '.2f')} | {r.get('cold_ocp_build') or '-'} | "
                   f"{_f(m.get('warm_wall_s'), '.2f')} | {_f(m.get('moved_wall_s'), '.2f')} | "
                   f"{_f(m.get('moved_over_warm'), '.2f')} | {_f(m.get('moved_t_end_s'), '.4f')} | "
                   f"{m.get('moved_passed')} |")
    return out + [""]


def _breakdown_lines(rep: Mapping[str, Any]) -> list[str]:
    med = rep.get("median_breakdown_s") or {}
    if not med:
        return []
    load = rep.get("load_average") or {}
    loads = "; ".join(f"{k} {', '.join(f'{x:.2f}' for x in v)}" for k, v in load.items() if v)
    return [f"Median per part (s): IK {_f(med.get('ik_s'))}, OCP solve {_f(med.get('solve_s'))}, NL check "
            f"{_f(med.get('nl_check_s'))}, friction check {_f(med.get('friction_s'))}, the rest "
            f"{_f(med.get('other_s'))}" + (f" (load average 1/5/15 min: {loads})." if loads else "."), ""]


def _prepare_lines(rep: Mapping[str, Any]) -> list[str]:
    prep = rep.get("prepare")
    if not prep:
        return []
    built = "; ".join(f"{b['tag']} " + (f"compiled in {b['wall_s']:.0f} s" if b["compiled"] else "already built")
                      for b in prep["builds"]) or "nothing to build"
    ratio = rep.get("solve_ratio_median")
    return [f"After `sloshplan prepare` of the scene ({_f(prep['wall_s'], '.1f')} s: the plan, then the native builds "
            f"(-O3 -march=native) of the libraries it loaded: {built}), in this process, the series alternating "
            f"with the -O1 ones above. Per move, this OCP solve over the -O1 build's of the same move in the same "
            f"round: median {_f(ratio, '.2f')}.", ""]


def _cold_lines(rep: Mapping[str, Any]) -> list[str]:
    cold = rep.get("cold_first_plan_wall_s")
    if cold is None:
        return []
    return [f"The shape was new: the first plan solved on the virtual machine in {cold:.2f} s while its compile "
            "went on in the background; the bench waited for the compile and made a new planner.", ""]


def _walk_lines(rep: Mapping[str, Any]) -> list[str]:
    walk = rep.get("walk") or {}
    if not walk.get("moves"):
        return []
    steps = [100 * m["move_m"] for m in walk["moves"]]
    return [f"The walk (a target wandering on a conveyor: {len(steps)} more re-plans, each goal "
            f"{min(steps):.1f}-{max(steps):.1f} cm from the one before, all within 5 cm of the first goal): median "
            f"wall {_f(walk['median_wall_s'])} s, median OCP solve {_f(walk['median_solve_s'])} s, median "
            f"iterations {_f(walk['median_iterations'], '.0f')}; every plan verified: {walk['all_verified']}. "
            "The table and the claims are of the moves about the first goal.", ""]


def replanner_markdown(rep: Mapping[str, Any] | None) -> list[str]:
    if not rep:
        return []
    which = " with native builds" if rep.get("prepare") else ""
    series = rep.get("series", 1)
    count = f"{len(rep['moves']) // series} goal moves of 1-5 cm" + (f", {series} series" if series > 1 else "")
    out = [f"## `Planner.replan` on {rep['scene']}{which} ({count})", "",
           *_prepare_lines(rep),
           *_cold_lines(rep),
           f"First plan: {_f(rep['first_plan_wall_s'], '.2f')} s wall (OCP problem {rep.get('first_ocp_build')}, "
           f"{_f(rep.get('first_ocp_build_wall_s'), '.2f')} s), t_end {_f(rep.get('first_t_end_s'), '.4f')} s. "
           f"Re-plans: median wall {_f(rep['median_wall_s'])} s (IK, OCP from the previous optimum, continuous "
           f"NL check of every container), median OCP solve {_f(rep['median_solve_s'])} s, median iterations "
           f"{_f(rep['median_iterations'], '.0f')}; every plan verified: {rep['all_verified']}.", "",
           *_breakdown_lines(rep), *_walk_lines(rep),
           "| move (cm) | wall (s) | OCP solve (s) | iterations | t_end (s) | verified |", "|---|---|---|---|---|---|"]
    for r in rep["moves"]:
        out.append(f"| {100 * r['move_m']:.1f} | {_f(r['wall_s'])} | {_f(r['solve_time_s'])} | "
                   f"{'+'.join(map(str, r['iterations'] or [])) or '-'} | {_f(r['t_end_s'], '.4f')} | "
                   f"{r['passed'] if r['ok'] else r['error']}{' (from scratch)' if r.get('from_scratch') else ''} |")
    return out + [""]


def main(argv: Sequence[str] | None = None) -> int:
    """Only the re-plan bench: `python -m sloshplan.pipeline.bench_replan [scene.yaml] [--native]`
    (default matrix_arc; the -O1 libraries a run compiles, or native builds) prints its table."""
    import argparse

    from sloshplan.pipeline.bench import REPLAN_SCENE, SCENES_DIR

    ap = argparse.ArgumentParser(prog="python -m sloshplan.pipeline.bench_replan")
    ap.add_argument("scene", nargs="?", type=Path, default=SCENES_DIR / f"{REPLAN_SCENE}.yaml")
    ap.add_argument("--moves", type=int, default=REPLAN_MOVES)
    ap.add_argument("--native", action="store_true",
                    help="against native builds (after `sloshplan prepare`), alternating with the -O1 ones")
    args = ap.parse_args(argv)
    if args.native:
        reps = bench_replan_builds(args.scene, moves=args.moves)
    else:
        with native_builds(False):
            reps = (bench_replanner(args.scene, moves=args.moves),)
    print("\n".join(line for rep in reps for line in replanner_markdown(rep)))
    return 0 if all(rep["all_verified"] for rep in reps) else 1


if __name__ == "__main__":
    raise SystemExit(main())


__all__ = ["goal_of", "goal_moves", "goal_walk", "moved_goal_record", "bench_replanner", "bench_replan_builds",
           "native_builds", "moved_goal_markdown", "replanner_markdown", "main"]
