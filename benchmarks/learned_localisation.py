"""Does a learned likelihood localise? The true pose against displaced copies of it, per frame.

For each of ``--frames`` fresh states per wall configuration (drawn anywhere in the scene,
facing anywhere, one random command later: ``s'`` with the velocities an episode has), the
real camera frame ``o`` of ``s'`` is scored by ``l(o | s'')`` for ``s''`` on a grid of pose
offsets of ``s'`` (``x`` and ``y`` offsets in ``--offsets`` metres, headings in
``--heading-offsets`` radians; velocities and wall configuration kept; offset 0 in all three
is ``s'`` itself). A likelihood that localises ranks ``s'`` first and puts its posterior over
the grid near ``s'``. Printed per configuration, for the learned model and the exact model
side by side:

- ``first``: how often ``s'`` scores strictly above every displaced copy (%);
- ``error``: the posterior-expected position error over the grid (m),
  ``sum_c w_c |xy_c - xy'|`` with ``w = softmax(score)``; a flat score gives the grid's mean
  offset (1.60 m for the default grid), a perfect one 0;
- ``margin``: the median of ``score(s') - max score(displaced)`` (nats; > 0 when ``s'`` is first).

With ``--encoder-ceiling`` a third pair of columns scores the copies by the model's own encoder:
``-|E(render(s'')) - E(o)|^2 / (2 sigma^2)``, the rendered noise-free frame of each copy encoded,
``sigma^2`` per latent feature the mean of ``|E(render(s')) - E(o)|^2 / latent_dim`` over the
frames (the pixel noise as the latent sees it). It is what a likelihood on that latent could
reach if it knew the renderer: near the exact model's figures the latent holds the pose, and
a learned likelihood far below them has not learned it.

The learned model is scored as the filter scores particles (``observation_log_prob``: the
frame encoded by the model's encoder, ``likelihood_exponent`` of ``--likelihood-exponent``,
default 1, so the numbers are the likelihood as trained), the exact model by its own
``observation_log_prob`` (a rendered frame per candidate).

Usage::

    python benchmarks/learned_localisation.py --run RUN --problem legged_navigation --frames 60 --configs 1 2 3
    python benchmarks/learned_localisation.py --run RUN --frames 20 --configs 1 --no-exact   # learned only
    python benchmarks/learned_localisation.py --run RUN --json out.json                      # also write the numbers
    python benchmarks/learned_localisation.py --run RUN --encoder-ceiling                    # what the latent allows
"""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import torch

from torchrl_voila.envs import LearnedPOMDPModel, make_model
from torchrl_voila.envs.mujoco.geometry import yaw_from_6d, yaw_to_6d
from torchrl_voila.io.atomic import atomic_write_json

#: Start anywhere in the scene, facing anywhere (the data's exploration start).
_EXPLORATION = {"start_region": (-9.5, 9.5, -9.5, 9.5), "initial_yaw": None}


def pose_grid(offsets, heading_offsets) -> torch.Tensor:
    """``[C, 3]`` rows ``(dx, dy, dyaw)`` of every combination, the zero offset first.

    Examples:
        >>> grid = pose_grid([0.0, 0.5, -0.5], [0.0, 0.5])
        >>> grid.shape, grid[0].tolist()
        (torch.Size([18, 3]), [0.0, 0.0, 0.0])
    """
    xy = torch.tensor([float(v) for v in offsets])
    yaw = torch.tensor([float(v) for v in heading_offsets])
    grid = torch.cartesian_prod(xy, xy, yaw)
    is_zero = (grid == 0).all(-1)
    if int(is_zero.sum()) != 1:
        raise ValueError("pose_grid: the offsets must hold 0 exactly once in each of x/y and heading")
    return torch.cat([grid[is_zero], grid[~is_zero]])


def displaced(state, grid: torch.Tensor):
    """``[N, C]`` copies of the flat states ``state`` ``[N]`` moved by each pose offset of ``grid``."""
    n, c = state.batch_size[0], grid.shape[0]
    out = state.unsqueeze(1).expand(n, c).clone()
    position = out["position"].clone()
    position[..., 0] += grid[:, 0]
    position[..., 1] += grid[:, 1]
    yaw = yaw_from_6d(state["orientation"]).unsqueeze(1) + grid[:, 2]
    out.set("position", position)
    out.set("orientation", yaw_to_6d(yaw.reshape(-1)).reshape(n, c, -1).to(position.dtype))
    return out


def fresh_frames(problem: str, config: int, frames: int, seed: int, problem_kwargs: dict):
    """``frames`` non-terminal ``(s', a, o)`` of the real problem in wall configuration ``config``."""
    task = make_model(problem, **{**problem_kwargs, **_EXPLORATION, "wall_config": config}, seed=seed)
    gen = torch.Generator().manual_seed(seed)
    draws = task.initial_belief(2 * frames, generator=gen)
    num_actions = int(task.action_spec.n)
    draws["action"] = torch.randint(num_actions, (2 * frames,), generator=gen)
    task.step(draws, generator=gen)
    keep = (~draws["next", "terminated"].reshape(-1)).nonzero().squeeze(-1)[:frames]
    if keep.numel() < frames:
        raise RuntimeError(f"fresh_frames: only {keep.numel()} of {2 * frames} random steps did not terminate")
    return task, draws["next", "state"][keep], draws["action"][keep], draws["next", "observation"][keep]


def localisation(model, next_state, action, observation, grid: torch.Tensor, chunk: int = 4096) -> dict:
    """Scores of the displaced copies ``[N, C]`` under ``model`` and their summary (see the module docstring)."""
    n, c = action.shape[0], grid.shape[0]
    candidates = displaced(next_state, grid).reshape(n * c)
    encode = getattr(model, "encode_observation", None)
    observation = encode(observation) if encode is not None else observation  # a frame once, not per copy
    obs = observation.unsqueeze(1).expand(n, c, *observation.shape[1:]).reshape(n * c, *observation.shape[1:])
    act = action.unsqueeze(1).expand(n, c).reshape(n * c)
    scores = torch.cat([
        model.observation_log_prob(candidates[i:i + chunk], act[i:i + chunk], obs[i:i + chunk], validate=False)
        for i in range(0, n * c, chunk)
    ]).reshape(n, c).double()
    return _summary(scores, grid)


def encoder_ceiling(task, model, next_state, action, observation, grid: torch.Tensor, chunk: int = 4096) -> dict:
    """:func:`localisation`'s summary for the latent-distance score of rendered copies (module docstring)."""
    n, c = action.shape[0], grid.shape[0]
    candidates = displaced(next_state, grid).reshape(n * c)
    with torch.no_grad():
        latent = torch.cat([model.encode_observation(task.render_frames(candidates[i:i + chunk]))
                            for i in range(0, n * c, chunk)]).reshape(n, c, -1)
        real = model.encode_observation(observation)
    squared = (latent - real.unsqueeze(1)).square().sum(-1).double()  # [N, C]
    sigma2 = squared[:, 0].mean() / latent.shape[-1]
    return _summary(-squared / (2 * sigma2), grid)


def _summary(scores: torch.Tensor, grid: torch.Tensor) -> dict:
    """``first_pct``, ``expected_error_m``, ``median_margin_nats`` of scores ``[N, C]`` (candidate 0 true)."""
    distance = grid[:, :2].double().norm(dim=-1)  # [C]
    weights = scores.softmax(-1)
    margin = scores[:, 0] - scores[:, 1:].max(-1).values
    return {
        "first_pct": 100.0 * float((margin > 0).double().mean()),
        "expected_error_m": float((weights * distance).sum(-1).mean()),
        "median_margin_nats": float(margin.median()),
        "flat_error_m": float(distance.mean()),
    }


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--run", required=True, help="run folder of `voila train` (or its learned_model.pt)")
    parser.add_argument("--problem", default="legged_navigation")
    parser.add_argument("--problem-arg", action="append", default=[], metavar="KEY=VALUE",
                        help="constructor argument of the real problem (JSON value), e.g. robot=\"base\"")
    parser.add_argument("--frames", type=int, default=60, help="frames per configuration (default 60)")
    parser.add_argument("--configs", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    parser.add_argument("--offsets", type=float, nargs="+", default=[0.0, 0.5, -0.5, 1.0, -1.0, 2.0, -2.0],
                        help="x and y offsets (m), 0 among them")
    parser.add_argument("--heading-offsets", type=float, nargs="+", default=[0.0, 0.5, -0.5],
                        help="heading offsets (rad), 0 among them")
    parser.add_argument("--likelihood-exponent", type=float, default=1.0)
    parser.add_argument("--no-exact", action="store_true", help="skip the exact model (it renders every candidate)")
    parser.add_argument("--encoder-ceiling", action="store_true",
                        help="also score the copies by the latent distance of their encoded renderings")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    problem_kwargs = {}
    for item in args.problem_arg:
        key, _, value = item.partition("=")
        problem_kwargs[key] = json.loads(value)
    path = Path(args.run)
    path = path / "learned_model.pt" if path.is_dir() else path
    grid = pose_grid(args.offsets, args.heading_offsets)
    results = {"run": str(path), "frames": args.frames, "candidates": grid.shape[0], "configs": {}}
    print(f"{path}: {args.frames} frames per configuration, {grid.shape[0]} poses each "
          f"(the true one and {grid.shape[0] - 1} displaced); likelihood exponent {args.likelihood_exponent:g}")
    print(f"{'config':>6} | {'learned first %':>15} {'error m':>8} {'margin':>7} | {'exact first %':>13} {'error m':>8} "
          f"{'margin':>7}" + (f" | {'encoder first %':>15} {'error m':>8} {'margin':>7}" if args.encoder_ceiling else ""))
    for config in args.configs:
        task, next_state, action, observation = fresh_frames(args.problem, config, args.frames,
                                                             args.seed * 1000 + config, problem_kwargs)
        learned = LearnedPOMDPModel.load(path, task, likelihood_exponent=args.likelihood_exponent)
        row = {"learned": localisation(learned, next_state, action, observation, grid)}
        if not args.no_exact:
            row["exact"] = localisation(task, next_state, action, observation, grid)
        if args.encoder_ceiling:
            row["encoder_ceiling"] = encoder_ceiling(task, learned, next_state, action, observation, grid)
        results["configs"][config] = row
        cells = []
        for name, width in (("learned", 15), ("exact", 13), ("encoder_ceiling", 15)):
            part = row.get(name)
            if part is None and name == "encoder_ceiling":
                continue
            cells.append(f"{part['first_pct']:{width}.1f} {part['expected_error_m']:8.2f} {part['median_margin_nats']:7.2f}"
                         if part else f"{'-':>{width}} {'-':>8} {'-':>7}")
        print(f"{config:>6} | " + " | ".join(cells), flush=True)
    print(f"(a flat score's error: {float(grid[:, :2].norm(dim=-1).mean()):.2f} m)")
    if args.json is not None:
        atomic_write_json(args.json, results)
    return results


if __name__ == "__main__":
    main()
