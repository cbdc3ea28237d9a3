"""Gymnasium view of the problems."""
import importlib

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from torchrl_voila.envs.gym import GYM_IDS, POMDPGymEnv, register_gymnasium_envs
from torchrl_voila.envs.registry import _REGISTRY


def _available(problem):
    module = _REGISTRY[problem].split(":")[0]
    try:
        importlib.import_module(module)
    except ModuleNotFoundError:
        return False
    return True


@pytest.mark.parametrize("gym_id", sorted(GYM_IDS))
def test_registered_env_passes_gymnasium_checker(gym_id):
    problem, kwargs = GYM_IDS[gym_id]
    if not _available(problem):
        pytest.skip(f"{problem} not implemented")
    register_gymnasium_envs()
    env = gymnasium.make(gym_id)
    check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
    assert env.observation_space.contains(obs)
    assert np.isfinite(reward)


def test_same_seed_same_trajectory():
    def run(seed):
        env = POMDPGymEnv("tiger")
        env.reset(seed=seed)
        return [env.step(0)[0] for _ in range(20)]

    assert run(1) == run(1)
    assert run(1) != run(2)


def test_step_before_reset_and_bad_action_errors():
    env = POMDPGymEnv("tiger")
    with pytest.raises(RuntimeError, match="reset"):
        env.step(0)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="outside Discrete"):
        env.step(7)
