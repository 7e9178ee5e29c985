"""robot.joint_rows: the point-to-point OCP's joint rows (position, velocity, acceleration) of the
Comau, checked against the export's IK-based joint samples (stages.export.motion_joint_samples)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import pytest

from sloshplan.errors import UnreachableError
from sloshplan.robot import load_robot
from sloshplan.robot.joint_rows import ACCEL_COLS, POSE_COLS, RATE_COLS, JointRows, time_grid
from sloshplan.stages.artifacts import RobotPath, TrayState
from sloshplan.stages.export import check_joint_limits, motion_joint_samples
from sloshplan.stages.export import time_grid as export_time_grid

SEED = np.array([1.319143, -0.329823, -2.086285, 0.0, -1.756462, 1.822449])  # the scenes' q_seed_rad
NAMES = tuple(f"joint_{i}" for i in range(1, 7))
QDD_MAX = {n: {"has_acceleration_limits": True, "max_acceleration": 10.0} for n in NAMES}  # rad/s^2
ROWS_AT_REF_TOL = 1e-9  # rows at the reference nodes vs the exact normalized q, qd, qdd
ORDER_RATIO = (3.4, 4.6)  # first order: the error shrinks ~4x when the perturbation halves
FIRST_ORDER_RATIO = (1.6, 2.4)  # frozen Jacobian: ~2x (an O(delta) error term)
CHECK_TOL = 1e-12  # check() vs the export's re-check on the same grid (same arithmetic)
FACTOR_TOL = 1e-12
# One perturbation direction's scale per node-state column: r, rd, rdd, theta, thd, thdd.
PERTURBATION = np.array([0.01] * 3 + [0.05] * 3 + [0.3] * 3 + [0.03, 0.05, 0.3])


@dataclass(frozen=True)
class QuinticMove:
    """Rest-to-rest tray move, r and theta along a quintic s(t) (a cheap smooth TrayMotion)."""

    r0_m: np.ndarray
    dr_m: np.ndarray
    theta0_rad: float
    dtheta_rad: float
    t_end_s: float

    def state(self, t_s: np.ndarray) -> TrayState:
        t = np.asarray(t_s, dtype=float)
        x = np.clip(t / self.t_end_s, 0.0, 1.0)
        s = 10 * x**3 - 15 * x**4 + 6 * x**5
        sd = (30 * x**2 - 60 * x**3 + 30 * x**4) / self.t_end_s
        sdd = (60 * x - 180 * x**2 + 120 * x**3) / self.t_end_s**2
        return TrayState(t_s=t, r_m=self.r0_m + s[:, None] * self.dr_m, rd_m_s=sd[:, None] * self.dr_m,
                         rdd_m_s2=sdd[:, None] * self.dr_m, theta_rad=self.theta0_rad + s * self.dtheta_rad,
                         thd_rad_s=sd * self.dtheta_rad, thdd_rad_s2=sdd * self.dtheta_rad)


@dataclass(frozen=True)
class NodeStates:
    """Given node states kin (K, 12) at given times (state() answers at those times only)."""

    t_nodes_s: np.ndarray
    kin: np.ndarray

    @property
    def t_end_s(self) -> float:
        return float(self.t_nodes_s[-1])

    def state(self, t_s: np.ndarray) -> TrayState:
        assert np.array_equal(np.asarray(t_s), self.t_nodes_s)
        z = self.kin
        return TrayState(t_s=self.t_nodes_s, r_m=z[:, 0:3], rd_m_s=z[:, 3:6], rdd_m_s2=z[:, 6:9],
                         theta_rad=z[:, 9], thd_rad_s=z[:, 10], thdd_rad_s2=z[:, 11])


def kin_of(motion, t: np.ndarray) -> np.ndarray:
    st = motion.state(t)
    return np.column_stack([st.r_m, st.rd_m_s, st.rdd_m_s2, st.theta_rad, st.thd_rad_s, st.thdd_rad_s2])


def evaluate(A: np.ndarray, b: np.ndarray, kin: np.ndarray) -> np.ndarray:
    return np.einsum("kmc,kc->km", A, kin) + b


@pytest.fixture(scope="module")
def comau():
    return load_robot("comau-smartsix", tool_xyz_m=(0.0, 0.0, 0.108), joint_limits=QDD_MAX)


@pytest.fixture(scope="module")
def move(comau):
    p0, R0 = comau.tray_pose(SEED)
    return QuinticMove(p0, np.array([0.3, 0.4, 0.1]), float(np.arctan2(R0[1, 0], R0[0, 0])), 0.6, 2.0)


@pytest.fixture(scope="module")
def model(comau):
    return JointRows(comau, SEED)


def exact_rows(model: JointRows, robot, motion, t: np.ndarray, factor: float = 1.0) -> np.ndarray:
    """The normalized q, qd, qdd of the export's IK along `motion` at `t`."""
    js = motion_joint_samples(robot, motion, t, SEED)
    return model.normalized(js.q_rad, js.qd_rad_s, js.qdd_rad_s2, factor)


def test_rows_at_the_reference_are_the_exact_normalized_joints(comau, move, model):
    t = np.linspace(0.0, move.t_end_s, 21)
    for factor in (1.0, 0.8):
        A, b = model.rows(move, t, factor)
        assert A.shape == (21, model.n_rows, 12) and b.shape == (21, model.n_rows) and model.n_rows == 18
        assert np.max(np.abs(evaluate(A, b, kin_of(move, t)) - exact_rows(model, comau, move, t, factor))) \
            <= ROWS_AT_REF_TOL


def test_row_structure(comau, move, model):
    """[position; velocity; acceleration]: position rows see the pose only, velocity rows no
    accelerations; the rate columns of the velocity rows and the acceleration columns of the
    acceleration rows are the same map J^-1[:, (vx, vy, vz, wz)] over the limits."""
    A, _ = model.rows(move, np.linspace(0.0, move.t_end_s, 5), 1.0)
    other = [c for c in range(12) if c not in POSE_COLS]
    assert np.all(A[:, :6][:, :, other] == 0.0)
    assert np.all(A[:, 6:12][:, :, list(ACCEL_COLS)] == 0.0)
    q = model.joint_states(move, np.linspace(0.0, move.t_end_s, 5))[0]
    jinv = np.stack([np.linalg.inv(comau.tray_jacobian(qk))[:, [0, 1, 2, 5]] for qk in q])
    np.testing.assert_allclose(A[:, 6:12][:, :, list(RATE_COLS)], jinv / np.asarray(comau.qd_max_rad_s)[:, None],
                               rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(A[:, 12:][:, :, list(ACCEL_COLS)], jinv / 10.0, rtol=1e-12, atol=1e-12)


def _errors(model, robot, A, b, kin, t, direction, deltas):
    """Largest row error per kind (position, velocity, acceleration) at kin + delta * direction."""
    out = []
    for d in deltas:
        kp = kin + d * direction
        err = np.abs(evaluate(A, b, kp) - exact_rows(model, robot, NodeStates(t, kp), t))
        out.append(err.reshape(t.size, 3, -1).max(axis=(0, 2)))
    return np.array(out)


def test_rows_are_first_order_accurate(comau, move, model):
    """Off the reference by delta (pose, rates and accelerations together), the rows miss the exact
    normalized joints by O(delta^2): the error falls ~4x each time delta halves."""
    t = np.linspace(0.2, 1.8, 9)
    A, b = model.rows(move, t, 1.0)
    direction = np.random.default_rng(0).normal(size=(t.size, 12)) * PERTURBATION
    err = _errors(model, comau, A, b, kin_of(move, t), t, direction, (1.0, 0.5, 0.25))
    ratios = err[:-1] / err[1:]
    assert np.all((ratios > ORDER_RATIO[0]) & (ratios < ORDER_RATIO[1])), ratios


def test_frozen_jacobian_rows_are_only_exact_at_the_reference(comau, move):
    """taylor=False (J and the bias frozen at the reference): exact there, O(delta) off it."""
    frozen_model = JointRows(comau, SEED, taylor=False)
    t = np.linspace(0.2, 1.8, 9)
    A, b = frozen_model.rows(move, t, 1.0)
    kin = kin_of(move, t)
    assert np.max(np.abs(evaluate(A, b, kin) - exact_rows(frozen_model, comau, move, t))) <= ROWS_AT_REF_TOL
    direction = np.zeros((t.size, 12))
    direction[:, list(POSE_COLS)] = np.random.default_rng(1).normal(size=(t.size, 4)) * PERTURBATION[list(POSE_COLS)]
    err = _errors(frozen_model, comau, A, b, kin, t, direction, (0.5, 0.25))
    ratio = err[0, 1:] / err[1, 1:]  # velocity and acceleration rows
    assert np.all((ratio > FIRST_ORDER_RATIO[0]) & (ratio < FIRST_ORDER_RATIO[1])), ratio


def test_infinite_limits_give_zero_rows(move):
    limits = {"joint_6": {"has_position_limits": False}, "joint_4": {"has_velocity_limits": False}}
    robot = load_robot("comau-smartsix", tool_xyz_m=(0.0, 0.0, 0.108), joint_limits=limits)
    assert robot.qdd_max_rad_s2 is None
    model = JointRows(robot, SEED)
    A, b = model.rows(move, np.linspace(0.0, move.t_end_s, 7), 1.0)
    zero = [5, 6 + 3] + list(range(12, 18))  # joint_6 position, joint_4 velocity, every acceleration
    assert np.all(A[:, zero] == 0.0) and np.all(b[:, zero] == 0.0)
    live = [j for j in range(12) if j not in zero]
    assert np.all(np.any(A[:, live] != 0.0, axis=2))


def test_factor_scales_the_rows_as_one_over_factor(move, model):
    t = np.linspace(0.0, move.t_end_s, 7)
    A1, b1 = model.rows(move, t, 1.0)
    A2, b2 = model.rows(move, t, 0.5)
    np.testing.assert_allclose(A2, 2.0 * A1, rtol=FACTOR_TOL, atol=0.0)
    np.testing.assert_allclose(b2, 2.0 * b1, rtol=FACTOR_TOL, atol=FACTOR_TOL)
    A3, b3 = model.rows(move, t, (1.0, 0.5, 0.25))  # one factor per kind
    np.testing.assert_allclose(A3, A1 * np.repeat([1.0, 2.0, 4.0], 6)[None, :, None], rtol=FACTOR_TOL, atol=0.0)
    np.testing.assert_allclose(b3, b1 * np.repeat([1.0, 2.0, 4.0], 6)[None, :], rtol=FACTOR_TOL, atol=FACTOR_TOL)
    for bad in (0.0, -1.0, float("nan"), (1.0, 0.0, 1.0)):
        with pytest.raises(ValueError):
            model.rows(move, t, bad)


def test_check_agrees_with_the_export_recheck(comau, move, model):
    rate = model.check_rate_hz
    t = export_time_grid(move.t_end_s, rate)
    np.testing.assert_array_equal(time_grid(move.t_end_s, rate), t)
    js = motion_joint_samples(comau, move, t, SEED)
    rp = RobotPath(s=js.s, q_rad=js.q_rad, dq_ds_rad=np.zeros_like(js.q_rad), d2q_ds2_rad=np.zeros_like(js.q_rad),
                   joint_names=comau.joint_names, q_min_rad=comau.q_min_rad, q_max_rad=comau.q_max_rad,
                   qd_max_rad_s=comau.qd_max_rad_s, qdd_max_rad_s2=comau.qdd_max_rad_s2)
    peaks = check_joint_limits(js, rp, rate)
    got = model.peaks(move)
    np.testing.assert_allclose(got.qd_ratio, peaks["qd_ratio_max"], rtol=CHECK_TOL, atol=CHECK_TOL)
    np.testing.assert_allclose(got.qdd_ratio, peaks["qdd_ratio_max"], rtol=CHECK_TOL, atol=CHECK_TOL)
    mid, half = 0.5 * (comau.q_max_rad + comau.q_min_rad), 0.5 * (comau.q_max_rad - comau.q_min_rad)
    np.testing.assert_allclose(got.q_ratio, np.max(np.abs(js.q_rad - mid) / half, axis=0), rtol=CHECK_TOL,
                               atol=CHECK_TOL)
    sigma = np.array([comau.sigma_min(q) for q in js.q_rad])
    assert got.sigma_min == pytest.approx(sigma.min(), rel=1e-12)
    assert got.sigma_min_t_s == t[int(np.argmin(sigma))]
    assert model.check(move) == max(got.position, got.velocity, got.acceleration) == got.worst
    assert 0.0 < got.worst < 1.0


def test_ik_failure_is_unreachable(comau, move, model):
    far = QuinticMove(move.r0_m, np.array([3.0, 0.0, 0.0]), move.theta0_rad, 0.0, 2.0)
    with pytest.raises(UnreachableError):
        model.check(far)
    with pytest.raises(UnreachableError):
        model.rows(far, np.linspace(0.0, 2.0, 11), 1.0)


@runtime_checkable
class JointRowModel(Protocol):
    """The OCP side's protocol (stages.p2p), as the issue gives it."""

    n_rows: int

    def rows(self, motion, t_nodes_s: np.ndarray, factor: float) -> tuple[np.ndarray, np.ndarray]: ...

    def check(self, motion) -> float: ...


def test_pipeline_builds_the_model(comau):
    from sloshplan.pipeline.run import JOINT_CHECK_HZ, joint_row_model

    model = joint_row_model(comau, SEED)
    assert isinstance(model, JointRows) and model.check_rate_hz == JOINT_CHECK_HZ and model.taylor
    assert isinstance(model, JointRowModel)
    assert model.n_rows == 3 * comau.n_joints
    with pytest.raises(ValueError):  # frozen, read-only
        model.q0_rad[0] = 1.0


RATE_DERIV_RTOL = 1e-7  # analytic partials vs central differences (step 1e-6 rad)


def test_tray_rate_derivatives_match_finite_differences(comau):
    """Robot.tray_rate_derivatives: the partials of V = J qd and A = J qdd + dJ/dt qd (world axes)."""
    rng = np.random.default_rng(4)
    q, qd, qdd = SEED + 0.1 * rng.normal(size=6), rng.normal(size=6), rng.normal(size=6)

    def V(x):
        return comau.tray_jacobian(x) @ qd

    def A(x, v):
        return comau.tray_jacobian(x) @ qdd + comau.tray_bias_acceleration(x, v)

    J, V_dq, A_dq, A_dqd = comau.tray_rate_derivatives(q, qd, qdd)
    h, E = 1e-6, np.eye(6)
    fd = [np.column_stack([(f(q + h * E[j]) - f(q - h * E[j])) / (2 * h) for j in range(6)])
          for f in (V, lambda x: A(x, qd))]
    fd_v = np.column_stack([(A(q, qd + h * E[j]) - A(q, qd - h * E[j])) / (2 * h) for j in range(6)])
    np.testing.assert_allclose(J, comau.tray_jacobian(q), atol=1e-14)
    for got, want in ((V_dq, fd[0]), (A_dq, fd[1]), (A_dqd, fd_v)):
        np.testing.assert_allclose(got, want, rtol=0, atol=RATE_DERIV_RTOL * np.abs(want).max())


PANDA_REST = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785])  # as tests/test_robot_urdf.py


def panda_and_move():
    """The 7-joint Panda (nearest-posture resolution) and a tray move from its rest posture."""
    from sloshplan.errors import SceneError
    from sloshplan.robot.urdf import resolve_model_path

    try:
        resolve_model_path("example-robot-data:panda")
    except SceneError:
        pytest.skip("example-robot-data is not installed")
    limits = {f"panda_joint{i}": {"has_acceleration_limits": True, "max_acceleration": 10.0} for i in range(1, 8)}
    panda = load_robot("example-robot-data:panda", tip_frame="panda_hand", tool_xyz_m=(0.0, 0.0, 0.1),
                       tool_rpy_rad=(np.pi, 0.0, 0.0), q_rest_rad=PANDA_REST, joint_limits=limits)
    p0, R0 = panda.tray_pose(PANDA_REST)
    yaw0 = float(np.arctan2(R0[1, 0], R0[0, 0]))
    return panda, QuinticMove(p0, np.array([0.1, 0.15, -0.05]), yaw0, 0.3, 1.5)


def test_redundant_arm_rows_are_first_order_accurate():
    """A 7-joint arm (the nearest-posture resolution, derivatives by central differences): exact
    at the reference, O(delta^2) off it; the exact values are the robot's own IK and rates."""
    panda, move = panda_and_move()
    model = JointRows(panda, panda.ik(move.r0_m, move.theta0_rad, PANDA_REST))
    t = np.linspace(0.2, 1.3, 4)
    A, b = model.rows(move, t, 1.0)
    kin = kin_of(move, t)
    assert A.shape == (4, 21, 12)
    assert np.max(np.abs(evaluate(A, b, kin) - model.normalized(*model.joint_states(move, t)[:3]))) <= ROWS_AT_REF_TOL
    direction = np.random.default_rng(0).normal(size=kin.shape) * PERTURBATION
    err = []
    for d in (1.0, 0.5):
        kp = kin + d * direction
        exact = model.normalized(*model.joint_states(NodeStates(t, kp), t)[:3])
        err.append(np.abs(evaluate(A, b, kp) - exact).reshape(t.size, 3, -1).max(axis=(0, 2)))
    ratio = err[0] / err[1]
    assert np.all((ratio > ORDER_RATIO[0]) & (ratio < ORDER_RATIO[1])), ratio


EXPORT_RATE_FD_REL = 1e-5  # exported qd, qdd against central differences of the exported q, qd (1 ms grid)


def test_exported_joint_rates_of_a_redundant_arm_are_the_derivatives_of_its_positions():
    """Along any tray motion (the point-to-point export), a 7-joint arm's exported qd and qdd are
    the time derivatives of its exported q and qd (the nearest-posture IK's own rates), not the
    minimum-norm rates of the tray Jacobian, which differ from them by a self-motion."""
    panda, move = panda_and_move()
    t = np.arange(0.2, 1.3, 1e-3)
    js = motion_joint_samples(panda, move, t, PANDA_REST)
    for value, rate in ((js.q_rad, js.qd_rad_s), (js.qd_rad_s, js.qdd_rad_s2)):
        fd = (value[2:] - value[:-2]) / (t[2:] - t[:-2])[:, None]
        assert np.max(np.abs(rate[1:-1] - fd)) <= EXPORT_RATE_FD_REL * np.max(np.abs(rate))
    st = move.state(t)
    twist = np.concatenate([st.rd_m_s, np.zeros((t.size, 2)), st.thd_rad_s[:, None]], axis=1)
    minimum_norm = np.stack([np.linalg.pinv(panda.tray_jacobian(q)) @ w for q, w in zip(js.q_rad, twist)])
    assert np.max(np.abs(minimum_norm - js.qd_rad_s)) > 100 * EXPORT_RATE_FD_REL * np.max(np.abs(js.qd_rad_s))
