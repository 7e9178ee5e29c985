"""The sloshing OCP stage: bounds, monotonicity, verification, failures, and its internals."""

from __future__ import annotations

from dataclasses import replace

import casadi as ca
import numpy as np
import pytest

from sloshplan.errors import SolverError
from sloshplan.stages import slosh
from sloshplan.stages.artifacts import GeometricPath, PathMotion, SloshLimits, TrayLayout
from sloshplan.stages.laws import initial_law
from sloshplan.stages.path import clamped_uniform_knots
from sloshplan.stages.ocp.pieces import Series, evaluate
from sloshplan.stages.refine import RefineOptions, build_refinement, feasible_guess, refine, solve_refinement
from sloshplan.stages.timing import TimingLimits, time_optimal
from sloshplan.stages.verify import simulate

# The thesis' Path 1 (MATRIX 'arc'), control points of a clamped degree-4 B-spline (m).
ARC_CONTROL_POINTS_M = np.array([
    [0.150800, 0.309971, 0.455164, 0.570504, 0.644680, 0.670415, 0.645185, 0.571466, 0.456487, 0.311525, 0.150800],
    [-0.600000, -0.571156, -0.486296, -0.353739, -0.186487, -0.000943, 0.184692, 0.352213, 0.485188, 0.570576, 0.600000],
    [1.217600, 1.309497, 1.393324, 1.459916, 1.502742, 1.517600, 1.503033, 1.460471, 1.394088, 1.310395, 1.217600],
]).T

PPOLY_TOL = 1e-12
DERIVATIVE_TOL = 1e-6  # relative, structured vs automatic second derivatives
TOPPRA_CLOSE_REL = 0.03  # issue 4: within 3 % of the kinematic bound when sloshing does not bind
DISCRETIZATION_REL = 1e-3  # node-only enforcement may sit this little below the continuous bound
OCP_VS_CONTINUOUS_REL = 0.02  # Hermite-Simpson node heights vs the dense simulation
TOPPRA_FINE_GRID = 2000  # toppra within ~0.2 % of its grid limit on this path (1.5 % at 200)
RELAXED_JERK_WEIGHT_S6 = 1e-8
RELAXED_JERK_MAX = 1e5
SAME_OPTIMUM_REL = 1e-6  # two IPOPT runs to tolerance 1e-8 from one start (warm and default barrier)


def arc_path(theta_end_rad: float = np.pi) -> GeometricPath:
    return GeometricPath(clamped_uniform_knots(11, 4), ARC_CONTROL_POINTS_M, 4, 0.0, theta_end_rad)


@pytest.fixture(scope="module")
def row8():
    return TrayLayout.row(8, 0.09), slosh.container_constants(0.035, 0.040)


@pytest.fixture(scope="module")
def arc_result(row8):
    tray, c = row8
    limits = SloshLimits(0.015, 0.2)
    guess = initial_law("poly5", 3.0)
    return refine(arc_path(), None, tray, c, limits, RefineOptions(model="NL"), guess=guess)


def test_path_series_is_exact_symbolically_and_numerically():
    """r'(s) as OCP parameters (truncated-power form): its value and derivative are the path's."""
    path = arc_path()
    ser = Series.from_ppoly(path.ppoly(1))
    s, P = ca.SX.sym("s"), ca.SX.sym("P", ser.shape.n_params)
    f = ca.Function("f", [s, P], [evaluate(ser.shape, P, s, 0), evaluate(ser.shape, P, s, 1)])
    for sv in np.linspace(0.0, 1.0, 37):
        d1, d2 = (np.asarray(v).ravel() for v in f(sv, ser.params))
        np.testing.assert_allclose(d1, path.derivative(sv, 1), atol=PPOLY_TOL)
        np.testing.assert_allclose(d2, path.derivative(sv, 2), atol=PPOLY_TOL)
        np.testing.assert_allclose(ser.evaluate(sv, 1), path.derivative(sv, 2), atol=PPOLY_TOL)


@pytest.mark.parametrize("jerk_cost", ["integral", "mean"])
def test_structured_derivatives_match_automatic(row8, jerk_cost):
    """The block-assembled Jacobian and Hessian equal CasADi's own on the whole NLP."""
    tray, c = row8
    opts = RefineOptions(model="NL", n_intervals=40, jerk_cost=jerk_cost)
    prob = build_refinement(arc_path(), None, tray, c, SloshLimits(0.015), opts)
    w0, _ = feasible_guess(prob, initial_law("poly5", 3.0))
    rng = np.random.default_rng(1)
    w = w0 + 1e-2 * rng.standard_normal(w0.size)
    lam_g = rng.standard_normal(prob.lbg.size)
    jac_fun = prob.solver.get_function("nlp_jac_g")
    hess_fun = prob.solver.get_function("nlp_hess_l")
    J = np.asarray(ca.densify(jac_fun(w, 1.0)[1]))
    H = np.asarray(ca.densify(hess_fun(w, 1.0, 1.0, lam_g)))
    x = ca.MX.sym("x", w.size)
    nlp_g = prob.solver.get_function("nlp_g")
    nlp_f = prob.solver.get_function("nlp_f")
    g = nlp_g(x, 1.0)
    f = nlp_f(x, 1.0)
    J_auto = np.asarray(ca.Function("J", [x], [ca.jacobian(g, x)])(w))
    H_auto = np.asarray(ca.Function("H", [x], [ca.triu(ca.hessian(f + ca.dot(lam_g, g), x)[0])])(w))
    np.testing.assert_allclose(J, J_auto, rtol=DERIVATIVE_TOL, atol=DERIVATIVE_TOL * np.max(np.abs(J_auto)))
    np.testing.assert_allclose(H, H_auto, rtol=DERIVATIVE_TOL, atol=DERIVATIVE_TOL * np.max(np.abs(H_auto)))


def test_plan_passes_nl_on_every_container(arc_result):
    ver = arc_result.verification
    assert ver.passed
    assert len(ver.containers) == 8  # all of the row, not only IC and EC
    for cc in ver.containers:
        assert cc.eta_max_m <= ver.eta_limit_m
        assert cc.eta_residual_max_m <= ver.residual_limit_m
    # The outermost containers are the active ones: within 2 % of the limit.
    assert max(ver.containers[0].eta_max_m, ver.containers[-1].eta_max_m) > 0.98 * ver.eta_limit_m
    law = arc_result.law
    assert law.evaluate(0.0) == pytest.approx(0.0, abs=1e-9)
    assert law.evaluate(law.t_end_s) == pytest.approx(1.0, abs=1e-6)
    assert abs(law.evaluate(law.t_end_s, 1)) < 1e-6
    assert arc_result.rounds == len(arc_result.history)


def test_ocp_node_heights_agree_with_dense_simulation(row8):
    """The OCP's discrete model (Hermite-Simpson) against the checker's RK4 at the nodes."""
    tray, c = row8
    prob = build_refinement(arc_path(), None, tray, c, SloshLimits(0.015), RefineOptions(model="NL"))
    law = solve_refinement(prob, initial_law("poly5", 3.0))
    w = np.asarray(law.diagnostics["w_opt"])
    N, nx = prob.options.n_intervals, prob.n_states
    X = w[1:1 + nx * (N + 1)].reshape((nx, N + 1), order="F")
    t_nodes = np.linspace(0.0, law.t_end_s, N + 1)
    sim = simulate(PathMotion(prob.path, law), tray, c, model="NL", rest_s=0.5)
    gain = c.gain_nl
    for j, idx in enumerate(prob.constrained):
        eta_ocp = gain * prob.rho_ref_m * np.hypot(X[3 + 4 * j], X[4 + 4 * j])
        eta_sim = np.interp(t_nodes, sim.t_s, sim.eta_m[:, idx])
        assert np.max(np.abs(eta_ocp - eta_sim)) <= OCP_VS_CONTINUOUS_REL * 0.015


def test_tighter_limit_never_shortens_the_plan(row8):
    tray, c = row8
    path = arc_path()
    opts = RefineOptions(model="NL")
    guess = initial_law("poly5", 3.0)
    t_end = [refine(path, None, tray, c, SloshLimits(eta), opts, guess=guess).law.t_end_s
             for eta in (0.020, 0.015, 0.010)]
    assert t_end[0] <= t_end[1] <= t_end[2]


def test_not_below_toppra_and_close_when_sloshing_does_not_bind(row8):
    """toppra's law converges from above as its grid is refined; the converged bound is the test."""
    tray, c = row8
    path = arc_path()
    tl = TimingLimits(tray_velocity_m_s=0.8, tray_acceleration_m_s2=1.0)
    kin = time_optimal(path, None, tl, n_gridpoints=TOPPRA_FINE_GRID)
    opts = RefineOptions(model="NL", jerk_weight_s6=RELAXED_JERK_WEIGHT_S6, jerk_max=RELAXED_JERK_MAX,
                         tray_velocity_m_s=0.8, tray_acceleration_m_s2=1.0)
    res = refine(path, None, tray, c, SloshLimits(0.5), opts, guess=kin)  # 0.5 m: never binds
    assert res.law.t_end_s >= kin.t_end_s * (1 - DISCRETIZATION_REL)
    assert res.law.t_end_s <= kin.t_end_s * (1 + TOPPRA_CLOSE_REL)


def test_solver_failure_is_an_error_with_status(row8):
    tray, c = row8
    prob = build_refinement(arc_path(), None, tray, c, SloshLimits(0.015), RefineOptions(max_iterations=2))
    with pytest.raises(SolverError) as err:
        solve_refinement(prob, initial_law("poly5", 3.0))
    assert err.value.status == "Maximum_Iterations_Exceeded"
    assert "Maximum_Iterations_Exceeded" in str(err.value)


def test_options_name_valid_choices():
    with pytest.raises(ValueError, match="NL, Lp"):
        RefineOptions(model="bogus")
    with pytest.raises(ValueError, match="not one of ipopt"):
        RefineOptions(solver="bogus")


def small_arc_on_the_vm():
    """(refine's positional arguments, a guess, the plan on CasADi's virtual machine) of two
    containers on the arc, N = 40: the reference of the compile tests."""
    tray, c = TrayLayout.row(2, 0.09), slosh.container_constants(0.035, 0.040)
    args = (arc_path(), None, tray, c, SloshLimits(0.015))
    guess = initial_law("poly5", 3.0)
    return args, guess, solve_refinement(build_refinement(*args, RefineOptions(n_intervals=40, jit="off")), guess)


def test_compiled_derivatives_match_the_virtual_machine(tmp_path, monkeypatch):
    """optimizer.jit: the C-compiled derivatives give the same optimum, and are cached on disk."""
    import shutil

    if shutil.which("gcc") is None:
        pytest.skip("no C compiler")
    monkeypatch.setenv("SLOSHPLAN_CACHE_DIR", str(tmp_path))
    args, guess, vm = small_arc_on_the_vm()
    first = build_refinement(*args, RefineOptions(n_intervals=40, jit="on"))
    assert first.build_diagnostics["jit_cache_hit"] is False
    jit = solve_refinement(first, guess)
    again = build_refinement(*args, RefineOptions(n_intervals=40, jit="on"))
    assert again.build_diagnostics["jit_cache_hit"] is True
    assert jit.t_end_s == pytest.approx(vm.t_end_s, rel=1e-9)
    assert len(list(tmp_path.glob("*.so"))) == 1


def test_multi_start_keeps_the_shortest_verified_plan():
    """optimizer.multi_start: the six thesis laws plus the given guess, in parallel; best wins."""
    tray, c = TrayLayout.row(1, 0.0), slosh.container_constants(0.049, 0.080)
    args = (arc_path(0.0), None, tray, c, SloshLimits(0.030))
    guess = initial_law("poly5", 3.0)
    single = refine(*args, RefineOptions(n_intervals=60), guess=guess)
    multi = refine(*args, RefineOptions(n_intervals=60, multi_start=True), guess=guess)
    assert len(multi.starts) == 7
    ok = [st["t_end_s"] for st in multi.starts if st["t_end_s"] is not None]
    assert ok and multi.law.t_end_s == pytest.approx(min(ok))
    assert multi.law.t_end_s <= single.law.t_end_s + 1e-9
    assert multi.verification.passed


def test_multi_start_stays_in_this_process_while_prepare_records_the_libraries(monkeypatch):
    """`prepare` builds natively what its plans asked for (`jit.recording`); a multi-start pool's
    workers would ask in other processes, where nothing records. So the starts run here then."""
    from sloshplan import jit
    from sloshplan.stages import refine as refine_module

    pools, solved = [], []

    class Pool:  # stands in for ProcessPoolExecutor: counts the pools made
        def __init__(self, **kwargs):
            pools.append(kwargs)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def map(self, fn, args):
            return [fn(a) for a in args]

    def fail(args):
        solved.append(args[6])
        return refine_module._StartFailure(f"{args[6]}: no plan", "test")

    monkeypatch.setattr(refine_module, "ProcessPoolExecutor", Pool)
    monkeypatch.setattr(refine_module, "_solve_start", fail)
    monkeypatch.setattr(refine_module.os, "cpu_count", lambda: 2)
    options = RefineOptions(n_intervals=20, multi_start=True)
    with pytest.raises(SolverError):
        refine(None, None, None, None, None, options, guess=initial_law("poly5", 3.0))
    assert len(pools) == 1 and len(solved) == 7  # outside a recording: the pool
    with jit.recording(), pytest.raises(SolverError):
        refine(None, None, None, None, None, options, guess=initial_law("poly5", 3.0))
    assert len(pools) == 1 and len(solved) == 14  # recording: the same seven starts, in this process


def test_a_plan_failing_the_nl_check_is_replanned_with_the_checker_model():
    """Semicircle (thesis sec. 3.3.1): the L_p optimum leaves ~7 mm of NL residual (limit 6 mm)."""
    from pathlib import Path

    from sloshplan.pipeline.run import container_constants_of, run
    from sloshplan.pipeline.scene import load_scene

    scene_path = Path(__file__).resolve().parents[1] / "data" / "scenes" / "semicircle.yaml"
    scene = load_scene(scene_path)
    upto = run(scene, until="timing", base_dir=scene_path.parent)
    args = (upto.path, upto.robot_path, scene.tray_layout(), container_constants_of(scene), scene.slosh_limits())
    opts = RefineOptions.from_scene(scene)
    assert opts.model == "Lp" and opts.verify_model == "NL"
    res = refine(*args, opts, guess=upto.timing)
    models = [h["model"] for h in res.history]
    assert not res.history[0]["passed"] and models[0] == "Lp"
    assert models[1:] == ["NL"] * (len(models) - 1)
    assert res.verification.passed
    shrink = refine(*args, replace(opts, switch_to_verify_model=False), guess=upto.timing)
    assert all(h["model"] == "Lp" for h in shrink.history) and shrink.verification.passed
    assert res.law.t_end_s <= shrink.law.t_end_s  # shrinking the L_p limit costs time


def test_model_switch_start_keeps_the_physical_sloshing_states(row8):
    """L_p and NL scale their states by different height gains; the carried-over start must not."""
    from sloshplan.stages.refine import rescaled_start

    tray, c = row8
    lp = build_refinement(arc_path(), None, tray, c, SloshLimits(0.015), RefineOptions(model="Lp", jit="off"))
    nl = build_refinement(arc_path(), None, tray, c, SloshLimits(0.015), RefineOptions(model="NL", jit="off"))
    assert lp.rho_ref_m != pytest.approx(nl.rho_ref_m)
    w, _ = feasible_guess(lp, initial_law("poly5", 3.0))
    w_nl = rescaled_start(lp, nl, w)
    T_lp, X_lp, U_lp, _ = lp.layout.unpack(w)
    T_nl, X_nl, U_nl, _ = nl.layout.unpack(w_nl)
    np.testing.assert_allclose(X_nl[3:] * nl.rho_ref_m, X_lp[3:] * lp.rho_ref_m, rtol=1e-12)
    np.testing.assert_array_equal(X_nl[:3], X_lp[:3])  # s, sd, sdd, T and the jerk unchanged
    np.testing.assert_array_equal(U_nl, U_lp)
    assert T_nl == T_lp


FRICTION_TOL = 1e-6  # node constraints hold to the solver's tolerance
ACTIVE_FRACTION = 0.98  # a binding row sits within 2 % of its bound somewhere


def _node_kinematics(path: GeometricPath, law, n: int = 151):
    t = np.linspace(0.0, law.t_end_s, n)
    s, sd, sdd = (np.clip(law.evaluate(t, 0), 0, 1), law.evaluate(t, 1), law.evaluate(t, 2))
    rdd = path.derivative(s, 2) * sd[:, None] ** 2 + path.derivative(s, 1) * sdd[:, None]
    dth = path.dtheta_ds_rad
    return rdd, path.theta_start_rad + dth * s, dth * sd, dth * sdd


@pytest.mark.parametrize("count,binding", [(1, "non-twist"), (2, "non-slip")])
def test_friction_rows_hold_and_bind_on_a_fast_turn(count, binding):
    """A 2 cm move with a full turn of the tray. One container at O': the contact torque
    (non-twist) is the limit; two containers 9 cm apart: their sliding (non-slip) is. Non-lift,
    non-slip/non-tip and non-twist hold at the nodes of the plan either way."""
    from sloshplan.stages.refine import FrictionSpec

    cps = np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.02, 0.0, 0.0]])
    path = GeometricPath(clamped_uniform_knots(3, 2), cps, 2, 0.0, 2 * np.pi)
    tray, c = TrayLayout.row(count, 0.09), slosh.container_constants(0.035, 0.040)
    fr = FrictionSpec(mu=0.05, com_height_m=0.03)
    opts = RefineOptions(model="NL", n_intervals=60, friction=fr, jit="off")
    law = solve_refinement(build_refinement(path, None, tray, c, SloshLimits(0.05), opts), initial_law("poly5", 3.0))
    rdd, th, thd, thdd = _node_kinematics(path, law, opts.n_intervals + 1)
    g_az = slosh.G_M_S2 + rdd[:, 2]
    assert np.all(g_az >= -FRICTION_TOL)  # non-lift
    ratios = {"non-twist": np.max(fr.twist_inertia_ratio * c.radius_m * np.abs(thdd) / (2.0 / 3.0 * fr.mu * g_az))}
    mu_eff = min(fr.mu, c.radius_m / fr.com_height_m)
    ratios["non-slip"] = max(float(np.max(np.hypot(*slosh.container_acceleration(ox, oy, rdd.T, th, thd, thdd)[:2])
                                          / (mu_eff * g_az))) for ox, oy in np.asarray(tray.offsets_m))
    assert max(ratios.values()) <= 1.0 + 1e-4
    assert ratios[binding] >= ACTIVE_FRACTION
    if binding == "non-twist":  # without the contact torque (no polar inertia) the turn is faster
        free = replace(opts, friction=replace(fr, twist_inertia_ratio=1e-9))
        law_free = solve_refinement(build_refinement(path, None, tray, c, SloshLimits(0.05), free),
                                    initial_law("poly5", 3.0))
        assert law_free.t_end_s < 0.95 * law.t_end_s


def test_a_compile_past_the_budget_falls_back_to_the_vm_with_the_nlp_built_once(tmp_path, monkeypatch):
    """The run's budget cuts the compile short: the same optimum on CasADi's virtual machine, the
    NLP that was generated for the compiler reused (not built a second time), and the jit error
    in the build diagnostics."""
    import shutil

    from sloshplan import budget
    from sloshplan.stages import refine as refine_module
    from sloshplan.stages.ocp import path_problem

    if shutil.which("gcc") is None:
        pytest.skip("no C compiler")
    monkeypatch.setenv("SLOSHPLAN_CACHE_DIR", str(tmp_path))
    args, guess, vm = small_arc_on_the_vm()
    refine_module.clear_compiled()
    builds = []
    real_shape_nlp = path_problem.shape_nlp
    monkeypatch.setattr(path_problem, "shape_nlp", lambda shape: builds.append(1) or real_shape_nlp(shape))
    monkeypatch.setattr(budget, "remaining_s", lambda: 0.02)  # 10 ms for gcc: never enough
    prob = build_refinement(*args, RefineOptions(n_intervals=40, jit="on"))
    monkeypatch.undo()
    refine_module.clear_compiled()
    assert builds == [1]
    assert "time budget" in prob.build_diagnostics["jit_error"] and prob.build_diagnostics["jit_reason"] == "budget"
    assert solve_refinement(prob, guess).t_end_s == pytest.approx(vm.t_end_s, rel=1e-9)


@pytest.mark.parametrize("limit, value", [("REGULARIZATION_LIMIT", -1.0), ("BARRIER_STALL", (0.0, 1))])
def test_a_lost_warm_barrier_solve_restarts_cold_and_reaches_the_same_plan(monkeypatch, limit, value):
    """A warm-barrier IPOPT solve stopped by its iteration guard (here: at once, every Hessian
    regularization counts as past the limit, or every barrier parameter as a stall) is solved
    again from the same start with IPOPT's default barrier, and gives the plan of the unguarded
    warm solve."""
    from sloshplan.stages import refine as refine_module

    args, guess, warm = small_arc_on_the_vm()
    assert warm.diagnostics["restarted_cold"] is False
    refine_module.clear_compiled()
    monkeypatch.setattr(refine_module, limit, value)
    try:
        law = solve_refinement(build_refinement(*args, RefineOptions(n_intervals=40, jit="off")), guess)
    finally:
        refine_module.clear_compiled()
    assert law.diagnostics["restarted_cold"] is True
    assert law.t_end_s == pytest.approx(warm.t_end_s, rel=SAME_OPTIMUM_REL)


TIGHTER_SCALE = 0.97
"""A tightening round's limit scale (the rounds loop scales by limit / peak times a safety factor)."""


def test_a_tightened_round_resumes_from_the_optimum_and_its_multipliers():
    """The NLP solved again with a tighter sloshing limit (a parameter), from the last optimum: with
    its multipliers (IPOPT resumes) it reaches the plan the bare vector reaches, in fewer iterations."""
    from sloshplan.stages.ocp.solvers import Optimum

    args, guess, first = small_arc_on_the_vm()
    prob = build_refinement(*args, RefineOptions(n_intervals=40, jit="off"))
    mult = first.diagnostics["multipliers"]
    assert mult is not None and mult.lam_g.size == prob.n_constraints and mult.lam_x.size == prob.n_variables
    w = np.asarray(first.diagnostics["w_opt"])
    bare = solve_refinement(prob, w, eta_scale=TIGHTER_SCALE)
    resumed = solve_refinement(prob, Optimum(w, mult), eta_scale=TIGHTER_SCALE)
    assert resumed.diagnostics["warm_start"] == "optimum and multipliers"
    assert resumed.t_end_s > first.t_end_s
    assert resumed.t_end_s == pytest.approx(bare.t_end_s, rel=SAME_OPTIMUM_REL)
    assert resumed.diagnostics["iterations"] < bare.diagnostics["iterations"]


def test_a_resumed_solve_that_fails_is_solved_again_without_the_multipliers(monkeypatch):
    """When IPOPT resumed from the multipliers does not succeed, the round solves from the same
    vector as a bare start would (its iterations and wall counted too) and ends at the same plan."""
    from sloshplan.stages import refine as refine_module
    from sloshplan.stages.ocp.solvers import Optimum

    args, guess, first = small_arc_on_the_vm()
    prob = build_refinement(*args, RefineOptions(n_intervals=40, jit="off"))
    w = np.asarray(first.diagnostics["w_opt"])
    bare = solve_refinement(prob, w, eta_scale=TIGHTER_SCALE)
    real = refine_module.compiled_ocp

    def failing_resume(shape, options, *, resume=False):
        compiled, in_memory = real(shape, options, resume=resume)
        if not resume:
            return compiled, in_memory
        adapter = compiled.adapter

        class Failing:
            name = adapter.name

            def solve(self, w0, params, multipliers=None):
                out = adapter.solve(w0, params, multipliers)
                return replace(out, success=False, status="Maximum_Iterations_Exceeded")

        return replace(compiled, adapter=Failing()), in_memory

    monkeypatch.setattr(refine_module, "compiled_ocp", failing_resume)
    law = solve_refinement(prob, Optimum(w, first.diagnostics["multipliers"]), eta_scale=TIGHTER_SCALE)
    assert law.t_end_s == pytest.approx(bare.t_end_s, rel=SAME_OPTIMUM_REL)
    assert law.diagnostics["iterations"] > bare.diagnostics["iterations"]


ROUND_ITERATION_CAP = 150
"""Issue 10: no round of a reference scene or of Trajectory 2's spline through volumes needs more."""


@pytest.mark.slow
def test_trajectory_2_through_volumes_needs_at_most_150_iterations_a_round():
    """Trajectory 2 (4 containers) on the spline through 50 mm volumes around its corners: its
    first warm-barrier solve is lost (the barrier parameter stalls near 0.6 while the iterate
    drifts away) and restarts cold; every round stays within ROUND_ITERATION_CAP iterations."""
    from pathlib import Path

    import yaml

    from sloshplan.pipeline.run import run
    from sloshplan.pipeline.scene import parse_scene

    raw = yaml.safe_load((Path(__file__).resolve().parents[1] / "data/scenes/trajectory_2_4.yaml").read_text())
    raw["motion"] = {"kind": "volumes", "points_m": raw["motion"]["control_points_m"][::2],
                     "theta_rad": raw["motion"]["theta_rad"], "volume_radius_m": 0.05}
    res = run(parse_scene(raw))
    assert res.ok and res.verification.passed
    rounds = res.refinement.history
    assert max(h["iterations"] for h in rounds) <= ROUND_ITERATION_CAP, [h["iterations"] for h in rounds]


# --- long plans: the start meets the friction rows, and RK4 gets substeps --------------------

SEMICIRCLE_CONTROL_POINTS_M = np.array([
    [0.0, 0.0, 0.0], [0.0, 1.38e-06, 0.044880214], [0.0, 0.013425835, 0.134650324], [0.0, 0.073842249, 0.260100226],
    [0.0, 0.218995934, 0.375860028], [0.0, 0.4, 0.417170509], [0.0, 0.581004066, 0.375860028],
    [0.0, 0.726157751, 0.260100226], [0.0, 0.786574165, 0.134650324], [0.0, 0.79999862, 0.044880214],
    [0.0, 0.8, 0.0]])
RK4_STABILITY_OMEGA_H = 2.83  # RK4 on the imaginary axis
STRETCH_TIGHT = 0.97  # a 3 % faster start breaks the friction rows it was stretched to meet


def _slippery_semicircle(solver: str = "ipopt"):
    from sloshplan.stages.refine import FrictionSpec

    path = GeometricPath(clamped_uniform_knots(11, 4), SEMICIRCLE_CONTROL_POINTS_M, 4, 0.0, 0.0)
    opts = RefineOptions(model="Lp", transcription="rk4", solver=solver, n_intervals=40, jit="off",
                         friction=FrictionSpec(mu=0.005, com_height_m=0.04), jerk_weight_s6=1e-3)
    return path, TrayLayout.row(1, 0.09), slosh.container_constants(0.049, 0.08), SloshLimits(0.03, 0.2), opts


def test_the_start_is_stretched_until_it_meets_the_friction_rows(monkeypatch):
    """The stretch meets the friction rows (the OCP's own, at 4 samples an interval) by the dense
    friction check (2 kHz) as well, and no shorter one does. FATROP starts there (a start that
    broke them left it far from feasible: matrix_arc at mu 0.002 started at 2.6 s for a 24 s
    plan); IPOPT, which does better from the shorter start, does not."""
    from sloshplan.stages import refine as refine_mod
    from sloshplan.stages.friction_check import check_friction
    from sloshplan.stages.refine import rows_duration

    path, tray, c, limits, opts = _slippery_semicircle()
    prob = build_refinement(path, None, tray, c, limits, opts)
    duration = rows_duration(prob, initial_law("poly5", 3.0))
    ratio = {k: check_friction(PathMotion(path, initial_law("poly5", k * duration)), tray, c.radius_m,
                               opts.friction).worst_ratio for k in (1.0, STRETCH_TIGHT)}
    assert duration > 3.0 and ratio[1.0] <= 1.0 < ratio[STRETCH_TIGHT]
    assert feasible_guess(prob, initial_law("poly5", 3.0))[1] < STRETCH_TIGHT * duration  # IPOPT's start
    monkeypatch.setattr(refine_mod, "FRICTION_START_SOLVERS", (prob.solver_name,))
    assert feasible_guess(prob, initial_law("poly5", 3.0))[1] >= duration


def test_rk4_substeps_keep_omega_h_stable_over_the_start():
    from sloshplan.stages.refine import RK4_OMEGA_STEP_MAX, stable_substeps

    assert stable_substeps(20.0, 30.0, 150) == 2 and stable_substeps(20.0, 10.0, 150) == 1
    assert stable_substeps(20.0, 10.0, 150, at_least=3) == 3
    assert 20.0 * 30.0 / (150 * stable_substeps(20.0, 30.0, 150)) <= RK4_OMEGA_STEP_MAX


@pytest.mark.slow
def test_a_slow_plan_of_rk4_shooting_gets_substeps_and_passes():
    """mu 0.005 on the semicircle at 40 intervals: a 13 s plan, omega h 6 at one RK4 step (past its
    stability; the OCP never converged); with the substeps the plan passes both dense checks."""
    from sloshplan.stages.refine import RK4_OMEGA_STEP_MAX

    path, tray, c, limits, opts = _slippery_semicircle()
    res = refine(path, None, tray, c, limits, opts, guess=initial_law("poly5", 3.0))
    k = res.warm.rk4_substeps
    omega_h = c.omega_rad_s * res.law.t_end_s / opts.n_intervals
    assert res.verification.passed and res.friction is not None and res.friction.passed
    assert omega_h > RK4_STABILITY_OMEGA_H and omega_h / k <= RK4_OMEGA_STEP_MAX


def test_a_time_limit_on_the_vm_while_compiling_says_a_later_run_is_faster():
    """matrix_arc at mu 0.002 on an empty cache: IPOPT on the virtual machine ran out of its 30 s
    while FATROP's problem compiled in the background; the message said only the time limit."""
    from types import SimpleNamespace

    from sloshplan.jit import DEFERRED_REASONS
    from sloshplan.stages.refine import compiling_note

    def problem(**diag):
        return SimpleNamespace(build_diagnostics=diag, build_wall_s=0.1, solver_name="ipopt", robot_path=None,
                               options=RefineOptions())

    for reason in DEFERRED_REASONS:
        assert "compile goes on in the background" in compiling_note(problem(virtual_machine=True, jit_reason=reason))
    assert compiling_note(problem(virtual_machine=True, jit_reason="no compiler")) == ""
    assert compiling_note(problem(compiled=True)) == ""
