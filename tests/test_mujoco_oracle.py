"""The oracle reference solves both robot problems; its distance field is a real geodesic."""
import importlib.util
import pathlib

import pytest
import torch

from torchrl_voila.envs import make
from torchrl_voila.envs.mujoco.commands import TURN_LEFT, TURN_RIGHT
from torchrl_voila.envs.mujoco.oracle import OraclePolicy, distance_field

pytestmark = pytest.mark.usefixtures("one_thread")

_spec = importlib.util.spec_from_file_location(
    "mujoco_oracle", pathlib.Path(__file__).parents[1] / "benchmarks" / "mujoco_oracle.py")
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)


def test_distance_field_goes_around_a_wall():
    free = torch.ones(1, 5, 5, dtype=torch.bool)
    free[0, 0:4, 2] = False  # a wall with a gap in the bottom row
    goal = torch.zeros_like(free)
    goal[0, 0, 4] = True
    field = distance_field(free, goal, 1.0)[0]
    assert torch.isinf(field[free[0] == 0]).all()
    # From (row 0, col 0) the path dips to the gap at (4, 2) and back up: (1,1) (3,1) (4,2)
    # (3,3) (1,3) (0,4), four diagonal and four straight cell moves.
    assert float(field[0, 0]) == pytest.approx(4 * 2 ** 0.5 + 4.0, abs=1e-4)


@pytest.mark.parametrize("problem, kwargs", [("legged_navigation", {"wall_config": 2}), ("target_finding", {})])
def test_oracle_reaches_the_goal(problem, kwargs):
    env = make(problem, batch_size=[2], seed=0, expose_state=True, init_tracker=False, num_threads=0, **kwargs)
    out = bench.first_episode_outcomes(env, OraclePolicy(env.model), env.model.max_episode_steps)
    assert out["success"].all(), out
    assert (out["length"] < env.model.max_episode_steps).all()


def test_oracle_needs_the_true_state():
    env = make("target_finding", batch_size=[1], seed=0, num_threads=0)
    with pytest.raises(KeyError, match="expose_state=True"):
        OraclePolicy(env.model)(env.reset())


def test_oracle_backs_off_a_wall_it_has_drifted_close_to():
    # Wall A of configuration 2 spans y in [-4, 10] at x = -3 (faces at -3.15 and -2.85). A base
    # robot at x = -3.6, y = 3 facing it is clear of it (0.45 m > 0.4 + 0.02) but inside the
    # oracle's inflated margin (0.4 + 0.2 m), so every two-command sequence ends in an occupied
    # cell. The oracle must then turn away, not drive forward into the wall.
    env = make("legged_navigation", wall_config=2, expose_state=True, seed=0, num_threads=0)
    model = env.model
    state = model.initial_belief(2, generator=torch.Generator().manual_seed(0))["state"]
    for key, value in model.robot.initial_state(torch.tensor([[-3.6, 3.0], [-3.6, 3.0]]), torch.tensor([0.0, 0.3])).items():
        state.set(key, value)
    assert not model.reward_and_termination(state, torch.zeros(2, dtype=torch.long), state)[1].any()  # no collision yet
    actions = OraclePolicy(model).act(state)
    assert set(actions.tolist()) <= {TURN_LEFT, TURN_RIGHT}, actions


def test_the_quadrupeds_wider_clearance_still_leaves_a_way_to_every_target():
    # The quadruped's default clearance is its whole radius, but TargetFinding caps it: at the
    # whole radius the inflated boxes close the way behind them from most starts.
    model = make("target_finding", robot="quadruped", expose_state=True, seed=0, num_threads=0).model
    policy = OraclePolicy(model)
    assert policy.clearance == model.oracle_max_clearance < model.robot.radius
    state = model.initial_belief(8, generator=torch.Generator().manual_seed(0))["state"]
    rectangles, goals = model.scene_rectangles(state), model.goal_circles(state)[:, 0]
    xy, _ = model.robot_xy_yaw(state)
    for row in range(8):
        field, _ = policy._scene_field(rectangles[row], goals[row])
        assert torch.isfinite(policy._lookup(field, xy[row:row + 1], float("inf"))).all()
