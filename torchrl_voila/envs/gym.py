"""Gymnasium view of the problems: ``gymnasium.make("torchrl_voila/Navigation-v0")``.

For users of other RL stacks. It wraps a single (``batch_size=()``) :class:`POMDPEnv`, so the
dynamics are the same code; observations are NumPy arrays (a ``Dict`` space with ``"task"``
for problems that have episode-level known facts).
"""
from __future__ import annotations

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from torchrl.data import Binary, Bounded, Categorical, Composite, MultiCategorical, TensorSpec

from torchrl_voila.envs.env import POMDPEnv
from torchrl_voila.envs.registry import make_model

__all__ = ["POMDPGymEnv", "register_gymnasium_envs", "GYM_IDS"]

#: gymnasium id -> (problem name, constructor kwargs)
GYM_IDS = {
    "torchrl_voila/Tiger-v0": ("tiger", {}),
    "torchrl_voila/RockSample-7-8-v0": ("rocksample", {"n": 7, "k": 8}),
    "torchrl_voila/RockSample-11-11-v0": ("rocksample", {"n": 11, "k": 11}),
    "torchrl_voila/Navigation-v0": ("navigation", {}),
    "torchrl_voila/MARS-20-20-v0": ("mars", {"n": 20, "m": 20}),
    "torchrl_voila/MARS-50-50-v0": ("mars", {"n": 50, "m": 50}),
    "torchrl_voila/FloorPositioning-v0": ("floor_positioning", {}),
}


def spec_to_space(spec: TensorSpec) -> spaces.Space:
    """Convert the TorchRL specs used by the problems (no batch dims) to a gymnasium space."""
    if isinstance(spec, Composite):
        return spaces.Dict({key: spec_to_space(value) for key, value in spec.items()})
    if isinstance(spec, Binary):
        return spaces.MultiBinary(list(spec.shape))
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
        return spaces.MultiBinary(list(spec.shape))
    dtype = np.dtype(str(spec.dtype).removeprefix("torch."))
    return spaces.Box(info.min, info.max, shape=tuple(spec.shape), dtype=dtype)


class POMDPGymEnv(gymnasium.Env):
    """A registered problem as a ``gymnasium.Env`` (discrete actions, hidden state).

    Examples:
        >>> env = POMDPGymEnv("tiger")
        >>> obs, info = env.reset(seed=0)
        >>> obs, reward, terminated, truncated, info = env.step(0)
        >>> float(reward)
        -1.0
    """

    metadata = {"render_modes": []}

    def __init__(self, problem: str, **problem_kwargs) -> None:
        self.model = make_model(problem, **problem_kwargs)
        self._env = POMDPEnv(self.model, batch_size=())
        self._has_task = len(self.model.task_spec.keys()) > 0
        self.action_space = spaces.Discrete(self.model.num_actions)
        obs_space = spec_to_space(self.model.observation_spec)
        if self._has_task:
            obs_space = spaces.Dict({"observation": obs_space, "task": spec_to_space(self.model.task_spec)})
        self.observation_space = obs_space

    def _obs(self, td):
        observation = td["observation"].cpu().numpy()
        if observation.ndim == 0:  # Discrete spaces hold plain integers
            observation = np.int64(observation)
        if not self._has_task:
            return observation
        return {"observation": observation, "task": {k: v.cpu().numpy() for k, v in td["task"].items()}}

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


def register_gymnasium_envs() -> list[str]:
    """Register every problem of :data:`GYM_IDS` with gymnasium (idempotent); returns the ids."""
    for gym_id, (problem, kwargs) in GYM_IDS.items():
        if gym_id not in gymnasium.registry:
            gymnasium.register(id=gym_id, entry_point=POMDPGymEnv, kwargs={"problem": problem, **kwargs})
    return list(GYM_IDS)
