"""Transcriptions of a one-phase jerk-chain OCP into an NLP, for IPOPT's and FATROP's layouts.

A phase has N equal intervals of length h = T / N over a free final time T, node states z_k
(nx), one control u_k per interval and, for collocation, nm midpoint states per interval. The
problem supplies its pieces as CasADi functions of (..., P), P the parameter vector:

- `step(z, u, h, P)`: the state at the end of an interval (explicit, for shooting);
- `collocation(z, z1, u, h, zm, P)`: Hermite-Simpson defects (= 0) and midpoint rows (<= 0);
- `node(z, P)`: rows at every node, bounds `node_lb`/`node_ub`;
- `residual(z, P)`: rows <= 0 at the last node.

`HermiteSimpson` and `RK4Shooting` are the two strategies: both yield the interval function the
NLP chains. `IpoptNlp` lays the NLP out canonically as w = [T, X, U, M]; `FatropNlp` stage by
stage, with T carried as a constant state. Either one gives the CasADi functions of the NLP
(value, gradient, Jacobian, Lagrangian Hessian), assembled from per-interval SX derivatives, so
the same functions serve the CasADi virtual machine and the compiled library.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from sloshplan.stages.ocp.derivatives import assemble, local_derivatives

TRANSCRIPTIONS = ("hermite-simpson", "rk4")
"""hermite-simpson: collocation, midpoint states as variables (the default); rk4: direct multiple
shooting, one classical RK4 step per interval (the thesis' transcription; FATROP's fastest)."""
T_BOUNDS_S = (1e-3, 1e3)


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
        import casadi as ca

        z, z1 = ca.SX.sym("z", ph.nx), ca.SX.sym("z1", ph.nx)
        u, h, P = ca.SX.sym("u"), ca.SX.sym("h"), ca.SX.sym("P", ph.n_params)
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
    """Bounds of w = [T, X, U, M] from the node-state bounds (nx, N + 1)."""
    N, inf = ph.n_intervals, np.inf
    u_bound = 1.0 if ph.bounded_jerk else inf
    lbx = np.concatenate([[T_BOUNDS_S[0]], lbX.ravel(order="F"), -u_bound * np.ones(N), -inf * np.ones(n_mid * N)])
    ubx = np.concatenate([[T_BOUNDS_S[1]], ubX.ravel(order="F"), u_bound * np.ones(N), inf * np.ones(n_mid * N)])
    return lbx, ubx


def _jerk_cost(ph: PhaseFunctions, vT: Any, vu: Any, P: Any) -> Any:
    """One interval's share of k (integral u^2 dt | mean u^2), u scaled."""
    jc, N = P[ph.jerk_coef_index], ph.n_intervals
    return jc * vT / N * vu**2 if ph.jerk_integral else jc / N * vu**2


def _interval_cost(ph: PhaseFunctions, vT: Any, vu: Any, P: Any) -> Any:
    """One interval's share of the cost T + jerk term."""
    return vT / ph.n_intervals + _jerk_cost(ph, vT, vu, P)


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


def ipopt_nlp(ph: PhaseFunctions, strategy: HermiteSimpson | RK4Shooting, lbX: np.ndarray, ubX: np.ndarray
              ) -> NlpFunctions:
    """The canonical layout w = [T, X, U, M] with block-assembled derivatives (IPOPT)."""
    import casadi as ca

    N, nx, nm = ph.n_intervals, ph.nx, strategy.n_mid(ph)
    interval = strategy.interval(ph)
    T, Xv, Uv, Mv = ca.MX.sym("T"), ca.MX.sym("X", nx * (N + 1)), ca.MX.sym("U", N), ca.MX.sym("M", nm * N)
    p = ca.MX.sym("p", ph.n_params)
    X, U = ca.reshape(Xv, nx, N + 1), ca.reshape(Uv, 1, N)
    M = ca.reshape(Mv, nm, N) if nm else ca.MX(0, N)
    hT = T / N
    defects = interval.map(N)(X[:, :N], X[:, 1:], U, ca.repmat(hT, 1, N), M, ca.repmat(p, 1, N))
    g_nodes = ph.node.map(N + 1)(X, ca.repmat(p, 1, N + 1))
    g_all = ca.vertcat(ca.vec(defects), ca.vec(g_nodes), ph.residual(X[:, N], p))
    w = ca.vertcat(T, Xv, Uv, Mv)
    jc = p[ph.jerk_coef_index]
    f = T + jc * (hT if ph.jerk_integral else 1.0 / N) * ca.sumsqr(Uv)
    jac, hess = _canonical_derivatives(ph, interval, nm, w, p, g_all, T, X, U, M)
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
    lb_int, ub_int = strategy.interval_bounds(ph)
    lbg = np.concatenate([np.tile(lb_int, N), np.tile(ph.node_lb, N + 1), -np.inf * np.ones(ph.residual.numel_out(0))])
    ubg = np.concatenate([np.tile(ub_int, N), np.tile(ph.node_ub, N + 1), np.zeros(ph.residual.numel_out(0))])
    lbx, ubx = canonical_bounds(ph, nm, lbX, ubX)
    return NlpFunctions(functions, lbg, ubg, lbx, ubx, None, nm)


def _canonical_derivatives(ph: PhaseFunctions, interval: Any, nm: int, w: Any, p: Any, g_all: Any,
                           T: Any, X: Any, U: Any, M: Any) -> tuple[Any, Any]:
    """Constraint Jacobian and a Lagrangian-Hessian maker assembled from per-interval and per-node
    blocks (differentiating each small piece once is far cheaper than the whole NLP)."""
    import casadi as ca

    N, nx = ph.n_intervals, ph.nx
    v = ca.SX.sym("v", 1 + 2 * nx + 1 + nm)
    vT, vz, vz1, vu, vm = v[0], v[1:1 + nx], v[1 + nx:1 + 2 * nx], v[1 + 2 * nx], v[2 + 2 * nx:]
    ps = ca.SX.sym("P", ph.n_params)
    d = interval(vz, vz1, vu, vT / N, vm, ps)
    lam_d, sig = ca.SX.sym("lam_d", d.numel()), ca.SX.sym("sigma")
    jd, jdr, jdc, hd, hdr, hdc = local_derivatives(d, v, lam_d, sig * _interval_cost(ph, vT, vu, ps))
    zp = ca.SX.sym("z", nx)
    gn, gr = ph.node(zp, ps), ph.residual(zp, ps)
    lam_n, lam_r = ca.SX.sym("lam_n", gn.numel()), ca.SX.sym("lam_r", gr.numel())
    jn, jnr, jnc, hn, hnr, hnc = local_derivatives(gn, zp, lam_n)
    jr, jrr, jrc, hr, hrr, hrc = local_derivatives(gr, zp, lam_r)
    nd, nn = d.numel(), gn.numel()
    xcol = lambda k: 1 + nx * k + np.arange(nx)  # noqa: E731  (global indices of node k)
    ucol, mcol = 1 + nx * (N + 1), 1 + nx * (N + 1) + N
    idx = [np.concatenate([[0], xcol(k), xcol(k + 1), [ucol + k], mcol + nm * k + np.arange(nm)]) for k in range(N)]
    J_rows = np.concatenate([k * nd + jdr for k in range(N)] + [N * nd + k * nn + jnr for k in range(N + 1)]
                            + [N * nd + (N + 1) * nn + jrr])
    J_cols = np.concatenate([idx[k][jdc] for k in range(N)] + [xcol(k)[jnc] for k in range(N + 1)] + [xcol(N)[jrc]])
    H_rows = np.concatenate([idx[k][hdr] for k in range(N)] + [xcol(k)[hnr] for k in range(N + 1)] + [xcol(N)[hrr]])
    H_cols = np.concatenate([idx[k][hdc] for k in range(N)] + [xcol(k)[hnc] for k in range(N + 1)] + [xcol(N)[hrc]])
    n_w, n_g = int(w.numel()), int(g_all.numel())
    V = ca.vertcat(ca.repmat(T, 1, N), X[:, :N], X[:, 1:], U, M)
    P, PN = ca.repmat(p, 1, N + 1), ca.repmat(p, 1, N)
    JD = ca.Function("interval_jac", [v, ps], [jd]).map(N)(V, PN)
    JN = ca.Function("node_jac", [zp, ps], [jn]).map(N + 1)(X, P)
    JR = ca.Function("residual_jac", [zp, ps], [jr])(X[:, N], p)
    jac = assemble(n_g, n_w, J_rows, J_cols, ca.vertcat(ca.vec(JD), ca.vec(JN), JR))
    fh_int = ca.Function("interval_hess", [v, ps, lam_d, sig], [hd]).map(N)
    fh_node = ca.Function("node_hess", [zp, ps, lam_n], [hn]).map(N + 1)
    fh_res = ca.Function("residual_hess", [zp, ps, lam_r], [hr])

    def hess(lam_f: Any, lam_g: Any) -> Any:
        LD = ca.reshape(lam_g[:N * nd], nd, N)
        LN = ca.reshape(lam_g[N * nd:N * nd + (N + 1) * nn], nn, N + 1)
        values = ca.vertcat(ca.vec(fh_int(V, PN, LD, ca.repmat(lam_f, 1, N))), ca.vec(fh_node(X, P, LN)),
                            fh_res(X[:, N], p, lam_g[N * nd + (N + 1) * nn:]))
        return assemble(n_w, n_w, H_rows, H_cols, values)

    return jac, hess


def fatrop_nlp(ph: PhaseFunctions, strategy: HermiteSimpson | RK4Shooting, lbX: np.ndarray, ubX: np.ndarray
               ) -> NlpFunctions:
    """The same NLP stage by stage for FATROP: stage k holds x_k = [T_k, z_k] (T carried as a
    constant state) and u_k: the jerk for RK4 shooting (x_{k+1} = [T_k, step(z_k, u_k)]); for
    Hermite-Simpson [jerk, midpoint states, next node z1] with x_{k+1} = [T_k, z1] and the
    collocation defects as equality path constraints, so FATROP solves the very NLP IPOPT does.
    Constraints come as [gap_k, path_k] per stage, then [path_N, residual]."""
    import casadi as ca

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
    H_s = ca.hessian(sig * c_stage + ca.dot(lam_s, g_stage), v)[0]
    zN = ca.SX.sym("zN", nxs)
    g_last = ca.vertcat(ph.node(zN[1:], ps), ph.residual(zN[1:], ps))
    lam_l = ca.SX.sym("lam_l", g_last.numel())
    J_l = ca.jacobian(g_last, zN)
    H_l = ca.hessian(ca.dot(lam_l, g_last), zN)[0]
    pieces = {
        "stage": ca.Function("stage", [v, xn, ps], [g_stage]),
        "cost": ca.Function("stage_cost", [v, ps], [c_stage, ca.gradient(c_stage, v)]),
        "jac": ca.Function("stage_jac", [v, xn, ps], [ca.vertcat(*J_s.nonzeros())]),
        "hess": ca.Function("stage_hess", [v, ps, lam_s, sig], [ca.vertcat(*H_s.nonzeros())]),
        "last": ca.Function("last", [zN, ps], [g_last]),
        "ljac": ca.Function("last_jac", [zN, ps], [ca.vertcat(*J_l.nonzeros())]),
        "lhess": ca.Function("last_hess", [zN, ps, lam_l], [ca.vertcat(*H_l.nonzeros())]),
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


def _stagewise_functions(ph: PhaseFunctions, f: dict[str, Any], nb: int, nxs: int, J_s: Any, J_l: Any,
                         H_s: Any, H_l: Any, ng_s: int, ng_l: int) -> tuple[Any, ...]:
    """The NLP's functions over w = [x_0, u_0, ..., x_{N-1}, u_{N-1}, x_N] from the stage pieces."""
    import casadi as ca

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
    jac = assemble(n_g, n_w, np.concatenate([k * ng_s + jr for k in range(N)] + [N * ng_s + lr]),
                   np.concatenate([k * nb + jc for k in range(N)] + [N * nb + lc]),
                   ca.vertcat(ca.vec(f["jac"].map(N)(W, X_next, P)), f["ljac"](x_last, p)))
    LS = ca.reshape(lam_g[:N * ng_s], ng_s, N)
    hess = assemble(n_w, n_w, np.concatenate([k * nb + hr for k in range(N)] + [N * nb + qr]),
                    np.concatenate([k * nb + hc for k in range(N)] + [N * nb + qc]),
                    ca.vertcat(ca.vec(f["hess"].map(N)(W, P, LS, ca.repmat(lam_f, 1, N))),
                               f["lhess"](x_last, p, lam_g[N * ng_s:])))
    grad_lag = lam_f * grad_f + ca.mtimes(jac.T, lam_g)
    grad_p = ca.gradient(lam_f * f_all + ca.dot(lam_g, g_all), p)
    return (
        ca.Function("nlp", [w, p], [f_all, g_all], ["x", "p"], ["f", "g"]),
        ca.Function("nlp_f", [w, p], [f_all], ["x", "p"], ["f"]),
        ca.Function("nlp_g", [w, p], [g_all], ["x", "p"], ["g"]),
        ca.Function("nlp_grad_f", [w, p], [grad_f], ["x", "p"], ["grad_f_x"]),
        ca.Function("nlp_grad", [w, p, lam_f, lam_g], [f_all, g_all, grad_lag, grad_p],
                    ["x", "p", "lam_f", "lam_g"], ["f", "g", "grad_gamma_x", "grad_gamma_p"]),
        ca.Function("nlp_jac_g", [w, p], [g_all, jac], ["x", "p"], ["g", "jac_g_x"]),
        ca.Function("nlp_hess_l", [w, p, lam_f, lam_g], [grad_lag, hess], ["x", "p", "lam_f", "lam_g"],
                    ["grad_gamma_x", "hess_gamma_x_x"]),
    )


__all__ = ["TRANSCRIPTIONS", "PhaseFunctions", "HermiteSimpson", "RK4Shooting", "get_transcription",
           "canonical_bounds", "NlpFunctions", "ipopt_nlp", "fatrop_nlp"]
