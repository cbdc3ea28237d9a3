"""``ImageEncoderTransform``: camera frames to the latent of VOiLA's trained image encoder.

An env :class:`~torchrl.envs.Transform` in the style of TorchRL's ``R3MTransform`` and
``VIPTransform``: it reads an image key (``uint8 [*B, C, H, W]``, or floats in ``[0, 1]``),
writes the frozen encoder's latent (``float32 [*B, latent_dim]``) to an output key, and
updates ``observation_spec`` to match, so that any other learner (the RL baseline) sees a
camera frame exactly as VOiLA's learned model does. The encoder is the one the ``autoencoder``
training stage saved with the learned model (:meth:`LearnedPOMDPModel.load_observation_encoder
<torchrl_voila.envs.learned.LearnedPOMDPModel.load_observation_encoder>`), or any
:class:`~torchrl_voila.modules.ImageEncoder`. Its weights are frozen: the transform never trains it.
"""
from __future__ import annotations

import os
from typing import Sequence

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, TensorSpec, Unbounded
from torchrl.envs.transforms import Transform

from torchrl_voila.envs.validation import POMDPInputError

__all__ = ["ImageEncoderTransform"]


class ImageEncoderTransform(Transform):
    """Encode image observations with a frozen VOiLA image encoder.

    Args:
        encoder: an :class:`~torchrl_voila.modules.ImageEncoder`, or the path of a learned
            model saved by ``voila train`` on an image problem (``RUN/learned_model.pt``),
            whose encoder is loaded (checked like every network the package loads).
        in_keys: the image keys (default ``["observation"]``).
        out_keys: where the latents go (default ``["latent"]``); an out key equal to its in
            key replaces the frame by its latent.
        del_keys: drop the frames whose latent went elsewhere (default ``True``, as R3M and
            VIP do).

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> from torchrl_voila.envs import make
        >>> from torchrl_voila.modules import ImageEncoder
        >>> encoder = ImageEncoder((3, 8, 8), latent_dim=16, channels=(4, 8))
        >>> env = make("legged_navigation", image_size=8, batch_size=[2], seed=0)
        >>> env = env.append_transform(ImageEncoderTransform(encoder))
        >>> env.observation_spec["latent"].shape, "observation" in env.observation_spec.keys()
        (torch.Size([2, 16]), False)
        >>> env.rollout(3)["next", "latent"].shape
        torch.Size([2, 3, 16])
        >>> check_env_specs(env, seed=0)
    """

    inplace = False

    def __init__(
        self,
        encoder: torch.nn.Module | str | os.PathLike,
        in_keys: Sequence = ("observation",),
        out_keys: Sequence | None = ("latent",),
        *,
        del_keys: bool = True,
    ) -> None:
        if isinstance(encoder, (str, os.PathLike)):
            from torchrl_voila.envs.learned import LearnedPOMDPModel

            encoder = LearnedPOMDPModel.load_observation_encoder(encoder)
        if not isinstance(encoder, torch.nn.Module) or not hasattr(encoder, "image_shape") or not hasattr(
                encoder, "latent_dim"):
            raise TypeError(f"ImageEncoderTransform needs an ImageEncoder (or a learned model's path), got "
                            f"{type(encoder).__name__}")
        in_keys = list(in_keys)
        out_keys = list(in_keys if out_keys is None else out_keys)
        if len(in_keys) != len(out_keys) or not in_keys:
            raise ValueError(f"ImageEncoderTransform: in_keys {in_keys} and out_keys {out_keys} must pair up")
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        self.encoder = encoder.eval().requires_grad_(False)
        self.del_keys = bool(del_keys)

    @property
    def _dropped(self) -> list:
        return [key for key in self.in_keys if key not in self.out_keys] if self.del_keys else []

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        next_tensordict = super()._call(next_tensordict)
        return next_tensordict.exclude(*self._dropped) if self._dropped else next_tensordict

    forward = _call

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    @torch.no_grad()
    def _apply_transform(self, observation: torch.Tensor) -> torch.Tensor:
        shape = tuple(self.encoder.image_shape)
        if observation.ndim < 3 or tuple(observation.shape[-3:]) != shape:
            raise POMDPInputError(f"ImageEncoderTransform: images must be [..., {', '.join(map(str, shape))}], got "
                                  f"{tuple(observation.shape)}")
        encoder = self.encoder
        return encoder(observation.to(next(encoder.parameters()).device)).to(observation.device)

    def transform_observation_spec(self, observation_spec: TensorSpec) -> TensorSpec:
        if not isinstance(observation_spec, Composite):
            raise ValueError(f"ImageEncoderTransform needs a Composite observation spec, got "
                             f"{type(observation_spec).__name__}")
        observation_spec = observation_spec.clone()
        shape = tuple(self.encoder.image_shape)
        for in_key, out_key in zip(self.in_keys, self.out_keys):
            image = observation_spec.get(in_key, None)
            if image is None or tuple(image.shape[-3:]) != shape:
                raise ValueError(
                    f"ImageEncoderTransform: observation {in_key!r} must be an image of shape {shape}, the encoder's; "
                    f"the env's is {None if image is None else tuple(image.shape)}"
                )
            batch = image.shape[:-3]
            observation_spec[out_key] = Unbounded(shape=(*batch, int(self.encoder.latent_dim)), dtype=torch.float32,
                                                  device=image.device)
        for key in self._dropped:
            del observation_spec[key]
        return observation_spec
