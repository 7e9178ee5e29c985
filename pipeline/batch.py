"""The thesis' initial-guess sweep (sec. 3.3.1, table 3.2) and a pluggable batch runner.

One container at O' on a semicircle of radius r in a plane inclined gamma to the horizontal
(thesis fig. 3.3), for 77 parameter sets (R, r, gamma, eta_limit) x the six initial laws of
``stages.laws``. Every job is a picklable call of `run_job(SweepJob)` on plain numbers, which
builds its path and calls the refinement stage with the initial law as the guess.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from sloshplan.stages.artifacts import GeometricPath

logger = logging.getLogger(__name__)

SEMICIRCLE_N_CTRL = 11
"""Control points of the degree-4 B-spline that stands for the semicircle (max error < 1e-6 r)."""
SEMICIRCLE_DEGREE = 4


def semicircle_points_m(radius_m: float, gamma_rad: float, s: np.ndarray) -> np.ndarray:
    """The exact semicircle of thesis fig. 3.3 at s = phi / pi (m), shape (len(s), 3).

    It starts at the origin, ends at (0, 2 r, 0); its diameter lies along world y and its plane is
    turned about that diameter by gamma from the horizontal (gamma = pi/2: a vertical arch).
    """
    phi = math.pi * np.asarray(s, dtype=float)
    lateral = radius_m * np.sin(phi)
    return np.column_stack([lateral * math.cos(gamma_rad), radius_m * (1.0 - np.cos(phi)),
                            lateral * math.sin(gamma_rad)])


def semicircle_control_points_m(radius_m: float, gamma_rad: float, *, n_ctrl: int = SEMICIRCLE_N_CTRL,
                                degree: int = SEMICIRCLE_DEGREE) -> tuple[np.ndarray, np.ndarray]:
    """(knots, control points (m)) of a clamped uniform B-spline fitted to the semicircle.

    Least squares on 2001 samples of the constant-speed parametrisation phi = pi s, end control
    points fixed on the semicircle's ends (so the path starts and ends exactly on them).
    """
    from scipy.interpolate import BSpline

    knots = np.r_[np.zeros(degree), np.linspace(0.0, 1.0, n_ctrl - degree + 1), np.ones(degree)]
    s = np.linspace(0.0, 1.0, 2001)
    target = semicircle_points_m(radius_m, gamma_rad, s)
    basis = BSpline.design_matrix(s, knots, degree).toarray()
    ctrl = np.zeros((n_ctrl, 3))
    ctrl[0], ctrl[-1] = target[0], target[-1]
    rhs = target - np.outer(basis[:, 0], ctrl[0]) - np.outer(basis[:, -1], ctrl[-1])
    ctrl[1:-1] = np.linalg.lstsq(basis[:, 1:-1], rhs, rcond=None)[0]
    return knots, ctrl


def semicircle_path(radius_m: float, gamma_rad: float, *, theta_end_rad: float = 0.0) -> GeometricPath:
    """The sweep's path: the fitted semicircle, yaw 0 -> theta_end_rad (default: no yaw)."""
    knots, ctrl = semicircle_control_points_m(radius_m, gamma_rad)
    return GeometricPath(knots=knots, control_points_m=ctrl, degree=SEMICIRCLE_DEGREE,
                         theta_start_rad=0.0, theta_end_rad=theta_end_rad, kind="path",
                         diagnostics={"semicircle_radius_m": radius_m, "gamma_rad": gamma_rad})
