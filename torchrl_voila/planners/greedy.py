"""``GreedyPlanner``: one-step lookahead on the model's own leaf heuristic, the floor of every table.

For each belief it draws ``num_samples`` particles once and steps *every* action from *every*
one of them (common particles: the action gaps are not drowned in the spread of the
particles), then scores

    ``Q(a) = mean_i [ r(s_i, a) + gamma * (1 - terminated_i) * leaf_value(s'_i) ]``

and plays ``argmax_a Q(a)`` (ties: the lowest action id). It tracks its belief with the same
:class:`~torchrl_voila.modules.ParticleFilter` as every planner, so a tree search over the same
model, heuristic and belief must beat it: anything less means the tree adds nothing to its
heuristic.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase

from torchrl_voila.envs.validation import NonFiniteModelError
from torchrl_voila.modules.belief_policy import BeliefPolicy
from torchrl_voila.planners.vopp.search import take_rows

__all__ = ["GreedyPlanner", "one_step_values"]

#: Default cap on the model steps of one decision: ``num_samples = min(4000, this // |A|)``.
DEFAULT_STEP_BUDGET = 100_000


def one_step_values(
    model, belief: TensorDictBase, num_samples: int | None, *, generator: torch.Generator | None = None
) -> torch.Tensor:
    """``Q(a)`` of a one-step lookahead for every belief row and action: ``[B, |A|]``.

    ``belief`` is a ``[B, P]`` (or ``[P]``) particle TensorDict with key ``"state"``. The same
    ``num_samples`` particles of a row (drawn uniformly with replacement) are stepped with
    every action; ``num_samples=None`` steps every particle once (the exhaustive evaluation
    of the particle belief).

    Examples:
        >>> from torchrl_voila.envs.problems import Tiger
        >>> model = Tiger(seed=0)
        >>> belief = model.initial_belief(1000)
        >>> q = one_step_values(model, belief, 500)
        >>> q.shape, int(q.argmax())              # listening beats opening a door blind
        (torch.Size([1, 3]), 0)
    """
    if belief.batch_dims == 1:
        belief = belief.unsqueeze(0)
    if belief.batch_dims != 2:
        raise ValueError(f"belief must have batch dims [B, P] or [P], got {tuple(belief.batch_size)}")
    if num_samples is not None and (not isinstance(num_samples, int) or num_samples < 1):
        raise ValueError(f"num_samples must be a positive int or None, got {num_samples!r}")
    num_rows, num_particles = belief.batch_size
    if num_particles == 0:
        raise ValueError("empty belief: a row has no particle to look ahead from")
    generator = model.generator if generator is None else generator
    device = belief.device if belief.device is not None else model.device
    num_actions = model.num_actions
    with torch.inference_mode():
        if num_samples is None:
            num_samples = num_particles
            particles = torch.arange(num_particles, device=device).expand(num_rows, num_particles)
        else:
            particles = torch.randint(num_particles, (num_rows, num_samples), device=device, generator=generator)
        particles = particles + (torch.arange(num_rows, device=device) * num_particles).unsqueeze(1)
        # Row-major [B, M, A]: sample i of row b meets every action.
        rows = particles.reshape(-1).repeat_interleave(num_actions)
        state = take_rows(belief.get("state").reshape(num_rows * num_particles), rows)
        action = torch.arange(num_actions, device=device).repeat(num_rows * num_samples)
        nxt = model._step(state, action, generator)
        reward = nxt.get("reward").reshape(-1).double()
        alive = ~nxt.get("terminated").reshape(-1)
        leaf = model._leaf_value(nxt.get("state"), 1, generator).double()
        value = reward + float(model.discount) * torch.where(alive, leaf, torch.zeros_like(leaf))
        if not bool(torch.isfinite(value).all()):
            raise NonFiniteModelError(model, "reward or leaf value", value[~torch.isfinite(value)][0].item())
        return value.reshape(num_rows, num_samples, num_actions).mean(1).clone()


class GreedyPlanner(BeliefPolicy):
    """The one-step-lookahead baseline (see the module docstring) as a belief-tracking policy.

    Args:
        model: the POMDP model.
        num_samples: particles per decision, each stepped with every action (default
            ``min(4000, 100_000 // |A|)``, at least 16).
        num_particles: particles of the tracked belief (default 20,000, VOPP's CPU default).
        seed, **kwargs: see :class:`~torchrl_voila.modules.BeliefPolicy`.

    Writes the diagnostic ``root_value`` (``max_a Q(a)``).

    Examples:
        >>> from torchrl_voila.envs import make
        >>> env = make("tiger", batch_size=[2], seed=0)
        >>> policy = GreedyPlanner(env.model, num_particles=1000, seed=0)
        >>> td = env.rollout(2, policy=policy)
        >>> td["action"][:, 0].tolist()          # listen first at the uniform belief
        [0, 0]
    """

    def __init__(self, model, num_samples: int | None = None, num_particles: int = 20_000, **kwargs) -> None:
        super().__init__(model, num_particles, diagnostic_keys=("root_value",), **kwargs)
        if num_samples is None:
            num_samples = max(16, min(4000, DEFAULT_STEP_BUDGET // model.num_actions))
        if not isinstance(num_samples, int) or num_samples < 1:
            raise ValueError(f"num_samples must be a positive int, got {num_samples!r}")
        self.num_samples = num_samples

    def act(self, belief, tensordict):
        q = one_step_values(self.model, belief, self.num_samples, generator=self.generator)
        value, action = q.max(1)  # max returns the first maximiser: ties go to the lowest id
        return action, {"root_value": value.float()}
