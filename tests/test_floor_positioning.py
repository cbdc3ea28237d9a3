"""FloorPositioning (benchmarks.md section 4b): geometry, rewards, noise, belief, filter, errors."""
import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from torchrl_voila.envs import make, make_model
from torchrl_voila.envs.problems import FloorPositioning
from torchrl_voila.envs.problems.floor_positioning import (
    ACTION_NAMES,
    EAST,
    NORTH,
    NORTHEAST,
    SOUTH,
    SOUTHWEST,
    STAY,
    WEST,
)
from torchrl_voila.envs.validation import POMDPInputError
from torchrl_voila.modules.particle_filter import ParticleFilter

DIAGONAL = 0.05 / math.sqrt(2.0)


@pytest.fixture
def model():
    return FloorPositioning(seed=0)


def states(positions):
    position = torch.tensor(positions, dtype=torch.float32).reshape(-1, 2)
    return TensorDict({"position": position}, batch_size=[position.shape[0]])


def step_from(model, positions, actions):
    td = TensorDict({"state": states(positions), "action": torch.tensor(actions)}, batch_size=[len(actions)])
    return model.step(td)["next"]


def test_basic_facts(model):
    assert model.num_actions == 9 and len(ACTION_NAMES) == 9
    assert model.discount == 0.99 and model.max_episode_steps == 200
    assert not model.has_discrete_observations
    assert model.observation_spec.shape == (4,) and model.observation_spec.dtype == torch.float32
    with pytest.raises(NotImplementedError, match="progressive widening"):
        model.observation_key(torch.zeros(3, 4))
    assert isinstance(make_model("floor_positioning"), FloorPositioning)


@pytest.mark.parametrize(
    "position, expected",
    [
        # open floors: [east, north, west, south] = [2 - x, top - y, x, y - bottom]
        ((1.0, 0.25), (1.0, 0.25, 1.0, 0.25)),
        ((0.7, 0.3), (1.3, 0.2, 0.7, 0.3)),
        ((1.0, 0.75), (1.0, 0.25, 1.0, 0.25)),
        ((1.6, 0.62), (0.4, 0.38, 1.6, 0.12)),
        # bottom stubs at x = 0.4 shorten the west reading (right of them) or the east one (left)
        ((1.0, 0.05), (1.0, 0.45, 0.6, 0.05)),
        ((1.0, 0.45), (1.0, 0.05, 0.6, 0.45)),
        ((0.2, 0.05), (0.2, 0.45, 0.2, 0.05)),
        ((1.0, 0.1), (1.0, 0.4, 0.6, 0.1)),  # a stub's end point counts
        ((1.0, 0.11), (1.0, 0.39, 1.0, 0.11)),  # just past it: open floor
        # top stubs at x = 1.2
        ((1.0, 0.55), (0.2, 0.45, 1.0, 0.05)),
        ((1.5, 0.95), (0.5, 0.05, 0.3, 0.45)),
        ((1.5, 0.85), (0.5, 0.15, 1.5, 0.35)),
    ],
)
def test_wall_distances(model, position, expected):
    reading = model.wall_distances(torch.tensor(position))
    torch.testing.assert_close(reading, torch.tensor(expected), atol=1e-6, rtol=0)


def test_floors_look_alike_outside_the_stub_rows(model):
    # Any position outside the stub rows reads exactly like its mirror on the other floor: the
    # initial belief (y in [0.1, 0.4] / [0.6, 0.9]) cannot be split by observations alone.
    gen = torch.Generator().manual_seed(1)
    bottom = torch.rand(5000, 2, generator=gen) * torch.tensor([1.98, 0.28]) + torch.tensor([0.01, 0.11])
    top = bottom + torch.tensor([0.0, 0.5])
    torch.testing.assert_close(model.wall_distances(bottom), model.wall_distances(top), atol=1e-6, rtol=0)
    # ... and in the stub rows they differ by at least 0.4 in some reading (40 sigma).
    low_row = bottom.clone()
    low_row[:, 1] = 0.05
    low_row[:, 0] = low_row[:, 0].clamp(0.45, 1.15)
    gap = (model.wall_distances(low_row) - model.wall_distances(low_row + torch.tensor([0.0, 0.5]))).abs()
    assert bool((gap.amax(-1) >= 0.4 - 1e-5).all())


def test_moves_and_diagonals(model):
    out = step_from(model, [(1.0, 0.25)] * 5, [EAST, NORTH, WEST, NORTHEAST, SOUTHWEST])
    expected = torch.tensor(
        [[1.05, 0.25], [1.0, 0.30], [0.95, 0.25], [1.0 + DIAGONAL, 0.25 + DIAGONAL], [1.0 - DIAGONAL, 0.25 - DIAGONAL]]
    )
    torch.testing.assert_close(out["state", "position"], expected, atol=1e-6, rtol=0)
    # every move has length step_size
    moved = (out["state", "position"] - torch.tensor([1.0, 0.25])).norm(dim=-1)
    torch.testing.assert_close(moved, torch.full((5,), 0.05), atol=1e-6, rtol=0)
    stay = step_from(model, [(0.3, 0.7)], [STAY])
    torch.testing.assert_close(stay["state", "position"], torch.tensor([[0.3, 0.7]]))


@pytest.mark.parametrize(
    "position, action, blocked",
    [
        ((1.0, 0.02), SOUTH, True),  # outer wall
        ((1.0, 0.97), NORTH, True),  # outer wall
        ((1.97, 0.35), EAST, True),  # world edge
        ((0.02, 0.35), WEST, True),
        ((1.0, 0.48), NORTH, True),  # middle wall, from below
        ((1.0, 0.52), SOUTH, True),  # middle wall, from above
        ((1.0, 0.05), SOUTH, True),  # would end exactly on the wall y = 0
        ((0.42, 0.05), WEST, True),  # bottom stub (0.4, 0.0, 0.1)
        ((0.38, 0.45), EAST, True),  # bottom stub (0.4, 0.4, 0.5), from the left
        ((0.42, 0.20), WEST, False),  # between the bottom stubs
        ((1.22, 0.55), WEST, True),  # top stub (1.2, 0.5, 0.6)
        ((1.18, 0.95), EAST, True),  # top stub (1.2, 0.9, 1.0)
        ((1.22, 0.75), WEST, False),
        ((0.43, 0.11), SOUTHWEST, True),  # diagonal clips the stub: crosses x = 0.4 at y = 0.08
        ((0.43, 0.14), SOUTHWEST, False),  # diagonal passes over its end: crosses at y = 0.11
        ((0.03, 0.03), SOUTHWEST, True),  # diagonal into the corner
        ((1.97, 0.3), NORTHEAST, True),  # diagonal through the right wall
    ],
)
def test_blocked_moves(model, position, action, blocked):
    out = step_from(model, [position], [action])
    moved = not torch.allclose(out["state", "position"], torch.tensor([position]))
    assert moved is not blocked


def test_rewards_terminals_success(model):
    positions = [(1.88, 0.25), (0.12, 0.25), (0.12, 0.75), (1.88, 0.75), (1.0, 0.25), (1.0, 0.75)]
    actions = [EAST, WEST, WEST, EAST, EAST, WEST]
    out = step_from(model, positions, actions)
    torch.testing.assert_close(out["reward"], torch.tensor([100.0, -100.0, 100.0, -100.0, -1.0, -1.0]))
    assert out["terminated"].tolist() == [True, True, True, True, False, False]
    assert model.is_success(out["state"]).tolist() == [True, False, True, False, False, False]
    # one source of truth: the public reward function gives the same numbers as step
    td = states(positions)
    reward, terminated = model.reward_and_termination(td, torch.tensor(actions), out["state"])
    torch.testing.assert_close(reward, out["reward"])
    assert torch.equal(terminated, out["terminated"])
    # only the own floor's goals count: (1.95, 0.45) is 0.206 from (2.0, 0.25)
    wide = FloorPositioning(goal_radius=0.3)
    assert wide.is_success(states([(1.95, 0.45), (1.95, 0.55)])).tolist() == [True, False]
    rew, term = wide.reward_and_termination(td[:2], torch.tensor([STAY, STAY]), states([(1.95, 0.45), (1.95, 0.55)]))
    assert rew.tolist() == [100.0, -100.0] and term.tolist() == [True, True]


def test_observation_noise_is_gaussian_with_configured_std():
    for sigma in (0.01, 0.05):
        model = FloorPositioning(observation_noise=sigma, seed=3)
        n = 20_000
        out = step_from(model, [(1.0, 0.25)] * n, [STAY] * n)
        residual = out["observation"] - torch.tensor([1.0, 0.25, 1.0, 0.25])
        assert residual.mean(0).abs().max() < 4 * sigma / math.sqrt(n)
        std = residual.std(0)
        assert bool(((std / sigma - 1.0).abs() < 0.03).all()), std
        corr = torch.corrcoef(residual.T) - torch.eye(4)
        assert corr.abs().max() < 0.04  # independent readings


def test_initial_belief(model):
    belief = model.initial_belief(20_000)
    position = belief["state", "position"]
    assert position.shape == (20_000, 2) and position.dtype == torch.float32
    top = model.floor_index(position) == 1
    assert abs(top.float().mean() - 0.5) < 0.02
    x, y_rel = position[:, 0], position[:, 1] - 0.5 * top
    assert bool(((x >= 0.8) & (x <= 1.2) & (y_rel >= 0.1) & (y_rel <= 0.4)).all())
    assert abs(x.mean() - 1.0) < 0.01 and abs(y_rel.mean() - 0.25) < 0.01
    for floor in (False, True):  # uniform on both floors: same spread
        assert abs(y_rel[top == floor].std() - 0.3 / math.sqrt(12)) < 0.005
    assert not bool(model.is_success(belief["state"]).any())
    # reproducible from the seed, different across seeds
    assert torch.equal(FloorPositioning(seed=5).initial_belief(10)["state", "position"],
                       FloorPositioning(seed=5).initial_belief(10)["state", "position"])
    assert not torch.equal(FloorPositioning(seed=5).initial_belief(10)["state", "position"],
                           FloorPositioning(seed=6).initial_belief(10)["state", "position"])


def test_observation_log_prob_matches_scalar_gaussian(model):
    gen = torch.Generator().manual_seed(2)
    next_state = model.initial_belief(16, generator=gen)["state"]
    next_state["position"][:4, 1] = torch.tensor([0.05, 0.45, 0.55, 0.95])  # stub rows too
    observation = model.wall_distances(next_state["position"]) + 0.02 * torch.randn(16, 4, generator=gen)
    action = torch.full((16,), STAY)
    log_prob = model.observation_log_prob(next_state, action, observation)
    sigma = 0.01
    for row in range(16):
        mean = model.wall_distances(next_state["position"][row]).tolist()
        reference = sum(
            -0.5 * ((o - m) / sigma) ** 2 - math.log(sigma * math.sqrt(2 * math.pi))
            for o, m in zip(observation[row].tolist(), mean)
        )
        assert math.isclose(log_prob[row].item(), reference, rel_tol=1e-4, abs_tol=1e-3)
    # batched shapes [B, P] follow the public contract
    assert model.observation_log_prob(next_state.reshape(4, 4), action.reshape(4, 4), observation.reshape(4, 4, 4)).shape == (4, 4)


def test_env_specs_and_rollout():
    env = make("floor_positioning", batch_size=[4], seed=0)
    check_env_specs(env)
    rollout = env.rollout(10)
    assert rollout["next", "observation"].shape == (4, 10, 4)
    assert bool((rollout["next", "reward"] == -1).all())  # no goal is 10 steps from the start region


@pytest.mark.parametrize("seed", [0, 1])
def test_particle_filter_resolves_floor_walking_south(seed):
    # Scripted information gathering: walk SOUTH. Any start in the initial region (y <= 0.4
    # above its floor's bottom) is inside the lower stub row (y <= 0.1 above it) after at most
    # ceil((0.4 - 0.1) / 0.05) + 1 = 7 moves (float round-off can leave 0.1 + eps after 6);
    # there the stub shortens a reading by >= 0.4 (40 sigma) on one floor only.
    # Bound: >= 95 % of the particles on the true floor after at most 7 filter updates.
    bound = 7
    model = FloorPositioning(seed=seed)
    gen = torch.Generator().manual_seed(100 + seed)
    num_rows, num_particles = 8, 4000
    true_state = model.initial_belief(num_rows, generator=gen)["state"]
    true_state["position"][:, 1] = torch.tensor([0.1, 0.4, 0.25, 0.39, 0.6, 0.9, 0.75, 0.61])  # both floors, edges of y
    true_floor = model.floor_index(true_state["position"])
    pf = ParticleFilter(model)
    belief = model.initial_belief(num_particles, task=model.sample_task(num_rows), generator=gen)
    action = torch.full((num_rows,), SOUTH)
    resolved_at = torch.full((num_rows,), -1)
    for t in range(1, bound + 1):
        nxt = model.step(TensorDict({"state": true_state, "action": action}, [num_rows]), generator=gen)["next"]
        true_state = nxt["state"]
        belief, _ = pf.update(belief, action, nxt["observation"], generator=gen)
        on_true_floor = (model.floor_index(belief["state", "position"]) == true_floor[:, None]).float().mean(-1)
        resolved_at = torch.where((resolved_at < 0) & (on_true_floor >= 0.95), t, resolved_at)
    assert bool((resolved_at > 0).all()), resolved_at
    assert bool((on_true_floor >= 0.95).all()), on_true_floor
    assert pf.num_depleted == 0


def test_leaf_value_is_return_of_walking_to_the_goal(model):
    # On the goal's row the straight walk is a compass walk: the heuristic must equal the
    # discounted return of actually walking it.
    positions = [(1.02, 0.25), (0.83, 0.25), (1.17, 0.75), (1.66, 0.75)]
    actions = [EAST, EAST, WEST, WEST]
    state = states(positions)
    value = model.leaf_value(state)
    walked = torch.zeros(4)
    alive = torch.ones(4, dtype=torch.bool)
    g = 1.0
    action = torch.tensor(actions)
    for _ in range(60):
        nxt = model.step(TensorDict({"state": state, "action": action}, [4]))["next"]
        walked += g * nxt["reward"] * alive
        alive &= ~nxt["terminated"]
        state, g = nxt["state"], g * model.discount
    assert not alive.any()
    torch.testing.assert_close(value, walked, atol=1e-3, rtol=0)
    k = math.ceil((2.0 - 1.02 - 0.1) / 0.05)  # 18 steps from x = 1.02
    assert math.isclose(value[0].item(), -(1 - 0.99 ** (k - 1)) / 0.01 + 100 * 0.99 ** (k - 1), rel_tol=1e-5)
    # terminal (goal) states are worth nothing more
    assert model.leaf_value(states([(1.95, 0.25), (0.05, 0.25)])).tolist() == [0.0, 0.0]


def test_leaf_value_detours_around_stubs(model):
    no_stubs = FloorPositioning(stubs=())
    # the straight path is free from the whole initial region: values equal with and without stubs
    belief = model.initial_belief(2000)["state"]
    torch.testing.assert_close(model.leaf_value(belief), no_stubs.leaf_value(belief))
    # (1.5, 0.55) -> (0, 0.75) crosses x = 1.2 at y = 0.59, inside the stub (1.2, 0.5, 0.6):
    # detour via its free end (1.2, 0.6); (0.3, 0.05) -> (2, 0.25) is blocked by (0.4, 0, 0.1)
    blocked = torch.tensor([[1.5, 0.55], [0.3, 0.05]])
    via = torch.tensor([[1.2, 0.6], [0.4, 0.1]])
    goal = torch.tensor([[0.0, 0.75], [2.0, 0.25]])
    detour = (via - blocked).norm(dim=-1) + (goal - via).norm(dim=-1)
    torch.testing.assert_close(model.path_length_to_goal(blocked), detour)
    assert bool((model.path_length_to_goal(blocked) > (goal - blocked).norm(dim=-1)).all())
    # a stub with no free end makes the goal unreachable: paying -1 forever
    walled = FloorPositioning(stubs=[(1.0, 0.0, 0.5)])
    assert math.isclose(walled.leaf_value(states([(0.5, 0.25)])).item(), -100.0, rel_tol=1e-5)
    assert walled.leaf_value(states([(1.5, 0.25)])).item() > 0


def test_batched_shapes_and_determinism(model):
    belief = model.initial_belief(5, task=model.sample_task(3))
    assert belief.batch_size == (3, 5)
    td = belief.clone().set("action", torch.full((3, 5), SOUTH))
    a = model.step(td.clone(), generator=torch.Generator().manual_seed(0))["next"]
    b = model.step(td.clone(), generator=torch.Generator().manual_seed(0))["next"]
    assert a["observation"].shape == (3, 5, 4) and a["reward"].shape == (3, 5)
    assert torch.equal(a["observation"], b["observation"])
    assert model.leaf_value(belief["state"]).shape == (3, 5)


def test_bad_observations_give_clear_errors(model):
    next_state = model.initial_belief(3)["state"]
    action = torch.full((3,), STAY)
    bad = model.wall_distances(next_state["position"])
    bad[1, 2] = float("nan")
    with pytest.raises(POMDPInputError, match="NaN"):
        model.observation_log_prob(next_state, action, bad)
    with pytest.raises(POMDPInputError, match=r"shape \(3, 3\), expected \(3, 4\)"):
        model.observation_log_prob(next_state, action, torch.zeros(3, 3))
    pf = ParticleFilter(model)
    belief = model.initial_belief(10, task=model.sample_task(2))
    with pytest.raises(POMDPInputError, match="NaN"):
        pf.update(belief, torch.full((2,), STAY), torch.full((2, 4), float("nan")))
    with pytest.raises(POMDPInputError, match=r"expected \(2, 4\)"):
        pf.update(belief, torch.full((2,), STAY), torch.zeros(2, 5))
    with pytest.raises(POMDPInputError, match="action ids"):
        model.step(TensorDict({"state": next_state, "action": torch.tensor([0, 9, 1])}, [3]))


def test_bad_constructor_arguments():
    with pytest.raises(ValueError, match="observation_noise"):
        FloorPositioning(observation_noise=0.0)
    with pytest.raises(ValueError, match="stub"):
        FloorPositioning(stubs=[(0.4, 0.3, 0.1)])
    with pytest.raises(ValueError, match="discount"):
        FloorPositioning(discount=1.5)


def test_rejuvenation_jitters_without_crossing_walls_floors_or_goals():
    model = FloorPositioning(seed=0, rejuvenation_noise=0.01)
    # A free point, points 2 mm from the middle wall (both sides), beside a bottom stub,
    # beside the world's edge and just outside the correct goal disc.
    anchors = torch.tensor([[1.0, 0.25], [1.0, 0.498], [1.0, 0.502], [0.398, 0.05], [1.0, 0.002], [1.899, 0.25]])
    per = 2000
    position = anchors.repeat_interleave(per, 0).reshape(len(anchors), per, 2)
    belief = TensorDict({"state": TensorDict({"position": position.clone()}, [len(anchors), per])}, [len(anchors), per])
    action = torch.zeros(len(anchors), dtype=torch.long)
    out = model.rejuvenate(belief, action, torch.zeros(len(anchors), 4), generator=torch.Generator().manual_seed(0))
    moved = out["state", "position"]
    assert torch.equal(belief["state", "position"], position)  # the input is not modified
    assert torch.equal(model.floor_index(moved), model.floor_index(position))
    assert bool(((moved >= 0) & (moved <= torch.tensor([2.0, 1.0]))).all())
    in_correct, in_wrong = model._goal_membership(moved.reshape(-1, 2))
    assert not bool((in_correct | in_wrong).any())
    stub_row = moved[3]
    assert bool((stub_row[:, 0] < 0.4).all())  # never through the stub at x = 0.4
    free = moved[0] - anchors[0]
    assert abs(float(free.std()) - 0.01) < 0.001 and float(free.mean().abs().max()) < 0.001
    assert float((moved[1] != position[1]).any(-1).float().mean()) > 0.3  # near a wall some moves stay allowed
    off = FloorPositioning(rejuvenation_noise=0.0).rejuvenate(belief, action, torch.zeros(len(anchors), 4))
    assert torch.equal(off["state", "position"], position)
    with pytest.raises(ValueError, match="rejuvenation_noise"):
        FloorPositioning(rejuvenation_noise=-0.1)


@pytest.mark.parametrize("noise", [0.0, 0.01])
def test_rejuvenation_lets_a_collapsed_belief_find_the_robot(noise):
    # Deterministic dynamics: a belief collapsed 3 cm from the robot never moves without
    # jitter (every particle is equally wrong); with it, the sharp readings pull it in.
    model = FloorPositioning(seed=0, rejuvenation_noise=noise)
    gen = torch.Generator().manual_seed(1)
    truth = states([[1.0, 0.25]])
    belief = TensorDict({"state": states([[1.03, 0.25]] * 2000).unsqueeze(0)}, [1, 2000])
    pf = ParticleFilter(model)
    stay = torch.tensor([STAY])
    bias = []
    for _ in range(15):
        observation = model.step(TensorDict({"state": truth, "action": stay}, [1]), generator=gen)["next", "observation"]
        belief, _ = pf.update(belief, stay, observation, generator=gen)
        bias.append(float((belief["state", "position"][0].mean(0) - truth["position"][0]).norm()))
    recent = sum(bias[-10:]) / 10
    if noise == 0.0:
        assert all(abs(b - 0.03) < 1e-5 for b in bias)
    else:
        # The belief's mean sits within the reading noise of the robot (vs 3 cm stuck).
        assert recent < 0.01, bias
