"""The one place the VOiLA networks and the learned model draw their noise.

Draws are made on the generator's own device and moved to the tensors', so a CPU generator
may drive a CUDA model and results depend on the generator's seed alone.

Examples:
    >>> import torch
    >>> like = torch.zeros((), dtype=torch.float64)
    >>> a = draw_normal((2, 3), torch.Generator().manual_seed(0), like)
    >>> b = draw_normal((2, 3), torch.Generator().manual_seed(0), like)
    >>> a.dtype, torch.equal(a, b)
    (torch.float64, True)
    >>> u = draw_uniform((1000,), torch.Generator().manual_seed(0), like)
    >>> bool((u >= 0).all() and (u < 1).all())
    True
"""
from __future__ import annotations

import torch

__all__ = ["draw_normal", "draw_uniform"]


def _draw(sample, shape, generator: torch.Generator | None, like: torch.Tensor) -> torch.Tensor:
    if generator is None:
        return sample(shape, device=like.device, dtype=like.dtype)
    return sample(shape, generator=generator, device=generator.device, dtype=like.dtype).to(like.device)


def draw_normal(shape, generator: torch.Generator | None, like: torch.Tensor) -> torch.Tensor:
    """Standard normal draws of ``shape`` on ``like``'s device/dtype, from ``generator`` if given.

    The draws are made on the generator's own device (a CPU generator may feed CUDA tensors),
    so results are reproducible from the generator's seed alone.
    """
    return _draw(torch.randn, shape, generator, like)


def draw_uniform(shape, generator: torch.Generator | None, like: torch.Tensor) -> torch.Tensor:
    """Uniform ``[0, 1)`` draws, same conventions as :func:`draw_normal`."""
    return _draw(torch.rand, shape, generator, like)
