"""VOPP against the random planner in real episodes (fixed search effort, so deterministic).

The comparison with POMCP at equal wall-clock budgets is the benchmark's job (``voila bench``,
docs/results.md): a wall clock has no place in a unit test, and POMCP in Python needs seconds
per step to be worth comparing.
"""
import math

import pytest

from torchrl_voila.trainers.evaluation import evaluate

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


def _returns(problem, planner, episodes, problem_kwargs=None, **planner_kwargs):
    results = evaluate(problem, planner, problem_kwargs=problem_kwargs, planner_kwargs=planner_kwargs,
                       episodes=episodes, seed=100, progress=False)
    return [r.discounted_return for r in results], [r.success for r in results]


def _welch_t(a, b):
    mean_a, mean_b = sum(a) / len(a), sum(b) / len(b)
    var_a = sum((x - mean_a) ** 2 for x in a) / (len(a) - 1)
    var_b = sum((x - mean_b) ** 2 for x in b) / (len(b) - 1)
    return (mean_a - mean_b) / math.sqrt(var_a / len(a) + var_b / len(b) + 1e-12)


@pytest.mark.parametrize(
    "problem, problem_kwargs, episodes",
    [("navigation", None, 6), ("rocksample", {"n": 7, "k": 8}, 6)],
)
def test_vopp_beats_the_random_planner(problem, problem_kwargs, episodes):
    vopp, vopp_success = _returns(problem, "vopp", episodes, problem_kwargs,
                                  num_iterations=4, num_simulations=500, num_particles=4000)
    random, _ = _returns(problem, "random", episodes, problem_kwargs, num_particles=10)
    # One-sided Welch test at about the 1 % level (t > 3 with 6 + 6 episodes).
    assert _welch_t(vopp, random) > 3.0, (vopp, random)
    if problem == "navigation":
        assert sum(vopp_success) >= episodes - 1, vopp_success
