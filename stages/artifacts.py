"""Typed, immutable artifacts exchanged between stages.

Frozen dataclasses of read-only float arrays, units in field names, validated on construction.
Each carries the diagnostics its stage produced, so the report and the MCAP log are built from
artifacts alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property, lru_cache
from typing import Any, Mapping, Protocol

import numpy as np
from scipy.interpolate import BSpline, PPoly

from sloshplan.arrays import freeze_fields, frozen, frozen_mapping, strictly_increasing


# ---------------------------------------------------------------------------------------------
# What is carried: containers and their layout on the tray
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ContainerSpec:
    """One container type (all containers on a tray are identical, thesis sec. 2.5)."""

    radius_m: float
    fill_height_m: float
    density_kg_m3: float = 1000.0
    viscosity_pa_s: float = 1.0e-3
    wall_height_m: float | None = None

    def __post_init__(self) -> None:
        if not (self.radius_m > 0 and self.fill_height_m > 0):
            raise ValueError("radius_m and fill_height_m must be positive")
        if self.wall_height_m is not None and self.wall_height_m <= self.fill_height_m:
            raise ValueError("fill_height_m must be below wall_height_m")


@dataclass(frozen=True)
class TrayLayout:
    """Container axes on the tray, (x'_i, y'_i) in the tray frame O'x'y' (m)."""

    offsets_m: np.ndarray  # (n, 2)

    def __post_init__(self) -> None:
        freeze_fields(self, offsets_m=(None, 2))
        if self.offsets_m.shape[0] < 1:
            raise ValueError("offsets_m: at least one container")

    @property
    def count(self) -> int:
        return int(self.offsets_m.shape[0])

    @classmethod
    def row(cls, count: int, pitch_m: float) -> "TrayLayout":
        """`count` containers in line along x', centred on O' (thesis fig. 2.5)."""
        d = (np.arange(count) - (count - 1) / 2.0) * pitch_m
        return cls(np.column_stack([d, np.zeros(count)]))

    def outermost_indices(self) -> tuple[int, ...]:
        """Containers that can be the farthest from O' in some direction: the convex hull.

        For a row these are IC and EC (the two ends, thesis sec. 3.4); a single container or a
        container at O' alone gives (0,).
        """
        pts = self.offsets_m
        n = pts.shape[0]
        if n <= 2:
            return tuple(range(n))
        # A row (collinear layout): its two extreme points.
        centred = pts - pts.mean(axis=0)
        _, sv, vt = np.linalg.svd(centred, full_matrices=False)
        if sv[1] <= 1e-12 * max(sv[0], 1e-300):
            t = centred @ vt[0]
            return tuple(sorted({int(np.argmin(t)), int(np.argmax(t))}))
        from scipy.spatial import ConvexHull

        return tuple(sorted(int(i) for i in ConvexHull(pts).vertices))


@dataclass(frozen=True)
class SloshLimits:
    """eta_i <= eta_limit_m during the motion, <= residual_ratio * eta_limit_m after it."""

    eta_limit_m: float
    residual_ratio: float = 0.2

    def __post_init__(self) -> None:
        if not self.eta_limit_m > 0:
            raise ValueError("eta_limit_m must be positive")
        if not 0 < self.residual_ratio <= 1:
            raise ValueError("residual_ratio must be in (0, 1]")

    @property
    def residual_limit_m(self) -> float:
        return self.eta_limit_m * self.residual_ratio


# ---------------------------------------------------------------------------------------------
# Geometry: the path r(s), theta(s), s in [0, 1]
# ---------------------------------------------------------------------------------------------


LENGTH_GAUSS_NODES = 16
"""Gauss-Legendre nodes per knot span of `GeometricPath.length_m`."""


@lru_cache(maxsize=4)
def _gauss_legendre(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Nodes and weights of n-point Gauss-Legendre on [-1, 1] (computed once: 0.4 ms a call)."""
    nodes, weights = np.polynomial.legendre.leggauss(n)
    return frozen(nodes, shape=(n,), name="nodes"), frozen(weights, shape=(n,), name="weights")


@dataclass(frozen=True)
class GeometricPath:
    """Tray origin O' along a B-spline r(s) and yaw linear in s (eqs. 3.4, 3.8), s in [0, 1]."""

    knots: np.ndarray  # (n_ctrl + degree + 1,)
    control_points_m: np.ndarray  # (n_ctrl, 3)
    degree: int
    theta_start_rad: float
    theta_end_rad: float
    kind: str = "path"
    points_m: np.ndarray | None = None  # the points the user gave or the stage selected
    diagnostics: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        freeze_fields(self, knots=(None,), control_points_m=(None, 3))
        if self.points_m is not None:
            object.__setattr__(self, "points_m", frozen(self.points_m, shape=(None, 3), name="points_m"))
        object.__setattr__(self, "diagnostics", frozen_mapping(self.diagnostics))
        n, k = self.control_points_m.shape[0], self.degree
        if self.knots.size != n + k + 1:
            raise ValueError(f"knots: need {n + k + 1} for {n} control points of degree {k}")
        if abs(self.knots[k] - 0.0) > 1e-12 or abs(self.knots[n] - 1.0) > 1e-12:
            raise ValueError("knots: the spline must be defined on s in [0, 1]")

    @cached_property
    def _spline(self) -> BSpline:
        return BSpline(np.asarray(self.knots), np.asarray(self.control_points_m), self.degree)

    def position_m(self, s: np.ndarray | float) -> np.ndarray:
        """r(s) (m), shape (..., 3)."""
        return self._spline(np.clip(s, 0.0, 1.0))

    @cached_property
    def _derivative_splines(self) -> dict[int, BSpline]:
        return {}  # order -> the spline of d^order r / ds^order, made on first use

    def _derivative_spline(self, order: int) -> BSpline:
        found = self._derivative_splines.get(order)
        if found is None:
            found = self._derivative_splines[order] = self._spline.derivative(order)
        return found

    def derivative(self, s: np.ndarray | float, order: int) -> np.ndarray:
        """d^order r / ds^order (m), shape (..., 3)."""
        return self._derivative_spline(order)(np.clip(s, 0.0, 1.0)) if order > 0 else self.position_m(s)

    @property
    def dtheta_ds_rad(self) -> float:
        """theta'(s) (rad per unit s), constant (eq. 3.8)."""
        return self.theta_end_rad - self.theta_start_rad

    def theta_rad(self, s: np.ndarray | float) -> np.ndarray:
        return self.theta_start_rad + np.clip(s, 0.0, 1.0) * self.dtheta_ds_rad

    @cached_property
    def length_m(self) -> float:
        """Arc length of r(s) (m), Gauss-Legendre on each knot span."""
        nodes, weights = _gauss_legendre(LENGTH_GAUSS_NODES)
        spans = np.unique(np.asarray(self.knots))
        a, b = spans[:-1, None], spans[1:, None]
        speed = np.linalg.norm(self.derivative(0.5 * (b - a) * nodes + 0.5 * (a + b), 1), axis=-1)  # (spans, 16)
        total = 0.0
        for k in range(speed.shape[0]):  # span by span, as the sum was always taken
            total += 0.5 * float(b[k, 0] - a[k, 0]) * float(np.sum(weights * speed[k]))
        return total

    def ppoly(self, order: int = 0) -> PPoly:
        """Piecewise-polynomial form of d^order r/ds^order (for exact CasADi expressions)."""
        spline = self._derivative_spline(order) if order > 0 else self._spline
        per_axis = [PPoly.from_spline(BSpline(spline.t, spline.c[:, d], spline.k)) for d in range(3)]
        return PPoly(np.stack([pp.c for pp in per_axis], axis=-1), per_axis[0].x)


# ---------------------------------------------------------------------------------------------
# Robot joint path along s (from the robot package, via the IK)
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ContinuationTrace:
    """How each sample of a joint path was reached (stages.joints.follow_path), so that a path
    which differs from it only after some s (a re-plan's moved goal) re-solves only from there.

    targets: per sample [r (m), theta (rad), r'(s) (m), r''(s) (m)] (m, 10), exactly as the IK
    followed them; jump_rad / ik_error: the largest predictor-corrector distance (rad) and pose
    error of the steps into each sample; halvings: step halvings into each sample; null_curvature:
    the smallest self-motion curvature checked there (inf for arms without redundancy); q_seed_rad
    (None: middle-of-range seeds) and seed_kind: how the first sample was found."""

    targets: np.ndarray
    jump_rad: np.ndarray
    ik_error: np.ndarray
    halvings: np.ndarray
    null_curvature: np.ndarray
    q_seed_rad: np.ndarray | None
    seed_kind: str
    sigma_min_limit: float

    def __post_init__(self) -> None:
        freeze_fields(self, targets=(None, 10))
        m = self.targets.shape[0]
        for name in ("jump_rad", "ik_error", "halvings", "null_curvature"):
            object.__setattr__(self, name, frozen(getattr(self, name), shape=(m,), name=name, finite=False))
        if self.q_seed_rad is not None:
            object.__setattr__(self, "q_seed_rad", frozen(self.q_seed_rad, shape=(None,), name="q_seed_rad"))


@dataclass(frozen=True)
class RobotPath:
    """Joint positions and their s-derivatives along the path, on a grid of s (rad per unit s)."""

    s: np.ndarray  # (m,)
    q_rad: np.ndarray  # (m, nj)
    dq_ds_rad: np.ndarray  # (m, nj)
    d2q_ds2_rad: np.ndarray  # (m, nj)
    joint_names: tuple[str, ...]
    q_min_rad: np.ndarray  # (nj,)
    q_max_rad: np.ndarray
    qd_max_rad_s: np.ndarray
    qdd_max_rad_s2: np.ndarray | None = None
    sigma_min: np.ndarray | None = None  # smallest Jacobian singular value per s
    diagnostics: Mapping[str, Any] = field(default_factory=dict)
    trace: ContinuationTrace | None = None  # how the IK reached each sample (None: not by follow_path)

    def __post_init__(self) -> None:
        if self.trace is not None and self.trace.targets.shape[0] != np.asarray(self.s).size:
            raise ValueError("RobotPath: one trace row per sample")
        freeze_fields(self, s=(None,), q_rad=(None, None), dq_ds_rad=(None, None),
                      d2q_ds2_rad=(None, None), q_min_rad=(None,), q_max_rad=(None,),
                      qd_max_rad_s=(None,))
        for name in ("qdd_max_rad_s2", "sigma_min"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, frozen(getattr(self, name), shape=(None,), name=name))
        object.__setattr__(self, "diagnostics", frozen_mapping(self.diagnostics))
        object.__setattr__(self, "joint_names", tuple(self.joint_names))
        strictly_increasing(self.s, "s")
        m, nj = self.q_rad.shape
        if self.s.size != m or self.dq_ds_rad.shape != (m, nj) or self.d2q_ds2_rad.shape != (m, nj):
            raise ValueError("RobotPath: s, q, dq/ds, d2q/ds2 must share the grid")
        if len(self.joint_names) != nj:
            raise ValueError("RobotPath: one joint name per column")

    @property
    def n_joints(self) -> int:
        return int(self.q_rad.shape[1])

    @cached_property
    def _q_spline(self):
        from scipy.interpolate import CubicHermiteSpline

        return CubicHermiteSpline(np.asarray(self.s), np.asarray(self.q_rad), np.asarray(self.dq_ds_rad), axis=0)

    def q_at(self, s: np.ndarray | float) -> np.ndarray:
        """q(s) (rad), Hermite interpolation of the IK samples with their exact slopes."""
        return self._q_spline(np.clip(s, self.s[0], self.s[-1]))

    def dq_ds_at(self, s: np.ndarray | float) -> np.ndarray:
        return np.stack([np.interp(np.clip(s, self.s[0], self.s[-1]), self.s, self.dq_ds_rad[:, j])
                         for j in range(self.n_joints)], axis=-1)

    def d2q_ds2_at(self, s: np.ndarray | float) -> np.ndarray:
        return np.stack([np.interp(np.clip(s, self.s[0], self.s[-1]), self.s, self.d2q_ds2_rad[:, j])
                         for j in range(self.n_joints)], axis=-1)


# ---------------------------------------------------------------------------------------------
# The motion law s(t)
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TimeLaw:
    """s(t) on [0, t_end] as an exact piecewise polynomial (scipy PPoly layout), rest to rest.

    ``coeffs[:, j]`` are the polynomial's coefficients on [breaks_s[j], breaks_s[j+1]], highest
    power first. ``source`` names the stage ('toppra', 'ocp', 'baseline:...').
    """

    breaks_s: np.ndarray  # (k + 1,) time breakpoints (s)
    coeffs: np.ndarray  # (degree + 1, k)
    source: str
    status: str = "ok"
    diagnostics: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        freeze_fields(self, breaks_s=(None,), coeffs=(None, None))
        object.__setattr__(self, "diagnostics", frozen_mapping(self.diagnostics))
        strictly_increasing(self.breaks_s, "breaks_s")
        if self.coeffs.shape[1] != self.breaks_s.size - 1:
            raise ValueError("coeffs: one column per interval")
        if abs(self.breaks_s[0]) > 1e-12:
            raise ValueError("breaks_s: the law starts at t = 0")

    @property
    def t_end_s(self) -> float:
        return float(self.breaks_s[-1])

    @cached_property
    def _ppoly(self) -> PPoly:
        return PPoly(np.asarray(self.coeffs), np.asarray(self.breaks_s), extrapolate=True)

    def evaluate(self, t_s: np.ndarray | float, order: int = 0) -> np.ndarray:
        """d^order s/dt^order at t (held at rest outside [0, t_end]: s = 0 or 1, derivatives 0)."""
        t = np.asarray(t_s, dtype=float)
        tc = np.clip(t, 0.0, self.t_end_s)
        pp = self._ppoly if order == 0 else self._ppoly.derivative(order)
        out = np.asarray(pp(tc), dtype=float)
        if order > 0:
            out = np.where((t < 0.0) | (t > self.t_end_s), 0.0, out)
        return out

    @classmethod
    def from_jerk(cls, t_nodes_s: np.ndarray, jerk: np.ndarray, *, s0: float = 0.0, sd0: float = 0.0,
                  sdd0: float = 0.0, source: str, status: str = "ok",
                  diagnostics: Mapping[str, Any] | None = None) -> "TimeLaw":
        """The exact cubic pieces of s(t) for piecewise-constant jerk `jerk[j]` on each interval."""
        t = np.asarray(t_nodes_s, dtype=float)
        u = np.asarray(jerk, dtype=float)
        coeffs = np.zeros((4, u.size))
        s, sd, sdd = s0, sd0, sdd0
        for j, h in enumerate(np.diff(t)):
            coeffs[:, j] = [u[j] / 6.0, sdd / 2.0, sd, s]
            s, sd, sdd = (s + sd * h + sdd * h**2 / 2.0 + u[j] * h**3 / 6.0,
                          sd + sdd * h + u[j] * h**2 / 2.0, sdd + u[j] * h)
        return cls(t, coeffs, source=source, status=status, diagnostics=diagnostics or {})

    @classmethod
    def from_ppoly(cls, pp: PPoly, *, source: str, status: str = "ok",
                   diagnostics: Mapping[str, Any] | None = None) -> "TimeLaw":
        return cls(np.asarray(pp.x), np.asarray(pp.c), source=source, status=status,
                   diagnostics=diagnostics or {})


# ---------------------------------------------------------------------------------------------
# Tray motion in time (what the checker and the exports consume)
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TrayState:
    """Tray pose and its derivatives at a set of times (world frame, yaw about z)."""

    t_s: np.ndarray  # (k,)
    r_m: np.ndarray  # (k, 3)
    rd_m_s: np.ndarray
    rdd_m_s2: np.ndarray
    theta_rad: np.ndarray  # (k,)
    thd_rad_s: np.ndarray
    thdd_rad_s2: np.ndarray


class TrayMotion(Protocol):
    """Anything that gives the tray's pose and derivatives analytically, at rest after t_end."""

    @property
    def t_end_s(self) -> float: ...

    def state(self, t_s: np.ndarray) -> TrayState: ...


@dataclass(frozen=True)
class PathMotion:
    """A geometric path run with a motion law: r(s(t)), theta(s(t)) (eqs. 3.2, 3.3)."""

    path: GeometricPath
    law: TimeLaw

    @property
    def t_end_s(self) -> float:
        return self.law.t_end_s

    def state(self, t_s: np.ndarray) -> TrayState:
        t = np.asarray(t_s, dtype=float)
        s = np.clip(self.law.evaluate(t, 0), 0.0, 1.0)
        sd = self.law.evaluate(t, 1)
        sdd = self.law.evaluate(t, 2)
        d1 = self.path.derivative(s, 1)
        d2 = self.path.derivative(s, 2)
        k = self.path.dtheta_ds_rad
        return TrayState(
            t_s=t,
            r_m=self.path.position_m(s),
            rd_m_s=d1 * sd[:, None],
            rdd_m_s2=d2 * (sd**2)[:, None] + d1 * sdd[:, None],
            theta_rad=self.path.theta_rad(s),
            thd_rad_s=k * sd,
            thdd_rad_s2=k * sdd,
        )


# ---------------------------------------------------------------------------------------------
# Verification result
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ContainerCheck:
    """The sloshing check of one container (heights in m, times in s from the motion start)."""

    index: int
    offset_m: tuple[float, float]
    eta_max_m: float
    t_peak_s: float
    eta_residual_max_m: float
    t_residual_peak_s: float
    passed: bool


@dataclass(frozen=True)
class Verification:
    """Dense simulation of every container through the motion and the rest after it."""

    model: str
    passed: bool
    eta_limit_m: float
    residual_limit_m: float
    t_end_s: float
    containers: tuple[ContainerCheck, ...]
    t_s: np.ndarray  # (k,) sample times of the stored heights
    eta_m: np.ndarray  # (k, n) sloshing height of every container
    diagnostics: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        freeze_fields(self, t_s=(None,), eta_m=(None, None))
        object.__setattr__(self, "containers", tuple(self.containers))
        object.__setattr__(self, "diagnostics", frozen_mapping(self.diagnostics))
        if self.eta_m.shape != (self.t_s.size, len(self.containers)):
            raise ValueError("eta_m: one column per container, one row per sample")

    @property
    def eta_max_m(self) -> float:
        return max(c.eta_max_m for c in self.containers)

    @property
    def eta_residual_max_m(self) -> float:
        return max(c.eta_residual_max_m for c in self.containers)

    @property
    def margin(self) -> float:
        """Smallest ratio limit / peak over containers and phases (>= 1 passes)."""
        ratios = []
        for c in self.containers:
            ratios.append(self.eta_limit_m / max(c.eta_max_m, 1e-300))
            ratios.append(self.residual_limit_m / max(c.eta_residual_max_m, 1e-300))
        return float(min(ratios)) if ratios else math.inf
