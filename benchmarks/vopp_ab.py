"""Paired A/B of VOPP between two copies of the package, in one process (thread CPU time).

Separate processes on a loaded machine differ by up to 2x (each sees other load), so a speed
change is measured here by loading both copies into one process (each with its own modules,
swapped into ``sys.modules`` around each call) and alternating their planning calls on the
same belief and seed. Calls use fixed iterations (no time budget), so both do the same work;
with a change that keeps the plans bitwise equal, every diagnostic must match (printed). The
raw ``model._step`` rate at the planner's batch is measured in CPU time too, so the efficiency
``steps per CPU s / raw steps per CPU s`` is free of the wall clock's noise.

Usage (freeze the commits to compare first)::

    d=/tmp/vopp_before; mkdir -p $d && git archive REV torchrl_voila | tar -x -C $d
    d=/tmp/vopp_after; mkdir -p $d && git archive HEAD torchrl_voila | tar -x -C $d
    python benchmarks/vopp_ab.py /tmp/vopp_before /tmp/vopp_after --problems navigation mars:n=20,m=20
"""
from __future__ import annotations

import argparse
import importlib
import statistics
import sys
import time

import torch

PACKAGE = "torchrl_voila"


def _package_modules() -> dict:
    return {key: module for key, module in sys.modules.items() if key == PACKAGE or key.startswith(PACKAGE + ".")}


def _install(modules: dict) -> None:
    for key in list(_package_modules()):
        del sys.modules[key]
    sys.modules.update(modules)


def load_copy(path: str) -> dict:
    """Import the package copy under ``path``; returns its modules (for :func:`_install`)."""
    _install({})
    sys.path.insert(0, path)
    try:
        importlib.import_module(PACKAGE + ".envs")
        planner = importlib.import_module(PACKAGE + ".planners.vopp.planner")
    finally:
        sys.path.remove(path)
    if not planner.__file__.startswith(path):
        raise RuntimeError(f"{path} holds no {PACKAGE} package (imported {planner.__file__})")
    return _package_modules()


class Side:
    """One package copy with its own model, belief and planner class."""

    def __init__(self, path: str, problem: str, kwargs: dict, particles: int) -> None:
        self.modules = load_copy(path)
        envs = self.modules[PACKAGE + ".envs"]
        self.planner_cls = self.modules[PACKAGE + ".planners.vopp.planner"].VOPPPlanner
        self.model = envs.make_model(problem, **kwargs)
        self.belief = self.model.initial_belief(particles, generator=torch.Generator().manual_seed(0)).unsqueeze(0)
        self.particles = particles

    def plan(self, iterations: int):
        from tensordict import TensorDict

        _install(self.modules)
        planner = self.planner_cls(self.model, seed=0, num_particles=self.particles, time_budget=None,
                                   num_iterations=iterations)
        start = time.thread_time_ns()
        _, info = planner.act(self.belief, TensorDict({}, batch_size=[1]))
        return (time.thread_time_ns() - start) / 1e6, info

    def raw_step_rate(self, batch: int, repeats: int = 20) -> float:
        """Bare batched ``model._step`` calls: states per CPU second."""
        _install(self.modules)
        generator = torch.Generator().manual_seed(0)
        flat = self.belief.reshape(-1)
        state = flat.get("state")[torch.randint(flat.batch_size[0], (batch,), generator=generator)]
        action = torch.randint(self.model.num_actions, (batch,), generator=generator)
        with torch.inference_mode():
            self.model._step(state, action, generator)
            start = time.thread_time_ns()
            for _ in range(repeats):
                self.model._step(state, action, generator)
        return batch * repeats / ((time.thread_time_ns() - start) / 1e9)


def compare(before: str, after: str, spec: str, pairs: int, iterations: int, particles: int) -> str:
    name, _, rest = spec.partition(":")
    kwargs = {key: int(value) for key, value in (item.split("=") for item in rest.split(",") if item)}
    sides = {"before": Side(before, name, kwargs, particles), "after": Side(after, name, kwargs, particles)}
    _install(sides["after"].modules)
    batch = sides["after"].planner_cls(sides["after"].model, seed=0).config.num_simulations
    for side in sides.values():  # warm-up
        side.plan(iterations)
    times = {label: [] for label in sides}
    raw = {label: [] for label in sides}
    infos = {}
    for _ in range(pairs):
        for label, side in sides.items():
            ms, infos[label] = side.plan(iterations)
            times[label].append(ms)
            raw[label].append(side.raw_step_rate(batch))
    ratios = sorted(b / a for a, b in zip(times["before"], times["after"]))
    same = all(torch.equal(infos["before"][key], infos["after"][key]) for key in infos["before"] if key != "planning_time")
    steps = int(infos["after"]["num_simulated_steps"].sum())
    lines = [f"{spec}: {iterations} iterations, {steps} simulated steps, batch {batch}, {pairs} pairs"]
    for label in sides:
        ms = statistics.median(times[label])
        rate = statistics.median(raw[label])
        lines.append(f"  {label:>6}: {ms:.1f} CPU ms per call, {steps / ms / 1e3:.2f} M steps per CPU s, raw _step "
                     f"{rate / 1e6:.1f} M per CPU s, ratio {steps / ms * 1e3 / rate:.3f}")
    quartile = len(ratios) // 4
    lines.append(f"  after / before per pair: median {statistics.median(ratios):.3f} (quartiles "
                 f"{ratios[quartile]:.3f}-{ratios[len(ratios) - 1 - quartile]:.3f}); diagnostics equal: {same}")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("before", help="directory holding the 'before' copy of torchrl_voila")
    parser.add_argument("after", help="directory holding the 'after' copy of torchrl_voila")
    parser.add_argument("--problems", nargs="+", default=["navigation", "mars:n=20,m=20", "rocksample:n=7,k=8"])
    parser.add_argument("--pairs", type=int, default=20)
    parser.add_argument("--iterations", type=int, default=3, help="iterations per planning call (default 3)")
    parser.add_argument("--num-particles", type=int, default=10_000)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    for spec in args.problems:
        print(compare(args.before, args.after, spec, args.pairs, args.iterations, args.num_particles), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
