"""Fixed input features of the VOiLA networks: the diffusion time's sinusoidal embedding and
random Fourier features of standardised inputs.
"""
from __future__ import annotations

import math

import torch

__all__ = ["fourier_encode", "fourier_frequencies", "sinusoidal_embedding"]


def sinusoidal_embedding(t: torch.Tensor, dim: int, max_frequency: float = 1000.0) -> torch.Tensor:
    """Sin/cos features ``[*t.shape, dim]`` of a diffusion time ``t`` in ``[0, 1]``.

    Frequencies are geometric from 1 to ``max_frequency`` so both coarse and fine changes of
    ``t`` are visible to the network.

    Examples:
        >>> sinusoidal_embedding(torch.tensor([0.0, 0.5]), 8).shape
        torch.Size([2, 8])
    """
    if dim <= 0 or dim % 2:
        raise ValueError(f"time embedding dim must be a positive even number, got {dim}")
    half = dim // 2
    frequencies = torch.exp(
        torch.linspace(0.0, math.log(max_frequency), half, device=t.device, dtype=t.dtype)
    )
    angles = t.unsqueeze(-1) * frequencies
    return torch.cat([torch.sin(angles), torch.cos(angles)], dim=-1)


def fourier_frequencies(
    in_dim: int, features: int, scale: float, generator: torch.Generator | None = None
) -> torch.Tensor:
    """Random Fourier frequencies ``[in_dim, features]``, ``N(0, scale^2)``, for :func:`fourier_encode`.

    Networks keep them as fixed buffers (so they travel in the ``state_dict``).

    Examples:
        >>> fourier_frequencies(2, 8, 5.0, torch.Generator().manual_seed(0)).shape
        torch.Size([2, 8])
    """
    if int(features) != features or features < 1:
        raise ValueError(f"fourier features must be a positive integer, got {features}")
    if not scale > 0:
        raise ValueError(f"fourier scale must be positive, got {scale}")
    return scale * torch.randn(max(int(in_dim), 1), int(features), generator=generator)


def fourier_encode(x: torch.Tensor, frequencies: torch.Tensor) -> torch.Tensor:
    """``[x, sin(2 pi x B), cos(2 pi x B)]``: ``x`` ``[..., d]`` with ``2 F`` random Fourier features.

    Why: a sensor or a wall makes the learned functions change over a few hundredths of a
    standard deviation of the (standardised) input; an MLP on raw inputs is biased towards
    smooth functions and blurs such steps, Fourier features let the first layer see them.

    Examples:
        >>> b = fourier_frequencies(2, 8, 5.0, torch.Generator().manual_seed(0))
        >>> fourier_encode(torch.zeros(3, 2), b).shape
        torch.Size([3, 18])
    """
    angle = 2 * math.pi * (x @ frequencies)
    if torch.is_grad_enabled():
        return torch.cat([x, angle.sin(), angle.cos()], dim=-1)
    # Inference: write the parts into one buffer (a cat of three copies costs as much as sin)
    d, f = x.shape[-1], angle.shape[-1]
    out = x.new_empty(*x.shape[:-1], d + 2 * f)
    out[..., :d] = x
    torch.sin(angle, out=out[..., d:d + f])
    torch.cos(angle, out=out[..., d + f:])
    return out
