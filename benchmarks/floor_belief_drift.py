"""FloorPositioning: does a particle filter invent evidence about the floor?

The robot walks a corridor (random east / west / stay steps, or with ``--walk sweep`` out along
it and back, across a stub column as the planner's episodes do; at ``y`` in ``[0.15, 0.35]`` of
its floor, away from the stub rows; ``--walk wall`` is another test, see ``belief_drift``) where the two floors give the same readings, so the exact
posterior of the floor stays near 0.5. A filter whose model tells the floors apart where the
real sensor cannot (a learned likelihood's spurious evidence, or a learned transition that
moves the floors' particles differently) drifts to one floor; once the true floor has no
particle left, no later observation can bring it back. This was the failure of the learned
model in docs/results.md, and the figure here is how often it happens.

Usage::

    python benchmarks/floor_belief_drift.py --run RUN            # learned model of `voila train`
    python benchmarks/floor_belief_drift.py --run exact          # the true model, for reference
    python benchmarks/floor_belief_drift.py --run RUN --parts exact-transition   # learned likelihood only
    python benchmarks/floor_belief_drift.py --run RUN --walk sweep --steps 24    # out along the corridor and back
    python benchmarks/floor_belief_drift.py --run RUN --walk wall                # pushing into the middle wall
    python benchmarks/floor_belief_drift.py --run RUN --likelihood-exponent 1    # the likelihood untempered

Prints, after ``--steps`` corridor steps over ``--runs`` runs (half of them on each floor):
the mean probability of the true floor, how many runs fell below 0.1 and 0.01, and the mean
absolute log-odds (the true model's figure is the resampling noise).
"""
from __future__ import annotations

import argparse

import torch
from tensordict import TensorDict

from torchrl_voila.envs import LearnedPOMDPModel, make_model
from torchrl_voila.envs.learned import INFERENCE_OPTIONS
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


_EAST, _WEST, _STAY = 0, 4, 8
_INTO_WALL = {1: (5, 6, 7), 0: (1, 2, 3)}  # from the top floor: south-west, south, south-east
WALKS = ("random", "sweep", "wall")


def _walk_actions(walk: str, run: int, steps: int, gen: torch.Generator):
    """The run's actions: random east / west / stay, a sweep out along the corridor and back,
    or pushes into the middle wall (``"wall"``).

    A sweep (east first on even pairs of runs, west first on odd ones) goes ``steps // 2``
    moves of 0.05 out and as many back, so from a start in ``x`` in ``[0.8, 1.2]`` it stays
    clear of the goals for ``steps`` up to 24. It crosses the stub columns at x = 0.4 or
    x = 1.2 in rows where they read nothing, as the planner's episodes do.
    """
    for t in range(steps):
        if walk == "random":  # drawn step by step, between the true model's draws
            yield torch.tensor([_EAST, _WEST, _STAY])[torch.randint(3, (1,), generator=gen)]
        elif walk == "wall":
            yield torch.tensor([_INTO_WALL[run % 2][t % 3]])
        else:
            out_move, back_move = (_EAST, _WEST) if (run // 2) % 2 == 0 else (_WEST, _EAST)
            yield torch.tensor([out_move if t < steps // 2 else back_move])


def belief_drift(model: POMDPModel, *, runs: int = 20, steps: int = 20, particles: int = 4000, seed: int = 0,
                 walk: str = "random") -> dict:
    """Probability the filter gives the true floor after ``steps`` corridor steps, per run.

    ``walk="wall"`` is the other way to lose the floor: the robot starts 0.5-2 cm from the
    middle wall on its floor, the belief a 1 cm cloud around it on the same side, and it
    pushes into the wall (every move blocked). Readings there tell the floors apart by
    thousands of nats, so the exact filter keeps every particle on the true side; a learned
    model whose ``f_T`` lets some moves through the wall, or whose rejuvenation moves
    particles across it, and whose likelihood cannot tell the two sides of a wall apart,
    leaves part of the belief on the wrong floor, beside a goal the robot then pushes
    towards (the timeouts of docs/results.md).
    """
    if walk not in WALKS:
        raise ValueError(f"belief_drift: walk must be one of {WALKS}, got {walk!r}")
    if walk == "sweep" and not 0 < steps <= 24:
        raise ValueError(f"belief_drift: a sweep of {steps} steps would leave the corridor or reach a goal (1..24)")
    truth = make_model("floor_positioning")
    pf = ParticleFilter(model)
    gen = torch.Generator().manual_seed(seed)
    final = []
    for k in range(runs):
        floor = k % 2
        if walk == "wall":
            x = 0.3 + 1.4 * torch.rand((), generator=gen)
            side = 1.0 if floor == 1 else -1.0
            y = 0.5 + side * (0.005 + 0.015 * torch.rand((), generator=gen))
            cloud = torch.stack([x, y]) + 0.01 * torch.randn(1, particles, 2, generator=gen)
            cloud[..., 1] = 0.5 + side * (side * (cloud[..., 1] - 0.5)).clamp(min=0.001)  # its own side
            belief = TensorDict({"state": {"position": cloud}}, [1, particles])
        else:
            x = 0.8 + 0.4 * torch.rand((), generator=gen)
            y = 0.15 + 0.2 * torch.rand((), generator=gen) + 0.5 * floor
            belief = model.initial_belief(particles, generator=gen).unsqueeze(0)
        state = TensorDict({"position": torch.stack([x, y]).unsqueeze(0)}, [1])
        for action in _walk_actions(walk, k, steps, gen):  # [1]: one row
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
        "walk": walk,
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
    parser.add_argument("--likelihood-exponent", type=float, default=None,
                        help="a learned model's likelihood tempering beta (default: the model's; 1 = untempered)")
    parser.add_argument("--observation-check", type=float, default=None,
                        help="a learned model's f_Z consistency tolerance in feature stds (default: the model's; 0 = off)")
    parser.add_argument("--transition-temperature", type=float, default=None,
                        help="scale of f_T's noise (default: the model's; 0 = deterministic)")
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--walk", default="random", choices=WALKS,
                        help="random east / west / stay steps, a sweep out along the corridor and back, "
                             "or pushes into the middle wall from beside it")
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
        learned = LearnedPOMDPModel.load(path, likelihood_exponent=args.likelihood_exponent,
                                         observation_check=args.observation_check,
                                         transition_temperature=args.transition_temperature)
        exact = make_model("floor_positioning")
        model = {"learned": learned, "exact-transition": _Hybrid(exact, learned),
                 "exact-likelihood": _Hybrid(learned, exact)}[args.parts]
    out = {"model": args.run, "parts": args.parts if args.run != "exact" else "exact"}
    if args.run != "exact":
        out.update({name: getattr(learned, name) for name in INFERENCE_OPTIONS})  # the values the model used
    out.update(belief_drift(model, runs=args.runs, steps=args.steps, particles=args.particles, seed=args.seed,
                            walk=args.walk))
    for key, value in out.items():
        print(f"{key:30s} {value}")
    if args.json:
        from torchrl_voila.io.atomic import atomic_write_json

        atomic_write_json(args.json, out)
    return out


if __name__ == "__main__":
    main()
