"""The thesis' six initial motion laws s(t) (sec. 3.3.1, fig. 3.4, table 3.2), s from 0 to 1.

Each is returned as an exact piecewise polynomial `TimeLaw` on [0, duration_s]:

- ``linear``: s = t/T (constant velocity; not rest to rest);
- ``triangular``: piecewise-constant acceleration +4/T^2, -4/T^2 (a triangular velocity). The
  thesis text lists "sd piecewise constant" for fig. 3.4b while table 3.2 calls the same law
  "Triangular"; a piecewise-constant sd from 0 to 1 with no velocity jumps at interior points is
  the linear law again, so we read the label: the velocity is the triangle;
- ``cubic``: s = 3 tau^2 - 2 tau^3 (sdd linear, fig. 3.4c);
- ``poly5``: s = 10 tau^3 - 15 tau^4 + 6 tau^5 (sd, sdd zero at both ends);
- ``poly7``: s = 35 tau^4 - 84 tau^5 + 70 tau^6 - 20 tau^7 (sd, sdd, sddd zero at both ends);
- ``modified_trapezoid``: the modified trapezoidal acceleration (thesis fig. 3.4f and 5.6; the
  classic cam law): sine ramps over the first and last eighth and around T/2, constant
  acceleration +-A between; A = 8 pi / (pi + 2) / T^2 = 4.888 / T^2, peak velocity 2 / T.
  Its sine segments are stored as degree-9 polynomial interpolants on sub-intervals
  (error below 1e-11 in s, 1e-8 relative in sdd).

tau = t / T. All laws are monotone non-decreasing in s.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from sloshplan.stages.artifacts import TimeLaw

logger = logging.getLogger(__name__)

INITIAL_LAWS: tuple[str, ...] = ("linear", "triangular", "cubic", "poly5", "poly7", "modified_trapezoid")
"""The six initial laws of thesis sec. 3.3.1, in the order of fig. 3.4 and table 3.2."""

THESIS_LABELS: dict[str, str] = {
    "linear": "Linear", "triangular": "Triangular", "cubic": "Cubic", "poly5": "Poly 5",
    "poly7": "Poly 7", "modified_trapezoid": "Trapezoidal",
}
"""Column headings of thesis table 3.2."""

REST_TO_REST: frozenset[str] = frozenset({"triangular", "cubic", "poly5", "poly7", "modified_trapezoid"})
"""Laws that start and end with sd = 0."""

_ALIASES = {"trapezoidal": "modified_trapezoid", "modified_trapezoidal": "modified_trapezoid",
            "trapezoid": "modified_trapezoid", "poly_5": "poly5", "poly-5": "poly5",
            "poly_7": "poly7", "poly-7": "poly7"}

MODIFIED_TRAPEZOID_PEAK_ACCEL = 8.0 * math.pi / (math.pi + 2.0)
"""Peak sdd of the modified trapezoid times T^2 (= 4.8881)."""

_SINE_SUBDIVISIONS = 4  # sub-intervals per sine segment of the modified trapezoid
_SINE_DEGREE = 9  # degree of the polynomial that stands for each sub-interval

# Polynomials in tau on [0, 1], highest power first (numpy.polyval order).
_POLY = {
    "cubic": np.array([-2.0, 3.0, 0.0, 0.0]),
    "poly5": np.array([6.0, -15.0, 10.0, 0.0, 0.0, 0.0]),
    "poly7": np.array([-20.0, 70.0, -84.0, 35.0, 0.0, 0.0, 0.0, 0.0]),
}


def canonical_law_name(name: str) -> str:
    """The canonical name of an initial law (accepts the table-3.2 labels and a few spellings)."""
    key = name.strip().lower().replace(" ", "")
    key = _ALIASES.get(key, key)
    if key not in INITIAL_LAWS:
        raise ValueError(f"unknown initial law {name!r}; choose one of {', '.join(INITIAL_LAWS)}")
    return key


def _shift(coeffs: np.ndarray, a: float) -> np.ndarray:
    """Coefficients (highest first) of p(a + x) in x."""
    return np.polyval(np.poly1d(np.asarray(coeffs, dtype=float)), np.poly1d([1.0, a])).coeffs


def _pieces_tau(name: str) -> tuple[np.ndarray, list[np.ndarray]]:
    """Breaks in tau and per-piece local polynomials of S(tau) (highest power first)."""
    if name == "linear":
        return np.array([0.0, 1.0]), [np.array([1.0, 0.0])]
    if name == "triangular":
        return np.array([0.0, 0.5, 1.0]), [np.array([2.0, 0.0, 0.0]),
                                           _shift([-2.0, 4.0, -1.0], 0.5)]  # 1 - 2 (1 - tau)^2
    if name in _POLY:
        return np.array([0.0, 1.0]), [_POLY[name]]
    return _modified_trapezoid_pieces()


def _modified_trapezoid_segments() -> list[tuple[float, float, float, float, float]]:
    """(tau0, tau1, a0, a_sin, a_cos) with sdd = A (a0 + a_sin sin(w dt) + a_cos cos(w dt)), w = 4 pi."""
    return [(0.0, 0.125, 0.0, 1.0, 0.0), (0.125, 0.375, 1.0, 0.0, 0.0), (0.375, 0.625, 0.0, 0.0, 1.0),
            (0.625, 0.875, -1.0, 0.0, 0.0), (0.875, 1.0, 0.0, 0.0, -1.0)]


def _segment(d: np.ndarray | float, s0: float, v0: float, a0: float, a1: float, a2: float,
             order: int) -> np.ndarray:
    """S (order 0), S', S'' at d after the start of one modified-trapezoid segment (closed form)."""
    w, amp = 4.0 * math.pi, MODIFIED_TRAPEZOID_PEAK_ACCEL
    d = np.asarray(d, dtype=float)
    if order == 2:
        return amp * (a0 + a1 * np.sin(w * d) + a2 * np.cos(w * d))
    if order == 1:
        return v0 + amp * (a0 * d + a1 * (1.0 - np.cos(w * d)) / w + a2 * np.sin(w * d) / w)
    return s0 + v0 * d + amp * (a0 * d**2 / 2.0 + a1 * (d / w - np.sin(w * d) / w**2)
                                + a2 * (1.0 - np.cos(w * d)) / w**2)


def _modified_trapezoid_closed_form(tau: np.ndarray, order: int = 0) -> np.ndarray:
    """Exact S(tau) (order 0), S', S'' of the modified trapezoid with unit displacement."""
    tau = np.asarray(tau, dtype=float)
    out = np.zeros_like(tau)
    s0 = v0 = 0.0
    for t0, t1, a0, a1, a2 in _modified_trapezoid_segments():
        mask = (tau >= t0) & (tau <= t1)
        out = np.where(mask, _segment(tau - t0, s0, v0, a0, a1, a2, order), out)
        s0, v0 = (float(_segment(t1 - t0, s0, v0, a0, a1, a2, 0)),
                  float(_segment(t1 - t0, s0, v0, a0, a1, a2, 1)))
    return out


def _modified_trapezoid_pieces() -> tuple[np.ndarray, list[np.ndarray]]:
    breaks = [0.0]
    polys: list[np.ndarray] = []
    for t0, t1, a0, a1, a2 in _modified_trapezoid_segments():
        if a1 == 0.0 and a2 == 0.0:
            # Constant acceleration: an exact quadratic from the closed form's end values.
            s_a = float(_modified_trapezoid_closed_form(np.array([t0]))[0])
            v_a = float(_modified_trapezoid_closed_form(np.array([t0]), 1)[0])
            polys.append(np.array([MODIFIED_TRAPEZOID_PEAK_ACCEL * a0 / 2.0, v_a, s_a]))
            breaks.append(t1)
            continue
        edges = np.linspace(t0, t1, _SINE_SUBDIVISIONS + 1)
        for e0, e1 in zip(edges[:-1], edges[1:]):
            # Chebyshev-Lobatto interpolation of the exact S on [e0, e1] (ends exact: continuity).
            k = np.arange(_SINE_DEGREE + 1)
            x = 0.5 * (1.0 - np.cos(math.pi * k / _SINE_DEGREE)) * (e1 - e0)
            y = _modified_trapezoid_closed_form(e0 + x)
            polys.append(np.polyfit(x, y, _SINE_DEGREE))
            breaks.append(e1)
    return np.array(breaks), polys


def initial_law(name: str, duration_s: float) -> TimeLaw:
    """The initial law `name` (one of INITIAL_LAWS) over [0, duration_s], s from 0 to 1."""
    key = canonical_law_name(name)
    if not (duration_s > 0 and math.isfinite(duration_s)):
        raise ValueError(f"duration_s must be positive and finite, got {duration_s}")
    breaks_tau, polys = _pieces_tau(key)
    degree = max(len(p) for p in polys) - 1
    coeffs = np.zeros((degree + 1, len(polys)))
    for j, p in enumerate(polys):
        powers = np.arange(len(p) - 1, -1, -1)
        coeffs[degree + 1 - len(p):, j] = p / duration_s**powers  # tau = t / T
    return TimeLaw(breaks_s=breaks_tau * duration_s, coeffs=coeffs, source=f"initial:{key}",
                   diagnostics={"law": key, "rest_to_rest": key in REST_TO_REST,
                                "thesis_label": THESIS_LABELS[key]})
