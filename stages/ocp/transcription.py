"""Transcriptions of a jerk-chain OCP into an NLP, for IPOPT's and FATROP's layouts.

A problem has n_phases phases in sequence, each with its own free duration T_p and M equal
intervals of length h = T_p / M (N = n_phases M intervals in all), node states z_k (nx, continuous
across phase boundaries), nu controls u_k per interval and, for collocation, nm midpoint states
per interval. The problem supplies its pieces as CasADi functions of (..., P), P the parameter
vector shared by every interval:

- `step(z, u, h, P)`: the state at the end of an interval (explicit, for shooting);
- `collocation(z, z1, u, h, zm, P)`: Hermite-Simpson defects (= 0) and midpoint rows (<= 0);
- `node(z, P)`: rows at every node, bounds `node_lb`/`node_ub`; with `n_node_params` > 0,
  `node(z, P, k_k)`, k_k that node's own parameters (e.g. linearized joint rows);
- `residual(z, P)`: rows <= 0 at the last node;
- `boundary(z, q_e, P)` (optional): rows at the end of each phase but the last, q_e that end's
  own parameters (a waypoint, a radius), bounds given per end at build time.

The NLP's parameter vector is [P, q_1 .. q_{n_phases-1}, k_0 .. k_N]; for one phase without node
parameters it is P.

`HermiteSimpson` and `RK4Shooting` are the two strategies: both yield the interval function the
NLP chains. `IpoptNlp` lays the NLP out canonically as w = [T, X, U, M]; `FatropNlp` stage by
stage, with T carried as a constant state. Either one gives the CasADi functions of the NLP
(value, gradient, Jacobian, Lagrangian Hessian), assembled from per-interval SX derivatives, so
the same functions serve the CasADi virtual machine and the compiled library.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from sloshplan.stages.ocp.derivatives import assemble, local_derivatives

TRANSCRIPTIONS = ("hermite-simpson", "rk4")
"""hermite-simpson: collocation, midpoint states as variables (the default); rk4: direct multiple
shooting, one classical RK4 step per interval (the thesis' transcription; FATROP's fastest)."""
T_BOUNDS_S = (1e-3, 1e3)
CSE = {"cse": True}
"""Options of the per-interval SX pieces: common subexpressions merged (the same values; matrix_arc's
stage Hessian 81.4k -> 74.9k instructions, its Jacobian 30.6k -> 26.8k)."""


@dataclass(frozen=True)
class PhaseFunctions:
    """The pieces of one phase (see module doc) and their sizes."""

    n_intervals: int
    nx: int
    n_params: int
    step: Any
    collocation: Any
    n_eq_rows: int  # collocation defects per interval
    n_mid_rows: int  # midpoint rows (<= 0) per interval
    node: Any
    node_lb: np.ndarray
    node_ub: np.ndarray
    residual: Any
    jerk_coef_index: int  # P[index] = k * u_ref^2 (the jerk weight in scaled units)
    jerk_integral: bool  # cost k * integral(u^2) dt, else k * mean(u^2)
    bounded_jerk: bool  # |u| <= 1 (scaled) when a jerk bound is given
    n_slosh: int  # sloshing states per node (the midpoint states of Hermite-Simpson)
    nu: int = 1  # controls per interval (P[jerk_coef_index + j] weighs control j)
    n_phases: int = 1  # n_intervals = n_phases * intervals per phase
    boundary: Any = None  # rows at the inner phase ends, boundary(z, q_e, P)
    n_boundary_params: int = 0  # size of q_e
    n_node_params: int = 0  # size of k_k (node(z, P, k_k) when > 0)

    @property
    def per_phase(self) -> int:
        """Intervals per phase."""
        return self.n_intervals // self.n_phases

    @property
    def n_boundary_rows(self) -> int:
        return 0 if self.boundary is None else int(self.boundary.numel_out(0))

    @property
    def n_ends(self) -> int:
        """Inner phase ends (the nodes per_phase, 2 per_phase, ...)."""
        return self.n_phases - 1

    @property
    def n_nlp_params(self) -> int:
        """Size of the NLP's parameter vector [P, q (per inner end), k (per node)]."""
        return (self.n_params + self.n_boundary_params * self.n_ends
                + self.n_node_params * (self.n_intervals + 1))

    def __post_init__(self) -> None:
        if self.n_phases < 1 or self.n_intervals % self.n_phases:
            raise ValueError(f"transcription: {self.n_intervals} intervals in {self.n_phases} equal phases")


class HermiteSimpson:
    """Separated Hermite-Simpson collocation: midpoint states are variables."""

    name = "hermite-simpson"

    def n_mid(self, ph: PhaseFunctions) -> int:
        return ph.n_slosh

    def interval(self, ph: PhaseFunctions) -> Any:
        return ph.collocation

    def interval_bounds(self, ph: PhaseFunctions) -> tuple[np.ndarray, np.ndarray]:
        return (np.concatenate([np.zeros(ph.n_eq_rows), -np.inf * np.ones(ph.n_mid_rows)]),
                np.zeros(ph.n_eq_rows + ph.n_mid_rows))


class RK4Shooting:
    """Direct multiple shooting: defect = step(z_k) - z_{k+1}."""

    name = "rk4"

    def n_mid(self, ph: PhaseFunctions) -> int:
        return 0

    def interval(self, ph: PhaseFunctions) -> Any:
        z, z1 = ca.SX.sym("z", ph.nx), ca.SX.sym("z1", ph.nx)
        u, h, P = ca.SX.sym("u", ph.nu), ca.SX.sym("h"), ca.SX.sym("P", ph.n_params)
        return ca.Function("shooting", [z, z1, u, h, ca.SX.sym("zm0", 0), P], [ph.step(z, u, h, P) - z1])

    def interval_bounds(self, ph: PhaseFunctions) -> tuple[np.ndarray, np.ndarray]:
        return np.zeros(ph.nx), np.zeros(ph.nx)


def get_transcription(name: str) -> HermiteSimpson | RK4Shooting:
    """The strategy called `name` (one of TRANSCRIPTIONS)."""
    if name == "hermite-simpson":
        return HermiteSimpson()
    if name == "rk4":
        return RK4Shooting()
    raise ValueError(f"optimizer.transcription: {name!r} is not one of {', '.join(TRANSCRIPTIONS)}")


def canonical_bounds(ph: PhaseFunctions, n_mid: int, lbX: np.ndarray, ubX: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Bounds of w = [T (n_phases), X, U (nu, N), M] from the node-state bounds (nx, N + 1)."""
    N, inf, nT = ph.n_intervals, np.inf, ph.n_phases
    u_bound = 1.0 if ph.bounded_jerk else inf
    nU = ph.nu * N
    lbx = np.concatenate([np.full(nT, T_BOUNDS_S[0]), lbX.ravel(order="F"), -u_bound * np.ones(nU),
                          -inf * np.ones(n_mid * N)])
    ubx = np.concatenate([np.full(nT, T_BOUNDS_S[1]), ubX.ravel(order="F"), u_bound * np.ones(nU),
                          inf * np.ones(n_mid * N)])
    return lbx, ubx


def _jerk_cost(ph: PhaseFunctions, vT: Any, vu: Any, P: Any) -> Any:
    """One interval's share of sum_j k_j (integral u_j^2 dt | mean u_j^2), u scaled."""
    M, N = ph.per_phase, ph.n_intervals
    total = None
    for j in range(ph.nu):
        jc, uj = P[ph.jerk_coef_index + j], (vu[j] if ph.nu > 1 else vu)
        term = jc * vT / M * uj**2 if ph.jerk_integral else jc / N * uj**2
        total = term if total is None else total + term
    return total


def _interval_cost(ph: PhaseFunctions, vT: Any, vu: Any, P: Any) -> Any:
    """One interval's share of the cost T + jerk term."""
    return vT / ph.per_phase + _jerk_cost(ph, vT, vu, P)


def constraint_bounds(ph: PhaseFunctions, strategy: "HermiteSimpson | RK4Shooting",
                      lbB: np.ndarray | None = None, ubB: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Bounds of the canonical rows [defects, node rows, residual, boundary rows (nb, n_ends) F-order]."""
    N, n_res, nb = ph.n_intervals, ph.residual.numel_out(0), ph.n_boundary_rows
    lb_int, ub_int = strategy.interval_bounds(ph)
    if nb and (lbB is None or ubB is None or np.shape(lbB) != (nb, ph.n_ends) or np.shape(ubB) != (nb, ph.n_ends)):
        raise ValueError(f"transcription: boundary bounds ({nb}, {ph.n_ends}) needed")
    lbb = np.zeros(0) if not nb else np.asarray(lbB, float).ravel(order="F")
    ubb = np.zeros(0) if not nb else np.asarray(ubB, float).ravel(order="F")
    lbg = np.concatenate([np.tile(lb_int, N), np.tile(ph.node_lb, N + 1), -np.inf * np.ones(n_res), lbb])
    ubg = np.concatenate([np.tile(ub_int, N), np.tile(ph.node_ub, N + 1), np.zeros(n_res), ubb])
    return lbg, ubg


@dataclass(frozen=True)
class NlpFunctions:
    """An NLP as CasADi functions (the names CasADi's nlpsol loads from a library) and its bounds."""

    functions: tuple[Any, ...]  # nlp, nlp_f, nlp_g, nlp_grad_f, nlp_grad, nlp_jac_g, nlp_hess_l
    lbg: np.ndarray
    ubg: np.ndarray
    lbx: np.ndarray  # in the solver's layout
    ubx: np.ndarray
    index: np.ndarray | None  # solver vector = canonical[index] (None: canonical)
    n_mid: int

    def get(self, name: str) -> Any:
        return next(f for f in self.functions if f.name() == name)


@dataclass(frozen=True)
class _Vars:
    """The canonical NLP's symbols and their reshaped views."""

    w: Any
    p: Any
    P: Any  # the shared parameters (p itself without per-end or per-node parameters)
    T: Any
    X: Any
    U: Any
    Uv: Any
    M: Any
    H: Any  # h of every interval (1, N)
    TI: Any  # T of every interval's phase (1, N)
    Q: Any  # per-end parameters (nq, n_ends)
    K: Any  # per-node parameters (nk, N + 1)

    @classmethod
    def of(cls, ph: PhaseFunctions, nm: int) -> "_Vars":
        N, nx, nu, nT, Mp = ph.n_intervals, ph.nx, ph.nu, ph.n_phases, ph.per_phase
        T, Xv, Uv, Mv = ca.MX.sym("T", nT), ca.MX.sym("X", nx * (N + 1)), ca.MX.sym("U", nu * N), ca.MX.sym("M", nm * N)
        p = ca.MX.sym("p", ph.n_nlp_params)
        plain = ph.n_nlp_params == ph.n_params
        P = p if plain else p[:ph.n_params]
        nq, ne, nk = ph.n_boundary_params, ph.n_ends, ph.n_node_params
        q0 = ph.n_params
        Q = ca.reshape(p[q0:q0 + nq * ne], nq, ne) if nq * ne else ca.MX(nq, ne)
        K = ca.reshape(p[q0 + nq * ne:], nk, N + 1) if nk else ca.MX(0, N + 1)
        if nT == 1:
            TI, H = ca.repmat(T, 1, N), ca.repmat(T / N, 1, N)
        else:
            TI = ca.reshape(ca.repmat(ca.reshape(T, 1, nT), Mp, 1), 1, N)
            H = TI / Mp
        X, U = ca.reshape(Xv, nx, N + 1), ca.reshape(Uv, nu, N)
        M = ca.reshape(Mv, nm, N) if nm else ca.MX(0, N)
        return cls(ca.vertcat(T, Xv, Uv, Mv), p, P, T, X, U, Uv, M, H, TI, Q, K)


def _ends(ph: PhaseFunctions) -> list[int]:
    """Node indices of the inner phase ends."""
    return [ph.per_phase * (e + 1) for e in range(ph.n_ends)]


def _node_rows(ph: PhaseFunctions, v: _Vars) -> Any:
    N = ph.n_intervals
    if ph.n_node_params:
        return ph.node.map(N + 1)(v.X, ca.repmat(v.P, 1, N + 1), v.K)
    return ph.node.map(N + 1)(v.X, ca.repmat(v.P, 1, N + 1))


def _cost(ph: PhaseFunctions, v: _Vars) -> Any:
    """sum_p T_p + sum_j k_j (T_p / M | 1 / N) sum over phase p of u_j^2 (scaled)."""
    N, Mp = ph.n_intervals, ph.per_phase
    if ph.n_phases == 1 and ph.nu == 1:
        jc = v.P[ph.jerk_coef_index]
        return v.T + jc * (v.T / N if ph.jerk_integral else 1.0 / N) * ca.sumsqr(v.Uv)
    f = ca.sum1(v.T)
    for q in range(ph.n_phases):
        weight = v.T[q] / Mp if ph.jerk_integral else 1.0 / N
        for j in range(ph.nu):
            f = f + v.P[ph.jerk_coef_index + j] * weight * ca.sumsqr(v.U[j, q * Mp:(q + 1) * Mp])
    return f


def ipopt_nlp(ph: PhaseFunctions, strategy: HermiteSimpson | RK4Shooting, lbX: np.ndarray, ubX: np.ndarray,
              lbB: np.ndarray | None = None, ubB: np.ndarray | None = None) -> NlpFunctions:
    """The canonical layout w = [T, X, U, M] with block-assembled derivatives (IPOPT); lbB/ubB
    (nb, n_ends): the bounds of the boundary rows at each inner phase end."""
    N, nm = ph.n_intervals, strategy.n_mid(ph)
    interval = strategy.interval(ph)
    v = _Vars.of(ph, nm)
    X, p, w = v.X, v.p, v.w
    defects = interval.map(N)(X[:, :N], X[:, 1:], v.U, v.H, v.M, ca.repmat(v.P, 1, N))
    rows = [ca.vec(defects), ca.vec(_node_rows(ph, v)), ph.residual(X[:, N], v.P)]
    if ph.boundary is not None:
        ends = _ends(ph)
        rows.append(ca.vec(ph.boundary.map(len(ends))(X[:, ends], v.Q, ca.repmat(v.P, 1, len(ends)))))
    g_all = ca.vertcat(*rows)
    f = _cost(ph, v)
    jac, hess = _canonical_derivatives(ph, interval, nm, v, g_all)
    lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", g_all.numel())
    grad_f = ca.gradient(f, w)
    grad_lag = lam_f * grad_f + ca.mtimes(jac.T, lam_g)
    grad_p = ca.gradient(lam_f * f + ca.dot(lam_g, g_all), p)
    functions = (
        ca.Function("nlp", [w, p], [f, g_all], ["x", "p"], ["f", "g"]),
        ca.Function("nlp_f", [w, p], [f], ["x", "p"], ["f"]),
        ca.Function("nlp_g", [w, p], [g_all], ["x", "p"], ["g"]),
        ca.Function("nlp_grad_f", [w, p], [f, grad_f], ["x", "p"], ["f", "grad_f_x"]),
        ca.Function("nlp_grad", [w, p, lam_f, lam_g], [f, g_all, grad_lag, grad_p],
                    ["x", "p", "lam_f", "lam_g"], ["f", "g", "grad_gamma_x", "grad_gamma_p"]),
        ca.Function("nlp_jac_g", [w, p], [g_all, jac], ["x", "p"], ["g", "jac_g_x"]),
        ca.Function("nlp_hess_l", [w, p, lam_f, lam_g], [hess(lam_f, lam_g)], ["x", "p", "lam_f", "lam_g"],
                    ["triu_hess_gamma_x_x"]),
    )
    lbg, ubg = constraint_bounds(ph, strategy, lbB, ubB)
    lbx, ubx = canonical_bounds(ph, nm, lbX, ubX)
    return NlpFunctions(functions, lbg, ubg, lbx, ubx, None, nm)


@dataclass(frozen=True)
class _Piece:
    """One row function's local derivatives: Jacobian and Hessian nonzeros as mappable functions
    of (z, extra..., P[, lam]), their patterns, and its row count."""

    jac: Any
    hess: Any
    jr: np.ndarray
    jc: np.ndarray
    hr: np.ndarray
    hc: np.ndarray
    n_rows: int

    @classmethod
    def of(cls, name: str, fun: Any, zp: Any, extra: tuple[Any, ...], ps: Any, extra_first: bool) -> "_Piece":
        args = (zp, *extra, ps) if extra_first else (zp, ps, *extra)
        g = fun(*args)
        lam = ca.SX.sym(f"lam_{name}", g.numel())
        j, jr, jc, h, hr, hc = local_derivatives(g, zp, lam)
        return cls(ca.Function(f"{name}_jac", list(args), [j], CSE), ca.Function(f"{name}_hess", [*args, lam], [h], CSE),
                   jr, jc, hr, hc, int(g.numel()))


def _canonical_derivatives(ph: PhaseFunctions, interval: Any, nm: int, vs: _Vars, g_all: Any) -> tuple[Any, Any]:
    """Constraint Jacobian and a Lagrangian-Hessian maker assembled from per-interval and per-node
    blocks (differentiating each small piece once is far cheaper than the whole NLP)."""
    N, nx, nu, nT = ph.n_intervals, ph.nx, ph.nu, ph.n_phases
    T, X, U, M, p = vs.T, vs.X, vs.U, vs.M, vs.P
    v = ca.SX.sym("v", 1 + 2 * nx + nu + nm)
    vT, vz, vz1, vm = v[0], v[1:1 + nx], v[1 + nx:1 + 2 * nx], v[1 + 2 * nx + nu:]
    vu = v[1 + 2 * nx] if nu == 1 else v[1 + 2 * nx:1 + 2 * nx + nu]
    ps = ca.SX.sym("P", ph.n_params)
    d = interval(vz, vz1, vu, vT / ph.per_phase, vm, ps)
    lam_d, sig = ca.SX.sym("lam_d", d.numel()), ca.SX.sym("sigma")
    jd, jdr, jdc, hd, hdr, hdc = local_derivatives(d, v, lam_d, sig * _interval_cost(ph, vT, vu, ps))
    zp = ca.SX.sym("z", nx)
    kp, qp = ca.SX.sym("k", ph.n_node_params), ca.SX.sym("q", ph.n_boundary_params)
    node = _Piece.of("node", ph.node, zp, (kp,) if ph.n_node_params else (), ps, False)
    res = _Piece.of("residual", ph.residual, zp, (), ps, False)
    bnd = _Piece.of("boundary", ph.boundary, zp, (qp,), ps, True) if ph.boundary is not None else None
    ends = _ends(ph)
    nd, nn, nr = d.numel(), node.n_rows, res.n_rows
    xcol = lambda k: nT + nx * k + np.arange(nx)  # noqa: E731  (global indices of node k)
    ucol, mcol = nT + nx * (N + 1), nT + nx * (N + 1) + nu * N
    Mp = ph.per_phase
    idx = [np.concatenate([[k // Mp], xcol(k), xcol(k + 1), ucol + nu * k + np.arange(nu),
                           mcol + nm * k + np.arange(nm)]) for k in range(N)]
    b0 = N * nd + (N + 1) * nn + nr
    J_rows = ([k * nd + jdr for k in range(N)] + [N * nd + k * nn + node.jr for k in range(N + 1)]
              + [N * nd + (N + 1) * nn + res.jr])
    J_cols = [idx[k][jdc] for k in range(N)] + [xcol(k)[node.jc] for k in range(N + 1)] + [xcol(N)[res.jc]]
    H_rows = [idx[k][hdr] for k in range(N)] + [xcol(k)[node.hr] for k in range(N + 1)] + [xcol(N)[res.hr]]
    H_cols = [idx[k][hdc] for k in range(N)] + [xcol(k)[node.hc] for k in range(N + 1)] + [xcol(N)[res.hc]]
    if bnd is not None:
        J_rows += [b0 + e * bnd.n_rows + bnd.jr for e in range(len(ends))]
        J_cols += [xcol(k)[bnd.jc] for k in ends]
        H_rows += [xcol(k)[bnd.hr] for k in ends]
        H_cols += [xcol(k)[bnd.hc] for k in ends]
    n_w, n_g = int(vs.w.numel()), int(g_all.numel())
    V = ca.vertcat(vs.TI, X[:, :N], X[:, 1:], U, M)
    P, PN = ca.repmat(p, 1, N + 1), ca.repmat(p, 1, N)
    node_in = (X, P, vs.K) if ph.n_node_params else (X, P)
    XE, PE = X[:, ends], ca.repmat(p, 1, len(ends))
    JD = ca.Function("interval_jac", [v, ps], [jd], CSE).map(N)(V, PN)
    blocks = [ca.vec(JD), ca.vec(node.jac.map(N + 1)(*node_in)), res.jac(X[:, N], p)]
    if bnd is not None:
        blocks.append(ca.vec(bnd.jac.map(len(ends))(XE, vs.Q, PE)))
    jac = assemble(n_g, n_w, np.concatenate(J_rows), np.concatenate(J_cols), ca.vertcat(*blocks))
    fh_int = ca.Function("interval_hess", [v, ps, lam_d, sig], [hd], CSE).map(N)
    fh_node = node.hess.map(N + 1)

    def hess(lam_f: Any, lam_g: Any) -> Any:
        LD = ca.reshape(lam_g[:N * nd], nd, N)
        LN = ca.reshape(lam_g[N * nd:N * nd + (N + 1) * nn], nn, N + 1)
        values = [ca.vec(fh_int(V, PN, LD, ca.repmat(lam_f, 1, N))), ca.vec(fh_node(*node_in, LN)),
                  res.hess(X[:, N], p, lam_g[N * nd + (N + 1) * nn:b0])]
        if bnd is not None:
            LB = ca.reshape(lam_g[b0:], bnd.n_rows, len(ends))
            values.append(ca.vec(bnd.hess.map(len(ends))(XE, vs.Q, PE, LB)))
        return assemble(n_w, n_w, np.concatenate(H_rows), np.concatenate(H_cols), ca.vertcat(*values))

    return jac, hess


def fatrop_nlp(ph: PhaseFunctions, strategy: HermiteSimpson | RK4Shooting, lbX: np.ndarray, ubX: np.ndarray
               ) -> NlpFunctions:
    """The same NLP stage by stage for FATROP: stage k holds x_k = [T_k, z_k] (T carried as a
    constant state) and u_k: the jerk for RK4 shooting (x_{k+1} = [T_k, step(z_k, u_k)]); for
    Hermite-Simpson [jerk, midpoint states, next node z1] with x_{k+1} = [T_k, z1] and the
    collocation defects as equality path constraints, so FATROP solves the very NLP IPOPT does.
    Constraints come as [gap_k, path_k] per stage, then [path_N, residual]."""
    if ph.n_phases != 1 or ph.nu != 1 or ph.boundary is not None or ph.n_node_params:
        raise ValueError("FATROP's stagewise layout takes one phase with one control and no per-node "
                         "or boundary parameters")
    N, nx = ph.n_intervals, ph.nx
    hermite = strategy.name == "hermite-simpson"
    nm = strategy.n_mid(ph)
    nxs = 1 + nx
    nb = nxs + 1 + (nm + nx if hermite else 0)
    v, xn, ps = ca.SX.sym("v", nb), ca.SX.sym("xn", nxs), ca.SX.sym("P", ph.n_params)
    vT, vz, vu = v[0], v[1:nxs], v[nxs]
    if hermite:
        vm, vz1 = v[nxs + 1:nxs + 1 + nm], v[nxs + 1 + nm:]
        g_stage = ca.vertcat(xn - ca.vertcat(vT, vz1), ph.collocation(vz, vz1, vu, vT / N, vm, ps), ph.node(vz, ps))
    else:
        g_stage = ca.vertcat(xn - ca.vertcat(vT, ph.step(vz, vu, vT / N, ps)), ph.node(vz, ps))
    lb_int, ub_int = strategy.interval_bounds(ph) if hermite else (np.zeros(0), np.zeros(0))
    path_lb, path_ub = np.concatenate([lb_int, ph.node_lb]), np.concatenate([ub_int, ph.node_ub])
    c_stage = _jerk_cost(ph, vT, vu, ps)  # T itself enters through x_0
    lam_s, sig = ca.SX.sym("lam_s", g_stage.numel()), ca.SX.sym("sigma")
    J_s = ca.jacobian(g_stage, ca.vertcat(v, xn))
    H_s, G_s = ca.hessian(sig * c_stage + ca.dot(lam_s, g_stage), v)  # G_s: d/dv only (g_stage is xn - ...)
    zN = ca.SX.sym("zN", nxs)
    g_last = ca.vertcat(ph.node(zN[1:], ps), ph.residual(zN[1:], ps))
    lam_l = ca.SX.sym("lam_l", g_last.numel())
    J_l = ca.jacobian(g_last, zN)
    H_l, G_l = ca.hessian(ca.dot(lam_l, g_last), zN)
    pieces = {
        "stage": ca.Function("stage", [v, xn, ps], [g_stage], CSE),
        "cost": ca.Function("stage_cost", [v, ps], [c_stage, ca.gradient(c_stage, v)], CSE),
        # the rows come with their Jacobian almost for free (nlp_jac_g returns both)
        "jac": ca.Function("stage_jac", [v, xn, ps], [g_stage, ca.vertcat(*J_s.nonzeros())], CSE),
        "hess": ca.Function("stage_hess", [v, ps, lam_s, sig], [ca.vertcat(*H_s.nonzeros()), G_s], CSE),
        "last": ca.Function("last", [zN, ps], [g_last], CSE),
        "ljac": ca.Function("last_jac", [zN, ps], [g_last, ca.vertcat(*J_l.nonzeros())], CSE),
        "lhess": ca.Function("last_hess", [zN, ps, lam_l], [ca.vertcat(*H_l.nonzeros()), G_l], CSE),
    }
    functions = _stagewise_functions(ph, pieces, nb, nxs, J_s, J_l, H_s, H_l, int(g_stage.numel()),
                                     int(g_last.numel()))
    n_res = ph.residual.numel_out(0)
    lbg = np.concatenate([np.tile(np.concatenate([np.zeros(nxs), path_lb]), N), ph.node_lb, -np.inf * np.ones(n_res)])
    ubg = np.concatenate([np.tile(np.concatenate([np.zeros(nxs), path_ub]), N), ph.node_ub, np.zeros(n_res)])
    ucol, mcol = 1 + nx * (N + 1), 1 + nx * (N + 1) + N
    xcol = lambda k: 1 + nx * k + np.arange(nx)  # noqa: E731  (canonical indices of node k)
    stage_cols = [np.concatenate([[0], xcol(k), [ucol + k]]
                                 + ([mcol + nm * k + np.arange(nm), xcol(k + 1)] if hermite else []))
                  for k in range(N)]
    index = np.concatenate(stage_cols + [np.concatenate([[0], xcol(N)])]).astype(np.int64)
    lbx, ubx = canonical_bounds(ph, nm, lbX, ubX)
    lbx_f, ubx_f = lbx[index], ubx[index]
    if hermite:  # the copy z1 of the next node carries no bound of its own (the node has them)
        for k in range(N):
            cols = k * nb + nxs + 1 + nm + np.arange(nx)
            lbx_f[cols], ubx_f[cols] = -np.inf, np.inf
    return NlpFunctions(functions, lbg, ubg, lbx_f, ubx_f, index, nm)


def _stagewise_gradient(GS: Any, GL: Any, gap_lam: Any, lam_f: Any, nb: int) -> Any:
    """The Lagrangian's gradient from the stage Hessians' by-products: stage k's gradient in its
    own block v_k (GS[:, k], cost and rows), plus the multipliers of its gap rows xn - F(v_k) in
    the next state's block (d/dxn = I), plus lam_f at T (the objective's T term); the Jacobian is
    not evaluated again."""
    nxs, N = int(gap_lam.size1()), int(GS.size2())
    shifted = ca.vertcat(gap_lam[:, :N - 1], ca.MX.zeros(nb - nxs, N - 1))
    stages = GS + ca.horzcat(ca.MX.zeros(nb, 1), shifted)
    grad = ca.vertcat(ca.vec(stages), GL + gap_lam[:, N - 1])
    return grad + lam_f * ca.DM(np.eye(grad.numel(), 1))


def _stagewise_functions(ph: PhaseFunctions, f: dict[str, Any], nb: int, nxs: int, J_s: Any, J_l: Any,
                         H_s: Any, H_l: Any, ng_s: int, ng_l: int) -> tuple[Any, ...]:
    """The NLP's functions over w = [x_0, u_0, ..., x_{N-1}, u_{N-1}, x_N] from the stage pieces."""
    N = ph.n_intervals
    n_w, n_g = N * nb + nxs, N * ng_s + ng_l
    w, p = ca.MX.sym("x", n_w), ca.MX.sym("p", ph.n_params)
    lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", n_g)
    W = ca.reshape(w[:N * nb], nb, N)
    x_last = w[N * nb:]
    X_next = ca.horzcat(W[:nxs, 1:], x_last)
    P = ca.repmat(p, 1, N)
    C, GC = f["cost"].map(N)(W, P)
    g_all = ca.vertcat(ca.vec(f["stage"].map(N)(W, X_next, P)), f["last"](x_last, p))
    f_all = W[0, 0] + ca.sum2(C)
    grad_f = ca.vertcat(ca.vec(GC), ca.MX.zeros(nxs, 1)) + ca.DM(np.eye(n_w, 1))
    trip = lambda M: tuple(np.array(a, int) for a in M.sparsity().get_triplet())  # noqa: E731
    (jr, jc), (lr, lc), (hr, hc), (qr, qc) = trip(J_s), trip(J_l), trip(H_s), trip(H_l)
    GJ, JV = f["jac"].map(N)(W, X_next, P)
    GJ_last, JV_last = f["ljac"](x_last, p)
    jac = assemble(n_g, n_w, np.concatenate([k * ng_s + jr for k in range(N)] + [N * ng_s + lr]),
                   np.concatenate([k * nb + jc for k in range(N)] + [N * nb + lc]), ca.vertcat(ca.vec(JV), JV_last))
    g_with_jac = ca.vertcat(ca.vec(GJ), GJ_last)
    LS = ca.reshape(lam_g[:N * ng_s], ng_s, N)
    HS, GS = f["hess"].map(N)(W, P, LS, ca.repmat(lam_f, 1, N))
    HL, GL = f["lhess"](x_last, p, lam_g[N * ng_s:])
    hess = assemble(n_w, n_w, np.concatenate([k * nb + hr for k in range(N)] + [N * nb + qr]),
                    np.concatenate([k * nb + hc for k in range(N)] + [N * nb + qc]), ca.vertcat(ca.vec(HS), HL))
    grad_lag = _stagewise_gradient(GS, GL, LS[:nxs, :], lam_f, nb)
    grad_p = ca.gradient(lam_f * f_all + ca.dot(lam_g, g_all), p)
    return (
        ca.Function("nlp", [w, p], [f_all, g_all], ["x", "p"], ["f", "g"]),
        ca.Function("nlp_f", [w, p], [f_all], ["x", "p"], ["f"]),
        ca.Function("nlp_g", [w, p], [g_all], ["x", "p"], ["g"]),
        ca.Function("nlp_grad_f", [w, p], [grad_f], ["x", "p"], ["grad_f_x"]),
        ca.Function("nlp_grad", [w, p, lam_f, lam_g], [f_all, g_all, grad_lag, grad_p],
                    ["x", "p", "lam_f", "lam_g"], ["f", "g", "grad_gamma_x", "grad_gamma_p"]),
        ca.Function("nlp_jac_g", [w, p], [g_with_jac, jac], ["x", "p"], ["g", "jac_g_x"]),
        ca.Function("nlp_hess_l", [w, p, lam_f, lam_g], [grad_lag, hess], ["x", "p", "lam_f", "lam_g"],
                    ["grad_gamma_x", "hess_gamma_x_x"]),
    )


__all__ = ["TRANSCRIPTIONS", "PhaseFunctions", "HermiteSimpson", "RK4Shooting", "get_transcription",
           "canonical_bounds", "constraint_bounds", "NlpFunctions", "ipopt_nlp", "fatrop_nlp"]
