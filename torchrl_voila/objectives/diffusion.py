"""v-prediction diffusion loss for the conditional transition / observation models.

Paper section III-B-2 (architecture.md 3.6): for a clean sample ``x_0`` (standardised with the
denoiser's ``sample_normalizer``), ``t ~ U(0, 1)`` and ``eps ~ N(0, I)``, the denoiser sees
``x_t = alpha_t x_0 + sigma_t eps`` and regresses ``v = alpha_t eps - sigma_t x_0``.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey

from torchrl_voila.modules.diffusion import NoiseSchedule
from torchrl_voila.modules.networks import Denoiser, draw_normal, draw_uniform
from torchrl_voila.objectives._base import _VOiLALoss

__all__ = ["DiffusionLoss"]


class DiffusionLoss(_VOiLALoss):
    """Mean squared error of the predicted velocity, ``E ||v_hat(x_t, t, cond, a) - v||^2``.

    Args:
        denoiser: the :class:`~torchrl_voila.modules.Denoiser` being trained.
        schedule: the noise schedule (default cosine).
        generator: the ``torch.Generator`` for ``t`` and ``eps`` (default: the global RNG).
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"`` over the batch.

    Reads ``sample`` ``[*B, D]``, ``cond`` ``[*B, C]``, ``action`` ``[*B]`` (keys renamed with
    :meth:`set_keys`); writes ``"loss_diffusion"``.

    Examples:
        >>> from torchrl_voila.modules import Denoiser
        >>> loss = DiffusionLoss(Denoiser(1, 2, 3, hidden_dim=8), generator=torch.Generator().manual_seed(0))
        >>> loss.set_keys(sample=("next", "state"), cond="state")
        >>> td = TensorDict({"state": torch.randn(4, 2), "action": torch.zeros(4, dtype=torch.long),
        ...                  ("next", "state"): torch.randn(4, 1)}, batch_size=[4])
        >>> loss(td)["loss_diffusion"].shape
        torch.Size([])
    """

    @dataclass
    class _AcceptedKeys:
        """Input entries.

        Attributes:
            sample: the clean sample ``x_0`` (``s'`` for T, ``o`` for Z). Default ``"sample"``.
            cond: the conditioning vector (``s`` for T, ``s'`` for Z). Default ``"cond"``.
            action: the action ids. Default ``"action"``.
        """

        sample: NestedKey = "sample"
        cond: NestedKey = "cond"
        action: NestedKey = "action"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    loss_key = "loss_diffusion"

    def __init__(
        self,
        denoiser: Denoiser,
        schedule: NoiseSchedule | None = None,
        *,
        generator: torch.Generator | None = None,
        reduction: str = "mean",
    ) -> None:
        super().__init__(reduction=reduction)
        self.denoiser = denoiser
        self.schedule = NoiseSchedule() if schedule is None else schedule
        self.rng = generator

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        sample = self._read(tensordict, "sample")
        cond = self._read(tensordict, "cond")
        action = self._read(tensordict, "action")
        batch = self.denoiser.check_inputs(cond, action, sample)
        x0 = self.denoiser.sample_normalizer.normalize(sample)
        t = draw_uniform(batch, self.rng, x0)
        eps = draw_normal(x0.shape, self.rng, x0)
        x_t = self.schedule.add_noise(x0, eps, t)
        target = self.schedule.velocity(x0, eps, t)
        v_hat = self.denoiser.predict_velocity(x_t, t, self.denoiser._encode_cond(cond), action)
        per_sample = (v_hat - target).pow(2).mean(-1)
        loss = self._reduce_loss(per_sample, tensordict)
        return TensorDict({self.loss_key: loss}, batch_size=[])
