"""The shared OCP layer: parameter layout, piecewise series, the canonical layout, and problems
compiled once per shape whose scene data are parameters (issue 10)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from sloshplan.stages import refine as refine_mod
from sloshplan.stages import slosh
from sloshplan.stages.artifacts import GeometricPath, SloshLimits, TrayLayout
from sloshplan.stages.laws import initial_law
from sloshplan.stages.ocp import path_problem
from sloshplan.stages.ocp.layout import Layout
from sloshplan.stages.ocp.params import ParamLayout
from sloshplan.stages.ocp.pieces import Series
from sloshplan.stages.path import clamped_uniform_knots
from sloshplan.stages.refine import RefineOptions, build_refinement, scene_data, solve_refinement

SERIES_TOL = 1e-12
SAME_OPTIMUM_REL = 1e-9  # the same NLP solved twice from the same start
DIFFERENT_PLAN_S = 1e-5  # another path gives another optimum, far beyond the solver's precision
ARC = np.array([[0.15, -0.6, 1.22], [0.31, -0.57, 1.31], [0.46, -0.49, 1.39], [0.57, -0.35, 1.46],
                [0.64, -0.19, 1.50]])


def arc(goal_shift_m=(0.0, 0.0, 0.0), theta_end_rad: float = 0.5) -> GeometricPath:
    ctrl = ARC.copy()
    ctrl[-1] += np.asarray(goal_shift_m)
    return GeometricPath(clamped_uniform_knots(5, 4), ctrl, 4, 0.0, theta_end_rad)


def test_param_layout_packs_and_splits_the_same_blocks():
    layout = ParamLayout((("a", 1), ("b", 3), ("c", 0), ("d", 2)))
    v = layout.pack({"a": 1.0, "b": [2, 3, 4], "c": [], "d": np.array([5.0, 6.0])})
    np.testing.assert_array_equal(v, [1, 2, 3, 4, 5, 6])
    parts = layout.split(v)
    np.testing.assert_array_equal(parts["b"], [2, 3, 4])
    assert parts["c"].size == 0
    with pytest.raises(ValueError, match="block b"):
        layout.pack({"a": 1.0, "b": [1, 2], "c": [], "d": [0, 0]})
    with pytest.raises(KeyError, match="d"):
        layout.pack({"a": 1.0, "b": [1, 2, 3], "c": []})


def test_series_through_samples_and_a_larger_shape():
    s = np.linspace(0.0, 1.0, 41)
    q = np.column_stack([np.sin(3 * s), np.cos(2 * s) * s])
    ser = Series.from_samples(s, q)
    np.testing.assert_allclose(ser.evaluate(s), q, atol=SERIES_TOL)
    bigger = ser.with_shape(type(ser.shape)(ser.shape.degree + 1, ser.shape.n_breaks,
                                            tuple(sorted({*ser.shape.powers, 2})), ser.shape.dims))
    np.testing.assert_allclose(bigger.evaluate(s, 1), ser.evaluate(s, 1), atol=SERIES_TOL)
    with pytest.raises(ValueError, match="does not fit"):
        ser.with_shape(type(ser.shape)(3, ser.shape.n_breaks + 1, ser.shape.powers, 2))


def test_layout_round_trip_and_carry_over():
    lay = Layout(n_intervals=5, nx=7, n_chain=3, n_mid=4)
    rng = np.random.default_rng(0)
    T, X, U, M = 2.5, rng.standard_normal((7, 6)), rng.standard_normal(5), rng.standard_normal((4, 5))
    w = lay.pack(T, X, U, M)
    assert w.size == lay.size
    T2, X2, U2, M2 = lay.unpack(w)
    assert T2 == T
    np.testing.assert_array_equal(X2, X)
    np.testing.assert_array_equal(M2, M)
    shooting = Layout(5, 7, 3, 0)
    w_s = shooting.carry_over(w, lay, 2.0)  # drop midpoints, double the sloshing states
    _, Xs, Us, _ = shooting.unpack(w_s)
    np.testing.assert_array_equal(Xs[:3], X[:3])
    np.testing.assert_allclose(Xs[3:], 2.0 * X[3:])
    back = lay.carry_over(w_s, shooting, 0.5)  # midpoints from the node average
    np.testing.assert_allclose(lay.unpack(back)[3], 0.5 * (X[3:, :-1] + X[3:, 1:]))
    with pytest.raises(ValueError):
        Layout(6, 7, 3, 4).carry_over(w, lay, 1.0)


@pytest.fixture()
def tray_and_constants():
    return TrayLayout.row(2, 0.09), slosh.container_constants(0.035, 0.040)


def test_a_moved_goal_has_the_same_shape_and_the_other_parameters(tray_and_constants):
    tray, c = tray_and_constants
    opts = RefineOptions(model="NL", n_intervals=30)
    a = scene_data(arc(), None, tray, c, SloshLimits(0.015), opts, (0, 1), "ipopt")
    b = scene_data(arc((0.02, 0.01, 0.0)), None, tray, c, SloshLimits(0.015), opts, (0, 1), "ipopt")
    other = scene_data(arc(), None, TrayLayout.row(2, 0.12), slosh.container_constants(0.045, 0.05),
                       SloshLimits(0.010), opts, (0, 1), "ipopt")
    assert a.shape == b.shape == other.shape
    assert not np.allclose(a.params, b.params) and not np.allclose(a.params, other.params)
    c4 = scene_data(arc(), None, TrayLayout.row(4, 0.09), c, SloshLimits(0.015), opts, (0, 3), "ipopt")
    assert c4.shape == a.shape  # the constrained containers are the row's two ends either way
    assert scene_data(arc(), None, tray, c, SloshLimits(0.015), RefineOptions(model="Lp", n_intervals=30),
                      (0, 1), "ipopt").shape != a.shape


def test_one_compiled_problem_solves_every_scene_of_its_shape(tray_and_constants, monkeypatch):
    """The second scene reuses the first one's problem (in memory) and still gets its own optimum:
    the same as a problem built for it alone."""
    tray, c = tray_and_constants
    opts = RefineOptions(model="NL", n_intervals=30, jit="off")
    limits = SloshLimits(0.015)
    guess = initial_law("poly5", 2.0)
    first = build_refinement(arc(), None, tray, c, limits, opts)
    moved = build_refinement(arc((0.03, -0.02, 0.01)), None, tray, c, limits, opts)
    assert moved.compiled.adapter is first.compiled.adapter and moved.build_diagnostics["in_memory"]
    law_shared = solve_refinement(moved, guess)
    refine_mod.clear_compiled()
    alone = build_refinement(arc((0.03, -0.02, 0.01)), None, tray, c, limits, opts)
    assert alone.compiled.adapter is not first.compiled.adapter
    law_alone = solve_refinement(alone, guess)
    assert law_shared.t_end_s == pytest.approx(law_alone.t_end_s, rel=SAME_OPTIMUM_REL)
    law_first = solve_refinement(first, guess)
    assert abs(law_first.t_end_s - law_shared.t_end_s) > DIFFERENT_PLAN_S  # a different path: another optimum


@pytest.mark.skipif(shutil.which("gcc") is None, reason="needs a C compiler")
@pytest.mark.parametrize("solver,transcription", [("ipopt", "hermite-simpson"), ("fatrop", "rk4")])
def test_the_disk_library_is_keyed_by_shape(tray_and_constants, tmp_path, monkeypatch, solver, transcription):
    """Compiled once: another scene of the shape loads the library (nothing new on disk) and gets
    the optimum of a problem compiled for that scene alone."""
    monkeypatch.setenv("SLOSHPLAN_CACHE_DIR", str(tmp_path))
    refine_mod.clear_compiled()
    tray, c = tray_and_constants
    opts = RefineOptions(model="NL", n_intervals=12, jit="on", solver=solver, transcription=transcription)
    limits = SloshLimits(0.015)
    first = build_refinement(arc(), None, tray, c, limits, opts)
    assert refine_mod.build_summary(first)["ocp_build"] == "compiled"
    refine_mod.clear_compiled()  # as a new process
    moved = build_refinement(arc((0.05, 0.03, 0.0)), None, tray, c, limits, opts)
    assert refine_mod.build_summary(moved)["ocp_build"] == "loaded"
    assert len(list(tmp_path.glob("*.so"))) == 1
    guess = initial_law("poly5", 2.0)
    compiled_law = solve_refinement(moved, guess, smooth_alternatives=False)
    monkeypatch.setenv("SLOSHPLAN_CACHE_DIR", str(tmp_path / "alone"))
    refine_mod.clear_compiled()
    alone = build_refinement(arc((0.05, 0.03, 0.0)), None, tray, c, limits, opts)
    assert refine_mod.build_summary(alone)["ocp_build"] == "compiled"
    alone_law = solve_refinement(alone, guess, smooth_alternatives=False)
    assert compiled_law.t_end_s == pytest.approx(alone_law.t_end_s, rel=SAME_OPTIMUM_REL)
    first_law = solve_refinement(first, guess, smooth_alternatives=False)
    assert abs(first_law.t_end_s - compiled_law.t_end_s) > DIFFERENT_PLAN_S


# ---------------------------------------------------------------------------------------------
# The layer's phases and vector controls (issue 10 item 1, issue 11)
# ---------------------------------------------------------------------------------------------

NLP_FIXTURE = Path(__file__).parent / "fixtures" / "refine_nlp_452ee43.npz"
"""refine's NLP before the layer took phases and vector controls (commit 452ee43; written by
evaluating that commit's `shape_nlp` on the seeded point below)."""
SAME_NLP_REL = 1e-13
DENSE_AD_REL = 1e-9  # block-assembled derivatives vs CasADi's AD of the whole NLP


def _refine_point(transcription: str) -> dict[str, np.ndarray]:
    """refine's NLP (N = 20, NL, two containers) on the fixture's seeded point."""
    tray, c = TrayLayout.row(2, 0.09), slosh.container_constants(0.035, 0.040)
    opts = RefineOptions(model="NL", n_intervals=20, transcription=transcription, tray_velocity_m_s=1.0)
    d = scene_data(arc(), None, tray, c, SloshLimits(0.015), opts, (0, 1), "ipopt")
    nlp, _ = path_problem.shape_nlp(d.shape)
    rng = np.random.default_rng(3)
    w = rng.uniform(0.1, 1.0, nlp.lbx.size)
    lam = rng.standard_normal(nlp.lbg.size)
    f, g = nlp.get("nlp")(w, d.params)
    _, J = nlp.get("nlp_jac_g")(w, d.params)
    H = nlp.get("nlp_hess_l")(w, d.params, 1.3, lam)
    _, gf = nlp.get("nlp_grad_f")(w, d.params)
    out = {"f": np.array([float(f)]), "g": np.asarray(g).ravel(), "gf": np.asarray(gf).ravel(),
           "lbx": nlp.lbx, "ubx": nlp.ubx, "lbg": nlp.lbg, "ubg": nlp.ubg}
    for name, M in (("J", J), ("H", H)):
        r, cidx = M.sparsity().get_triplet()
        out.update({f"{name}_rows": np.array(r), f"{name}_cols": np.array(cidx), f"{name}_vals": np.array(M.nonzeros()),
                    f"{name}_shape": np.array(M.shape)})
    return out


@pytest.mark.parametrize("transcription", ["hermite-simpson", "rk4"])
def test_one_phase_with_one_control_is_the_nlp_refine_built_before(transcription):
    """The generalized layer, one phase and one control: refine's NLP has the variables, rows,
    bounds, values, Jacobian and Hessian (same patterns) of the layer before phases existed."""
    ref = np.load(NLP_FIXTURE)
    now = _refine_point(transcription)
    for key, value in now.items():
        old = ref[f"{transcription}:{key}"]
        assert value.shape == old.shape, key
        if key.endswith(("_rows", "_cols", "_shape")) or key.startswith(("lb", "ub")):
            np.testing.assert_array_equal(value, old, err_msg=key)
        else:
            np.testing.assert_allclose(value, old, rtol=SAME_NLP_REL, atol=0.0, err_msg=key)


def test_layout_of_phases_and_vector_controls():
    lay = Layout(n_intervals=6, nx=5, n_chain=3, n_mid=2, nu=4, n_phases=3)
    rng = np.random.default_rng(1)
    T, X = rng.uniform(1, 2, 3), rng.standard_normal((5, 7))
    U, M = rng.standard_normal((4, 6)), rng.standard_normal((2, 6))
    w = lay.pack(T, X, U, M)
    assert w.size == lay.size == 3 + 5 * 7 + 4 * 6 + 2 * 6
    np.testing.assert_array_equal(w[:3], T)
    np.testing.assert_array_equal(w[3 + 35:3 + 35 + 4], U[:, 0])  # the controls of one interval together
    T2, X2, U2, M2 = lay.unpack(w)
    for a, b in ((T2, T), (X2, X), (U2, U), (M2, M)):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError):
        lay.pack(T[:2], X, U, M)
    with pytest.raises(ValueError, match="equal phases"):
        Layout(7, 5, 3, 0, nu=1, n_phases=3)


def _dense_reference(nlp, w0, p0, lam_f, lam):
    """Jacobian and upper Lagrangian Hessian by CasADi's AD of the NLP's (f, g) as a whole."""
    import casadi as ca

    w, p = ca.MX.sym("w", w0.size), ca.MX.sym("p", p0.size)
    f, g = nlp.get("nlp")(w, p)
    J = ca.Function("J", [w, p], [ca.jacobian(g, w)])(w0, p0)
    H = ca.Function("H", [w, p], [ca.triu(ca.hessian(lam_f * f + ca.dot(ca.DM(lam), g), w)[0])])(w0, p0)
    return np.asarray(J.full()), np.asarray(H.full())


def test_phases_vector_controls_and_end_rows_have_exact_block_derivatives():
    """The point-to-point NLP (3 legs, 4 controls, a waypoint, a sphere, joint rows per node):
    the layer's block-assembled Jacobian and Hessian equal AD of the whole NLP."""
    from sloshplan.stages import p2p

    tray, c = TrayLayout.row(2, 0.09), slosh.container_constants(0.035, 0.040)
    pts = np.array([[0.0, 0.0, 0.0], [0.1, 0.02, 0.0], [0.2, 0.0, 0.01], [0.3, 0.0, 0.0]])
    opts = p2p.PointToPointOptions(model="NL", n_per_phase=4, tray_velocity_m_s=1.0, jit="off")
    prob = p2p.build_point_to_point(pts, (0.0, 0.3), tray, c, SloshLimits(0.015), opts, [0.0, 0.02], n_joint_rows=2)
    nlp = p2p.shape_nlp(prob.shape)
    rng = np.random.default_rng(7)
    N = prob.n_intervals
    rows = (rng.standard_normal((N + 1, 2, 12)), rng.standard_normal((N + 1, 2)))
    p0 = prob.params(0.9, rows)
    w0 = rng.uniform(0.1, 1.0, prob.layout.size)
    lam = rng.standard_normal(prob.adapter.lbg.size)
    J_ref, H_ref = _dense_reference(nlp, w0, p0, 1.3, lam)
    _, J = nlp.get("nlp_jac_g")(w0, p0)
    H = nlp.get("nlp_hess_l")(w0, p0, 1.3, lam)
    np.testing.assert_allclose(J.full(), J_ref, rtol=DENSE_AD_REL, atol=DENSE_AD_REL * np.max(np.abs(J_ref)))
    np.testing.assert_allclose(H.full(), H_ref, rtol=DENSE_AD_REL, atol=DENSE_AD_REL * np.max(np.abs(H_ref)))
    assert prob.adapter.lbg.size == nlp.lbg.size and prob.adapter.lbx.size == prob.layout.size


def guarded_nonconvex_solve(max_regularization: float | None):
    """min x^4 - x^2 from x = 0.01 (where the Hessian is about -2): IPOPT must regularize it."""
    import casadi as ca

    from sloshplan.stages.ocp.solvers import IterationGuard, NlpsolAdapter

    x = ca.MX.sym("x")
    guard = IterationGuard(max_regularization)
    function = ca.nlpsol("nonconvex", "ipopt", {"x": x, "f": x**4 - x**2, "g": x},
                         {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes",
                          "iteration_callback": guard.callback})
    guard.watch(function)
    bounds = [np.array([b]) for b in (-10.0, 10.0, -10.0, 10.0)]
    return NlpsolAdapter("ipopt", function, *bounds, guard=guard).solve(np.full(1, 0.01), np.zeros(0))


def test_the_iteration_guard_stops_a_solve_past_its_regularization_limit():
    from sloshplan.stages.ocp.solvers import REGULARIZED_STATUS

    free = guarded_nonconvex_solve(None)
    assert free.success and abs(free.w[0]) == pytest.approx(np.sqrt(0.5), rel=1e-6)
    stopped = guarded_nonconvex_solve(1e-12)  # any regularization at all is past it
    assert not stopped.success and stopped.status == REGULARIZED_STATUS
    assert stopped.iterations < free.iterations
    assert guarded_nonconvex_solve(1e30).status == free.status  # a limit never reached changes nothing


class _Statistics:
    """A stand-in for an nlpsol Function: only its running statistics."""

    def __init__(self, mu: list[float], regularization: list[float]) -> None:
        self.history = {"mu": mu, "regularization_size": regularization}

    def stats(self) -> dict:
        return {"iterations": self.history}


def test_barrier_stall_is_a_run_of_large_barrier_parameters_at_the_end():
    from sloshplan.stages.ocp.solvers import barrier_stalled

    assert barrier_stalled([1.0, 0.5, 0.2, 0.3], 0.2, 3)
    assert not barrier_stalled([1.0, 0.5, 0.1, 0.3], 0.2, 3)  # broken by one small value
    assert not barrier_stalled([0.5, 0.5], 0.2, 3)  # too few iterations yet
    assert barrier_stalled([1e-3, 0.4, 0.4, 0.4], 0.2, 3)  # a run that starts late counts


def test_the_iteration_guard_names_why_it_stopped_a_solve():
    from sloshplan.stages.ocp.solvers import REGULARIZED_STATUS, STALLED_STATUS, IterationGuard

    stalled = [0.1, 0.6, 0.6, 0.6]
    guard = IterationGuard(1e4, (0.5, 3))
    guard.watch(_Statistics(stalled, [0.0] * 4))
    assert guard.stop_now() and guard.tripped == STALLED_STATUS
    guard = IterationGuard(1e4, (0.5, 3))
    guard.watch(_Statistics(stalled, [0.0, 0.0, 0.0, 2e4]))  # the regularization is read first
    assert guard.stop_now() and guard.tripped == REGULARIZED_STATUS
    for quiet in (IterationGuard(1e4, (0.5, 5)), IterationGuard(1e4), IterationGuard()):
        quiet.watch(_Statistics(stalled, [0.0] * 4))
        assert not quiet.stop_now() and quiet.tripped is None


MULTIPLIER_ABS = 1e-6  # IPOPT at tol 1e-10 against the closed-form KKT multipliers


def projection_solve(index: np.ndarray | None, multipliers=None, options: dict | None = None):
    """min (x0 - 2)^2 + (x1 - a)^2 s.t. x0 + x1 <= 2, x1 >= 0.6 (a: the parameter), through an
    adapter whose solver orders the variables by `index`."""
    import casadi as ca

    from sloshplan.stages.ocp.solvers import NlpsolAdapter

    x, a = ca.SX.sym("x", 2), ca.SX.sym("a")
    order = [0, 1] if index is None else list(index)  # the solver's variable k is canonical order[k]
    xc = ca.vertcat(*[x[order.index(i)] for i in range(2)])
    nlp = {"x": x, "p": a, "f": (xc[0] - 2) ** 2 + (xc[1] - a) ** 2, "g": xc[0] + xc[1]}
    opts = {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes", "ipopt.tol": 1e-10, **(options or {})}
    lbx = np.array([-np.inf, 0.6])[order]
    ubx = np.full(2, np.inf)
    adapter = NlpsolAdapter("ipopt", ca.nlpsol("projection", "ipopt", nlp, opts), lbx, ubx, np.array([-np.inf]),
                            np.array([2.0]), None if index is None else np.asarray(index))
    return adapter, adapter.solve(np.array([0.0, 1.0]), np.array([1.0]), multipliers)


@pytest.mark.parametrize("index", [None, np.array([1, 0])])
def test_a_solve_reports_its_multipliers_in_the_canonical_order(index):
    """KKT of the projection at a = 1: x = (1.4, 0.6), grad f = (-1.2, -0.8) = -(lam_g + lam_x):
    lam_g = 1.2 on x0 + x1 <= 2, lam_x = (0, -0.4) on the lower bound of x1 (CasADi's signs)."""
    _, out = projection_solve(index)
    assert out.success
    np.testing.assert_allclose(out.w, [1.4, 0.6], atol=MULTIPLIER_ABS)
    np.testing.assert_allclose(out.multipliers.lam_x, [0.0, -0.4], atol=MULTIPLIER_ABS)
    np.testing.assert_allclose(out.multipliers.lam_g, [1.2], atol=MULTIPLIER_ABS)


def test_a_solve_resumed_from_an_optimum_starts_from_its_multipliers():
    """Resumed (small warm-start pushes) from its own optimum and multipliers, the same NLP ends at
    once; from the same vector with zero multipliers it iterates. At another parameter (a = 1.5, the
    bound no longer binds: x = (1.25, 0.75)) the resumed solve reaches the new optimum."""
    from sloshplan.stages.ocp.solvers import RESUME_KEYS, Multipliers, Optimum

    _, first = projection_solve(None)
    resume = {"ipopt.warm_start_init_point": "yes", **{f"ipopt.warm_start_{k}": 1e-6 for k in RESUME_KEYS}}
    adapter, _ = projection_solve(None, options=resume)
    optimum = Optimum(first.w, first.multipliers)
    again = adapter.solve(np.array(optimum.w), np.array([1.0]), optimum.multipliers)
    blind = adapter.solve(np.array(optimum.w), np.array([1.0]), Multipliers(np.zeros(2), np.zeros(1)))
    assert again.success and blind.success
    assert again.iterations <= 2 < blind.iterations  # measured: 2 against 12
    moved = adapter.solve(np.array(optimum.w), np.array([1.5]), optimum.multipliers)
    assert moved.success
    np.testing.assert_allclose(moved.w, [1.25, 0.75], atol=MULTIPLIER_ABS)
    with pytest.raises(ValueError, match="lam_x"):
        Optimum(np.zeros(3), first.multipliers)


@pytest.mark.parametrize("warm_start, resume_push", [(False, None), (True, None), (True, 1e-6)])
def test_the_shared_ipopt_options_are_accepted_and_reach_the_optimum(warm_start, resume_push):
    """Both planners' IPOPT options (MUMPS ordering and working space, warm start, resumed solves)
    on the projection: a misspelt option or value would end the solve with Invalid_Option."""
    from sloshplan.stages.ocp.solvers import ipopt_options

    options = ipopt_options(100, 1e-10, warm_start, max_wall_time_s=10.0, resume_push=resume_push)
    assert options["ipopt.mumps_mem_percent"] < 1000  # IPOPT's default maps fresh pages every factorization
    _, out = projection_solve(None, options=options)
    assert out.success, out.status
    np.testing.assert_allclose(out.w, [1.4, 0.6], atol=MULTIPLIER_ABS)


def test_the_compiled_problem_is_keyed_by_the_modules_that_generate_it_not_by_refine():
    """The libraries' key hashes the sources of the generated problem (`path_problem.CODE_FILES`,
    all present); refine.py composes and solves, so an edit there loads the libraries built."""
    stages_dir = Path(path_problem.__file__).resolve().parent.parent
    assert all((stages_dir / name).is_file() for name in path_problem.CODE_FILES)
    assert "ocp/path_problem.py" in path_problem.CODE_FILES and "refine.py" not in path_problem.CODE_FILES
    assert len(path_problem.code_version()) >= 16


def test_the_point_to_point_problem_is_keyed_by_its_problem_module_not_by_the_stage():
    """As for the path problem: p2p.py (options, rounds, glue) is out of the key, the modules
    that generate the point-to-point problem are in, all present."""
    from sloshplan.stages.ocp import p2p_problem

    stages_dir = Path(p2p_problem.__file__).resolve().parent.parent
    assert all((stages_dir / name).is_file() for name in p2p_problem.CODE_FILES)
    assert "ocp/p2p_problem.py" in p2p_problem.CODE_FILES and "p2p.py" not in p2p_problem.CODE_FILES
    shape = p2p_problem.P2pShape("NL", "rk4", 2, 4, 1, 1, False, False, False, False, False, 0, 10)
    assert p2p_problem.library_key(shape)[1].endswith(p2p_problem.code_version())
