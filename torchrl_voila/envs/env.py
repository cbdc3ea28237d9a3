"""``POMDPEnv``: a TorchRL environment over a :class:`~torchrl_voila.envs.model.POMDPModel`.

The env samples a task and a true state at reset, keeps the state hidden, and steps it with
``model.step`` using the env's own generator. The policy sees ``"observation"`` (a zero
placeholder at reset: a POMDP episode starts without one) and, for problems with
episode-level known facts, ``"task"``. The true state is exposed under ``"state"`` only when
``expose_state=True`` (data collection, evaluation), never by default.

Partial resets follow TorchRL: ``"_reset"`` of shape ``[*batch, 1]`` picks the rows to reset.
"""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_voila.envs.model import POMDPModel
from torchrl_voila.envs.validation import check_device

__all__ = ["POMDPEnv"]


class POMDPEnv(EnvBase):
    """A batched TorchRL env whose dynamics are a generative POMDP model.

    Args:
        model: the problem.
        batch_size: ``()`` or ``(B,)``; each row is an independent episode.
        device: defaults to the model's device (a ValueError names a CUDA device this PyTorch
            build cannot use).
        expose_state: also output the hidden true state under ``"state"`` (off by default:
            a policy must not see it).
        seed: seed of the env's generator (tasks, true states, transitions).

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> from torchrl_voila.envs.problems import Tiger
        >>> env = POMDPEnv(Tiger(), batch_size=[3], seed=0)
        >>> check_env_specs(env)
        >>> td = env.rollout(5)
        >>> td.shape
        torch.Size([3, 5])
        >>> td["next", "reward"].shape
        torch.Size([3, 5, 1])
    """

    batch_locked = True

    def __init__(
        self,
        model: POMDPModel,
        batch_size=(),
        *,
        device=None,
        expose_state: bool = False,
        seed: int | None = None,
    ) -> None:
        if not isinstance(model, POMDPModel):
            raise TypeError(f"POMDPEnv needs a POMDPModel, got {type(model).__name__}")
        batch_size = torch.Size([batch_size] if isinstance(batch_size, int) else batch_size)
        if len(batch_size) > 1:
            raise ValueError(f"POMDPEnv supports batch_size () or (B,), got {tuple(batch_size)}")
        device = model.device if device is None else check_device(device, "POMDPEnv: device")
        model = model.to(device)
        super().__init__(device=device, batch_size=batch_size)
        self.model = model
        self.expose_state = expose_state
        self._generator = torch.Generator(device=device)
        self._generator.manual_seed(0 if seed is None else int(seed))
        self._make_specs()
        self._state: TensorDict | None = None
        self._task: TensorDict | None = None
        self._observation: torch.Tensor | None = None
        self._step_count = torch.zeros(batch_size, dtype=torch.long, device=device)

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        model, batch, device = self.model, self.batch_size, self.device
        obs = {"observation": model.observation_spec.expand(*batch, *model.observation_spec.shape).to(device)}
        obs["step_count"] = Bounded(
            0, model.max_episode_steps, shape=(*batch, 1), dtype=torch.long, device=device
        )
        if len(model.task_spec.keys()):
            obs["task"] = model.task_spec.expand(*batch).to(device)
        if self.expose_state:
            obs["state"] = model.state_spec.expand(*batch).to(device)
        self.observation_spec = Composite(obs, shape=batch, device=device)
        self.action_spec = Categorical(model.num_actions, shape=batch, device=device)
        self.reward_spec = Unbounded(shape=(*batch, 1), device=device)
        self.done_spec = Composite(
            done=Categorical(2, shape=(*batch, 1), dtype=torch.bool, device=device),
            terminated=Categorical(2, shape=(*batch, 1), dtype=torch.bool, device=device),
            truncated=Categorical(2, shape=(*batch, 1), dtype=torch.bool, device=device),
            shape=batch,
            device=device,
        )

    # ------------------------------------------------------------------ accessors
    @property
    def true_state(self) -> TensorDict:
        """The hidden true state of every row (for evaluation and data collection)."""
        if self._state is None:
            raise RuntimeError("POMDPEnv.true_state is undefined before the first reset()")
        return self._state

    @property
    def task(self) -> TensorDict:
        """The current episode's known facts (empty TensorDict for problems without any)."""
        if self._task is None:
            raise RuntimeError("POMDPEnv.task is undefined before the first reset()")
        return self._task

    def _flat(self, td: TensorDictBase) -> TensorDictBase:
        return td.reshape(-1) if self.batch_size else td.unsqueeze(0)

    def _unflat(self, td: TensorDictBase) -> TensorDictBase:
        return td.reshape(self.batch_size) if self.batch_size else td.squeeze(0)

    def _output(self, reward=None, terminated=None, truncated=None) -> TensorDict:
        batch, device = self.batch_size, self.device
        out = {
            "observation": self._observation.clone(),
            "step_count": self._step_count.unsqueeze(-1).clone(),
        }
        if len(self.model.task_spec.keys()):
            out["task"] = self._task.clone()
        if self.expose_state:
            out["state"] = self._state.clone()
        # Distinct tensors per flag: an in-place write to one must not change the other.
        if terminated is None:
            terminated = torch.zeros(*batch, 1, dtype=torch.bool, device=device)
        if truncated is None:
            truncated = torch.zeros(*batch, 1, dtype=torch.bool, device=device)
        out.update(terminated=terminated, truncated=truncated, done=terminated | truncated)
        if reward is not None:
            out["reward"] = reward
        return TensorDict(out, batch_size=batch, device=device)

    # ------------------------------------------------------------------ EnvBase hooks
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDict:
        batch = self.batch_size
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict["_reset"].reshape(batch)
        n_rows = max(1, batch.numel())
        task = self.model.sample_task(n_rows, generator=self._generator)
        state = self.model.initial_belief(1, task=task, generator=self._generator)["state"][:, 0]
        observation = self.model.observation_spec.zero((n_rows,))
        if self._state is None or mask is None:
            self._task, self._state = self._unflat(task), self._unflat(state)
            self._observation = observation.reshape(tuple(batch) + tuple(self.model.observation_spec.shape))
            self._step_count = torch.zeros(batch, dtype=torch.long, device=self.device)
        else:
            # Rows not reset keep their state: TorchRL merges only the reset rows, but the
            # hidden state lives here, so it is updated row-wise here too.
            flat_mask = mask.reshape(-1) if batch else mask.reshape(1)
            for current, fresh in ((self._flat(self._task), task), (self._flat(self._state), state)):
                current[flat_mask] = fresh[flat_mask]
            obs = self._observation.view((n_rows,) + tuple(self.model.observation_spec.shape))
            obs[flat_mask] = observation[flat_mask]
            self._step_count[mask] = 0
        return self._output()

    def _step(self, tensordict: TensorDictBase) -> TensorDict:
        if self._state is None:
            raise RuntimeError(
                f"POMDPEnv({self.model.name}).step() was called before reset(): call env.reset() first "
                "(env.rollout and TorchRL's collectors do)"
            )
        action = tensordict["action"]
        flat = TensorDict(
            {"state": self._flat(self._state), "action": action.reshape(-1)},
            batch_size=[max(1, self.batch_size.numel())],
            device=self.device,
        )
        out = self.model.step(flat, generator=self._generator)["next"]
        self._state = self._unflat(out["state"])
        self._observation = out["observation"].reshape(tuple(self.batch_size) + tuple(self.model.observation_spec.shape))
        self._step_count = self._step_count + 1
        shape = (*self.batch_size, 1)
        # Copies: a model may return a state tensor as its reward or terminal flag (RockSample's
        # "exited"), and a later partial reset writes into the hidden state in place.
        terminated = out["terminated"].reshape(shape).clone()
        truncated = (self._step_count >= self.model.max_episode_steps).reshape(shape) & ~terminated
        return self._output(out["reward"].reshape(shape).float().clone(), terminated, truncated)

    def _set_seed(self, seed: int | None) -> None:
        self._generator.manual_seed(0 if seed is None else int(seed))
