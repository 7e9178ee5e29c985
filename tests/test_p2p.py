"""Point-to-point planning through waypoints (thesis ch. 4.2): closed form, the motion artifact,
the OCP against the continuous check, and the gain over the assigned path."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from sloshplan.stages import slosh
from sloshplan.stages.artifacts import GeometricPath, PathMotion, SloshLimits, TrayLayout
from sloshplan.stages.laws import initial_law
from sloshplan.stages.p2p import (JerkMotion, PointToPointOptions, bang_bang_time_s, build_point_to_point,
                                  plan_point_to_point, solve_point_to_point)
from sloshplan.stages.path import clamped_uniform_knots
from sloshplan.stages.verify import simulate

SCENES = Path(__file__).resolve().parents[1] / "data" / "scenes"
BANG_BANG_REL = 1e-6  # jerk-bound-only optimum vs (32 d / J)^(1/3)
CHAIN_REL = 1e-6  # the motion's derivatives vs central differences of itself
OCP_VS_CONTINUOUS_REL = 0.02  # node heights of the OCP's RK4 vs the dense simulation
WAYPOINT_TOL_M = 1e-9


def straight_start(length_m: float = 0.2) -> PathMotion:
    cps = np.array([[0.0, 0.0, 0.0], [length_m / 2, 0.0, 0.0], [length_m, 0.0, 0.0]])
    return PathMotion(GeometricPath(clamped_uniform_knots(3, 2), cps, 2, 0.0, 0.0), initial_law("poly5", 1.0))


@pytest.fixture(scope="module")
def trajectory_1a():
    """Trajectory 1A (4 containers, L_p): its assigned-path plan and the waypoint at s = 0.5."""
    from sloshplan.pipeline.run import container_constants_of, run
    from sloshplan.pipeline.scene import load_scene

    scene = load_scene(SCENES / "trajectory_1a_4.yaml")
    res = run(scene, until="refine")
    path = res.path
    points = path.position_m(np.array([0.0, 0.5, 1.0]))
    theta = (path.theta_start_rad, path.theta_start_rad + path.dtheta_ds_rad)
    return scene, PathMotion(path, res.refinement.law), points, theta, container_constants_of(scene)


def test_straight_move_is_the_jerk_bang_bang():
    """Sloshing far from its limit, a 0.2 m line with its midpoint as waypoint: the optimum is
    the rest-to-rest time under the jerk bound alone, passing the midpoint at half time."""
    tray, c = TrayLayout.row(1, 0.09), slosh.container_constants(0.035, 0.040)
    opts = PointToPointOptions(model="L", verify_model="L", n_per_phase=20, jerk_weight_r=1e-12,
                               jerk_weight_theta=1e-12)
    points = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.2, 0.0, 0.0]])
    res = plan_point_to_point(points, (0.0, 0.0), tray, c, SloshLimits(1.0), opts, start=straight_start())
    expected = bang_bang_time_s(0.2, opts.jerk_max_m_s3)
    assert res.motion.t_end_s == pytest.approx(expected, rel=BANG_BANG_REL)
    legs = res.motion.diagnostics["leg_durations_s"]
    assert legs[0] == pytest.approx(legs[1], rel=1e-6)
    assert res.verification.passed


def test_jerk_motion_chain_is_consistent():
    """Positions, velocities and accelerations of the artifact are each other's derivatives,
    meet the nodes, and hold still outside [0, t_end]."""
    rng = np.random.default_rng(5)
    m = 6
    t_nodes = np.concatenate([[0.0], np.cumsum(rng.uniform(0.1, 0.3, m))])
    jerk = rng.normal(size=(m, 4))
    kin = np.zeros((m + 1, 12))
    for i in range(m):  # integrate the exact cubic node to node
        h = t_nodes[i + 1] - t_nodes[i]
        for p0, j in ((0, slice(0, 3)), (9, slice(3, 4))):
            n = 3 if p0 == 0 else 1
            r, v, a = kin[i, p0:p0 + n], kin[i, p0 + n:p0 + 2 * n], kin[i, p0 + 2 * n:p0 + 3 * n]
            u = jerk[i, j]
            kin[i + 1, p0:p0 + n] = r + v * h + a * h**2 / 2 + u * h**3 / 6
            kin[i + 1, p0 + n:p0 + 2 * n] = v + a * h + u * h**2 / 2
            kin[i + 1, p0 + 2 * n:p0 + 3 * n] = a + u * h
    motion = JerkMotion(t_nodes, kin, jerk)
    at_nodes = motion.state(t_nodes)
    np.testing.assert_allclose(at_nodes.r_m, kin[:, 0:3], atol=1e-12)
    np.testing.assert_allclose(at_nodes.thdd_rad_s2, kin[:, 11], atol=1e-12)
    t = np.linspace(0.05, motion.t_end_s - 0.05, 41)
    dt = 1e-6
    lo, hi = motion.state(t - dt), motion.state(t + dt)
    mid = motion.state(t)
    scale = np.max(np.abs(mid.rdd_m_s2)) + 1.0
    np.testing.assert_allclose((hi.r_m - lo.r_m) / (2 * dt), mid.rd_m_s, atol=CHAIN_REL * scale * 10)
    np.testing.assert_allclose((hi.rd_m_s - lo.rd_m_s) / (2 * dt), mid.rdd_m_s2, atol=CHAIN_REL * scale * 10)
    np.testing.assert_allclose((hi.thd_rad_s - lo.thd_rad_s) / (2 * dt), mid.thdd_rad_s2, atol=CHAIN_REL * scale * 10)
    outside = motion.state(np.array([-1.0, motion.t_end_s + 1.0]))
    np.testing.assert_allclose(outside.r_m, kin[[0, -1], 0:3], atol=1e-12)
    assert np.all(outside.rd_m_s == 0) and np.all(outside.rdd_m_s2 == 0) and np.all(outside.thd_rad_s == 0)


def test_shorter_than_the_assigned_path_with_its_own_jerk_envelope(trajectory_1a):
    """Given the assigned-path plan's own Cartesian jerk as the bound (so that plan is a feasible
    start), shaping the path through the same waypoint is faster, and the check of all four
    containers passes."""
    scene, start, points, theta, c = trajectory_1a
    t = np.linspace(0.0, start.t_end_s, 4001)
    st = start.state(t)
    jerk_r = float(np.max(np.abs(np.diff(st.rdd_m_s2, axis=0) / np.diff(t)[:, None])))
    jerk_th = float(np.max(np.abs(np.diff(st.thdd_rad_s2) / np.diff(t))))
    lim = scene.limits
    opts = PointToPointOptions(model=scene.optimizer.model, verify_model=scene.slosh.verify_model, n_per_phase=75,
                               jerk_max_m_s3=jerk_r, jerk_max_rad_s3=jerk_th, tray_velocity_m_s=lim.tray_velocity_m_s,
                               tray_acceleration_m_s2=lim.tray_acceleration_m_s2)
    res = plan_point_to_point(points, theta, scene.tray_layout(), c, scene.slosh_limits(), opts, start=start)
    assert res.verification.passed and len(res.verification.containers) == 4
    assert res.motion.t_end_s < 0.95 * start.t_end_s  # measured: 1.846 s against 2.219 s
    t_wp = res.motion.waypoint_times_s()
    np.testing.assert_allclose(res.motion.state(t_wp).r_m, points[1:], atol=WAYPOINT_TOL_M)
    end = res.motion.state(np.array([res.motion.t_end_s]))
    assert end.theta_rad[0] == pytest.approx(theta[1], abs=1e-9)
    fine = res.motion.state(np.linspace(0.0, res.motion.t_end_s, 2001))
    assert np.max(np.linalg.norm(fine.rd_m_s, axis=1)) <= lim.tray_velocity_m_s * 1.01


def test_ocp_node_heights_agree_with_dense_simulation(trajectory_1a):
    """The OCP's own RK4 sloshing states at the nodes against the checker's simulation."""
    scene, start, points, theta, c = trajectory_1a
    opts = PointToPointOptions(model="NL", verify_model="NL", n_per_phase=75)
    problem = build_point_to_point(points, theta, scene.tray_layout(), c, scene.slosh_limits(), opts)
    motion, optimum = solve_point_to_point(problem, start, eta_scale=0.995)
    T, X, U, _ = problem.layout.unpack(np.array(optimum.w))
    np.testing.assert_allclose(np.cumsum(T), motion.waypoint_times_s(), rtol=1e-12)
    assert U.shape == (4, problem.n_intervals)
    model = slosh.get_model("NL")
    sim = simulate(motion, scene.tray_layout(), c, model="NL", rest_s=0.5)
    for col, container in enumerate(problem.constrained):
        x, y = X[12 + 4 * col] * problem.rho_ref_m, X[13 + 4 * col] * problem.rho_ref_m
        eta_ocp = slosh.height_gain(model, c) * np.hypot(x, y)
        eta_sim = np.interp(motion.t_nodes_s, sim.t_s, sim.eta_m[:, container])
        assert np.max(np.abs(eta_ocp - eta_sim)) <= OCP_VS_CONTINUOUS_REL * scene.slosh.eta_limit_m


RESUMED_T_REL = 1e-6  # a resumed tightening solve against the same solve from the bare vector


@pytest.mark.parametrize("eta_scale", [0.98, 0.95])
def test_a_tightening_round_resumed_from_the_optimum_and_its_multipliers(trajectory_1a, eta_scale):
    """A round that tightens the limit starts from the last optimum: with its multipliers (the
    resume solver) it reaches the plan the bare vector reaches, in fewer iterations (measured at
    30 intervals a leg: 8 against 12 at 0.98, 6 against 13 at 0.95)."""
    scene, start, points, theta, c = trajectory_1a
    opts = PointToPointOptions(model=scene.optimizer.model, verify_model=scene.slosh.verify_model, n_per_phase=30)
    problem = build_point_to_point(points, theta, scene.tray_layout(), c, scene.slosh_limits(), opts)
    first, optimum = solve_point_to_point(problem, start, eta_scale=0.995)
    resumed, _ = solve_point_to_point(problem, optimum, eta_scale=eta_scale)
    plain, _ = solve_point_to_point(problem, np.array(optimum.w), eta_scale=eta_scale)
    assert resumed.t_end_s == pytest.approx(plain.t_end_s, rel=RESUMED_T_REL)
    assert resumed.t_end_s > first.t_end_s
    assert resumed.diagnostics["iterations"] < plain.diagnostics["iterations"]


@pytest.mark.slow
def test_a_failed_check_tightens_the_limit(trajectory_1a):
    """Planned with NL, checked against the envelope of NL and L_p (vortex included): the first
    plan fails, the next round plans under a tighter limit and passes."""
    scene, start, points, theta, c = trajectory_1a
    opts = PointToPointOptions(model="NL", verify_model="envelope", n_per_phase=75)
    res = plan_point_to_point(points, theta, scene.tray_layout(), c, scene.slosh_limits(), opts, start=start)
    assert res.rounds >= 2 and not res.history[0]["passed"] and res.verification.passed
    assert res.history[1]["eta_scale"] < res.history[0]["eta_scale"]
    assert res.history[-1]["t_end_s"] > res.history[0]["t_end_s"]
    assert [h["start"] for h in res.history[:2]] == ["start motion", "round 1 optimum"]


def test_bad_waypoints_and_options_are_refused():
    tray, c = TrayLayout.row(1, 0.09), slosh.container_constants(0.035, 0.040)
    with pytest.raises(ValueError, match="waypoints_m"):
        build_point_to_point(np.zeros((1, 3)), (0.0, 0.0), tray, c, SloshLimits(0.015), PointToPointOptions())
    with pytest.raises(ValueError, match="NL, Lp, L, NLp"):
        PointToPointOptions(model="Lvd")


@pytest.mark.slow
def test_an_lp_plan_failing_the_nl_check_is_replanned_with_nl():
    """Trajectory 1A, 6 containers: the L_p plan breaks the NL limit (the tray turns faster than
    L_p can feel); the next round plans with NL from it and passes, shorter than tightening L_p."""
    from sloshplan.pipeline.run import container_constants_of, run
    from sloshplan.pipeline.scene import load_scene

    scene = load_scene(SCENES / "trajectory_1a_6.yaml")
    res = run(scene, until="refine")
    path = res.path
    points = path.position_m(np.array([0.0, 0.5, 1.0]))
    theta = (path.theta_start_rad, path.theta_start_rad + path.dtheta_ds_rad)
    start = PathMotion(path, res.refinement.law)
    lim = scene.limits
    opts = PointToPointOptions(model="Lp", verify_model="NL", n_per_phase=75, tray_velocity_m_s=lim.tray_velocity_m_s,
                               tray_acceleration_m_s2=lim.tray_acceleration_m_s2)
    args = (points, theta, scene.tray_layout(), container_constants_of(scene), scene.slosh_limits())
    switched = plan_point_to_point(*args, opts, start=start)
    assert [h["model"] for h in switched.history][:2] == ["Lp", "NL"] and not switched.history[0]["passed"]
    assert switched.verification.passed
    tightened = plan_point_to_point(*args, replace(opts, switch_to_verify_model=False), start=start)
    assert all(h["model"] == "Lp" for h in tightened.history) and tightened.verification.passed
    assert switched.motion.t_end_s < tightened.motion.t_end_s


@pytest.mark.slow
def test_way_volumes_are_no_slower_and_are_kept(trajectory_1a):
    """A 5 cm way-volume around the waypoint (thesis sec. 4.3): the leg ends inside it, the plan
    is no longer than through the exact point, and a vanishing volume gives the waypoint's plan."""
    scene, start, points, theta, c = trajectory_1a
    lim = scene.limits
    opts = PointToPointOptions(model="NL", verify_model="NL", n_per_phase=75, tray_velocity_m_s=lim.tray_velocity_m_s,
                               tray_acceleration_m_s2=lim.tray_acceleration_m_s2)
    args = (points, theta, scene.tray_layout(), c, scene.slosh_limits(), opts)
    exact = plan_point_to_point(*args, start=start)
    volume = plan_point_to_point(*args, start=start, volume_radii_m=[0.05])
    tiny = plan_point_to_point(*args, start=start, volume_radii_m=[1e-5])
    assert volume.verification.passed and exact.verification.passed
    assert volume.motion.t_end_s <= exact.motion.t_end_s * (1 + 1e-6)
    passed_at = volume.motion.state(volume.motion.waypoint_times_s()[:1]).r_m[0]
    assert np.linalg.norm(passed_at - points[1]) <= 0.05 * (1 + 1e-6)
    assert tiny.motion.t_end_s == pytest.approx(exact.motion.t_end_s, rel=1e-3)
    with pytest.raises(ValueError, match="volume_radii_m"):
        build_point_to_point(*args, volume_radii_m=[0.05, 0.1])
