"""Gymnasium view of the problems: ``gymnasium.make("torchrl_voila/Navigation-v0")``.

For users of other RL stacks. It wraps a single (``batch_size=()``) :class:`POMDPEnv`, so the
dynamics are the same code; observations are NumPy arrays (a ``Dict`` space with ``"task"``
for problems that have episode-level known facts). The ids are registered when
``torchrl_voila`` is imported, and TorchRL's own ``GymEnv`` wraps each of them:

Examples:
    >>> import gymnasium
    >>> import torchrl_voila  # registers the ids
    >>> env = gymnasium.make("torchrl_voila/Tiger-v0")
    >>> obs, info = env.reset(seed=0)
    >>> env.observation_space, env.action_space
    (Discrete(2), Discrete(3))
    >>> from torchrl.envs import GymEnv
    >>> GymEnv("torchrl_voila/Navigation-v0").rollout(3)["observation"].shape
    torch.Size([3, 8])
"""
from __future__ import annotations

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from torchrl.data import Binary, Bounded, Categorical, Composite, MultiCategorical, TensorSpec

from torchrl_voila._gymnasium import GYM_IDS, register_gymnasium_envs
from torchrl_voila.envs.env import POMDPEnv
from torchrl_voila.envs.registry import make_model

__all__ = ["POMDPGymEnv", "register_gymnasium_envs", "GYM_IDS"]

def spec_to_space(spec: TensorSpec) -> spaces.Space:
    """Convert the TorchRL specs used by the problems (no batch dims) to a gymnasium space."""
    if isinstance(spec, Composite):
        return spaces.Dict({key: spec_to_space(value) for key, value in spec.items()})
    if isinstance(spec, Binary):
        return _multi_binary(spec.shape)
    if isinstance(spec, MultiCategorical):
        return spaces.MultiDiscrete(spec.nvec.cpu().numpy())
    if isinstance(spec, Categorical):
        n = int(spec.space.n)
        return spaces.Discrete(n) if spec.shape == () else spaces.MultiDiscrete(np.full(tuple(spec.shape), n))
    if isinstance(spec, Bounded) and spec.dtype.is_floating_point:
        return spaces.Box(spec.space.low.cpu().numpy(), spec.space.high.cpu().numpy(), dtype=np.float32)
    if spec.dtype.is_floating_point:
        return spaces.Box(-np.inf, np.inf, shape=tuple(spec.shape), dtype=np.float32)
    info = torch.iinfo(spec.dtype) if spec.dtype != torch.bool else None
    if info is None:
        return _multi_binary(spec.shape)
    dtype = np.dtype(str(spec.dtype).removeprefix("torch."))
    return spaces.Box(info.min, info.max, shape=tuple(spec.shape), dtype=dtype)


def _multi_binary(shape: torch.Size) -> spaces.Space:
    """A binary spec as a space TorchRL's ``GymEnv`` can read back.

    ``MultiBinary`` with an int for one dim (TorchRL reads ``MultiBinary([8]).n`` as a list and
    fails); a 0/1 ``int8`` ``Box`` for more (TorchRL cannot convert ``MultiBinary((13, 13))``).
    """
    if len(shape) == 1:
        return spaces.MultiBinary(int(shape[0]))
    return spaces.Box(0, 1, shape=tuple(int(d) for d in shape), dtype=np.int8)


def _to_space(value, space: spaces.Space):
    """A tensor (or TensorDict) as the NumPy value ``space`` holds (dtype cast, plain ints)."""
    if isinstance(space, spaces.Dict):
        return {key: _to_space(value[key], sub) for key, sub in space.spaces.items()}
    array = value.cpu().numpy()
    if isinstance(space, spaces.Discrete):
        return np.int64(array)
    return array.astype(space.dtype, copy=False)


class POMDPGymEnv(gymnasium.Env):
    """A registered problem as a ``gymnasium.Env`` (discrete actions, hidden state).

    Args:
        problem: a registered problem name.
        device: where the dynamics run (default the problem's, CPU); observations are NumPy
            arrays either way. A ValueError names a CUDA device this PyTorch build cannot use.
        **problem_kwargs: the problem's constructor arguments.

    Examples:
        >>> env = POMDPGymEnv("tiger")
        >>> obs, info = env.reset(seed=0)
        >>> obs, reward, terminated, truncated, info = env.step(0)
        >>> float(reward)
        -1.0
    """

    metadata = {"render_modes": []}

    def __init__(self, problem: str, *, device=None, **problem_kwargs) -> None:
        if device is not None:
            problem_kwargs["device"] = device
        self.model = make_model(problem, **problem_kwargs)
        self._env = POMDPEnv(self.model, batch_size=())
        self._has_task = len(self.model.task_spec.keys()) > 0
        self.action_space = spaces.Discrete(self.model.num_actions)
        obs_space = spec_to_space(self.model.observation_spec)
        if self._has_task:
            obs_space = spaces.Dict({"observation": obs_space, "task": spec_to_space(self.model.task_spec)})
        self.observation_space = obs_space

    def _obs(self, td):
        return _to_space(td if self._has_task else td["observation"], self.observation_space)

    def reset(self, *, seed: int | None = None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self._env.set_seed(seed)
        td = self._env.reset()
        return self._obs(td), {}

    def step(self, action):
        if not self.action_space.contains(int(action)):
            raise ValueError(f"action {action!r} is outside Discrete({self.model.num_actions})")
        if self._env._state is None:
            raise RuntimeError("call reset() before step()")
        td = self._env.step(
            self._env.full_action_spec.zero().set("action", torch.as_tensor(int(action), device=self._env.device))
        )["next"]
        return (
            self._obs(td),
            float(td["reward"].item()),
            bool(td["terminated"].item()),
            bool(td["truncated"].item()),
            {},
        )
