"""robot="quadruped": dm-control's quadruped in both problems, its state, its gait controller."""
import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from torchrl_voila.envs import make
from torchrl_voila.envs.mujoco import COMMAND_NAMES, LeggedNavigation, TargetFinding
from torchrl_voila.envs.mujoco.commands import FORWARD, SLOW_FORWARD
from torchrl_voila.envs.mujoco.geometry import rotation_from_6d
from torchrl_voila.envs.mujoco.legged_navigation import WALL_CONFIGS, WALL_X

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def legged():
    return LeggedNavigation(robot="quadruped", seed=0, num_threads=1)


def standing(model, xy, yaw=0.0, **task):
    """States of the standing robot at hand-placed poses, the task leaves from the model's belief."""
    xy = torch.tensor(xy, dtype=torch.float32).reshape(-1, 2)
    n = xy.shape[0]
    state = model.initial_belief(n, generator=torch.Generator().manual_seed(0))["state"]
    for key, value in model.robot.initial_state(xy, torch.full((n,), float(yaw))).items():
        state.set(key, value)
    for key, value in task.items():
        state.set(key, torch.as_tensor(value).expand_as(state[key]).clone())
    return state


def step(model, state, action, seed=0):
    td = TensorDict({"state": state, "action": torch.as_tensor(action).expand(state.batch_size[0]).clone()},
                    batch_size=state.batch_size)
    return model.step(td, generator=torch.Generator().manual_seed(seed))["next"]


def test_state_holds_the_joints_and_round_trips_through_physics(legged):
    robot = legged.robot
    assert robot.num_joints == 16
    assert legged.state_spec["joint_position"].shape == (16,) and legged.state_spec["joint_velocity"].shape == (16,)
    # Scaled to the footprint: the standing toes lie inside the 0.4 m disc.
    assert 0.3 < robot.scale * 0.92 <= legged.robot.radius + 1e-6
    state = standing(legged, [(-8.0, 0.0), (-7.0, 1.0)], yaw=2.5)
    state["joint_velocity"][1, 3] = 0.7
    state["angular_velocity"][0] = torch.tensor([0.1, -0.2, 0.3])
    qpos, qvel = robot.to_physics(state)
    assert qpos.shape == (2, legged.mj_model.nq) and qvel.shape == (2, legged.mj_model.nv)
    back = robot.from_physics(qpos, qvel, "cpu")
    for key, value in back.items():
        assert torch.allclose(value, state[key], atol=1e-5), key
    assert torch.allclose(legged.robot_xy_yaw(state)[1], torch.tensor([2.5, 2.5]))


def test_scene_builds_with_the_quadruped_for_every_wall_configuration(legged):
    names = [legged.mj_model.body(i).name for i in range(legged.mj_model.nbody)]
    assert "robot/base" in names and "robot/toe_front_left" in names
    for config in sorted(WALL_CONFIGS):
        state = standing(legged, [(-8.0, 0.0)], wall_config=config)
        mocap = legged.physics(state)[2][0]
        assert mocap[legged._mocap_ids[0], :2].tolist() == [WALL_X[0], WALL_CONFIGS[config][0]]
    frames = legged.render_frames(standing(legged, [(-8.0, 0.0), (-8.0, 0.0)], wall_config=1))
    assert frames.shape == (2, 3, 32, 32) and frames.dtype == torch.uint8
    # The camera looks ahead at the same height as the base robot's, so from the same pose it
    # sees nearly the same frame (not the sky, the ground or its own body).
    base = LeggedNavigation(wall_config=1, num_threads=0)
    seen = base.render_frames(base.initial_belief(1, generator=torch.Generator().manual_seed(0))["state"].update(
        base.robot.initial_state(torch.tensor([[-8.0, 0.0]]), torch.zeros(1))))
    assert (frames[0].float() - seen[0].float()).abs().mean() < 12


def test_steps_batched_deterministic_and_upright_under_each_command(legged):
    n = len(COMMAND_NAMES)
    state = standing(legged, [(-8.0, -4.0)] * n)
    action = torch.arange(n)
    for _ in range(3):
        out = step(legged, state, action, seed=1)
        state = out["state"]
        assert legged.state_spec.is_in(state[0])
        up = rotation_from_6d(state["orientation"])[:, 2, 2]
        assert (up > math.cos(math.radians(45))).all(), up  # no command tips it over
        assert (state["position"][:, 2] > 0.6 * legged.robot.standing_height).all()  # nor lets it sit down
    assert (out["reward"] == -1).all()
    again = standing(legged, [(-8.0, -4.0)] * n)
    for _ in range(3):
        again = step(legged, again, action, seed=1)["state"]
    assert (again == state).all()  # same generator, same batch: the same physics
    # A row stepped alone gives what it gave in the batch (threads and batching change nothing).
    quiet = LeggedNavigation(robot="quadruped", actuation_noise=(0, 0, 0), seed=0, num_threads=2)
    batch = step(quiet, standing(quiet, [(-8.0, -4.0)] * 3), torch.tensor([0, 2, 4]))["state"]
    alone = step(quiet, standing(quiet, [(-8.0, -4.0)]), torch.tensor([2]))["state"]
    assert torch.allclose(batch[1:2]["position"], alone["position"], atol=1e-6)


@pytest.mark.parametrize("command, tolerance", [(FORWARD, 0.45), (SLOW_FORWARD, 0.2)])
def test_tracks_forward_commands(legged, command, tolerance):
    """Walking (after the first decision from rest), the mean forward speed is within 45 % of
    ``forward`` (1 m/s: the walk saturates near 0.6 m/s) and 20 % of ``slow_forward``, and the
    heading drifts less than 0.25 rad per decision on average (the tracking benchmark's
    numbers are in docs/problems.md)."""
    n, t = 4, legged.commands.decision_time
    target = float(legged.commands.velocities[command, 0])
    state = step(legged, standing(legged, [(-8.0, -4.0)] * n), command, seed=0)["state"]
    speeds, drifts = [], []
    for decision in range(3):
        nxt = step(legged, state, command, seed=10 + decision)["state"]
        (xy0, yaw0), (xy1, yaw1) = legged.robot_xy_yaw(state), legged.robot_xy_yaw(nxt)
        turn = torch.remainder(yaw1 - yaw0 + math.pi, 2 * math.pi) - math.pi
        mid = yaw0 + 0.5 * turn
        delta = xy1 - xy0
        speeds.append((delta[:, 0] * mid.cos() + delta[:, 1] * mid.sin()) / t)
        drifts.append(turn.abs())
        state = nxt
    speed, drift = torch.cat(speeds).mean(), torch.cat(drifts).mean()
    assert abs(speed - target) < tolerance * target, (speed, target)
    assert drift < 0.25, drift


def test_both_problems_run_as_envs_with_the_quadruped():
    env = make("target_finding", robot="quadruped", batch_size=[2], seed=0, expose_state=True, num_threads=1)
    check_env_specs(env)
    rollout = env.rollout(3, break_when_any_done=False)
    assert rollout["next", "observation"].shape == (2, 3, 36)
    assert rollout["next", "state", "joint_position"].shape == (2, 3, 16)
    assert env.model.robot.radius == 0.25 and isinstance(env.model, TargetFinding)
    env = make("legged_navigation", robot="quadruped", wall_config=2, seed=0, num_threads=1)
    td = env.rand_step(env.reset())
    assert td["next", "observation"].shape == (3, 32, 32)
