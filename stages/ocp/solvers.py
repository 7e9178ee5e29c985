"""Solver adapters: one protocol for IPOPT and FATROP, a typed outcome for every solve.

An adapter wraps a CasADi `nlpsol` Function and the map between the problem's canonical
variable vector and the solver's own layout (FATROP orders the variables stage by stage).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from sloshplan.arrays import frozen

logger = logging.getLogger(__name__)

SOLVERS = ("ipopt", "fatrop")
"""ipopt: IPOPT with MUMPS (the default). fatrop: the same NLP laid out stage by stage, compiled to
C and solved by FATROP's Riccati-structured interior point."""


@dataclass(frozen=True)
class SolveOutcome:
    """What one solve returned: the canonical vector, the solver's status and its cost."""

    w: np.ndarray
    success: bool
    status: str
    iterations: int
    wall_s: float
    cost: float
    solver: str

    def __post_init__(self) -> None:
        object.__setattr__(self, "w", frozen(self.w, shape=(None,), name="w", finite=False))


class SolverAdapter(Protocol):
    """Solve from a canonical start vector with a parameter vector."""

    name: str

    def solve(self, w0: np.ndarray, params: np.ndarray) -> SolveOutcome: ...


def status_text(solver_name: str, stats: dict[str, Any]) -> str:
    """The solver's return status as text (FATROP reports an integer code, 0 on success)."""
    status = stats.get("return_status", stats.get("success"))
    if solver_name == "fatrop":
        return "Solve_Succeeded" if stats.get("success", False) else f"fatrop_code_{status}"
    return str(status)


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

    def solve(self, w0: np.ndarray, params: np.ndarray) -> SolveOutcome:
        x0 = w0 if self.index is None else w0[self.index]
        t0 = time.perf_counter()
        sol = self.function(x0=x0, lbx=self.lbx, ubx=self.ubx, lbg=self.lbg, ubg=self.ubg, p=params)
        wall = time.perf_counter() - t0
        stats = self.function.stats()
        w = np.asarray(sol["x"]).ravel()
        if self.index is not None:
            w_c = np.empty(w0.size)
            w_c[self.index] = w
            w = w_c
        return SolveOutcome(w=w, success=bool(stats.get("success", False)), status=status_text(self.name, stats),
                            iterations=int(stats.get("iter_count", -1)), wall_s=wall, cost=float(sol["f"]),
                            solver=self.name)


__all__ = ["SOLVERS", "SolveOutcome", "SolverAdapter", "NlpsolAdapter", "status_text"]
