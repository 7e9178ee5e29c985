"""The sloshing physics, written once (thesis ch. 2; ../shared/MODEL.md).

Everything here is backend-agnostic arithmetic: the same functions build CasADi expressions for
the optimizer (``ops=CASADI``) and evaluate NumPy arrays for the checker (``ops=NUMPY``), so the
two cannot drift apart. Only the first sloshing mode is modelled.

Conventions: the sloshing state of one container is ``[x, y, xd, yd]`` (m, m/s), the generalized
coordinates of the sloshing mass, expressed in the model's frame (container frame for L/NL, world
axes for L_p/NL_p, liquid frame for L_vd/NL_vd, which add ``[thl, thld]``: liquid yaw in rad and
rad/s). Container accelerations are in world axes (m/s^2), tray yaw about world z (rad).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any, Sequence

import numpy as np
from scipy.special import jnp_zeros

logger = logging.getLogger(__name__)

G_M_S2 = 9.81
"""Gravity (m/s^2), the thesis' value."""

XI_11 = float(jnp_zeros(1, 1)[0])
"""First zero of J1' (1.8412), the first sloshing mode of a cylinder."""

NL_ALPHA = 0.58
NL_W = 2
"""Nonlinear spring force alpha * k * r^(2w - 1) (after eq. 2.8)."""

T99_LN = math.log(100.0)
"""ln(1/0.01): the liquid reaches 99 % of the container's yaw rate after t99 = R^2/nu (eq. 2.25)."""

NUMPY = SimpleNamespace(cos=np.cos, sin=np.sin, sqrt=np.sqrt, name="numpy")


def _casadi_ops() -> SimpleNamespace:
    import casadi as ca

    return SimpleNamespace(cos=ca.cos, sin=ca.sin, sqrt=ca.sqrt, name="casadi")


class _LazyOps:
    """CasADi ops, imported on first use so the checker does not need CasADi loaded."""

    _ops: SimpleNamespace | None = None

    def __getattr__(self, item: str) -> Any:
        if _LazyOps._ops is None:
            _LazyOps._ops = _casadi_ops()
        return getattr(_LazyOps._ops, item)


CASADI = _LazyOps()


# ---------------------------------------------------------------------------------------------
# Container constants (eqs. 2.2-2.7, 2.25)
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SloshConstants:
    """First-mode constants of one cylindrical container (SI)."""

    radius_m: float
    fill_height_m: float
    nu_kin_m2_s: float
    g_m_s2: float
    omega_rad_s: float  # (2.2)
    mass_ratio: float  # m1 / mF (2.3)
    zeta: float  # (2.4)
    c_shape: float  # C = xi tanh(xi h / R) (2.7)
    alpha: float = NL_ALPHA
    w: int = NL_W

    @property
    def k2_per_m2(self) -> float:
        """(C/R)^2 (1/m^2): the nonlinear coupling coefficient."""
        return (self.c_shape / self.radius_m) ** 2

    @property
    def c_over_r_per_m(self) -> float:
        """C/R (1/m) = omega^2/g: the vertical-acceleration coupling."""
        return self.c_shape / self.radius_m

    @property
    def gain_nl(self) -> float:
        """eta per unit radial displacement for the NL coordinates (2.18): xi^2 h m1/(mF R)."""
        return XI_11**2 * self.fill_height_m * self.mass_ratio / self.radius_m

    @property
    def gain_l(self) -> float:
        """eta per unit radial displacement for the L coordinates (2.19): 4 h m1/(mF R)."""
        return 4.0 * self.fill_height_m * self.mass_ratio / self.radius_m

    @property
    def frequency_hz(self) -> float:
        return self.omega_rad_s / (2.0 * math.pi)

    @property
    def liquid_spin_time_constant_s(self) -> float:
        """J / k_vd (s): the liquid yaw rate relaxes to the container's with this time constant."""
        return self.radius_m**2 / self.nu_kin_m2_s / T99_LN


HYPERBOLIC_OVERFLOW = 700.0
"""Past this depth xi h / R the bottom's share of the damping (eq. 2.4), 0.318 / sinh(..), is below
1e-300 and sinh overflows a double (at 710): it is taken as 0 (a container hundreds of radii deep)."""


def container_constants(radius_m: float, fill_height_m: float, *, density_kg_m3: float = 1000.0,
                        viscosity_pa_s: float = 1.0e-3, g_m_s2: float = G_M_S2) -> SloshConstants:
    """First-mode constants from the container radius, fill height and liquid (eqs. 2.2-2.7)."""
    if radius_m <= 0 or fill_height_m <= 0:
        raise ValueError("radius_m and fill_height_m must be positive")
    if density_kg_m3 <= 0 or viscosity_pa_s <= 0:
        raise ValueError("density_kg_m3 and viscosity_pa_s must be positive")
    R, h, xi = radius_m, fill_height_m, XI_11
    th = math.tanh(xi * h / R)
    omega = math.sqrt(g_m_s2 * xi / R * th)
    mass_ratio = 2.0 * R / (xi * h * (xi**2 - 1.0)) * th
    nu_kin = viscosity_pa_s / density_kg_m3
    depth = xi * h / R
    wall = 0.0 if depth > HYPERBOLIC_OVERFLOW else 0.318 / math.sinh(depth) * (1.0 + (1.0 - h / R) / math.cosh(depth))
    zeta = 0.92 * math.sqrt(nu_kin / math.sqrt(g_m_s2 * R**3)) * (1.0 + wall)
    return SloshConstants(radius_m=R, fill_height_m=h, nu_kin_m2_s=nu_kin, g_m_s2=g_m_s2,
                          omega_rad_s=omega, mass_ratio=mass_ratio, zeta=zeta, c_shape=xi * th)


# ---------------------------------------------------------------------------------------------
# The six models (sec. 2.3)
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SloshModel:
    """One of the thesis' six equivalent models.

    ``frame``: 'container' (theta_l = theta, L and NL), 'world' (theta_l = 0, the *_p models) or
    'liquid' (theta_l from the viscous-drag law, the *_vd models).
    """

    name: str
    nonlinear: bool
    frame: str
    vortex: bool

    @property
    def n_states(self) -> int:
        return 6 if self.frame == "liquid" else 4


MODELS: dict[str, SloshModel] = {
    "L": SloshModel("L", nonlinear=False, frame="container", vortex=False),  # (2.22), (2.23)
    "NL": SloshModel("NL", nonlinear=True, frame="container", vortex=False),  # (2.20), (2.21)
    "Lp": SloshModel("Lp", nonlinear=False, frame="world", vortex=True),  # (2.38), (2.39)
    "NLp": SloshModel("NLp", nonlinear=True, frame="world", vortex=True),  # (2.36), (2.37)
    "Lvd": SloshModel("Lvd", nonlinear=False, frame="liquid", vortex=False),  # (2.28), (2.29)
    "NLvd": SloshModel("NLvd", nonlinear=True, frame="liquid", vortex=False),  # (2.26), (2.27)
}


def get_model(name: str) -> SloshModel:
    """The model called `name` (one of L, NL, Lp, NLp, Lvd, NLvd; case-insensitive, L_p accepted)."""
    key = {k.lower(): k for k in MODELS}.get(name.replace("_", "").lower())
    if key is None:
        raise ValueError(f"unknown sloshing model {name!r}; choose one of {', '.join(MODELS)}")
    return MODELS[key]


def slosh_acceleration(model: SloshModel, c: SloshConstants, x: Any, y: Any, xd: Any, yd: Any,
                       ax: Any, ay: Any, az: Any, th: Any, thd: Any, thdd: Any,
                       ops: Any = NUMPY) -> tuple[Any, Any]:
    """(xdd, ydd) of the sloshing mass (m/s^2).

    ``ax, ay, az``: container acceleration in world axes (m/s^2, gravity excluded);
    ``th, thd, thdd``: yaw of the model's frame (rad, rad/s, rad/s^2): the container's for L/NL,
    the liquid's for the *_vd models; ignored (taken 0) for the *_p models.
    NL: eqs. (2.20)/(2.47) with the misprints of MODEL.md sec. 4 corrected.
    """
    w2 = c.omega_rad_s**2
    two_zw = 2.0 * c.zeta * c.omega_rad_s
    cr = c.c_over_r_per_m
    if model.frame == "world":
        # theta_l = 0: forcing in world axes, no frame rotation terms (2.36, 2.38).
        ex, ey = -ax, -ay
        rot_x = rot_y = 0.0
    else:
        cs, sn = ops.cos(th), ops.sin(th)
        ex = -ax * cs - ay * sn
        ey = ax * sn - ay * cs
        rot_x = 2.0 * thd * yd + thd**2 * x + thdd * y
        rot_y = -2.0 * thd * xd + thd**2 * y - thdd * x
    if not model.nonlinear:
        xdd = rot_x - w2 * x - two_zw * xd + ex - az * cr * x
        ydd = rot_y - w2 * y - two_zw * yd + ey - az * cr * y
        return xdd, ydd
    k2 = c.k2_per_m2
    rho2 = x * x + y * y
    spring = 1.0 + c.alpha * rho2 ** (c.w - 1)
    radial_rate = x * xd + y * yd
    speed2 = xd * xd + yd * yd
    fx = (-k2 * speed2 * x + rot_x - w2 * x * spring - two_zw * (xd + k2 * radial_rate * x)
          + ex - az * cr * x)
    fy = (-k2 * speed2 * y + rot_y - w2 * y * spring - two_zw * (yd + k2 * radial_rate * y)
          + ey - az * cr * y)
    # Mass matrix [[1 + k2 x^2, k2 x y], [k2 x y, 1 + k2 y^2]]; its determinant is 1 + k2 rho2.
    det = 1.0 + k2 * rho2
    xdd = ((1.0 + k2 * y * y) * fx - k2 * x * y * fy) / det
    ydd = ((1.0 + k2 * x * x) * fy - k2 * x * y * fx) / det
    return xdd, ydd


def liquid_yaw_acceleration(c: SloshConstants, thd_container: Any, thld: Any) -> Any:
    """thl_dd (rad/s^2) of the viscous-drag law J thl_dd = k_vd (thd - thl_d) (2.24, 2.25)."""
    return (thd_container - thld) / c.liquid_spin_time_constant_s


def state_derivative(model: SloshModel, c: SloshConstants, state: Sequence[Any], ax: Any, ay: Any,
                     az: Any, th: Any, thd: Any, thdd: Any, ops: Any = NUMPY) -> list[Any]:
    """d/dt of one container's full sloshing state (4 entries, or 6 for the *_vd models).

    ``th, thd, thdd`` are the container's (= tray's) yaw and its derivatives.
    """
    x, y, xd, yd = state[0], state[1], state[2], state[3]
    if model.frame == "liquid":
        thl, thld = state[4], state[5]
        thldd = liquid_yaw_acceleration(c, thd, thld)
        xdd, ydd = slosh_acceleration(model, c, x, y, xd, yd, ax, ay, az, thl, thld, thldd, ops)
        return [xd, yd, xdd, ydd, thld, thldd]
    xdd, ydd = slosh_acceleration(model, c, x, y, xd, yd, ax, ay, az, th, thd, thdd, ops)
    return [xd, yd, xdd, ydd]


def height_gain(model: SloshModel, c: SloshConstants) -> float:
    """eta per metre of radial displacement sqrt(x^2 + y^2) for this model (2.18 or 2.19)."""
    return c.gain_nl if model.nonlinear else c.gain_l


def vortex_height(c: SloshConstants, thd: Any) -> Any:
    """Forced-vortex wall height R^2 thd^2 / (4 g) (m), eq. (2.35)."""
    return c.radius_m**2 * thd**2 / (4.0 * c.g_m_s2)


def sloshing_height(model: SloshModel, c: SloshConstants, x: Any, y: Any, thd: Any,
                    ops: Any = NUMPY) -> Any:
    """Maximum wall height eta (m) above the rest level: (2.44)/(2.46) and their *_p/_vd forms."""
    eta = height_gain(model, c) * ops.sqrt(x * x + y * y)
    if model.vortex:
        eta = eta + vortex_height(c, thd)
    return eta


def free_energy(model: SloshModel, c: SloshConstants, x: Any, y: Any, xd: Any, yd: Any) -> Any:
    """Energy per unit sloshing mass (J/kg) of the free motion (tray at rest), from (2.13-2.14).

    With the tray at rest it never increases (the Rayleigh function dissipates), so the radial
    displacement after the stop is bounded by sqrt(2 E) / omega (see `residual_radius_bound`).
    """
    rho2 = x * x + y * y
    kinetic = 0.5 * (xd * xd + yd * yd)
    potential = 0.5 * c.omega_rad_s**2 * rho2
    if model.nonlinear:
        kinetic = kinetic + 0.5 * c.k2_per_m2 * (x * xd + y * yd) ** 2
        potential = potential + c.alpha * c.omega_rad_s**2 * rho2**c.w / (2.0 * c.w)
    return kinetic + potential


def residual_radius_bound_sq(model: SloshModel, c: SloshConstants, x: Any, y: Any, xd: Any,
                             yd: Any) -> Any:
    """Upper bound (m^2) on x^2 + y^2 at every time after the tray stops in this state."""
    return 2.0 * free_energy(model, c, x, y, xd, yd) / c.omega_rad_s**2


# ---------------------------------------------------------------------------------------------
# Tray kinematics (eqs. 2.41-2.43, 3.5), any container layout, yaw only
# ---------------------------------------------------------------------------------------------


def container_offsets_world(offset_x_m: Any, offset_y_m: Any, th: Any, ops: Any = NUMPY) -> tuple[Any, Any]:
    """d_i = R_z(theta) [x'_i, y'_i]: container offset from O' in world axes (m)."""
    cs, sn = ops.cos(th), ops.sin(th)
    return offset_x_m * cs - offset_y_m * sn, offset_x_m * sn + offset_y_m * cs


def container_acceleration(offset_x_m: Any, offset_y_m: Any, rdd: Sequence[Any], th: Any, thd: Any,
                           thdd: Any, ops: Any = NUMPY) -> tuple[Any, Any, Any]:
    """World acceleration (m/s^2) of the container at (x'_i, y'_i) on the tray (2.43).

    r_i'' = r'' + alpha x d_i + omega x (omega x d_i), with omega = thd z, alpha = thdd z.
    """
    dx, dy = container_offsets_world(offset_x_m, offset_y_m, th, ops)
    ax = rdd[0] - thdd * dy - thd**2 * dx
    ay = rdd[1] + thdd * dx - thd**2 * dy
    return ax, ay, rdd[2]


# ---------------------------------------------------------------------------------------------
# Friction of a loosely placed (rigid) container on the tray
# ---------------------------------------------------------------------------------------------

FRICTION_ROWS = ("non_lift", "non_slip", "non_tip", "non_twist")
"""The contact conditions of a loose container, each written as demand <= capacity."""


def friction_rows(ax: Any, ay: Any, az: Any, thdd: Any, *, radius_m: float, mu: float, com_height_m: float,
                  twist_inertia_ratio: float) -> dict[str, tuple[Any, Any, bool]]:
    """Per unit mass, the contact conditions of a rigid container with world acceleration
    (ax, ay, az) (m/s^2) on a tray turning at thdd (rad/s^2) about the vertical:

    - non-lift: the normal force m (g + az) stays >= 0:          -az        <= g
    - non-slip: |F_horizontal| <= mu N:                           ax^2 + ay^2 <= (mu (g + az))^2
    - non-tip: the resultant passes inside the base:              ax^2 + ay^2 <= (R / h_G (g + az))^2
    - non-twist: the contact torque turns it, |J thdd| <= 2/3 mu N R with J = ratio m R^2:
                                                                  ratio R thdd <= 2/3 mu (g + az)  (and -thdd)

    Returns {row: (demand, capacity, squared)}; `squared` rows compare squares (the ratio is
    sqrt(demand / capacity)); the twist demand is signed (its ratio takes |demand|). Works on NumPy
    arrays and CasADi expressions alike: the OCP writes its rows from these, the dense check its ratios.
    """
    normal = G_M_S2 + az
    horizontal_sq = ax * ax + ay * ay
    return {
        "non_lift": (-az, G_M_S2, False),
        "non_slip": (horizontal_sq, (mu * normal) ** 2, True),
        "non_tip": (horizontal_sq, (radius_m / com_height_m * normal) ** 2, True),
        "non_twist": (twist_inertia_ratio * radius_m * thdd, 2.0 / 3.0 * mu * normal, False),
    }


def friction_ratios(ax: np.ndarray, ay: np.ndarray, az: np.ndarray, thdd: np.ndarray, **spec: float
                    ) -> dict[str, np.ndarray]:
    """demand / capacity of each row of `friction_rows` (<= 1 holds; inf where the normal force
    is gone, for the rows that need it)."""
    out: dict[str, np.ndarray] = {}
    with np.errstate(divide="ignore", invalid="ignore"):
        for name, (demand, capacity, squared) in friction_rows(ax, ay, az, thdd, **spec).items():
            demand = np.abs(np.asarray(demand, dtype=float))
            capacity = np.broadcast_to(np.asarray(capacity, dtype=float), demand.shape)
            normal_ok = np.asarray(G_M_S2 + az, dtype=float) > 0
            ratio = np.where(capacity > 0, demand / np.where(capacity > 0, capacity, 1.0), np.inf)
            if name != "non_lift":
                ratio = np.where(normal_ok, ratio, np.inf)
            out[name] = np.sqrt(ratio) if squared else ratio
    return out
