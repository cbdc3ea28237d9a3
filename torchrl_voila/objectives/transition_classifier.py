"""Cross-entropy loss of the categorical transition head (discrete state leaves)."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey

from torchrl_voila.modules.transition_classifier import TransitionClassifier
from torchrl_voila.objectives._base import _VOiLALoss

__all__ = ["TransitionClassifierLoss"]


class TransitionClassifierLoss(_VOiLALoss):
    """``-sum_e w_e log p(s'_e | s, a)``: maximum likelihood of every element of the recorded ``s'``.

    Rare changes: with ``change_share > 0``, an element whose value changes in a row
    (``s'_e != s_e``) weighs ``max(1, change_share / r)`` in that row's loss, where ``r`` is how
    often its leaf changes in the training data (the classifier's
    :attr:`~torchrl_voila.modules.TransitionClassifier.change_rate`): each kind of change then
    counts for about ``change_share`` of a minibatch, whatever its frequency. The weights are
    not normalised, so the common rows, and every element that does not change, keep the
    weight they have without it (the loss grows instead). Leaves whose rate is 0 (not
    fitted, or never changing) get no extra weight.

    Args:
        classifier: the :class:`~torchrl_voila.modules.TransitionClassifier`.
        change_share: the share a rare change is weighted up to (default 0: plain cross-entropy).
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"`` over the batch (each row's loss
            is the sum over its elements).

    Reads ``state`` (encoded ``s``), ``action``, ``transition_classes`` (class indices of
    ``s'``, ``[N, E]``) and ``state_classes`` (those of ``s``; needed only with ``change_share``);
    writes ``"loss_transition"``, ``"transition_accuracy"`` (rows whose every element is the most
    likely class) and ``"transition_element_accuracy"``.

    Examples:
        >>> from torchrl_voila.modules import TransitionClassifier
        >>> net = TransitionClassifier(3, 2, num_classes=[4, 2], hidden_dim=16)
        >>> loss = TransitionClassifierLoss(net, change_share=0.05)
        >>> td = TensorDict({"state": torch.randn(8, 3), "action": torch.randint(2, (8,)),
        ...                  "transition_classes": torch.randint(2, (8, 2)),
        ...                  "state_classes": torch.randint(2, (8, 2))}, [8])
        >>> out = loss(td)
        >>> sorted(out.keys()), bool(out["loss_transition"] > 0)
        (['loss_transition', 'transition_accuracy', 'transition_element_accuracy'], True)
    """

    @dataclass
    class _AcceptedKeys:
        """Input entries.

        Attributes:
            state: the encoded state the transition starts from. Default ``"state"``.
            action: the action taken. Default ``"action"``.
            transition_classes: class indices of the next state's elements. Default ``"transition_classes"``.
            state_classes: class indices of the state's elements. Default ``"state_classes"``.
        """

        state: NestedKey = "state"
        action: NestedKey = "action"
        transition_classes: NestedKey = "transition_classes"
        state_classes: NestedKey = "state_classes"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    loss_key = "loss_transition"
    metric_keys = ("transition_accuracy", "transition_element_accuracy")
    optional_keys = ("state_classes",)

    def __init__(self, classifier: TransitionClassifier, *, change_share: float = 0.0, reduction: str = "mean") -> None:
        super().__init__(reduction=reduction)
        if not 0.0 <= change_share <= 1.0:
            raise ValueError(f"TransitionClassifierLoss: change_share must be in [0, 1], got {change_share}")
        self.classifier = classifier
        self.change_share = float(change_share)

    def change_weight(self) -> torch.Tensor:
        """``[E]``: the weight of an element in a row where it changes (1 where no extra weight)."""
        rate = self.classifier.change_rate
        if not self.change_share:
            return torch.ones_like(rate)
        extra = self.change_share / rate.clamp_min(torch.finfo(rate.dtype).tiny)
        return torch.where(rate > 0, extra.clamp_min(1.0), torch.ones_like(rate))

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        state = self._read(tensordict, "state")
        action = self._read(tensordict, "action")
        target = self._read(tensordict, "transition_classes").long()
        logits = self.classifier(state, action)
        if target.shape != logits.shape[:-1]:
            raise ValueError(f"TransitionClassifierLoss: transition_classes has shape {tuple(target.shape)}, expected "
                             f"{tuple(logits.shape[:-1])} (batch + the classifier's {self.classifier.num_elements} "
                             "elements)")
        per_element = -torch.log_softmax(logits, -1).gather(-1, target.unsqueeze(-1)).squeeze(-1)
        if self.change_share:
            before = self._read(tensordict, "state_classes")
            if before is None:
                raise KeyError("TransitionClassifierLoss: change_share needs the entry 'state_classes' (the class "
                               "indices of s) to tell which elements change")
            changed = before.long() != target
            per_element = per_element * torch.where(changed, self.change_weight().to(per_element), 1.0)
        loss = self._reduce_loss(per_element.sum(-1), tensordict)
        with torch.no_grad():
            right = logits.argmax(-1) == target
            metrics = {"transition_accuracy": right.all(-1).float().mean(),
                       "transition_element_accuracy": right.float().mean()}
        return TensorDict({self.loss_key: loss, **metrics}, batch_size=[])
