"""Where a VOPP planning call spends its time: CPU milliseconds per section, per call.

Each section is a function of the search (``sample_actions``, the observation children,
``take_rows``, the leaf values, the backup, ...) or the model's own ``_step``; the script wraps
each on the module (the package is untouched outside this process) and sums its *thread CPU
time*, so the shares hold on a loaded machine too. Sections nest (the children lookup runs
inside ``simulate``), so they do not add up to 100 %; ``model._step`` is what a raw batched
step would cost, everything else is the planner's overhead. Calls use fixed iterations (no
time budget), so every repeat does the same work.

Usage::

    python benchmarks/vopp_profile.py                                  # Navigation and MARS(20, 20)
    python benchmarks/vopp_profile.py --problems rocksample:n=7,k=8 --iterations 5 --repeats 20
"""
from __future__ import annotations

import argparse
import collections
import statistics
import sys
import time

import torch
from tensordict import TensorDict

from torchrl_voila.cli.bench import parse_key_values
from torchrl_voila.envs import make_model
from torchrl_voila.trainers.evaluation import build_planner

SECTIONS = {
    "torchrl_voila.planners.vopp.planner": ("simulate", "backup_tree"),
    "torchrl_voila.planners.vopp.search": ("sample_actions", "_discrete_children", "take_rows", "_leaf_values",
                                           "root_edges", "add_edges", "allocate_root_actions"),
    # inside the children lookup (and the new edges, for the unique): the hash find and insert
    "torchrl_voila.planners.vopp.tree": ("table_find",),
    "torchrl_voila.planners.vopp.keys": ("table_insert",),
    "torchrl_voila.planners.vopp.sorting": ("unique_inverse",),
}


def _timed(totals: collections.Counter, name: str, function):
    def wrapper(*args, **kwargs):
        start = time.thread_time_ns()
        try:
            return function(*args, **kwargs)
        finally:
            totals[name] += time.thread_time_ns() - start

    return wrapper


def profile(problem: str, kwargs: dict, iterations: int, repeats: int, particles: int) -> dict:
    """``{"ms_per_call", "steps", "sections": {name: ms per call}}`` of VOPP on one belief."""
    import importlib

    totals: collections.Counter = collections.Counter()
    patched = []
    for module_name, names in SECTIONS.items():
        module = importlib.import_module(module_name)
        for name in names:
            original = getattr(module, name)
            setattr(module, name, _timed(totals, name, original))
            patched.append((module, name, original))
    try:
        model = make_model(problem, **kwargs)
        model._step = _timed(totals, "model._step", model._step)
        belief = model.initial_belief(particles, generator=torch.Generator().manual_seed(0)).unsqueeze(0)
        planner = build_planner("vopp", model, seed=0, num_particles=particles, time_budget=None,
                                num_iterations=iterations)
        empty = TensorDict({}, batch_size=[1])
        planner.act(belief, empty)  # warm-up
        totals.clear()
        per_call, steps = [], 0
        for _ in range(repeats):
            start = time.thread_time_ns()
            _, info = planner.act(belief, empty)
            per_call.append((time.thread_time_ns() - start) / 1e6)
            steps = int(info["num_simulated_steps"])
    finally:
        for module, name, original in patched:
            setattr(module, name, original)
    total = sum(per_call) / repeats
    return {
        "ms_per_call": statistics.median(per_call),
        "steps": steps,
        "sections": {name: ns / 1e6 / repeats for name, ns in totals.most_common()},
        "mean_ms_per_call": total,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--problems", nargs="+", default=["navigation", "mars:n=20,m=20"])
    parser.add_argument("--iterations", type=int, default=3, help="iterations per planning call (default 3)")
    parser.add_argument("--repeats", type=int, default=10, help="timed calls (default 10)")
    parser.add_argument("--num-particles", type=int, default=10_000)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    for spec in args.problems:
        name, _, rest = spec.partition(":")
        kwargs = parse_key_values([item for item in rest.split(",") if item], flag="problem")
        result = profile(name, kwargs, args.iterations, args.repeats, args.num_particles)
        total = result["mean_ms_per_call"]
        print(f"\n{spec}: {result['ms_per_call']:.1f} CPU ms per call (median), {result['steps']} simulated steps, "
              f"{result['steps'] / total / 1e3:.2f} M steps per CPU s")
        print("| section | CPU ms per call | share |")
        print("|---|---|---|")
        for section, ms in result["sections"].items():
            print(f"| {section} | {ms:.2f} | {100 * ms / total:.0f} % |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
