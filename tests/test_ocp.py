"""The shared OCP layer: parameter layout, piecewise series, the canonical layout, and problems
compiled once per shape whose scene data are parameters (issue 10)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from sloshplan.stages import refine as refine_mod
from sloshplan.stages import slosh
from sloshplan.stages.artifacts import GeometricPath, SloshLimits, TrayLayout
from sloshplan.stages.laws import initial_law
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
