"""The oracle reference solves both robot problems; its distance field is a real geodesic."""
import importlib.util
import pathlib

import pytest
import torch

from torchrl_voila.envs import make
from torchrl_voila.envs.mujoco.commands import FORWARD, TURN_LEFT, TURN_RIGHT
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
    # robot at x = -3.6, y = 3 facing it is clear of it (0.45 m > 0.4 + 0.02) but only
    # hard_clearance (0.05 m) from where the oracle forbids its sequences to go, and deep in the
    # clearance (0.2 m) its route keeps. The oracle must turn away, not drive forward into the wall.
    env = make("legged_navigation", wall_config=2, expose_state=True, seed=0, num_threads=0)
    model = env.model
    state = model.initial_belief(2, generator=torch.Generator().manual_seed(0))["state"]
    for key, value in model.robot.initial_state(torch.tensor([[-3.6, 3.0], [-3.6, 3.0]]), torch.tensor([0.0, 0.3])).items():
        state.set(key, value)
    assert not model.reward_and_termination(state, torch.zeros(2, dtype=torch.long), state)[1].any()  # no collision yet
    actions = OraclePolicy(model).act(state)
    assert set(actions.tolist()) <= {TURN_LEFT, TURN_RIGHT}, actions


def test_a_costly_cell_bends_the_distance_field():
    # One row of 4 cells, the goal at the right end; the third cell costs 3 per metre. A step
    # towards the goal is charged at the cost of the cell it leaves.
    free = torch.ones(1, 1, 4, dtype=torch.bool)
    goal = torch.zeros_like(free)
    goal[0, 0, 3] = True
    cost = torch.tensor([[[1.0, 1.0, 3.0, 1.0]]])
    assert distance_field(free, goal, 0.5, cost)[0, 0].tolist() == [2.5, 2.0, 1.5, 0.0]
    # Beside a second row of plain cells the way round is cheaper: down-right, across, up-right.
    free, goal = torch.ones(1, 2, 4, dtype=torch.bool), torch.zeros(1, 2, 4, dtype=torch.bool)
    goal[0, 0, 3] = True
    cost = torch.ones(1, 2, 4)
    cost[0, 0, 2] = 3.0
    field = distance_field(free, goal, 1.0, cost)[0]
    assert float(field[0, 1]) == pytest.approx(2 * 2 ** 0.5, abs=1e-5)  # (0,1) -> (1,2) -> (0,3)


def test_sequences_that_come_within_the_hard_clearance_are_refused():
    # A base robot 0.6 m from wall A's face (x = -3.15), facing it: forward (0.5 m) would end
    # 0.1 - 0.4 = -0.3 m from it, refused; two turns in place stay 0.2 m clear, allowed but
    # inside the clearance (0.2 m of the base): they cost their depth beyond the distance.
    model = make("legged_navigation", wall_config=2, expose_state=True, seed=0, num_threads=0).model
    policy = OraclePolicy(model)
    state = model.initial_belief(1, generator=torch.Generator().manual_seed(0))["state"]
    for key, value in model.robot.initial_state(torch.tensor([[-3.75, 3.0]]), torch.zeros(1)).items():
        state.set(key, value)
    xy, yaw = model.robot_xy_yaw(state)
    cost = policy.sequence_costs(xy[0], yaw[0], model.scene_rectangles(state)[0], model.goal_circles(state)[0, 0])
    sequences = policy.sequences.tolist()
    assert torch.isinf(cost[sequences.index([FORWARD, FORWARD])])
    assert torch.isinf(cost[sequences.index([FORWARD, TURN_LEFT])])
    assert torch.isfinite(cost[sequences.index([TURN_LEFT, TURN_LEFT])])
    assert torch.isfinite(cost).any() and torch.isinf(cost).any()


def test_the_quadrupeds_oracle_looks_further_and_still_finds_a_way_to_every_target():
    # The quadruped looks three commands ahead over 8 draws of its measured motion, and keeps
    # twice its radius of clearance where there is room; TargetFinding caps that (at the whole
    # radius the old inflated grid closed the way behind the boxes from most starts). The
    # route's grid is inflated only by hard_clearance and leaves a way from every start.
    model = make("target_finding", robot="quadruped", expose_state=True, seed=0, num_threads=0).model
    policy = OraclePolicy(model)
    assert (policy.horizon, policy.samples) == (3, 8) and policy.sequences.shape == (216, 3)
    assert policy.motion.spread.gt(0).all()  # measured: its walk scatters
    assert model.robot.oracle_clearance == 2.0
    assert policy.clearance == model.oracle_max_clearance < model.robot.radius
    state = model.initial_belief(8, generator=torch.Generator().manual_seed(0))["state"]
    rectangles, goals = model.scene_rectangles(state), model.goal_circles(state)[:, 0]
    xy, _ = model.robot_xy_yaw(state)
    for row in range(8):
        field = policy._scene_field(rectangles[row], goals[row])
        assert torch.isfinite(policy._lookup(field, xy[row:row + 1], float("inf"))).all()
    with pytest.raises(ValueError, match="samples must be >= 1"):
        OraclePolicy(model, samples=0)


def test_the_base_oracle_keeps_its_settings():
    policy = OraclePolicy(make("legged_navigation", wall_config=1, expose_state=True, seed=0, num_threads=0).model)
    assert (policy.horizon, policy.samples) == (2, 1) and policy.clearance == pytest.approx(0.2)
    assert policy.motion.spread.eq(0).all()  # the ideal arcs
