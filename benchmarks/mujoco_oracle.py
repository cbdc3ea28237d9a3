"""Success of the oracle (true-state route follower) and of a uniform random policy on the
MuJoCo robot problems, per LeggedNavigation wall configuration and for TargetFinding.

Each row runs ``--episodes`` episodes as one batched env (seeded), until every episode has
ended once (goal, collision or the episode limit); an episode counts as a success when it
ended by :meth:`is_success`.

    python benchmarks/mujoco_oracle.py --episodes 50 --json oracle.json
    python benchmarks/mujoco_oracle.py --problems target_finding --robot quadruped --episodes 10
"""
from __future__ import annotations

import argparse
import json
import time

import torch


def first_episode_outcomes(env, policy, max_steps: int) -> dict:
    """Run until every row has finished one episode; per-row success, return and length."""
    td = env.reset()
    rows = env.batch_size[0]
    finished = torch.zeros(rows, dtype=torch.bool)
    success = torch.zeros(rows, dtype=torch.bool)
    collided = torch.zeros(rows, dtype=torch.bool)
    returns = torch.zeros(rows)
    lengths = torch.zeros(rows, dtype=torch.long)
    discount, scale = env.model.discount, torch.ones(rows)
    for _ in range(max_steps):
        td = policy(td)
        td = env.step(td)
        nxt = td["next"]
        reward = nxt["reward"].reshape(rows)
        live = ~finished
        returns += torch.where(live, scale * reward, torch.zeros(()))
        lengths += live.long()
        scale = scale * discount
        done = nxt["done"].reshape(rows)
        terminated = nxt["terminated"].reshape(rows)
        ended = live & done
        reached = env.model.is_success(nxt["state"])
        success |= ended & terminated & reached
        collided |= ended & terminated & ~reached
        finished |= ended
        if finished.all():
            break
        td = env.step_mdp(td)
    return {"success": success, "collision": collided, "return": returns, "length": lengths}


def run(problem: str, config, robot: str, episodes: int, policy_name: str, seed: int) -> dict:
    from torchrl.envs.utils import RandomPolicy

    from torchrl_voila.envs import make
    from torchrl_voila.envs.mujoco.oracle import OraclePolicy

    kwargs = {"robot": robot}
    if config is not None:
        kwargs["wall_config"] = config
    env = make(problem, batch_size=[episodes], seed=seed, expose_state=True, init_tracker=False, **kwargs)
    if policy_name == "oracle":
        policy = OraclePolicy(env.model)
    else:
        torch.manual_seed(seed)
        policy = RandomPolicy(env.action_spec)
    start = time.perf_counter()
    out = first_episode_outcomes(env, policy, env.model.max_episode_steps)
    wall = time.perf_counter() - start
    return {
        "problem": problem, "wall_config": config, "robot": robot, "policy": policy_name, "episodes": episodes,
        "success_rate": float(out["success"].float().mean()),
        "collision_rate": float(out["collision"].float().mean()),
        "mean_return": float(out["return"].mean()),
        "mean_length": float(out["length"].float().mean()),
        "wall_s": wall,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problems", nargs="+", default=["legged_navigation", "target_finding"])
    parser.add_argument("--robot", default="base")
    parser.add_argument("--policies", nargs="+", default=["oracle", "random"])
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--wall-configs", type=int, nargs="+", default=[1, 2, 3, 4, 5],
                        help="LeggedNavigation's configurations to run")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", help="write the rows here")
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows = []
    for problem in args.problems:
        configs = args.wall_configs if problem == "legged_navigation" else [None]
        for policy in args.policies:
            for config in configs:
                row = run(problem, config, args.robot, args.episodes, policy, args.seed)
                rows.append(row)
                print(f"{problem:18s} cfg={str(config):4s} {args.robot:9s} {policy:6s} success {row['success_rate']:.2f} "
                      f"collision {row['collision_rate']:.2f} return {row['mean_return']:8.1f} "
                      f"length {row['mean_length']:6.1f} ({row['wall_s']:.0f} s)", flush=True)
    if args.json:
        from torchrl_voila.io.atomic import atomic_write_json

        atomic_write_json(args.json, rows)


if __name__ == "__main__":
    main()
