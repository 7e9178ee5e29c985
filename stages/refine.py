"""The sloshing-constrained time-optimal s(t) problem (thesis ch. 3, sec. 5.2.1; MODEL.md sec. 5).

Building is separate from solving: `build_refinement` turns the path, the robot's joint path, the
tray and the limits into a `RefinementProblem` (a CasADi NLP, built once); `solve_refinement`
solves it from a guess and returns a `TimeLaw`. `refine` sequences the two with the
continuous-time NL check (the authority) and tightens the OCP's limit until the check passes.

Formulation (free final time T, N equal intervals h = T/N):
- state z = [s, sd, sdd, (x, y, xd, yd) of each constrained container], control u = d3s/dt3,
  piecewise constant; s, sd, sdd follow the exact cubic of constant jerk on each interval, the
  sloshing states the model in `stages.slosh` through Hermite-Simpson collocation (midpoint states
  as variables; the default) or direct multiple shooting with a classical RK4 step;
- cost T + k h sum(u^2) (3.13a); s(0) = sd = sdd = 0, s(T) = 1, sd(T) = sdd(T) = 0, sloshing at
  rest at t = 0;
- eta_i <= eta_lim at every node (squared and normalized), residual after the stop bounded by the
  model's free energy at T (exact for the free response: energy never increases at rest), so no
  settle window is needed;
- |u| <= u_max, sd >= 0, joint velocity (and acceleration) limits through q'(s), q''(s) from the
  RobotPath, optional tray speed/acceleration bounds and the friction (non-lift, non-slip, non-tip,
  non-twist) bounds of loosely placed containers.
Variables are scaled (sloshing coordinates by the radial limit, their rates by omega times it,
jerk by u_max) so that the solver sees O(1) numbers. IPOPT gets the NLP with block-assembled
derivatives; FATROP gets the same NLP laid out stage by stage (`_build_stagewise`).
"""

from __future__ import annotations

import logging
import math
import os
import sys
import time
from dataclasses import dataclass, field, replace
from typing import Any, Mapping, Sequence

import numpy as np

from sloshplan import budget
from sloshplan.errors import InfeasibleError, SolverError, VerificationError
from sloshplan.stages import slosh
from sloshplan.stages.friction_check import FrictionCheck, FrictionSpec, check_friction, tightened_margin
from sloshplan.stages.slosh_ocp import (OCP_LIMIT_MARGIN, OCP_MODELS, TIGHTEN_SAFETY, SloshScaling, height_rows,
                                        residual_rows, scaled_rhs, tightening)
from sloshplan.stages.artifacts import (GeometricPath, PathMotion, RobotPath, SloshLimits, TimeLaw,
                                        TrayLayout, Verification)

logger = logging.getLogger(__name__)

G_M_S2 = slosh.G_M_S2
JERK_COSTS = ("integral", "mean")
SOLVERS = ("ipopt", "fatrop")
"""ipopt: IPOPT with MUMPS (the default). fatrop: the same NLP laid out stage by stage, compiled to
C and solved by FATROP's Riccati-structured interior point; IPOPT takes over (and the report says
so) when the OCP cannot be compiled or for a round FATROP does not solve."""
TRANSCRIPTIONS = ("hermite-simpson", "rk4")
"""hermite-simpson: collocation, midpoint states as variables (the default); rk4: direct multiple
shooting, one classical RK4 step per interval (the thesis' transcription; FATROP's fastest)."""
FATROP_MU_INIT = 1.0e-4
"""FATROP's initial barrier parameter: the start is a feasible, stretched law (as for IPOPT).
Iterations, FATROP's default -> 1e-4: semicircle (RK4) 22 + 21 -> 14 + 13."""
GUESS_MARGIN = 0.9
"""The time-scaled warm start is stretched until its peak is this fraction of the OCP limit."""
MUMPS_PIVOT_ORDER = 0
"""MUMPS ordering: AMD halves the factorization time of these banded KKT systems (auto picks METIS)."""
JIT_ENV = "SLOSHPLAN_OCP_JIT"
IPOPT_WARM_MU_INIT = 1.0e-4
IPOPT_WARM_MULT_PUSH = 0.1
ROLLOUT_SUBSTEPS = 4
SMOOTH_WARM_STARTS = ("poly7", "modified_trapezoid")
"""Smooth laws tried besides the given one when warm-starting (see `warm_start`)."""
MULTI_START_DURATION_S = 5.0
"""The thesis' initial laws all last 5 s (sec. 3.3.1); each is stretched further if needed."""
KINEMATIC_MARGIN = 0.998
"""Joint and tray velocity/acceleration bounds hold at the nodes; the OCP plans to this fraction of
them so the law stays within the full limits between nodes (the export re-checks at 500 Hz)."""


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
    max_solve_s: float | None = None  # wall-time limit of one solve (s); the run's budget may cut it shorter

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


# ---------------------------------------------------------------------------------------------
# CasADi helpers
# ---------------------------------------------------------------------------------------------


def _ppoly_expr(pp: Any, s: Any) -> list[Any]:
    """Exact CasADi expression of a scipy PPoly (vector-valued) at symbolic s.

    Written in the truncated-power form p_0(s) + sum_j sum_m delta_jm (s - x_j)_+^m, where
    delta_j is the jump of the polynomial pieces at breakpoint x_j: for a spline of continuity
    C^r only the powers m > r survive, so the expression is short and branch-free.
    """
    import casadi as ca
    from numpy.polynomial import Polynomial

    c = np.asarray(pp.c)  # (order+1, pieces, dims), highest power first
    x = np.asarray(pp.x)
    if c.ndim == 2:
        c = c[:, :, None]
    _, pieces, dims = c.shape
    scale = max(float(np.max(np.abs(c))), 1e-300)
    out = []
    for d in range(dims):
        polys = [Polynomial(c[::-1, j, d]) for j in range(pieces)]
        ds0 = s - x[0]
        expr = 0.0
        for coef in polys[0].coef[::-1]:  # Horner
            expr = expr * ds0 + coef
        for j in range(1, pieces):
            if x[j + 1] <= x[j]:
                continue
            shifted = polys[j - 1](Polynomial([x[j] - x[j - 1], 1.0]))  # previous piece about x_j
            delta = np.zeros(max(len(polys[j].coef), len(shifted.coef)))
            delta[: len(polys[j].coef)] += polys[j].coef
            delta[: len(shifted.coef)] -= shifted.coef
            ramp = ca.fmax(s - x[j], 0.0)
            power = 1.0
            for m, dm in enumerate(delta):
                if m > 0:
                    power = power * ramp  # ramp**m by products (no pow: its AD needs log(ramp))
                if abs(dm) <= 1e-12 * scale:
                    continue
                expr = expr + (ca.if_else(s >= x[j], dm, 0.0) if m == 0 else dm * power)
        out.append(expr)
    return out


def _interp_expr(grid: np.ndarray, values: np.ndarray, s: Any, name: str) -> list[Any]:
    """q(s)-like data on a grid as CasADi B-spline interpolants (one per column)."""
    import casadi as ca

    out = []
    for j in range(values.shape[1]):
        f = ca.interpolant(f"{name}_{j}", "bspline", [np.asarray(grid, float)], np.asarray(values[:, j], float))
        out.append(f(s))
    return out


def _assemble(n_rows: int, n_cols: int, rows: np.ndarray, cols: np.ndarray, values: Any) -> Any:
    """Sparse MX matrix from block triplets (duplicates summed) and their MX values (block order)."""
    import casadi as ca
    import scipy.sparse as sps

    key = cols.astype(np.int64) * n_rows + rows.astype(np.int64)
    uniq, inverse = np.unique(key, return_inverse=True)
    urows, ucols = (uniq % n_rows).astype(int), (uniq // n_rows).astype(int)
    sp = ca.Sparsity.triplet(n_rows, n_cols, urows.tolist(), ucols.tolist())
    # Sparsity.triplet orders nonzeros column-major, as np.unique did on `key`.
    if uniq.size == key.size and np.all(np.diff(inverse) == 1):
        nz = values
    elif uniq.size == key.size:
        order = np.empty(key.size, dtype=int)
        order[inverse] = np.arange(key.size)
        nz = values[order.tolist()]
    else:
        A = sps.csc_matrix((np.ones(key.size), (inverse, np.arange(key.size))), shape=(uniq.size, key.size))
        nz = ca.mtimes(ca.DM(A), values)
    return ca.MX(sp, nz)


def _local_derivatives(fun_out: Any, v: Any, lam: Any, sigma_cost: Any = None) -> tuple[Any, ...]:
    """Nonzeros and patterns of the Jacobian of `fun_out` and the upper Hessian of its Lagrangian."""
    import casadi as ca

    J = ca.jacobian(fun_out, v)
    lag = ca.dot(lam, fun_out) + (sigma_cost if sigma_cost is not None else 0)
    H = ca.triu(ca.hessian(lag, v)[0])
    jr, jc = J.sparsity().get_triplet()
    hr, hc = H.sparsity().get_triplet()
    return (ca.vertcat(*J.nonzeros()) if J.nnz() else ca.SX(0, 1), np.array(jr, int), np.array(jc, int),
            ca.vertcat(*H.nonzeros()) if H.nnz() else ca.SX(0, 1), np.array(hr, int), np.array(hc, int))


def _variable_bounds(options: RefineOptions, nx: int, n_mid: int) -> tuple[np.ndarray, np.ndarray]:
    """Bounds of the canonical NLP vector [T, X, U, M]: 0 <= s <= 1, sd >= 0, rest (and sloshing
    at rest) at t = 0, s = 1 at rest at T, |u| <= 1 (scaled jerk), free midpoint states."""
    N, inf = options.n_intervals, np.inf
    lbX = -inf * np.ones((nx, N + 1))
    ubX = inf * np.ones((nx, N + 1))
    lbX[0, :], ubX[0, :] = 0.0, 1.0
    lbX[1, :] = 0.0
    lbX[:, 0] = ubX[:, 0] = 0.0
    lbX[0, N] = ubX[0, N] = 1.0
    lbX[1:3, N] = ubX[1:3, N] = 0.0
    u_bound = 1.0 if options.jerk_max else inf
    lbx = np.concatenate([[1e-3], lbX.ravel(order="F"), -u_bound * np.ones(N), -inf * np.ones(n_mid)])
    ubx = np.concatenate([[1e3], ubX.ravel(order="F"), u_bound * np.ones(N), inf * np.ones(n_mid)])
    return lbx, ubx


TIME_LIMIT_STATUSES = ("run time budget exhausted", "max_solve_s exceeded")
"""Statuses of a round stopped by its time limit: no fallback to IPOPT, the run stops (exit 3)."""


def _ipopt_time_limits(options: RefineOptions) -> dict[str, Any]:
    """IPOPT's own wall-time limit (optimizer.max_solve_s) and the callback that stops a solve at
    the deadline `solve_refinement` sets (the earlier of max_solve_s and the run's budget)."""
    opts: dict[str, Any] = {"iteration_callback": budget.deadline_callback()}
    if options.max_solve_s is not None:
        opts["ipopt.max_wall_time"] = float(options.max_solve_s)
    return opts


def _run_solver(problem: "RefinementProblem", w0: np.ndarray, eta_scale: float
                ) -> tuple[Any, float, bool, str]:
    """One solver call within its wall-time limit: (solution, wall s, whether the limit ran out,
    the key that set the limit).

    IPOPT is stopped at the limit by its iteration callback; FATROP (no such option) runs to its
    iteration cap and a late solve counts as a failure ('max_solve_s exceeded') that stops the run
    (no IPOPT fallback for a round out of time).
    """
    limit = budget.solve_limit_s(problem.options.max_solve_s)
    key = _time_limit_key(problem.options, limit)
    if limit <= 0.0:
        raise SolverError("the run's time budget is used up before the solve", solver=problem.solver_name,
                          status="run time budget exhausted")
    idx = problem.stage_index
    t0 = time.perf_counter()
    with budget.solve_window(limit):
        if idx is None:
            sol = problem.solver(x0=w0, lbx=problem.lbx, ubx=problem.ubx, lbg=problem.lbg, ubg=problem.ubg,
                                 p=eta_scale)
        else:
            lbx_f, ubx_f = problem.stage_bounds
            sol = problem.solver(x0=w0[idx], lbx=lbx_f, ubx=ubx_f, lbg=problem.lbg, ubg=problem.ubg,
                                 p=eta_scale)
        wall = time.perf_counter() - t0
        timed_out = budget.solve_expired() or wall >= limit
    return sol, wall, timed_out, key


def _time_limit_key(options: RefineOptions, limit_s: float) -> str:
    """Which key set a solve's limit: optimizer.max_solve_s, or the run's budget if it ends first."""
    b = budget.current()
    if options.max_solve_s is not None and options.max_solve_s <= limit_s:
        return f"optimizer.max_solve_s = {options.max_solve_s:g} s"
    if b.max_run_s is not None:
        return f"{b.time_key} = {b.max_run_s:g} s, {max(limit_s, 0.0):.1f} s left"
    return "optimizer.max_solve_s"


def resolve_solver(options: RefineOptions) -> str:
    """The solver that will run: FATROP if asked for and the OCP may be compiled (options.jit,
    SLOSHPLAN_OCP_JIT) with a C compiler on PATH, else IPOPT."""
    import shutil

    if options.solver == "fatrop" and not (_jit_enabled(options) and shutil.which("gcc") is not None):
        logger.warning("optimizer.solver fatrop needs the OCP compiled (jit on and gcc); solving with IPOPT")
        return "ipopt"
    return options.solver


def _jit_enabled(options: RefineOptions) -> bool:
    """Compile? options.jit on/off, or auto: on unless SLOSHPLAN_OCP_JIT=0 (tests use the VM)."""
    if options.jit != "auto":
        return options.jit == "on"
    return os.environ.get(JIT_ENV, "1").strip().lower() not in ("0", "off", "false", "no")


def _structured_derivatives(N: int, nx: int, nm: int, collocation: Any, node_fun: Any, residual_fun: Any,
                            w: Any, p: Any, g_all: Any, T: Any, X: Any, U: Any, M: Any,
                            jerk_cost: float, jerk_integral: bool = True) -> tuple[Any, Any]:
    """Constraint Jacobian and Lagrangian Hessian assembled from per-interval and per-node blocks.

    The NLP is a chain of small identical pieces; differentiating each piece once (SX) and
    mapping it over the horizon is far cheaper to build than differentiating the whole NLP.
    """
    import casadi as ca

    nv = 1 + 2 * nx + 1 + nm
    v = ca.SX.sym("v", nv)
    vT, vz, vz1, vu, vm = v[0], v[1:1 + nx], v[1 + nx:1 + 2 * nx], v[1 + 2 * nx], v[2 + 2 * nx:]
    ps = ca.SX.sym("p")
    d = collocation(vz, vz1, vu, vT / N, vm, ps)
    nd = d.numel()
    lam_d = ca.SX.sym("lam_d", nd)
    sig = ca.SX.sym("sigma")
    cost_k = vT / N * (1.0 + jerk_cost * vu**2) if jerk_integral else vT / N + jerk_cost / N * vu**2
    jd, jdr, jdc, hd, hdr, hdc = _local_derivatives(d, v, lam_d, sig * cost_k)
    zp = ca.SX.sym("z", nx)
    gn = node_fun(zp, ps)
    nn = gn.numel()
    lam_n = ca.SX.sym("lam_n", nn)
    jn, jnr, jnc, hn, hnr, hnc = _local_derivatives(gn, zp, lam_n)
    gr = residual_fun(zp, ps)
    nr = gr.numel()
    lam_r = ca.SX.sym("lam_r", nr)
    jr, jrr, jrc, hr, hrr, hrc = _local_derivatives(gr, zp, lam_r)
    fj_int = ca.Function("interval_jac", [v, ps], [jd])
    fh_int = ca.Function("interval_hess", [v, ps, lam_d, sig], [hd])
    fj_node = ca.Function("node_jac", [zp, ps], [jn])
    fh_node = ca.Function("node_hess", [zp, ps, lam_n], [hn])
    fj_res = ca.Function("residual_jac", [zp, ps], [jr])
    fh_res = ca.Function("residual_hess", [zp, ps, lam_r], [hr])

    n_w = int(w.numel())
    n_g = int(g_all.numel())
    xcol = lambda k: 1 + nx * k + np.arange(nx)  # noqa: E731  (global indices of node k)
    ucol = 1 + nx * (N + 1)
    mcol = ucol + N
    idx = [np.concatenate([[0], xcol(k), xcol(k + 1), [ucol + k], mcol + nm * k + np.arange(nm)])
           for k in range(N)]
    # Global triplets (block order: intervals, nodes, residual).
    J_rows = np.concatenate([k * nd + jdr for k in range(N)] + [N * nd + k * nn + jnr for k in range(N + 1)]
                            + [N * nd + (N + 1) * nn + jrr])
    J_cols = np.concatenate([idx[k][jdc] for k in range(N)] + [xcol(k)[jnc] for k in range(N + 1)]
                            + [xcol(N)[jrc]])
    H_rows = np.concatenate([idx[k][hdr] for k in range(N)] + [xcol(k)[hnr] for k in range(N + 1)] + [xcol(N)[hrr]])
    H_cols = np.concatenate([idx[k][hdc] for k in range(N)] + [xcol(k)[hnc] for k in range(N + 1)] + [xcol(N)[hrc]])

    lam_g = ca.MX.sym("lam_g", n_g)
    lam_f = ca.MX.sym("lam_f")
    V = ca.vertcat(ca.repmat(T, 1, N), X[:, :N], X[:, 1:], U, M)
    LD = ca.reshape(lam_g[:N * nd], nd, N)
    LN = ca.reshape(lam_g[N * nd:N * nd + (N + 1) * nn], nn, N + 1)
    LR = lam_g[N * nd + (N + 1) * nn:]
    P = ca.repmat(p, 1, N + 1)
    PN = ca.repmat(p, 1, N)
    JD, HD = fj_int.map(N)(V, PN), fh_int.map(N)(V, PN, LD, ca.repmat(lam_f, 1, N))
    JN, HN = fj_node.map(N + 1)(X, P), fh_node.map(N + 1)(X, P, LN)
    JR, HR = fj_res(X[:, N], p), fh_res(X[:, N], p, LR)
    jac = _assemble(n_g, n_w, J_rows, J_cols, ca.vertcat(ca.vec(JD), ca.vec(JN), JR))
    hess = _assemble(n_w, n_w, H_rows, H_cols, ca.vertcat(ca.vec(HD), ca.vec(HN), HR))
    jac_g_fun = ca.Function("nlp_jac_g", [w, p], [g_all, jac], ["x", "p"], ["g", "jac_g_x"])
    hess_fun = ca.Function("nlp_hess_l", [w, p, lam_f, lam_g], [hess], ["x", "p", "lam_f", "lam_g"],
                           ["hess_gamma_x_x"])
    return jac_g_fun, hess_fun


# ---------------------------------------------------------------------------------------------
# The problem
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RefinementProblem:
    """A built sloshing OCP: the NLP solver, its bounds and the scaling (see module doc)."""

    path: GeometricPath
    robot_path: RobotPath | None
    tray: TrayLayout
    constants: slosh.SloshConstants
    limits: SloshLimits
    options: RefineOptions
    constrained: tuple[int, ...]
    solver: Any  # casadi nlpsol Function
    rollout: Any  # casadi Function: sloshing response of the model to a given law on the grid
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    rho_ref_m: float  # radial displacement at eta = eta_ref_m (scale of x, y)
    limit_over_ref: float  # eta_limit / eta_ref (1 unless the limit exceeds the container radius)
    u_ref: float
    build_wall_s: float
    n_constraints: int
    n_variables: int
    build_diagnostics: Mapping[str, Any] = field(default_factory=dict)
    stage_index: np.ndarray | None = None  # solver vector = canonical[stage_index] (FATROP layout)
    solver_name: str = "ipopt"  # the solver actually used (IPOPT when FATROP could not be set up)
    stage_bounds: tuple[np.ndarray, np.ndarray] | None = None  # variable bounds in the FATROP layout
    transcription: str = "hermite-simpson"

    @property
    def n_states(self) -> int:
        return 3 + 4 * len(self.constrained)

    @property
    def n_midpoints(self) -> int:
        """Hermite-Simpson midpoint states in the NLP vector (0 for RK4 shooting)."""
        return self.lbx.size - 1 - self.n_states * (self.options.n_intervals + 1) - self.options.n_intervals

    @property
    def model(self) -> slosh.SloshModel:
        return slosh.get_model(self.options.model)


def build_refinement(path: GeometricPath, robot_path: RobotPath | None, tray: TrayLayout,
                     constants: slosh.SloshConstants, limits: SloshLimits,
                     options: RefineOptions) -> RefinementProblem:
    """Build the CasADi NLP of the sloshing OCP (no solving). See the module docstring."""
    import casadi as ca

    t0 = time.perf_counter()
    model = slosh.get_model(options.model)
    solver_name, transcription = resolve_solver(options), options.transcription
    c = constants
    N = options.n_intervals
    constrained = tuple(options.constrained) if options.constrained is not None else tray.outermost_indices()
    if any(i < 0 or i >= tray.count for i in constrained):
        raise ValueError(f"constrained containers {constrained} outside 0..{tray.count - 1}")
    offsets = np.asarray(tray.offsets_m)[list(constrained)]
    nc = len(constrained)
    nx = 3 + 4 * nc
    scaling = SloshScaling.of(model, c, limits)
    k_lim, rho_ref = scaling.limit_over_ref, scaling.rho_ref_m
    u_ref = float(options.jerk_max) if options.jerk_max else 100.0
    dth = path.dtheta_ds_rad

    # Path derivatives as exact piecewise polynomials of s.
    d1_pp, d2_pp = path.ppoly(1), path.ppoly(2)

    s_sym = ca.SX.sym("s")
    d1 = ca.vertcat(*_ppoly_expr(d1_pp, s_sym))
    d2 = ca.vertcat(*_ppoly_expr(d2_pp, s_sym))
    path_derivs = ca.Function("path_derivs", [s_sym], [d1, d2])

    def excitation(s: Any, sd: Any, sdd: Any) -> list[tuple[Any, Any, Any, Any, Any, Any]]:
        """Per constrained container: world acceleration (ax, ay, az) and yaw (th, thd, thdd)."""
        r1, r2 = path_derivs(s)
        rdd = [r2[k] * sd**2 + r1[k] * sdd for k in range(3)]
        th, thd, thdd = path.theta_start_rad + dth * s, dth * sd, dth * sdd
        return [slosh.container_acceleration(offsets[i, 0], offsets[i, 1], rdd, th, thd, thdd,
                                             ops=slosh.CASADI) + (th, thd, thdd) for i in range(nc)]

    def slosh_rhs(zs: Any, exc: list[tuple[Any, ...]]) -> Any:
        """d/dt of the scaled sloshing states of every constrained container."""
        return ca.vertcat(*scaled_rhs(model, c, scaling, zs, exc))

    # One interval: exact cubic for s, RK4 (with sub-steps) for the sloshing states.
    z = ca.SX.sym("z", nx)
    uh = ca.SX.sym("u_scaled")
    h = ca.SX.sym("h")
    u = uh * u_ref
    s0, sd0, sdd0 = z[0], z[1], z[2]

    def chain(tau: Any) -> tuple[Any, Any, Any]:
        return (s0 + sd0 * tau + sdd0 * tau**2 / 2 + u * tau**3 / 6,
                sd0 + sdd0 * tau + u * tau**2 / 2, sdd0 + u * tau)

    def rk4(substeps: int) -> Any:
        zs = z[3:]
        hs = h / substeps
        for j in range(substeps):
            ta = j * hs
            e0, e1, e2 = (excitation(*chain(ta)), excitation(*chain(ta + hs / 2)), excitation(*chain(ta + hs)))
            k1 = slosh_rhs(zs, e0)
            k2 = slosh_rhs(zs + hs / 2 * k1, e1)
            k3 = slosh_rhs(zs + hs / 2 * k2, e1)
            k4 = slosh_rhs(zs + hs * k3, e2)
            zs = zs + hs / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return zs

    s1, sd1, sdd1 = chain(h)
    step = ca.Function("step", [z, uh, h], [ca.vertcat(s1, sd1, sdd1, rk4(options.rk4_substeps))])
    # The warm-start rollout takes ROLLOUT_SUBSTEPS RK4 steps per interval: stable up to
    # omega h ~ 2.8 * ROLLOUT_SUBSTEPS, i.e. long guesses on coarse grids.
    rollout_step = ca.Function("rollout_step", [z, uh, h], [ca.vertcat(s1, sd1, sdd1, rk4(ROLLOUT_SUBSTEPS))])

    # Hermite-Simpson collocation of the sloshing states on one interval (separated form: the
    # midpoint states are variables), the s-chain exact as above.
    z1 = ca.SX.sym("z1", nx)
    zm = ca.SX.sym("zm", 4 * nc)
    f0 = slosh_rhs(z[3:], excitation(s0, sd0, sdd0))
    f1 = slosh_rhs(z1[3:], excitation(z1[0], z1[1], z1[2]))
    fm = slosh_rhs(zm, excitation(*chain(h / 2)))
    hs_defect = ca.vertcat(
        z1[:3] - ca.vertcat(s1, sd1, sdd1),
        z1[3:] - z[3:] - h / 6 * (f0 + 4 * fm + f1),
        zm - (z[3:] + z1[3:]) / 2 - h / 8 * (f0 - f1),
    )
    # The sloshing-height bound also at the interval midpoint (halves the between-node overshoot).
    p_mid = ca.SX.sym("eta_scale_mid")
    mid_rows = ([row for _, row in height_rows(model, c, scaling, zm, dth * chain(h / 2)[1], p_mid, nc)]
                if options.midpoint_constraints else [])
    n_mid_rows = len(mid_rows)
    collocation = ca.Function("hermite_simpson", [z, z1, uh, h, zm, p_mid],
                              [ca.vertcat(hs_defect, *mid_rows)])
    n_eq_rows = int(hs_defect.numel())

    # Sloshing response to a prescribed law (for the warm start): only the sloshing part.
    zs_in = ca.SX.sym("zs", 4 * nc)
    law_k = ca.SX.sym("law_k", 3)
    nxt = rollout_step(ca.vertcat(law_k, zs_in), uh, h)
    rollout = ca.Function("rollout_step", [zs_in, ca.vertcat(law_k, uh, h)], [nxt[3:]]).mapaccum("rollout", N)

    # Per-node constraints g_node(z, eta_scale) (same bounds at every node).
    zn = ca.SX.sym("zn", nx)
    p_scale = ca.SX.sym("eta_scale")  # the OCP's limit as a fraction of eta_limit (tightening)
    gn: list[Any] = []
    lbn: list[float] = []
    ubn: list[float] = []

    def add(expr: Any, lo: float, hi: float) -> None:
        gn.append(expr)
        lbn.extend([lo] * expr.numel())
        ubn.extend([hi] * expr.numel())

    s_k, sd_k, sdd_k = zn[0], zn[1], zn[2]
    for _, row in height_rows(model, c, scaling, zn[3:], dth * sd_k, p_scale, nc):
        add(row, -ca.inf, 0.0)
    r1, r2v = path_derivs(s_k)
    if options.tray_velocity_m_s is not None:
        add(ca.sumsqr(r1) * sd_k**2 / (KINEMATIC_MARGIN * options.tray_velocity_m_s) ** 2, -ca.inf, 1.0)
    if options.tray_acceleration_m_s2 is not None:
        add(ca.sumsqr(r2v * sd_k**2 + r1 * sdd_k) / (KINEMATIC_MARGIN * options.tray_acceleration_m_s2) ** 2,
            -ca.inf, 1.0)
    if options.yaw_rate_rad_s is not None and dth != 0:
        add(dth * sd_k / (KINEMATIC_MARGIN * options.yaw_rate_rad_s), -1.0, 1.0)
    if options.yaw_acceleration_rad_s2 is not None and dth != 0:
        add(dth * sdd_k / (KINEMATIC_MARGIN * options.yaw_acceleration_rad_s2), -1.0, 1.0)
    if options.friction is not None:
        fr = options.friction
        spec, m = fr.row_spec(c.radius_m), fr.margin  # rows of slosh.friction_rows, planned to m x capacity
        # Non-slip and non-tip share their demand: only the smaller capacity is a row.
        grip_row = "non_slip" if fr.mu <= c.radius_m / fr.com_height_m else "non_tip"
        rdd = [r2v[j] * sd_k**2 + r1[j] * sdd_k for j in range(3)]
        th = path.theta_start_rad + dth * s_k
        # Non-lift: the tray only yaws, so every container has the tray's vertical acceleration
        # (one row per node, not one per container: duplicates would make the rows dependent).
        common = slosh.friction_rows(0.0, 0.0, rdd[2], dth * sdd_k, **spec)
        demand, capacity, _ = common["non_lift"]
        add((demand - m * capacity) / G_M_S2, -ca.inf, 0.0)
        if dth != 0:
            # Non-twist: the same for every container (same R, az, thdd); both signs of thdd.
            twist, grip, _ = common["non_twist"]
            add(ca.vertcat(twist - m * grip, -twist - m * grip) / G_M_S2, -ca.inf, 0.0)
        for i in range(nc):
            ax, ay, az = slosh.container_acceleration(offsets[i, 0], offsets[i, 1], rdd, th, dth * sd_k,
                                                      dth * sdd_k, ops=slosh.CASADI)
            demand, capacity, _ = slosh.friction_rows(ax, ay, az, dth * sdd_k, **spec)[grip_row]
            add((demand - m**2 * capacity) / G_M_S2**2, -ca.inf, 0.0)
    if robot_path is not None:
        # Joint limits through q'(s), q''(s) (B-spline interpolants of the exact IK samples).
        sg = np.asarray(robot_path.s)
        jd1 = ca.vertcat(*_interp_expr(sg, np.asarray(robot_path.dq_ds_rad), s_k, "dq_ds"))
        add(jd1 * sd_k / (KINEMATIC_MARGIN * np.asarray(robot_path.qd_max_rad_s)), -1.0, 1.0)
        if robot_path.qdd_max_rad_s2 is not None:
            jd2 = ca.vertcat(*_interp_expr(sg, np.asarray(robot_path.d2q_ds2_rad), s_k, "d2q_ds2"))
            add((jd2 * sd_k**2 + jd1 * sdd_k) / (KINEMATIC_MARGIN * np.asarray(robot_path.qdd_max_rad_s2)),
                -1.0, 1.0)
    node_fun = ca.Function("node_constraints", [zn, p_scale], [ca.vertcat(*gn)])

    # Residual sloshing after the stop: the free-energy bound at T, per constrained container.
    residual_fun = ca.Function("residual_bound", [zn, p_scale],
                               [ca.vertcat(*residual_rows(model, c, scaling, zn[3:], p_scale, nc))])

    if solver_name == "fatrop":
        try:
            return _build_stagewise(options, path, robot_path, tray, c, limits, constrained, step, collocation,
                                    n_eq_rows, n_mid_rows, node_fun, residual_fun, rollout, lbn, ubn, nx, nc,
                                    rho_ref, k_lim, u_ref, t0, transcription)
        except SolverError as exc:
            logger.warning("%s; solving with IPOPT instead", exc.one_line())
            solver_name = "ipopt"

    # The NLP, structured: maps over intervals and nodes (no full expansion: fast to build).
    T = ca.MX.sym("T")
    Xv = ca.MX.sym("X", nx * (N + 1))
    Uv = ca.MX.sym("U", N)
    p = ca.MX.sym("p")
    X = ca.reshape(Xv, nx, N + 1)
    U = ca.reshape(Uv, 1, N)
    hT = T / N
    n_mid = 4 * nc * N if transcription == "hermite-simpson" else 0
    Mv = ca.MX.sym("M", n_mid)
    if n_mid:
        M = ca.reshape(Mv, 4 * nc, N)
    else:  # RK4 shooting in the same interval form: defect = step(z_k) - z_{k+1}
        M = ca.MX(0, N)
        collocation = ca.Function("shooting", [z, z1, uh, h, ca.SX.sym("zm0", 0), p_mid],
                                  [step(z, uh, h) - z1])
    defects = collocation.map(N)(X[:, :N], X[:, 1:], U, ca.repmat(hT, 1, N), M, ca.repmat(p, 1, N))
    n_def = int(defects.numel())
    g_nodes = node_fun.map(N + 1)(X, ca.repmat(p, 1, N + 1))
    g_res = residual_fun(X[:, N], p)
    g_all = ca.vertcat(ca.vec(defects), ca.vec(g_nodes), g_res)
    if n_mid:
        lb_int = np.tile(np.concatenate([np.zeros(n_eq_rows), -np.inf * np.ones(n_mid_rows)]), N)
        ub_int = np.zeros(n_def)
    else:
        lb_int = ub_int = np.zeros(n_def)
    lbg = np.concatenate([lb_int, np.tile(lbn, N + 1), -np.inf * np.ones(nc)])
    ubg = np.concatenate([ub_int, np.tile(ubn, N + 1), np.zeros(nc)])
    w = ca.vertcat(T, Xv, Uv, Mv)
    jerk_interval = hT if options.jerk_cost == "integral" else 1.0 / N
    cost = T + options.jerk_weight_s6 * jerk_interval * u_ref**2 * ca.sumsqr(Uv)
    nlp = {"x": w, "f": cost, "g": g_all, "p": p}

    lbx, ubx = _variable_bounds(options, nx, n_mid)

    solver_opts: dict[str, Any] = {"print_time": False, "expand": options.expand}
    jit_diag: dict[str, Any] = {}
    if options.structured_derivatives:
        jac_g_fun, hess_fun = _structured_derivatives(
            N, nx, n_mid // N, collocation, node_fun, residual_fun, w, p, g_all, T, X, U, M,
            options.jerk_weight_s6 * u_ref**2, options.jerk_cost == "integral")
        if _jit_enabled(options):
            from sloshplan.jit import compile_functions

            try:
                (jac_g_fun, hess_fun), jit_diag = compile_functions([jac_g_fun, hess_fun], "sloshplan_ocp")
            except RuntimeError as exc:
                logger.warning("OCP derivatives not compiled (%s); using the CasADi virtual machine", exc)
                jit_diag = {"jit_error": str(exc)}
        elif options.expand:
            jac_g_fun, hess_fun = jac_g_fun.expand(), hess_fun.expand()
        solver_opts.update({"jac_g": jac_g_fun, "hess_lag": hess_fun})
    solver_opts.update(_ipopt_time_limits(options))
    solver_opts.update({
        "ipopt.print_level": 0, "ipopt.sb": "yes", "ipopt.max_iter": options.max_iterations,
        "ipopt.tol": options.tolerance, "ipopt.mu_strategy": "adaptive",
        "ipopt.linear_solver": "mumps",
        "ipopt.mumps_pivot_order": MUMPS_PIVOT_ORDER,
    })
    if options.warm_barrier:
        # Every start is a stretched, sloshing-feasible law or a previous optimum: begin with a
        # small barrier parameter. Measured iterations, default -> these: matrix_arc 42 -> 29,
        # trajectory_2_4 75 -> 45, experiment_2 60 -> 33, semicircle 13 -> 10 (trajectory_1a_8
        # 29 -> 47). A multiplier push of 1e-3 (IPOPT's default) stalled MUMPS on a non-binding case.
        solver_opts.update({"ipopt.warm_start_init_point": "yes", "ipopt.mu_init": IPOPT_WARM_MU_INIT,
                            "ipopt.warm_start_mult_bound_push": IPOPT_WARM_MULT_PUSH})
    solver = ca.nlpsol("refine", "ipopt", nlp, solver_opts)

    wall = time.perf_counter() - t0
    logger.debug("built sloshing OCP: %d variables, %d constraints in %.3f s", w.numel(), lbg.size, wall)
    return RefinementProblem(
        path=path, robot_path=robot_path, tray=tray, constants=c, limits=limits, options=options,
        constrained=constrained, solver=solver, rollout=rollout, lbx=lbx, ubx=ubx,
        lbg=lbg, ubg=ubg, rho_ref_m=rho_ref, limit_over_ref=k_lim, u_ref=u_ref,
        build_wall_s=wall, n_constraints=int(lbg.size), n_variables=int(w.numel()),
        build_diagnostics={"build_wall_s": wall, **jit_diag}, solver_name="ipopt", transcription=transcription,
    )


def _build_stagewise(options: RefineOptions, path: GeometricPath, robot_path: RobotPath | None,
                     tray: TrayLayout, c: slosh.SloshConstants, limits: SloshLimits,
                     constrained: tuple[int, ...], step: Any, collocation: Any, n_eq_rows: int,
                     n_mid_rows: int, node_fun: Any, residual_fun: Any, rollout: Any, lbn: list[float],
                     ubn: list[float], nx: int, nc: int, rho_ref: float, k_lim: float, u_ref: float,
                     t0: float, transcription: str) -> RefinementProblem:
    """The same OCP laid out stage by stage for FATROP.

    Stage k holds the state x_k = [T_k, z_k] (T is carried as a constant state) and the control
    u_k: the jerk for RK4 shooting, whose dynamics x_{k+1} = [T_k, step(z_k, u_k)] are explicit;
    for Hermite-Simpson [jerk, midpoint states, next node states z1], with x_{k+1} = [T_k, z1]
    and the collocation defects as equality path constraints of the stage, so FATROP solves the
    very NLP that IPOPT does. Constraints come as [gap_k, path_k] per stage, then [path_N,
    residual]. The NLP vector re-indexes the canonical one [T, X, U, M] (`stage_index`). The
    NLP's functions (value, gradient, Jacobian, Lagrangian Hessian) are assembled from per-stage
    SX derivatives and compiled once into the disk cache.
    """
    import casadi as ca

    N = options.n_intervals
    hermite = transcription == "hermite-simpson"
    nm = 4 * nc if hermite else 0
    nxs = 1 + nx  # stage state [T, z]
    nb = nxs + 1 + (nm + nx if hermite else 0)  # stage block [T, z, u (, zm, z1)]
    jerk_cost = options.jerk_weight_s6 * u_ref**2
    integral = options.jerk_cost == "integral"

    # One stage, symbolic: v = [T, z, u (, zm, z1)], the next stage state xn, the parameter.
    v = ca.SX.sym("v", nb)
    xn = ca.SX.sym("xn", nxs)
    ps = ca.SX.sym("p")
    vT, vz, vu = v[0], v[1:nxs], v[nxs]
    if hermite:
        vm, vz1 = v[nxs + 1:nxs + 1 + nm], v[nxs + 1 + nm:]
        g_stage = ca.vertcat(xn - ca.vertcat(vT, vz1), collocation(vz, vz1, vu, vT / N, vm, ps),
                             node_fun(vz, ps))
        path_lb = np.concatenate([np.zeros(n_eq_rows), -np.inf * np.ones(n_mid_rows), lbn])
        path_ub = np.concatenate([np.zeros(n_eq_rows + n_mid_rows), ubn])
    else:
        g_stage = ca.vertcat(xn - ca.vertcat(vT, step(vz, vu, vT / N)), node_fun(vz, ps))
        path_lb, path_ub = np.asarray(lbn, float), np.asarray(ubn, float)
    c_stage = jerk_cost * (vT / N if integral else 1.0 / N) * vu**2
    ng_s = int(g_stage.numel())
    lam_s = ca.SX.sym("lam_s", ng_s)
    sig = ca.SX.sym("sigma")
    vv = ca.vertcat(v, xn)
    J_s = ca.jacobian(g_stage, vv)
    H_s = ca.hessian(sig * c_stage + ca.dot(lam_s, g_stage), v)[0]
    zN = ca.SX.sym("zN", nxs)
    g_last = ca.vertcat(node_fun(zN[1:], ps), residual_fun(zN[1:], ps))
    ng_l = int(g_last.numel())
    lam_l = ca.SX.sym("lam_l", ng_l)
    J_l = ca.jacobian(g_last, zN)
    H_l = ca.hessian(ca.dot(lam_l, g_last), zN)[0]
    f_stage = ca.Function("stage", [v, xn, ps], [g_stage])
    f_cost = ca.Function("stage_cost", [v], [c_stage, ca.gradient(c_stage, v)])
    f_jac = ca.Function("stage_jac", [v, xn, ps], [ca.vertcat(*J_s.nonzeros())])
    f_hess = ca.Function("stage_hess", [v, ps, lam_s, sig], [ca.vertcat(*H_s.nonzeros())])
    f_last = ca.Function("last", [zN, ps], [g_last])
    f_ljac = ca.Function("last_jac", [zN, ps], [ca.vertcat(*J_l.nonzeros())])
    f_lhess = ca.Function("last_hess", [zN, ps, lam_l], [ca.vertcat(*H_l.nonzeros())])

    # The whole NLP over w = [x_0, u_0, ..., x_{N-1}, u_{N-1}, x_N].
    n_w = N * nb + nxs
    n_g = N * ng_s + ng_l
    w = ca.MX.sym("x", n_w)
    p = ca.MX.sym("p")
    lam_f = ca.MX.sym("lam_f")
    lam_g = ca.MX.sym("lam_g", n_g)
    W = ca.reshape(w[:N * nb], nb, N)
    x_last = w[N * nb:]
    X_next = ca.horzcat(W[:nxs, 1:], x_last)
    P = ca.repmat(p, 1, N)
    G = f_stage.map(N)(W, X_next, P)
    C, GC = f_cost.map(N)(W)
    g_all = ca.vertcat(ca.vec(G), f_last(x_last, p))
    f_all = W[0, 0] + ca.sum2(C)
    grad_f = ca.vertcat(ca.vec(GC), ca.MX.zeros(nxs, 1)) + ca.DM(np.eye(n_w, 1))
    jr, jc = (np.array(a, int) for a in J_s.sparsity().get_triplet())
    lr, lc = (np.array(a, int) for a in J_l.sparsity().get_triplet())
    J_rows = np.concatenate([k * ng_s + jr for k in range(N)] + [N * ng_s + lr])
    J_cols = np.concatenate([k * nb + jc for k in range(N)] + [N * nb + lc])
    jac = _assemble(n_g, n_w, J_rows, J_cols,
                    ca.vertcat(ca.vec(f_jac.map(N)(W, X_next, P)), f_ljac(x_last, p)))
    hr, hc = (np.array(a, int) for a in H_s.sparsity().get_triplet())
    qr, qc = (np.array(a, int) for a in H_l.sparsity().get_triplet())
    H_rows = np.concatenate([k * nb + hr for k in range(N)] + [N * nb + qr])
    H_cols = np.concatenate([k * nb + hc for k in range(N)] + [N * nb + qc])
    LS = ca.reshape(lam_g[:N * ng_s], ng_s, N)
    hess = _assemble(n_w, n_w, H_rows, H_cols,
                     ca.vertcat(ca.vec(f_hess.map(N)(W, P, LS, ca.repmat(lam_f, 1, N))),
                                f_lhess(x_last, p, lam_g[N * ng_s:])))
    grad_lag = lam_f * grad_f + ca.mtimes(jac.T, lam_g)
    grad_p = ca.gradient(lam_f * f_all + ca.dot(lam_g, g_all), p)
    functions = [
        ca.Function("nlp", [w, p], [f_all, g_all], ["x", "p"], ["f", "g"]),
        ca.Function("nlp_f", [w, p], [f_all], ["x", "p"], ["f"]),
        ca.Function("nlp_g", [w, p], [g_all], ["x", "p"], ["g"]),
        ca.Function("nlp_grad_f", [w, p], [grad_f], ["x", "p"], ["grad_f_x"]),
        ca.Function("nlp_grad", [w, p, lam_f, lam_g], [f_all, g_all, grad_lag, grad_p],
                    ["x", "p", "lam_f", "lam_g"], ["f", "g", "grad_gamma_x", "grad_gamma_p"]),
        ca.Function("nlp_jac_g", [w, p], [g_all, jac], ["x", "p"], ["g", "jac_g_x"]),
        ca.Function("nlp_hess_l", [w, p, lam_f, lam_g], [grad_lag, hess], ["x", "p", "lam_f", "lam_g"],
                    ["grad_gamma_x", "hess_gamma_x_x"]),
    ]

    lbg = np.concatenate([np.tile(np.concatenate([np.zeros(nxs), path_lb]), N), lbn, -np.inf * np.ones(nc)])
    ubg = np.concatenate([np.tile(np.concatenate([np.zeros(nxs), path_ub]), N), ubn, np.zeros(nc)])
    equality = [bool(lo == hi) for lo, hi in zip(lbg, ubg)]
    ucol, mcol = 1 + nx * (N + 1), 1 + nx * (N + 1) + N
    xcol = lambda k: 1 + nx * k + np.arange(nx)  # noqa: E731  (canonical indices of node k)
    stage_cols = [np.concatenate([[0], xcol(k), [ucol + k]]
                                 + ([mcol + nm * k + np.arange(nm), xcol(k + 1)] if hermite else []))
                  for k in range(N)]
    index = np.concatenate(stage_cols + [np.concatenate([[0], xcol(N)])])

    lbx, ubx = _variable_bounds(options, nx, nm * N)
    lbx_f, ubx_f = lbx[index], ubx[index]
    if hermite:  # the copy z1 of the next node carries no bound of its own (the node has them)
        for k in range(N):
            cols = k * nb + nxs + 1 + nm + np.arange(nx)
            lbx_f[cols], ubx_f[cols] = -np.inf, np.inf
    solver_opts: dict[str, Any] = {
        "print_time": False, "structure_detection": "auto", "equality": equality,
        "fatrop.print_level": 0, "fatrop.max_iter": options.max_iterations, "fatrop.tol": options.tolerance}
    if options.warm_barrier:
        solver_opts["fatrop.mu_init"] = FATROP_MU_INIT
    t_jit = time.perf_counter()
    cg = ca.CodeGenerator("sloshplan_fatrop", {"with_header": False})
    for fn in functions:
        cg.add(fn)
    from sloshplan.jit import compiled_library

    try:
        library, hit = compiled_library(cg.dump(), "sloshplan_fatrop")
    except RuntimeError as exc:
        raise SolverError(f"FATROP needs the OCP compiled to C ({exc})", solver="fatrop",
                          status="not compiled") from exc
    try:
        solver = ca.nlpsol("refine", "fatrop", str(library), solver_opts)
    except RuntimeError as exc:
        raise SolverError(f"FATROP could not take the OCP ({str(exc).strip().splitlines()[-1][:200]})",
                          solver="fatrop", status="setup failed") from exc
    jit_diag = {"jit_cache_hit": hit, "jit_wall_s": time.perf_counter() - t_jit, "jit_library": str(library)}
    wall = time.perf_counter() - t0
    return RefinementProblem(
        path=path, robot_path=robot_path, tray=tray, constants=c, limits=limits, options=options,
        constrained=constrained, solver=solver, rollout=rollout, lbx=lbx, ubx=ubx,
        lbg=lbg, ubg=ubg, rho_ref_m=rho_ref, limit_over_ref=k_lim, u_ref=u_ref,
        build_wall_s=wall, n_constraints=int(lbg.size), n_variables=int(lbx.size),
        build_diagnostics={"build_wall_s": wall, **jit_diag}, stage_index=index.astype(np.int64),
        solver_name="fatrop", transcription=transcription, stage_bounds=(lbx_f, ubx_f),
    )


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
    zs = np.asarray(problem.rollout(np.zeros(4 * nc), inputs))  # (4 nc, N)
    zs = np.hstack([np.zeros((4 * nc, 1)), zs])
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


def _kinematic_stretch(problem: RefinementProblem, law: TimeLaw) -> float:
    """Smallest factor by which `law` must be slowed to meet the OCP's (margined) kinematic bounds."""
    opts = problem.options
    t = np.linspace(0.0, law.t_end_s, 4 * opts.n_intervals + 1)
    s = np.clip(law.evaluate(t, 0), 0.0, 1.0)
    sd, sdd = law.evaluate(t, 1), law.evaluate(t, 2)
    d1, d2 = problem.path.derivative(s, 1), problem.path.derivative(s, 2)
    vel, acc = [0.0], [0.0]  # ratios to the bounds: velocity ~ 1/lambda, acceleration ~ 1/lambda^2
    rp = problem.robot_path
    if rp is not None:
        vel.append(float(np.max(np.abs(rp.dq_ds_at(s) * sd[:, None]) / np.asarray(rp.qd_max_rad_s))))
        if rp.qdd_max_rad_s2 is not None:
            qdd = rp.d2q_ds2_at(s) * (sd**2)[:, None] + rp.dq_ds_at(s) * sdd[:, None]
            acc.append(float(np.max(np.abs(qdd) / np.asarray(rp.qdd_max_rad_s2))))
    if opts.tray_velocity_m_s:
        vel.append(float(np.max(np.linalg.norm(d1, axis=1) * sd)) / opts.tray_velocity_m_s)
    if opts.tray_acceleration_m_s2:
        a = d2 * (sd**2)[:, None] + d1 * sdd[:, None]
        acc.append(float(np.max(np.linalg.norm(a, axis=1))) / opts.tray_acceleration_m_s2)
    dth = abs(problem.path.dtheta_ds_rad)
    if opts.yaw_rate_rad_s and dth:
        vel.append(dth * float(np.max(np.abs(sd))) / opts.yaw_rate_rad_s)
    if opts.yaw_acceleration_rad_s2 and dth:
        acc.append(dth * float(np.max(np.abs(sdd))) / opts.yaw_acceleration_rad_s2)
    return max(max(vel), math.sqrt(max(acc)), 1e-3) / KINEMATIC_MARGIN


def feasible_guess(problem: RefinementProblem, law: TimeLaw, *, eta_scale: float = 1.0
                   ) -> tuple[np.ndarray, float]:
    """`law` stretched (or shrunk) in time to the shortest duration that meets the kinematic
    bounds and keeps the model's node sloshing within GUESS_MARGIN of the OCP limit.

    Returns the initial NLP vector and that duration (s).
    """
    N = problem.options.n_intervals
    target = GUESS_MARGIN * eta_scale

    def fits(duration: float) -> bool:
        return _guess_peak(problem, *_law_on_grid(law, duration, N), duration)[0] <= target

    lo = hi = law.t_end_s * _kinematic_stretch(problem, law)
    grow = 0
    while not fits(hi):
        lo, hi = hi, hi * 1.5
        grow += 1
        if grow > 30:
            raise InfeasibleError("no time scaling of the initial law meets the sloshing limit",
                                  constraint="slosh.eta_limit_m")
    if grow:
        while hi - lo > 1e-3 * hi:  # bisection on the duration
            mid = 0.5 * (lo + hi)
            lo, hi = (lo, mid) if fits(mid) else (mid, hi)
    nodes, jerk = _law_on_grid(law, hi, N)
    _, zs = _guess_peak(problem, nodes, jerk, hi)
    X = np.vstack([nodes, zs])
    u = np.clip(jerk / problem.u_ref, -1.0, 1.0) if problem.options.jerk_max else jerk / problem.u_ref
    mids = 0.5 * (zs[:, :-1] + zs[:, 1:]) if problem.n_midpoints else zs[:, :0]
    w0 = np.concatenate([[hi], X.ravel(order="F"), u, mids.ravel(order="F")])
    return w0, hi


def _guess_cost(problem: RefinementProblem, w0: np.ndarray) -> float:
    """The OCP's cost T + k h sum(u^2) at an initial vector."""
    T, _, U = _unpack(problem, w0)
    per = T if problem.options.jerk_cost == "integral" else 1.0
    return T + problem.options.jerk_weight_s6 * per / problem.options.n_intervals * float(np.sum(U**2))


def warm_start(problem: RefinementProblem, law: TimeLaw, *, eta_scale: float = 1.0
               ) -> tuple[np.ndarray, str]:
    """The cheapest feasible stretch of `law` or of the smooth thesis laws (poly-7, modified
    trapezoid): a kinematic (toppra) law jumps in acceleration, which a jerk-penalized OCP pays for.
    """
    from sloshplan.stages.laws import initial_law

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


def _unpack(problem: RefinementProblem, w: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    N, nx = problem.options.n_intervals, problem.n_states
    T = float(w[0])
    X = w[1:1 + nx * (N + 1)].reshape((nx, N + 1), order="F")
    U = w[1 + nx * (N + 1):1 + nx * (N + 1) + N] * problem.u_ref
    return T, X, U


def _status_text(solver_name: str, stats: Mapping[str, Any]) -> str:
    """The solver's return status as text (FATROP reports an integer code, 0 on success)."""
    status = stats.get("return_status", stats.get("success"))
    if solver_name == "fatrop":
        return "Solve_Succeeded" if stats.get("success", False) else f"fatrop_code_{status}"
    return str(status)


def solve_refinement(problem: RefinementProblem, guess: TimeLaw | np.ndarray, *,
                     eta_scale: float = 1.0, smooth_alternatives: bool = True) -> TimeLaw:
    """Solve the built OCP from `guess` (a law, stretched to be feasible, or an NLP vector).

    `eta_scale` (<= 1) tightens the OCP's sloshing limits. Raises SolverError with the solver's
    status when it does not succeed.
    """
    start = "vector"
    if isinstance(guess, TimeLaw) and smooth_alternatives:
        w0, start = warm_start(problem, guess, eta_scale=eta_scale)
    elif isinstance(guess, TimeLaw):
        w0, start = feasible_guess(problem, guess, eta_scale=eta_scale)[0], guess.source
    else:
        w0 = np.asarray(guess, float)
    idx = problem.stage_index
    sol, wall, timed_out, limit_key = _run_solver(problem, w0, eta_scale)
    stats = problem.solver.stats()
    status = _status_text(problem.solver_name, stats)
    w = np.asarray(sol["x"]).ravel()
    if idx is not None:
        w_c = np.empty(problem.lbx.size)
        w_c[idx] = w
        w = w_c
    T, X, U = _unpack(problem, w)
    iters = int(stats.get("iter_count", -1))
    if timed_out and (problem.solver_name == "fatrop" or not stats.get("success", False)):
        raise SolverError(f"the sloshing OCP reached its wall-time limit ({limit_key}) "
                          f"after {iters} iterations, {wall:.1f} s", solver=problem.solver_name,
                          status=status if problem.solver_name != "fatrop" else "max_solve_s exceeded",
                          iterations=iters, t_end_s=T, wall_s=wall)
    if not stats.get("success", False):
        raise SolverError("the sloshing OCP did not converge", solver=problem.solver_name, status=status,
                          iterations=iters, t_end_s=T)
    t_nodes = np.linspace(0.0, T, problem.options.n_intervals + 1)
    law = TimeLaw.from_jerk(t_nodes, U, source="ocp", status=status, diagnostics={
        "solver": problem.solver_name, "transcription": problem.transcription, "status": status,
        "iterations": iters, "solve_time_s": wall,
        "t_end_s": T, "cost": float(sol["f"]), "eta_scale": eta_scale, "model": problem.options.model,
        "n_intervals": problem.options.n_intervals, "constrained": list(problem.constrained),
        "warm_start": start, "w_opt": w,
    })
    return law


# ---------------------------------------------------------------------------------------------
# Build + solve + continuous-time NL check, tightened until it passes
# ---------------------------------------------------------------------------------------------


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
    friction: FrictionCheck | None = None  # the dense friction check (loosely placed containers)


def _verify(problem: RefinementProblem, law: TimeLaw) -> Verification:
    from sloshplan.stages.verify import verify

    return verify(PathMotion(problem.path, law), problem.tray, problem.constants, problem.limits,
                  model=problem.options.verify_model, rest_s=problem.options.rest_s)


def _check_friction(problem: RefinementProblem, law: TimeLaw) -> FrictionCheck | None:
    """The dense friction check of every container (None without friction rows)."""
    if problem.options.friction is None:
        return None
    return check_friction(PathMotion(problem.path, law), problem.tray, problem.constants.radius_m,
                          problem.options.friction)


def _friction_replan(problem: RefinementProblem, law: TimeLaw, fric: FrictionCheck, rnd: int
                     ) -> tuple[RefinementProblem, np.ndarray]:
    """A friction row broke between nodes: the problem rebuilt with its capacity margin shrunk by
    the excess (as the sloshing limit is tightened), and the start from this optimum."""
    margin = tightened_margin(problem.options.friction, fric)
    logger.info("round %d: friction %s ratio %.6f > 1 between nodes; re-planning with margin %.6f",
                rnd, fric.worst_row, fric.worst_ratio, margin)
    options = replace(problem.options, friction=replace(problem.options.friction, margin=margin))
    new = build_refinement(problem.path, problem.robot_path, problem.tray, problem.constants, problem.limits,
                           options)
    return new, _rescaled_start(problem, new, np.asarray(law.diagnostics["w_opt"]))


def _in_round(exc: SolverError, rnd: int) -> SolverError:
    """The same error, its message and details naming the round."""
    exc.message = f"round {rnd}: {exc.message}"
    exc.args = (exc.message,)
    exc.details["round"] = rnd
    return exc


def refine(path: GeometricPath, robot_path: RobotPath | None, tray: TrayLayout,
           constants: slosh.SloshConstants, limits: SloshLimits, options: RefineOptions, *,
           guess: TimeLaw) -> RefinementResult:
    """Shortest law along `path` whose NL-checked sloshing stays under the limits (all containers).

    Solves the OCP from `guess` (stretched until feasible), checks the result with the
    continuous-time verifier on every container, and while the check fails scales the OCP's limit
    by limit/peak and re-solves from the previous optimum (at most options.max_rounds rounds).
    """
    starts: list[tuple[str, TimeLaw]] = [("guess", guess)]
    if options.multi_start:
        from sloshplan.stages.laws import INITIAL_LAWS, initial_law

        starts += [(name, initial_law(name, MULTI_START_DURATION_S)) for name in INITIAL_LAWS]
    args = [(path, robot_path, tray, constants, limits, options, name, law) for name, law in starts]
    if len(args) > 1 and (os.cpu_count() or 1) > 1:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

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


@dataclass(frozen=True)
class _StartFailure:
    """A multi-start job that gave no verified plan: its one-line error and solver status."""

    message: str
    status: str


def _solve_start(args: tuple) -> "RefinementResult | _StartFailure":
    """One start of the multi-start (a process-pool job): the result, or why it failed."""
    path, robot_path, tray, constants, limits, options, name, law = args
    try:
        problem = build_refinement(path, robot_path, tray, constants, limits, options)
        return _refine_from(problem, law, name)
    except (SolverError, VerificationError, InfeasibleError) as exc:
        logger.info("start %s failed: %s", name, exc)
        if not options.multi_start:  # a single start: keep the specific error for the report
            raise
        return _StartFailure(f"{name}: {exc.one_line()}", getattr(exc, "status", type(exc).__name__))


def _rescaled_start(old: RefinementProblem, new: RefinementProblem, w: np.ndarray) -> np.ndarray:
    """An optimum of `old` as a start for `new` (same T, node states and jerk; Hermite-Simpson
    midpoints kept, dropped or made the node average as `new` needs); the sloshing states are
    rescaled, since each model scales them by its own height gain."""
    N, nx = old.options.n_intervals, old.n_states
    ratio = old.rho_ref_m / new.rho_ref_m
    n_head = 1 + nx * (N + 1) + N
    head = w[:n_head].copy()
    X = head[1:1 + nx * (N + 1)].reshape((nx, N + 1), order="F")
    X[3:] *= ratio
    head[1:1 + nx * (N + 1)] = X.ravel(order="F")
    if new.n_midpoints == old.n_midpoints:
        mids = w[n_head:] * ratio
    elif new.n_midpoints:
        mids = (0.5 * (X[3:, :-1] + X[3:, 1:])).ravel(order="F")
    else:
        mids = w[:0]
    return np.concatenate([head, mids])


def _refine_from(problem: RefinementProblem, guess: TimeLaw, start_name: str) -> RefinementResult:
    options = problem.options
    history: list[dict[str, Any]] = []
    scale = OCP_LIMIT_MARGIN
    w_start: TimeLaw | np.ndarray = guess
    solve_total = 0.0
    build_total = problem.build_wall_s
    for rnd in range(1, options.max_rounds + 1):
        fallback = None
        budget.check_time(f"round {rnd} of the sloshing OCP")
        try:
            law = solve_refinement(problem, w_start, eta_scale=scale, smooth_alternatives=start_name == "guess")
        except SolverError as exc:
            if problem.solver_name != "fatrop" or exc.status in TIME_LIMIT_STATUSES:
                raise _in_round(exc, rnd) from None
            # FATROP has no feasibility restoration phase: let IPOPT have this round (and the rest).
            logger.warning("round %d: %s; solving it with IPOPT", rnd, exc.one_line())
            fallback = f"fatrop: {exc.status}"
            options = replace(options, solver="ipopt")
            previous = problem
            problem = build_refinement(problem.path, problem.robot_path, problem.tray, problem.constants,
                                       problem.limits, options)
            build_total += problem.build_wall_s
            if isinstance(w_start, np.ndarray):
                w_start = _rescaled_start(previous, problem, w_start)
            try:
                law = solve_refinement(problem, w_start, eta_scale=scale, smooth_alternatives=start_name == "guess")
            except SolverError as exc2:
                raise _in_round(exc2, rnd) from None
        solve_total += law.diagnostics["solve_time_s"]
        ver = _verify(problem, law)
        fric = _check_friction(problem, law)
        history.append({
            "round": rnd, "start": start_name, "model": options.model, "eta_scale": scale,
            "t_end_s": law.t_end_s, "solver": law.diagnostics["solver"], "fallback_from": fallback,
            "status": law.status, "iterations": law.diagnostics["iterations"],
            "solve_time_s": law.diagnostics["solve_time_s"], "eta_max_m": ver.eta_max_m,
            "eta_residual_max_m": ver.eta_residual_max_m, "passed": ver.passed,
            **({} if fric is None else {"friction_ratio_max": fric.worst_ratio, "friction_row": fric.worst_row,
                                        "friction_passed": fric.passed,
                                        "friction_margin": options.friction.margin}),
        })
        logger.info("round %d: T = %.4f s, NL peak %.3f mm, passed %s", rnd, law.t_end_s,
                    ver.eta_max_m * 1e3, ver.passed)
        if ver.passed and (fric is None or fric.passed):
            diag = dict(law.diagnostics)
            diag.pop("w_opt", None)
            diag.update({"rounds": rnd, "start": start_name})
            final = TimeLaw(law.breaks_s, law.coeffs, source="ocp", status=law.status, diagnostics=diag)
            return RefinementResult(law=final, verification=ver, rounds=rnd, solve_time_s=solve_total,
                                    build_time_s=build_total, history=tuple(history), friction=fric)
        if fric is not None and not fric.passed:
            problem, w_start = _friction_replan(problem, law, fric, rnd)
            options = problem.options
            build_total += problem.build_wall_s
            if not ver.passed:
                scale *= tightening(ver) * TIGHTEN_SAFETY
            continue
        switch = (options.switch_to_verify_model and options.model != options.verify_model
                  and options.verify_model in OCP_MODELS)
        if switch:
            # The OCP's model and the checker disagree (L_p vs NL at large amplitude, or after the
            # stop): re-plan with the checker's model, warm-started from this optimum, instead of
            # shrinking a limit the OCP model does not see.
            logger.info("round %d: %s plan fails the %s check; re-planning with %s", rnd, options.model,
                        options.verify_model, options.verify_model)
            options = replace(options, model=options.verify_model)
            previous = problem
            problem = build_refinement(problem.path, problem.robot_path, problem.tray, problem.constants,
                                       problem.limits, options)
            build_total += problem.build_wall_s
            w_start = _rescaled_start(previous, problem, np.asarray(law.diagnostics["w_opt"]))
            continue
        scale *= tightening(ver) * TIGHTEN_SAFETY
        w_start = np.asarray(law.diagnostics["w_opt"])
    if ver.passed:
        raise VerificationError(
            f"the friction check still fails after {options.max_rounds} rounds ({fric.worst_row} ratio "
            f"{fric.worst_ratio:.6f} > 1)", verification=ver, history=history, friction=fric.summary())
    raise VerificationError(
        f"the NL check still fails after {options.max_rounds} tightening rounds "
        f"(peak {ver.eta_max_m * 1e3:.2f} mm, residual {ver.eta_residual_max_m * 1e3:.2f} mm, "
        f"limit {ver.eta_limit_m * 1e3:.2f} mm)", verification=ver, history=history)
