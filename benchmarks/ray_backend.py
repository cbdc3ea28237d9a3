"""Episodes per minute of the local backend and of Ray, side by side in one run, and Ray's
overhead per episode.

The same evaluation (a problem, a planner with a fixed number of iterations, ``--episodes``
episodes) runs on each backend in turn: ``local`` with one process, ``local`` with a
``--workers`` process pool, and Ray with ``--workers`` episode tasks on a local cluster of
``--workers`` CPUs (started once, before the timed runs; its start time is printed apart),
then Ray again on the worker processes the first Ray run started ("ray, warm").
For each it reports wall time, episodes per minute, and the overhead per episode: the worker
time not spent inside episodes, ``(wall * workers - sum of episode wall times) / episodes``
(process start, building the env and planner, shipping results). The results are checked to
be equal across backends.

Usage::

    python benchmarks/ray_backend.py                                # Tiger, VOPP, 16 episodes, 2 workers
    python benchmarks/ray_backend.py --problem navigation --episodes 20 --num-iterations 2 --json ray.json
"""
from __future__ import annotations

import argparse
import json
import os
import time

from torchrl_voila.trainers.evaluation import evaluate

TIMING = ("planning_time", "wall_time", "belief_update_time")


def measure(label, backend, workers, args, planner_kwargs):
    start = time.perf_counter()
    results = evaluate(args.problem, args.planner, planner_kwargs=planner_kwargs, episodes=args.episodes,
                       max_steps=args.max_steps, workers=workers, backend=backend, progress=False)
    wall = time.perf_counter() - start
    in_episodes = sum(r.wall_time for r in results)
    row = {
        "backend": label, "workers": workers, "wall_s": round(wall, 3),
        "episodes_per_minute": round(60 * args.episodes / wall, 2),
        "mean_episode_s": round(in_episodes / args.episodes, 4),
        "overhead_per_episode_s": round((wall * workers - in_episodes) / args.episodes, 4),
    }
    print(f"{label:<14} workers={workers}  wall {wall:7.2f} s  {row['episodes_per_minute']:8.2f} episodes/min  "
          f"episode {row['mean_episode_s']:.3f} s  overhead {row['overhead_per_episode_s']:.3f} s/episode", flush=True)
    return row, [{k: v for k, v in r.to_dict().items() if k not in TIMING} for r in results]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--problem", default="tiger")
    parser.add_argument("--planner", default="vopp")
    parser.add_argument("--episodes", type=int, default=16)
    parser.add_argument("--max-steps", type=int, default=10)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--num-iterations", type=int, default=4, help="VOPP iterations per step (fixed)")
    parser.add_argument("--num-simulations", type=int, default=64)
    parser.add_argument("--num-particles", type=int, default=256)
    parser.add_argument("--json", default=None, help="write the rows here")
    args = parser.parse_args()

    import ray

    planner_kwargs = {"num_particles": args.num_particles, "num_simulations": args.num_simulations,
                      "num_iterations": args.num_iterations, "time_budget": 60.0}
    start = time.perf_counter()
    ray.init(num_cpus=args.workers, include_dashboard=False, log_to_driver=False, configure_logging=False)
    cluster_start = time.perf_counter() - start
    print(f"local Ray cluster of {args.workers} CPUs started in {cluster_start:.2f} s "
          f"(load average {os.getloadavg()[0]:.1f})")
    rows, outcomes = [], []
    # "ray, warm": the same evaluation again, on the worker processes the first one started
    # (Ray keeps them): what Ray costs per episode once its workers exist.
    for label, backend, workers in (("local", "local", 1), ("local pool", "local", args.workers),
                                    ("ray", "ray", args.workers), ("ray, warm", "ray", args.workers)):
        row, outcome = measure(label, backend, workers, args, planner_kwargs)
        rows.append(row)
        outcomes.append(outcome)
    same = all(o == outcomes[0] for o in outcomes)
    print(f"results equal across backends: {same}")
    ray.shutdown()
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"config": vars(args), "cluster_start_s": cluster_start, "same_results": same,
                       "load_average": os.getloadavg()[0], "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
