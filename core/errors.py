"""One exception root; the CLI maps each subclass to an exit code (see CONTRACT.md).

Every error carries the object that failed (offending key, solver status, path parameter) so
that the report and the one-line CLI message can name it.
"""

from __future__ import annotations

from typing import Any


class SloshplanError(Exception):
    """Root of every error sloshplan raises on purpose. Exit code 1 unless a subclass says."""

    exit_code: int = 1

    def __init__(self, message: str, **details: Any) -> None:
        super().__init__(message)
        self.message = message
        self.details = details

    def one_line(self) -> str:
        """The message on a single line (for stderr)."""
        return " ".join(self.message.split())


class SceneError(SloshplanError):
    """The scene file (or a key in it) is invalid. `key` names the offending key path."""

    exit_code = 2

    def __init__(self, message: str, *, key: str | None = None, file: str | None = None, **details: Any):
        super().__init__(message, key=key, file=file, **details)
        self.key = key
        self.file = file


class InputFileError(SceneError):
    """An input data file (CSV, URDF) is missing or malformed."""


class UnreachableError(SloshplanError):
    """The robot cannot follow the path: IK failure, joint limit, or near-singular pose.

    Carries `s` (path parameter where it fails), `joint` (name, if one joint is at fault) and
    `sigma_min` (smallest singular value of the Jacobian there).
    """

    exit_code = 3

    def __init__(self, message: str, *, s: float | None = None, joint: str | None = None,
                 sigma_min: float | None = None, **details: Any):
        super().__init__(message, s=s, joint=joint, sigma_min=sigma_min, **details)
        self.s = s
        self.joint = joint
        self.sigma_min = sigma_min


class InfeasibleError(SloshplanError):
    """No motion law meets the limits (e.g. the sloshing limit is below what rest allows)."""

    exit_code = 3

    def __init__(self, message: str, *, constraint: str | None = None, **details: Any):
        super().__init__(message, constraint=constraint, **details)
        self.constraint = constraint


class SolverError(SloshplanError):
    """A numerical solver did not succeed. `status` is the solver's own return status."""

    exit_code = 3

    def __init__(self, message: str, *, solver: str, status: str, **details: Any):
        super().__init__(f"{message} ({solver} status: {status})", solver=solver, status=status, **details)
        self.solver = solver
        self.status = status


class VerificationError(SloshplanError):
    """The nonlinear sloshing check failed; the plan must not be exported to a controller."""

    exit_code = 3

    def __init__(self, message: str, *, verification: Any = None, **details: Any):
        super().__init__(message, **details)
        self.verification = verification


class ModelDivergedError(VerificationError):
    """A sloshing model's heights are not finite on a motion (it ran away): no check of it holds
    (exit 3 in a plan; `sloshplan simulate` names its motion file, exit 2)."""


class BudgetError(SloshplanError):
    """A run's time or memory budget ran out (exit 3: no plan within the budget). `key` names
    the scene key that sets the limit or the size (e.g. budget.max_run_s, export.rate_hz)."""

    exit_code = 3

    def __init__(self, message: str, *, key: str | None = None, **details: Any):
        super().__init__(message, key=key, **details)
        self.key = key
