"""Serial-arm kinematics with pinocchio: tray pose, Jacobian, limits, upright-tray IK.

Frames: world = robot base shifted by ``base_xyz_m`` (no base rotation). Tray frame O' =
flange * tool, tool = Trans(tool_xyz_m) * Rz Ry Rx(tool_rpy_rad) (URDF rpy convention).
Jacobians are "local world aligned": rows [v of the O' origin; omega], both in world axes.
The tray is always upright: its orientation is Rz(yaw).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from sloshplan.errors import InputFileError, SceneError, UnreachableError
from sloshplan.robot import redundancy
from sloshplan.robot.dh import COMAU_SMARTSIX, DHChain, rpy_to_rotation
from sloshplan.robot.redundancy import RestPosture
from sloshplan.robot.urdf import ERD_PREFIX, Chain, extract_chain, resolve_model_path

logger = logging.getLogger(__name__)

#: Robots shipped in sloshplan.data/robots: name -> (URDF file, flange link, DH chain).
SHIPPED = {"comau-smartsix": ("comau_smartsix.urdf", "flange", COMAU_SMARTSIX)}
#: IK converged when the 6-D pose error norm (m and rad mixed) is below this.
IK_TOL = 1e-12
#: Largest joint step of one Newton iteration (rad).
IK_MAX_STEP_RAD = 0.5
IK_MAX_ITER = 200
#: Joint positions may exceed their limits by this much before counting as outside (rad).
LIMIT_TOL_RAD = 1e-9


def rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _log3(R: np.ndarray) -> np.ndarray:
    """Rotation vector of R (rad), robust near 0 and pi."""
    import pinocchio as pin

    return np.asarray(pin.log3(np.asarray(R, dtype=float)))


_LEVI_CIVITA = np.zeros((3, 3, 3))
_LEVI_CIVITA[0, 1, 2] = _LEVI_CIVITA[1, 2, 0] = _LEVI_CIVITA[2, 0, 1] = 1.0
_LEVI_CIVITA[0, 2, 1] = _LEVI_CIVITA[2, 1, 0] = _LEVI_CIVITA[1, 0, 2] = -1.0


def _cross(w: np.ndarray, X: np.ndarray) -> np.ndarray:
    """w (K, 3) x each column of X (K, 3, n)."""
    return np.einsum("ijk,Kj,Kkn->Kin", _LEVI_CIVITA, w, X)


@dataclass(frozen=True)
class IKResult:
    q_rad: np.ndarray
    converged: bool
    error_norm: float
    iterations: int


class Robot:
    """A serial arm (pinocchio model) carrying the tray at the flange via a tool transform.

    With more than 6 joints, IK and joint rates follow the nearest-posture resolution of
    :mod:`sloshplan.robot.redundancy` towards ``rest`` (default: the middle of the ranges).
    """

    def __init__(self, model: Any, tip_frame: str, *, name: str, urdf_path: str,
                 base_xyz_m: Sequence[float] = (0.0, 0.0, 0.0), tool_xyz_m: Sequence[float] = (0.0, 0.0, 0.0),
                 tool_rpy_rad: Sequence[float] = (0.0, 0.0, 0.0), dh: DHChain | None = None,
                 q_min_rad: np.ndarray, q_max_rad: np.ndarray, qd_max_rad_s: np.ndarray,
                 qdd_max_rad_s2: np.ndarray | None = None, chain: Chain | None = None,
                 rest: RestPosture | None = None):
        import pinocchio as pin

        self._pin = pin
        self.name = name
        self.urdf_path = urdf_path
        self.dh = dh
        self.chain = chain
        self.base_xyz_m = np.array(base_xyz_m, dtype=float)
        self.tool_xyz_m = np.array(tool_xyz_m, dtype=float)
        self.tool_rpy_rad = np.array(tool_rpy_rad, dtype=float)
        self.tool_rotation = rpy_to_rotation(tuple(self.tool_rpy_rad))
        self.model = model
        self.tip_frame = tip_frame
        self.flange_frame_id = model.getFrameId(tip_frame, pin.FrameType.BODY)
        flange = model.frames[self.flange_frame_id]
        tool = pin.SE3(self.tool_rotation, self.tool_xyz_m)
        tray = pin.Frame("sloshplan_tray", flange.parentJoint, self.flange_frame_id,
                         flange.placement * tool, pin.FrameType.OP_FRAME)
        self.tray_frame_id = model.addFrame(tray)
        self.data = model.createData()
        self.joint_names = tuple(model.names[1:])
        for arr in (q_min_rad, q_max_rad, qd_max_rad_s):
            arr.setflags(write=False)
        self.q_min_rad, self.q_max_rad, self.qd_max_rad_s = q_min_rad, q_max_rad, qd_max_rad_s
        if qdd_max_rad_s2 is not None:
            qdd_max_rad_s2.setflags(write=False)
        self.qdd_max_rad_s2 = qdd_max_rad_s2
        self.rest = None
        if self.n_joints > 6:
            self.rest = rest or RestPosture(self.q_mid_rad, redundancy.range_weights(q_min_rad, q_max_rad))

    # --- basic properties ------------------------------------------------------------------

    @property
    def n_joints(self) -> int:
        return int(self.model.nq)

    @property
    def q_mid_rad(self) -> np.ndarray:
        """Middle of the joint ranges (0 for unlimited joints)."""
        lo, hi = np.asarray(self.q_min_rad, float), np.asarray(self.q_max_rad, float)
        finite = np.isfinite(lo) & np.isfinite(hi)
        mid = np.zeros_like(lo)
        mid[finite] = 0.5 * (lo[finite] + hi[finite])  # (-inf + inf would warn and give NaN)
        return mid

    def _q(self, q_rad) -> np.ndarray:
        q = np.asarray(q_rad, dtype=float)
        if q.shape != (self.n_joints,):
            raise ValueError(f"q_rad: expected {self.n_joints} values, got shape {q.shape}")
        return q

    # --- kinematics ------------------------------------------------------------------------

    def _fk(self, q: np.ndarray) -> None:
        self._pin.framesForwardKinematics(self.model, self.data, q)

    def flange_pose(self, q_rad) -> tuple[np.ndarray, np.ndarray]:
        """Flange (URDF tip link) position (m) and rotation in the world frame."""
        self._fk(self._q(q_rad))
        M = self.data.oMf[self.flange_frame_id]
        return np.array(M.translation) + self.base_xyz_m, np.array(M.rotation)

    def tray_pose(self, q_rad) -> tuple[np.ndarray, np.ndarray]:
        """Tray frame O' position (m, shape (3,)) and rotation (3, 3) in the world frame."""
        self._fk(self._q(q_rad))
        M = self.data.oMf[self.tray_frame_id]
        return np.array(M.translation) + self.base_xyz_m, np.array(M.rotation)

    def tray_jacobian(self, q_rad) -> np.ndarray:
        """(6, n) Jacobian of O': rows [linear velocity of O'; angular velocity], world axes."""
        q = self._q(q_rad)
        return np.array(self._pin.computeFrameJacobian(self.model, self.data, q, self.tray_frame_id,
                                                       self._pin.ReferenceFrame.LOCAL_WORLD_ALIGNED))

    def tray_bias_acceleration(self, q_rad, qd_rad_s) -> np.ndarray:
        """dJ/dt qd: classical acceleration [a of O'; alpha] (world axes) at qdd = 0."""
        pin = self._pin
        q = self._q(q_rad)
        v = np.asarray(qd_rad_s, dtype=float)
        pin.forwardKinematics(self.model, self.data, q, v, np.zeros(self.model.nv))
        pin.updateFramePlacements(self.model, self.data)
        acc = pin.getFrameClassicalAcceleration(self.model, self.data, self.tray_frame_id,
                                                pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        return np.concatenate([np.array(acc.linear), np.array(acc.angular)])

    def tray_rate_derivatives(self, q_rad, qd_rad_s, qdd_rad_s2) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                                            np.ndarray]:
        """(J, dV/dq, dA/dq, dA/dqd), each (..., 6, n), world axes, of the tray twist V = J qd and
        its classical acceleration A = J qdd + dJ/dt qd ([v; omega], [a; alpha] of O' as in
        `tray_jacobian` / `tray_bias_acceleration`) at (q, qd, qdd), each (n,) or (K, n).

        From pinocchio's kinematic derivatives in the local frame, rotated to the world axes with
        the rotation's own variation (d(R x)/dq_j = omega_j x R x); pinocchio's LOCAL_WORLD_ALIGNED
        partials are not the partials of the world-axes quantities."""
        pin = self._pin
        Q, V, A = (np.atleast_2d(np.asarray(x, dtype=float)) for x in (q_rad, qd_rad_s, qdd_rad_s2))
        K, n = Q.shape
        model, data, f, local = self.model, self.data, self.tray_frame_id, pin.ReferenceFrame.LOCAL
        parts = np.empty((K, 4, 6, n))  # J, dV/dq, dA/dq (spatial), dA/dqd (spatial), local axes
        twist, accel, R = np.empty((K, 6)), np.empty((K, 6)), np.empty((K, 3, 3))
        for k in range(K):
            pin.computeForwardKinematicsDerivatives(model, data, self._q(Q[k]), V[k], A[k])
            pin.updateFramePlacement(model, data, f)
            v_dq, a_dq, a_dv, J_loc = pin.getFrameAccelerationDerivatives(model, data, f, local)
            parts[k, 0], parts[k, 1], parts[k, 2], parts[k, 3] = J_loc, v_dq, a_dq, a_dv
            twist[k] = pin.getFrameVelocity(model, data, f, local).vector
            accel[k] = pin.getFrameClassicalAcceleration(model, data, f, local).vector
            R[k] = data.oMf[f].rotation
        # classical = spatial + omega x v: its partials (local axes)
        w, vl = twist[:, 3:], twist[:, :3]
        for dst, src in ((2, 1), (3, 0)):
            parts[:, dst, :3] += _cross(w, parts[:, src, :3]) - _cross(vl, parts[:, src, 3:])
        out = np.einsum("kab,kpbn->kpan", R, parts.reshape(K, 8, 3, n)).reshape(K, 4, 6, n)  # world axes
        w_ang = out[:, 0, 3:]
        for dst, x in ((1, twist), (2, accel)):  # d(R x)/dq_j = omega_j x (R x)
            xw = np.einsum("kab,kpb->kpa", R, x.reshape(K, 2, 3))
            out[:, dst, :3] -= _cross(xw[:, 0], w_ang)
            out[:, dst, 3:] -= _cross(xw[:, 1], w_ang)
        if np.ndim(q_rad) == 1:
            out = out[0]
        return out[..., 0, :, :], out[..., 1, :, :], out[..., 2, :, :], out[..., 3, :, :]

    def sigma_min(self, q_rad) -> float:
        """Smallest singular value of the tray Jacobian (mixed m / rad units)."""
        return float(np.linalg.svd(self.tray_jacobian(q_rad), compute_uv=False)[-1])

    def pose_error(self, q_rad, position_m, rotation) -> np.ndarray:
        """6-D error [target - p(q); log3(R_target R(q)^T)] in world axes."""
        p, R = self.tray_pose(q_rad)
        return np.concatenate([np.asarray(position_m, float) - p, _log3(np.asarray(rotation) @ R.T)])

    def casadi_tray_pose(self):
        """CasADi Function q (n,) -> (p (3,), R (3, 3)) of O' in the world, built from the same
        joint placements as the pinocchio model (revolute and prismatic joints)."""
        if getattr(self, "_casadi_fk", None) is not None:
            return self._casadi_fk
        import casadi as ca

        model = self.model
        q = ca.SX.sym("q", self.n_joints)
        axes = {"RX": (1, 0, 0), "RY": (0, 1, 0), "RZ": (0, 0, 1), "PX": (1, 0, 0), "PY": (0, 1, 0), "PZ": (0, 0, 1)}
        R_of = {0: ca.SX.eye(3)}
        p_of = {0: ca.SX.zeros(3)}
        for i in range(1, model.njoints):
            joint = model.joints[i]
            kind = joint.shortname().replace("JointModel", "")
            if kind in ("RevoluteUnaligned", "PrismaticUnaligned"):
                axis = np.asarray(joint.extract().axis, dtype=float)
            elif kind in axes:
                axis = np.asarray(axes[kind], dtype=float)
            else:
                raise NotImplementedError(f"casadi_tray_pose: joint type {kind} not supported")
            qi = q[joint.idx_q]
            M = model.jointPlacements[i]
            parent = model.parents[i]
            R = R_of[parent] @ ca.DM(np.asarray(M.rotation))
            p = p_of[parent] + R_of[parent] @ ca.DM(np.asarray(M.translation))
            if kind.startswith("R"):
                K = ca.DM([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
                R = R @ (ca.DM.eye(3) + ca.sin(qi) * K + (1 - ca.cos(qi)) * (K @ K))
            else:
                p = p + R @ ca.DM(axis) * qi
            R_of[i], p_of[i] = R, p
        frame = model.frames[self.tray_frame_id]
        j = frame.parentJoint
        R_t = R_of[j] @ ca.DM(np.asarray(frame.placement.rotation))
        p_t = p_of[j] + R_of[j] @ ca.DM(np.asarray(frame.placement.translation)) + ca.DM(self.base_xyz_m)
        self._casadi_fk = ca.Function("tray_pose", [q], [p_t, R_t], ["q_rad"], ["position_m", "rotation"])
        return self._casadi_fk

    # --- inverse kinematics ----------------------------------------------------------------

    def _ik_pose(self, position_m, yaw_rad: float, q_seed_rad, tol: float, max_iter: int) -> IKResult:
        """Damped Newton on the 6-D pose error (minimum-norm steps)."""
        pin = self._pin
        q = self._q(q_seed_rad).copy()
        target_p = np.asarray(position_m, dtype=float) - self.base_xyz_m
        target_R = rot_z(float(yaw_rad))
        lwa = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        err_norm = math.inf
        for it in range(max_iter + 1):
            pin.framesForwardKinematics(self.model, self.data, q)
            M = self.data.oMf[self.tray_frame_id]
            e = np.concatenate([target_p - M.translation, _log3(target_R @ M.rotation.T)])
            err_norm = float(np.linalg.norm(e))
            if err_norm < tol:
                return IKResult(q, True, err_norm, it)
            if it == max_iter:
                break
            J = pin.computeFrameJacobian(self.model, self.data, q, self.tray_frame_id, lwa)
            mu = min(1e-2, err_norm**2) * 1e-2
            dq = J.T @ np.linalg.solve(J @ J.T + mu * np.eye(6), e)
            step = float(np.max(np.abs(dq)))
            if step > IK_MAX_STEP_RAD:
                dq *= IK_MAX_STEP_RAD / step
            q = q + dq
        return IKResult(q, False, err_norm, max_iter)

    def ik_solve(self, position_m, yaw_rad: float, q_seed_rad, *, tol: float = IK_TOL,
                 max_iter: int = IK_MAX_ITER) -> IKResult:
        """IK for the upright tray (R = Rz(yaw)) from a seed. Never raises.

        Up to 6 joints: damped Newton on the pose error. More joints: the same, then Newton on the
        nearest-posture conditions (robot.redundancy), so the answer does not depend on the seed
        within its basin.
        """
        res = self._ik_pose(position_m, yaw_rad, q_seed_rad, tol, max_iter)
        if self.rest is None or not res.converged:
            return res
        target = np.asarray(position_m, dtype=float)
        q, ok, err, _ = redundancy.polish(self.rest, self.tray_jacobian,
                                          lambda qq: self.pose_error(qq, target, rot_z(float(yaw_rad))),
                                          res.q_rad, pose_tol=tol)
        return IKResult(q, ok, err, res.iterations)

    def joint_velocity(self, q_rad, twist) -> np.ndarray:
        """qd (rad/s or rad per unit s) giving the tray twist [v; omega] (world axes) at q."""
        q = self._q(q_rad)
        twist = np.asarray(twist, dtype=float)
        if self.rest is not None:
            return redundancy.joint_velocity(self.rest, self.tray_jacobian, q, twist)
        return redundancy.solve(self.tray_jacobian(q), twist)

    def joint_acceleration(self, q_rad, qd_rad_s, accel) -> np.ndarray:
        """qdd giving the tray's classical acceleration [a; alpha] (world axes) at (q, qd)."""
        q = self._q(q_rad)
        qd = np.asarray(qd_rad_s, dtype=float)
        accel = np.asarray(accel, dtype=float)
        if self.rest is not None:
            return redundancy.joint_acceleration(self.rest, self.tray_jacobian, self.tray_bias_acceleration,
                                                 q, qd, accel)
        return redundancy.solve(self.tray_jacobian(q), accel - self.tray_bias_acceleration(q, qd))

    def null_curvature(self, q_rad) -> float:
        """Redundant arms: curvature of the posture objective along the self-motion (inf otherwise)."""
        if self.rest is None:
            return math.inf
        q = self._q(q_rad)
        J = self.tray_jacobian(q)
        return redundancy.null_curvature(self.rest, J, redundancy.jacobian_gradient(self.tray_jacobian, q),
                                         redundancy.multipliers(self.rest, J, q))

    def ik(self, position_m, yaw_rad: float, q_seed_rad, *, tol: float = IK_TOL,
           max_iter: int = IK_MAX_ITER) -> np.ndarray:
        """Joint angles (rad) placing O' at `position_m` with orientation Rz(yaw).

        Raises UnreachableError if Newton does not converge or the answer is outside the limits.
        """
        res = self.ik_solve(position_m, yaw_rad, q_seed_rad, tol=tol, max_iter=max_iter)
        if not res.converged:
            raise UnreachableError(f"IK did not converge for position {np.round(position_m, 6).tolist()} m, "
                                   f"yaw {yaw_rad:.6g} rad (pose error {res.error_norm:.3g})",
                                   sigma_min=self.sigma_min(res.q_rad))
        bad = self.limit_violation(res.q_rad)
        if bad is not None:
            j, value = bad
            raise UnreachableError(f"IK solution outside the limits of {self.joint_names[j]}: "
                                   f"{value:.6g} rad not in [{self.q_min_rad[j]:.6g}, {self.q_max_rad[j]:.6g}]",
                                   joint=self.joint_names[j])
        return res.q_rad

    def limit_violation(self, q_rad, tol: float = LIMIT_TOL_RAD) -> tuple[int, float] | None:
        """(joint index, value) of the worst joint outside its position range, or None."""
        q = self._q(q_rad)
        over = np.maximum(self.q_min_rad - q, q - self.q_max_rad)
        j = int(np.argmax(over))
        return (j, float(q[j])) if over[j] > tol else None


# ---------------------------------------------------------------------------------------------
# Loading
# ---------------------------------------------------------------------------------------------


def _check_ranges(path: Path, names: tuple[str, ...], q_min: np.ndarray, q_max: np.ndarray,
                  unbounded: Any) -> None:
    """InputFileError naming the URDF and the joint whose lower limit is above its upper one once
    the scene's robot.joint_limits are applied (no posture of that joint is allowed: every plan
    would end in 'no pose reaches the point')."""
    for j, jn in enumerate(names):
        if jn not in unbounded and not q_min[j] <= q_max[j]:
            raise InputFileError(f"{path}: joint {jn}: its lower limit {q_min[j]:g} is above its upper limit "
                                 f"{q_max[j]:g} (rad or m; robot.joint_limits.{jn} can set them)", file=str(path))


def _apply_limit_overrides(names: tuple[str, ...], q_min, q_max, qd_max, qdd_max,
                           overrides: Mapping[str, Mapping[str, Any]]) -> None:
    for name, lim in overrides.items():
        if name not in names:
            key = f"robot.joint_limits.{name}"
            raise SceneError(f"{key}: no such joint (joints: {', '.join(names)})", key=key)
        j = names.index(name)
        if "has_position_limits" in lim:
            if lim["has_position_limits"]:
                q_min[j], q_max[j] = float(lim["min_position"]), float(lim["max_position"])
            else:
                q_min[j], q_max[j] = -np.inf, np.inf
        if "has_velocity_limits" in lim:
            qd_max[j] = float(lim["max_velocity"]) if lim["has_velocity_limits"] else np.inf
        elif "max_velocity" in lim:
            qd_max[j] = float(lim["max_velocity"])
        if "has_acceleration_limits" in lim:
            qdd_max[j] = float(lim["max_acceleration"]) if lim["has_acceleration_limits"] else np.inf
        elif "max_acceleration" in lim:
            qdd_max[j] = float(lim["max_acceleration"])


def _resolve(model: str) -> tuple[Path, str | None, DHChain | None, str]:
    """(URDF path, default tip frame, DH chain, robot name) of a scene's robot.model."""
    if model in SHIPPED:
        filename, tip, dh = SHIPPED[model]
        ref = resources.files("sloshplan.data").joinpath("robots", filename)
        with resources.as_file(ref) as p:
            path = Path(p)
        if not path.is_file():
            raise InputFileError(f"{model}: shipped URDF {filename} is missing from the installation", file=filename)
        return path, tip, dh, model
    if model.startswith(ERD_PREFIX):
        path = resolve_model_path(model)
        return path, None, None, model[len(ERD_PREFIX):].replace("/", "_")
    path = Path(model)
    if not path.exists():  # a folder, a FIFO or a device: extract_chain's read names what it is
        shipped = ", ".join(SHIPPED)
        raise InputFileError(f"{model}: no such URDF file (shipped robots: {shipped}; or "
                             f"{ERD_PREFIX}<name>)", file=model)
    return path, None, None, path.stem


def _build(path: Path, chain: Chain) -> Any:
    import pinocchio as pin

    try:
        pmodel = pin.buildModelFromXML(chain.xml)
    except Exception as exc:  # pinocchio raises ValueError/RuntimeError with long text
        raise InputFileError(f"{path}: cannot build a kinematic model ({' '.join(str(exc).split())[:200]})",
                             file=str(path)) from None
    if pmodel.nq != pmodel.nv or pmodel.nq != pmodel.njoints - 1 or pmodel.nq == 0:
        raise InputFileError(f"{path}: only chains of revolute/prismatic joints are supported "
                             f"(nq={pmodel.nq}, nv={pmodel.nv}, joints={pmodel.njoints - 1})", file=str(path))
    return pmodel


def load_robot(model: str, *, base_xyz_m: Sequence[float] = (0.0, 0.0, 0.0),
               tool_xyz_m: Sequence[float] = (0.0, 0.0, 0.0), tool_rpy_rad: Sequence[float] = (0.0, 0.0, 0.0),
               joint_limits: Mapping[str, Mapping[str, Any]] | None = None,
               velocity_scale: float = 1.0, tip_frame: str | None = None, base_frame: str | None = None,
               locked_joints_rad: Mapping[str, float] | None = None,
               q_rest_rad: Sequence[float] | None = None) -> Robot:
    """Load a shipped robot ('comau-smartsix'), ``example-robot-data:<name>`` or a URDF by path.

    The chain from ``base_frame`` (default: the URDF root) to ``tip_frame`` (needed when the URDF
    has several leaf links) is kept, with ``locked_joints_rad`` held fixed (robot.urdf).
    ``joint_limits`` (MoveIt joint_limits.yaml style, rad, rad/s, rad/s^2) override the URDF;
    ``velocity_scale`` in (0, 1] scales every velocity limit; ``q_rest_rad`` is the rest posture
    of a redundant arm (default: the middle of the ranges). Bad file or key -> SceneError.
    """
    if not 0 < velocity_scale <= 1:
        raise SceneError(f"robot.velocity_scale: must be in (0, 1] (got {velocity_scale})", key="robot.velocity_scale")
    path, default_tip, dh, name = _resolve(model)
    chain = extract_chain(path, tip_frame=tip_frame or default_tip, base_frame=base_frame,
                          locked=locked_joints_rad)
    if chain.locked or chain.base_frame != chain.root_frame or chain.tip_frame != (default_tip or chain.tip_frame):
        dh = None  # the DH reference describes the whole, unlocked arm
    pmodel = _build(path, chain)
    names = tuple(pmodel.names[1:])
    q_min = np.array(pmodel.lowerPositionLimit, dtype=float)
    q_max = np.array(pmodel.upperPositionLimit, dtype=float)
    for j, jn in enumerate(names):
        if jn in chain.unbounded:
            q_min[j], q_max[j] = -np.inf, np.inf
    qd_max = np.array(pmodel.velocityLimit, dtype=float)
    qd_max = np.where(qd_max > 0, qd_max, np.inf)  # URDF velocity 0 / missing = unknown
    qdd_max = np.full(len(names), np.inf)
    if joint_limits:
        _apply_limit_overrides(names, q_min, q_max, qd_max, qdd_max, joint_limits)
    _check_ranges(path, names, q_min, q_max, chain.unbounded)
    qd_max = qd_max * float(velocity_scale)
    rest = None
    if q_rest_rad is not None and len(names) > 6:
        if len(q_rest_rad) != len(names):
            raise SceneError(f"robot.q_seed_rad: {len(q_rest_rad)} values, the chain has {len(names)} joints "
                             f"({', '.join(names)})", key="robot.q_seed_rad")
        rest = RestPosture(np.asarray(q_rest_rad, float), redundancy.range_weights(q_min, q_max))
    robot = Robot(pmodel, chain.tip_frame, name=name, urdf_path=str(path), base_xyz_m=base_xyz_m,
                  tool_xyz_m=tool_xyz_m, tool_rpy_rad=tool_rpy_rad, dh=dh, q_min_rad=q_min, q_max_rad=q_max,
                  qd_max_rad_s=qd_max, qdd_max_rad_s2=qdd_max if np.any(np.isfinite(qdd_max)) else None,
                  chain=chain, rest=rest)
    logger.debug("loaded robot %s (%d joints, tip %s) from %s", name, robot.n_joints, chain.tip_frame, path)
    return robot
