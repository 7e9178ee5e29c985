"""Robot kinematics: shipped URDF vs the DH chain, flange at q = 0, tool transform, IK, loading."""

from __future__ import annotations

import numpy as np
import pytest

from sloshplan.errors import InputFileError, SceneError, UnreachableError
from sloshplan.robot import COMAU_SMARTSIX, dh_fk, load_robot, rot_z
from sloshplan.robot.dh import urdf_from_dh

FK_TOL_M = 1e-9
FK_TOL_ROT = 1e-9
IK_TOL_M = 1e-9
IK_TOL_ROT = 1e-9
IK_TOL_Q_RAD = 1e-9
JAC_FD_TOL = 1e-7
ARC_SEED = np.array([1.319143, -0.329823, -2.086285, 0.0, -1.756462, 1.822449])


@pytest.fixture(scope="module")
def comau():
    return load_robot("comau-smartsix")


def random_q(robot, rng, n):
    lo = np.maximum(robot.q_min_rad, -np.pi)
    hi = np.minimum(robot.q_max_rad, np.pi)
    return rng.uniform(lo, hi, size=(n, robot.n_joints))


def test_flange_at_zero_is_the_published_pose(comau):
    p, R = comau.flange_pose(np.zeros(6))
    np.testing.assert_allclose(p, [0.02, 0.0, 1.7821], atol=FK_TOL_M)
    np.testing.assert_allclose(R, np.diag([-1.0, -1.0, 1.0]), atol=FK_TOL_ROT)


def test_urdf_fk_equals_dh_chain(comau):
    rng = np.random.default_rng(3)
    for q in random_q(comau, rng, 50):
        p, R = comau.flange_pose(q)
        T = dh_fk(q)
        assert np.max(np.abs(p - T[:3, 3])) <= FK_TOL_M
        assert np.max(np.abs(R - T[:3, :3])) <= FK_TOL_ROT


def test_shipped_urdf_is_the_generated_one():
    from importlib import resources

    text = resources.files("sloshplan.data").joinpath("robots", "comau_smartsix.urdf").read_text()
    assert text == urdf_from_dh(COMAU_SMARTSIX, "comau_smartsix")


def test_limits_from_datasheet(comau):
    np.testing.assert_allclose(np.degrees(comau.qd_max_rad_s), [140, 160, 170, 450, 375, 550])
    np.testing.assert_allclose(np.degrees(comau.q_min_rad), [-170, -85, -170, -210, -130, -2700])
    np.testing.assert_allclose(np.degrees(comau.q_max_rad), [170, 155, 0, 210, 130, 2700], atol=1e-12)
    assert comau.qdd_max_rad_s2 is None


def test_tool_and_base_transform():
    base, tool = np.array([0.1, -0.2, 0.3]), np.array([0.01, 0.02, 0.108])
    rpy = (0.1, -0.2, 0.3)
    robot = load_robot("comau-smartsix", base_xyz_m=base, tool_xyz_m=tool, tool_rpy_rad=rpy)
    plain = load_robot("comau-smartsix")
    q = ARC_SEED
    pf, Rf = plain.flange_pose(q)
    p, R = robot.tray_pose(q)
    from sloshplan.robot.dh import rpy_to_rotation

    np.testing.assert_allclose(p, base + pf + Rf @ tool, atol=FK_TOL_M)
    np.testing.assert_allclose(R, Rf @ rpy_to_rotation(rpy), atol=FK_TOL_ROT)


def test_jacobian_and_bias_match_finite_differences(comau):
    rng = np.random.default_rng(5)
    q = ARC_SEED + 0.1 * rng.normal(size=6)
    qd = rng.normal(size=6)
    h = 1e-6
    p_plus, _ = comau.tray_pose(q + h * qd)
    p_minus, _ = comau.tray_pose(q - h * qd)
    J = comau.tray_jacobian(q)
    np.testing.assert_allclose(J[:3] @ qd, (p_plus - p_minus) / (2 * h), atol=JAC_FD_TOL)
    bias_fd = (comau.tray_jacobian(q + h * qd) @ qd - comau.tray_jacobian(q - h * qd) @ qd) / (2 * h)
    np.testing.assert_allclose(comau.tray_bias_acceleration(q, qd), bias_fd, atol=JAC_FD_TOL)


def test_ik_round_trip():
    robot = load_robot("comau-smartsix", tool_xyz_m=(0.0, 0.0, 0.108))
    rng = np.random.default_rng(11)
    p0, R0 = robot.tray_pose(ARC_SEED)
    for _ in range(20):
        target = p0 + rng.uniform(-0.15, 0.15, size=3)
        yaw = rng.uniform(-1.0, 1.0)
        q = robot.ik(target, yaw, ARC_SEED)
        p, R = robot.tray_pose(q)
        assert np.max(np.abs(p - target)) <= IK_TOL_M
        assert np.max(np.abs(R - rot_z(yaw))) <= IK_TOL_ROT
    # joints -> pose -> joints: IK from a perturbed seed recovers the same configuration
    q_true = robot.ik(p0 + np.array([0.05, 0.1, -0.05]), 0.3, ARC_SEED)
    p, _ = robot.tray_pose(q_true)
    q_back = robot.ik(p, 0.3, q_true + 0.02 * rng.normal(size=6))
    assert np.max(np.abs(q_back - q_true)) <= IK_TOL_Q_RAD


def test_ik_unreachable_raises(comau):
    with pytest.raises(UnreachableError):
        comau.ik([5.0, 0.0, 1.0], 0.0, ARC_SEED)


def test_load_errors(tmp_path):
    with pytest.raises(InputFileError, match="no such URDF"):
        load_robot(str(tmp_path / "missing.urdf"))
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot><link name='a'>")
    with pytest.raises(InputFileError, match="not valid XML"):
        load_robot(str(bad))
    branched = tmp_path / "branched.urdf"
    branched.write_text("""<robot name="b"><link name="base"/><link name="l1"/><link name="l2"/>
      <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><axis xyz="0 0 1"/>
        <limit lower="-1" upper="1" velocity="1" effort="0"/></joint>
      <joint name="j2" type="revolute"><parent link="base"/><child link="l2"/><axis xyz="0 0 1"/>
        <limit lower="-1" upper="1" velocity="1" effort="0"/></joint></robot>""")
    with pytest.raises(SceneError, match="robot.tip_frame: required.*candidates: l1, l2") as info:
        load_robot(str(branched))
    assert info.value.key == "robot.tip_frame"
    assert load_robot(str(branched), tip_frame="l2").joint_names == ("j2",)


def test_any_serial_urdf_by_path(tmp_path):
    path = tmp_path / "copy.urdf"
    path.write_text(urdf_from_dh(COMAU_SMARTSIX, "copy"))
    robot = load_robot(str(path))
    assert robot.name == "copy" and robot.n_joints == 6
    np.testing.assert_allclose(robot.flange_pose(ARC_SEED)[0], dh_fk(ARC_SEED)[:3, 3], atol=FK_TOL_M)


def test_joint_limit_overrides_and_velocity_scale():
    limits = {"joint_1": {"has_velocity_limits": True, "max_velocity": 1.0,
                          "has_acceleration_limits": True, "max_acceleration": 4.0},
              "joint_3": {"has_position_limits": True, "min_position": -2.5, "max_position": -0.1}}
    robot = load_robot("comau-smartsix", joint_limits=limits, velocity_scale=0.5)
    assert robot.qd_max_rad_s[0] == pytest.approx(0.5)
    assert robot.qd_max_rad_s[1] == pytest.approx(0.5 * np.radians(160))
    assert robot.qdd_max_rad_s2[0] == 4.0 and np.isinf(robot.qdd_max_rad_s2[1])
    assert (robot.q_min_rad[2], robot.q_max_rad[2]) == (-2.5, -0.1)
    with pytest.raises(SceneError) as info:
        load_robot("comau-smartsix", joint_limits={"joint_9": {"max_velocity": 1.0}})
    assert info.value.key == "robot.joint_limits.joint_9"


# ---------------------------------------------------------------------------------------------
# stages.joints.follow_path (the IK along a path)
# ---------------------------------------------------------------------------------------------

from sloshplan.stages.joints import follow_path  # noqa: E402
from sloshplan.stages.path import MotionSpec, build_path  # noqa: E402

ARC_CTRL = np.array([
    [0.150800, 0.309971, 0.455164, 0.570504, 0.644680, 0.670415, 0.645185, 0.571466, 0.456487, 0.311525, 0.150800],
    [-0.600000, -0.571156, -0.486296, -0.353739, -0.186487, -0.000943, 0.184692, 0.352213, 0.485188, 0.570576, 0.600000],
    [1.217600, 1.309497, 1.393324, 1.459916, 1.502742, 1.517600, 1.503033, 1.460471, 1.394088, 1.310395, 1.217600]]).T
PATH_TOL_M = 1e-9
DERIV_FD_RTOL = 1e-3


@pytest.fixture(scope="module")
def arc_robot():
    return load_robot("comau-smartsix", tool_xyz_m=(0.0, 0.0, 0.108))


@pytest.fixture(scope="module")
def arc_path():
    return build_path(MotionSpec("path", control_points_m=ARC_CTRL, theta_end_rad=np.pi))


def test_follow_path_tracks_the_path(arc_robot, arc_path):
    rp = follow_path(arc_path, arc_robot, q_seed_rad=ARC_SEED)
    assert rp.q_rad.shape == (201, 6) and rp.joint_names == arc_robot.joint_names
    for s, q in zip(rp.s[::10], rp.q_rad[::10]):
        p, R = arc_robot.tray_pose(q)
        assert np.max(np.abs(p - arc_path.position_m(s))) <= PATH_TOL_M
        assert np.max(np.abs(R - rot_z(float(arc_path.theta_rad(s))))) <= PATH_TOL_M
    assert np.all(rp.q_rad >= arc_robot.q_min_rad) and np.all(rp.q_rad <= arc_robot.q_max_rad)
    assert np.max(np.abs(np.diff(rp.q_rad, axis=0))) < 0.05  # no flips
    assert rp.sigma_min.min() > 0.1
    # the start is the IK solution next to the seed (the same branch)
    assert np.max(np.abs(rp.q_rad[0] - ARC_SEED)) < 0.02


def test_follow_path_derivatives_are_exact(arc_robot, arc_path):
    rp = follow_path(arc_path, arc_robot, q_seed_rad=ARC_SEED, n_samples=2001)
    h = rp.s[1] - rp.s[0]
    fd1 = (rp.q_rad[2:] - rp.q_rad[:-2]) / (2 * h)
    fd2 = (rp.dq_ds_rad[2:] - rp.dq_ds_rad[:-2]) / (2 * h)
    assert np.max(np.abs(fd1 - rp.dq_ds_rad[1:-1])) <= DERIV_FD_RTOL * np.max(np.abs(rp.dq_ds_rad))
    assert np.max(np.abs(fd2 - rp.d2q_ds2_rad[1:-1])) <= DERIV_FD_RTOL * np.max(np.abs(rp.d2q_ds2_rad))
    # exact tangent: J q' = [r'; 0, 0, theta']
    J = arc_robot.tray_jacobian(rp.q_rad[700])
    twist = np.concatenate([arc_path.derivative(rp.s[700], 1), [0.0, 0.0, np.pi]])
    np.testing.assert_allclose(J @ rp.dq_ds_rad[700], twist, atol=1e-12)


def test_follow_path_default_seed(arc_robot, arc_path):
    rp = follow_path(arc_path, arc_robot)
    assert rp.diagnostics["seed"] == "middle of the joint ranges"
    np.testing.assert_allclose(arc_robot.tray_pose(rp.q_rad[-1])[0], ARC_CTRL[-1], atol=PATH_TOL_M)


def _line(a, b):
    return build_path(MotionSpec("path", control_points_m=np.array([a, b], dtype=float)))


def test_follow_path_errors(arc_robot):
    with pytest.raises(UnreachableError) as info:  # out of reach from the start
        follow_path(_line([3.0, 0.0, 1.2], [3.5, 0.0, 1.2]), arc_robot, q_seed_rad=ARC_SEED)
    assert info.value.s == 0.0
    with pytest.raises(UnreachableError) as info:  # stretches the arm: elbow singularity
        follow_path(_line([0.15, -0.6, 1.2176], [0.15, -2.0, 1.2176]), arc_robot, q_seed_rad=ARC_SEED)
    err = info.value
    assert 0.0 < err.s < 1.0 and err.sigma_min < 0.01 and "near-singular" in err.one_line()
    with pytest.raises(UnreachableError) as info:  # swings past the base: joint 1 range
        follow_path(_line([0.5, -0.6, 1.3], [-0.3, 0.3, 1.3]), arc_robot, q_seed_rad=ARC_SEED)
    err = info.value
    assert err.joint == "joint_1" and 0.0 < err.s < 1.0
    assert f"s = {err.s:.4f}" in err.one_line() and "sigma_min" in err.one_line()


def test_follow_path_takes_over_what_a_moved_goal_leaves_unchanged(arc_robot, arc_path):
    """Moving the last control point moves only the spline's last span: the samples before it are
    taken over from the previous joint path, and the result is the very path followed afresh."""
    previous = follow_path(arc_path, arc_robot, q_seed_rad=ARC_SEED)
    ctrl = ARC_CTRL.copy()
    ctrl[-1] += [0.02, -0.01, 0.03]
    moved = build_path(MotionSpec("path", control_points_m=ctrl, theta_end_rad=np.pi))
    fresh = follow_path(moved, arc_robot, q_seed_rad=ARC_SEED)
    again = follow_path(moved, arc_robot, q_seed_rad=ARC_SEED, previous=previous)
    last_span = arc_path.knots[arc_path.control_points_m.shape[0] - 1]  # where the last span starts
    assert fresh.diagnostics["reused_samples"] == 0
    assert 0 < again.diagnostics["reused_samples"] <= np.searchsorted(again.s, last_span, side="right")
    for name in ("q_rad", "dq_ds_rad", "d2q_ds2_rad", "sigma_min"):
        assert np.array_equal(getattr(again, name), getattr(fresh, name)), name
    assert {k: v for k, v in again.diagnostics.items() if k != "reused_samples"} == \
        {k: v for k, v in fresh.diagnostics.items() if k != "reused_samples"}
    same = follow_path(arc_path, arc_robot, q_seed_rad=ARC_SEED, previous=previous)
    assert same.diagnostics["reused_samples"] == previous.s.size and np.array_equal(same.q_rad, previous.q_rad)


def test_follow_path_does_not_take_over_another_robot_or_seed(arc_robot, arc_path):
    previous = follow_path(arc_path, arc_robot, q_seed_rad=ARC_SEED)
    longer_tool = load_robot("comau-smartsix", tool_xyz_m=(0.0, 0.0, 0.118))
    other = follow_path(arc_path, longer_tool, q_seed_rad=ARC_SEED, previous=previous)
    assert other.diagnostics["reused_samples"] == 0
    np.testing.assert_allclose(longer_tool.tray_pose(other.q_rad[100])[0], arc_path.position_m(other.s[100]),
                               atol=PATH_TOL_M)
    reseeded = follow_path(arc_path, arc_robot, q_seed_rad=ARC_SEED + 1e-3, previous=previous)
    assert reseeded.diagnostics["reused_samples"] == 0


def test_follow_path_seed_length_is_a_scene_error(arc_robot, arc_path):
    from sloshplan.errors import SceneError

    with pytest.raises(SceneError) as info:
        follow_path(arc_path, arc_robot, q_seed_rad=[0.0, 1.0])
    assert info.value.key == "robot.q_seed_rad"


def test_casadi_fk_matches_pinocchio():
    robot = load_robot("comau-smartsix", base_xyz_m=(0.1, 0.2, 0.0), tool_xyz_m=(0.01, 0.0, 0.108),
                       tool_rpy_rad=(0.0, 0.1, 0.2))
    fk = robot.casadi_tray_pose()
    rng = np.random.default_rng(21)
    for q in random_q(robot, rng, 10):
        p_ca, R_ca = fk(q)
        p, R = robot.tray_pose(q)
        assert np.max(np.abs(np.asarray(p_ca).ravel() - p)) <= FK_TOL_M
        assert np.max(np.abs(np.asarray(R_ca) - R)) <= FK_TOL_ROT
