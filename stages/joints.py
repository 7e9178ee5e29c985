"""Joints stage: GeometricPath + Robot -> RobotPath (IK by continuation along s).

Convention: the tray twist is [r'(s); 0, 0, theta'(s)] in world axes (linear velocity of O'
and angular velocity, "local world aligned"); the tray stays upright with yaw theta(s).
From the Jacobian J of O' (robot.tray_jacobian):

    J q'  = [r'(s); 0, 0, theta']                 (exact dq/ds)
    J q'' = [r''(s); 0, 0, 0] - (dJ/ds) q'        (exact d2q/ds2; (dJ/ds) q' = the classical
                                                    acceleration of O' at qdd = 0, pinocchio)

Continuation: from the IK solution at s = 0 (seeded by ``q_seed_rad`` or, without one, by
middle-of-range configurations), each sample is predicted with q + q' ds and corrected by
Newton; a step whose corrected solution lands more than ``JUMP_TOL_RAD`` from its prediction
(a branch flip) or fails to converge is halved, down to ``MAX_HALVINGS`` times. Failure, a joint
outside its range, or sigma_min(J) below ``sigma_min_limit`` -> UnreachableError naming s, the
joint and sigma_min.
"""

from __future__ import annotations

import logging

import numpy as np

from sloshplan.errors import SceneError, UnreachableError
from sloshplan.robot.model import Robot, rot_z
from sloshplan.stages.artifacts import ContinuationTrace, GeometricPath, RobotPath, TimeLaw

logger = logging.getLogger(__name__)

#: Smallest allowed singular value of the tray Jacobian (mixed m / rad units).
SIGMA_MIN_LIMIT = 1e-2
#: Largest distance between the predicted and corrected joint vector of one step (rad).
JUMP_TOL_RAD = 0.05
#: Step halvings before the continuation gives up.
MAX_HALVINGS = 8
#: Newton iterations per continuation step (from a first-order prediction).
CONT_MAX_ITER = 30
#: Newton iterations for the first sample (from the seed).
SEED_MAX_ITER = 300
#: Stand-in for an unknown / absent limit in RobotPath (whose arrays must be finite).
UNLIMITED = 1e30
#: Redundant arms: smallest allowed curvature of the posture objective along the self-motion
#: (robot.null_curvature, relative to the largest weight); below it the nearest posture is not unique.
NULL_CURVATURE_LIMIT = 1e-3
#: A limit "binds" when the motion uses at least this fraction of it (velocity, acceleration) ...
BIND_RATIO = 0.98
#: ... or comes within this fraction of the joint's range of a position limit.
BIND_POSITION_FRACTION = 1e-3
#: Samples of the time grid of motion_summary.
SUMMARY_SAMPLES = 2001
#: A previous joint path is this robot's when its first sample's pose error here is below this
#: (m and rad; the IK converges to 1e-12).
REUSE_POSE_TOL = 1e-9
#: Middle-of-range seeds move joint 5 (if there is one) off the wrist singularity by this (rad).
WRIST_OFFSETS_RAD = (0.8, -0.8, 1.6, -1.6)


def _tangent(robot: Robot, q: np.ndarray, dr: np.ndarray, dtheta: float) -> tuple[np.ndarray, float, np.ndarray]:
    """(dq/ds, sigma_min, right singular vector of sigma_min) at q."""
    J = robot.tray_jacobian(q)
    _, sv, vt = np.linalg.svd(J, full_matrices=False)
    dq = robot.joint_velocity(q, np.concatenate([dr, [0.0, 0.0, dtheta]]))
    return dq, float(sv[-1]), vt[-1]


def _second(robot: Robot, q: np.ndarray, dq: np.ndarray, d2r: np.ndarray) -> np.ndarray:
    return robot.joint_acceleration(q, dq, np.concatenate([d2r, np.zeros(3)]))


def _seeds(robot: Robot, q_seed_rad) -> list[np.ndarray]:
    if q_seed_rad is not None:
        return [np.asarray(q_seed_rad, dtype=float)]
    mid = robot.q_mid_rad
    seeds = [mid]
    if robot.n_joints >= 5:
        for off in WRIST_OFFSETS_RAD:
            q = mid.copy()
            q[4] += off
            seeds.append(q)
    return seeds


def _check_sample(robot: Robot, s: float, qs: np.ndarray, sg: float, v: np.ndarray, sigma_min_limit: float,
                  stats: dict) -> None:
    """Joint ranges, sigma_min (v: its right singular vector) and, for 7+ joints, the self-motion curvature."""
    names = robot.joint_names
    bad = robot.limit_violation(qs)
    if bad is not None:
        j, val = bad
        raise _fail(f"{names[j]} leaves its range ({val:.4g} rad not in [{robot.q_min_rad[j]:.4g}, "
                    f"{robot.q_max_rad[j]:.4g}])", s=s, joint=names[j], sigma_min=sg)
    if sg < sigma_min_limit:
        j = int(np.argmax(np.abs(v)))
        raise _fail(f"near-singular pose (sigma_min < {sigma_min_limit:g}; weakest direction mostly "
                    f"{names[j]}, q = {np.round(qs, 4).tolist()} rad)", s=s, joint=names[j], sigma_min=sg)
    if robot.rest is not None:
        curv = robot.null_curvature(qs)
        stats["null_curvature_min"] = min(stats["null_curvature_min"], curv)
        if curv < NULL_CURVATURE_LIMIT:
            raise _fail(f"the posture nearest the rest posture stops being unique (self-motion curvature "
                        f"{curv:.3g} < {NULL_CURVATURE_LIMIT:g}; q = {np.round(qs, 4).tolist()} rad)",
                        s=s, joint=None, sigma_min=sg)


def _chain_diagnostics(robot: Robot, stats: dict) -> dict:
    chain = getattr(robot, "chain", None)
    out: dict = {}
    if chain is not None:
        out.update(tip_frame=chain.tip_frame, base_frame=chain.base_frame, dropped_joints=list(chain.dropped),
                   locked_joints_rad=dict(chain.locked), unbounded_joints=list(chain.unbounded))
    if robot.rest is not None:
        out.update(redundancy="nearest posture to q_rest (W = 1/range^2)", q_rest_rad=robot.rest.q_rest_rad.tolist(),
                   null_curvature_min=float(stats["null_curvature_min"]))
    return out


def _fail(message: str, *, s: float, joint: str | None, sigma_min: float | None) -> UnreachableError:
    sig = f"; sigma_min = {sigma_min:.3g}" if sigma_min is not None else ""
    return UnreachableError(f"{message} at s = {s:.4f}{sig}", s=float(s), joint=joint, sigma_min=sigma_min)


def _start(robot: Robot, path: GeometricPath, q_seed_rad, sigma_min_limit: float) -> tuple[np.ndarray, str]:
    p0, th0 = path.position_m(0.0), float(path.theta_rad(0.0))
    best, best_key, last_err, last_q = None, None, None, None
    for i, seed in enumerate(_seeds(robot, q_seed_rad)):
        if seed.shape != (robot.n_joints,):
            raise SceneError(f"robot.q_seed_rad: {seed.size} values, the robot has {robot.n_joints} joints",
                             key="robot.q_seed_rad")
        res = robot.ik_solve(p0, th0, seed, max_iter=SEED_MAX_ITER)
        last_q = res.q_rad
        if not res.converged:
            last_err = ("the start pose is out of reach (IK pose error "
                        f"{res.error_norm:.3g} at position {np.round(p0, 4).tolist()} m)", None)
            continue
        bad = robot.limit_violation(res.q_rad)
        if bad is not None:
            j, v = bad
            last_err = (f"the IK solution at the start puts {robot.joint_names[j]} at {v:.4g} rad, outside "
                        f"[{robot.q_min_rad[j]:.4g}, {robot.q_max_rad[j]:.4g}]", robot.joint_names[j])
            continue
        sig = robot.sigma_min(res.q_rad)
        key = (sig < sigma_min_limit, float(np.linalg.norm(res.q_rad - seed)))
        if best is None or key < best_key:
            best, best_key = res.q_rad, key
        if q_seed_rad is not None or i == 0 and sig >= sigma_min_limit:
            break
    if best is None:
        msg, joint = last_err
        raise _fail(msg, s=0.0, joint=joint, sigma_min=robot.sigma_min(last_q))
    return best, ("scene q_seed_rad" if q_seed_rad is not None else "middle of the joint ranges")


class _GridTargets:
    """r(s), theta(s), r'(s) of the path, evaluated once for the whole grid (one spline call each
    instead of one per sample); points between grid samples (step halvings) are evaluated alone."""

    def __init__(self, path: GeometricPath, s_grid: np.ndarray) -> None:
        self._path = path
        self._index = {float(s): i for i, s in enumerate(s_grid)}
        self._r = path.position_m(s_grid)
        self._theta = path.theta_rad(s_grid)
        self._d1 = path.derivative(s_grid, 1)
        self.d2r = path.derivative(s_grid, 2)

    def target(self, s: float) -> tuple[np.ndarray, float, np.ndarray]:
        i = self._index.get(float(s))
        if i is None:
            return self._path.position_m(s), float(self._path.theta_rad(s)), self._path.derivative(s, 1)
        return self._r[i], float(self._theta[i]), self._d1[i]

    def d1(self, s: float) -> np.ndarray:
        i = self._index.get(float(s))
        return self._path.derivative(s, 1) if i is None else self._d1[i]

    def table(self) -> np.ndarray:
        """[r, theta, r', r''] per grid sample (m, 10), what ContinuationTrace.targets records."""
        return np.column_stack([self._r, self._theta, self._d1, self.d2r])


def _fresh_stats() -> dict:
    return {"halvings": 0, "max_jump_rad": 0.0, "max_ik_error": 0.0, "null_curvature_min": np.inf}


_TRACED = (("max_jump_rad", "jump_rad"), ("max_ik_error", "ik_error"), ("halvings", "halvings"),
           ("null_curvature_min", "null_curvature"))
"""The continuation's statistics of each sample (a `_fresh_stats` key) and their ContinuationTrace field."""


def reusable_samples(previous: RobotPath | None, targets: np.ndarray, robot: Robot, q_seed_rad,
                     sigma_min_limit: float) -> int:
    """How many leading samples of `previous` (a joint path of this robot) a path with these grid
    `targets` shares exactly (same seed and limit, the same targets up to that sample): followed
    again they would give the same bits, so they are taken over. The caller passes the joint
    path of a path that differs from this one only after some s (a moved goal): a difference
    strictly between two samples both paths share is not seen. 0 when `previous` has no trace
    or its first sample does not put this robot's tray on the path's start (another robot)."""
    trace = None if previous is None else previous.trace
    if (trace is None or trace.targets.shape != targets.shape or trace.sigma_min_limit != sigma_min_limit
            or previous.n_joints != robot.n_joints):
        return 0
    seed = None if q_seed_rad is None else np.asarray(q_seed_rad, dtype=float)
    if (seed is None) != (trace.q_seed_rad is None):
        return 0
    if seed is not None and not np.array_equal(seed, trace.q_seed_rad):
        return 0
    differs = np.flatnonzero(np.any(targets != trace.targets, axis=1))
    shared = int(differs[0]) if differs.size else targets.shape[0]
    if shared:
        error = robot.pose_error(previous.q_rad[0], targets[0, :3], rot_z(targets[0, 3]))
        if np.linalg.norm(error) > REUSE_POSE_TOL:
            return 0
    return shared


def follow_path(path: GeometricPath, robot: Robot, *, q_seed_rad=None, n_samples: int = 201,
                sigma_min_limit: float = SIGMA_MIN_LIMIT, previous: RobotPath | None = None) -> RobotPath:
    """Joint path q(s), q'(s), q''(s) (rad per unit s) on a uniform grid of n_samples in [0, 1].

    `previous`: an earlier joint path of this robot (e.g. before the goal moved); the samples it
    shares exactly with this path (`reusable_samples`) are taken from it, the rest are followed on.
    """
    if n_samples < 2:
        raise ValueError("n_samples must be >= 2")
    s_grid = np.linspace(0.0, 1.0, n_samples)
    on_grid = _GridTargets(path, s_grid)
    targets = on_grid.table()
    k0 = reusable_samples(previous, targets, robot, q_seed_rad, sigma_min_limit)
    nj = robot.n_joints
    q, dq, d2q = (np.zeros((n_samples, nj)) for _ in range(3))
    sig = np.zeros(n_samples)
    per = {stat: np.empty(n_samples) for stat, _ in _TRACED}  # per-sample statistics (_fresh_stats keys)
    if k0:
        tr = previous.trace
        q[:k0], dq[:k0], d2q[:k0] = previous.q_rad[:k0], previous.dq_ds_rad[:k0], previous.d2q_ds2_rad[:k0]
        sig[:k0] = previous.sigma_min[:k0]
        for stat, name in _TRACED:
            per[stat][:k0] = getattr(tr, name)[:k0]
        seed_kind = tr.seed_kind
    else:
        q[0], seed_kind = _start(robot, path, q_seed_rad, sigma_min_limit)
        dq[0], sig[0], v0 = _tangent(robot, q[0], on_grid.d1(0.0), path.dtheta_ds_rad)
        stats = _fresh_stats()
        _check_sample(robot, 0.0, q[0], sig[0], v0, sigma_min_limit, stats)
        for stat, _ in _TRACED:
            per[stat][0] = stats[stat]
    follower = _Follower(robot, on_grid, path.dtheta_ds_rad, sigma_min_limit)
    for i in range(max(k0, 1), n_samples):
        stats = _fresh_stats()
        q[i] = follower.advance(s_grid[i - 1], q[i - 1], dq[i - 1], s_grid[i], 0, stats)
        dq[i], sig[i], v = _tangent(robot, q[i], on_grid.d1(s_grid[i]), path.dtheta_ds_rad)
        _check_sample(robot, float(s_grid[i]), q[i], sig[i], v, sigma_min_limit, stats)
        for stat, _ in _TRACED:
            per[stat][i] = stats[stat]
    for i in range(k0, n_samples):
        d2q[i] = _second(robot, q[i], dq[i], on_grid.d2r[i])
    trace = ContinuationTrace(targets=targets, q_seed_rad=q_seed_rad, seed_kind=seed_kind,
                              sigma_min_limit=sigma_min_limit, **{name: per[stat] for stat, name in _TRACED})
    return _robot_path(robot, s_grid, q, dq, d2q, sig, trace, reused=k0)


class _Follower:
    """One continuation step (predict, correct by Newton, halve on a branch flip or a failure)."""

    def __init__(self, robot: Robot, on_grid: _GridTargets, dtheta_ds: float, sigma_min_limit: float) -> None:
        self.robot, self.on_grid, self.dth, self.sigma_min_limit = robot, on_grid, dtheta_ds, sigma_min_limit

    def advance(self, sa: float, qa: np.ndarray, dqa: np.ndarray, sb: float, depth: int, stats: dict) -> np.ndarray:
        robot = self.robot
        pb, thb, _ = self.on_grid.target(sb)
        pred = qa + dqa * (sb - sa)
        res = robot.ik_solve(pb, thb, pred, max_iter=CONT_MAX_ITER)
        jump = float(np.max(np.abs(res.q_rad - pred)))
        if res.converged and jump <= JUMP_TOL_RAD:
            stats["max_jump_rad"] = max(stats["max_jump_rad"], jump)
            stats["max_ik_error"] = max(stats["max_ik_error"], res.error_norm)
            return res.q_rad
        if depth >= MAX_HALVINGS:
            sg = robot.sigma_min(qa)
            if not res.converged:
                raise _fail(f"the path leaves the workspace (IK pose error {res.error_norm:.3g} at position "
                            f"{np.round(pb, 4).tolist()} m)", s=sb, joint=None, sigma_min=sg)
            j = int(np.argmax(np.abs(res.q_rad - pred)))
            raise _fail(f"the IK branch flips ({robot.joint_names[j]} jumps {jump:.3g} rad)", s=sb,
                        joint=robot.joint_names[j], sigma_min=sg)
        stats["halvings"] += 1
        sm = 0.5 * (sa + sb)
        qm = self.advance(sa, qa, dqa, sm, depth + 1, stats)
        dqm, sgm, vm = _tangent(robot, qm, self.on_grid.d1(sm), self.dth)
        _check_sample(robot, sm, qm, sgm, vm, self.sigma_min_limit, stats)
        return self.advance(sm, qm, dqm, sb, depth + 1, stats)


def _robot_path(robot: Robot, s_grid: np.ndarray, q: np.ndarray, dq: np.ndarray, d2q: np.ndarray, sig: np.ndarray,
                trace: ContinuationTrace, *, reused: int) -> RobotPath:
    names = robot.joint_names
    margin = np.minimum(q - robot.q_min_rad, robot.q_max_rad - q)
    k = int(np.argmin(sig))
    stats = {"null_curvature_min": float(np.min(trace.null_curvature))}
    diag = {
        "n_samples": int(s_grid.size), "seed": trace.seed_kind,
        "q_start_rad": q[0].tolist(), "sigma_min_min": float(sig[k]), "s_at_sigma_min": float(s_grid[k]),
        "sigma_min_limit": trace.sigma_min_limit, "halvings": int(np.sum(trace.halvings)),
        "max_jump_rad": float(np.max(trace.jump_rad)), "max_ik_error": float(np.max(trace.ik_error)),
        "reused_samples": int(reused),
        "min_limit_margin_rad": float(np.min(margin)) if np.isfinite(np.min(margin)) else None,
        "min_limit_margin_joint": names[int(np.unravel_index(np.argmin(margin), margin.shape)[1])],
        "joint_names": list(names), "limit_margin_rad": {n: (float(m) if np.isfinite(m) else None)
                             for n, m in zip(names, np.min(margin, axis=0))},
        **_chain_diagnostics(robot, stats),
    }
    logger.debug("follow_path: %s", diag)

    def fin(a):
        return None if a is None else np.clip(np.asarray(a, dtype=float), -UNLIMITED, UNLIMITED)

    return RobotPath(s=s_grid, q_rad=q, dq_ds_rad=dq, d2q_ds2_rad=d2q, joint_names=names,
                     q_min_rad=fin(robot.q_min_rad), q_max_rad=fin(robot.q_max_rad),
                     qd_max_rad_s=fin(robot.qd_max_rad_s), qdd_max_rad_s2=fin(robot.qdd_max_rad_s2),
                     sigma_min=sig, diagnostics=diag, trace=trace)


def motion_summary(robot_path: RobotPath, law: TimeLaw, *, n_samples: int = SUMMARY_SAMPLES) -> dict:
    """What the timed motion asks of the joints (for the report).

    The smallest Jacobian singular value and where (s, t); the largest joint speed as a fraction
    of its limit and where; the limits that bind (>= BIND_RATIO of a velocity or acceleration
    limit, or within BIND_POSITION_FRACTION of the range from a position limit).
    qd = q'(s) sd and qdd = q''(s) sd^2 + q'(s) sdd on a uniform time grid.
    """
    rp = robot_path
    names = rp.joint_names
    t = np.linspace(0.0, law.t_end_s, n_samples)
    s = np.clip(law.evaluate(t, 0), 0.0, 1.0)
    sd, sdd = law.evaluate(t, 1), law.evaluate(t, 2)
    q = np.asarray(rp.q_at(s))
    dq = np.asarray(rp.dq_ds_at(s))
    qd = dq * sd[:, None]
    qdd = np.asarray(rp.d2q_ds2_at(s)) * (sd**2)[:, None] + dq * sdd[:, None]
    vmax = np.asarray(rp.qd_max_rad_s)
    qd_ratio = np.abs(qd) / vmax
    k, j = np.unravel_index(int(np.argmax(qd_ratio)), qd_ratio.shape)
    out: dict = {"qd_ratio_max": float(qd_ratio[k, j]), "qd_ratio_max_joint": names[j],
                 "qd_ratio_max_t_s": float(t[k]), "qd_ratio_max_s": float(s[k]),
                 "qd_ratio_max_per_joint": dict(zip(names, np.max(qd_ratio, axis=0).tolist()))}
    if rp.sigma_min is not None:
        i = int(np.argmin(rp.sigma_min))
        s_star = float(rp.s[i])
        out.update(sigma_min_min=float(rp.sigma_min[i]), sigma_min_s=s_star,
                   sigma_min_t_s=float(np.interp(s_star, np.maximum.accumulate(s), t)))
    span = np.asarray(rp.q_max_rad) - np.asarray(rp.q_min_rad)
    near = BIND_POSITION_FRACTION * span
    binding = []
    for jj, name in enumerate(names):
        if np.max(qd_ratio[:, jj]) >= BIND_RATIO:
            binding.append(f"{name}: velocity")
        if rp.qdd_max_rad_s2 is not None and np.max(np.abs(qdd[:, jj]) / rp.qdd_max_rad_s2[jj]) >= BIND_RATIO:
            binding.append(f"{name}: acceleration")
        if np.min(q[:, jj] - rp.q_min_rad[jj]) <= near[jj]:
            binding.append(f"{name}: lower position")
        if np.min(rp.q_max_rad[jj] - q[:, jj]) <= near[jj]:
            binding.append(f"{name}: upper position")
    out["binding_limits"] = binding
    return out
