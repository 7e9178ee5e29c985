"""The scene file: pydantic models, loading, one-line errors, JSON Schema.

This module is the boundary. YAML and pydantic stay here; stages receive plain frozen
dataclasses built by the conversion methods of :class:`Scene` (``container_spec()``,
``tray_layout()``, ``slosh_limits()``, ``motion_spec()``, ``timing_limits()``).
SI units everywhere; key names carry their unit (``radius_m``, ``theta_rad``).
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Annotated, Any, Literal, Mapping

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from sloshplan import budget as rbudget
from sloshplan.errors import SceneError
from sloshplan.inputs import SCENE_FILE_MAX_BYTES, decode_text, read_input
from sloshplan.robot.urdf import ERD_PREFIX
from sloshplan.stages.artifacts import ContainerSpec, SloshLimits, TrayLayout
from sloshplan.stages.path import MotionSpec
from sloshplan.stages.timing import TimingLimits

logger = logging.getLogger(__name__)

#: Two consecutive user points closer than this are "coincident" (m).
COINCIDENT_TOL_M = 1e-9
#: Robots shipped in sloshplan/data/robots (name -> joint count), for early length checks.
SHIPPED_ROBOT_JOINTS = {"comau-smartsix": 6}
#: Sanity bounds of the scene's geometry (m): a point of the path farther than WORKSPACE_BOUND_M
#: from the world origin, or a container farther than TRAY_BOUND_M from O', is a scale error
#: (a length in mm typed as m), not a scene to plan.
WORKSPACE_BOUND_M = 100.0
TRAY_BOUND_M = 5.0
#: The sloshing check's sample rate (Hz), for the memory estimates made at load time.
CHECK_SAMPLE_HZ = 2000.0
#: export.hold_s * export.rate_hz may differ from a whole number by this much (round-off).
HOLD_ROWS_TOL = 1e-6

# Strict numbers: int or float, never bool or str; NaN/inf rejected by allow_inf_nan=False.
Num = Annotated[float, Field(strict=True)]
PosNum = Annotated[float, Field(strict=True, gt=0)]
NonNegNum = Annotated[float, Field(strict=True, ge=0)]
Point3 = Annotated[list[Num], Field(min_length=3, max_length=3)]
Point2 = Annotated[list[Num], Field(min_length=2, max_length=2)]


def Range(lo: float | None = None, hi: float | None = None, *, gt: float | None = None,
          description: str | None = None) -> Any:
    """A strict number's documented valid range (shown by `sloshplan schema`), for Annotated[...]."""
    return Field(strict=True, ge=lo, le=hi, gt=gt, description=description)


class _Keyed(ValueError):
    """A validator error that names a sub-key of the model being validated."""

    def __init__(self, key: str, message: str):
        super().__init__(message)
        self.key = key


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


# ---------------------------------------------------------------------------------------------
# Robot
# ---------------------------------------------------------------------------------------------


class JointLimit(_Model):
    """One joint's limits, MoveIt joint_limits.yaml style (rad, rad/s, rad/s^2)."""

    has_position_limits: bool | None = None
    min_position: Num | None = None
    max_position: Num | None = None
    has_velocity_limits: bool | None = None
    max_velocity: PosNum | None = None
    has_acceleration_limits: bool | None = None
    max_acceleration: PosNum | None = None
    # Accepted so MoveIt files paste in unchanged; not used by the planner.
    has_jerk_limits: bool | None = None
    max_jerk: PosNum | None = None
    has_effort_limits: bool | None = None
    max_effort: PosNum | None = None

    @model_validator(mode="after")
    def _check(self) -> "JointLimit":
        if self.has_position_limits:
            if self.min_position is None or self.max_position is None:
                raise ValueError("has_position_limits needs min_position and max_position")
            if not self.min_position < self.max_position:
                raise _Keyed("max_position", f"must be > min_position (got {self.max_position} <= "
                                             f"{self.min_position})")
        if self.has_velocity_limits and self.max_velocity is None:
            raise _Keyed("max_velocity", "required when has_velocity_limits is true")
        if self.has_acceleration_limits and self.max_acceleration is None:
            raise _Keyed("max_acceleration", "required when has_acceleration_limits is true")
        return self

    def as_dict(self) -> dict[str, Any]:
        return self.model_dump(exclude_none=True)


class RobotModel(_Model):
    """The manipulator carrying the tray; without it the tray moves free (thesis ch. 3-4)."""

    model: str = Field(min_length=1, description="'comau-smartsix', 'example-robot-data:<name>' (ur3, ur5, "
                                                 "ur10, panda, kinova) or a path to a URDF")
    base_xyz_m: Point3 = Field(default_factory=lambda: [0.0, 0.0, 0.0])
    tool_xyz_m: Point3 = Field(default_factory=lambda: [0.0, 0.0, 0.0],
                               description="tray frame O' in the flange frame")
    tool_rpy_rad: Point3 = Field(default_factory=lambda: [0.0, 0.0, 0.0])
    q_seed_rad: Annotated[list[Num], Field(min_length=1)] | None = None
    joint_limits: dict[str, JointLimit] | None = None
    velocity_scale: Annotated[float, Field(strict=True, gt=0, le=1)] = 1.0
    tip_frame: Annotated[str, Field(min_length=1)] | None = Field(
        None, description="URDF link the tool transform starts from (needed with several leaf links)")
    base_frame: Annotated[str, Field(min_length=1)] | None = Field(
        None, description="URDF link of the robot base (default: the URDF root)")
    locked_joints_rad: dict[str, Num] | None = Field(
        None, description="joints on the chain held at a fixed value (rad, m for prismatic)")

    @model_validator(mode="after")
    def _check(self) -> "RobotModel":
        n = SHIPPED_ROBOT_JOINTS.get(self.model)
        if n is not None and self.q_seed_rad is not None and len(self.q_seed_rad) != n:
            raise _Keyed("q_seed_rad", f"{self.model} has {n} joints (got {len(self.q_seed_rad)} values)")
        return self

    def load_kwargs(self, *, base_dir: Path | None = None) -> dict[str, Any]:
        """Keyword arguments for :func:`sloshplan.robot.load_robot` (model path made absolute: a
        leading ~ is the home folder, another relative path is relative to `base_dir`)."""
        model = self.model
        if model.startswith("~"):
            model = os.path.expanduser(model)
        if (model not in SHIPPED_ROBOT_JOINTS and not model.startswith(ERD_PREFIX) and base_dir is not None
                and not Path(model).is_absolute()):
            model = str((base_dir / model).resolve())
        return {
            "model": model,
            "base_xyz_m": tuple(self.base_xyz_m),
            "tool_xyz_m": tuple(self.tool_xyz_m),
            "tool_rpy_rad": tuple(self.tool_rpy_rad),
            "joint_limits": ({k: v.as_dict() for k, v in self.joint_limits.items()}
                             if self.joint_limits else None),
            "velocity_scale": float(self.velocity_scale),
            "tip_frame": self.tip_frame,
            "base_frame": self.base_frame,
            "locked_joints_rad": dict(self.locked_joints_rad) if self.locked_joints_rad else None,
            "q_rest_rad": None if self.q_seed_rad is None else tuple(self.q_seed_rad),
        }


# ---------------------------------------------------------------------------------------------
# Tray and container
# ---------------------------------------------------------------------------------------------


class Row(_Model):
    """`count` containers in line along x', centred on O', `pitch_m` apart."""

    count: Annotated[int, Range(1, 200, description="containers in the row, 1..200")]
    pitch_m: Annotated[float, Range(gt=0, hi=TRAY_BOUND_M, description="centre distance (m), 0 < pitch <= 5")]


class Tray(_Model):
    row: Row | None = None
    containers_xy_m: Annotated[list[Point2], Field(min_length=1, max_length=200, description=(
        "container centres in the tray frame (m), 1..200 of them, each within 5 m of O'"))] | None = None

    @model_validator(mode="after")
    def _one_layout(self) -> "Tray":
        if (self.row is None) == (self.containers_xy_m is None):
            raise ValueError("give exactly one of row or containers_xy_m")
        if self.containers_xy_m is not None:
            with np.errstate(over="ignore"):
                d = np.linalg.norm(np.asarray(self.containers_xy_m, dtype=float), axis=1)
            i = int(np.argmax(d))
            if d[i] > TRAY_BOUND_M:
                raise _Keyed(f"containers_xy_m[{i}]", f"container {d[i]:.6g} m from O', farther than any tray is "
                                                      f"long ({TRAY_BOUND_M:g} m): a length in mm typed as m?")
        elif self.row is not None and (self.row.count - 1) * self.row.pitch_m / 2 > TRAY_BOUND_M:
            half = (self.row.count - 1) * self.row.pitch_m / 2
            raise _Keyed("row.pitch_m", f"the row's end containers are {half:.6g} m from O', farther than any "
                                        f"tray is long ({TRAY_BOUND_M:g} m)")
        return self

    def offsets_m(self) -> np.ndarray:
        if self.row is not None:
            return TrayLayout.row(self.row.count, self.row.pitch_m).offsets_m
        return np.asarray(self.containers_xy_m, dtype=float)


class Liquid(_Model):
    density_kg_m3: Annotated[float, Range(gt=0, hi=30000.0, description="kg/m^3, 0 < rho <= 30000")] = 1000.0
    viscosity_pa_s: Annotated[float, Range(gt=0, hi=1000.0, description=(
        "dynamic viscosity (Pa s), 0 < mu <= 1000"))] = 1.0e-3


MIN_COM_HEIGHT_M = 1.0e-3
"""The lowest centre of mass above the tray (m) a loose container is given: the non-tip row
divides by it (R / h_G), and a subnormal 1.3e-308 m made that capacity infinite and the OCP's
rows NaN (reported as a grid too coarse)."""


class Friction(_Model):
    """Loosely placed containers: Coulomb friction on the tray (non-lift, non-slip, non-tip and
    non-twist constraints)."""

    mu: Annotated[float, Range(gt=0, hi=10.0, description="Coulomb friction coefficient, 0 < mu <= 10")]
    mass_kg: Annotated[float, Range(gt=0, hi=1000.0, description=(
        "container mass with its liquid (kg), 0 < m <= 1000"))]
    com_height_m: Annotated[float, Range(lo=MIN_COM_HEIGHT_M, hi=2.0, description=(
        "centre of mass above the tray (m), 0.001 <= h <= 2"))]
    # Polar moment of inertia about the container's axis over m R^2 (0.5: a solid cylinder, an upper
    # bound, since the liquid does not turn with the walls); the non-twist row needs it.
    twist_inertia_ratio: Annotated[float, Range(gt=0, hi=2.0, description="J / (m R^2), 0 < ratio <= 2")] = 0.5


MIN_LIQUID_SIZE_M = 1.0e-3
"""The smallest container radius and fill height (m) the sloshing model is used for: below a few
millimetres (water's capillary length is 2.7 mm) surface tension, which the model leaves out,
holds the liquid. Far below it the model's frequency and damping run away (a 1 nm radius: omega
1.3e5 rad/s; a 1 nm fill: zeta 8e4) and no OCP grid resolves them."""


class Container(_Model):
    radius_m: Annotated[float, Range(gt=0, hi=1.0, description="inner radius (m), 1 mm <= R <= 1 m")]
    fill_height_m: Annotated[float, Range(gt=0, hi=2.0, description="liquid height at rest (m), 1 mm <= h <= 2 m")]
    liquid: Liquid = Field(default_factory=Liquid)
    wall_height_m: Annotated[float, Range(gt=0, hi=2.0, description="wall height (m), 0 < H <= 2")] | None = None
    friction: Friction | None = None

    @model_validator(mode="after")
    def _sizes(self) -> "Container":
        for key in ("radius_m", "fill_height_m"):
            value = getattr(self, key)
            if value < MIN_LIQUID_SIZE_M:
                raise _Keyed(key, f"{value:g} m is below {1e3 * MIN_LIQUID_SIZE_M:g} mm, where surface tension, "
                                  "which the sloshing model leaves out, holds the liquid")
        if self.wall_height_m is not None and not self.fill_height_m < self.wall_height_m:
            raise _Keyed("fill_height_m", f"must be below wall_height_m = {self.wall_height_m} "
                                          f"(got {self.fill_height_m})")
        return self


# ---------------------------------------------------------------------------------------------
# Motion
# ---------------------------------------------------------------------------------------------


def _coincident_index(points: list[list[float]]) -> int | None:
    p = np.asarray(points, dtype=float)
    if p.shape[0] < 2:
        return None
    d = np.linalg.norm(np.diff(p, axis=0), axis=1)
    bad = np.flatnonzero(d < COINCIDENT_TOL_M)
    return int(bad[0]) + 1 if bad.size else None


class Motion(_Model):
    """The tray path: B-spline control points, points to pass through, or way-volumes."""

    kind: Literal["path", "waypoints", "volumes"]
    control_points_m: Annotated[list[Point3], Field(min_length=2, max_length=1000, description=(
        "B-spline control points (m), 2..1000, each within 100 m of the world origin"))] | None = None
    points_m: Annotated[list[Point3], Field(min_length=2, max_length=1000, description=(
        "points the path passes through (m), 2..1000, each within 100 m of the world origin"))] | None = None
    volume_radius_m: Annotated[float, Range(gt=0, hi=10.0, description=(
        "way-volume radius (m), 0 < r <= 10"))] | None = None
    volume_radii_m: Annotated[list[Annotated[float, Range(gt=0, hi=10.0)]], Field(min_length=1, max_length=1000, description=(
        "one way-volume radius (m) per intermediate point, 0 < r <= 10"))] | None = None
    volume_half_extents_m: Annotated[list[Annotated[list[Annotated[float, Range(gt=0, hi=10.0)]],
                                                    Field(min_length=3, max_length=3)]],
                                     Field(min_length=1, max_length=1000, description=(
        "one axis-aligned box [hx, hy, hz] (m) per intermediate point, each 0 < h <= 10"))] | None = None
    optimize_path: bool = False  # waypoints / volumes: the optimizer shapes the path (thesis ch. 4)
    z_min_m: Annotated[float, Range(-100.0, 100.0, description="optimize_path: lowest tray height (m)")] | None = None
    z_max_m: Annotated[float, Range(-100.0, 100.0, description="optimize_path: highest tray height (m)")] | None = None
    theta_rad: Annotated[list[Annotated[float, Range(-100.0, 100.0)]], Field(min_length=2, max_length=2)] = Field(
        default_factory=lambda: [0.0, 0.0], description="tray yaw [start, goal] (rad), linear in s, "
                                                        "each within +-100 rad")
    degree: Annotated[int, Range(2, 7, description="B-spline degree, 2..7")] = 4
    path_samples: Annotated[int, Range(11, 100000, description="IK samples along the path, 11..100000")] = 201

    @model_validator(mode="after")
    def _check(self) -> "Motion":
        if self.kind == "path":
            if (self.control_points_m is None) == (self.points_m is None):
                raise ValueError("kind path needs exactly one of control_points_m or points_m")
        else:
            if self.control_points_m is not None:
                raise _Keyed("control_points_m", f"not used by kind {self.kind} (give points_m)")
            if self.points_m is None:
                raise _Keyed("points_m", f"required for kind {self.kind}")
        self._check_volumes()
        self._check_optimize_path()
        for name in ("control_points_m", "points_m"):
            pts = getattr(self, name)
            if pts is None:
                continue
            with np.errstate(over="ignore"):
                d = np.linalg.norm(np.asarray(pts, dtype=float), axis=1)
            i = int(np.argmax(d))
            if d[i] > WORKSPACE_BOUND_M:
                raise _Keyed(f"{name}[{i}]", f"point {d[i]:.6g} m from the world origin, beyond the "
                                             f"{WORKSPACE_BOUND_M:g} m workspace bound: a length in mm typed as m?")
        if self.points_m is not None:
            i = _coincident_index(self.points_m)
            if i is not None:
                raise _Keyed(f"points_m[{i}]", f"coincides with the previous point {self.points_m[i - 1]}")
        if self.control_points_m is not None:
            p = np.asarray(self.control_points_m, dtype=float)
            if np.max(np.linalg.norm(p - p[0], axis=1)) < COINCIDENT_TOL_M and \
                    self.theta_rad[0] == self.theta_rad[1]:
                raise _Keyed("control_points_m", "all control points coincide and the yaw does not "
                                                 "change: nothing to move")
        return self

    def _check_volumes(self) -> None:
        given = [k for k in VOLUME_KEYS if getattr(self, k) is not None]
        if self.kind != "volumes":
            if given:
                raise _Keyed(given[0], "only used by kind volumes")
            return
        if len(given) != 1:
            raise _Keyed(given[1] if given else "volume_radius_m",
                         f"kind volumes needs exactly one of {', '.join(VOLUME_KEYS)}")
        n_inner = len(self.points_m or []) - 2
        values = getattr(self, given[0])
        if given[0] != "volume_radius_m" and len(values) != n_inner:
            raise _Keyed(given[0], f"needs one entry per intermediate point of points_m ({n_inner}, "
                                   f"got {len(values)})")
        ends = np.asarray([self.points_m[0], self.points_m[-1]], dtype=float)
        for i, (centre, half) in enumerate(self.volume_boxes_or_balls(), start=1):
            inside = _in_volume(ends, np.asarray(centre, dtype=float), half)
            if inside.any():
                which = "start" if inside[0] else "goal"
                raise _Keyed(f"points_m[{i}]", f"its volume ({given[0]}) contains the {which} point")

    def volume_boxes_or_balls(self) -> list[tuple[list[float], Any]]:
        """(centre, radius (float) or half extents ([hx, hy, hz])) of each intermediate volume."""
        inner = (self.points_m or [])[1:-1] if self.kind == "volumes" else []
        if self.volume_half_extents_m is not None:
            return [(c, list(h)) for c, h in zip(inner, self.volume_half_extents_m)]
        radii = self.volume_radii_m or [self.volume_radius_m] * len(inner)
        return [(c, float(r)) for c, r in zip(inner, radii)]

    def _check_optimize_path(self) -> None:
        if self.optimize_path and self.kind == "path":
            raise _Keyed("optimize_path", "needs kind waypoints or volumes (kind path fixes the path)")
        for key in ("z_min_m", "z_max_m"):
            if getattr(self, key) is not None and not self.optimize_path:
                raise _Keyed(key, "only used with optimize_path: true")
        if self.z_min_m is not None and self.z_max_m is not None and not self.z_min_m < self.z_max_m:
            raise _Keyed("z_max_m", f"must be > z_min_m = {self.z_min_m} (got {self.z_max_m})")
        pts = self.points_m or []
        for i in (0, len(pts) - 1) if pts else ():
            z = pts[i][2]
            if (self.z_min_m is not None and z < self.z_min_m) or (self.z_max_m is not None and z > self.z_max_m):
                raise _Keyed(f"points_m[{i}]", f"z = {z} outside [z_min_m, z_max_m]")


VOLUME_KEYS = ("volume_radius_m", "volume_radii_m", "volume_half_extents_m")
"""The ways to give the way-volumes of kind volumes (exactly one)."""


def _in_volume(points: np.ndarray, centre: np.ndarray, half: Any) -> np.ndarray:
    """Which of `points` (k, 3) lie in the ball (half: radius) or box (half: [hx, hy, hz])."""
    if isinstance(half, float):
        return np.linalg.norm(points - centre, axis=1) <= half
    return np.all(np.abs(points - centre) <= np.asarray(half), axis=1)


# ---------------------------------------------------------------------------------------------
# Limits and options
# ---------------------------------------------------------------------------------------------


MIN_RESIDUAL_RATIO = 1.0e-3
"""The smallest residual limit, as a fraction of the sloshing limit: 15 um of a 15 mm limit, far
below what the model resolves. 5e-324 divided the feasible-guess search by zero (an internal error)."""


class Slosh(_Model):
    eta_limit_m: Annotated[float, Range(gt=0, hi=1.0, description="sloshing height limit (m), 0 < eta <= 1")]
    residual_ratio: Annotated[float, Range(lo=MIN_RESIDUAL_RATIO, hi=1.0, description=(
        "limit after the stop / eta_limit_m, 0.001 <= r <= 1"))] = 0.2
    verify_model: Literal["NL", "L", "Lp", "NLp", "Lvd", "NLvd", "envelope"] = "NL"
    rest_s: Annotated[float, Range(gt=0, hi=120.0, description=(
        "how long after the stop the check looks (s), 0 < t <= 120"))] = 3.0


class Limits(_Model):
    """Kinematic tray bounds for the toppra stage (None disables one)."""

    tray_velocity_m_s: Annotated[float, Range(gt=0, hi=100.0, description="m/s, 0 < v <= 100")] | None = 3.0
    tray_acceleration_m_s2: Annotated[float, Range(gt=0, hi=1000.0, description="m/s^2, 0 < a <= 1000")] | None = 20.0
    yaw_rate_rad_s: Annotated[float, Range(gt=0, hi=100.0, description="rad/s, 0 < w <= 100")] | None = 10.0
    yaw_acceleration_rad_s2: Annotated[float, Range(gt=0, hi=10000.0, description=(
        "rad/s^2, 0 < alpha <= 10000"))] | None = 100.0


class Optimizer(_Model):
    model: Literal["NL", "Lp", "L", "NLp"] = "NL"
    n_intervals: Annotated[int, Range(10, 5000, description="OCP time intervals, 10..5000")] = 150
    jerk_weight_s6: Annotated[float, Range(0.0, 1.0e3, description=(
        "k in T + k integral(u^2) (s^6), 0 <= k <= 1000"))] = 1.0e-3
    jerk_cost: Literal["integral", "mean"] = "integral"  # k*integral(u^2)dt (thesis) | k*mean(u^2) (MATRIX)
    jerk_max: Annotated[float, Range(gt=0, hi=1.0e7, description=(
        "|d^3 s / dt^3| bound (1/s^3), 0 < u <= 1e7"))] = 1000.0
    solver: Literal["ipopt", "fatrop"] = "ipopt"  # fatrop: compiled, stage-structured; IPOPT takes a failed round
    transcription: Literal["hermite-simpson", "rk4"] = "hermite-simpson"  # rk4: multiple shooting (thesis)
    multi_start: bool = False
    max_rounds: Annotated[int, Range(1, 100, description="OCP solves (tightening rounds), 1..100")] = 6
    max_solve_s: Annotated[float, Range(gt=0, hi=3600.0, description=(
        "wall-time limit of one OCP solve (s), 0 < t <= 3600; a solve past it is a solver failure "
        "(exit 3) naming the round"))] = rbudget.DEFAULT_MAX_SOLVE_S
    jit: Literal["auto", "on", "off"] = "auto"  # compile the OCP derivatives to C, cached on disk
    switch_to_verify_model: bool = True  # an OCP-model plan that fails the NL check is re-planned with NL
    midpoint_constraints: bool = False  # sloshing bound also between nodes (about 0.1 % shorter, slower)


class Export(_Model):
    rate_hz: Annotated[float, Range(1.0, 10000.0, description=(
        "controller and CSV sample rate (Hz), 1..10000"))] = 500.0
    controller_units: Literal["rad", "deg"] = "rad"
    hold_s: Annotated[float, Range(0.0, 60.0, description="start pose held before the motion (s), 0..60")] = 1.0
    joint_offsets_rad: Annotated[list[Num], Field(min_length=1)] | None = None
    plots: bool = True
    mcap: bool = True

    @model_validator(mode="after")
    def _whole_hold(self) -> "Export":
        rows = self.hold_s * self.rate_hz
        if abs(rows - round(rows)) > HOLD_ROWS_TOL:
            raise _Keyed("hold_s", f"hold_s * rate_hz must be a whole number of samples (got {self.hold_s:g} s "
                                   f"* {self.rate_hz:g} Hz = {rows:g})")
        return self


class RunBudget(_Model):
    """Resource limits of one run: past them it stops with exit 3 (or 2, when the scene alone
    decides the size), naming the key."""

    max_run_s: Annotated[float, Range(gt=0, hi=86400.0, description=(
        "wall-time budget of the whole run (s), 0 < t <= 86400"))] = rbudget.DEFAULT_MAX_RUN_S
    max_memory_mb: Annotated[float, Range(50.0, 1.0e6, description=(
        "memory budget of the run's large arrays (MB), 50..1e6"))] = rbudget.DEFAULT_MAX_MEMORY_MB

    def as_budget(self) -> rbudget.Budget:
        return rbudget.Budget(max_run_s=float(self.max_run_s), max_memory_mb=float(self.max_memory_mb))


# ---------------------------------------------------------------------------------------------
# The scene
# ---------------------------------------------------------------------------------------------


class Scene(_Model):
    """A planning scene (see CONTRACT.md for the keys). SI units; angles in rad."""

    name: str = Field(min_length=1, max_length=200, pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]*$",
                      description="used as the output folder name")
    robot: RobotModel | None = None
    tray: Tray
    container: Container
    motion: Motion
    slosh: Slosh
    limits: Limits = Field(default_factory=Limits)
    optimizer: Optimizer = Field(default_factory=Optimizer)
    export: Export = Field(default_factory=Export)
    budget: RunBudget = Field(default_factory=RunBudget)

    @model_validator(mode="after")
    def _cross_checks(self) -> "Scene":
        self._resource_checks()
        offsets = self.tray.offsets_m()
        two_r = 2.0 * self.container.radius_m
        if offsets.shape[0] > 1:
            diff = offsets[:, None, :] - offsets[None, :, :]
            dist = np.linalg.norm(diff, axis=-1)
            np.fill_diagonal(dist, np.inf)
            i, j = np.unravel_index(int(np.argmin(dist)), dist.shape)
            if dist[i, j] < two_r - 1e-12:
                key = "tray.row.pitch_m" if self.tray.row is not None else "tray.containers_xy_m"
                raise _Keyed(key, f"containers {min(i, j)} and {max(i, j)} overlap: centre distance "
                                  f"{dist[i, j]:.6g} m < 2 radius_m = {two_r:.6g} m")
        if self.export.joint_offsets_rad is not None:
            if self.robot is None:
                raise _Keyed("export.joint_offsets_rad", "needs a robot")
            n = SHIPPED_ROBOT_JOINTS.get(self.robot.model)
            if n is not None and len(self.export.joint_offsets_rad) != n:
                raise _Keyed("export.joint_offsets_rad",
                             f"{self.robot.model} has {n} joints (got {len(self.export.joint_offsets_rad)})")
        return self

    def _resource_checks(self) -> None:
        """Memory estimates the scene alone decides (before any t_end is known): the sloshing
        check over rest_s, the export of the hold, the OCP and the path samples."""
        limit = self.budget.max_memory_mb * rbudget.BYTES_PER_MB
        n = self.tray.offsets_m().shape[0]
        n_states = 6 if self.slosh.verify_model.endswith("vd") else 4
        copies = 2 if self.slosh.verify_model == "envelope" else 1
        try:
            hull = len(self.tray_layout().outermost_indices())  # the OCP's constrained containers
        except Exception:  # noqa: BLE001 (a degenerate layout: the OCP stage reports it)
            hull = n
        nx = 3 + 4 * hull
        n_joints = SHIPPED_ROBOT_JOINTS.get(self.robot.model, 7) if self.robot is not None else 0
        steps = rbudget.simulation_steps(0.0, self.slosh.rest_s, CHECK_SAMPLE_HZ)
        estimates = [
            ("slosh.rest_s", f"the sloshing check of {n} container(s) over rest_s",
             copies * rbudget.simulation_bytes(n, n_states, steps)),
            ("export.rate_hz", "the export of the hold at rate_hz",
             rbudget.export_bytes(self.export.rate_hz * (self.export.hold_s + 1.0), n_joints,
                                  mcap=self.export.mcap, plots=self.export.plots)),
            ("optimizer.n_intervals", "the OCP", rbudget.ocp_bytes(self.optimizer.n_intervals, nx, nx - 3)),
            ("motion.path_samples", "the path samples", rbudget.path_bytes(self.motion.path_samples, n_joints)),
        ]
        for key, what, nbytes in estimates:
            if nbytes > limit:
                raise _Keyed(key, f"{what} would need about {nbytes / rbudget.BYTES_PER_MB:,.0f} MB, more than "
                                  f"the memory budget of {self.budget.max_memory_mb:g} MB (budget.max_memory_mb)")

    # --- conversions to the stages' plain dataclasses -------------------------------------

    def container_spec(self) -> ContainerSpec:
        c = self.container
        return ContainerSpec(radius_m=c.radius_m, fill_height_m=c.fill_height_m,
                             density_kg_m3=c.liquid.density_kg_m3, viscosity_pa_s=c.liquid.viscosity_pa_s,
                             wall_height_m=c.wall_height_m)

    def tray_layout(self) -> TrayLayout:
        return TrayLayout(self.tray.offsets_m())

    def slosh_limits(self) -> SloshLimits:
        return SloshLimits(eta_limit_m=self.slosh.eta_limit_m, residual_ratio=self.slosh.residual_ratio)

    def motion_spec(self) -> MotionSpec:
        m = self.motion
        return MotionSpec(
            kind=m.kind,
            control_points_m=None if m.control_points_m is None else np.asarray(m.control_points_m, float),
            points_m=None if m.points_m is None else np.asarray(m.points_m, float),
            degree=m.degree,
            theta_start_rad=float(m.theta_rad[0]),
            theta_end_rad=float(m.theta_rad[1]),
            volume_radius_m=m.volume_radius_m,
            volume_radii_m=None if m.volume_radii_m is None else np.asarray(m.volume_radii_m, float),
            volume_half_extents_m=None if m.volume_half_extents_m is None else np.asarray(m.volume_half_extents_m, float),
        )

    def timing_limits(self) -> TimingLimits:
        lim = self.limits
        return TimingLimits(tray_velocity_m_s=lim.tray_velocity_m_s,
                            tray_acceleration_m_s2=lim.tray_acceleration_m_s2,
                            yaw_rate_rad_s=lim.yaw_rate_rad_s,
                            yaw_acceleration_rad_s2=lim.yaw_acceleration_rad_s2)


# ---------------------------------------------------------------------------------------------
# Loading and errors
# ---------------------------------------------------------------------------------------------


class _UniqueKeyLoader(yaml.SafeLoader):
    """SafeLoader that rejects duplicated mapping keys (PyYAML silently keeps the last)."""


def _construct_mapping(loader: yaml.SafeLoader, node: yaml.MappingNode, deep: bool = False):
    seen: set[Any] = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        if key in seen:
            mark = key_node.start_mark
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicated key {key!r} at line {mark.line + 1}", mark)
        seen.add(key)
    return loader.construct_mapping(node, deep=deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


def _key_path(loc: tuple[Any, ...]) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out


def _short(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _num(x: Any) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


def _describe(err: Mapping[str, Any]) -> tuple[str, str]:
    """(key path, message) for one pydantic error."""
    loc = tuple(err.get("loc", ()))
    typ = err.get("type", "")
    ctx = err.get("ctx") or {}
    value = err.get("input")
    # pydantic puts the union branch / model class names into loc for some types; drop them.
    loc = tuple(p for p in loc if not (isinstance(p, str) and (p.startswith("function-") or "[" in p)))
    if typ == "value_error" and isinstance(ctx.get("error"), _Keyed):
        sub = ctx["error"].key
        key = _key_path(loc)
        return (f"{key}.{sub}" if key else sub), str(ctx["error"])
    key = _key_path(loc)
    if typ == "missing":
        return key, "required key is missing"
    if typ == "extra_forbidden":
        return key, "unknown key"
    if typ == "greater_than":
        return key, f"must be > {_num(ctx.get('gt'))} (got {_short(value)})"
    if typ == "greater_than_equal":
        return key, f"must be >= {_num(ctx.get('ge'))} (got {_short(value)})"
    if typ == "less_than":
        return key, f"must be < {_num(ctx.get('lt'))} (got {_short(value)})"
    if typ == "less_than_equal":
        return key, f"must be <= {_num(ctx.get('le'))} (got {_short(value)})"
    if typ == "finite_number":
        return key, f"must be a finite number (got {_short(value)})"
    if typ in ("float_type", "float_parsing", "int_type", "int_parsing", "int_from_float"):
        what = "an integer" if typ.startswith("int") else "a number"
        return key, f"must be {what} (got {_short(value)})"
    if typ in ("bool_type", "bool_parsing"):
        return key, f"must be true or false (got {_short(value)})"
    if typ in ("too_short", "too_long"):
        if loc and isinstance(loc[-1], int) and len(loc) >= 2 and str(loc[-2]).endswith("_m"):
            shape = "[x, y] pair" if "_xy_" in str(loc[-2]) else "[x, y, z] point"
            return key, f"must be an {shape} (got {_short(value)})"
        if loc and str(loc[-1]) in ("base_xyz_m", "tool_xyz_m", "tool_rpy_rad"):
            return key, f"must be a list of 3 numbers (got {_short(value)})"
        lo, hi = ctx.get("min_length"), ctx.get("max_length")
        n = ctx.get("actual_length")
        if typ == "too_short":
            return key, f"needs at least {lo} entries (got {n})"
        return key, f"takes at most {hi} entries (got {n})"
    if typ == "literal_error":
        return key, f"must be one of {ctx.get('expected')} (got {_short(value)})"
    if typ in ("list_type", "dict_type", "model_type", "model_attributes_type"):
        want = "a list" if typ == "list_type" else "a mapping"
        return key, f"must be {want} (got {_short(value)})"
    if typ == "string_pattern_mismatch":
        return key, f"must match {ctx.get('pattern')} (got {_short(value)})"
    if typ in ("string_type", "string_too_short"):
        return key, f"must be a non-empty string (got {_short(value)})"
    if typ == "value_error":
        return key, str(ctx.get("error", err.get("msg", "")))
    return key, str(err.get("msg", typ))


def parse_scene(data: Any, *, file: str | None = None) -> Scene:
    """Validate a parsed scene mapping; raise SceneError (one line, naming file and key)."""
    prefix = f"{file}: " if file else ""
    if not isinstance(data, Mapping):
        raise SceneError(f"{prefix}the scene must be a mapping of keys (got {type(data).__name__})",
                         file=file)
    try:
        return Scene.model_validate(dict(data))
    except ValidationError as exc:
        errors = exc.errors()
        key, msg = _describe(errors[0])
        more = f" (and {len(errors) - 1} more error{'s' if len(errors) > 2 else ''})" if len(errors) > 1 else ""
        head = f"{key}: " if key else ""
        raise SceneError(f"{prefix}{head}{msg}{more}", key=key or None, file=file) from None


def validate_container(data: Mapping[str, Any], *, keys: Mapping[str, str]) -> Container:
    """A scene's `container` block from `data`, with the scene's ranges; SceneError naming
    keys[path] (say a CLI option for radius_m) for the first bad value."""
    try:
        return Container.model_validate(dict(data))
    except ValidationError as exc:
        key, msg = _describe(exc.errors()[0])
        name = keys.get(key, key)
        raise SceneError(f"{name}: {msg}", key=name) from None


def read_scene_file(path: str | Path) -> tuple[bytes, str]:
    """A scene file's bytes and its text (at most SCENE_FILE_MAX_BYTES read); InputFileError
    naming the file when it is missing, not a regular file, too large or not UTF-8."""
    data = read_input(path, max_bytes=SCENE_FILE_MAX_BYTES, what="scene file")
    return data, decode_text(data, path, what="scene file")


def load_scene(path: str | Path) -> Scene:
    """Read and validate a scene YAML file. Any problem -> SceneError naming the file and key."""
    return scene_from_text(read_scene_file(path)[1], file=str(path))


def scene_from_text(text: str, *, file: str) -> Scene:
    """Parse and validate a scene file's text (`file` names it in errors); see `load_scene`."""
    try:
        data = yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 (SafeLoader subclass)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise SceneError(f"{file}: YAML syntax error{where}: {problem}", file=file) from None
    if data is None:
        raise SceneError(f"{file}: the scene file is empty", file=file)
    scene = parse_scene(data, file=file)
    logger.debug("loaded scene %s from %s", scene.name, file)
    return scene


def scene_json_schema() -> dict[str, Any]:
    """The JSON Schema of the scene file (for `sloshplan schema`)."""
    schema = Scene.model_json_schema()
    schema.setdefault("$schema", "https://json-schema.org/draft/2020-12/schema")
    schema.setdefault("title", "sloshplan scene")
    return schema

