"""The recurrent SAC objective: TorchRL's :class:`~torchrl.objectives.DiscreteSACLoss` on slices.

The loss runs inside ``torchrl.modules.set_recurrent_mode(True)``, so both LSTMs unroll over
each sampled slice, restarting where ``"is_init"`` is set: ``SliceSampler`` marks every
slice's first step, where the actor restarts from its stored hidden state (and the critic
from zeros). :func:`prepare_slices` gives the ``"next"`` view the same marks, so the actor's
next-step pass restarts at the same places from its stored next-step state.
"""
from __future__ import annotations

from tensordict import TensorDictBase
from torchrl.modules import set_recurrent_mode
from torchrl.objectives import DiscreteSACLoss, SoftUpdate

from torchrl_voila.rl.config import RSACConfig
from torchrl_voila.rl.networks import RecurrentSACNetworks

__all__ = ["make_loss", "prepare_slices", "slice_loss"]


def make_loss(networks: RecurrentSACNetworks, num_actions: int, discount: float,
              config: RSACConfig) -> tuple[DiscreteSACLoss, SoftUpdate]:
    """``DiscreteSACLoss`` (two critics, automatic temperature) and its ``SoftUpdate``.

    The critics are looped over (``deactivate_vmap``) rather than vmapped: TorchRL's LSTM
    has no vmap rule.
    """
    loss = DiscreteSACLoss(
        networks.actor, networks.qvalue, action_space="categorical", num_actions=num_actions,
        num_qvalue_nets=2, loss_function=config.loss_function, alpha_init=config.alpha_init,
        target_entropy_weight=config.target_entropy_weight, deactivate_vmap=True,
    )
    loss.make_value_estimator(gamma=discount)
    updater = SoftUpdate(loss, eps=1.0 - config.tau)
    return loss.to(config.device), updater


def prepare_slices(batch: TensorDictBase) -> TensorDictBase:
    """Copy the slice starts (``"is_init"``) to ``("next", "is_init")`` so both passes split alike."""
    batch.set(("next", "is_init"), batch.get("is_init").clone())
    return batch


def slice_loss(loss: DiscreteSACLoss, batch: TensorDictBase) -> TensorDictBase:
    """The SAC losses of a batch of slices (``prepare_slices`` applied), LSTMs in recurrent mode."""
    with set_recurrent_mode(True):
        return loss(prepare_slices(batch))
