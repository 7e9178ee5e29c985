"""Plan a scene, then re-plan it as its goal moves, with the compiled OCP kept in memory.

    from sloshplan import Planner
    planner = Planner.from_scene("data/scenes/matrix_arc.yaml")
    first = planner.plan()                        # .t_end_s, .solve_time_s, .verification.passed
    planner.wait_until_compiled()                 # a new shape: block until its compiled problem is in
    moved = planner.replan(goal_m=[x, y, z])      # warm-started from the last plan
    moved.export("out/moved")

A re-plan builds the new path (the last control point, or the last point, moved to `goal_m`),
follows it with the IK (taking over the samples before the part of the path that moved: a
B-spline's last control point moves only its last span), and solves the sloshing OCP from the
previous plan's optimum (IPOPT: and its multipliers): the problem has the same shape, so nothing
is compiled and the toppra stage is skipped. A point-to-point scene (motion.optimize_path)
re-plans its point-to-point OCP from the previous one's optimum and multipliers too. The
continuous-time check's RK4 step is compiled once (disk cache) when the
planner is made, since every re-plan runs it. A planner waits for a new shape's compile as long
as the run's time budget allows (a `sloshplan run` waits at most SLOSHPLAN_COMPILE_WAIT_S), since
every re-plan solves that problem; a longer one goes on in the background while the first plan
solves on CasADi's virtual machine (`compiling` says so, `wait_until_compiled()` blocks until the
library is in and plans again on it). What it returns has passed the same continuous-time check of
every container as `sloshplan run`; a failure is reported like `run` does (`result.error`, with
the same exit code).

A re-plan is waited on by a line, so it waits for a compile no longer than a run does
(SLOSHPLAN_COMPILE_WAIT_S, default 5 s): a moved goal that needs another shape (the moved path
needs velocity rows of one more joint) solves on the virtual machine while that shape compiles in
the background (on matrix_arc 6-8 s, then about 1 s a re-plan, instead of a 30 s wait), and the
first re-plan after the library is in loads it (`compiling` says which).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from sloshplan import jit
from sloshplan.errors import SceneError, SolverError, VerificationError
from sloshplan.pipeline.run import PipelineResult, container_constants_of, make_plan, planned_while_compiling, run
from sloshplan.pipeline.scene import load_scene, parse_scene
from sloshplan.stages import verify
from sloshplan.stages.ocp.rounds import TIME_LIMIT_STATUSES
from sloshplan.stages.refine import RefineOptions, prepare_replan

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class PlanResult:
    """One plan (or why there is none) and how long it took."""

    pipeline: PipelineResult
    wall_s: float
    base_dir: Path | None = None
    warm_failure: str | None = None  # a re-plan planned from scratch: why its warm start failed (one line)

    @property
    def ok(self) -> bool:
        return self.pipeline.ok

    @property
    def error(self) -> Any:
        return self.pipeline.error

    @property
    def scene(self) -> Any:
        return self.pipeline.scene

    @property
    def t_end_s(self) -> float | None:
        """Duration (s) of the plan `export` writes: the point-to-point motion when it was kept."""
        return self.pipeline.t_end_s

    @property
    def solve_time_s(self) -> float | None:
        """OCP solve time (s) of the plan, all rounds: the path OCP's, and the point-to-point
        OCP's when it ran (motion.optimize_path)."""
        ref = self.pipeline.refinement
        if ref is None:
            return None
        p2p = (self.pipeline.planner or {}).get("p2p_solve_time_s", 0.0)  # report.json's `planner`
        return float(ref.solve_time_s) + float(p2p)

    @property
    def verification(self) -> Any:
        return self.pipeline.verification

    def export(self, outdir: str | Path) -> Path:
        """Write the plan's files into `outdir` (as `sloshplan run -o outdir`); raises the plan's
        error when there is no verified plan to export."""
        from sloshplan.stages.export import check_outdir, export_plan

        if not self.ok:
            raise self.error
        out = Path(outdir)
        check_outdir(out)
        export_plan(out, make_plan(self.pipeline, extra={"outdir": str(out), "planner": "Planner"}))
        return out


class Planner:
    """A scene's planner: `plan()` once, then `replan(goal_m=...)` as often as the goal moves."""

    def __init__(self, scene: Any, *, base_dir: Path | None = None, baselines: bool = False) -> None:
        self._scene = scene
        self._base_dir = base_dir
        self._baselines = baselines
        self._last: PlanResult | None = None
        self._keep_check_compiled(scene)

    @classmethod
    def from_scene(cls, path: str | Path, *, baselines: bool = False) -> "Planner":
        """A planner for the scene file at `path` (raises SceneError for bad input)."""
        return cls(load_scene(path), base_dir=Path(path).resolve().parent, baselines=baselines)

    @property
    def scene(self) -> Any:
        return self._scene

    @property
    def last(self) -> PlanResult | None:
        return self._last

    def plan(self) -> PlanResult:
        """Plan the current scene from scratch (toppra, then the OCP); then set up the solver the
        re-plans will use (not while the problem compiles in the background: `compiling`)."""
        result = self._run(self._scene, warm=None)
        if result.ok and not planned_while_compiling(result.pipeline):
            self._prepare_replan(result)
        return result

    @property
    def compiling(self) -> bool:
        """Whether the last plan solved on CasADi's virtual machine while its problem's compile
        went on in the background (a new shape's first plan, or a re-plan whose moved goal needs
        another shape, which then solves with IPOPT for a FATROP scene): its re-plans are slower until
        `wait_until_compiled`, or until the library is in place (the next re-plan then loads it)."""
        return self._last is not None and planned_while_compiling(self._last.pipeline)

    def wait_until_compiled(self, timeout_s: float = math.inf) -> bool:
        """Wait at most `timeout_s` (s) for the cache's compiles going on in the background, then plan
        the current scene again on the compiled problem, so that the re-plans start from its
        optimum (`last` is that plan). False when the compile did not end in time or the plan
        again failed; True at once when there is nothing to wait for (`compiling` is False)."""
        if not self.compiling:
            return True
        if not jit.wait_for_compiles(timeout_s):
            return False
        again = self.plan()
        return again.ok and not self.compiling

    def replan(self, goal_m: Sequence[float]) -> PlanResult:
        """Move the goal (the last control point, or the last point) to `goal_m` (m) and plan again
        from the last verified plan (from scratch if there is none). When the sloshing OCP does not
        get there from that plan (a goal moved far: more than REPLAN_MAX_ITERATIONS iterations a
        solve, or a failed round), the moved scene is planned from scratch, as `run` plans it
        (`warm_failure` says why; the wall counts both)."""
        scene = moved_goal(self._scene, goal_m)
        last = self._last.pipeline if self._last is not None and self._last.ok else None
        warm = None if last is None or last.refinement is None else last.refinement.warm
        joints = {"previous_joints": None if last is None else last.robot_path,
                  "robot": None if last is None else last.robot}
        wait_s = jit.compile_wait_s()  # a run's wait, not a plan's: a line waits for the re-plan
        p2p_warm = None if last is None else last.p2p_warm
        result = self._run(scene, warm=warm, wait_s=wait_s, p2p_warm=p2p_warm, **joints)
        if warm is not None and _warm_start_lost(result.pipeline):
            why = result.error.one_line()
            logger.info("the re-plan from the last plan failed (%s); planning the moved scene from scratch", why)
            again = self._run(scene, warm=None, wait_s=wait_s, **joints)
            result = replace(again, wall_s=result.wall_s + again.wall_s, warm_failure=why)
        if result.ok:
            self._scene = scene
        return result

    @staticmethod
    def _prepare_replan(result: PlanResult) -> None:
        pipe, scene = result.pipeline, result.pipeline.scene
        if pipe.refinement is None or pipe.refinement.warm is None:
            return
        with jit.compile_wait(math.inf):
            prepare_replan(pipe.path, pipe.robot_path, scene.tray_layout(), container_constants_of(scene),
                           scene.slosh_limits(), RefineOptions.from_scene(scene), pipe.refinement.warm)

    @staticmethod
    def _keep_check_compiled(scene: Any) -> None:
        """Compile the sloshing check of the scene's containers now (the disk cache: once per
        container and liquid), for the first plan and every re-plan (without a C compiler it stays
        on CasADi's virtual machine, only slower)."""
        with jit.compile_wait(math.inf):
            verify.keep_compiled(scene.slosh.verify_model, container_constants_of(scene), scene.tray_layout().count)

    def _run(self, scene: Any, *, warm: Any, previous_joints: Any = None, robot: Any = None,
             wait_s: float = math.inf, p2p_warm: Any = None) -> PlanResult:
        """Run the pipeline on `scene`, waiting at most `wait_s` (s) for a compile (a plan: inf,
        within the time budget, since every re-plan solves its problem)."""
        t0 = time.perf_counter()
        with jit.compile_wait(wait_s):
            pipe = run(scene, base_dir=self._base_dir, warm=warm, baselines=self._baselines,
                       previous_joints=previous_joints, robot=robot, p2p_warm=p2p_warm)
        result = PlanResult(pipe, time.perf_counter() - t0, self._base_dir)
        if result.ok:
            self._last = result
        return result


def _warm_start_lost(pipe: PipelineResult) -> bool:
    """Whether a re-plan failed in its sloshing OCP for want of a start (a solve that did not
    converge, a check that never passed), not for its input or its time (a plan from scratch
    would then fail as well, or take as long again)."""
    if pipe.ok or pipe.failed_stage != "refine":
        return False
    if isinstance(pipe.error, SolverError):
        return pipe.error.status not in TIME_LIMIT_STATUSES
    return isinstance(pipe.error, VerificationError)


def moved_goal(scene: Any, goal_m: Sequence[float]) -> Any:
    """The scene with its goal (the last control point or point of motion) at `goal_m`, validated
    again as a whole (raises SceneError naming the key)."""
    try:
        goal = np.asarray(goal_m, dtype=float)
    except (TypeError, ValueError):  # not numbers at all: 'abc', [None, 1, 2], ...
        goal = np.full(0, np.nan)
    if goal.shape != (3,) or not np.all(np.isfinite(goal)):
        raise SceneError("goal_m: three finite coordinates (m)", key="goal_m")
    data = scene.model_dump()
    motion = data["motion"]
    key = "control_points_m" if motion.get("control_points_m") is not None else "points_m"
    motion[key] = [list(map(float, p)) for p in motion[key][:-1]] + [goal.tolist()]
    return parse_scene(data, file=None)


__all__ = ["Planner", "PlanResult", "moved_goal"]
