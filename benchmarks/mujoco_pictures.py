"""The docs' pictures of the MuJoCo robot problems: one oracle episode each, drawn from above
(``render_top_view``) with the trajectory, beside what the robot senses (camera frames for
LeggedNavigation, the first lidar scan for TargetFinding), by ``episode_strip``.

    python benchmarks/mujoco_pictures.py --out docs
    python benchmarks/mujoco_pictures.py --out docs --robot quadruped   # *_quadruped.png
"""
from __future__ import annotations

import argparse
import os


def draw(problem: str, robot: str, seed: int, path: str, **kwargs) -> None:
    """Play one oracle episode (batch of one) and write its strip."""
    from torchrl_voila.envs import make
    from torchrl_voila.envs.mujoco.episode_picture import EpisodeRecorder, episode_strip
    from torchrl_voila.envs.mujoco.oracle import OraclePolicy

    env = make(problem, seed=seed, expose_state=True, robot=robot, **kwargs)
    recorder = EpisodeRecorder(OraclePolicy(env.model))
    rollout = env.rollout(env.model.max_episode_steps, policy=recorder, break_when_any_done=True)
    steps = rollout.shape[0]
    outcome = "reached" if env.model.is_success(env.true_state.unsqueeze(0)).item() else "failed"
    label = "walls 1" if problem == "legged_navigation" else "oracle"
    episode_strip(env.model, [*recorder.states, env.true_state], recorder.observations, path=path,
                  title=f"{problem} ({robot}), {label}: {steps} steps, {outcome}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="docs")
    parser.add_argument("--robot", default="base")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    suffix = "" if args.robot == "base" else f"_{args.robot}"
    draw("legged_navigation", args.robot, args.seed, os.path.join(args.out, f"legged_navigation{suffix}.png"), wall_config=1)
    draw("target_finding", args.robot, args.seed, os.path.join(args.out, f"target_finding{suffix}.png"))


if __name__ == "__main__":
    main()
