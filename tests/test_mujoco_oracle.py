"""The oracle reference solves both robot problems; its distance field is a real geodesic."""
import importlib.util
import pathlib

import pytest
import torch

from torchrl_voila.envs import make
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
