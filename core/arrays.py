"""Helpers for immutable artifacts: read-only float arrays, validated on construction."""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike


def frozen(values: ArrayLike, *, shape: Sequence[int | None] | None = None, name: str = "array",
           finite: bool = True) -> np.ndarray:
    """Return a read-only float64 copy of `values`; check its shape (None = any) and finiteness."""
    arr = np.array(values, dtype=float, copy=True)
    if shape is not None:
        if arr.ndim != len(shape) or any(want is not None and got != want
                                         for got, want in zip(arr.shape, shape)):
            raise ValueError(f"{name}: expected shape {tuple(shape)}, got {arr.shape}")
    if finite and not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains NaN or infinite values")
    arr.setflags(write=False)
    return arr


def freeze_fields(obj: object, **specs: Sequence[int | None] | None) -> None:
    """In a frozen dataclass' __post_init__: replace each named field by a frozen array."""
    for field, shape in specs.items():
        object.__setattr__(obj, field, frozen(getattr(obj, field), shape=shape, name=field))


def strictly_increasing(values: np.ndarray, name: str) -> None:
    """Raise ValueError unless `values` is strictly increasing."""
    if values.size > 1 and not np.all(np.diff(values) > 0):
        raise ValueError(f"{name}: must be strictly increasing")


class FrozenDict(dict):
    """A read-only dict (diagnostics of artifacts): JSON-serializable and picklable."""

    def _read_only(self, *args: object, **kwargs: object) -> None:
        raise TypeError("artifact diagnostics are read-only")

    __setitem__ = __delitem__ = clear = pop = popitem = setdefault = update = _read_only  # type: ignore[assignment]
    __ior__ = _read_only  # type: ignore[assignment]

    def __reduce__(self) -> tuple:
        return (FrozenDict, (dict(self),))


def frozen_mapping(values: Mapping[str, Any] | None) -> FrozenDict:
    """A read-only copy of `values` (None: empty), for an artifact's diagnostics."""
    return FrozenDict(values or {})
