"""Resource budgets of a run: a wall-time limit and a memory limit, and the estimates checked
against them before every large allocation.

The pipeline activates one :class:`Budget` per run (`activate`); the stages ask it, at the few
places where a scene value decides how much is allocated or how long a loop runs:

- `require_memory(nbytes, what=..., key=...)` before a large array (sloshing check samples,
  export samples, OCP size, path samples): past `max_memory_mb` it raises, naming the key;
- `check_time(where)` between stages and OCP rounds: past `max_run_s` it raises `BudgetError`;
- `solve_limit_s(max_solve_s)` / `solve_window(limit_s)` around a solver call, and
  `solve_expired()`, which IPOPT's iteration guard (`stages.ocp.solvers.IterationGuard`) reads
  to stop the solve at that deadline.

A backstop timer (SIGALRM, main thread only, at the end of the budget) raises
`BudgetError` in Python code that overran its estimate; it never fires inside a solver window
(the solver's own limit stops it there). Without an active budget nothing is limited, except
memory by `DEFAULT_MAX_MEMORY_MB`.
"""

from __future__ import annotations

import contextlib
import logging
import math
import signal
import threading
import time
from dataclasses import dataclass
from typing import Any, Iterator

from sloshplan.errors import BudgetError, SceneError, SloshplanError

logger = logging.getLogger(__name__)

DEFAULT_MAX_RUN_S = 60.0
"""Default wall-time budget of a whole run (s): no scene runs past it before it exits."""
DEFAULT_MAX_SOLVE_S = 30.0
"""Default wall-time limit of one OCP solve (s), `optimizer.max_solve_s`."""
DEFAULT_MAX_MEMORY_MB = 400.0
"""Default memory budget of the large arrays of a run (MB), `budget.max_memory_mb`."""
RESERVE_S = 5.0
"""The stages' deadline comes this long before the end of the budget (s): time to write
report.json and exit. The backstop timer fires at the end of the budget itself."""
_PROCESS_START = time.monotonic()
OCP_DOUBLES_PER_BLOCK_ENTRY = 10.0
"""Calibration of `ocp_bytes`: Trajectory 1A-8 (block of 32) from 300 to 1200 intervals grew the
peak resident memory by 53 kB per interval; the estimate is 82 kB."""
BYTES_PER_MB = 1024.0 * 1024.0
FLOAT_BYTES = 8


@dataclass(frozen=True)
class Budget:
    """Limits of one run: wall time (s, None: unlimited) and memory of the large arrays (MB)."""

    max_run_s: float | None = DEFAULT_MAX_RUN_S
    max_memory_mb: float = DEFAULT_MAX_MEMORY_MB
    started_at: float | None = None  # time.monotonic() the budget counts from (None: activation)
    time_key: str = "budget.max_run_s"
    memory_key: str = "budget.max_memory_mb"

    @property
    def max_bytes(self) -> float:
        return self.max_memory_mb * BYTES_PER_MB


class _State(threading.local):
    """Per thread (runs in threads of one process each have their own budget)."""

    budget: Budget = Budget(max_run_s=None)
    deadline: float = math.inf  # time.monotonic() at which the run's budget ends
    solve_deadline: float = math.inf
    in_solve: bool = False


_STATE = _State()


def current() -> Budget:
    """The active budget (unlimited time and the default memory budget outside a run)."""
    return _STATE.budget


def remaining_s() -> float:
    """Seconds left of the run's budget (inf without one)."""
    return _STATE.deadline - time.monotonic()


def process_start() -> float:
    """time.monotonic() when this module was first imported (the CLI imports it at start-up)."""
    return _PROCESS_START


def _backstop(signum: int, frame: Any) -> None:  # pragma: no cover - timing dependent
    if _STATE.in_solve:
        return  # the solver's own limit stops it; check_time() reports afterwards
    b = _STATE.budget
    raise BudgetError(f"the run used up its time budget of {b.max_run_s:g} s ({b.time_key})",
                      key=b.time_key, limit=b.max_run_s)


def overrun_in(exc: BaseException | None) -> BudgetError | None:
    """The backstop's BudgetError in `exc` or in the foreign exceptions wrapping it, else None. A
    signal handler's exception raised while a C extension runs Python code (CasADi's
    DM.__array__, say) comes back wrapped: SystemError "... returned a result with an exception
    set", the BudgetError its cause. The search stops at the first SloshplanError (it is its
    own answer: another error the code raised while handling an overrun stays that error)."""
    seen: set[int] = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, SloshplanError):
            return exc if isinstance(exc, BudgetError) else None
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return None


@contextlib.contextmanager
def activate(budget: Budget) -> Iterator[Budget]:
    """Make `budget` the active one for the block; its clock starts now. Nested blocks keep the
    earlier deadline if it comes first. The backstop timer is armed only in the main thread and
    only if nobody else uses SIGALRM."""
    previous = (_STATE.budget, _STATE.deadline)
    start = time.monotonic() if budget.started_at is None else budget.started_at
    reserve = min(RESERVE_S, 0.1 * budget.max_run_s) if budget.max_run_s is not None else 0.0
    deadline = math.inf if budget.max_run_s is None else start + budget.max_run_s - reserve
    _STATE.budget = budget
    _STATE.deadline = min(deadline, previous[1])
    armed = False
    old_handler: Any = None
    if (math.isfinite(_STATE.deadline) and _STATE.deadline < previous[1]
            and threading.current_thread() is threading.main_thread()):
        with contextlib.suppress(ValueError, OSError):
            if signal.getsignal(signal.SIGALRM) in (signal.SIG_DFL, None):
                old_handler = signal.signal(signal.SIGALRM, _backstop)
                signal.setitimer(signal.ITIMER_REAL, max(remaining_s() + reserve, 1e-3))
                armed = True
    try:
        yield budget
    finally:
        if armed:
            signal.setitimer(signal.ITIMER_REAL, 0.0)
            signal.signal(signal.SIGALRM, old_handler)
        _STATE.budget, _STATE.deadline = previous


def check_time(where: str) -> None:
    """Raise BudgetError if the run's time budget is used up (`where`: e.g. 'round 3')."""
    left = remaining_s()
    if left <= 0.0:
        b = _STATE.budget
        raise BudgetError(f"the run used up its time budget of {b.max_run_s:g} s ({b.time_key}) "
                          f"before {where}", key=b.time_key, limit=b.max_run_s, where=where)


def solve_limit_s(max_solve_s: float | None) -> float:
    """Wall-time limit of the next solve: `max_solve_s`, or less if the run's budget ends first.
    Raises BudgetError (naming the budget's key) when the run's time is already used up."""
    check_time("the solve")
    limit = math.inf if max_solve_s is None else float(max_solve_s)
    return min(limit, remaining_s())


@contextlib.contextmanager
def solve_window(limit_s: float) -> Iterator[None]:
    """The block is a solver call that stops after `limit_s` seconds (see `solve_expired`)."""
    saved = (_STATE.solve_deadline, _STATE.in_solve)
    _STATE.solve_deadline = time.monotonic() + limit_s
    _STATE.in_solve = True
    try:
        yield
    finally:
        _STATE.solve_deadline, _STATE.in_solve = saved


def solve_left_s() -> float:
    """Seconds left in the current solve window (inf outside one)."""
    return _STATE.solve_deadline - time.monotonic() if _STATE.in_solve else math.inf


def solve_expired() -> bool:
    """Whether the current (or last) solve window's deadline has passed."""
    return time.monotonic() >= _STATE.solve_deadline


# ---------------------------------------------------------------------------------------------
# Memory estimates (bytes) of the large arrays, from the sizes a scene sets
# ---------------------------------------------------------------------------------------------


def require_memory(nbytes: float, *, what: str, key: str, bad_input: bool = False) -> None:
    """Raise if `nbytes` (an estimate) exceeds the memory budget: SceneError (exit 2) when
    `bad_input` (the scene alone decides the size), else BudgetError (exit 3)."""
    b = _STATE.budget
    if nbytes <= b.max_bytes:
        return
    mb = nbytes / BYTES_PER_MB
    msg = (f"{what} would need about {mb:,.0f} MB, more than the memory budget of "
           f"{b.max_memory_mb:g} MB ({b.memory_key}); lower {key}")
    if bad_input:
        raise SceneError(msg, key=key)
    raise BudgetError(msg, key=key, limit=b.max_memory_mb, estimate_mb=mb)


def simulation_steps(t_end_s: float, rest_s: float, sample_hz: float) -> float:
    """RK4 steps of a sloshing check over [0, t_end + rest] at `sample_hz` (a float: may be huge)."""
    return max(2.0, (t_end_s + rest_s) * sample_hz)


def simulation_bytes(n_containers: int, n_states: int, steps: float) -> float:
    """Peak bytes of one sloshing check: model inputs at full and half steps (2 n + 4 rows,
    twice, and three stacked copies for RK4), the tray state (about 30 columns at half steps),
    states and heights at both rates."""
    n = max(int(n_containers), 1)
    per_step = (2 * (2 * n + 4) + 3 * (2 * n + 4) + 60 + 3 * n * n_states + 3 * n)
    return float(steps) * per_step * FLOAT_BYTES


def export_bytes(samples: float, n_joints: int, *, mcap: bool, plots: bool) -> float:
    """Peak bytes of the export: tray state (about 20 columns), joints q, qd, qdd, Jacobians
    (6 x n per sample), the text of the CSV / controller / JointTrajectory files, and the MCAP
    messages (a few hundred bytes each per topic)."""
    per_sample = 20 * FLOAT_BYTES
    if n_joints:
        per_sample += (3 * n_joints + 6 * n_joints + 12) * FLOAT_BYTES + 40 * n_joints * 3
    if mcap:
        per_sample += 2000
    if plots:
        per_sample += 10 * FLOAT_BYTES
    return float(samples) * per_sample


def ocp_bytes(n_intervals: int, n_states: int, n_mid: int) -> float:
    """Rough peak bytes of the OCP (variables, Jacobian and Hessian blocks and the sparse LDL
    factor of the KKT system): OCP_DOUBLES_PER_BLOCK_ENTRY doubles per entry of an interval's
    dense block."""
    block = 1 + 2 * n_states + 1 + n_mid
    return float(n_intervals) * block * block * FLOAT_BYTES * OCP_DOUBLES_PER_BLOCK_ENTRY


def path_bytes(samples: int, n_joints: int) -> float:
    """Bytes of the joint path samples (q, q', q'' and Jacobians per sample)."""
    return float(samples) * (3 * max(n_joints, 1) + 6 * max(n_joints, 1) + 12) * FLOAT_BYTES
