"""Piecewise polynomials as OCP parameters: the same code for a path's r'(s), r''(s) and a joint
path's q'(s), q''(s), whatever the scene.

A piecewise polynomial of degree d with interior breakpoints x_1 .. x_n is written in the
truncated-power form

    f(s) = sum_m a_m (s - x_0)^m + sum_j sum_{p in P} delta_jp (s - x_j)_+^p,

where delta_j is the jump of the pieces at x_j. For a spline of continuity C^r only the powers
p > r survive, so P is short (one power for a B-spline with simple knots). The *shape* (degree,
number of breakpoints, powers, dimension) fixes the symbolic expression; the breakpoints and the
coefficients are parameter values. Two scenes whose paths have the same shape share one compiled
problem; moving a control point changes numbers, not code.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
from scipy.interpolate import PPoly, make_interp_spline

JUMP_TOL = 1e-10
"""A jump power is kept when some jump of that power exceeds this fraction of the largest coefficient."""


@dataclass(frozen=True)
class SeriesShape:
    """What the symbolic form of a piecewise polynomial depends on."""

    degree: int
    n_breaks: int
    powers: tuple[int, ...]
    dims: int

    @property
    def n_params(self) -> int:
        return 1 + self.n_breaks + (self.degree + 1) * self.dims + len(self.powers) * self.n_breaks * self.dims


@dataclass(frozen=True)
class Series:
    """A piecewise polynomial in truncated-power form: its shape and its parameter vector."""

    shape: SeriesShape
    params: np.ndarray  # [x_0, x_1..x_n, a (degree+1, dims) row-major, delta (powers, n, dims)]

    @classmethod
    def from_ppoly(cls, pp: PPoly) -> "Series":
        """Exact truncated-power form of a scipy PPoly (vector-valued along its last axis)."""
        c = np.asarray(pp.c, float)
        x = np.asarray(pp.x, float)
        if c.ndim == 2:
            c = c[:, :, None]
        order, pieces, dims = c.shape
        degree = order - 1
        live = np.array([j for j in range(pieces) if x[j + 1] > x[j]])
        asc = c[::-1][:, live, :]  # (order, live pieces, dims): Taylor coefficients about each piece's start
        dx = x[live[1:]] - x[live[:-1]]
        # The previous piece re-expanded about the next breakpoint: sum_k a_k C(k, m) dx^(k - m).
        shifted = np.zeros((order, live.size - 1, dims))
        for m in range(order):
            for k in range(m, order):
                shifted[m] += asc[k, :-1, :] * math.comb(k, m) * (dx ** (k - m))[:, None]
        jumps = asc[:, 1:, :] - shifted  # (order, breaks, dims)
        scale = max(float(np.max(np.abs(c))), 1e-300)
        powers = tuple(m for m in range(order) if jumps.shape[1] and np.max(np.abs(jumps[m])) > JUMP_TOL * scale)
        deltas = np.stack([jumps[m] for m in powers]) if powers else np.zeros((0, live.size - 1, dims))
        shape = SeriesShape(degree, live.size - 1, powers, dims)
        params = np.concatenate([[x[live[0]]], x[live[1:]], asc[:, 0, :].ravel(), deltas.ravel()])
        return cls(shape, params)

    @classmethod
    def from_samples(cls, grid: np.ndarray, values: np.ndarray) -> "Series":
        """The cubic (not-a-knot) spline through samples on `grid` (values: (m, dims))."""
        spline = make_interp_spline(np.asarray(grid, float), np.asarray(values, float), k=3, axis=0)
        per_dim = [PPoly.from_spline((spline.t, spline.c[:, d], spline.k)) for d in range(spline.c.shape[1])]
        return cls.from_ppoly(PPoly(np.stack([pp.c for pp in per_dim], axis=-1), per_dim[0].x))

    def with_shape(self, shape: SeriesShape) -> "Series":
        """The same function in a larger shape (extra powers get zero jumps); raises ValueError
        when it does not fit (other breakpoints, degree or dimension)."""
        own = self.shape
        if shape == own:
            return self
        if (shape.degree < own.degree or shape.n_breaks != own.n_breaks or shape.dims != own.dims
                or not set(own.powers) <= set(shape.powers)):
            raise ValueError(f"series of shape {own} does not fit {shape}")
        x0, breaks, base, deltas = unpack(own, self.params)
        base_full = np.zeros((shape.degree + 1, own.dims))
        base_full[: own.degree + 1] = base
        d_full = np.zeros((len(shape.powers), own.n_breaks, own.dims))
        for k, p in enumerate(own.powers):
            d_full[shape.powers.index(p)] = deltas[k]
        return Series(shape, np.concatenate([[x0], breaks, base_full.ravel(), d_full.ravel()]))

    def evaluate(self, s: np.ndarray | float, order: int = 0) -> np.ndarray:
        """f^(order)(s) numerically (for tests and checks), shape (..., dims)."""
        return np.asarray(evaluate(self.shape, self.params, np.asarray(s, float)[..., None], order, ops=NUMPY_OPS))


def unpack(shape: SeriesShape, params: Any) -> tuple[Any, Any, Any, Any]:
    """(x_0, breakpoints (n,), base coefficients (degree+1, dims), jumps (powers, n, dims))."""
    n, d, k = shape.n_breaks, shape.dims, shape.degree + 1
    x0 = params[0]
    breaks = params[1:1 + n]
    base = params[1 + n:1 + n + k * d]
    deltas = params[1 + n + k * d:]
    if isinstance(params, np.ndarray):
        return x0, breaks, base.reshape(k, d), deltas.reshape(len(shape.powers), n, d)
    return x0, breaks, base, deltas


class _NumpyOps:
    @staticmethod
    def ramp(s: Any, breaks: Any) -> Any:
        return np.maximum(s - breaks, 0.0)

    @staticmethod
    def step(s: Any, breaks: Any) -> Any:
        return (s >= breaks).astype(float)

    @staticmethod
    def combine(basis: Any, coeffs: Any, k: int, n: int, dims: int) -> Any:
        """basis (..., n) times the k-th jump block (n, dims)."""
        return basis @ coeffs[k]

    @staticmethod
    def base_coef(base: Any, m: int, dims: int) -> Any:
        return base[m]


class _CasadiOps:
    @staticmethod
    def ramp(s: Any, breaks: Any) -> Any:
        return ca.fmax(s - breaks, 0.0)

    @staticmethod
    def step(s: Any, breaks: Any) -> Any:
        return ca.if_else(s >= breaks, 1.0, 0.0)

    @staticmethod
    def combine(basis: Any, coeffs: Any, k: int, n: int, dims: int) -> Any:
        block = ca.reshape(coeffs[k * n * dims:(k + 1) * n * dims], dims, n)  # row-major (n, dims) -> (dims, n)
        return ca.mtimes(block, basis)

    @staticmethod
    def base_coef(base: Any, m: int, dims: int) -> Any:
        return base[m * dims:(m + 1) * dims]


NUMPY_OPS = _NumpyOps()
CASADI_OPS = _CasadiOps()


def evaluate(shape: SeriesShape, params: Any, s: Any, order: int = 0, ops: Any = CASADI_OPS) -> Any:
    """f^(order)(s) from parameters: NumPy (s of shape (..., 1), result (..., dims)) or CasADi
    (scalar symbolic s, result a dims-vector)."""
    x0, breaks, base, deltas = unpack(shape, params)
    ds = s - x0
    value = 0.0
    for m in range(shape.degree, order - 1, -1):  # Horner on the differentiated base polynomial
        value = value * ds + math.perm(m, order) * ops.base_coef(base, m, shape.dims)
    if shape.n_breaks == 0:
        return value
    ramp = ops.ramp(s, breaks)
    for k, p in enumerate(shape.powers):
        e = p - order
        if e < 0:
            continue
        basis = ops.step(s, breaks) if e == 0 else _power(ramp, e)
        value = value + math.perm(p, order) * ops.combine(basis, deltas, k, shape.n_breaks, shape.dims)
    return value


def _power(x: Any, e: int) -> Any:
    """x**e by products (the AD of pow needs log(x), undefined at the ramp's zero)."""
    out = x
    for _ in range(e - 1):
        out = out * x
    return out


__all__ = ["Series", "SeriesShape", "evaluate", "unpack", "NUMPY_OPS", "CASADI_OPS"]
