"""Navigation (benchmarks.md section 1): layout, rewards, noise, sensing, belief, heuristic,
rejuvenation, likelihood, env and planner integration."""
import collections
import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from torchrl_voila.envs import make, make_model
from torchrl_voila.envs.problems import Navigation
from torchrl_voila.envs.problems.navigation import (
    ACTION_DELTAS,
    GOAL,
    STAY,
    UNREACHABLE,
    _bernoulli_positions,
    goal_distance_field,
    pack_rows,
    unpack_rows,
)
from torchrl_voila.modules import ParticleFilter
from torchrl_voila.planners.random import RandomPlanner

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
N, NE, E, SE, S, SW, W, NW = range(8)
GAMMA = 0.983


def empty_grid(*batch):
    return torch.zeros(*batch, 13, 13, dtype=torch.bool)


def grid_with(cells, *batch):
    grid = empty_grid(*batch)
    for r, c in cells:
        grid[..., r, c] = True
    return grid


def step(model, state, action, generator=None):
    action = torch.as_tensor(action, dtype=torch.long, device=model.device).expand(state.batch_size)
    td = TensorDict({"state": state, "action": action.clone()}, batch_size=state.batch_size, device=model.device)
    return model.step(td, generator=generator)["next"]


def cell(state):
    position = state["position"]
    return torch.stack([position // 13, position % 13], -1)


def sigma(p, n):
    return math.sqrt(p * (1 - p) / n)


def reference_distances(grid):
    """Plain scalar 8-connected BFS from the goal over a bool[13, 13] obstacle grid."""
    distance = [[UNREACHABLE] * 13 for _ in range(13)]
    distance[GOAL[0]][GOAL[1]] = 0
    queue = collections.deque([GOAL])
    while queue:
        r, c = queue.popleft()
        for dr, dc in ACTION_DELTAS[:8]:
            rr, cc = r + dr, c + dc
            if 0 <= rr < 13 and 0 <= cc < 13 and not grid[rr][cc] and distance[rr][cc] == UNREACHABLE:
                distance[rr][cc] = distance[r][c] + 1
                queue.append((rr, cc))
    return torch.tensor(distance, dtype=torch.uint8)


def reference_value(d, gamma=GAMMA, unreachable=-0.1 / (1 - GAMMA)):
    if d == UNREACHABLE:
        return unreachable
    return -0.1 * (1 - gamma**d) / (1 - gamma) + 20 * gamma**d


# ---------------------------------------------------------------------- construction
def test_problem_facts():
    model = make_model("navigation")
    assert isinstance(model, Navigation)
    assert model.num_actions == 9 and model.num_observation_keys == 256
    assert model.discount == 0.983 and model.max_episode_steps == 60
    assert model.has_discrete_observations
    assert model.observation_spec.shape == (8,)
    assert sorted(model.task_spec.keys()) == ["known_obstacles"]
    assert ACTION_DELTAS[:8] == ((-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"size": 11}, "13x13"),
        ({"num_known_obstacles": 200}, "num_known_obstacles"),
        ({"action_noise": 1.5}, "action_noise"),
        ({"observation_noise": -0.1}, "observation_noise"),
        ({"unknown_obstacle_prob": 2.0}, "unknown_obstacle_prob"),
        ({"discount": 0.0}, "discount"),
    ],
)
def test_bad_parameters_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Navigation(**kwargs)


def test_pack_unpack_roundtrip_and_make_state_checks():
    grid = torch.rand(5, 13, 13, generator=torch.Generator().manual_seed(0)) < 0.3
    assert torch.equal(unpack_rows(pack_rows(grid)), grid)
    model = Navigation()
    with pytest.raises(ValueError, match="goal"):
        model.make_state(0, 0, grid_with([GOAL]))
    with pytest.raises(ValueError, match="grid"):
        model.make_state(13, 0, empty_grid())
    state = model.make_state(torch.tensor([0, 3]), torch.tensor([1, 2]), grid_with([(2, 2)], 2))
    assert cell(state).tolist() == [[0, 1], [3, 2]]
    assert torch.equal(model.occupancy_grid(state), grid_with([(2, 2)], 2))


# ---------------------------------------------------------------------- rewards and moves
@pytest.mark.parametrize("device", DEVICES)
def test_each_reward_value(device):
    model = Navigation(action_noise=0.0, device=device)
    obstacles = [(3, 4), (2, 2)]
    start = [(3, 3), (3, 3), (3, 3), (3, 3), (0, 5), (4, 0), (12, 12), (11, 6), (11, 5), (3, 3)]
    actions = [S, STAY, E, NW, N, W, SE, S, SE, NE]
    state = model.make_state(
        torch.tensor([r for r, _ in start]), torch.tensor([c for _, c in start]),
        grid_with(obstacles, len(start)).to(device),
    )
    out = step(model, state, torch.tensor(actions, device=device))
    expected_reward = [-0.1, -0.2, -1.0, -1.0, -1.0, -1.0, -1.0, 20.0, 20.0, -0.1]
    expected_cell = [(4, 3), (3, 3), (3, 3), (3, 3), (0, 5), (4, 0), (12, 12), GOAL, GOAL, (2, 4)]
    assert out["reward"].tolist() == pytest.approx(expected_reward)
    assert out["reward"].dtype == torch.float32
    assert [tuple(x) for x in cell(out["state"]).tolist()] == expected_cell
    assert out["terminated"].tolist() == [r == 20.0 for r in expected_reward]


def test_diagonal_moves_check_only_the_target_cell():
    model = Navigation(action_noise=0.0)
    # (3, 3) -> SE (4, 4) between obstacles at (3, 4) and (4, 3): no corner-cutting rule.
    state = model.make_state(3, 3, grid_with([(3, 4), (4, 3)]))
    out = step(model, state, SE)
    assert cell(out["state"]).tolist() == [4, 4] and out["reward"].item() == pytest.approx(-0.1)


def test_noise_stay_pays_step_cost_and_commanded_stay_pays_more():
    model = Navigation(action_noise=1.0)  # every action executes as STAY
    state = model.make_state(torch.full((3,), 3), torch.full((3,), 3), grid_with([(3, 4)], 3))
    out = step(model, state, torch.tensor([S, E, STAY]))
    assert out["reward"].tolist() == pytest.approx([-0.1, -0.1, -0.2])  # E would be blocked: slipped
    assert cell(out["state"]).tolist() == [[3, 3]] * 3


def test_a_stay_on_an_obstacle_cell_is_not_blocked():
    # Rejuvenation may turn a particle's own cell into an obstacle; it can still leave it.
    model = Navigation(action_noise=0.0)
    state = model.make_state(torch.full((2,), 3), torch.full((2,), 3), grid_with([(3, 3)], 2))
    out = step(model, state, torch.tensor([STAY, S]))
    assert out["reward"].tolist() == pytest.approx([-0.2, -0.1])
    assert cell(out["state"]).tolist() == [[3, 3], [4, 3]]


def test_step_shares_the_map_and_is_reproducible():
    model = Navigation()
    belief = model.initial_belief(64)
    out = step(model, belief["state"], 4, generator=torch.Generator().manual_seed(5))
    again = step(model, belief["state"], 4, generator=torch.Generator().manual_seed(5))
    for key in ("occupancy", "known_obstacles", "goal_distance"):
        assert out["state", key].data_ptr() == belief["state", key].data_ptr()  # by reference
    assert (out == again).all()


def test_step_accepts_any_batch_shape():
    model = Navigation()
    belief = model.initial_belief(6, task=model.sample_task(2))  # [2, 6]
    out = step(model, belief["state"], torch.zeros(2, 6, dtype=torch.long))
    assert out.batch_size == (2, 6) and out["observation"].shape == (2, 6, 8)
    assert model.leaf_value(out["state"]).shape == (2, 6)


# ---------------------------------------------------------------------- observations
def test_observation_bit_order_and_id_packing():
    model = Navigation(action_noise=0.0, observation_noise=0.0)
    # One obstacle per direction around (4, 4): bit i alone is set, id 2 ** (7 - i).
    grids = torch.stack([grid_with([(4 + dr, 4 + dc)]) for dr, dc in ACTION_DELTAS[:8]])
    out = step(model, model.make_state(torch.full((8,), 4), torch.full((8,), 4), grids), STAY)
    assert torch.equal(out["observation"], torch.eye(8, dtype=torch.bool))
    assert model.observation_key(out["observation"]).tolist() == [2 ** (7 - i) for i in range(8)]
    # Bits are read at the post-move cell: (4, 3) -E-> (4, 4) sees (3, 5) as NE, (3, 3) as NW.
    out = step(model, model.make_state(4, 3, grid_with([(3, 3), (3, 5)])).unsqueeze(0), E)
    assert out["observation"][0].tolist() == [False, True, False, False, False, False, False, True]
    assert model.observation_key(out["observation"]).item() == 0b01000001


def test_observation_key_packs_any_integer_layout():
    model = Navigation()
    bits = torch.rand(300, 8, generator=torch.Generator().manual_seed(1)) < 0.5
    expected = (bits.long() * (2 ** torch.arange(7, -1, -1))).sum(-1)
    assert torch.equal(model.observation_key(bits), expected)
    assert torch.equal(model.observation_key(bits.long()), expected)
    wide = torch.zeros(300, 16, dtype=torch.bool)
    wide[:, 3:11] = bits
    assert torch.equal(model.observation_key(wide[:, 3:11]), expected)  # non-contiguous view
    assert torch.equal(model.observation_key(bits.reshape(30, 10, 8)), expected.reshape(30, 10))


def test_off_grid_neighbours_read_as_free():
    model = Navigation(action_noise=0.0, observation_noise=0.0)
    corners = [(0, 0), (0, 12), (12, 0), (12, 12)]
    rows, cols = torch.tensor([r for r, _ in corners]), torch.tensor([c for _, c in corners])
    out = step(model, model.make_state(rows, cols, empty_grid(4)), STAY)
    assert not out["observation"].any()
    # Row 0, column 0 with its three on-grid neighbours blocked: only E, SE, S read 1.
    out = step(model, model.make_state(0, 0, grid_with([(0, 1), (1, 0), (1, 1)])).unsqueeze(0), STAY)
    assert out["observation"][0].tolist() == [False, False, True, True, True, False, False, False]


def test_observation_noise_flips_each_bit_at_rate_003():
    n = 100_000
    model = Navigation(action_noise=0.1, observation_noise=0.03, seed=3)  # separate noise draws
    occupied = [(2, 6), (3, 7), (4, 5)]  # N, E, SW of (3, 6)
    state = model.make_state(3, 6, grid_with(occupied)).expand(n)
    out = step(model, state, STAY)
    truth = torch.tensor([1, 0, 1, 0, 0, 1, 0, 0], dtype=torch.bool)
    flipped = out["observation"] ^ truth
    rate = flipped.float().mean(0)
    assert ((rate - 0.03).abs() < 4 * sigma(0.03, n)).all(), rate
    # Independent bits: the number of flips is Binomial(8, 0.03).
    counts = torch.bincount(flipped.sum(-1), minlength=9)[:3].double() / n
    for k in range(3):
        p = math.comb(8, k) * 0.03**k * 0.97 ** (8 - k)
        assert abs(counts[k] - p) < 4 * sigma(p, n)


def test_action_noise_turns_moves_into_stay_at_rate_003():
    n = 100_000
    model = Navigation(seed=4)  # equal action and observation noise: one shared draw
    state = model.make_state(3, 3, empty_grid()).expand(n)
    out = step(model, state, E)
    stayed = (cell(out["state"]) == torch.tensor([3, 3])).all(-1).float().mean()
    assert abs(stayed - 0.03) < 4 * sigma(0.03, n)
    assert torch.allclose(out["reward"], torch.tensor(-0.1))  # moved or slipped: never blocked
    flipped = out["observation"].float().mean()  # empty map: every 1 is a flip
    assert abs(flipped - 0.03) < 4 * sigma(0.03, 8 * n)


def test_observation_log_prob_is_the_exact_product():
    model = Navigation(observation_noise=0.03, seed=1)
    belief = model.initial_belief(200)["state"]
    gen = torch.Generator().manual_seed(2)
    observation = torch.rand(200, 8, generator=gen) < 0.3
    action = torch.randint(9, (200,), generator=gen)
    log_prob = model.observation_log_prob(belief, action, observation)
    grids = model.occupancy_grid(belief)
    for i in range(0, 200, 7):
        r, c = divmod(int(belief["position"][i]), 13)
        expected = 0.0
        for j, (dr, dc) in enumerate(ACTION_DELTAS[:8]):
            rr, cc = r + dr, c + dc
            truth = bool(grids[i, rr, cc]) if 0 <= rr < 13 and 0 <= cc < 13 else False
            expected += math.log(0.97 if bool(observation[i, j]) == truth else 0.03)
        assert log_prob[i].item() == pytest.approx(expected, rel=1e-5)
    # Normalised over the 256 observations of one state.
    all_obs = ((torch.arange(256).unsqueeze(1) >> torch.arange(7, -1, -1)) & 1).bool()
    one = belief[:1].expand(256)
    total = model.observation_log_prob(one, torch.zeros(256, dtype=torch.long), all_obs).exp().sum()
    assert total.item() == pytest.approx(1.0, abs=1e-5)


def test_observation_log_prob_without_noise_is_zero_or_minus_inf():
    model = Navigation(observation_noise=0.0, action_noise=0.0)
    state = model.make_state(3, 3, grid_with([(2, 3)])).unsqueeze(0)
    action = torch.zeros(1, dtype=torch.long)
    right = torch.tensor([[1, 0, 0, 0, 0, 0, 0, 0]], dtype=torch.bool)
    assert model.observation_log_prob(state, action, right).item() == 0.0
    assert model.observation_log_prob(state, action, ~right).item() == -math.inf


# ---------------------------------------------------------------------- task and belief
def test_tasks_have_31_known_obstacles_off_the_wall_and_goal():
    model = Navigation(seed=0)
    tasks = model.sample_task(50)["known_obstacles"]
    assert tasks.shape == (50, 13, 13) and tasks.dtype == torch.bool
    assert (tasks.sum((-1, -2)) == 31).all()
    assert not tasks[:, 6].any() and not tasks[:, GOAL[0], GOAL[1]].any()
    assert len({t.numpy().tobytes() for t in tasks}) == 50
    again = Navigation(seed=0).sample_task(50)["known_obstacles"]
    assert torch.equal(tasks, again)


def test_initial_belief_facts():
    p = 20_000
    model = Navigation(seed=2)
    task = model.sample_task()
    belief = model.initial_belief(p, task=task)["state"]
    grids = model.occupancy_grid(belief)
    known = task["known_obstacles"]
    # Known obstacles shared by every particle, and in the state.
    assert torch.equal(unpack_rows(belief["known_obstacles"]), known.expand(p, 13, 13))
    # Wall row: all blocked but one gate at column 3 or 9, with its corridor free.
    wall = grids[:, 6]
    assert (wall.sum(-1) == 12).all()
    gate = (~wall).long().argmax(-1)
    assert set(gate.unique().tolist()) <= {3, 9}
    right = (gate == 9).float().mean()
    assert abs(right - 0.5) < 4 * sigma(0.5, p)
    rows = torch.arange(p)
    for r in (5, 6, 7):
        assert not grids[rows, r, gate].any()
    # Known obstacles are obstacles, except where the corridor clears them.
    corridor = torch.zeros(p, 13, 13, dtype=torch.bool)
    for r in (5, 6, 7):
        corridor[rows, r, gate] = True
    assert (grids | corridor)[known.expand(p, 13, 13)].all()
    # The goal is free; unknown cells are obstacles with probability 0.1.
    assert not grids[:, GOAL[0], GOAL[1]].any()
    unknown = ~known.expand(p, 13, 13) & ~corridor
    unknown[:, 6] = False
    unknown[:, GOAL[0], GOAL[1]] = False
    assert int(unknown[0].sum()) in (124 - 2, 124 - 1, 124)  # corridor cells may be known
    density = grids[unknown].float().mean()
    assert abs(density - 0.1) < 4 * sigma(0.1, int(unknown.sum()))
    # Start on a free cell of row 0; distance field consistent with the map.
    start = cell(belief)
    assert (start[:, 0] == 0).all()
    assert not grids[rows, 0, start[:, 1]].any()
    for i in range(0, p, 2000):
        assert torch.equal(belief["goal_distance"][i], reference_distances(grids[i]))


def test_start_is_uniform_over_the_free_row0_cells():
    p = 30_000
    model = Navigation(num_known_obstacles=0, unknown_obstacle_prob=0.0, seed=5)
    start = cell(model.initial_belief(p)["state"])[:, 1]
    freq = torch.bincount(start, minlength=13).double() / p
    assert ((freq - 1 / 13).abs() < 4 * sigma(1 / 13, p)).all()


def test_fully_blocked_first_row_still_gives_a_start():
    model = Navigation(num_known_obstacles=0, unknown_obstacle_prob=1.0, seed=0)
    belief = model.initial_belief(100)["state"]
    start = cell(belief)
    grids = model.occupancy_grid(belief)
    assert (start[:, 0] == 0).all()
    assert not grids[torch.arange(100), 0, start[:, 1]].any()


# ---------------------------------------------------------------------- heuristic
def test_distance_field_matches_a_scalar_bfs_on_random_maps():
    gen = torch.Generator().manual_seed(7)
    density = torch.rand(100, 1, 1, generator=gen) * 0.5
    grids = torch.rand(100, 13, 13, generator=gen) < density
    grids[0] = False  # open map
    grids[1, 6] = True  # closed wall: the goal's half only
    grids[:, GOAL[0], GOAL[1]] = False
    fields = goal_distance_field(pack_rows(grids))
    assert fields.dtype == torch.uint8 and fields.shape == (100, 13, 13)
    for i in range(100):
        assert torch.equal(fields[i], reference_distances(grids[i])), i


def test_leaf_value_is_the_bfs_heuristic():
    model = Navigation()
    gen = torch.Generator().manual_seed(8)
    grids = torch.rand(120, 13, 13, generator=gen) < 0.4
    grids[:, GOAL[0], GOAL[1]] = False
    rows, cols = torch.randint(13, (120,), generator=gen), torch.randint(13, (120,), generator=gen)
    values = model.leaf_value(model.make_state(rows, cols, grids))
    seen_unreachable = seen_obstacle = False
    for i in range(120):
        d = int(reference_distances(grids[i])[rows[i], cols[i]])
        seen_unreachable |= d == UNREACHABLE and not grids[i, rows[i], cols[i]]
        seen_obstacle |= bool(grids[i, rows[i], cols[i]])
        assert values[i].item() == pytest.approx(reference_value(d), rel=1e-5, abs=1e-5)
    assert seen_unreachable and seen_obstacle  # both unreachable cases occurred
    # VOPP's own constant on request.
    vopp = Navigation(unreachable_value="vopp").leaf_value(model.make_state(rows, cols, grids))
    for i in range(120):
        d = int(reference_distances(grids[i])[rows[i], cols[i]])
        assert vopp[i].item() == pytest.approx(reference_value(d, unreachable=-100.0), rel=1e-5, abs=1e-5)
    at_goal = model.leaf_value(model.make_state(*GOAL, empty_grid()).unsqueeze(0))
    assert at_goal.item() == pytest.approx(20.0)
    # Open map, one step from the goal.
    near = model.leaf_value(model.make_state(11, 6, empty_grid()).unsqueeze(0))
    assert near.item() == pytest.approx(-0.1 + 20 * GAMMA)


# ---------------------------------------------------------------------- rejuvenation
def test_bernoulli_positions_are_exact_in_count_and_spread():
    gen = torch.Generator().manual_seed(9)
    total, p = 2_000_000, 0.001
    positions = _bernoulli_positions(total, p, gen, "cpu")
    assert (positions[1:] > positions[:-1]).all() and positions.min() >= 0 and positions.max() < total
    assert abs(positions.numel() - total * p) < 4 * math.sqrt(total * p)
    assert abs(positions.double().mean() / total - 0.5) < 0.02
    assert _bernoulli_positions(100, 0.0, gen, "cpu").numel() == 0
    assert _bernoulli_positions(100, 1.0, gen, "cpu").tolist() == list(range(100))


def test_rejuvenation_flips_only_unknown_cells_at_rate_0001():
    model = Navigation(seed=10)
    belief = model.initial_belief(8_000, task=model.sample_task(2))  # [2, 8000]
    before = {key: belief["state", key].clone() for key in belief["state"].keys()}
    action = torch.zeros(2, dtype=torch.long)
    observation = torch.zeros(2, 8, dtype=torch.bool)
    out = model.rejuvenate(belief, action, observation, generator=torch.Generator().manual_seed(11))
    for key, value in before.items():  # the input is not modified
        assert torch.equal(belief["state", key], value)
    assert torch.equal(out["state", "position"], belief["state", "position"])
    old, new = model.occupancy_grid(belief["state"]), model.occupancy_grid(out["state"])
    flipped = old ^ new
    known = unpack_rows(belief["state", "known_obstacles"])
    wall = torch.zeros(13, 13, dtype=torch.bool)
    wall[6] = True
    wall[6, 3] = wall[6, 9] = False
    frozen = known | wall
    frozen[..., GOAL[0], GOAL[1]] = True
    assert not flipped[frozen].any()
    eligible = int((~frozen).sum())
    rate = flipped.sum().item() / eligible
    assert abs(rate - 0.001) < 4 * sigma(0.001, eligible)
    # The distance cache follows the new maps.
    changed = flipped.flatten(2).any(-1).reshape(-1).nonzero().squeeze(1)
    assert changed.numel() > 100
    flat_maps, flat_fields = new.reshape(-1, 13, 13), out["state", "goal_distance"].reshape(-1, 13, 13)
    for i in changed[:40].tolist():
        assert torch.equal(flat_fields[i], reference_distances(flat_maps[i]))


def test_rejuvenation_can_flip_the_gate_cells_and_can_be_disabled():
    model = Navigation(rejuvenation_flip_prob=0.5, seed=12)
    belief = model.initial_belief(2_000).unsqueeze(0)
    out = model.rejuvenate(belief, torch.zeros(1, dtype=torch.long), torch.zeros(1, 8, dtype=torch.bool))
    flipped = model.occupancy_grid(belief["state"]) ^ model.occupancy_grid(out["state"])
    for gate in (3, 9):
        assert abs(flipped[0, :, 6, gate].float().mean() - 0.5) < 4 * sigma(0.5, 2_000)
    assert not flipped[..., GOAL[0], GOAL[1]].any()
    off = Navigation(rejuvenation_flip_prob=0.0)
    same = off.rejuvenate(belief, torch.zeros(1, dtype=torch.long), torch.zeros(1, 8, dtype=torch.bool))
    assert torch.equal(same["state", "occupancy"], belief["state", "occupancy"])


# ---------------------------------------------------------------------- env and planner
def test_env_specs():
    check_env_specs(make("navigation", batch_size=[4], seed=0))
    check_env_specs(make("navigation", seed=1))


def test_filter_tracks_the_true_state_with_noise_free_sensing():
    model = Navigation(observation_noise=0.0, rejuvenation_flip_prob=0.0, seed=13)
    env = make("navigation", batch_size=[1], seed=2, observation_noise=0.0)
    env.reset()
    belief = model.initial_belief(10_000, task=env.task)
    pf = ParticleFilter(model)
    gen = torch.Generator().manual_seed(14)
    for action in (S, S, E, SE):
        action = torch.tensor([action])
        observation = env.step(TensorDict({"action": action}, batch_size=[1]))["next", "observation"]
        belief, ess = pf.update(belief, action, observation, generator=gen)
        assert torch.isfinite(ess).all() and pf.num_depleted == 0
        # Every surviving particle senses exactly the real observation.
        state = belief["state"][0]
        sensed = model._true_observation_id(state["occupancy"], state["position"])
        assert (sensed == model.observation_key(observation)).all()
    at_true = belief["state", "position"][0] == env.true_state["position"].reshape(())
    assert at_true.float().mean() > 0.5


def _belief_at(model, cell_rc, particles, seed=0):
    """``[1, P]`` initial belief (no known obstacles) with every particle moved to ``cell_rc``."""
    belief = model.initial_belief(particles, generator=torch.Generator().manual_seed(seed)).unsqueeze(0)
    belief["state", "position"] = torch.full((1, particles), cell_rc[0] * 13 + cell_rc[1])
    return belief


def _occupied_fraction(belief, r, c):
    return float(((belief["state", "occupancy"][0, :, r] >> c) & 1).float().mean())


def test_posterior_proposal_draws_newly_sensed_cells_from_their_posterior():
    q, eps, p = 0.1, 0.03, 20_000
    model = Navigation(num_known_obstacles=0, rejuvenation_flip_prob=0.0, seed=3)
    pf = ParticleFilter(model)
    belief = _belief_at(model, (3, 6), p)
    bits = torch.zeros(1, 8, dtype=torch.bool)
    bits[0, N] = bits[0, E] = True
    gen = torch.Generator().manual_seed(4)
    after, ess = pf.update(belief, torch.tensor([STAY]), bits, generator=gen)
    # Same position, eight fresh cells: every particle has the same weight.
    assert float(ess) == pytest.approx(p, rel=1e-4)
    seen = q * (1 - eps) / (q * (1 - eps) + (1 - q) * eps)  # p(occupied | bit 1) = 0.78
    unseen = q * eps / (q * eps + (1 - q) * (1 - eps))  # p(occupied | bit 0) = 0.0034
    assert _occupied_fraction(after, 2, 6) == pytest.approx(seen, abs=4 * sigma(seen, p))
    assert _occupied_fraction(after, 3, 7) == pytest.approx(seen, abs=4 * sigma(seen, p))
    assert _occupied_fraction(after, 4, 6) == pytest.approx(unseen, abs=4 * sigma(unseen, p) + 1e-3)
    # Cells outside the window keep their prior; the distance field follows the new maps.
    assert _occupied_fraction(after, 9, 1) == pytest.approx(q, abs=4 * sigma(q, p))
    state = after["state"][0]
    assert torch.equal(state["goal_distance"], goal_distance_field(state["occupancy"]))
    window = unpack_rows(after["sensed"][0, 0])
    assert window[2:5, 5:8].all() and window[0].all() and int(window.sum()) == 13 + 9

    # The bootstrap proposal targets the same posterior, with far fewer distinct particles.
    boot = Navigation(num_known_obstacles=0, rejuvenation_flip_prob=0.0, filter_proposal="bootstrap", seed=3)
    assert "sensed" not in boot.initial_belief(4).keys()
    b_after, b_ess = ParticleFilter(boot).update(
        _belief_at(boot, (3, 6), p), torch.tensor([STAY]), bits, generator=torch.Generator().manual_seed(4)
    )
    assert float(b_ess) < p / 10
    assert _occupied_fraction(b_after, 2, 6) == pytest.approx(seen, abs=0.05)


def test_posterior_proposal_weighs_a_cell_sensed_before_by_its_bit():
    """Sensed twice, first as occupied and then as free: the posterior is back at the prior."""
    q, p = 0.1, 20_000
    model = Navigation(num_known_obstacles=0, rejuvenation_flip_prob=0.0, seed=5)
    pf = ParticleFilter(model)
    gen = torch.Generator().manual_seed(6)
    bits = torch.zeros(1, 8, dtype=torch.bool)
    bits[0, N] = True
    belief, _ = pf.update(_belief_at(model, (3, 6), p), torch.tensor([STAY]), bits, generator=gen)
    belief, ess = pf.update(belief, torch.tensor([STAY]), torch.zeros(1, 8, dtype=torch.bool), generator=gen)
    # p(occ | 1, 0) = q (1 - e) e / (q (1 - e) e + (1 - q) e (1 - e)) = q.
    assert _occupied_fraction(belief, 2, 6) == pytest.approx(q, abs=0.02)
    assert float(ess) < 0.9 * p  # the second bit was a weight, not a fresh draw


def test_filter_proposal_is_checked():
    with pytest.raises(ValueError, match="filter_proposal"):
        Navigation(filter_proposal="optimal")


def test_posterior_proposal_without_any_noise_or_unknown_obstacle():
    # q = eps = 0: a free bit is certain and an obstacle bit impossible (no division by zero).
    model = Navigation(num_known_obstacles=0, unknown_obstacle_prob=0.0, observation_noise=0.0,
                       rejuvenation_flip_prob=0.0, seed=0)
    belief = _belief_at(model, (3, 6), 100)
    free = torch.zeros(1, 8, dtype=torch.bool)
    after, ess = ParticleFilter(model).update(belief, torch.tensor([STAY]), free)
    assert float(ess) == pytest.approx(100) and _occupied_fraction(after, 2, 6) == 0.0
    obstacle = free.clone()
    obstacle[0, N] = True
    with pytest.warns(RuntimeWarning, match="depletion"):
        ParticleFilter(model).update(belief, torch.tensor([STAY]), obstacle)


def test_seeded_random_planner_rollout():
    def run():
        env = make("navigation", batch_size=[2], seed=0)
        policy = RandomPlanner(env.model, num_particles=300, seed=0)
        return env.rollout(25, policy=policy, break_when_any_done=False)

    td, again = run(), run()
    assert td.batch_size == (2, 25)
    assert torch.equal(td["action"], again["action"])
    assert torch.equal(td["next", "reward"], again["next", "reward"])
    allowed = torch.tensor([-0.1, -0.2, -1.0, 20.0])
    rewards = td["next", "reward"].reshape(-1, 1)
    assert ((rewards - allowed).abs().min(-1).values < 1e-6).all()
    assert td["next", "observation"].dtype == torch.bool and td["next", "observation"].shape == (2, 25, 8)
    assert torch.isfinite(td["ess"]).all()
