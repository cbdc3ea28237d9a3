"""``voila demo``: a few short episodes with the best planner, printing their returns.

The README's first command ends with it, so it must finish in well under a minute on a laptop
CPU and print something a person can read. By default the planner runs a fixed number of
search iterations per step, so the episodes (and their printed lines) do not depend on the
machine's load; ``--budget`` plans on the wall clock instead, as ``voila bench`` does.
Episode ``i`` is seeded ``seed + i``, as in ``voila bench``.
"""
from __future__ import annotations

import argparse
import time

__all__ = ["configure", "run"]

DEFAULT_ITERATIONS = 3


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--problem", default="navigation", help="registered problem name (default: navigation)")
    parser.add_argument("--planner", default="vopp", choices=["vopp", "pomcp", "random"])
    limit = parser.add_mutually_exclusive_group()
    limit.add_argument(
        "--num-iterations", type=int, default=None,
        help=f"search iterations per step (default {DEFAULT_ITERATIONS}: about 0.1 s of search per "
             "Navigation step on one CPU thread, whatever the load; VOPP only)",
    )
    limit.add_argument("--budget", type=float, default=None,
                       help="plan on the wall clock: seconds per step (at most 60, MAX_TIME_BUDGET)")
    parser.add_argument("--episodes", type=int, default=3, help="episodes (default 3)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first episode")
    parser.add_argument("--device", default="cpu")


def run(args: argparse.Namespace) -> int:
    from torchrl_voila.cli.args import build_policy
    from torchrl_voila.envs import make
    from torchrl_voila.envs.validation import check_budget
    from torchrl_voila.trainers.evaluation import run_episode

    # Errors are raised; `voila`'s main prints them as one line on stderr (exit status 2).
    if args.budget is None and args.planner != "vopp" and args.num_iterations is not None:
        raise ValueError(f"--num-iterations is VOPP's; give {args.planner} a --budget")
    if args.budget is not None:
        budget = check_budget("", args.budget, "--budget")
        limit, describe = {"time_budget": budget}, f"{budget:g} s/step"
    elif args.planner == "vopp":
        iterations = DEFAULT_ITERATIONS if args.num_iterations is None else args.num_iterations
        if iterations < 1:
            raise ValueError(f"--num-iterations must be >= 1, got {iterations}")
        limit, describe = {"num_iterations": iterations}, f"{iterations} iterations/step"
    else:
        limit, describe = {"time_budget": 0.1}, "0.1 s/step"
    if args.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
    env = make(args.problem, seed=args.seed, device=args.device)
    policy = build_policy(args.planner, env.model, {"seed": args.seed, **limit})
    print(f"{args.problem} with {args.planner} ({describe}):")
    returns, successes = [], 0
    for seed in range(args.seed, args.seed + args.episodes):
        start = time.perf_counter()
        result = run_episode(env, policy, seed=seed)
        returns.append(result.discounted_return)
        successes += int(result.success)
        print(
            f"  episode seed {seed}: discounted return {result.discounted_return:.2f} in "
            f"{result.num_steps} steps, {'success' if result.success else 'no success'} "
            f"({time.perf_counter() - start:.1f} s)"
        )
    print(f"mean discounted return {sum(returns) / len(returns):.2f}, {successes}/{len(returns)} successes")
    return 0
