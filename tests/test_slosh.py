"""The sloshing physics of stages/slosh.py against closed forms and an independent derivation.

The Lagrangian check derives the NL and L equations of motion afresh (CasADi automatic
differentiation of T, V and the Rayleigh function D of thesis sec. 2.2, written here from the
physics: a point mass on the paraboloid z = C rho^2 / (2R) in a container that translates and yaws),
so the misprints listed in ../shared/MODEL.md sec. 4 cannot hide in slosh.py.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
from scipy.interpolate import PPoly

from sloshplan.stages import slosh
from sloshplan.stages.artifacts import GeometricPath, PathMotion, TimeLaw, TrayLayout, TrayState
from sloshplan.stages.verify import simulate

SYMBOLIC_NUMERIC_REL = 1e-12
LAGRANGE_REL = 1e-10
FD_JACOBIAN_REL = 1e-6
FD_STEP = 1e-6
FREQUENCY_REL = 1e-4
DECAY_REL = 2e-3
SMALL_AMPLITUDE_REL = 1e-3
QUADRATIC_SCALING_REL = 0.02
VORTEX_REL = 1e-9
INVARIANCE_ABS_M = 1e-10
ENERGY_INCREASE_REL = 1e-12

C_ROW = slosh.container_constants(0.035, 0.040)
C_THESIS = slosh.container_constants(0.049, 0.080)


# ---------------------------------------------------------------------------------------------
# Small motions that implement the TrayMotion protocol
# ---------------------------------------------------------------------------------------------


class RestMotion:
    """The tray never moves (t_end = 0)."""

    t_end_s = 0.0

    def state(self, t_s):
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        z3, z1 = np.zeros((t.size, 3)), np.zeros(t.size)
        return TrayState(t, z3, z3, z3, z1, z1, z1)


class SpinMotion:
    """Yaw about O' spun up smoothly (quintic smoothstep over t_up) to a constant rate."""

    def __init__(self, rate_rad_s: float, t_up_s: float, t_end_s: float):
        self.rate, self.t_up, self.t_end_s = rate_rad_s, t_up_s, t_end_s

    def state(self, t_s):
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        tau = np.clip(t / self.t_up, 0.0, 1.0)
        p = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
        dp = (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / self.t_up
        ip = self.t_up * (2.5 * tau**4 - 3 * tau**5 + tau**6)  # integral of p dt on [0, t_up]
        theta = self.rate * np.where(t < self.t_up, ip, 0.5 * self.t_up + (t - self.t_up))
        z3 = np.zeros((t.size, 3))
        return TrayState(t, z3, z3, z3, theta, self.rate * p, self.rate * dp)


def smooth_law(t_end_s: float) -> TimeLaw:
    """s(t) = 10 tau^3 - 15 tau^4 + 6 tau^5: rest to rest in t_end_s."""
    powers = np.arange(5, -1, -1)
    c = np.array([6.0, -15.0, 10.0, 0.0, 0.0, 0.0]) / t_end_s**powers
    return TimeLaw.from_ppoly(PPoly(c[:, None], np.array([0.0, t_end_s])), source="test:smoothstep")


def curved_path(yaw_offset_rad: float = 0.0, theta_rad: tuple[float, float] = (0.0, math.pi)) -> GeometricPath:
    """A planar degree-4 B-spline arc, optionally rotated about world z with the tray yaw."""
    pts = np.array([[0.0, 0.0, 0.0], [0.15, 0.02, 0.0], [0.3, 0.12, 0.01], [0.35, 0.3, 0.02],
                    [0.25, 0.45, 0.0], [0.1, 0.5, 0.0]])
    cs, sn = math.cos(yaw_offset_rad), math.sin(yaw_offset_rad)
    rot = np.array([[cs, -sn, 0.0], [sn, cs, 0.0], [0.0, 0.0, 1.0]])
    deg = 4
    n = pts.shape[0]
    knots = np.r_[np.zeros(deg + 1), np.linspace(0.0, 1.0, n - deg + 1)[1:-1], np.ones(deg + 1)]
    return GeometricPath(knots, pts @ rot.T, deg, theta_rad[0] + yaw_offset_rad, theta_rad[1] + yaw_offset_rad)


# ---------------------------------------------------------------------------------------------
# Symbolic and numeric right-hand sides
# ---------------------------------------------------------------------------------------------


def random_inputs(rng: np.random.Generator, model: slosh.SloshModel):
    state = list(rng.normal(0.0, 1.0, 4) * [0.01, 0.01, 0.2, 0.2])
    if model.n_states == 6:
        state += [rng.uniform(-7, 7), rng.normal(0.0, 3.0)]
    ax, ay, az = rng.normal(0.0, 4.0, 3)
    th, thd, thdd = rng.uniform(-7, 7), rng.normal(0.0, 4.0), rng.normal(0.0, 20.0)
    return state, (ax, ay, az, th, thd, thdd)


def symbolic_rhs(model: slosh.SloshModel, c: slosh.SloshConstants) -> ca.Function:
    x = ca.SX.sym("x", model.n_states)
    u = ca.SX.sym("u", 6)
    out = slosh.state_derivative(model, c, [x[j] for j in range(model.n_states)], *[u[j] for j in range(6)],
                                 ops=slosh.CASADI)
    return ca.Function("f", [x, u], [ca.vertcat(*out)])


@pytest.mark.parametrize("name", list(slosh.MODELS))
def test_symbolic_and_numeric_rhs_agree(name):
    model = slosh.get_model(name)
    f = symbolic_rhs(model, C_ROW)
    rng = np.random.default_rng(7)
    for _ in range(20):
        state, u = random_inputs(rng, model)
        num = np.array(slosh.state_derivative(model, C_ROW, state, *u), dtype=float)
        sym = np.asarray(f(state, u)).ravel()
        assert np.allclose(sym, num, rtol=SYMBOLIC_NUMERIC_REL, atol=SYMBOLIC_NUMERIC_REL * np.max(np.abs(num)))


def test_nl_jacobian_matches_finite_differences():
    model = slosh.get_model("NL")
    f = symbolic_rhs(model, C_ROW)
    x = ca.SX.sym("x", 4)
    u = ca.SX.sym("u", 6)
    jac = ca.Function("J", [x, u], [ca.jacobian(f(x, u), ca.vertcat(x, u))])
    rng = np.random.default_rng(11)
    for _ in range(5):
        state, inputs = random_inputs(rng, model)
        z = np.r_[state, inputs]
        analytic = np.asarray(jac(state, inputs))
        fd = np.empty_like(analytic)
        for j in range(z.size):
            step = FD_STEP * max(1.0, abs(z[j]))
            zp, zm = z.copy(), z.copy()
            zp[j] += step
            zm[j] -= step
            fp = np.array(slosh.state_derivative(model, C_ROW, list(zp[:4]), *zp[4:]), dtype=float)
            fm = np.array(slosh.state_derivative(model, C_ROW, list(zm[:4]), *zm[4:]), dtype=float)
            fd[:, j] = (fp - fm) / (2.0 * step)
        scale = np.max(np.abs(analytic))
        assert np.max(np.abs(analytic - fd)) <= FD_JACOBIAN_REL * scale


# ---------------------------------------------------------------------------------------------
# Independent Lagrangian derivation (MODEL.md misprints: ydd coupling, C^2 damping, y^2 mass term)
# ---------------------------------------------------------------------------------------------


def lagrangian_acceleration(c: slosh.SloshConstants, nonlinear: bool) -> ca.Function:
    """(q, qd, a_c, theta, thd, thdd, v_c) -> qdd from Euler-Lagrange with Rayleigh dissipation."""
    q, qd = ca.SX.sym("q", 2), ca.SX.sym("qd", 2)
    vc, ac = ca.SX.sym("vc", 3), ca.SX.sym("ac", 3)
    th, thd, thdd = ca.SX.sym("th"), ca.SX.sym("thd"), ca.SX.sym("thdd")
    cr = c.c_shape / c.radius_m
    rot = ca.vertcat(ca.horzcat(ca.cos(th), -ca.sin(th)), ca.horzcat(ca.sin(th), ca.cos(th)))
    skew = ca.DM([[0.0, -1.0], [1.0, 0.0]])
    rho2 = ca.dot(q, q)
    zd = cr * ca.dot(q, qd)  # z = C rho^2 / (2 R) on the paraboloid
    horizontal = vc[0:2] + rot @ qd + thd * (rot @ (skew @ q))
    vertical = vc[2] + zd
    kinetic = 0.5 * ca.dot(horizontal, horizontal) + 0.5 * vertical**2
    if not nonlinear:
        kinetic = kinetic - 0.5 * zd**2  # the linear model keeps only first-order terms
    potential = c.g_m_s2 * 0.5 * cr * rho2
    if nonlinear:
        potential = potential + c.alpha * c.omega_rad_s**2 * rho2**c.w / (2.0 * c.w)
    rel_speed2 = ca.dot(qd, qd) + (zd**2 if nonlinear else 0.0)
    rayleigh = c.zeta * c.omega_rad_s * rel_speed2
    lag = kinetic - potential
    p = ca.gradient(lag, qd)
    mass = ca.jacobian(p, qd)
    dp_rest = (ca.jacobian(p, q) @ qd + ca.jacobian(p, vc) @ ac + ca.jacobian(p, th) * thd
               + ca.jacobian(p, thd) * thdd)
    rhs = ca.gradient(lag, q) - ca.gradient(rayleigh, qd) - dp_rest
    qdd = ca.solve(mass, rhs)
    return ca.Function("lagrange", [q, qd, ac, th, thd, thdd, vc], [qdd])


@pytest.mark.parametrize("name", list(slosh.MODELS))
def test_equations_of_motion_match_an_independent_lagrangian(name):
    model = slosh.get_model(name)
    lag = lagrangian_acceleration(C_THESIS, model.nonlinear)
    rng = np.random.default_rng(3)
    for _ in range(20):
        state, (ax, ay, az, th, thd, thdd) = random_inputs(rng, model)
        d = slosh.state_derivative(model, C_THESIS, state, ax, ay, az, th, thd, thdd)
        if model.frame == "world":  # coordinates in world axes: the frame does not yaw
            frame = (0.0, 0.0, 0.0)
        elif model.frame == "liquid":  # coordinates turn with the liquid
            frame = (state[4], state[5], (thd - state[5]) / C_THESIS.liquid_spin_time_constant_s)
        else:
            frame = (th, thd, thdd)
        expected = np.asarray(lag(state[0:2], state[2:4], [ax, ay, az], *frame, rng.normal(0, 1, 3))).ravel()
        got = np.array([d[2], d[3]], dtype=float)
        assert np.allclose(got, expected, rtol=LAGRANGE_REL, atol=LAGRANGE_REL * np.max(np.abs(expected)))


def test_free_energy_decays_at_the_rayleigh_rate_with_k2_damping():
    """dE/dt = -2 D with D = zeta omega (xd^2 + yd^2 + (C/R)^2 (x xd + y yd)^2), tray at rest."""
    model = slosh.get_model("NL")
    s = ca.SX.sym("s", 4)
    energy = slosh.free_energy(model, C_THESIS, s[0], s[1], s[2], s[3])
    grad = ca.Function("g", [s], [ca.gradient(energy, s)])
    rng = np.random.default_rng(5)
    for _ in range(10):
        state, _ = random_inputs(rng, model)
        d = np.array(slosh.state_derivative(model, C_THESIS, state, 0.0, 0.0, 0.0, 0.3, 0.0, 0.0), dtype=float)
        de_dt = float(np.asarray(grad(state)).ravel() @ d)
        x, y, xd, yd = state
        rayleigh = C_THESIS.zeta * C_THESIS.omega_rad_s * (xd**2 + yd**2 + C_THESIS.k2_per_m2 * (x * xd + y * yd) ** 2)
        assert de_dt == pytest.approx(-2.0 * rayleigh, rel=LAGRANGE_REL)


def test_free_energy_never_increases_along_an_nl_trajectory():
    tray = TrayLayout(np.zeros((1, 2)))
    x0 = np.array([[0.012, -0.004, 0.05, 0.25]])
    sim = simulate(RestMotion(), tray, C_THESIS, model="NL", rest_s=3.0, error_estimate=False, initial_state=x0)
    st = sim.states[:, 0, :]
    energy = slosh.free_energy(slosh.get_model("NL"), C_THESIS, st[:, 0], st[:, 1], st[:, 2], st[:, 3])
    assert np.max(np.diff(energy)) <= ENERGY_INCREASE_REL * energy[0]
    assert energy[-1] < 0.9 * energy[0]  # and it does dissipate


# ---------------------------------------------------------------------------------------------
# Closed-form anchors from simulations
# ---------------------------------------------------------------------------------------------


def _zero_crossings(t: np.ndarray, x: np.ndarray) -> np.ndarray:
    i = np.flatnonzero((x[:-1] > 0) & (x[1:] <= 0))
    return t[i] + (t[i + 1] - t[i]) * x[i] / (x[i] - x[i + 1])


def _maxima(t: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    i = np.flatnonzero((x[1:-1] > x[:-2]) & (x[1:-1] >= x[2:])) + 1
    ym, y0, yp = x[i - 1], x[i], x[i + 1]
    delta = 0.5 * (ym - yp) / (ym - 2 * y0 + yp)
    return t[i] + delta * (t[1] - t[0]), y0 - 0.25 * (ym - yp) * delta


@pytest.mark.parametrize("name, amplitude_m", [("L", 1e-3), ("Lp", 1e-3), ("NL", 1e-4)])
def test_free_oscillation_frequency_and_decay(name, amplitude_m):
    c = C_THESIS
    tray = TrayLayout(np.zeros((1, 2)))
    sim = simulate(RestMotion(), tray, c, model=name, rest_s=12.0, error_estimate=False,
                   initial_state=np.array([[amplitude_m, 0.0, 0.0, 0.0]]))
    t, x = sim.t_s, sim.states[:, 0, 0]
    crossings = _zero_crossings(t, x)
    period = np.polyfit(np.arange(crossings.size), crossings, 1)[0]
    omega_d = c.omega_rad_s * math.sqrt(1.0 - c.zeta**2)
    assert 2 * math.pi / period == pytest.approx(omega_d, rel=FREQUENCY_REL)
    tp, xp = _maxima(t, x)
    decay = -np.polyfit(tp, np.log(xp), 1)[0]
    assert decay == pytest.approx(c.zeta * c.omega_rad_s, rel=DECAY_REL)


def _l_and_nl(move_scale: float):
    pts = move_scale * np.array([[0.0, 0.0, 0.0], [0.0005, 0.0, 0.0], [0.001, 0.0005, 0.0],
                                 [0.0015, 0.001, 0.0], [0.002, 0.001, 0.0]])
    knots = np.r_[np.zeros(5), np.ones(5)]
    motion = PathMotion(GeometricPath(knots, pts, 4, 0.0, 0.0), smooth_law(0.3))
    tray = TrayLayout(np.zeros((1, 2)))
    lin = simulate(motion, tray, C_THESIS, model="L", rest_s=1.0, error_estimate=False)
    non = simulate(motion, tray, C_THESIS, model="NL", rest_s=1.0, error_estimate=False)
    scale = np.max(np.abs(lin.states[:, 0, :2]))
    rel = np.max(np.abs(non.states[:, 0, :2] - lin.states[:, 0, :2])) / scale
    return lin, non, scale, rel


def test_l_and_nl_coordinates_agree_at_small_amplitude():
    """A 0.2 mm move: the coordinates agree, the difference shrinks as amplitude^2, and the
    heights differ by gain_nl / gain_l = xi^2 / 4 (by design)."""
    lin, non, scale, rel = _l_and_nl(0.1)
    assert scale > 5e-5  # the move does excite the liquid (about 0.1 mm)
    assert rel <= SMALL_AMPLITUDE_REL
    _, _, scale_big, rel_big = _l_and_nl(1.0)
    assert scale_big / scale == pytest.approx(10.0, rel=1e-9)  # both models are linear in the forcing
    assert rel_big / rel == pytest.approx(100.0, rel=QUADRATIC_SCALING_REL)
    ratio = np.max(non.eta_m) / np.max(lin.eta_m)
    assert ratio == pytest.approx(slosh.XI_11**2 / 4.0, rel=SMALL_AMPLITUDE_REL)
    assert C_THESIS.gain_nl / C_THESIS.gain_l == pytest.approx(slosh.XI_11**2 / 4.0, rel=1e-15)


@pytest.mark.parametrize("name", ["Lp", "NLp"])
def test_constant_yaw_rate_gives_the_forced_vortex_height(name):
    rate = 4.0
    c = C_THESIS
    motion = SpinMotion(rate, t_up_s=0.5, t_end_s=2.0)
    sim = simulate(motion, TrayLayout(np.zeros((1, 2))), c, model=name, rest_s=0.0, error_estimate=False)
    steady = sim.t_s > 0.5
    expected = c.radius_m**2 * rate**2 / (4.0 * c.g_m_s2)
    assert np.allclose(sim.eta_m[steady, 0], expected, rtol=VORTEX_REL)
    # The container-frame NL model has no vortex term: a container on the yaw axis stays flat.
    flat = simulate(motion, TrayLayout(np.zeros((1, 2))), c, model="NL", rest_s=0.0, error_estimate=False)
    assert np.max(flat.eta_m) < 1e-12


@pytest.mark.parametrize("name", ["NL", "L", "Lp", "NLp"])
def test_a_tray_rotated_as_a_whole_gives_identical_heights(name):
    tray = TrayLayout.row(4, 0.09)
    law = smooth_law(1.5)
    base = simulate(PathMotion(curved_path(0.0), law), tray, C_ROW, model=name, rest_s=1.0, error_estimate=False)
    turned = simulate(PathMotion(curved_path(1.1), law), tray, C_ROW, model=name, rest_s=1.0,
                      error_estimate=False)
    assert np.max(base.eta_m) > 1e-3
    assert np.max(np.abs(base.eta_m - turned.eta_m)) <= INVARIANCE_ABS_M
