"""The canonical NLP vector of an OCP, w = [T (n_phases), X (nx, N + 1) column-major, U (nu, N)
column-major, M (n_mid, N)], and the operations on it: pack, unpack, carry a solution over to
another problem. With one phase and one control (the s(t) OCP) T is a float and U a vector (N,).

Solver layouts (FATROP's stage order) are an index into this vector (`transcription.NlpFunctions`);
everything else, tests included, reads and writes solutions through this object.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Layout:
    """Sizes of the canonical vector: N intervals (n_phases phases of N / n_phases each), nx node
    states (the first n_chain are the kinematic chain, the rest sloshing states), nu controls and
    n_mid midpoint states per interval."""

    n_intervals: int
    nx: int
    n_chain: int
    n_mid: int
    nu: int = 1
    n_phases: int = 1

    def __post_init__(self) -> None:
        if self.n_phases < 1 or self.n_intervals % self.n_phases:
            raise ValueError(f"layout: {self.n_intervals} intervals in {self.n_phases} equal phases")

    @property
    def per_phase(self) -> int:
        return self.n_intervals // self.n_phases

    @property
    def size(self) -> int:
        N = self.n_intervals
        return self.n_phases + self.nx * (N + 1) + self.nu * N + self.n_mid * N

    def _u_shape(self) -> tuple[int, ...]:
        return (self.n_intervals,) if self.nu == 1 else (self.nu, self.n_intervals)

    def pack(self, T: float | np.ndarray, X: np.ndarray, U: np.ndarray, M: np.ndarray | None = None) -> np.ndarray:
        """w from T (float, or (n_phases,)), node states X (nx, N + 1), scaled controls U ((N,) for
        one control, else (nu, N)), midpoints M (n_mid, N)."""
        N = self.n_intervals
        Tv = np.atleast_1d(np.asarray(T, float))
        if X.shape != (self.nx, N + 1) or np.shape(U) != self._u_shape() or Tv.shape != (self.n_phases,):
            raise ValueError(f"layout: T {Tv.shape} / X {X.shape} / U {np.shape(U)} for {self.n_phases} phases, "
                             f"nx {self.nx}, nu {self.nu}, N {N}")
        mids = np.zeros((self.n_mid, N)) if M is None else np.asarray(M, float)
        if mids.shape != (self.n_mid, N):
            raise ValueError(f"layout: M {mids.shape} for ({self.n_mid}, {N})")
        return np.concatenate([Tv, X.ravel(order="F"), np.asarray(U, float).ravel(order="F"), mids.ravel(order="F")])

    def unpack(self, w: np.ndarray) -> tuple[float | np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(T (float for one phase, else (n_phases,)), X (nx, N + 1), U scaled ((N,) or (nu, N)),
        M (n_mid, N)) of a canonical vector (copies)."""
        N, nx, nT = self.n_intervals, self.nx, self.n_phases
        if w.size != self.size:
            raise ValueError(f"layout: vector of {w.size} entries for {self.size}")
        x0, u0 = nT, nT + nx * (N + 1)
        m0 = u0 + self.nu * N
        X = w[x0:u0].reshape((nx, N + 1), order="F").copy()
        U = w[u0:m0].reshape(self._u_shape(), order="F").copy()
        M = w[m0:].reshape((self.n_mid, N), order="F").copy()
        T = float(w[0]) if nT == 1 else np.array(w[:nT], dtype=float)
        return T, X, U, M

    def midpoint_average(self, X: np.ndarray) -> np.ndarray:
        """Midpoint states as the average of the sloshing states of the two nodes."""
        if not self.n_mid:
            return np.zeros((0, self.n_intervals))
        return 0.5 * (X[self.n_chain:, :-1] + X[self.n_chain:, 1:])

    def carry_over(self, w: np.ndarray, source: "Layout", slosh_ratio: float) -> np.ndarray:
        """A solution of `source` as a start of this layout: same T, chain states and controls,
        sloshing states times `slosh_ratio` (another model's state scale); midpoints kept, or made
        the node average when the source has none."""
        same = ("n_intervals", "nx", "n_chain", "nu", "n_phases")
        if any(getattr(source, k) != getattr(self, k) for k in same):
            raise ValueError("layout: a solution carries over between equal grids and states only")
        T, X, U, M = source.unpack(w)
        X[self.n_chain:] *= slosh_ratio
        mids = M * slosh_ratio if source.n_mid == self.n_mid else self.midpoint_average(X)
        return self.pack(T, X, U, mids)


__all__ = ["Layout"]
