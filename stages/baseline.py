"""Non-optimized baselines of equal duration, and the peak-reduction ratio of thesis eq. (5.9).

`baseline_laws` gives two rest-to-rest laws s(t) of the optimized plan's duration on the same path:
- ``modified_trapezoid``: the thesis' non-optimized law (fig. 5.6, sec. 5.3), `stages.laws`;
- ``ruckig``: a jerk-limited (piecewise-constant jerk, 7-phase) law of s from ruckig. Ruckig with
  loose bounds and only ``minimum_duration`` stretches its profile into a long cruise between two
  jerk-limited bursts (the hardest possible on the liquid); we instead give it bounds of the
  modified trapezoid's shape, v = 2 / T, a = 4.888 / T^2, j = 61.43 / T^3 (that law's peaks),
  scaled together (v ~ 1/T, a ~ 1/T^2, j ~ 1/T^3) so that ruckig's time-optimal profile lasts
  exactly ``duration_s`` (ruckig durations scale linearly under that scaling);
  ``minimum_duration`` is also set to ``duration_s`` to absorb rounding.
`baseline_comparison` simulates each with the NL verifier and reports, per container, the peaks
and gamma = 100 (eta_max,Nopt - eta_max,Opt) / eta_max,Nopt (eq. 5.9, percent).
"""

from __future__ import annotations

import logging
import math
from typing import Any, Mapping

import numpy as np

from sloshplan.stages.artifacts import (GeometricPath, PathMotion, RobotPath, SloshLimits, TimeLaw,
                                        TrayLayout, Verification)
from sloshplan.stages.laws import MODIFIED_TRAPEZOID_PEAK_ACCEL, initial_law
from sloshplan.stages.slosh import SloshConstants

logger = logging.getLogger(__name__)

BASELINES: tuple[str, ...] = ("modified_trapezoid", "ruckig")

RUCKIG_SHAPE = (2.0, MODIFIED_TRAPEZOID_PEAK_ACCEL, 4.0 * math.pi * MODIFIED_TRAPEZOID_PEAK_ACCEL)
"""(v T, a T^2, j T^3) of the modified trapezoid: the shape of the ruckig bounds."""

_MIN_PHASE_S = 1e-12


def ruckig_law(duration_s: float, *, shape: tuple[float, float, float] = RUCKIG_SHAPE) -> TimeLaw:
    """The jerk-limited rest-to-rest law s: 0 -> 1 lasting `duration_s` (ruckig, 1 DoF)."""
    from ruckig import InputParameter, Result, Ruckig, Trajectory

    def solve(v: float, a: float, j: float, t_min: float | None) -> Trajectory:
        otg, inp, traj = Ruckig(1), InputParameter(1), Trajectory(1)
        inp.current_position, inp.current_velocity, inp.current_acceleration = [0.0], [0.0], [0.0]
        inp.target_position, inp.target_velocity, inp.target_acceleration = [1.0], [0.0], [0.0]
        inp.max_velocity, inp.max_acceleration, inp.max_jerk = [v], [a], [j]
        if t_min is not None:
            inp.minimum_duration = t_min
        result = otg.calculate(inp, traj)
        if result not in (Result.Working, Result.Finished):
            raise RuntimeError(f"ruckig failed: {result}")
        return traj

    if not duration_s > 0:
        raise ValueError("duration_s must be positive")
    v0, a0, j0 = shape
    d0 = solve(v0, a0, j0, None).duration  # time-optimal duration with the unit-time shape
    lam = d0 / duration_s
    traj = solve(v0 * lam, a0 * lam**2, j0 * lam**3, duration_s)
    prof = traj.profiles[0][0]
    phases = np.asarray(prof.t, dtype=float)
    jerks = np.asarray(prof.j, dtype=float)
    keep = phases > _MIN_PHASE_S
    nodes = np.r_[0.0, np.cumsum(phases[keep])]
    nodes[-1] = duration_s  # absorb ruckig's round-off in the total
    law = TimeLaw.from_jerk(nodes, jerks[keep], source="baseline:ruckig",
                            diagnostics={"v_max": v0 * lam, "a_max": a0 * lam**2, "j_max": j0 * lam**3,
                                         "ruckig_duration_s": float(traj.duration)})
    return law


def _joint_speed_ratio(law: TimeLaw, robot_path: RobotPath) -> float:
    """Peak over time and joints of |q'(s) sd| / qd_max."""
    t = np.linspace(0.0, law.t_end_s, 2001)
    s = np.clip(law.evaluate(t), 0.0, 1.0)
    qd = robot_path.dq_ds_at(s) * law.evaluate(t, 1)[:, None]
    return float(np.max(np.abs(qd) / np.asarray(robot_path.qd_max_rad_s)))


def baseline_laws(path: GeometricPath, robot_path: RobotPath | None, duration_s: float) -> dict[str, TimeLaw]:
    """The non-optimized laws of the same duration: {'modified_trapezoid': ..., 'ruckig': ...}.

    With a RobotPath each law's diagnostics carry ``joint_speed_ratio`` (peak |qd| / qd_max).
    """
    trap = initial_law("modified_trapezoid", duration_s)
    laws = {
        "modified_trapezoid": TimeLaw(trap.breaks_s, trap.coeffs, source="baseline:modified_trapezoid",
                                      diagnostics=dict(trap.diagnostics)),
        "ruckig": ruckig_law(duration_s),
    }
    if robot_path is not None:
        laws = {name: TimeLaw(law.breaks_s, law.coeffs, source=law.source, status=law.status,
                              diagnostics={**law.diagnostics,
                                           "joint_speed_ratio": _joint_speed_ratio(law, robot_path)})
                for name, law in laws.items()}
    return laws


def peak_reduction_percent(eta_max_nopt_m: float, eta_max_opt_m: float) -> float:
    """gamma of thesis eq. (5.9): 100 (eta_Nopt - eta_Opt) / eta_Nopt (percent)."""
    if not eta_max_nopt_m > 0:
        return float("nan")
    return 100.0 * (eta_max_nopt_m - eta_max_opt_m) / eta_max_nopt_m


def _finite_extreme(values: list[float], pick) -> float | None:
    """min or max (`pick`) of the finite values, None when there is none (no container of the
    baseline sloshes: gamma is undefined for every one, e.g. a purely vertical move)."""
    finite = [v for v in values if math.isfinite(v)]
    return float(pick(finite)) if finite else None


def baseline_comparison(path: GeometricPath, tray: TrayLayout, constants: SloshConstants,
                        limits: SloshLimits, optimized_verification: Verification,
                        baselines: Mapping[str, TimeLaw], *, model: str = "NL",
                        rest_s: float | None = None) -> dict[str, Any]:
    """Simulate each baseline (NL verifier) and compare its peaks with the optimized plan's.

    Returns ``{"model", "t_end_s", "optimized": [eta_max_m per container], "baselines": {name:
    {"t_end_s", "passed", "eta_max_m": [...], "eta_residual_max_m": [...], "gamma_percent": [...],
    "gamma_min_percent", "gamma_max_percent"}}}``; containers in tray order.
    """
    from sloshplan.stages.verify import verify

    if rest_s is None:
        rest_s = float(optimized_verification.diagnostics.get("rest_s", 3.0))
    opt = [c.eta_max_m for c in optimized_verification.containers]
    out: dict[str, Any] = {"model": model, "t_end_s": optimized_verification.t_end_s,
                           "optimized_eta_max_m": opt, "baselines": {}}
    for name, law in baselines.items():
        ver = verify(PathMotion(path, law), tray, constants, limits, model=model, rest_s=rest_s)
        peaks = [c.eta_max_m for c in ver.containers]
        gamma = [peak_reduction_percent(nopt, o) for nopt, o in zip(peaks, opt)]
        out["baselines"][name] = {
            "t_end_s": law.t_end_s, "passed": ver.passed, "eta_max_m": peaks,
            "eta_residual_max_m": [c.eta_residual_max_m for c in ver.containers],
            "gamma_percent": gamma, "gamma_min_percent": _finite_extreme(gamma, min),
            "gamma_max_percent": _finite_extreme(gamma, max),
            "joint_speed_ratio": law.diagnostics.get("joint_speed_ratio"),
        }
        logger.info("baseline %s: peak %.2f mm, gamma %s-%s %%", name, 1e3 * max(peaks),
                    out["baselines"][name]["gamma_min_percent"], out["baselines"][name]["gamma_max_percent"])
    return out
