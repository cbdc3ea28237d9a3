"""Bad input gets a clear error naming what is wrong (issue 15, "Inputs").

Each case here was accepted (or failed far from its cause) before: Tiger took a NaN discount,
RockSample truncated n=2.7, the particle filter filtered Tiger's action 9 and observation 7,
``env.step`` before ``reset`` died on ``NoneType``, POMCP on NaN rewards failed with
``empty range for randrange()``, and an infinite budget never returned.
"""
from __future__ import annotations

import math

import pytest
import torch

from torchrl_voila.envs import POMDPEnv, POMDPInputError, make_model
from torchrl_voila.envs.problems import Tiger
from torchrl_voila.envs.validation import (
    MAX_TIME_BUDGET,
    NonFiniteModelError,
    check_budget,
    check_device,
    check_number,
)
from torchrl_voila.modules import ParticleFilter
from torchrl_voila.planners import POMCPPlanner


# ---------------------------------------------------------------------- constructor ranges
@pytest.mark.parametrize(
    "problem, kwargs, message",
    [
        ("tiger", {"discount": math.nan}, r"Tiger: discount must be a finite number in \(0, 1\], got nan"),
        ("tiger", {"discount": 5}, r"Tiger: discount must be a number in \(0, 1\], got 5"),
        ("tiger", {"discount": -1}, r"Tiger: discount must be a number in \(0, 1\], got -1"),
        ("tiger", {"max_episode_steps": 0}, "Tiger: max_episode_steps must be an integer >= 1, got 0"),
        ("tiger", {"max_episode_steps": -3}, "Tiger: max_episode_steps must be an integer >= 1"),
        ("tiger", {"listen_accuracy": 1.5}, r"Tiger: listen_accuracy must be a number in \[0, 1\]"),
        ("tiger", {"discount": True}, "Tiger: discount must be a finite number"),
        ("rocksample", {"n": 2.7}, "RockSample: n must be an integer, got 2.7"),
        ("rocksample", {"n": 7, "k": "8"}, "RockSample: k must be an integer"),
        ("rocksample", {"discount": math.inf}, "RockSample: discount must be a finite number"),
        ("navigation", {"action_noise": math.nan}, "Navigation: action_noise must be a finite number in"),
        ("navigation", {"max_episode_steps": 0}, "Navigation: max_episode_steps must be an integer >= 1"),
        ("navigation", {"num_known_obstacles": 3.5}, "Navigation: num_known_obstacles must be an integer"),
        ("mars", {"m": "abc"}, r"MARS: m must be an integer in \[1, 398\], got 'abc'"),
        ("mars", {"n": 2}, "MARS: n must be an integer >= 3"),
        ("mars", {"discount": math.nan}, "MARS: discount must be a finite number"),
        ("floor_positioning", {"step_size": math.nan}, "FloorPositioning: step_size must be a finite number > 0"),
        ("floor_positioning", {"max_episode_steps": 2.5}, "FloorPositioning: max_episode_steps must be an integer"),
    ],
)
def test_problem_constructors_refuse_out_of_range_arguments(problem, kwargs, message):
    with pytest.raises(ValueError, match=message):
        make_model(problem, **kwargs)


def test_integral_floats_are_accepted_as_ints():
    model = make_model("rocksample", n=7.0, k=8.0)
    assert (model.n, model.k) == (7, 8) and isinstance(model.n, int)
    assert Tiger(max_episode_steps=20.0).max_episode_steps == 20


def test_check_number_bounds_are_inclusive_unless_open():
    assert check_number("X", "p", 1.0, low=0, high=1) == 1.0
    assert check_number("X", "p", 0, low=0, high=1) == 0.0
    with pytest.raises(ValueError, match=r"in \(0, 1\]"):
        check_number("X", "p", 0, low=0, high=1, low_open=True)
    with pytest.raises(ValueError, match=r"in \[0, 1\)"):
        check_number("X", "p", 1, low=0, high=1, high_open=True)


# ---------------------------------------------------------------------- budgets
@pytest.mark.parametrize("budget", [math.inf, math.nan, 0.0, -1.0, MAX_TIME_BUDGET * 2, 1e9])
def test_budgets_must_be_finite_and_at_most_the_cap(budget):
    with pytest.raises(ValueError, match="MAX_TIME_BUDGET"):
        check_budget("X", budget)
    with pytest.raises(ValueError, match="POMCPPlanner: time_budget must be positive seconds per step"):
        POMCPPlanner(Tiger(), time_budget=budget)


def test_the_cap_itself_and_none_are_accepted():
    assert check_budget("X", MAX_TIME_BUDGET) == MAX_TIME_BUDGET
    assert check_budget("X", None) is None
    assert POMCPPlanner(Tiger(), time_budget=MAX_TIME_BUDGET).time_budget == MAX_TIME_BUDGET


# ---------------------------------------------------------------------- non-finite models
class _NaNRewardTiger(Tiger):
    def _step(self, state, action, generator):
        out = super()._step(state, action, generator)
        out["reward"] = torch.full_like(out["reward"], torch.nan)
        return out


class _InfLeafTiger(Tiger):
    def _leaf_value(self, state, depth, generator):
        return torch.full((state.batch_size[0],), -torch.inf)


@pytest.mark.parametrize(
    "model, rollout, what",
    [(_NaNRewardTiger(), "random", r"non-finite reward \(nan\)"),
     (_InfLeafTiger(), "heuristic", r"non-finite heuristic leaf value \(-inf\)")],
)
def test_pomcp_names_the_model_that_returned_a_non_finite_value(model, rollout, what):
    planner = POMCPPlanner(model, num_particles=20, num_simulations=50, rollout=rollout, seed=0)
    belief = model.initial_belief(20)
    with pytest.raises(NonFiniteModelError, match=f"{type(model).__name__} returned a {what}"):
        planner.plan(belief)


# ---------------------------------------------------------------------- the filter
def test_particle_filter_refuses_actions_and_observations_outside_the_spec():
    model = Tiger(seed=0)
    pf = ParticleFilter(model)
    belief = model.initial_belief(50).unsqueeze(0)
    with pytest.raises(POMDPInputError, match=r"Tiger: action ids must lie in \[0, 3\), got range \[9, 9\]"):
        pf.update(belief, torch.tensor([9]), torch.tensor([0]))
    with pytest.raises(POMDPInputError, match=r"Tiger: observation values must be integers in \[0, 1\]"):
        pf.update(belief, torch.tensor([0]), torch.tensor([7]))
    with pytest.raises(POMDPInputError, match="observation values"):
        pf.update(belief, torch.tensor([0]), torch.tensor([-1]))
    new, ess = pf.update(belief, torch.tensor([0]), torch.tensor([1]))  # in range: fine
    assert new.batch_size == belief.batch_size and float(ess[0]) > 0


def test_discrete_multi_dim_observations_are_range_checked_per_element():
    mars = make_model("mars", n=5, m=3)
    belief = mars.initial_belief(8).unsqueeze(0)
    pf = ParticleFilter(mars)
    with pytest.raises(POMDPInputError, match="observation values must be integers"):
        pf.update(belief, torch.tensor([0]), torch.tensor([[0, 3]]))
    pf.update(belief, torch.tensor([0]), torch.tensor([[0, 2]]))


# ---------------------------------------------------------------------- the env
def test_step_before_reset_names_the_fix():
    env = POMDPEnv(Tiger(), batch_size=[2])
    with pytest.raises(RuntimeError, match=r"step\(\) was called before reset\(\): call env.reset\(\) first"):
        env.step(env.full_action_spec.zero())
    env.reset()
    env.step(env.full_action_spec.zero())  # after reset: fine


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_a_cuda_device_without_cuda_is_a_clear_error():
    with pytest.raises(ValueError, match=r"'cuda' is not available"):
        check_device("cuda")
    with pytest.raises(ValueError, match=r"Tiger: device: 'cuda' is not available"):
        make_model("tiger", device="cuda")
    with pytest.raises(ValueError, match=r"POMDPEnv: device: 'cuda:0' is not available"):
        POMDPEnv(Tiger(), device="cuda:0")
