"""The assigned-path s(t) OCP of one problem shape: its symbolic rows and dynamics, its NLP, and
that NLP compiled once per shape into the disk cache (`library_nlp`) or kept on CasADi's virtual
machine (`vm_nlp`). `stages.refine` composes a scene's problem from it and solves it.

Everything the generated C depends on lives here and in the modules of CODE_FILES, whose sources
key the compiled libraries (`code_version`): an edit elsewhere (refine's rounds, options, guesses)
loads the libraries already built.

Formulation (free final time T, N equal intervals h = T/N):
- state z = [s, sd, sdd, (x, y, xd, yd) of each constrained container], control u = d3s/dt3,
  piecewise constant; s, sd, sdd follow the exact cubic of constant jerk on each interval, the
  sloshing states the model in `stages.slosh` through Hermite-Simpson collocation (midpoint states
  as variables; the default) or direct multiple shooting with a classical RK4 step;
- cost T + k h sum(u^2) (3.13a); s(0) = sd = sdd = 0, s(T) = 1, sd(T) = sdd(T) = 0, sloshing at
  rest at t = 0;
- eta_i <= eta_lim at every node (squared and normalized), residual after the stop bounded by the
  model's free energy at T (exact for the free response: energy never increases at rest), so no
  settle window is needed;
- |u| <= u_max, sd >= 0, joint velocity (and acceleration) limits through q'(s), q''(s) from the
  RobotPath, optional tray speed/acceleration bounds and the friction (non-lift, non-slip, non-tip,
  non-twist) bounds of loosely placed containers.
Variables are scaled (sloshing coordinates by the radial limit, their rates by omega times it,
jerk by u_max) so that the solver sees O(1) numbers. IPOPT gets the NLP with block-assembled
derivatives; FATROP gets the same NLP laid out stage by stage (`transcription.fatrop_nlp`).
"""

from __future__ import annotations

import contextlib
import logging
import os
import time
import zipfile
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, Mapping, NamedTuple

import casadi as ca
import numpy as np

from sloshplan.jit import CompileTimeout, keyed_library, source_version
from sloshplan.stages import slosh
from sloshplan.stages.ocp.layout import Layout
from sloshplan.stages.ocp.params import ParamLayout
from sloshplan.stages.ocp.pieces import SeriesShape, evaluate
from sloshplan.stages.ocp.transcription import NlpFunctions, PhaseFunctions, fatrop_nlp, get_transcription, ipopt_nlp
from sloshplan.stages.slosh_ocp import (CONSTANTS_BLOCK, SCALING_BLOCK, SymbolicParams, height_rows, residual_rows,
                                        scaled_rhs)

logger = logging.getLogger(__name__)

G_M_S2 = slosh.G_M_S2
RATIO_SAMPLES_PER_INTERVAL = 4
"""The warm start checks the kinematic rows at this many samples per OCP interval."""
ROLLOUT_SUBSTEPS = 4
KINEMATIC_MARGIN = 0.998
"""Joint and tray velocity/acceleration bounds hold at the nodes; the OCP plans to this fraction of
them so the law stays within the full limits between nodes (the export re-checks at 500 Hz)."""


# ---------------------------------------------------------------------------------------------
# The problem's shape and its parameters
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PathOcpShape:
    """Everything the symbolic s(t) OCP depends on; scenes of one shape share one compiled problem."""

    model: str
    transcription: str
    solver: str
    n_intervals: int
    n_containers: int
    rk4_substeps: int
    midpoint_constraints: bool
    jerk_integral: bool
    bounded_jerk: bool
    tray_velocity: bool
    tray_acceleration: bool
    yaw_rate: bool
    yaw_acceleration: bool
    friction: bool
    twist: bool
    nl_w: int
    path_series: SeriesShape
    n_joints: int = 0
    dq_series: SeriesShape | None = None
    d2q_series: SeriesShape | None = None

    @property
    def nx(self) -> int:
        return 3 + 4 * self.n_containers

    @property
    def layout(self) -> Layout:
        n_mid = 4 * self.n_containers if self.transcription == "hermite-simpson" else 0
        return Layout(self.n_intervals, self.nx, 3, n_mid)

    @property
    def params(self) -> ParamLayout:
        nj = self.n_joints
        return ParamLayout((
            ("eta_scale", 1), ("jerk_coef", 1), ("u_ref", 1), ("path", self.path_series.n_params), ("theta", 2),
            ("offsets", 2 * self.n_containers), ("constants", CONSTANTS_BLOCK), ("scaling", SCALING_BLOCK),
            ("tray_limits", 4),
            ("friction", 4), ("qd_max", nj), ("qdd_max", nj if self.d2q_series else 0),
            ("dq", self.dq_series.n_params if self.dq_series else 0),
            ("d2q", self.d2q_series.n_params if self.d2q_series else 0),
        ))


# ---------------------------------------------------------------------------------------------
# The symbolic problem of a shape: chain, excitation, rows, transcription pieces
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Symbols(SymbolicParams):
    """The path OCP shape's parameter symbols and the physics read from them."""

    def path_derivatives(self, shape: PathOcpShape, s: Any) -> tuple[Any, Any]:
        """r'(s), r''(s) (3-vectors) from the path block."""
        return (evaluate(shape.path_series, self.blocks["path"], s, 0),
                evaluate(shape.path_series, self.blocks["path"], s, 1))

    def yaw(self, s: Any, sd: Any, sdd: Any) -> tuple[Any, Any, Any]:
        th0, dth = self.blocks["theta"][0], self.blocks["theta"][1]
        return th0 + dth * s, dth * sd, dth * sdd

    def offset(self, i: int) -> tuple[Any, Any]:
        return self.blocks["offsets"][2 * i], self.blocks["offsets"][2 * i + 1]


def _chain(z: Any, u: Any, tau: Any) -> tuple[Any, Any, Any]:
    """s, sd, sdd after tau of constant jerk u from z = [s, sd, sdd, ...] (exact cubic)."""
    return (z[0] + z[1] * tau + z[2] * tau**2 / 2 + u * tau**3 / 6, z[1] + z[2] * tau + u * tau**2 / 2, z[2] + u * tau)


def _excitation(shape: PathOcpShape, sym: _Symbols, s: Any, sd: Any, sdd: Any) -> list[tuple[Any, ...]]:
    """Per constrained container: world acceleration (ax, ay, az) and yaw (th, thd, thdd)."""
    r1, r2 = sym.path_derivatives(shape, s)
    rdd = [r2[k] * sd**2 + r1[k] * sdd for k in range(3)]
    th, thd, thdd = sym.yaw(s, sd, sdd)
    return [slosh.container_acceleration(*sym.offset(i), rdd, th, thd, thdd, ops=slosh.CASADI) + (th, thd, thdd)
            for i in range(shape.n_containers)]


def _slosh_rhs(shape: PathOcpShape, sym: _Symbols, zs: Any, exc: list[tuple[Any, ...]]) -> Any:
    return ca.vertcat(*scaled_rhs(slosh.get_model(shape.model), sym.constants, sym.scaling, zs, exc))


def _rk4(shape: PathOcpShape, sym: _Symbols, z: Any, u: Any, h: Any, substeps: int) -> Any:
    """Sloshing states after one interval: classical RK4 with `substeps` steps, the chain exact."""
    zs, hs = z[3:], h / substeps
    for j in range(substeps):
        ta = j * hs
        e0, e1, e2 = (_excitation(shape, sym, *_chain(z, u, t)) for t in (ta, ta + hs / 2, ta + hs))
        k1 = _slosh_rhs(shape, sym, zs, e0)
        k2 = _slosh_rhs(shape, sym, zs + hs / 2 * k1, e1)
        k3 = _slosh_rhs(shape, sym, zs + hs / 2 * k2, e1)
        k4 = _slosh_rhs(shape, sym, zs + hs * k3, e2)
        zs = zs + hs / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return zs


def _height(shape: PathOcpShape, sym: _Symbols, zs: Any, sd: Any) -> list[Any]:
    """Sloshing height rows (<= 0) of every constrained container at scale P[eta_scale]."""
    model = slosh.get_model(shape.model)
    thd = sym.blocks["theta"][1] * sd
    return [row for _, row in height_rows(model, sym.constants, sym.scaling, zs, thd, sym.blocks["eta_scale"][0],
                                          shape.n_containers)]


class Row(NamedTuple):
    """A set of node rows lo <= expr <= hi; `kind` says how it scales when the law is slowed by
    lambda: 'velocity' (~ 1/lambda), 'acceleration' (~ 1/lambda^2), their squares ('velocity_sq',
    'acceleration_sq'), or neither ('slosh', 'friction'). The warm start reads the kinematic kinds."""

    expr: Any
    lo: float
    hi: float
    kind: str


KINEMATIC_KINDS = ("velocity", "velocity_sq", "acceleration", "acceleration_sq")


def _kinematic_rows(shape: PathOcpShape, sym: _Symbols, zn: Any) -> list[Row]:
    """Tray speed, acceleration, yaw rate and yaw acceleration over their (margined) bounds."""
    s, sd, sdd = zn[0], zn[1], zn[2]
    r1, r2 = sym.path_derivatives(shape, s)
    lim, dth, m = sym.blocks["tray_limits"], sym.blocks["theta"][1], KINEMATIC_MARGIN
    rows = []
    if shape.tray_velocity:
        rows.append(Row(ca.sumsqr(r1) * sd**2 / (m * lim[0]) ** 2, -ca.inf, 1.0, "velocity_sq"))
    if shape.tray_acceleration:
        rows.append(Row(ca.sumsqr(r2 * sd**2 + r1 * sdd) / (m * lim[1]) ** 2, -ca.inf, 1.0, "acceleration_sq"))
    if shape.yaw_rate:
        rows.append(Row(dth * sd / (m * lim[2]), -1.0, 1.0, "velocity"))
    if shape.yaw_acceleration:
        rows.append(Row(dth * sdd / (m * lim[3]), -1.0, 1.0, "acceleration"))
    return rows


def _friction_rows(shape: PathOcpShape, sym: _Symbols, zn: Any) -> list[Row]:
    """The contact rows of `slosh.friction_rows`, planned to `margin` of each capacity: non-lift
    (one row: the tray only yaws, so all containers share az), non-twist (the same for every
    container, both signs), and per container the smaller of non-slip and non-tip (one demand,
    two capacities); all normalized by g."""
    if not shape.friction:
        return []
    s, sd, sdd = zn[0], zn[1], zn[2]
    mu, com_h, twist_ratio, m = (sym.blocks["friction"][k] for k in range(4))
    spec = {"radius_m": sym.constants.radius_m, "mu": mu, "com_height_m": com_h, "twist_inertia_ratio": twist_ratio}
    r1, r2 = sym.path_derivatives(shape, s)
    rdd = [r2[j] * sd**2 + r1[j] * sdd for j in range(3)]
    th, thd, thdd = sym.yaw(s, sd, sdd)
    common = slosh.friction_rows(0.0, 0.0, rdd[2], thdd, **spec)
    demand, capacity, _ = common["non_lift"]
    rows = [Row((demand - m * capacity) / G_M_S2, -ca.inf, 0.0, "friction")]
    if shape.twist:
        twist, grip, _ = common["non_twist"]
        rows.append(Row(ca.vertcat(twist - m * grip, -twist - m * grip) / G_M_S2, -ca.inf, 0.0, "friction"))
    for i in range(shape.n_containers):
        ax, ay, az = slosh.container_acceleration(*sym.offset(i), rdd, th, thd, thdd, ops=slosh.CASADI)
        rows_i = slosh.friction_rows(ax, ay, az, thdd, **spec)
        horizontal_sq, slip_sq, _ = rows_i["non_slip"]
        grip_sq = ca.fmin(slip_sq, rows_i["non_tip"][1])
        rows.append(Row((horizontal_sq - m**2 * grip_sq) / G_M_S2**2, -ca.inf, 0.0, "friction"))
    return rows


def _joint_rows(shape: PathOcpShape, sym: _Symbols, zn: Any) -> list[Row]:
    """Joint velocity (and acceleration) through q'(s), q''(s) over the (margined) limits."""
    if not shape.n_joints:
        return []
    s, sd, sdd = zn[0], zn[1], zn[2]
    B, m = sym.blocks, KINEMATIC_MARGIN
    # Inline SX, not a call node: the derivatives are then taken in s alone, where a call's
    # derivative functions also swept the ~1400 series coefficients (matrix_arc's FATROP
    # iteration 46 -> 28 ms, the same iterates to the bit).
    jd1 = evaluate(shape.dq_series, B["dq"], s)
    rows = [Row(jd1 * sd / (m * B["qd_max"]), -1.0, 1.0, "velocity")]
    if shape.d2q_series is not None:
        jd2 = evaluate(shape.d2q_series, B["d2q"], s)
        rows.append(Row((jd2 * sd**2 + jd1 * sdd) / (m * B["qdd_max"]), -1.0, 1.0, "acceleration"))
    return rows


def _node_rows(shape: PathOcpShape, sym: _Symbols, zn: Any) -> list[Row]:
    """Every row set at a node: sloshing height, tray kinematics, friction, joints."""
    rows = [Row(r, -ca.inf, 0.0, "slosh") for r in _height(shape, sym, zn[3:], zn[1])]
    return rows + _kinematic_rows(shape, sym, zn) + _friction_rows(shape, sym, zn) + _joint_rows(shape, sym, zn)


def _node_function(shape: PathOcpShape, sym: _Symbols) -> tuple[Any, Any, np.ndarray, np.ndarray]:
    """All node rows as one function g(z, P) with their bounds, and the same rows as
    `kinematic_ratios(z, P) -> (velocity ratio, acceleration ratio, friction row)`: the largest
    kinematic ratio of each kind, as a fraction of its (margined) bound, and the largest friction
    row (<= 0 holds; -1 without friction rows), for the warm start's time scaling."""
    zn = ca.SX.sym("zn", shape.nx)
    rows = _node_rows(shape, sym, zn)
    lb = np.concatenate([np.full(r.expr.numel(), r.lo) for r in rows])
    ub = np.concatenate([np.full(r.expr.numel(), r.hi) for r in rows])
    node = ca.Function("node_constraints", [zn, sym.P], [ca.vertcat(*[r.expr for r in rows])])
    vel = [ca.fabs(r.expr) if r.kind == "velocity" else ca.sqrt(ca.fmax(r.expr, 0.0))
           for r in rows if r.kind in ("velocity", "velocity_sq")]
    acc = [ca.fabs(r.expr) if r.kind == "acceleration" else ca.sqrt(ca.fmax(r.expr, 0.0))
           for r in rows if r.kind in ("acceleration", "acceleration_sq")]
    contact = [r.expr for r in rows if r.kind == "friction"]
    ratios = ca.Function("kinematic_ratios", [zn, sym.P], [ca.mmax(ca.vertcat(0.0, *vel)), ca.mmax(ca.vertcat(0.0, *acc)),
                                                          ca.mmax(ca.vertcat(-1.0, *contact))])
    return node, ratios, lb, ub


def _phase(shape: PathOcpShape) -> tuple[PhaseFunctions, "WarmStartFunctions"]:
    """The transcription pieces of a shape and the warm-start rollout (see stages.ocp.transcription)."""
    sym = _Symbols.of(shape)
    nx, nc, P = shape.nx, shape.n_containers, sym.P
    z, z1, zm = ca.SX.sym("z", nx), ca.SX.sym("z1", nx), ca.SX.sym("zm", 4 * nc)
    uh, h = ca.SX.sym("u_scaled"), ca.SX.sym("h")
    u = uh * sym.blocks["u_ref"][0]
    chain1 = ca.vertcat(*_chain(z, u, h))
    step = ca.Function("step", [z, uh, h, P], [ca.vertcat(chain1, _rk4(shape, sym, z, u, h, shape.rk4_substeps))])
    f0 = _slosh_rhs(shape, sym, z[3:], _excitation(shape, sym, z[0], z[1], z[2]))
    f1 = _slosh_rhs(shape, sym, z1[3:], _excitation(shape, sym, z1[0], z1[1], z1[2]))
    mid = _chain(z, u, h / 2)
    fm = _slosh_rhs(shape, sym, zm, _excitation(shape, sym, *mid))
    defect = ca.vertcat(z1[:3] - chain1, z1[3:] - z[3:] - h / 6 * (f0 + 4 * fm + f1),
                        zm - (z[3:] + z1[3:]) / 2 - h / 8 * (f0 - f1))
    mid_rows = _height(shape, sym, zm, mid[1]) if shape.midpoint_constraints else []
    collocation = ca.Function("hermite_simpson", [z, z1, uh, h, zm, P], [ca.vertcat(defect, *mid_rows)])
    node, ratios, lbn, ubn = _node_function(shape, sym)
    zr = ca.SX.sym("zr", nx)
    residual = ca.Function("residual_bound", [zr, P], [ca.vertcat(*residual_rows(
        slosh.get_model(shape.model), sym.constants, sym.scaling, zr[3:], sym.blocks["eta_scale"][0], nc))])
    ph = PhaseFunctions(n_intervals=shape.n_intervals, nx=nx, n_params=shape.params.size, step=step,
                        collocation=collocation, n_eq_rows=int(defect.numel()), n_mid_rows=len(mid_rows), node=node,
                        node_lb=lbn, node_ub=ubn, residual=residual,
                        jerk_coef_index=shape.params.offsets()["jerk_coef"].start,
                        jerk_integral=shape.jerk_integral, bounded_jerk=shape.bounded_jerk, n_slosh=4 * nc)
    return ph, WarmStartFunctions(_rollout(shape, sym, z, uh, h), _ratios_along(shape, ratios))


@dataclass(frozen=True)
class WarmStartFunctions:
    """What the warm start evaluates: the model's sloshing under a prescribed law, and the node
    rows' kinematic ratios and largest friction row along it (the OCP's own rows, mapped over
    4 N + 1 samples)."""

    rollout: Any
    ratios: Any

    @property
    def functions(self) -> tuple[Any, Any]:
        return self.rollout, self.ratios


def _ratios_along(shape: PathOcpShape, ratios: Any) -> Any:
    """kinematic_ratios_along(Z (nx, 4 N + 1), P) -> the largest velocity and acceleration ratio
    and the largest friction row."""
    m = RATIO_SAMPLES_PER_INTERVAL * shape.n_intervals + 1
    Z, P = ca.MX.sym("z", shape.nx, m), ca.MX.sym("p", shape.params.size)
    vel, acc, contact = ratios.map(m)(Z, ca.repmat(P, 1, m))
    return ca.Function("kinematic_ratios_along", [Z, P], [ca.mmax(vel), ca.mmax(acc), ca.mmax(contact)])


def _rollout(shape: PathOcpShape, sym: _Symbols, z: Any, uh: Any, h: Any) -> Any:
    """rollout(zs0, [s, sd, sdd, u_scaled, h] per interval (5, N), P) -> sloshing states (4 nc, N)
    of the model under a prescribed law (ROLLOUT_SUBSTEPS RK4 steps per OCP substep: stable up to
    omega h ~ 2.8 ROLLOUT_SUBSTEPS rk4_substeps, i.e. long guesses on coarse grids)."""
    nc, N = shape.n_containers, shape.n_intervals
    zs_in, law_k = ca.SX.sym("zs", 4 * nc), ca.SX.sym("law_k", 3)
    zfull = ca.vertcat(law_k, zs_in)
    nxt = _rk4(shape, sym, zfull, uh * sym.blocks["u_ref"][0], h, ROLLOUT_SUBSTEPS * shape.rk4_substeps)
    one = ca.Function("rollout_step", [zs_in, ca.vertcat(law_k, uh, h), sym.P], [nxt])
    acc = one.mapaccum("rollout_acc", N)
    zs0, inputs, Pm = ca.MX.sym("zs0", 4 * nc), ca.MX.sym("inputs", 5, N), ca.MX.sym("p", shape.params.size)
    return ca.Function("rollout", [zs0, inputs, Pm], [acc(zs0, inputs, ca.repmat(Pm, 1, N))])


def _node_bounds(shape: PathOcpShape) -> tuple[np.ndarray, np.ndarray]:
    """0 <= s <= 1, sd >= 0; rest (sloshing at rest) at t = 0; s = 1 at rest at T."""
    nx, N, inf = shape.nx, shape.n_intervals, np.inf
    lbX, ubX = -inf * np.ones((nx, N + 1)), inf * np.ones((nx, N + 1))
    lbX[0, :], ubX[0, :] = 0.0, 1.0
    lbX[1, :] = 0.0
    lbX[:, 0] = ubX[:, 0] = 0.0
    lbX[0, N] = ubX[0, N] = 1.0
    lbX[1:3, N] = ubX[1:3, N] = 0.0
    return lbX, ubX


def shape_nlp(shape: PathOcpShape) -> tuple[NlpFunctions, "WarmStartFunctions"]:
    """The NLP of a shape in its solver's layout, and the warm start's functions (symbolic)."""
    ph, warm = _phase(shape)
    strategy = get_transcription(shape.transcription)
    build = fatrop_nlp if shape.solver == "fatrop" else ipopt_nlp
    return build(ph, strategy, *_node_bounds(shape)), warm


# ---------------------------------------------------------------------------------------------
# Compiled once per shape into the disk cache, or kept on the virtual machine
# ---------------------------------------------------------------------------------------------


CODE_FILES = ("ocp/path_problem.py", "slosh.py", "slosh_ocp.py", "ocp/pieces.py", "ocp/transcription.py",
               "ocp/derivatives.py", "ocp/params.py")


@lru_cache(maxsize=1)
def code_version() -> str:
    """Hash of the sources the generated problem depends on (a new version never loads an old library)."""
    return source_version(Path(__file__).resolve().parent.parent, CODE_FILES)


@dataclass(frozen=True)
class ShapeNlp:
    """A shape's NLP, obtained once per process: its compiled library (or, on the virtual machine,
    its symbolic functions), bounds in the solver's layout and the warm start's functions."""

    shape: PathOcpShape
    library: str | None
    nlp: NlpFunctions | None
    warm: "WarmStartFunctions"
    bounds: Mapping[str, np.ndarray]  # lbx, ubx, lbg, ubg, index (empty: canonical layout)
    diagnostics: Mapping[str, Any]


def _bounds_of(nlp: NlpFunctions) -> dict[str, np.ndarray]:
    return {"lbx": nlp.lbx, "ubx": nlp.ubx, "lbg": nlp.lbg, "ubg": nlp.ubg,
            "index": nlp.index if nlp.index is not None else np.zeros(0, np.int64)}


def _save_bounds(path: Path, nlp: NlpFunctions) -> dict[str, np.ndarray]:
    """Write the NLP's bounds file beside its library (a cache that cannot take it: a warning);
    returns the bounds."""
    arrays = _bounds_of(nlp)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.npz")
    try:
        np.savez(tmp, **arrays)
        os.replace(tmp, path)  # atomic: a concurrent run never reads a partial file
    except OSError as exc:
        logger.warning("could not write the bounds file %s (%s)", path, exc)
        with contextlib.suppress(OSError):
            os.unlink(tmp)
    return arrays


BOUNDS_KEYS = ("lbx", "ubx", "lbg", "ubg", "index")
"""The arrays of a library's bounds file (`<library>.npz`)."""


def load_bounds(path: Path) -> dict[str, np.ndarray] | None:
    """A library's bounds file, or None when it is not there or does not read as one (a damaged
    cache: it is then written again from the shape)."""
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: np.array(data[k]) for k in BOUNDS_KEYS}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
        logger.warning("the compile cache's %s does not read (%s): writing it again", path, exc)
        return None


def library_nlp(shape: PathOcpShape, built: dict[str, Any]) -> ShapeNlp:
    """The shape's library from the disk cache, generated and compiled first if it is not there
    (raises RuntimeError when it cannot be compiled; `built` then holds the NLP if it was built,
    for the virtual machine to take over)."""
    def source() -> str:
        nlp, warm = shape_nlp(shape)
        built["nlp"], built["warm"] = nlp, warm
        cg = ca.CodeGenerator("sloshplan_ocp", {"with_header": False})
        for fn in (*nlp.functions, *warm.functions):
            cg.add(fn)
        return cg.dump()

    t0 = time.perf_counter()
    try:
        library, hit = keyed_library(*library_key(shape), source)
    except CompileTimeout as exc:  # compiling in the background: its bounds are there when it is
        if "nlp" in built and exc.library is not None:
            _save_bounds(exc.library.with_suffix(".npz"), built["nlp"])
        raise
    bounds_file = library.with_suffix(".npz")
    bounds = None if "nlp" in built else load_bounds(bounds_file)
    if bounds is None:
        bounds = _save_bounds(bounds_file, built.get("nlp") or shape_nlp(shape)[0])
    diag = {"jit_cache_hit": hit, "jit_wall_s": time.perf_counter() - t0, "jit_library": str(library),
            "compiled": not hit}
    warm = WarmStartFunctions(*(ca.external(name, str(library)) for name in ("rollout", "kinematic_ratios_along")))
    return ShapeNlp(shape, str(library), None, warm, bounds, diag)


def vm_nlp(shape: PathOcpShape, built: dict[str, Any] | None = None) -> ShapeNlp:
    nlp, warm = (built["nlp"], built["warm"]) if built and "nlp" in built else shape_nlp(shape)
    bounds = {"lbx": nlp.lbx, "ubx": nlp.ubx, "lbg": nlp.lbg, "ubg": nlp.ubg, "index": np.zeros(0, np.int64)}
    return ShapeNlp(shape, None, nlp, warm, bounds, {"jit_cache_hit": False, "compiled": False,
                                                         "virtual_machine": True})


def library_key(shape: PathOcpShape) -> tuple[str, str]:
    """The disk cache's tag and key of a shape's library."""
    return f"sloshplan_{shape.solver}", f"{shape!r} code {code_version()}"


__all__ = ["PathOcpShape", "Row", "KINEMATIC_KINDS", "KINEMATIC_MARGIN", "RATIO_SAMPLES_PER_INTERVAL", "ROLLOUT_SUBSTEPS",
           "WarmStartFunctions", "ShapeNlp", "CODE_FILES", "code_version", "shape_nlp", "library_nlp", "vm_nlp",
           "library_key", "load_bounds", "BOUNDS_KEYS"]
