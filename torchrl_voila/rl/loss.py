"""The recurrent SAC objective: TorchRL's :class:`~torchrl.objectives.DiscreteSACLoss` on slices.

The loss runs inside ``torchrl.modules.set_recurrent_mode(True)``, so both LSTMs unroll over
each sampled slice, restarting where ``"is_init"`` is set: ``SliceSampler`` marks every
slice's first step, where the actor restarts from its stored hidden state and the critic from
zeros (the collector runs only the actor).

One piece is changed: the TD target. ``DiscreteSACLoss`` evaluates the next-step values on a
second pass over the ``("next", ...)`` view, which starts a slice's recurrent state from the
*stored* next-step state; the critic's is never stored, so that pass would start from zeros
at step 1, and every target would be computed from a history missing the slice's first step,
a history the critic is never trained on. :class:`RecurrentDiscreteSACLoss` instead unrolls
the actor and the target critics once over each slice extended by its last next step
(``[x_0 .. x_{n-1}, x'_{n-1}]``): the next-step values of step ``t`` are their outputs at
``t + 1``, from the same history the current-step pass sees.

Burn-in (``RSACConfig.burn_in``, R2D2's): a slice that starts inside an episode is sampled
with ``burn_in`` extra steps in front; every network unrolls over them, and
:func:`trained_steps` marks which steps the losses count (TorchRL's loss masks,
``LossModule.loss_mask_key``). TorchRL's ``BurnInTransform`` is not used: it burns in each
module with the module's own parameters and hands one state on, while ``DiscreteSACLoss``
runs one critic module under four parameter sets (two critics, two targets), each of which
needs its own memory; here each computes it, from the same steps.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.modules import LSTMModule, set_recurrent_mode
from torchrl.objectives import DiscreteSACLoss, SoftUpdate

from torchrl_voila.rl.config import RSACConfig
from torchrl_voila.rl.networks import LAST_ACTION_KEY, NO_ACTION, RecurrentSACNetworks

__all__ = ["RecurrentDiscreteSACLoss", "TRAINED_KEY", "extend_slices", "make_loss", "slice_loss", "trained_steps"]

#: The loss-mask entry :func:`slice_loss` writes when there is a burn-in (``loss.loss_mask_key``).
TRAINED_KEY = "rsac_trained"


def trained_steps(batch: TensorDictBase, burn_in: int) -> torch.Tensor:
    """Which steps of a batch of slices the losses count: all but a burn-in of slices that start mid-episode.

    A slice whose first step starts an episode (its previous action is ``NO_ACTION``) sees its
    whole history, so every step counts; in any other slice the first ``burn_in`` steps only
    warm the LSTMs up.

    Args:
        batch: slices, each starting where ``"is_init"`` is set (``SliceSampler``); flat
            ``[n]`` or ``[slices, steps]``.
        burn_in: steps at the start of a mid-episode slice that are not trained on.

    Returns:
        A bool tensor of ``batch``'s shape plus a trailing 1 (like ``"is_init"``).

    Examples:
        >>> from tensordict import TensorDict
        >>> batch = TensorDict({"is_init": torch.tensor([1, 0, 0, 1, 0, 0, 0]).bool().unsqueeze(-1),
        ...                     "last_action": torch.tensor([-1, 0, 2, 0, 1, 1, 2])}, [7])
        >>> trained_steps(batch, burn_in=2).squeeze(-1).long().tolist()  # episode start; mid-episode
        [1, 1, 1, 0, 0, 1, 1]
    """
    starts = batch.get("is_init").reshape(-1)
    if starts.numel() == 0 or not bool(starts[0]):
        raise ValueError("trained_steps needs slices whose first step is marked is_init, as SliceSampler marks them")
    index = torch.arange(starts.numel(), device=starts.device)
    start_of = torch.where(starts, index, torch.zeros_like(index)).cummax(0).values  # each step's slice start
    fresh = batch.get(LAST_ACTION_KEY).reshape(-1)[start_of] == NO_ACTION
    return (fresh | (index - start_of >= burn_in)).reshape(*batch.batch_size, 1)


def extend_slices(batch: TensorDictBase, keys, memory_keys) -> tuple[TensorDictBase, torch.Tensor]:
    """Each slice of a flat batch followed by its last step's next step, and where step ``t``'s next step is.

    Args:
        batch: a flat batch of slices, each starting where ``"is_init"`` is set (``SliceSampler``).
        keys: the entries the networks read (observation, previous action, ``"is_init"``, states).
        memory_keys: the recurrent-state entries among ``keys``: taken at slice starts only, so
            an appended step copies them from its slice's last step (never read there).

    Returns:
        ``(extended, next_index)``: ``extended`` has one more step per slice (not marked
        ``"is_init"``); ``extended[next_index[t]]`` is step ``t``'s next step.

    Examples:
        >>> from tensordict import TensorDict
        >>> batch = TensorDict({"observation": torch.tensor([0, 1, 2, 5, 6]),
        ...                     "is_init": torch.tensor([True, False, False, True, False]).unsqueeze(-1),
        ...                     "next": {"observation": torch.tensor([1, 2, 3, 6, 7])}}, [5])
        >>> extended, next_index = extend_slices(batch, ["observation", "is_init"], [])
        >>> extended["observation"].tolist(), extended["is_init"].squeeze(-1).long().tolist()
        ([0, 1, 2, 3, 5, 6, 7], [1, 0, 0, 0, 1, 0, 0])
        >>> extended["observation"][next_index].tolist()
        [1, 2, 3, 6, 7]
    """
    starts = batch.get("is_init").reshape(-1)
    if starts.numel() == 0 or not bool(starts[0]):
        raise ValueError("extend_slices needs a flat batch whose first step starts a slice (is_init set), "
                         "as SliceSampler marks them")
    n = starts.numel()
    slice_id = starts.long().cumsum(0) - 1
    ends = torch.cat([starts[1:], starts.new_ones(1)]).nonzero().squeeze(-1)
    current = batch.select(*keys)
    appended = current[ends].clone()
    following = batch.get("next")
    for key in keys:
        if key != "is_init" and key not in memory_keys:
            appended.set(key, following.get(key)[ends])
    appended.set("is_init", torch.zeros_like(appended.get("is_init")))
    position = torch.arange(n, device=starts.device) + slice_id  # where step t goes in the extended batch
    appended_position = ends + torch.arange(ends.numel(), device=starts.device) + 1
    order = torch.cat([position, appended_position]).argsort()
    return torch.cat([current, appended])[order], position + 1


class RecurrentDiscreteSACLoss(DiscreteSACLoss):
    """``DiscreteSACLoss`` whose TD target unrolls the networks over each slice plus one step.

    Everything but ``_compute_target`` is TorchRL's. The target of step ``t`` is
    ``r_t + gamma (1 - terminated) sum_a pi(a | h_{t+1}) (min_i Q'_i(h_{t+1}, a) - alpha log pi(a | h_{t+1}))``
    with ``h_{t+1}`` the history from the slice's start through step ``t + 1``, the same
    history (and starting state) the current-step pass gives step ``t + 1``
    (:func:`extend_slices`). Call it in recurrent mode on a flat batch of slices.
    """

    def _compute_target(self, tensordict: TensorDictBase) -> torch.Tensor:
        lstms = [m for net in (self.actor_network, self.qvalue_network) for m in net.modules()
                 if isinstance(m, LSTMModule)]
        memory_keys = {key for lstm in lstms for key in lstm.in_keys[1:3]}
        keys = list(dict.fromkeys([*self.actor_network.in_keys, *self.qvalue_network.in_keys]))
        with torch.no_grad():
            if tensordict.ndim == 2:  # [slices, steps], one slice a row: append each row's last next step
                appended = tensordict.get("next")[:, -1:].select(*keys, strict=False)
                appended.update(tensordict[:, -1:].select(*memory_keys))
                appended.set("is_init", torch.zeros_like(tensordict.get("is_init")[:, -1:]))
                extended = torch.cat([tensordict.select(*keys), appended], 1)
                next_index = (slice(None), slice(1, None))
            else:
                tensordict = tensordict.reshape(-1)
                extended, next_steps = extend_slices(tensordict, keys, memory_keys)
                next_index = (next_steps,)
            with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
                probs = self.actor_network.get_dist(extended.clone(False)).probs[next_index]
            log_probs = torch.log(torch.where(probs == 0, 1e-8, probs))
            values = self._vmap_qnetworkN0(extended, self.target_qvalue_network_params)
            next_q = values.get(self.tensor_keys.action_value)[(slice(None), *next_index)]
            next_value = (probs * (next_q.min(0)[0] - self._alpha * log_probs)).sum(-1, keepdim=True)
            tensordict = tensordict.clone(False)
            tensordict.set(("next", self.value_estimator.tensor_keys.value), next_value)
            return self.value_estimator.value_estimate(tensordict).squeeze(-1)


def make_loss(networks: RecurrentSACNetworks, num_actions: int, discount: float,
              config: RSACConfig) -> tuple[RecurrentDiscreteSACLoss, SoftUpdate]:
    """:class:`RecurrentDiscreteSACLoss` (two critics, automatic temperature) and its ``SoftUpdate``.

    The critics are looped over (``deactivate_vmap``) rather than vmapped: TorchRL's LSTM
    has no vmap rule.
    """
    loss = RecurrentDiscreteSACLoss(
        networks.actor, networks.qvalue, action_space="categorical", num_actions=num_actions,
        num_qvalue_nets=2, loss_function=config.loss_function, alpha_init=config.alpha_init,
        target_entropy_weight=config.target_entropy_weight, deactivate_vmap=True,
    )
    loss.make_value_estimator(gamma=discount)
    loss.loss_mask_key = TRAINED_KEY  # written by slice_loss when there is a burn-in; nothing else masks
    updater = SoftUpdate(loss, eps=1.0 - config.tau)
    return loss.to(config.device), updater


def slice_loss(loss: DiscreteSACLoss, batch: TensorDictBase, slice_len: int | None = None,
               burn_in: int = 0) -> TensorDictBase:
    """The SAC losses of a flat batch of slices (``SliceSampler``'s), LSTMs in recurrent mode.

    When every slice is ``slice_len`` steps long (burn-in included), the batch is unrolled as
    ``[slices, slice_len]`` (one ``nn.LSTM`` call per pass instead of splitting and padding a
    flat sequence). With ``burn_in > 0`` the losses average over :func:`trained_steps` only
    (the loss must come from :func:`make_loss`, which reads that mask).
    """
    if burn_in:
        if loss.loss_mask_key != TRAINED_KEY:
            raise ValueError(f"slice_loss(burn_in={burn_in}) needs a loss that reads the mask {TRAINED_KEY!r} "
                             "(make_loss sets loss.loss_mask_key)")
        batch = batch.clone(False)
        batch.set(TRAINED_KEY, trained_steps(batch, burn_in))
    if slice_len is not None and batch.numel() % slice_len == 0:
        starts = batch.get("is_init").reshape(-1, slice_len)
        if bool(starts[:, 0].all()) and not bool(starts[:, 1:].any()):
            batch = batch.reshape(-1, slice_len)
    with set_recurrent_mode(True):
        return loss(batch)
