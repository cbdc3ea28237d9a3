"""Convolutional autoencoder for image observations (paper section III-B-2, LeggedNavigation).

Camera images are mapped to a low-dimensional latent (64-d in the paper) in which the
observation diffusion model, its distilled generator and the likelihood model work.
Images come in as ``uint8`` in ``[0, 255]`` (what MuJoCo renders) or floats in ``[0, 1]``,
channels-first ``[*B, C, H, W]`` or channels-last ``[*B, H, W, C]``; reconstructions are
channels-first floats in ``[0, 1]``.
"""
from __future__ import annotations

from typing import Sequence

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_voila.envs.validation import POMDPInputError

__all__ = ["ImageAutoencoder", "ImageDecoder", "ImageEncoder", "image_shape_of"]


def image_shape_of(spec) -> tuple[int, int, int] | None:
    """``(C, H, W)`` of an image observation spec (``uint8 [C, H, W]``, what MuJoCo renders), else ``None``.

    Examples:
        >>> from torchrl.data import Bounded, Unbounded
        >>> image_shape_of(Bounded(0, 255, shape=(3, 32, 32), dtype=torch.uint8))
        (3, 32, 32)
        >>> image_shape_of(Unbounded(shape=(4,))) is None
        True
    """
    if spec is not None and spec.dtype == torch.uint8 and len(spec.shape) == 3:
        return tuple(int(x) for x in spec.shape)
    return None


def _as_float_chw(images: torch.Tensor, image_shape: tuple[int, int, int]) -> tuple[torch.Tensor, torch.Size]:
    """``[*B, C, H, W]`` floats in ``[0, 1]`` and the batch shape, from either layout/dtype."""
    if not isinstance(images, torch.Tensor):
        raise POMDPInputError(f"ImageAutoencoder: images must be a torch.Tensor, got {type(images).__name__}")
    c, h, w = image_shape
    if images.dim() >= 3 and tuple(images.shape[-3:]) == (c, h, w):
        chw = images
    elif images.dim() >= 3 and tuple(images.shape[-3:]) == (h, w, c):
        chw = images.movedim(-1, -3)
    else:
        raise POMDPInputError(
            f"ImageAutoencoder: images have shape {tuple(images.shape)}, expected [..., {c}, {h}, {w}] "
            f"or [..., {h}, {w}, {c}] (image_shape={image_shape})"
        )
    if chw.dtype == torch.uint8:
        chw = chw.float() / 255.0
    elif not chw.dtype.is_floating_point:
        raise POMDPInputError(f"ImageAutoencoder: images must be uint8 or floating point, got {chw.dtype}")
    batch = chw.shape[:-3]
    return chw.reshape(-1, c, h, w), batch


class ImageEncoder(nn.Module):
    """Strided convolutions (each halves H and W) then a linear map to the latent.

    ``image_shape``, ``latent_dim`` and ``channels`` are kept as attributes: they are the
    constructor arguments a saved model rebuilds it from.
    """

    def __init__(self, image_shape: tuple[int, int, int], latent_dim: int, channels: Sequence[int]) -> None:
        super().__init__()
        image_shape = tuple(int(x) for x in image_shape)  # a loaded file holds lists
        self.image_shape, self.latent_dim, self.channels = image_shape, int(latent_dim), tuple(int(x) for x in channels)
        c, h, w = image_shape
        layers: list[nn.Module] = []
        previous = c
        for width in channels:
            layers += [nn.Conv2d(previous, width, kernel_size=4, stride=2, padding=1), nn.SiLU()]
            previous = width
        scale = 2 ** len(channels)
        self.features = nn.Sequential(*layers, nn.Flatten())
        self.to_latent = nn.Linear(previous * (h // scale) * (w // scale), latent_dim)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        flat, batch = _as_float_chw(images, self.image_shape)
        latent = self.to_latent(self.features(flat))
        return latent.reshape(*batch, latent.shape[-1])

    def constructor_kwargs(self) -> dict:
        """The plain-value arguments that rebuild this encoder (what a saved model records)."""
        return {"image_shape": list(self.image_shape), "latent_dim": self.latent_dim, "channels": list(self.channels)}

    @torch.no_grad()
    def encode_in_chunks(self, images: torch.Tensor, chunk: int = 4096, device=None) -> torch.Tensor:
        """``float32[N, latent_dim]`` of ``N`` images, ``chunk`` at a time (a data set's worth
        of images need not fit in memory as floats; a memory-mapped ``uint8`` tensor is read
        one chunk at a time), computed on ``device`` (default: the encoder's)."""
        device = next(self.parameters()).device if device is None else torch.device(device)
        parts = [self(images[i:i + chunk].to(device)) for i in range(0, images.shape[0], chunk)]
        return torch.cat(parts) if parts else torch.zeros(0, self.latent_dim, device=device)


class ImageDecoder(nn.Module):
    """A linear map to a small feature map, then transposed convolutions back to the image."""

    def __init__(self, image_shape: tuple[int, int, int], latent_dim: int, channels: Sequence[int]) -> None:
        super().__init__()
        self.image_shape, self.latent_dim = image_shape, latent_dim
        c, h, w = image_shape
        scale = 2 ** len(channels)
        widths = list(channels)[::-1]
        self.from_latent = nn.Linear(latent_dim, widths[0] * (h // scale) * (w // scale))
        self.feature_shape = (widths[0], h // scale, w // scale)
        layers: list[nn.Module] = []
        for width, next_width in zip(widths, widths[1:] + [c]):
            layers += [nn.SiLU(), nn.ConvTranspose2d(width, next_width, kernel_size=4, stride=2, padding=1)]
        self.upsample = nn.Sequential(*layers)

    def forward(self, latent: torch.Tensor) -> torch.Tensor:
        if not isinstance(latent, torch.Tensor) or latent.dim() < 1 or latent.shape[-1] != self.latent_dim:
            raise POMDPInputError(
                f"ImageAutoencoder: latent must be [..., {self.latent_dim}], got "
                f"{tuple(latent.shape) if isinstance(latent, torch.Tensor) else type(latent).__name__}"
            )
        batch = latent.shape[:-1]
        features = self.from_latent(latent.reshape(-1, self.latent_dim)).reshape(-1, *self.feature_shape)
        images = torch.sigmoid(self.upsample(features))
        return images.reshape(*batch, *self.image_shape)


class ImageAutoencoder(nn.Module):
    """Conv autoencoder ``image -> z [latent_dim] -> image``.

    Args:
        image_shape: ``(C, H, W)``; ``H`` and ``W`` must be divisible by ``2 ** len(channels)``.
        latent_dim: latent size (64 in the paper).
        channels: widths of the encoder's strided convolutions (the decoder mirrors them).

    Examples:
        >>> ae = ImageAutoencoder((3, 16, 16), latent_dim=8, channels=(4, 8))
        >>> images = torch.randint(0, 256, (2, 16, 16, 3), dtype=torch.uint8)  # channels-last
        >>> z = ae.encode(images)
        >>> z.shape, ae.decode(z).shape
        (torch.Size([2, 8]), torch.Size([2, 3, 16, 16]))
    """

    def __init__(
        self,
        image_shape: tuple[int, int, int] = (3, 32, 32),
        latent_dim: int = 64,
        *,
        channels: Sequence[int] = (32, 64, 128),
    ) -> None:
        super().__init__()
        image_shape = tuple(int(x) for x in image_shape)
        if len(image_shape) != 3 or min(image_shape) < 1:
            raise ValueError(f"ImageAutoencoder: image_shape must be (C, H, W), got {image_shape}")
        channels = tuple(int(x) for x in channels)
        if not channels or min(channels) < 1:
            raise ValueError(f"ImageAutoencoder: channels must be a non-empty list of widths, got {channels}")
        scale = 2 ** len(channels)
        if image_shape[1] % scale or image_shape[2] % scale:
            raise ValueError(
                f"ImageAutoencoder: H and W of {image_shape} must be divisible by {scale} "
                f"(one halving per entry of channels={channels})"
            )
        if latent_dim < 1:
            raise ValueError(f"ImageAutoencoder: latent_dim must be >= 1, got {latent_dim}")
        self.image_shape, self.latent_dim = image_shape, int(latent_dim)
        self.encoder = ImageEncoder(image_shape, self.latent_dim, channels)
        self.decoder = ImageDecoder(image_shape, self.latent_dim, channels)

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """``[*B, C, H, W]`` or ``[*B, H, W, C]`` (uint8 or float in [0, 1]) to ``[*B, latent_dim]``."""
        return self.encoder(images)

    def decode(self, latent: torch.Tensor) -> torch.Tensor:
        """``[*B, latent_dim]`` to channels-first images ``[*B, C, H, W]`` in ``[0, 1]``."""
        return self.decoder(latent)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """The reconstruction ``decode(encode(images))``."""
        return self.decode(self.encode(images))

    def as_module(self, part: str = "encoder", *, in_keys=None, out_keys=None) -> TensorDictModule:
        """A :class:`~tensordict.nn.TensorDictModule` over ``part``.

        ``"encoder"`` (``"observation" -> "latent"`` by default), ``"decoder"``
        (``"latent" -> "reconstruction"``) or ``"autoencoder"``
        (``"observation" -> "reconstruction"``).
        """
        parts = {
            "encoder": (self.encoder, ["observation"], ["latent"]),
            "decoder": (self.decoder, ["latent"], ["reconstruction"]),
            "autoencoder": (self, ["observation"], ["reconstruction"]),
        }
        if part not in parts:
            raise ValueError(f"ImageAutoencoder.as_module: part must be one of {sorted(parts)}, got {part!r}")
        module, default_in, default_out = parts[part]
        return TensorDictModule(
            module,
            in_keys=list(default_in if in_keys is None else in_keys),
            out_keys=list(default_out if out_keys is None else out_keys),
        )
