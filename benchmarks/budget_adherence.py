"""Does VOPP keep to its time budget? Planning time per call over the budget, per problem.

VOPPPlanner sizes each iteration from the previous call's cost per simulated step and starts
no iteration whose first level would overrun (planners/vopp/planner.py), so after its first
call a planner should stay within the budget plus a small margin. This runs ``--calls``
planning calls per problem and budget on the same belief (the first call, before any cost is
known, is reported apart) and prints the mean and the 95th percentile of the planning time as
a multiple of the budget; the issue's bar is mean <= 1.10 at 0.01 s.

Usage::

    python benchmarks/budget_adherence.py                                # every problem, 0.01 s
    python benchmarks/budget_adherence.py --budgets 0.01 0.1 --problems navigation mars:n=20,m=20

Run it on an otherwise idle machine with one torch thread (the default here): a wall-clock
budget measured next to other work measures the other work.
"""
from __future__ import annotations

import argparse
import statistics
import sys

import torch
from tensordict import TensorDict

from torchrl_voila.envs import make_model

sys.path.insert(0, __file__.rsplit("/", 1)[0])  # benchmarks/ (parse_problem)
from planner_throughput import parse_problem  # noqa: E402

DEFAULT_PROBLEMS = ["tiger", "rocksample:n=7,k=8", "navigation", "mars:n=20,m=20", "floor_positioning"]


def adherence(spec: str, budget: float, calls: int, num_particles: int) -> dict:
    """Planning times of ``calls`` VOPP calls of ``budget`` seconds on one belief of ``spec``."""
    from torchrl_voila.planners import VOPPPlanner

    name, kwargs = parse_problem(spec)
    model = make_model(name, **kwargs)
    belief = model.initial_belief(num_particles, generator=torch.Generator().manual_seed(0)).unsqueeze(0)
    planner = VOPPPlanner(model, time_budget=budget, num_particles=num_particles, seed=0)
    empty = TensorDict({}, batch_size=[1])
    times = []
    for _ in range(calls + 1):
        _, info = planner.act(belief, empty)
        times.append(float(info["planning_time"][0]))
    first, rest = times[0], sorted(times[1:])
    return {
        "problem": spec,
        "budget": budget,
        "first_call": first / budget,
        "mean": statistics.fmean(rest) / budget,
        "p95": rest[min(len(rest) - 1, int(0.95 * len(rest)))] / budget,
        "iterations_last_call": int(info["num_iterations"][0]),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--problems", nargs="+", default=DEFAULT_PROBLEMS)
    parser.add_argument("--budgets", nargs="+", type=float, default=[0.01])
    parser.add_argument("--calls", type=int, default=30, help="timed calls per cell after the first (default 30)")
    parser.add_argument("--num-particles", type=int, default=20_000)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    print("| problem | budget (s) | first call / budget | mean / budget | p95 / budget | iterations (last call) |")
    print("|---|---|---|---|---|---|")
    for spec in args.problems:
        for budget in args.budgets:
            row = adherence(spec, budget, args.calls, args.num_particles)
            print(f"| {spec} | {budget:g} | {row['first_call']:.2f} | {row['mean']:.2f} | {row['p95']:.2f} | "
                  f"{row['iterations_last_call']} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
