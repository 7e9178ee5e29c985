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
    with pytest.raises(InputFileError, match="not a serial chain"):
        load_robot(str(branched))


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
