"""Throughput of ``model.step`` and ``model.leaf_value`` per problem, batch size and device.

Prints one table row per (problem, device, batch size): simulation steps per second of one
batched ``model.step`` (the planner's and the filter's hot path, ``validate=False``) and leaf
evaluations per second of ``model.leaf_value``. Each number is the median over ``--repeats``
timed calls after ``--warmup`` untimed ones; CUDA timings are synchronised.

Usage::

    python benchmarks/model_step_throughput.py                       # every registered problem
    python benchmarks/model_step_throughput.py --problems tiger rocksample:n=11,k=11 \\
        --batch-sizes 1000 10000 100000 --device cpu cuda --repeats 20

A problem is ``name`` or ``name:key=value,...`` (constructor arguments; ints, floats and
strings). Problems whose module does not import are listed as skipped; a problem that fails
is reported and the exit status is 1.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time

import torch
from tqdm import tqdm

from torchrl_voila.envs import make_model, registered_problems


def parse_problem(text: str) -> tuple[str, dict]:
    """``"mars:n=20,m=20"`` -> ``("mars", {"n": 20, "m": 20})``."""
    name, _, args = text.partition(":")
    kwargs = {}
    for item in filter(None, args.split(",")):
        key, sep, value = item.partition("=")
        if not sep:
            raise argparse.ArgumentTypeError(f"problem argument {item!r} is not key=value (in {text!r})")
        for cast in (int, float):
            try:
                value = cast(value)
                break
            except ValueError:
                pass
        kwargs[key] = value
    return name, kwargs


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def median_seconds(fn, device, repeats: int, warmup: int) -> float:
    for _ in range(warmup):
        fn()
    synchronize(device)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        synchronize(device)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def measure(model, batch_size: int, repeats: int, warmup: int) -> dict:
    """Steps/s and leaf evaluations/s of ``model`` at one batch size."""
    device = model.device
    gen = torch.Generator(device=device).manual_seed(0)
    belief = model.initial_belief(batch_size, generator=gen)
    action = torch.randint(model.num_actions, (batch_size,), generator=gen, device=device)
    td = belief.set("action", action)
    step_s = median_seconds(lambda: model.step(td, generator=gen, validate=False), device, repeats, warmup)
    states = td["next", "state"]  # leaves one step in, as in a search
    leaf_s = median_seconds(lambda: model.leaf_value(states, 1, generator=gen), device, repeats, warmup)
    return {"step_per_s": batch_size / step_s, "leaf_per_s": batch_size / leaf_s, "step_s": step_s, "leaf_s": leaf_s}


def write_json_atomic(path: str, payload) -> None:
    folder = os.path.dirname(os.path.abspath(path))
    with tempfile.NamedTemporaryFile("w", dir=folder, delete=False, suffix=".tmp") as handle:
        json.dump(payload, handle, indent=2)
        temp = handle.name
    os.replace(temp, path)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--problems", nargs="+", default=None, help="names or name:key=value,... (default: all)")
    parser.add_argument("--batch-sizes", nargs="+", type=int, default=[1000, 10000, 100000])
    default_devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    parser.add_argument("--device", nargs="+", choices=["cpu", "cuda"], default=default_devices)
    parser.add_argument("--repeats", type=int, default=10, help="timed calls per cell (median reported)")
    parser.add_argument("--warmup", type=int, default=2, help="untimed calls per cell")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (CPU)")
    parser.add_argument("--json", default=None, help="also write the results to this JSON file")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    args = parser.parse_args(argv)

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    if "cuda" in args.device and not torch.cuda.is_available():
        parser.error("--device cuda requested but CUDA is not available")
    problems = [parse_problem(p) for p in (args.problems or registered_problems())]

    cells = [(p, d, b) for p in problems for d in args.device for b in args.batch_sizes]
    rows, skipped = [], {}
    models = {}
    for (name, kwargs), device, batch_size in tqdm(cells, disable=args.no_progress, desc="throughput"):
        label = name + (":" + ",".join(f"{k}={v}" for k, v in kwargs.items()) if kwargs else "")
        if label in skipped:
            continue
        key = (label, device)
        if key not in models:
            try:
                models[key] = make_model(name, device=device, **kwargs)
            except ModuleNotFoundError as error:  # a problem not written yet
                skipped[label] = f"does not import ({error.name})"
                continue
            except Exception as error:
                skipped[label] = f"failed to build: {type(error).__name__}: {error}"
                continue
        try:
            result = measure(models[key], batch_size, args.repeats, args.warmup)
        except Exception as error:  # report a broken problem and go on with the others
            skipped[label] = f"failed at batch {batch_size} on {device}: {type(error).__name__}: {error}"
            continue
        rows.append({"problem": label, "device": device, "batch_size": batch_size, **result})

    header = f"{'problem':<28} {'device':<6} {'batch':>8} {'step/s':>12} {'leaf/s':>12}"
    print(header)
    print("-" * len(header))
    for row in rows:
        print(
            f"{row['problem']:<28} {row['device']:<6} {row['batch_size']:>8} "
            f"{row['step_per_s']:>12.3e} {row['leaf_per_s']:>12.3e}"
        )
    for label, why in skipped.items():
        print(f"skipped {label}: {why}")
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, median of {args.repeats} calls")
    if args.json:
        write_json_atomic(args.json, {"rows": rows, "skipped": skipped, "argv": sys.argv[1:]})
    return 1 if any(why.startswith("failed") for why in skipped.values()) else 0


if __name__ == "__main__":
    sys.exit(main())
