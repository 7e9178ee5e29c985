"""stages.refine.joints_to_bound: the path OCP leaves out the velocity rows of joints whose speed the
tray's speed and yaw-rate rows already hold under their limits; the optimum stays the same."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from sloshplan.stages import slosh
from sloshplan.stages.artifacts import GeometricPath, RobotPath, SloshLimits, TrayLayout
from sloshplan.stages.laws import initial_law
from sloshplan.stages.ocp.pieces import Series
from sloshplan.stages.ocp.path_problem import KINEMATIC_MARGIN
from sloshplan.stages.path import clamped_uniform_knots
from sloshplan.stages.refine import (IMPLIED_JOINT_RATIO, RefineOptions, WarmStart, build_refinement,
                                     joints_to_bound, replan_options, solve_refinement)

LENGTH_M = 0.5
SAME_OPTIMUM_REL = 1e-6  # the same NLP optimum, solved twice to tolerance 1e-8 (IPOPT)
ROW_TOL = 1e-6  # a joint row at the solution's nodes, as a fraction of its margined limit
ACTIVE_TOL = 1e-3  # the binding joint's row is active at the optimum (the test means something)
# Joint speed per unit s (rad): with |r'| = 0.5 m and 0.5 m/s the tray row allows sd <= 1 /s,
# so these are the joints' ratios (limit 1 rad/s): joints 1, 2 and 3 stay (above 0.9).
DQ_DS_RAD = np.array([0.5, 0.95, 1.5, -2.0, 0.0, 0.89])


def straight_path(theta_end_rad: float = 0.0) -> GeometricPath:
    """r(s) = (0.5 s, 0, 0) m exactly: a cubic B-spline with its control points at the Greville
    abscissae (linear precision)."""
    n, k = 6, 3
    knots = clamped_uniform_knots(n, k)
    greville = np.array([knots[i + 1:i + 1 + k].mean() for i in range(n)])
    cps = np.column_stack([LENGTH_M * greville, np.zeros(n), np.zeros(n)])
    return GeometricPath(knots, cps, k, 0.0, theta_end_rad)


def linear_joint_path(dq_ds: np.ndarray, qd_max: np.ndarray, qdd_max: np.ndarray | None = None) -> RobotPath:
    s = np.linspace(0.0, 1.0, 41)
    nj = dq_ds.size
    return RobotPath(s=s, q_rad=np.outer(s, dq_ds), dq_ds_rad=np.tile(dq_ds, (s.size, 1)),
                     d2q_ds2_rad=np.zeros((s.size, nj)), joint_names=tuple(f"j{i}" for i in range(nj)),
                     q_min_rad=np.full(nj, -3.0), q_max_rad=np.full(nj, 3.0), qd_max_rad_s=qd_max,
                     qdd_max_rad_s2=qdd_max)


def test_joints_whose_speed_the_tray_rows_bound_are_left_out():
    """Closed form: ratio_j = |q'_j| min(v / |r'|, w / |theta'|) / qd_max_j, kept above 0.9."""
    assert IMPLIED_JOINT_RATIO == 0.9
    rp = linear_joint_path(DQ_DS_RAD, np.ones(6))
    speed_only = RefineOptions(tray_velocity_m_s=0.5)
    assert joints_to_bound(straight_path(), rp, speed_only) == (1, 2, 3)
    # a quarter turn at pi/4 rad/s: sd <= 0.5 /s, the ratios halve (joint 3: exactly 1.0, kept)
    turning = replace(speed_only, yaw_rate_rad_s=np.pi / 4)
    assert joints_to_bound(straight_path(np.pi / 2), rp, turning) == (3,)
    # the same turn without a yaw-rate limit: the turn bounds nothing
    assert joints_to_bound(straight_path(np.pi / 2), rp, speed_only) == (1, 2, 3)
    # twice the joint limits: only joint 3 (ratio 1.0) is above 0.9
    assert joints_to_bound(straight_path(), linear_joint_path(DQ_DS_RAD, np.full(6, 2.0)), speed_only) == (3,)
    # no tray limit bounds sd: every joint
    assert joints_to_bound(straight_path(), rp, RefineOptions()) == tuple(range(6))
    # acceleration limits read all of q'(s): every joint
    with_accel = linear_joint_path(DQ_DS_RAD, np.ones(6), np.full(6, 10.0))
    assert joints_to_bound(straight_path(), with_accel, speed_only) == tuple(range(6))
    # joints the options name stay (a re-plan keeps its previous plan's)
    assert joints_to_bound(straight_path(), rp, replace(speed_only, bound_joints=(0, 5))) == (0, 1, 2, 3, 5)


def test_a_replan_keeps_its_previous_plans_joint_rows():
    """replan_options: the previous plan's joints join those the new path needs."""
    warm = WarmStart(np.zeros(3), "NL", joints=(0, 4))
    opts = replan_options(RefineOptions(tray_velocity_m_s=0.5, bound_joints=(2,)), warm)
    assert opts.bound_joints == (0, 2, 4)
    assert joints_to_bound(straight_path(), linear_joint_path(DQ_DS_RAD, np.ones(6)), opts) == (0, 1, 2, 3, 4)


def test_the_optimum_without_the_implied_rows_is_the_optimum_with_them():
    """One joint limits the motion (its row active), the others are implied by the tray's speed
    limit: the OCP without their rows ends at the same t_end, and at its nodes every joint,
    left out or not, is within its margined limit."""
    tray, c = TrayLayout.row(2, 0.09), slosh.container_constants(0.035, 0.040)
    dq_ds = np.array([1.2, 0.4, -0.3, 0.0, 0.2, 0.1])
    rp = linear_joint_path(dq_ds, np.array([0.5, 1.0, 1.0, 1.0, 1.0, 1.0]))  # ratios 1.2, 0.2, 0.15, 0, 0.1, 0.05
    opts = RefineOptions(model="NL", n_intervals=16, jit="off", tray_velocity_m_s=0.25)
    laws, problems = {}, {}
    for name, o in (("all rows", replace(opts, bound_joints=tuple(range(6)))), ("implied left out", opts)):
        problems[name] = build_refinement(straight_path(), rp, tray, c, SloshLimits(0.015), o)
        laws[name] = solve_refinement(problems[name], initial_law("poly5", 4.0))
    assert problems["all rows"].compiled.shape.n_joints == 6
    assert problems["implied left out"].compiled.shape.n_joints == 1
    assert problems["implied left out"].data.joints == (0,)
    assert laws["implied left out"].t_end_s == pytest.approx(laws["all rows"].t_end_s, rel=SAME_OPTIMUM_REL)
    law = laws["implied left out"]
    t = np.linspace(0.0, law.t_end_s, 17)
    ratio = np.abs(dq_ds)[None, :] * law.evaluate(t, 1)[:, None] / (KINEMATIC_MARGIN * rp.qd_max_rad_s)
    assert ratio.max() <= 1.0 + ROW_TOL
    assert ratio[:, 0].max() == pytest.approx(1.0, abs=ACTIVE_TOL)


def test_the_bench_compares_both_variants_on_a_robot_scene():
    """bench/joint_rows.py on ur5_waypoints, one repeat: both variants verified, the same t_end,
    fewer joints kept, and its table row."""
    root = str(Path(__file__).resolve().parents[1])
    if root not in sys.path:  # bench/ is a folder of the repository, not an installed package
        sys.path.insert(0, root)
    from bench import joint_rows

    rows = joint_rows.plans(("ur5_waypoints",), repeats=1)
    every, needed = rows[0]["every joint"][0], rows[0]["needed joints"][0]
    assert every["joint_rows"] == list(range(6)) and 0 < len(needed["joint_rows"]) < 6
    assert every["passed"] and needed["passed"]
    assert needed["t_end_s"] == pytest.approx(every["t_end_s"], rel=SAME_OPTIMUM_REL)
    assert f"| ur5_waypoints | {needed['joint_rows']} |" in joint_rows.markdown(rows, [])


def test_the_ocp_joint_splines_go_through_at_most_joint_series_max_samples_of_the_ik():
    """motion.path_samples 100000 built a 12 GB symbolic problem (every node's joint rows sum over
    every breakpoint): the OCP reads every k-th sample, both ends kept, and all up to the maximum."""
    from sloshplan.stages.refine import JOINT_SERIES_MAX_SAMPLES, joint_series_samples, scene_data

    assert JOINT_SERIES_MAX_SAMPLES >= 2 * 201 - 1  # the default path_samples keeps every sample, twice over
    np.testing.assert_array_equal(joint_series_samples(201), np.arange(201))
    for n in (JOINT_SERIES_MAX_SAMPLES + 1, 1000, 100_000):
        rows = joint_series_samples(n)
        assert rows[0] == 0 and rows[-1] == n - 1 and np.all(np.diff(rows) > 0)
        assert rows.size <= JOINT_SERIES_MAX_SAMPLES and np.max(np.diff(rows)) <= 2 * n / JOINT_SERIES_MAX_SAMPLES
    s = np.linspace(0.0, 1.0, 20_001)
    dq = np.column_stack([np.sin(3.0 * s), np.cos(2.0 * s)])
    rp = RobotPath(s=s, q_rad=np.zeros((s.size, 2)), dq_ds_rad=dq, d2q_ds2_rad=np.zeros((s.size, 2)),
                   joint_names=("j0", "j1"), q_min_rad=np.full(2, -3.0), q_max_rad=np.full(2, 3.0),
                   qd_max_rad_s=np.ones(2), qdd_max_rad_s2=None)
    tray, c = TrayLayout.row(1, 0.1), slosh.container_constants(0.035, 0.04)
    data = scene_data(straight_path(), rp, tray, c, SloshLimits(0.015), RefineOptions(), (0,), "ipopt")
    assert data.shape.dq_series.n_breaks <= JOINT_SERIES_MAX_SAMPLES
    series = Series.from_samples(s[joint_series_samples(s.size)], dq[joint_series_samples(s.size)])
    probe = np.linspace(0.0, 1.0, 997)
    exact = np.column_stack([np.sin(3.0 * probe), np.cos(2.0 * probe)])
    np.testing.assert_allclose(series.evaluate(probe), exact, atol=1e-9)  # the same function, coarser grid
