"""Baselines of equal duration (modified trapezoid, ruckig) and the ratio gamma of eq. (5.9)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sloshplan.pipeline.batch import semicircle_control_points_m
from sloshplan.stages import slosh
from sloshplan.stages.artifacts import GeometricPath, PathMotion, RobotPath, SloshLimits, TrayLayout
from sloshplan.stages.baseline import (RUCKIG_SHAPE, baseline_comparison, baseline_laws,
                                       peak_reduction_percent, ruckig_law)
from sloshplan.stages.laws import initial_law

DURATION_S = 1.7
REST_TOL = 1e-9
LIMIT_REL_TOL = 1e-9  # ruckig's profile meets its own bounds (round-off only)


def _path() -> GeometricPath:
    knots, ctrl = semicircle_control_points_m(0.4, math.pi / 2)
    return GeometricPath(knots=knots, control_points_m=ctrl, degree=4, theta_start_rad=0.0,
                         theta_end_rad=math.pi)


def test_ruckig_law_lasts_the_duration_and_is_rest_to_rest():
    law = ruckig_law(DURATION_S)
    assert law.t_end_s == pytest.approx(DURATION_S, abs=1e-12)
    assert law.diagnostics["ruckig_duration_s"] == pytest.approx(DURATION_S, rel=1e-9)
    assert abs(float(law.evaluate(0.0))) < REST_TOL
    assert float(law.evaluate(DURATION_S)) == pytest.approx(1.0, abs=1e-9)
    for order in (1, 2):
        assert abs(float(law.evaluate(DURATION_S, order))) < 1e-8
    t = np.linspace(0.0, DURATION_S, 20001)
    assert np.all(law.evaluate(t, 1) >= -1e-12)
    # Bounds of the modified trapezoid's shape, scaled together: v, a, j ~ T^-1, T^-2, T^-3.
    d = law.diagnostics
    scale = d["v_max"] * DURATION_S / RUCKIG_SHAPE[0]
    assert d["a_max"] * DURATION_S**2 == pytest.approx(RUCKIG_SHAPE[1] * scale**2, rel=1e-12)
    assert np.max(law.evaluate(t, 1)) <= d["v_max"] * (1 + LIMIT_REL_TOL)
    assert np.max(np.abs(law.evaluate(t, 2))) <= d["a_max"] * (1 + LIMIT_REL_TOL)
    jerk = law.coeffs[0] * 6.0
    assert np.max(np.abs(jerk)) == pytest.approx(d["j_max"], rel=1e-9)


def test_ruckig_law_scales_with_duration():
    a, b = ruckig_law(1.0), ruckig_law(3.0)
    tau = np.linspace(0, 1, 201)
    np.testing.assert_allclose(b.evaluate(3.0 * tau), a.evaluate(tau), atol=1e-9)


def test_baseline_laws_names_and_durations():
    laws = baseline_laws(_path(), None, DURATION_S)
    assert set(laws) == {"modified_trapezoid", "ruckig"}
    for law in laws.values():
        assert law.t_end_s == pytest.approx(DURATION_S, abs=1e-12)
        assert law.source.startswith("baseline:")
    np.testing.assert_allclose(laws["modified_trapezoid"].coeffs,
                               initial_law("modified_trapezoid", DURATION_S).coeffs)


def test_baseline_laws_report_joint_speed_ratio():
    s = np.linspace(0.0, 1.0, 11)
    dq = np.ones((11, 1)) * 2.0  # q'(s) = 2 rad per unit s
    rp = RobotPath(s=s, q_rad=2.0 * s[:, None], dq_ds_rad=dq, d2q_ds2_rad=np.zeros((11, 1)),
                   joint_names=("j1",), q_min_rad=[-10.0], q_max_rad=[10.0], qd_max_rad_s=[4.0])
    laws = baseline_laws(_path(), rp, 2.0)
    # Modified trapezoid: peak sd = 2 / T = 1, so peak qd = 2 rad/s = half the limit.
    assert laws["modified_trapezoid"].diagnostics["joint_speed_ratio"] == pytest.approx(0.5, rel=1e-4)


def test_peak_reduction_closed_form():
    assert peak_reduction_percent(0.02, 0.015) == pytest.approx(25.0)
    assert peak_reduction_percent(0.01, 0.01) == 0.0
    assert math.isnan(peak_reduction_percent(0.0, 0.01))


def test_baseline_comparison_against_itself_and_the_trapezoid():
    verify_mod = pytest.importorskip("sloshplan.stages.verify")
    path = _path()
    tray = TrayLayout.row(2, 0.15)
    constants = slosh.container_constants(0.049, 0.08)
    limits = SloshLimits(0.03)
    opt_law = initial_law("poly7", DURATION_S)
    ver = verify_mod.verify(PathMotion(path, opt_law), tray, constants, limits, model="NL", rest_s=2.0)
    baselines = {"same": opt_law, **baseline_laws(path, None, DURATION_S)}
    out = baseline_comparison(path, tray, constants, limits, ver, baselines)
    same = out["baselines"]["same"]
    np.testing.assert_allclose(same["gamma_percent"], 0.0, atol=1e-9)
    trap = out["baselines"]["modified_trapezoid"]
    assert len(trap["gamma_percent"]) == 2
    for nopt, opt, gamma in zip(trap["eta_max_m"], out["optimized_eta_max_m"], trap["gamma_percent"]):
        assert gamma == pytest.approx(100.0 * (nopt - opt) / nopt, rel=1e-12)
        assert nopt > 0
    assert trap["t_end_s"] == pytest.approx(DURATION_S)
