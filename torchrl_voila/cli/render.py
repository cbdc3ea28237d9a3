"""``--render`` of ``voila eval`` and ``voila bench``: a PNG strip of the first episode.

The first episode (seed ``--seed``) is played once more, by the same planner on the same
seed, through :func:`~torchrl_voila.trainers.evaluation.run_episode` with an
:class:`~torchrl_voila.envs.mujoco.episode_picture.EpisodeRecorder` around the planner, and
drawn by :func:`~torchrl_voila.envs.mujoco.episode_picture.episode_strip` (top view with the
trajectory, beside the camera frames or the lidar scan). With fixed iterations the replay is
the recorded episode; with a wall-clock budget the planner's search, hence the episode, may
differ a little. Only the MuJoCo robot problems can be drawn.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable

__all__ = ["check_renderable", "render_first_episode"]


def check_renderable(model, problem: str) -> None:
    """Refuse ``--render`` for a problem that is not a MuJoCo robot problem, before any episode."""
    from torchrl_voila.envs.mujoco.episode_picture import is_robot_problem

    if not is_robot_problem(model):
        raise ValueError(f"--render draws the MuJoCo robot problems (legged_navigation, target_finding); "
                         f"{problem!r} has no top view")


def render_first_episode(problem: str, problem_kwargs: dict, planner, planner_kwargs: dict, *, seed: int,
                         path: Path, device=None, max_steps: int | None = None,
                         planner_model: Callable | None = None, env_kwargs: dict | None = None) -> Path:
    """Play episode ``seed`` of ``planner`` on ``problem`` and write its strip to ``path``
    (``env_kwargs``: the env's own arguments on top of ``problem_kwargs``, as for ``evaluate``)."""
    from torchrl_voila.envs import make, make_model
    from torchrl_voila.envs.mujoco.episode_picture import EpisodeRecorder, episode_strip
    from torchrl_voila.trainers.evaluation import build_planner, run_episode

    env = make(problem, device=device, expose_state=True, **{**problem_kwargs, **(env_kwargs or {})})
    if planner_model is not None:
        model = planner_model()
    else:
        kwargs = dict(problem_kwargs)
        if device is not None:
            kwargs.setdefault("device", device)
        model = make_model(problem, **kwargs)
    recorder = EpisodeRecorder(build_planner(planner, model, **planner_kwargs))
    result = run_episode(env, recorder, seed=seed, max_steps=max_steps)
    outcome = "success" if result.success else ("ended" if result.terminated else "truncated")
    name = planner if isinstance(planner, str) else getattr(planner, "__name__", "planner")
    episode_strip(env.model, [*recorder.states, env.true_state], recorder.observations, path=path,
                  title=f"{problem}, {name}, seed {seed}: {result.num_steps} steps, {outcome}")
    return path
