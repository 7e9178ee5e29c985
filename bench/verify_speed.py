"""Benchmark: NL verification of 8 containers over a 3 s motion plus 3 s rest (target <= 0.5 s).

The row of the thesis' chapter-5 experiments (R = 35 mm, h = 40 mm, pitch 90 mm) on the thesis'
Path 1 (a curved B-spline, ../shared/reference/README.md sec. 1) with yaw 0 -> pi, run in 3 s by
a smooth rest-to-rest law. Times the default RK4 path (median of several runs after one warm-up
that builds the CasADi functions) and the adaptive DOP853 reference in the same process.

Run: ``python -m bench.verify_speed`` from the repository root.
"""

from __future__ import annotations

import statistics
import time
from typing import Any

import numpy as np
from scipy.interpolate import PPoly

from sloshplan.stages import slosh
from sloshplan.stages.artifacts import GeometricPath, PathMotion, SloshLimits, TimeLaw, TrayLayout
from sloshplan.stages.verify import verify

TARGET_S = 0.5
MOTION_S = 3.0
REST_S = 3.0
REPEATS = 5

PATH1_CONTROL_POINTS_M = np.array([
    [0.150800, 0.309971, 0.455164, 0.570504, 0.644680, 0.670415, 0.645185, 0.571466, 0.456487, 0.311525, 0.150800],
    [-0.600000, -0.571156, -0.486296, -0.353739, -0.186487, -0.000943, 0.184692, 0.352213, 0.485188, 0.570576, 0.600000],
    [1.217600, 1.309497, 1.393324, 1.459916, 1.502742, 1.517600, 1.503033, 1.460471, 1.394088, 1.310395, 1.217600],
]).T


def bench_motion() -> PathMotion:
    """Path 1 with yaw 0 -> pi in MOTION_S seconds (s(t) = 10 tau^3 - 15 tau^4 + 6 tau^5)."""
    deg, n = 4, PATH1_CONTROL_POINTS_M.shape[0]
    knots = np.r_[np.zeros(deg + 1), np.linspace(0.0, 1.0, n - deg + 1)[1:-1], np.ones(deg + 1)]
    path = GeometricPath(knots, PATH1_CONTROL_POINTS_M, deg, 0.0, np.pi)
    coeffs = np.array([6.0, -15.0, 10.0, 0.0, 0.0, 0.0]) / MOTION_S ** np.arange(5, -1, -1)
    law = TimeLaw.from_ppoly(PPoly(coeffs[:, None], np.array([0.0, MOTION_S])), source="bench:smoothstep")
    return PathMotion(path, law)


def bench_verify(repeats: int = REPEATS) -> dict[str, Any]:
    """Wall times (s) of NL verification: RK4 median, adaptive reference, their ratio, agreement."""
    motion = bench_motion()
    tray = TrayLayout.row(8, 0.09)
    constants = slosh.container_constants(0.035, 0.040)
    limits = SloshLimits(0.015)
    t0 = time.perf_counter()
    verify(motion, tray, constants, limits, rest_s=REST_S)  # warm-up: builds the CasADi functions
    warmup = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fast = verify(motion, tray, constants, limits, rest_s=REST_S)
        times.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    ref = verify(motion, tray, constants, limits, rest_s=REST_S, integrator="adaptive")
    adaptive = time.perf_counter() - t0
    rk4 = statistics.median(times)
    agreement = max(max(abs(a.eta_max_m - b.eta_max_m), abs(a.eta_residual_max_m - b.eta_residual_max_m))
                    for a, b in zip(fast.containers, ref.containers))
    return {
        "containers": tray.count, "motion_s": MOTION_S, "rest_s": REST_S,
        "steps": int(fast.diagnostics["steps"]),
        "rk4_median_s": rk4, "rk4_min_s": min(times), "rk4_first_call_s": warmup,
        "adaptive_s": adaptive, "adaptive_over_rk4": adaptive / rk4,
        "target_s": TARGET_S, "meets_target": rk4 <= TARGET_S,
        "rk4_error_estimate_m": float(fast.diagnostics["error_estimate_m"]),
        "rk4_vs_adaptive_peak_m": agreement,
        "eta_max_m": fast.eta_max_m,
    }


if __name__ == "__main__":
    for key, value in bench_verify().items():
        print(f"{key}: {value:.6g}" if isinstance(value, float) else f"{key}: {value}")
