"""Simulated steps per second of VOPP vs POMCP, side by side in one run.

For every problem and device, both planners plan from the SAME beliefs (``--repeats`` root
beliefs of ``--num-particles`` particles, drawn from the initial belief with seeds 0, 1, ...)
under the SAME time budget per call. A wrapper on the model instance counts the rows of every
``model._step`` call (tree steps and random-rollout steps alike; heuristic leaf values such
as Navigation's BFS are not steps and are not counted), so both planners are measured the
same way. The figure is the ratio: steps/s of each planner over POMCP's on the CPU, for the
same problem (absolute numbers on a shared machine are noisy; the ratio is measured side by
side). For VOPP it also prints its efficiency: simulated steps/s over the steps/s of bare
batched ``model._step`` calls at VOPP's batch (its ``num_simulations``), in the same run, and
its host synchronisations per search level (calls that would stall a GPU: ``nonzero``,
``unique``, ``bool(t)``, ...; :class:`~torchrl_voila.planners.vopp.host_syncs.HostSyncCounter`),
counted in one extra, untimed call.

Usage::

    python benchmarks/planner_throughput.py                       # Navigation and MARS(20,20)
    python benchmarks/planner_throughput.py --problems tiger rocksample:n=7,k=8 --budget 0.1
    python benchmarks/planner_throughput.py --device cpu cuda --repeats 5 --json out.json

A problem is ``name`` or ``name:key=value,...``. A problem or planner that does not import yet
is listed as skipped; ``--device cuda`` is skipped without a GPU.
"""
from __future__ import annotations

import argparse
import sys
import time

import torch
from tensordict import TensorDict

from torchrl_voila.cli.bench import parse_key_values
from torchrl_voila.envs import make_model
from torchrl_voila.trainers.evaluation import build_planner


def parse_problem(text: str) -> tuple[str, dict]:
    """``"mars:n=20,m=20"`` -> ``("mars", {"n": 20, "m": 20})``."""
    name, _, args = text.partition(":")
    return name, parse_key_values([item for item in args.split(",") if item], flag="problem")


class StepCounter:
    """Counts simulated steps: wraps ``model._step`` on the instance (the class is untouched)."""

    def __init__(self, model) -> None:
        self.steps = 0
        inner = model._step

        def counting_step(state, action, generator):
            self.steps += state.batch_size[0]
            return inner(state, action, generator)

        model._step = counting_step


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def measure(planner_name, model, counter, beliefs, budget, planner_kwargs) -> dict:
    """Plan once per belief (after one untimed warm-up call); totals over the timed calls."""
    planner = build_planner(planner_name, model, seed=0, time_budget=budget, **planner_kwargs)
    empty = TensorDict({}, batch_size=[1], device=model.device)
    planner.act(beliefs[0], empty)  # warm-up: allocation, CUDA context, caches
    synchronize(model.device)
    counter.steps, elapsed, simulations = 0, 0.0, 0
    for belief in beliefs:
        start = time.perf_counter()
        _, info = planner.act(belief, empty)
        synchronize(model.device)
        elapsed += time.perf_counter() - start
        if "num_simulations" in info:  # POMCP: simulations (trajectories) per call
            simulations += int(info["num_simulations"].sum())
        elif "num_iterations" in info and hasattr(planner, "config"):  # VOPP: iterations x batch
            simulations += int(info["num_iterations"].sum()) * planner.config.num_simulations
    result = {"host_syncs_per_level": host_syncs_per_level(planner, beliefs[0])} if "num_levels" in info else {}
    return {
        **result,
        "steps": counter.steps,
        "seconds": elapsed,
        "steps_per_second": counter.steps / elapsed,
        "simulations_per_second": simulations / elapsed,
        "ms_per_call": 1000 * elapsed / len(beliefs),
    }


def host_syncs_per_level(planner, belief) -> float:
    """Host synchronisations per search level of one (untimed) VOPP call from ``belief``."""
    from torchrl_voila.planners.vopp.host_syncs import HostSyncCounter

    empty = TensorDict({}, batch_size=[1], device=belief.device)
    with HostSyncCounter() as syncs:
        _, info = planner.act(belief, empty)
    return syncs.count / max(int(info["num_levels"][0]), 1)


def raw_step_rate(model, belief, batch: int, repeats: int = 20) -> float:
    """Steps/s of bare batched ``model._step`` calls on ``batch`` states of ``belief`` (the
    ceiling a planner's simulated steps per second can approach at that batch)."""
    generator = torch.Generator(device=model.device).manual_seed(0)
    flat = belief.reshape(-1)
    rows = torch.randint(flat.batch_size[0], (batch,), generator=generator, device=model.device)
    state = flat.get("state")[rows]
    action = torch.randint(model.num_actions, (batch,), generator=generator, device=model.device)
    with torch.inference_mode():
        model._step(state, action, generator)  # warm-up
        synchronize(model.device)
        start = time.perf_counter()
        for _ in range(repeats):
            model._step(state, action, generator)
        synchronize(model.device)
    return batch * repeats / (time.perf_counter() - start)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--problems", nargs="+", default=["navigation", "mars:n=20,m=20"])
    parser.add_argument("--planners", nargs="+", default=["vopp", "pomcp"])
    parser.add_argument("--budget", type=float, default=0.1, help="seconds per planning call (default 0.1)")
    parser.add_argument("--repeats", type=int, default=3, help="beliefs (timed calls) per planner (default 3)")
    parser.add_argument("--num-particles", type=int, default=10_000, help="particles per root belief")
    parser.add_argument("--device", nargs="+", default=["cpu", "cuda"], help="devices (cuda skipped without a GPU)")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    parser.add_argument("--json", default=None, help="also write the rows to this JSON file (atomically)")
    args = parser.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)

    rows, failed = [], False
    for spec in args.problems:
        name, kwargs = parse_problem(spec)
        reference = None  # POMCP's CPU steps/s on this problem
        for device_name in args.device:
            device = torch.device(device_name)
            if device.type == "cuda" and not torch.cuda.is_available():
                print(f"skipped {spec} on {device_name}: no CUDA device")
                continue
            try:
                model = make_model(name, device=device, **kwargs)
            except (ImportError, KeyError, TypeError) as err:
                print(f"skipped {spec}: {err}")
                break
            counter = StepCounter(model)
            beliefs = [
                model.initial_belief(args.num_particles, generator=torch.Generator(device=device).manual_seed(i)).unsqueeze(0)
                for i in range(args.repeats)
            ]
            for planner_name in args.planners:
                try:
                    result = measure(planner_name, model, counter, beliefs, args.budget, {"num_particles": args.num_particles})
                except ImportError as err:
                    print(f"skipped {planner_name}: {err}")
                    continue
                except Exception as err:  # report and go on: one broken planner must not hide the rest
                    print(f"FAILED {planner_name} on {spec} ({device_name}): {type(err).__name__}: {err}")
                    failed = True
                    continue
                if planner_name == "pomcp" and device.type == "cpu":
                    reference = result["steps_per_second"]
                if planner_name == "vopp":
                    # Efficiency: VOPP's simulated steps/s over bare model steps at its batch.
                    batch = build_planner("vopp", model, seed=0).config.num_simulations
                    result["raw_steps_per_second"] = raw_step_rate(model, beliefs[0], batch)
                    result["ratio_to_raw_step"] = result["steps_per_second"] / result["raw_steps_per_second"]
                label = model.name if not kwargs or "(" in model.name else f"{model.name}({','.join(str(v) for v in kwargs.values())})"
                rows.append({"problem": spec, "model": label, "device": device_name, "planner": planner_name, **result})
                print(f"  {label:>16} {device_name:>4} {planner_name:>6}: {result['steps_per_second']:,.0f} steps/s", flush=True)
        for row in rows:
            if row["problem"] == spec:
                row["ratio_to_pomcp_cpu"] = row["steps_per_second"] / reference if reference else None

    print(f"\nSimulated steps per second, {args.budget:g} s per call, {args.repeats} beliefs of "
          f"{args.num_particles} particles, torch threads {torch.get_num_threads()}\n")
    print("| problem | device | planner | steps/s | simulations/s | ms/call | x POMCP (cpu) | / raw model.step "
          "| host syncs / level |")
    print("|---|---|---|---|---|---|---|---|---|")
    for row in rows:
        ratio = row["ratio_to_pomcp_cpu"]
        raw = row.get("ratio_to_raw_step")
        syncs = row.get("host_syncs_per_level")
        print(f"| {row['model']} | {row['device']} | {row['planner']} | {row['steps_per_second']:,.0f} | "
              f"{row['simulations_per_second']:,.0f} | {row['ms_per_call']:.1f} | "
              f"{'-' if ratio is None else f'{ratio:,.1f}'} | {'-' if raw is None else f'{raw:.2f}'} | "
              f"{'-' if syncs is None else f'{syncs:.1f}'} |")
    if args.json:
        from torchrl_voila.io.atomic import atomic_write_json

        atomic_write_json(args.json, {"config": vars(args), "rows": rows})
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
