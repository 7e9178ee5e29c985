"""The canonical NLP vector of a one-phase OCP, w = [T, X (nx, N + 1) column-major, U (N),
M (n_mid, N)], and the operations on it: pack, unpack, carry a solution over to another problem.

Solver layouts (FATROP's stage order) are an index into this vector (`transcription.NlpFunctions`);
everything else, tests included, reads and writes solutions through this object.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Layout:
    """Sizes of the canonical vector: N intervals, nx node states (the first n_chain are the
    kinematic chain, the rest sloshing states), n_mid midpoint states per interval."""

    n_intervals: int
    nx: int
    n_chain: int
    n_mid: int

    @property
    def size(self) -> int:
        N = self.n_intervals
        return 1 + self.nx * (N + 1) + N + self.n_mid * N

    def pack(self, T: float, X: np.ndarray, U: np.ndarray, M: np.ndarray | None = None) -> np.ndarray:
        """w from T, node states X (nx, N + 1), scaled controls U (N,), midpoints M (n_mid, N)."""
        N = self.n_intervals
        if X.shape != (self.nx, N + 1) or np.shape(U) != (N,):
            raise ValueError(f"layout: X {X.shape} / U {np.shape(U)} for nx {self.nx}, N {N}")
        mids = np.zeros((self.n_mid, N)) if M is None else np.asarray(M, float)
        if mids.shape != (self.n_mid, N):
            raise ValueError(f"layout: M {mids.shape} for ({self.n_mid}, {N})")
        return np.concatenate([[float(T)], X.ravel(order="F"), np.asarray(U, float), mids.ravel(order="F")])

    def unpack(self, w: np.ndarray) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
        """(T, X (nx, N + 1), U (N,) scaled, M (n_mid, N)) of a canonical vector (copies)."""
        N, nx = self.n_intervals, self.nx
        if w.size != self.size:
            raise ValueError(f"layout: vector of {w.size} entries for {self.size}")
        X = w[1:1 + nx * (N + 1)].reshape((nx, N + 1), order="F").copy()
        U = w[1 + nx * (N + 1):1 + nx * (N + 1) + N].copy()
        M = w[1 + nx * (N + 1) + N:].reshape((self.n_mid, N), order="F").copy()
        return float(w[0]), X, U, M

    def midpoint_average(self, X: np.ndarray) -> np.ndarray:
        """Midpoint states as the average of the sloshing states of the two nodes."""
        if not self.n_mid:
            return np.zeros((0, self.n_intervals))
        return 0.5 * (X[self.n_chain:, :-1] + X[self.n_chain:, 1:])

    def carry_over(self, w: np.ndarray, source: "Layout", slosh_ratio: float) -> np.ndarray:
        """A solution of `source` as a start of this layout: same T, chain states and controls,
        sloshing states times `slosh_ratio` (another model's state scale); midpoints kept, or made
        the node average when the source has none."""
        if (source.n_intervals, source.nx, source.n_chain) != (self.n_intervals, self.nx, self.n_chain):
            raise ValueError("layout: a solution carries over between equal grids and states only")
        T, X, U, M = source.unpack(w)
        X[self.n_chain:] *= slosh_ratio
        mids = M * slosh_ratio if source.n_mid == self.n_mid else self.midpoint_average(X)
        return self.pack(T, X, U, mids)


__all__ = ["Layout"]
