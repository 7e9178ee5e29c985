"""One parameter vector for an OCP: named blocks, the same layout symbolically and numerically.

Everything that differs between two scenes of one problem shape (path coefficients, container
offsets and constants, limits, friction data, the joint path) is a block of this vector, so the
compiled problem depends on the shape only.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np


@dataclass(frozen=True)
class ParamLayout:
    """Ordered (name, size) blocks of a parameter vector."""

    blocks: tuple[tuple[str, int], ...]

    @property
    def size(self) -> int:
        return int(sum(n for _, n in self.blocks))

    def offsets(self) -> dict[str, slice]:
        out, k = {}, 0
        for name, n in self.blocks:
            out[name] = slice(k, k + n)
            k += n
        return out

    def split(self, vector: Any) -> dict[str, Any]:
        """Name -> the block of `vector` (a CasADi symbol or a NumPy array)."""
        return {name: vector[sl] for name, sl in self.offsets().items()}

    def pack(self, values: Mapping[str, Any]) -> np.ndarray:
        """The numeric vector from one value (array-like of the block's size) per block."""
        missing = [name for name, _ in self.blocks if name not in values]
        if missing:
            raise KeyError(f"parameter blocks without a value: {missing}")
        parts = []
        for name, n in self.blocks:
            v = np.atleast_1d(np.asarray(values[name], float)).ravel()
            if v.size != n:
                raise ValueError(f"parameter block {name}: {v.size} values for {n}")
            parts.append(v)
        return np.concatenate(parts) if parts else np.zeros(0)


__all__ = ["ParamLayout"]
