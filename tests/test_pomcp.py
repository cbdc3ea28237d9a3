"""POMCPPlanner: Tiger decisions, determinism, budget logic, tree capacity, batched rows."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from torchrl_voila.envs import make, make_model
from torchrl_voila.envs.problems import Tiger
from torchrl_voila.envs.problems.tiger import LISTEN, OPEN_LEFT, OPEN_RIGHT
from torchrl_voila.modules import ParticleFilter
from torchrl_voila.planners import POMCPPlanner, RandomPlanner
from torchrl_voila.planners import pomcp as pomcp_module
from torchrl_voila.trainers.evaluation import evaluate, summarize

# At Tiger's discount 0.95 the value of opening the safe door at a confident belief exceeds
# that of listening once more by about 2 (of returns spread over hundreds): UCT needs many
# thousands of simulations to resolve it. At discount 0.5 the gap is about 5 with a much
# smaller spread, so a few hundred simulations of the textbook planner decide reliably.
def tiger(discount=0.5):
    return Tiger(discount=discount)


FAST = dict(max_depth=4, rollout="heuristic")  # cheap settings for tests of the machinery


def uniform_belief(num_particles=2000, seed=0):
    return Tiger(seed=seed).initial_belief(num_particles)


def belief_after_listens(heard: int, listens: int = 2, num_particles=2000, seed=0):
    """The filtered belief after ``listens`` LISTENs that all heard side ``heard``."""
    model = Tiger(seed=seed)
    belief = model.initial_belief(num_particles).unsqueeze(0)
    pf = ParticleFilter(model)
    for _ in range(listens):
        belief, _ = pf.update(belief, torch.tensor([LISTEN]), torch.tensor([heard]))
    return belief[0]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_listens_at_uniform_belief(seed):
    planner = POMCPPlanner(tiger(), num_simulations=300, max_depth=10, seed=seed)
    action, info = planner.plan(uniform_belief(seed=seed))
    assert action == LISTEN
    assert info["num_simulations"] == 300
    root = planner.last_tree
    assert root.visits == 300 and root.action_visits.sum() == 300
    assert root.action_values[LISTEN] > max(root.action_values[OPEN_LEFT], root.action_values[OPEN_RIGHT])


@pytest.mark.parametrize("heard, safe_door", [(0, OPEN_RIGHT), (1, OPEN_LEFT)])
@pytest.mark.parametrize("seed", [0, 1])
def test_opens_the_safe_door_after_consistent_listens(heard, safe_door, seed):
    belief = belief_after_listens(heard, listens=3)
    assert float((belief["state", "tiger"] == heard).float().mean()) > 0.98
    # Leaf value 0: random rollouts (-30 a step in Tiger) would make deferring the door look
    # good, the textbook rollout's known bias; the model's heuristic leaf removes it.
    planner = POMCPPlanner(tiger(), num_simulations=300, max_depth=10, rollout="heuristic", seed=seed)
    action, _ = planner.plan(belief)
    assert action == safe_door


def test_default_settings_listen_at_uniform_belief():
    # The defaults (random rollouts, automatic exploration, full depth) on the standard Tiger.
    planner = POMCPPlanner(Tiger(), num_simulations=300, seed=0)
    action, info = planner.plan(uniform_belief())
    assert action == LISTEN
    assert np.isfinite(info["root_value"])


def test_deterministic_given_seed():
    belief = uniform_belief()
    runs = []
    for _ in range(2):
        planner = POMCPPlanner(Tiger(), num_simulations=200, max_depth=6, seed=7)
        action, info = planner.plan(belief)
        root = planner.last_tree
        runs.append((action, info["root_value"], info["tree_size"], root.action_visits.copy(), root.action_values.copy()))
    assert runs[0][:3] == runs[1][:3]
    np.testing.assert_array_equal(runs[0][3], runs[1][3])
    np.testing.assert_array_equal(runs[0][4], runs[1][4])
    other = POMCPPlanner(Tiger(), num_simulations=200, max_depth=6, seed=8)
    other.plan(belief)
    assert not np.array_equal(other.last_tree.action_values, runs[0][4])


def test_backup_is_a_running_mean_of_returns():
    # With max_depth=1 every simulation is one step: Q(root, a) is the mean immediate reward
    # (a huge exploration constant spreads the simulations evenly over the three actions).
    planner = POMCPPlanner(Tiger(), num_simulations=3000, max_depth=1, exploration=1e4, seed=0)
    _, info = planner.plan(belief_after_listens(0, listens=3))  # p(tiger left) ~ 0.99
    assert info["num_simulated_steps"] == 3000  # one step each, no room left for a rollout
    root = planner.last_tree
    assert root.action_values[LISTEN] == pytest.approx(-1.0)
    p_left = 0.994
    assert root.action_values[OPEN_RIGHT] == pytest.approx(10 * p_left - 100 * (1 - p_left), abs=2.0)
    assert root.action_values[OPEN_LEFT] == pytest.approx(-100 * p_left + 10 * (1 - p_left), abs=2.0)
    assert planner.last_tree.children == {}  # no simulation went past the root


def test_two_level_backup_matches_the_uniform_policy_value():
    # Huge exploration = round robin at every node, so with max_depth=2 the root's
    # Q(b, a) = r(b, a) + gamma * mean_a' r(b', a') under the uniform belief
    # (listen -1, open -45 on average): -1 + 0.95 * (-91 / 3) and -45 + 0.95 * (-91 / 3).
    planner = POMCPPlanner(Tiger(), num_simulations=3000, max_depth=2, exploration=1e9, seed=0)
    planner.plan(uniform_belief())
    root = planner.last_tree
    child_mean = (-1 - 45 - 45) / 3
    assert root.action_values[LISTEN] == pytest.approx(-1 + 0.95 * child_mean, abs=4.0)
    for door in (OPEN_LEFT, OPEN_RIGHT):
        assert root.action_values[door] == pytest.approx(-45 + 0.95 * child_mean, abs=6.0)
    assert abs(int(root.action_visits.max()) - int(root.action_visits.min())) <= 1


def test_time_budget_stops_after_the_simulation_that_crosses_the_deadline(monkeypatch):
    ticks = iter(np.arange(0.0, 1000.0, 0.01))  # a clock that advances 10 ms per reading
    monkeypatch.setattr(pomcp_module, "_clock", lambda: float(next(ticks)))
    planner = POMCPPlanner(Tiger(), time_budget=0.1, seed=0)
    _, info = planner.plan(uniform_belief())
    # start = 0.00; the deadline check after simulation k reads 0.01 * k: stops at k = 10.
    assert info["num_simulations"] == 10
    assert info["planning_time"] == pytest.approx(0.11)
    # A simulation cap wins when it comes first.
    planner = POMCPPlanner(Tiger(), time_budget=0.1, num_simulations=3, seed=0)
    assert planner.plan(uniform_belief())[1]["num_simulations"] == 3


def test_full_tree_degrades_without_failing():
    planner = POMCPPlanner(Tiger(), num_simulations=300, max_nodes=5, seed=0, **FAST)
    action, info = planner.plan(uniform_belief())
    assert info["tree_size"] == 5 and info["num_simulations"] == 300
    assert planner.last_tree.visits == 300
    assert action in (LISTEN, OPEN_LEFT, OPEN_RIGHT)


def test_node_particles_are_states_that_reached_the_node():
    planner = POMCPPlanner(Tiger(), num_simulations=200, seed=0, max_node_particles=10, **FAST)
    planner.plan(belief_after_listens(0, listens=3))
    listen_children = planner.last_tree.children[LISTEN]
    assert listen_children, "LISTEN was never expanded"
    for child in listen_children.values():
        assert 0 < len(child.particles) <= 10 or child.visits == 0
        for state in child.particles:
            assert state.batch_size == torch.Size([1])
            assert state["tiger"].item() in (0, 1)


def test_batched_belief_rows_are_planned_in_turn():
    rows = torch.stack([uniform_belief(), belief_after_listens(0, listens=3)], dim=0)  # [2, P]
    planner = POMCPPlanner(tiger(), num_simulations=300, max_depth=10, rollout="heuristic", seed=0)
    action, info = planner.act(rows, None)
    assert action.tolist() == [LISTEN, OPEN_RIGHT]
    assert info["num_simulations"].tolist() == [300, 300]
    assert set(info) == {"planning_time", "num_simulations", "num_simulated_steps", "root_value", "tree_size"}
    assert all(v.shape == (2,) for v in info.values())


def test_policy_in_a_batched_env_writes_diagnostics():
    env = make("tiger", batch_size=[2], seed=0)
    planner = POMCPPlanner(env.model, num_simulations=50, seed=0, **FAST)
    td = env.rollout(3, policy=planner)
    assert td["action"].shape == (2, 3)
    assert td["num_simulations"].eq(50).all()
    assert td["planning_time"].dtype == torch.float32 and (td["planning_time"] > 0).all()


def test_beats_random_on_tiger():
    kwargs = dict(episodes=3, max_steps=8, seed=0, progress=False, problem_kwargs={"discount": 0.5})
    planner_kwargs = dict(num_simulations=100, num_particles=500, max_depth=6, rollout="heuristic")
    pomcp = evaluate("tiger", "pomcp", planner_kwargs=planner_kwargs, **kwargs)
    random = evaluate("tiger", "random", planner_kwargs=dict(num_particles=500), **kwargs)
    # Random pays -30 a step on average (about -60 over a discount-0.5 episode).
    assert summarize(pomcp)["mean_return"] > summarize(random)["mean_return"] + 20
    assert summarize(pomcp)["mean_return"] > 0


def test_terminal_problem_rocksample():
    # At RockSample(7, 8)'s start (0, 3) with no rock underfoot, WEST (off the grid) and SAMPLE
    # both pay -100; walking east and exiting is worth 10 * 0.95**6 = 7.35 with the heuristic
    # leaf, so POMCP must avoid both and value the root above zero.
    model = make_model("rocksample", n=7, k=8, heuristic="exit")
    planner = POMCPPlanner(model, num_simulations=300, num_particles=500, rollout="heuristic", seed=0)
    belief = model.initial_belief(500)
    action, info = planner.plan(belief)
    assert action not in (3, 4)  # WEST, SAMPLE
    assert info["num_simulations"] == 300 and 0 < info["root_value"] < 100


def test_continuous_observations_use_progressive_widening():
    try:
        model = make_model("floor_positioning")
    except (ImportError, KeyError):
        pytest.skip("floor_positioning not available")
    assert not model.has_discrete_observations
    planner = POMCPPlanner(model, num_simulations=100, num_particles=200, max_depth=5, seed=0,
                           widening_k=1.0, widening_alpha=0.5)
    action, info = planner.plan(model.initial_belief(200))
    assert info["num_simulations"] == 100
    assert 0 <= action < model.num_actions
    root = planner.last_tree
    for a, children in root.children.items():
        visits = int(root.action_visits[a])
        assert len(children) <= 1.0 * visits ** 0.5 + 1


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(time_budget=-1.0), "time_budget"),
        (dict(num_simulations=0), "num_simulations"),
        (dict(max_depth=0), "max_depth"),
        (dict(exploration=-1.0), "exploration"),
        (dict(rollout="greedy"), "rollout"),
        (dict(max_nodes=0), "max_nodes"),
        (dict(max_node_particles=-1), "max_node_particles"),
    ],
)
def test_bad_arguments_are_named(kwargs, match):
    with pytest.raises(ValueError, match=match):
        POMCPPlanner(Tiger(), **kwargs)


def test_plan_rejects_an_empty_or_batched_belief():
    planner = POMCPPlanner(Tiger(), num_simulations=5)
    with pytest.raises(ValueError, match="batch"):
        planner.plan(uniform_belief().unsqueeze(0))
