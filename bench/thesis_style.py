"""The thesis-style formulation of the assigned-path problem: a faithful, plain baseline.

What the thesis (sec. 3.2.2, 5.2.1) and MATRIX do, in CasADi Opti with MX and IPOPT defaults:
- state [s, sd, sdd, x_i, y_i, xd_i, yd_i for the constrained containers] (3.12), control
  u = jerk of s, N = 150 equal intervals of a free final time T (dt = T / N) (3.13a);
- direct multiple shooting with one classical RK4 step per interval, the right-hand side taken
  from ``stages.slosh`` (ops=CASADI; no equation is re-typed here);
- cost int_0^T (1 + k u^2) dt = T + k dt sum(u_j^2) (or MATRIX's T + k mean(u_j^2) with
  ``jerk_cost="mean"``);
- x(0) = 0, s(T) = 1, sd(T) = sdd(T) = 0, x_i(T) = y_i(T) = 0 (3.13c-d);
- eta_i <= eta_lim at every node (3.13e), written squared, gain^2 (x^2 + y^2) <= (eta_lim -
  vortex)^2 with eta_lim - vortex >= 0, because the sqrt of (2.39)/(2.46) has no derivative at
  rest, where the initial guess sits; gain and vortex come from ``stages.slosh``;
- residual (3.13f), ``residual="bound"`` (default): the free-energy bound of the model at T,
  ``slosh.residual_radius_bound_sq``, times gain^2 <= (residual_ratio eta_lim)^2 (the same
  residual criterion our OCP uses, so the two are compared on the same problem);
  ``residual="settle"``: MATRIX's settle phase, the motion ends at node 121 of N = 150, the last
  29 intervals (same dt, u = 0) are free sloshing with eta <= residual limit at their nodes;
- |u| <= u_max (3.13g); joint velocity limits |q'(s) sd| <= qd_max at the nodes (5.3i) when a
  RobotPath is given, q'(s) linearly interpolated from its grid;
- initial guess: the linear law s = t / 5 s, sd = 1/5, sdd = u = 0, sloshing states zero, T = 5 s.
No scaling, no warm start, no expand, default IPOPT options (print_level 0 only).
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np

from sloshplan.stages import slosh
from sloshplan.stages.artifacts import GeometricPath, RobotPath, SloshLimits, TimeLaw, TrayLayout

logger = logging.getLogger(__name__)

N_INTERVALS = 150
GUESS_DURATION_S = 5.0
T_MIN_S = 1e-2  # keeps dt positive while IPOPT explores
RESIDUAL_MODES = ("bound", "settle")
SETTLE_MOTION_FRACTION = 121.0 / 150.0
"""MATRIX's settle phase: of N = 150 intervals the motion ends at node 121, the rest is settling."""


def _ppoly_casadi(pp: Any, s: Any) -> list[Any]:
    """CasADi expressions of a scipy PPoly (vector valued, axis 0 = intervals) at symbol s."""
    import casadi as ca

    breaks = np.asarray(pp.x)
    coeffs = np.asarray(pp.c)  # (degree + 1, intervals, dims)
    out = []
    for dim in range(coeffs.shape[2]):
        expr = 0
        for j in range(breaks.size - 1):
            if breaks[j + 1] <= breaks[j]:
                continue
            ds = s - breaks[j]
            poly = 0
            for c in coeffs[:, j, dim]:
                poly = poly * ds + float(c)
            last = j == breaks.size - 2 or breaks[j + 1] >= breaks[-1]
            inside = ca.logic_and(s >= breaks[j], s <= breaks[j + 1] if last else s < breaks[j + 1])
            expr = expr + ca.if_else(inside, poly, 0)
        out.append(expr)
    return out


def _path_function(path: GeometricPath):
    """CasADi MX Function s -> (r'(s), r''(s)) of the B-spline path (exact piecewise polynomials)."""
    import casadi as ca

    s = ca.MX.sym("s")
    s_in = ca.fmin(ca.fmax(s, 0.0), 1.0)
    d1 = ca.vertcat(*_ppoly_casadi(path.ppoly(1), s_in))
    d2 = ca.vertcat(*_ppoly_casadi(path.ppoly(2), s_in))
    return ca.Function("path_derivatives", [s], [d1, d2])


def _dynamics(path: GeometricPath, tray: TrayLayout, constants: slosh.SloshConstants,
              model: slosh.SloshModel, constrained: tuple[int, ...]):
    """f(z, u) of the thesis' state z (3.12): a plain MX function (no SX, no expand)."""
    import casadi as ca

    nc = len(constrained)
    z = ca.MX.sym("z", 3 + 4 * nc)
    u = ca.MX.sym("u")
    path_fn = _path_function(path)
    s, sd, sdd = z[0], z[1], z[2]
    d1, d2 = path_fn(s)
    rdd = [d2[k] * sd**2 + d1[k] * sdd for k in range(3)]
    k_th = path.dtheta_ds_rad
    th = path.theta_start_rad + k_th * s
    thd, thdd = k_th * sd, k_th * sdd
    rhs = [sd, sdd, u]
    for m, i in enumerate(constrained):
        ox, oy = (float(v) for v in tray.offsets_m[i])
        ax, ay, az = slosh.container_acceleration(ox, oy, rdd, th, thd, thdd, ops=slosh.CASADI)
        state = [z[3 + 4 * m + q] for q in range(4)]
        rhs += slosh.state_derivative(model, constants, state, ax, ay, az, th, thd, thdd, ops=slosh.CASADI)
    return ca.Function("f", [z, u], [ca.vertcat(*rhs)])


def _rk4(f, z, u, dt):
    k1 = f(z, u)
    k2 = f(z + dt / 2 * k1, u)
    k3 = f(z + dt / 2 * k2, u)
    k4 = f(z + dt * k3, u)
    return z + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def solve_thesis_style(path: GeometricPath, tray: TrayLayout, constants: slosh.SloshConstants,
                       limits: SloshLimits, *, model: str | slosh.SloshModel,
                       robot_path: RobotPath | None = None, jerk_weight_s6: float = 1e-3,
                       jerk_max: float = 1000.0, n_intervals: int = N_INTERVALS,
                       constrained: tuple[int, ...] | None = None,
                       max_wall_time_s: float | None = None, residual: str = "bound",
                       jerk_cost: str = "integral") -> dict[str, Any]:
    """Solve the thesis-style OCP; returns dict(t_end_s, solve_time_s, status, iterations, law, ...).

    ``solve_time_s`` is IPOPT's wall time (the NLP solve only); ``build_time_s`` the construction.
    A failed solve still returns (``status`` is IPOPT's return status, ``success`` False, ``law``
    the last iterate or None if it is not a valid motion law). ``max_wall_time_s`` (IPOPT's
    max_wall_time, default: none, as in IPOPT) lets a benchmark cap a very long solve; the status is
    then Maximum_WallTime_Exceeded and the measured time a lower bound.
    """
    t0 = time.perf_counter()
    mdl = model if isinstance(model, slosh.SloshModel) else slosh.get_model(model)
    if mdl.frame == "liquid":
        raise ValueError("thesis-style formulation: the *_vd models are not supported")
    idx = tuple(constrained) if constrained is not None else tray.outermost_indices()
    n = int(n_intervals)
    if jerk_cost not in ("integral", "mean"):
        raise ValueError(f"jerk_cost must be 'integral' or 'mean', got {jerk_cost!r}")
    if residual not in RESIDUAL_MODES:
        raise ValueError(f"residual must be one of {RESIDUAL_MODES}, got {residual!r}")
    # 'settle' (MATRIX): the motion ends at node n_m, the remaining intervals are a free settle phase.
    n_m = round(n * SETTLE_MOTION_FRACTION) if residual == "settle" else n
    opti, Z, U, T = _transcribed(_dynamics(path, tray, constants, mdl, idx), 3 + 4 * len(idx), n, n_m,
                                 jerk_weight_s6, jerk_cost)
    _sloshing_rows(opti, Z, mdl, constants, limits, path, len(idx), n, n_m, residual)
    opti.subject_to(opti.bounded(-jerk_max, U, jerk_max))
    opti.subject_to(T >= T_MIN_S)
    if robot_path is not None:
        _joint_velocity_rows(opti, Z, robot_path, n_m)
    _initial_guess(opti, Z, U, T, n, n_m)
    ipopt_opts: dict[str, Any] = {"print_level": 0, "sb": "yes"}
    if max_wall_time_s is not None:
        ipopt_opts["max_wall_time"] = float(max_wall_time_s)
    opti.solver("ipopt", {"print_time": False}, ipopt_opts)
    build_s = time.perf_counter() - t0

    t1 = time.perf_counter()
    try:
        sol = opti.solve()
        values = sol.value
        stats = sol.stats()
    except RuntimeError as exc:  # IPOPT did not succeed: report its status, keep the last iterate
        logger.info("thesis-style solve failed: %s", exc)
        values = opti.debug.value
        stats = opti.stats()
    wall = time.perf_counter() - t1
    status = str(stats.get("return_status", "unknown"))
    t_end = float(values(T))
    jerk = np.atleast_1d(np.asarray(values(U), dtype=float)).ravel()
    law = None
    if t_end > 0 and np.all(np.isfinite(jerk)):
        law = TimeLaw.from_jerk(np.linspace(0.0, t_end, n_m + 1), jerk, source="thesis-style",
                                status=status, diagnostics={"iterations": int(stats.get("iter_count", -1))})
    return {
        "t_end_s": t_end,
        "solve_time_s": float(stats.get("t_wall_total", wall)),
        "solve_wall_s": wall,
        "build_time_s": build_s,
        "status": status,
        "success": bool(stats.get("success", False)),
        "iterations": int(stats.get("iter_count", -1)),
        "law": law,
        "model": mdl.name,
        "n_intervals": n,
        "motion_intervals": n_m,
        "residual": residual,
        "constrained": idx,
    }


def _transcribed(f: Any, nz: int, n: int, n_m: int, jerk_weight_s6: float, jerk_cost: str
                 ) -> tuple[Any, Any, Any, Any]:
    """The Opti problem with its variables (Z, U, T), cost, RK4 steps and rest at both ends of
    the law."""
    import casadi as ca

    opti = ca.Opti()
    Z = opti.variable(nz, n + 1)
    U = opti.variable(1, n_m)
    T = opti.variable()  # the motion time t_end
    dt = T / n_m
    if jerk_cost == "mean":  # MATRIX: T + k mean(u^2)
        opti.minimize(T + jerk_weight_s6 * ca.sumsqr(U) / n_m)
    else:  # thesis (3.13a): int (1 + k u^2) dt
        opti.minimize(T + jerk_weight_s6 * dt * ca.sumsqr(U))
    for j in range(n):
        opti.subject_to(Z[:, j + 1] == _rk4(f, Z[:, j], U[:, j] if j < n_m else 0.0, dt))
    opti.subject_to(Z[:, 0] == 0)
    opti.subject_to(Z[0, n_m] == 1)
    opti.subject_to(Z[1, n_m] == 0)
    opti.subject_to(Z[2, n_m] == 0)
    return opti, Z, U, T


def _sloshing_rows(opti: Any, Z: Any, mdl: slosh.SloshModel, constants: slosh.SloshConstants, limits: SloshLimits,
                   path: GeometricPath, nc: int, n: int, n_m: int, residual: str) -> None:
    """Per container: at rest at the end of the law, the height limit (less the vortex) at every
    node of the motion, and the residual (a free settle phase, or the bound at the end)."""
    gain = slosh.height_gain(mdl, constants)
    eta_lim = limits.eta_limit_m
    for m in range(nc):
        x, y = Z[3 + 4 * m, :n_m + 1], Z[4 + 4 * m, :n_m + 1]
        opti.subject_to(Z[3 + 4 * m, n_m] == 0)
        opti.subject_to(Z[4 + 4 * m, n_m] == 0)
        if mdl.vortex and path.dtheta_ds_rad != 0.0:
            room = eta_lim - slosh.vortex_height(constants, path.dtheta_ds_rad * Z[1, :n_m + 1])
            opti.subject_to(room >= 0)
        else:
            room = eta_lim
        opti.subject_to(gain**2 * (x**2 + y**2) <= room**2)
        if residual == "settle":
            xs, ys = Z[3 + 4 * m, n_m:], Z[4 + 4 * m, n_m:]
            opti.subject_to(gain**2 * (xs**2 + ys**2) <= limits.residual_limit_m**2)
        else:
            xd, yd = Z[5 + 4 * m, n], Z[6 + 4 * m, n]
            bound_sq = slosh.residual_radius_bound_sq(mdl, constants, Z[3 + 4 * m, n], Z[4 + 4 * m, n], xd, yd)
            opti.subject_to(gain**2 * bound_sq <= limits.residual_limit_m**2)


def _joint_velocity_rows(opti: Any, Z: Any, robot_path: RobotPath, n_m: int) -> None:
    """|q'(s) sd| <= qd_max at every node, q'(s) linearly interpolated."""
    import casadi as ca

    s_grid = np.asarray(robot_path.s, dtype=float)
    for jn in range(robot_path.n_joints):
        dq = ca.interpolant(f"dq{jn}", "linear", [s_grid], np.asarray(robot_path.dq_ds_rad[:, jn]))
        qd_max = float(robot_path.qd_max_rad_s[jn])
        for j in range(n_m + 1):
            qd = dq(Z[0, j]) * Z[1, j]
            opti.subject_to(opti.bounded(-qd_max, qd, qd_max))


def _initial_guess(opti: Any, Z: Any, U: Any, T: Any, n: int, n_m: int) -> None:
    """The linear law over GUESS_DURATION_S, sloshing at rest."""
    tg = np.linspace(0.0, GUESS_DURATION_S, n_m + 1)
    guess = np.zeros((Z.shape[0], n + 1))
    guess[0, :n_m + 1] = tg / GUESS_DURATION_S
    guess[0, n_m + 1:] = 1.0
    guess[1, :n_m + 1] = 1.0 / GUESS_DURATION_S
    opti.set_initial(Z, guess)
    opti.set_initial(U, 0.0)
    opti.set_initial(T, GUESS_DURATION_S)
