"""Count the host synchronisations of a block of tensor code (VOPP's per-level budget).

On CUDA a kernel launch returns at once, but an operation whose *result size or value* the
host needs (``nonzero``, ``unique``, ``.item()``, ``bool(tensor)``, ``int(tensor)``,
``.tolist()``, ``masked_select`` / boolean indexing) waits for the device to finish: each
one stalls the pipeline. The search's cost on a GPU is largely the number of such waits per
level, so it is a number to watch, and one that can be counted on any device: this module
counts the calls that force one, by wrapping them for the duration of a ``with`` block.

The count is of *call sites that would synchronise on CUDA*; on the CPU they cost nothing
extra, but the count is the same, so a CPU test can bound it.

Examples:
    >>> import torch
    >>> with HostSyncCounter() as syncs:
    ...     x = torch.arange(5)
    ...     _ = (x > 2).nonzero()
    ...     _ = bool((x > 3).any())
    ...     _ = x.sum().item()
    >>> syncs.count, sorted(syncs.by_kind.items())
    (3, [('bool', 1), ('item', 1), ('nonzero', 1)])
"""
from __future__ import annotations

import collections
import functools

import torch

from torchrl_voila.planners.vopp import sorting

__all__ = ["HostSyncCounter"]

# (owner, attribute, kind): calls that make the host wait for a device result.
_SYNCING_CALLS = (
    (torch.Tensor, "nonzero", "nonzero"),
    (torch, "nonzero", "nonzero"),
    (torch.Tensor, "item", "item"),
    (torch.Tensor, "tolist", "tolist"),
    (torch.Tensor, "__bool__", "bool"),
    (torch.Tensor, "__int__", "int"),
    (torch.Tensor, "__float__", "float"),
    (torch.Tensor, "__index__", "int"),
    (torch, "unique", "unique"),
    (torch.Tensor, "unique", "unique"),
    (torch, "unique_consecutive", "unique"),
    (torch, "masked_select", "masked_select"),
    (torch.Tensor, "masked_select", "masked_select"),
    (torch, "repeat_interleave", "repeat_interleave"),
    # The search's own unique (numpy on the CPU, where torch.unique is never called).
    (sorting, "unique_inverse", "unique"),
)


class HostSyncCounter:
    """Context manager: counts the calls in :data:`_SYNCING_CALLS` made inside the block.

    ``count`` is the total, ``by_kind`` a :class:`collections.Counter` per kind. A call made
    from inside another counted call (``torch.unique`` calling ``Tensor.unique``) counts once.
    ``repeat_interleave`` counts only without ``output_size`` (with it, no sync is needed).
    Not thread-safe, and not reentrant: one counter at a time.
    """

    def __init__(self) -> None:
        self.count = 0
        self.by_kind: collections.Counter = collections.Counter()
        self._saved: list[tuple[object, str, object]] = []
        self._depth = 0

    def _wrap(self, function, kind: str):
        counter = self

        @functools.wraps(function)
        def counted(*args, **kwargs):
            top = counter._depth == 0
            if top and not (kind == "repeat_interleave" and kwargs.get("output_size") is not None):
                counter.count += 1
                counter.by_kind[kind] += 1
            counter._depth += 1
            try:
                return function(*args, **kwargs)
            finally:
                counter._depth -= 1

        return counted

    def __enter__(self) -> "HostSyncCounter":
        if self._saved:
            raise RuntimeError("HostSyncCounter is not reentrant")
        for owner, name, kind in _SYNCING_CALLS:
            original = getattr(owner, name)
            self._saved.append((owner, name, original))
            setattr(owner, name, self._wrap(original, kind))
        return self

    def __exit__(self, *exc) -> None:
        for owner, name, original in reversed(self._saved):
            setattr(owner, name, original)
        self._saved.clear()
