"""Pictures of robot-problem episodes: the top view with the trajectory, beside what the robot sensed.

* :class:`EpisodeRecorder` wraps any TorchRL policy and keeps the true state it is shown at
  every step and every observation a step produced (the env must expose the state,
  ``make(..., expose_state=True)``; the reset's all-zero placeholder observation is skipped);
  it forwards seeding and resets to the policy, so an episode run through it is the episode
  the policy alone would play.
* :func:`episode_strip` draws one episode as a PNG strip: the final state from above
  (:func:`~torchrl_voila.envs.mujoco.top_view.render_top_view`) with the trajectory, next to
  four of the camera frames (LeggedNavigation) or the first lidar scan drawn as rays
  (TargetFinding).
"""
from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase

from torchrl_voila.envs.mujoco.top_view import render_top_view, save_png

__all__ = ["EpisodeRecorder", "episode_strip", "is_robot_problem"]


def is_robot_problem(model) -> bool:
    """Whether ``model`` is a MuJoCo robot problem (one :func:`episode_strip` can draw)."""
    from torchrl_voila.envs.mujoco.problem import RobotProblem

    return isinstance(model, RobotProblem)


class EpisodeRecorder:
    """A policy that calls ``policy`` and records each step's ``"state"`` and ``"observation"``.

    ``states[t]`` is the state the policy acts in at step ``t``; ``observations[k]`` is the one
    received on arriving in ``states[k + 1]`` (a reset shows a zero placeholder, not kept).

    Examples:
        >>> from torchrl.envs.utils import RandomPolicy
        >>> from torchrl_voila.envs import make
        >>> env = make("target_finding", expose_state=True, seed=0)
        >>> recorder = EpisodeRecorder(RandomPolicy(env.action_spec))
        >>> _ = env.rollout(3, policy=recorder, break_when_any_done=False)
        >>> len(recorder.states), len(recorder.observations), recorder.observations[0].shape
        (3, 2, torch.Size([36]))
    """

    def __init__(self, policy) -> None:
        self.policy = policy
        self.states: list[TensorDictBase] = []
        self.observations: list[torch.Tensor] = []

    @property
    def model(self):
        return getattr(self.policy, "model", None)

    def manual_seed(self, seed: int) -> None:
        if hasattr(self.policy, "manual_seed"):
            self.policy.manual_seed(seed)

    def reset(self) -> None:
        self.states.clear()
        self.observations.clear()
        if hasattr(self.policy, "reset"):
            self.policy.reset()

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        if "state" not in tensordict.keys():
            raise KeyError("EpisodeRecorder reads the true 'state': build the env with expose_state=True")
        self.states.append(tensordict["state"].clone())
        if int(tensordict["step_count"].reshape(-1)[0]) > 0:
            self.observations.append(tensordict["observation"].clone())
        return self.policy(tensordict)


def _upscale(frame: np.ndarray, factor: int) -> np.ndarray:
    return frame.repeat(factor, axis=0).repeat(factor, axis=1)


def episode_strip(model, states, observations, *, path=None, title: str | None = None, size_px: int = 256) -> np.ndarray:
    """An RGB strip ``uint8[size_px, 2 * size_px, 3]`` of one episode (see the module docstring).

    Args:
        model: the robot problem (:func:`is_robot_problem`).
        states: the episode's true states ``s_0 .. s_T``, unbatched (the last one is drawn).
        observations: what the robot sensed on arriving in ``s_1, s_2, ...`` (camera frames
            ``uint8[3, H, W]`` or lidar ranges ``float[num_rays]``); none leaves the side blank.
        path: also write the strip there as a PNG (atomically).
        title: the top view's caption.

    Examples:
        >>> from torchrl_voila.envs.mujoco import TargetFinding
        >>> model = TargetFinding(seed=0)
        >>> state = model.initial_belief(1)["state"][0]
        >>> episode_strip(model, [state, state], [model.lidar_ranges(state.unsqueeze(0))[0]], size_px=128).shape
        (128, 256, 3)
    """
    if not is_robot_problem(model):
        raise TypeError(f"episode_strip draws the MuJoCo robot problems, not {type(model).__name__}")
    if not states or len(observations) >= len(states):
        raise ValueError(f"episode_strip needs states s_0 .. s_T and at most T observations, got "
                         f"{len(states)} states and {len(observations)} observations")
    trajectory = torch.stack([s["position"][:2].cpu() for s in states])
    top = render_top_view(model, states[-1], trajectory=trajectory, size_px=size_px,
                          title=title or f"{type(model).__name__}: {len(states) - 1} steps")
    side = np.full((size_px, size_px, 3), 255, dtype=np.uint8)
    first = observations[0] if observations else None
    if first is None:
        pass
    elif first.dtype == torch.uint8 and first.dim() == 3:  # camera frames: four of them, 2 x 2
        picks = np.linspace(0, len(observations) - 1, 4).round().astype(int)
        frame_px = first.shape[-1]
        factor = max(1, (size_px // 2) // frame_px)
        frames = [_upscale(observations[i].cpu().permute(1, 2, 0).numpy(), factor) for i in picks]
        grid = np.concatenate([np.concatenate(frames[:2], 1), np.concatenate(frames[2:], 1)], 0)
        side[: grid.shape[0], : grid.shape[1]] = grid[:size_px, :size_px]
    else:  # lidar ranges: the first scan as rays from where it was taken
        scan = render_top_view(model, states[1], lidar=first, size_px=size_px, title="first lidar scan")
        side[: scan.shape[0], : scan.shape[1]] = scan[:size_px, :size_px]
    strip = np.zeros((size_px, 2 * size_px, 3), dtype=np.uint8) + 255
    strip[: top.shape[0], : min(top.shape[1], size_px)] = top[:size_px, :size_px]
    strip[:, size_px:] = side
    if path is not None:
        save_png(strip, path)
    return strip
