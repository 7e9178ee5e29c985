"""One rounds loop for every sloshing OCP: solve, check in continuous time, and while the check
fails re-plan with the checker's model (once), then tighten the OCP's limit by limit / peak. A
problem may carry a second continuous check (the friction rows of loosely placed containers, the
joint rows of a robot): a plan failing it is re-planned with that check's own tightening.

A problem plugs in through `RoundsProblem`; what happened in each round is a frozen `RoundRecord`
(also readable as a mapping, so reports serialize it as it is). Events: a model switch, a
solver fallback (the adapter that failed, the status), a tightening.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any, Iterator, Protocol

from sloshplan import budget
from sloshplan.errors import SolverError, VerificationError
from sloshplan.stages.artifacts import Verification
from sloshplan.stages.slosh_ocp import OCP_LIMIT_MARGIN, OCP_MODELS, TIGHTEN_SAFETY, tightening

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class RoundRecord(Mapping):
    """One round: the model and limit it planned with, what the solver and the check said."""

    round: int
    start: str
    model: str
    eta_scale: float
    t_end_s: float
    solver: str
    fallback_from: str | None
    status: str
    iterations: int
    solve_time_s: float
    eta_max_m: float
    eta_residual_max_m: float
    passed: bool
    event: str  # what follows: "passed", "switch model", "tighten", "tighten <second check's name>"
    friction_ratio_max: float | None = None  # the friction check's worst ratio (None: no such check)
    friction_row: str | None = None
    friction_passed: bool | None = None
    friction_margin: float | None = None
    second_name: str | None = None  # the second check ("friction", "joints"; None: no such check)
    second_ratio_max: float | None = None
    second_row: str | None = None
    second_passed: bool | None = None
    second_margin: float | None = None  # the problem's margin (friction) or factor (joints) of the round

    def __getitem__(self, key: str) -> Any:
        if key not in self._names():
            raise KeyError(key)
        return getattr(self, key)

    def __iter__(self) -> Iterator[str]:
        return iter(self._names())

    def __len__(self) -> int:
        return len(self._names())

    @classmethod
    def _names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))


class Plan(Protocol):
    """What a solve gives: its duration and the solver facts the record needs."""

    @property
    def t_end_s(self) -> float: ...


class RoundsProblem(Protocol):
    """A built OCP the rounds loop can drive."""

    model_name: str
    solver_name: str

    def solve(self, start: Any, eta_scale: float) -> tuple[Plan, Any, dict[str, Any]]:
        """(plan, optimal vector, {solver, status, iterations, solve_time_s}); raises SolverError."""

    def check(self, plan: Plan) -> Verification: ...

    def with_model(self, model: str) -> "RoundsProblem": ...

    def with_fallback_solver(self) -> "RoundsProblem | None": ...

    def second_check(self, plan: Plan) -> Any:
        """The second check (an object with passed, worst_ratio, worst_row, optionally name
        (default "friction") and summary()), or None."""

    def tightened_for(self, check: Any) -> "RoundsProblem":
        """The problem re-built with the second check's margin tightened by its excess."""

    def carry(self, start: Any, target: "RoundsProblem") -> Any:
        """A start (an optimal vector of this problem, or a law) as a start of `target`."""


@dataclass(frozen=True)
class RoundsOutcome:
    """The plan that passed, its check, the records of every round and the solve time summed."""

    plan: Any
    verification: Verification
    records: tuple[RoundRecord, ...]
    solve_time_s: float
    problem: Any  # the problem of the last round (its model and solver)
    second: Any = None  # the last round's second check (friction), if the problem has one
    optimum: Any = None  # the last round's optimum, as its problem's solve returned it (a start for a re-plan)


TIME_LIMIT_STATUSES = ("run time budget exhausted", "max_solve_s exceeded")
"""A round stopped by its time limit is not handed to another solver: the run stops."""


def _in_round(exc: SolverError, rnd: int) -> SolverError:
    """The same error, its message and details naming the round."""
    exc.message = f"round {rnd}: {exc.message}"
    exc.args = (exc.message,)
    exc.details["round"] = rnd
    return exc


def _solve_with_fallback(problem: RoundsProblem, start: Any, scale: float, rnd: int
                         ) -> tuple[RoundsProblem, Plan, Any, dict[str, Any], str | None]:
    try:
        return (problem, *problem.solve(start, scale), None)
    except SolverError as exc:
        other = None if exc.status in TIME_LIMIT_STATUSES else problem.with_fallback_solver()
        if other is None:
            raise _in_round(exc, rnd) from None
        logger.warning("round %d: %s; solving it with %s", rnd, exc.one_line(), other.solver_name)
        fallback = f"{problem.solver_name}: {exc.status}"
        start = problem.carry(start, other)
        try:
            return (other, *other.solve(start, scale), fallback)
        except SolverError as exc2:
            raise _in_round(exc2, rnd) from None


def _second_name(second: Any) -> str:
    return str(getattr(second, "name", "friction"))


def _record(rnd: int, start_name: str, problem: RoundsProblem, scale: float, plan: Plan, info: dict[str, Any],
            fallback: str | None, ver: Verification, second: Any, event: str) -> RoundRecord:
    extra: dict[str, Any] = {}
    if second is not None:
        name = _second_name(second)
        margin = getattr(problem, "friction_margin" if name == "friction" else "second_margin", None)
        extra = {"second_name": name, "second_ratio_max": second.worst_ratio, "second_row": second.worst_row,
                 "second_passed": second.passed, "second_margin": margin}
        if name == "friction":
            extra.update(friction_ratio_max=second.worst_ratio, friction_row=second.worst_row,
                         friction_passed=second.passed, friction_margin=margin)
    return RoundRecord(round=rnd, start=start_name, model=problem.model_name, eta_scale=scale, t_end_s=plan.t_end_s,
                       solver=info["solver"], fallback_from=fallback, status=info["status"],
                       iterations=info["iterations"], solve_time_s=info["solve_time_s"], eta_max_m=ver.eta_max_m,
                       eta_residual_max_m=ver.eta_residual_max_m, passed=ver.passed, event=event, **extra)


def run_rounds(problem: RoundsProblem, start: Any, *, start_name: str, verify_model: str, max_rounds: int,
               switch_to_verify_model: bool = True, first_scale: float = OCP_LIMIT_MARGIN) -> RoundsOutcome:
    """Solve, check, switch model or tighten until the checks pass (at most max_rounds rounds),
    the first round at `first_scale` of the limits.

    Raises VerificationError (with the last check and the records) when they never pass, and the
    solver's SolverError (naming the round) when a round cannot be solved.
    """
    records: list[RoundRecord] = []
    scale, total, second = first_scale, 0.0, None
    round_start = start_name  # later rounds start from the previous round's optimum
    for rnd in range(1, max_rounds + 1):
        budget.check_time(f"round {rnd} of the sloshing OCP")
        problem, plan, w, info, fallback = _solve_with_fallback(problem, start, scale, rnd)
        total += info["solve_time_s"]
        ver = problem.check(plan)
        second = problem.second_check(plan)
        switch = (not ver.passed and switch_to_verify_model and problem.model_name != verify_model
                  and verify_model in OCP_MODELS)
        if second is not None and not second.passed:
            event = f"tighten {_second_name(second)}"
        else:
            event = "passed" if ver.passed else ("switch model" if switch else "tighten")
        records.append(_record(rnd, round_start, problem, scale, plan, info, fallback, ver, second, event))
        round_start = f"round {rnd} optimum"
        logger.info("round %d: T = %.4f s, %s peak %.3f mm, %s", rnd, plan.t_end_s, verify_model,
                    ver.eta_max_m * 1e3, event)
        if event == "passed":
            return RoundsOutcome(plan, ver, tuple(records), total, problem, second, w)
        if second is not None and event == f"tighten {_second_name(second)}":
            target = problem.tightened_for(second)
            start, problem = problem.carry(w, target), target
            if not ver.passed:
                scale *= tightening(ver) * TIGHTEN_SAFETY
            continue
        if switch:
            # The OCP's model and the checker disagree (L_p vs NL at large amplitude, or after the
            # stop): re-plan with the checker's model from this optimum instead of shrinking a
            # limit the OCP's model does not see.
            target = problem.with_model(verify_model)
            start, problem = problem.carry(w, target), target
            continue
        scale *= tightening(ver) * TIGHTEN_SAFETY
        start = w
    history = [dict(r) for r in records]
    if ver.passed:
        raise VerificationError(
            f"the {_second_name(second)} check still fails after {max_rounds} rounds ({second.worst_row} ratio "
            f"{second.worst_ratio:.6f} > 1)", verification=ver, history=history,
            **{_second_name(second): second.summary()})
    raise VerificationError(
        f"the {verify_model} check still fails after {max_rounds} rounds "
        f"(peak {ver.eta_max_m * 1e3:.2f} mm, residual {ver.eta_residual_max_m * 1e3:.2f} mm, "
        f"limit {ver.eta_limit_m * 1e3:.2f} mm)", verification=ver, history=history)


__all__ = ["RoundRecord", "RoundsProblem", "RoundsOutcome", "run_rounds", "TIME_LIMIT_STATUSES"]
