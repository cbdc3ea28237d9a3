"""Contrastive (InfoNCE) training of the likelihood model ``l(s', a, o)`` (paper section III-B-2).

Within a batch of ``N`` matching tuples ``(s'_i, a_i, o_i)``, one call scores the ``N x N``
matrix ``L_ij = l(s'_i, a_i, o_j)``: the diagonal holds the matching tuples, the rest
mismatched ones. Two cross-entropies over that matrix:

- over observations (row ``i``: ``o_i`` among the batch's observations): at its optimum,
  ``l = log p(o | s', a) - log p(o) + c(s', a)``;
- over states (column ``j``: ``(s'_j, a_j)`` among the batch's state-action pairs): at its
  optimum, ``l = log p(o | s', a) + c(o)``.

The particle filter compares ``exp(l)`` across particles for one real observation, so a term
``c(s', a)`` would bias its weights while ``c(o)`` cancels: the state direction is the one the
filter needs. ``direction="both"`` (default) adds both, whose joint optimum is the pointwise
mutual information ``log p(o | s', a) - log p(o)`` (+ a constant), good for filtering and for
comparing observations at a planning node.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey

from torchrl_voila.envs.validation import POMDPInputError
from torchrl_voila.modules.networks import LikelihoodModel
from torchrl_voila.objectives._base import _VOiLALoss

__all__ = ["ContrastiveLikelihoodLoss"]

_DIRECTIONS = ("both", "observations", "states")


class ContrastiveLikelihoodLoss(_VOiLALoss):
    """InfoNCE within a batch for :class:`~torchrl_voila.modules.LikelihoodModel`.

    Args:
        likelihood: the likelihood model.
        direction: ``"both"`` (default), ``"observations"`` (each ``(s', a)`` picks its ``o``
            among the batch's observations) or ``"states"`` (each ``o`` picks its ``(s', a)``).
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"`` over the batch.

    Reads ``next_state`` ``[*B, S]``, ``action`` ``[*B]``, ``observation`` ``[*B, O]``
    (flattened to ``N = prod(B)`` rows, rows masked out by TorchRL's validity mask dropped;
    ``N >= 2``); writes ``"loss_likelihood"`` and ``"likelihood_accuracy"`` (how often the
    matching tuple has the top score, detached).

    Examples:
        >>> from torchrl_voila.modules import LikelihoodModel
        >>> loss = ContrastiveLikelihoodLoss(LikelihoodModel(2, 3, 2, hidden_dim=8))
        >>> td = TensorDict({"next_state": torch.randn(6, 2), "action": torch.zeros(6, dtype=torch.long),
        ...                  "observation": torch.randn(6, 2)}, [6])
        >>> out = loss(td)
        >>> sorted(out.keys())
        ['likelihood_accuracy', 'loss_likelihood']
    """

    @dataclass
    class _AcceptedKeys:
        """Input entries.

        Attributes:
            next_state: the state ``s'`` the observation was emitted from. Default ``"next_state"``.
            action: the action ids. Default ``"action"``.
            observation: the observation (or its latent). Default ``"observation"``.
        """

        next_state: NestedKey = "next_state"
        action: NestedKey = "action"
        observation: NestedKey = "observation"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    loss_key = "loss_likelihood"
    metric_keys = ("likelihood_accuracy",)

    def __init__(self, likelihood: LikelihoodModel, *, direction: str = "both", reduction: str = "mean") -> None:
        super().__init__(reduction=reduction)
        if direction not in _DIRECTIONS:
            raise ValueError(f"ContrastiveLikelihoodLoss: direction must be one of {_DIRECTIONS}, got {direction!r}")
        self.likelihood = likelihood
        self.direction = direction

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        mask = self._valid_mask(tensordict)
        if mask is not None:
            tensordict = tensordict[mask]  # padded rows are neither positives nor negatives
        next_state = self._read(tensordict, "next_state")
        action = self._read(tensordict, "action")
        observation = self._read(tensordict, "observation")
        if isinstance(action, torch.Tensor) and action.dim() > 1:  # e.g. [B, T] slices: one pool of N rows
            leading = action.dim() - 1
            action, next_state, observation = (
                x.flatten(0, leading) if isinstance(x, torch.Tensor) and x.dim() > leading else x
                for x in (action, next_state, observation)
            )
        if isinstance(action, torch.Tensor) and action.shape[0] < 2:
            raise POMDPInputError(
                f"ContrastiveLikelihoodLoss: needs at least 2 tuples per batch (the others are the negatives), "
                f"got {action.shape[0]}"
            )
        logits = self.likelihood.pairwise_logits(next_state, action, observation)  # [N, N]
        labels = torch.arange(logits.shape[0], device=logits.device)
        terms, hits = [], []
        if self.direction in ("both", "observations"):
            terms.append(F.cross_entropy(logits, labels, reduction="none"))
            hits.append(logits.argmax(1) == labels)
        if self.direction in ("both", "states"):
            terms.append(F.cross_entropy(logits.t(), labels, reduction="none"))
            hits.append(logits.argmax(0) == labels)
        per_tuple = torch.stack(terms).mean(0)
        loss = self._reduce_loss(per_tuple)
        accuracy = torch.stack(hits).float().mean().detach()
        return TensorDict({self.loss_key: loss, "likelihood_accuracy": accuracy}, batch_size=[])
