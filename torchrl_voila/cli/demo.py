"""``voila demo``: one short episode with the best planner, printing its return.

The README's first command ends with it, so it must finish in well under a minute on a laptop
CPU and print something a person can read.
"""
from __future__ import annotations

import argparse
import time

__all__ = ["configure", "run"]


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--problem", default="navigation", help="registered problem name (default: navigation)")
    parser.add_argument("--planner", default="vopp", choices=["vopp", "pomcp", "random"])
    parser.add_argument("--budget", type=float, default=0.1, help="planning time per step in seconds (default 0.1, the Table I budget of the CPU target)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cpu")


def run(args: argparse.Namespace) -> int:
    from torchrl_voila.trainers.evaluation import build_planner, run_episode
    from torchrl_voila.envs import make

    env = make(args.problem, seed=args.seed, device=args.device)
    policy = build_planner(args.planner, env.model, time_budget=args.budget, seed=args.seed)
    start = time.perf_counter()
    result = run_episode(env, policy, seed=args.seed)
    elapsed = time.perf_counter() - start
    print(
        f"{args.problem} with {args.planner} ({args.budget:g} s/step): discounted return "
        f"{result.discounted_return:.2f} in {result.num_steps} steps, "
        f"{'success' if result.success else 'no success'} ({elapsed:.1f} s)"
    )
    return 0
