"""The sloshing-constrained time-optimal s(t) problem (thesis ch. 3, sec. 5.2.1; MODEL.md sec. 5).

Building is separate from solving: `build_refinement` turns the path, the robot's joint path, the
tray and the limits into a `RefinementProblem` (a CasADi NLP, built once); `solve_refinement`
solves it from a guess and returns a `TimeLaw`. `refine` sequences the two with the
continuous-time NL check (the authority) and tightens the OCP's limit until the check passes.

The formulation, its rows and its compiled NLP are `stages.ocp.path_problem`.
"""

from __future__ import annotations

import logging
import math
import multiprocessing
import os
import shutil
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Mapping

import casadi as ca
import numpy as np
from scipy.interpolate import make_interp_spline

from sloshplan import budget
from sloshplan.arrays import frozen
from sloshplan.errors import InfeasibleError, SolverError, VerificationError
from sloshplan.jit import (CompileTimeout, compile_wait_s, deferred, keyed_compile_running, keyed_library_path,
                           not_compiled_reason, ocp_jit_wanted, recording_active)
from sloshplan.stages import slosh
from sloshplan.stages.artifacts import (GeometricPath, PathMotion, RobotPath, SloshLimits, TimeLaw,
                                        TrayLayout, Verification)
from sloshplan.stages.friction_check import FrictionCheck, FrictionSpec, check_friction, tightened_margin
from sloshplan.stages.laws import INITIAL_LAWS, initial_law
from sloshplan.stages.ocp.layout import Layout
from sloshplan.stages.ocp.path_problem import (RATIO_SAMPLES_PER_INTERVAL, PathOcpShape, ShapeNlp, WarmStartFunctions,
                                               library_key, library_nlp, vm_nlp)
from sloshplan.stages.ocp.pieces import Series
from sloshplan.stages.ocp.rounds import run_rounds
from sloshplan.stages.ocp.solvers import (BARRIER_STALL, LOST_STATUSES, REGULARIZATION_LIMIT, REGULARIZED_STATUS,
                                          RESUME_PUSH, SOLVERS, STALLED_STATUS, IterationGuard, Multipliers,
                                          NlpsolAdapter, Optimum, SolveOutcome, ipopt_options, library_nlpsol)
from sloshplan.stages.ocp.transcription import TRANSCRIPTIONS
from sloshplan.stages.slosh_ocp import (OCP_LIMIT_MARGIN, OCP_MODELS, SloshScaling, constants_block,
                                        scaling_block)
from sloshplan.stages.verify import verify

logger = logging.getLogger(__name__)

JERK_COSTS = ("integral", "mean")
FATROP_MU_INIT = 1.0e-4
"""FATROP's initial barrier parameter: the start is a feasible, stretched law (as for IPOPT).
Iterations, FATROP's default -> 1e-4: semicircle (RK4) 22 + 21 -> 14 + 13."""
WARM_ITERATION_CAP = 80
"""IPOPT's warm barrier (below) saves iterations from a good start but can crawl from a poor one
(Trajectory 2 through 50 mm volumes, 4 containers: 341 iterations; the default barrier from the
same start: 62). A warm solve not done after this many iterations is restarted with the default
barrier; the reference scenes need at most 47."""
FATROP_REPLAN_MU_INIT = 1.0e-9
"""A plan started from a previous optimum (a re-plan) begins with this barrier parameter (FATROP;
IPOPT's adaptive barrier strategy reads no initial value), at the scene's own tolerance (1e-8), so
that it ends where a plan from scratch of the same scene ends. matrix_arc with its goal moved
1-5 cm, FATROP: 21-28 iterations cold; warm at mu 1e-7 11-20, at mu 1e-9 10-19, t_end within
1.3e-8 relative of the cold solve (stopped at tolerance 1e-6, as before: 9-17 iterations but t_end
1.1e-5 to 2.1e-5 relative longer; a smaller bound push, or the sloshing states re-simulated along
the moved path as the start: 18-21 iterations). The plan is checked in continuous time as any other."""
REPLAN_MAX_ITERATIONS = 60
"""A re-plan's solves (started from the previous plan's optimum) stop after this many iterations:
past it the start is lost and `Planner.replan` plans the moved scene from scratch instead, which
costs about as much as a first plan. matrix_arc's goal moved 1-5 cm: 9-27 iterations; 10, 20 and
30 cm: 27, 47 and 49; 42 cm: 110; 60 cm: 182; back near the path's start: 466 (4.3 s) where a
plan from scratch took 59 + 21 (0.8 s). Such a re-plan also hands no round to IPOPT: the plan from
scratch has that fallback."""
RK4_OMEGA_STEP_MAX = 2.5
"""Largest omega h of one RK4 step of the OCP's sloshing states over its start's duration (omega:
the containers' natural frequency; RK4 is stable to 2.83 on the imaginary axis). The start is the
friction- and sloshing-feasible stretch, which the optimum undercuts (by 1.5x on matrix_arc at
low friction). A longer start gets RK4 substeps (`stable_substeps`): matrix_arc at friction mu
0.002 lasts 24 s, omega h 3.6 at 150 intervals, and FATROP never converged (abandoned at
max_solve_s, from any start); with 3 substeps it plans 24.04 s in 0.8 s."""
FRICTION_START_SOLVERS = ("fatrop",)
"""Solvers whose start is stretched until it meets the friction rows too. FATROP has no
feasibility restoration: matrix_arc at mu 0.002 (3 RK4 substeps) solved in 22 s from the start
that breaks them (2.6 s long, for a 24 s plan), in 0.8 s from the one that meets them (36 s).
IPOPT does better from the short start: experiment_1a at mu 0.01 took 137 iterations from it to
11.66 s, and had not converged after 426 (30 s) from the 16 s start that meets the rows."""
GUESS_MARGIN = 0.9
"""The time-scaled warm start is stretched until its peak is this fraction of the OCP limit."""
GUESS_RUNAWAY = 1.0e6
"""A prescribed law whose model rollout leaves this many times the sloshing limit does not fit,
and its residual bound is not computed: the model has run away (the bound's energy overflowed
float64 on a 10-interval NL rollout of a too-short law)."""
SMOOTH_WARM_STARTS = ("poly7", "modified_trapezoid")
"""Smooth laws tried besides the given one when warm-starting (see `warm_start`)."""
MULTI_START_DURATION_S = 5.0
"""The thesis' initial laws all last 5 s (sec. 3.3.1); each is stretched further if needed."""


@dataclass(frozen=True)
class RefineOptions:
    """Options of the sloshing OCP; defaults follow the thesis (N = 150, NL, k = 1e-3 s^6)."""

    model: str = "NL"
    n_intervals: int = 150
    jerk_weight_s6: float = 1.0e-3
    jerk_cost: str = "integral"  # k * integral(u^2) dt (thesis 3.13a) | "mean": k * mean(u^2) (MATRIX)
    jerk_max: float | None = 1000.0
    solver: str = "ipopt"
    multi_start: bool = False
    max_rounds: int = 6
    rk4_substeps: int = 1
    verify_model: str = "NL"
    rest_s: float = 3.0
    constrained: tuple[int, ...] | None = None  # default: the tray layout's hull (IC and EC)
    tray_velocity_m_s: float | None = None
    tray_acceleration_m_s2: float | None = None
    yaw_rate_rad_s: float | None = None
    yaw_acceleration_rad_s2: float | None = None
    friction: FrictionSpec | None = None
    max_iterations: int = 1000
    tolerance: float = 1.0e-8
    expand: bool = False  # expand the NLP to SX (slower to build, a little faster to solve)
    transcription: str = "hermite-simpson"  # or rk4 (multiple shooting)
    structured_derivatives: bool = True  # assemble Jacobian/Hessian from per-interval blocks
    midpoint_constraints: bool = False  # sloshing bound also at the Hermite-Simpson midpoints
    switch_to_verify_model: bool = True  # a failed NL check re-plans with the checker's model
    jit: str = "auto"  # compile the derivatives to C (cached on disk): auto | on | off
    warm_barrier: bool = True  # start the interior point near the boundary (the start is a feasible law)
    mu_init: float | None = None  # FATROP's initial barrier parameter (None: FATROP_MU_INIT; IPOPT reads none)
    max_solve_s: float | None = None  # wall-time limit of one solve (s); the run's budget may cut it shorter
    bound_joints: tuple[int, ...] = ()  # joints whose velocity rows stay even when implied (`joints_to_bound`)

    def __post_init__(self) -> None:
        if self.model not in OCP_MODELS:
            raise ValueError(f"optimizer.model: {self.model!r} is not one of {', '.join(OCP_MODELS)}")
        if self.solver not in SOLVERS:
            raise ValueError(f"optimizer.solver: {self.solver!r} is not one of {', '.join(SOLVERS)}")
        if self.transcription not in TRANSCRIPTIONS:
            raise ValueError(f"optimizer.transcription: {self.transcription!r} is not one of "
                             f"{', '.join(TRANSCRIPTIONS)}")
        if self.jit not in ("auto", "on", "off"):
            raise ValueError(f"optimizer.jit: {self.jit!r} is not one of auto, on, off")
        if self.n_intervals < 10:
            raise ValueError("optimizer.n_intervals: at least 10")
        if self.jerk_cost not in JERK_COSTS:
            raise ValueError(f"optimizer.jerk_cost: {self.jerk_cost!r} is not one of {', '.join(JERK_COSTS)}")
        if self.jerk_weight_s6 < 0:
            raise ValueError("optimizer.jerk_weight_s6: must be >= 0")
        if self.jerk_max is not None and self.jerk_max <= 0:
            raise ValueError("optimizer.jerk_max: must be > 0")

    @classmethod
    def from_scene(cls, scene: Any) -> "RefineOptions":
        """Options from a validated scene (pipeline.scene.Scene)."""
        opt = scene.optimizer
        lim = getattr(scene, "limits", None)
        fr = getattr(scene.container, "friction", None)
        friction = None if fr is None else FrictionSpec(
            mu=fr.mu, com_height_m=fr.com_height_m, mass_kg=getattr(fr, "mass_kg", None),
            twist_inertia_ratio=getattr(fr, "twist_inertia_ratio", 0.5))
        return cls(
            model=opt.model, n_intervals=opt.n_intervals, jerk_weight_s6=opt.jerk_weight_s6,
            jerk_cost=getattr(opt, "jerk_cost", "integral"),
            jerk_max=opt.jerk_max, solver=opt.solver, multi_start=opt.multi_start,
            max_rounds=opt.max_rounds, verify_model=scene.slosh.verify_model, rest_s=scene.slosh.rest_s,
            jit=getattr(opt, "jit", "auto"), transcription=getattr(opt, "transcription", "hermite-simpson"),
            switch_to_verify_model=getattr(opt, "switch_to_verify_model", True),
            midpoint_constraints=getattr(opt, "midpoint_constraints", False),
            tray_velocity_m_s=getattr(lim, "tray_velocity_m_s", None),
            tray_acceleration_m_s2=getattr(lim, "tray_acceleration_m_s2", None),
            yaw_rate_rad_s=getattr(lim, "yaw_rate_rad_s", None),
            yaw_acceleration_rad_s2=getattr(lim, "yaw_acceleration_rad_s2", None),
            friction=friction, max_solve_s=getattr(opt, "max_solve_s", None),
        )


def resolve_solver(options: RefineOptions) -> str:
    """The solver that will run: FATROP if asked for and the OCP may be compiled (options.jit,
    SLOSHPLAN_OCP_JIT) with a C compiler on PATH, else IPOPT."""
    if options.solver == "fatrop" and not (_jit_enabled(options) and shutil.which("gcc") is not None):
        logger.warning("optimizer.solver fatrop needs the OCP compiled (jit on and gcc); solving with IPOPT")
        return "ipopt"
    return options.solver


def _jit_enabled(options: RefineOptions) -> bool:
    """Compile? options.jit on/off, or auto: on unless SLOSHPLAN_OCP_JIT=0 (tests use the VM)."""
    return ocp_jit_wanted(options.jit)


@dataclass(frozen=True)
class SceneData:
    """The numbers of one scene for a shape: its series (path, joint path) and parameter values."""

    shape: PathOcpShape
    params: np.ndarray
    scaling: SloshScaling
    u_ref: float
    joints: tuple[int, ...] = ()  # the joints with velocity rows (`joints_to_bound`)


IMPLIED_JOINT_RATIO = 0.9
"""A joint's velocity rows are left out of the OCP when the tray's speed and yaw-rate rows already
hold its speed under this fraction of its limit along the whole path (`joints_to_bound`)."""
IMPLIED_CHECK_SAMPLES = 4001
"""Points of s in [0, 1] on which `joints_to_bound` evaluates the OCP's own q'(s) and r'(s)."""


JOINT_SERIES_MAX_SAMPLES = 401
"""The joint path's q'(s) and q''(s) enter the OCP as cubic splines through at most this many of
the IK's samples (every k-th, both ends kept; the default motion.path_samples is 201, so as fine
as the default or finer). Each node's joint rows sum over every breakpoint, so the samples are the
OCP's size: motion.path_samples 100000 built a 12 GB symbolic problem that used up the 60 s
budget. The export's 500 Hz re-check still reads the joint path itself."""


def joint_series_samples(n_samples: int) -> np.ndarray:
    """Indices of the IK samples the OCP's joint splines go through (all, up to the maximum)."""
    if n_samples <= JOINT_SERIES_MAX_SAMPLES:
        return np.arange(n_samples)
    step = math.ceil((n_samples - 1) / (JOINT_SERIES_MAX_SAMPLES - 1))
    return np.unique(np.append(np.arange(0, n_samples, step), n_samples - 1))


def joints_to_bound(path: GeometricPath, robot_path: RobotPath, options: RefineOptions) -> tuple[int, ...]:
    """The joints whose velocity rows the OCP needs: every joint when the robot has acceleration
    limits (their rows use all of q'(s)); else those whose speed the tray's rows do not already
    bound. At a node, |r'(s)| sd <= m v_max and |theta'| sd <= m w_max give
    |q'_j(s) sd| <= ratio_j(s) m qd_max_j with ratio_j = |q'_j| min(v_max / |r'|, w_max / |theta'|) / qd_max_j,
    so a joint with ratio_j <= 1 on all of [0, 1] has rows that cut nothing (kept from IMPLIED_JOINT_RATIO up;
    and options.bound_joints always). The optimum is the same; matrix_arc keeps 2 of 6 joints
    (ratios 1.86, 0.32, 0.96, 0, 0.33, 0.29), and its re-plans solve in 0.74 of the time, the same
    iterations (bench/joint_rows.py, docs/JOINT_ROWS.md)."""
    every = tuple(range(robot_path.n_joints))
    if robot_path.qdd_max_rad_s2 is not None:
        return every
    kept = set(options.bound_joints)
    s = np.linspace(0.0, 1.0, IMPLIED_CHECK_SAMPLES)
    bounds = [np.full(s.size, np.inf)]
    if options.tray_velocity_m_s is not None:
        speed = np.linalg.norm(path.derivative(s, 1), axis=1)
        bounds.append(np.divide(options.tray_velocity_m_s, speed, out=np.full(s.size, np.inf), where=speed > 0))
    if options.yaw_rate_rad_s is not None and path.dtheta_ds_rad != 0:
        bounds.append(np.full(s.size, options.yaw_rate_rad_s / abs(path.dtheta_ds_rad)))
    sd_max = np.min(bounds, axis=0)
    # the spline of Series.from_samples, which the OCP's rows read
    rows = joint_series_samples(np.asarray(robot_path.s).size)
    dq = make_interp_spline(np.asarray(robot_path.s)[rows], np.asarray(robot_path.dq_ds_rad)[rows], k=3, axis=0)(s)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.max(np.abs(dq) * sd_max[:, None], axis=0) / np.asarray(robot_path.qd_max_rad_s)
    return tuple(j for j in every if j in kept or not ratio[j] <= IMPLIED_JOINT_RATIO)


def _series(path: GeometricPath, robot_path: RobotPath | None, joints: tuple[int, ...]
            ) -> tuple[Series, Series | None, Series | None]:
    d1 = Series.from_ppoly(path.ppoly(1))
    if robot_path is None or not joints:
        return d1, None, None
    rows, cols = joint_series_samples(np.asarray(robot_path.s).size), list(joints)
    sg = np.asarray(robot_path.s)[rows]
    dq = Series.from_samples(sg, np.asarray(robot_path.dq_ds_rad)[np.ix_(rows, cols)])
    d2q = (Series.from_samples(sg, np.asarray(robot_path.d2q_ds2_rad)[np.ix_(rows, cols)])
           if robot_path.qdd_max_rad_s2 is not None else None)
    return d1, dq, d2q


def scene_data(path: GeometricPath, robot_path: RobotPath | None, tray: TrayLayout, constants: slosh.SloshConstants,
               limits: SloshLimits, options: RefineOptions, constrained: tuple[int, ...], solver_name: str) -> SceneData:
    """The shape of the s(t) OCP for these inputs and the parameter vector (eta_scale 1)."""
    joints = () if robot_path is None else joints_to_bound(path, robot_path, options)
    d1, dq, d2q = _series(path, robot_path, joints)
    turns = path.dtheta_ds_rad != 0
    shape = PathOcpShape(
        model=slosh.get_model(options.model).name, transcription=options.transcription, solver=solver_name,
        n_intervals=options.n_intervals, n_containers=len(constrained), rk4_substeps=options.rk4_substeps,
        midpoint_constraints=options.midpoint_constraints and options.transcription == "hermite-simpson",
        jerk_integral=options.jerk_cost == "integral", bounded_jerk=bool(options.jerk_max),
        tray_velocity=options.tray_velocity_m_s is not None, tray_acceleration=options.tray_acceleration_m_s2 is not None,
        yaw_rate=options.yaw_rate_rad_s is not None and turns,
        yaw_acceleration=options.yaw_acceleration_rad_s2 is not None and turns,
        friction=options.friction is not None, twist=options.friction is not None and turns, nl_w=int(constants.w),
        path_series=d1.shape, n_joints=len(joints),
        dq_series=dq.shape if dq else None, d2q_series=d2q.shape if d2q else None)
    sc = SloshScaling.of(slosh.get_model(options.model), constants, limits)
    u_ref = float(options.jerk_max) if options.jerk_max else 100.0
    c, fr, inf = constants, options.friction, 1.0
    values = {
        "eta_scale": 1.0, "jerk_coef": options.jerk_weight_s6 * u_ref**2, "u_ref": u_ref, "path": d1.params,
        "theta": [path.theta_start_rad, path.dtheta_ds_rad],
        "offsets": np.asarray(tray.offsets_m)[list(constrained)].T.ravel(order="F"),
        "constants": constants_block(c), "scaling": scaling_block(sc),
        "tray_limits": [v if v is not None else inf for v in (options.tray_velocity_m_s, options.tray_acceleration_m_s2,
                                                              options.yaw_rate_rad_s, options.yaw_acceleration_rad_s2)],
        "friction": [fr.mu, fr.com_height_m, fr.twist_inertia_ratio, fr.margin] if fr else [0.0, 1.0, 0.5, 1.0],
        "qd_max": np.asarray(robot_path.qd_max_rad_s)[list(joints)] if joints else [],
        "qdd_max": [] if d2q is None else np.asarray(robot_path.qdd_max_rad_s2)[list(joints)],
        "dq": [] if dq is None else dq.params, "d2q": [] if d2q is None else d2q.params,
    }
    return SceneData(shape, shape.params.pack(values), sc, u_ref, joints)


# ---------------------------------------------------------------------------------------------
# Compiled once per shape: in this process (memory) and across runs (the disk cache)
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CompiledOcp:
    """A shape's solver (behind its adapter), its warm-start functions and how it was obtained."""

    shape: PathOcpShape
    adapter: NlpsolAdapter
    warm: "WarmStartFunctions"
    diagnostics: Mapping[str, Any]


def _solver_options(shape: PathOcpShape, options: RefineOptions, lbg: np.ndarray, ubg: np.ndarray,
                    resume: bool = False) -> dict[str, Any]:
    if shape.solver == "fatrop":
        opts: dict[str, Any] = {"print_time": False, "structure_detection": "auto",
                                "equality": [bool(lo == hi) for lo, hi in zip(lbg, ubg)], "fatrop.print_level": 0,
                                "fatrop.max_iter": options.max_iterations, "fatrop.tol": options.tolerance}
        if options.warm_barrier:
            opts["fatrop.mu_init"] = options.mu_init or FATROP_MU_INIT
        return opts
    # With warm_barrier every start is a stretched, sloshing-feasible law or a previous optimum:
    # IPOPT's warm start of the iterate (its adaptive barrier strategy reads no initial barrier
    # parameter: mu_init 1e-1, 1e-4 and 1e-7 give the same iterations). Measured iterations,
    # default -> warm: matrix_arc 42 -> 29, trajectory_2_4 75 -> 45, experiment_2 60 -> 33,
    # semicircle 13 -> 10 (trajectory_1a_8 29 -> 47).
    return ipopt_options(options.max_iterations, options.tolerance, options.warm_barrier, options.max_solve_s,
                         RESUME_PUSH if resume else None)


def _solver_for(nlp: ShapeNlp, options: RefineOptions, resume: bool = False) -> NlpsolAdapter:
    """An nlpsol of the shape's NLP with these solver options (cheap: nothing is generated);
    `resume` (IPOPT): the solver of a round that starts from an optimum and its multipliers."""
    shape, b = nlp.shape, nlp.bounds
    opts = _solver_options(shape, options, b["lbg"], b["ubg"], resume)
    guard = None
    if shape.solver == "ipopt":
        # IPOPT stops at the deadline of the solve window (the earlier of optimizer.max_solve_s and
        # the run's budget, see `_solve_from`), and at max_solve_s by its own clock. A warm-barrier
        # solve also stops once it is lost (`_solve_warm_then_cold` restarts it cold); a resumed
        # one that fails is solved again from its start without the multipliers (`_solve_resumed`).
        lost = options.warm_barrier and not resume
        guard = IterationGuard(REGULARIZATION_LIMIT, BARRIER_STALL) if lost else IterationGuard()
        opts["iteration_callback"] = guard.callback
    if nlp.library is not None:
        try:
            function = library_nlpsol("refine", shape.solver, nlp.library, opts)
        except RuntimeError as exc:
            raise SolverError(f"{shape.solver} could not take the OCP ({str(exc).strip().splitlines()[-1][:200]})",
                              solver=shape.solver, status="setup failed") from exc
    else:
        w, p = ca.MX.sym("w", b["lbx"].size), ca.MX.sym("p", shape.params.size)
        f, g = nlp.nlp.get("nlp")(w, p)
        opts["expand"] = options.expand
        if options.structured_derivatives:
            opts.update({"jac_g": nlp.nlp.get("nlp_jac_g"), "hess_lag": nlp.nlp.get("nlp_hess_l")})
        function = ca.nlpsol("refine", "ipopt", {"x": w, "f": f, "g": g, "p": p}, opts)
    index = b["index"] if b["index"].size else None
    if guard is not None:
        guard.watch(function)
    return NlpsolAdapter(shape.solver, function, b["lbx"], b["ubx"], b["lbg"], b["ubg"], index, guard)


_NLPS: dict[tuple[PathOcpShape, bool], ShapeNlp] = {}
_SOLVERS: dict[tuple[Any, ...], NlpsolAdapter] = {}
_FATROP_FALLBACKS: set[PathOcpShape] = set()  # FATROP shapes this process has solved with IPOPT instead


def clear_compiled() -> None:
    """Forget every problem this process built or loaded (as a new process would start)."""
    _NLPS.clear()
    _SOLVERS.clear()
    _FATROP_FALLBACKS.clear()


def _library_pending(shape: PathOcpShape) -> bool:
    """Whether this process solved the FATROP `shape` with IPOPT before and its compile still runs
    (in the background), and the wait for compiles is finite: then a build goes to IPOPT at once
    instead of waiting for a compile that may be about to end (a re-plan waited up to its 5 s
    that way, with the virtual-machine problem in memory). Once the compile has ended, or when
    none runs (refused: another compile went first), or under `compile_wait(inf)`, a build asks
    for the library again: it loads it, waits for it or compiles it."""
    return (shape in _FATROP_FALLBACKS and (shape, True) not in _NLPS and math.isfinite(compile_wait_s())
            and keyed_compile_running(*library_key(shape)))


def _library_since_fallback(shape: PathOcpShape, fallback: ShapeNlp) -> tuple[ShapeNlp, bool]:
    """For a shape this process solves on the virtual machine because its compile did not finish
    in time: its library if a background compile has put it in place since (kept instead, the
    fallback's solvers dropped), else the fallback; and whether it is the one in memory."""
    if not keyed_library_path(*library_key(shape)).exists():
        return fallback, True
    try:
        nlp = library_nlp(shape, {})
    except RuntimeError:
        return fallback, True
    _NLPS[(shape, True)] = nlp
    for key in [k for k in _SOLVERS if k[0] == shape and k[1]]:
        del _SOLVERS[key]
    return nlp, False


def compiled_ocp(shape: PathOcpShape, options: RefineOptions, *, resume: bool = False) -> tuple[CompiledOcp, bool]:
    """The solver of `shape`, its NLP built (or loaded) once per process; whether the NLP was
    already in memory. `resume`: the IPOPT solver that starts from an optimum's multipliers.

    Compiled to C through the disk cache when options.jit allows it (FATROP needs it), else the
    CasADi virtual machine. Raises SolverError when FATROP cannot be set up.
    """
    jit = _jit_enabled(options) and shutil.which("gcc") is not None
    nlp = _NLPS.get((shape, jit))
    in_memory = nlp is not None
    if nlp is not None and jit and "jit_error" in nlp.diagnostics:
        nlp, in_memory = _library_since_fallback(shape, nlp)
    if nlp is None:
        built: dict[str, Any] = {}
        try:
            nlp = library_nlp(shape, built) if jit else vm_nlp(shape)
        except RuntimeError as exc:
            if shape.solver == "fatrop":
                raise SolverError(f"FATROP needs the OCP compiled to C ({exc})", solver="fatrop",
                                  status="not compiled") from exc
            logger.log(logging.INFO if isinstance(exc, CompileTimeout) else logging.WARNING,
                       "OCP not compiled (%s); using the CasADi virtual machine", exc)
            nlp = vm_nlp(shape, built)
            nlp = replace(nlp, diagnostics={**nlp.diagnostics, "jit_error": str(exc),
                                            "jit_reason": not_compiled_reason(exc)})
        _NLPS[(shape, jit)] = nlp
    key = (shape, jit, options.max_iterations, options.tolerance, options.warm_barrier, options.mu_init,
           options.expand, options.structured_derivatives, options.max_solve_s, resume)
    if key not in _SOLVERS:
        _SOLVERS[key] = _solver_for(nlp, options, resume)
    return CompiledOcp(shape, _SOLVERS[key], nlp.warm, nlp.diagnostics), in_memory


# ---------------------------------------------------------------------------------------------
# The problem: a compiled shape and one scene's numbers
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RefinementProblem:
    """A sloshing OCP ready to solve: the compiled shape and this scene's parameters."""

    path: GeometricPath
    robot_path: RobotPath | None
    tray: TrayLayout
    constants: slosh.SloshConstants
    limits: SloshLimits
    options: RefineOptions
    constrained: tuple[int, ...]
    compiled: CompiledOcp
    data: SceneData
    build_wall_s: float
    build_diagnostics: Mapping[str, Any] = field(default_factory=dict)

    @property
    def layout(self) -> Layout:
        return self.compiled.shape.layout

    @property
    def solver_name(self) -> str:
        return self.compiled.adapter.name

    @property
    def transcription(self) -> str:
        return self.compiled.shape.transcription

    @property
    def solver(self) -> Any:
        return self.compiled.adapter.function

    @property
    def rollout(self) -> Any:
        return self.compiled.warm.rollout

    @property
    def lbg(self) -> np.ndarray:
        return self.compiled.adapter.lbg

    @property
    def stage_index(self) -> np.ndarray | None:
        return self.compiled.adapter.index

    @property
    def n_states(self) -> int:
        return self.layout.nx

    @property
    def n_midpoints(self) -> int:
        """Hermite-Simpson midpoint states in the NLP vector (0 for RK4 shooting)."""
        return self.layout.n_mid * self.options.n_intervals

    @property
    def n_constraints(self) -> int:
        return int(self.lbg.size)

    @property
    def n_variables(self) -> int:
        return self.layout.size

    @property
    def rho_ref_m(self) -> float:
        return self.data.scaling.rho_ref_m

    @property
    def limit_over_ref(self) -> float:
        return self.data.scaling.limit_over_ref

    @property
    def u_ref(self) -> float:
        return self.data.u_ref

    @property
    def model(self) -> slosh.SloshModel:
        return slosh.get_model(self.options.model)

    def params(self, eta_scale: float = 1.0) -> np.ndarray:
        """The parameter vector with the OCP's limit at eta_scale (tightening)."""
        p = self.data.params.copy()
        p[0] = eta_scale
        return p


def build_summary(problem: RefinementProblem) -> dict[str, Any]:
    """How a problem was obtained, for reports: 'compiled' (a new shape, generated and compiled to C
    now), 'loaded' (compiled by an earlier run), 'in memory' (this process had it), 'virtual machine'."""
    d = problem.build_diagnostics
    how = ("in memory" if d.get("in_memory") else "compiled" if d.get("compiled")
           else "virtual machine" if d.get("virtual_machine") else "loaded")
    return {"ocp_build": how, "ocp_virtual_machine": bool(d.get("virtual_machine")),
            "ocp_build_wall_s": float(problem.build_wall_s), "ocp_jit_error": d.get("jit_error"),
            "ocp_jit_reason": d.get("jit_reason"), "ocp_library": d.get("jit_library"),
            "ocp_shape_solver": problem.solver_name,
            "ocp_rk4_substeps": problem.options.rk4_substeps if problem.options.transcription == "rk4" else None,
            "ocp_joint_rows": None if problem.robot_path is None else [int(j) for j in problem.data.joints]}


def compiling_note(problem: RefinementProblem) -> str:
    """What a solve that ran out of time on CasADi's virtual machine while the shape's C compile
    goes on in the background should add to its message ('' otherwise): a later run is faster."""
    build = build_summary(problem)
    if not deferred(build["ocp_virtual_machine"], build["ocp_jit_reason"]):
        return ""
    return (" on CasADi's virtual machine, while this problem's C compile goes on in the background (a run after "
            "it loads the compiled problem; SLOSHPLAN_COMPILE_WAIT_S makes a run wait for it)")


def build_refinement(path: GeometricPath, robot_path: RobotPath | None, tray: TrayLayout,
                     constants: slosh.SloshConstants, limits: SloshLimits,
                     options: RefineOptions) -> RefinementProblem:
    """The sloshing OCP for these inputs (no solving): its shape's compiled problem (built once per
    shape and process, loaded from the disk cache when compiled before) and this scene's parameters."""
    t0 = time.perf_counter()
    constrained = tuple(options.constrained) if options.constrained is not None else tray.outermost_indices()
    if any(i < 0 or i >= tray.count for i in constrained):
        raise ValueError(f"constrained containers {constrained} outside 0..{tray.count - 1}")
    solver_name = resolve_solver(options)
    data = scene_data(path, robot_path, tray, constants, limits, options, constrained, solver_name)
    try:
        if solver_name == "fatrop" and _library_pending(data.shape):
            raise SolverError("FATROP's compiled problem of this shape is not in place yet", solver="fatrop",
                              status="not compiled")
        compiled, in_memory = compiled_ocp(data.shape, options)
    except SolverError as exc:
        if solver_name != "fatrop":
            raise
        # once per shape and process at WARNING: a Planner re-plans on IPOPT until the library lands
        logger.log(logging.INFO if data.shape in _FATROP_FALLBACKS else logging.WARNING,
                   "%s; solving with IPOPT instead", exc.one_line())
        _FATROP_FALLBACKS.add(data.shape)
        options = replace(options, solver="ipopt")
        data = scene_data(path, robot_path, tray, constants, limits, options, constrained, "ipopt")
        compiled, in_memory = compiled_ocp(data.shape, options)
    wall = time.perf_counter() - t0
    diag = {"build_wall_s": wall, "in_memory": in_memory, **compiled.diagnostics}
    if in_memory:
        diag["jit_cache_hit"] = True
    logger.debug("sloshing OCP: %d variables, %d constraints in %.3f s (%s)", compiled.shape.layout.size,
                 compiled.adapter.lbg.size, wall, "in memory" if in_memory else "built")
    return RefinementProblem(path, robot_path, tray, constants, limits, options, constrained, compiled, data, wall,
                             diag)


# ---------------------------------------------------------------------------------------------
# Warm start: a law stretched in time until the model's sloshing fits the limit
# ---------------------------------------------------------------------------------------------


def _law_on_grid(law: TimeLaw, duration_s: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Nodes (s, sd, sdd) and jerk of `law` stretched to `duration_s`, on n equal intervals."""
    lam = duration_s / law.t_end_s
    t = np.linspace(0.0, duration_s, n + 1)
    tau = t / lam
    s = np.clip(law.evaluate(tau, 0), 0.0, 1.0)
    sd = law.evaluate(tau, 1) / lam
    sdd = law.evaluate(tau, 2) / lam**2
    nodes = np.vstack([s, sd, sdd])
    jerk = np.diff(sdd) / (duration_s / n)
    return nodes, jerk


def _guess_peak(problem: RefinementProblem, nodes: np.ndarray, jerk: np.ndarray, duration_s: float
                ) -> tuple[float, np.ndarray]:
    """Largest node value of eta / eta_limit or residual-bound ratio for a prescribed law; states."""
    N = problem.options.n_intervals
    nc = len(problem.constrained)
    h = duration_s / N
    inputs = np.vstack([nodes[:, :-1], jerk[None, :] / problem.u_ref, h * np.ones((1, N))])
    zs = np.asarray(problem.rollout(np.zeros(4 * nc), inputs, problem.params()))  # (4 nc, N)
    zs = np.hstack([np.zeros((4 * nc, 1)), zs])
    if not np.max(np.abs(zs), initial=0.0) <= GUESS_RUNAWAY * problem.limit_over_ref:  # NaN too
        return math.inf, zs
    model = problem.model
    c = problem.constants
    worst = 0.0
    for i in range(nc):
        r = np.hypot(zs[4 * i], zs[4 * i + 1])
        if model.vortex:
            eta_ref = problem.limits.eta_limit_m / problem.limit_over_ref
            r = r + slosh.vortex_height(c, problem.path.dtheta_ds_rad * nodes[1]) / eta_ref
        worst = max(worst, float(np.max(r)) / problem.limit_over_ref)
        xd_ref = problem.rho_ref_m * c.omega_rad_s
        bound = slosh.residual_radius_bound_sq(model, c, zs[4 * i, -1] * problem.rho_ref_m,
                                               zs[4 * i + 1, -1] * problem.rho_ref_m,
                                               zs[4 * i + 2, -1] * xd_ref, zs[4 * i + 3, -1] * xd_ref)
        res_ratio = problem.limits.residual_limit_m / problem.limits.eta_limit_m
        worst = max(worst, math.sqrt(bound) / problem.rho_ref_m / problem.limit_over_ref / res_ratio)
    return worst, zs


def _law_samples(problem: RefinementProblem, law: TimeLaw, duration_s: float) -> np.ndarray:
    """The node states (s, sd, sdd; sloshing 0) of `law` stretched to `duration_s` at the
    RATIO_SAMPLES_PER_INTERVAL samples per interval the warm start's row functions take."""
    m = RATIO_SAMPLES_PER_INTERVAL * problem.options.n_intervals + 1
    lam = duration_s / law.t_end_s
    t = np.linspace(0.0, law.t_end_s, m)
    Z = np.zeros((problem.n_states, m))
    Z[0], Z[1], Z[2] = np.clip(law.evaluate(t, 0), 0.0, 1.0), law.evaluate(t, 1) / lam, law.evaluate(t, 2) / lam**2
    return Z


def _row_values(problem: RefinementProblem, law: TimeLaw, duration_s: float) -> tuple[float, float, float]:
    """The largest velocity and acceleration ratio and the largest friction row (<= 0 holds) of
    `law` stretched to `duration_s`, by the OCP's own row functions."""
    vel, acc, contact = problem.compiled.warm.ratios(_law_samples(problem, law, duration_s), problem.params())
    return float(vel), float(acc), float(contact)


def _kinematic_stretch(problem: RefinementProblem, law: TimeLaw) -> float:
    """Smallest factor by which `law` must be slowed to meet the OCP's (margined) kinematic rows."""
    vel, acc, _ = _row_values(problem, law, law.t_end_s)
    return max(vel, math.sqrt(acc), 1e-3)  # velocity rows ~ 1/lambda, acceleration rows ~ 1/lambda^2


def _shortest_duration(fits: Callable[[float], bool], start_s: float, what: str, key: str) -> float:
    """The shortest duration from `start_s` up for which `fits` holds: grown by 1.5x until it
    does, then bisected to 1e-3 relative (`start_s` itself when it fits)."""
    lo = hi = start_s
    grow = 0
    while not fits(hi):
        lo, hi = hi, hi * 1.5
        grow += 1
        if grow > 30:
            raise InfeasibleError(f"no time scaling of the initial law meets {what}", constraint=key)
    if grow:
        while hi - lo > 1e-3 * hi:  # bisection on the duration
            mid = 0.5 * (lo + hi)
            lo, hi = (lo, mid) if fits(mid) else (mid, hi)
    return hi


def rows_duration(problem: RefinementProblem, law: TimeLaw, *, friction: bool = True) -> float:
    """The shortest duration (s) of `law` stretched (or shrunk) in time that meets the OCP's
    kinematic rows and (`friction`) its friction rows (no sloshing: no model rollout)."""
    duration = law.t_end_s * _kinematic_stretch(problem, law)
    if not (friction and problem.compiled.shape.friction):
        return duration
    return _shortest_duration(lambda d: _row_values(problem, law, d)[2] <= 0.0, duration, "the friction rows",
                              "container.friction.mu")


def sloshing_fits(problem: RefinementProblem, law: TimeLaw, duration_s: float, eta_scale: float = 1.0) -> bool:
    """Whether the model's node sloshing of `law` stretched to `duration_s` stays within
    GUESS_MARGIN of the OCP limit (one rollout)."""
    nodes, jerk = _law_on_grid(law, duration_s, problem.options.n_intervals)
    return _guess_peak(problem, nodes, jerk, duration_s)[0] <= GUESS_MARGIN * eta_scale


def feasible_guess(problem: RefinementProblem, law: TimeLaw, *, eta_scale: float = 1.0
                   ) -> tuple[np.ndarray, float]:
    """`law` stretched (or shrunk) in time to the shortest duration that meets the kinematic
    bounds (and, for FRICTION_START_SOLVERS, the friction rows: `rows_duration`), and keeps the
    model's node sloshing within GUESS_MARGIN of the OCP limit.

    Returns the initial NLP vector and that duration (s).
    """
    N = problem.options.n_intervals
    rows = rows_duration(problem, law, friction=problem.solver_name in FRICTION_START_SOLVERS)
    hi = _shortest_duration(lambda d: sloshing_fits(problem, law, d, eta_scale), rows, "the sloshing limit",
                            "slosh.eta_limit_m")
    nodes, jerk = _law_on_grid(law, hi, N)
    _, zs = _guess_peak(problem, nodes, jerk, hi)
    X = np.vstack([nodes, zs])
    u = np.clip(jerk / problem.u_ref, -1.0, 1.0) if problem.options.jerk_max else jerk / problem.u_ref
    return problem.layout.pack(hi, X, u, problem.layout.midpoint_average(X)), hi


def _guess_cost(problem: RefinementProblem, w0: np.ndarray) -> float:
    """The OCP's cost T + k h sum(u^2) at an initial vector."""
    T, _, U, _ = problem.layout.unpack(w0)
    per = T if problem.options.jerk_cost == "integral" else 1.0
    return T + problem.options.jerk_weight_s6 * per / problem.options.n_intervals * float(np.sum((U * problem.u_ref) ** 2))


def warm_start(problem: RefinementProblem, law: TimeLaw, *, eta_scale: float = 1.0
               ) -> tuple[np.ndarray, str]:
    """The cheapest feasible stretch of `law` or of the smooth thesis laws (poly-7, modified
    trapezoid): a kinematic (toppra) law jumps in acceleration, which a jerk-penalized OCP pays for.
    """
    candidates = [(law.source, law)] + [(name, initial_law(name, law.t_end_s)) for name in SMOOTH_WARM_STARTS]
    best: tuple[float, np.ndarray, str] | None = None
    for name, cand in candidates:
        w0, _ = feasible_guess(problem, cand, eta_scale=eta_scale)
        cost = _guess_cost(problem, w0)
        if best is None or cost < best[0]:
            best = (cost, w0, name)
    assert best is not None
    return best[1], best[2]


# ---------------------------------------------------------------------------------------------
# Solving
# ---------------------------------------------------------------------------------------------


def _time_limit_key(options: RefineOptions, limit_s: float) -> str:
    """Which key set a solve's limit: optimizer.max_solve_s, or the run's budget if it ends first."""
    b = budget.current()
    if options.max_solve_s is not None and options.max_solve_s <= limit_s:
        return f"optimizer.max_solve_s = {options.max_solve_s:g} s"
    if b.max_run_s is not None:
        return f"{b.time_key} = {b.max_run_s:g} s, {max(limit_s, 0.0):.1f} s left"
    return "optimizer.max_solve_s"


def _solve_from(problem: RefinementProblem, w0: np.ndarray, eta_scale: float,
                multipliers: Multipliers | None = None) -> tuple[SolveOutcome, bool]:
    """One solve within its wall-time limit (the earlier of optimizer.max_solve_s and the run's
    budget): IPOPT stops itself at the deadline; FATROP (no such option) runs to its iteration cap
    and a late solve is a failure ('max_solve_s exceeded', no IPOPT fallback). With `multipliers`
    (IPOPT, an optimum of this NLP) it resumes from them (`_solve_resumed`). Returns the outcome
    and whether IPOPT restarted with its default barrier (`_solve_warm_then_cold`)."""
    limit = budget.solve_limit_s(problem.options.max_solve_s)
    key = _time_limit_key(problem.options, limit)
    if limit <= 0.0:
        raise SolverError("the run's time budget is used up before the solve", solver=problem.solver_name,
                          status="run time budget exhausted")
    with budget.solve_window(limit):
        if multipliers is not None and problem.solver_name == "ipopt":
            out, restarted = _solve_resumed(problem, w0, eta_scale, multipliers)
        else:
            out, restarted = _solve_warm_then_cold(problem, w0, eta_scale)
        timed_out = budget.solve_expired() or out.wall_s >= limit
    if timed_out and (out.solver == "fatrop" or not out.success):
        spent = (f"after {out.iterations} iterations, {out.wall_s:.1f} s" if out.iterations >= 0 else
                 f"after {out.wall_s:.1f} s (FATROP takes no time limit: its solve was abandoned there)")
        raise SolverError(f"the sloshing OCP reached its wall-time limit ({key}) {spent}{compiling_note(problem)}",
                          solver=out.solver,
                          status=out.status if out.solver != "fatrop" else "max_solve_s exceeded",
                          iterations=out.iterations, t_end_s=float(out.w[0]), wall_s=out.wall_s)
    return out, restarted


def _solve_warm_then_cold(problem: RefinementProblem, w0: np.ndarray, eta_scale: float
                          ) -> tuple[SolveOutcome, bool]:
    """IPOPT with its warm barrier, capped at WARM_ITERATION_CAP iterations and stopped once it is
    lost (its Hessian regularization past REGULARIZATION_LIMIT, or its barrier parameter stalled:
    BARRIER_STALL); either way the same start again with IPOPT's default barrier. Returns the
    outcome (iterations and wall of both attempts) and whether it restarted."""
    opts = problem.options
    p = problem.params(eta_scale)
    if problem.solver_name != "ipopt" or not opts.warm_barrier:
        return problem.compiled.adapter.solve(w0, p), False
    warm_cap = min(opts.max_iterations, WARM_ITERATION_CAP)
    capped, _ = compiled_ocp(problem.compiled.shape, replace(opts, max_iterations=warm_cap))
    first = capped.adapter.solve(w0, p)
    lost = first.status in LOST_STATUSES
    capped_out = first.status == "Maximum_Iterations_Exceeded" and warm_cap < opts.max_iterations
    if first.success or not (lost or capped_out):
        return first, False
    why = {REGULARIZED_STATUS: f"lost (Hessian regularization past {REGULARIZATION_LIMIT:g})",
           STALLED_STATUS: f"lost (barrier parameter >= {BARRIER_STALL[0]:g} for {BARRIER_STALL[1]} iterations)"}
    logger.info("warm-barrier IPOPT %s after %d iterations; restarting with the default barrier",
                why.get(first.status, f"not converged in {WARM_ITERATION_CAP}"), first.iterations)
    left = max(1, opts.max_iterations - first.iterations)
    cold, _ = compiled_ocp(problem.compiled.shape, replace(opts, warm_barrier=False, max_iterations=left))
    second = cold.adapter.solve(w0, p)
    return replace(second, iterations=first.iterations + second.iterations, wall_s=first.wall_s + second.wall_s), True


def _solve_resumed(problem: RefinementProblem, w0: np.ndarray, eta_scale: float,
                   multipliers: Multipliers) -> tuple[SolveOutcome, bool]:
    """IPOPT from an optimum of this NLP and its multipliers (pushes at RESUME_PUSH), as a round
    that tightened a parameter re-solves; when that does not succeed (and time is left), the same
    start again without the multipliers (`_solve_warm_then_cold`), iterations and wall summed.
    Sloshing-tightening rounds of the reference scenes: Trajectory 2 with 4 / 6 / 8 containers
    13 -> 9, 33 -> 10, 34 -> 10 iterations, experiment_2 11 -> 6, the same t_end (to 1e-6 s). A
    model switch is not resumed: the pushes without multipliers gave 26-28 instead of 30-42
    iterations on Trajectory 2, but 52 instead of 30 on Trajectory 1B (4) and another optimum on
    Trajectory 2 (8 containers), 0.35 % longer."""
    resumed, _ = compiled_ocp(problem.compiled.shape, problem.options, resume=True)
    first = resumed.adapter.solve(w0, problem.params(eta_scale), multipliers)
    if first.success or budget.solve_expired():
        return first, False
    logger.info("the resumed solve ended %s after %d iterations; solving from its start without multipliers",
                first.status, first.iterations)
    out, restarted = _solve_warm_then_cold(problem, w0, eta_scale)
    return replace(out, iterations=first.iterations + out.iterations, wall_s=first.wall_s + out.wall_s), restarted


def solve_refinement(problem: RefinementProblem, guess: TimeLaw | np.ndarray | Optimum, *,
                     eta_scale: float = 1.0, smooth_alternatives: bool = True) -> TimeLaw:
    """Solve the built OCP from `guess` (a law, stretched to be feasible, an NLP vector, or an
    optimum of this NLP with its multipliers, which IPOPT resumes from).

    `eta_scale` (<= 1) tightens the OCP's sloshing limits. Raises SolverError with the solver's
    status when it does not succeed.
    """
    start, multipliers = "vector", None
    if isinstance(guess, Optimum):
        w0, multipliers = np.asarray(guess.w), guess.multipliers
        start = "optimum" if multipliers is None else "optimum and multipliers"
    elif isinstance(guess, TimeLaw) and smooth_alternatives:
        w0, start = warm_start(problem, guess, eta_scale=eta_scale)
    elif isinstance(guess, TimeLaw):
        w0, start = feasible_guess(problem, guess, eta_scale=eta_scale)[0], guess.source
    else:
        w0 = np.asarray(guess, float)
    out, restarted = _solve_from(problem, w0, eta_scale, multipliers)
    T, _, U, _ = problem.layout.unpack(np.asarray(out.w))
    if not out.success:
        raise SolverError("the sloshing OCP did not converge", solver=out.solver, status=out.status,
                          iterations=out.iterations, t_end_s=T)
    t_nodes = np.linspace(0.0, T, problem.options.n_intervals + 1)
    law = TimeLaw.from_jerk(t_nodes, U * problem.u_ref, source="ocp", status=out.status, diagnostics={
        "solver": out.solver, "transcription": problem.transcription, "status": out.status,
        "iterations": out.iterations, "solve_time_s": out.wall_s,
        "t_end_s": T, "cost": out.cost, "eta_scale": eta_scale, "model": problem.options.model,
        "n_intervals": problem.options.n_intervals, "constrained": list(problem.constrained),
        "warm_start": start, "w_opt": np.asarray(out.w), "multipliers": out.multipliers,
        "restarted_cold": restarted,
    })
    return law


# ---------------------------------------------------------------------------------------------
# Build + solve + continuous-time NL check, tightened until it passes
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class WarmStart:
    """Where a plan ended, to start the next one of the same shape from: the optimal canonical
    vector and the model of its last round, and its joints with velocity rows (a re-plan keeps
    them, so that a joint near its implied bound does not change the shape); with IPOPT, the
    multipliers it ended with (an IPOPT re-plan resumes from them). Not its limit scale: a
    re-plan's first round plans to the first margin, as a plan from scratch does (`refine`)."""

    w: np.ndarray
    model: str
    joints: tuple[int, ...] = ()
    rk4_substeps: int = 1  # a re-plan keeps them too (`stable_substeps`)
    multipliers: Multipliers | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "w", frozen(self.w, shape=(None,), name="w"))


@dataclass(frozen=True)
class RefinementResult:
    """The verified OCP law, its NL check, and how it was reached."""

    law: TimeLaw
    verification: Verification
    rounds: int
    solve_time_s: float
    build_time_s: float
    history: tuple[Mapping[str, Any], ...]
    baselines: Mapping[str, Any] = field(default_factory=dict)
    starts: tuple[Mapping[str, Any], ...] = ()  # multi-start: every start's outcome
    warm: WarmStart | None = None  # the last round's optimum (a start for a re-plan)
    build: Mapping[str, Any] = field(default_factory=dict)  # how the first round's problem was obtained
    friction: FrictionCheck | None = None  # the dense friction check (loosely placed containers)


def _verify(problem: RefinementProblem, law: TimeLaw) -> Verification:
    return verify(PathMotion(problem.path, law), problem.tray, problem.constants, problem.limits,
                  model=problem.options.verify_model, rest_s=problem.options.rest_s)


def replan_options(options: RefineOptions, warm: WarmStart) -> RefineOptions:
    """The options a plan started from `warm` solves with: its model, its joints' velocity rows
    (and any the new path needs), its RK4 substeps, at most REPLAN_MAX_ITERATIONS iterations a
    solve, and FATROP's re-plan barrier (FATROP_REPLAN_MU_INIT) unless options.mu_init sets one."""
    joints = tuple(sorted(set(options.bound_joints) | set(warm.joints)))
    options = replace(options, model=warm.model, bound_joints=joints,
                      rk4_substeps=max(options.rk4_substeps, warm.rk4_substeps),
                      max_iterations=min(options.max_iterations, REPLAN_MAX_ITERATIONS))
    fatrop = options.solver == "fatrop" and _jit_enabled(options) and shutil.which("gcc") is not None
    if not fatrop:  # as resolve_solver, without its warning; IPOPT reads no initial barrier
        return options
    return replace(options, mu_init=options.mu_init or FATROP_REPLAN_MU_INIT)


def prepare_replan(path: GeometricPath, robot_path: RobotPath | None, tray: TrayLayout,
                   constants: slosh.SloshConstants, limits: SloshLimits, options: RefineOptions,
                   warm: WarmStart) -> None:
    """Set up now the solver a re-plan from `warm` will use (its options differ from a cold plan's;
    creating it costs about as much as a re-plan's solve), so the first re-plan does not wait for it."""
    build_refinement(path, robot_path, tray, constants, limits, replan_options(options, warm))


def refine(path: GeometricPath, robot_path: RobotPath | None, tray: TrayLayout,
           constants: slosh.SloshConstants, limits: SloshLimits, options: RefineOptions, *,
           guess: TimeLaw | None, warm: WarmStart | None = None) -> RefinementResult:
    """Shortest law along `path` whose NL-checked sloshing stays under the limits (all containers).

    Solves the OCP from `guess` (stretched until feasible), checks the result with the
    continuous-time verifier on every container, and while the check fails scales the OCP's limit
    by limit/peak and re-solves from the previous optimum (at most options.max_rounds rounds).
    `warm` (a previous plan of the same shape, e.g. before its goal moved) starts the first round
    from that plan's optimum, with its model, instead of `guess`; the rounds are those of a plan
    from scratch (the first at the first margin), so a re-plan depends on its goal, not on the
    plans before it (the previous plan's limit scale would only shrink along a series: README)."""
    if warm is not None:
        problem = build_refinement(path, robot_path, tray, constants, limits, replan_options(options, warm))
        if warm.w.size == problem.layout.size:
            return _refine_from(problem, _replan_start(problem, warm), "previous plan", solver_fallback=False)
        logger.info("the previous plan has another layout; starting from the guess")
        if guess is None:
            guess = initial_law("poly7", float(warm.w[0]))
    starts: list[tuple[str, TimeLaw]] = [("guess", guess)]
    if options.multi_start:
        starts += [(name, initial_law(name, MULTI_START_DURATION_S)) for name in INITIAL_LAWS]
    args = [(path, robot_path, tray, constants, limits, options, name, law) for name, law in starts]
    if len(args) > 1 and (os.cpu_count() or 1) > 1 and not recording_active():  # prepare records in-process
        ctx = multiprocessing.get_context("fork" if sys.platform.startswith("linux") else "spawn")
        with ProcessPoolExecutor(max_workers=min(len(args), os.cpu_count() or 1), mp_context=ctx) as pool:
            outcomes = list(pool.map(_solve_start, args))
    else:
        outcomes = [_solve_start(a) for a in args]
    best: RefinementResult | None = None
    failures = [o for o in outcomes if isinstance(o, _StartFailure)]
    for res in outcomes:
        if isinstance(res, RefinementResult) and (best is None or res.law.t_end_s < best.law.t_end_s):
            best = res
    if best is None:
        raise SolverError("no start of the sloshing OCP gave a verified plan: "
                          + "; ".join(f.message for f in failures),
                          solver=options.solver, status=failures[-1].status if failures else "unknown")
    if len(outcomes) > 1:
        starts_summary = tuple({"start": name, "t_end_s": (o.law.t_end_s if isinstance(o, RefinementResult) else None),
                                "error": (o.message if isinstance(o, _StartFailure) else None)}
                               for (name, _), o in zip(starts, outcomes))
        best = replace(best, starts=starts_summary)
    return best


def _replan_start(problem: RefinementProblem, warm: WarmStart) -> np.ndarray | Optimum:
    """The start of a re-plan from `warm`: for IPOPT its optimum and multipliers (resumed, as a
    tightening round; experiment_1a, 12 goal moves of 1-5 cm: 163 iterations against 272 from the
    vector alone, median 12 against 13.5, the same t_end), else the vector."""
    start = Optimum(warm.w, warm.multipliers)
    if problem.solver_name != "ipopt" or warm.multipliers is None or not start.fits(
            problem.layout.size, problem.compiled.adapter.lbg.size):
        return np.asarray(warm.w)
    return start


@dataclass(frozen=True)
class _StartFailure:
    """A multi-start job that gave no verified plan: its one-line error and solver status."""

    message: str
    status: str


def stable_substeps(omega_rad_s: float, duration_s: float, n_intervals: int, at_least: int = 1) -> int:
    """RK4 substeps per interval that keep omega h <= RK4_OMEGA_STEP_MAX over `duration_s`."""
    return max(int(at_least), math.ceil(omega_rad_s * duration_s / (n_intervals * RK4_OMEGA_STEP_MAX)))


def _with_stable_steps(problem: RefinementProblem, law: TimeLaw) -> RefinementProblem:
    """`problem`, or the same OCP with the RK4 substeps (`stable_substeps`) its start from `law`
    needs (another shape: compiled once, as any other). Nothing changes when the law stretched to
    the longest start its substeps keep stable already meets the rows and the sloshing; else the
    substeps are chosen for the start's kinematic and friction stretch (`rows_duration`), then,
    if the sloshing still does not fit, for the whole start (`feasible_guess`; the rollout's RK4
    is stable to ROLLOUT_SUBSTEPS times as long a step)."""
    if problem.options.transcription != "rk4":
        return problem
    if _start_fits(problem, law, _longest_stable_s(problem)):  # the common case: two row evaluations
        return problem
    problem = _with_substeps(problem, rows_duration(problem, law))
    if sloshing_fits(problem, law, _longest_stable_s(problem)):
        return problem
    return _with_substeps(problem, feasible_guess(problem, law)[1])


def _longest_stable_s(problem: RefinementProblem) -> float:
    """The longest start (s) the problem's RK4 substeps keep within RK4_OMEGA_STEP_MAX."""
    o = problem.options
    return o.n_intervals * RK4_OMEGA_STEP_MAX * o.rk4_substeps / problem.constants.omega_rad_s


def _start_fits(problem: RefinementProblem, law: TimeLaw, duration_s: float) -> bool:
    """Whether `law` stretched to `duration_s` meets the kinematic and friction rows and the
    sloshing fits (so the start, the shortest such stretch, lasts at most that long)."""
    vel, acc, contact = _row_values(problem, law, duration_s)
    rows = vel <= 1.0 and acc <= 1.0 and (not problem.compiled.shape.friction or contact <= 0.0)
    return rows and sloshing_fits(problem, law, duration_s)


def _with_substeps(problem: RefinementProblem, duration_s: float) -> RefinementProblem:
    """`problem`, rebuilt with more RK4 substeps when a start of `duration_s` needs them."""
    options = problem.options
    k = stable_substeps(problem.constants.omega_rad_s, duration_s, options.n_intervals, options.rk4_substeps)
    if k == options.rk4_substeps:
        return problem
    logger.info("the start lasts %.3g s: %d RK4 substeps an interval keep omega h <= %g", duration_s, k,
                RK4_OMEGA_STEP_MAX)
    return build_refinement(problem.path, problem.robot_path, problem.tray, problem.constants, problem.limits,
                            replace(options, rk4_substeps=k))


def _solve_start(args: tuple) -> "RefinementResult | _StartFailure":
    """One start of the multi-start (a process-pool job): the result, or why it failed."""
    path, robot_path, tray, constants, limits, options, name, law = args
    try:
        problem = _with_stable_steps(build_refinement(path, robot_path, tray, constants, limits, options), law)
        return _refine_from(problem, law, name)
    except (SolverError, VerificationError, InfeasibleError) as exc:
        logger.info("start %s failed: %s", name, exc)
        if not options.multi_start:  # a single start: keep the specific error for the report
            raise
        return _StartFailure(f"{name}: {exc.one_line()}", getattr(exc, "status", type(exc).__name__))


def rescaled_start(old: RefinementProblem, new: RefinementProblem, w: np.ndarray) -> np.ndarray:
    """An optimum of `old` as a start for `new` (same T, node states and jerk; Hermite-Simpson
    midpoints kept, or made the node average); the sloshing states are rescaled, since each model
    scales them by its own height gain."""
    return new.layout.carry_over(np.asarray(w, float), old.layout, old.rho_ref_m / new.rho_ref_m)


@dataclass(frozen=True)
class _PathRounds:
    """The s(t) OCP as the rounds loop sees it (stages.ocp.rounds.RoundsProblem)."""

    problem: RefinementProblem
    smooth_alternatives: bool
    solver_fallback: bool = True  # a failed FATROP round goes to IPOPT (not in a re-plan: REPLAN_MAX_ITERATIONS)

    @property
    def model_name(self) -> str:
        return self.problem.options.model

    @property
    def solver_name(self) -> str:
        return self.problem.solver_name

    def solve(self, start: TimeLaw | np.ndarray | Optimum, eta_scale: float) -> tuple[TimeLaw, Optimum, dict[str, Any]]:
        """The law, and the optimum it ends at (a tightening round resumes from it: its multipliers
        where the solver reports them, IPOPT)."""
        law = solve_refinement(self.problem, start, eta_scale=eta_scale, smooth_alternatives=self.smooth_alternatives)
        info = {k: law.diagnostics[k] for k in ("solver", "iterations", "solve_time_s")}
        optimum = Optimum(np.asarray(law.diagnostics["w_opt"]), law.diagnostics.get("multipliers"))
        return law, optimum, {**info, "status": law.status}

    def check(self, law: TimeLaw) -> Verification:
        return _verify(self.problem, law)

    def _rebuilt(self, options: RefineOptions) -> "_PathRounds":
        p = self.problem
        return replace(self, problem=build_refinement(p.path, p.robot_path, p.tray, p.constants, p.limits, options))

    def with_model(self, model: str) -> "_PathRounds":
        return self._rebuilt(replace(self.problem.options, model=model))

    def with_fallback_solver(self) -> "_PathRounds | None":
        # FATROP has no feasibility restoration phase: let IPOPT have this round (and the rest).
        if not self.solver_fallback or self.problem.solver_name != "fatrop":
            return None
        return self._rebuilt(replace(self.problem.options, solver="ipopt"))

    def carry(self, start: TimeLaw | np.ndarray | Optimum, target: "_PathRounds") -> TimeLaw | np.ndarray | Optimum:
        """A start for `target`: an optimum as it is when `target` solves the same NLP (the same
        compiled shape: a friction margin is a parameter); otherwise its vector rescaled to the
        other NLP (another model, another solver), without multipliers (the rows differ)."""
        if isinstance(start, TimeLaw):
            return start
        if isinstance(start, Optimum) and target.problem.compiled.shape == self.problem.compiled.shape:
            return start
        w = start.w if isinstance(start, Optimum) else start
        return rescaled_start(self.problem, target.problem, w)

    @property
    def friction_margin(self) -> float | None:
        fr = self.problem.options.friction
        return None if fr is None else fr.margin

    def second_check(self, law: TimeLaw) -> FrictionCheck | None:
        """The dense friction check of every container (None without friction rows)."""
        fr = self.problem.options.friction
        if fr is None:
            return None
        return check_friction(PathMotion(self.problem.path, law), self.problem.tray, self.problem.constants.radius_m, fr)

    def tightened_for(self, check: FrictionCheck) -> "_PathRounds":
        """A friction row broke between nodes: the margin shrunk by the excess (a parameter of the
        compiled problem: nothing is rebuilt but the numbers)."""
        fr = self.problem.options.friction
        margin = tightened_margin(fr, check)
        logger.info("friction %s ratio %.6f > 1 between nodes; re-planning with margin %.6f", check.worst_row,
                    check.worst_ratio, margin)
        return self._rebuilt(replace(self.problem.options, friction=replace(fr, margin=margin)))


def _refine_from(problem: RefinementProblem, guess: TimeLaw | np.ndarray | Optimum, start_name: str, *,
                 solver_fallback: bool = True) -> RefinementResult:
    options = problem.options
    out = run_rounds(_PathRounds(problem, start_name == "guess", solver_fallback), guess, start_name=start_name,
                     verify_model=options.verify_model, max_rounds=options.max_rounds,
                     switch_to_verify_model=options.switch_to_verify_model, first_scale=OCP_LIMIT_MARGIN)
    law = out.plan
    diag = dict(law.diagnostics)
    last = out.problem.problem
    warm = WarmStart(out.optimum.w, out.records[-1].model, last.data.joints, last.options.rk4_substeps,
                     out.optimum.multipliers)
    diag.pop("w_opt")
    diag.pop("multipliers", None)
    diag.update({"rounds": len(out.records), "start": start_name})
    final = TimeLaw(law.breaks_s, law.coeffs, source="ocp", status=law.status, diagnostics=diag)
    return RefinementResult(law=final, verification=out.verification, rounds=len(out.records), friction=out.second,
                            solve_time_s=out.solve_time_s, build_time_s=problem.build_wall_s + (
                                out.problem.problem.build_wall_s if out.problem.problem is not problem else 0.0),
                            history=out.records, warm=warm, build=build_summary(problem))
