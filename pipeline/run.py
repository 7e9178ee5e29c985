"""The runner: scene -> path -> joints (robot only) -> timing -> refine -> baselines -> export.

`run(scene)` calls each stage, records a `StageRecord` (wall time, status, diagnostics) per stage,
and stops at the first stage that raises a `SloshplanError`, keeping the error in the result.
`plan_and_export(scene_path, outdir)` is what `sloshplan run` calls: it exports a verified plan,
or, when no plan meets the limits (exit 3), writes only `report.json` saying why.
The physics lives in the stages; nothing here computes any.
"""

from __future__ import annotations

import hashlib
import logging
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from sloshplan import budget, jit
from sloshplan.arrays import frozen_mapping
from sloshplan.errors import SloshplanError, UnreachableError, VerificationError
from sloshplan.robot.joint_rows import JointRows

logger = logging.getLogger(__name__)

STAGES = ("path", "joints", "timing", "refine", "baselines", "p2p")
"""Planning stages in order (`export` follows in plan_and_export). `baselines` simulates the
non-optimized laws of the same duration (thesis fig. 5.6, eq. 5.9) unless refine already did.
`p2p` (motion.optimize_path) re-plans point to point from the refined plan and keeps it if it is
verified, shorter and (robot scenes) within the joint limits along the new motion."""

Progress = Callable[[str, str, "StageRecord | None"], None]
"""progress(stage_name, event, record): event 'start' (record None) or 'done'."""


@dataclass(frozen=True)
class StageRecord:
    """What one stage did: wall time (s), status ('ok' | 'failed' | 'skipped'), diagnostics."""

    name: str
    wall_s: float
    status: str
    diagnostics: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "diagnostics", frozen_mapping(self.diagnostics))

    def as_dict(self) -> dict[str, Any]:
        return {"name": self.name, "wall_s": self.wall_s, "status": self.status,
                "diagnostics": dict(self.diagnostics)}


@dataclass(frozen=True)
class PipelineResult:
    """The artifacts each stage produced (None where it did not run) and the stage records."""

    scene: Any
    records: tuple[StageRecord, ...]
    path: Any = None
    robot: Any = None
    robot_path: Any = None
    timing: Any = None  # TimeLaw (toppra): the kinematic lower bound
    refinement: Any = None  # RefinementResult
    error: SloshplanError | None = None
    failed_stage: str | None = None
    start_time_ns: int = 0
    manifest: Any = None  # ExportManifest, once exported
    outdir: Path | None = None
    p2p: Any = None  # PointToPointResult, when the point-to-point plan is kept
    p2p_warm: Any = None  # p2p.P2pWarmStart of the point-to-point plan, kept or not (a re-plan's start)
    planner: Mapping[str, Any] | None = None  # report.json `planner`: what was tried, kept and why

    @property
    def ok(self) -> bool:
        return self.error is None

    @property
    def verification(self) -> Any:
        """The final verification: the refinement's, or the one a VerificationError carried."""
        if self.p2p is not None:
            return self.p2p.verification
        if self.refinement is not None:
            return self.refinement.verification
        return getattr(self.error, "verification", None)

    @property
    def law(self) -> Any:
        return self.refinement.law if self.refinement is not None else None

    @property
    def t_end_s(self) -> float | None:
        """Duration of the plan to export: the point-to-point motion if it was kept, else the law's."""
        if self.p2p is not None:
            return float(self.p2p.motion.t_end_s)
        return float(self.refinement.law.t_end_s) if self.refinement is not None else None

    def record(self, name: str) -> StageRecord | None:
        return next((r for r in self.records if r.name == name), None)


def planned_while_compiling(result: Any) -> bool:
    """Whether a run's OCP solved on CasADi's virtual machine because its compile went on in the
    background (the run's own, or another process' it did not wait for), whether or not that
    compile has ended since."""
    ref = getattr(result, "refinement", None)
    build = (getattr(ref, "build", None) or {}) if ref is not None else {}
    return jit.deferred(build.get("ocp_virtual_machine", False), build.get("ocp_jit_reason"))


def _error_diagnostics(exc: SloshplanError) -> dict[str, Any]:
    details = {k: v for k, v in exc.details.items() if v is not None and k != "verification"}
    return {"error": type(exc).__name__, "message": exc.one_line(), **details}


def _artifact_diagnostics(artifact: Any) -> dict[str, Any]:
    diag = dict(getattr(artifact, "diagnostics", {}) or {})
    for key in ("t_end_s", "length_m", "status", "source", "kind"):
        val = getattr(artifact, key, None)
        if isinstance(val, (int, float, str)) and key not in diag:
            diag[key] = val
    return diag


def _refine_diagnostics(res: Any) -> dict[str, Any]:
    ver = res.verification
    return {"t_end_s": res.law.t_end_s, "solve_time_s": res.solve_time_s, "rounds": res.rounds,
            "law_status": res.law.status, "verification_passed": bool(ver.passed),
            "eta_max_m": ver.eta_max_m, "eta_residual_max_m": ver.eta_residual_max_m,
            **{k: v for k, v in (getattr(res, "build", None) or {}).items() if v is not None},
            **{k: v for k, v in (res.law.diagnostics or {}).items() if isinstance(v, (int, float, str, bool))}}


def _baseline_diagnostics(comparison: Mapping[str, Any]) -> dict[str, Any]:
    return {f"{name}_gamma_min_percent": b.get("gamma_min_percent")
            for name, b in (comparison.get("baselines") or {}).items()}


def _with_motion_summary(record: StageRecord, robot_path: Any, law: Any) -> StageRecord:
    """The joints record with what the timed plan asks of the joints (stages.joints.motion_summary)."""
    if record.name != "joints":
        return record
    from sloshplan.stages.joints import motion_summary

    return replace(record, diagnostics={**record.diagnostics, "motion": motion_summary(robot_path, law)})


SCALE_HINT_OMEGA_H = 1.0
"""A failed OCP whose interval (kinematic bound / n_intervals) exceeds this many 1/omega of the
sloshing is named as a scale problem: the grid cannot resolve the sloshing of so long a path."""


def _with_scale_hint(exc: SloshplanError, scene: Any, path: Any, timing: Any) -> SloshplanError:
    """`exc`, its message saying what is out of range when the OCP grid cannot resolve the sloshing
    (a path far from the thesis' scale, or too few intervals)."""
    try:
        omega = float(container_constants_of(scene).omega_rad_s)
        n = int(scene.optimizer.n_intervals)
        h = float(timing.t_end_s) / n
    except (AttributeError, TypeError, ValueError):
        return exc
    if omega * h <= SCALE_HINT_OMEGA_H:
        return exc
    hint = (f"; the OCP grid is too coarse for the sloshing (a {float(path.length_m):.4g} m path, kinematic bound "
            f"{float(timing.t_end_s):.4g} s over {n} intervals: {h:.3g} s each, {omega * h:.2g} x 1/omega, at most "
            f"{SCALE_HINT_OMEGA_H:g}): raise optimizer.n_intervals to "
            f"{math.ceil(omega * float(timing.t_end_s) / SCALE_HINT_OMEGA_H)} or more, or shorten the path")
    exc.message += hint
    exc.args = (exc.message,)
    exc.details["scale"] = {"path_length_m": float(path.length_m), "interval_s": h, "omega_h": omega * h}
    return exc


def container_constants_of(scene: Any) -> Any:
    from sloshplan.stages.slosh import container_constants

    spec = scene.container_spec()
    return container_constants(spec.radius_m, spec.fill_height_m, density_kg_m3=spec.density_kg_m3,
                               viscosity_pa_s=spec.viscosity_pa_s)


def run(scene: Any, *, until: str | None = None, progress: Progress | None = None,
        base_dir: Path | None = None, warm: Any = None, baselines: bool = True,
        previous_joints: Any = None, robot: Any = None, p2p_warm: Any = None) -> PipelineResult:
    """Run the planning stages on a loaded scene, up to and including `until` (default: all).

    `base_dir` (the scene file's folder) resolves a relative URDF path. `warm` (a previous plan's
    `refine.WarmStart`, same problem shape) starts the OCP from that plan: the toppra stage is
    skipped. `baselines` False skips the same-duration baseline laws. `previous_joints` (the joint
    path of a previous plan of this scene's robot, before its goal moved) lets the joints stage take
    over the samples the new path shares with it (`joints.reusable_samples`); `robot`, the robot
    the scene's `robot:` section loads, already loaded (a re-plan: only the goal moved). `p2p_warm`
    (a previous plan's `p2p.P2pWarmStart`, `PipelineResult.p2p_warm`) starts the point-to-point
    OCP (motion.optimize_path) from that plan's optimum. Never raises a
    SloshplanError from a stage: it is recorded with its stage and returned in `result.error`.
    Programming errors (anything else) propagate.
    """
    if until is not None and until not in STAGES:
        raise ValueError(f"until must be one of {STAGES}, got {until!r}")
    state = _RunState(scene, base_dir, warm, baselines, previous_joints, progress, robot, p2p_warm)
    with budget.activate(scene_budget(scene)):
        return _run_stages(state, until)


def scene_budget(scene: Any) -> budget.Budget:
    """The scene's run budget (`budget:` section; defaults for scene-like objects without one)."""
    section = getattr(scene, "budget", None)
    if section is not None and hasattr(section, "as_budget"):
        return section.as_budget()
    return budget.Budget()


def _run_stages(state: "_RunState", until: str | None) -> PipelineResult:
    """The stage sequence of `run` (inside the run's budget), up to and including `until`."""
    steps = (("path", state.path), ("joints", state.joints), ("timing", state.timing),
             ("refine", state.refine), ("baselines", state.baselines))
    try:
        for name, step in steps:
            step()
            if until == name:
                return state.finish()
        p2p_stage(state.scene, state.art, state.records, state.progress, warm=state.p2p_warm)
        return state.finish()
    except SloshplanError as exc:
        return state.finish(error=exc, failed_stage=state.records[-1].name if state.records else None)


@dataclass
class _RunState:
    """One run: its scene and options, what its stages made (`art`) and their records. Each
    stage method runs its stage through `stage` (timed, recorded, reported to `progress`)."""

    scene: Any
    base_dir: Path | None
    warm: Any
    want_baselines: bool
    previous_joints: Any
    progress: Progress | None
    robot: Any = None
    p2p_warm: Any = None
    records: list[StageRecord] = field(default_factory=list)
    art: dict[str, Any] = field(default_factory=lambda: {"start_time_ns": time.time_ns()})

    def stage(self, name: str, fn: Callable[[], Any], describe: Callable[[Any], Mapping[str, Any]]) -> Any:
        if self.progress:
            self.progress(name, "start", None)
        t0 = time.perf_counter()
        try:
            budget.check_time(f"stage {name}")
            out = fn()
        except Exception as exc:
            # a stage's error, or the backstop timer's fired inside a C extension (wrapped)
            err = exc if isinstance(exc, SloshplanError) else budget.overrun_in(exc)
            if err is None:
                raise
            self._record(StageRecord(name, time.perf_counter() - t0, "failed", _error_diagnostics(err)))
            if err is exc:
                raise
            raise err from exc
        rec = self._record(StageRecord(name, time.perf_counter() - t0, "ok", describe(out)))
        logger.info("stage %s: ok in %.3f s", name, rec.wall_s)
        return out

    def _record(self, rec: StageRecord) -> StageRecord:
        self.records.append(rec)
        if self.progress:
            self.progress(rec.name, "done", rec)
        return rec

    def finish(self, **extra: Any) -> PipelineResult:
        return PipelineResult(scene=self.scene, records=tuple(self.records), **{**self.art, **extra})

    def path(self) -> None:
        from sloshplan.stages.path import build_path

        self.art["path"] = self.stage("path", lambda: build_path(self.scene.motion_spec()), _artifact_diagnostics)

    def joints(self) -> None:
        if self.scene.robot is None:
            self.records.append(StageRecord("joints", 0.0, "skipped", {"reason": "free tray (no robot)"}))
            return
        self.art["robot_path"] = self.stage("joints", self._follow, _artifact_diagnostics)

    def _follow(self) -> Any:
        from sloshplan.robot import load_robot
        from sloshplan.stages.joints import follow_path

        r, scene = self.scene.robot, self.scene
        robot = self.robot
        if robot is None:
            kwargs = r.load_kwargs(base_dir=self.base_dir)
            robot = load_robot(kwargs.pop("model"), **kwargs)
        self.art["robot"] = robot
        if getattr(scene.motion, "kind", "path") != "path":
            check_points_reachable(robot, scene)
        return follow_path(self.art["path"], robot, q_seed_rad=r.q_seed_rad, n_samples=scene.motion.path_samples,
                           previous=self.previous_joints)

    def timing(self) -> None:
        if self.warm is not None:
            self.records.append(StageRecord("timing", 0.0, "skipped", {"reason": "warm-started from the previous plan"}))
            return
        from sloshplan.stages.timing import time_optimal

        art = self.art
        art["timing"] = self.stage("timing", lambda: time_optimal(art["path"], art.get("robot_path"),
                                                                  self.scene.timing_limits()), _artifact_diagnostics)

    def refine(self) -> None:
        self.art["refinement"] = self.stage("refine", self._refine, _refine_diagnostics)
        if self.art.get("robot_path") is not None:
            law = self.art["refinement"].law
            self.records[:] = [_with_motion_summary(r, self.art["robot_path"], law) for r in self.records]

    def _refine(self) -> Any:
        from sloshplan.stages.refine import RefineOptions, refine

        scene, art = self.scene, self.art
        try:
            res = refine(art["path"], art.get("robot_path"), scene.tray_layout(), container_constants_of(scene),
                         scene.slosh_limits(), RefineOptions.from_scene(scene), guess=art.get("timing"),
                         **({"warm": self.warm} if self.warm is not None else {}))
        except SloshplanError as exc:
            if art.get("timing") is None:
                raise
            raise _with_scale_hint(exc, scene, art["path"], art["timing"]) from None
        if not res.verification.passed:
            art["refinement"] = res
            raise VerificationError("the refined plan failed the sloshing check; not exported",
                                    verification=res.verification)
        return res

    def baselines(self) -> None:
        if self.art["refinement"].baselines or not self.want_baselines:
            why = "computed by refine" if self.want_baselines else "not asked for"
            self.records.append(StageRecord("baselines", 0.0, "skipped", {"reason": why}))
            return
        try:
            comparison = self.stage("baselines", self._baselines, _baseline_diagnostics)
        except SloshplanError as exc:  # informative only: the plan stands without it
            logger.warning("baselines failed: %s", exc.one_line())
        else:
            self.art["refinement"] = replace(self.art["refinement"], baselines=comparison)

    def _baselines(self) -> Any:
        from sloshplan.stages.baseline import baseline_comparison, baseline_laws

        scene, ref = self.scene, self.art["refinement"]
        laws = baseline_laws(self.art["path"], self.art.get("robot_path"), ref.law.t_end_s)
        return baseline_comparison(self.art["path"], scene.tray_layout(), container_constants_of(scene),
                                   scene.slosh_limits(), ref.verification, laws,
                                   model=scene.slosh.verify_model, rest_s=scene.slosh.rest_s)


def check_points_reachable(robot: Any, scene: Any) -> None:
    """Each point of kind waypoints / volumes has an upright pose of the robot (a volume: its centre
    or the middle of one of its faces), at the yaw the spline would give there; UnreachableError
    naming `motion.points_m[i]` otherwise."""
    m = scene.motion
    pts = np.asarray(m.points_m, dtype=float)
    chord = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    yaw = m.theta_rad[0] + (m.theta_rad[1] - m.theta_rad[0]) * chord / max(chord[-1], 1e-300)
    sizes = dict(enumerate((s for _, s in m.volume_boxes_or_balls()), start=1)) if m.kind == "volumes" else {}
    seeds = [np.asarray(v, dtype=float) for v in (scene.robot.q_seed_rad, robot.q_mid_rad) if v is not None]
    for i, p in enumerate(pts):
        size = sizes.get(i)
        candidates = [p]
        if size is not None:
            half = np.full(3, size) if isinstance(size, float) else np.asarray(size, dtype=float)
            candidates += [p + sign * half[a] * np.eye(3)[a] for a in range(3) for sign in (-1.0, 1.0)]
        def upright(c: Any, q0: Any) -> bool:
            res = robot.ik_solve(c, float(yaw[i]), q0)
            return bool(res.converged) and robot.limit_violation(res.q_rad) is None

        if not any(upright(c, q0) for c in candidates for q0 in seeds):
            what = "its volume" if size is not None else "the point"
            raise UnreachableError(f"motion.points_m[{i}]: no upright pose of the robot reaches {what} "
                                   f"({np.round(p, 4).tolist()} m)", s=float(chord[i] / max(chord[-1], 1e-300)))


def p2p_stage(scene: Any, art: dict[str, Any], records: list[StageRecord], progress: Progress | None, *,
              warm: Any = None) -> None:
    """Point-to-point from the refined plan (motion.optimize_path), or from `warm` (a previous
    plan's P2pWarmStart); keeps it in art['p2p'] if it is verified, shorter and (robot scenes)
    passes the joint re-check along it, and its warm start in art['p2p_warm'] either way. Never
    stops the run: art['planner'] says what was tried, kept and why."""
    if not getattr(scene.motion, "optimize_path", False):
        records.append(StageRecord("p2p", 0.0, "skipped", {"reason": "motion.optimize_path is false"}))
        return
    if scene.container.friction is not None:  # the point-to-point OCP has no friction rows (yet)
        why = "container.friction: the point-to-point OCP has no friction rows; the spline plan is kept"
        art["planner"] = {"tried": ["spline"], "kept": "spline", "why": why}
        records.append(StageRecord("p2p", 0.0, "skipped", {"reason": why}))
        return
    if progress:
        progress("p2p", "start", None)
    t0 = time.perf_counter()
    spline_t = art["refinement"].law.t_end_s
    planner: dict[str, Any] = {"tried": ["spline", "point-to-point"], "spline_t_end_s": spline_t}
    status = "ok"
    try:
        res = _plan_p2p(scene, art, warm)
        art["p2p_warm"] = res.warm
        planner.update(p2p_t_end_s=res.motion.t_end_s, p2p_solve_time_s=res.solve_time_s, p2p_rounds=res.rounds,
                       p2p_history=list(res.history), leg_durations_s=res.motion.diagnostics.get("leg_durations_s"),
                       passage_times="free (each leg's duration optimized)",
                       **{k: v for k, v in res.build.items() if isinstance(v, (int, float, str, bool))})
        if res.motion.t_end_s >= spline_t:
            planner.update(kept="spline", why=f"the point-to-point plan ({res.motion.t_end_s:.4f} s) is not "
                                              f"shorter than the spline plan ({spline_t:.4f} s)")
        else:
            if art.get("robot") is not None:
                planner["joints"] = p2p_joint_check(art["robot"], art["robot_path"], res.motion,
                                                    export_options(scene).rate_hz)
            art["p2p"] = res
            planner.update(kept="point-to-point", why=f"verified on every container and "
                                                      f"{100 * (1 - res.motion.t_end_s / spline_t):.1f} % shorter")
    except SloshplanError as exc:
        status = "failed"
        planner.update(kept="spline", why=f"point-to-point failed: {exc.one_line()}")
        art.pop("p2p", None)
    art["planner"] = planner
    rec = StageRecord("p2p", time.perf_counter() - t0, status,
                      {k: v for k, v in planner.items() if isinstance(v, (int, float, str, bool))})
    records.append(rec)
    if progress:
        progress("p2p", "done", rec)
    logger.info("stage p2p: kept %s (%s)", planner["kept"], planner["why"])


def _plan_p2p(scene: Any, art: Mapping[str, Any], warm: Any = None) -> Any:
    from sloshplan.stages.artifacts import PathMotion
    from sloshplan.stages.p2p import PointToPointOptions, plan_point_to_point

    m = scene.motion
    pts = np.asarray(m.points_m, dtype=float)
    radii = half = None
    if m.kind == "volumes":
        sizes = [size for _, size in m.volume_boxes_or_balls()]
        if m.volume_half_extents_m is not None:
            half = np.asarray(sizes, dtype=float)
        else:
            radii = [float(r) for r in sizes]
    opts = PointToPointOptions.from_scene(scene, pts.shape[0] - 1)
    history = art["refinement"].history
    if opts.switch_to_verify_model and history and history[-1].get("model") in (opts.verify_model,):
        # refine already re-planned with the checker's model on this scene: start there (one round less)
        opts = replace(opts, model=str(history[-1]["model"]))
    start = PathMotion(art["path"], art["refinement"].law)
    rows = None
    if art.get("robot") is not None:
        rows = joint_row_model(art["robot"], np.asarray(art["robot_path"].q_at(0.0)))
    return plan_point_to_point(pts, (float(m.theta_rad[0]), float(m.theta_rad[1])), scene.tray_layout(),
                               container_constants_of(scene), scene.slosh_limits(), opts, start=start,
                               volume_radii_m=radii, volume_half_extents_m=half, joint_rows=rows, warm=warm)


JOINT_CHECK_HZ = 100.0
"""Rate of the joint-rate check between point-to-point rounds (the export re-checks at its rate)."""


def joint_row_model(robot: Any, q0: Any) -> JointRows:
    """The point-to-point OCP's joint rows of a robot (`stages.p2p` JointRowModel): position,
    velocity and acceleration rows per node, linearized along the motion with IK seeded at `q0`
    (the start pose's joints), checked at JOINT_CHECK_HZ (robot.joint_rows)."""
    return JointRows(robot, q0, check_rate_hz=JOINT_CHECK_HZ)


def p2p_joint_check(robot: Any, robot_path: Any, motion: Any, rate_hz: float) -> dict[str, Any]:
    """IK along the point-to-point motion on the export grid, the joint re-check of the export and
    the smallest Jacobian singular value; raises (VerificationError / UnreachableError) if one fails."""
    from sloshplan.stages.export import check_joint_limits, motion_joint_samples, time_grid
    from sloshplan.stages.joints import SIGMA_MIN_LIMIT

    t = time_grid(motion.t_end_s, rate_hz)
    js = motion_joint_samples(robot, motion, t, np.asarray(robot_path.q_at(0.0)))
    peaks = check_joint_limits(js, robot_path, rate_hz)
    sigma = np.array([robot.sigma_min(q) for q in js.q_rad[::5]])
    k = int(np.argmin(sigma))
    if sigma[k] < SIGMA_MIN_LIMIT:
        raise UnreachableError(f"near-singular pose along the point-to-point motion at t = {t[::5][k]:.4f} s "
                               f"(sigma_min {sigma[k]:.3g} < {SIGMA_MIN_LIMIT:g})", sigma_min=float(sigma[k]))
    return {"sigma_min": float(sigma[k]), "qd_ratio_max": peaks["qd_ratio_max"],
            "qdd_ratio_max": peaks["qdd_ratio_max"]}


def export_options(scene: Any) -> Any:
    from sloshplan.stages.export import ExportOptions

    return ExportOptions.from_scene_export(getattr(scene, "export", None))


def make_plan(result: PipelineResult, *, extra: Mapping[str, Any] | None = None) -> Any:
    """The export stage's input from a successful run."""
    from sloshplan.stages.export import Plan

    if not result.ok or result.refinement is None:
        raise ValueError("make_plan needs a run that reached the refine stage without error")
    scene, ref, p2p = result.scene, result.refinement, result.p2p
    planner = {"planner": dict(result.planner)} if result.planner is not None else {}
    timing = ({"t_end_s": result.timing.t_end_s, "source": result.timing.source} if result.timing is not None
              else {"skipped": "warm-started from the previous plan"})
    if p2p is not None:
        return Plan(scene_name=scene.name, path=result.path, law=ref.law, verification=p2p.verification,
                    tray=scene.tray_layout(), options=export_options(scene), container=scene.container_spec(),
                    robot=result.robot, robot_path=result.robot_path,
                    stages=tuple(r.as_dict() for r in result.records), solve_time_s=ref.solve_time_s + p2p.solve_time_s,
                    rounds=ref.rounds + p2p.rounds, history=tuple(ref.history) + tuple(p2p.history),
                    start_time_ns=result.start_time_ns, tray_motion=p2p.motion,
                    volumes=tuple((tuple(c), s) for c, s in scene.motion.volume_boxes_or_balls()),
                    extra={"timing": timing, **planner, **(extra or {})})
    return Plan(scene_name=scene.name, path=result.path, law=ref.law, verification=ref.verification,
                tray=scene.tray_layout(), options=export_options(scene), container=scene.container_spec(),
                robot=result.robot, robot_path=result.robot_path,
                stages=tuple(r.as_dict() for r in result.records), solve_time_s=ref.solve_time_s,
                rounds=ref.rounds, history=tuple(ref.history), baselines=dict(ref.baselines or {}),
                start_time_ns=result.start_time_ns,
                extra={"timing": timing, **planner, **(extra or {})},
                friction=getattr(ref, "friction", None))


def plan_and_export(scene_path: str | Path, outdir: str | Path | None = None, *,
                    progress: Progress | None = None, started_at: float | None = None) -> PipelineResult:
    """Load, plan, verify and export a scene; the CLI's `run`.

    Raises SceneError (exit 2: nothing written) for bad input. For exit-3 cases (no plan meets
    the limits) returns a result with `.error` set, having written only OUTDIR/report.json.
    The default OUTDIR is out/<scene name>/. The scene's time budget (budget.max_run_s) counts
    from `started_at` (time.monotonic(); the CLI passes its process start), else from now.
    """
    from sloshplan.pipeline.scene import load_scene

    scene = load_scene(scene_path)
    return plan_scene_and_export(scene, outdir, scene_file=str(scene_path),
                                 scene_sha256=file_sha256(scene_path),
                                 base_dir=Path(scene_path).resolve().parent, progress=progress,
                                 started_at=started_at)


def plan_scene_and_export(scene: Any, outdir: str | Path | None, *, scene_file: str,
                          scene_sha256: str | None, base_dir: Path | None,
                          progress: Progress | None = None, report_outdir: str | None = None,
                          started_at: float | None = None) -> PipelineResult:
    """`plan_and_export` on a loaded scene (the batch workers' entry).

    report.json records `scene_file`, `scene_sha256` (of the file's bytes: `sloshplan batch`
    skips a scene whose folder holds a plan of the same content) and `outdir` (`report_outdir`
    when the folder is written elsewhere first and moved there later).
    """
    from sloshplan.pipeline.report import failure_report, write_report_only
    from sloshplan.stages.export import check_outdir

    out = Path(outdir) if outdir is not None else default_outdir(scene)
    check_outdir(out)
    meta = {"scene_file": scene_file, "scene_sha256": scene_sha256,
            "outdir": report_outdir if report_outdir is not None else str(out)}
    with budget.activate(replace(scene_budget(scene), started_at=started_at)):
        try:
            return _plan_and_export(scene, base_dir, out, meta, progress)
        except Exception as exc:  # noqa: BLE001 - only the budget's overrun is handled here
            # The backstop timer fired outside a stage (a Python loop that overran its estimate,
            # or while writing; inside a C extension it comes back wrapped, see budget.overrun_in):
            # the run still ends with exit 3 and report.json (the timer is one-shot, so this
            # write is not interrupted).
            overrun = budget.overrun_in(exc)
            if overrun is None:
                raise
            result = PipelineResult(scene=scene, records=(), error=overrun, failed_stage=None)
    write_report_only(out, failure_report(result, extra=meta))
    return replace(result, outdir=out)


def _plan_and_export(scene: Any, base_dir: Path | None, out: Path, meta: Mapping[str, Any],
                     progress: Progress | None) -> PipelineResult:
    from sloshplan.pipeline.report import failure_report, write_report_only
    from sloshplan.stages.export import export_plan

    result = run(scene, progress=progress, base_dir=base_dir)
    if result.error is not None and result.error.exit_code == 2:
        raise result.error  # bad input found by a stage (e.g. degenerate control points)
    if result.ok:
        if progress:
            progress("export", "start", None)
        t0 = time.perf_counter()
        try:
            manifest = export_plan(out, make_plan(result, extra=meta))
        except SloshplanError as exc:
            rec = StageRecord("export", time.perf_counter() - t0, "failed", _error_diagnostics(exc))
            result = replace(result, records=result.records + (rec,), error=exc, failed_stage="export")
            if progress:
                progress("export", "done", rec)
            if exc.exit_code == 2:
                raise
        else:
            rec = StageRecord("export", time.perf_counter() - t0, "ok",
                              {"files": len(manifest.files), "rows": dict(manifest.rows)})
            if progress:
                progress("export", "done", rec)
            return replace(result, records=result.records + (rec,), manifest=manifest, outdir=out)
    write_report_only(out, failure_report(result, extra=meta))
    return replace(result, outdir=out)


def file_sha256(path: str | Path) -> str | None:
    """SHA-256 (hex) of a file's bytes; None if it cannot be read (then no batch skips it)."""
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError:
        return None


def default_outdir(scene: Any) -> Path:
    from sloshplan.stages.export import safe_name

    return Path("out") / safe_name(str(scene.name))
