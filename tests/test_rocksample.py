"""RockSample(n, k): layouts, rewards, terminals, CHECK noise, likelihood, leaf heuristic."""
import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from torchrl_voila.envs import POMDPInputError, make, make_model
from torchrl_voila.envs.problems import RockSample
from torchrl_voila.envs.problems.rocksample import BAD, EAST, GOOD, NONE, NORTH, SAMPLE, SOUTH, WEST

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def make_state(model, positions, rocks, exited=None):
    """A flat batch of hand-built states."""
    positions = torch.as_tensor(positions, dtype=torch.long, device=model.device).reshape(-1, 2)
    n = positions.shape[0]
    rocks = torch.as_tensor(rocks, dtype=torch.bool, device=model.device).reshape(n, model.k)
    exited = torch.zeros(n, dtype=torch.bool) if exited is None else torch.as_tensor(exited)
    return TensorDict(
        {"position": positions, "rocks": rocks, "exited": exited.to(model.device)},
        batch_size=[n],
        device=model.device,
    )


def step(model, state, action, generator=None):
    action = torch.as_tensor(action, dtype=torch.long, device=model.device).reshape(state.batch_size)
    td = TensorDict({"state": state, "action": action}, batch_size=state.batch_size, device=model.device)
    return model.step(td, generator=generator)["next"]


# ---------------------------------------------------------------------- layouts
def test_standard_layout_7_8():
    model = RockSample(7, 8)
    assert model.start.tolist() == [0, 3]
    assert model.rock_positions.tolist() == [[2, 0], [0, 1], [3, 1], [6, 3], [2, 4], [3, 4], [5, 5], [1, 6]]
    assert model.num_actions == 13 and model.num_observation_keys == 3
    assert model.discount == 0.95 and model.max_episode_steps == 90


def test_standard_layout_11_11():
    model = RockSample(11, 11)
    assert model.start.tolist() == [0, 5]
    assert model.rock_positions.tolist() == [
        [0, 3], [0, 7], [1, 8], [2, 4], [3, 3], [3, 8], [4, 3], [5, 8], [6, 1], [9, 3], [9, 9]
    ]
    assert model.num_actions == 16


def test_random_layout_is_fixed_by_the_seed():
    a, b, c = RockSample(6, 5, seed=3), RockSample(6, 5, seed=3), RockSample(6, 5, seed=4)
    assert a.start.tolist() == [0, 3]
    assert torch.equal(a.rock_positions, b.rock_positions)
    assert not torch.equal(a.rock_positions, c.rock_positions)
    cells = a.rock_positions[:, 0] * 6 + a.rock_positions[:, 1]
    assert cells.unique().numel() == 5 and a.rock_positions.min() >= 0 and a.rock_positions.max() < 6
    # The layout does not depend on how much of the model's own stream was used.
    a.initial_belief(10)
    assert torch.equal(RockSample(6, 5, seed=3).rock_positions, a.rock_positions)


def test_bad_sizes_are_rejected():
    with pytest.raises(ValueError, match=r"k must be an integer in \[1, 4\]"):
        RockSample(2, 5)
    with pytest.raises(ValueError, match="n must be"):
        RockSample(0, 1)


def test_registry_and_env_specs():
    assert isinstance(make_model("rocksample", n=7, k=8), RockSample)
    for kwargs in ({"n": 7, "k": 8}, {"n": 11, "k": 11}, {"n": 4, "k": 3}):
        check_env_specs(make("rocksample", batch_size=[3], seed=0, expose_state=True, **kwargs))
    check_env_specs(make("rocksample", seed=0))


def test_initial_belief():
    model = RockSample(7, 8, seed=0)
    belief = model.initial_belief(100_000)["state"]
    assert (belief["position"] == torch.tensor([0, 3])).all()
    assert not belief["exited"].any()
    good = belief["rocks"].float().mean(0)
    sigma = math.sqrt(0.25 / 100_000)
    assert (good - 0.5).abs().max() < 5 * sigma


# ---------------------------------------------------------------------- rewards and terminals
@pytest.mark.parametrize("device", DEVICES)
def test_moves_and_walls(device):
    model = RockSample(7, 8, device=device)
    rocks = torch.zeros(8, dtype=torch.bool)
    cases = [  # position, action, expected position, reward
        ((3, 3), NORTH, (3, 4), 0.0),
        ((3, 3), EAST, (4, 3), 0.0),
        ((3, 3), SOUTH, (3, 2), 0.0),
        ((3, 3), WEST, (2, 3), 0.0),
        ((3, 6), NORTH, (3, 6), -100.0),
        ((3, 0), SOUTH, (3, 0), -100.0),
        ((0, 2), WEST, (0, 2), -100.0),
        ((0, 6), NORTH, (0, 6), -100.0),
    ]
    state = make_state(model, [c[0] for c in cases], rocks.expand(len(cases), 8))
    out = step(model, state, [c[1] for c in cases])
    assert out["state", "position"].tolist() == [list(c[2]) for c in cases]
    assert out["reward"].tolist() == [c[3] for c in cases]
    assert not out["terminated"].any() and not out["state", "exited"].any()
    assert (out["observation"] == NONE).all()


def test_exit_east_is_terminal_and_absorbing():
    model = RockSample(7, 8)
    state = make_state(model, [(6, 2)], torch.ones(1, 8))
    out = step(model, state, [EAST])
    assert out["reward"].item() == 10.0 and out["terminated"].item() and out["state", "exited"].item()
    # The exited state stays exited, pays nothing and observes NONE, whatever the action.
    after = out["state"].expand(model.num_actions).clone()
    out2 = step(model, after, torch.arange(model.num_actions))
    assert (out2["reward"] == 0).all() and out2["terminated"].all() and out2["state", "exited"].all()
    assert (out2["observation"] == NONE).all()
    assert torch.equal(out2["state", "rocks"], after["rocks"])


def test_sample_rewards_and_rock_update():
    model = RockSample(7, 8)
    rocks = torch.tensor([[True, False, True, False, True, False, True, False]]).expand(4, 8)
    # (2,0) is rock 0 (good); (0,1) is rock 1 (bad); (1,1) has no rock; (3,1) is rock 2 (good).
    state = make_state(model, [(2, 0), (0, 1), (1, 1), (3, 1)], rocks)
    out = step(model, state, [SAMPLE] * 4)
    assert out["reward"].tolist() == [10.0, -10.0, -100.0, 10.0]
    expected = rocks.clone()
    expected[0, 0] = False
    expected[3, 2] = False
    assert torch.equal(out["state", "rocks"], expected)
    assert out["state", "position"].tolist() == state["position"].tolist()
    assert not out["terminated"].any() and (out["observation"] == NONE).all()
    # Sampling the same (now bad) rock again costs -10.
    again = step(model, out["state"][:1], [SAMPLE])
    assert again["reward"].item() == -10.0


def test_check_costs_nothing_and_does_not_move():
    model = RockSample(7, 8)
    state = make_state(model, [(3, 3)] * 8, torch.ones(8, 8))
    out = step(model, state, torch.arange(5, 13))
    assert (out["reward"] == 0).all() and not out["terminated"].any()
    assert (out["state", "position"] == torch.tensor([3, 3])).all()
    assert torch.equal(out["state", "rocks"], state["rocks"])
    assert ((out["observation"] == GOOD) | (out["observation"] == BAD)).all()


def test_reward_and_termination_matches_step():
    model = RockSample(5, 4, seed=1)
    gen = torch.Generator().manual_seed(0)
    n = 2000
    state = make_state(
        model,
        torch.randint(5, (n, 2), generator=gen),
        torch.rand(n, 4, generator=gen) < 0.5,
        torch.rand(n, generator=gen) < 0.1,
    )
    action = torch.randint(model.num_actions, (n,), generator=gen)
    out = step(model, state, action)
    reward, terminated = model.reward_and_termination(state, action, out["state"])
    assert torch.equal(reward, out["reward"]) and torch.equal(terminated, out["terminated"])


# ---------------------------------------------------------------------- CHECK noise and likelihood
def efficiency(distance, half=20.0):
    return 0.5 * (1.0 + 2.0 ** (-distance / half))


@pytest.mark.parametrize("half", [20.0, 2.0])
def test_check_efficiency_matches_distance(half):
    """Empirical accuracy of CHECK within 5 binomial standard errors at several distances."""
    model = RockSample(7, 8, half_efficiency_distance=half, seed=0)
    num_samples = 100_000
    rock = 3  # at (6, 3)
    for position in [(6, 3), (5, 3), (3, 7), (0, 0)]:
        distance = math.dist(position, (6, 3))
        eff = efficiency(distance, half)
        rocks = torch.rand(num_samples, 8, generator=torch.Generator().manual_seed(1)) < 0.5
        state = make_state(model, torch.tensor(position).expand(num_samples, 2), rocks)
        out = step(model, state, torch.full((num_samples,), 5 + rock))
        correct = (out["observation"] == rocks[:, rock].long()).float().mean().item()
        tolerance = 5 * math.sqrt(eff * (1 - eff) / num_samples) + 1e-9
        assert abs(correct - eff) <= tolerance, (position, correct, eff)


def test_observation_log_prob_is_exact():
    model = RockSample(7, 8, seed=0)
    n = 64
    gen = torch.Generator().manual_seed(2)
    state = make_state(model, torch.randint(7, (n, 2), generator=gen), torch.rand(n, 8, generator=gen) < 0.5)
    action = torch.randint(model.num_actions, (n,), generator=gen)
    nxt = step(model, state, action)["state"]
    probs = torch.stack(
        [model.observation_log_prob(nxt, action, torch.full((n,), o)).exp() for o in (BAD, GOOD, NONE)], -1
    )
    torch.testing.assert_close(probs.sum(-1), torch.ones(n))
    for i in range(n):  # scalar reference
        a = int(action[i])
        if a < 5:
            assert probs[i].tolist() == [0.0, 0.0, 1.0]
        else:
            rock = a - 5
            eff = efficiency(math.dist(nxt["position"][i].tolist(), model.rock_positions[rock].tolist()))
            good = bool(nxt["rocks"][i, rock])
            expected = [1 - eff, eff, 0.0] if good else [eff, 1 - eff, 0.0]
            torch.testing.assert_close(probs[i], torch.tensor(expected))


def test_observation_key():
    model = RockSample()
    obs = torch.tensor([[0, 1], [2, 1]])
    assert torch.equal(model.observation_key(obs), obs)


# ---------------------------------------------------------------------- leaf heuristic
def greedy_tour_value(model, position, rocks, exited, check_steps=0):
    """Scalar reference of the leaf heuristic: best truncation of the nearest-good-rock tour
    (``check_steps`` more steps at each rock before its SAMPLE)."""
    if exited:
        return 0.0
    gamma, n = model.discount, model.n
    x, y = position
    elapsed, collected = 0, 0.0
    best = 10.0 * gamma ** (n - 1 - x)
    remaining = [i for i in range(model.k) if rocks[i]]
    cells = model.rock_positions.tolist()
    while remaining:
        nearest = min(remaining, key=lambda i: (abs(cells[i][0] - x) + abs(cells[i][1] - y), i))
        walk = abs(cells[nearest][0] - x) + abs(cells[nearest][1] - y) + check_steps
        collected += 10.0 * gamma ** (elapsed + walk)
        elapsed += walk + 1
        x, y = cells[nearest]
        remaining.remove(nearest)
        best = max(best, collected + 10.0 * gamma ** (elapsed + n - 1 - x))
    return best


@pytest.mark.parametrize("size", [(7, 8), (11, 11), (5, 4)])
def test_leaf_value_matches_scalar_reference(size):
    model = RockSample(*size, seed=5, heuristic="tour", tour_check_steps=0)
    n_grid, k = size
    gen = torch.Generator().manual_seed(3)
    num = 300
    state = make_state(
        model,
        torch.randint(n_grid, (num, 2), generator=gen),
        torch.rand(num, k, generator=gen) < 0.5,
        torch.rand(num, generator=gen) < 0.1,
    )
    value = model.leaf_value(state)
    expected = torch.tensor(
        [
            greedy_tour_value(model, state["position"][i].tolist(), state["rocks"][i].tolist(), bool(state["exited"][i]))
            for i in range(num)
        ]
    )
    torch.testing.assert_close(value, expected)
    assert value.shape == (num,) and value.dtype == torch.float32


@pytest.mark.parametrize("check_steps", [1, 2])
def test_tour_check_steps_delay_every_sample(check_steps):
    model = RockSample(7, 8, heuristic="tour", tour_check_steps=check_steps)
    gen = torch.Generator().manual_seed(4)
    state = make_state(model, torch.randint(7, (300, 2), generator=gen), torch.rand(300, 8, generator=gen) < 0.5,
                       torch.rand(300, generator=gen) < 0.1)
    expected = torch.tensor([
        greedy_tour_value(model, state["position"][i].tolist(), state["rocks"][i].tolist(), bool(state["exited"][i]),
                          check_steps)
        for i in range(300)
    ])
    value = model.leaf_value(state)
    torch.testing.assert_close(value, expected)
    full_information = RockSample(7, 8, heuristic="tour", tour_check_steps=0).leaf_value(state)
    assert (value <= full_information + 1e-5).all() and (value < full_information - 0.5).any()
    # From the start with rock 1 (at (0, 1), two steps away) the only good rock: sample it after
    # 2 + check_steps steps, then walk 6 east from x = 0 (exit on step 2 + check_steps + 1 + 6).
    start = make_state(model, [[0, 3]], [[False, True] + [False] * 6])
    gamma = 0.95
    walk_east = 10 * gamma**6
    via_rock = 10 * gamma ** (2 + check_steps) + 10 * gamma ** (2 + check_steps + 7)
    assert model.leaf_value(start).item() == pytest.approx(max(walk_east, via_rock), abs=1e-5)
    with pytest.raises(ValueError, match="tour_check_steps"):
        RockSample(7, 8, tour_check_steps=-1)


def test_leaf_value_batch_shape_and_device_consistency():
    model = RockSample(7, 8, seed=0)
    belief = model.initial_belief(50).reshape(5, 10)
    value = model.leaf_value(belief["state"])
    assert value.shape == (5, 10)
    torch.testing.assert_close(value.reshape(-1), model.leaf_value(belief["state"].reshape(-1)))


def fully_observable_values(model):
    """Every non-exited state of a small model and its value by value iteration on the fully
    observable MDP (CHECKs are no-ops there, so moves and SAMPLE): ``(states, value float64)``."""
    n, k, gamma = model.n, model.k, model.discount
    xs, ys, bits = torch.meshgrid(torch.arange(n), torch.arange(n), torch.arange(2**k), indexing="ij")
    xs, ys, bits = xs.reshape(-1), ys.reshape(-1), bits.reshape(-1)
    rocks = (bits.unsqueeze(1) >> torch.arange(k)) & 1 == 1
    num_states = xs.numel()
    states = make_state(model, torch.stack([xs, ys], -1), rocks)
    index = lambda s: (s["position"][:, 0] * n + s["position"][:, 1]) * 2**k + (  # noqa: E731
        s["rocks"].long() << torch.arange(k)
    ).sum(-1)
    rewards, successors, exits = [], [], []
    for action in range(5):
        out = step(model, states, torch.full((num_states,), action))
        rewards.append(out["reward"])
        successors.append(index(out["state"]))
        exits.append(out["terminated"])
    rewards, successors, exits = torch.stack(rewards).double(), torch.stack(successors), torch.stack(exits)
    value = torch.zeros(num_states, dtype=torch.float64)
    for _ in range(2000):  # a contraction: stop once converged to 1e-9
        new_value = (rewards + gamma * torch.where(exits, 0.0, value[successors])).max(0).values
        converged = (new_value - value).abs().max() < 1e-9
        value = new_value
        if converged:
            break
    assert converged
    return states, value


def test_leaf_value_lies_between_blind_east_and_the_mdp_value():
    """The heuristic is a feasible full-information policy's return: >= walking east, <= MDP optimum."""
    model = RockSample(4, 3, seed=2, heuristic="tour", tour_check_steps=0)
    states, value = fully_observable_values(model)
    heuristic = model.leaf_value(states).double()
    blind_east = 10.0 * model.discount ** (model.n - 1 - states["position"][:, 0].double())
    assert (heuristic >= blind_east - 1e-5).all()
    assert (heuristic <= value + 1e-4).all()
    # Not vacuous: with good rocks around, the tour beats walking east somewhere.
    assert (heuristic > blind_east + 1.0).any()


@pytest.mark.parametrize("size, seed", [((4, 3), 2), ((5, 5), 1), ((4, 6), 3)])
def test_mdp_leaf_is_the_fully_observable_optimum(size, seed):
    """``heuristic="mdp"`` equals value iteration on the fully observable MDP in every state,
    and is above the greedy tour somewhere (the greedy order is not always the best one)."""
    model = RockSample(*size, seed=seed, heuristic="mdp")
    assert model.leaf_value_bound == "upper"
    states, value = fully_observable_values(model)
    torch.testing.assert_close(model.leaf_value(states).double(), value, atol=1e-4, rtol=0)
    exited = states.clone().set("exited", torch.ones(states.shape[0], dtype=torch.bool))
    assert (model.leaf_value(exited) == 0).all()
    tour = RockSample(*size, seed=seed, heuristic="tour", tour_check_steps=0).leaf_value(states).double()
    assert (tour <= value + 1e-4).all()
    if size == (4, 6):
        assert (value - tour).max() > 0.1


def test_mdp_leaf_on_the_standard_layout():
    model, tour = RockSample(7, 8, heuristic="mdp"), RockSample(7, 8, heuristic="tour", tour_check_steps=0)
    gen = torch.Generator().manual_seed(0)
    state = make_state(model, torch.randint(7, (500, 2), generator=gen), torch.rand(500, 8, generator=gen) < 0.5)
    mdp, greedy = model.leaf_value(state), tour.leaf_value(state)
    assert (mdp >= greedy - 1e-4).all() and (mdp > greedy + 0.5).any()
    none_good = state.clone().set("rocks", torch.zeros(500, 8, dtype=torch.bool))
    torch.testing.assert_close(model.leaf_value(none_good), 10.0 * 0.95 ** (6 - state["position"][:, 0].float()))
    with pytest.raises(ValueError, match="k <= 12"):
        RockSample(13, 13, heuristic="mdp")


def test_exit_heuristic_is_walking_east():
    assert RockSample(7, 8).heuristic == "tour" and RockSample(7, 8).leaf_value_bound == "upper"
    assert RockSample(7, 8).tour_check_steps == 2
    model = RockSample(7, 8, seed=0, heuristic="exit")
    assert model.leaf_value_bound == "lower"
    gen = torch.Generator().manual_seed(0)
    state = make_state(
        model, torch.randint(7, (200, 2), generator=gen), torch.rand(200, 8, generator=gen) < 0.5,
        torch.rand(200, generator=gen) < 0.1,
    )
    expected = torch.where(state["exited"], 0.0, 10.0 * 0.95 ** (6 - state["position"][:, 0].float()))
    torch.testing.assert_close(model.leaf_value(state), expected)
    with pytest.raises(ValueError, match="heuristic"):
        RockSample(7, 8, heuristic="greedy")


def test_out_of_range_actions_are_rejected():
    model = RockSample(7, 8)
    state = model.initial_belief(2)["state"]
    with pytest.raises(POMDPInputError, match=r"action ids must lie in \[0, 13\)"):
        step(model, state, [0, 13])
