"""FloorPositioning: does a particle filter invent evidence about the floor?

The robot walks a corridor (random east / west / stay steps at ``y`` in ``[0.15, 0.35]`` of
its floor, away from the stub rows) where the two floors give the same readings, so the exact
posterior of the floor stays near 0.5. A filter whose model tells the floors apart where the
real sensor cannot (a learned likelihood's spurious evidence, or a learned transition that
moves the floors' particles differently) drifts to one floor; once the true floor has no
particle left, no later observation can bring it back. This was the failure of the learned
model in docs/results.md, and the figure here is how often it happens.

Usage::

    python benchmarks/floor_belief_drift.py --run RUN            # learned model of `voila train`
    python benchmarks/floor_belief_drift.py --run exact          # the true model, for reference
    python benchmarks/floor_belief_drift.py --run RUN --parts exact-transition   # learned likelihood only

Prints, after ``--steps`` corridor steps over ``--runs`` runs (half of them on each floor):
the mean probability of the true floor, how many runs fell below 0.1 and 0.01, and the mean
absolute log-odds (the true model's figure is the resampling noise).
"""
from __future__ import annotations

import argparse

import torch
from tensordict import TensorDict

from torchrl_voila.envs import LearnedPOMDPModel, make_model
from torchrl_voila.envs.model import POMDPModel
from torchrl_voila.modules import ParticleFilter

_PARTS = ("learned", "exact-transition", "exact-likelihood")


class _Hybrid(POMDPModel):
    """One model's dynamics with another's likelihood (which part of a learned model drifts)."""

    def __init__(self, dynamics: POMDPModel, likelihood: POMDPModel) -> None:
        super().__init__(device=dynamics.device, seed=0)
        self.dynamics, self.likelihood = dynamics, likelihood
        for name in ("state_spec", "action_spec", "observation_spec", "task_spec", "discount",
                     "max_episode_steps", "rollout_depth"):
            setattr(self, name, getattr(dynamics, name))

    def _sample_task(self, n, generator):
        return self.dynamics._sample_task(n, generator)

    def _initial_belief(self, n, task, generator):
        return self.dynamics._initial_belief(n, task, generator)

    def _step(self, state, action, generator):
        return self.dynamics._step(state, action, generator)

    def _observation_log_prob(self, next_state, action, observation):
        return self.likelihood._observation_log_prob(next_state, action, observation)

    def _rejuvenate(self, belief, action, observation, prior, generator):
        return self.dynamics._rejuvenate(belief, action, observation, prior, generator)


def belief_drift(model: POMDPModel, *, runs: int = 20, steps: int = 20, particles: int = 4000, seed: int = 0) -> dict:
    """Probability the filter gives the true floor after ``steps`` corridor steps, per run."""
    truth = make_model("floor_positioning")
    pf = ParticleFilter(model)
    gen = torch.Generator().manual_seed(seed)
    actions = torch.tensor([0, 4, 8])  # east, west, stay: the readings never separate the floors
    final = []
    for k in range(runs):
        floor = k % 2
        x = 0.8 + 0.4 * torch.rand((), generator=gen)
        y = 0.15 + 0.2 * torch.rand((), generator=gen) + 0.5 * floor
        state = TensorDict({"position": torch.stack([x, y]).unsqueeze(0)}, [1])
        belief = model.initial_belief(particles, generator=gen).unsqueeze(0)
        for _ in range(steps):
            action = actions[torch.randint(3, (1,), generator=gen)]  # [1]: one row
            nxt = truth.step(TensorDict({"state": state, "action": action}, [1]), generator=gen)["next"]
            state = nxt["state"]
            belief, _ = pf.update(belief, action, nxt["observation"], generator=gen)
        top = (belief["state", "position"][0, :, 1] > 0.5).double().mean()
        final.append(float(top if floor == 1 else 1 - top))
    p = torch.tensor(final, dtype=torch.float64)
    clipped = p.clamp(1e-4, 1 - 1e-4)
    return {
        "runs": runs,
        "steps": steps,
        "particles": particles,
        "mean_true_floor_probability": round(float(p.mean()), 3),
        "runs_below_0.1": int((p < 0.1).sum()),
        "runs_below_0.01": int((p < 0.01).sum()),
        "mean_abs_log_odds": round(float((clipped / (1 - clipped)).log().abs().mean()), 3),
    }


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", required=True, help="run folder of `voila train`, a learned_model.pt, or 'exact'")
    parser.add_argument("--parts", default="learned", choices=_PARTS,
                        help="with a learned model: all of it, or with the exact transition / likelihood")
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--particles", type=int, default=4000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", default=None, help="also write the figures to this file")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.run == "exact":
        model = make_model("floor_positioning")
    else:
        path = args.run if args.run.endswith(".pt") else f"{args.run}/learned_model.pt"
        learned = LearnedPOMDPModel.load(path)
        exact = make_model("floor_positioning")
        model = {"learned": learned, "exact-transition": _Hybrid(exact, learned),
                 "exact-likelihood": _Hybrid(learned, exact)}[args.parts]
    out = {"model": args.run, "parts": args.parts if args.run != "exact" else "exact"}
    out.update(belief_drift(model, runs=args.runs, steps=args.steps, particles=args.particles, seed=args.seed))
    for key, value in out.items():
        print(f"{key:30s} {value}")
    if args.json:
        from torchrl_voila.data.atomic import atomic_write_json

        atomic_write_json(args.json, out)
    return out


if __name__ == "__main__":
    main()
