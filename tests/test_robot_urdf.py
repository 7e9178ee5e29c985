"""Real URDFs as example-robot-data ships them (unmodified): chain extraction, FK cross-checks,
redundant-arm IK, and UR5 / Panda plans re-checked through pinocchio's FK of the full URDF."""

from __future__ import annotations

import math
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

import pinocchio as pin  # noqa: E402

from sloshplan.errors import SceneError  # noqa: E402
from sloshplan.robot import dh_fk, load_robot, rot_z  # noqa: E402
from sloshplan.robot.dh import DHChain, rpy_to_rotation  # noqa: E402
from sloshplan.robot.urdf import resolve_model_path  # noqa: E402

try:
    resolve_model_path("example-robot-data:ur5")
except SceneError:  # not installed: CI installs .[test], which has it
    pytest.skip("example-robot-data is not installed", allow_module_level=True)

HERE = Path(__file__).resolve().parent
SCENES = HERE.parent / "data" / "scenes"
FK_TOL = 1e-12  # the chain model and the full URDF use the same joint placements
DH_TOL = 1e-9  # the UR5's published DH parameters vs its URDF (URDF written to ~1e-11)
CASADI_TOL = 1e-12
DERIV_RTOL = 1e-6  # redundant-arm rates vs finite differences of the IK
UPRIGHT_TOL = 1e-9  # tray orientation vs Rz(theta) from the exported joints
POSITION_TOL_M = 1e-8  # tray position from the exported joints vs tray.csv (12 significant digits)
SPEED_SLACK = 1e-6  # relative, round-off in the 12-digit CSV

ROBOTS = {  # name -> (tip frame, chain joint count, full-model nq)
    "ur5": ("tool0", 6, 6), "ur10": ("tool0", 6, 6), "panda": ("panda_hand", 7, 9),
    "kinova": ("j2s6s200_end_effector", 6, 9),
}

# UR5 standard DH (Universal Robots' published parameters), base frame "base", flange "tool0".
UR5_DH = DHChain(a_m=(0.0, -0.425, -0.39225, 0.0, 0.0, 0.0), d_m=(0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823),
                 alpha_rad=(math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0), q0_rad=(0.0,) * 6,
                 sign=(1,) * 6, q_min_rad=(-2 * math.pi,) * 6, q_max_rad=(2 * math.pi,) * 6,
                 qd_max_rad_s=(3.15,) * 6, joint_names=tuple(f"j{i}" for i in range(6)))


def full_model(robot):
    model = pin.buildModelFromUrdf(robot.urdf_path)
    return model, model.createData()


def full_q(model, names, q):
    """Full-model configuration: chain joints from q (continuous joints as cos, sin), others neutral."""
    qf = pin.neutral(model)
    for name, v in zip(names, q):
        jm = model.joints[model.getJointId(name)]
        if jm.nq == 2:
            qf[jm.idx_q:jm.idx_q + 2] = [math.cos(v), math.sin(v)]
        else:
            qf[jm.idx_q] = v
    return qf


def full_tray_pose(model, data, robot, q):
    """Tray pose from pinocchio's FK of the FULL URDF + the tool transform (world = base + offset)."""
    pin.framesForwardKinematics(model, data, full_q(model, robot.joint_names, q))
    M = data.oMf[model.getFrameId(robot.tip_frame, pin.FrameType.BODY)]
    R_tool = rpy_to_rotation(tuple(robot.tool_rpy_rad))
    return M.translation + M.rotation @ robot.tool_xyz_m + robot.base_xyz_m, M.rotation @ R_tool


def sample_q(robot, rng, n):
    lo = np.maximum(robot.q_min_rad, -4.0)
    hi = np.minimum(robot.q_max_rad, 4.0)  # beyond +-pi on the unbounded (continuous) joints
    return rng.uniform(lo, hi, size=(n, robot.n_joints))


# ---------------------------------------------------------------------------------------------
# Loading and kinematics
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(ROBOTS))
def test_chain_fk_equals_full_urdf(name):
    tip, n, nq_full = ROBOTS[name]
    robot = load_robot(f"example-robot-data:{name}", tip_frame=tip, tool_xyz_m=(0.01, -0.02, 0.07),
                       tool_rpy_rad=(0.3, -0.2, 0.1), base_xyz_m=(0.1, 0.2, -0.3))
    model, data = full_model(robot)
    assert robot.n_joints == n and model.nq == nq_full
    rng = np.random.default_rng(7)
    fk = robot.casadi_tray_pose()
    for q in sample_q(robot, rng, 25):
        p, R = robot.tray_pose(q)
        pf, Rf = full_tray_pose(model, data, robot, q)
        assert np.max(np.abs(p - pf)) <= FK_TOL and np.max(np.abs(R - Rf)) <= FK_TOL
        pc, Rc = fk(q)
        assert np.max(np.abs(np.asarray(pc).ravel() - p)) <= CASADI_TOL
        assert np.max(np.abs(np.asarray(Rc) - R)) <= CASADI_TOL


def test_a_joint_whose_lower_limit_is_above_its_upper_is_bad_input_unless_the_scene_sets_it(tmp_path):
    text = resolve_model_path("example-robot-data:ur5").read_text()
    bad = text.replace('lower="-6.28318530718" upper="6.28318530718"', 'lower="1" upper="-1"', 1)
    assert bad != text
    urdf = tmp_path / "swapped.urdf"
    urdf.write_text(bad)
    with pytest.raises(SceneError) as err:
        load_robot(str(urdf), tip_frame="tool0")
    assert err.value.exit_code == 2 and "shoulder_pan_joint" in str(err.value) and "swapped.urdf" in str(err.value)
    fixed = {"shoulder_pan_joint": {"has_position_limits": True, "min_position": -3.0, "max_position": 3.0}}
    robot = load_robot(str(urdf), tip_frame="tool0", joint_limits=fixed)
    assert (robot.q_min_rad[0], robot.q_max_rad[0]) == (-3.0, 3.0)


@pytest.mark.parametrize("old, new, words", [
    ('xyz="0.0 0.0 0.089159"', 'xyz="1e300 0.0 0.089159"', ["origin 1e+300 m", "beyond 100 m"]),  # was LinAlgError
    ('xyz="0.0 0.0 0.089159"', 'xyz="0.0 nan 0.089159"', ["<origin xyz=", "three finite numbers"]),
    ('xyz="0.0 0.0 0.089159"', 'xyz="0.0 0.089159"', ["<origin xyz=", "three finite numbers"]),
    ('rpy="0.0 0.0 0.0" xyz="0.0 0.0 0.089159"', 'rpy="0.0 1e20 0.0" xyz="0.0 0.0 0.089159"', ["rpy beyond 100 rad"]),
    ('<axis xyz="0 0 1"/>\n    <limit effort="150.0"', '<axis xyz="0 0 0"/>\n    <limit effort="150.0"',
     ["axis of length 0 is not a direction"]),  # pinocchio built a joint that scales instead of rotating
    ('<axis xyz="0 0 1"/>\n    <limit effort="150.0"', '<axis xyz="0 0 1e-300"/>\n    <limit effort="150.0"',
     ["axis of length 1e-300"]),
    ('<axis xyz="0 0 1"/>\n    <limit effort="150.0"', '<axis xyz="0 z 1"/>\n    <limit effort="150.0"',
     ["<axis xyz='0 z 1'>"]),
    ('upper="6.28318530718" velocity="3.15"', 'upper="inf" velocity="3.15"', ["<limit upper='inf'>"]),
    ('upper="6.28318530718" velocity="3.15"', 'upper="6.28318530718" velocity="nan"', ["<limit velocity='nan'>"]),
    ('upper="6.28318530718" velocity="3.15"', 'upper="6.28318530718" velocity="-3.15"', ["velocity='-3.15'> is negative"]),
])
def test_a_chain_joint_whose_origin_axis_or_limits_are_not_numbers_a_robot_can_mean_is_bad_input(tmp_path, old, new,
                                                                                              words):
    text = resolve_model_path("example-robot-data:ur5").read_text()
    i = text.index('name="shoulder_pan_joint"')
    head, tail = text[:i], text[i:]
    assert old in tail
    urdf = tmp_path / "edited.urdf"
    urdf.write_text(head + tail.replace(old, new, 1))
    with pytest.raises(SceneError) as err:
        load_robot(str(urdf), tip_frame="tool0")
    message = str(err.value)
    assert err.value.exit_code == 2 and "shoulder_pan_joint" in message and "edited.urdf" in message
    for w in words:
        assert w in message, message
    load_robot(str(resolve_model_path("example-robot-data:ur5")), tip_frame="tool0")  # the file as shipped loads


def test_kinova_continuous_joints_are_unbounded():
    robot = load_robot("example-robot-data:kinova", tip_frame="j2s6s200_end_effector")
    names = ("j2s6s200_joint_1", "j2s6s200_joint_4", "j2s6s200_joint_6")
    assert robot.chain.unbounded == names
    for j, jn in enumerate(robot.joint_names):
        assert np.isinf(robot.q_min_rad[j]) == (jn in names)
    assert robot.model.nq == 6  # one angle per joint, not (cos, sin)


def test_ur5_urdf_matches_published_dh():
    robot = load_robot("example-robot-data:ur5", tip_frame="tool0")
    model, data = full_model(robot)
    pin.framesForwardKinematics(model, data, pin.neutral(model))
    T_base = data.oMf[model.getFrameId("base", pin.FrameType.BODY)]
    rng = np.random.default_rng(1)
    for q in sample_q(robot, rng, 25):
        p, R = robot.flange_pose(q)
        T = dh_fk(q, UR5_DH)
        p_b = T_base.rotation.T @ (p - T_base.translation)
        assert np.max(np.abs(p_b - T[:3, 3])) <= DH_TOL
        assert np.max(np.abs(T_base.rotation.T @ R - T[:3, :3])) <= DH_TOL


def test_branches_dropped_and_locked_joints():
    panda = load_robot("example-robot-data:panda", tip_frame="panda_hand")
    assert set(panda.chain.dropped) >= {"panda_finger_joint1", "panda_finger_joint2"}
    locked = load_robot("example-robot-data:panda", tip_frame="panda_hand",
                        locked_joints_rad={"panda_joint7": 0.5})
    assert locked.n_joints == 6 and "panda_joint7" not in locked.joint_names
    q = np.array([0.1, -0.3, 0.2, -2.0, 0.1, 1.8, 0.5])
    p, R = panda.flange_pose(q)
    p6, R6 = locked.flange_pose(q[:6])
    assert np.max(np.abs(p - p6)) <= FK_TOL * 10 and np.max(np.abs(R - R6)) <= FK_TOL * 10
    # the finger on a mimic joint: refused, unless the mimic joint is locked
    with pytest.raises(SceneError, match="mimic") as info:
        load_robot("example-robot-data:panda", tip_frame="panda_rightfinger")
    assert info.value.key == "robot.locked_joints_rad"
    finger = load_robot("example-robot-data:panda", tip_frame="panda_rightfinger",
                        locked_joints_rad={"panda_finger_joint2": 0.02})
    assert finger.n_joints == 7


def test_base_frame_moves_the_world():
    ur5 = load_robot("example-robot-data:ur5", tip_frame="tool0")
    from_base_link = load_robot("example-robot-data:ur5", tip_frame="tool0", base_frame="base_link")
    q = np.array([0.3, -1.2, 1.5, -0.4, 1.2, 0.2])
    # world_joint (world -> base_link) is the identity in this URDF: same pose either way
    np.testing.assert_allclose(ur5.flange_pose(q)[0], from_base_link.flange_pose(q)[0], atol=FK_TOL)
    with pytest.raises(SceneError, match=r"robot.base_frame: 'ee_link' is not above tip_frame 'tool0'.*valid: world"):
        load_robot("example-robot-data:ur5", tip_frame="tool0", base_frame="ee_link")


@pytest.mark.parametrize("kwargs, key, pattern", [
    ({}, "robot.tip_frame", r"3 leaf links.*candidates: ee_link, base, tool0"),
    ({"tip_frame": "tool9"}, "robot.tip_frame", r"'tool9' is not a link of ur5_robot.urdf \(valid: .*tool0"),
    ({"tip_frame": "tool0", "locked_joints_rad": {"wrist_9_joint": 0.0}}, "robot.locked_joints_rad.wrist_9_joint",
     r"valid: shoulder_pan_joint, .*wrist_3_joint"),
])
def test_load_errors_name_the_key_and_the_choices(kwargs, key, pattern):
    with pytest.raises(SceneError, match=pattern) as info:
        load_robot("example-robot-data:ur5", **kwargs)
    assert info.value.key == key


def test_unknown_example_robot():
    with pytest.raises(SceneError, match="valid: example-robot-data:ur3, .*panda"):
        load_robot("example-robot-data:ur7")


# ---------------------------------------------------------------------------------------------
# Redundant arm: the nearest posture
# ---------------------------------------------------------------------------------------------

PANDA_REST = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785])


@pytest.fixture(scope="module")
def panda():
    return load_robot("example-robot-data:panda", tip_frame="panda_hand", tool_xyz_m=(0.0, 0.0, 0.1),
                      tool_rpy_rad=(math.pi, 0.0, 0.0), q_rest_rad=PANDA_REST)


def test_panda_ik_is_the_nearest_posture(panda):
    p0, _ = panda.tray_pose(PANDA_REST)
    target, yaw = p0 + np.array([0.04, 0.06, -0.03]), 0.3
    q = panda.ik(target, yaw, PANDA_REST)
    p, R = panda.tray_pose(q)
    assert np.max(np.abs(p - target)) <= 1e-10 and np.max(np.abs(R - rot_z(yaw))) <= 1e-10
    # repeatable: another seed in the basin gives the same joints
    q2 = panda.ik(target, yaw, q + 0.05 * np.random.default_rng(2).normal(size=7))
    assert np.max(np.abs(q2 - q)) <= 1e-9
    # nearest: moving along the self-motion (null space of J) from q only increases the W-distance
    J = panda.tray_jacobian(q)
    z = np.linalg.svd(J)[2][-1]
    W = panda.rest.weights

    def dist(qq):
        return float(np.sum(W * (qq - PANDA_REST) ** 2))

    for h in (0.02, -0.02):
        qq = panda.ik_solve(target, yaw, q + h * z, max_iter=50)
        moved = qq.q_rad  # IK from a null-space-displaced seed converges back (the minimum is isolated)
        assert np.max(np.abs(moved - q)) <= 1e-9
        # a pose-preserving neighbour (Gauss-Newton back onto the pose, without the posture term)
        nb = q + h * z
        for _ in range(20):
            nb = nb + np.linalg.pinv(panda.tray_jacobian(nb)) @ panda.pose_error(nb, target, rot_z(yaw))
        assert np.linalg.norm(panda.pose_error(nb, target, rot_z(yaw))) <= 1e-12
        assert dist(nb) > dist(q)


def test_panda_rates_are_the_derivatives_of_the_ik(panda):
    q = panda.ik(panda.tray_pose(PANDA_REST)[0] + [0.03, 0.0, 0.02], 0.1, PANDA_REST)
    p, _ = panda.tray_pose(q)
    twist = np.array([0.1, -0.2, 0.05, 0.0, 0.0, 0.3])
    accel = np.array([0.3, 0.1, -0.2, 0.0, 0.0, 0.5])

    def q_at(t):
        return panda.ik(p + twist[:3] * t + accel[:3] * t**2 / 2, 0.1 + twist[5] * t + accel[5] * t**2 / 2, q)

    h = 1e-4
    qd_fd = (q_at(h) - q_at(-h)) / (2 * h)
    qdd_fd = (q_at(h) - 2 * q + q_at(-h)) / h**2
    qd = panda.joint_velocity(q, twist)
    qdd = panda.joint_acceleration(q, qd, accel)
    np.testing.assert_allclose(qd, qd_fd, rtol=DERIV_RTOL, atol=DERIV_RTOL * np.max(np.abs(qd)))
    np.testing.assert_allclose(qdd, qdd_fd, rtol=1e-4, atol=1e-4 * np.max(np.abs(qdd)))


# ---------------------------------------------------------------------------------------------
# Must show: UR5 and Panda plan a tray through waypoints; the exported joints, through the FULL
# URDF's FK, give an upright tray whose containers pass the NL check; speeds within the URDF limits
# ---------------------------------------------------------------------------------------------


def urdf_velocity_limits(path: str) -> dict[str, float]:
    """Velocity limits read straight from the URDF file (independent of the loader)."""
    root = ET.parse(path).getroot()
    return {j.get("name"): float(j.find("limit").get("velocity")) for j in root.findall("joint")
            if j.find("limit") is not None}


@pytest.fixture(scope="module", params=["ur5_waypoints", "panda_waypoints"])
def planned(request, tmp_path_factory):
    from sloshplan.pipeline.run import plan_and_export

    out = tmp_path_factory.mktemp(request.param) / "out"
    result = plan_and_export(SCENES / f"{request.param}.yaml", out)
    assert result.ok, result.error and result.error.one_line()
    return result, out


def test_plan_exports_every_chain_joint_named_as_in_the_urdf(planned):
    result, out = planned
    header = (out / "joints.csv").read_text().splitlines()[0].split(",")
    assert header == ["t_s", *result.robot.joint_names]
    assert len(header) - 1 == (7 if "panda" in result.scene.name else 6)
    rows = np.loadtxt(out / "controller" / f"{result.scene.name}_joints.txt", delimiter=";")
    assert rows.shape[1] == len(header) - 1
    assert (out / "controller" / "joint_trajectory.yaml").is_file()
    motion = dict(result.record("joints").diagnostics["motion"])
    assert 0 < motion["qd_ratio_max"] <= 1 and motion["sigma_min_min"] > 0.01
    assert 0 <= motion["sigma_min_t_s"] <= result.law.t_end_s


def fk_of_exported_joints(robot, out: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t, p, theta) of the tray from joints.csv through the full URDF's FK, checked against
    tray.csv (upright at every 500 Hz sample) and the URDF's velocity limits."""
    data = np.loadtxt(out / "joints.csv", delimiter=",", skiprows=1)
    tray = np.loadtxt(out / "tray.csv", delimiter=",", skiprows=1)
    t, q = data[:, 0], data[:, 1:]
    assert np.all(np.diff(t) <= 1 / 500 + 1e-12)
    model, pdata = full_model(robot)
    poses = [full_tray_pose(model, pdata, robot, qk) for qk in q]
    p = np.array([pp for pp, _ in poses])
    theta = np.unwrap([math.atan2(R[1, 0], R[0, 0]) for _, R in poses])
    tilt = max(np.max(np.abs(R - rot_z(th))) for (_, R), th in zip(poses, theta))
    assert tilt <= UPRIGHT_TOL  # upright: R = Rz(theta)
    assert np.max(np.abs(p - tray[:, 1:4])) <= POSITION_TOL_M
    assert np.max(np.abs(theta - tray[:, 4])) <= POSITION_TOL_M
    # joint speeds (finite differences of the exported positions) within the URDF's limits
    vlim = urdf_velocity_limits(robot.urdf_path)
    speed = np.max(np.abs(np.diff(q, axis=0)) / np.diff(t)[:, None], axis=0)
    for j, name in enumerate(robot.joint_names):
        assert speed[j] <= vlim[name] * (1 + SPEED_SLACK), name
    return t, p, theta


def test_exported_joints_through_the_full_urdf(planned, tmp_path):
    from sloshplan.pipeline.simulate import simulate_file

    result, out = planned
    robot, scene = result.robot, result.scene
    t, p, theta = fk_of_exported_joints(robot, out)
    # the containers on this FK motion pass the NL check (during the motion and after the stop)
    motion = tmp_path / "fk_motion.csv"
    np.savetxt(motion, np.column_stack([t, p, theta]), delimiter=",", header="t_s,x_m,y_m,z_m,theta_rad",
               comments="", fmt="%.17g")
    offsets = scene.tray_layout().offsets_m
    eta_csv = simulate_file(motion, radius_m=scene.container.radius_m, fill_height_m=scene.container.fill_height_m,
                            offsets_m=[tuple(o) for o in offsets], model="NL", out_csv=tmp_path / "eta.csv")
    eta = np.loadtxt(eta_csv, delimiter=",", skiprows=1)
    moving = eta[:, 0] <= t[-1]
    limit = scene.slosh.eta_limit_m
    assert np.max(eta[moving, 1:]) <= limit
    assert np.max(eta[~moving, 1:]) <= scene.slosh.residual_ratio * limit


# ---------------------------------------------------------------------------------------------
# The command line: exit 2, one line naming the key and the valid choices, nothing written
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("edit, words", [
    ({"tip_frame": None}, ["robot.tip_frame", "ee_link, base, tool0"]),
    ({"tip_frame": "tool9"}, ["robot.tip_frame", "'tool9'", "valid:", "tool0"]),
    ({"locked_joints_rad": {"wrist_9_joint": 0.0}}, ["robot.locked_joints_rad.wrist_9_joint", "valid:",
                                                     "wrist_3_joint"]),
])
def test_cli_robot_errors_exit_2(tmp_path, edit, words):
    import yaml

    raw = yaml.safe_load((SCENES / "ur5_waypoints.yaml").read_text())
    for k, v in edit.items():
        if v is None:
            raw["robot"].pop(k)
        else:
            raw["robot"][k] = v
    scene = tmp_path / "scene.yaml"
    scene.write_text(yaml.safe_dump(raw))
    out = tmp_path / "out"
    for args in (["run", str(scene), "-o", str(out)], ["check", str(scene)]):
        proc = subprocess.run([sys.executable, "-m", "sloshplan.pipeline.cli", *args],
                              cwd=tmp_path, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 2, proc.stderr
        assert "Traceback" not in proc.stderr
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1, proc.stderr
        for w in words:
            assert w in lines[0], lines[0]
        assert not out.exists()


def test_cli_check_names_the_chain(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "sloshplan.pipeline.cli", "check", str(SCENES / "panda_waypoints.yaml")],
                          cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "example-robot-data:panda (7 joints to panda_hand)" in proc.stdout


# ---------------------------------------------------------------------------------------------
# The per-run joint summary (report.json stages.joints.diagnostics.motion), closed form
# ---------------------------------------------------------------------------------------------


def test_motion_summary_closed_form():
    from sloshplan.stages.artifacts import RobotPath, TimeLaw
    from sloshplan.stages.joints import motion_summary

    T = 2.0  # s(t) = 3 (t/T)^2 - 2 (t/T)^3: peak sd = 1.5 / T at t = T / 2, s = 0.5
    law = TimeLaw(breaks_s=np.array([0.0, T]), coeffs=np.array([[-2 / T**3], [3 / T**2], [0.0], [0.0]]),
                  source="test")
    s = np.linspace(0.0, 1.0, 101)
    a = np.array([1.0, 2.0])  # q_j(s) = a_j s
    sigma = 1.0 + (s - 0.25) ** 2
    rp = RobotPath(s=s, q_rad=np.outer(s, a), dq_ds_rad=np.tile(a, (s.size, 1)), d2q_ds2_rad=np.zeros((s.size, 2)),
                   joint_names=("a", "b"), q_min_rad=np.array([-1.0, -5.0]), q_max_rad=np.array([1.0, 5.0]),
                   qd_max_rad_s=np.array([1.5 / T / 0.99, 2 * 1.5 / T / 0.5]), sigma_min=sigma)
    out = motion_summary(rp, law)
    assert out["qd_ratio_max"] == pytest.approx(0.99, rel=1e-6) and out["qd_ratio_max_joint"] == "a"
    assert out["qd_ratio_max_t_s"] == pytest.approx(T / 2, abs=2e-3)
    assert out["qd_ratio_max_per_joint"]["b"] == pytest.approx(0.5, rel=1e-6)
    assert out["sigma_min_s"] == pytest.approx(0.25) and out["sigma_min_min"] == pytest.approx(1.0)
    t_star = out["sigma_min_t_s"]  # s(t*) = 0.25
    assert 3 * (t_star / T) ** 2 - 2 * (t_star / T) ** 3 == pytest.approx(0.25, abs=1e-4)
    assert out["binding_limits"] == ["a: velocity", "a: upper position"]


def test_panda_follow_path_is_smooth_and_exact(panda):
    from sloshplan.stages.joints import follow_path
    from sloshplan.stages.path import MotionSpec, build_path

    p0, _ = panda.tray_pose(PANDA_REST)
    pts = p0 + np.array([[0.0, 0.0, 0.0], [-0.01, 0.15, 0.05], [-0.11, 0.3, 0.01]])
    path = build_path(MotionSpec("waypoints", points_m=pts, theta_end_rad=0.5))
    rp = follow_path(path, panda, q_seed_rad=PANDA_REST, n_samples=201)
    ds = rp.s[1] - rp.s[0]
    fd1 = (rp.q_rad[2:] - rp.q_rad[:-2]) / (2 * ds)
    fd2 = (rp.q_rad[2:] - 2 * rp.q_rad[1:-1] + rp.q_rad[:-2]) / ds**2
    scale1, scale2 = np.max(np.abs(rp.dq_ds_rad)), np.max(np.abs(rp.d2q_ds2_rad))
    assert np.max(np.abs(fd1 - rp.dq_ds_rad[1:-1])) <= 1e-3 * scale1
    assert np.max(np.abs(fd2 - rp.d2q_ds2_rad[1:-1])) <= 1e-2 * scale2
    assert rp.diagnostics["null_curvature_min"] > 0.01 and rp.diagnostics["halvings"] == 0
    for k in (0, 100, 200):  # every sample is the nearest posture to the rest posture
        r, th = path.position_m(rp.s[k]), float(path.theta_rad(rp.s[k]))
        np.testing.assert_allclose(rp.q_rad[k], panda.ik(r, th, rp.q_rad[k] + 0.03), atol=1e-9)


def test_urdf_rpy_round_trip_including_gimbal_lock():
    from sloshplan.robot.urdf import urdf_rpy

    rng = np.random.default_rng(4)
    cases = [tuple(rng.uniform(-3, 3, 3)) for _ in range(50)]
    cases += [(0.7, math.pi / 2, -0.4), (-1.1, -math.pi / 2, 2.0), (0.0, math.pi / 2, 0.0)]
    for rpy in cases:
        R = rpy_to_rotation(rpy)
        np.testing.assert_allclose(rpy_to_rotation(urdf_rpy(R)), R, atol=1e-12)


def test_a_joint_velocity_bound_plan_names_the_binding_limit():
    """UR5 at 10 % of its joint speeds: the shoulder's velocity limit sets the pace, and the report says so."""
    from sloshplan.pipeline.run import run
    from sloshplan.pipeline.scene import load_scene

    scene = load_scene(SCENES / "ur5_waypoints.yaml")
    scene = scene.model_copy(update={"robot": scene.robot.model_copy(update={"velocity_scale": 0.1})})
    res = run(scene, until="refine")
    assert res.ok, res.error and res.error.one_line()
    motion = res.record("joints").diagnostics["motion"]
    assert "shoulder_pan_joint: velocity" in motion["binding_limits"]
    assert 0.98 <= motion["qd_ratio_max"] <= 1.0 + 1e-3 and motion["qd_ratio_max_joint"] == "shoulder_pan_joint"


def test_make_run_plans_a_robot_scene():
    makefile = (HERE.parent / "Makefile").read_text()
    line = next(ln for ln in makefile.splitlines() if ln.startswith("SCENE ?="))
    from sloshplan.pipeline.scene import load_scene

    scene = load_scene(HERE.parent / line.split("=", 1)[1].strip())
    assert scene.robot is not None and scene.robot.model == "comau-smartsix"


def test_example_robot_data_missing_is_a_scene_error(monkeypatch):
    import importlib.metadata as md

    def missing(name):
        raise md.PackageNotFoundError(name)

    monkeypatch.setattr(md, "distribution", missing)
    with pytest.raises(SceneError, match="robot.model: example-robot-data:ur5 needs the example-robot-data package") \
            as info:
        load_robot("example-robot-data:ur5", tip_frame="tool0")
    assert info.value.key == "robot.model"


SHORT_MOVES = {  # robot -> (tip frame, tool_rpy_rad, IK seed, waypoint offsets from the start (m))
    "ur10": ("tool0", (0.0, 0.0, 0.0), [0.0, -1.3294013, 1.9084008, -2.1497958, 1.5707963, -1.5707993],
             [(-0.05, 0.1, 0.03), (-0.1, 0.2, 0.0)]),
    "kinova": ("j2s6s200_end_effector", (math.pi, 0.0, 0.0),
               [-0.6082729, 2.4592799, 5.0836657, -3.1237204, 5.2295272, 0.0088366], [(-0.05, 0.05, 0.03), (-0.1, 0.1, 0.0)]),
}


@pytest.mark.parametrize("name", sorted(SHORT_MOVES))
def test_short_move_ur10_and_kinova(tmp_path, name):
    """A short waypoint move planned and exported; the joints re-checked through the full URDF's FK
    (the Kinova's continuous joints as cos/sin there, as one angle in joints.csv)."""
    import yaml

    from sloshplan.pipeline.run import plan_and_export

    tip, rpy, seed, offsets = SHORT_MOVES[name]
    robot = load_robot(f"example-robot-data:{name}", tip_frame=tip, tool_xyz_m=(0.0, 0.0, 0.05), tool_rpy_rad=rpy)
    p0, R0 = robot.tray_pose(np.array(seed))
    yaw = math.atan2(R0[1, 0], R0[0, 0])
    raw = {"name": f"{name}-short", "robot": {"model": f"example-robot-data:{name}", "tip_frame": tip,
                                               "tool_xyz_m": [0.0, 0.0, 0.05], "tool_rpy_rad": list(rpy),
                                               "q_seed_rad": seed},
           "tray": {"row": {"count": 2, "pitch_m": 0.09}}, "container": {"radius_m": 0.035, "fill_height_m": 0.04},
           "motion": {"kind": "waypoints", "points_m": [p0.tolist(), *[(p0 + o).tolist() for o in offsets]],
                      "theta_rad": [yaw, yaw + 0.3]},
           "slosh": {"eta_limit_m": 0.015}, "optimizer": {"model": "Lp", "n_intervals": 60},
           "export": {"plots": False, "mcap": False}}
    scene = tmp_path / "scene.yaml"
    scene.write_text(yaml.safe_dump(raw))
    result = plan_and_export(scene, tmp_path / "out")
    assert result.ok, result.error and result.error.one_line()
    assert result.verification.passed
    fk_of_exported_joints(result.robot, tmp_path / "out")


def test_posture_uniqueness_check_stops_the_joints_stage(panda, monkeypatch):
    """The self-motion curvature check is wired: with a threshold above any curvature it fires at s = 0."""
    from sloshplan.errors import UnreachableError
    from sloshplan.stages import joints
    from sloshplan.stages.path import MotionSpec, build_path

    p0, _ = panda.tray_pose(PANDA_REST)
    path = build_path(MotionSpec("waypoints", points_m=p0 + np.array([[0, 0, 0], [0.0, 0.1, 0.0]]), theta_end_rad=0.2))
    assert joints.follow_path(path, panda, q_seed_rad=PANDA_REST, n_samples=21).diagnostics["null_curvature_min"] < 10
    monkeypatch.setattr(joints, "NULL_CURVATURE_LIMIT", 10.0)
    with pytest.raises(UnreachableError, match="stops being unique") as info:
        joints.follow_path(path, panda, q_seed_rad=PANDA_REST, n_samples=21)
    assert info.value.s == 0.0
