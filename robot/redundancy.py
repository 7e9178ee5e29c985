"""Redundant arms (more than 6 joints): the configuration nearest a rest posture, along the path.

Among the configurations that put the tray at a pose, the planner takes the one nearest (locally)
to the rest posture q_rest in the metric W = diag(w) (w_j = 1 / range_j^2, so every joint counts
by the fraction of its range it uses):

    min 1/2 (q - q_rest)^T W (q - q_rest)   s.t.   pose(q) = target

Its first-order conditions, with multipliers lam (6), are square in (q, lam):

    pose error(q) = 0,        G(q, lam) = W (q - q_rest) - J(q)^T lam = 0.

q is then a smooth function of the pose (repeatable: the same pose gives the same joints), and
its derivatives follow from the implicit function theorem with K = [[J, 0], [W - H, -J^T]],
H = d(J^T lam)/dq (central differences of the Jacobian):

    K [q'; lam'] = [twist; 0]
    K [q''; lam''] = [accel - dJ/dt q'; (d2J[q', q'])^T lam + 2 (dJ[q'])^T lam']

The same relations hold with t for s, so the joint velocities and accelerations of the export
are the exact derivatives of its joint positions. The rest posture is the scene's seed
(``robot.q_seed_rad``) or the middle of the joint ranges. The curvature of the objective along
the self-motion (the smallest eigenvalue of Z^T (W - H) Z, Z a null-space basis of J) must stay
positive: where it reaches 0 the nearest configuration stops being unique (an "algorithmic"
singularity), reported like a kinematic one.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

logger = logging.getLogger(__name__)

#: Central-difference step for dJ/dq_i (rad).
FD_STEP_RAD = 1e-6
#: Largest joint displacement of the second-difference stencil for d2J[v, v] (rad).
FD2_STEP_RAD = 1e-4
#: The optimality residual |G| (W-scaled, 1/rad * rad) counts as zero below this.
STATIONARITY_TOL = 1e-10
#: Weight of a joint without position limits: as if its range were one turn (1/rad^2).
UNBOUNDED_WEIGHT = 1.0 / (2.0 * math.pi) ** 2
#: Newton iterations of the optimality polish.
POLISH_MAX_ITER = 30
#: Largest joint step of one polish iteration (rad).
POLISH_MAX_STEP_RAD = 0.2

Jacobian = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class RestPosture:
    """The redundancy resolution: rest posture (rad) and diagonal metric (1/rad^2)."""

    q_rest_rad: np.ndarray
    weights: np.ndarray

    def __post_init__(self) -> None:
        for name in ("q_rest_rad", "weights"):
            arr = np.array(getattr(self, name), dtype=float)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        if self.q_rest_rad.shape != self.weights.shape or not np.all(self.weights > 0):
            raise ValueError("RestPosture: one positive weight per joint")


def solve(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """A x = b: exact for a regular square A, else least squares / minimum norm (singular poses)."""
    if A.shape[0] == A.shape[1]:
        try:
            return np.linalg.solve(A, b)
        except np.linalg.LinAlgError:
            pass
    return np.linalg.lstsq(A, b, rcond=None)[0]


def range_weights(q_min_rad: np.ndarray, q_max_rad: np.ndarray) -> np.ndarray:
    """w_j = 1 / (q_max - q_min)^2, or UNBOUNDED_WEIGHT without limits (1/rad^2)."""
    span = np.asarray(q_max_rad, float) - np.asarray(q_min_rad, float)
    ok = np.isfinite(span) & (span > 0)
    return np.where(ok, 1.0 / np.where(ok, span, 1.0) ** 2, UNBOUNDED_WEIGHT)


def jacobian_gradient(jac: Jacobian, q: np.ndarray) -> np.ndarray:
    """dJ/dq_i for every joint i, shape (n, 6, n), by central differences."""
    n = q.size
    out = np.empty((n, 6, n))
    for i in range(n):
        e = np.zeros(n)
        e[i] = FD_STEP_RAD
        out[i] = (jac(q + e) - jac(q - e)) / (2.0 * FD_STEP_RAD)
    return out


def multipliers(rest: RestPosture, J: np.ndarray, q: np.ndarray) -> np.ndarray:
    """lam minimizing |W (q - q_rest) - J^T lam| (exact on the solution set)."""
    return np.linalg.lstsq(J.T, rest.weights * (q - rest.q_rest_rad), rcond=None)[0]


def stationarity(rest: RestPosture, J: np.ndarray, q: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """G(q, lam) = W (q - q_rest) - J^T lam."""
    return rest.weights * (q - rest.q_rest_rad) - J.T @ lam


def kkt_matrix(rest: RestPosture, J: np.ndarray, dJ: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """K = [[J, 0], [W - H, -J^T]], H[:, i] = (dJ/dq_i)^T lam; shape (n + 6, n + 6)."""
    n = J.shape[1]
    H = np.einsum("irc,r->ci", dJ, lam)
    K = np.zeros((n + 6, n + 6))
    K[:6, :n] = J
    K[6:, :n] = np.diag(rest.weights) - H
    K[6:, n:] = -J.T
    return K


def null_curvature(rest: RestPosture, J: np.ndarray, dJ: np.ndarray, lam: np.ndarray) -> float:
    """Smallest eigenvalue of Z^T (W - H) Z over max(w) (> 0: a strict local nearest posture)."""
    if J.shape[1] <= 6:
        return math.inf
    Z = np.linalg.svd(J)[2][6:].T
    H = np.einsum("irc,r->ci", dJ, lam)
    M = Z.T @ (np.diag(rest.weights) - H) @ Z
    return float(np.min(np.linalg.eigvalsh(0.5 * (M + M.T)))) / float(np.max(rest.weights))


def joint_velocity(rest: RestPosture, jac: Jacobian, q: np.ndarray, twist: np.ndarray) -> np.ndarray:
    """qd with J qd = twist on the nearest-posture manifold (twist: [v; omega], world axes)."""
    J = jac(q)
    dJ = jacobian_gradient(jac, q)
    lam = multipliers(rest, J, q)
    n = q.size
    return solve(kkt_matrix(rest, J, dJ, lam), np.concatenate([twist, np.zeros(n)]))[:n]


def joint_acceleration(rest: RestPosture, jac: Jacobian, bias: Callable[[np.ndarray, np.ndarray], np.ndarray],
                       q: np.ndarray, qd: np.ndarray, accel: np.ndarray) -> np.ndarray:
    """qdd with J qdd = accel - dJ/dt qd on the nearest-posture manifold (qd from joint_velocity)."""
    n = q.size
    J = jac(q)
    dJ = jacobian_gradient(jac, q)
    lam = multipliers(rest, J, q)
    K = kkt_matrix(rest, J, dJ, lam)
    dJ_qd = np.einsum("irc,i->rc", dJ, qd)
    lam_d = np.linalg.lstsq(J.T, K[6:, :n] @ qd, rcond=None)[0]
    scale = float(np.max(np.abs(qd)))
    if scale > 0:
        h = FD2_STEP_RAD / scale
        d2J = (jac(q + h * qd) - 2.0 * J + jac(q - h * qd)) / h**2
    else:
        d2J = np.zeros_like(J)
    rhs = np.concatenate([accel - bias(q, qd), d2J.T @ lam + 2.0 * dJ_qd.T @ lam_d])
    return solve(K, rhs)[:n]


def polish(rest: RestPosture, jac: Jacobian, pose_error: Callable[[np.ndarray], np.ndarray], q: np.ndarray,
           *, pose_tol: float, max_iter: int = POLISH_MAX_ITER) -> tuple[np.ndarray, bool, float, float]:
    """Newton on the optimality conditions from q (near the pose): (q, converged, |pose error|, |G|)."""
    q = np.array(q, dtype=float)
    n = q.size
    e_norm = g_norm = math.inf
    for _ in range(max_iter + 1):
        e = pose_error(q)
        J = jac(q)
        lam = multipliers(rest, J, q)
        G = stationarity(rest, J, q, lam)
        e_norm, g_norm = float(np.linalg.norm(e)), float(np.linalg.norm(G))
        if e_norm < pose_tol and g_norm < STATIONARITY_TOL:
            return q, True, e_norm, g_norm
        K = kkt_matrix(rest, J, jacobian_gradient(jac, q), lam)
        step = solve(K, np.concatenate([e, -G]))[:n]
        big = float(np.max(np.abs(step)))
        if big > POLISH_MAX_STEP_RAD:
            step *= POLISH_MAX_STEP_RAD / big
        q = q + step
    return q, False, e_norm, g_norm
