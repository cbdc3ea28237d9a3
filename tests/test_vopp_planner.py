"""VOPP end to end: values against exact ones, sensible Tiger play, determinism, a full tree,
one action, partial termination at the last depth, batches of roots, rollout and Collector."""
import math
from functools import lru_cache

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import Categorical, Composite

from torchrl_voila.envs import POMDPInputError, make
from torchrl_voila.envs.model import POMDPModel
from torchrl_voila.envs.problems import Tiger
from torchrl_voila.envs.problems.tiger import LISTEN, OPEN_LEFT, OPEN_RIGHT
from torchrl_voila.planners import VOPPConfig, VOPPPlanner, plan
from torchrl_voila.planners.vopp import DIAGNOSTIC_KEYS

TIGER_OPTIMUM = 19.37  # V*(uniform), infinite horizon (benchmarks.md 4a)
DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


def tiger_belief(p_left: float, num_particles: int = 2000, device="cpu") -> TensorDict:
    """A [1, P] belief with exactly round(p_left * P) particles behind the left door."""
    left = round(p_left * num_particles)
    tiger = torch.cat([torch.zeros(left, dtype=torch.long), torch.ones(num_particles - left, dtype=torch.long)])
    belief = TensorDict({"state": TensorDict({"tiger": tiger}, [num_particles])}, [num_particles]).unsqueeze(0)
    return belief.to(device)


@lru_cache(None)
def tiger_exact_value(p_left: float, horizon: int, gamma: float = 0.95, accuracy: float = 0.85) -> float:
    """Finite-horizon optimal value by belief-space dynamic programming (leaf value 0)."""
    if horizon == 0:
        return 0.0
    hear_left = p_left * accuracy + (1 - p_left) * (1 - accuracy)
    after_left = round(p_left * accuracy / hear_left, 12)
    after_right = round(p_left * (1 - accuracy) / (1 - hear_left), 12)
    listen = -1 + gamma * (
        hear_left * tiger_exact_value(after_left, horizon - 1) + (1 - hear_left) * tiger_exact_value(after_right, horizon - 1)
    )
    reset = gamma * tiger_exact_value(0.5, horizon - 1)
    open_left = p_left * -100 + (1 - p_left) * 10 + reset
    open_right = (1 - p_left) * -100 + p_left * 10 + reset
    return max(listen, open_left, open_right)


def run(model, belief, seed=0, **config):
    return plan(model, belief, generator=torch.Generator().manual_seed(seed), **config)


# ---------------------------------------------------------------------- values
@pytest.mark.parametrize("horizon", [2, 3])
def test_tiger_value_matches_exact_finite_horizon_value(horizon):
    # Fixed depth: every iteration searches to `horizon` (beta large); the tree fills that depth.
    model = Tiger(seed=0)
    _, info = run(model, tiger_belief(0.5), num_iterations=40, num_simulations=2000, max_depth=horizon,
                  depth_beta=float(horizon))
    assert abs(info["root_value"].item() - tiger_exact_value(0.5, horizon)) < 0.15


def test_tiger_value_rises_toward_the_optimum_with_more_iterations():
    model = Tiger(seed=0)
    values = [run(model, tiger_belief(0.5), num_iterations=k, num_simulations=300)[1]["root_value"].item()
              for k in (3, 10, 25)]
    assert values[0] < values[1] < values[2] < TIGER_OPTIMUM + 1.0
    # 25 iterations search ~15 levels deep: at least the exact 8-step value.
    assert values[2] > tiger_exact_value(0.5, 8)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize(
    "p_left,expected",
    [(0.5, LISTEN), (0.85, LISTEN), (0.15, LISTEN), (0.97, OPEN_RIGHT), (0.03, OPEN_LEFT)],
)
def test_tiger_actions_are_sensible(p_left, expected, device):
    # Uniform belief: listen; one hear (0.85): listen again; two consistent hears (0.97): open
    # the other door (the exact values agree: opening at 0.97 beats listening once more).
    model = Tiger(seed=0, device=device)
    generator = torch.Generator(device=device).manual_seed(0)
    action, _ = plan(model, tiger_belief(p_left, device=device), num_iterations=12, num_simulations=300,
                     generator=generator)
    assert action.item() == expected


def test_rocksample_value_descends_toward_the_optimum_with_more_iterations():
    # RockSample(7, 8)'s leaf value (a greedy tour that knows the rocks) is optimistic, so the
    # root value starts above the optimum (about 21.4, SARSOP; POMCP scores 20.7) and comes
    # down toward it as the tree replaces the heuristic by planned information gathering.
    from torchrl_voila.envs import make_model

    model = make_model("rocksample", n=7, k=8, seed=0, heuristic="tour", tour_check_steps=0)
    belief = model.initial_belief(4000).unsqueeze(0)
    few = run(model, belief, num_iterations=5, num_simulations=1000)[1]["root_value"].item()
    more = run(model, belief, num_iterations=60, num_simulations=1000)[1]["root_value"].item()
    blind_east = 10 * 0.95**6
    assert blind_east < 20.0 < more < few


def test_rocksample_value_rises_toward_the_optimum_from_the_exit_heuristic():
    # With the default leaf (walk east and exit: 10 * 0.95**6 = 7.35, no information) the root
    # value starts near that lower bound and rises toward the optimum (about 21.4) as the
    # tree finds rocks worth checking and sampling.
    from torchrl_voila.envs import make_model

    model = make_model("rocksample", n=7, k=8, seed=0, heuristic="exit")
    belief = model.initial_belief(4000).unsqueeze(0)
    few = run(model, belief, num_iterations=5, num_simulations=1000, leaf_bound="none")[1]["root_value"].item()
    more = run(model, belief, num_iterations=60, num_simulations=1000, leaf_bound="none")[1]["root_value"].item()
    blind_east = 10 * 0.95**6
    assert abs(few - blind_east) < 1.5
    assert blind_east + 3.0 < more < 21.4
    # The exit leaf is a lower bound (the CPU default leaf_bound="model" reads "lower"): no node
    # passes up less than its mean exit value, so the few-iteration estimate starts higher,
    # and stays below the optimum.
    bounded = run(model, belief, num_iterations=5, num_simulations=1000)[1]["root_value"].item()
    assert few < bounded < 21.4


# ---------------------------------------------------------------------- small hand-made models
class CoinChain(POMDPModel):
    """State: step count ``t`` and a hidden coin; reward 1 per step (plus ``action_bonus`` per
    action id); observation = the coin; the coin's side terminates at step ``terminal_step``."""

    def __init__(self, num_actions=1, terminal_step=None, leaf=0.0, discount=0.9, action_bonus=0.0,
                 declare_keys=True, key_offset=0, **kw):
        super().__init__(**kw)
        self.declare_keys, self.key_offset = declare_keys, key_offset
        self.discount, self.max_episode_steps = discount, 50
        self.terminal_step, self.leaf, self.action_bonus = terminal_step, leaf, action_bonus
        self.state_spec = Composite(t=Categorical(1000, shape=()), coin=Categorical(2, shape=()))
        self.action_spec = Categorical(num_actions, shape=())
        self.observation_spec = Categorical(2, shape=())

    def _initial_belief(self, n, task, generator):
        coin = torch.arange(n) % 2  # exactly half the particles on each side
        return TensorDict({"t": torch.zeros(n, dtype=torch.long), "coin": coin}, [n])

    def _step(self, state, action, generator):
        t, coin = state["t"] + 1, state["coin"]
        terminated = torch.zeros_like(coin, dtype=torch.bool)
        if self.terminal_step is not None:
            terminated = (t == self.terminal_step) & (coin == 1)
        reward = 1.0 + self.action_bonus * action.float()
        return TensorDict({"state": {"t": t, "coin": coin}, "observation": coin, "reward": reward,
                           "terminated": terminated}, [t.numel()])

    def _observation_key(self, observation):
        return observation.long() + self.key_offset

    @property
    def num_observation_keys(self):
        # Undeclared: the planner keys children by a hash table instead of a dense one.
        return 2 if self.declare_keys else None

    def _leaf_value(self, state, depth, generator):
        return torch.full((state.batch_size[0],), self.leaf)


def discounted_ones(steps, gamma):
    return sum(gamma**t for t in range(steps))


def check_tree_invariants(tree):
    """N(b, a) = terminal outcomes + sum_o N(b, a, o); child sums match the children; no NaN."""
    n, m = tree.num_nodes, tree.num_edges
    child_visits = torch.zeros(m, dtype=torch.float64).index_add_(
        0, tree.node_parent_edge[tree.num_roots : n], tree.node_visits[tree.num_roots : n]
    )
    assert bool((tree.edge_visits[:m] >= child_visits).all())
    contributions = torch.zeros(m, dtype=torch.float64).index_add_(
        0, tree.node_parent_edge[tree.num_roots : n], tree.node_contribution[tree.num_roots : n]
    )
    torch.testing.assert_close(tree.edge_child_value_sum[:m], contributions, rtol=1e-9, atol=1e-6)
    assert torch.isfinite(tree.node_value[:n]).all() and torch.isfinite(tree.edge_preference[:m]).all()
    assert int(tree.node_num_edges[:n].sum()) == m  # every edge in exactly one block
    return child_visits


def test_single_action_value_is_exact():
    # One action: V = Psi = Q (eq. 3 with |A| = 1), the discounted sum of the rewards to the leaf.
    model = CoinChain(num_actions=1, discount=0.9)
    action, info, tree = run(model, model.initial_belief(100).unsqueeze(0), num_iterations=6, num_simulations=50,
                             return_tree=True)
    assert action.item() == 0
    depth = info["search_depth"].item()
    assert depth == 6
    assert tree.node_value[0].item() == pytest.approx(discounted_ones(depth, 0.9), abs=1e-9)
    check_tree_invariants(tree)


@pytest.mark.parametrize("expansion,declare_keys", [("single", True), ("paper", True), ("single", False)])
def test_partial_termination_at_the_last_depth(expansion, declare_keys):
    # The coin's side terminates exactly at the last search level, the other side goes on to
    # the frontier (the official VOPP code crashed there). Leaf 0: the value is exact either way.
    depth = 4
    model = CoinChain(num_actions=3, terminal_step=depth, leaf=0.0, discount=0.9, declare_keys=declare_keys)
    belief = model.initial_belief(200).unsqueeze(0)
    action, info, tree = run(model, belief, num_iterations=8, num_simulations=400, max_depth=depth,
                             expansion=expansion, return_tree=True)
    assert info["search_depth"].item() == depth
    assert tree.dense_children == declare_keys
    # Exact up to the policy's residual mass on never-tried actions (valued at the leaf, 0).
    assert tree.node_value[0].item() == pytest.approx(discounted_ones(depth, 0.9), abs=1e-4)
    child_visits = check_tree_invariants(tree)
    # Terminal outcomes were counted in N(b, a) at depth - 1, and only there.
    terminal = tree.edge_visits[: tree.num_edges] - child_visits
    edge_depth = tree.node_depth[tree.edge_node[: tree.num_edges]]
    assert terminal[edge_depth == depth - 1].sum() > 0 and terminal[edge_depth != depth - 1].sum() == 0
    # A leaf value at the frontier now tells the two sides apart: with leaf L, the coin-0 half
    # is worth gamma^depth * L more.
    model.leaf = 10.0
    _, info = run(model, belief, num_iterations=8, num_simulations=2000, max_depth=depth,
                  expansion=expansion)
    expected = discounted_ones(depth, 0.9) + 0.5 * 0.9**depth * 10.0
    assert info["root_value"].item() == pytest.approx(expected, abs=0.25)


def test_observation_keys_out_of_range_are_refused():
    model = CoinChain(num_actions=2, key_offset=5)  # ids 5, 6 but num_observation_keys = 2
    with pytest.raises(POMDPInputError, match="observation_key returned ids outside"):
        run(model, model.initial_belief(10).unsqueeze(0), num_iterations=1, num_simulations=10)


def test_best_action_found_among_many():
    # 40 actions, action a pays a * 0.1 more per step: the root must pick the last one.
    model = CoinChain(num_actions=40, action_bonus=0.1)
    action, info = run(model, model.initial_belief(100).unsqueeze(0), num_iterations=10, num_simulations=2000)
    assert action.item() == 39
    assert info["root_value"].item() <= discounted_ones(50, 0.9) * (1 + 3.9) + 1e-6


# ---------------------------------------------------------------------- robustness
def test_deterministic_with_a_seed():
    model = Tiger(seed=0)
    belief = tiger_belief(0.6)
    first = run(model, belief, seed=3, num_iterations=8, num_simulations=300, return_tree=True)
    second = run(model, belief, seed=3, num_iterations=8, num_simulations=300, return_tree=True)
    assert first[0].tolist() == second[0].tolist()
    for key in DIAGNOSTIC_KEYS:
        if key != "planning_time":
            assert torch.equal(first[1][key], second[1][key]), key
    n = first[2].num_nodes
    assert torch.equal(first[2].node_value[:n], second[2].node_value[:n])
    other = run(model, belief, seed=4, num_iterations=8, num_simulations=300)
    assert other[1]["root_value"].item() != first[1]["root_value"].item()


@pytest.mark.parametrize("max_nodes,max_edges", [(12, 1000), (1000, 5), (3, 2), (1, 1)])
def test_full_tree_degrades_gracefully(max_nodes, max_edges):
    model = Tiger(seed=0)
    action, info, tree = run(model, tiger_belief(0.5), num_iterations=15, num_simulations=300,
                             max_nodes=max_nodes, max_edges=max_edges, initial_nodes=1, initial_edges=1,
                             return_tree=True)
    assert info["tree_full"].item()
    assert tree.num_nodes <= max_nodes and tree.num_edges <= max_edges
    assert info["num_iterations"].item() == 15 and 0 <= action.item() < 3
    assert math.isfinite(info["root_value"].item())
    check_tree_invariants(tree)


def test_empty_or_malformed_belief_raises():
    model = Tiger(seed=0)
    empty = TensorDict({"state": TensorDict({"tiger": torch.zeros(1, 0, dtype=torch.long)}, [1, 0])}, [1, 0])
    with pytest.raises(ValueError, match="empty belief"):
        plan(model, empty, num_iterations=1)
    with pytest.raises(ValueError, match="batch dims"):
        plan(model, tiger_belief(0.5).unsqueeze(0), num_iterations=1)
    with pytest.raises(ValueError, match="num_simulations"):
        VOPPConfig(num_simulations=0)
    with pytest.raises(ValueError, match="eta"):
        VOPPConfig(eta=0.0)


def test_planning_restores_the_thread_count():
    model = Tiger(seed=0)
    torch.set_num_threads(2)
    try:
        run(model, tiger_belief(0.5), num_iterations=2, num_simulations=50)
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(1)


def test_time_budget_stops_planning():
    model = Tiger(seed=0)
    _, info = run(model, tiger_belief(0.5), time_budget=0.05, num_simulations=200)
    assert info["num_iterations"].item() >= 1
    assert info["planning_time"].item() < 1.0  # the budget plus at most one level and a backup


def test_batch_of_roots_matches_separate_roots():
    model = Tiger(seed=0)
    beliefs = torch.cat([tiger_belief(0.97), tiger_belief(0.03), tiger_belief(0.5)])
    action, info = run(model, beliefs, num_iterations=20, num_simulations=800)
    assert action.tolist() == [OPEN_RIGHT, OPEN_LEFT, LISTEN]
    for row in range(3):
        single_action, single = run(model, beliefs[row : row + 1], seed=row + 10, num_iterations=20, num_simulations=800)
        assert single_action.item() == action[row].item()
        assert abs(single["root_value"].item() - info["root_value"][row].item()) < 1.5
    # Symmetric beliefs get symmetric values.
    assert abs(info["root_value"][0] - info["root_value"][1]) < 2.0


# ---------------------------------------------------------------------- as a TorchRL policy
@pytest.mark.parametrize("device", DEVICES)
def test_rollout_with_vopp_planner(device):
    env = make("tiger", batch_size=[2], seed=0, device=device)
    policy = VOPPPlanner(env.model, num_iterations=8, num_simulations=300, num_particles=500, seed=0)
    td = env.rollout(12, policy=policy)
    assert td.batch_size == (2, 12)
    for key in DIAGNOSTIC_KEYS:
        assert td[key].shape == (2, 12), key
    assert td["action"][:, 0].tolist() == [LISTEN, LISTEN]  # uniform belief at the start
    # Good play: the rewards beat the always-wrong -100 and someone opens a door eventually.
    rewards = td["next", "reward"]
    assert (rewards > -100).float().mean() > 0.8 and (rewards == 10).any()


def test_collector_with_vopp_planner():
    env = make("tiger", batch_size=[2], seed=1, max_episode_steps=4)
    policy = VOPPPlanner(env.model, num_iterations=3, num_simulations=100, num_particles=200, seed=0)
    collector = Collector(env, policy, frames_per_batch=16, total_frames=32)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2 and all(b.batch_size == (2, 8) for b in batches)
    assert all(((b["action"] >= 0) & (b["action"] < 3)).all() for b in batches)
    assert (batches[0]["num_iterations"] == 3).all()


def test_planner_defaults_and_overrides():
    model = Tiger(seed=0)
    policy = VOPPPlanner(model, time_budget=0.1, num_simulations=123)
    assert policy.config.time_budget == 0.1 and policy.config.num_simulations == 123
    assert policy.config.eta == VOPPPlanner.default_config(model).eta
    assert set(DIAGNOSTIC_KEYS) <= set(policy.out_keys)


# ---------------------------------------------------------------------- root decisions
def test_systematic_root_allocation_shares_particles_across_actions():
    from torchrl_voila.planners.vopp.search import allocate_root_actions

    policy = torch.tensor([[0.5, 0.3, 0.2, 0.0], [0.25, 0.25, 0.25, 0.25]], dtype=torch.float64)
    action, block = allocate_root_actions(policy, 100, 0.0, torch.Generator().manual_seed(0))
    counts = torch.bincount(action[:100], minlength=4), torch.bincount(action[100:], minlength=4)
    # Systematic sampling: every count is within one of its expectation; an action of
    # probability 0 gets none.
    assert (counts[0] - torch.tensor([50, 30, 20, 0])).abs().max() <= 1 and counts[0][3] == 0
    assert counts[1].tolist() == [25, 25, 25, 25]
    # The j-th simulation of every action uses block particle j: blocks 0.. n_a - 1.
    for root in range(2):
        for a in range(4):
            mine = block[root * 100 : (root + 1) * 100][action[root * 100 : (root + 1) * 100] == a]
            assert mine.tolist() == list(range(int(counts[root][a])))
    # A uniform share mixes the policy with uniform: 0.5 * policy + 0.5 / 4.
    action, _ = allocate_root_actions(policy[:1], 1000, 0.5, torch.Generator().manual_seed(0))
    expected = torch.tensor([375, 275, 225, 125])
    assert (torch.bincount(action, minlength=4) - expected).abs().max() <= 1


def test_common_particles_make_the_root_values_paired():
    # Tiger at the uniform belief with leaf 0: after one depth-1 iteration with common
    # particles, the two door actions meet the same tigers, so Q(open left) + Q(open right) =
    # -90 exactly (each particle pays -100 on one door and +10 on the other).
    model = Tiger(seed=0)
    belief = tiger_belief(0.5, 999)
    _, _, tree = run(model, belief, num_iterations=1, num_simulations=300, common_particles=True,
                     root_uniform_share=1.0, return_tree=True)
    roots = torch.tensor([0])
    from torchrl_voila.planners.vopp.tree import edge_segments
    _, _, _, edges = edge_segments(tree, roots)
    q = tree.edge_reward_sum[edges] / tree.edge_visits[edges]
    assert tree.edge_visits[edges].tolist() == [100.0, 100.0, 100.0]
    assert q[1].item() + q[2].item() == pytest.approx(-90.0, abs=1e-9)
    # Without common particles the two doors see different tigers.
    _, _, tree = run(model, belief, num_iterations=1, num_simulations=300, return_tree=True)
    _, _, _, edges = edge_segments(tree, roots)
    q = tree.edge_reward_sum[edges] / tree.edge_visits[edges].clamp(min=1)
    assert q[1].item() + q[2].item() != pytest.approx(-90.0, abs=1e-6)


def test_final_action_rules():
    from torchrl_voila.planners.vopp.planner import select_root_action
    from torchrl_voila.planners.vopp.tree import add_edges, empty_tree, reserve_edges

    tree = empty_tree(1, 3, observation_base=1, eta=1.0)
    reserve_edges(tree, 3)
    edges = add_edges(tree, torch.zeros(3, dtype=torch.long), torch.arange(3), torch.zeros(3, dtype=torch.float64))
    # Psi favours action 0 (locked in early), Q favours action 1, action 2 has a lucky but
    # rarely tried estimate; visits favour action 0.
    tree.edge_preference[edges] = torch.tensor([5.0, 1.0, 0.0], dtype=torch.float64)
    tree.edge_visits[edges] = torch.tensor([100.0, 50.0, 5.0], dtype=torch.float64)
    tree.edge_reward_sum[edges] = torch.tensor([100.0, 100.0, 50.0], dtype=torch.float64)  # Q = 1, 2, 10
    assert select_root_action(tree, "psi").item() == 0
    assert select_root_action(tree, "visits").item() == 0
    assert select_root_action(tree, "q", visit_floor=0.1).item() == 1  # 5 < 0.1 * 100
    assert select_root_action(tree, "q", visit_floor=0.0).item() == 2
    # Q includes the discounted children values.
    tree.edge_child_value_sum[edges] = torch.tensor([1000.0, 0.0, 0.0], dtype=torch.float64)
    assert select_root_action(tree, "q", discount=0.5).item() == 0  # (100 + 500) / 100 = 6 > 2


@pytest.mark.parametrize("expansion", ["single", "paper"])
def test_expansion_schemes_tree_invariants(expansion):
    # CoinChain with 3 actions: "paper" runs every simulation to the depth limit, so iteration k
    # reaches depth k + 1 and creates nodes at every level; "single" stops each simulation at
    # its first new node. Visit sums and the backed-up values hold either way.
    model = CoinChain(num_actions=3, discount=0.9)
    belief = model.initial_belief(200).unsqueeze(0)
    action, info, tree = run(model, belief, num_iterations=5, num_simulations=300, expansion=expansion,
                             return_tree=True)
    check_tree_invariants(tree)
    n = tree.num_nodes
    if expansion == "paper":
        assert info["search_depth"].item() == 5
        # Every simulation of the last iteration reached depth 5: 300 arrivals there.
        assert tree.node_visits[:n][tree.node_depth[:n] == 5].sum().item() == 300
    else:
        # Each simulation creates at most one node per iteration.
        assert n - 1 <= 5 * 300
    # Psi backed up from the deepest level: the root value is finite and the root's visits
    # equal all simulations of all iterations.
    roots = torch.tensor([0])
    from torchrl_voila.planners.vopp.tree import edge_segments
    _, _, _, edges = edge_segments(tree, roots)
    assert tree.edge_visits[edges].sum().item() == 5 * 300
    assert math.isfinite(info["root_value"].item())


@pytest.mark.parametrize("value_backup", ["soft", "mean", "policy"])
def test_value_backups_agree_on_one_action_and_order_as_expected(value_backup):
    # One action: every backup passes up Q itself, so the root value is the exact discounted sum.
    model = CoinChain(num_actions=1, discount=0.9)
    belief = model.initial_belief(100).unsqueeze(0)
    _, info, tree = run(model, belief, num_iterations=6, num_simulations=50, value_backup=value_backup,
                        return_tree=True)
    assert tree.node_value[0].item() == pytest.approx(discounted_ones(6, 0.9), abs=1e-9)
    check_tree_invariants(tree)


def test_mean_backup_passes_up_the_visit_weighted_mean():
    # Three actions paying 1, 2, 3 per step: every internal node passes up (in its parent
    # edge's child sum) exactly sum_a N(b, a) Q(b, a) / sum_a N(b, a), a value no larger than
    # the best action's, where the soft maximum would pass up V(b) >= that mean.
    from torchrl_voila.planners.vopp.tree import edge_segments
    model = CoinChain(num_actions=3, discount=0.9, action_bonus=1.0)
    belief = model.initial_belief(100).unsqueeze(0)
    _, _, tree = run(model, belief, num_iterations=4, num_simulations=300, max_depth=4, value_backup="mean",
                     return_tree=True)
    check_tree_invariants(tree)
    depth_one = (tree.node_depth[: tree.num_nodes] == 1).nonzero().squeeze(1)
    checked = 0
    for node in depth_one.tolist():
        _, _, _, edges = edge_segments(tree, torch.tensor([node]))
        visits = tree.edge_visits[edges]
        if visits.sum() == 0:
            continue
        q = (tree.edge_reward_sum[edges] + 0.9 * tree.edge_child_value_sum[edges]) / visits.clamp(min=1)
        mean = float((visits * q).sum() / visits.sum())
        passed_up = float(tree.node_contribution[node] / tree.node_visits[node])
        assert passed_up == pytest.approx(mean, abs=1e-9)
        assert passed_up <= float(q.max()) + 1e-9 and passed_up <= float(tree.node_value[node]) + 1e-9
        checked += 1
    assert checked > 0


@pytest.mark.parametrize("leaf_bound, leaf", [("upper", 5.0), ("lower", 50.0), ("none", 5.0)])
def test_leaf_bound_clips_what_a_node_passes_up_at_its_mean_leaf_value(leaf_bound, leaf):
    # Rewards 1-3 per step and a constant leaf value: every arrival at a node adds the leaf to
    # its bound sum, and a node passes up its mean backup clipped at that mean (from above for
    # "upper", from below for "lower"; "none" keeps no bound and passes the mean up as is).
    from torchrl_voila.planners.vopp.tree import edge_segments
    model = CoinChain(num_actions=3, discount=0.9, action_bonus=1.0, leaf=leaf)
    belief = model.initial_belief(100).unsqueeze(0)
    _, info, tree = run(model, belief, num_iterations=4, num_simulations=300, max_depth=4, value_backup="mean",
                        leaf_bound=leaf_bound, return_tree=True)
    check_tree_invariants(tree)
    n = tree.num_nodes
    expected_bound = tree.node_visits[1:n] * (leaf if leaf_bound != "none" else 0.0)
    torch.testing.assert_close(tree.node_bound_sum[1:n], expected_bound)
    clipped = 0
    for node in range(1, n):
        _, _, _, edges = edge_segments(tree, torch.tensor([node]))
        visits = tree.edge_visits[edges]
        passed_up = float(tree.node_contribution[node] / tree.node_visits[node])
        if visits.sum() == 0:  # a leaf passes up its leaf value, which is the bound
            assert passed_up == pytest.approx(leaf, abs=1e-9)
            continue
        q = (tree.edge_reward_sum[edges] + 0.9 * tree.edge_child_value_sum[edges]) / visits.clamp(min=1)
        mean = float((visits * q).sum() / visits.sum())
        expected = {"upper": min(mean, leaf), "lower": max(mean, leaf), "none": mean}[leaf_bound]
        assert passed_up == pytest.approx(expected, abs=1e-9)
        clipped += expected != mean
    # With these leaves every internal node's mean lies beyond the bound (r + 0.9 * leaf).
    assert clipped > 0 if leaf_bound != "none" else clipped == 0
    assert math.isfinite(info["root_value"].item())
    with pytest.raises(ValueError, match="leaf_bound"):
        VOPPConfig(leaf_bound="max")


def test_leaf_bound_model_reads_the_models_declaration():
    model = CoinChain(num_actions=3, discount=0.9, action_bonus=1.0, leaf=5.0)
    belief = model.initial_belief(100).unsqueeze(0)
    model.leaf_value_bound = "upper"
    _, info, tree = run(model, belief, num_iterations=3, num_simulations=200, max_depth=3, leaf_bound="model",
                        return_tree=True)
    _, upper_info, upper = run(model, belief, num_iterations=3, num_simulations=200, max_depth=3,
                               leaf_bound="upper", return_tree=True)
    n = tree.num_nodes
    assert torch.equal(tree.node_contribution[:n], upper.node_contribution[:n])
    assert info["root_value"].item() == upper_info["root_value"].item()
    model.leaf_value_bound = "sideways"
    with pytest.raises(ValueError, match="leaf_value_bound"):
        run(model, belief, num_iterations=1, num_simulations=50, leaf_bound="model")


def test_num_levels_counts_every_search_level():
    model = Tiger(seed=0)
    belief = model.initial_belief(500).unsqueeze(0)
    # Depth schedule floor(k) + 1 for k = 0, 1, 2: at most 1 + 2 + 3 levels, and every
    # iteration runs its first level.
    _, info = plan(model, belief, num_iterations=3, num_simulations=200, expansion="paper", max_depth=10)
    levels = int(info["num_levels"])
    assert 3 <= levels <= 6
    assert int(info["num_simulated_steps"]) <= levels * 200


@pytest.mark.parametrize("problem,kwargs,bound", [("navigation", {}, 20.5), ("mars", {"n": 20, "m": 20}, 16.0)])
def test_host_syncs_per_level_stay_bounded(problem, kwargs, bound):
    # A regression bound on the calls that would stall a GPU (nonzero, unique, bool(t), int(t),
    # .item(), ...): 19.7 per level on Navigation and 15.5 on MARS(20, 20) when last measured
    # (19.7 and 16.5 before the lean-level changes of issue 14 item 5).
    from torchrl_voila.envs import make_model
    from torchrl_voila.planners.vopp.host_syncs import HostSyncCounter

    model = make_model(problem, seed=0, **kwargs)
    belief = model.initial_belief(1000, generator=torch.Generator().manual_seed(0)).unsqueeze(0)
    with HostSyncCounter() as syncs:
        _, info = plan(model, belief, num_iterations=6, num_simulations=300)
    levels = int(info["num_levels"])
    assert levels >= 6
    assert syncs.count / levels <= bound, dict(syncs.by_kind)
