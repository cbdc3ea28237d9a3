"""LeggedNavigation on MuJoCo: scene, physics, camera, rewards, errors, env and collector."""
import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from torchrl_voila.envs import POMDPInputError, make
from torchrl_voila.envs.mujoco import LeggedNavigation
from torchrl_voila.envs.mujoco.commands import FORWARD, TURN_LEFT
from torchrl_voila.envs.mujoco.geometry import yaw_to_6d
from torchrl_voila.envs.mujoco.legged_navigation import WALL_CONFIGS, WALL_HALF, WALL_X

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def model():
    return LeggedNavigation(seed=0, num_threads=1)


def placed(model, xy, yaw, wall_config):
    """States at hand-placed poses, at rest."""
    xy = torch.tensor(xy, dtype=torch.float32).reshape(-1, 2)
    n = xy.shape[0]
    state = model.robot.initial_state(xy, torch.full((n,), float(yaw)))
    state["wall_config"] = torch.as_tensor(wall_config, dtype=torch.long).expand(n).clone()
    return TensorDict(state, batch_size=[n])


def step(model, state, action, seed=0):
    td = TensorDict({"state": state, "action": torch.as_tensor(action).expand(state.batch_size[0]).clone()},
                    batch_size=state.batch_size)
    return model.step(td, generator=torch.Generator().manual_seed(seed))["next"]


@pytest.mark.parametrize("config", sorted(WALL_CONFIGS))
def test_scene_builds_with_each_wall_configuration(config):
    model = LeggedNavigation(wall_config=config, num_threads=0)
    belief = model.initial_belief(8)
    assert (belief["state", "wall_config"] == config).all()
    # The mocap walls stand where the configuration says.
    mocap = model.physics(belief["state"][:1])[2][0]
    ids = model._mocap_ids
    assert mocap[ids[0], :2].tolist() == [WALL_X[0], WALL_CONFIGS[config][0]]
    assert mocap[ids[1], :2].tolist() == [WALL_X[1], WALL_CONFIGS[config][1]]
    # Starts lie in the 2.3 x 5.25 m region on the left, facing +x, at rest.
    xy = belief["state", "position"][:, :2]
    assert ((xy[:, 0] >= -9.0) & (xy[:, 0] <= -6.7) & (xy[:, 1].abs() <= 2.625)).all()
    assert torch.allclose(belief["state", "orientation"], yaw_to_6d(torch.zeros(8)))


def test_collision_and_goal_on_hand_placed_states(model):
    # Wall A (x = -3, half width 0.15) spans y in [-4, 10] in configuration 1, y in [-10, 4] in 3.
    near_wall_a = (WALL_X[0] - WALL_HALF[0] - 0.35, 5.0)
    states = placed(model, [near_wall_a, near_wall_a, (7.5, -6.0), (-8.0, 0.0)], 0.0, [1, 3, 1, 1])
    reward, terminated = model.reward_and_termination(states, torch.zeros(4, dtype=torch.long), states)
    assert reward.tolist() == [-500.0, -1.0, 500.0, -1.0]
    assert terminated.tolist() == [True, False, True, False]
    assert model.is_success(states).tolist() == [False, False, True, False]


def test_physics_stops_the_robot_at_a_wall_and_counts_the_collision(model):
    start = placed(model, [(-3.8, 5.0), (-3.8, 5.0)], 0.0, [1, 3])
    nxt = step(model, start, FORWARD)
    x = nxt["state", "position"][:, 0]
    touching = WALL_X[0] - WALL_HALF[0] - model.robot.radius
    assert touching - 0.01 < x[0] < touching + 0.05  # held at the wall (soft contact: a few cm)
    assert x[1] > touching + 0.15  # no wall there: it drives on, 0.45 m
    assert nxt["terminated"].tolist() == [True, False]
    assert nxt["reward"].tolist() == [-500.0, -1.0]


def test_commands_move_as_specified(model):
    start = placed(model, [(-8.0, 0.0)] * 2, 0.0, 2)
    nxt = step(model, start, torch.tensor([FORWARD, TURN_LEFT]))
    xy, yaw = model.robot_xy_yaw(nxt["state"])
    # Forward 1 m/s for 0.5 s after a 0.05 s tracking lag; noise 0.05 m/s.
    assert 0.35 < float(xy[0, 0] + 8.0) < 0.55 and abs(float(xy[0, 1])) < 0.05
    # A turn in place at 1 rad/s: about 0.45 rad, hardly any displacement.
    assert 0.35 < float(yaw[1]) < 0.55 and float((xy[1] - torch.tensor([-8.0, 0.0])).norm()) < 0.05


def test_camera_frames(model):
    poses = placed(model, [(-8.0, 0.0), (-8.0, 0.0), (-8.0, 0.0)], -0.6, [1, 3, 1])
    poses["orientation"][2] = yaw_to_6d(torch.tensor(0.6))
    frames = model.render_frames(poses)
    assert frames.shape == (3, 3, 32, 32) and frames.dtype == torch.uint8
    # Pixels that change by more than 40 grey levels in some channel.
    changed = ((frames.float() - frames[0].float()).abs().amax(1) > 40).sum(dim=(1, 2))
    assert changed[1] >= 10  # same pose, configuration 3: wall A's lower end instead of its gap
    assert changed[2] >= 100  # same configuration, another heading
    obs = step(model, poses, TURN_LEFT)["observation"]
    assert obs.shape == (3, 3, 32, 32) and obs.dtype == torch.uint8


def test_likelihood_prefers_the_true_state(model):
    truth = placed(model, [(-8.0, 0.0)], -0.6, 1)
    obs = step(model, truth, FORWARD)
    candidates = torch.cat([obs["state"], obs["state"].clone(), obs["state"].clone()])
    candidates["wall_config"][1] = 3
    candidates["position"][2, 1] += 1.0
    log_prob = model.observation_log_prob(candidates, torch.zeros(3, dtype=torch.long),
                                          obs["observation"].expand(3, 3, 32, 32))
    assert log_prob[0] > log_prob[1] and log_prob[0] > log_prob[2]


def test_batched_steps_are_deterministic_under_a_seed(model):
    belief = model.initial_belief(6, generator=torch.Generator().manual_seed(3))
    action = torch.arange(6)
    a = step(model, belief["state"], action, seed=5)
    b = step(model, belief["state"].clone(), action, seed=5)
    c = step(model, belief["state"].clone(), action, seed=6)
    assert (a == b).all()
    assert not torch.equal(a["state", "position"], c["state", "position"])  # actuation noise


def test_bad_inputs_give_clear_errors(model):
    state = placed(model, [(-8.0, 0.0)], 0.0, 1)
    with pytest.raises(POMDPInputError, match=r"action ids must lie in \[0, 6\)"):
        step(model, state, 6)
    with pytest.raises(POMDPInputError, match="integer tensor"):
        step(model, state, torch.tensor(0.5))
    for config in (0, 6, "x", 2.5, [1, 9]):
        with pytest.raises(ValueError, match="wall_config must be None or configurations among"):
            LeggedNavigation(wall_config=config)
    with pytest.raises(ValueError, match="unknown robot"):
        LeggedNavigation(robot="wheelbarrow")
    bad = state.clone()
    bad["position"][0, 0] = math.nan
    with pytest.raises(POMDPInputError, match="'position' contains NaN"):
        step(model, bad, 0)
    bad = state.clone()
    bad["orientation"].zero_()
    with pytest.raises(POMDPInputError, match="orientation"):
        step(model, bad, 0)
    bad = state.clone()
    bad["position"][0, 0] = 12.0
    with pytest.raises(POMDPInputError, match="outside the world"):
        step(model, bad, 0)
    bad = state.clone()
    bad["wall_config"][0] = 7
    with pytest.raises(POMDPInputError, match="wall_config"):
        step(model, bad, 0)


def test_env_specs_seeding_and_partial_reset():
    env = make("legged_navigation", batch_size=[2], seed=0, expose_state=True, num_threads=0)
    check_env_specs(env)
    rollouts = []
    for _ in range(2):
        torch.manual_seed(1)  # rollout's random actions come from torch's global generator
        rollouts.append(make("legged_navigation", batch_size=[2], seed=4, expose_state=True, num_threads=0).rollout(3))
    assert (rollouts[0] == rollouts[1]).all()
    td = env.reset()
    kept = td["state", "position"][1].clone()
    td = env.rand_step(td)
    moved = env.true_state["position"][1].clone()
    env.reset(TensorDict({"_reset": torch.tensor([[True], [False]])}, batch_size=[2]))
    assert torch.equal(env.true_state["position"][1], moved) and not torch.equal(moved, kept)


def test_random_policy_collector_run():
    from torchrl.collectors import Collector
    from torchrl.envs.utils import RandomPolicy

    env = make("legged_navigation", batch_size=[2], seed=0, expose_state=True, num_threads=0)
    collector = Collector(env, RandomPolicy(env.action_spec), frames_per_batch=8, total_frames=16)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2
    batch = batches[0]
    assert batch["next", "observation"].shape == (2, 4, 3, 32, 32)
    assert batch["next", "observation"].dtype == torch.uint8
    assert batch["state", "wall_config"].shape == (2, 4)


def test_leaf_value_follows_the_route_around_the_walls(model):
    """The leaf is the return of driving the geodesic route: it prefers the side of wall A where
    the configuration leaves its gap, is near +500 by the goal, lower facing away from the
    route, and the collision's -500 inside a wall."""
    bottom, top = (-4.5, -6.0), (-4.5, 6.0)
    gap_below = model.leaf_value(placed(model, [bottom, top], 0.0, 1))  # config 1: wall A's gap at the bottom
    gap_above = model.leaf_value(placed(model, [bottom, top], 0.0, 3))  # config 3: at the top
    assert gap_below[0] > gap_below[1] + 5 and gap_above[1] > gap_above[0] + 5
    near_goal = model.leaf_value(placed(model, [(7.5, -6.5)], -math.pi / 2, 1))
    assert 450 < float(near_goal) <= 500
    facing, away = (model.leaf_value(placed(model, [(7.5, -4.0)], yaw, 1)) for yaw in (-math.pi / 2, math.pi / 2))
    assert float(facing) > float(away)
    assert float(model.leaf_value(placed(model, [(WALL_X[0], 5.0)], 0.0, 1))) == -500.0
