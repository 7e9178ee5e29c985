"""Path stage: scene motion -> GeometricPath (tray origin r(s), yaw linear in s, s in [0, 1]).

Three ways to describe the path (``MotionSpec.kind``):

- ``path`` with ``control_points_m``: clamped uniform B-spline of degree ``degree`` (>= 2) on those
  control points (thesis eq. 3.4). Repeated control points are allowed (Trajectory 2 repeats each
  one to get sharp corners). With fewer than ``degree + 1`` control points the curve is the Bezier
  curve of degree ``n - 1`` on them (two points: a straight segment at uniform speed), degree-
  elevated to ``degree`` so that r'' exists everywhere: same curve, same parametrization;
  ``diagnostics['degree_elevated_from']`` says so.
- ``path`` with ``points_m``, or ``waypoints``: a B-spline through every point. Parameter = chord
  length normalized to [0, 1]. Interpolating degree: 5 for ``degree >= 4``, else 3 (odd degrees
  give symmetric end conditions). End conditions are "natural": the derivatives of order
  2 .. (k+1)/2 vanish at both ends (r'' = 0 for the cubic, r'' = r''' = 0 for the quintic), i.e.
  the spline minimizing the integral of |d^((k+1)/2) r / ds^((k+1)/2)|^2 among interpolants.
- ``volumes``: start and goal fixed, one point chosen inside each sphere of radius
  ``volume_radius_m`` around each intermediate point, minimizing the length of the interpolating
  spline plus a small curvature term (a convex problem for a fixed parametrization, solved with
  CasADi/IPOPT; the parametrization is then updated from the new points a few times).
  The best candidate by actual spline length is kept, the centres included, so the result is never
  longer than the path through the centres. Then as ``waypoints``.

The yaw is theta(s) = theta_start + s (theta_end - theta_start) (eq. 3.8).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import BSpline, make_interp_spline

from sloshplan.arrays import frozen
from sloshplan.errors import SceneError
from sloshplan.stages.artifacts import GeometricPath

logger = logging.getLogger(__name__)

#: Consecutive points closer than this are coincident (m).
COINCIDENT_TOL_M = 1e-9
#: A path shorter than this (with no yaw change) is degenerate (m).
MIN_LENGTH_M = 1e-9
#: Weight of the curvature term in the volume selection, relative to length (dimensionless).
VOLUME_CURVATURE_WEIGHT = 1e-3
#: Points are pulled this fraction inside their sphere after the solve (guards round-off).
VOLUME_INSET = 1e-9
#: Parametrization updates in the volume selection.
VOLUME_PARAM_ROUNDS = 3
KINDS = ("path", "waypoints", "volumes")


@dataclass(frozen=True)
class MotionSpec:
    """What the scene says about the motion (SI units, arrays (n, 3) in m)."""

    kind: str
    control_points_m: np.ndarray | None = None
    points_m: np.ndarray | None = None
    degree: int = 4
    theta_start_rad: float = 0.0
    theta_end_rad: float = 0.0
    volume_radius_m: float | None = None
    volume_radii_m: np.ndarray | None = None  # (n - 2,): one sphere radius per intermediate point
    volume_half_extents_m: np.ndarray | None = None  # (n - 2, 3): axis-aligned boxes instead

    def __post_init__(self) -> None:
        for name, shape in (("control_points_m", (None, 3)), ("points_m", (None, 3)), ("volume_radii_m", (None,)),
                            ("volume_half_extents_m", (None, 3))):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, frozen(value, shape=shape, name=name))
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}")


def _err(key: str, message: str) -> SceneError:
    return SceneError(f"{key}: {message}", key=key)


def clamped_uniform_knots(n_ctrl: int, degree: int) -> np.ndarray:
    """Clamped uniform knot vector on [0, 1] for n_ctrl control points (eq. 3.4)."""
    inner = np.linspace(0.0, 1.0, n_ctrl - degree + 1)[1:-1]
    return np.concatenate([np.zeros(degree + 1), inner, np.ones(degree + 1)])


def interpolation_degree(degree: int) -> int:
    """Odd degree actually used for interpolating splines (see module docstring)."""
    return 3 if degree <= 3 else 5


def chord_parameters(points: np.ndarray) -> np.ndarray:
    """Cumulative chord length, normalized to [0, 1]."""
    d = np.linalg.norm(np.diff(points, axis=0), axis=1)
    u = np.concatenate([[0.0], np.cumsum(d)])
    return u / u[-1]


def elevate_bezier(ctrl: np.ndarray, degree: int) -> np.ndarray:
    """Control points of the same Bezier curve written with degree `degree` (>= n - 1)."""
    pts = np.asarray(ctrl, dtype=float)
    while pts.shape[0] - 1 < degree:
        p = pts.shape[0] - 1
        i = np.arange(1, p + 1)[:, None] / (p + 1)
        mid = i * pts[:-1] + (1 - i) * pts[1:]
        pts = np.vstack([pts[:1], mid, pts[-1:]])
    return pts


def _natural_bc(k: int, dim: int):
    orders = range(2, (k + 1) // 2 + 1)
    side = [(m, np.zeros(dim)) for m in orders]
    return (side, list(side))


def interpolating_spline(points: np.ndarray, degree: int, u: np.ndarray | None = None) -> BSpline:
    """B-spline through `points` at parameters `u` (default chord length), natural ends."""
    k = interpolation_degree(degree)
    if u is None:
        u = chord_parameters(points)
    return make_interp_spline(u, points, k=k, bc_type=_natural_bc(k, points.shape[1]))


def _spline_length(spline: BSpline, n_gauss: int = 16) -> float:
    nodes, weights = np.polynomial.legendre.leggauss(n_gauss)
    spans = np.unique(spline.t)
    d1 = spline.derivative(1)
    total = 0.0
    for a, b in zip(spans[:-1], spans[1:]):
        s = 0.5 * (b - a) * nodes + 0.5 * (a + b)
        total += 0.5 * (b - a) * float(np.sum(weights * np.linalg.norm(d1(s), axis=-1)))
    return total


def _check_points(points: np.ndarray, key: str) -> None:
    d = np.linalg.norm(np.diff(points, axis=0), axis=1)
    bad = np.flatnonzero(d < COINCIDENT_TOL_M)
    if bad.size:
        i = int(bad[0]) + 1
        raise _err(f"{key}[{i}]", f"coincides with the previous point {points[i - 1].tolist()}")


def _solve_volume_nlp(d1: np.ndarray, d2: np.ndarray, wq: np.ndarray, start: np.ndarray, centres: np.ndarray,
                      radius_m: np.ndarray | None, w_curv: float,
                      half_m: np.ndarray | None = None) -> tuple[np.ndarray, str]:
    """min sum_q wq |d1 P|_q + w_curv sum_q wq |d2 P|_q^2 s.t. |p_i - c_i| <= radius_i, or
    |p_i - c_i| <= half_i per axis for boxes (CasADi/IPOPT).

    P = start with its intermediate rows free; returns those rows flattened and IPOPT's status.
    """
    import casadi as ca

    n = start.shape[0]
    X = ca.MX.sym("x", 3 * (n - 2))
    rows = ca.reshape(X, 3, n - 2).T
    P = ca.vertcat(ca.DM(start[:1]), rows, ca.DM(start[-1:]))
    V = ca.mtimes(ca.DM(d1), P)
    A = ca.mtimes(ca.DM(d2), P)
    f = ca.dot(ca.DM(wq), ca.sqrt(ca.sum2(V**2) + 1e-18)) + w_curv * ca.dot(ca.DM(wq), ca.sum2(A**2))
    g = ca.sum2((rows - ca.DM(centres[1:-1])) ** 2)
    opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": 0, "ipopt.tol": 1e-12,
            "ipopt.max_iter": 500}
    solver = ca.nlpsol("volumes", "ipopt", {"x": X, "f": f, "g": g}, opts)
    if half_m is not None:  # boxes: bounds on the points, the ball rows left free
        lbx, ubx = (centres[1:-1] - half_m).ravel(), (centres[1:-1] + half_m).ravel()
        res = solver(x0=np.clip(start[1:-1].ravel(), lbx, ubx), lbx=lbx, ubx=ubx, lbg=-ca.inf, ubg=ca.inf)
    else:
        res = solver(x0=start[1:-1].ravel(), lbg=-ca.inf, ubg=np.asarray(radius_m) ** 2)
    return np.asarray(res["x"]).ravel(), str(solver.stats().get("return_status", "?"))


def _select_in_volumes(points: np.ndarray, radius_m: np.ndarray | None, degree: int,
                       half_m: np.ndarray | None = None) -> tuple[np.ndarray, dict]:
    """Choose one point per intermediate sphere (radius_m, one per point) or box (half_m, (n-2, 3))
    minimizing spline length (+ small curvature)."""
    n = points.shape[0]
    centres = points.copy()
    if n <= 2:
        return centres, {"volume_status": "no intermediate points"}
    k = interpolation_degree(degree)
    l_centres = _spline_length(interpolating_spline(centres, degree))
    nodes, weights = np.polynomial.legendre.leggauss(10)
    best = (l_centres, centres, "centres")
    current = centres
    status = []
    inner = slice(1, n - 1)
    for _ in range(VOLUME_PARAM_ROUNDS):
        u = chord_parameters(current)
        # The interpolant is linear in the points: basis(s) = B(s) @ M, M from interpolating I_n.
        basis = make_interp_spline(u, np.eye(n), k=k, bc_type=_natural_bc(k, n))
        spans = np.unique(basis.t)
        sq, wq = [], []
        for a, b in zip(spans[:-1], spans[1:]):
            sq.append(0.5 * (b - a) * nodes + 0.5 * (a + b))
            wq.append(0.5 * (b - a) * weights)
        sq, wq = np.concatenate(sq), np.concatenate(wq)
        d1 = basis.derivative(1)(sq)  # (nq, n): r'(s_q) = d1 @ P
        d2 = basis.derivative(2)(sq) if k >= 2 else np.zeros_like(d1)
        w_curv = VOLUME_CURVATURE_WEIGHT / max(l_centres, 1e-12)
        x_opt, stat = _solve_volume_nlp(d1, d2, wq, current, centres, radius_m, w_curv, half_m)
        status.append(stat)

        def unpack(z):
            p = current.copy()
            p[inner] = np.asarray(z).reshape(n - 2, 3)
            return p

        cand = unpack(x_opt)
        off = cand[inner] - centres[inner]
        if half_m is not None:
            cand[inner] = centres[inner] + np.clip(off, -half_m * (1.0 - VOLUME_INSET), half_m * (1.0 - VOLUME_INSET))
        else:
            dist = np.linalg.norm(off, axis=1)
            lim = np.asarray(radius_m) * (1.0 - VOLUME_INSET)
            scale = np.where(dist > lim, lim / np.maximum(dist, 1e-300), 1.0)
            cand[inner] = centres[inner] + off * scale[:, None]
        if np.min(np.linalg.norm(np.diff(cand, axis=0), axis=1)) < COINCIDENT_TOL_M:
            break
        length = _spline_length(interpolating_spline(cand, degree))
        if length < best[0]:
            best = (length, cand, "optimized")
        current = cand
    length, chosen, which = best
    diag = {
        "volume_length_centres_m": float(l_centres),
        "volume_length_m": float(length),
        "volume_centres_m": centres.tolist(),
        "volume_choice": which,
        "volume_status": "; ".join(status),
        "volume_displacement_max_m": float(np.max(np.linalg.norm(chosen - centres, axis=1))),
    }
    return chosen, diag


def _volume_sizes(spec: MotionSpec, n_inner: int) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(radii (n_inner,), None) for spheres or (None, half extents (n_inner, 3)) for boxes."""
    if spec.volume_half_extents_m is not None:
        half = np.asarray(spec.volume_half_extents_m, dtype=float).reshape(-1, 3)
        if half.shape[0] != n_inner or not np.all(half > 0):
            raise _err("motion.volume_half_extents_m", f"needs {n_inner} boxes with half extents > 0")
        return None, half
    if spec.volume_radii_m is not None:
        radii = np.asarray(spec.volume_radii_m, dtype=float).ravel()
        if radii.shape != (n_inner,) or not np.all(radii > 0):
            raise _err("motion.volume_radii_m", f"needs {n_inner} radii > 0")
        return radii, None
    if spec.volume_radius_m is None or not spec.volume_radius_m > 0:
        raise _err("motion.volume_radius_m", f"must be > 0 for kind volumes (got {spec.volume_radius_m})")
    return np.full(n_inner, float(spec.volume_radius_m)), None


def build_path(spec: MotionSpec) -> GeometricPath:
    """The geometric path of the tray origin and its yaw for a motion spec (see module doc).

    Raises SceneError naming the motion.* key for degenerate input.
    """
    diag: dict = {"requested_degree": spec.degree}
    if spec.degree < 2:
        raise _err("motion.degree", f"must be >= 2 so that r''(s) exists (got {spec.degree})")
    dtheta = spec.theta_end_rad - spec.theta_start_rad
    if spec.kind == "path" and spec.control_points_m is not None:
        ctrl = np.asarray(spec.control_points_m)
        key = "motion.control_points_m"
        if ctrl.shape[0] < 2:
            raise _err(key, f"needs at least 2 points (got {ctrl.shape[0]})")
        k = spec.degree
        if ctrl.shape[0] < k + 1:
            logger.info("path: %d control points < degree + 1: Bezier of degree %d elevated to %d",
                        ctrl.shape[0], ctrl.shape[0] - 1, k)
            diag["degree_elevated_from"] = int(ctrl.shape[0] - 1)
            ctrl = elevate_bezier(ctrl, k)
        knots = clamped_uniform_knots(ctrl.shape[0], k)
        points = None
    else:
        key = "motion.points_m"
        if spec.points_m is None:
            raise _err(key, f"required for kind {spec.kind}")
        pts = np.asarray(spec.points_m)
        if pts.shape[0] < 2:
            raise _err(key, f"needs at least 2 points (got {pts.shape[0]})")
        _check_points(pts, key)
        if spec.kind == "volumes":
            radii, half = _volume_sizes(spec, pts.shape[0] - 2)
            pts, vdiag = _select_in_volumes(pts, radii, spec.degree, half)
            diag.update(vdiag)
        spline = interpolating_spline(pts, spec.degree)
        k = int(spline.k)
        knots, ctrl = np.asarray(spline.t), np.asarray(spline.c)
        points = pts
    path = GeometricPath(knots=knots, control_points_m=ctrl, degree=k,
                         theta_start_rad=float(spec.theta_start_rad), theta_end_rad=float(spec.theta_end_rad),
                         kind=spec.kind, points_m=points, diagnostics={})
    length = path.length_m
    if length < MIN_LENGTH_M and abs(dtheta) == 0.0:
        raise _err(key, f"zero-length path (length {length:.3g} m) and no yaw change: nothing to move")
    diag.update({"degree": k, "n_control_points": int(ctrl.shape[0]), "length_m": float(length),
                 "yaw_change_rad": float(dtheta)})
    return GeometricPath(knots=knots, control_points_m=ctrl, degree=k,
                         theta_start_rad=float(spec.theta_start_rad), theta_end_rad=float(spec.theta_end_rad),
                         kind=spec.kind, points_m=points, diagnostics=diag)
