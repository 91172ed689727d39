"""Python floats -> numpy arrays, at the lowest cost measured here."""

from __future__ import annotations

import functools
import struct
from collections.abc import Iterable

import numpy as np

__all__ = ["floats"]


def floats(values: Iterable[float], count: int) -> np.ndarray:
    """`count` Python floats -> a read-only float64 array. `struct` converts them at half the
    cost of `np.fromiter` and a third of `np.array` on a list (measured on this VM)."""
    return np.frombuffer(_packer(count).pack(*values))


@functools.lru_cache(maxsize=64)
def _packer(count: int) -> struct.Struct:
    return struct.Struct(f"{count}d")
