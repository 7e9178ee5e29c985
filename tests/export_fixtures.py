"""Fabricated artifacts for the export tests: a path, a rest-to-rest law, a hand-built check."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from sloshplan.stages.artifacts import (ContainerCheck, ContainerSpec, GeometricPath, RobotPath, TimeLaw,
                                        TrayLayout, Verification)
from sloshplan.stages.export import ExportOptions, Plan

JOINTS = ("j1", "j2", "j3", "j4", "j5", "j6")
QD_MAX_RAD_S = np.radians([140.0, 160.0, 170.0, 450.0, 375.0, 550.0])


def make_path() -> GeometricPath:
    """Clamped degree-4 B-spline over 5 control points (one span), yaw 0 -> pi/2."""
    ctrl = np.array([[0.4, -0.3, 1.2], [0.5, -0.2, 1.3], [0.6, 0.0, 1.35], [0.5, 0.2, 1.3], [0.4, 0.3, 1.2]])
    knots = np.r_[np.zeros(5), np.ones(5)]
    return GeometricPath(knots, ctrl, 4, 0.0, np.pi / 2)


def make_law(t_end_s: float = 1.2345) -> TimeLaw:
    """Rest-to-rest jerk +J, -J, -J, +J on four equal intervals, scaled so s(t_end) = 1."""
    t = np.linspace(0.0, t_end_s, 5)
    unit = TimeLaw.from_jerk(t, np.array([1.0, -1.0, -1.0, 1.0]), source="test")
    s_end = float(unit.evaluate(t_end_s))
    return TimeLaw.from_jerk(t, np.array([1.0, -1.0, -1.0, 1.0]) / s_end, source="test")


def make_tray(n: int = 3) -> TrayLayout:
    return TrayLayout.row(n, 0.09)


def make_verification(t_end_s: float, tray: TrayLayout, *, passed: bool = True, rest_s: float = 1.0,
                      eta_limit_m: float = 0.015) -> Verification:
    """A hand-built check: a decaying sine per container, the largest peak 0.8 (or 1.2) x the limit."""
    t = np.linspace(0.0, t_end_s + rest_s, 400)
    peak = (0.8 if passed else 1.2) * eta_limit_m
    shape = np.abs(np.sin(5 * t)) * np.exp(-t)
    shape /= shape.max()  # the last container peaks at exactly `peak` (during the motion)
    eta = np.stack([peak * (0.5 + 0.5 * i / max(tray.count - 1, 1)) * shape for i in range(tray.count)], axis=1)
    after = t > t_end_s
    eta[after] *= 0.5  # a settled residual (below 0.2 x the limit when passing)
    residual = 0.2 * eta_limit_m
    checks = tuple(ContainerCheck(index=i, offset_m=(float(tray.offsets_m[i, 0]), float(tray.offsets_m[i, 1])),
                                  eta_max_m=float(eta[~after, i].max()), t_peak_s=float(t[np.argmax(eta[:, i])]),
                                  eta_residual_max_m=float(eta[after, i].max()), t_residual_peak_s=t_end_s,
                                  passed=bool(eta[~after, i].max() <= eta_limit_m and eta[after, i].max() <= residual))
                   for i in range(tray.count))
    assert all(c.passed for c in checks) == passed
    return Verification(model="NL", passed=passed, eta_limit_m=eta_limit_m, residual_limit_m=0.2 * eta_limit_m,
                        t_end_s=t_end_s, containers=checks, t_s=t, eta_m=eta)


def make_robot_path(qd_max_rad_s: np.ndarray = QD_MAX_RAD_S) -> RobotPath:
    """q(s) = q0 + s * dq: linear in s, so dq/ds is exact and d2q/ds2 = 0."""
    s = np.linspace(0.0, 1.0, 51)
    q0 = np.array([1.3, -0.3, -2.0, 0.0, -1.7, 1.8])
    dq = np.array([-1.0, 0.2, 0.1, 0.5, -0.3, 0.8])
    q = q0 + s[:, None] * dq
    return RobotPath(s=s, q_rad=q, dq_ds_rad=np.tile(dq, (s.size, 1)), d2q_ds2_rad=np.zeros_like(q),
                     joint_names=JOINTS, q_min_rad=np.full(6, -3.0), q_max_rad=np.full(6, 3.0),
                     qd_max_rad_s=qd_max_rad_s, qdd_max_rad_s2=np.full(6, 50.0))


def make_plan(*, robot: bool = True, passed: bool = True, options: ExportOptions | None = None,
              t_end_s: float = 1.2345, robot_path: RobotPath | None = None) -> Plan:
    path, law, tray = make_path(), make_law(t_end_s), make_tray()
    rp = (robot_path or make_robot_path()) if robot else None
    return Plan(scene_name="fab-scene", path=path, law=law, verification=make_verification(t_end_s, tray, passed=passed),
                tray=tray, options=options or ExportOptions(), container=ContainerSpec(0.035, 0.04),
                robot=SimpleNamespace(name="fake") if robot else None, robot_path=rp,
                stages=({"name": "path", "wall_s": 0.01, "status": "ok", "diagnostics": {}},
                        {"name": "refine", "wall_s": 0.2, "status": "ok", "diagnostics": {"iterations": 12}}),
                solve_time_s=0.2, rounds=1, start_time_ns=1_700_000_000_000_000_000)
