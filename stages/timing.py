"""Timing stage: GeometricPath (+ RobotPath) -> time-optimal, rest-to-rest TimeLaw (toppra).

Constraints, in toppra's variables u = sdd, x = sd^2 on a grid of s in [0, 1]:

- joint velocity  |q'_j(s)| sd <= qd_max_j         -> x <= (qd_max_j / |q'_j|)^2
- joint accel.    |q'_j u + q''_j x| <= qdd_max_j  (only if the robot's qdd limits are known)
- tray velocity   |r'(s)| sd <= v                  -> x <= v^2 / |r'|^2 (exact norm bound)
- tray accel.     |r' u + r'' x| <= a: a 2-D ellipse in (u, x); written as |R [u, x]| <= a with
                  [r', r''] = Q R, and replaced by the inscribed regular polygon with
                  ``ACCEL_POLYGON_SIDES`` sides, one vertex on the r' axis (exact on straight
                  lines, at most 1 - cos(pi / sides) conservative elsewhere)
- yaw rate        |theta'| sd <= w                 -> x <= w^2 / theta'^2
- yaw accel.      |theta' u| <= alpha              -> |u| <= alpha / |theta'|  (theta'' = 0)

The accelerations use toppra's "interpolation" discretization. toppra's grid result (s_i, sd_i)
becomes an exact piecewise quadratic s(t): constant path acceleration u_i = (x_{i+1} - x_i) /
(2 ds_i) on each grid interval, duration 2 ds_i / (sd_i + sd_{i+1}).
Velocity bounds (joint, tray) are imposed on the whole grid interval, not only at its ends:
on [s_i, s_i+1] the law has x(s) = x_i + 2 u_i (s - s_i) (constant u), so |q'_j(s)|^2 x(s) <= qd_j^2
at ``VELOCITY_SUBSAMPLES`` + 1 points of the interval is linear in (u_i, x_i): a canonical linear
constraint per grid point. q'(s) between IK samples is the cubic Hermite of the exact q' with the
exact q'' as slopes. Acceleration bounds hold at the grid points (both sides of each point).
"""

from __future__ import annotations

import logging
import math
import sys
import time
import types
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.interpolate import CubicHermiteSpline

from sloshplan.errors import InfeasibleError
from sloshplan.stages.artifacts import GeometricPath, RobotPath, TimeLaw

logger = logging.getLogger(__name__)

#: Sides of the polygon replacing the tray acceleration ellipse.
ACCEL_POLYGON_SIDES = 32
#: |q'_j|, |r'|, |theta'| below this count as zero (no velocity bound from that term).
TINY_DERIVATIVE = 1e-12
#: Points per grid interval (plus its end) where the velocity bounds are imposed.
VELOCITY_SUBSAMPLES = 16
#: Stand-in for "no bound" on x = sd^2 in the scaled problem; reaching it means unbounded.
X_CAP_SCALED = 1e8
#: Grid points within this relative distance of a bound count as "on" it (diagnostics).
ACTIVE_RTOL = 1e-3
#: Limits at or above this are treated as absent (RobotPath stores unknown limits as 1e30).
UNLIMITED = 1e29


@dataclass(frozen=True)
class TimingLimits:
    """Kinematic tray bounds (None disables one): tray speed (m/s), tray acceleration (m/s^2),
    yaw rate (rad/s), yaw acceleration (rad/s^2)."""

    tray_velocity_m_s: float | None = None
    tray_acceleration_m_s2: float | None = None
    yaw_rate_rad_s: float | None = None
    yaw_acceleration_rad_s2: float | None = None

    def __post_init__(self) -> None:
        for name in ("tray_velocity_m_s", "tray_acceleration_m_s2", "yaw_rate_rad_s", "yaw_acceleration_rad_s2"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive and finite (or None)")


# ---------------------------------------------------------------------------------------------
# The constraint data on the grid (plain arrays, independent of toppra)
# ---------------------------------------------------------------------------------------------


@dataclass
class _Bound:
    """One named constraint sampled on the grid; all bounds in unscaled units.

    Kinds: 'x' (x <= xmax), 'u' (|u| <= umax), 'lin' (F (a u + b x) <= g = 1, rows normalized, F shared, both sides of
    each grid point), 'xlin' (a u_i + b x_i <= 1 row-wise: bounds over the interval after s_i).
    """

    name: str
    kind: str
    xmax: np.ndarray | None = None
    umax: np.ndarray | None = None
    a: np.ndarray | None = None
    b: np.ndarray | None = None
    F: np.ndarray | None = None
    g: np.ndarray | None = None  # (m,)

    def utilization(self, x: np.ndarray, u_left: np.ndarray, u_right: np.ndarray) -> np.ndarray:
        """Per grid point, the largest (constraint value / bound) (<= 1 when satisfied)."""
        if self.kind == "x":
            with np.errstate(divide="ignore", invalid="ignore"):
                return np.where(self.xmax > 0, x / np.maximum(self.xmax, 1e-300), np.where(x > 0, np.inf, 0.0))
        if self.kind == "xlin":
            return (self.a * u_right[:, None] + self.b * x[:, None]).max(axis=1)
        uu = np.maximum(np.abs(u_left), np.abs(u_right))
        if self.kind == "u":
            return uu / np.maximum(self.umax, 1e-300)
        out = np.zeros_like(x)
        for u in (u_left, u_right):
            v = self.a * u[:, None] + self.b * x[:, None]  # (N+1, d)
            ratio = (v @ self.F.T) / self.g[None, :]
            out = np.maximum(out, ratio.max(axis=1))
        return out


def _interval_rows(bound_sq_fine: np.ndarray, grid: np.ndarray, sub: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows (a, b) of a u_i + b x_i <= 1 imposing x(s) <= bound_sq(s) on each interval.

    bound_sq_fine: the bound on x at the points of _fine(grid, sub) (inf = none). On interval i,
    x(s_i + lam ds_i) = x_i + 2 lam ds_i u_i for lam = k / sub, k = 0..sub. The last grid point
    gets the single row x_N <= bound there.
    """
    n = grid.size
    ds = np.diff(grid)
    lam = np.arange(sub + 1) / sub
    a = np.zeros((n, sub + 1))
    b = np.zeros((n, sub + 1))
    inv = np.where(np.isfinite(bound_sq_fine), 1.0 / np.maximum(bound_sq_fine, 1e-300), 0.0)
    for i in range(n - 1):
        w = inv[i * sub:i * sub + sub + 1]
        a[i] = 2.0 * lam * ds[i] * w
        b[i] = w
    b[-1, 0] = inv[-1]
    return a, b


def _fine(grid: np.ndarray, sub: int) -> np.ndarray:
    ds = np.diff(grid)
    frac = np.arange(sub) / sub
    return np.concatenate([(grid[:-1, None] + ds[:, None] * frac[None, :]).ravel(), grid[-1:]])


def _polygon(sides: int) -> tuple[np.ndarray, float]:
    """Unit edge normals and edge distance of the regular polygon inscribed in the unit circle
    with a vertex at angle 0."""
    ang = (np.arange(sides) + 0.5) * 2 * np.pi / sides
    return np.column_stack([np.cos(ang), np.sin(ang)]), math.cos(math.pi / sides)


def _tray_bounds(path: GeometricPath, s: np.ndarray, limits: TimingLimits) -> list[_Bound]:
    out: list[_Bound] = []
    d1 = path.derivative(s, 1)
    d2 = path.derivative(s, 2)
    dth = path.dtheta_ds_rad
    speed = np.linalg.norm(d1, axis=1)
    if limits.tray_velocity_m_s is not None and np.any(speed > TINY_DERIVATIVE):
        fine_speed = np.linalg.norm(path.derivative(_fine(s, VELOCITY_SUBSAMPLES), 1), axis=1)
        with np.errstate(divide="ignore"):
            xmax = np.where(fine_speed > TINY_DERIVATIVE, limits.tray_velocity_m_s**2 / fine_speed**2, np.inf)
        a, b = _interval_rows(xmax, s, VELOCITY_SUBSAMPLES)
        out.append(_Bound("tray velocity", "xlin", a=a, b=b))
    if limits.tray_acceleration_m_s2 is not None:
        normals, edge = _polygon(ACCEL_POLYGON_SIDES)
        a_col = np.zeros((s.size, 2))
        b_col = np.zeros((s.size, 2))
        for i in range(s.size):
            A = np.column_stack([d1[i], d2[i]])
            if speed[i] > TINY_DERIVATIVE:
                t = d1[i] / speed[i]
                perp = d2[i] - t * (t @ d2[i])
                # R of the QR of A: [[|r'|, t.r''], [0, |r''_perp|]]
                a_col[i] = [speed[i], 0.0]
                b_col[i] = [t @ d2[i], np.linalg.norm(perp)]
            else:
                a_col[i] = [0.0, 0.0]
                b_col[i] = [np.linalg.norm(A[:, 1]), 0.0]
        if np.any(np.abs(a_col) + np.abs(b_col) > TINY_DERIVATIVE):
            bound = limits.tray_acceleration_m_s2 * edge
            out.append(_Bound("tray acceleration", "lin", a=a_col / bound, b=b_col / bound, F=normals,
                              g=np.ones(normals.shape[0])))
    if abs(dth) > TINY_DERIVATIVE:
        if limits.yaw_rate_rad_s is not None:
            out.append(_Bound("yaw rate", "x", xmax=np.full(s.size, (limits.yaw_rate_rad_s / dth) ** 2)))
        if limits.yaw_acceleration_rad_s2 is not None:
            out.append(_Bound("yaw acceleration", "u", umax=np.full(s.size, limits.yaw_acceleration_rad_s2 / abs(dth))))
    return out


def joint_velocity_spline(robot_path: RobotPath) -> CubicHermiteSpline:
    """q'(s) between the IK samples: cubic Hermite on the exact q' with the exact q'' as slopes."""
    return CubicHermiteSpline(np.asarray(robot_path.s), np.asarray(robot_path.dq_ds_rad),
                              np.asarray(robot_path.d2q_ds2_rad), axis=0)


def _joint_samples(robot_path: RobotPath, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(q'(s), q''(s)) at s: the exact samples if the grids agree, else Hermite interpolation."""
    rs = np.asarray(robot_path.s)
    if rs.size == s.size and np.allclose(rs, s, rtol=0, atol=1e-14):
        return np.asarray(robot_path.dq_ds_rad), np.asarray(robot_path.d2q_ds2_rad)
    dq = joint_velocity_spline(robot_path)
    return dq(s), dq.derivative()(s)


def _joint_bounds(robot_path: RobotPath, s: np.ndarray) -> list[_Bound]:
    out: list[_Bound] = []
    dq, d2q = _joint_samples(robot_path, s)
    vmax = np.asarray(robot_path.qd_max_rad_s)
    use = vmax < UNLIMITED
    if np.any(use):
        fine = np.abs(joint_velocity_spline(robot_path)(_fine(s, VELOCITY_SUBSAMPLES))[:, use])
        moving = fine > TINY_DERIVATIVE  # a joint at rest bounds nothing (inf), and is not divided by
        ratio = np.full(fine.shape, np.inf)
        ratio[moving] = (np.broadcast_to(vmax[use], fine.shape)[moving] / fine[moving]) ** 2
        a, b = _interval_rows(ratio.min(axis=1), s, VELOCITY_SUBSAMPLES)
        out.append(_Bound("joint velocity", "xlin", a=a, b=b))
    if robot_path.qdd_max_rad_s2 is not None:
        amax = np.asarray(robot_path.qdd_max_rad_s2)
        use = amax < UNLIMITED
        if np.any(use):
            k = int(np.sum(use))
            F = np.vstack([np.eye(k), -np.eye(k)])
            out.append(_Bound("joint acceleration", "lin", a=dq[:, use] / amax[use], b=d2q[:, use] / amax[use],
                              F=F, g=np.ones(2 * k)))
    return out


# ---------------------------------------------------------------------------------------------
# toppra glue
# ---------------------------------------------------------------------------------------------


class _PyplotOnUse(types.ModuleType):
    """Stands in for matplotlib.pyplot in toppra's modules: imports pyplot on first use."""

    def __getattr__(self, name: str) -> Any:
        import matplotlib.pyplot as plt

        return getattr(plt, name)


def import_toppra() -> None:
    """Import toppra without loading matplotlib.pyplot; no-op once toppra or pyplot is loaded.

    Two of toppra's modules import pyplot at module level for plot helpers sloshplan never calls
    (our figures draw on the Agg canvas). Loading pyplot was 0.3 s of the timing stage's first
    call (0.38 s of a planner's first plan). While toppra imports, sys.modules holds a stand-in
    for pyplot, which toppra's modules keep as their `plt` and which imports the real pyplot
    when one of those helpers uses it; any later `import matplotlib.pyplot` loads the real one.
    """
    if "toppra" in sys.modules or "matplotlib.pyplot" in sys.modules:
        return
    stand_in = _PyplotOnUse("matplotlib.pyplot", "imports matplotlib.pyplot on first use")
    sys.modules["matplotlib.pyplot"] = stand_in
    try:
        import toppra  # noqa: F401
    finally:
        if sys.modules.get("matplotlib.pyplot") is stand_in:
            del sys.modules["matplotlib.pyplot"]
        parent = sys.modules.get("matplotlib")
        if parent is not None and parent.__dict__.get("pyplot") is stand_in:
            del parent.pyplot


def _toppra_path(path: GeometricPath, robot_path: RobotPath | None):
    """The stacked path [q(s) (if any), x, y, z, theta] as a toppra geometric path on [0, 1]."""
    from toppra.interpolator import AbstractGeometricPath

    class _StackedPath(AbstractGeometricPath):
        def __init__(self) -> None:
            self._nj = 0 if robot_path is None else robot_path.n_joints

        def __call__(self, path_positions, order: int = 0):
            ss = np.atleast_1d(np.asarray(path_positions, dtype=float))
            if order == 0:
                tray = np.column_stack([path.position_m(ss), path.theta_rad(ss)])
            else:
                th = np.full(ss.size, path.dtheta_ds_rad if order == 1 else 0.0)
                tray = np.column_stack([path.derivative(ss, order), th])
            if robot_path is not None:
                if order == 0:
                    q = robot_path.q_at(ss)
                elif order == 1:
                    q = robot_path.dq_ds_at(ss)
                else:
                    q = robot_path.d2q_ds2_at(ss)
                tray = np.column_stack([q, tray])
            return tray if np.ndim(path_positions) else tray[0]

        @property
        def dof(self) -> int:
            return self._nj + 4

        @property
        def path_interval(self):
            return np.array([0.0, 1.0])

    return _StackedPath()


def _toppra_constraints(bounds: list[_Bound], scale: float):
    """toppra constraint objects for the bounds; x and u scaled by `scale` (time unit change)."""
    from toppra.constraint import DiscretizationType, LinearConstraint
    from toppra.constraint.linear_constraint import canlinear_colloc_to_interpolate

    class _Precomputed(LinearConstraint):
        def __init__(self, bound: _Bound) -> None:
            super().__init__()
            self.bound = bound
            self.identical = bound.kind in ("lin", "xlin")
            if bound.kind == "lin":
                self.discretization_type = DiscretizationType.Interpolation

        def compute_constraint_params(self, path, gridpoints, *args, **kwargs):
            b = self.bound
            n = gridpoints.size
            if b.kind == "x":
                xb = np.column_stack([np.zeros(n), np.minimum(b.xmax * scale, X_CAP_SCALED)])
                return None, None, None, None, None, None, xb
            if b.kind == "u":
                ub = np.minimum(b.umax * scale, X_CAP_SCALED)
                return None, None, None, None, None, np.column_stack([-ub, ub]), None
            c = np.zeros_like(b.a)
            if b.kind == "xlin":
                m = b.a.shape[1]
                return b.a / scale, b.b / scale, c, np.eye(m), np.ones(m), None, None
            a, bb, c, F, g, _, _ = canlinear_colloc_to_interpolate(b.a / scale, b.b / scale, c, b.F, b.g, None, None,
                                                                   gridpoints, identical=True)
            return a, bb, c, F, g, None, None

    return [_Precomputed(b) for b in bounds]


def _solve(path: GeometricPath, robot_path: RobotPath | None, bounds: list[_Bound], grid: np.ndarray,
           scale: float):
    import_toppra()
    import toppra.algorithm as algo
    from toppra.algorithm import ParameterizationReturnCode

    cap = _Bound("cap", "x", xmax=np.full(grid.size, X_CAP_SCALED / scale))
    inst = algo.TOPPRA(_toppra_constraints(bounds + [cap], scale), _toppra_path(path, robot_path),
                       gridpoints=grid, solver_wrapper="seidel")
    sdd, sd, _ = inst.compute_parameterization(0.0, 0.0)
    ok = inst.problem_data.return_code == ParameterizationReturnCode.Ok and sd is not None
    if not ok or not np.all(np.isfinite(sd)):
        return None, str(inst.problem_data.return_code)
    x = np.maximum(np.asarray(sd, dtype=float) ** 2, 0.0) / scale
    return x, "Ok"


def _scale_for(bounds: list[_Bound]) -> float:
    """Time-unit factor making the typical x bound O(1) (toppra's solvers like moderate numbers)."""
    refs = []
    for b in bounds:
        if b.kind == "x":
            v = b.xmax[np.isfinite(b.xmax) & (b.xmax > 0)]
            if v.size:
                refs.append(float(np.median(v)))
        elif b.kind == "u":
            refs.append(float(np.median(b.umax)))
        elif b.kind == "xlin":
            v = b.b[:, 0][b.b[:, 0] > 0]
            if v.size:
                refs.append(float(1.0 / np.median(v)))
        else:
            mag = np.linalg.norm(np.hstack([b.a, b.b]), axis=1)
            mag = mag[mag > TINY_DERIVATIVE]
            if mag.size:
                refs.append(float(np.min(b.g) / np.median(mag)))
    ref = min(refs) if refs else 1.0
    return 1.0 / max(ref, 1e-300)


def time_optimal(path: GeometricPath, robot_path: RobotPath | None, limits: TimingLimits, *,
                 n_gridpoints: int = 200) -> TimeLaw:
    """Time-optimal rest-to-rest s(t) along `path` under joint and tray limits (toppra).

    n_gridpoints = number of grid intervals. Raises InfeasibleError naming the constraint(s).
    """
    t0 = time.perf_counter()
    grid = np.linspace(0.0, 1.0, int(n_gridpoints) + 1)
    bounds = _tray_bounds(path, grid, limits)
    if robot_path is not None:
        bounds = _joint_bounds(robot_path, grid) + bounds
    if not bounds:
        raise InfeasibleError("no constraint bounds the motion (no robot and every tray limit disabled): "
                              "the time-optimal law is instantaneous", constraint="limits")
    scale = _scale_for(bounds)
    x, status = _solve(path, robot_path, bounds, grid, scale)
    if x is None:
        culprits = []
        for i, b in enumerate(bounds):
            rest = bounds[:i] + bounds[i + 1:]
            if rest and _solve(path, robot_path, rest, grid, _scale_for(rest))[0] is not None:
                culprits.append(b.name)
        names = ", ".join(culprits) if culprits else "the constraints together"
        raise InfeasibleError(f"toppra found no rest-to-rest law (return code {status}); infeasible because "
                              f"of: {names}", constraint=",".join(culprits) or "all")
    if np.max(x) * scale >= 0.5 * X_CAP_SCALED:
        i = int(np.argmax(x))
        raise InfeasibleError(f"the path velocity is unbounded near s = {grid[i]:.4f}: no limit constrains the "
                              "motion there (enable a tray limit)", constraint="limits")
    ds = np.diff(grid)
    sd = np.sqrt(x)
    u = (x[1:] - x[:-1]) / (2.0 * ds)
    denom = sd[:-1] + sd[1:]
    if np.any(denom <= 0):
        i = int(np.flatnonzero(denom <= 0)[0])
        raise InfeasibleError(f"toppra stops the motion inside the path (sd = 0 on [{grid[i]:.4f}, "
                              f"{grid[i + 1]:.4f}])", constraint="zero velocity")
    h = 2.0 * ds / denom
    breaks = np.concatenate([[0.0], np.cumsum(h)])
    coeffs = np.vstack([0.5 * u, sd[:-1], grid[:-1]])
    # which constraint binds where
    u_left = np.concatenate([[u[0]], u])
    u_right = np.concatenate([u, [u[-1]]])
    active, peak = {}, {}
    for b in bounds:
        util = b.utilization(x, u_left, u_right)
        peak[b.name] = float(np.max(util))
        active[b.name] = float(np.mean(util >= 1.0 - ACTIVE_RTOL))
    binding = max(active, key=active.get)
    diag = {
        "t_end_s": float(breaks[-1]), "solver": "toppra/seidel", "status": status, "grid_size": int(grid.size),
        "constraints": [b.name for b in bounds], "binding_constraint": binding,
        "active_fraction": active, "peak_utilization": peak, "time_scale": scale,
        "wall_s": time.perf_counter() - t0,
        "s_grid": grid.tolist(), "sd_grid": sd.tolist(),
    }
    logger.debug("time_optimal: t_end %.4f s, binding %s", breaks[-1], binding)
    return TimeLaw(breaks, coeffs, source="toppra", status="ok", diagnostics=diag)
