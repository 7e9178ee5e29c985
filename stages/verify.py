"""The verification stage: simulate every container through the motion and the rest after it.

`simulate` integrates one of the six sloshing models of `sloshplan.stages.slosh` for every
container of the tray, from rest, over [0, t_end + rest_s], driven by the tray motion's analytic
accelerations. `verify` turns that into a `Verification` (peaks during and after the motion, pass or
fail against the limits).

Two integrators share the same right-hand side (`slosh.state_derivative`):
- ``"rk4"`` (default): fixed-step classical Runge-Kutta at ``sample_hz``, one CasADi function per
  (model, constants, container count) built once and iterated with ``Function.mapaccum``; the
  error is estimated by step doubling (the same run at half the rate, compared peak by peak).
  Runs of containers x steps >= JIT_MIN_CONTAINER_STEPS, and the checks a planner asked to keep
  compiled (`keep_compiled`: a re-plan checks the same containers again), compile the step with
  the C compiler into the disk cache (0.2-0.6 s once per model, constants and container count,
  then about 10x faster); env SLOSHPLAN_CASADI_JIT=0/1 forces it.
- ``"adaptive"``: scipy ``solve_ivp`` DOP853 (rtol 1e-10, atol 1e-13) on the NumPy right-hand
  side, dense output sampled at ``sample_hz``: the reference.
"""

from __future__ import annotations

import logging
import math
import shutil
import time
from dataclasses import dataclass, field
from functools import lru_cache
from types import MappingProxyType
from typing import Any, Mapping

import numpy as np

from sloshplan import budget, switches
from sloshplan.arrays import freeze_fields
from sloshplan.errors import ModelDivergedError, SolverError
from sloshplan.jit import compile_functions
from sloshplan.stages import slosh
from sloshplan.stages.artifacts import (ContainerCheck, SloshLimits, TrayLayout, TrayMotion,
                                        Verification)
from sloshplan.stages.slosh import SloshConstants

logger = logging.getLogger(__name__)

ENVELOPE = "envelope"
ENVELOPE_MODELS = ("NL", "Lp")
"""The conservative mode: per-sample maximum of the NL and L_p heights."""

VERIFY_MODELS = (*slosh.MODELS, ENVELOPE)
INTEGRATORS = ("rk4", "adaptive")

ADAPTIVE_RTOL = 1e-10
ADAPTIVE_ATOL = 1e-13
ADAPTIVE_MAX_STEP_S = 0.02
"""The reference integrator may not step over a short motion that follows a rest."""

RK4_CHUNK_STEPS = 2000
"""Steps per mapaccum call (building one mapaccum over all steps costs more than the loop)."""

RK4_ORDER = 4

JIT_ENV = switches.CASADI_JIT_ENV
JIT_MIN_CONTAINER_STEPS = 10_000
"""auto: compile the RK4 step when containers x steps reaches this. Measured on this machine: the
compile takes 0.19 / 0.30 / 0.59 s for 1 / 4 / 8 NL containers (then it is in the disk cache); a
check costs about 2.0 us per container-step on the virtual machine and 0.2 us compiled (full and
half rate); a plan checks the same containers 2-4 times (rounds, baselines). matrix_arc (4 x 9656
steps, below the former 50 000): refine 1.03 -> 0.88 s, baselines 0.31 -> 0.05 s."""
JIT_COMPILER = "gcc"
JIT_FLAGS = ["-O2"]
JIT_TAG = "sloshplan_verify_rk4"


@dataclass(frozen=True)
class SloshSimulation:
    """Sloshing of every container on a uniform time grid from t = 0 (motion start).

    ``states[k, i]`` is container i's model state at ``t_s[k]``: [x, y, xd, yd] (m, m/s) in the
    model's frame, plus [thl, thld] (rad, rad/s) for the *_vd models.
    """

    model: str
    t_s: np.ndarray  # (k,)
    eta_m: np.ndarray  # (k, n) sloshing height of each container
    states: np.ndarray  # (k, n, n_states)
    t_end_s: float  # end of the motion (rest afterwards)
    offsets_m: np.ndarray  # (n, 2) container positions on the tray
    diagnostics: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        freeze_fields(self, t_s=(None,), eta_m=(None, None), states=(None, None, None),
                      offsets_m=(None, 2))
        object.__setattr__(self, "diagnostics", MappingProxyType(dict(self.diagnostics)))
        k, n = self.eta_m.shape
        if self.t_s.size != k or self.states.shape[:2] != (k, n) or self.offsets_m.shape[0] != n:
            raise ValueError("SloshSimulation: t_s, eta_m, states and offsets_m disagree in shape")

    @property
    def sample_hz(self) -> float:
        return 1.0 / float(self.t_s[1] - self.t_s[0])


# ---------------------------------------------------------------------------------------------
# Inputs: container accelerations on the time grid
# ---------------------------------------------------------------------------------------------


def _inputs_at(motion: TrayMotion, offsets_m: np.ndarray, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Right-hand-side inputs at every one of `t_s` (see `_model_inputs`)."""
    st = motion.state(t_s)
    th, thd, thdd = (np.asarray(a, dtype=float)[:, None] for a in (st.theta_rad, st.thd_rad_s, st.thdd_rad_s2))
    rdd = np.asarray(st.rdd_m_s2, dtype=float)
    ax, ay, az = slosh.container_acceleration(offsets_m[None, :, 0], offsets_m[None, :, 1],
                                              [rdd[:, 0:1], rdd[:, 1:2], rdd[:, 2]], th, thd, thdd)
    n = offsets_m.shape[0]
    u = np.empty((2 * n + 4, t_s.size))
    u[0:2 * n:2] = ax.T
    u[1:2 * n:2] = ay.T
    u[2 * n] = az
    u[2 * n + 1] = th[:, 0]
    u[2 * n + 2] = thd[:, 0]
    u[2 * n + 3] = thdd[:, 0]
    return u, thd[:, 0]


def _model_inputs(motion: TrayMotion, offsets_m: np.ndarray, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Right-hand-side inputs at the increasing times `t_s`: rows [ax_0, ay_0, ..., ax_n-1, ay_n-1,
    az, th, thd, thdd]. Returns (inputs (2n + 4, k), tray yaw rate (k,)).

    A TrayMotion holds still after t_end (its protocol), so when its inputs at the first time after
    t_end and at the last time are the same numbers, that column stands for every time in between
    (the rest after the motion is most of a check's grid: matrix_arc's inputs 6.5 -> 3.0 ms, the
    same bits); a motion whose inputs differ there (one that keeps moving) is evaluated at every time."""
    moving = int(np.searchsorted(t_s, motion.t_end_s, side="right"))
    if t_s.size - moving < 3:
        return _inputs_at(motion, offsets_m, t_s)
    u, thd = _inputs_at(motion, offsets_m, np.concatenate([t_s[:moving + 1], t_s[-1:]]))
    if not np.array_equal(u[:, -2], u[:, -1]):  # row 2n + 2 is the yaw rate
        return _inputs_at(motion, offsets_m, t_s)
    rest = t_s.size - moving
    return (np.concatenate([u[:, :-1], np.repeat(u[:, -1:], rest - 1, axis=1)], axis=1),
            np.concatenate([thd[:-1], np.repeat(thd[-1:], rest - 1)]))


def _initial_state(model: slosh.SloshModel, n: int, theta0_rad: float) -> np.ndarray:
    """From rest: sloshing states 0; *_vd liquid yaw at the tray's, rate 0. Shape (n, n_states)."""
    x0 = np.zeros((n, model.n_states))
    if model.frame == "liquid":
        x0[:, 4] = theta0_rad
    return x0


# ---------------------------------------------------------------------------------------------
# Fast path: CasADi RK4, built once per (model, constants, container count)
# ---------------------------------------------------------------------------------------------


@lru_cache(maxsize=64)
def rhs_function(model_name: str, constants: SloshConstants, n: int):
    """CasADi Function f(x (n*ns), u (2n+4)) -> dx/dt of all n containers (stacked)."""
    import casadi as ca

    model = slosh.get_model(model_name)
    ns = model.n_states
    x = ca.SX.sym("x", ns * n)
    u = ca.SX.sym("u", 2 * n + 4)
    az, th, thd, thdd = u[2 * n], u[2 * n + 1], u[2 * n + 2], u[2 * n + 3]
    out = []
    for i in range(n):
        state = [x[ns * i + j] for j in range(ns)]
        out += slosh.state_derivative(model, constants, state, u[2 * i], u[2 * i + 1], az, th, thd, thdd,
                                      ops=slosh.CASADI)
    return ca.Function(f"slosh_{model.name}_{n}", [x, u], [ca.vertcat(*out)], ["x", "u"], ["xdot"])


@lru_cache(maxsize=1)
def _compiler_available() -> bool:
    return shutil.which(JIT_COMPILER) is not None


_KEPT_COMPILED: set[tuple[str, SloshConstants, int]] = set()
"""(model, constants, container count) whose RK4 step a planner asked to keep compiled."""


def keep_compiled(model_name: str, constants: SloshConstants, n: int) -> bool:
    """Compile the RK4 step of this check now (disk cache) and use it for every later check of
    it in this process, whatever its length (unless SLOSHPLAN_CASADI_JIT=0). For a planner that
    checks the same containers again and again. Returns whether the step is compiled."""
    names = ENVELOPE_MODELS if model_name.lower() == ENVELOPE else (slosh.get_model(model_name).name,)
    if switches.switch(JIT_ENV) == "off" or not _compiler_available():
        return False
    for name in names:
        _KEPT_COMPILED.add((name, constants, n))
        rk4_step_function(name, constants, n, True)
    return True


def jit_wanted(n: int, steps: int, model_name: str | None = None, constants: SloshConstants | None = None) -> bool:
    """Compile the RK4 step to machine code? Env SLOSHPLAN_CASADI_JIT = auto (default) | 0 | 1;
    auto: long runs, and the checks `keep_compiled` names."""
    mode = switches.switch(JIT_ENV)
    if mode == "off":
        return False
    if mode == "on":
        return _compiler_available()
    if (model_name, constants, n) in _KEPT_COMPILED:
        return True
    return n * steps >= JIT_MIN_CONTAINER_STEPS and _compiler_available()


@lru_cache(maxsize=64)
def rk4_step_function(model_name: str, constants: SloshConstants, n: int, jit: bool = False):
    """CasADi Function step(x, [u(t); u(t + h/2); u(t + h)], h) -> x(t + h), classical RK4.

    ``jit``: compiled with the system C compiler into the disk cache (sloshplan.jit: once per
    model, constants and container count; later processes load it); falls back to CasADi's
    virtual machine if compiling fails.
    """
    import casadi as ca

    f = rhs_function(model_name, constants, n)
    nx, nu = f.size1_in(0), f.size1_in(1)
    x = ca.SX.sym("x", nx)
    uu = ca.SX.sym("uu", 3 * nu)
    h = ca.SX.sym("h")
    u0, um, u1 = uu[:nu], uu[nu:2 * nu], uu[2 * nu:]
    k1 = f(x, u0)
    k2 = f(x + 0.5 * h * k1, um)
    k3 = f(x + 0.5 * h * k2, um)
    k4 = f(x + h * k3, u1)
    x_next = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    step = ca.Function(f"rk4_{f.name()}", [x, uu, h], [x_next], ["x", "uu", "h"], ["x_next"], {"cse": True})
    if jit:
        try:
            (compiled,), diag = compile_functions([step], JIT_TAG, compiler=JIT_COMPILER, flags=tuple(JIT_FLAGS))
            logger.debug("RK4 step of the sloshing check: %s", diag)
            return compiled
        except RuntimeError as exc:  # no working compiler: the virtual machine is only slower
            logger.warning("compiling the sloshing check failed, using the virtual machine: %s",
                           str(exc).splitlines()[0] if str(exc) else exc.__class__.__name__)
    return step


def clear_compiled() -> None:
    """Forget the RK4 functions built or loaded in this process (as a new process would start);
    the checks `keep_compiled` named stay compiled, and load their library again when next used."""
    rk4_step_function.cache_clear()
    rk4_chunk_function.cache_clear()


@lru_cache(maxsize=64)
def rk4_chunk_function(model_name: str, constants: SloshConstants, n: int, steps: int = RK4_CHUNK_STEPS,
                       jit: bool = False):
    """`steps` RK4 steps in one call (mapaccum): (x0, uu (3nu, steps), h) -> x (nx, steps)."""
    return rk4_step_function(model_name, constants, n, jit).mapaccum(f"rk4_chunk_{steps}", steps)


def _integrate_rk4(model_name: str, constants: SloshConstants, n: int, x0: np.ndarray,
                   nodes: np.ndarray, h_s: float, jit: bool = False) -> np.ndarray:
    """RK4 with inputs at full and half steps: `nodes` (nu, 2m + 1) -> states (m + 1, nx).

    The chunk function reads and writes NumPy memory in place (CasADi's `Function.buffer`): its
    column-major (rows, steps) blocks are the C-ordered (steps, rows) arrays here. Converting the
    blocks to and from CasADi's DM took 2/3 of matrix_arc's check (4 containers, 9656 steps:
    78 ms -> 23 ms, the same bits)."""
    m = (nodes.shape[1] - 1) // 2
    nu = nodes.shape[0]
    uu = np.empty((m + RK4_CHUNK_STEPS, 3 * nu))  # steps x [u(t); u(t + h/2); u(t + h)]
    for j in range(3):  # node 2k + j is step k's j-th input
        uu[:m, j * nu:(j + 1) * nu] = nodes[:, j:j + 2 * m:2].T
    uu[m:] = uu[m - 1]  # the last call is padded; its extra steps are discarded
    chunk = rk4_chunk_function(model_name, constants, n, RK4_CHUNK_STEPS, jit)
    buf, evaluate = chunk.buffer()
    h = np.full(RK4_CHUNK_STEPS, h_s)  # the map takes h per step
    out = np.empty((m + RK4_CHUNK_STEPS + 1, x0.size))
    out[0] = x0
    buf.set_arg(2, memoryview(h))
    for start in range(0, m, RK4_CHUNK_STEPS):
        buf.set_arg(0, memoryview(out[start]))
        buf.set_arg(1, memoryview(uu[start:start + RK4_CHUNK_STEPS]))
        buf.set_res(0, memoryview(out[start + 1:start + 1 + RK4_CHUNK_STEPS]))
        evaluate()
    return out[:m + 1]


# ---------------------------------------------------------------------------------------------
# Reference path: adaptive DOP853 on the NumPy right-hand side
# ---------------------------------------------------------------------------------------------


def _integrate_adaptive(model: slosh.SloshModel, constants: SloshConstants, motion: TrayMotion,
                        offsets_m: np.ndarray, x0: np.ndarray, t_grid: np.ndarray) -> tuple[np.ndarray, dict]:
    from scipy.integrate import solve_ivp

    n, ns = x0.shape

    def rhs(t: float, xflat: np.ndarray) -> np.ndarray:
        u, _ = _model_inputs(motion, offsets_m, np.array([t]))
        u = u[:, 0]
        s = xflat.reshape(n, ns)
        d = slosh.state_derivative(model, constants, [s[:, j] for j in range(ns)], u[0:2 * n:2],
                                   u[1:2 * n:2], u[2 * n], u[2 * n + 1], u[2 * n + 2], u[2 * n + 3])
        return np.stack([np.broadcast_to(v, (n,)) for v in d], axis=1).ravel()

    sol = solve_ivp(rhs, (float(t_grid[0]), float(t_grid[-1])), x0.ravel(), method="DOP853",
                    t_eval=t_grid, rtol=ADAPTIVE_RTOL, atol=ADAPTIVE_ATOL, max_step=ADAPTIVE_MAX_STEP_S)
    if not sol.success:
        raise SolverError("sloshing simulation failed", solver="DOP853", status=str(sol.message))
    return sol.y.T, {"rhs_evaluations": int(sol.nfev), "rtol": ADAPTIVE_RTOL, "atol": ADAPTIVE_ATOL}


# ---------------------------------------------------------------------------------------------
# simulate
# ---------------------------------------------------------------------------------------------


def _heights(model: slosh.SloshModel, constants: SloshConstants, states: np.ndarray,
             thd: np.ndarray) -> np.ndarray:
    """eta (k, n) from states (k, n, ns) and the tray yaw rate (k,)."""
    return np.asarray(slosh.sloshing_height(model, constants, states[:, :, 0], states[:, :, 1], thd[:, None]))


def refined_peak(t_s: np.ndarray, eta: np.ndarray, mask: np.ndarray) -> tuple[float, float]:
    """Largest value of `eta` where `mask`, refined by the parabola through its 3 samples.

    The parabola's vertex is kept only if it stays inside the window; the result is never below
    the largest sample. Returns (peak, time of the peak); (0, nan) for an empty window.
    """
    idx = np.flatnonzero(mask)
    if idx.size == 0:
        return 0.0, math.nan
    i = int(idx[np.argmax(eta[idx])])
    peak, t_peak = float(eta[i]), float(t_s[i])
    if 0 < i < eta.size - 1:
        ym, y0, yp = float(eta[i - 1]), float(eta[i]), float(eta[i + 1])
        curvature = ym - 2.0 * y0 + yp
        if curvature < 0.0:
            delta = 0.5 * (ym - yp) / curvature  # vertex offset in samples, |delta| <= 1/2 at a max
            dt = 0.5 * (t_s[i + 1] - t_s[i - 1])
            t_vertex = t_s[i] + delta * dt
            if mask[i - 1 if delta < 0 else i + 1]:
                value = y0 - 0.25 * (ym - yp) * delta
                if value > peak:
                    peak, t_peak = value, float(t_vertex)
    return peak, t_peak


def _peaks(t_s: np.ndarray, eta_m: np.ndarray, t_end_s: float) -> np.ndarray:
    """Per container [eta_max, t_peak, eta_residual_max, t_residual_peak], shape (n, 4)."""
    during = t_s <= t_end_s
    out = np.empty((eta_m.shape[1], 4))
    for j in range(eta_m.shape[1]):
        out[j, 0:2] = refined_peak(t_s, eta_m[:, j], during)
        out[j, 2:4] = refined_peak(t_s, eta_m[:, j], ~during)
    return out


def _time_grid(t_end_s: float, rest_s: float, sample_hz: float, n: int = 1, n_states: int = 4
               ) -> tuple[np.ndarray, float]:
    """Uniform grid from 0 covering [0, t_end + rest] with an even number of steps; first the
    memory the check of `n` containers on it needs is held against the run's budget."""
    if not (sample_hz > 0 and math.isfinite(sample_hz)):
        raise ValueError("sample_hz must be positive")
    if not (rest_s >= 0 and math.isfinite(rest_s)):
        raise ValueError("rest_s must be >= 0")
    steps_f = budget.simulation_steps(t_end_s, rest_s, sample_hz)
    budget.require_memory(budget.simulation_bytes(n, n_states, steps_f),
                          what=(f"the sloshing check of {n} container(s) over t_end {t_end_s:.4g} s + rest_s "
                                f"{rest_s:.4g} s at {sample_hz:g} Hz"), key="slosh.rest_s")
    dt = 1.0 / sample_hz
    steps = max(2, math.ceil((t_end_s + rest_s) * sample_hz - 1e-9))
    steps += steps % 2
    return np.arange(steps + 1) * dt, dt


def _check_finite(model_name: str, t_s: np.ndarray, eta_m: np.ndarray) -> None:
    """ModelDivergedError where a height is not finite: the model ran away on this motion (far
    beyond what it describes, or what a robot can do), so nothing can be said of its sloshing."""
    bad = ~np.isfinite(eta_m)
    if bad.any():
        k, c = np.argwhere(bad)[0]
        raise ModelDivergedError(f"the {model_name} sloshing model diverges on this motion: container {c}'s height "
                                 f"is not finite from t = {t_s[k]:.4f} s (a tray acceleration far beyond a robot's?)",
                                 model=model_name, t_s=float(t_s[k]), container=int(c))


def simulate(motion: TrayMotion, tray: TrayLayout, constants: SloshConstants, *, model: str = "NL",
             rest_s: float = 3.0, sample_hz: float = 2000.0, integrator: str = "rk4",
             error_estimate: bool = True, initial_state: np.ndarray | None = None) -> SloshSimulation:
    """Simulate every container of `tray` from rest over [0, t_end + rest_s] (s).

    ``model``: one of L, NL, Lp, NLp, Lvd, NLvd; ``integrator``: 'rk4' (fixed step at
    ``sample_hz``, with a step-doubling error estimate unless ``error_estimate=False``) or
    'adaptive' (DOP853 reference). ``initial_state`` (n, n_states) replaces the rest state
    (for free-oscillation checks). Heights are sampled at ``sample_hz`` (Hz).
    """
    m = slosh.get_model(model)
    if integrator not in INTEGRATORS:
        raise ValueError(f"unknown integrator {integrator!r}; choose one of {', '.join(INTEGRATORS)}")
    wall0 = time.perf_counter()
    t_end = float(motion.t_end_s)
    offsets = np.asarray(tray.offsets_m, dtype=float)
    n = offsets.shape[0]
    t_grid, dt = _time_grid(t_end, rest_s, sample_hz, n, m.n_states)
    steps = t_grid.size - 1
    t_nodes = np.arange(2 * steps + 1) * (0.5 * dt)  # full and half steps
    nodes, thd_nodes = _model_inputs(motion, offsets, t_nodes)
    x0 = _initial_state(m, n, float(nodes[2 * n + 1, 0]))
    if initial_state is not None:
        x0 = np.array(initial_state, dtype=float).reshape(n, m.n_states)
    thd = thd_nodes[::2]
    diagnostics: dict[str, Any] = {"integrator": integrator, "model": m.name, "containers": n,
                                   "sample_hz": float(sample_hz), "steps": int(steps)}
    if integrator == "rk4":
        jit = jit_wanted(n, steps, m.name, constants)
        diagnostics["jit"] = jit
        flat = _integrate_rk4(m.name, constants, n, x0.ravel(), nodes, dt, jit)
        states = flat.reshape(steps + 1, n, m.n_states)
        eta = _heights(m, constants, states, thd)
        if error_estimate:
            coarse = _integrate_rk4(m.name, constants, n, x0.ravel(), nodes[:, ::2], 2.0 * dt, jit)
            eta_coarse = _heights(m, constants, coarse.reshape(steps // 2 + 1, n, m.n_states), thd[::2])
            fine_peaks = _peaks(t_grid, eta, t_end)[:, [0, 2]]
            coarse_peaks = _peaks(t_grid[::2], eta_coarse, t_end)[:, [0, 2]]
            change = float(np.max(np.abs(fine_peaks - coarse_peaks)))
            diagnostics["peak_change_at_half_rate_m"] = change
            diagnostics["error_estimate_m"] = change / (2**RK4_ORDER - 1)
    else:
        flat, extra = _integrate_adaptive(m, constants, motion, offsets, x0, t_grid)
        diagnostics.update(extra)
        states = flat.reshape(steps + 1, n, m.n_states)
        eta = _heights(m, constants, states, thd)
    _check_finite(m.name, t_grid, eta)
    diagnostics["wall_s"] = time.perf_counter() - wall0
    logger.debug("simulated %s on %d containers, %d steps, %.3f s", m.name, n, steps, diagnostics["wall_s"])
    return SloshSimulation(model=m.name, t_s=t_grid, eta_m=eta, states=states, t_end_s=t_end,
                           offsets_m=offsets, diagnostics=diagnostics)


def envelope_heights(motion: TrayMotion, tray: TrayLayout, constants: SloshConstants, *,
                     rest_s: float = 3.0, sample_hz: float = 2000.0, integrator: str = "rk4",
                     error_estimate: bool = True) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Conservative heights: per-sample maximum of the NL and L_p models. Returns (t_s, eta_m, diag)."""
    sims = [simulate(motion, tray, constants, model=name, rest_s=rest_s, sample_hz=sample_hz,
                     integrator=integrator, error_estimate=error_estimate) for name in ENVELOPE_MODELS]
    eta = np.maximum(sims[0].eta_m, sims[1].eta_m)
    diag: dict[str, Any] = {"envelope_of": list(ENVELOPE_MODELS),
                            "steps": sims[0].diagnostics["steps"],
                            "wall_s": sum(s.diagnostics["wall_s"] for s in sims)}
    estimates = [s.diagnostics.get("error_estimate_m") for s in sims]
    if all(e is not None for e in estimates):
        diag["error_estimate_m"] = max(estimates)
    diag["share_of_samples_from_Lp"] = float(np.mean(sims[1].eta_m > sims[0].eta_m))
    return sims[0].t_s, eta, diag


# ---------------------------------------------------------------------------------------------
# verify
# ---------------------------------------------------------------------------------------------


def verify(motion: TrayMotion, tray: TrayLayout, constants: SloshConstants, limits: SloshLimits, *,
           model: str = "NL", rest_s: float = 3.0, sample_hz: float = 2000.0,
           integrator: str = "rk4") -> Verification:
    """Check every container: peak height during [0, t_end] <= eta_limit_m and after it
    <= residual_limit_m (m). ``model`` is one of the six models or 'envelope' (NL and L_p)."""
    wall0 = time.perf_counter()
    if model.lower() == ENVELOPE:
        t_s, eta, diag = envelope_heights(motion, tray, constants, rest_s=rest_s, sample_hz=sample_hz,
                                          integrator=integrator)
        name = ENVELOPE
        diag["mode"] = "conservative: per-sample maximum of NL and Lp heights"
    else:
        sim = simulate(motion, tray, constants, model=model, rest_s=rest_s, sample_hz=sample_hz,
                       integrator=integrator)
        t_s, eta, diag, name = sim.t_s, sim.eta_m, dict(sim.diagnostics), sim.model
    t_end = float(motion.t_end_s)
    peaks = _peaks(t_s, eta, t_end)
    checks = []
    for j, (offset, row) in enumerate(zip(np.asarray(tray.offsets_m), peaks)):
        passed = bool(row[0] <= limits.eta_limit_m and row[2] <= limits.residual_limit_m)
        checks.append(ContainerCheck(index=j, offset_m=(float(offset[0]), float(offset[1])),
                                     eta_max_m=float(row[0]), t_peak_s=float(row[1]),
                                     eta_residual_max_m=float(row[2]), t_residual_peak_s=float(row[3]),
                                     passed=passed))
    diag = dict(diag)
    diag.update(integrator=integrator, sample_hz=float(sample_hz), rest_s=float(rest_s),
                wall_s=time.perf_counter() - wall0)
    result = Verification(model=name, passed=all(c.passed for c in checks), eta_limit_m=limits.eta_limit_m,
                          residual_limit_m=limits.residual_limit_m, t_end_s=t_end, containers=tuple(checks),
                          t_s=t_s, eta_m=eta, diagnostics=diag)
    logger.info("verify %s: %s, eta_max %.2f mm, residual %.2f mm, %.3f s", name,
                "passed" if result.passed else "FAILED", 1e3 * result.eta_max_m,
                1e3 * result.eta_residual_max_m, diag["wall_s"])
    return result
