"""``RandomPlanner``: uniform random actions, with the same belief tracking as every planner.

The floor of every benchmark table and the belief-tracking random policy of the tests.
"""
from __future__ import annotations

import torch

from torchrl_voila.modules.belief_policy import BeliefPolicy

__all__ = ["RandomPlanner"]


class RandomPlanner(BeliefPolicy):
    """Uniform random actions; tracks a particle belief like the real planners.

    Args:
        model: the POMDP model.
        num_particles: particles of the tracked belief (default 1,000).
        seed: seed of the policy generator.

    Examples:
        >>> from torchrl_voila.envs import make
        >>> env = make("tiger", batch_size=[2], seed=0)
        >>> policy = RandomPlanner(env.model, seed=0)
        >>> env.rollout(3, policy=policy)["action"].shape
        torch.Size([2, 3])
    """

    def __init__(self, model, num_particles: int = 1000, **kwargs) -> None:
        super().__init__(model, num_particles, **kwargs)

    def act(self, belief, tensordict):
        b = belief.batch_size[0]
        action = torch.randint(self.model.num_actions, (b,), generator=self.generator, device=self.device)
        return action, {}
