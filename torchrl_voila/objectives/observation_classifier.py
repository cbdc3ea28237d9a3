"""Cross-entropy loss of the categorical observation model (discrete observations)."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey

from torchrl_voila.modules.observation_classifier import ObservationClassifier
from torchrl_voila.objectives._base import _VOiLALoss

__all__ = ["ObservationClassifierLoss"]


class ObservationClassifierLoss(_VOiLALoss):
    """``-log p(id(o) | s', a)``: maximum likelihood of the observation ids the data recorded.

    The classifier's optimum is the true ``p(o | s', a)`` itself (no density ratio, no
    negatives), so the trained model is both the sampler and the normalised likelihood.

    Args:
        classifier: the :class:`~torchrl_voila.modules.ObservationClassifier`.
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"`` over the batch.

    Reads ``next_state`` (encoded ``s'``), ``action`` and ``observation_key`` (the task's id of
    the observation); writes ``"loss_observation"`` and ``"observation_accuracy"`` (how often
    the most likely id is the recorded one).

    Examples:
        >>> from torchrl_voila.modules import ObservationClassifier
        >>> loss = ObservationClassifierLoss(ObservationClassifier(3, 2, num_keys=4, obs_dim=2, hidden_dim=16))
        >>> td = TensorDict({"next_state": torch.randn(8, 3), "action": torch.randint(2, (8,)),
        ...                  "observation_key": torch.randint(4, (8,))}, [8])
        >>> out = loss(td)
        >>> sorted(out.keys()), bool(out["loss_observation"] > 0)
        (['loss_observation', 'observation_accuracy'], True)
    """

    @dataclass
    class _AcceptedKeys:
        """Input entries.

        Attributes:
            next_state: the encoded state the observation was emitted from. Default ``"next_state"``.
            action: the action taken. Default ``"action"``.
            observation_key: the observation's id. Default ``"observation_key"``.
        """

        next_state: NestedKey = "next_state"
        action: NestedKey = "action"
        observation_key: NestedKey = "observation_key"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    loss_key = "loss_observation"
    metric_keys = ("observation_accuracy",)

    def __init__(self, classifier: ObservationClassifier, *, reduction: str = "mean") -> None:
        super().__init__(reduction=reduction)
        self.classifier = classifier

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        next_state = self._read(tensordict, "next_state")
        action = self._read(tensordict, "action")
        key = self._read(tensordict, "observation_key").long().reshape(action.shape)
        logits = self.classifier(next_state, action)
        per_tuple = torch.nn.functional.cross_entropy(logits.float(), key, reduction="none")
        loss = self._reduce_loss(per_tuple, tensordict)
        accuracy = (logits.argmax(-1) == key).float().mean().detach()
        return TensorDict({self.loss_key: loss, "observation_accuracy": accuracy}, batch_size=[])
