"""Command tracking of a MuJoCo robot: how far each of the six commands' decisions land from
ideal tracking (the commands' exact unicycle arcs, :meth:`CommandSet.unicycle`).

For each command, ``--rollouts`` robots start at rest in open ground and hold that command for
``--decisions`` decisions (actuation noise as the problem sets it); per decision it records the
body-frame forward speed (chord over the decision time, in the heading halfway through) and
the yaw rate, their errors against the command, the distance and heading error of the reached
pose against the unicycle prediction from the decision's start, and whether the body stayed
upright (torso z axis within 30 degrees of vertical). The first decision starts from rest, so
it is reported apart ("from rest") from the others ("walking").

``--falls N`` adds a stress test: ``--rollouts`` x 8 robots near the open ground, facing
anywhere, take N decisions of uniformly random commands; it reports the fraction whose torso
ever tilted more than 30 and more than 60 degrees from upright (the latter: fallen over).
``--robot-option KEY=VALUE`` passes the robot's arguments (e.g. the quadruped's old trot:
``gait=trot reach_gain=0 swing_lift=1.3 max_amplitude=0.45 heading_feedback=0.5 stance_lift=0.4``,
``stance_lift=0.2`` in TargetFinding).

    python benchmarks/mujoco_tracking.py --problem legged_navigation --robot quadruped
    python benchmarks/mujoco_tracking.py --problem target_finding --robot quadruped --json tf.json
    python benchmarks/mujoco_tracking.py --problem legged_navigation --falls 30 --rollouts 8
"""
from __future__ import annotations

import argparse
import math

import torch
from tensordict import TensorDict

PROBLEMS = ("legged_navigation", "target_finding")


def track(model, problem: str, decisions: int, rollouts: int, seed: int) -> list[dict]:
    from torchrl_voila.envs.mujoco.commands import COMMAND_NAMES
    from torchrl_voila.envs.mujoco.geometry import rotation_from_6d

    num = len(COMMAND_NAMES)
    n = num * rollouts
    generator = torch.Generator().manual_seed(seed)
    state = model.initial_belief(n, generator=generator)["state"]
    x, y = model.open_ground
    xy = torch.tensor([[x, y]]).expand(n, 2).clone()
    heading = torch.zeros(n)
    for key, value in model.robot.initial_state(xy, heading).items():
        state.set(key, value)
    action = torch.arange(num).repeat_interleave(rollouts)
    commands = model.commands
    v_cmd, w_cmd = commands.velocities[action, 0], commands.velocities[action, 2]
    t = commands.decision_time
    records = []
    for decision in range(decisions):
        out = model.step(TensorDict({"state": state, "action": action}, batch_size=[n]), generator=generator)
        nxt = out["next", "state"]
        xy0, yaw0 = model.robot_xy_yaw(state)
        xy1, yaw1 = model.robot_xy_yaw(nxt)
        turn = torch.remainder(yaw1 - yaw0 + math.pi, 2 * math.pi) - math.pi
        mid = yaw0 + 0.5 * turn
        delta = xy1 - xy0
        forward = (delta[:, 0] * mid.cos() + delta[:, 1] * mid.sin()) / t
        ideal_xy, ideal_yaw = commands.unicycle(xy0, yaw0, action)
        upright = rotation_from_6d(nxt["orientation"])[:, 2, 2] > math.cos(math.radians(30))
        records.append({
            "forward": forward, "rate": turn / t, "position_error": (xy1 - ideal_xy).norm(dim=-1),
            "heading_error": (torch.remainder(yaw1 - ideal_yaw + math.pi, 2 * math.pi) - math.pi).abs(),
            "upright": upright,
        })
        state = nxt
    rows = []
    for command, name in enumerate(COMMAND_NAMES):
        rows_of = action == command
        for label, picks in (("from rest", records[:1]), ("walking", records[1:])):
            if not picks:
                continue
            cat = {key: torch.cat([r[key][rows_of] for r in picks]) for key in picks[0]}
            rows.append({
                "command": name, "phase": label,
                "commanded_forward": float(v_cmd[rows_of][0]), "commanded_rate": float(w_cmd[rows_of][0]),
                "forward_mean": float(cat["forward"].mean()),
                "forward_abs_error": float((cat["forward"] - v_cmd[rows_of][0]).abs().mean()),
                "rate_mean": float(cat["rate"].mean()),
                "rate_abs_error": float((cat["rate"] - w_cmd[rows_of][0]).abs().mean()),
                "position_error": float(cat["position_error"].mean()),
                "heading_error": float(cat["heading_error"].mean()),
                "upright": float(cat["upright"].float().mean()),
            })
    return rows


def falls(model, problem: str, robots: int, decisions: int, seed: int) -> dict:
    """Fractions of ``robots`` that tilted past 30 and 60 degrees under random commands."""
    from torchrl_voila.envs.mujoco.geometry import rotation_from_6d

    generator = torch.Generator().manual_seed(seed)
    state = model.initial_belief(robots, generator=generator)["state"]
    x, y = model.open_ground
    xy = torch.tensor([[x, y]]) + 0.3 * (2 * torch.rand(robots, 2, generator=generator) - 1)
    heading = math.pi * (2 * torch.rand(robots, generator=generator) - 1)
    for key, value in model.robot.initial_state(xy, heading).items():
        state.set(key, value)
    worst = torch.zeros(robots)
    for _ in range(decisions):
        action = torch.randint(model.num_actions, (robots,), generator=generator)
        state = model.step(TensorDict({"state": state, "action": action}, batch_size=[robots]),
                           generator=generator)["next", "state"]
        tilt = torch.rad2deg(torch.arccos(rotation_from_6d(state["orientation"])[:, 2, 2].clamp(-1, 1)))
        worst = torch.maximum(worst, tilt)
    return {"robots": robots, "decisions": decisions, "tilted_30": float((worst > 30).float().mean()),
            "fallen_60": float((worst > 60).float().mean())}


def _option(text: str):
    key, _, value = text.partition("=")
    try:
        return key, float(value)
    except ValueError:
        return key, value


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problem", default="legged_navigation", choices=PROBLEMS)
    parser.add_argument("--robot", default="quadruped")
    parser.add_argument("--decisions", type=int, default=6)
    parser.add_argument("--rollouts", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--falls", type=int, default=0, help="decisions of the random-command stress test (0: none)")
    parser.add_argument("--robot-option", action="append", default=[], metavar="KEY=VALUE",
                        help="an argument of the robot (repeatable)")
    parser.add_argument("--json", help="write the rows here")
    args = parser.parse_args()
    torch.set_num_threads(1)
    from torchrl_voila.envs import make_model

    options = dict(_option(text) for text in args.robot_option)
    model = make_model(args.problem, robot=args.robot, seed=args.seed, robot_options=options)
    rows = track(model, args.problem, args.decisions, args.rollouts, args.seed)
    print(f"{args.problem}, robot={args.robot}: {args.rollouts} rollouts x {args.decisions} decisions of "
          f"{model.commands.decision_time} s per command")
    for row in rows:
        print(f"{row['command']:13s} {row['phase']:9s} forward {row['forward_mean']:+.2f} m/s (cmd "
              f"{row['commanded_forward']:.2f}, |err| {row['forward_abs_error']:.2f})  yaw rate "
              f"{row['rate_mean']:+.2f} rad/s (cmd {row['commanded_rate']:+.2f}, |err| {row['rate_abs_error']:.2f})  "
              f"pose err {row['position_error']:.3f} m {row['heading_error']:.3f} rad  upright {row['upright']:.2f}",
              flush=True)
    if args.falls:
        row = falls(model, args.problem, 8 * args.rollouts, args.falls, args.seed)
        rows.append(row)
        print(f"random commands: {row['robots']} robots x {row['decisions']} decisions: tilted past 30 deg "
              f"{row['tilted_30']:.2f}, past 60 deg (fallen) {row['fallen_60']:.2f}", flush=True)
    if args.json:
        from torchrl_voila.io.atomic import atomic_write_json

        atomic_write_json(args.json, rows)


if __name__ == "__main__":
    main()
