"""`sloshplan bench`: the reference scenes, our pipeline and the thesis-style OCP side by side.

Per scene, in one process: the whole pipeline (`pipeline.run.run`: path, joints, toppra, the
sloshing OCP with its NL check, baselines) and the thesis-style formulation of the same problem
(`bench/thesis_style.py`: N = 150, RK4 multiple shooting, free T, linear 5 s guess, IPOPT
defaults), each law then checked by the same NL verifier on every container. Published numbers
(thesis tables 3.x and 5.x, MATRIX) are printed next to ours. Quick mode runs a few scenes (< 2 min),
full mode all of them plus the sec. 3.3.1 sweep, and writes docs/RESULTS.md.
"""

from __future__ import annotations

import datetime as _dt
import importlib
import importlib.util
import json
import logging
import math
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from sloshplan import jit
from sloshplan.pipeline.run import container_constants_of, planned_while_compiling

logger = logging.getLogger(__name__)

REPO_ROOT = Path(__file__).resolve().parents[1]
SCENES_DIR = REPO_ROOT / "data" / "scenes"

QUICK_SCENES: tuple[str, ...] = ("semicircle", "trajectory_1a_4", "matrix_arc")
QUICK_THESIS_STYLE: frozenset[str] = frozenset({"semicircle", "trajectory_1a_4"})
"""Quick mode runs the thesis-style formulation only here (on matrix_arc it takes 100-600 s)."""
THESIS_STYLE_MAX_WALL_S = 240.0
"""Cap on one thesis-style solve in the bench (IPOPT max_wall_time): the full set stays under an
hour. A capped solve reports Maximum_WallTime_Exceeded and its ratio is a lower bound (>=)."""
CAPPED = "Maximum_WallTime_Exceeded"
FULL_SCENES: tuple[str, ...] = (
    "semicircle",
    *(f"trajectory_{t}_{n}" for t in ("1a", "1b", "2") for n in (4, 6, 8)),
    "experiment_1a", "experiment_1b", "experiment_2",
    "matrix_arc", "matrix_arc_nofriction",
)

# Published answers: thesis MODEL.md sec. 6 (tables 3.x), sec. 3.3.1, ch. 5; MATRIX (reference README).
PUBLISHED: dict[str, dict[str, Any]] = {
    "trajectory_1a_4": {"source": "thesis (assigned path, L_p)", "t_end_s": 2.28, "solve_s": 11.89},
    "trajectory_1a_6": {"source": "thesis (assigned path, L_p)", "t_end_s": 2.45, "solve_s": 12.45},
    "trajectory_1a_8": {"source": "thesis (assigned path, L_p)", "t_end_s": 2.63, "solve_s": 13.02},
    "trajectory_1b_4": {"source": "thesis (assigned path, L_p)", "t_end_s": 2.87, "solve_s": 11.75},
    "trajectory_1b_6": {"source": "thesis (assigned path, L_p)", "t_end_s": 3.33, "solve_s": 10.18},
    "trajectory_1b_8": {"source": "thesis (assigned path, L_p)", "t_end_s": 3.71, "solve_s": 13.18},
    "trajectory_2_4": {"source": "thesis (assigned path, L_p)", "t_end_s": 4.73, "solve_s": 89.70},
    "trajectory_2_6": {"source": "thesis (assigned path, L_p)", "t_end_s": 4.87, "solve_s": 71.57},
    "trajectory_2_8": {"source": "thesis (assigned path, L_p)", "t_end_s": 5.01, "solve_s": 129.89},
    "semicircle": {"source": "thesis sec. 3.3.1 (best of six initial laws; 1.7239 s from the others)",
                   "t_end_s": 1.5319, "solve_s": None},
    "experiment_1a": {"source": "thesis ch. 5 (measured run, 15 mm); gamma IC 19.0 %, EC 37.4 %",
                      "t_end_s": 2.01, "solve_s": None, "gamma_percent": {"IC": 19.0, "EC": 37.4}},
    "experiment_1b": {"source": "thesis ch. 5 (measured run, 15 mm); gamma IC 52.8 %, EC 54.1 %",
                      "t_end_s": 2.52, "solve_s": None, "gamma_percent": {"IC": 52.8, "EC": 54.1}},
    "experiment_2": {"source": "thesis ch. 5 (measured run, 15 mm); gamma vs a 6 s law IC 60.2 %, EC 71.2 %",
                     "t_end_s": 4.24, "solve_s": None, "gamma_percent": {"IC": 60.2, "EC": 71.2}},
    "matrix_arc": {"source": "MATRIX (MATLAB, friction on; Python port 113-600 s)", "t_end_s": 1.8413,
                   "solve_s": 185.0},
    "matrix_arc_nofriction": {"source": "MATRIX's answer is with friction (1.8413 s)", "t_end_s": None,
                              "solve_s": None},
}

CLAIMS = (
    # (scene, description, check(record) -> bool | None)
    ("matrix_arc", "t_end <= 1.8413 s (MATRIX), NL-verified",
     lambda r: _ours(r, "t_end_s") is not None and r["ours"]["t_end_s"] <= 1.8413 and r["ours"]["passed"]),
    ("matrix_arc", "OCP solve <= 1 s", lambda r: _ours(r, "solve_time_s") is not None
     and r["ours"]["solve_time_s"] <= 1.0),
    ("matrix_arc_nofriction", "planned and NL-verified", lambda r: bool(_ours(r, "passed"))),
    ("semicircle", "t_end <= 1.5319 s (thesis' best of six)",
     lambda r: _ours(r, "t_end_s") is not None and r["ours"]["t_end_s"] <= 1.5319),
    ("semicircle", ">= 30x faster than the thesis-style formulation (OCP solve, all rounds to an NL-verified plan)",
     lambda r: r.get("speed_ratio") is not None and r["speed_ratio"] >= 30.0),
    ("semicircle", ">= 30x faster than the thesis-style formulation on the same problem (our first round: "
     "same model, limits and constraints)",
     lambda r: r.get("speed_ratio_first_round") is not None and r["speed_ratio_first_round"] >= 30.0),
)


def _ours(record: Mapping[str, Any], key: str) -> Any:
    return (record.get("ours") or {}).get(key)


def _thesis_style_module():
    """bench/thesis_style.py (installed as sloshplan.bench if packaged, else from the repository)."""
    try:
        return importlib.import_module("sloshplan.bench.thesis_style")
    except ImportError:
        pass
    file = REPO_ROOT / "bench" / "thesis_style.py"
    spec = importlib.util.spec_from_file_location("sloshplan_bench_thesis_style", file)
    if spec is None or spec.loader is None or not file.exists():
        raise ImportError(f"thesis-style formulation not found at {file}")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def machine_info() -> dict[str, Any]:
    """Where and when the numbers were measured."""
    import casadi

    return {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cores": os.cpu_count(), "python": platform.python_version(), "casadi": casadi.__version__,
            "date_utc": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
            "load_avg_1min_at_start": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None}


def _real_runner(scene: Any) -> Any:
    from sloshplan.pipeline.run import run

    return run(scene, base_dir=SCENES_DIR)


def _real_thesis_solver(**kwargs: Any) -> dict[str, Any]:
    return _thesis_style_module().solve_thesis_style(**kwargs)


def _verify_law(path: Any, law: Any, scene: Any) -> Any:
    from sloshplan.stages.artifacts import PathMotion
    from sloshplan.stages.verify import verify

    return verify(PathMotion(path, law), scene.tray_layout(), container_constants_of(scene), scene.slosh_limits(),
                  model=scene.slosh.verify_model, rest_s=scene.slosh.rest_s)


def _timed_run(runner: Callable[[Any], Any], scene: Any, rec: dict[str, Any]) -> Any:
    """Our run of `scene`, timed into rec["pipeline_wall_s"]. A first run of a new shape that
    planned on the virtual machine while its compile went on is kept as the cold one
    (rec["cold_wall_s"], rec["cold_ocp_build"]); the scene is then run again on the compiled
    problem once the compile has ended, and that run is the record's."""
    t0 = time.perf_counter()
    result = runner(scene)
    rec["pipeline_wall_s"] = time.perf_counter() - t0
    if planned_while_compiling(result) and jit.wait_for_compiles(BACKGROUND_COMPILES_WAIT_S):
        rec["cold_wall_s"], rec["cold_ocp_build"] = rec["pipeline_wall_s"], "virtual machine"
        t0 = time.perf_counter()
        result = runner(scene)
        rec["pipeline_wall_s"] = time.perf_counter() - t0
    return result


def bench_scene(name: str, *, runner: Callable[[Any], Any] | None = None,
                thesis_solver: Callable[..., dict[str, Any]] | None = None,
                thesis_style: bool = True, max_wall_time_s: float | None = THESIS_STYLE_MAX_WALL_S
                ) -> dict[str, Any]:
    """One scene: our pipeline, then the thesis-style OCP on the same path, tray, limits and model."""
    from sloshplan.pipeline.scene import load_scene

    runner = runner or _real_runner
    thesis_solver = thesis_solver or _real_thesis_solver
    scene = load_scene(SCENES_DIR / f"{name}.yaml")
    tray = scene.tray_layout()
    rec: dict[str, Any] = {"scene": name, "containers": tray.count, "model": scene.optimizer.model,
                           "robot": scene.robot is not None, "published": PUBLISHED.get(name, {})}
    result = _timed_run(runner, scene, rec)
    rec["stages"] = {r.name: {"wall_s": r.wall_s, "status": r.status} for r in result.records}
    ref = result.refinement
    if result.error is not None:
        rec["error"] = f"{type(result.error).__name__} in {result.failed_stage}: {result.error.one_line()}"
    if ref is not None:
        ver = ref.verification
        history = tuple(getattr(ref, "history", None) or ())
        rec["ours"] = {
            "t_end_s": ref.law.t_end_s, "solve_time_s": ref.solve_time_s,
            "build_time_s": getattr(ref, "build_time_s", None), "rounds": ref.rounds,
            "round_models": [h.get("model") for h in history],
            "round_solvers": [h.get("solver") for h in history],
            "transcription": (ref.law.diagnostics or {}).get("transcription"),
            "first_round_solve_s": history[0].get("solve_time_s") if history else None,
            "passed": bool(ver.passed), "verify_model": ver.model,
            "eta_max_mm": [1e3 * c.eta_max_m for c in ver.containers],
            "eta_residual_max_mm": [1e3 * c.eta_residual_max_m for c in ver.containers],
            "toppra_t_end_s": None if result.timing is None else result.timing.t_end_s,
            "ocp_build": (getattr(ref, "build", None) or {}).get("ocp_build"),
        }
        gammas = {}
        for bname, b in ((ref.baselines or {}).get("baselines") or {}).items():
            gammas[bname] = {"gamma_percent": b.get("gamma_percent"),
                             "eta_max_mm": [1e3 * v for v in b.get("eta_max_m", [])]}
        rec["ours"]["baselines"] = gammas
    if thesis_style and result.path is not None:
        kwargs = dict(path=result.path, tray=tray, constants=container_constants_of(scene), limits=scene.slosh_limits(),
                      model=scene.optimizer.model, robot_path=result.robot_path,
                      jerk_weight_s6=scene.optimizer.jerk_weight_s6, jerk_max=scene.optimizer.jerk_max,
                      max_wall_time_s=max_wall_time_s,
                      jerk_cost=getattr(scene.optimizer, "jerk_cost", "integral"))
        t1 = time.perf_counter()
        try:
            ts = thesis_solver(**kwargs)
        except Exception as exc:  # noqa: BLE001 - the baseline may crash; the bench reports it
            logger.warning("thesis-style on %s raised %s", name, exc)
            ts = {"status": f"raised {type(exc).__name__}: {exc}", "t_end_s": None, "solve_time_s": None,
                  "law": None}
        tsr = {"t_end_s": ts.get("t_end_s"), "solve_time_s": ts.get("solve_time_s"),
               "status": ts.get("status"), "iterations": ts.get("iterations"),
               "wall_s": time.perf_counter() - t1}
        if ts.get("law") is not None:
            try:
                v = _verify_law(result.path, ts["law"], scene)
                tsr.update(passed=bool(v.passed), eta_max_mm=[1e3 * c.eta_max_m for c in v.containers])
            except Exception as exc:  # noqa: BLE001
                tsr["verify_error"] = str(exc)
        rec["thesis_style"] = tsr
        ours_solve = _ours(rec, "solve_time_s")
        if ours_solve and tsr["solve_time_s"]:
            rec["speed_ratio"] = tsr["solve_time_s"] / ours_solve
            rec["speed_ratio_pipeline"] = tsr["solve_time_s"] / rec["pipeline_wall_s"]
            first = _ours(rec, "first_round_solve_s")
            if first:  # the same problem as the thesis-style one: our first round, the scene's model
                rec["speed_ratio_first_round"] = tsr["solve_time_s"] / first
            rec["speed_ratio_is_lower_bound"] = tsr["status"] == CAPPED
    return rec


def _changes(values: Sequence[Any] | None) -> list[Any]:
    """The values with consecutive repeats dropped: what the rounds went through, in order."""
    kept = [v for v in values or [] if v]
    return [v for i, v in enumerate(kept) if i == 0 or v != kept[i - 1]]


def _rounds(ours: Mapping[str, Any]) -> str:
    """'2' or '3 (Lp>NL)' when the rounds changed the OCP's model."""
    changes = _changes(ours.get("round_models"))
    n = ours.get("rounds", "-")
    return f"{n} ({'>'.join(changes)})" if len(changes) > 1 else str(n)


def _solvers(ours: Mapping[str, Any]) -> str:
    """'fatrop / rk4', or 'fatrop>ipopt / ...' when a round fell back to IPOPT."""
    return f"{'>'.join(_changes(ours.get('round_solvers'))) or '-'} / {ours.get('transcription') or '-'}"


def _fmt(v: Any, spec: str = ".3f", none: str = "-") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return none
    return format(v, spec)


def results_markdown(records: Sequence[Mapping[str, Any]], machine: Mapping[str, Any],
                     claims: Sequence[Mapping[str, Any]], sweep: Mapping[str, Any] | None = None,
                     title: str = "sloshplan benchmark results", wall_s: float | None = None,
                     replanner: Mapping[str, Any] | None = None,
                     replanner_native: Mapping[str, Any] | None = None) -> str:
    """The benchmark as Markdown (docs/RESULTS.md in full mode)."""
    out = [f"# {title}", "",
           f"Generated by `sloshplan bench{' --full' if sweep is not None else ''}` on {machine['date_utc']}: "
           f"{machine['platform']}, {machine['processor']}, {machine['cores']} cores, Python "
           f"{machine['python']}, CasADi {machine['casadi']}; load average at start "
           f"{machine.get('load_avg_1min_at_start', '-')} (the machine is shared: times are wall times).", "",
           "Ours: the whole pipeline (`sloshplan.pipeline.run.run`); 'OCP' is the sloshing OCP's solve time "
           "summed over its NL-check rounds (a round planned with L_p that fails the NL check is re-planned "
           "with NL: 'Lp>NL'). Thesis-style: `bench/thesis_style.py` (N = 150, RK4 multiple "
           "shooting, free T, linear 5 s guess, IPOPT defaults), same path, tray, limits and model, run in "
           "the same process. Peaks: NL-verified, every container, mm. Ratio = thesis-style solve / our OCP "
           "solve, all rounds; 'ratio, 1st round' = the same over our first round alone, which solves the "
           "thesis-style problem (same model, limits, residual bound) (>= when the thesis-style solve hit the bench's cap of "
           f"{THESIS_STYLE_MAX_WALL_S:.0f} s, IPOPT max_wall_time). The thesis-style formulation has no "
           "friction constraints (MODEL.md sec. 5); on matrix_arc ours has them.", "",
           "| scene | n | model | ours t_end (s) | OCP (s) | rounds | solver / transcription | pipeline (s) "
           "| NL peaks (mm) | passed | thesis-style t_end (s) | solve (s) | status | its NL peak (mm) | ratio "
           "| ratio, 1st round | published t_end / solve (s) |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in records:
        o, t, p = r.get("ours") or {}, r.get("thesis_style") or {}, r.get("published") or {}
        peaks = ", ".join(f"{v:.2f}" for v in o.get("eta_max_mm", [])) or "-"
        ts_peak = _fmt(max(t["eta_max_mm"]), ".2f") if t.get("eta_max_mm") else "-"
        pub = f"{_fmt(p.get('t_end_s'), '.4g')} / {_fmt(p.get('solve_s'), '.4g')}" if p else "-"
        out.append(f"| {r['scene']} | {r['containers']} | {r['model']} | {_fmt(o.get('t_end_s'), '.4f')} | "
                   f"{_fmt(o.get('solve_time_s'))} | {_rounds(o)} | {_solvers(o)} | "
                   f"{_fmt(r.get('pipeline_wall_s'), '.2f')} | "
                   f"{peaks} | {o.get('passed', '-')} | {_fmt(t.get('t_end_s'), '.4f')} | "
                   f"{_fmt(t.get('solve_time_s'), '.2f')} | {t.get('status', '-')} | {ts_peak} | "
                   f"{'>= ' if r.get('speed_ratio_is_lower_bound') else ''}{_fmt(r.get('speed_ratio'), '.1f')} | "
                   f"{'>= ' if r.get('speed_ratio_is_lower_bound') else ''}"
                   f"{_fmt(r.get('speed_ratio_first_round'), '.1f')} | {pub} |")
    errors = [r for r in records if r.get("error")]
    if errors:
        out += ["", "Failures:", ""] + [f"- {r['scene']}: {r['error']}" for r in errors]
    out += ["", "Published sources: " + "; ".join(f"{r['scene']}: {r['published'].get('source')}"
                                                  for r in records if r.get("published")), ""]
    base_rows = [(r["scene"], name, b) for r in records for name, b in ((r.get("ours") or {}).get("baselines")
                                                                        or {}).items()]
    if base_rows:
        out += ["## Baselines of equal duration (NL), peak reduction gamma (eq. 5.9) per container", "",
                "| scene | baseline | its NL peaks (mm) | gamma per container (%) | thesis gamma (%) |",
                "|---|---|---|---|---|"]
        for scene, name, b in base_rows:
            pub = PUBLISHED.get(scene, {}).get("gamma_percent")
            pubs = ", ".join(f"{k} {v}" for k, v in pub.items()) if pub and name == "modified_trapezoid" else "-"
            out.append(f"| {scene} | {name} | {', '.join(f'{v:.2f}' for v in b['eta_max_mm'])} | "
                       f"{', '.join(_fmt(g, '.1f') for g in (b['gamma_percent'] or []))} | {pubs} |")
        out.append("")
    from sloshplan.pipeline.bench_replan import moved_goal_markdown, replanner_markdown

    out += moved_goal_markdown(records) + replanner_markdown(replanner) + replanner_markdown(replanner_native)
    out += ["## Claims (issues 6 and 10)", "", "| scene | claim | holds |", "|---|---|---|"]
    out += [f"| {c['scene']} | {c['claim']} | {c['holds']} |" for c in claims]
    if sweep is not None:
        out += ["", "## Initial-guess sweep (thesis sec. 3.3.1, table 3.2)", "", sweep.get("markdown", ""),
                f"Parameter box (Halton points): {json.dumps(sweep.get('bounds'))}, fill height "
                f"{sweep.get('fill_height_m')} m, OCP model {sweep.get('model')}, check {sweep.get('verify_model')}."]
    if wall_s is not None:
        out += ["", f"Whole `bench{' --full' if sweep is not None else ''}` run: {wall_s:.0f} s wall."]
    return "\n".join(out) + "\n"


REPLAN_SCENE = "matrix_arc"
MOVED_OVER_WARM_MAX = 1.25
REPLAN_MEDIAN_WALL_MAX_S = 0.150
REPLAN_MEDIAN_SOLVE_MAX_S = 0.050


def replan_claims(records: Sequence[Mapping[str, Any]], replanner: Mapping[str, Any] | None) -> list[dict[str, Any]]:
    """Issue 10's claims: a moved goal costs a solve, not a compile; Planner.replan is fast and verified."""
    out = []
    by_name = {r["scene"]: r for r in records}
    for scene in ("matrix_arc", "trajectory_1a_8"):
        m = (by_name.get(scene) or {}).get("replan")
        holds: Any = "not run" if m is None else bool(m.get("moved_over_warm") is not None
                                                     and m["moved_over_warm"] <= MOVED_OVER_WARM_MAX)
        out.append({"scene": scene, "claim": f"goal moved 2 cm: run wall <= {MOVED_OVER_WARM_MAX}x the identical "
                                             "scene's (same process)", "holds": holds})
    wall = (f"Planner.replan, 12 goal moves of 1-5 cm: median wall <= {REPLAN_MEDIAN_WALL_MAX_S * 1e3:.0f} ms "
            "with the NL check of every container")
    return out + _replanner_claims(REPLAN_SCENE, replanner, wall)


def _replanner_claims(scene: str, rep: Mapping[str, Any] | None, wall_claim: str) -> list[dict[str, Any]]:
    """The re-plan targets on one re-plan record: median wall, median OCP solve, all verified."""
    r = rep or {}
    checks = ((wall_claim, r.get("median_wall_s") is not None and r["median_wall_s"] <= REPLAN_MEDIAN_WALL_MAX_S),
              (f"Planner.replan: median OCP solve <= {REPLAN_MEDIAN_SOLVE_MAX_S * 1e3:.0f} ms",
               r.get("median_solve_s") is not None and r["median_solve_s"] <= REPLAN_MEDIAN_SOLVE_MAX_S),
              ("Planner.replan: every plan verified (the walk's too)",
               bool(r.get("all_verified")) and bool((r.get("walk") or {}).get("all_verified", True))))
    return [{"scene": scene, "claim": claim, "holds": ok if rep else "not run"} for claim, ok in checks]


def native_replan_claims(replanner: Mapping[str, Any] | None) -> list[dict[str, Any]]:
    """The re-plan targets again with native builds (`sloshplan prepare`); none when not run."""
    if not replanner:
        return []
    wall = f"Planner.replan: median wall <= {REPLAN_MEDIAN_WALL_MAX_S * 1e3:.0f} ms"
    return _replanner_claims(f"{REPLAN_SCENE} (native builds)", replanner, wall)


def evaluate_claims(records: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    by_name = {r["scene"]: r for r in records}
    out = []
    for scene, claim, check in CLAIMS:
        rec = by_name.get(scene)
        holds: Any = "not run"
        if rec is not None:
            try:
                holds = bool(check(rec))
            except (KeyError, TypeError):
                holds = False
        out.append({"scene": scene, "claim": claim, "holds": holds})
    return out


def run_bench(*, full: bool = False, out_dir: Path, scenes: Sequence[str] | None = None,
              sweep: bool | None = None, runner: Callable[[Any], Any] | None = None,
              thesis_solver: Callable[..., dict[str, Any]] | None = None,
              results_md: Path | None = None, echo: Callable[[str], None] = print) -> dict[str, Any]:
    """Benchmark the reference scenes; write bench.json and bench.md into `out_dir`.

    ``full``: every reference scene and the sec. 3.3.1 sweep, and docs/RESULTS.md (when run from
    the repository; ``results_md`` overrides the file). ``scenes`` overrides the scene list,
    ``runner`` / ``thesis_solver`` replace the real stages (tests). Compiles are waited for
    (`jit.compile_wait`, within each run's time budget): the bench times compiled problems.
    """
    from sloshplan.pipeline.bench_replan import native_builds

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    names = tuple(scenes) if scenes is not None else (FULL_SCENES if full else QUICK_SCENES)
    machine = machine_info()
    t0 = time.perf_counter()
    # the libraries a run compiles, whatever `sloshplan prepare` built here
    with jit.compile_wait(math.inf), native_builds(False):
        if runner is None and names:
            _warm_up(names[0], echo)
        records = [_bench_one(name, runner, thesis_solver, full or scenes is not None or name in QUICK_THESIS_STYLE,
                              echo) for name in names]
        replanner = _replanner(runner is None and REPLAN_SCENE in names and not full, echo)
    replanner_native = None
    if runner is None and REPLAN_SCENE in names and full:
        with jit.compile_wait(math.inf):
            replanner, replanner_native = _replanners_both_builds(echo)
    sweep_summary = None
    if sweep if sweep is not None else full:
        from sloshplan.pipeline.batch import run_sweep

        echo("bench: sweep of thesis sec. 3.3.1 ...")
        sweep_summary = run_sweep(out_dir=out_dir)
        echo(sweep_summary["markdown"])
    claims = evaluate_claims(records) + replan_claims(records, replanner) + native_replan_claims(replanner_native)
    sweep_record = None if sweep_summary is None else {k: v for k, v in sweep_summary.items() if k != "results"}
    summary = {"machine": machine, "full": full, "wall_s": time.perf_counter() - t0, "scenes": records,
               "replanner": replanner, "replanner_native": replanner_native, "claims": claims, "sweep": sweep_record}
    _write_outputs(summary, out_dir, sweep_summary, results_md if full else None, full)
    for c in claims:
        echo(f"claim {c['scene']}: {c['claim']}: {c['holds']}")
    return summary


def _echo_medians(echo: Callable[[str], None], label: str, rep: Mapping[str, Any]) -> None:
    echo(f"  {label}median wall {_fmt(rep['median_wall_s'])} s, median OCP {_fmt(rep['median_solve_s'])} s, "
         f"all verified {rep['all_verified']}")
    walk = rep.get("walk") or {}
    if walk.get("moves"):
        echo(f"  {label}walk: median wall {_fmt(walk['median_wall_s'])} s, median OCP {_fmt(walk['median_solve_s'])} s, "
             f"all verified {walk['all_verified']}")


def _replanner(wanted: bool, echo: Callable[[str], None]) -> dict[str, Any] | None:
    """The re-plan bench on REPLAN_SCENE (one series, the libraries as loaded), or None."""
    if not wanted:
        return None
    from sloshplan.pipeline.bench_replan import bench_replanner

    echo(f"bench: Planner.replan on {REPLAN_SCENE} ...")
    rep = bench_replanner(SCENES_DIR / f"{REPLAN_SCENE}.yaml")
    _echo_medians(echo, "", rep)
    return rep


def _replanners_both_builds(echo: Callable[[str], None]) -> tuple[dict[str, Any], dict[str, Any]]:
    """The re-plan bench on REPLAN_SCENE with the -O1 libraries and with native builds, alternating."""
    from sloshplan.pipeline.bench_replan import bench_replan_builds

    echo(f"bench: Planner.replan on {REPLAN_SCENE}, -O1 and native builds alternating ...")
    o1, native = bench_replan_builds(SCENES_DIR / f"{REPLAN_SCENE}.yaml")
    _echo_medians(echo, "-O1: ", o1)
    _echo_medians(echo, "native: ", native)
    return o1, native


def _warm_up(name: str, echo: Callable[[str], None]) -> None:
    """One untimed run: imports, solver libraries and the on-disk JIT cache are loaded once per
    process and would otherwise be charged to whichever scene comes first."""
    from sloshplan.pipeline.scene import load_scene

    echo(f"bench: warm-up on {name} (not recorded)")
    try:
        _real_runner(load_scene(SCENES_DIR / f"{name}.yaml"))
    except Exception as exc:  # noqa: BLE001 - the timed run reports the failure
        logger.warning("warm-up on %s failed: %s", name, exc)
    _let_compiles_end(echo)


BACKGROUND_COMPILES_WAIT_S = 900.0
"""How long the bench waits for compiles a run left in the background (gcc on a new shape:
15-55 s at -O1 here) before it times the runs that should load them."""


def _let_compiles_end(echo: Callable[[str], None]) -> None:
    """Wait for the background compiles of the cache, so that the warm and moved-goal runs (and
    the scenes after) load the libraries rather than plan on the virtual machine meanwhile."""
    t0 = time.perf_counter()
    if not jit.wait_for_compiles(BACKGROUND_COMPILES_WAIT_S):
        echo(f"  background compiles still running after {BACKGROUND_COMPILES_WAIT_S:.0f} s")
    elif time.perf_counter() - t0 > 0.5:
        echo(f"  waited {time.perf_counter() - t0:.1f} s for background compiles")


def _bench_one(name: str, runner: Callable[[Any], Any] | None, thesis_solver: Callable[..., dict[str, Any]] | None,
               thesis_style: bool, echo: Callable[[str], None]) -> dict[str, Any]:
    """One scene's record (its error when it breaks: one broken scene must not hide the others),
    with the warm and moved-goal runs when the real stages run."""
    echo(f"bench: {name} ...")
    try:
        rec = bench_scene(name, runner=runner, thesis_solver=thesis_solver, thesis_style=thesis_style)
    except Exception as exc:  # noqa: BLE001
        logger.exception("bench scene %s failed", name)
        rec = {"scene": name, "containers": "-", "model": "-", "error": f"{type(exc).__name__}: {exc}",
               "published": PUBLISHED.get(name, {})}
    if runner is None and rec.get("ours"):
        from sloshplan.pipeline.bench_replan import moved_goal_record
        from sloshplan.pipeline.scene import load_scene

        rec.setdefault("cold_ocp_build", rec["ours"].get("ocp_build"))
        _let_compiles_end(echo)
        rec["replan"] = moved_goal_record(load_scene(SCENES_DIR / f"{name}.yaml"), _real_runner,
                                          rec.get("cold_wall_s", rec.get("pipeline_wall_s")))
        echo(f"  warm {_fmt(rec['replan']['warm_wall_s'], '.2f')} s, moved goal "
             f"{_fmt(rec['replan']['moved_wall_s'], '.2f')} s (x{_fmt(rec['replan']['moved_over_warm'], '.2f')})")
    o, t = rec.get("ours") or {}, rec.get("thesis_style") or {}
    echo(f"  ours t_end {_fmt(o.get('t_end_s'), '.4f')} s, OCP {_fmt(o.get('solve_time_s'))} s, "
         f"pipeline {_fmt(rec.get('pipeline_wall_s'), '.2f')} s, peaks "
         f"{', '.join(f'{v:.2f}' for v in o.get('eta_max_mm', []))} mm | thesis-style t_end "
         f"{_fmt(t.get('t_end_s'), '.4f')} s, solve {_fmt(t.get('solve_time_s'), '.2f')} s "
         f"({t.get('status', '-')}) | ratio {_fmt(rec.get('speed_ratio'), '.1f')}"
         + (f" | ERROR {rec['error']}" if rec.get("error") else ""))
    return rec


def _write_outputs(summary: dict[str, Any], out_dir: Path, sweep_summary: Mapping[str, Any] | None,
                   results_md: Path | None, full: bool) -> None:
    """bench.json and bench.md into `out_dir`; with `full` also docs/RESULTS.md (when run from the
    repository; `results_md` overrides the file), its path put into `summary`."""
    (out_dir / "bench.json").write_text(json.dumps(summary, indent=1, default=str))
    md = results_markdown(summary["scenes"], summary["machine"], summary["claims"], sweep_summary,
                          wall_s=summary["wall_s"], replanner=summary["replanner"],
                          replanner_native=summary.get("replanner_native"))
    (out_dir / "bench.md").write_text(md)
    if full:
        target = results_md or (REPO_ROOT / "docs" / "RESULTS.md"
                                if (REPO_ROOT / "pyproject.toml").exists() else out_dir / "RESULTS.md")
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(md)
        summary["results_md"] = str(target)


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(prog="sloshplan-bench")
    ap.add_argument("--full", action="store_true")
    ap.add_argument("--scenes", nargs="*")
    ap.add_argument("-o", "--out-dir", type=Path, default=Path("bench/out"))
    a = ap.parse_args()
    run_bench(full=a.full, out_dir=a.out_dir, scenes=a.scenes)
