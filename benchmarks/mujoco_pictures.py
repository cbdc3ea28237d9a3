"""The docs' pictures of the MuJoCo robot problems: one oracle episode each, drawn from above
(``render_top_view``) with the trajectory, beside what the robot senses (camera frames for
LeggedNavigation, the lidar rays for TargetFinding).

    python benchmarks/mujoco_pictures.py --out docs
"""
from __future__ import annotations

import argparse
import os

import numpy as np
import torch


def episode(problem: str, seed: int, **kwargs):
    """States and observations of one oracle episode (batch of one)."""
    from torchrl_voila.envs import make
    from torchrl_voila.envs.mujoco.oracle import OraclePolicy

    env = make(problem, batch_size=[1], seed=seed, expose_state=True, init_tracker=False, **kwargs)
    policy = OraclePolicy(env.model)
    td = env.reset()
    states, observations = [td["state"][0].clone()], []
    for _ in range(env.model.max_episode_steps):
        td = env.step(policy(td))
        states.append(td["next", "state"][0].clone())
        observations.append(td["next", "observation"][0].clone())
        if td["next", "done"].any():
            break
        td = env.step_mdp(td)
    return env.model, states, observations


def upscale(frame: np.ndarray, factor: int) -> np.ndarray:
    return frame.repeat(factor, axis=0).repeat(factor, axis=1)


def main() -> None:
    from torchrl_voila.envs.mujoco import render_top_view
    from torchrl_voila.envs.mujoco.top_view import save_png

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="docs")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    model, states, observations = episode("legged_navigation", args.seed, wall_config=1)
    trajectory = torch.stack([s["position"][:2] for s in states])
    top = render_top_view(model, states[-1], trajectory=trajectory, size_px=256,
                          title=f"LeggedNavigation, walls 1: {len(observations)} steps")
    picks = np.linspace(0, len(observations) - 1, 4).round().astype(int)
    frames = [upscale(observations[i].permute(1, 2, 0).numpy(), 4) for i in picks]  # 128 x 128 each
    column = np.concatenate([np.concatenate(frames[:2], 1), np.concatenate(frames[2:], 1)], 0)
    strip = np.full((256, 256 + 256, 3), 255, dtype=np.uint8)
    strip[:, :256] = top[:256, :256]
    strip[:, 256:] = column
    save_png(strip, os.path.join(args.out, "legged_navigation.png"))

    model, states, observations = episode("target_finding", args.seed)
    trajectory = torch.stack([s["position"][:2] for s in states])
    first = render_top_view(model, states[1], lidar=observations[0], size_px=256, title="TargetFinding: first scan")
    last = render_top_view(model, states[-1], trajectory=trajectory, size_px=256,
                           title=f"oracle route, {len(observations)} steps")
    save_png(np.concatenate([first, last], 1), os.path.join(args.out, "target_finding.png"))


if __name__ == "__main__":
    main()
