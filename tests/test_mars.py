"""Tests of the Multi-Agent RockSample problem MARS(n, m) (benchmarks.md section 2, VOPP convention)."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from torchrl_voila.envs import make
from torchrl_voila.envs.problems import MARS
from torchrl_voila.envs.problems.mars import BAD, EAST, GOOD, NONE, NORTH, SAMPLE, SOUTH, WEST, default_episode_steps
from torchrl_voila.modules.particle_filter import ParticleFilter
from torchrl_voila.planners.random import RandomPlanner

GAMMA = 0.983


def check(rock: int) -> int:
    return 5 + rock


def make_state(model, agents, rocks, good, last=(-1, -1), batch=1):
    """A hand-built state: ``agents`` [(x, y)] * 2 (``(-1, -1)`` = exited), ``rocks`` [(x, y)] * m."""
    i16 = dict(dtype=torch.int16)
    state = TensorDict(
        {
            "agent_x": torch.tensor([a[0] for a in agents], **i16),
            "agent_y": torch.tensor([a[1] for a in agents], **i16),
            "rock_good": torch.tensor(good, dtype=torch.bool),
            "last_action": torch.tensor(last, **i16),
            "rock_x": torch.tensor([r[0] for r in rocks], **i16),
            "rock_y": torch.tensor([r[1] for r in rocks], **i16),
        },
        batch_size=[],
    )
    return state.expand(batch).clone()


def step_once(model, state, a0, a1, seed=0):
    action = model.encode_action(torch.tensor(a0), torch.tensor(a1)).expand(state.batch_size[0]).clone()
    td = TensorDict({"state": state, "action": action}, batch_size=state.batch_size)
    return model.step(td, generator=torch.Generator().manual_seed(seed))["next"]


@pytest.fixture
def model():
    return MARS(5, 3, seed=0)


ROCKS = [(2, 2), (4, 1), (1, 4)]


# ---------------------------------------------------------------------------- packing and facts
def test_sizes_and_episode_lengths():
    assert MARS(20, 20).num_actions == 625 and MARS(20, 20).max_episode_steps == 90
    big = MARS(50, 50)
    assert big.num_actions == 3025 and big.max_episode_steps == 600
    assert default_episode_steps(5) == 90 and default_episode_steps(35) == 345
    assert MARS(5, 3, max_episode_steps=7).max_episode_steps == 7
    assert MARS().discount == GAMMA and MARS().num_observation_keys == 9
    assert MARS(20, 20).start.tolist() == [[0, 11], [0, 9]]
    assert big.start.tolist() == [[0, 26], [0, 24]]


@pytest.mark.parametrize("kwargs", [dict(n=2, m=1), dict(n=5, m=0), dict(n=3, m=8), dict(n=5, m=3, discount=0.0)])
def test_bad_arguments_raise(kwargs):
    with pytest.raises(ValueError):
        MARS(**kwargs)


def test_joint_action_packing(model):
    base = 5 + model.m
    a0, a1 = torch.meshgrid(torch.arange(base), torch.arange(base), indexing="ij")
    joint = model.encode_action(a0.reshape(-1), a1.reshape(-1))
    assert joint.tolist() == list(range(base * base))  # a0 * (5 + m) + a1, VOPP order
    decoded = model.decode_action(joint)
    assert torch.equal(decoded[:, 0], a0.reshape(-1)) and torch.equal(decoded[:, 1], a1.reshape(-1))
    # agent 0 WEST (3), agent 1 CHECK rock 2 (7): 3 * 8 + 7
    assert model.encode_action(torch.tensor(WEST), torch.tensor(check(2))).item() == 31


def test_joint_observation_packing(model):
    o0, o1 = torch.meshgrid(torch.arange(3), torch.arange(3), indexing="ij")
    obs = torch.stack((o0.reshape(-1), o1.reshape(-1)), -1)
    assert model.observation_key(obs).tolist() == list(range(9))  # o0 * 3 + o1
    assert model.observation_key(torch.tensor([[GOOD, BAD]])).tolist() == [7]


def test_rock_layouts_distinct_exclude_starts_and_shared_by_particles():
    model = MARS(6, 20, seed=0)
    tasks = model.sample_task(2000)
    pos = tasks["rock_positions"].long()
    assert pos.shape == (2000, 20, 2) and tasks["rock_positions"].dtype == torch.int16
    assert pos.min() >= 0 and pos.max() <= 5
    cells = pos[..., 0] * 6 + pos[..., 1]
    assert (cells.sort(-1).values.diff(dim=-1) > 0).all()  # distinct
    start_cells = model.start[:, 0].long() * 6 + model.start[:, 1].long()
    assert not torch.isin(cells, start_cells).any()
    # uniform over the 34 allowed cells: each is used with frequency 20 / 34
    counts = torch.bincount(cells.reshape(-1), minlength=36).float()
    allowed = torch.ones(36, dtype=torch.bool)
    allowed[start_cells] = False
    assert (counts[~allowed] == 0).all()
    freq = counts[allowed] / 2000
    p = 20 / 34
    assert (freq - p).abs().max() < 5 * math.sqrt(p * (1 - p) / 2000)
    # redrawn per task; every particle of a belief carries its task's layout
    belief = model.initial_belief(50, task=tasks[:3])
    assert belief.batch_size == (3, 50)
    for row in range(3):
        assert (belief["state", "rock_x"][row] == tasks["rock_positions"][row, :, 0]).all()
        assert (belief["state", "rock_y"][row] == tasks["rock_positions"][row, :, 1]).all()
    assert not torch.equal(tasks["rock_positions"][0], tasks["rock_positions"][1])


def test_initial_belief(model):
    belief = model.initial_belief(40_000)["state"]
    assert belief["agent_x"].unique().tolist() == [0]
    assert (belief["agent_y"] == torch.tensor([3, 1], dtype=torch.int16)).all()
    assert (belief["last_action"] == -1).all()
    assert abs(belief["rock_good"].float().mean().item() - 0.5) < 0.01
    corr = torch.corrcoef(belief["rock_good"].float().T)
    assert (corr - torch.eye(3)).abs().max() < 0.03  # independent rocks
    assert model.state_spec.is_in(belief)


# ---------------------------------------------------------------------------- reward rules
def test_exit_gives_ten_and_marks_exited(model):
    state = make_state(model, [(4, 3), (2, 1)], ROCKS, [1, 0, 1])
    out = step_once(model, state, EAST, NORTH)
    assert out["reward"].tolist() == [10.0]
    assert out["state", "agent_x"].tolist() == [[-1, 2]] and out["state", "agent_y"].tolist() == [[-1, 0]]
    assert out["terminated"].tolist() == [False]  # agent 1 is still on the map
    out2 = step_once(model, out["state"], SAMPLE, EAST)  # agent 0's SAMPLE is ignored
    assert out2["reward"].tolist() == [0.0] and out2["terminated"].tolist() == [False]
    assert out2["state", "agent_x"].tolist() == [[-1, 3]]


def test_both_exit_same_step_is_terminal(model):
    state = make_state(model, [(4, 3), (4, 0)], ROCKS, [1, 1, 1])
    out = step_once(model, state, EAST, EAST)
    assert out["reward"].tolist() == [20.0] and out["terminated"].tolist() == [True]
    assert model.is_success(out["state"]).tolist() == [True]


@pytest.mark.parametrize(
    "agent, action",
    [((2, 0), NORTH), ((2, 4), SOUTH), ((0, 2), WEST)],
)
def test_illegal_move_costs_100_and_stays(model, agent, action):
    state = make_state(model, [agent, (1, 1)], ROCKS, [1, 1, 1])
    out = step_once(model, state, action, EAST)
    assert out["reward"].tolist() == [-100.0]
    assert out["state", "agent_x"].tolist() == [[agent[0], 2]] and out["state", "agent_y"].tolist() == [[agent[1], 1]]
    both = step_once(model, make_state(model, [agent, agent], ROCKS, [1, 1, 1]), action, action)
    assert both["reward"].tolist() == [-200.0]


def test_legal_moves(model):
    state = make_state(model, [(2, 2), (2, 2)], ROCKS, [0, 0, 0])
    for action, expected in ((EAST, (3, 2)), (NORTH, (2, 1)), (SOUTH, (2, 3)), (WEST, (1, 2))):
        out = step_once(model, state, action, check(0))
        assert out["reward"].tolist() == [0.0]
        assert (out["state", "agent_x"][0, 0].item(), out["state", "agent_y"][0, 0].item()) == expected
        assert out["state", "last_action"].tolist() == [[action, check(0)]]


def test_sample_good_bad_and_off_rock(model):
    state = make_state(model, [(2, 2), (4, 1)], ROCKS, [1, 0, 1])  # agent 0 on good rock 0, agent 1 on bad rock 1
    out = step_once(model, state, SAMPLE, NORTH)
    assert out["reward"].tolist() == [10.0]
    assert out["state", "rock_good"].tolist() == [[False, False, True]]  # sampled good rock turns bad
    out = step_once(model, out["state"], SAMPLE, SAMPLE)  # rock 0 is bad now; agent 1 moved off to (4, 0)
    assert out["reward"].tolist() == [-10.0 - 100.0]
    out = step_once(model, state, EAST, SAMPLE)  # bad rock 1
    assert out["reward"].tolist() == [-10.0]
    assert out["state", "rock_good"].tolist() == [[True, False, True]]
    off = make_state(model, [(3, 3), (0, 0)], ROCKS, [1, 1, 1])
    out = step_once(model, off, SAMPLE, SAMPLE)
    assert out["reward"].tolist() == [-200.0] and out["state", "rock_good"].tolist() == [[True, True, True]]


def test_both_sampling_the_same_good_rock(model):
    state = make_state(model, [(1, 4), (1, 4)], ROCKS, [0, 1, 1])
    out = step_once(model, state, SAMPLE, SAMPLE)
    assert out["reward"].tolist() == [0.0]  # agent 0 +10, then agent 1 finds it bad: -10
    assert out["state", "rock_good"].tolist() == [[False, True, False]]
    bad = make_state(model, [(1, 4), (1, 4)], ROCKS, [0, 1, 0])
    assert step_once(model, bad, SAMPLE, SAMPLE)["reward"].tolist() == [-20.0]
    # agent 1 alone on a good rock while agent 0 samples elsewhere: +10 - 100
    apart = make_state(model, [(0, 0), (1, 4)], ROCKS, [0, 1, 1])
    assert step_once(model, apart, SAMPLE, SAMPLE)["reward"].tolist() == [-90.0]


def test_exited_agent_gives_zero_and_none(model):
    state = make_state(model, [(-1, -1), (2, 2)], ROCKS, [1, 1, 1])
    for action in range(5 + model.m):
        out = step_once(model, state, action, check(0))
        assert out["reward"].tolist() == [0.0]
        assert out["state", "agent_x"][0, 0].item() == -1 and out["state", "agent_y"][0, 0].item() == -1
        assert out["observation"][0, 0].item() == NONE
        assert out["observation"][0, 1].item() == GOOD  # agent 1 checks rock 0 from distance 0
        assert out["terminated"].tolist() == [False]
    done = make_state(model, [(-1, -1), (-1, -1)], ROCKS, [1, 1, 1])
    out = step_once(model, done, SAMPLE, check(1))
    assert out["reward"].tolist() == [0.0] and out["observation"].tolist() == [[NONE, NONE]]
    assert out["terminated"].tolist() == [True]


def test_non_check_actions_observe_none(model):
    state = make_state(model, [(2, 2), (1, 1)], ROCKS, [1, 1, 1], batch=100)
    for a0, a1 in ((EAST, NORTH), (SAMPLE, WEST), (SOUTH, SAMPLE)):
        assert (step_once(model, state, a0, a1)["observation"] == NONE).all()


# ---------------------------------------------------------------------------- order and CHECK noise
def test_check_sees_this_steps_samples(model):
    # agent 0 samples good rock 0 while agent 1 checks it from distance 0 (efficiency 1)
    state = make_state(model, [(2, 2), (2, 2)], ROCKS, [1, 1, 1], batch=1000)
    out = step_once(model, state, SAMPLE, check(0))
    assert (out["observation"][:, 1] == BAD).all() and (out["observation"][:, 0] == NONE).all()
    assert (out["reward"] == 10.0).all()
    # without agent 0's sample the same CHECK reports GOOD
    out = step_once(model, state, check(1), check(0))
    assert (out["observation"][:, 1] == GOOD).all()


@pytest.mark.parametrize("offset", [(0, 0), (3, 0), (3, 4), (12, 5), (19, 19)])
def test_check_efficiency_vs_distance(offset):
    model = MARS(20, 2, seed=0)
    num = 100_000
    rocks = [(offset[0], offset[1]), (19, 0)]
    # agent 0 checks rock 0 (true: good); agent 1 checks rock 1 (true: bad) from (19, 0) + (0, 3)
    state = make_state(model, [(0, 0), (19, 3)], rocks, [1, 0], batch=num)
    out = step_once(model, state, check(0), check(1), seed=1)
    obs = out["observation"]
    eff0 = 0.5 * (1 + 2 ** (-math.hypot(*offset) / 20))
    eff1 = 0.5 * (1 + 2 ** (-3 / 20))
    correct0 = (obs[:, 0] == GOOD).float()
    correct1 = (obs[:, 1] == BAD).float()
    assert ((obs == BAD) | (obs == GOOD)).all()
    for freq, eff in ((correct0.mean(), eff0), (correct1.mean(), eff1)):
        tolerance = 5 * math.sqrt(eff * (1 - eff) / num) + 1e-9
        assert abs(freq.item() - eff) <= tolerance
    # independent noise per agent: joint frequency is the product
    joint = (correct0 * correct1).mean().item()
    assert abs(joint - eff0 * eff1) < 5 * math.sqrt(eff0 * eff1 * (1 - eff0 * eff1) / num) + 1e-9
    # the exact likelihood agrees: probabilities of the 9 joint observations sum to 1
    probs = []
    for o0 in range(3):
        for o1 in range(3):
            o = torch.tensor([[o0, o1]]).expand(1, 2)
            lp = model.observation_log_prob(out["state"][:1], model.encode_action(torch.tensor([5]), torch.tensor([6])), o)
            probs.append(lp.exp().item())
    assert abs(sum(probs) - 1.0) < 1e-5
    assert abs(probs[GOOD * 3 + BAD] - eff0 * eff1) < 1e-5


def test_observation_log_prob_matches_sampling(model):
    state = make_state(model, [(0, 0), (-1, -1)], ROCKS, [1, 0, 1], batch=50_000)
    action = model.encode_action(torch.tensor(check(1)), torch.tensor(check(0)))
    out = step_once(model, state, check(1), check(0), seed=3)
    keys = model.observation_key(out["observation"])
    freq = torch.bincount(keys, minlength=9).float() / 50_000
    all_obs = torch.stack(torch.meshgrid(torch.arange(3), torch.arange(3), indexing="ij"), -1).reshape(9, 2)
    lp = model.observation_log_prob(out["state"][:9], action.expand(9), all_obs)
    assert torch.allclose(freq, lp.exp(), atol=0.01)
    # agent 0 checks: never NONE; agent 1 exited: never anything but NONE
    assert lp.exp()[[0, 1, 2, 4, 5, 7, 8]].sum() == 0
    assert lp.exp()[[BAD * 3, GOOD * 3]].sum().item() == pytest.approx(1.0, abs=1e-6)
    eff = 0.5 * (1 + 2 ** (-math.hypot(4, 1) / 20))
    assert lp.exp()[BAD * 3].item() == pytest.approx(eff, abs=1e-6)  # rock 1 is bad


# ---------------------------------------------------------------------------- reward_and_termination
def test_reward_and_termination_matches_step():
    model = MARS(6, 4, seed=0)
    state = random_states(model, 5000, torch.Generator().manual_seed(0))
    action = torch.randint(model.num_actions, (5000,), generator=torch.Generator().manual_seed(1))
    out = model.step(TensorDict({"state": state, "action": action}, [5000]))["next"]
    reward, terminated = model.reward_and_termination(state, action, out["state"])
    assert torch.equal(reward, out["reward"]) and torch.equal(terminated, out["terminated"])
    assert set(out["reward"].unique().tolist()) <= {-200.0, -110.0, -100.0, -90.0, -20.0, -10.0, 0.0, 10.0, 20.0}


# ---------------------------------------------------------------------------- leaf heuristic
def random_states(model, num, generator):
    """Random states: agents anywhere, on rocks or exited; random rock bits and last actions."""
    n, m = model.n, model.m
    layout = model.sample_task(num, generator=generator)["rock_positions"]
    x = torch.randint(0, n, (num, 2), generator=generator)
    y = torch.randint(0, n, (num, 2), generator=generator)
    on_rock = torch.rand(num, 2, generator=generator) < 0.4
    which = torch.randint(0, m, (num, 2), generator=generator)
    rock_xy = layout.long().gather(1, which.unsqueeze(-1).expand(num, 2, 2))
    x = torch.where(on_rock, rock_xy[..., 0], x)
    y = torch.where(on_rock, rock_xy[..., 1], y)
    shared = torch.rand(num, generator=generator) < 0.2
    x[:, 1] = torch.where(shared, x[:, 0], x[:, 1])
    y[:, 1] = torch.where(shared, y[:, 0], y[:, 1])
    exited = torch.rand(num, 2, generator=generator) < 0.2
    x, y = x.masked_fill(exited, -1), y.masked_fill(exited, -1)
    good = torch.rand(num, m, generator=generator) < torch.rand(num, 1, generator=generator)
    last = torch.randint(-1, 5 + m, (num, 2), generator=generator)
    return TensorDict(
        {
            "agent_x": x.to(torch.int16),
            "agent_y": y.to(torch.int16),
            "rock_good": good,
            "last_action": last.to(torch.int16),
            "rock_x": layout[..., 0].contiguous(),
            "rock_y": layout[..., 1].contiguous(),
        },
        batch_size=[num],
    )


def reference_heuristic(state, n, gamma):
    """Plain scalar ``_greedy_heuristic_simple`` of benchmarks.md section 2, one state."""
    ax, ay = state["agent_x"].tolist(), state["agent_y"].tolist()
    good, last = state["rock_good"].tolist(), state["last_action"].tolist()
    rx, ry = state["rock_x"].tolist(), state["rock_y"].tolist()
    alive = [ax[i] >= 0 for i in range(2)]
    terms, rock_under = [0.0, 0.0], [None, None]
    for i in range(2):
        if not alive[i]:
            continue
        distances = [(abs(ax[i] - rx[j]) + abs(ay[i] - ry[j]), j) for j in range(len(rx)) if good[j]]
        if not distances:
            continue
        d, j = min(distances)
        terms[i] = max(12 * gamma, 10) if d == 0 else 12 * gamma**d
        rock_under[i] = j if d == 0 else None
    if alive[0] and alive[1] and rock_under[0] is not None and rock_under[0] == rock_under[1]:
        value = 12.0
    else:
        value = terms[0] + terms[1]
    for i in range(2):
        if alive[i] and last[i] >= 5:
            j = last[i] - 5
            value -= max(0, abs(ax[i] - rx[j]) + abs(ay[i] - ry[j]) - 2)
    if not any(good):
        for i in range(2):
            if alive[i]:
                value += 10 * gamma ** (n - 1 - ax[i])
    return value


@pytest.mark.parametrize("n, m", [(6, 4), (20, 20)])
def test_leaf_value_matches_scalar_reference(n, m):
    model = MARS(n, m, seed=0, heuristic="vopp")
    state = random_states(model, 1500, torch.Generator().manual_seed(n))
    value = model.leaf_value(state)
    assert value.shape == (1500,) and value.dtype == torch.float32
    expected = torch.tensor([reference_heuristic(state[i], n, model.discount) for i in range(1500)])
    assert torch.allclose(value, expected.float(), atol=1e-4)


def test_leaf_value_hand_cases():
    model = MARS(5, 3, seed=0, heuristic="vopp")
    g = GAMMA
    # both on the same good rock: 12 in total, not 2 * max(12 g, 10)
    both = make_state(model, [(2, 2), (2, 2)], ROCKS, [1, 0, 0])
    assert model.leaf_value(both).item() == pytest.approx(12.0)
    # one on it, the other 2 steps away from the nearest good rock
    one = make_state(model, [(2, 2), (1, 2)], ROCKS, [1, 0, 1])
    assert model.leaf_value(one).item() == pytest.approx(max(12 * g, 10) + 12 * g)
    # no good rock: walk-east value per agent on the map
    none = make_state(model, [(1, 0), (-1, -1)], ROCKS, [0, 0, 0])
    assert model.leaf_value(none).item() == pytest.approx(10 * g**3)
    # sense-far penalty: agent 0 at (0, 0) just checked rock 1 at (4, 1): Manhattan 5 -> -3
    far = make_state(model, [(0, 0), (-1, -1)], ROCKS, [0, 0, 0], last=(check(1), check(0)))
    assert model.leaf_value(far).item() == pytest.approx(10 * g**4 - 3)
    assert model.leaf_value(make_state(model, [(-1, -1), (-1, -1)], ROCKS, [1, 1, 1])).item() == 0.0


def reference_rock_then_exit(state, n, gamma):
    """Plain scalar exit-aware heuristic (MARS's default), one state."""
    ax, ay = state["agent_x"].tolist(), state["agent_y"].tolist()
    good, last = state["rock_good"].tolist(), state["last_action"].tolist()
    rx, ry = state["rock_x"].tolist(), state["rock_y"].tolist()
    value = 0.0
    for i in range(2):
        if ax[i] < 0:
            continue
        best = 10 * gamma ** (n - 1 - ax[i])  # exit now
        for j in range(len(rx)):
            if good[j]:
                d = abs(ax[i] - rx[j]) + abs(ay[i] - ry[j])
                best = max(best, 10 * gamma**d + 10 * gamma ** (d + 1 + n - 1 - rx[j]))
        value += best
        if last[i] >= 5:
            j = last[i] - 5
            value -= max(0, abs(ax[i] - rx[j]) + abs(ay[i] - ry[j]) - 2)
    return value


@pytest.mark.parametrize("n, m", [(6, 4), (20, 20)])
def test_exit_aware_leaf_value_matches_scalar_reference(n, m):
    model = MARS(n, m, seed=0, heuristic="rock_then_exit")
    assert MARS(n, m).heuristic == "vopp"
    state = random_states(model, 1500, torch.Generator().manual_seed(n + 1))
    value = model.leaf_value(state)
    expected = torch.tensor([reference_rock_then_exit(state[i], n, model.discount) for i in range(1500)])
    assert torch.allclose(value, expected.float(), atol=1e-4)


def test_exit_aware_leaf_value_hand_cases():
    model = MARS(5, 3, seed=0, heuristic="rock_then_exit")
    g = GAMMA
    # agent 0 on good rock 0 at (2, 2): sample now (+10), then 3 columns and EAST: 10 g^3 more
    # (better than exiting now, 10 g^2); agent 1 exited.
    on_rock = make_state(model, [(2, 2), (-1, -1)], ROCKS, [1, 0, 0])
    assert model.leaf_value(on_rock).item() == pytest.approx(10 + 10 * g**3)
    # no good rock: exit now, per agent on the map
    none = make_state(model, [(1, 0), (4, 4)], ROCKS, [0, 0, 0])
    assert model.leaf_value(none).item() == pytest.approx(10 * g**3 + 10)
    with pytest.raises(ValueError, match="heuristic"):
        MARS(5, 3, heuristic="nope")


# ---------------------------------------------------------------------------- rejuvenation
def test_rejuvenation_redraws_from_prior_marginals():
    model = MARS(5, 4, seed=0)
    rocks = [(2, 2), (4, 1), (1, 4), (3, 0)]
    b, p = 2, 40_000
    gen = torch.Generator().manual_seed(0)
    prior = TensorDict({"state": make_state(model, [(2, 2), (3, 0)], rocks, [0, 0, 0, 0], batch=b * p)}, [b * p])
    marginals = torch.tensor([[0.1, 0.5, 0.8, 0.3], [0.9, 0.0, 1.0, 0.6]])
    prior_good = torch.rand(b, p, 4, generator=gen) < marginals.unsqueeze(1)
    prior = prior.reshape(b, p)
    prior["state", "rock_good"] = prior_good
    # the post-update belief: arbitrary bits, different from the prior
    post = prior.clone()
    post_good = torch.rand(b, p, 4, generator=gen) < 0.5
    post["state", "rock_good"] = post_good
    # row 0: agent 0 SAMPLEs rock 0 (stands on it), agent 1 CHECKs rock 3; row 1: agent 0 CHECKs rock 1
    action = torch.stack(
        [
            model.encode_action(torch.tensor(SAMPLE), torch.tensor(check(3))),
            model.encode_action(torch.tensor(check(1)), torch.tensor(EAST)),
        ]
    )
    out = model.rejuvenate(post, action, torch.zeros(b, 2, dtype=torch.long), prior=prior, generator=gen)
    good = out["state", "rock_good"]
    assert torch.equal(post["state", "rock_good"], post_good)  # input not modified
    kept = {0: [0, 3], 1: [1]}
    for row in range(b):
        for rock in range(4):
            if rock in kept[row]:
                assert torch.equal(good[row, :, rock], post_good[row, :, rock])
            else:
                q = marginals[row, rock].item()
                freq = good[row, :, rock].float().mean().item()
                empirical = prior_good[row, :, rock].float().mean().item()
                assert abs(freq - empirical) <= 5 * math.sqrt(max(q * (1 - q), 1e-12) / p) + 1e-9
    # redrawn independently: the two redrawn rocks of row 0 are uncorrelated
    corr = torch.corrcoef(good[0, :, 1:3].float().T)[0, 1].item()
    assert abs(corr) < 0.03
    # everything but the rock bits is untouched
    for key in ("agent_x", "agent_y", "last_action", "rock_x", "rock_y"):
        assert torch.equal(out["state", key], post["state", key])


def test_rejuvenation_ignores_actions_of_exited_agents():
    model = MARS(5, 2, seed=0)
    rocks = [(2, 2), (4, 1)]
    state = make_state(model, [(-1, -1), (-1, -1)], rocks, [1, 1], batch=1000)
    prior = TensorDict({"state": state}, [1000]).reshape(1, 1000)
    prior["state", "rock_good"] = torch.zeros(1, 1000, 2, dtype=torch.bool)  # prior marginal 0
    post = prior.clone()
    post["state", "rock_good"] = torch.ones(1, 1000, 2, dtype=torch.bool)
    action = model.encode_action(torch.tensor([check(0)]), torch.tensor([SAMPLE]))
    out = model.rejuvenate(post, action, torch.zeros(1, 2, dtype=torch.long), prior=prior)
    assert not out["state", "rock_good"].any()  # neither rock protected: both redrawn from marginal 0


def test_particle_filter_posterior_after_a_check():
    model = MARS(20, 20, seed=0)
    task = model.sample_task(1, generator=torch.Generator().manual_seed(0))
    belief = model.initial_belief(50_000, task=task, generator=torch.Generator().manual_seed(1))
    x, y = task["rock_positions"][0, 4].tolist()
    eff = 0.5 * (1 + 2 ** (-math.hypot(x - 0, y - 11) / 20))
    action = model.encode_action(torch.tensor([check(4)]), torch.tensor([NORTH]))
    observation = torch.tensor([[GOOD, NONE]])
    new, ess = ParticleFilter(model).update(belief, action, observation, generator=torch.Generator().manual_seed(2))
    good = new["state", "rock_good"][0].float().mean(0)
    assert abs(good[4].item() - eff) < 0.01  # Bayes: 0.5 eff / (0.5 eff + 0.5 (1 - eff))
    others = torch.cat([good[:4], good[5:]])
    assert (others - 0.5).abs().max() < 0.02
    assert (new["state", "agent_y"][0] == torch.tensor([11, 8], dtype=torch.int16)).all()


# ---------------------------------------------------------------------------- env integration
@pytest.mark.parametrize("n, m", [(5, 3), (20, 20)])
def test_check_env_specs(n, m):
    check_env_specs(make("mars", n=n, m=m, batch_size=[4], seed=0))
    check_env_specs(make("mars", n=n, m=m, batch_size=[4], seed=0, expose_state=True))


def test_seeded_rollout_with_random_planner():
    def run():
        env = make("mars", n=5, m=3, batch_size=[3], seed=0, expose_state=True)
        policy = RandomPlanner(env.model, num_particles=300, seed=0)
        return env.rollout(40, policy=policy, break_when_any_done=False), env, policy

    td, env, policy = run()
    td2, _, _ = run()
    assert torch.equal(td["action"], td2["action"]) and torch.equal(td["next", "reward"], td2["next", "reward"])
    assert td.batch_size == (3, 40)
    allowed = {-200.0, -110.0, -100.0, -90.0, -20.0, -10.0, 0.0, 10.0, 20.0}
    assert set(td["next", "reward"].unique().tolist()) <= allowed
    # the belief carries the episode's layout, and the agents' positions are known exactly
    belief = policy.belief["state"]
    true = env.true_state
    assert (belief["rock_x"] == true["rock_x"].unsqueeze(1)).all()
    assert (belief["agent_x"] == true["agent_x"].unsqueeze(1)).all()
    assert (td["task", "rock_positions"][:, 0, :, 0] == td["state", "rock_x"][:, 0]).all()


def test_mars_50_50_builds_and_steps_compactly():
    model = MARS(50, 50, seed=0)
    belief = model.initial_belief(20_000)
    state = belief["state"]
    bytes_per_particle = sum(t.element_size() * t[0].numel() for t in state.values())
    assert bytes_per_particle <= 2 * 2 + 2 * 2 + 50 + 2 * 2 + 2 * 50 * 2  # int16 coords, bool rocks
    action = torch.randint(model.num_actions, (20_000,), generator=torch.Generator().manual_seed(0))
    out = model.step(belief.set("action", action))["next"]
    assert out["state"]["rock_x"].data_ptr() == state["rock_x"].data_ptr()  # layout passed through
    assert out["observation"].shape == (20_000, 2)
    assert torch.isfinite(model.leaf_value(out["state"])).all()
