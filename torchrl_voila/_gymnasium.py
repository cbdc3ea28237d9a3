"""The gymnasium ids of the problems, registered when ``torchrl_voila`` is imported.

Kept apart from :mod:`torchrl_voila.envs.gym` so that registering imports only gymnasium
(entry points are import strings): ``import torchrl_voila`` stays light, and
``gymnasium.make("torchrl_voila/Navigation-v0")`` works after it. Gymnasium 1.x loads no
plugin entry points, so importing the package is what registers the ids.
"""
from __future__ import annotations

__all__ = ["GYM_IDS", "register_gymnasium_envs"]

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


def register_gymnasium_envs() -> list[str]:
    """Register every problem of :data:`GYM_IDS` with gymnasium (idempotent); returns the ids."""
    import gymnasium

    for gym_id, (problem, kwargs) in GYM_IDS.items():
        if gym_id not in gymnasium.registry:
            gymnasium.register(
                id=gym_id, entry_point="torchrl_voila.envs.gym:POMDPGymEnv", kwargs={"problem": problem, **kwargs}
            )
    return list(GYM_IDS)
