"""Tiger (Kaelbling, Littman & Cassandra, 1998): the smallest classic POMDP.

benchmarks.md section 4a: the tiger is behind the left (0) or right (1) door; LISTEN (0)
costs -1 and hears the correct side w.p. 0.85; OPEN_LEFT (1) / OPEN_RIGHT (2) pay -100 at
the tiger's door and +10 at the other, then the tiger is placed uniformly anew (not terminal)
and the observation is uniform. Discount 0.95; optimal value 19.37 from the uniform belief.
"""
from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.data import Categorical, Composite

from torchrl_voila.envs.model import POMDPModel
from torchrl_voila.envs.validation import check_discount, check_number, check_probability

__all__ = ["Tiger"]

LISTEN, OPEN_LEFT, OPEN_RIGHT = 0, 1, 2


class Tiger(POMDPModel):
    """The Tiger problem.

    Args:
        listen_accuracy: probability that LISTEN hears the tiger's true side.
        discount: discount factor.
        max_episode_steps: truncation length.

    Examples:
        >>> model = Tiger(seed=0)
        >>> td = model.initial_belief(100_000)
        >>> td["action"] = torch.zeros(100_000, dtype=torch.long)
        >>> out = model.step(td)
        >>> acc = (out["next", "observation"] == td["state", "tiger"]).float().mean()
        >>> bool(abs(acc - 0.85) < 0.01)
        True
    """

    def __init__(
        self,
        listen_accuracy: float = 0.85,
        discount: float = 0.95,
        max_episode_steps: int = 100,
        *,
        device="cpu",
        seed: int | None = 0,
    ) -> None:
        super().__init__(device=device, seed=seed)
        self.listen_accuracy = check_probability("Tiger", "listen_accuracy", listen_accuracy)
        self.discount = check_discount("Tiger", discount)
        self.max_episode_steps = check_number("Tiger", "max_episode_steps", max_episode_steps, low=1, integer=True)
        self.state_spec = Composite(tiger=Categorical(2, shape=(), device=self.device), device=self.device)
        self.action_spec = Categorical(3, shape=(), device=self.device)
        self.observation_spec = Categorical(2, shape=(), device=self.device)

    def _initial_belief(self, n, task, generator):
        tiger = torch.randint(2, (n,), generator=generator, device=self.device)
        return TensorDict({"tiger": tiger}, batch_size=[n], device=self.device)

    def _step(self, state, action, generator):
        tiger = state["tiger"]
        n = tiger.shape[0]
        opened = action != LISTEN
        u = torch.rand(2, n, generator=generator, device=self.device)
        next_tiger = torch.where(opened, (u[0] < 0.5).long(), tiger)
        heard_correct = u[1] < self.listen_accuracy
        listen_obs = torch.where(heard_correct, next_tiger, 1 - next_tiger)
        observation = torch.where(opened, (u[1] < 0.5).long(), listen_obs)
        next_state = TensorDict({"tiger": next_tiger}, batch_size=[n], device=self.device)
        reward, terminated = self.reward_and_termination(state, action, next_state)
        return TensorDict(
            {
                "state": next_state,
                "observation": observation,
                "reward": reward,
                "terminated": terminated,
            },
            batch_size=[n],
            device=self.device,
        )

    def reward_and_termination(self, state, action, next_state):
        """-1 for LISTEN, -100 for opening the tiger's door, +10 for the other one: a function
        of ``(state, action)``. Never terminal (opening a door resets the tiger instead)."""
        tiger = state["tiger"]
        opened = action != LISTEN
        opened_tiger_door = (action == OPEN_LEFT) & (tiger == 0) | (action == OPEN_RIGHT) & (tiger == 1)
        reward = torch.where(
            opened, torch.where(opened_tiger_door, -100.0, 10.0), torch.full_like(tiger, -1, dtype=torch.float32)
        ).float()
        return reward, torch.zeros_like(opened)

    def _observation_log_prob(self, next_state, action, observation):
        correct = observation == next_state["tiger"]
        p_listen = torch.where(
            correct,
            torch.tensor(self.listen_accuracy, device=self.device),
            torch.tensor(1.0 - self.listen_accuracy, device=self.device),
        )
        p = torch.where(action == LISTEN, p_listen, torch.full_like(p_listen, 0.5))
        return p.log()

    def _observation_key(self, observation):
        return observation.long()

    @property
    def num_observation_keys(self) -> int:
        return 2

    def _leaf_value(self, state, depth, generator):
        # Value of never acting again (listening forever costs -1/(1-gamma)) would be too
        # pessimistic; 0 is a neutral leaf estimate for this tiny problem.
        return torch.zeros(state.batch_size[0], device=self.device)
