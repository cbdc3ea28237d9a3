"""The one place the VOiLA networks and the learned model draw their noise.

Draws are made on the generator's own device and moved to the tensors', so a CPU generator
may drive a CUDA model and results depend on the generator's seed alone.
"""
from __future__ import annotations

import torch

__all__ = ["draw_normal", "draw_uniform"]


def draw_normal(shape, generator: torch.Generator | None, like: torch.Tensor) -> torch.Tensor:
    """Standard normal draws of ``shape`` on ``like``'s device/dtype, from ``generator`` if given.

    The draws are made on the generator's own device (a CPU generator may feed CUDA tensors),
    so results are reproducible from the generator's seed alone.
    """
    if generator is None:
        return torch.randn(shape, device=like.device, dtype=like.dtype)
    out = torch.randn(shape, generator=generator, device=generator.device, dtype=like.dtype)
    return out.to(like.device)


def draw_uniform(shape, generator: torch.Generator | None, like: torch.Tensor) -> torch.Tensor:
    """Uniform ``[0, 1)`` draws, same conventions as :func:`draw_normal`."""
    if generator is None:
        return torch.rand(shape, device=like.device, dtype=like.dtype)
    out = torch.rand(shape, generator=generator, device=generator.device, dtype=like.dtype)
    return out.to(like.device)
