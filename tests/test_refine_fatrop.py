"""The FATROP route of the sloshing OCP: stage-wise layout, compiled derivatives, agreement with
IPOPT, and the fall-back to IPOPT."""

from __future__ import annotations

import math
import shutil
from dataclasses import replace

import casadi as ca
import numpy as np
import pytest

from sloshplan.errors import SolverError
from sloshplan.stages import refine as refine_mod
from sloshplan.stages import slosh
from sloshplan.stages.artifacts import GeometricPath, RobotPath, SloshLimits, TrayLayout
from sloshplan.stages.laws import initial_law
from sloshplan.stages.path import clamped_uniform_knots
from sloshplan.stages.refine import (RefineOptions, build_refinement, feasible_guess, refine,
                                     resolve_solver, solve_refinement)

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="FATROP needs the OCP compiled (gcc)")

FD_STEP = 1e-6
FD_REL = 1e-5  # central differences of the compiled functions vs their own derivatives
GRAD_LAG_REL = 1e-12  # the two ways to the Lagrangian gradient differ by rounding only
SAME_NLP_REL = 1e-6  # FATROP and IPOPT on the very same NLP: same optimum
N_SMALL = 12
WARM_SAME_T_END_REL = 1e-9
"""A re-plan from the previous optimum vs a plan from scratch of the moved path, both to the
scene's tolerance: measured 8e-13 (a re-plan stopped at 1e-6, as before: 2.7e-8)."""

# A small arch in the y-z plane with a quarter turn of yaw: every excitation term is non-zero.
ARCH_CONTROL_POINTS_M = np.array([[0.0, 0.0, 0.0], [0.0, 0.05, 0.12], [0.05, 0.2, 0.2], [0.1, 0.35, 0.12],
                                  [0.1, 0.4, 0.0]])


@pytest.fixture()
def compiled(tmp_path, monkeypatch):
    """FATROP enabled: compile into a private cache (the test suite runs with SLOSHPLAN_OCP_JIT=0)."""
    monkeypatch.setenv("SLOSHPLAN_CACHE_DIR", str(tmp_path / "jit"))
    return RefineOptions(model="NL", n_intervals=N_SMALL, jit="on")


def arch_path() -> GeometricPath:
    return GeometricPath(clamped_uniform_knots(5, 3), ARCH_CONTROL_POINTS_M, 3, 0.0, np.pi / 2)


def two_containers():
    return TrayLayout.row(2, 0.09), slosh.container_constants(0.035, 0.040)


def _external(problem, name):
    return ca.external(name, problem.build_diagnostics["jit_library"])


def _central_jacobian(fun, w, n_out):
    J = np.zeros((n_out, w.size))
    for i in range(w.size):
        e = np.zeros(w.size)
        e[i] = FD_STEP * max(1.0, abs(w[i]))
        J[:, i] = (fun(w + e) - fun(w - e)) / (2 * e[i])
    return J


@pytest.mark.parametrize("transcription,jerk_cost", [("rk4", "mean"), ("hermite-simpson", "integral")])
def test_compiled_derivatives_match_finite_differences(compiled, transcription, jerk_cost):
    """The stage-assembled Jacobian and (symmetric) Lagrangian Hessian FATROP is given."""
    tray, c = two_containers()
    prob = build_refinement(arch_path(), None, tray, c, SloshLimits(0.015),
                            replace(compiled, transcription=transcription, solver="fatrop", jerk_cost=jerk_cost))
    assert prob.solver_name == "fatrop" and prob.transcription == transcription
    _check_derivatives(prob, 1.0)


def curved_joint_path() -> RobotPath:
    """q(s) = q0 + a sin(b s) per joint (dq/ds, d2q/ds2 exact) on 61 samples, with joint
    velocity and acceleration limits: the joint rows read a long series of the joint path."""
    s = np.linspace(0.0, 1.0, 61)
    q0, a, b = np.linspace(-1.0, 1.0, 6), np.linspace(0.3, 0.8, 6), np.linspace(1.0, 3.0, 6)
    q = q0 + a * np.sin(np.outer(s, b))
    return RobotPath(s=s, q_rad=q, dq_ds_rad=a * b * np.cos(np.outer(s, b)),
                     d2q_ds2_rad=-a * b**2 * np.sin(np.outer(s, b)), joint_names=tuple(f"j{i}" for i in range(6)),
                     q_min_rad=np.full(6, -3.0), q_max_rad=np.full(6, 3.0), qd_max_rad_s=np.full(6, 2.0),
                     qdd_max_rad_s2=np.full(6, 20.0))


def test_compiled_derivatives_of_the_joint_rows_match_finite_differences(compiled):
    """The same with joint velocity and acceleration rows (inline series in s), at the scene's
    own parameter values."""
    tray, c = two_containers()
    prob = build_refinement(arch_path(), curved_joint_path(), tray, c, SloshLimits(0.015),
                            replace(compiled, transcription="rk4", solver="fatrop"))
    assert prob.compiled.shape.n_joints == 6 and prob.compiled.shape.d2q_series is not None
    _check_derivatives(prob, prob.params())


def _check_derivatives(prob, params) -> None:
    w_c, _ = feasible_guess(prob, initial_law("poly5", 2.0))
    rng = np.random.default_rng(3)
    w = w_c[prob.stage_index] + 1e-2 * rng.standard_normal(prob.stage_index.size)
    lam_f, lam_g = 0.7, rng.standard_normal(prob.lbg.size)
    g_fun, f_fun = _external(prob, "nlp_g"), _external(prob, "nlp_f")
    jac_fun, hess_fun = _external(prob, "nlp_jac_g"), _external(prob, "nlp_hess_l")
    grad_f_fun = _external(prob, "nlp_grad_f")

    J = np.asarray(ca.densify(jac_fun(w, params)[1]))
    J_fd = _central_jacobian(lambda x: np.asarray(g_fun(x, params)).ravel(), w, prob.lbg.size)
    np.testing.assert_allclose(J, J_fd, rtol=FD_REL, atol=FD_REL * np.max(np.abs(J_fd)))

    grad_f = np.asarray(grad_f_fun(w, params)).ravel()
    grad_f_fd = _central_jacobian(lambda x: np.asarray(f_fun(x, params)).ravel(), w, 1).ravel()
    np.testing.assert_allclose(grad_f, grad_f_fd, rtol=FD_REL, atol=FD_REL)

    def grad_lag(x):
        Jx = np.asarray(ca.densify(jac_fun(x, params)[1]))
        return lam_f * np.asarray(grad_f_fun(x, params)).ravel() + Jx.T @ lam_g

    grad_out, H = hess_fun(w, params, lam_f, lam_g)
    H = np.asarray(ca.densify(H))
    # nlp_hess_l's gradient comes from the stage Hessians' by-products, not from the Jacobian
    np.testing.assert_allclose(np.asarray(grad_out).ravel(), grad_lag(w), rtol=GRAD_LAG_REL, atol=GRAD_LAG_REL)
    H_fd = _central_jacobian(grad_lag, w, w.size)
    np.testing.assert_allclose(H, H.T, atol=0.0)  # FATROP takes the full symmetric Hessian
    np.testing.assert_allclose(H, H_fd, rtol=FD_REL, atol=FD_REL * np.max(np.abs(H_fd)))


@pytest.mark.parametrize("transcription", ["rk4", "hermite-simpson"])
def test_fatrop_and_ipopt_reach_the_same_optimum(compiled, transcription):
    """Same NLP, two solvers: the same shortest duration (and the same law at the nodes)."""
    tray, c = two_containers()
    limits = SloshLimits(0.015)
    guess = initial_law("poly5", 2.0)
    laws = {}
    for solver, jit in (("fatrop", "on"), ("ipopt", "off")):  # the VM evaluates the same NLP
        prob = build_refinement(arch_path(), None, tray, c, limits,
                                replace(compiled, transcription=transcription, solver=solver, jit=jit))
        laws[solver] = solve_refinement(prob, guess)
        assert laws[solver].diagnostics["solver"] == solver
    assert laws["fatrop"].t_end_s == pytest.approx(laws["ipopt"].t_end_s, rel=SAME_NLP_REL)
    t = np.linspace(0.0, laws["ipopt"].t_end_s, 7)
    np.testing.assert_allclose(laws["fatrop"].evaluate(t * laws["fatrop"].t_end_s / laws["ipopt"].t_end_s),
                               laws["ipopt"].evaluate(t), atol=1e-4)


def test_ipopt_takes_a_round_fatrop_fails_and_the_history_says_so(compiled, monkeypatch):
    tray, c = two_containers()
    real_solve = refine_mod.solve_refinement

    def fatrop_fails(problem, guess, **kwargs):
        if problem.solver_name == "fatrop":
            raise SolverError("the sloshing OCP did not converge", solver="fatrop", status="fatrop_code_1")
        return real_solve(problem, guess, **kwargs)

    monkeypatch.setattr(refine_mod, "solve_refinement", fatrop_fails)
    res = refine(arch_path(), None, tray, c, SloshLimits(0.015), replace(compiled, solver="fatrop"),
                 guess=initial_law("poly5", 2.0))
    assert res.verification.passed
    first = res.history[0]
    assert first["solver"] == "ipopt" and first["fallback_from"] == "fatrop: fatrop_code_1"
    assert res.law.diagnostics["solver"] == "ipopt"


def test_an_ipopt_failure_is_not_hidden(compiled, monkeypatch):
    """Nobody takes over from IPOPT: its failure is the answer, with its status."""
    tray, c = two_containers()

    def ipopt_fails(problem, guess, **kwargs):
        raise SolverError("the sloshing OCP did not converge", solver=problem.solver_name,
                          status="Maximum_Iterations_Exceeded")

    monkeypatch.setattr(refine_mod, "solve_refinement", ipopt_fails)
    with pytest.raises(SolverError) as info:
        refine(arch_path(), None, tray, c, SloshLimits(0.015), compiled, guess=initial_law("poly5", 2.0))
    assert info.value.status == "Maximum_Iterations_Exceeded"


def test_fatrop_needs_compilation_else_ipopt_solves(monkeypatch):
    opts = RefineOptions(jit="on", solver="fatrop")
    assert resolve_solver(opts) == "fatrop"
    assert resolve_solver(replace(opts, jit="off")) == "ipopt"
    assert resolve_solver(RefineOptions(jit="on")) == "ipopt"  # the default
    monkeypatch.setattr(shutil, "which", lambda name: None)
    assert resolve_solver(opts) == "ipopt"


def test_unknown_solver_or_transcription_names_the_choices():
    with pytest.raises(ValueError, match="ipopt, fatrop"):
        RefineOptions(solver="snopt")
    with pytest.raises(ValueError, match="hermite-simpson, rk4"):
        RefineOptions(transcription="euler")


def test_a_warm_started_fatrop_plan_ends_where_a_cold_one_does(compiled):
    """A re-plan (refine from the previous plan's optimum, its goal moved 2 cm) and a plan from
    scratch of the moved path: the same verified t_end (the re-plan stops at the same tolerance)."""
    tray, c = two_containers()
    limits = SloshLimits(0.015)
    options = replace(compiled, transcription="rk4", solver="fatrop", jerk_weight_s6=1.0e-2)
    first = refine(arch_path(), None, tray, c, limits, options, guess=initial_law("poly5", 2.0))
    moved_points = ARCH_CONTROL_POINTS_M + np.outer(np.arange(5) == 4, [0.02, 0.0, 0.0])
    moved = GeometricPath(clamped_uniform_knots(5, 3), moved_points, 3, 0.0, np.pi / 2)
    warm = refine(moved, None, tray, c, limits, options, guess=None, warm=first.warm)
    cold = refine(moved, None, tray, c, limits, options, guess=initial_law("poly5", 2.0))
    assert warm.history[0]["start"] == "previous plan" and warm.history[0]["solver"] == "fatrop"
    assert warm.verification.passed and cold.verification.passed
    assert [h["eta_scale"] for h in warm.history][-1] == pytest.approx(cold.history[-1]["eta_scale"])
    assert warm.law.t_end_s == pytest.approx(cold.law.t_end_s, rel=WARM_SAME_T_END_REL)


def test_a_re_plan_stops_at_its_iteration_cap_and_hands_no_round_to_ipopt(compiled, monkeypatch):
    """A start that is lost (a goal moved far) costs at most REPLAN_MAX_ITERATIONS; the plan from
    scratch `Planner.replan` falls back to has the IPOPT fallback, the re-plan does not."""
    tray, c = two_containers()
    limits = SloshLimits(0.015)
    options = replace(compiled, transcription="rk4", solver="fatrop", jerk_weight_s6=1.0e-2)
    first = refine(arch_path(), None, tray, c, limits, options, guess=initial_law("poly5", 2.0))
    assert refine_mod.replan_options(options, first.warm).max_iterations == refine_mod.REPLAN_MAX_ITERATIONS
    monkeypatch.setattr(refine_mod, "REPLAN_MAX_ITERATIONS", 2)
    moved_points = ARCH_CONTROL_POINTS_M + np.outer(np.arange(5) == 4, [0.02, 0.0, 0.0])
    moved = GeometricPath(clamped_uniform_knots(5, 3), moved_points, 3, 0.0, np.pi / 2)
    with pytest.raises(SolverError) as err:
        refine(moved, None, tray, c, limits, options, guess=None, warm=first.warm)
    assert err.value.solver == "fatrop" and err.value.status == "fatrop_code_1_MaxIterExceeded"
    assert err.value.details["iterations"] <= 2 + 1  # FATROP counts its iterations 0..max_iter


def test_fatrop_on_ipopt_while_its_library_compiles_is_a_warning_once_per_shape(compiled, monkeypatch, caplog):
    """A Planner re-plans a new FATROP shape on IPOPT until the library lands: the first build
    warns, the next ones of the same shape say it at INFO (one warning, not one per re-plan)."""
    import logging

    from sloshplan.jit import CompileTimeout

    def compiling(shape, built):
        raise CompileTimeout("gcc needs about 55 s, more than the run's time budget", "budget")

    monkeypatch.setattr(refine_mod, "library_nlp", compiling)
    refine_mod.clear_compiled()
    tray, c = two_containers()
    opts = replace(compiled, solver="fatrop", transcription="rk4")
    levels = []
    for goal_shift in (0.0, 0.01, 0.02):
        path = GeometricPath(clamped_uniform_knots(5, 3), ARCH_CONTROL_POINTS_M + [0.0, goal_shift, 0.0], 3, 0.0,
                             np.pi / 2)
        caplog.clear()
        with caplog.at_level(logging.INFO, logger="sloshplan.stages.refine"):
            problem = build_refinement(path, None, tray, c, SloshLimits(0.015), opts)
        assert problem.compiled.shape.solver == "ipopt"
        levels.append([r.levelno for r in caplog.records if "solving with IPOPT instead" in r.getMessage()])
    assert levels == [[logging.WARNING], [logging.INFO], [logging.INFO]]
    refine_mod.clear_compiled()  # as a new process: it warns again
    with caplog.at_level(logging.INFO, logger="sloshplan.stages.refine"):
        caplog.clear()
        build_refinement(arch_path(), None, tray, c, SloshLimits(0.015), opts)
    assert [r.levelno for r in caplog.records if "solving with IPOPT instead" in r.getMessage()] == [logging.WARNING]


def test_a_fatrop_shape_on_ipopt_does_not_ask_for_its_library_while_its_compile_runs(compiled, monkeypatch):
    """After a FATROP shape went to IPOPT, later builds of the shape go to IPOPT at once while its
    compile runs in the background (no wait for a compile about to end); once it has ended, or
    when none runs (refused: another compile went first), or when told to wait without limit, a
    build asks for the library again."""
    from sloshplan.jit import CompileTimeout, compile_wait

    asked, running = [], [True]

    def compiling(shape, built):
        asked.append(shape.solver)
        raise CompileTimeout("gcc needs about 55 s, more than the run's time budget", "budget")

    monkeypatch.setattr(refine_mod, "library_nlp", compiling)
    monkeypatch.setattr(refine_mod, "keyed_compile_running", lambda *key, **kw: running[0])
    monkeypatch.setenv("SLOSHPLAN_COMPILE_WAIT_S", "5")  # a run's wait (the tests wait without limit)
    refine_mod.clear_compiled()
    tray, c = two_containers()
    opts = replace(compiled, solver="fatrop", transcription="rk4")
    for _ in range(3):
        problem = build_refinement(arch_path(), None, tray, c, SloshLimits(0.015), opts)
        assert problem.compiled.shape.solver == "ipopt"
    assert asked.count("fatrop") == 1
    with compile_wait(math.inf):
        build_refinement(arch_path(), None, tray, c, SloshLimits(0.015), opts)
    assert asked.count("fatrop") == 2
    running[0] = False  # the compile has ended (or never ran)
    build_refinement(arch_path(), None, tray, c, SloshLimits(0.015), opts)
    assert asked.count("fatrop") == 3
    refine_mod.clear_compiled()
