"""A solver that cannot be stopped (FATROP: no iteration callback, no time limit) is still bounded:
it is not started where the NLP is not finite, and a solve that outlives its window is abandoned
at the deadline (its thread runs on; the same solver is refused until it returns)."""

from __future__ import annotations

import shutil
import threading
from dataclasses import replace

import numpy as np
import pytest

from sloshplan import budget
from sloshplan.errors import SolverError
from sloshplan.stages import slosh
from sloshplan.stages.artifacts import GeometricPath, SloshLimits, TrayLayout
from sloshplan.stages.laws import initial_law
from sloshplan.stages.ocp import solvers
from sloshplan.stages.ocp.solvers import (ABANDONED_STATUS, BUSY_STATUS, NONFINITE_START_STATUS, NlpsolAdapter)
from sloshplan.stages.path import clamped_uniform_knots
from sloshplan.stages.refine import RefineOptions, refine

N_W = 3
HELD_S = 30.0
"""How long a held solve waits for its release: far past every window below (a hang guard)."""


class FakeSolver:
    """An nlpsol stand-in: g(x) = 1 / x[0]; a call returns x0 (optionally held until released)."""

    def __init__(self, hold: bool = False):
        self.release = threading.Event()
        self.hold = hold
        self.calls = 0
        self.returned = 0

    def get_function(self, name):
        return {"nlp_f": lambda x, p: float(np.sum(np.asarray(x) ** 2)),
                "nlp_g": lambda x, p: np.array([1.0 / x[0] if x[0] != 0 else np.inf])}[name]

    def __call__(self, **args):
        self.calls += 1
        if self.hold:
            self.release.wait(HELD_S)
        self.returned += 1
        return {"x": args["x0"], "lam_x": np.zeros(N_W), "lam_g": np.zeros(1), "f": 0.0}

    def stats(self):
        return {"success": True, "iter_count": 3, "return_status": 0}


def adapter(fake: FakeSolver, name: str = "fatrop") -> NlpsolAdapter:
    inf = np.full(N_W, np.inf)
    return NlpsolAdapter(name, fake, -inf, inf, np.zeros(1), np.ones(1))


def test_a_start_where_the_nlp_is_not_finite_is_never_handed_to_fatrop():
    fake = FakeSolver()
    out = adapter(fake).solve(np.zeros(N_W), np.zeros(0))
    assert (out.success, out.status, out.iterations, fake.calls) == (False, NONFINITE_START_STATUS, 0, 0)
    out = adapter(fake).solve(np.ones(N_W), np.zeros(0))
    assert out.success and out.iterations == 3 and fake.calls == 1
    ipopt = FakeSolver()  # IPOPT reports non-finite values itself (Invalid_Number_Detected)
    assert adapter(ipopt, "ipopt").solve(np.zeros(N_W), np.zeros(0)).success and ipopt.calls == 1


def test_a_fatrop_solve_past_its_window_is_abandoned_and_the_solver_refused_until_it_returns():
    fake = FakeSolver(hold=True)
    ad = adapter(fake)
    with budget.solve_window(0.2):
        out = ad.solve(np.ones(N_W), np.zeros(0))
    assert (out.success, out.status, out.iterations) == (False, ABANDONED_STATUS, -1)
    assert fake.calls == 1 and fake.returned == 0  # the solve still runs in its thread
    with budget.solve_window(0.2):
        busy = ad.solve(np.ones(N_W), np.zeros(0))
    assert busy.status == BUSY_STATUS and fake.calls == 1
    fake.release.set()
    thread = solvers._ABANDONED[id(fake)]
    thread.join(HELD_S)
    assert fake.returned == 1
    with budget.solve_window(5.0):
        again = ad.solve(np.ones(N_W), np.zeros(0))
    assert again.success and fake.calls == 2


def test_outside_a_solve_window_the_solver_is_called_directly():
    fake, seen = FakeSolver(), []
    out = adapter(_Recording(fake, seen)).solve(np.ones(N_W), np.zeros(0))
    assert out.success and seen == [True]
    with budget.solve_window(5.0):
        adapter(_Recording(fake, seen)).solve(np.ones(N_W), np.zeros(0))
    assert seen == [True, False]


class _Recording:
    """A FakeSolver whose calls note whether they ran on the main thread."""

    def __init__(self, fake: FakeSolver, seen: list):
        self.fake, self.seen = fake, seen

    def get_function(self, name):
        return self.fake.get_function(name)

    def __call__(self, **args):
        self.seen.append(threading.current_thread() is threading.main_thread())
        return FakeSolver.__call__(self.fake, **args)

    def stats(self):
        return self.fake.stats()


class _Held:
    """A real nlpsol Function whose calls wait for `release` first."""

    def __init__(self, function, release: threading.Event):
        self.function, self.release = function, release
        self.finished = False

    def get_function(self, name):
        return self.function.get_function(name)

    def __call__(self, **args):
        self.release.wait(HELD_S)
        out = self.function(**args)
        self.finished = True
        return out

    def stats(self):
        return self.function.stats()


@pytest.mark.skipif(shutil.which("gcc") is None, reason="FATROP needs the OCP compiled (gcc)")
def test_a_fatrop_round_that_never_returns_ends_at_max_solve_s(tmp_path, monkeypatch):
    """The refine stage: FATROP held past optimizer.max_solve_s is a SolverError naming the limit
    (no IPOPT fallback: the time is spent), raised while the FATROP call still waits."""
    monkeypatch.setenv("SLOSHPLAN_CACHE_DIR", str(tmp_path / "jit"))
    release, held = threading.Event(), []
    real_call = NlpsolAdapter._call

    def held_call(self, args):
        if self.name != "fatrop":
            return real_call(self, args)
        slow = replace(self, function=_Held(self.function, release))
        held.append(slow.function)
        return real_call(slow, args)

    monkeypatch.setattr(NlpsolAdapter, "_call", held_call)
    path = GeometricPath(clamped_uniform_knots(5, 3), np.array([[0.0, 0.0, 0.0], [0.0, 0.05, 0.12],
                         [0.05, 0.2, 0.2], [0.1, 0.35, 0.12], [0.1, 0.4, 0.0]]), 3, 0.0, np.pi / 2)
    opts = RefineOptions(model="NL", n_intervals=12, jit="on", solver="fatrop", max_solve_s=0.5)
    try:
        with pytest.raises(SolverError, match="max_solve_s .* abandoned") as info:
            refine(path, None, TrayLayout.row(2, 0.09), slosh.container_constants(0.035, 0.040), SloshLimits(0.015),
                   opts, guess=initial_law("poly5", 2.0))
        assert info.value.status == "max_solve_s exceeded" and info.value.solver == "fatrop"
        assert held and not held[0].finished
    finally:
        release.set()
