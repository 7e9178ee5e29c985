"""The continuous-time friction check: non-lift, non-slip, non-tip and non-twist of every loosely
placed container, on the dense motion (the same `TrayMotion` the sloshing check simulates).

The OCP holds the friction rows at its nodes only; between nodes the law's acceleration moves on,
so the rows are evaluated again here on a uniform grid of at least `MIN_SAMPLE_HZ` (default the
sloshing check's 2 kHz) plus the law's own breakpoints (the OCP nodes), for every container, with
the row formulas of `slosh.friction_rows` (the ones the OCP is built from). Peaks are sample
maxima: with the acceleration continuous and piecewise smooth, the error between samples is
second order in the sample spacing.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from sloshplan import budget
from sloshplan.arrays import FrozenDict, freeze_fields
from sloshplan.stages import slosh
from sloshplan.stages.artifacts import TrayLayout, TrayMotion

logger = logging.getLogger(__name__)

DEFAULT_SAMPLE_HZ = 2000.0
MIN_SAMPLE_HZ = 1000.0
RATIO_LIMIT = 1.0
"""A row holds where demand / capacity <= 1 (no slack: the OCP plans with FRICTION_MARGIN)."""
RATIO_CAP = 1.0e6
"""Stored in place of an infinite ratio (the normal force is gone: lift-off)."""
FRICTION_MARGIN = 0.998
"""The OCP plans each friction row to this fraction of its capacity, so that the rows also hold
between nodes (measured excess between nodes without it: up to 0.08 %, issue 14); a plan that
still fails the dense check is re-planned with a margin tightened by the excess (refine)."""
FRICTION_TIGHTEN_SAFETY = 0.999


@dataclass(frozen=True)
class FrictionSpec:
    """Loosely placed containers: non-lift, non-slip (mu), non-tip (R / h_G) and non-twist
    (J theta_dd <= 2/3 mu N R, J = twist_inertia_ratio m R^2). `margin`: the fraction of each
    capacity the OCP plans to (the dense check always uses the full capacity)."""

    mu: float
    com_height_m: float
    mass_kg: float | None = None
    twist_inertia_ratio: float = 0.5
    margin: float = FRICTION_MARGIN

    def __post_init__(self) -> None:
        if not (self.mu > 0 and self.com_height_m > 0 and self.twist_inertia_ratio > 0):
            raise ValueError("FrictionSpec: mu, com_height_m and twist_inertia_ratio must be positive")
        if not 0 < self.margin <= 1:
            raise ValueError("FrictionSpec: margin must be in (0, 1]")

    def row_spec(self, radius_m: float) -> dict[str, float]:
        """Keyword arguments of `slosh.friction_rows` for containers of radius `radius_m` (m)."""
        return {"radius_m": float(radius_m), "mu": float(self.mu), "com_height_m": float(self.com_height_m),
                "twist_inertia_ratio": float(self.twist_inertia_ratio)}


@dataclass(frozen=True)
class ContainerFriction:
    """One container's worst ratio per row and when (s)."""

    index: int
    offset_m: tuple[float, float]
    ratio_max: Mapping[str, float]
    t_max_s: Mapping[str, float]

    def __post_init__(self) -> None:
        object.__setattr__(self, "ratio_max", FrozenDict(self.ratio_max))
        object.__setattr__(self, "t_max_s", FrozenDict(self.t_max_s))

    @property
    def passed(self) -> bool:
        return all(r <= RATIO_LIMIT for r in self.ratio_max.values())


@dataclass(frozen=True)
class FrictionCheck:
    """The dense friction check of every container: per container and row the worst ratio;
    `ratio_m` (k, n, 4): every ratio on the grid `t_s` (rows in slosh.FRICTION_ROWS order)."""

    sample_hz: float
    containers: tuple[ContainerFriction, ...]
    t_s: np.ndarray
    ratios: np.ndarray
    diagnostics: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        freeze_fields(self, t_s=(None,), ratios=(None, None, len(slosh.FRICTION_ROWS)))
        object.__setattr__(self, "containers", tuple(self.containers))
        object.__setattr__(self, "diagnostics", FrozenDict(self.diagnostics))

    @property
    def passed(self) -> bool:
        return all(c.passed for c in self.containers)

    @property
    def worst_ratio(self) -> float:
        return max(max(c.ratio_max.values()) for c in self.containers)

    @property
    def worst_row(self) -> str:
        return max(((r, c.ratio_max[r]) for c in self.containers for r in slosh.FRICTION_ROWS),
                   key=lambda item: item[1])[0]

    def summary(self) -> dict[str, Any]:
        """The `friction` block of report.json."""
        return {"passed": self.passed, "sample_hz": self.sample_hz, "ratio_limit": RATIO_LIMIT,
                "rows": list(slosh.FRICTION_ROWS), "worst_ratio": self.worst_ratio, "worst_row": self.worst_row,
                "containers": [{"index": c.index, "offset_m": list(c.offset_m),
                                **{row: {"ratio_max": c.ratio_max[row], "t_s": c.t_max_s[row]}
                                   for row in slosh.FRICTION_ROWS}} for c in self.containers],
                "diagnostics": dict(self.diagnostics)}


def check_grid(motion: TrayMotion, sample_hz: float) -> np.ndarray:
    """Uniform samples over [0, t_end] at `sample_hz`, t_end itself and the law's breakpoints."""
    t_end = float(motion.t_end_s)
    steps = max(2, math.ceil(t_end * sample_hz - 1e-9))
    grid = [np.linspace(0.0, t_end, steps + 1)]
    law = getattr(motion, "law", None)
    breaks = getattr(law, "breaks_s", None)
    if breaks is not None:
        grid.append(np.clip(np.asarray(breaks, dtype=float), 0.0, t_end))
    return np.unique(np.concatenate(grid))


def check_friction(motion: TrayMotion, tray: TrayLayout, radius_m: float, spec: FrictionSpec, *,
                   sample_hz: float = DEFAULT_SAMPLE_HZ) -> FrictionCheck:
    """Evaluate every friction row of every container on the dense motion (see module doc)."""
    if not sample_hz >= MIN_SAMPLE_HZ:
        raise ValueError(f"sample_hz must be >= {MIN_SAMPLE_HZ:g} Hz")
    wall0 = time.perf_counter()
    offsets = np.asarray(tray.offsets_m, dtype=float)
    n = offsets.shape[0]
    samples = float(motion.t_end_s) * sample_hz
    budget.require_memory(samples * (40 + 12 * n) * budget.FLOAT_BYTES,
                          what=f"the friction check of {n} container(s) at {sample_hz:g} Hz", key="slosh.rest_s")
    t = check_grid(motion, sample_hz)
    st = motion.state(t)
    rdd = np.asarray(st.rdd_m_s2, dtype=float)
    th, thd, thdd = (np.asarray(a, dtype=float)[:, None] for a in (st.theta_rad, st.thd_rad_s, st.thdd_rad_s2))
    ax, ay, az = slosh.container_acceleration(offsets[None, :, 0], offsets[None, :, 1],
                                              [rdd[:, 0:1], rdd[:, 1:2], rdd[:, 2:3]], th, thd, thdd)
    az = np.broadcast_to(az, ax.shape)
    per_row = slosh.friction_ratios(ax, ay, az, np.broadcast_to(thdd, ax.shape), **spec.row_spec(radius_m))
    ratios = np.stack([per_row[r] for r in slosh.FRICTION_ROWS], axis=-1)  # (k, n, 4)
    ratios = np.nan_to_num(ratios, nan=RATIO_CAP, posinf=RATIO_CAP)
    containers = []
    for i in range(n):
        k = np.argmax(ratios[:, i, :], axis=0)
        containers.append(ContainerFriction(
            index=i, offset_m=(float(offsets[i, 0]), float(offsets[i, 1])),
            ratio_max={r: float(ratios[k[j], i, j]) for j, r in enumerate(slosh.FRICTION_ROWS)},
            t_max_s={r: float(t[k[j]]) for j, r in enumerate(slosh.FRICTION_ROWS)}))
    out = FrictionCheck(sample_hz=float(sample_hz), containers=tuple(containers), t_s=t, ratios=ratios,
                        diagnostics={"samples": int(t.size), "ocp_margin": spec.margin,
                                     "wall_s": time.perf_counter() - wall0})
    logger.info("friction check: worst %s ratio %.6f (%s)", out.worst_row, out.worst_ratio,
                "passed" if out.passed else "FAILED")
    return out


def tightened_margin(spec: FrictionSpec, check: FrictionCheck) -> float:
    """The OCP margin for a re-plan after `check` failed: shrunk by the worst excess."""
    worst = check.worst_ratio
    factor = min(1.0, RATIO_LIMIT / worst) if math.isfinite(worst) else 0.5
    return spec.margin * max(factor, 0.5) * FRICTION_TIGHTEN_SAFETY
