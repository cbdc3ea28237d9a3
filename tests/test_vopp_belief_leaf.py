"""VOPP's belief-level leaf (``VOPPConfig.belief_leaf``): a node is worth ``max_k E_b[V_k]``."""
import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Categorical, Composite, Unbounded

from torchrl_voila.envs.model import POMDPModel
from torchrl_voila.envs.problems import FloorPositioning, Tiger
from torchrl_voila.planners import plan
from torchrl_voila.planners.vopp import VOPPPlanner
from torchrl_voila.planners.vopp.backup import backup_tree
from torchrl_voila.planners.vopp.planner import default_config
from torchrl_voila.planners.vopp.search import simulate
from torchrl_voila.planners.vopp.tree import empty_tree

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py

# Option values per floor: V_0(floor 0) = 2, V_0(floor 1) = -1; V_1(floor 0) = -3, V_1(floor 1) = 4.
OPTION_VALUES = torch.tensor([[2.0, -3.0], [-1.0, 4.0]])
DISCOUNT = 0.5


class TwoFloors(POMDPModel):
    """One action that changes nothing; the observation is the floor (0 or 1) exactly, read by a
    unit Gaussian likelihood (so a reading does not rule out the other floor); reward 0.
    With ``discrete`` the observation is one uninformative key instead."""

    num_leaf_options = 2

    def __init__(self, discrete=False, **kw):
        super().__init__(**kw)
        self.discrete, self.discount, self.max_episode_steps = discrete, DISCOUNT, 10
        self.state_spec = Composite(floor=Categorical(2, shape=()))
        self.action_spec = Categorical(1, shape=())
        self.observation_spec = Unbounded(shape=(1,))

    @property
    def has_discrete_observations(self):
        return self.discrete

    @property
    def num_observation_keys(self):
        return 1 if self.discrete else None

    def _observation_key(self, observation):
        return torch.zeros(observation.shape[0], dtype=torch.long)

    def _initial_belief(self, n, task, generator):
        return TensorDict({"floor": torch.randint(2, (n,), generator=generator)}, [n])

    def _step(self, state, action, generator):
        floor = state["floor"]
        n = floor.numel()
        return TensorDict({"state": {"floor": floor}, "observation": floor.float().unsqueeze(1),
                           "reward": torch.zeros(n), "terminated": torch.zeros(n, dtype=torch.bool)}, [n])

    def _observation_log_prob(self, next_state, action, observation):
        return -0.5 * (observation[:, 0] - next_state["floor"].float()) ** 2

    def _leaf_value(self, state, depth, generator):  # full information: the best option per state
        return OPTION_VALUES[state["floor"]].amax(-1)

    def _leaf_option_values(self, state):
        return OPTION_VALUES[state["floor"]]


def _one_level(model, floors, belief_leaf=True, temperature=1.0):
    """One iteration of depth 1 from one root whose simulations start on ``floors``."""
    widening = not model.has_discrete_observations
    tree = empty_tree(1, 1, observation_base=1, observation_shape=(1,) if widening else None,
                      num_leaf_options=2 if belief_leaf else 0)
    state = TensorDict({"floor": torch.tensor(floors)}, [len(floors)])
    sim_root = torch.zeros(len(floors), dtype=torch.long)
    record = simulate(tree, model, state, sim_root, 1, eta=1.0, generator=torch.Generator().manual_seed(0),
                      belief_leaf=belief_leaf, widening_temperature=temperature)
    backup_tree(tree, record.touched, eta=1.0, discount=DISCOUNT, belief_leaf=belief_leaf)
    return tree


def test_discrete_child_is_worth_the_best_option_on_its_belief():
    # Three simulations on floor 0, one on floor 1, one uninformative observation: the child's
    # belief is 3/4 floor 0. Option 0: (3 * 2 - 1) / 4 = 1.25; option 1: (3 * -3 + 4) / 4 = -1.25.
    model = TwoFloors(discrete=True)
    tree = _one_level(model, [0, 0, 0, 1])
    assert tree.num_nodes == 2
    assert tree.node_value[1].item() == pytest.approx(1.25)
    assert tree.node_value[0].item() == pytest.approx(DISCOUNT * 1.25)  # Q = 0 + gamma * V(child)
    # Off: the mean full-information leaf, (3 * 2 + 4) / 4 = 2.5.
    off = _one_level(model, [0, 0, 0, 1], belief_leaf=False)
    assert off.node_value[1].item() == pytest.approx(2.5)


def test_widened_child_is_valued_on_every_state_of_its_edge_weighted_by_its_observation():
    # Four simulations take the one action: two children (floor(sqrt(4))), created by the
    # first two simulations (floor 0 -> observation 0, floor 1 -> observation 1); the other two
    # join one at random. Each child's belief weights all four states by exp(-(o - floor)^2 / 2).
    model = TwoFloors()
    floors = [0, 1, 0, 0]
    tree = _one_level(model, floors)
    assert tree.num_nodes == 3
    w = math.exp(-0.5)

    def commit(weight_floor0, weight_floor1):
        weights = [weight_floor0 if f == 0 else weight_floor1 for f in floors]
        total = sum(weights)
        return max(sum(wt * OPTION_VALUES[f, k].item() for wt, f in zip(weights, floors)) / total for k in (0, 1))

    expected = {0.0: commit(1.0, w), 1.0: commit(w, 1.0)}  # by the child's observation
    assert expected[0.0] == pytest.approx((6 - w) / (3 + w))
    assert expected[1.0] == pytest.approx(max((6 * w - 1) / (3 * w + 1), (4 - 9 * w) / (3 * w + 1)))
    children = [1, 2]
    for child in children:
        observation = tree.node_observation[child, 0].item()
        assert tree.node_value[child].item() == pytest.approx(expected[observation])
    visits = tree.node_visits[children]
    assert visits.sum().item() == 4
    q = DISCOUNT * sum(visits[i].item() * tree.node_value[c].item() for i, c in enumerate(children)) / 4
    assert tree.node_value[0].item() == pytest.approx(q)


def test_widening_temperature_flattens_a_widened_child_belief():
    # The test above with tau = 0.25: each state's weight is exp(-(o - floor)^2 / 2) ** 0.25,
    # so the other floor's states weigh w = exp(-1/8) instead of exp(-1/2). Child of
    # observation 0: option 0 is (3 * 2 - w) / (3 + w); child of observation 1: option 1,
    # (4 - 9 * w) / (3 * w + 1), is now below option 0, (6 * w - 1) / (3 * w + 1).
    model = TwoFloors()
    tree = _one_level(model, [0, 1, 0, 0], temperature=0.25)
    w = math.exp(-0.125)
    expected = {0.0: (6 - w) / (3 + w), 1.0: (6 * w - 1) / (3 * w + 1)}
    assert expected[1.0] > (4 - 9 * w) / (3 * w + 1)
    for child in (1, 2):
        observation = tree.node_observation[child, 0].item()
        assert tree.node_value[child].item() == pytest.approx(expected[observation])
    with pytest.raises(ValueError, match="widening_temperature"):
        default_config(Tiger()).replace(widening_temperature=0.0)


@pytest.mark.parametrize("temperature", [1.0, 0.25])
def test_widening_temperature_flattens_the_resampling_within_a_child(temperature):
    # 2,000 joiners of one child of observation 0, half on floor 0 (weight 1) and half on
    # floor 1 (weight exp(-tau / 2)): a joiner goes on from a floor-0 state with probability
    # 1 / (1 + exp(-tau / 2)): 0.622 at tau = 1, 0.531 at tau = 0.25 (standard error 0.011).
    from torchrl_voila.planners.vopp.widening import resample_within_children

    model, num = TwoFloors(), 2000
    floors = torch.arange(num) % 2
    state = TensorDict({"floor": floors}, [num])
    source = resample_within_children(
        model, torch.zeros(num, dtype=torch.long), state, torch.zeros(num, dtype=torch.long),
        torch.zeros(num, 1), torch.zeros(num, dtype=torch.bool), torch.Generator().manual_seed(0),
        temperature=temperature)
    share = (floors[source] == 0).float().mean().item()
    assert share == pytest.approx(1.0 / (1.0 + math.exp(-temperature / 2)), abs=0.035)


def test_shrink_pulls_a_few_sample_commitment_value_towards_the_mean_over_options():
    # The discrete child of test_discrete_child_is_worth_the_best_option_on_its_belief: option
    # means 1.25 and -1.25 over n = 4 arrivals, mean over options 0. With n0 = 4 the weight
    # is 4 / (4 + 4) = 1/2: C = 0 + 0.5 * (1.25 - 0) = 0.625; with n0 = 12: 0.25 * 1.25.
    model = TwoFloors(discrete=True)
    for shrink, expected in ((0.0, 1.25), (4.0, 0.625), (12.0, 0.3125)):
        tree = empty_tree(1, 1, observation_base=1, num_leaf_options=2)
        state = TensorDict({"floor": torch.tensor([0, 0, 0, 1])}, [4])
        record = simulate(tree, model, state, torch.zeros(4, dtype=torch.long), 1, eta=1.0,
                          generator=torch.Generator().manual_seed(0), belief_leaf=True)
        backup_tree(tree, record.touched, eta=1.0, discount=DISCOUNT, belief_leaf=True, belief_leaf_shrink=shrink)
        assert tree.node_value[1].item() == pytest.approx(expected)
        assert tree.node_value[0].item() == pytest.approx(DISCOUNT * expected)
    with pytest.raises(ValueError, match="belief_leaf_shrink"):
        default_config(Tiger()).replace(belief_leaf_shrink=-1.0)


def test_internal_node_passes_up_at_least_its_commitment_value():
    # Two levels on the discrete model: the depth-1 node is internal after the second
    # iteration; its backed-up value (reward 0 + gamma * 1.25) is below its commitment value
    # 1.25, so it passes 1.25 up: the root's Q is gamma * 1.25, not gamma^2 * 1.25.
    model = TwoFloors(discrete=True)
    tree = empty_tree(1, 1, observation_base=1, num_leaf_options=2)
    state = TensorDict({"floor": torch.tensor([0, 0, 0, 1])}, [4])
    sim_root = torch.zeros(4, dtype=torch.long)
    for depth in (1, 2):
        record = simulate(tree, model, state, sim_root, depth, eta=1.0, generator=torch.Generator().manual_seed(0),
                          belief_leaf=True)
        backup_tree(tree, record.touched, eta=1.0, discount=DISCOUNT, belief_leaf=True)
    assert tree.num_nodes == 3
    assert tree.node_value[1].item() == pytest.approx(DISCOUNT * 1.25)  # its own V: from its child
    assert tree.node_value[0].item() == pytest.approx(DISCOUNT * 1.25)


def test_floor_positioning_option_values():
    model = FloorPositioning(seed=0)
    g = model.discount

    def walk(length, reward):  # k = ceil((length - radius) / step) steps, the last one pays the goal
        k = math.ceil(round((length - model.goal_radius) / model.step_size, 6))
        return -(1 - g ** (k - 1)) / (1 - g) + reward * g ** (k - 1)

    position = torch.tensor([[1.0, 0.25], [1.0, 0.75], [0.2, 0.05], [1.95, 0.25]])
    values = model.leaf_option_values(TensorDict({"position": position}, [4]))
    assert values[0].tolist() == pytest.approx([walk(1.0, 100.0), walk(1.0, -100.0)], abs=1e-4)
    assert values[1].tolist() == pytest.approx([walk(1.0, -100.0), walk(1.0, 100.0)], abs=1e-4)
    # Bottom floor below the stub at x = 0.4 (y in [0, 0.1]): the walk east goes round its free
    # end (0.4, 0.1); the walk west is straight.
    detour = math.hypot(0.2, 0.05) + math.hypot(1.6, 0.15)
    assert values[2].tolist() == pytest.approx([walk(detour, 100.0), walk(math.hypot(0.2, 0.2), -100.0)], abs=1e-4)
    assert values[3].tolist() == [0.0, 0.0]  # in the correct goal: terminal
    # The full-information leaf is the right option per state.
    assert model.leaf_value(TensorDict({"position": position[:3]}, [3])).tolist() == pytest.approx(
        values[:3].amax(-1).tolist())


class NoOptionsFloorPositioning(FloorPositioning):
    num_leaf_options = 0


def test_off_leaves_plans_bitwise_unchanged():
    # The same config with belief_leaf off on a model with options and on one without: the
    # option hook is never called and the trees are identical.
    config = default_config(FloorPositioning()).replace(num_iterations=3, num_simulations=200, time_budget=None,
                                                        belief_leaf=False)
    outputs = []
    for model in (FloorPositioning(seed=0), NoOptionsFloorPositioning(seed=0)):
        belief = model.initial_belief(1000, generator=torch.Generator().manual_seed(1))
        action, info, tree = plan(model, belief, config, generator=torch.Generator().manual_seed(2), return_tree=True)
        outputs.append((action, info, tree))
    (a0, i0, t0), (a1, i1, t1) = outputs
    assert torch.equal(a0, a1)
    assert t0.num_nodes == t1.num_nodes and t0.node_option_sum.shape[1] == 0
    n = t0.num_nodes
    for name in ("node_value", "node_visits", "node_default_preference"):
        assert torch.equal(getattr(t0, name)[:n], getattr(t1, name)[:n]), name
    assert torch.equal(t0.edge_preference[: t0.num_edges], t1.edge_preference[: t1.num_edges])
    assert not default_config(Tiger()).belief_leaf


def test_needs_a_model_with_options():
    config = default_config(Tiger()).replace(num_iterations=1, num_simulations=10, time_budget=None,
                                             belief_leaf=True)
    with pytest.raises(ValueError, match="num_leaf_options = 0"):
        plan(Tiger(), Tiger().initial_belief(100), config)
    with pytest.raises(ValueError, match="belief_leaf"):
        default_config(Tiger()).replace(belief_leaf="yes")


def test_planner_with_reuse_and_belief_leaf_runs_an_episode_start():
    from torchrl_voila.envs import make

    env = make("floor_positioning", batch_size=[1], seed=0)
    policy = VOPPPlanner(env.model, num_iterations=2, num_simulations=100, num_particles=500, belief_leaf=True,
                         reuse_tree=True, time_budget=None)
    td = env.rollout(3, policy=policy)
    assert td["action"].shape == (1, 3)
    assert torch.isfinite(td["root_value"]).all()
