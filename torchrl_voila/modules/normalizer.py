"""Per-feature standardisation of the networks' inputs and outputs: streaming moments and a
normaliser whose statistics are buffers (they travel in the ``state_dict``).
"""
from __future__ import annotations

import torch
from torch import nn

from torchrl_voila.envs.validation import POMDPInputError

__all__ = ["FeatureMoments", "FeatureNormalizer"]


class FeatureMoments:
    """Per-feature mean and standard deviation of rows seen chunk by chunk (float64).

    Each chunk's mean and sum of squared deviations are merged into the running ones (the
    pairwise update of Chan, Golub and LeVeque), which is as accurate as one pass over all
    rows at once: statistics of a data set on disk without loading it whole.

    Examples:
        >>> x = torch.randn(1000, 3, generator=torch.Generator().manual_seed(0)) * 4 + 2
        >>> moments = FeatureMoments(3).update(x[:300]).update(x[300:])
        >>> moments.count
        1000
        >>> bool(torch.allclose(moments.mean, x.double().mean(0)))
        True
        >>> bool(torch.allclose(moments.std, x.double().std(0, unbiased=False)))
        True
    """

    def __init__(self, dim: int) -> None:
        self.dim = int(dim)
        self.count = 0
        self.mean = torch.zeros(self.dim, dtype=torch.float64)
        self._squares = torch.zeros(self.dim, dtype=torch.float64)  # sum of squared deviations

    @torch.no_grad()
    def update(self, data: torch.Tensor) -> "FeatureMoments":
        """Add the rows of ``data`` ``[..., dim]``; returns ``self``."""
        if data.shape[-1:] != (self.dim,):
            raise POMDPInputError(f"FeatureMoments: data must be [..., {self.dim}], got shape {tuple(data.shape)}")
        flat = data.detach().reshape(-1, self.dim).to("cpu", torch.float64)
        if not torch.isfinite(flat).all():
            raise POMDPInputError("FeatureMoments: data contains NaN or infinite values")
        n = flat.shape[0]
        if n == 0:
            return self
        mean = flat.mean(0)
        squares = (flat - mean).square().sum(0)
        total = self.count + n
        delta = mean - self.mean
        self.mean = self.mean + delta * (n / total)
        self._squares = self._squares + squares + delta.square() * (self.count * n / total)
        self.count = total
        return self

    @property
    def std(self) -> torch.Tensor:
        """The population standard deviation (``unbiased=False``) of the rows seen."""
        return (self._squares / max(self.count, 1)).sqrt()


class FeatureNormalizer(nn.Module):
    """Per-feature standardisation ``(x - loc) / scale`` with statistics kept as buffers.

    Identity until :meth:`fit`; features that are constant in the data keep scale 1 (so they
    are centred, never blown up).

    Examples:
        >>> norm = FeatureNormalizer(2).fit(torch.tensor([[0.0, 5.0], [2.0, 5.0]]))
        >>> norm.normalize(torch.tensor([[2.0, 5.0]])).tolist()
        [[1.0, 0.0]]
        >>> norm.denormalize(torch.tensor([[1.0, 0.0]])).tolist()
        [[2.0, 5.0]]
    """

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = int(dim)
        self.register_buffer("loc", torch.zeros(self.dim))
        self.register_buffer("scale", torch.ones(self.dim))

    @torch.no_grad()
    def fit(self, data: "torch.Tensor | FeatureMoments") -> "FeatureNormalizer":
        """Set ``loc``/``scale`` to the mean/std of ``data`` ``[..., dim]`` (or of the chunks a
        :class:`FeatureMoments` has seen, so a data set never has to be in memory at once); returns ``self``."""
        moments = data
        if not isinstance(moments, FeatureMoments):
            if data.shape[-1:] != (self.dim,) or data.numel() == 0:
                raise POMDPInputError(f"FeatureNormalizer: data must be a non-empty [..., {self.dim}] tensor, got "
                                      f"shape {tuple(data.shape)}")
            moments = FeatureMoments(self.dim).update(data)
        elif moments.dim != self.dim or moments.count == 0:
            raise POMDPInputError(f"FeatureNormalizer: needs the moments of {self.dim} features over at least one "
                                  f"row, got {moments.count} rows of {moments.dim} features")
        std = moments.std
        self.loc.copy_(moments.mean)
        self.scale.copy_(torch.where(std > 1e-6, std, torch.ones_like(std)))
        return self

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.loc) / self.scale

    def denormalize(self, z: torch.Tensor) -> torch.Tensor:
        return z * self.scale + self.loc
