"""Issue-4 benchmark: the sloshing OCP stage against the thesis-style formulation, one process.

Scene: the thesis' chapter-5 set-up (8 containers in a row at 90 mm, R 35 mm, h 40 mm, NL model,
IC and EC constrained, N = 150, Comau SMART-SiX joint limits) on Trajectory 1A. Measured:
(a) this stage: build once (derivatives compiled to C, cached on disk), then `REPEATS` solves from
the toppra law at the first round's limit margin, median, and one full `refine` (its NL-check rounds);
(b) the thesis-style formulation (bench/thesis_style.py: RK4 multiple
shooting, free T, linear 5 s guess, IPOPT defaults) on the same problem. Both laws are checked by
the same continuous NL verifier on every container. Run: `python -m bench.ocp_speed`.
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("SLOSHPLAN_COMPILE_WAIT_S", "inf")  # (a) times the compiled problem: wait for its compile
REPO_ROOT = Path(__file__).resolve().parents[1]
SCENE = REPO_ROOT / "data" / "scenes" / "experiment_1a.yaml"
REPEATS = 5
SOLVE_TARGET_S = 0.5
SPEEDUP_TARGET = 30.0


def bench_ocp(scene_path: Path = SCENE, *, repeats: int = REPEATS, thesis_style: bool = True,
              thesis_max_wall_s: float | None = 600.0) -> dict[str, Any]:
    """Median solve of the stage vs the thesis-style solve on one scene; returns the numbers."""
    from sloshplan.pipeline.run import container_constants_of, run
    from sloshplan.pipeline.scene import load_scene
    from sloshplan.stages.artifacts import PathMotion
    from sloshplan.stages.refine import (OCP_LIMIT_MARGIN, RefineOptions, build_refinement, refine,
                                         solve_refinement)
    from sloshplan.stages.verify import verify

    scene = load_scene(scene_path)
    upto = run(scene, until="timing", base_dir=scene_path.parent)
    path, robot_path, kin = upto.path, upto.robot_path, upto.timing
    tray, consts, limits = scene.tray_layout(), container_constants_of(scene), scene.slosh_limits()
    options = RefineOptions.from_scene(scene)
    t0 = time.perf_counter()
    problem = build_refinement(path, robot_path, tray, consts, limits, options)
    build_s = time.perf_counter() - t0
    solves, law = [], None
    for _ in range(repeats):
        law = solve_refinement(problem, kin, eta_scale=OCP_LIMIT_MARGIN)  # as the first round plans
        solves.append(float(law.diagnostics["solve_time_s"]))
    assert law is not None
    full = refine(path, robot_path, tray, consts, limits, options, guess=kin)  # with its NL-check rounds
    ours_ver = verify(PathMotion(path, law), tray, consts, limits, model="NL", rest_s=scene.slosh.rest_s)
    out: dict[str, Any] = {
        "scene": scene.name, "model": options.model, "n_intervals": options.n_intervals,
        "constrained": list(problem.constrained), "containers": tray.count,
        "ours": {"t_end_s": law.t_end_s, "solve_median_s": statistics.median(solves), "solves_s": solves,
                 "iterations": law.diagnostics["iterations"], "build_s": build_s,
                 "jit": dict(problem.build_diagnostics), "nl_peak_mm": ours_ver.eta_max_m * 1e3,
                 "nl_passed": ours_ver.passed, "toppra_t_end_s": kin.t_end_s,
                 "refine": {"rounds": full.rounds, "solve_s": full.solve_time_s, "t_end_s": full.law.t_end_s,
                            "nl_passed": full.verification.passed}},
    }
    if thesis_style:
        sys.path.insert(0, str(REPO_ROOT))
        from bench.thesis_style import solve_thesis_style

        ts = solve_thesis_style(path, tray, consts, limits, model=options.model, robot_path=robot_path,
                                jerk_weight_s6=options.jerk_weight_s6, jerk_max=options.jerk_max or 1000.0,
                                n_intervals=options.n_intervals, max_wall_time_s=thesis_max_wall_s)
        ts_law = ts.get("law")
        ts_ver = (verify(PathMotion(path, ts_law), tray, consts, limits, model="NL", rest_s=scene.slosh.rest_s)
                  if ts_law is not None else None)
        out["thesis_style"] = {"t_end_s": ts.get("t_end_s"), "solve_s": ts.get("solve_time_s"),
                               "status": ts.get("status"), "iterations": ts.get("iterations"),
                               "nl_peak_mm": None if ts_ver is None else ts_ver.eta_max_m * 1e3,
                               "nl_passed": None if ts_ver is None else ts_ver.passed}
        out["speedup"] = ts["solve_time_s"] / out["ours"]["solve_median_s"]
        out["t_end_not_longer"] = law.t_end_s <= (ts.get("t_end_s") or float("inf")) + 1e-9
    out["targets"] = {"solve_median_le_0.5_s": out["ours"]["solve_median_s"] <= SOLVE_TARGET_S,
                      "speedup_ge_30": out.get("speedup", 0.0) >= SPEEDUP_TARGET}
    return out


if __name__ == "__main__":
    result = bench_ocp()
    print(json.dumps(result, indent=2, default=float))
