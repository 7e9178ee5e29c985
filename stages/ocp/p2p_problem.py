"""The point-to-point OCP of a shape (`stages.p2p`'s problem): everything its generated C depends on.

One phase per leg between waypoints (the shared layer, `stages.ocp.transcription`): the jerk chain
of the tray's r and theta (`chain`, `kin_chain`: exact cubics of constant jerk, NumPy and CasADi
alike), the scaled sloshing states of each constrained container, the node rows (sloshing
height, tray kinematics, lift ratio, linear joint rows), the leg-end rows of the waypoints and
way-volumes, the residual bound and the rollout of a start's sloshing states. `P2pShape` is the
key of one compiled problem: every other number of a scene is a parameter. The library is keyed by
this module and the ones it generates from (`CODE_FILES`), not by the stage (`stages.p2p`), so
an edit of the stage's options, rounds or glue loads the libraries already built.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, Mapping

import casadi as ca
import numpy as np

from sloshplan.jit import keyed_library, source_version
from sloshplan.stages import slosh
from sloshplan.stages.ocp.layout import Layout
from sloshplan.stages.ocp.params import ParamLayout
from sloshplan.stages.ocp.transcription import NlpFunctions, PhaseFunctions, get_transcription, ipopt_nlp
from sloshplan.stages.slosh_ocp import (CONSTANTS_BLOCK, SCALING_BLOCK, SymbolicParams, height_rows, residual_rows,
                                        scaled_rhs)

ROLLOUT_SUBSTEPS = 4
"""RK4 sub-steps per interval when the start's sloshing states are simulated."""
N_KIN = 12  # r, rd, rdd, theta, thd, thdd
N_U = 4  # d3r/dt3 (3), d3theta/dt3
N_END_PARAMS = 4  # per inner leg end: r_j (3), rho_j


def chain(p: Any, v: Any, a: Any, j: Any, tau: Any) -> tuple[Any, Any, Any]:
    """The exact cubic of constant jerk j from (p, v, a) after tau: (position, velocity,
    acceleration). Plain arithmetic: NumPy arrays and CasADi expressions alike."""
    return (p + v * tau + a * tau**2 / 2 + j * tau**3 / 6, v + a * tau + j * tau**2 / 2, a + j * tau)


def kin_chain(z: Any, u: Any, tau: Any) -> tuple[Any, Any, Any, Any, Any, Any]:
    """(r, rd, rdd, theta, thd, thdd) after tau from the chain states z[:12] under jerk u (4)."""
    r, rd, rdd = chain(z[0:3], z[3:6], z[6:9], u[0:3], tau)
    th, thd, thdd = chain(z[9], z[10], z[11], u[3], tau)
    return r, rd, rdd, th, thd, thdd


# ---------------------------------------------------------------------------------------------
# The problem's shape and its parameters
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class P2pShape:
    """Everything the symbolic point-to-point OCP depends on; scenes of one shape share one
    compiled problem (waypoints, volumes, containers' place and size, limits are parameters)."""

    model: str
    transcription: str
    n_legs: int
    n_per_phase: int
    n_containers: int
    rk4_substeps: int
    tray_velocity: bool
    tray_acceleration: bool
    yaw_rate: bool
    yaw_acceleration: bool
    lift_ratio: bool
    n_joint_rows: int
    nl_w: int

    @property
    def nx(self) -> int:
        return N_KIN + 4 * self.n_containers

    @property
    def n_intervals(self) -> int:
        return self.n_legs * self.n_per_phase

    @property
    def layout(self) -> Layout:
        n_mid = 4 * self.n_containers if self.transcription == "hermite-simpson" else 0
        return Layout(self.n_intervals, self.nx, N_KIN, n_mid, nu=N_U, n_phases=self.n_legs)

    @property
    def params(self) -> ParamLayout:
        return ParamLayout((("eta_scale", 1), ("jerk_coef", N_U), ("u_ref", N_U), ("offsets", 2 * self.n_containers),
                            ("constants", CONSTANTS_BLOCK), ("scaling", SCALING_BLOCK), ("tray_limits", 4),
                            ("lift_ratio", 1)))

    @property
    def n_node_params(self) -> int:
        return self.n_joint_rows * (N_KIN + 1)


# ---------------------------------------------------------------------------------------------
# The symbolic problem of a shape
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Symbols(SymbolicParams):
    """The point-to-point shape's parameter symbols and the physics read from them."""

    def rhs(self, shape: P2pShape, zs: Any, rdd: Any, th: Any, thd: Any, thdd: Any) -> Any:
        """d/dt of the scaled sloshing states under the tray's (rdd, th, thd, thdd)."""
        off = self.blocks["offsets"]
        acc = [rdd[0], rdd[1], rdd[2]]
        exc = [slosh.container_acceleration(off[2 * i], off[2 * i + 1], acc, th, thd, thdd, ops=slosh.CASADI)
               + (th, thd, thdd) for i in range(shape.n_containers)]
        return ca.vertcat(*scaled_rhs(slosh.get_model(shape.model), self.constants, self.scaling, zs, exc))

    def rhs_at(self, shape: P2pShape, zs: Any, z: Any, u: Any, tau: Any) -> Any:
        _, _, rdd, th, thd, thdd = kin_chain(z, u, tau)
        return self.rhs(shape, zs, rdd, th, thd, thdd)


def _rk4(shape: P2pShape, sym: _Symbols, z: Any, u: Any, h: Any, substeps: int) -> Any:
    """Sloshing states after one interval: `substeps` classical RK4 steps, the chain exact."""
    zs, hs = z[N_KIN:], h / substeps
    for j in range(substeps):
        ta = j * hs
        k1 = sym.rhs_at(shape, zs, z, u, ta)
        k2 = sym.rhs_at(shape, zs + hs / 2 * k1, z, u, ta + hs / 2)
        k3 = sym.rhs_at(shape, zs + hs / 2 * k2, z, u, ta + hs / 2)
        k4 = sym.rhs_at(shape, zs + hs * k3, z, u, ta + hs)
        zs = zs + hs / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return zs


def _node_function(shape: P2pShape, sym: _Symbols) -> tuple[Any, np.ndarray, np.ndarray]:
    """All node rows g(z, P[, k]) and their bounds: sloshing height, tray kinematics (squared
    magnitude over the squared bound), the lift ratio, the linear joint rows A_k kin + b_k."""
    zn, B = ca.SX.sym("zn", shape.nx), sym.blocks
    model = slosh.get_model(shape.model)
    rows = [row for _, row in height_rows(model, sym.constants, sym.scaling, zn[N_KIN:], zn[10], B["eta_scale"][0],
                                          shape.n_containers)]
    lb, ub = [-np.inf] * len(rows), [0.0] * len(rows)
    lim = B["tray_limits"]
    for flag, expr, k in ((shape.tray_velocity, ca.sumsqr(zn[3:6]), 0),
                          (shape.tray_acceleration, ca.sumsqr(zn[6:9]), 1),
                          (shape.yaw_rate, zn[10] ** 2, 2), (shape.yaw_acceleration, zn[11] ** 2, 3)):
        if flag:
            rows.append(expr / lim[k] ** 2)
            lb.append(-np.inf)
            ub.append(1.0)
    if shape.lift_ratio:  # (g + az) / g >= ratio
        rows.append(B["lift_ratio"][0] - (slosh.G_M_S2 + zn[8]) / slosh.G_M_S2)
        lb.append(-np.inf)
        ub.append(0.0)
    m = shape.n_joint_rows
    inputs = [zn, sym.P]
    if m:
        kp = ca.SX.sym("k", shape.n_node_params)
        A = ca.reshape(kp[:m * N_KIN], m, N_KIN)
        rows.append(ca.mtimes(A, zn[:N_KIN]) + kp[m * N_KIN:])
        lb += [-1.0] * m
        ub += [1.0] * m
        inputs.append(kp)
    return ca.Function("p2p_nodes", inputs, [ca.vertcat(*rows)]), np.array(lb), np.array(ub)


def _boundary_function(shape: P2pShape) -> Any:
    """Rows at an inner leg end, q = [r_j (3), rho_j]: r - r_j (a waypoint: = 0; a box: within
    +-h_j) and |r - r_j|^2 / rho_j^2 (a sphere: <= 1); the kind is in the bounds."""
    z, q, P = ca.SX.sym("z", shape.nx), ca.SX.sym("q", N_END_PARAMS), ca.SX.sym("P", shape.params.size)
    d = z[0:3] - q[0:3]
    return ca.Function("p2p_leg_end", [z, q, P], [ca.vertcat(d, ca.sumsqr(d) / q[3] ** 2)])


def phase(shape: P2pShape) -> tuple[PhaseFunctions, Any]:
    """The transcription pieces of a shape (see stages.ocp.transcription) and the rollout of the
    start's sloshing states."""
    sym = _Symbols.of(shape)
    nx, nc, P = shape.nx, shape.n_containers, sym.P
    z, z1, zm = ca.SX.sym("z", nx), ca.SX.sym("z1", nx), ca.SX.sym("zm", 4 * nc)
    uh, h = ca.SX.sym("u_scaled", N_U), ca.SX.sym("h")
    u = uh * sym.blocks["u_ref"]
    chain1 = ca.vertcat(*kin_chain(z, u, h))
    step = ca.Function("step", [z, uh, h, P], [ca.vertcat(chain1, _rk4(shape, sym, z, u, h, shape.rk4_substeps))])
    f0 = sym.rhs(shape, z[N_KIN:], z[6:9], z[9], z[10], z[11])
    f1 = sym.rhs(shape, z1[N_KIN:], z1[6:9], z1[9], z1[10], z1[11])
    fm = sym.rhs_at(shape, zm, z, u, h / 2)
    defect = ca.vertcat(z1[:N_KIN] - chain1, z1[N_KIN:] - z[N_KIN:] - h / 6 * (f0 + 4 * fm + f1),
                        zm - (z[N_KIN:] + z1[N_KIN:]) / 2 - h / 8 * (f0 - f1))
    collocation = ca.Function("hermite_simpson", [z, z1, uh, h, zm, P], [defect])
    node, lbn, ubn = _node_function(shape, sym)
    zr = ca.SX.sym("zr", nx)
    residual = ca.Function("residual_bound", [zr, P], [ca.vertcat(*residual_rows(
        slosh.get_model(shape.model), sym.constants, sym.scaling, zr[N_KIN:], sym.blocks["eta_scale"][0], nc))])
    ph = PhaseFunctions(n_intervals=shape.n_intervals, nx=nx, n_params=shape.params.size, step=step,
                        collocation=collocation, n_eq_rows=int(defect.numel()), n_mid_rows=0, node=node,
                        node_lb=lbn, node_ub=ubn, residual=residual,
                        jerk_coef_index=shape.params.offsets()["jerk_coef"].start, jerk_integral=True,
                        bounded_jerk=True, n_slosh=4 * nc, nu=N_U, n_phases=shape.n_legs,
                        boundary=_boundary_function(shape) if shape.n_legs > 1 else None,
                        n_boundary_params=N_END_PARAMS if shape.n_legs > 1 else 0,
                        n_node_params=shape.n_node_params)
    return ph, _rollout(shape, sym, z, uh, h)


def _rollout(shape: P2pShape, sym: _Symbols, z: Any, uh: Any, h: Any) -> Any:
    """p2p_rollout(zs0, [kin (12), u_scaled (4), h] per interval (17, N), P) -> the sloshing states
    (4 nc, N) at the interval ends under a prescribed motion (ROLLOUT_SUBSTEPS RK4 steps each)."""
    nc, N = shape.n_containers, shape.n_intervals
    zs_in, kin = ca.SX.sym("zs", 4 * nc), ca.SX.sym("kin", N_KIN)
    nxt = _rk4(shape, sym, ca.vertcat(kin, zs_in), uh * sym.blocks["u_ref"], h, ROLLOUT_SUBSTEPS)
    one = ca.Function("p2p_rollout_step", [zs_in, ca.vertcat(kin, uh, h), sym.P], [nxt])
    zs0, inputs = ca.MX.sym("zs0", 4 * nc), ca.MX.sym("inputs", N_KIN + N_U + 1, N)
    Pm = ca.MX.sym("p", shape.params.size)
    return ca.Function("p2p_rollout", [zs0, inputs, Pm], [one.mapaccum("p2p_rollout_acc", N)(zs0, inputs,
                                                                                              ca.repmat(Pm, 1, N))])


# ---------------------------------------------------------------------------------------------
# Compiled once per shape into the disk cache, or kept on the virtual machine
# ---------------------------------------------------------------------------------------------


CODE_FILES = ("ocp/p2p_problem.py", "slosh.py", "slosh_ocp.py", "ocp/transcription.py", "ocp/derivatives.py",
              "ocp/params.py")
"""The sources (relative to stages/) the generated problem depends on: they key its libraries."""


@lru_cache(maxsize=1)
def code_version() -> str:
    """Hash of the sources the generated problem depends on (a new version never loads an old library)."""
    return source_version(Path(__file__).resolve().parent.parent, CODE_FILES)


@dataclass(frozen=True)
class P2pShapeNlp:
    """A shape's NLP, obtained once per process: its library (or, on the virtual machine, its
    functions), its phase pieces (for the bounds) and the rollout."""

    shape: P2pShape
    phase: PhaseFunctions
    library: str | None
    nlp: NlpFunctions | None
    rollout: Any
    diagnostics: Mapping[str, Any]


def library_key(shape: P2pShape) -> tuple[str, str]:
    """The disk cache's tag and key of a shape's library."""
    return "sloshplan_p2p_ipopt", f"{shape!r} code {code_version()}"


def library_nlp(shape: P2pShape, ph: PhaseFunctions, rollout: Any, built: dict[str, Any]) -> P2pShapeNlp:
    """The shape's library from the disk cache, generated and compiled first if it is not there
    (raises RuntimeError when it cannot be compiled; `built` then holds the NLP if it was built,
    for the virtual machine to take over)."""
    def source() -> str:
        nlp = built["nlp"] = symbolic_nlp(shape, ph)
        cg = ca.CodeGenerator("sloshplan_p2p", {"with_header": False})
        for fn in (*nlp.functions, rollout):
            cg.add(fn)
        return cg.dump()

    t0 = time.perf_counter()
    library, hit = keyed_library(*library_key(shape), source)
    diag = {"jit_cache_hit": hit, "jit_wall_s": time.perf_counter() - t0, "jit_library": str(library),
            "compiled": not hit}
    return P2pShapeNlp(shape, ph, str(library), None, ca.external("p2p_rollout", str(library)), diag)


def symbolic_nlp(shape: P2pShape, ph: PhaseFunctions) -> NlpFunctions:
    """The canonical NLP of a shape (bounds: placeholders; every scene gives its own)."""
    N, nx, nb = shape.n_intervals, shape.nx, ph.n_boundary_rows
    free = np.full((nb, ph.n_ends), np.inf) if nb else None
    return ipopt_nlp(ph, get_transcription(shape.transcription), -np.inf * np.ones((nx, N + 1)),
                     np.inf * np.ones((nx, N + 1)), None if free is None else -free, free)


def shape_nlp(shape: P2pShape) -> NlpFunctions:
    """The canonical NLP of a shape, symbolic (as `path_problem.shape_nlp`; for structural checks)."""
    return symbolic_nlp(shape, phase(shape)[0])


__all__ = ["ROLLOUT_SUBSTEPS", "N_KIN", "N_U", "N_END_PARAMS", "chain", "kin_chain", "P2pShape", "phase", "CODE_FILES",
           "code_version", "P2pShapeNlp", "library_key", "library_nlp", "symbolic_nlp", "shape_nlp"]
