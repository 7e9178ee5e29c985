"""The sloshing part of an optimal-control problem, in scaled state units, shared by the
path-constrained s(t) OCP (`stages.refine`) and point-to-point planning (`stages.p2p`).

Each constrained container carries four scaled states (x, y, xd, yd) / (rho_ref, rho_ref,
omega rho_ref, omega rho_ref); `SloshScaling` fixes the scale. The rows below are the thesis'
height limit (eta <= eta_lim at the nodes) and the residual bound after the stop (the model's
free energy at T); the physics itself is `stages.slosh`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import casadi as ca

from sloshplan.stages import slosh
from sloshplan.stages.artifacts import SloshLimits, Verification

OCP_MODELS = ("NL", "Lp", "L", "NLp")
"""Models an OCP can carry (four states per container)."""
OCP_LIMIT_MARGIN = 0.995
"""The first round plans to this fraction of the limits: node constraints leave a ~0.1-0.3 %
overshoot between nodes, which would otherwise cost a second round almost every time."""
TIGHTEN_SAFETY = 0.995
"""Each tightening round scales the OCP limit by (limit / checked peak) times this factor."""


@dataclass(frozen=True)
class SloshScaling:
    """State scale of one model: heights by eta_ref = min(limit, R) (a generous limit of metres
    would leave the states ~1e-3 and the KKT system badly conditioned), displacements by
    rho_ref = eta_ref / gain, rates by omega rho_ref."""

    eta_ref_m: float
    limit_over_ref: float  # eta_limit / eta_ref
    rho_ref_m: float
    xd_ref_m_s: float
    residual_over_limit: float

    @classmethod
    def of(cls, model: slosh.SloshModel, c: slosh.SloshConstants, limits: SloshLimits) -> "SloshScaling":
        eta_ref = min(limits.eta_limit_m, c.radius_m)
        rho_ref = eta_ref / slosh.height_gain(model, c)
        return cls(eta_ref, limits.eta_limit_m / eta_ref, rho_ref, rho_ref * c.omega_rad_s,
                   limits.residual_limit_m / limits.eta_limit_m)


CONSTANTS_BLOCK, SCALING_BLOCK = 9, 5
"""Sizes of the container constants' and the scaling's parameter blocks (`constants_block`,
`scaling_block`), shared by every sloshing OCP."""


def constants_block(c: slosh.SloshConstants) -> list[float]:
    """The constants as an OCP parameter block: R, h, nu, g, omega, mass ratio, zeta, c_shape, alpha."""
    return [c.radius_m, c.fill_height_m, c.nu_kin_m2_s, c.g_m_s2, c.omega_rad_s, c.mass_ratio, c.zeta, c.c_shape,
            c.alpha]


def constants_from_block(k: Any, w: float) -> slosh.SloshConstants:
    """The constants read back from their block (CasADi symbols or numbers); `w` is the NL model's
    structural exponent, a shape choice rather than a parameter."""
    return slosh.SloshConstants(radius_m=k[0], fill_height_m=k[1], nu_kin_m2_s=k[2], g_m_s2=k[3], omega_rad_s=k[4],
                                mass_ratio=k[5], zeta=k[6], c_shape=k[7], alpha=k[8], w=w)


def scaling_block(sc: SloshScaling) -> list[float]:
    return [sc.eta_ref_m, sc.limit_over_ref, sc.rho_ref_m, sc.xd_ref_m_s, sc.residual_over_limit]


def scaling_from_block(g: Any) -> SloshScaling:
    return SloshScaling(g[0], g[1], g[2], g[3], g[4])


@dataclass(frozen=True)
class SymbolicParams:
    """A sloshing OCP's parameter vector P as CasADi symbols, its blocks by name, and the container
    constants and state scaling read from their blocks (for any shape with `params` and `nl_w`)."""

    P: Any
    blocks: Mapping[str, Any]
    constants: slosh.SloshConstants
    scaling: SloshScaling

    @classmethod
    def of(cls, shape: Any) -> Any:
        P = ca.SX.sym("P", shape.params.size)
        B = shape.params.split(P)
        return cls(P, B, constants_from_block(B["constants"], shape.nl_w), scaling_from_block(B["scaling"]))


def scaled_rhs(model: slosh.SloshModel, c: slosh.SloshConstants, sc: SloshScaling, zs: Any,
               excitation: Sequence[tuple[Any, ...]]) -> list[Any]:
    """d/dt of the scaled states of every container; excitation[i] = (ax, ay, az, th, thd, thdd)."""
    out = []
    for i, (ax, ay, az, th, thd, thdd) in enumerate(excitation):
        x, y = zs[4 * i] * sc.rho_ref_m, zs[4 * i + 1] * sc.rho_ref_m
        xd, yd = zs[4 * i + 2] * sc.xd_ref_m_s, zs[4 * i + 3] * sc.xd_ref_m_s
        xdd, ydd = slosh.slosh_acceleration(model, c, x, y, xd, yd, ax, ay, az, th, thd, thdd, ops=slosh.CASADI)
        out += [zs[4 * i + 2] * sc.xd_ref_m_s / sc.rho_ref_m, zs[4 * i + 3] * sc.xd_ref_m_s / sc.rho_ref_m,
                xdd / sc.xd_ref_m_s, ydd / sc.xd_ref_m_s]
    return out


def height_rows(model: slosh.SloshModel, c: slosh.SloshConstants, sc: SloshScaling, zs: Any, thd: Any,
                scale: Any, n: int) -> list[tuple[str, Any]]:
    """Sloshing height <= scale * eta_limit for n containers as (label, row <= 0): r^2 <= (limit -
    vortex)^2 in state units, plus vortex <= limit for the *_p models (thd: the tray's yaw rate)."""
    limit = sc.limit_over_ref * scale
    rows = []
    for i in range(n):
        r2 = zs[4 * i] ** 2 + zs[4 * i + 1] ** 2
        if model.vortex:
            vort = slosh.vortex_height(c, thd) / sc.eta_ref_m
            rows += [(f"height_{i}", r2 - (limit - vort) ** 2), (f"vortex_{i}", vort - limit)]
        else:
            rows.append((f"height_{i}", r2 - limit**2))
    return rows


def residual_rows(model: slosh.SloshModel, c: slosh.SloshConstants, sc: SloshScaling, zs: Any, scale: Any,
                  n: int) -> list[Any]:
    """Residual after the stop <= scale * residual limit for n containers (rows <= 0): the model's
    free-energy bound on the radius at T, in state units squared."""
    rows = []
    for i in range(n):
        x, y = zs[4 * i] * sc.rho_ref_m, zs[4 * i + 1] * sc.rho_ref_m
        xd, yd = zs[4 * i + 2] * sc.xd_ref_m_s, zs[4 * i + 3] * sc.xd_ref_m_s
        bound = slosh.residual_radius_bound_sq(model, c, x, y, xd, yd) / sc.rho_ref_m**2
        rows.append(bound - (sc.limit_over_ref * scale * sc.residual_over_limit) ** 2)
    return rows


def tightening(ver: Verification) -> float:
    """Factor (<= 1) by which an OCP's limit must shrink for the continuous check to pass."""
    worst = 1.0
    for cc in ver.containers:
        worst = min(worst, ver.eta_limit_m / max(cc.eta_max_m, 1e-300),
                    ver.residual_limit_m / max(cc.eta_residual_max_m, 1e-300))
    return worst
