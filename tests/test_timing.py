"""Timing stage (toppra): closed forms on straight lines, joint limits on the Comau arc, errors."""

from __future__ import annotations

import numpy as np
import pytest

from sloshplan.errors import InfeasibleError
from sloshplan.robot import load_robot
from sloshplan.stages import timing
from sloshplan.stages.joints import follow_path
from sloshplan.stages.path import MotionSpec, build_path
from sloshplan.stages.timing import TimingLimits, time_optimal

#: toppra's piecewise-constant path acceleration is exact for bang-bang on a straight line when
#: the switch falls on a grid point; the trapezoid's switches do not, so allow one grid interval.
CLOSED_FORM_RTOL = 1e-3
#: Joint velocity between the velocity-bound sub-samples (see stages/timing.py).
JOINT_VEL_DENSE_RTOL = 1e-3
TRAY_ACC_RTOL = 1e-6
LAW_CONTINUITY_TOL = 1e-9

ARC_CTRL = np.array([
    [0.150800, 0.309971, 0.455164, 0.570504, 0.644680, 0.670415, 0.645185, 0.571466, 0.456487, 0.311525, 0.150800],
    [-0.600000, -0.571156, -0.486296, -0.353739, -0.186487, -0.000943, 0.184692, 0.352213, 0.485188, 0.570576, 0.600000],
    [1.217600, 1.309497, 1.393324, 1.459916, 1.502742, 1.517600, 1.503033, 1.460471, 1.394088, 1.310395, 1.217600]]).T
ARC_SEED = np.array([1.319143, -0.329823, -2.086285, 0.0, -1.756462, 1.822449])


def line(length_m: float, direction=(0.6, 0.8, 0.0)):
    end = length_m * np.asarray(direction) / np.linalg.norm(direction)
    return build_path(MotionSpec("path", control_points_m=np.array([[0.1, 0.2, 0.3], [0.1, 0.2, 0.3] + end])))


@pytest.mark.parametrize("length_m,acc", [(1.2, 3.0), (1e-4, 20.0), (50.0, 2.0)])
def test_straight_line_acceleration_only(length_m, acc):
    law = time_optimal(line(length_m), None, TimingLimits(tray_acceleration_m_s2=acc))
    assert law.t_end_s == pytest.approx(2.0 * np.sqrt(length_m / acc), rel=CLOSED_FORM_RTOL)
    assert law.source == "toppra" and law.diagnostics["binding_constraint"] == "tray acceleration"


def test_straight_line_trapezoid():
    L, a, v = 1.2, 3.0, 1.0
    law = time_optimal(line(L), None, TimingLimits(tray_velocity_m_s=v, tray_acceleration_m_s2=a))
    assert law.t_end_s == pytest.approx(L / v + v / a, rel=CLOSED_FORM_RTOL)
    t = np.linspace(0, law.t_end_s, 4001)
    speed = L * law.evaluate(t, 1)
    assert speed.max() <= v * (1 + 1e-9)
    assert np.max(np.abs(L * law.evaluate(t, 2))) <= a * (1 + TRAY_ACC_RTOL)


def test_law_is_rest_to_rest_and_continuous():
    law = time_optimal(line(1.0), None, TimingLimits(tray_acceleration_m_s2=2.0, tray_velocity_m_s=0.8))
    assert law.evaluate(0.0) == 0.0 and law.evaluate(law.t_end_s) == pytest.approx(1.0, abs=1e-12)
    assert law.evaluate(0.0, 1) == 0.0 and law.evaluate(law.t_end_s, 1) == pytest.approx(0.0, abs=1e-12)
    b = law.breaks_s[1:-1]
    for order in (0, 1):
        left = law.evaluate(b - 1e-12, order)
        right = law.evaluate(b + 1e-12, order)
        assert np.max(np.abs(left - right)) <= LAW_CONTINUITY_TOL * 1e3
    assert np.all(np.diff(law.evaluate(np.linspace(0, law.t_end_s, 500))) >= 0)


def test_yaw_only_limits():
    turn = build_path(MotionSpec("path", control_points_m=np.array([[0.0, 0, 0]] * 2), theta_end_rad=np.pi))
    law = time_optimal(turn, None, TimingLimits(yaw_acceleration_rad_s2=4.0))
    assert law.t_end_s == pytest.approx(2.0 * np.sqrt(np.pi / 4.0), rel=CLOSED_FORM_RTOL)


@pytest.fixture(scope="module")
def arc():
    robot = load_robot("comau-smartsix", tool_xyz_m=(0.0, 0.0, 0.108))
    path = build_path(MotionSpec("path", control_points_m=ARC_CTRL, theta_end_rad=np.pi))
    return robot, path, follow_path(path, robot, q_seed_rad=ARC_SEED)


def test_joint_velocity_limits_hold_on_a_dense_grid(arc):
    robot, path, rpath = arc
    law = time_optimal(path, rpath, TimingLimits())
    assert law.diagnostics["binding_constraint"] == "joint velocity"
    dense = follow_path(path, robot, q_seed_rad=ARC_SEED, n_samples=1601)  # exact q'(s) there
    t = np.linspace(0, law.t_end_s, 200001)
    s_t, sd_t = law.evaluate(t), law.evaluate(t, 1)
    sd = np.sqrt(np.interp(dense.s, s_t, sd_t**2))
    ratio = np.abs(dense.dq_ds_rad) * sd[:, None] / robot.qd_max_rad_s
    assert ratio.max() <= 1.0 + JOINT_VEL_DENSE_RTOL
    assert ratio.max() >= 0.999  # and the limit is actually reached (time-optimal)
    # tray limits only slow it down
    law2 = time_optimal(path, rpath, TimingLimits(3.0, 2.0, 10.0, 100.0))
    assert law2.t_end_s > law.t_end_s


def test_joint_acceleration_limits(arc):
    robot, path, rpath = arc
    qdd = np.full(6, 10.0)
    limited = type(rpath)(s=rpath.s, q_rad=rpath.q_rad, dq_ds_rad=rpath.dq_ds_rad, d2q_ds2_rad=rpath.d2q_ds2_rad,
                          joint_names=rpath.joint_names, q_min_rad=rpath.q_min_rad, q_max_rad=rpath.q_max_rad,
                          qd_max_rad_s=rpath.qd_max_rad_s, qdd_max_rad_s2=qdd)
    law = time_optimal(path, limited, TimingLimits())
    s = np.asarray(law.diagnostics["s_grid"])
    x = np.asarray(law.diagnostics["sd_grid"]) ** 2
    u = np.diff(x) / (2 * np.diff(s))
    for u_i, i in ((u, slice(0, -1)), (u, slice(1, None))):  # both sides of each grid interval
        acc = rpath.dq_ds_rad[i] * u_i[:, None] + rpath.d2q_ds2_rad[i] * x[i][:, None]
        assert np.max(np.abs(acc) / qdd) <= 1.0 + 1e-6
    assert law.t_end_s > time_optimal(path, rpath, TimingLimits()).t_end_s


def test_failure_names_the_constraint(monkeypatch):
    real = timing._solve

    def fake(path, robot_path, bounds, grid, scale):  # toppra "fails" whenever yaw rate is present
        if any(b.name == "yaw rate" for b in bounds):
            return None, "FailUncontrollable"
        return real(path, robot_path, bounds, grid, scale)

    monkeypatch.setattr(timing, "_solve", fake)
    p = build_path(MotionSpec("path", control_points_m=np.array([[0, 0, 0], [1.0, 0, 0]]), theta_end_rad=1.0))
    with pytest.raises(InfeasibleError) as info:
        time_optimal(p, None, TimingLimits(1.0, 2.0, 1.0, 5.0))
    assert info.value.constraint == "yaw rate" and "yaw rate" in info.value.one_line()


def test_no_bound_at_all_is_an_error():
    with pytest.raises(InfeasibleError) as info:
        time_optimal(line(1.0), None, TimingLimits())
    assert info.value.constraint == "limits"


TOPPRA_WITHOUT_PYPLOT = """
import sys
from sloshplan.stages.timing import import_toppra, time_optimal, TimingLimits
from sloshplan.stages.path import MotionSpec, build_path
import numpy as np
import_toppra()
assert "toppra" in sys.modules, "toppra not imported"
assert "matplotlib.pyplot" not in sys.modules, "pyplot loaded by toppra's import"
path = build_path(MotionSpec("path", control_points_m=np.array([[0.0, 0.0, 0.0], [0.3, 0.4, 0.0]])))
law = time_optimal(path, None, TimingLimits(tray_acceleration_m_s2=3.0))
assert "matplotlib.pyplot" not in sys.modules, "pyplot loaded by a timing solve"
import matplotlib.pyplot as plt
import toppra.algorithm.algorithm as algorithm
assert type(plt).__name__ == "module" and plt.figure is algorithm.plt.figure
print("ok", law.t_end_s)
"""


def test_toppra_is_imported_without_pyplot_and_its_plt_still_works():
    """In a fresh interpreter (pyplot is loaded elsewhere in the suite): the timing stage imports
    toppra and solves without loading matplotlib.pyplot; a later `import matplotlib.pyplot` gets
    the real module, and toppra's own `plt` reaches it."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", TOPPRA_WITHOUT_PYPLOT], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.startswith("ok ")
