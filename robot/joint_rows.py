"""Joint limits of the point-to-point OCP as linear rows per node (thesis eq. 5.7j-k, and qdd).

The OCP's node state is kin = [r (3), rd (3), rdd (3), theta, thd, thdd] (12) of the upright
tray (m, m/s, m/s^2, rad, rad/s, rad/s^2). At each node k the robot limits enter as

    -1 <= A_k @ kin_k + b_k <= 1,    A_k (3 nj, 12), b_k (3 nj),

rows ordered [position (nj), velocity (nj), acceleration (nj)], each joint's physical quantity
divided by its limit times `factor`:

    position      (q_j - q_mid_j) / (factor * half_range_j)
    velocity      qd_j / (factor * qd_max_j)
    acceleration  qdd_j / (factor * qdd_max_j)

A joint whose limit is infinite (continuous joint, no qdd limit) gets a zero row (A = 0, b = 0).
`factor` may also be three numbers, one per kind (position, velocity, acceleration): a tightened
position range can exclude a start or goal pose near a range end, which a rate factor cannot.

The linearization (instead of symbolic forward kinematics in the OCP). With p = [r; theta],
v = [rd; thd], a = [rdd; thdd] and the upright tray's twist V = [rd; 0; 0; thd] and classical
acceleration A_tray = [rdd; 0; 0; thdd], the exact joint quantities are functions of the node
state alone:

    q = IK(p)
    qd = M(q) v,                        M = (J^-1)[:, (vx, vy, vz, wz)]   (6 joints)
    qdd = M(q) a - J(q)^-1 (dJ/dt qd)   (bias quadratic in qd)

Each row is the first-order Taylor expansion of that function at the reference node (IK on the
reference motion, warm-started node to node):

    q   ~ q_ref + M (p - p_ref)                                         (dq/dp = M exactly)
    qd  ~ M v + Dp_qd (p - p_ref)                                        (linear in v: exact in v)
    qdd ~ qdd_ref + M (a - a_ref) + Dv_qdd (v - v_ref) + Dp_qdd (p - p_ref)

so at the reference node the rows are the exact normalized q, qd, qdd, and a node state delta
away gives an error O(delta^2). Exact: the rows' value at the reference, the a-columns (qdd is
affine in a), the v-columns of the velocity rows (qd is linear in v). First order: the p-columns
(through q(p), J(q) and the bias) and the v-columns of the acceleration rows (the bias is
quadratic in v). 6 joints: the derivatives are analytic, from differentiating J(q) qd = V and
J qdd + dJ/dt qd = A_tray along q' = M (`Robot.tray_rate_derivatives`, pinocchio's kinematic
derivatives). With `taylor=False` the coupling terms Dp_qd, Dp_qdd, Dv_qdd are left out
(Jacobian frozen at the reference, the reference's bias -J^-1 dJ/dt qd in b): exact at the
reference too, but O(delta) off it wherever the tray moves.

Redundant arms (more than 6 joints) use the robot's nearest-posture resolution
(`Robot.joint_velocity` / `joint_acceleration`) in place of J^-1 and central differences for the
derivatives (along p in joint space, q +- POSE_STEP M[:, i]; along v with RATE_STEP): the same
expansion, some 25x slower per node.

The robot package does not import the stages: motions are duck-typed (`t_end_s`,
`state(t_s)` with the `stages.artifacts.TrayState` fields).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any, Protocol, Sequence

import numpy as np

from sloshplan.arrays import frozen
from sloshplan.errors import UnreachableError

logger = logging.getLogger(__name__)

N_KIN = 12
#: Columns of kin = [r, rd, rdd, theta, thd, thdd]: the pose p, the rates v, the accelerations a.
POSE_COLS = (0, 1, 2, 9)
RATE_COLS = (3, 4, 5, 10)
ACCEL_COLS = (6, 7, 8, 11)
#: Rows of a twist [v; omega] the upright tray moves along: vx, vy, vz, omega_z.
TWIST_ROWS = (0, 1, 2, 5)
#: Central-difference step along a pose direction of the node state (m or rad).
POSE_STEP = 1.0e-5
#: Central-difference step along a tray rate (m/s or rad/s); qdd is quadratic in the rates.
RATE_STEP = 1.0
#: Default rate of `check` (Hz; the export re-checks at its own rate).
CHECK_RATE_HZ = 100.0
#: IK may move a joint this far between consecutive samples beyond twice its top speed (rad):
#: more is a branch change (as `stages.export.IK_STEP_TOL_RAD`).
IK_STEP_TOL_RAD = 0.05
#: Two sample times closer than this are the same sample (s), as `stages.export.TIME_EPS_S`.
TIME_EPS_S = 1.0e-9


class _Motion(Protocol):
    """`stages.artifacts.TrayMotion`."""

    @property
    def t_end_s(self) -> float: ...

    def state(self, t_s: np.ndarray) -> Any: ...


def time_grid(t_end_s: float, rate_hz: float) -> np.ndarray:
    """t = k / rate while below t_end, then t_end exactly: the grid of `stages.export.time_grid`."""
    n_steps = int(math.ceil(t_end_s * rate_hz - TIME_EPS_S * rate_hz))
    t = np.arange(n_steps + 1, dtype=float) / rate_hz
    t[-1] = t_end_s
    return t


def _tray_vectors(st: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(p (K, 4), v (K, 4), a (K, 4), twist (K, 6), accel (K, 6)) of a TrayState."""
    p = np.column_stack([st.r_m, st.theta_rad])
    v = np.column_stack([st.rd_m_s, st.thd_rad_s])
    a = np.column_stack([st.rdd_m_s2, st.thdd_rad_s2])
    twist = np.zeros((p.shape[0], 6))
    accel = np.zeros((p.shape[0], 6))
    twist[:, TWIST_ROWS] = v
    accel[:, TWIST_ROWS] = a
    return p, v, a, twist, accel


@dataclass(frozen=True)
class JointPeaks:
    """The exact joint ratios along a motion (per joint, 0 for an infinite limit) and the
    smallest singular value of the tray Jacobian (mixed m / rad units) with its time."""

    q_ratio: np.ndarray  # (nj,) max |q - q_mid| / half-range
    qd_ratio: np.ndarray  # (nj,) max |qd| / qd_max
    qdd_ratio: np.ndarray  # (nj,) max |qdd| / qdd_max
    sigma_min: float
    sigma_min_t_s: float

    def __post_init__(self) -> None:
        for name in ("q_ratio", "qd_ratio", "qdd_ratio"):
            object.__setattr__(self, name, frozen(getattr(self, name), shape=(None,), name=name))

    @property
    def position(self) -> float:
        return float(np.max(self.q_ratio, initial=0.0))

    @property
    def velocity(self) -> float:
        return float(np.max(self.qd_ratio, initial=0.0))

    @property
    def acceleration(self) -> float:
        return float(np.max(self.qdd_ratio, initial=0.0))

    @property
    def worst(self) -> float:
        """The largest ratio of the three kinds (what `JointRows.check` returns)."""
        return max(self.position, self.velocity, self.acceleration)

    def as_dict(self) -> dict[str, Any]:
        return {"q_ratio_max": self.position, "qd_ratio_max": self.velocity, "qdd_ratio_max": self.acceleration,
                "sigma_min": self.sigma_min, "sigma_min_t_s": self.sigma_min_t_s}


def _limit_scales(robot: Any) -> tuple[np.ndarray, np.ndarray]:
    """(offset (3 nj,), limit (3 nj,)) of the rows [q; qd; qdd]: q_mid / half-range, 0 / qd_max,
    0 / qdd_max; limit inf where the joint has none."""
    nj = int(robot.n_joints)
    lo, hi = np.asarray(robot.q_min_rad, float), np.asarray(robot.q_max_rad, float)
    bounded = np.isfinite(lo) & np.isfinite(hi)
    lo, hi = np.where(bounded, lo, 0.0), np.where(bounded, hi, 0.0)  # (no inf - inf)
    mid = 0.5 * (lo + hi)
    half = np.where(bounded, 0.5 * (hi - lo), np.inf)
    vmax = np.asarray(robot.qd_max_rad_s, float)
    amax = np.full(nj, np.inf) if robot.qdd_max_rad_s2 is None else np.asarray(robot.qdd_max_rad_s2, float)
    offset = np.concatenate([mid, np.zeros(2 * nj)])
    limit = np.concatenate([half, vmax, amax])
    if not np.all(limit > 0):
        raise ValueError(f"{robot.name}: a joint range or rate limit is not positive")
    return offset, limit


@dataclass(frozen=True, eq=False)
class JointRows:
    """The point-to-point OCP's joint rows (`stages.p2p` `JointRowModel`) of a robot carrying the
    tray, IK seeded at `q0_rad` (the start pose's joints). See the module docstring for the rows.

    Calls use the robot's pinocchio data: one thread per robot."""

    robot: Any
    q0_rad: np.ndarray
    check_rate_hz: float = CHECK_RATE_HZ
    taylor: bool = True  # False: Jacobian and bias frozen at the reference (no coupling columns)
    n_rows: int = field(init=False)
    offset: np.ndarray = field(init=False, repr=False)  # (m,) q_mid, then zeros
    limit: np.ndarray = field(init=False, repr=False)  # (m,) half-range, qd_max, qdd_max (inf: none)

    def __post_init__(self) -> None:
        nj = int(self.robot.n_joints)
        object.__setattr__(self, "q0_rad", frozen(self.q0_rad, shape=(nj,), name="q0_rad"))
        if not (math.isfinite(self.check_rate_hz) and self.check_rate_hz > 0):
            raise ValueError("check_rate_hz must be positive")
        offset, limit = _limit_scales(self.robot)
        object.__setattr__(self, "n_rows", 3 * nj)
        object.__setattr__(self, "offset", frozen(offset, shape=(3 * nj,), name="offset"))
        object.__setattr__(self, "limit", frozen(limit, shape=(3 * nj,), name="limit", finite=False))

    # --- the protocol ----------------------------------------------------------------------

    def rows(self, motion: _Motion, t_nodes_s: np.ndarray,
             factor: float | Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
        """(A (N+1, m, 12), b (N+1, m)): the rows linearized along `motion` at `t_nodes_s`, limits
        scaled by `factor` (> 0; or one per kind: position, velocity, acceleration). Raises
        UnreachableError where IK fails."""
        inv = self._inverse_scale(factor)
        t = np.asarray(t_nodes_s, dtype=float)
        p, v, a, twist, accel = _tray_vectors(motion.state(t))
        Q, J = self._ik_along(t, p)
        K, nj = Q.shape
        _, qd, qdd = self._kinematics(Q, twist, accel, J)
        M = self._rate_map(Q, J)
        if self.taylor:
            dp_qd, dp_qdd, dv_qdd = (self._analytic_derivatives(Q, J, M, qd, qdd) if self._square
                                     else self._derivatives(Q, J, M, qd, twist, accel))
        else:
            dp_qd = dp_qdd = dv_qdd = np.zeros((K, nj, 4))
        A = np.zeros((K, 3 * nj, N_KIN))
        pos, vel, acc = slice(0, nj), slice(nj, 2 * nj), slice(2 * nj, 3 * nj)
        cols = (list(POSE_COLS), list(RATE_COLS), list(ACCEL_COLS))
        A[:, pos, cols[0]] = M
        A[:, vel, cols[0]], A[:, vel, cols[1]] = dp_qd, M
        A[:, acc, cols[0]], A[:, acc, cols[1]], A[:, acc, cols[2]] = dp_qdd, dv_qdd, M
        kin_ref = np.zeros((K, N_KIN))
        kin_ref[:, POSE_COLS], kin_ref[:, RATE_COLS], kin_ref[:, ACCEL_COLS] = p, v, a
        exact = np.concatenate([Q, qd, qdd], axis=1)
        b = exact - np.einsum("kmc,kc->km", A, kin_ref) - self.offset
        A, b = A * inv[None, :, None], b * inv[None, :]
        logger.debug("joint rows on %d nodes (factor %s): largest |row| at the reference %.4f", K, factor,
                     float(np.max(np.abs(exact - self.offset) * inv, initial=0.0)))
        return A, b

    kinds = ("position", "velocity", "acceleration")  # the row blocks, in order

    def ratios(self, motion: _Motion) -> tuple[float, float, float]:
        """The largest position, velocity and acceleration ratios along `motion` (exact IK every
        1 / check_rate_hz s; raises UnreachableError where it fails)."""
        peaks = self.peaks(motion)
        return peaks.position, peaks.velocity, peaks.acceleration

    def check(self, motion: _Motion) -> float:
        """The largest of |q - q_mid| / half-range, |qd| / qd_max, |qdd| / qdd_max along `motion`
        (IK every 1 / check_rate_hz s; raises UnreachableError where it fails)."""
        return self.peaks(motion).worst

    # --- reporting -------------------------------------------------------------------------

    def peaks(self, motion: _Motion) -> JointPeaks:
        """Per-joint peak ratios and the smallest Jacobian singular value along `motion` (on the
        export's grid at check_rate_hz)."""
        t = time_grid(float(motion.t_end_s), self.check_rate_hz)
        q, qd, qdd, J = self.joint_states(motion, t)
        ratio = np.abs(self.normalized(q, qd, qdd))
        nj = q.shape[1]
        sigma = np.linalg.svd(J, compute_uv=False)[:, -1]
        k = int(np.argmin(sigma))
        return JointPeaks(q_ratio=ratio[:, :nj].max(axis=0), qd_ratio=ratio[:, nj:2 * nj].max(axis=0),
                          qdd_ratio=ratio[:, 2 * nj:].max(axis=0), sigma_min=float(sigma[k]),
                          sigma_min_t_s=float(t[k]))

    def joint_states(self, motion: _Motion, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(q, qd, qdd (K, nj), J (K, 6, nj)) along `motion` at `t_s`: IK warm-started from q0,
        rates from the tray Jacobian (the export's `motion_joint_samples`)."""
        t = np.asarray(t_s, dtype=float)
        p, _, _, twist, accel = _tray_vectors(motion.state(t))
        q, J = self._ik_along(t, p)
        _, qd, qdd = self._kinematics(q, twist, accel, J)
        return q, qd, qdd, J

    def normalized(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray,
                   factor: float | Sequence[float] = 1.0) -> np.ndarray:
        """(K, m): the exact quantities the rows approximate, [(q - q_mid) / half, qd / qd_max,
        qdd / qdd_max] / factor (0 where the limit is infinite)."""
        return (np.concatenate([q, qd, qdd], axis=1) - self.offset) * self._inverse_scale(factor)

    # --- internals -------------------------------------------------------------------------

    def _inverse_scale(self, factor: float | Sequence[float]) -> np.ndarray:
        """(m,) 1 / (factor * limit), 0 where the limit is infinite."""
        f = np.broadcast_to(np.asarray(factor, dtype=float), (3,))
        if not np.all(np.isfinite(f) & (f > 0)):
            raise ValueError(f"factor must be positive (got {factor})")
        per_row = np.repeat(f, self.n_rows // 3)
        finite = np.isfinite(self.limit)
        return np.where(finite, 1.0 / (per_row * np.where(finite, self.limit, 1.0)), 0.0)

    def _ik_along(self, t: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(q (K, nj), J (K, 6, nj)): IK at each pose p = [r; theta], the first seeded by q0, the
        next ones by the previous q moved by M dp (6 joints; fewer Newton steps) or the previous q."""
        robot = self.robot
        q = np.empty((t.size, robot.n_joints))
        J = np.empty((t.size, 6, robot.n_joints))
        q_prev, seed = np.asarray(self.q0_rad), np.asarray(self.q0_rad)
        dt = np.diff(t, prepend=t[:1])
        vmax = float(np.max(robot.qd_max_rad_s))  # (a joint without a rate limit: no jump test)
        allowed = IK_STEP_TOL_RAD + (2.0 * vmax * dt if math.isfinite(vmax) else np.where(dt > 0, math.inf, 0.0))
        dp = np.zeros(6)
        for k in range(t.size):
            res = robot.ik_solve(p[k, :3], float(p[k, 3]), seed)
            step = float(np.max(np.abs(res.q_rad - q_prev)))
            if not res.converged or step > allowed[k]:
                raise UnreachableError(f"IK along the motion failed at t = {t[k]:.4f} s (pose error "
                                       f"{res.error_norm:.3g}, converged {res.converged}, joint step "
                                       f"{step:.3g} rad)", sigma_min=robot.sigma_min(res.q_rad), t_s=float(t[k]))
            q[k] = seed = q_prev = res.q_rad
            J[k] = robot.tray_jacobian(q_prev)
            if k + 1 < t.size and self._square:
                dp[list(TWIST_ROWS)] = p[k + 1] - p[k]
                seed = q_prev + np.linalg.solve(J[k], dp)
        return q, J

    @property
    def _square(self) -> bool:
        """Joint rates by J^-1 (not redundant, 6 joints); else the robot's own resolution."""
        return getattr(self.robot, "rest", None) is None and int(self.robot.n_joints) == 6

    def _bias(self, Q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """(K, 6) dJ/dt qd at each (q, qd)."""
        return np.stack([self.robot.tray_bias_acceleration(q, v) for q, v in zip(Q, qd)])

    def _kinematics(self, Q: np.ndarray, twist: np.ndarray, accel: np.ndarray,
                    J: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(J (K, 6, nj), qd, qdd (K, nj)) of the tray twist and acceleration at each q (J: the
        tray Jacobians there, if known)."""
        robot = self.robot
        J = np.stack([robot.tray_jacobian(q) for q in Q]) if J is None else J
        if self._square:
            qd = np.linalg.solve(J, twist[..., None])[..., 0]
            qdd = np.linalg.solve(J, (accel - self._bias(Q, qd))[..., None])[..., 0]
            return J, qd, qdd
        qd = np.stack([robot.joint_velocity(q, w) for q, w in zip(Q, twist)])
        qdd = np.stack([robot.joint_acceleration(q, v, a) for q, v, a in zip(Q, qd, accel)])
        return J, qd, qdd

    def _rate_map(self, Q: np.ndarray, J: np.ndarray) -> np.ndarray:
        """M (K, nj, 4) = dq/dp = dqd/dv: joint rates per unit tray rate (vx, vy, vz, omega_z)."""
        E = np.eye(6)[:, TWIST_ROWS]
        if self._square:
            return np.linalg.solve(J, np.broadcast_to(E, (J.shape[0], 6, 4)))
        return np.stack([np.column_stack([self.robot.joint_velocity(q, E[:, i]) for i in range(4)]) for q in Q])

    def _analytic_derivatives(self, Q: np.ndarray, J: np.ndarray, M: np.ndarray, qd: np.ndarray,
                              qdd: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(dqd/dp, dqdd/dp, dqdd/dv), each (K, nj, 4), 6 joints: differentiating J qd = V and
        A(q, qd, qdd) = A_tray along q' = M (dq/dp) with V, A_tray fixed, and along qd' = M."""
        _, V_dq, A_dq, A_dqd = self.robot.tray_rate_derivatives(Q, qd, qdd)
        dp_qd = -np.linalg.solve(J, V_dq @ M)
        dp_qdd = -np.linalg.solve(J, A_dq @ M + A_dqd @ dp_qd)
        dv_qdd = -np.linalg.solve(J, A_dqd @ M)
        return dp_qd, dp_qdd, dv_qdd

    def _derivatives(self, Q: np.ndarray, J: np.ndarray, M: np.ndarray, qd: np.ndarray, twist: np.ndarray,
                     accel: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(dqd/dp, dqdd/dp, dqdd/dv), each (K, nj, 4), by central differences: along p in joint
        space (q +- POSE_STEP M[:, i], on the IK manifold to first order), along v with RATE_STEP
        (exact: qdd is quadratic in v)."""
        dp_qd, dp_qdd, dv_qdd = (np.empty(M.shape) for _ in range(3))
        for i in range(4):
            dq = POSE_STEP * M[:, :, i]
            _, qd_p, qdd_p = self._kinematics(Q + dq, twist, accel)
            _, qd_m, qdd_m = self._kinematics(Q - dq, twist, accel)
            dp_qd[:, :, i] = (qd_p - qd_m) / (2.0 * POSE_STEP)
            dp_qdd[:, :, i] = (qdd_p - qdd_m) / (2.0 * POSE_STEP)
            if self._square:  # qdd = J^-1 (a - c(q, qd)), c quadratic in qd = J^-1 v
                dqd = RATE_STEP * M[:, :, i]
                dc = self._bias(Q, qd + dqd) - self._bias(Q, qd - dqd)
                dv_qdd[:, :, i] = -np.linalg.solve(J, dc[..., None])[..., 0] / (2.0 * RATE_STEP)
                continue
            dv = np.zeros(6)
            dv[TWIST_ROWS[i]] = RATE_STEP
            _, _, qdd_p = self._kinematics(Q, twist + dv, accel)
            _, _, qdd_m = self._kinematics(Q, twist - dv, accel)
            dv_qdd[:, :, i] = (qdd_p - qdd_m) / (2.0 * RATE_STEP)
        return dp_qd, dp_qdd, dv_qdd


__all__ = ["JointRows", "JointPeaks", "time_grid", "POSE_COLS", "RATE_COLS", "ACCEL_COLS"]
