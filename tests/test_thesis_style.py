"""The thesis-style baseline OCP solves a small case and returns a rest-to-rest law."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository's bench/ package

from bench.thesis_style import solve_thesis_style  # noqa: E402
from sloshplan.pipeline.batch import semicircle_control_points_m  # noqa: E402
from sloshplan.stages import slosh  # noqa: E402
from sloshplan.stages.artifacts import (GeometricPath, PathMotion, RobotPath, SloshLimits,  # noqa: E402
                                        TrayLayout)

REST_TOL = 1e-6  # s(T) = 1, sd(T) = sdd(T) = 0 (equality constraints, IPOPT tol 1e-8)
NODE_OVERSHOOT = 1.05  # node-only constraints: continuous peaks may exceed the limit slightly
ETA_LIMIT_M = 0.02
N_SMALL = 40


@pytest.fixture(scope="module")
def small_case():
    knots, ctrl = semicircle_control_points_m(0.15, 0.0)  # a horizontal half circle, 0.47 m
    path = GeometricPath(knots=knots, control_points_m=ctrl, degree=4, theta_start_rad=0.0,
                         theta_end_rad=math.pi / 2)
    tray = TrayLayout(np.array([[0.0, 0.0]]))
    constants = slosh.container_constants(0.049, 0.08)
    limits = SloshLimits(ETA_LIMIT_M)
    res = solve_thesis_style(path, tray, constants, limits, model="NL", n_intervals=N_SMALL)
    return path, tray, constants, limits, res


pytestmark = pytest.mark.slow  # the plain MX formulation takes 5-25 s here


def test_small_case_solves_rest_to_rest(small_case):
    path, tray, constants, limits, res = small_case
    assert res["success"], res["status"]
    assert res["status"] == "Solve_Succeeded"
    assert res["iterations"] > 0 and res["solve_time_s"] > 0
    law = res["law"]
    assert law.t_end_s == pytest.approx(res["t_end_s"])
    assert 0.1 < law.t_end_s < 5.0
    assert abs(float(law.evaluate(0.0))) < REST_TOL
    assert float(law.evaluate(law.t_end_s)) == pytest.approx(1.0, abs=REST_TOL)
    for order in (1, 2):
        assert abs(float(law.evaluate(0.0, order))) < REST_TOL
        assert abs(float(law.evaluate(law.t_end_s, order))) < REST_TOL
    sd = law.evaluate(np.linspace(0.0, law.t_end_s, 2001), 1)
    assert np.min(sd) > -1e-6


def test_small_case_respects_the_limit_in_simulation(small_case):
    path, tray, constants, limits, res = small_case
    motion = PathMotion(path, res["law"])
    model = slosh.get_model("NL")

    def rhs(t, z):
        st = motion.state(np.array([t]))
        ax, ay, az = slosh.container_acceleration(0.0, 0.0, st.rdd_m_s2[0], st.theta_rad[0],
                                                  st.thd_rad_s[0], st.thdd_rad_s2[0])
        return slosh.state_derivative(model, constants, z, ax, ay, az, st.theta_rad[0],
                                      st.thd_rad_s[0], st.thdd_rad_s2[0])

    t_end = motion.t_end_s
    sol = solve_ivp(rhs, (0.0, t_end + 2.0), np.zeros(4), max_step=2e-3, rtol=1e-9, atol=1e-12)
    eta = slosh.sloshing_height(model, constants, sol.y[0], sol.y[1], 0.0)
    during = sol.t <= t_end
    assert np.max(eta[during]) <= NODE_OVERSHOOT * limits.eta_limit_m
    assert np.max(eta[~during]) <= NODE_OVERSHOOT * limits.residual_limit_m
    # The limit binds: the optimum uses (most of) the allowed sloshing.
    assert np.max(eta[during]) > 0.8 * limits.eta_limit_m


def test_joint_velocity_limit_binds():
    """With q'(s) = 2 rad and qd_max = 1 rad/s, sd <= 0.5 1/s at every node, so T >= 2 s."""
    knots, ctrl = semicircle_control_points_m(0.15, 0.0)
    path = GeometricPath(knots=knots, control_points_m=ctrl, degree=4, theta_start_rad=0.0, theta_end_rad=0.0)
    s = np.linspace(0.0, 1.0, 11)
    rp = RobotPath(s=s, q_rad=2.0 * s[:, None], dq_ds_rad=np.full((11, 1), 2.0), d2q_ds2_rad=np.zeros((11, 1)),
                   joint_names=("j1",), q_min_rad=[-10.0], q_max_rad=[10.0], qd_max_rad_s=[1.0])
    res = solve_thesis_style(path, TrayLayout(np.array([[0.0, 0.0]])), slosh.container_constants(0.049, 0.08),
                             SloshLimits(0.2), model="Lp", robot_path=rp, n_intervals=30)
    assert res["success"], res["status"]
    law = res["law"]
    t_nodes = np.linspace(0.0, law.t_end_s, 31)
    assert np.max(2.0 * law.evaluate(t_nodes, 1)) <= 1.0 + 1e-6
    assert law.t_end_s >= 2.0 - 1e-6
    assert np.max(2.0 * law.evaluate(t_nodes, 1)) > 0.99  # the limit is active
