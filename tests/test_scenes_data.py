"""The shipped scene files: every one parses, carries the numbers its source gives, and loads."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from sloshplan.pipeline.batch import semicircle_control_points_m, semicircle_points_m
from sloshplan.stages.artifacts import GeometricPath, TrayLayout

SCENES_DIR = Path(__file__).resolve().parents[1] / "data" / "scenes"
SCENE_FILES = sorted(SCENES_DIR.glob("*.yaml"))

LENGTH_TOL_M = 1e-3  # the reference README gives the arc length to 0.1 mm
CTRL_TOL_M = 1e-6  # control points are written with 6 (semicircle: 9) decimals
SEMICIRCLE_RADIAL_TOL_M = 1e-5  # the degree-4 fit of the semicircle
MATRIX_ARC_LENGTH_M = 1.8379
"""The reference README's path length: MATRIX's spline, which starts and ends 3.9 mm inside the
plain clamped one (its end knots are shifted). The plain clamped degree-4 spline over the same 11
control points is 7.7 mm longer: 1.8456 m."""
PLAIN_ARC_LENGTH_M = 1.8456
MATRIX_END_GAP_M = 3.9e-3

EXPECTED_NAMES = {
    *(f"trajectory_{t}_{n}.yaml" for t in ("1a", "1b", "2") for n in (4, 6, 8)),
    "experiment_1a.yaml", "experiment_1b.yaml", "experiment_2.yaml",
    "semicircle.yaml", "matrix_arc.yaml", "matrix_arc_nofriction.yaml",
}


def _raw(name: str) -> dict:
    return yaml.safe_load((SCENES_DIR / name).read_text())


def _clamped_path(ctrl: list, theta: list, degree: int = 4) -> GeometricPath:
    n = len(ctrl)
    knots = np.r_[np.zeros(degree), np.linspace(0.0, 1.0, n - degree + 1), np.ones(degree)]
    return GeometricPath(knots=knots, control_points_m=np.asarray(ctrl), degree=degree,
                         theta_start_rad=theta[0], theta_end_rad=theta[1])


def test_every_reference_scene_is_shipped():
    assert EXPECTED_NAMES <= {p.name for p in SCENE_FILES}


@pytest.mark.parametrize("path", SCENE_FILES, ids=lambda p: p.stem)
def test_scene_has_the_contract_keys(path: Path):
    raw = yaml.safe_load(path.read_text())
    assert {"name", "tray", "container", "motion", "slosh"} <= set(raw)
    motion = raw["motion"]
    assert motion["kind"] in ("path", "waypoints", "volumes")
    assert np.asarray(motion.get("control_points_m", motion.get("points_m"))).shape[1] == 3
    assert raw["slosh"]["eta_limit_m"] > 0


def test_thesis_scenes_row_and_container():
    for traj, theta_end in (("1a", math.pi), ("1b", 2 * math.pi), ("2", math.pi)):
        for n in (4, 6, 8):
            raw = _raw(f"trajectory_{traj}_{n}.yaml")
            assert raw["tray"]["row"] == {"count": n, "pitch_m": 0.15}
            assert raw["container"]["radius_m"] == 0.049 and raw["container"]["fill_height_m"] == 0.08
            assert raw["slosh"]["eta_limit_m"] == 0.015
            assert raw["optimizer"]["model"] == "Lp"
            assert "robot" not in raw
            assert raw["motion"]["theta_rad"][1] == pytest.approx(theta_end, abs=1e-9)


def test_path2_uses_each_point_twice():
    ctrl = np.asarray(_raw("trajectory_2_8.yaml")["motion"]["control_points_m"])
    assert ctrl.shape == (20, 3)
    np.testing.assert_array_equal(ctrl[0::2], ctrl[1::2])
    np.testing.assert_allclose(ctrl[4], [0.4508, -0.5, 1.5176], atol=CTRL_TOL_M)


def test_matrix_arc_facts():
    raw = _raw("matrix_arc.yaml")
    offsets = np.asarray(raw["tray"]["containers_xy_m"])
    np.testing.assert_allclose(np.hypot(offsets[:, 0], offsets[:, 1]), 0.115, atol=1e-6)
    assert raw["container"]["liquid"]["density_kg_m3"] == 998.2071
    assert raw["slosh"]["eta_limit_m"] * raw["slosh"]["residual_ratio"] == pytest.approx(0.003)
    assert raw["optimizer"]["jerk_max"] == 1000.0
    assert raw["optimizer"]["jerk_weight_s6"] == 0.01 and raw["optimizer"]["jerk_cost"] == "mean"
    assert raw["container"]["friction"] == {"mu": 0.419677, "mass_kg": 0.197, "com_height_m": 0.0281}
    assert raw["robot"]["tool_xyz_m"] == [0.0, 0.0, 0.108]
    path = _clamped_path(raw["motion"]["control_points_m"], raw["motion"]["theta_rad"])
    assert path.length_m == pytest.approx(PLAIN_ARC_LENGTH_M, abs=LENGTH_TOL_M)
    # Cut the plain spline where it is 3.9 mm from its ends: MATRIX's length.
    s = np.linspace(0.0, 1.0, 200001)
    pts = path.position_m(s)
    inside = (np.linalg.norm(pts - pts[0], axis=1) >= MATRIX_END_GAP_M) & (
        np.linalg.norm(pts - pts[-1], axis=1) >= MATRIX_END_GAP_M)
    cut = pts[inside]
    assert np.sum(np.linalg.norm(np.diff(cut, axis=0), axis=1)) == pytest.approx(MATRIX_ARC_LENGTH_M, abs=LENGTH_TOL_M)
    # The hull of the diagonal layout is all four containers.
    assert TrayLayout(offsets).outermost_indices() == (0, 1, 2, 3)
    nofric = _raw("matrix_arc_nofriction.yaml")
    assert "friction" not in nofric["container"]
    assert nofric["motion"] == raw["motion"] and nofric["tray"] == raw["tray"]


def test_semicircle_fit_is_close_to_the_semicircle():
    raw = _raw("semicircle.yaml")
    ctrl = np.asarray(raw["motion"]["control_points_m"])
    _, fitted = semicircle_control_points_m(0.4, math.pi / 2)
    np.testing.assert_allclose(ctrl, fitted, atol=CTRL_TOL_M)
    path = _clamped_path(ctrl.tolist(), raw["motion"]["theta_rad"])
    s = np.linspace(0.0, 1.0, 4001)
    pts = path.position_m(s)
    radial = np.linalg.norm(pts - np.array([0.0, 0.4, 0.0]), axis=1) - 0.4
    assert np.max(np.abs(radial)) < SEMICIRCLE_RADIAL_TOL_M
    assert np.max(np.abs(pts - semicircle_points_m(0.4, math.pi / 2, s))) < SEMICIRCLE_RADIAL_TOL_M
    assert path.length_m == pytest.approx(math.pi * 0.4, rel=1e-5)
    assert raw["slosh"]["eta_limit_m"] == 0.03 and raw["container"]["radius_m"] == 0.049


@pytest.mark.parametrize("path", SCENE_FILES, ids=lambda p: p.stem)
def test_scene_loads_with_load_scene(path: Path):
    scene_mod = pytest.importorskip("sloshplan.pipeline.scene")
    scene = scene_mod.load_scene(path)
    raw = yaml.safe_load(path.read_text())
    assert scene.name == raw["name"]
    assert scene.slosh_limits().eta_limit_m == raw["slosh"]["eta_limit_m"]
    assert scene.tray_layout().count == (raw["tray"]["row"]["count"] if "row" in raw["tray"]
                                         else len(raw["tray"]["containers_xy_m"]))
    assert (scene.robot is None) == ("robot" not in raw)


def test_matrix_arc_through_the_path_stage():
    scene_mod = pytest.importorskip("sloshplan.pipeline.scene")
    path_mod = pytest.importorskip("sloshplan.stages.path")
    scene = scene_mod.load_scene(SCENES_DIR / "matrix_arc.yaml")
    path = path_mod.build_path(scene.motion_spec())
    assert path.length_m == pytest.approx(PLAIN_ARC_LENGTH_M, abs=LENGTH_TOL_M)
    np.testing.assert_allclose(path.position_m(0.0), [0.1508, -0.6, 1.2176], atol=1e-12)
    assert path.theta_rad(1.0) == pytest.approx(math.pi, abs=1e-9)
    assert scene.container.friction is not None and scene.container.friction.mu == 0.419677
    assert scene.optimizer.model == "NL" and scene.optimizer.jerk_max == 1000.0
    semi = path_mod.build_path(scene_mod.load_scene(SCENES_DIR / "semicircle.yaml").motion_spec())
    assert semi.length_m == pytest.approx(math.pi * 0.4, rel=1e-5)
