"""Reconstruction loss of the image autoencoder (paper section III-B-2)."""
from __future__ import annotations

from dataclasses import dataclass

from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey

from torchrl_voila.modules.autoencoder import ImageAutoencoder, _as_float_chw
from torchrl_voila.objectives._base import _VOiLALoss

__all__ = ["AutoencoderLoss"]


class AutoencoderLoss(_VOiLALoss):
    """Per-pixel mean squared error between images (scaled to ``[0, 1]``) and their reconstruction.

    Args:
        autoencoder: the :class:`~torchrl_voila.modules.ImageAutoencoder`.
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"`` over the batch.

    Reads ``image`` (uint8 or float in [0, 1], channels-first or -last); writes
    ``"loss_autoencoder"``.

    Examples:
        >>> import torch
        >>> from torchrl_voila.modules import ImageAutoencoder
        >>> loss = AutoencoderLoss(ImageAutoencoder((3, 8, 8), latent_dim=4, channels=(4,)))
        >>> loss.set_keys(image="pixels")
        >>> td = TensorDict({"pixels": torch.randint(0, 256, (2, 3, 8, 8), dtype=torch.uint8)}, [2])
        >>> bool(loss(td)["loss_autoencoder"].detach() > 0)
        True
    """

    @dataclass
    class _AcceptedKeys:
        """Input entries.

        Attributes:
            image: the images. Default ``"image"``.
        """

        image: NestedKey = "image"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    loss_key = "loss_autoencoder"

    def __init__(self, autoencoder: ImageAutoencoder, *, reduction: str = "mean") -> None:
        super().__init__(reduction=reduction)
        self.autoencoder = autoencoder

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        images = self._read(tensordict, "image")
        target, batch = _as_float_chw(images, self.autoencoder.image_shape)
        reconstruction = self.autoencoder.decode(self.autoencoder.encode(target))
        per_image = (reconstruction - target).pow(2).flatten(1).mean(-1).reshape(batch)
        loss = self._reduce_loss(per_image, tensordict)
        return TensorDict({self.loss_key: loss}, batch_size=[])
