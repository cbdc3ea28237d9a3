"""Plan with VOPP inside a TorchRL collector (one process, or several under ``spawn``).

A planner is an ordinary TorchRL policy: it tracks its belief from the env's ``"is_init"`` and
``"observation"``, so a collector drives it like any other policy. A planner *instance* can go
to the multi-process collectors (it pickles), and each worker gets its own copy.

    python examples/plan_with_collector.py                      # 2 worker processes, Tiger
    python examples/plan_with_collector.py --workers 1 --problem navigation --frames 60
"""
from __future__ import annotations

import argparse
import functools

from torchrl.collectors import Collector, MultiSyncCollector

from torchrl_voila.envs import make
from torchrl_voila.planners import VOPPPlanner


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problem", default="tiger")
    parser.add_argument("--workers", type=int, default=2, help="collector processes (1: in this process)")
    parser.add_argument("--frames", type=int, default=40, help="total transitions to collect")
    parser.add_argument("--frames-per-batch", type=int, default=10)
    parser.add_argument("--iterations", type=int, default=3, help="VOPP search iterations per step")
    args = parser.parse_args(argv)

    # A picklable env factory (a partial of an importable function), as spawn needs.
    env_fn = functools.partial(make, args.problem, seed=0)
    policy = VOPPPlanner(env_fn().model, num_iterations=args.iterations, num_simulations=200, num_particles=500)
    if args.workers == 1:
        collector = Collector(env_fn(), policy, frames_per_batch=args.frames_per_batch, total_frames=args.frames)
    else:
        collector = MultiSyncCollector([env_fn] * args.workers, policy, frames_per_batch=args.frames_per_batch,
                                       total_frames=args.frames)  # TorchRL's default start method: spawn
    frames, reward = 0, 0.0
    try:
        for batch in collector:  # batch: [workers?, time] tensordicts with "action", "next", "root_value", ...
            frames += batch.numel()
            reward += float(batch["next", "reward"].sum())
    finally:
        collector.shutdown()
    print(f"{args.problem}: {frames} transitions planned by VOPP, mean reward {reward / frames:.3f}")
    return {"frames": frames, "mean_reward": reward / frames}


if __name__ == "__main__":
    main()
