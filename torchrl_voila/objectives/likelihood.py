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

With ``local_negatives`` (e.g. :class:`~torchrl_voila.objectives.likelihood_negatives.PoseShift`)
a third term makes each ``o_i`` pick its ``s'_i`` among ``K`` displaced copies of it: the
comparison of nearby states that a filter makes and random in-batch negatives almost never
offer. Its optimum and how it combines with the in-batch terms: docs/voila.md, "The optimum
of clustered InfoNCE".
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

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
        local_negatives: ``f(next_state [N, S], generator) -> [N, K, S]``, displaced copies of
            each state scored against its own observation (default ``None``: no local term).
        local_weight: the local term's weight (default 1).
        nll_weight: weight of the negative log-likelihood ``-l(s'_i, a_i, o_i)`` of the matching
            tuples (default 0): maximum likelihood, for a likelihood whose ``l`` is a normalised
            log-density (``LikelihoodModel(form="gaussian")``); an unnormalised ``l`` would grow
            without bound under it.
        contrastive_weight: weight of the in-batch InfoNCE terms (default 1). 0 with
            ``nll_weight > 0`` is maximum likelihood alone: a regression of ``o`` on ``(s', a)``
            for the gaussian forms, which then skips the ``N x N`` score matrix (the in-batch
            accuracy is not reported).
        generator: the random stream of ``local_negatives`` (default: torch's global one).

    Reads ``next_state`` ``[*B, S]``, ``action`` ``[*B]``, ``observation`` ``[*B, O]``
    (flattened to ``N = prod(B)`` rows, rows masked out by TorchRL's validity mask dropped;
    ``N >= 2``); writes ``"loss_likelihood"`` and ``"likelihood_accuracy"`` (how often the
    matching tuple has the top score, detached), and with local negatives
    ``"likelihood_local_accuracy"`` (how often ``s'`` scores above all its displaced copies).

    Examples:
        >>> from torchrl_voila.modules import LikelihoodModel
        >>> loss = ContrastiveLikelihoodLoss(LikelihoodModel(2, 3, 2, hidden_dim=8))
        >>> td = TensorDict({"next_state": torch.randn(6, 2), "action": torch.zeros(6, dtype=torch.long),
        ...                  "observation": torch.randn(6, 2)}, [6])
        >>> out = loss(td)
        >>> sorted(out.keys())
        ['likelihood_accuracy', 'loss_likelihood']
        >>> noisy = lambda s, gen: s.unsqueeze(1) + torch.randn(6, 4, 2, generator=gen)  # K = 4 copies
        >>> local = ContrastiveLikelihoodLoss(LikelihoodModel(2, 3, 2, hidden_dim=8), local_negatives=noisy,
        ...                                   generator=torch.Generator().manual_seed(0))
        >>> sorted(local(td).keys())
        ['likelihood_accuracy', 'likelihood_local_accuracy', 'loss_likelihood']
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

    def __init__(self, likelihood: LikelihoodModel, *, direction: str = "both", reduction: str = "mean",
                 local_negatives: Callable | None = None, local_weight: float = 1.0, nll_weight: float = 0.0,
                 contrastive_weight: float = 1.0, generator: torch.Generator | None = None) -> None:
        super().__init__(reduction=reduction)
        if direction not in _DIRECTIONS:
            raise ValueError(f"ContrastiveLikelihoodLoss: direction must be one of {_DIRECTIONS}, got {direction!r}")
        if not local_weight >= 0 or not nll_weight >= 0 or not contrastive_weight >= 0:
            raise ValueError(f"ContrastiveLikelihoodLoss: local_weight, nll_weight and contrastive_weight must be >= 0, "
                             f"got {local_weight}, {nll_weight}, {contrastive_weight}")
        if not contrastive_weight and not nll_weight and local_negatives is None:
            raise ValueError("ContrastiveLikelihoodLoss: contrastive_weight=0 needs nll_weight > 0 or local_negatives "
                             "(nothing would be trained)")
        if nll_weight and getattr(likelihood, "form", "joint") == "joint":
            raise ValueError("ContrastiveLikelihoodLoss: nll_weight needs a normalised likelihood "
                             "(LikelihoodModel(form='gaussian')); a joint MLP's l is unbounded above")
        self.nll_weight = float(nll_weight)
        self.contrastive_weight = float(contrastive_weight)
        self.likelihood = likelihood
        self.direction = direction
        self.local_negatives = local_negatives
        self.local_weight = float(local_weight)
        self.rng = generator
        if local_negatives is not None:
            self.metric_keys = ("likelihood_accuracy", "likelihood_local_accuracy")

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
        if self.contrastive_weight:
            per_tuple, matching, out = self._contrastive_terms(next_state, action, observation)
        else:  # maximum likelihood alone: only the matching tuples are scored
            matching = self.likelihood(next_state, action, observation)
            per_tuple, out = torch.zeros_like(matching), {"likelihood_nll": -matching.mean().detach()}
        if self.nll_weight:
            per_tuple = per_tuple - self.nll_weight * matching
        if self.local_negatives is not None:
            local = self._local_term(next_state, action, observation)
            per_tuple = per_tuple + self.local_weight * local[0]
            out["likelihood_local_accuracy"] = local[1]
        out[self.loss_key] = self._reduce_loss(per_tuple)
        return TensorDict(out, batch_size=[])

    def _contrastive_terms(self, next_state, action, observation) -> tuple[torch.Tensor, torch.Tensor, dict]:
        """Per tuple: the weighted InfoNCE terms; the matching tuples' logits; the accuracy metric."""
        logits = self.likelihood.pairwise_logits(next_state, action, observation)  # [N, N]
        labels = torch.arange(logits.shape[0], device=logits.device)
        terms, hits = [], []
        if self.direction in ("both", "observations"):
            terms.append(F.cross_entropy(logits, labels, reduction="none"))
            hits.append(logits.argmax(1) == labels)
        if self.direction in ("both", "states"):
            terms.append(F.cross_entropy(logits.t(), labels, reduction="none"))
            hits.append(logits.argmax(0) == labels)
        per_tuple = self.contrastive_weight * torch.stack(terms).mean(0)
        return per_tuple, logits.diagonal(), {"likelihood_accuracy": torch.stack(hits).float().mean().detach()}

    def _local_term(self, next_state, action, observation) -> tuple[torch.Tensor, torch.Tensor]:
        """Per tuple: the cross-entropy of ``s'`` among itself and its displaced copies, and the hit rate."""
        copies = self.local_negatives(next_state, self.rng)  # [N, K, S]
        if copies.dim() != 3 or copies.shape[0] != next_state.shape[0] or copies.shape[-1] != next_state.shape[-1]:
            raise POMDPInputError(
                f"ContrastiveLikelihoodLoss: local_negatives must return [N, K, {next_state.shape[-1]}] for "
                f"{next_state.shape[0]} states, got {tuple(copies.shape)}"
            )
        candidates = torch.cat([next_state.unsqueeze(1), copies.detach()], 1)  # the true state is candidate 0
        logits = self.likelihood.grouped_logits(candidates, action, observation)  # [N, K + 1]
        labels = torch.zeros(logits.shape[0], dtype=torch.long, device=logits.device)
        hits = (logits[:, 1:].max(1).values < logits[:, 0]).float().mean().detach()
        return F.cross_entropy(logits, labels, reduction="none"), hits
