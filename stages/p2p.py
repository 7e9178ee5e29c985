"""Point-to-point planning through assigned waypoints or way-volumes (thesis ch. 4, secs. 4.2,
4.3; eqs. 4.1-4.4; eq. 5.7 for the robot).

No path is given: the optimizer shapes the tray's path r(t), theta(t) and its timing together,
through the waypoints r_j (or anywhere inside a sphere or an axis-aligned box around each, the
way-volumes), from rest at r_0 to rest at r_end. The pipeline runs it as the `p2p` stage
(`motion.optimize_path`), started from the refined spline plan.

Formulation (one phase per leg between waypoints, each with its own free duration T_k and
n_per_phase equal intervals; IPOPT):
- state z = [r, rd, rdd (3 each), theta, thd, thdd, (x, y, xd, yd) of each constrained container],
  control u = [d3r/dt3 (3), d3theta/dt3], piecewise constant; the kinematic chain is the exact
  cubic of constant jerk, the sloshing states `rk4_substeps` classical RK4 steps of the model in
  `stages.slosh` per interval (`_transcription`; optionally compiled to C with its derivatives);
- cost sum(T_k) + k_r h sum |u_r|^2 + k_theta h sum u_theta^2 (4.3a);
- rest at both ends (4.3c, 4.3d), r = r_j at the end of leg j (4.3h; a sphere: |r - r_j| <= rho_j,
  a box: |r - r_j| <= h_j per axis), |u| <= u_max (4.3g), optional height band (4.3i), tray speed,
  acceleration, yaw rate and yaw acceleration bounds, and (g + r_z'') / g >= lift_ratio_min: below
  -g the liquid models turn unstable and a plan that uses it departs from any check (`_node_rows`);
- sloshing height <= limit at every node (4.3e); after the stop, the model's free-energy bound on
  the residual (4.3f), as in `stages.refine` (the rows are `stages.slosh_ocp`'s);
- robot scenes (`n_joints` > 0): joint rates |A_k [rd; thd]| <= 1 at every node, A_k the inverse
  tray Jacobian at an IK solution of node k (tray upright) over the joint velocity limits, given
  at solve time and re-linearized by `run_rounds` while the check along the motion finds a rate
  over its limit (5.7j-k, linearized).
`plan_point_to_point` builds and runs the rounds (`run_rounds`): solve, the continuous-time check
of every container (`stages.verify`), the checker's model once, then the limit tightened by
limit / peak until the check passes.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from sloshplan.arrays import freeze_fields
from sloshplan.errors import SolverError, VerificationError
from sloshplan.stages import slosh
from sloshplan.stages.artifacts import SloshLimits, TrayLayout, TrayMotion, TrayState, Verification
from sloshplan.stages.slosh_ocp import (OCP_LIMIT_MARGIN, OCP_MODELS, TIGHTEN_SAFETY, SloshScaling, height_rows,
                                        residual_rows, scaled_rhs, tightening)

logger = logging.getLogger(__name__)

ROLLOUT_SUBSTEPS = 4
"""RK4 sub-steps per interval when the start's sloshing states are simulated."""
N_KIN = 12  # r, rd, rdd, theta, thd, thdd
WARM_MU_INIT, WARM_MULT_PUSH = 1.0e-4, 0.1
"""IPOPT's barrier start and bound push from a warm start (as in stages.refine)."""
MIN_PER_PHASE, MAX_PER_PHASE = 10, 50
"""Intervals per leg from a scene: its n_intervals shared by the legs, within these."""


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
    n_joints: int = 0  # > 0: joint-rate rows |A_k [rd; thd]| <= 1 per node, A_k given at solve time
    max_iterations: int = 2000
    max_wall_time_s: float | None = None  # per solve (IPOPT's max_wall_time)
    tolerance: float = 1.0e-8
    rk4_substeps: int = 1  # RK4 steps of the sloshing states per interval
    expand: bool = False  # the NLP in CasADi's SX: about as fast per iteration, 25x slower to build (Path 2)
    warm_barrier: bool = True
    jit: bool = False  # the interval function and its derivatives compiled to C (needs gcc; cached on disk;
    # the first compile of a model and container size takes a minute or more, later builds reuse it)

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
                   jit=getattr(opt, "jit", "auto") == "on")

    def __post_init__(self) -> None:
        if self.model not in OCP_MODELS:
            raise ValueError(f"p2p model: {self.model!r} is not one of {', '.join(OCP_MODELS)}")
        if self.n_per_phase < 4:
            raise ValueError("p2p n_per_phase: at least 4")
        if self.jerk_max_m_s3 <= 0 or self.jerk_max_rad_s3 <= 0:
            raise ValueError("p2p jerk bounds must be > 0")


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
        at_rest = (np.asarray(t_s) < self.t_nodes_s[0]) | (np.asarray(t_s) > self.t_nodes_s[-1])

        def chain(p, v, a, j):
            pos = p + v * tau + a * tau**2 / 2 + j * tau**3 / 6
            vel = v + a * tau + j * tau**2 / 2
            acc = a + j * tau
            return pos, np.where(at_rest[:, None], 0.0, vel), np.where(at_rest[:, None], 0.0, acc)

        r, rd, rdd = chain(z[:, 0:3], z[:, 3:6], z[:, 6:9], u[:, 0:3])
        th, thd, thdd = chain(z[:, 9:10], z[:, 10:11], z[:, 11:12], u[:, 3:4])
        return TrayState(t_s=np.asarray(t_s, float), r_m=r, rd_m_s=rd, rdd_m_s2=rdd, theta_rad=th[:, 0],
                         thd_rad_s=thd[:, 0], thdd_rad_s2=thdd[:, 0])


@dataclass(frozen=True)
class PointToPointProblem:
    """A built point-to-point OCP: the solver, its bounds, the layout and the scaling."""

    waypoints_m: np.ndarray  # (n_p + 2, 3): start, waypoints, goal
    theta_rad: tuple[float, float]
    tray: TrayLayout
    constants: slosh.SloshConstants
    limits: SloshLimits
    options: PointToPointOptions
    constrained: tuple[int, ...]
    solver: Any
    rollout: Any
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    rho_ref_m: float
    build_wall_s: float
    volumes: Any = None  # Volumes

    @property
    def n_legs(self) -> int:
        return self.waypoints_m.shape[0] - 1

    @property
    def n_states(self) -> int:
        return N_KIN + 4 * len(self.constrained)

    @property
    def n_intervals(self) -> int:
        return self.n_legs * self.options.n_per_phase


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


def _chain(z: Any, u: Any, tau: Any) -> tuple[list[Any], list[Any], list[Any], Any, Any, Any]:
    """The exact constant-jerk cubic from node state z over tau (CasADi expressions)."""
    r = [z[k] + z[3 + k] * tau + z[6 + k] * tau**2 / 2 + u[k] * tau**3 / 6 for k in range(3)]
    rd = [z[3 + k] + z[6 + k] * tau + u[k] * tau**2 / 2 for k in range(3)]
    rdd = [z[6 + k] + u[k] * tau for k in range(3)]
    th = z[9] + z[10] * tau + z[11] * tau**2 / 2 + u[3] * tau**3 / 6
    thd = z[10] + z[11] * tau + u[3] * tau**2 / 2
    thdd = z[11] + u[3] * tau
    return r, rd, rdd, th, thd, thdd


def _transcription(model: slosh.SloshModel, c: slosh.SloshConstants, scaling: SloshScaling, offsets: np.ndarray,
                   u_ref: np.ndarray, substeps: int, n_intervals: int, jit: bool = False) -> tuple[Any, Any]:
    """(step(z, u_scaled, h) -> next node state, rollout mapaccum of the sloshing states): the
    kinematics exactly, the sloshing states by `substeps` classical RK4 steps per interval."""
    import casadi as ca

    nc = offsets.shape[0]
    z, uh, h = ca.SX.sym("z", N_KIN + 4 * nc), ca.SX.sym("u", 4), ca.SX.sym("h")
    off = ca.SX.sym("offsets", 2 * nc)  # an input, so one compiled step serves every row of the same containers
    u = uh * u_ref

    def slosh_rhs(zs: Any, tau: Any) -> Any:
        _, _, rdd, th, thd, thdd = _chain(z, u, tau)
        exc = [slosh.container_acceleration(off[2 * i], off[2 * i + 1], rdd, th, thd, thdd, ops=slosh.CASADI)
               + (th, thd, thdd) for i in range(nc)]
        return ca.vertcat(*scaled_rhs(model, c, scaling, zs, exc))

    def rk4(n_sub: int) -> Any:
        zs, hs = z[N_KIN:], h / n_sub
        for j in range(n_sub):
            ta = j * hs
            k1 = slosh_rhs(zs, ta)
            k2 = slosh_rhs(zs + hs / 2 * k1, ta + hs / 2)
            k3 = slosh_rhs(zs + hs / 2 * k2, ta + hs / 2)
            k4 = slosh_rhs(zs + hs * k3, ta + hs)
            zs = zs + hs / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return zs

    r1, rd1, rdd1, th1, thd1, thdd1 = _chain(z, u, h)
    step = ca.Function("p2p_step", [z, uh, h, off], [ca.vertcat(*r1, *rd1, *rdd1, th1, thd1, thdd1, rk4(substeps))])
    if jit:
        step = _compiled_step(step)
    off_dm = ca.DM(np.asarray(offsets, dtype=float).ravel())
    zm, um, hm = ca.MX.sym("z", z.numel()), ca.MX.sym("u", 4), ca.MX.sym("h")
    interval = ca.Function("p2p_interval", [zm, um, hm], [step(zm, um, hm, off_dm)])
    zs_in, kin_in = ca.SX.sym("zs", 4 * nc), ca.SX.sym("kin", N_KIN)
    roll = ca.Function("p2p_roll", [z, uh, h, off], [rk4(max(substeps, ROLLOUT_SUBSTEPS))])
    rollout = ca.Function("p2p_rollout_step", [zs_in, ca.vertcat(kin_in, uh, h)],
                          [roll(ca.vertcat(kin_in, zs_in), uh, h, off_dm)]).mapaccum("p2p_rollout", n_intervals)
    return interval, rollout


def _compiled_step(step: Any) -> Any:
    """The interval function with the derivatives IPOPT's Jacobian and Hessian take from it
    (jac_, fwd1_, adj1_, jac_adj1_) compiled to C (disk cache,
    `sloshplan.jit`): the exact Hessian of the RK4 step dominates IPOPT's time in CasADi's virtual
    machine (Path 2, 4 containers, NL: 8.8 s of 11 s). Falls back to `step` without a compiler."""
    import casadi as ca

    from sloshplan.jit import compiled_library

    adj = step.reverse(1)
    cg = ca.CodeGenerator("sloshplan_p2p", {"with_header": False})
    for f in (step, step.jacobian(), step.forward(1), adj, adj.jacobian()):
        cg.add(f)
    try:
        library, hit = compiled_library(cg.dump(), "sloshplan_p2p")
    except RuntimeError as exc:
        logger.warning("point-to-point step not compiled (%s); using the CasADi virtual machine", exc)
        return step
    logger.debug("point-to-point step: %s (cache hit %s)", library, hit)
    return ca.external(step.name(), str(library))


def _node_rows(model: slosh.SloshModel, c: slosh.SloshConstants, scaling: SloshScaling, options: PointToPointOptions,
               nc: int) -> tuple[Any, Any, list[float], list[float]]:
    """(rows at every node, residual rows at the end, their lower and upper bounds): sloshing
    height, tray speed / acceleration / yaw rate bounds, the lift ratio."""
    import casadi as ca

    zn, p_scale = ca.SX.sym("zn", N_KIN + 4 * nc), ca.SX.sym("eta_scale")
    rows = [row for _, row in height_rows(model, c, scaling, zn[N_KIN:], zn[10], p_scale, nc)]
    lbn, ubn = [-ca.inf] * len(rows), [0.0] * len(rows)
    for value, expr in ((options.tray_velocity_m_s, ca.sumsqr(zn[3:6])),
                        (options.tray_acceleration_m_s2, ca.sumsqr(zn[6:9])),
                        (options.yaw_rate_rad_s, zn[10] ** 2), (options.yaw_acceleration_rad_s2, zn[11] ** 2)):
        if value is not None:  # squared magnitude over the squared bound <= 1
            rows.append(expr / value**2)
            lbn.append(-ca.inf)
            ubn.append(1.0)
    if options.lift_ratio_min is not None:  # (g + az) / g >= ratio
        rows.append(options.lift_ratio_min - (slosh.G_M_S2 + zn[8]) / slosh.G_M_S2)
        lbn.append(-ca.inf)
        ubn.append(0.0)
    node_fun = ca.Function("p2p_nodes", [zn, p_scale], [ca.vertcat(*rows)])
    residual_fun = ca.Function("p2p_residual", [zn, p_scale],
                               [ca.vertcat(*residual_rows(model, c, scaling, zn[N_KIN:], p_scale, nc))])
    return node_fun, residual_fun, lbn, ubn


def _state_bounds(pts: np.ndarray, theta_rad: tuple[float, float], volumes: Volumes, options: PointToPointOptions,
                  nx: int) -> tuple[np.ndarray, np.ndarray]:
    """Bounds of the node states (nx, N + 1): rest at both ends, the leg ends at their waypoints
    (or in their boxes), the height band."""
    n_legs, M = pts.shape[0] - 1, options.n_per_phase
    N = n_legs * M
    lbX, ubX = -np.inf * np.ones((nx, N + 1)), np.inf * np.ones((nx, N + 1))
    if options.z_min_m is not None:
        lbX[2, :] = options.z_min_m
    if options.z_max_m is not None:
        ubX[2, :] = options.z_max_m
    for k in (0, N):  # rest at both ends: pose given, derivatives 0 (sloshing at rest at t = 0)
        lbX[3:9, k] = ubX[3:9, k] = 0.0
        lbX[10:12, k] = ubX[10:12, k] = 0.0
    lbX[9, 0], ubX[9, 0] = theta_rad[0], theta_rad[0]
    lbX[9, N], ubX[9, N] = theta_rad[1], theta_rad[1]
    lbX[N_KIN:, 0] = ubX[N_KIN:, 0] = 0.0
    lbX[0:3, 0] = ubX[0:3, 0] = pts[0]
    spheres = volumes.spheres()
    for j in range(1, n_legs + 1):  # the end of leg j is waypoint j (the goal for the last)
        if j in spheres:
            continue
        lbX[0:3, j * M], ubX[0:3, j * M] = pts[j], pts[j]
        if volumes.half_extents_m is not None and j < n_legs:
            lbX[0:3, j * M] = pts[j] - volumes.half_extents_m[j - 1]
            ubX[0:3, j * M] = pts[j] + volumes.half_extents_m[j - 1]
    return lbX, ubX


def _ipopt_options(options: PointToPointOptions) -> dict[str, Any]:
    opts = {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes", "ipopt.max_iter": options.max_iterations,
            "ipopt.tol": options.tolerance, "ipopt.mu_strategy": "adaptive", "ipopt.linear_solver": "mumps",
            "expand": bool(options.expand)}
    if options.warm_barrier:  # every start is a plan or a previous optimum: a small barrier parameter
        opts.update({"ipopt.warm_start_init_point": "yes", "ipopt.mu_init": WARM_MU_INIT,
                     "ipopt.warm_start_mult_bound_push": WARM_MULT_PUSH})
    if options.max_wall_time_s is not None:
        opts["ipopt.max_wall_time"] = float(options.max_wall_time_s)
    return opts


def _joint_rate_fun(nx: int, nj: int) -> Any:
    """(node state, vec of A (nj, 4)) -> A [rd; thd]: joint rates over their limits, IK-linearized."""
    import casadi as ca

    z, a = ca.SX.sym("z", nx), ca.SX.sym("a", 4 * nj)
    return ca.Function("p2p_joint_rates", [z, a], [ca.mtimes(ca.reshape(a, nj, 4), ca.vertcat(z[3:6], z[10]))])


def build_point_to_point(waypoints_m: np.ndarray, theta_rad: tuple[float, float], tray: TrayLayout,
                         constants: slosh.SloshConstants, limits: SloshLimits,
                         options: PointToPointOptions,
                         volume_radii_m: Sequence[float] | None = None,
                         volume_half_extents_m: np.ndarray | None = None) -> PointToPointProblem:
    """Build the CasADi NLP (no solving) through `waypoints_m` = [start, r_1 .. r_np, goal] (m).

    `volume_radii_m` (one per inner waypoint, m): way-volumes (thesis sec. 4.3), the leg ends
    anywhere within that distance of its waypoint (0: exactly through it).
    `volume_half_extents_m` ((n_p, 3), m): axis-aligned boxes around the waypoints instead.
    """
    import casadi as ca

    t0 = time.perf_counter()
    pts = np.asarray(waypoints_m, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] < 2:
        raise ValueError("waypoints_m: (n, 3) with n >= 2 (start, ..., goal)")
    volumes = Volumes.of(pts.shape[0] - 2, volume_radii_m, volume_half_extents_m)
    model, c = slosh.get_model(options.model), constants
    constrained = tuple(options.constrained) if options.constrained is not None else tray.outermost_indices()
    nc = len(constrained)
    nx = N_KIN + 4 * nc
    n_legs, M = pts.shape[0] - 1, options.n_per_phase
    N = n_legs * M
    scaling = SloshScaling.of(model, c, limits)
    u_ref = np.array([options.jerk_max_m_s3] * 3 + [options.jerk_max_rad_s3])
    step, rollout = _transcription(model, c, scaling, np.asarray(tray.offsets_m)[list(constrained)], u_ref,
                                   options.rk4_substeps, N, options.jit)
    node_fun, residual_fun, lbn, ubn = _node_rows(model, c, scaling, options, nc)

    # The NLP: T per leg, states at the N + 1 nodes, jerk per interval.
    nj = options.n_joints
    Tl, Xv, Uv = ca.MX.sym("T", n_legs), ca.MX.sym("X", nx * (N + 1)), ca.MX.sym("U", 4 * N)
    pv = ca.MX.sym("p", 1 + 4 * nj * (N + 1))  # the limit scale, then the joint-rate maps A_k
    p = pv[0]
    X, U = ca.reshape(Xv, nx, N + 1), ca.reshape(Uv, 4, N)
    H = ca.reshape(ca.repmat(ca.reshape(Tl / M, 1, n_legs), M, 1), 1, N)  # h of every interval
    defects = step.map(N)(X[:, :N], U, H) - X[:, 1:]
    g_nodes = node_fun.map(N + 1)(X, ca.repmat(p, 1, N + 1))
    spheres = volumes.spheres()
    g_vol = [ca.sumsqr(X[0:3, j * M] - ca.DM(pts[j])) / volumes.radii_m[j - 1] ** 2 for j in spheres]
    g_joint = [ca.vec(_joint_rate_fun(nx, nj).map(N + 1)(X, ca.reshape(pv[1:], 4 * nj, N + 1)))] if nj else []
    g_all = ca.vertcat(ca.vec(defects), ca.vec(g_nodes), residual_fun(X[:, N], p), *g_vol, *g_joint)
    weights = np.array([options.jerk_weight_r] * 3 + [options.jerk_weight_theta]) * u_ref**2
    cost = ca.sum1(Tl) + ca.sum2(H * ca.mtimes(ca.DM(weights).T, U**2))
    w = ca.vertcat(Tl, Xv, Uv)
    lbg = np.concatenate([np.zeros(nx * N), np.tile(lbn, N + 1), -np.inf * np.ones(nc), -np.inf * np.ones(len(spheres))])
    ubg = np.concatenate([np.zeros(nx * N), np.tile(ubn, N + 1), np.zeros(nc), np.ones(len(spheres))])
    lbg = np.concatenate([lbg, -np.ones(nj * (N + 1))])
    ubg = np.concatenate([ubg, np.ones(nj * (N + 1))])
    lbX, ubX = _state_bounds(pts, theta_rad, volumes, options, nx)
    lbx = np.concatenate([1e-3 * np.ones(n_legs), lbX.ravel(order="F"), -np.ones(4 * N)])
    ubx = np.concatenate([1e3 * np.ones(n_legs), ubX.ravel(order="F"), np.ones(4 * N)])
    solver = ca.nlpsol("p2p", "ipopt", {"x": w, "f": cost, "g": g_all, "p": pv}, _ipopt_options(options))
    wall = time.perf_counter() - t0
    logger.debug("built point-to-point OCP: %d variables, %d constraints in %.3f s", w.numel(), lbg.size, wall)
    return PointToPointProblem(
        waypoints_m=pts, theta_rad=(float(theta_rad[0]), float(theta_rad[1])), tray=tray, constants=c,
        limits=limits, options=options, constrained=constrained, solver=solver, rollout=rollout,
        lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg, rho_ref_m=scaling.rho_ref_m, build_wall_s=wall, volumes=volumes)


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


def initial_vector(problem: PointToPointProblem, motion: TrayMotion) -> np.ndarray:
    """An NLP start from any tray motion through (near) the waypoints: its node states on each
    leg's grid, its jerk, and the model's sloshing response to it."""
    M, N, nc = problem.options.n_per_phase, problem.n_intervals, len(problem.constrained)
    ends = _leg_end_times(problem, motion)
    starts = np.concatenate([[0.0], ends[:-1]])
    t_nodes = np.concatenate([np.linspace(a, b, M + 1)[:-1] for a, b in zip(starts, ends)] + [[ends[-1]]])
    st = motion.state(t_nodes)
    kin = np.column_stack([st.r_m, st.rd_m_s, st.rdd_m_s2, st.theta_rad, st.thd_rad_s, st.thdd_rad_s2])
    h = np.diff(t_nodes)
    u_ref = np.array([problem.options.jerk_max_m_s3] * 3 + [problem.options.jerk_max_rad_s3])
    jerk = np.column_stack([np.diff(kin[:, 6:9], axis=0), np.diff(kin[:, 11])]) / h[:, None]
    uh = np.clip(jerk / u_ref, -1.0, 1.0)
    zs = np.asarray(problem.rollout(np.zeros(4 * nc), np.vstack([kin[:-1].T, uh.T, h[None, :]])))
    X = np.vstack([kin.T, np.hstack([np.zeros((4 * nc, 1)), zs])])
    return np.concatenate([ends - starts, X.ravel(order="F"), uh.T.ravel(order="F")])


def _unpack(problem: PointToPointProblem, w: np.ndarray) -> JerkMotion:
    n_legs, M, N, nx = problem.n_legs, problem.options.n_per_phase, problem.n_intervals, problem.n_states
    T = w[:n_legs]
    X = w[n_legs:n_legs + nx * (N + 1)].reshape((nx, N + 1), order="F")
    U = w[n_legs + nx * (N + 1):].reshape((4, N), order="F")
    u_ref = np.array([problem.options.jerk_max_m_s3] * 3 + [problem.options.jerk_max_rad_s3])
    h = np.repeat(T / M, M)
    t_nodes = np.concatenate([[0.0], np.cumsum(h)])
    return JerkMotion(t_nodes, X[:N_KIN].T, (U * u_ref[:, None]).T,
                      diagnostics={"leg_durations_s": T.tolist(), "leg_end_times_s": np.cumsum(T).tolist()})


def solve_point_to_point(problem: PointToPointProblem, start: TrayMotion | np.ndarray, *,
                         eta_scale: float = 1.0, joint_maps: np.ndarray | None = None) -> tuple[JerkMotion, np.ndarray]:
    """Solve from a tray motion (or an NLP vector); the motion and the optimal vector.

    Raises SolverError with IPOPT's status when it does not succeed.
    """
    w0 = start if isinstance(start, np.ndarray) else initial_vector(problem, start)
    t0 = time.perf_counter()
    try:
        sol = problem.solver(x0=w0, lbx=problem.lbx, ubx=problem.ubx, lbg=problem.lbg, ubg=problem.ubg,
                             p=_parameters(problem, eta_scale, joint_maps))
    except RuntimeError as exc:  # CasADi reports evaluation errors (NaN in a derivative, ...) this way
        raise SolverError("the point-to-point OCP stopped with an evaluation error", solver="ipopt",
                          status=str(exc).strip().splitlines()[-1][:200]) from None
    wall = time.perf_counter() - t0
    stats = problem.solver.stats()
    status = str(stats.get("return_status"))
    if not stats.get("success", False):
        raise SolverError("the point-to-point OCP did not converge", solver="ipopt", status=status,
                          iterations=int(stats.get("iter_count", -1)))
    w = np.asarray(sol["x"]).ravel()
    motion = _unpack(problem, w)
    diag = dict(motion.diagnostics, status=status, iterations=int(stats.get("iter_count", -1)),
                solve_time_s=wall, eta_scale=eta_scale, model=problem.options.model)
    return replace(motion, diagnostics=diag), w


def _parameters(problem: PointToPointProblem, eta_scale: float, joint_maps: np.ndarray | None) -> np.ndarray:
    nj = problem.options.n_joints
    if nj == 0:
        return np.array([eta_scale])
    if joint_maps is None or joint_maps.shape != (problem.n_intervals + 1, nj, 4):
        raise ValueError(f"joint_maps: ({problem.n_intervals + 1}, {nj}, 4) needed (n_joints = {nj})")
    return np.concatenate([[eta_scale], np.transpose(joint_maps, (0, 2, 1)).reshape(-1)])


@dataclass(frozen=True)
class PointToPointResult:
    """The verified point-to-point motion, its NL check, and how it was reached."""

    motion: JerkMotion
    verification: Verification
    rounds: int
    solve_time_s: float
    history: tuple[Mapping[str, Any], ...]


def plan_point_to_point(waypoints_m: np.ndarray, theta_rad: tuple[float, float], tray: TrayLayout,
                        constants: slosh.SloshConstants, limits: SloshLimits, options: PointToPointOptions,
                        *, start: TrayMotion, volume_radii_m: Sequence[float] | None = None,
                        volume_half_extents_m: np.ndarray | None = None, joint_maps: JointMaps | None = None,
                        joint_check: JointCheck | None = None) -> PointToPointResult:
    """Shortest motion through the waypoints (or their way-volumes: spheres `volume_radii_m` or
    boxes `volume_half_extents_m`) whose checked sloshing meets the limits (all containers), from
    `start` (any tray motion through the waypoints, e.g. a path plan)."""
    def build(opts: PointToPointOptions) -> PointToPointProblem:
        return build_point_to_point(waypoints_m, theta_rad, tray, constants, limits, opts, volume_radii_m,
                                    volume_half_extents_m)

    return run_rounds(build, options, start, joint_maps, joint_check)


def node_times(problem: PointToPointProblem, motion: TrayMotion) -> np.ndarray:
    """The NLP's node times for `motion`: its own nodes for a solution, the start's split otherwise (s)."""
    if isinstance(motion, JerkMotion) and motion.t_nodes_s.size == problem.n_intervals + 1:
        return np.asarray(motion.t_nodes_s)
    M, ends = problem.options.n_per_phase, _leg_end_times(problem, motion)
    starts = np.concatenate([[0.0], ends[:-1]])
    return np.concatenate([np.linspace(a, b, M + 1)[:-1] for a, b in zip(starts, ends)] + [[ends[-1]]])


JointMaps = Callable[[TrayMotion, np.ndarray, float], np.ndarray]
"""joint_maps(motion, node times, factor) -> A (N + 1, n_joints, 4): joint rates per [rd; thd] over
factor * their limits, linearized on `motion` at those times."""
JointCheck = Callable[[TrayMotion], float]
"""joint_check(motion) -> the largest joint rate over its limit along it (raises if it cannot say)."""
JOINT_SAFETY = 0.98
"""Each joint re-linearization round scales the joint-rate bound by (1 / checked peak ratio) times this."""


def run_rounds(build: Callable[[PointToPointOptions], PointToPointProblem], options: PointToPointOptions,
               start: TrayMotion, joint_maps: JointMaps | None = None,
               joint_check: JointCheck | None = None) -> PointToPointResult:
    """Solve, check every container in continuous time (`stages.verify`), and re-plan until the
    check passes: with the checker's model once (if it differs), then under a limit tightened by
    limit / peak. With `joint_maps` (robot scenes) the joint-rate rows are linearized on the start,
    then, while `joint_check` finds a rate over its limit, re-linearized on the last solution under
    a bound scaled by 1 / ratio. Raises VerificationError after `options.max_rounds` rounds."""
    from sloshplan.stages.verify import verify

    problem = build(options)
    scale, w_start, total, factor = options.first_margin, start, 0.0, 1.0
    maps = None if joint_maps is None else joint_maps(start, node_times(problem, start), factor)
    model = options.model
    history: list[dict[str, Any]] = []
    for rnd in range(1, options.max_rounds + 1):
        motion, w = solve_point_to_point(problem, w_start, eta_scale=scale, joint_maps=maps)
        total += motion.diagnostics["solve_time_s"]
        ver = verify(motion, problem.tray, problem.constants, problem.limits, model=options.verify_model,
                     rest_s=options.rest_s)
        history.append({"round": rnd, "model": model, "eta_scale": scale, "t_end_s": motion.t_end_s,
                        "iterations": motion.diagnostics["iterations"], "solve_time_s": motion.diagnostics["solve_time_s"],
                        "eta_max_m": ver.eta_max_m, "eta_residual_max_m": ver.eta_residual_max_m, "passed": ver.passed})
        logger.info("p2p round %d: T = %.4f s, peak %.3f mm, passed %s", rnd, motion.t_end_s,
                    ver.eta_max_m * 1e3, ver.passed)
        if ver.passed and joint_check is not None:
            ratio = joint_check(motion)
            history[-1].update(joint_rate_ratio=ratio, joint_factor=factor)
            if ratio > 1.0:
                factor *= JOINT_SAFETY / ratio
                maps = joint_maps(motion, node_times(problem, motion), factor)
                w_start = w
                continue
        if ver.passed:
            return PointToPointResult(motion, ver, rnd, total, tuple(history))
        if options.switch_to_verify_model and model != options.verify_model and options.verify_model in OCP_MODELS:
            # As in stages.refine: the OCP's model and the checker disagree (an L_p plan may spin
            # the tray, which L_p does not feel); re-plan with the checker's model from here.
            model = options.verify_model
            previous = problem
            problem = build(replace(options, model=model))
            w_start = _rescaled(previous, problem, w)
            continue
        scale *= tightening(ver) * TIGHTEN_SAFETY
        w_start = w
    raise VerificationError(f"the point-to-point plan still fails the check after {options.max_rounds} rounds "
                            f"(peak {ver.eta_max_m * 1e3:.2f} mm, limit {ver.eta_limit_m * 1e3:.2f} mm)",
                            verification=ver, history=history)


def _rescaled(old: PointToPointProblem, new: PointToPointProblem, w: np.ndarray) -> np.ndarray:
    """An optimum of `old` as a start for `new` (same layout), the sloshing states rescaled to the
    new model's height gain."""
    n_legs, N, nx = old.n_legs, old.n_intervals, old.n_states
    out = w.copy()
    X = out[n_legs:n_legs + nx * (N + 1)].reshape((nx, N + 1), order="F")
    X[N_KIN:] *= old.rho_ref_m / new.rho_ref_m
    out[n_legs:n_legs + nx * (N + 1)] = X.ravel(order="F")
    return out


def bang_bang_time_s(distance_m: float, jerk_max_m_s3: float) -> float:
    """Rest-to-rest time of a straight move under a jerk bound alone: (32 d / J)^(1/3) (s)."""
    return (32.0 * distance_m / jerk_max_m_s3) ** (1.0 / 3.0)


__all__ = ["PointToPointOptions", "Volumes", "run_rounds", "PointToPointProblem", "PointToPointResult", "JerkMotion",
           "build_point_to_point", "solve_point_to_point", "plan_point_to_point", "initial_vector",
           "bang_bang_time_s"]
