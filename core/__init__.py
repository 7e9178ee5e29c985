"""sloshplan: time-optimal anti-sloshing motion planning for trays of liquid-filled containers.

Sub-packages: `sloshplan.stages` (one module per pipeline stage, plus the physics in
`sloshplan.stages.slosh`), `sloshplan.robot` (kinematics only), `sloshplan.pipeline`
(sequencing, CLI, report). SI units and radians everywhere inside.
"""

__version__ = "0.1.0"
