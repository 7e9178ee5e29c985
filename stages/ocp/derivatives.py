"""Sparse derivatives of a chain of small identical pieces: differentiate one piece (SX) once,
map it over the horizon, and assemble the blocks into the NLP's Jacobian and Hessian."""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np
import scipy.sparse as sps


def assemble(n_rows: int, n_cols: int, rows: np.ndarray, cols: np.ndarray, values: Any) -> Any:
    """Sparse MX matrix from block triplets (duplicates summed) and their MX values (block order)."""
    key = cols.astype(np.int64) * n_rows + rows.astype(np.int64)
    uniq, inverse = np.unique(key, return_inverse=True)
    urows, ucols = (uniq % n_rows).astype(int), (uniq // n_rows).astype(int)
    sp = ca.Sparsity.triplet(n_rows, n_cols, urows.tolist(), ucols.tolist())
    # Sparsity.triplet orders nonzeros column-major, as np.unique did on `key`.
    if uniq.size == key.size and np.all(np.diff(inverse) == 1):
        nz = values
    elif uniq.size == key.size:
        order = np.empty(key.size, dtype=int)
        order[inverse] = np.arange(key.size)
        nz = values[order.tolist()]
    else:
        A = sps.csc_matrix((np.ones(key.size), (inverse, np.arange(key.size))), shape=(uniq.size, key.size))
        nz = ca.mtimes(ca.DM(A), values)
    return ca.MX(sp, nz)


def local_derivatives(fun_out: Any, v: Any, lam: Any, sigma_cost: Any = None) -> tuple[Any, ...]:
    """Nonzeros and patterns of the Jacobian of `fun_out` and the upper Hessian of its Lagrangian."""
    J = ca.jacobian(fun_out, v)
    lag = ca.dot(lam, fun_out) + (sigma_cost if sigma_cost is not None else 0)
    H = ca.triu(ca.hessian(lag, v)[0])
    jr, jc = J.sparsity().get_triplet()
    hr, hc = H.sparsity().get_triplet()
    return (ca.vertcat(*J.nonzeros()) if J.nnz() else ca.SX(0, 1), np.array(jr, int), np.array(jc, int),
            ca.vertcat(*H.nonzeros()) if H.nnz() else ca.SX(0, 1), np.array(hr, int), np.array(hc, int))


__all__ = ["assemble", "local_derivatives"]
