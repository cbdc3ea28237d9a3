"""Fast training-time evaluation: many episodes of a recurrent-SAC actor at once, in one batched env.

The benchmark harness (:func:`torchrl_voila.trainers.evaluation.evaluate`, ``voila bench``)
plays episodes one by one with per-episode seeds, the protocol every planner shares. During
training that is too slow to run often, so :func:`evaluate_actor` plays ``episodes`` episodes
side by side (one env of batch ``episodes``, one seed), each until it ends or reaches the
problem's episode length, with the same return (``sum_t gamma^t r_t``) and success definitions.
"""
from __future__ import annotations

import math

import torch

from torchrl.envs.utils import step_mdp

from torchrl_voila.envs.registry import make
from torchrl_voila.rl.policy import RSACPlanner

__all__ = ["evaluate_actor"]


def evaluate_actor(problem: str, actor, *, episodes: int, seed: int, problem_kwargs: dict | None = None,
                   device=None, deterministic: bool = True, encoder=None) -> dict:
    """Mean discounted return (with its 95 % CI), success rate and steps of ``episodes`` episodes.

    The caller's RNG is left as it was. ``encoder``: the frozen image encoder the actor's
    inputs pass through (:class:`~torchrl_voila.rl.RSACPlanner`'s).

    Examples:
        >>> from torchrl_voila.envs import make_model
        >>> from torchrl_voila.rl import RSACConfig, make_networks
        >>> model = make_model("tiger", max_episode_steps=5)
        >>> actor = make_networks(model.observation_spec, model.action_spec, RSACConfig(hidden_dim=8, mlp_cells=8)).actor
        >>> result = evaluate_actor("tiger", actor, episodes=4, seed=0, problem_kwargs={"max_episode_steps": 5})
        >>> result["episodes"], result["mean_steps"]
        (4, 5.0)
    """
    env = make(problem, batch_size=[episodes], seed=seed, device=device, **(problem_kwargs or {}))
    model = env.model
    policy = RSACPlanner(model, actor=actor, encoder=encoder, deterministic=deterministic)
    alive = torch.ones(episodes, dtype=torch.bool, device=env.device)
    returns = torch.zeros(episodes, dtype=torch.float64, device=env.device)
    steps = torch.zeros(episodes, dtype=torch.long, device=env.device)
    success = torch.zeros(episodes, dtype=torch.bool, device=env.device)
    with torch.random.fork_rng(devices=[]), torch.no_grad():
        torch.manual_seed(seed)
        td = env.reset()
        for t in range(model.max_episode_steps):
            td = env.step(policy(td))
            reward = td.get(("next", "reward")).reshape(episodes).double()
            terminated = td.get(("next", "terminated")).reshape(episodes)
            returns += torch.where(alive, model.discount ** t * reward, 0.0)
            steps += alive.long()
            success |= alive & terminated & model.is_success(env.true_state).reshape(episodes)
            alive &= ~td.get(("next", "done")).reshape(episodes)
            if not bool(alive.any()):
                break
            td = step_mdp(td)  # finished rows step on unseen; their results are already counted
    values = returns.cpu()
    ci = 1.96 * float(values.std()) / math.sqrt(episodes) if episodes > 1 else 0.0
    return {"episodes": episodes, "mean_return": float(values.mean()), "ci95_return": ci,
            "success_rate": float(success.double().mean()), "mean_steps": float(steps.double().mean())}
