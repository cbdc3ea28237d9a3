"""The search's sorts, with a CPU fast path: numpy's sort where torch's is slow.

Every level of the search sorts int64 ids a few times (:func:`unique_inverse` of the children
keys and of the new edges, :func:`stable_sort` for the ranks of a hash-table insert,
:func:`argsort_distinct` for the merge of edge blocks). On the CPU, torch 2.13's sort of int64
is slow from a few thousand elements on: measured on the 2-core benchmark CPU, one thread,
``torch.unique(x, return_inverse=True)`` takes 0.13 / 0.84 / 2.2 / 1.3 ms for 4K / 12K / 30K /
60K random keys. numpy sorts int64 with SIMD: one sort of the distinct composite keys
``value * n + position`` (whose order is the stable order of the values) and a few vector
ops give the same results in 0.07 / 0.18 / 0.43 / 0.94 ms; below about 2,000 elements its
fixed cost (30 us) loses. Inside a planning call the gain is smaller (the level's other work
evicts the caches): at Navigation's 12,000 keys per level the numpy path saves 1.4 ms of
unique per call (3 iterations), but at MARS(20, 20)'s 4,000 it made a call 3.7 % slower
(paired A/B, 40 pairs). So arrays of at least :data:`NUMPY_MIN_SIZE` elements are sorted by
numpy on the CPU (where the composite keys fit in int64); every other array, and every array
on another device, by torch. The results are the same either way (sorted values, and the one
inverse or stable order they define), so the planner's trees do not depend on the path.

Examples:
    >>> values, inverse = unique_inverse(torch.tensor([5, 3, 5, 9]))
    >>> values.tolist(), inverse.tolist()
    ([3, 5, 9], [1, 0, 1, 2])
    >>> values, order = stable_sort(torch.tensor([2, 0, 2, 1, 0]), bound=3)
    >>> values.tolist(), order.tolist()
    ([0, 0, 1, 2, 2], [1, 4, 3, 0, 2])
"""
from __future__ import annotations

import numpy as np
import torch

__all__ = ["NUMPY_MIN_SIZE", "argsort_distinct", "stable_sort", "unique_inverse"]

#: Arrays of at least this many elements are sorted by numpy on the CPU.
NUMPY_MIN_SIZE = 6000


def _numpy_path(x: torch.Tensor) -> bool:
    # int64 only: the composite keys are int64 arithmetic (another dtype would overflow or change type).
    return x.device.type == "cpu" and x.dtype == torch.int64 and x.numel() >= NUMPY_MIN_SIZE


def _composite_sort(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    # Distinct keys value * n + position: one (SIMD) sort of values gives the stable order.
    n = a.size
    composite = a * n + np.arange(n, dtype=np.int64)
    composite.sort()
    values = composite // n
    return values, composite - values * n


def _fits(a: np.ndarray, bound: int | None = None) -> bool:
    # The composite keys need 0 <= value and value * n < 2**62.
    if bound is None:
        if a.min() < 0:
            return False
        bound = int(a.max()) + 1
    return bound * a.size < 2**62


def unique_inverse(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``torch.unique(x, return_inverse=True)`` of a 1-d int64 tensor: the sorted distinct values
    and, per element, its position among them."""
    if _numpy_path(x):
        a = x.numpy()
        if _fits(a):
            values, order = _composite_sort(a)
            start = np.empty(a.size, dtype=bool)
            start[0] = True
            np.not_equal(values[1:], values[:-1], out=start[1:])
            inverse = np.empty(a.size, dtype=np.int64)
            inverse[order] = np.cumsum(start) - 1
            return torch.from_numpy(values[start]), torch.from_numpy(inverse)
    return torch.unique(x, return_inverse=True)


def stable_sort(x: torch.Tensor, bound: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``torch.sort(x, stable=True)`` (values, order) of a 1-d int64 tensor with values in
    ``[0, bound)``."""
    if _numpy_path(x) and _fits(x.numpy(), bound):
        values, order = _composite_sort(x.numpy())
        return torch.from_numpy(values), torch.from_numpy(order)
    return torch.sort(x, stable=True)


def argsort_distinct(x: torch.Tensor) -> torch.Tensor:
    """``torch.sort(x).indices`` of a 1-d int64 tensor of distinct values (any sort gives the
    same order)."""
    if _numpy_path(x):
        return torch.from_numpy(np.argsort(x.numpy()))
    return torch.sort(x).indices
