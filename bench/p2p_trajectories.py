"""Point-to-point planning (thesis ch. 4, tables 4.4-4.6) on the nine trajectory scenes.

For each scene (free tray, thesis set-up: R 49 mm, h 80 mm, pitch 150 mm, 15 mm limit, L_p in the
OCP, NL check) three pipeline runs, each of them the whole `sloshplan run` pipeline without export:
- the assigned path (the scene as shipped);
- `kind: waypoints` through the waypoints with `optimize_path: true`: the spline through them
  (refine), then point to point from it (the p2p stage);
- `kind: volumes` through 50 mm spheres around them with `optimize_path: true`.
Waypoints (our reading of figs. 4.2-4.3 and 4.12-4.13): Path 1, its point at s = 0.5; Path 2,
its 8 inner corner points (the control points, each used twice in the scene). The passage times
float (the thesis fixes them). `solve` is the OCP solve time of the stage (refine: all its rounds;
point to point: all its rounds), not the wall time. Writes docs/P2P.md.

    .venv/bin/python bench/p2p_trajectories.py [-o docs/P2P.md] [--scenes trajectory_2_8 ...]
"""

from __future__ import annotations

import argparse
import copy
import datetime as dt
import os
import platform
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("SLOSHPLAN_COMPILE_WAIT_S", "inf")  # time compiled problems, not the virtual machine

import numpy as np  # noqa: E402
import yaml  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SCENES = [f"trajectory_{t}_{n}" for t in ("1a", "1b", "2") for n in (4, 6, 8)]
ROBOT_SCENES = ["experiment_2", "matrix_arc_nofriction"]
"""On the Comau: experiment_2's corners (thesis sec. 5.3.4) and the MATRIX arc's control points
(its 9 middle ones as volumes) as 50 mm way-volumes, or as waypoints."""
VOLUME_RADIUS_M = 0.05
THESIS = {  # tables 4.4-4.6: assigned path, assigned points, assigned volumes (s), for 4 / 6 / 8
    "1a": ((2.28, 2.45, 2.63), (2.20, 2.37, 2.53), (2.15, 2.33, 2.49)),
    "1b": ((2.87, 3.33, 3.71), (2.54, 2.95, 3.33), (2.51, 2.93, 3.32)),
    "2": ((4.73, 4.87, 5.01), (4.95, 4.95, 4.95), (4.14, 4.14, 4.14)),
}
THESIS_SOLVE = {  # t_calc (s) of the same tables
    "1a": ((11.89, 12.45, 13.02), (16.22, 18.19, 22.11), (16.68, 15.11, 13.63)),
    "1b": ((11.75, 10.18, 13.18), (20.23, 25.23, 69.56), (22.00, 49.70, 44.94)),
    "2": ((89.70, 71.57, 129.89), (20.19, 18.48, 15.33), (26.55, 15.73, 18.03)),
}


def waypoints(raw: dict) -> np.ndarray:
    """Start, the waypoints, goal (m) of a shipped trajectory scene."""
    from sloshplan.pipeline.scene import parse_scene
    from sloshplan.stages.path import build_path

    ctrl = np.asarray(raw["motion"]["control_points_m"], dtype=float)
    if ctrl.shape[0] > 11:  # Path 2: each corner is used twice
        return ctrl[::2]
    if raw.get("robot") is not None:  # the MATRIX arc: its control points
        return ctrl
    path = build_path(parse_scene(raw).motion_spec())
    return path.position_m(np.array([0.0, 0.5, 1.0]))


def point_scene(raw: dict, kind: str) -> dict:
    out = copy.deepcopy(raw)
    out["name"] = f"{raw['name']}-{kind}"
    out["motion"] = {"kind": kind, "points_m": waypoints(raw).tolist(), "theta_rad": raw["motion"]["theta_rad"],
                     "optimize_path": True}
    if kind == "volumes":
        out["motion"]["volume_radius_m"] = VOLUME_RADIUS_M
    out.setdefault("optimizer", {})["jit"] = "on"  # the p2p NLP compiled to C per shape (refine: "auto" too)
    return out


def run_one(raw: dict) -> dict:
    from sloshplan.pipeline.run import run
    from sloshplan.pipeline.scene import parse_scene

    t0 = time.perf_counter()
    res = run(parse_scene(raw))
    rec: dict = {"wall_s": time.perf_counter() - t0}
    if res.refinement is None:
        rec["error"] = res.error.one_line() if res.error else "no plan"
        return rec
    rec.update(spline_t_end_s=res.refinement.law.t_end_s, spline_solve_s=res.refinement.solve_time_s)
    p2p_rec = res.record("p2p")
    if p2p_rec is not None and p2p_rec.status != "skipped":
        rec["p2p_stage_wall_s"] = p2p_rec.wall_s
    pl = res.planner or {}
    rec["planner"] = {k: pl.get(k) for k in ("kept", "why", "p2p_t_end_s", "p2p_solve_time_s", "p2p_rounds")}
    if pl.get("joints"):
        rec["joints"] = {"qd_ratio_max": max(pl["joints"]["qd_ratio_max"]), "sigma_min": pl["joints"]["sigma_min"]}
    if res.p2p is not None:
        ver = res.p2p.verification
        rec.update(p2p_t_end_s=res.p2p.motion.t_end_s, p2p_solve_s=res.p2p.solve_time_s, p2p_rounds=res.p2p.rounds,
                   p2p_passed=bool(ver.passed) and all(c.passed for c in ver.containers),
                   p2p_containers=len(ver.containers), p2p_peak_mm=1e3 * ver.eta_max_m)
    return rec


def run_scene(name: str) -> dict:
    raw = yaml.safe_load((ROOT / "data" / "scenes" / f"{name}.yaml").read_text())
    rec = {"scene": name, "assigned": run_one(raw)}
    for kind in ("waypoints", "volumes"):
        rec[kind] = run_one(point_scene(raw, kind))
    return rec


def _t(rec: dict, key: str, solve: str) -> str:
    if key not in rec:
        why = rec.get("error") or (rec.get("planner") or {}).get("why") or "-"
        return f"- ({why[:100]})"
    return f"{rec[key]:.3f} / {rec[solve]:.2f}"


def _change(rec: dict) -> str:
    if "p2p_t_end_s" not in rec:
        return "-"
    return f"{100.0 * (rec['p2p_t_end_s'] / rec['spline_t_end_s'] - 1.0):+.1f} %"


def markdown(records: list[dict], wall_s: float) -> str:
    out = ["# Point-to-point planning (thesis ch. 4, tables 4.4-4.6)", "",
           f"Generated by `bench/p2p_trajectories.py` on {dt.datetime.now(dt.timezone.utc):%Y-%m-%d %H:%M} UTC "
           f"({platform.platform()}, {os.cpu_count()} cores; the machine was shared, solve times are "
           "load-dependent). Free tray, the thesis set-up; see the script's docstring. Each cell: "
           "t_end (s) / OCP solve time (s). 'spline' is the whole pipeline through the points or volumes "
           "(refine on the spline path), 'optimized' the p2p stage started from it (`motion.optimize_path: "
           "true`, passage times free); 'change' is optimized against its spline plan. 'NL ok' = the "
           "optimized plan passes the continuous NL check on every container.", "",
           "| scene | assigned path | spline, waypoints | optimized, waypoints | change | spline, volumes "
           "| optimized, volumes | change | NL ok (wp / vol) | thesis path / points / volumes (t_end; t_calc) |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    for r in records:
        if r["scene"] in ROBOT_SCENES:
            continue
        traj, n = r["scene"].split("_")[1], int(r["scene"].split("_")[2])
        i = (n - 4) // 2
        th = " / ".join(f"{THESIS[traj][k][i]:.2f}" for k in range(3))
        th_solve = " / ".join(f"{THESIS_SOLVE[traj][k][i]:.1f}" for k in range(3))
        a, w, v = r["assigned"], r["waypoints"], r["volumes"]
        ok = " / ".join(str(x.get("p2p_passed", "-")) for x in (w, v))
        out.append(f"| {r['scene']} | {_t(a, 'spline_t_end_s', 'spline_solve_s')} | "
                   f"{_t(w, 'spline_t_end_s', 'spline_solve_s')} | {_t(w, 'p2p_t_end_s', 'p2p_solve_s')} | "
                   f"{_change(w)} | {_t(v, 'spline_t_end_s', 'spline_solve_s')} | {_t(v, 'p2p_t_end_s', 'p2p_solve_s')} "
                   f"| {_change(v)} | {ok} | {th}; {th_solve} |")
    robots = [r for r in records if r["scene"] in ROBOT_SCENES]
    if robots:
        out += ["", "## On the Comau SMART-SiX (joint position, velocity and acceleration rows in the OCP, the export's 500 Hz joint re-check)", "",
                "| scene | assigned path | spline, waypoints | optimized, waypoints | change | spline, volumes "
                "| optimized, volumes | change | NL ok (wp / vol) | peak qd / qd_max, sigma_min (wp; vol) |",
                "|---|---|---|---|---|---|---|---|---|---|"]
        for r in robots:
            a, w, v = r["assigned"], r["waypoints"], r["volumes"]
            ok = " / ".join(str(x.get("p2p_passed", "-")) for x in (w, v))
            jt = "; ".join(f"{x['joints']['qd_ratio_max']:.3f}, {x['joints']['sigma_min']:.3f}" if x.get("joints") else "-"
                           for x in (w, v))
            out.append(f"| {r['scene']} | {_t(a, 'spline_t_end_s', 'spline_solve_s')} | "
                       f"{_t(w, 'spline_t_end_s', 'spline_solve_s')} | {_t(w, 'p2p_t_end_s', 'p2p_solve_s')} | "
                       f"{_change(w)} | {_t(v, 'spline_t_end_s', 'spline_solve_s')} | "
                       f"{_t(v, 'p2p_t_end_s', 'p2p_solve_s')} | {_change(v)} | {ok} | {jt} |")
    solves = [x["p2p_solve_s"] for r in records for x in (r["waypoints"], r["volumes"]) if "p2p_solve_s" in x]
    if solves:
        walls = [x["p2p_stage_wall_s"] for r in records for x in (r["waypoints"], r["volumes"]) if "p2p_stage_wall_s" in x]
        out += ["", f"Point-to-point solve time: median {np.median(solves):.2f} s, max {max(solves):.2f} s over "
                    f"{len(solves)} plans (target <= 3 s each). The p2p stage's wall time (builds, the first "
                    f"compile of each problem shape's NLP, checks, joint IK): median {np.median(walls):.1f} s, "
                    f"max {max(walls):.1f} s."]
    out += ["", f"Whole run: {wall_s:.0f} s wall.", "", "Notes:", "",
            "- The OCP keeps (g + r_z'') / g >= 0.5 at its nodes. Without it, through Path 2 the optimizer "
            "pulled the tray down at 2 g, where the linear and nonlinear models turn unstable, and the "
            "continuous check found 0.1-0.5 m against the OCP's 15 mm at its nodes. With it the node "
            "values and the check agree to about 1 %, and one tightening round absorbs the rest.",
            "- A '-' with a reason means that case made no plan. On the Comau, experiment_2's top corner "
            "(points_m[7] = [0.6508, 0.5, 1.7176]) has no upright pose, so the waypoint case is refused "
            "(exit 3, naming the point). The assigned path cuts that corner by 25 mm, and the 50 mm "
            "volume lets the optimizer do the same.",
            "- Robot rows: joint position, velocity and acceleration rows at the nodes, first-order in "
            "the pose around IK solutions of the last motion, re-linearized (the kind over its limit "
            "tightened) while the check along the motion finds a ratio over 1; the kept plan passed the "
            "export's 500 Hz joint re-check (the peak column). The Comau's URDF has no acceleration "
            "limits, so its acceleration rows are empty here (tests/test_p2p_pipeline.py binds them).",
            "- Solve times are IPOPT's own, per plan and over all its rounds, with `optimizer.jit: on`. "
            "They were measured on a 2-core machine shared with other sessions, so they move with its "
            "load: an earlier run under a load average of about 6 took two to three times as long. "
            "The compile of each problem shape's NLP happens once and is not counted in them, "
            "but it is counted in the stage wall time.", ""]
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-o", "--output", default=str(ROOT / "docs" / "P2P.md"))
    ap.add_argument("--scenes", nargs="*", default=SCENES + ROBOT_SCENES)
    ap.add_argument("--from-records", help="rebuild the Markdown from a log of this script's printed records")
    args = ap.parse_args()
    if args.from_records:
        import ast

        lines = Path(args.from_records).read_text().splitlines()
        records = [ast.literal_eval(line) for line in lines if line.startswith("{'scene'")]
        wall = sum(x.get("wall_s", 0.0) for r in records for x in (r["assigned"], r["waypoints"], r["volumes"]))
        Path(args.output).write_text(markdown(records, wall))
        print(f"wrote {args.output} from {len(records)} records")
        return
    t0 = time.perf_counter()
    records = []
    for name in args.scenes:
        rec = run_scene(name)
        print(rec, flush=True)
        records.append(rec)
        Path(args.output).write_text(markdown(records, time.perf_counter() - t0))  # after each scene
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
