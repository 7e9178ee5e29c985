"""Path stage: clamped B-splines, interpolation through points, way-volume selection, yaw."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import BSpline

from sloshplan.errors import SceneError
from sloshplan.stages.path import MotionSpec, build_path, chord_parameters

THROUGH_TOL_M = 1e-9
END_TOL_M = 1e-12
LENGTH_TOL_M = 1e-9

# Thesis' Path 2 (reference README sec. 2): 10 points, each used twice as control points.
PATH2_POINTS = np.array([
    [0.1508, -0.5, 1.2176], [0.1508, -0.5, 1.4176], [0.4508, -0.5, 1.5176], [0.4508, -0.2, 1.4176],
    [0.3508, -0.2, 1.4176], [0.3508, 0.2, 1.5176], [0.6508, 0.2, 1.6176], [0.6508, 0.5, 1.7176],
    [0.1508, 0.5, 1.5176], [0.1508, 0.5, 1.2176]])
# Path 1 (reference README sec. 1): 11 control points, degree 4, length 1.8379 m.
ARC_CTRL = np.array([
    [0.150800, 0.309971, 0.455164, 0.570504, 0.644680, 0.670415, 0.645185, 0.571466, 0.456487, 0.311525, 0.150800],
    [-0.600000, -0.571156, -0.486296, -0.353739, -0.186487, -0.000943, 0.184692, 0.352213, 0.485188, 0.570576, 0.600000],
    [1.217600, 1.309497, 1.393324, 1.459916, 1.502742, 1.517600, 1.503033, 1.460471, 1.394088, 1.310395, 1.217600]]).T


def test_clamped_spline_ends_on_control_points_and_matches_eq_3_4():
    path = build_path(MotionSpec("path", control_points_m=ARC_CTRL, theta_end_rad=np.pi))
    np.testing.assert_allclose(path.position_m(0.0), ARC_CTRL[0], atol=END_TOL_M)
    np.testing.assert_allclose(path.position_m(1.0), ARC_CTRL[-1], atol=END_TOL_M)
    assert path.degree == 4
    # eq. 3.4: uniform interior knots, multiplicity degree + 1 at the ends.
    n, k = ARC_CTRL.shape[0], 4
    want = np.r_[np.zeros(k + 1), np.arange(1, n - k) / (n - k), np.ones(k + 1)]
    np.testing.assert_allclose(path.knots, want, atol=1e-15)
    s = np.linspace(0, 1, 7)
    ref = BSpline(want, ARC_CTRL, k)(s)
    np.testing.assert_allclose(path.position_m(s), ref, atol=END_TOL_M)


def test_theta_linear_in_s():
    path = build_path(MotionSpec("path", control_points_m=ARC_CTRL, theta_start_rad=0.5, theta_end_rad=0.5 + 2 * np.pi))
    s = np.linspace(0, 1, 11)
    np.testing.assert_allclose(path.theta_rad(s), 0.5 + 2 * np.pi * s, atol=1e-15)
    assert path.dtheta_ds_rad == pytest.approx(2 * np.pi)


def test_duplicated_control_points_give_corners():
    ctrl = np.repeat(PATH2_POINTS, 2, axis=0)
    path = build_path(MotionSpec("path", control_points_m=ctrl, theta_end_rad=np.pi))
    assert path.control_points_m.shape == (20, 3) and path.degree == 4
    np.testing.assert_allclose(path.position_m([0.0, 1.0]), PATH2_POINTS[[0, -1]], atol=END_TOL_M)


@pytest.mark.parametrize("kind,degree", [("waypoints", 4), ("waypoints", 3), ("path", 4), ("waypoints", 2)])
def test_interpolation_passes_through_every_point(kind, degree):
    path = build_path(MotionSpec(kind, points_m=PATH2_POINTS, degree=degree))
    u = chord_parameters(PATH2_POINTS)
    err = np.linalg.norm(path.position_m(u) - PATH2_POINTS, axis=1)
    assert err.max() <= THROUGH_TOL_M
    np.testing.assert_allclose(path.points_m, PATH2_POINTS)
    # natural ends: r'' = 0 at both ends (and r''' = 0 for the quintic)
    np.testing.assert_allclose(path.derivative(np.array([0.0, 1.0]), 2), 0.0, atol=1e-8)
    if path.degree == 5:
        np.testing.assert_allclose(path.derivative(np.array([0.0, 1.0]), 3), 0.0, atol=1e-7)


def test_volumes_inside_spheres_and_not_longer():
    radius = 0.05
    vol = build_path(MotionSpec("volumes", points_m=PATH2_POINTS, volume_radius_m=radius, theta_end_rad=np.pi))
    through = build_path(MotionSpec("waypoints", points_m=PATH2_POINTS))
    chosen = vol.points_m
    np.testing.assert_array_equal(chosen[[0, -1]], PATH2_POINTS[[0, -1]])
    dist = np.linalg.norm(chosen[1:-1] - PATH2_POINTS[1:-1], axis=1)
    assert np.all(dist <= radius)
    assert vol.length_m <= through.length_m + LENGTH_TOL_M
    assert vol.length_m < 0.95 * through.length_m  # the freedom is actually used on Path 2
    # and the path passes through the chosen points
    err = np.linalg.norm(vol.position_m(chord_parameters(chosen)) - chosen, axis=1)
    assert err.max() <= THROUGH_TOL_M


def test_few_control_points_are_degree_elevated_bezier():
    a, b = np.array([0.0, 0.0, 0.0]), np.array([1.0, 2.0, 2.0])
    path = build_path(MotionSpec("path", control_points_m=np.array([a, b])))
    assert path.degree == 4 and path.diagnostics["degree_elevated_from"] == 1
    s = np.linspace(0, 1, 9)
    np.testing.assert_allclose(path.position_m(s), a + s[:, None] * (b - a), atol=1e-14)  # uniform line
    assert path.length_m == pytest.approx(3.0, abs=1e-12)
    np.testing.assert_allclose(path.derivative(s, 2), 0.0, atol=1e-12)
    p = np.array([[0.0, 0, 0], [1.0, 1.0, 0], [2.0, 0, 0]])  # three points: the quadratic Bezier
    quad = build_path(MotionSpec("path", control_points_m=p))
    want = ((1 - s) ** 2)[:, None] * p[0] + (2 * s * (1 - s))[:, None] * p[1] + (s**2)[:, None] * p[2]
    np.testing.assert_allclose(quad.position_m(s), want, atol=1e-14)


def test_degenerate_inputs_raise_scene_error_naming_the_key():
    with pytest.raises(SceneError) as info:
        build_path(MotionSpec("waypoints", points_m=np.array([[0, 0, 0], [1, 0, 0], [1, 0, 0]])))
    assert info.value.key == "motion.points_m[2]"
    same = np.array([[0.2, 0.1, 1.0]] * 5)
    with pytest.raises(SceneError) as info:
        build_path(MotionSpec("path", control_points_m=same))
    assert info.value.key == "motion.control_points_m" and "zero-length" in str(info.value)
    # turning in place is a motion: allowed
    turn = build_path(MotionSpec("path", control_points_m=same, theta_end_rad=np.pi))
    assert turn.length_m < 1e-12
    with pytest.raises(SceneError) as info:
        build_path(MotionSpec("path", control_points_m=ARC_CTRL, degree=1))
    assert info.value.key == "motion.degree"
    with pytest.raises(SceneError) as info:
        build_path(MotionSpec("volumes", points_m=PATH2_POINTS, volume_radius_m=None))
    assert info.value.key == "motion.volume_radius_m"
