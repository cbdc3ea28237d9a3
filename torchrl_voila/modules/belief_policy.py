"""``BeliefPolicy``: a TorchRL policy module that owns a particle belief as its state.

A 300K-particle belief carried in the tensordict would be stacked at every step of
``env.rollout`` or a ``Collector`` (GBs per episode). So, like an agent's memory, the belief
lives in the policy (architecture.md 3.3): rows flagged by ``"is_init"`` (TorchRL's
:class:`~torchrl.envs.InitTracker`) are reset to ``model.initial_belief``; every other row is
filtered with the policy's previous action and the new observation; then :meth:`act` picks an
action from the belief. Only light diagnostics (the effective sample size) go into the
tensordict.

Subclasses implement :meth:`act`. VOPP, POMCP and the random planner are all BeliefPolicies.

The belief is keyed on the env's ``"step_count"``: a row that is not an episode start must be
one step on from the row the policy saw last. A policy handed another env's (or another
batch's) tensordicts mid-episode raises instead of filtering that env's observations into this
env's belief. A policy pickles (its generators as state bytes, caches named ``_reuse*`` left
out), so TorchRL's multi-process collectors can take a planner instance under ``spawn``.
"""
from __future__ import annotations

import time

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_voila.envs.model import POMDPModel
from torchrl_voila.envs.picklable import PicklableGenerators
from torchrl_voila.envs.validation import check_model
from torchrl_voila.modules.particle_filter import ParticleFilter

__all__ = ["BeliefPolicy"]


class BeliefPolicy(PicklableGenerators, TensorDictModuleBase):
    """Base class of belief-tracking policies.

    Args:
        model: the POMDP model used to track the belief (and, for planners, to plan).
        num_particles: particles per belief.
        particle_filter: the filter; defaults to ``ParticleFilter(model)``.
        seed: seed of the policy's own generator (filter and action randomness).
        device: where the belief lives; defaults to the model's device.
        observation_key, action_key, is_init_key, task_key: tensordict keys.
        step_count_key: the env's step counter (``POMDPEnv`` writes it), which the belief is
            keyed on; a tensordict without it is not checked.

    Examples:
        >>> import torch
        >>> from torchrl.envs import InitTracker, TransformedEnv
        >>> from torchrl_voila.envs import POMDPEnv
        >>> from torchrl_voila.envs.problems import Tiger
        >>> class AlwaysListen(BeliefPolicy):
        ...     def act(self, belief, tensordict):
        ...         return torch.zeros(belief.batch_size[0], dtype=torch.long), {}
        >>> env = TransformedEnv(POMDPEnv(Tiger(), batch_size=[2], seed=0), InitTracker())
        >>> policy = AlwaysListen(env.model, num_particles=1000)
        >>> td = env.rollout(4, policy=policy)
        >>> policy.belief.batch_size
        torch.Size([2, 1000])
        >>> td["ess"].shape
        torch.Size([2, 4])
    """

    def __init__(
        self,
        model: POMDPModel,
        num_particles: int,
        *,
        particle_filter: ParticleFilter | None = None,
        seed: int | None = 0,
        device=None,
        observation_key="observation",
        action_key="action",
        is_init_key="is_init",
        task_key="task",
        step_count_key="step_count",
        diagnostic_keys: tuple = (),
    ) -> None:
        super().__init__()
        check_model(type(self).__name__, model)
        if not isinstance(num_particles, int) or num_particles < 1:
            raise ValueError(f"num_particles must be a positive int, got {num_particles!r}")
        self.device = torch.device(device) if device is not None else model.device
        self.model = model.to(self.device)
        self.num_particles = num_particles
        self.particle_filter = particle_filter if particle_filter is not None else ParticleFilter(self.model)
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(0 if seed is None else int(seed))
        self.observation_key, self.action_key = observation_key, action_key
        self.is_init_key, self.task_key = is_init_key, task_key
        self.step_count_key = step_count_key
        self._has_task = len(model.task_spec.keys()) > 0
        self.in_keys = [observation_key, is_init_key] + ([task_key] if self._has_task else [])
        self.out_keys = [action_key, "ess", "belief_update_time", *diagnostic_keys]
        self.belief: TensorDict | None = None
        self._previous_action: torch.Tensor | None = None
        self._previous_step: torch.Tensor | None = None  # the step_count each row was at

    #: Caches (a reused search tree) are not pickled: a restored policy rebuilds them.
    _transient_prefixes = ("_reuse",)

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget the belief; the next call initialises every row from the initial belief.

        Call it before handing the policy another env's tensordicts mid-episode (or keep one
        policy per env): otherwise the step-count check raises.
        """
        self.belief = None
        self._previous_action = None
        self._previous_step = None

    def manual_seed(self, seed: int) -> "BeliefPolicy":
        self.generator.manual_seed(int(seed))
        return self

    def _initial(self, rows: int, task: TensorDictBase | None) -> TensorDict:
        if task is None:  # problems without a task: an empty task per row
            task = self.model.sample_task(rows, generator=self.generator)
        return self.model.initial_belief(self.num_particles, task=task.to(self.device), generator=self.generator)

    def update_belief(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Reset rows flagged ``is_init`` and filter the others; returns the ESS ``[B]``."""
        flat = tensordict.reshape(-1) if tensordict.batch_dims else tensordict.unsqueeze(0)
        b = flat.batch_size[0]
        if self.is_init_key not in flat.keys():
            raise KeyError(
                f"{type(self).__name__} needs {self.is_init_key!r} to know when an episode starts: "
                "apply torchrl.envs.InitTracker to the env (torchrl_voila.envs.make does by default)"
            )
        is_init = flat.get(self.is_init_key).reshape(b).bool()
        task = flat.get(self.task_key) if self._has_task else None
        ess = torch.full((b,), float(self.num_particles), device=self.device)
        step = flat.get(self.step_count_key, None)
        step = None if step is None else step.reshape(b).to(self.device)
        self._check_continuation(is_init, step, b)
        self._previous_step = step
        if self.belief is None or self.belief.batch_size[0] != b:
            is_init = torch.ones_like(is_init)
            self.belief = None
        filter_rows = ~is_init
        if filter_rows.any():
            observation = flat.get(self.observation_key)[filter_rows].to(self.device)
            new, row_ess = self.particle_filter.update(
                self.belief[filter_rows], self._previous_action[filter_rows], observation,
                task=task[filter_rows] if task is not None else None, generator=self.generator,
            )
            self.belief[filter_rows] = new
            ess[filter_rows] = row_ess
        if is_init.any():
            fresh = self._initial(int(is_init.sum()), task[is_init] if task is not None else None)
            if self.belief is None:
                self.belief = fresh
            else:
                self.belief[is_init] = fresh
        return ess

    def _check_continuation(self, is_init: torch.Tensor, step: torch.Tensor | None, b: int) -> None:
        """Raise if a continuing row is not the next step of the episode this policy tracks."""
        if self.belief is None or step is None or self._previous_step is None:
            return  # a fresh policy (or one just reset) starts every row anew
        continuing = ~is_init.to(self.device)
        if not bool(continuing.any()):
            return
        name = type(self).__name__
        if self._previous_step.shape[0] != b:
            raise RuntimeError(
                f"{name}: its belief tracks a batch of {self._previous_step.shape[0]} episodes, but a batch of {b} "
                "arrives mid-episode (another env?); call policy.reset() before switching envs, "
                "or use one policy per env"
            )
        stale = continuing & (step != self._previous_step + 1)
        if bool(stale.any()):
            row = int(stale.nonzero()[0, 0])
            raise RuntimeError(
                f"{name}: row {row} arrives at step_count {int(step[row])} after the policy last saw step "
                f"{int(self._previous_step[row])}: these tensordicts come from another env (or the same "
                "step twice), and filtering them would continue another episode's belief; call "
                "policy.reset() before switching envs, or use one policy per env"
            )

    # ------------------------------------------------------------------ acting
    def act(self, belief: TensorDict, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """Return an action ``int64[B]`` for each belief row and a dict of ``[B, ...]`` diagnostics."""
        raise NotImplementedError

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        update_start = time.perf_counter()
        ess = self.update_belief(tensordict)
        # Seconds of the belief update, beside the planner's own "planning_time".
        update_seconds = torch.full(tuple(tensordict.batch_size), time.perf_counter() - update_start)
        tensordict.set("belief_update_time", update_seconds.to(tensordict.device))
        flat = tensordict.reshape(-1) if tensordict.batch_dims else tensordict.unsqueeze(0)
        action, info = self.act(self.belief, flat)
        action = action.to(self.device).long()
        self._previous_action = action
        out_shape = tensordict.batch_size
        tensordict.set(self.action_key, action.reshape(out_shape).to(tensordict.device))
        tensordict.set("ess", ess.reshape(out_shape).to(tensordict.device))
        for key, value in info.items():
            # One tuple argument: ``reshape()`` with no argument fails for an unbatched env.
            tensordict.set(key, value.reshape(tuple(out_shape) + tuple(value.shape[1:])).to(tensordict.device))
        return tensordict
