"""Point-to-point planning through assigned waypoints or way-volumes (thesis ch. 4, secs. 4.2,
4.3; eqs. 4.1-4.4; eq. 5.7 for the robot).

No path is given: the optimizer shapes the tray's path r(t), theta(t) and its timing together,
through the waypoints r_j (or anywhere inside a sphere or an axis-aligned box around each, the
way-volumes), from rest at r_0 to rest at r_end. The pipeline runs it as the `p2p` stage
(`motion.optimize_path`), started from the refined spline plan.

The problem is composed on the shared OCP layer (`stages.ocp`; a shape's pieces and compiled
library: `stages.ocp.p2p_problem`): one phase per leg between waypoints, each with its own free
duration T_k and n_per_phase equal intervals;
- state z = [r, rd, rdd (3 each), theta, thd, thdd, (x, y, xd, yd) of each constrained container],
  controls u = [d3r/dt3 (3), d3theta/dt3], piecewise constant (`chain`: the exact cubic of
  constant jerk); the sloshing states by Hermite-Simpson collocation (the default: the rows hold
  between the nodes as the check sees them) or `rk4_substeps` classical RK4 steps per interval;
- cost sum(T_k) + k_r h sum |u_r|^2 + k_theta h sum u_theta^2 (4.3a);
- rest at both ends (4.3c, 4.3d); at the end of each inner leg the boundary rows (4.3h):
  r - r_j = 0 (a waypoint), |r - r_j|^2 <= rho_j^2 (a sphere) or |r - r_j| <= h_j per axis (a box),
  r_j and rho_j parameters and the kind in the rows' bounds, so every kind shares one problem;
  |u| <= u_max (4.3g), optional height band (4.3i), tray speed, acceleration, yaw rate and yaw
  acceleration bounds, and (g + r_z'') / g >= lift_ratio_min (below -g the liquid models turn
  unstable and a plan that uses it departs from any check);
- sloshing height <= limit at every node (4.3e); after the stop, the model's free-energy bound on
  the residual (4.3f), as in `stages.refine` (the rows are `stages.slosh_ocp`'s);
- robot scenes: general linear joint rows lb <= A_k kin_k + b_k <= ub per node (`JointRowModel`,
  e.g. joint rates through the inverse tray Jacobian at an IK solution over the limits), A_k and
  b_k parameters given at solve time; the rounds re-linearize them (the second check) while the
  model's check along the motion finds a ratio over 1 (5.7j-k, linearized).
Everything that differs between two scenes of one shape (waypoints, radii, container offsets and
constants, the limit scale, tray limits, the joint rows) is a parameter: the NLP is compiled once
per shape (`optimizer.jit`, the disk cache of `sloshplan.jit`). `plan_point_to_point` runs the
shared rounds (`stages.ocp.rounds.run_rounds`): solve, the continuous-time check of every
container (`stages.verify`), the checker's model once, the limit tightened by limit / peak, and
the joint rows re-linearized until both checks pass.
"""

from __future__ import annotations

import logging
import shutil
import time
from dataclasses import dataclass, field, replace
from typing import Any, Mapping, Protocol, Sequence

import casadi as ca
import numpy as np

from sloshplan.arrays import freeze_fields
from sloshplan.errors import SolverError, VerificationError
from sloshplan.jit import CompileTimeout, keyed_library_path, not_compiled_reason, ocp_jit_wanted
from sloshplan.stages import slosh
from sloshplan.stages.artifacts import SloshLimits, TrayLayout, TrayMotion, TrayState, Verification
from sloshplan.stages.ocp.layout import Layout
from sloshplan.stages.ocp.p2p_problem import (N_KIN, P2pShape, P2pShapeNlp, chain, kin_chain, library_key,
                                              library_nlp, phase, shape_nlp, symbolic_nlp)
from sloshplan.stages.ocp.rounds import RoundRecord, run_rounds
from sloshplan.stages.ocp.solvers import RESUME_PUSH, NlpsolAdapter, Optimum, ipopt_options
from sloshplan.stages.ocp.transcription import TRANSCRIPTIONS, canonical_bounds, constraint_bounds, get_transcription
from sloshplan.stages.verify import verify
from sloshplan.stages.slosh_ocp import OCP_LIMIT_MARGIN, OCP_MODELS, SloshScaling, constants_block, scaling_block

logger = logging.getLogger(__name__)

MIN_PER_PHASE, MAX_PER_PHASE = 10, 50
"""Intervals per leg from a scene: its n_intervals shared by the legs, within these."""
JOINT_SAFETY = 0.98
"""Each joint re-linearization round scales the joint rows' bound by (1 / checked peak ratio) times this."""


@dataclass(frozen=True)
class PointToPointOptions:
    """Options of the point-to-point OCP (defaults: thesis ch. 4 scale, N = 150 in all)."""

    model: str = "NL"
    verify_model: str = "NL"
    n_per_phase: int = 50
    jerk_weight_r: float = 1.0e-6  # k_r (s^5 / m^2 per unit of cost)
    jerk_weight_theta: float = 1.0e-6  # k_theta
    jerk_max_m_s3: float = 200.0  # |d3r/dt3| per component
    jerk_max_rad_s3: float = 500.0  # |d3theta/dt3|
    z_min_m: float | None = None
    z_max_m: float | None = None
    tray_velocity_m_s: float | None = None  # |rd| bound at the nodes
    tray_acceleration_m_s2: float | None = None  # |rdd| bound at the nodes
    yaw_rate_rad_s: float | None = None
    yaw_acceleration_rad_s2: float | None = None
    lift_ratio_min: float | None = 0.5  # (g + r_z'') / g at the nodes: the liquid keeps this much weight
    constrained: tuple[int, ...] | None = None  # default: the tray layout's hull (IC and EC)
    rest_s: float = 3.0
    switch_to_verify_model: bool = True  # a plan failing the check is re-planned with its model
    max_rounds: int = 6
    first_margin: float = OCP_LIMIT_MARGIN  # the first round plans to this fraction of the limits
    max_iterations: int = 2000
    max_wall_time_s: float | None = None  # per solve (IPOPT's max_wall_time)
    tolerance: float = 1.0e-8
    transcription: str = "hermite-simpson"  # or rk4 (multiple shooting, rk4_substeps steps per interval)
    rk4_substeps: int = 1
    warm_barrier: bool = True
    jit: str = "auto"  # the NLP compiled to C per shape (disk cache): auto | on | off (True / False: on / off)

    @classmethod
    def from_scene(cls, scene: Any, n_legs: int) -> "PointToPointOptions":
        """Options from a validated scene (pipeline.scene.Scene) for `n_legs` legs: the scene's
        OCP model, check, tray limits, height band and rounds; n_intervals shared by the legs."""
        opt, lim, m = scene.optimizer, scene.limits, scene.motion
        return cls(model=opt.model, verify_model=scene.slosh.verify_model,
                   n_per_phase=int(np.clip(opt.n_intervals // n_legs, MIN_PER_PHASE, MAX_PER_PHASE)),
                   z_min_m=m.z_min_m, z_max_m=m.z_max_m, tray_velocity_m_s=lim.tray_velocity_m_s,
                   tray_acceleration_m_s2=lim.tray_acceleration_m_s2, yaw_rate_rad_s=lim.yaw_rate_rad_s,
                   yaw_acceleration_rad_s2=lim.yaw_acceleration_rad_s2, rest_s=scene.slosh.rest_s,
                   switch_to_verify_model=opt.switch_to_verify_model, max_rounds=opt.max_rounds,
                   jit=getattr(opt, "jit", "auto"))

    def __post_init__(self) -> None:
        if isinstance(self.jit, bool):
            object.__setattr__(self, "jit", "on" if self.jit else "off")
        if self.model not in OCP_MODELS:
            raise ValueError(f"p2p model: {self.model!r} is not one of {', '.join(OCP_MODELS)}")
        if self.n_per_phase < 4:
            raise ValueError("p2p n_per_phase: at least 4")
        if self.jerk_max_m_s3 <= 0 or self.jerk_max_rad_s3 <= 0:
            raise ValueError("p2p jerk bounds must be > 0")
        if self.transcription not in TRANSCRIPTIONS:
            raise ValueError(f"p2p transcription: {self.transcription!r} is not one of {', '.join(TRANSCRIPTIONS)}")
        if self.jit not in ("auto", "on", "off"):
            raise ValueError(f"p2p jit: {self.jit!r} is not one of auto, on, off")

    @property
    def u_ref(self) -> np.ndarray:
        """The jerk scale of the controls: the bounds (m/s^3, m/s^3, m/s^3, rad/s^3)."""
        return np.array([self.jerk_max_m_s3] * 3 + [self.jerk_max_rad_s3])


@dataclass(frozen=True)
class JerkMotion:
    """Tray motion of piecewise-constant jerk: node states at `t_nodes_s` and the jerk between.

    Implements `TrayMotion` (the checker and the exports take it): rest at the first node before
    t = 0 and at the last node after t_end.
    """

    t_nodes_s: np.ndarray  # (m + 1,)
    kin_nodes: np.ndarray  # (m + 1, 12): r, rd, rdd (m, m/s, m/s^2), theta, thd, thdd (rad...)
    jerk: np.ndarray  # (m, 4): d3r/dt3 (m/s^3), d3theta/dt3 (rad/s^3)
    diagnostics: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        freeze_fields(self, t_nodes_s=(None,), kin_nodes=(None, N_KIN), jerk=(None, 4))
        if self.kin_nodes.shape[0] != self.t_nodes_s.size or self.jerk.shape[0] != self.t_nodes_s.size - 1:
            raise ValueError("JerkMotion: t_nodes_s, kin_nodes and jerk disagree in length")
        if not np.all(np.diff(self.t_nodes_s) > 0):
            raise ValueError("JerkMotion: t_nodes_s must increase")

    @property
    def t_end_s(self) -> float:
        return float(self.t_nodes_s[-1])

    def waypoint_times_s(self) -> np.ndarray:
        """Times at the end of each leg (the waypoints, then the goal)."""
        return np.asarray(self.diagnostics.get("leg_end_times_s", [self.t_end_s]))

    def state(self, t_s: np.ndarray) -> TrayState:
        t = np.clip(np.asarray(t_s, dtype=float), self.t_nodes_s[0], self.t_nodes_s[-1])
        i = np.clip(np.searchsorted(self.t_nodes_s, t, side="right") - 1, 0, self.jerk.shape[0] - 1)
        tau = (t - self.t_nodes_s[i])[:, None]
        z, u = self.kin_nodes[i], self.jerk[i]
        at_rest = ((np.asarray(t_s) < self.t_nodes_s[0]) | (np.asarray(t_s) > self.t_nodes_s[-1]))[:, None]
        r, rd, rdd = chain(z[:, 0:3], z[:, 3:6], z[:, 6:9], u[:, 0:3], tau)
        th, thd, thdd = chain(z[:, 9:10], z[:, 10:11], z[:, 11:12], u[:, 3:4], tau)
        rd, rdd, thd, thdd = (np.where(at_rest, 0.0, x) for x in (rd, rdd, thd, thdd))
        return TrayState(t_s=np.asarray(t_s, float), r_m=r, rd_m_s=rd, rdd_m_s2=rdd, theta_rad=th[:, 0],
                         thd_rad_s=thd[:, 0], thdd_rad_s2=thdd[:, 0])


@dataclass(frozen=True)
class Volumes:
    """Way-volumes around the inner waypoints (thesis sec. 4.3): spheres (`radii_m`, 0 = through
    the point) or axis-aligned boxes (`half_extents_m`, (n_p, 3)), m."""

    radii_m: np.ndarray
    half_extents_m: np.ndarray | None = None

    @classmethod
    def of(cls, n_inner: int, radii_m: Sequence[float] | None = None,
           half_extents_m: np.ndarray | None = None) -> "Volumes":
        radii = np.zeros(n_inner) if radii_m is None else np.asarray(radii_m, dtype=float)
        if radii.shape != (n_inner,) or np.any(radii < 0) or not np.all(np.isfinite(radii)):
            raise ValueError(f"volume_radii_m: {n_inner} radii >= 0 (one per inner waypoint)")
        half = None if half_extents_m is None else np.asarray(half_extents_m, dtype=float)
        if half is not None and (half.shape != (n_inner, 3) or np.any(half < 0) or not np.all(np.isfinite(half))):
            raise ValueError(f"volume_half_extents_m: {n_inner} rows [hx, hy, hz] >= 0")
        return cls(radii, half)

    def spheres(self) -> list[int]:
        """Leg ends (1-based waypoint indices) that end inside a sphere."""
        return [j + 1 for j in range(self.radii_m.size) if self.radii_m[j] > 0]


class JointRowModel(Protocol):
    """The robot's rows of the point-to-point OCP: lb <= A_k kin_k + b_k <= ub with bounds [-1, 1]
    per node k, kin_k the 12 chain states [r, rd, rdd, theta, thd, thdd] of node k (a row for an
    infinite limit has zero A and b)."""

    n_rows: int
    kinds: tuple[str, ...]  # the kinds of limit the rows hold (e.g. position, velocity, acceleration)

    def rows(self, motion: TrayMotion, t_nodes_s: np.ndarray, factor: Sequence[float]
             ) -> tuple[np.ndarray, np.ndarray]:
        """(A (N + 1, n_rows, 12), b (N + 1, n_rows)) linearized on `motion` at the node times,
        the limits of each kind scaled by its `factor` (<= 1: tighter)."""

    def ratios(self, motion: TrayMotion) -> tuple[float, ...]:
        """The largest ratio to a limit along `motion`, one per kind (continuous, at the model's
        check rate)."""


# ---------------------------------------------------------------------------------------------
# A scene's shape and parameters (the problem of a shape: stages.ocp.p2p_problem)
# ---------------------------------------------------------------------------------------------


def p2p_shape(options: PointToPointOptions, n_legs: int, n_containers: int, constants: slosh.SloshConstants,
              n_joint_rows: int) -> P2pShape:
    """The shape of the OCP these options ask for (the key of its compiled problem)."""
    return P2pShape(model=slosh.get_model(options.model).name, transcription=options.transcription, n_legs=n_legs,
                    n_per_phase=options.n_per_phase, n_containers=n_containers,
                    rk4_substeps=options.rk4_substeps if options.transcription == "rk4" else 1,
                    tray_velocity=options.tray_velocity_m_s is not None,
                    tray_acceleration=options.tray_acceleration_m_s2 is not None,
                    yaw_rate=options.yaw_rate_rad_s is not None,
                    yaw_acceleration=options.yaw_acceleration_rad_s2 is not None,
                    lift_ratio=options.lift_ratio_min is not None, n_joint_rows=int(n_joint_rows),
                    nl_w=int(constants.w))


def shared_params(shape: P2pShape, options: PointToPointOptions, offsets_m: np.ndarray, c: slosh.SloshConstants,
                  sc: SloshScaling) -> np.ndarray:
    """The shared parameter vector P of one scene (eta_scale 1)."""
    u_ref = options.u_ref
    weights = np.array([options.jerk_weight_r] * 3 + [options.jerk_weight_theta])
    lims = (options.tray_velocity_m_s, options.tray_acceleration_m_s2, options.yaw_rate_rad_s,
            options.yaw_acceleration_rad_s2)
    return shape.params.pack({
        "eta_scale": 1.0, "jerk_coef": weights * u_ref**2, "u_ref": u_ref,
        "offsets": np.asarray(offsets_m, float).ravel(),
        "constants": constants_block(c), "scaling": scaling_block(sc),
        "tray_limits": [1.0 if v is None else v for v in lims],
        "lift_ratio": 0.0 if options.lift_ratio_min is None else options.lift_ratio_min,
    })


# ---------------------------------------------------------------------------------------------
# Compiled once per shape (stages.ocp.p2p_problem): kept in this process' memory
# ---------------------------------------------------------------------------------------------


def _jit_enabled(options: PointToPointOptions) -> bool:
    """Compile? options.jit on/off, or auto: on unless SLOSHPLAN_OCP_JIT=0 (tests use the VM); and a C compiler."""
    return ocp_jit_wanted(options.jit) and shutil.which("gcc") is not None


_NLPS: dict[tuple[P2pShape, bool], P2pShapeNlp] = {}
_SOLVERS: dict[tuple[Any, ...], Any] = {}


def clear_compiled() -> None:
    """Forget every problem this process built or loaded (as a new process would start)."""
    _NLPS.clear()
    _SOLVERS.clear()


def _shape_nlp(shape: P2pShape, options: PointToPointOptions) -> tuple[P2pShapeNlp, bool]:
    """The shape's NLP, once per process (compiled when options.jit allows, else the VM); whether
    it was already in memory."""
    jit = _jit_enabled(options)
    nlp = _NLPS.get((shape, jit))
    fallback = nlp is not None and jit and "jit_error" in nlp.diagnostics
    if fallback and keyed_library_path(*library_key(shape)).exists():
        try:  # a background compile has put the library in place since
            nlp = _NLPS[(shape, jit)] = library_nlp(shape, nlp.phase, nlp.rollout, {})
            return nlp, False
        except RuntimeError:
            pass
    if nlp is not None:
        return nlp, True
    ph, rollout = phase(shape)
    nlp, built = None, {}
    if jit:
        try:
            nlp = library_nlp(shape, ph, rollout, built)
        except RuntimeError as exc:
            logger.log(logging.INFO if isinstance(exc, CompileTimeout) else logging.WARNING,
                       "point-to-point OCP not compiled (%s); using the CasADi virtual machine", exc)
            nlp = P2pShapeNlp(shape, ph, None, built.get("nlp") or symbolic_nlp(shape, ph), rollout,
                            {"compiled": False, "virtual_machine": True, "jit_error": str(exc),
                             "jit_reason": not_compiled_reason(exc)})
    if nlp is None:
        nlp = P2pShapeNlp(shape, ph, None, symbolic_nlp(shape, ph), rollout,
                        {"compiled": False, "virtual_machine": True})
    _NLPS[(shape, jit)] = nlp
    return nlp, False


def _nlpsol(nlp: P2pShapeNlp, options: PointToPointOptions, resume: bool = False) -> Any:
    """An IPOPT nlpsol of the shape's NLP with these options (cached: nothing is generated);
    `resume`: the solver of rounds that start from an optimum and its multipliers."""
    key = (nlp.shape, nlp.library, options.max_iterations, options.tolerance, options.warm_barrier,
           options.max_wall_time_s, resume)
    if key in _SOLVERS:
        return _SOLVERS[key]
    opts = ipopt_options(options.max_iterations, options.tolerance, options.warm_barrier, options.max_wall_time_s,
                         RESUME_PUSH if resume else None)
    if nlp.library is not None:
        function = ca.nlpsol("p2p", "ipopt", nlp.library, opts)
    else:
        fn = nlp.nlp
        w, p = ca.MX.sym("w", fn.lbx.size), ca.MX.sym("p", nlp.phase.n_nlp_params)
        f, g = fn.get("nlp")(w, p)
        opts.update({"jac_g": fn.get("nlp_jac_g"), "hess_lag": fn.get("nlp_hess_l")})
        function = ca.nlpsol("p2p", "ipopt", {"x": w, "f": f, "g": g, "p": p}, opts)
    _SOLVERS[key] = function
    return function


# ---------------------------------------------------------------------------------------------
# The problem: a compiled shape and one scene's numbers
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PointToPointProblem:
    """A point-to-point OCP ready to solve: the shape's solver and this scene's numbers."""

    waypoints_m: np.ndarray  # (n_p + 2, 3): start, waypoints, goal
    theta_rad: tuple[float, float]
    tray: TrayLayout
    constants: slosh.SloshConstants
    limits: SloshLimits
    options: PointToPointOptions
    constrained: tuple[int, ...]
    shape: P2pShape
    adapter: NlpsolAdapter
    resume_adapter: NlpsolAdapter  # the same NLP, solved from an optimum and its multipliers (RESUME_PUSH)
    rollout: Any
    shared: np.ndarray  # P at eta_scale 1
    ends: np.ndarray  # (4, n_legs - 1): [r_j, rho_j] per inner leg end
    scaling: SloshScaling
    volumes: "Volumes"
    build_wall_s: float
    build_diagnostics: Mapping[str, Any] = field(default_factory=dict)

    @property
    def layout(self) -> Layout:
        return self.shape.layout

    @property
    def n_legs(self) -> int:
        return self.shape.n_legs

    @property
    def n_states(self) -> int:
        return self.shape.nx

    @property
    def n_intervals(self) -> int:
        return self.shape.n_intervals

    @property
    def rho_ref_m(self) -> float:
        return self.scaling.rho_ref_m

    @property
    def solver(self) -> Any:
        return self.adapter.function

    def params(self, eta_scale: float = 1.0, joint_rows: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """The NLP's parameter vector [P, leg ends, joint rows per node] at this limit scale."""
        P = self.shared.copy()
        P[0] = eta_scale
        m, N = self.shape.n_joint_rows, self.n_intervals
        parts = [P, self.ends.ravel(order="F")]
        if m:
            if joint_rows is None:
                raise ValueError(f"joint_rows: (A ({N + 1}, {m}, 12), b ({N + 1}, {m})) needed ({m} joint rows)")
            A, b = (np.asarray(x, float) for x in joint_rows)
            if A.shape != (N + 1, m, N_KIN) or b.shape != (N + 1, m):
                raise ValueError(f"joint_rows: A {A.shape} / b {b.shape} for ({N + 1}, {m}, 12) / ({N + 1}, {m})")
            K = np.concatenate([np.transpose(A, (0, 2, 1)).reshape(N + 1, -1), b], axis=1)  # A column-major
            parts.append(K.ravel())
        return np.concatenate(parts)


def _state_bounds(pts: np.ndarray, theta_rad: tuple[float, float], options: PointToPointOptions,
                  shape: P2pShape) -> tuple[np.ndarray, np.ndarray]:
    """Bounds of the node states (nx, N + 1): rest at both ends at the start and the goal, the
    height band (the inner leg ends are boundary rows)."""
    nx, N = shape.nx, shape.n_intervals
    lbX, ubX = -np.inf * np.ones((nx, N + 1)), np.inf * np.ones((nx, N + 1))
    if options.z_min_m is not None:
        lbX[2, :] = options.z_min_m
    if options.z_max_m is not None:
        ubX[2, :] = options.z_max_m
    for k in (0, N):  # rest at both ends: pose given, derivatives 0 (sloshing at rest at t = 0)
        lbX[3:9, k] = ubX[3:9, k] = 0.0
        lbX[10:12, k] = ubX[10:12, k] = 0.0
    lbX[9, 0] = ubX[9, 0] = theta_rad[0]
    lbX[9, N] = ubX[9, N] = theta_rad[1]
    lbX[N_KIN:, 0] = ubX[N_KIN:, 0] = 0.0
    lbX[0:3, 0] = ubX[0:3, 0] = pts[0]
    lbX[0:3, N] = ubX[0:3, N] = pts[-1]
    return lbX, ubX


def _leg_end_rows(pts: np.ndarray, volumes: "Volumes") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(q (4, n_ends), lbB, ubB (4, n_ends)) of the inner leg ends: a waypoint (r - r_j = 0), a
    sphere (|r - r_j|^2 / rho_j^2 <= 1) or a box (|r - r_j| <= h_j per axis)."""
    n_ends = pts.shape[0] - 2
    q = np.vstack([pts[1:-1].T, np.ones((1, n_ends))])
    lbB, ubB = -np.inf * np.ones((4, n_ends)), np.inf * np.ones((4, n_ends))
    for e in range(n_ends):
        if volumes.radii_m[e] > 0:
            q[3, e] = volumes.radii_m[e]
            ubB[3, e] = 1.0
        elif volumes.half_extents_m is not None:
            lbB[0:3, e], ubB[0:3, e] = -volumes.half_extents_m[e], volumes.half_extents_m[e]
        else:
            lbB[0:3, e] = ubB[0:3, e] = 0.0
    return q, lbB, ubB


def build_point_to_point(waypoints_m: np.ndarray, theta_rad: tuple[float, float], tray: TrayLayout,
                         constants: slosh.SloshConstants, limits: SloshLimits,
                         options: PointToPointOptions,
                         volume_radii_m: Sequence[float] | None = None,
                         volume_half_extents_m: np.ndarray | None = None, *,
                         n_joint_rows: int = 0) -> PointToPointProblem:
    """The OCP (no solving) through `waypoints_m` = [start, r_1 .. r_np, goal] (m): its shape's
    solver (built, loaded or compiled once per shape and process) and this scene's numbers.

    `volume_radii_m` (one per inner waypoint, m): way-volumes (thesis sec. 4.3), the leg ends
    anywhere within that distance of its waypoint (0: exactly through it).
    `volume_half_extents_m` ((n_p, 3), m): axis-aligned boxes around the waypoints instead.
    `n_joint_rows` > 0: that many linear joint rows per node (`JointRowModel`), given at solve time.
    """
    t0 = time.perf_counter()
    pts = np.asarray(waypoints_m, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] < 2:
        raise ValueError("waypoints_m: (n, 3) with n >= 2 (start, ..., goal)")
    volumes = Volumes.of(pts.shape[0] - 2, volume_radii_m, volume_half_extents_m)
    constrained = tuple(options.constrained) if options.constrained is not None else tray.outermost_indices()
    if any(i < 0 or i >= tray.count for i in constrained):
        raise ValueError(f"constrained containers {constrained} outside 0..{tray.count - 1}")
    shape = p2p_shape(options, pts.shape[0] - 1, len(constrained), constants, n_joint_rows)
    sc = SloshScaling.of(slosh.get_model(options.model), constants, limits)
    shared = shared_params(shape, options, np.asarray(tray.offsets_m)[list(constrained)], constants, sc)
    nlp, in_memory = _shape_nlp(shape, options)
    q, lbB, ubB = _leg_end_rows(pts, volumes)
    strategy = get_transcription(shape.transcription)
    lbg, ubg = constraint_bounds(nlp.phase, strategy, lbB if shape.n_legs > 1 else None,
                                 ubB if shape.n_legs > 1 else None)
    lbx, ubx = canonical_bounds(nlp.phase, strategy.n_mid(nlp.phase), *_state_bounds(pts, theta_rad, options, shape))
    adapter = NlpsolAdapter("ipopt", _nlpsol(nlp, options), lbx, ubx, lbg, ubg)
    resume = NlpsolAdapter("ipopt", _nlpsol(nlp, options, resume=True), lbx, ubx, lbg, ubg)
    wall = time.perf_counter() - t0
    diag = {"build_wall_s": wall, "in_memory": in_memory, **nlp.diagnostics}
    if in_memory:
        diag["jit_cache_hit"] = True
    logger.debug("point-to-point OCP: %d variables, %d constraints in %.3f s (%s)", lbx.size, lbg.size, wall,
                 "in memory" if in_memory else "built")
    return PointToPointProblem(pts, (float(theta_rad[0]), float(theta_rad[1])), tray, constants, limits, options,
                               constrained, shape, adapter, resume, nlp.rollout, shared, q, sc, volumes, wall, diag)


def _leg_end_times(problem: PointToPointProblem, motion: TrayMotion, n_dense: int = 4001) -> np.ndarray:
    """When `motion` comes closest to each waypoint (in order), then its end: the legs' ends (s)."""
    t = np.linspace(0.0, motion.t_end_s, n_dense)
    r = motion.state(t).r_m
    ends, start = [], 0
    for j in range(1, problem.n_legs):
        d = np.linalg.norm(r[start:] - problem.waypoints_m[j], axis=1)
        start += int(np.argmin(d))
        ends.append(t[start])
    ends.append(motion.t_end_s)
    return np.maximum.accumulate(np.asarray(ends) + 1e-6 * np.arange(len(ends)))


def node_times(problem: PointToPointProblem, motion: TrayMotion) -> np.ndarray:
    """The NLP's node times for `motion`: its own nodes for a solution, the start's split otherwise (s)."""
    if isinstance(motion, JerkMotion) and motion.t_nodes_s.size == problem.n_intervals + 1:
        return np.asarray(motion.t_nodes_s)
    M, ends = problem.options.n_per_phase, _leg_end_times(problem, motion)
    starts = np.concatenate([[0.0], ends[:-1]])
    return np.concatenate([np.linspace(a, b, M + 1)[:-1] for a, b in zip(starts, ends)] + [[ends[-1]]])


def initial_vector(problem: PointToPointProblem, motion: TrayMotion) -> np.ndarray:
    """An NLP start from any tray motion through (near) the waypoints: its node states on each
    leg's grid, its jerk, the model's sloshing response to it (midpoints: the node average)."""
    nc = len(problem.constrained)
    t_nodes = node_times(problem, motion)
    ends = t_nodes[problem.options.n_per_phase::problem.options.n_per_phase]
    st = motion.state(t_nodes)
    kin = np.column_stack([st.r_m, st.rd_m_s, st.rdd_m_s2, st.theta_rad, st.thd_rad_s, st.thdd_rad_s2])
    h = np.diff(t_nodes)
    jerk = np.column_stack([np.diff(kin[:, 6:9], axis=0), np.diff(kin[:, 11])]) / h[:, None]
    uh = np.clip(jerk / problem.options.u_ref, -1.0, 1.0)
    zs = np.asarray(problem.rollout(np.zeros(4 * nc), np.vstack([kin[:-1].T, uh.T, h[None, :]]), problem.shared))
    X = np.vstack([kin.T, np.hstack([np.zeros((4 * nc, 1)), zs])])
    lay = problem.layout
    return lay.pack(np.diff(np.concatenate([[0.0], ends])), X, uh.T, lay.midpoint_average(X))


def motion_of(problem: PointToPointProblem, w: np.ndarray) -> JerkMotion:
    """The tray motion of a canonical vector."""
    T, X, U, _ = problem.layout.unpack(w)
    T = np.atleast_1d(T)
    M = problem.options.n_per_phase
    t_nodes = np.concatenate([[0.0], np.cumsum(np.repeat(T / M, M))])
    return JerkMotion(t_nodes, X[:N_KIN].T, (U * problem.options.u_ref[:, None]).T,
                      diagnostics={"leg_durations_s": T.tolist(), "leg_end_times_s": np.cumsum(T).tolist()})


def solve_point_to_point(problem: PointToPointProblem, start: TrayMotion | np.ndarray | Optimum, *,
                         eta_scale: float = 1.0, joint_rows: tuple[np.ndarray, np.ndarray] | None = None
                         ) -> tuple[JerkMotion, Optimum]:
    """Solve from a tray motion, a canonical vector, or an optimum of this problem's NLP (with its
    multipliers where known; resumed with RESUME_PUSH); the motion and the optimum it ends at.

    Raises SolverError with IPOPT's status when it does not succeed.
    """
    params = problem.params(eta_scale, joint_rows)
    adapter, multipliers = problem.adapter, None
    if isinstance(start, Optimum):
        adapter, w0, multipliers = problem.resume_adapter, np.asarray(start.w), start.multipliers
    else:
        w0 = np.asarray(start, float) if isinstance(start, np.ndarray) else initial_vector(problem, start)
    try:
        out = adapter.solve(w0, params, multipliers)
    except RuntimeError as exc:  # CasADi reports evaluation errors (NaN in a derivative, ...) this way
        raise SolverError("the point-to-point OCP stopped with an evaluation error", solver="ipopt",
                          status=str(exc).strip().splitlines()[-1][:200]) from None
    if not out.success:
        raise SolverError("the point-to-point OCP did not converge", solver=out.solver, status=out.status,
                          iterations=out.iterations)
    motion = motion_of(problem, np.asarray(out.w))
    diag = dict(motion.diagnostics, status=out.status, iterations=out.iterations, solve_time_s=out.wall_s,
                eta_scale=eta_scale, model=problem.options.model, transcription=problem.shape.transcription,
                solver=out.solver)
    return replace(motion, diagnostics=diag), Optimum(out.w, out.multipliers)


# ---------------------------------------------------------------------------------------------
# The rounds: the shared loop of stages.ocp.rounds
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class JointRowCheck:
    """The joint rows' continuous check of one plan (the rounds' second check)."""

    ratios: tuple[float, ...]  # per kind of limit (JointRowModel.kinds)
    kinds: tuple[str, ...]
    motion: Any
    factor: tuple[float, ...]
    name: str = "joints"

    @property
    def worst_ratio(self) -> float:
        return max(self.ratios)

    @property
    def worst_row(self) -> str:
        return f"joint {self.kinds[int(np.argmax(self.ratios))]} ratio"

    @property
    def passed(self) -> bool:
        return self.worst_ratio <= 1.0

    def tightened(self) -> tuple[float, ...]:
        """The factors of the next round: a kind over its limit scaled by JOINT_SAFETY / ratio,
        the others kept (tightening a joint range that holds would only cost time)."""
        return tuple(f * JOINT_SAFETY / r if r > 1.0 else f for f, r in zip(self.factor, self.ratios))

    def summary(self) -> dict[str, Any]:
        return {"worst_ratio": self.worst_ratio, "ratios": dict(zip(self.kinds, self.ratios)),
                "factor": dict(zip(self.kinds, self.factor))}


@dataclass(frozen=True)
class _P2pRounds:
    """The point-to-point OCP as the rounds loop sees it (stages.ocp.rounds.RoundsProblem)."""

    problem: PointToPointProblem
    joint_model: JointRowModel | None = None
    factor: tuple[float, ...] = ()  # per kind of joint limit (JointRowModel.kinds)
    joint_rows: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def model_name(self) -> str:
        return self.problem.options.model

    @property
    def solver_name(self) -> str:
        return "ipopt"

    @property
    def second_margin(self) -> float | None:
        return None if self.joint_model is None else min(self.factor)

    def solve(self, start: Any, eta_scale: float) -> tuple[JerkMotion, Optimum, dict[str, Any]]:
        motion, optimum = solve_point_to_point(self.problem, start, eta_scale=eta_scale, joint_rows=self.joint_rows)
        d = motion.diagnostics
        return motion, optimum, {"solver": d["solver"], "status": d["status"], "iterations": d["iterations"],
                                 "solve_time_s": d["solve_time_s"]}

    def check(self, motion: JerkMotion) -> Verification:
        p = self.problem
        return verify(motion, p.tray, p.constants, p.limits, model=p.options.verify_model, rest_s=p.options.rest_s)

    def with_model(self, model: str) -> "_P2pRounds":
        p = self.problem
        problem = build_point_to_point(p.waypoints_m, p.theta_rad, p.tray, p.constants, p.limits,
                                       replace(p.options, model=model), p.volumes.radii_m, p.volumes.half_extents_m,
                                       n_joint_rows=p.shape.n_joint_rows)
        return replace(self, problem=problem)

    def with_fallback_solver(self) -> None:
        return None

    def second_check(self, motion: JerkMotion) -> JointRowCheck | None:
        if self.joint_model is None:
            return None
        ratios = tuple(float(r) for r in self.joint_model.ratios(motion))
        return JointRowCheck(ratios, tuple(self.joint_model.kinds), motion, self.factor)

    def tightened_for(self, check: JointRowCheck) -> "_P2pRounds":
        """A joint limit broke along the motion: its rows re-linearized on that motion under a bound
        scaled by JOINT_SAFETY / ratio (parameters: nothing is rebuilt)."""
        factor = check.tightened()
        logger.info("%s %.4f > 1 along the motion; re-linearizing the joint rows (factors %s)",
                    check.worst_row, check.worst_ratio, np.round(factor, 4).tolist())
        rows = self.joint_model.rows(check.motion, node_times(self.problem, check.motion), factor)
        return replace(self, factor=factor, joint_rows=rows)

    def carry(self, start: Any, target: "_P2pRounds") -> Any:
        """A start for `target`: an optimum as it is when `target` solves the same NLP (re-linearized
        joint rows are parameters); otherwise its vector carried over to another model's layout, to
        resume from without multipliers (the switch round: 152 -> 131 iterations over the five
        bench plans that switch, Trajectory 2 through waypoints (6 containers) 40 -> 33)."""
        if isinstance(start, Optimum) and target.problem is self.problem:
            return start
        if isinstance(start, Optimum):
            start = np.asarray(start.w)
        if not isinstance(start, np.ndarray):
            return start
        ratio = self.problem.rho_ref_m / target.problem.rho_ref_m
        return Optimum(target.problem.layout.carry_over(np.asarray(start, float), self.problem.layout, ratio))


P2P_REPLAN_MAX_ITERATIONS = 40
"""A re-plan from the previous plan's optimum stops a solve after this many IPOPT iterations, about
what a first round from the spline plan takes (goals moved 1-30 cm: 7-23 iterations in the first
round from the previous optimum, 29-52 from the spline plan); past it, or when its rounds fail,
the moved problem is planned from its start motion, as a first plan is."""


@dataclass(frozen=True)
class P2pWarmStart:
    """A point-to-point plan as the start of a re-plan of its shape (a waypoint moved): the last
    round's optimum (vector and multipliers) and model. Not its limit scale nor its joint-row
    factors: a re-plan's first round plans to the first margin and the joint limits themselves, as a
    first plan does, and tightens from there (the previous geometry's scale cost up to 0.8 % of
    t_end 15-30 cm away)."""

    optimum: Optimum
    model: str


@dataclass(frozen=True)
class PointToPointResult:
    """The verified point-to-point motion, its NL check, and how it was reached."""

    motion: JerkMotion
    verification: Verification
    rounds: int
    solve_time_s: float
    history: tuple[RoundRecord, ...]
    build: Mapping[str, Any] = field(default_factory=dict)
    warm: P2pWarmStart | None = None  # the last round's optimum (a start for a re-plan)


def plan_point_to_point(waypoints_m: np.ndarray, theta_rad: tuple[float, float], tray: TrayLayout,
                        constants: slosh.SloshConstants, limits: SloshLimits, options: PointToPointOptions,
                        *, start: TrayMotion, volume_radii_m: Sequence[float] | None = None,
                        volume_half_extents_m: np.ndarray | None = None,
                        joint_rows: JointRowModel | None = None, warm: P2pWarmStart | None = None
                        ) -> PointToPointResult:
    """Shortest motion through the waypoints (or their way-volumes: spheres `volume_radii_m` or
    boxes `volume_half_extents_m`) whose checked sloshing meets the limits (all containers), from
    `start` (any tray motion through the waypoints, e.g. a path plan). With `joint_rows` (robot
    scenes) its rows are linearized on the start, then re-linearized while its check fails. With
    `warm` (a plan of this shape before a waypoint moved) it starts from that plan's optimum and
    multipliers, with its model, and from `start` only when that fails; it ends where a plan from
    `start` ends (the same rounds, fewer iterations).
    Raises VerificationError after `options.max_rounds` rounds, SolverError when a round fails."""
    m = 0 if joint_rows is None else int(joint_rows.n_rows)

    def build(opts: PointToPointOptions) -> PointToPointProblem:
        return build_point_to_point(waypoints_m, theta_rad, tray, constants, limits, opts, volume_radii_m,
                                    volume_half_extents_m, n_joint_rows=m)

    if warm is not None:
        capped = min(options.max_iterations, P2P_REPLAN_MAX_ITERATIONS)
        resumed = _resumed(build(replace(options, model=warm.model, max_iterations=capped)), joint_rows, warm)
        if resumed is not None:
            return resumed
    return _planned(build(options), joint_rows, start, start, "start motion")


def _resumed(problem: PointToPointProblem, joint_rows: JointRowModel | None, warm: P2pWarmStart
             ) -> PointToPointResult | None:
    """The plan of `problem` from `warm` (joint rows linearized on its motion), or None when its
    layout is another or its rounds fail (logged)."""
    if not warm.optimum.fits(problem.layout.size, problem.adapter.lbg.size):
        logger.info("the previous point-to-point plan has another layout; starting from the start motion")
        return None
    try:
        return _planned(problem, joint_rows, motion_of(problem, np.asarray(warm.optimum.w)), warm.optimum,
                        "previous plan")
    except (SolverError, VerificationError) as exc:
        logger.info("the point-to-point re-plan from the previous plan failed (%s); from the start motion",
                    exc.one_line())
        return None


def _planned(problem: PointToPointProblem, joint_rows: JointRowModel | None, rows_on: TrayMotion,
             start: TrayMotion | Optimum, start_name: str) -> PointToPointResult:
    """The rounds from `start` (the first at options.first_margin of the limits), the joint rows
    (if any) linearized on `rows_on` at the joint limits; the result with its warm start."""
    opts = problem.options
    factor = () if joint_rows is None else (1.0,) * len(joint_rows.kinds)
    rows = None if joint_rows is None else joint_rows.rows(rows_on, node_times(problem, rows_on), factor)
    out = run_rounds(_P2pRounds(problem, joint_rows, factor, rows), start, start_name=start_name,
                     verify_model=opts.verify_model, max_rounds=opts.max_rounds,
                     switch_to_verify_model=opts.switch_to_verify_model, first_scale=opts.first_margin)
    last: _P2pRounds = out.problem
    warm = P2pWarmStart(out.optimum, last.problem.options.model)
    build = {"p2p_build_wall_s": problem.build_wall_s, **{f"p2p_{k}": v for k, v in problem.build_diagnostics.items()}}
    return PointToPointResult(out.plan, out.verification, len(out.records), out.solve_time_s, out.records, build,
                              warm)


def bang_bang_time_s(distance_m: float, jerk_max_m_s3: float) -> float:
    """Rest-to-rest time of a straight move under a jerk bound alone: (32 d / J)^(1/3) (s)."""
    return (32.0 * distance_m / jerk_max_m_s3) ** (1.0 / 3.0)


__all__ = ["PointToPointOptions", "Volumes", "JointRowModel", "JointRowCheck", "PointToPointProblem",
           "PointToPointResult", "P2pWarmStart", "P2P_REPLAN_MAX_ITERATIONS", "JerkMotion", "P2pShape", "chain",
           "kin_chain", "build_point_to_point", "solve_point_to_point", "plan_point_to_point", "initial_vector",
           "node_times", "motion_of", "clear_compiled", "bang_bang_time_s", "shape_nlp"]
