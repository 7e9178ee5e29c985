"""Benchmark: scene -> toppra law for the thesis' Trajectory 2 on the Comau (target <= 0.3 s).

Trajectory 2 = Path 2 (../shared/reference/README.md sec. 2): 10 points, each used twice as
control points of a degree-4 clamped B-spline, yaw 0 -> pi. Placement: the MATRIX arc scene's
(base at the world origin, tray 0.108 m along the flange z axis, the arc's IK seed).
Timed: scene validation, path, IK along 201 samples (exact q', q''), toppra with the default
tray limits on 200 grid intervals. Median of REPEATS runs after one warm-up (imports). The
baseline, in the same process, is stock toppra on the same joint samples (SplineInterpolator +
JointVelocityConstraint, same grid): the ratio shows what the exact interval constraints cost.

Run: ``python -m bench.path_timing_speed`` from the repository root.
"""

from __future__ import annotations

import copy
import statistics
import time
from typing import Any

import numpy as np

from sloshplan.pipeline.scene import parse_scene
from sloshplan.robot import load_robot
from sloshplan.stages.joints import follow_path
from sloshplan.stages.path import build_path
from sloshplan.stages.timing import time_optimal

TARGET_S = 0.3
REPEATS = 7

PATH2_POINTS_M = [
    [0.1508, -0.5, 1.2176], [0.1508, -0.5, 1.4176], [0.4508, -0.5, 1.5176], [0.4508, -0.2, 1.4176],
    [0.3508, -0.2, 1.4176], [0.3508, 0.2, 1.5176], [0.6508, 0.2, 1.6176], [0.6508, 0.5, 1.7176],
    [0.1508, 0.5, 1.5176], [0.1508, 0.5, 1.2176]]

SCENE: dict[str, Any] = {
    "name": "trajectory-2-comau",
    "robot": {"model": "comau-smartsix", "tool_xyz_m": [0.0, 0.0, 0.108],
              "q_seed_rad": [1.319143, -0.329823, -2.086285, 0.0, -1.756462, 1.822449]},
    "tray": {"row": {"count": 8, "pitch_m": 0.09}},
    "container": {"radius_m": 0.035, "fill_height_m": 0.04},
    "motion": {"kind": "path", "control_points_m": [p for p in PATH2_POINTS_M for _ in range(2)],
               "theta_rad": [0.0, float(np.pi)]},
    "slosh": {"eta_limit_m": 0.015},
}


def scene_to_law(data: dict[str, Any]):
    """The first four stages as the pipeline runs them; returns (law, robot_path, stage times)."""
    times = {}
    t0 = time.perf_counter()
    scene = parse_scene(copy.deepcopy(data))
    t1 = time.perf_counter()
    path = build_path(scene.motion_spec())
    t2 = time.perf_counter()
    robot = load_robot(**scene.robot.load_kwargs())
    rpath = follow_path(path, robot, q_seed_rad=scene.robot.q_seed_rad, n_samples=scene.motion.path_samples)
    t3 = time.perf_counter()
    law = time_optimal(path, rpath, scene.timing_limits(), n_gridpoints=scene.motion.path_samples - 1)
    t4 = time.perf_counter()
    times.update(scene_s=t1 - t0, path_s=t2 - t1, joints_s=t3 - t2, timing_s=t4 - t3, total_s=t4 - t0)
    return law, rpath, times


def stock_toppra(rpath) -> tuple[float, float]:
    """(t_end, wall) of plain toppra on the IK samples: cubic spline of q(s), joint velocity only."""
    import toppra as ta
    import toppra.algorithm as algo
    import toppra.constraint as constraint

    t0 = time.perf_counter()
    spline = ta.SplineInterpolator(np.asarray(rpath.s), np.asarray(rpath.q_rad))
    vel = constraint.JointVelocityConstraint(np.asarray(rpath.qd_max_rad_s))
    inst = algo.TOPPRA([vel], spline, gridpoints=np.asarray(rpath.s), solver_wrapper="seidel")
    traj = inst.compute_trajectory(0.0, 0.0)
    wall = time.perf_counter() - t0
    return float(traj.duration), wall


def bench_path_timing(repeats: int = REPEATS) -> dict[str, Any]:
    """Median wall time (s) of scene -> toppra law for Trajectory 2 on the Comau, and details."""
    t0 = time.perf_counter()
    scene_to_law(SCENE)  # warm-up: imports toppra / pinocchio / casadi
    warmup = time.perf_counter() - t0
    runs = [scene_to_law(SCENE) for _ in range(repeats)]
    law, rpath, _ = runs[-1]
    totals = [r[2]["total_s"] for r in runs]
    stages = {k: statistics.median(r[2][k] for r in runs) for k in ("scene_s", "path_s", "joints_s", "timing_s")}
    stock = [stock_toppra(rpath) for _ in range(repeats)]
    stock_wall = statistics.median(w for _, w in stock)
    median = statistics.median(totals)
    return {
        "benchmark": "path_timing_speed",
        "median_s": median,
        "target_s": TARGET_S,
        "passed": median <= TARGET_S,
        "warmup_s": warmup,
        "stages_median_s": stages,
        "t_end_s": law.t_end_s,
        "binding_constraint": law.diagnostics["binding_constraint"],
        "peak_utilization": dict(law.diagnostics["peak_utilization"]),
        "sigma_min_min": rpath.diagnostics["sigma_min_min"],
        "stock_toppra_t_end_s": stock[-1][0],
        "stock_toppra_wall_s": stock_wall,
        "timing_vs_stock_ratio": stages["timing_s"] / stock_wall,
        "repeats": repeats,
    }


if __name__ == "__main__":  # pragma: no cover
    import json

    print(json.dumps(bench_path_timing(), indent=2))
