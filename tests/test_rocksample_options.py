"""RockSample's commitment options (VOPP's ``belief_leaf``): rock subsets, each a
nearest-neighbour tour through its rocks then the exit, valued per state."""
import pytest
import torch
from tensordict import TensorDict

from torchrl_voila.envs.problems import RockSample
from torchrl_voila.envs.problems.rocksample import SAMPLE

GAMMA = 0.95


def _state(position, rocks, exited=False):
    n = len(position)
    return TensorDict({"position": torch.tensor(position), "rocks": torch.tensor(rocks),
                       "exited": torch.full((n,), exited)}, batch_size=[n])


def _subset(*rocks):
    return sum(1 << r for r in rocks)


def test_option_values_hand_computed():
    # Standard layout: start (0, 3); rock 1 at (0, 1), rock 4 at (2, 4); exit from x = 6.
    model = RockSample(7, 8)
    assert model.num_leaf_options == 256
    good = [True] * 8
    rocks_1_bad = [True, False] + [True] * 6
    values = model.leaf_option_values(_state([[0, 3], [0, 3]], [good, rocks_1_bad]))
    assert values.shape == (2, 256)
    # {}: walk 6 east, exit on step 6.
    assert values[:, 0].tolist() == pytest.approx([10 * GAMMA**6] * 2)
    # {1}: walk 2 to (0, 1), sample on step 2, then 6 east from x = 0: exit on step 3 + 6.
    one = _subset(1)
    assert values[0, one] == pytest.approx(10 * GAMMA**2 + 10 * GAMMA**9)
    assert values[1, one] == pytest.approx(-10 * GAMMA**2 + 10 * GAMMA**9)
    # {1, 4}: rock 1 (distance 2) before rock 4 (distance 3); rock 1 -> rock 4 is 2 + 3 = 5
    # steps, sample on step 3 + 5 = 8; then 4 east from x = 2: exit on step 9 + 4 = 13.
    both = _subset(1, 4)
    assert values[0, both] == pytest.approx(10 * GAMMA**2 + 10 * GAMMA**8 + 10 * GAMMA**13)
    assert values[1, both] == pytest.approx(-10 * GAMMA**2 + 10 * GAMMA**8 + 10 * GAMMA**13)


def test_options_follow_the_real_rewards():
    # Stepping the model along option {1, 4}'s tour from the start returns its value.
    model = RockSample(7, 8)
    state = _state([[0, 3]], [[True, True, False, True, False, True, True, True]])
    expected = float(model.leaf_option_values(state)[0, _subset(1, 4)])
    actions = [2, 2, SAMPLE, 1, 1, 0, 0, 0, SAMPLE, 1, 1, 1, 1, 1]  # S S . E E N N N . E x4, exit
    total, current = 0.0, state
    for t, action in enumerate(actions):
        out = model.step(TensorDict({"state": current, "action": torch.tensor([action])}, batch_size=[1]))
        total += GAMMA**t * float(out["next", "reward"][0])
        current = out["next", "state"]
    assert bool(current["exited"][0])
    assert total == pytest.approx(expected, abs=1e-5)


def test_a_sampled_rock_counts_as_bad_and_exited_states_are_worth_nothing():
    model = RockSample(7, 8)
    on_rock_1 = _state([[0, 1]], [[True] * 8])
    before = model.leaf_option_values(on_rock_1)[0, _subset(1)]
    out = model.step(TensorDict({"state": on_rock_1, "action": torch.tensor([SAMPLE])}, batch_size=[1]))
    after = model.leaf_option_values(out["next", "state"])[0, _subset(1)]
    # Sampled on step 0: +10 before, -10 once the rock is spent; exit on step 7 either way.
    assert float(before) == pytest.approx(10 + 10 * GAMMA**7)
    assert float(after) == pytest.approx(-10 + 10 * GAMMA**7)
    exited = _state([[6, 3]], [[True] * 8], exited=True)
    assert model.leaf_option_values(exited).abs().max() == 0


def test_best_option_on_a_state_is_at_least_the_exit_and_no_options_for_many_rocks():
    model = RockSample(7, 8)
    belief = model.initial_belief(64, generator=torch.Generator().manual_seed(0))["state"]
    values = model.leaf_option_values(belief)
    assert (values.amax(-1) >= values[:, 0] - 1e-6).all()
    # On the uniform prior every rock is a coin flip: the best mean option is the exit.
    big = model.initial_belief(4000, generator=torch.Generator().manual_seed(1))["state"]
    assert int(model.leaf_option_values(big).mean(0).argmax()) == 0
    assert RockSample(11, 11).num_leaf_options == 0


def test_vopp_with_belief_leaf_sums_the_options_of_each_node_arrivals():
    # Moves are deterministic: every state reaching a depth-1 node stands on the same cell,
    # (0, 3) or (1, 3) after EAST, so its exit option's mean is 10 * gamma ** 6 or ** 5.
    from torchrl_voila.planners import plan
    from torchrl_voila.planners.vopp.planner import default_config

    model = RockSample(7, 8)
    config = default_config(model).replace(num_iterations=3, num_simulations=200, time_budget=None,
                                           belief_leaf=True)
    belief = model.initial_belief(500, generator=torch.Generator().manual_seed(0))
    _, _, tree = plan(model, belief, config, generator=torch.Generator().manual_seed(1), return_tree=True)
    n = tree.num_nodes
    assert tree.node_option_sum.shape[1] == 256
    depth_one = (tree.node_depth[:n] == 1) & (tree.node_visits[:n] > 0)
    assert int(depth_one.sum()) > 1
    exit_mean = (tree.node_option_sum[:n, 0] / tree.node_visits[:n].clamp(min=1))[depth_one]
    allowed = torch.tensor([10 * GAMMA**6, 10 * GAMMA**5], dtype=exit_mean.dtype)
    assert ((exit_mean.unsqueeze(1) - allowed).abs().amin(1) < 1e-4).all()
