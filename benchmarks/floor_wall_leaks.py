"""How often a learned FloorPositioning transition carries the robot through a wall it pushes into.

For each wall (the four stubs and the middle wall, from each side that matters), draws
``--pushes`` states 0.5-2 cm from the wall along the whole length of that wall and pushes
into it. The true model blocks every such move. For the learned ``f_T`` it reports, at each
``--temperatures`` value of :attr:`LearnedPOMDPModel.transition_temperature`:

* *crossed*: the share of pushes whose learned next state lies on the far side of the wall
  (the belief, or a simulated robot in the planner's tree, walks through it);
* *moved*: the share that moved more than 1 cm at all (a blocked move should not move).

With ``--ode-steps N`` (a run folder with its checkpoints) it also reports the diffusion
teacher, the deterministic ODE sampler with ``N`` steps from the same noise, so the loss in
distillation shows beside the loss in the teacher itself.

Why it matters: a planner that finds a wall crossable for some noise draws learns that
repeating the push eventually gets through, and pushes against that wall for the rest of the
episode when the far side is nearer the goal (docs/results.md, "Walls and the filter").

    python benchmarks/floor_wall_leaks.py --run runs/fp
    python benchmarks/floor_wall_leaks.py --run runs/fp --temperatures 1 0.5 0 --json leaks.json
    python benchmarks/floor_wall_leaks.py --run runs/fp --ode-steps 32      # and the teacher
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from tensordict import TensorDict

from torchrl_voila.envs import LearnedPOMDPModel, make_model
from torchrl_voila.envs.problems.floor_positioning import EAST, NORTH, SOUTH, WEST

#: (name, action, x range, y range, axis the wall is across, the wall's coordinate on it)
PUSHES = (
    ("east into the lower bottom stub (x=0.4, y<0.1)", EAST, (0.38, 0.395), (0.005, 0.095), 0, 0.4),
    ("east into the upper bottom stub (x=0.4, y>0.4)", EAST, (0.38, 0.395), (0.405, 0.495), 0, 0.4),
    ("west into the lower bottom stub", WEST, (0.405, 0.42), (0.005, 0.095), 0, 0.4),
    ("east into the upper top stub (x=1.2, y>0.9)", EAST, (1.18, 1.195), (0.905, 0.995), 0, 1.2),
    ("west into the lower top stub (x=1.2, y<0.6)", WEST, (1.205, 1.22), (0.505, 0.595), 0, 1.2),
    ("north into the middle wall", NORTH, (0.1, 1.9), (0.48, 0.495), 1, 0.5),
    ("south into the middle wall", SOUTH, (0.1, 1.9), (0.505, 0.52), 1, 0.5),
)


def ode_teacher(run: Path, num_steps: int):
    """``step(position, action, omega) -> next position`` of the run's diffusion teacher."""
    from torchrl_voila.modules import ode_sample
    from torchrl_voila.trainers.checkpoint import load_checkpoint
    from torchrl_voila.trainers.config import TrainingConfig, build_networks
    from torchrl_voila.trainers.stages import restore_networks

    config = TrainingConfig(**json.loads((run / "config.json").read_text())["config"])
    task = make_model("floor_positioning")
    nets = {name: net for name, (net, _) in build_networks(2, 4, task.num_actions, config).items()}
    restore_networks(nets, load_checkpoint(run / "checkpoints" / "diffusion.pt", kind="stage"), "diffusion")
    denoiser = nets["transition_denoiser"]

    @torch.no_grad()
    def step(position, action, omega):
        sample = ode_sample(denoiser, position, action, omega, num_steps=num_steps)
        return position + sample if config.transition_residual else sample

    return step


def leaks(model: LearnedPOMDPModel, pushes: int, temperatures, seed: int = 0, teacher=None) -> list[dict]:
    """One row per wall: the learned model's crossed / moved shares at each temperature.

    ``teacher`` (:func:`ode_teacher`) adds the same figures for the diffusion teacher, from
    the same scaled noise ``tau * omega``.
    """
    exact = make_model("floor_positioning")
    gen = torch.Generator().manual_seed(seed)
    rows = []
    saved = model.transition_temperature
    try:
        for name, action, (x0, x1), (y0, y1), axis, wall in PUSHES:
            u = torch.rand(pushes, 2, generator=gen)
            position = torch.stack([x0 + (x1 - x0) * u[:, 0], y0 + (y1 - y0) * u[:, 1]], -1)
            td = TensorDict({"state": TensorDict({"position": position}, [pushes]),
                             "action": torch.full((pushes,), action, dtype=torch.long)}, [pushes])
            true_next = exact.step(td.clone(), validate=False)["next", "state", "position"]
            blocked = (true_next - position).norm(dim=-1) < 1e-6
            row = {"push": name, "blocked_by_the_true_model": float(blocked.float().mean()), "learned": {}}
            if teacher is not None:
                row["teacher"] = {}

            def shares(nxt):
                crossed = (nxt[:, axis] - wall).sign() != (position[:, axis] - wall).sign()
                moved = (nxt - position).norm(dim=-1) > 0.01
                return {"crossed": float(crossed[blocked].float().mean()), "moved": float(moved[blocked].float().mean())}

            for tau in temperatures:
                model.transition_temperature = float(tau)
                nxt = model.step(td.clone(), generator=torch.Generator().manual_seed(seed + 1),
                                 validate=False)["next", "state", "position"]
                row["learned"][f"{float(tau):g}"] = shares(nxt)
                if teacher is not None:
                    # the model's own first draw: omega ~ N(0, I) from the same seed
                    omega = torch.randn(pushes, 2, generator=torch.Generator().manual_seed(seed + 1))
                    row["teacher"][f"{float(tau):g}"] = shares(teacher(position, td["action"], float(tau) * omega))
            rows.append(row)
    finally:
        model.transition_temperature = saved
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", required=True, help="run folder of `voila train` or a learned_model.pt")
    parser.add_argument("--pushes", type=int, default=4000, help="pushes per wall")
    parser.add_argument("--temperatures", type=float, nargs="+", default=[1.0, 0.5, 0.0])
    parser.add_argument("--ode-steps", type=int, default=None,
                        help="also the diffusion teacher with this many ODE steps (needs the run folder)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", default=None, help="also write the figures to this file")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    path = args.run if args.run.endswith(".pt") else f"{args.run}/learned_model.pt"
    # the task, not the problem recorded in the file (a run may record a wider collection region)
    model = LearnedPOMDPModel.load(path, make_model("floor_positioning"))
    teacher = None
    if args.ode_steps is not None:
        if args.run.endswith(".pt"):
            parser.error("--ode-steps needs the run folder (its checkpoints), not a learned_model.pt")
        teacher = ode_teacher(Path(args.run), args.ode_steps)
    rows = leaks(model, args.pushes, args.temperatures, seed=args.seed, teacher=teacher)
    for part in ("learned", "teacher") if teacher is not None else ("learned",):
        label = "f_T" if part == "learned" else f"the ODE teacher, {args.ode_steps} steps"
        header = "  ".join(f"tau={t:g} crossed/moved" for t in args.temperatures)
        print(f"{label}\n{'push (0.5-2 cm from the wall; all blocked)':50s} {header}")
        for row in rows:
            cells = "  ".join(f"{v['crossed']:>10.3f} / {v['moved']:.3f}" for v in row[part].values())
            print(f"{row['push']:50s} {cells}")
    if args.json:
        from torchrl_voila.io.atomic import atomic_write_json

        atomic_write_json(args.json, {"run": path, "pushes": args.pushes, "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
