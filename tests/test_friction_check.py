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
    from sloshplan.pipeline.run import _container_constants
    from sloshplan.stages.refine import RefineOptions, refine

    scene, res = _load(LOOSE_ROW)
    assert res.ok, res.error
    assert res.refinement.friction is not None and res.refinement.friction.passed
    opts = RefineOptions.from_scene(scene)
    assert opts.friction.margin == FRICTION_MARGIN
    full = replace(opts, friction=replace(opts.friction, margin=1.0))
    out = refine(res.path, None, scene.tray_layout(), _container_constants(scene), scene.slosh_limits(), full,
                 guess=res.timing)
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


@pytest.mark.slow
def test_exported_motion_resimulated_independently_keeps_every_friction_row(tmp_path):
    """Export the loose-row scene (3 containers, mu 0.12) at 5 kHz; from tray.csv alone
    (second differences of x, y, z, theta), rigid containers with the scene's mu and centre-of-
    mass height: every ratio of every container is <= 1, and non-slip binds."""
    from sloshplan.pipeline.run import plan_and_export

    out = tmp_path / "out"
    result = plan_and_export(LOOSE_ROW, out)
    assert result.ok, result.error
    header, data = _read_csv(out / "tray.csv")
    assert header == ["t_s", "x_m", "y_m", "z_m", "theta_rad"]
    t, x, y, z, th = data.T
    h = np.diff(t)
    interior = np.flatnonzero(np.abs(h[:-1] - h[0]) < 1e-9 * h[0]) + 1  # uniform neighbours only
    dt = h[0]
    second = lambda f: (f[interior + 1] - 2 * f[interior] + f[interior - 1]) / dt**2  # noqa: E731
    first = lambda f: (f[interior + 1] - f[interior - 1]) / (2 * dt)  # noqa: E731
    axx, ayy, azz, thdd, thd, thc = second(x), second(y), second(z), second(th), first(th), th[interior]
    report = json.loads((out / "report.json").read_text())
    mu, hg, radius, ratio_j = 0.12, 0.03, 0.035, 0.5
    worst = {"non_lift": 0.0, "non_slip": 0.0, "non_tip": 0.0, "non_twist": 0.0}
    for ox, oy in [(-0.09, 0.0), (0.0, 0.0), (0.09, 0.0)]:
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
    assert all(v <= 1.0 for v in worst.values()), worst
    assert worst["non_slip"] >= BINDING
    # report.json gives each container's worst ratio per row and where, and agrees with this.
    fr = report["friction"]
    assert fr["passed"] and len(fr["containers"]) == 3
    assert all({"ratio_max", "t_s"} <= set(c["non_slip"]) for c in fr["containers"])
    assert fr["worst_ratio"] == pytest.approx(worst["non_slip"], rel=FD_TOL)
    assert "plots/friction.png" in report["export"]["files"]
