"""sloshplan: time-optimal anti-sloshing motion planning for trays of liquid-filled containers.

Sub-packages: `sloshplan.stages` (one module per pipeline stage, plus the physics in
`sloshplan.stages.slosh`), `sloshplan.robot` (kinematics only), `sloshplan.pipeline`
(sequencing, CLI, report). SI units and radians everywhere inside.
"""

__version__ = "0.1.0"


def __getattr__(name: str):
    """`from sloshplan import Planner` without loading the planner's dependencies on every import."""
    if name in ("Planner", "PlanResult"):
        from sloshplan.pipeline import planner

        return getattr(planner, name)
    raise AttributeError(f"module 'sloshplan' has no attribute {name!r}")


__all__ = ["Planner", "PlanResult", "__version__"]
