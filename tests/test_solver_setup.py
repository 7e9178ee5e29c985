"""A compiled problem's FATROP set-up, kept next to its library: a later process loads it instead
of setting the solver up again, with the same solution; a broken kept set-up is replaced."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from sloshplan import jit
from sloshplan.stages.ocp import solvers

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="needs a C compiler")

N, H = 4, 0.5  # stages, step (s): a double integrator from rest at 0 to rest at 1
SAME_X_ABS = 1e-12


def _library() -> str:
    """The NLP functions FATROP's CasADi interface reads, stage by stage: w = [x_0, u_0, ..., x_N]
    (x = [position, velocity]), g = the gaps x_{k+1} - F(x_k, u_k), cost sum u^2."""
    import casadi as ca

    w, p = ca.SX.sym("x", 3 * N + 2), ca.SX.sym("p", 0)
    lam_f, lam_g = ca.SX.sym("lam_f"), ca.SX.sym("lam_g", 2 * N)
    x = [w[3 * k:3 * k + 2] for k in range(N + 1)]
    u = [w[3 * k + 2] for k in range(N)]
    g = ca.vertcat(*[x[k + 1] - ca.vertcat(x[k][0] + H * x[k][1], x[k][1] + H * u[k]) for k in range(N)])
    f = ca.sumsqr(ca.vertcat(*u))
    lag = lam_f * f + ca.dot(lam_g, g)
    hess, grad = ca.hessian(lag, w)
    functions = [ca.Function("nlp", [w, p], [f, g], ["x", "p"], ["f", "g"]),
                 ca.Function("nlp_f", [w, p], [f], ["x", "p"], ["f"]),
                 ca.Function("nlp_g", [w, p], [g], ["x", "p"], ["g"]),
                 ca.Function("nlp_grad_f", [w, p], [ca.gradient(f, w)], ["x", "p"], ["grad_f_x"]),
                 ca.Function("nlp_grad", [w, p, lam_f, lam_g], [f, g, grad, ca.gradient(lag, p)],
                             ["x", "p", "lam_f", "lam_g"], ["f", "g", "grad_gamma_x", "grad_gamma_p"]),
                 ca.Function("nlp_jac_g", [w, p], [g, ca.jacobian(g, w)], ["x", "p"], ["g", "jac_g_x"]),
                 ca.Function("nlp_hess_l", [w, p, lam_f, lam_g], [grad, hess], ["x", "p", "lam_f", "lam_g"],
                             ["grad_gamma_x", "hess_gamma_x_x"])]
    cg = ca.CodeGenerator("tiny_ocp", {"with_header": False})
    for fn in functions:
        cg.add(fn)
    library, _ = jit.compiled_library(cg.dump(), "tiny_fatrop")
    return str(library)


def _solve(function) -> np.ndarray:
    inf = np.inf
    lbx, ubx = np.full(3 * N + 2, -inf), np.full(3 * N + 2, inf)
    lbx[[0, 1]] = ubx[[0, 1]] = [0.0, 0.0]
    lbx[[-2, -1]] = ubx[[-2, -1]] = [1.0, 0.0]
    sol = function(x0=np.zeros(3 * N + 2), lbx=lbx, ubx=ubx, lbg=np.zeros(2 * N), ubg=np.zeros(2 * N))
    assert function.stats()["success"]
    return np.asarray(sol["x"]).ravel()


def _options() -> dict:
    return {"structure_detection": "auto", "equality": [True] * (2 * N), "print_time": False,
            "fatrop.print_level": 0, "fatrop.tol": 1e-10}


def test_the_set_up_is_kept_and_a_later_one_loads_it_with_the_same_solution(tmp_path, monkeypatch):
    import casadi as ca

    monkeypatch.setenv("SLOSHPLAN_CACHE_DIR", str(tmp_path))
    library = _library()
    fresh = _solve(ca.nlpsol("refine", "fatrop", library, _options()))
    first = solvers.library_nlpsol("refine", "fatrop", library, _options())
    kept = list(tmp_path.glob(f"*{solvers.SETUP_SUFFIX}"))
    assert len(kept) == 1 and kept[0].name.startswith(library.split("/")[-1][:-3] + ".")
    loaded = solvers.library_nlpsol("refine", "fatrop", library, _options())
    np.testing.assert_allclose(_solve(first), fresh, atol=SAME_X_ABS)
    np.testing.assert_allclose(_solve(loaded), fresh, atol=SAME_X_ABS)
    u = fresh[2:3 * N:3]
    assert fresh[-2] == pytest.approx(1.0) and u == pytest.approx(-u[::-1])  # rest to rest: antisymmetric
    assert list(tmp_path.glob(f"*{solvers.SETUP_SUFFIX}")) == kept

    other = {**_options(), "fatrop.tol": 1e-9}  # other options: another kept set-up
    solvers.library_nlpsol("refine", "fatrop", library, other)
    assert len(list(tmp_path.glob(f"*{solvers.SETUP_SUFFIX}"))) == 2


def test_a_kept_set_up_that_does_not_load_is_replaced(tmp_path, monkeypatch):
    monkeypatch.setenv("SLOSHPLAN_CACHE_DIR", str(tmp_path))
    library = _library()
    solvers.library_nlpsol("refine", "fatrop", library, _options())
    (kept,) = tmp_path.glob(f"*{solvers.SETUP_SUFFIX}")
    kept.write_bytes(b"not a casadi function")
    x = _solve(solvers.library_nlpsol("refine", "fatrop", library, _options()))
    assert x[-2] == pytest.approx(1.0) and kept.stat().st_size > 1000


def test_solvers_not_listed_or_with_a_python_callback_are_set_up_every_time(tmp_path, monkeypatch):
    import casadi as ca

    monkeypatch.setenv("SLOSHPLAN_CACHE_DIR", str(tmp_path))
    library = _library()
    monkeypatch.setattr(solvers, "SETUP_KEPT", ())
    x = _solve(solvers.library_nlpsol("refine", "fatrop", library, _options()))
    assert x[-2] == pytest.approx(1.0) and not list(tmp_path.glob(f"*{solvers.SETUP_SUFFIX}"))
    monkeypatch.setattr(solvers, "SETUP_KEPT", ("fatrop",))
    made = []
    monkeypatch.setattr(ca, "nlpsol", lambda *args: made.append(args) or "solver")
    assert solvers.library_nlpsol("refine", "fatrop", library, {"iteration_callback": lambda *a: 0}) == "solver"
    assert len(made) == 1 and not list(tmp_path.glob(f"*{solvers.SETUP_SUFFIX}"))
