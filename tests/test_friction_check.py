"""Friction in continuous time: the row formulas (closed-form cases), the dense check, the
re-plan of a plan that breaks a row between nodes, and an independent re-simulation of an
exported plan (finite differences of tray.csv, not the planner's functions)."""

from __future__ import annotations

import csv
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from sloshplan.stages import slosh
from sloshplan.stages.friction_check import FRICTION_MARGIN, FrictionSpec, check_friction

HERE = Path(__file__).resolve().parent
LOOSE_ROW = HERE / "friction_scenes" / "loose_row.yaml"
G = 9.81  # the test's own gravity (the planner's is slosh.G_M_S2; they must agree)
CLOSED_FORM_TOL = 1e-12
FD_TOL = 2e-3
"""Finite differences of 12-digit samples at 5 kHz: error of the re-simulated ratios (relative)."""
BINDING = 0.99
"""The non-slip row binds: its worst ratio comes within 1 % of the limit."""


def test_gravity_agrees():
    assert slosh.G_M_S2 == pytest.approx(G, abs=1e-9)


def test_friction_rows_closed_form():
    """A container pushed at a (m/s^2) sideways, lifted at az, turned at thdd: the ratios are
    a / (mu (g + az)), a h / (R (g + az)), -az / g and ratio R thdd / (2/3 mu (g + az))."""
    spec = {"radius_m": 0.035, "mu": 0.3, "com_height_m": 0.05, "twist_inertia_ratio": 0.5}
    a, az, thdd = np.array([1.2]), np.array([-2.0]), np.array([-4.0])
    r = slosh.friction_ratios(0.6 * a, 0.8 * a, az, thdd, **spec)
    n = G + az
    assert r["non_slip"] == pytest.approx(a / (0.3 * n), rel=CLOSED_FORM_TOL)
    assert r["non_tip"] == pytest.approx(a * 0.05 / (0.035 * n), rel=CLOSED_FORM_TOL)
    assert r["non_lift"] == pytest.approx(2.0 / G, rel=CLOSED_FORM_TOL)
    assert r["non_twist"] == pytest.approx(0.5 * 0.035 * 4.0 / (2.0 / 3.0 * 0.3 * n), rel=CLOSED_FORM_TOL)
    lifted = slosh.friction_ratios(a, a, np.array([-12.0]), thdd, **spec)  # free fall and more
    assert lifted["non_lift"] > 1 and np.isinf(lifted["non_slip"]).all()


def _load(path: Path):
    from sloshplan.pipeline.run import run
    from sloshplan.pipeline.scene import load_scene

    scene = load_scene(path)
    return scene, run(scene, until="refine")


def test_dense_check_and_replan_when_a_row_breaks_between_nodes():
    """Planned to the full capacity (margin 1), the non-slip row holds at the nodes but not
    between them; the rounds loop re-plans with a tightened margin until the dense check passes."""
    from sloshplan.stages.refine import RefineOptions, refine

    scene, res = _load(LOOSE_ROW)
    assert res.ok, res.error
    assert res.refinement.friction is not None and res.refinement.friction.passed
    opts = RefineOptions.from_scene(scene)
    assert opts.friction.margin == FRICTION_MARGIN
    full = replace(opts, friction=replace(opts.friction, margin=1.0))
    spec = scene.container_spec()
    constants = slosh.container_constants(spec.radius_m, spec.fill_height_m, density_kg_m3=spec.density_kg_m3,
                                          viscosity_pa_s=spec.viscosity_pa_s)
    out = refine(res.path, None, scene.tray_layout(), constants, scene.slosh_limits(), full, guess=res.timing)
    hist = out.history
    assert hist[0]["friction_passed"] is False and hist[0]["friction_ratio_max"] > 1.0
    assert hist[-1]["friction_passed"] is True and hist[-1]["friction_margin"] < 1.0
    assert out.friction.passed and out.friction.worst_ratio <= 1.0
    # The check is independent of the OCP: evaluated again on a finer grid it agrees.
    fine = check_friction(_motion(res), scene.tray_layout(), scene.container.radius_m,
                          FrictionSpec(mu=0.12, com_height_m=0.03), sample_hz=8000.0)
    assert fine.worst_ratio == pytest.approx(res.refinement.friction.worst_ratio, abs=1e-5)


def _motion(res):
    from sloshplan.stages.artifacts import PathMotion

    return PathMotion(res.path, res.refinement.law)


def _read_csv(path: Path) -> tuple[list[str], np.ndarray]:
    with path.open() as fh:
        rows = list(csv.reader(fh))
    return rows[0], np.array(rows[1:], dtype=float)


def _resimulated_ratios(t: np.ndarray, r: np.ndarray, th: np.ndarray, offsets: list[tuple[float, float]], *,
                        mu: float, hg: float, radius: float, ratio_j: float = 0.5) -> dict[str, float]:
    """Worst ratio per row over rigid containers at `offsets` on a tray whose origin moves along
    r(t) (k, 3) with yaw th(t): accelerations by central differences of the samples."""
    h = np.diff(t)
    interior = np.flatnonzero(np.abs(h[:-1] - h[0]) < 1e-9 * h[0]) + 1  # uniform neighbours only
    dt = h[0]
    second = lambda f: (f[interior + 1] - 2 * f[interior] + f[interior - 1]) / dt**2  # noqa: E731
    first = lambda f: (f[interior + 1] - f[interior - 1]) / (2 * dt)  # noqa: E731
    axx, ayy, azz = second(r[:, 0]), second(r[:, 1]), second(r[:, 2])
    thdd, thd, thc = second(th), first(th), th[interior]
    worst = {"non_lift": 0.0, "non_slip": 0.0, "non_tip": 0.0, "non_twist": 0.0}
    for ox, oy in offsets:
        dx, dy = ox * np.cos(thc) - oy * np.sin(thc), ox * np.sin(thc) + oy * np.cos(thc)
        ax = axx - thdd * dy - thd**2 * dx  # rigid body: a_i = a_O + alpha x d - omega^2 d
        ay = ayy + thdd * dx - thd**2 * dy
        normal = G + azz
        assert np.all(normal > 0)
        worst["non_lift"] = max(worst["non_lift"], float(np.max(-azz / G)))
        worst["non_slip"] = max(worst["non_slip"], float(np.max(np.hypot(ax, ay) / (mu * normal))))
        worst["non_tip"] = max(worst["non_tip"], float(np.max(np.hypot(ax, ay) * hg / (radius * normal))))
        worst["non_twist"] = max(worst["non_twist"],
                                 float(np.max(ratio_j * radius * np.abs(thdd) / (2 / 3 * mu * normal))))
    return worst


def _check_report(report: dict, worst: dict[str, float], n: int) -> None:
    """report.json gives each container's worst ratio per row and where, and agrees with the
    re-simulation; the plot shows them."""
    fr = report["friction"]
    assert fr["passed"] and len(fr["containers"]) == n
    assert all({"ratio_max", "t_s"} <= set(c[row]) for c in fr["containers"] for row in worst)
    assert fr["worst_row"] == "non_slip"
    assert fr["worst_ratio"] == pytest.approx(worst["non_slip"], rel=FD_TOL)


@pytest.mark.slow
def test_exported_tray_motion_resimulated_independently_keeps_every_friction_row(tmp_path):
    """Export the loose-row scene (3 containers, mu 0.12) at 5 kHz; from tray.csv alone
    (second differences of x, y, z, theta), rigid containers with the scene's mu and centre-of-
    mass height: every ratio of every container is <= 1, and non-slip binds."""
    from sloshplan.pipeline.run import plan_and_export

    out = tmp_path / "out"
    result = plan_and_export(LOOSE_ROW, out)
    assert result.ok, result.error
    header, data = _read_csv(out / "tray.csv")
    assert header == ["t_s", "x_m", "y_m", "z_m", "theta_rad"]
    worst = _resimulated_ratios(data[:, 0], data[:, 1:4], data[:, 4], [(-0.09, 0.0), (0.0, 0.0), (0.09, 0.0)],
                                mu=0.12, hg=0.03, radius=0.035)
    print(f"loose row, re-simulated from tray.csv: {worst}")
    assert all(v <= 1.0 for v in worst.values()), worst
    assert worst["non_slip"] >= BINDING
    report = json.loads((out / "report.json").read_text())
    _check_report(report, worst, 3)
    assert "plots/friction.png" in report["export"]["files"]


COMAU_GRID = HERE / "friction_scenes" / "comau_grid.yaml"
TILT_TOL = 1e-6


@pytest.mark.slow
def test_exported_joints_resimulated_independently_keep_every_friction_row(tmp_path):
    """The issue's case: 5 containers on the Comau, mu 0.3, IPOPT + Hermite-Simpson, exported at
    5 kHz. From joints.csv alone: forward kinematics of every sample (pinocchio, not the OCP's
    functions), then second differences: every ratio of every container <= 1, non-slip binds."""
    import yaml

    from sloshplan.pipeline.run import plan_and_export
    from sloshplan.robot import load_robot

    out = tmp_path / "out"
    result = plan_and_export(COMAU_GRID, out)
    assert result.ok, result.error
    scene = yaml.safe_load(COMAU_GRID.read_text())
    rob = dict(scene["robot"])
    robot = load_robot(rob.pop("model"), base_xyz_m=tuple(rob["base_xyz_m"]), tool_xyz_m=tuple(rob["tool_xyz_m"]),
                       tool_rpy_rad=tuple(rob["tool_rpy_rad"]))
    _, data = _read_csv(out / "joints.csv")
    poses = [robot.tray_pose(q) for q in data[:, 1:]]
    r = np.array([p for p, _ in poses])
    rot = np.array([m for _, m in poses])
    assert np.max(np.abs(rot[:, 2, 2] - 1.0)) < TILT_TOL  # the tray stays level
    th = np.unwrap(np.arctan2(rot[:, 1, 0], rot[:, 0, 0]))
    fr = scene["container"]["friction"]
    worst = _resimulated_ratios(data[:, 0], r, th, [tuple(o) for o in scene["tray"]["containers_xy_m"]],
                                mu=fr["mu"], hg=fr["com_height_m"], radius=scene["container"]["radius_m"])
    print(f"Comau grid, re-simulated from joints.csv: {worst}")
    assert all(v <= 1.0 for v in worst.values()), worst
    assert worst["non_slip"] >= BINDING
    _check_report(json.loads((out / "report.json").read_text()), worst, 5)
