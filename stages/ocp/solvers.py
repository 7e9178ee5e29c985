"""Solver adapters: one protocol for IPOPT and FATROP, a typed outcome for every solve.

An adapter wraps a CasADi `nlpsol` Function and the map between the problem's canonical
variable vector and the solver's own layout (FATROP orders the variables stage by stage).
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import math
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import casadi as ca
import numpy as np

from sloshplan import budget
from sloshplan.arrays import frozen

logger = logging.getLogger(__name__)

SOLVERS = ("ipopt", "fatrop")
"""ipopt: IPOPT with MUMPS (the default). fatrop: the same NLP laid out stage by stage, compiled to
C and solved by FATROP's Riccati-structured interior point."""


MUMPS_PIVOT_ORDER = 0
"""MUMPS ordering: AMD halves the factorization time of these banded KKT systems (auto picks METIS)."""
MUMPS_MEM_PERCENT = 200
"""MUMPS' working space over its own estimate, in percent (IPOPT's default is 1000, and it raises the
value itself when MUMPS asks for more). With 1000 every factorization of matrix_arc's point-to-point
KKT system (18k rows) mapped fresh pages: 0.4-0.6 s of system time in a 2.8-4.4 s solve of 33
iterations; with 200, 0.01-0.05 s and 2.2-2.6 s, the same iterates."""
WARM_MULT_PUSH = 0.1
"""IPOPT's bound push of the multipliers from a warm start (a stretched law, a spline plan or a
previous optimum). IPOPT's default, 1e-3, stalled MUMPS on a non-binding case."""


RESUME_PUSH = 1.0e-6
"""IPOPT's warm-start pushes (bounds, slacks, multipliers; push and fraction) when a round resumes
from the previous round's optimum: with its multipliers when it solves the same NLP again (a
tightened limit, re-linearized joint rows, a tightened friction margin: parameters), or, in the
point-to-point planner, carried over to the other model's NLP (a model switch).
Point-to-point, the 21 plans of bench/p2p_trajectories.py: sloshing-tightening rounds 12-52 -> 4-9
iterations (Trajectory 2 through volumes, 4 containers: 52 -> 7), model-switch rounds 152 -> 131
over five plans, all rounds 908 -> 737; the same t_end. With 1e-5: 7-10. In the first round too
(from the spline plan, no optimum yet): 737 in all, but mixed (matrix_arc's waypoints 19 -> 34).
The assigned-path OCP: stages.refine.solve_refinement from an Optimum."""
RESUME_KEYS = ("bound_push", "bound_frac", "slack_bound_push", "slack_bound_frac", "mult_bound_push")
"""IPOPT's warm-start pushes (ipopt.warm_start_<key>) a resumed solve sets to its `resume_push`."""


def ipopt_options(max_iterations: int, tolerance: float, warm_start: bool, max_wall_time_s: float | None = None,
                  resume_push: float | None = None) -> dict[str, Any]:
    """IPOPT's options shared by both planners: quiet, adaptive barrier, MUMPS as above; with
    `warm_start`, IPOPT's warm start of the iterate (every start is a plan, not a guess); with
    `resume_push`, a solve that resumes from an optimum and its multipliers: IPOPT's warm start
    with every push (RESUME_KEYS) at that value, so it stays close to where it starts."""
    opts: dict[str, Any] = {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes",
                            "ipopt.max_iter": int(max_iterations), "ipopt.tol": float(tolerance),
                            "ipopt.mu_strategy": "adaptive", "ipopt.linear_solver": "mumps",
                            "ipopt.mumps_pivot_order": MUMPS_PIVOT_ORDER,
                            "ipopt.mumps_mem_percent": MUMPS_MEM_PERCENT}
    if warm_start:
        opts.update({"ipopt.warm_start_init_point": "yes", "ipopt.warm_start_mult_bound_push": WARM_MULT_PUSH})
    if resume_push is not None:
        opts["ipopt.warm_start_init_point"] = "yes"
        opts.update({f"ipopt.warm_start_{k}": float(resume_push) for k in RESUME_KEYS})
    if max_wall_time_s is not None:
        opts["ipopt.max_wall_time"] = float(max_wall_time_s)
    return opts


SETUP_KEPT = ("fatrop",)
"""Solvers whose set-up from a compiled library is kept on disk next to it (`library_nlpsol`):
FATROP's interface set-up takes 0.28-0.30 s on matrix_arc's library, loading the kept one 0.05 s
(the same iterates); IPOPT's set-up takes 0.02 s."""
SETUP_SUFFIX = ".nlpsol"
"""A kept set-up is `<library stem>.<hash of the solver, its options and the library>.nlpsol`."""


def library_nlpsol(name: str, solver: str, library: str, opts: dict[str, Any]) -> Any:
    """`casadi.nlpsol(name, solver, library, opts)`, for SETUP_KEPT solvers (and options without
    Python callbacks) loaded from the set-up an earlier process kept next to the library, else
    set up and then kept (written atomically; a read-only cache keeps nothing). A kept set-up
    that does not load is set up again and replaced."""
    if solver not in SETUP_KEPT or any(callable(v) or isinstance(v, ca.Function) for v in opts.values()):
        return ca.nlpsol(name, solver, library, opts)
    lib = Path(library)
    key = repr((name, solver, str(lib.resolve()), sorted(opts.items()), ca.__version__))
    kept = lib.with_name(f"{lib.stem}.{hashlib.sha256(key.encode()).hexdigest()[:16]}{SETUP_SUFFIX}")
    if kept.exists():
        try:
            return ca.Function.load(str(kept))
        except RuntimeError as exc:
            logger.info("the kept solver set-up %s does not load (%s); setting it up again", kept.name,
                        str(exc).strip().splitlines()[-1][:120])
    function = ca.nlpsol(name, solver, library, opts)
    tmp = kept.with_name(f".{kept.name}.{os.getpid()}")
    try:
        function.save(str(tmp))
        os.replace(tmp, kept)
    except (OSError, RuntimeError) as exc:
        logger.debug("not keeping the solver set-up %s: %s", kept.name, exc)
        with contextlib.suppress(OSError):
            os.unlink(tmp)
    return function


@dataclass(frozen=True)
class Multipliers:
    """A solve's Lagrange multipliers: of the variable bounds (`lam_x`, canonical order) and of the
    constraints (`lam_g`, the adapter's row order). Signs as CasADi's nlpsol reports them."""

    lam_x: np.ndarray
    lam_g: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "lam_x", frozen(self.lam_x, shape=(None,), name="lam_x", finite=False))
        object.__setattr__(self, "lam_g", frozen(self.lam_g, shape=(None,), name="lam_g", finite=False))


@dataclass(frozen=True)
class SolveOutcome:
    """What one solve returned: the canonical vector, the solver's status and its cost, and its
    multipliers (None: the adapter does not report them)."""

    w: np.ndarray
    success: bool
    status: str
    iterations: int
    wall_s: float
    cost: float
    solver: str
    multipliers: Multipliers | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "w", frozen(self.w, shape=(None,), name="w", finite=False))


@dataclass(frozen=True)
class Optimum:
    """An optimum as the start of another solve of its NLP (other parameters), or carried over to a
    similar NLP: the vector and, where they are known, the multipliers the solve ended with. A
    resuming solver starts from them, close to where they are."""

    w: np.ndarray
    multipliers: Multipliers | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "w", frozen(self.w, shape=(None,), name="w", finite=False))
        if self.multipliers is not None and self.multipliers.lam_x.size != self.w.size:
            raise ValueError("Optimum: multipliers with one lam_x per variable of w")

    def fits(self, n_w: int, n_g: int) -> bool:
        """Whether it can start a solve of an NLP of `n_w` variables and `n_g` constraints (its
        multipliers too, where it has them)."""
        lam = self.multipliers
        return self.w.size == n_w and (lam is None or lam.lam_g.size == n_g)


class SolverAdapter(Protocol):
    """Solve from a canonical start vector with a parameter vector (and, where the solver takes
    them, the multipliers to start from)."""

    name: str

    def solve(self, w0: np.ndarray, params: np.ndarray, multipliers: Multipliers | None = None) -> SolveOutcome: ...


FATROP_RETURN_FLAGS = ("Success", "MaxIterExceeded", "StopAtTinyStep", "StopAtAcceptablePoint", "LocalInfeasibility",
                       "FeasiblePointFound", "DivergingIterates", "ErrorInStepComputation", "InvalidOption",
                       "InternalError", "Unknown")
"""FATROP's return codes in order (its IpSolverReturnFlag; 1 when a solve reaches fatrop.max_iter)."""


def status_text(solver_name: str, stats: dict[str, Any]) -> str:
    """The solver's return status as text (FATROP reports an integer code, 0 on success:
    `fatrop_code_<n>_<its name>`)."""
    status = stats.get("return_status", stats.get("success"))
    if solver_name == "fatrop":
        if stats.get("success", False):
            return "Solve_Succeeded"
        known = type(status) is int and 0 <= status < len(FATROP_RETURN_FLAGS)
        return f"fatrop_code_{status}" + (f"_{FATROP_RETURN_FLAGS[status]}" if known else "")
    return str(status)


REGULARIZATION_LIMIT = 1.0e4
"""IPOPT's Hessian regularization past which a guarded solve is stopped as lost. Measured maxima
of converging solves: reference scenes 1.7, the awkward-scene suite 1e2; a warm-barrier solve of
the arc (8 containers, sloshing not binding) that diverged passed 1e4 at its 17th iteration, and
MUMPS then took seconds per iteration on its regularized, ill-conditioned systems."""
REGULARIZED_STATUS = "Hessian_Regularization_Limit"
"""The status of a solve the guard stopped at REGULARIZATION_LIMIT."""
BARRIER_STALL = (0.1, 30)
"""(mu, iterations): a guarded solve whose barrier parameter stayed at or above mu for that many
consecutive iterations is stopped as lost (STALLED_STATUS). Measured on the warm-barrier solves
of the 15 data scenes, the awkward-scene and friction suites and the splines through Trajectory
2's waypoints and 50 mm volumes: the longest such run of a converging solve is 21 iterations
(tiny_move, loose_row); the lost first solves through Trajectory 2's volumes (4, 6, 8 containers)
hold mu at 0.1-0.6 for 70-82 iterations until the 80-iteration cap."""
STALLED_STATUS = "Barrier_Stalled"
"""The status of a solve the guard stopped at BARRIER_STALL."""
LOST_STATUSES = (REGULARIZED_STATUS, STALLED_STATUS)
"""The statuses of a solve the guard stopped as lost (not by the clock)."""


def barrier_stalled(mu: Any, floor: float, iterations: int) -> bool:
    """Whether the last `iterations` barrier parameters are all >= `floor`."""
    return len(mu) >= iterations and min(mu[-iterations:]) >= floor


class IterationGuard:
    """IPOPT's iteration callback: asks the solver to stop at the solve window's deadline
    (`budget.solve_window`) and, for a solve that may be lost, once IPOPT regularizes the Hessian
    past `max_regularization` or its barrier parameter stalls (`barrier_stall`: (mu, iterations)).
    After the solve `tripped` holds the status of the stop (None: not stopped as lost). Attach
    the solver with `watch` before solving; the guard reads the solver's running statistics."""

    def __init__(self, max_regularization: float | None = None,
                 barrier_stall: tuple[float, int] | None = None) -> None:
        self.max_regularization = max_regularization
        self.barrier_stall = barrier_stall
        self.function: Any = None
        self.tripped: str | None = None
        self.callback = _GuardCallback(self)

    def watch(self, function: Any) -> None:
        self.function = function

    def stop_now(self) -> bool:
        if budget.solve_expired():
            return True
        if self.function is None or (self.max_regularization is None and self.barrier_stall is None):
            return False
        history = self.function.stats().get("iterations", {})
        sizes = history.get("regularization_size", [])
        if self.max_regularization is not None and sizes and sizes[-1] > self.max_regularization:
            self.tripped = REGULARIZED_STATUS
        elif self.barrier_stall is not None and barrier_stalled(history.get("mu", []), *self.barrier_stall):
            self.tripped = STALLED_STATUS
        return self.tripped is not None


class _GuardCallback(ca.Callback):
    """IPOPT's iteration callback: returns 1 (stop) once `guard.stop_now()` says so."""

    def __init__(self, guard: IterationGuard) -> None:
        ca.Callback.__init__(self)
        self.guard = guard
        self.construct("sloshplan_iteration_guard", {})

    def get_n_in(self) -> int:
        return ca.nlpsol_n_out()

    def get_n_out(self) -> int:
        return 1

    def get_name_in(self, i: int) -> str:
        return ca.nlpsol_out(i)

    def get_name_out(self, i: int) -> str:
        return "ret"

    def get_sparsity_in(self, i: int) -> Any:
        return ca.Sparsity(0, 0)  # the iterate is not needed: the clock and the solver's statistics

    def eval(self, arg: Any) -> list[int]:
        return [1 if self.guard.stop_now() else 0]


UNINTERRUPTIBLE = ("fatrop",)
"""Solvers with no iteration callback and no time limit (FATROP 1.1.8), which may never return:
from a start with an Inf constraint value (and so a NaN Hessian) FATROP ran for 10 minutes at
iteration 0 (the semicircle scene with a 1 nm radius), and on a 1e-9 m fill height past 100 s
(then killed) inside its 9th iteration, every value finite. Their adapter (1) evaluates the objective and the
constraints at the start first (1.7 ms on matrix_arc, 1% of a re-plan) and returns
NONFINITE_START_STATUS without calling the solver, and (2) inside a solve window
(`budget.solve_window`) runs the call in a thread it waits for until the window's deadline; past
it the solve is abandoned (ABANDONED_STATUS) and the thread runs on, as a daemon, until the
solver returns or the process ends."""
NONFINITE_START_STATUS = "Nonfinite_Start"
"""The status of a solve not started: the objective or a constraint is NaN or infinite at the start."""
ABANDONED_STATUS = "Maximum_WallTime_Exceeded"
"""The status of a solve abandoned at its window's deadline (IPOPT's name for its own stop there)."""
BUSY_STATUS = "Solver_Busy"
"""The status of a solve refused because an abandoned solve of the same solver still runs (its
memory and statistics are in use); the round goes to the fallback solver."""
_ABANDONED: dict[int, threading.Thread] = {}
"""id of an nlpsol Function -> the thread of its abandoned solve."""


@dataclass(frozen=True)
class NlpsolAdapter:
    """A CasADi nlpsol Function with its bounds; `index` maps the canonical vector to the
    solver's layout (solver vector = canonical[index]; None: the same layout)."""

    name: str
    function: Any
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    index: np.ndarray | None = None
    guard: IterationGuard | None = None

    def solve(self, w0: np.ndarray, params: np.ndarray, multipliers: Multipliers | None = None) -> SolveOutcome:
        """Solve from `w0` (canonical); with `multipliers`, start from them too (what the solver
        does with them is its warm-start options'). Multipliers are reported, and taken, only where
        the solver's variables are the canonical ones reordered (FATROP's stage layout repeats some)."""
        x0 = self._to_solver(w0)
        permuted = x0.size == w0.size
        if multipliers is not None and not permuted:
            raise ValueError(f"{self.name}: its variables are not the canonical ones reordered; no multipliers")
        start = {} if multipliers is None else {"lam_x0": self._to_solver(multipliers.lam_x),
                                                "lam_g0": multipliers.lam_g}
        if self.guard is not None:
            self.guard.tripped = None
        t0 = time.perf_counter()
        refused = self._refusal(x0, params)
        sol = None if refused else self._call(dict(x0=x0, lbx=self.lbx, ubx=self.ubx, lbg=self.lbg, ubg=self.ubg,
                                                   p=params, **start))
        wall = time.perf_counter() - t0
        if sol is None:
            return SolveOutcome(w=np.asarray(w0, float), success=False, status=refused or ABANDONED_STATUS,
                                iterations=0 if refused else -1, wall_s=wall, cost=math.nan, solver=self.name)
        stats = self.function.stats()
        tripped = None if self.guard is None else self.guard.tripped
        status = tripped or status_text(self.name, stats)
        ends = None
        if permuted:
            ends = Multipliers(self._to_canonical(np.asarray(sol["lam_x"]).ravel(), w0.size),
                               np.asarray(sol["lam_g"]).ravel())
        return SolveOutcome(w=self._to_canonical(np.asarray(sol["x"]).ravel(), w0.size),
                            success=bool(stats.get("success", False)), status=status,
                            iterations=int(stats.get("iter_count", -1)), wall_s=wall, cost=float(sol["f"]),
                            solver=self.name, multipliers=ends)

    def _refusal(self, x0: np.ndarray, params: np.ndarray) -> str | None:
        """The status of a solve that is not started (None: start it)."""
        running = _ABANDONED.get(id(self.function))
        if running is not None:
            if running.is_alive():
                logger.warning("%s: an abandoned solve of this problem still runs; not solving", self.name)
                return BUSY_STATUS
            del _ABANDONED[id(self.function)]
        if self.name in UNINTERRUPTIBLE and not self._finite_at(x0, params):
            logger.info("%s: the NLP is not finite at the start; not solving", self.name)
            return NONFINITE_START_STATUS
        return None

    def _call(self, args: dict[str, Any]) -> Any:
        """The solver's result, or None when an UNINTERRUPTIBLE solver's call outlived the solve
        window (the call is abandoned to its thread)."""
        left = budget.solve_left_s()
        if self.name not in UNINTERRUPTIBLE or not math.isfinite(left):
            return self.function(**args)
        box: dict[str, Any] = {}

        def work() -> None:
            try:
                box["sol"] = self.function(**args)
            except BaseException as exc:  # handed to the caller's thread
                box["exc"] = exc

        thread = threading.Thread(target=work, name=f"sloshplan-{self.name}-solve", daemon=True)
        thread.start()
        thread.join(max(left, 0.0))
        if thread.is_alive():
            _ABANDONED[id(self.function)] = thread
            logger.warning("%s: the solve outlived its window (%.1f s); abandoned to its thread", self.name, left)
            return None
        if "exc" in box:
            raise box["exc"]
        return box["sol"]

    def _finite_at(self, x0: np.ndarray, params: np.ndarray) -> bool:
        """Whether the objective and every constraint are finite at `x0` (the solver's layout)."""
        x, p = ca.DM(x0), ca.DM(params)  # converted once for both
        f = self.function.get_function("nlp_f")(x, p)
        g = self.function.get_function("nlp_g")(x, p)
        return bool(np.all(np.isfinite(np.asarray(f))) and np.all(np.isfinite(np.asarray(g))))

    def _to_solver(self, v: np.ndarray) -> np.ndarray:
        return np.asarray(v) if self.index is None else np.asarray(v)[self.index]

    def _to_canonical(self, v: np.ndarray, size: int) -> np.ndarray:
        if self.index is None:
            return v
        out = np.empty(size)
        out[self.index] = v
        return out


__all__ = ["SOLVERS", "SETUP_KEPT", "SETUP_SUFFIX", "library_nlpsol", "SolveOutcome", "Multipliers", "Optimum",
           "SolverAdapter", "NlpsolAdapter", "IterationGuard", "REGULARIZATION_LIMIT", "REGULARIZED_STATUS",
           "BARRIER_STALL", "STALLED_STATUS", "LOST_STATUSES", "barrier_stalled", "status_text", "ipopt_options",
           "FATROP_RETURN_FLAGS",
           "RESUME_PUSH", "RESUME_KEYS", "MUMPS_PIVOT_ORDER", "MUMPS_MEM_PERCENT", "WARM_MULT_PUSH",
           "NONFINITE_START_STATUS", "UNINTERRUPTIBLE", "ABANDONED_STATUS", "BUSY_STATUS"]
