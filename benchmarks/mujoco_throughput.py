"""Throughput of the MuJoCo robot problems: ``model.step`` states/s per batch size (physics,
observation and reward together), the physics alone, and the sensors alone (camera frames/s,
lidar scans/s), median of ``--repeats`` calls.

Each rate is given per wall-clock second and per CPU second of this process (all its threads,
``time.process_time``): on a machine shared with other jobs the wall-clock rate is a lower
bound, while the CPU-time rate stays close to what one core gives when it is not shared.

    python benchmarks/mujoco_throughput.py --batch-sizes 1 64 1024 --threads 1 2
    python benchmarks/mujoco_throughput.py --problems target_finding --robot quadruped
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import torch
from tensordict import TensorDict


def timed(fn, repeats: int) -> tuple[float, float]:
    """Median ``(wall seconds, CPU seconds)`` of one call."""
    fn()  # warm-up: renderer context, rollout thread pool
    walls, cpus = [], []
    for _ in range(repeats):
        start, cpu = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - start)
        cpus.append(time.process_time() - cpu)
    return statistics.median(walls), statistics.median(cpus)


def measure(problem: str, robot: str, batch: int, threads: int, repeats: int) -> dict:
    from torchrl_voila.envs import make_model

    model = make_model(problem, robot=robot, num_threads=threads, seed=0)
    belief = model.initial_belief(batch, generator=torch.Generator().manual_seed(0))
    action = torch.randint(model.num_actions, (batch,), generator=torch.Generator().manual_seed(1))
    td = TensorDict({"state": belief["state"], "action": action}, batch_size=[batch])
    step_s, step_cpu = timed(lambda: model.step(td.clone(), validate=False), repeats)
    qpos, qvel, mocap = model.physics(belief["state"])
    command = model.commands.velocities[action].double().numpy()
    physics_s, physics_cpu = timed(lambda: model.robot.execute(model.simulator, qpos, qvel, command,
                                                               model.commands.decision_time, mocap), repeats)
    if hasattr(model, "render_frames"):
        sensor, (sensor_s, sensor_cpu) = "camera frames", timed(lambda: model.render_frames(belief["state"]), repeats)
    else:
        sensor, (sensor_s, sensor_cpu) = "lidar scans", timed(lambda: model.lidar_ranges(belief["state"]), repeats)
    return {
        "problem": problem, "robot": robot, "batch": batch, "threads": threads,
        "step_states_per_s": batch / step_s, "physics_states_per_s": batch / physics_s,
        "sensor": sensor, "sensor_per_s": batch / sensor_s,
        "step_states_per_cpu_s": batch / max(step_cpu, 1e-9), "physics_states_per_cpu_s": batch / max(physics_cpu, 1e-9),
        "sensor_per_cpu_s": batch / max(sensor_cpu, 1e-9),
        "physics_steps_per_decision": model.robot.steps_per_decision(model.commands.decision_time),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problems", nargs="+", default=["legged_navigation", "target_finding"])
    parser.add_argument("--robot", default="base")
    parser.add_argument("--batch-sizes", nargs="+", type=int, default=[1, 64, 1024])
    parser.add_argument("--threads", nargs="+", type=int, default=[2])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", help="write the rows here")
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows = []
    for problem in args.problems:
        for threads in args.threads:
            for batch in args.batch_sizes:
                row = measure(problem, args.robot, batch, threads, args.repeats)
                rows.append(row)
                print(f"{problem:18s} {args.robot:9s} threads {threads} batch {batch:5d}: step "
                      f"{row['step_states_per_s']:7.0f} states/s ({row['step_states_per_cpu_s']:7.0f} per CPU s), "
                      f"physics {row['physics_states_per_s']:7.0f} ({row['physics_states_per_cpu_s']:7.0f}) states/s "
                      f"({row['physics_steps_per_decision']} steps each), {row['sensor']} "
                      f"{row['sensor_per_s']:6.0f}/s ({row['sensor_per_cpu_s']:6.0f})", flush=True)
    if args.json:
        from torchrl_voila.io.atomic import atomic_write_json

        atomic_write_json(args.json, rows)


if __name__ == "__main__":
    main()
