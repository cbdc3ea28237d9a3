"""VOPP with continuous observations: progressive widening and per-child resampling."""
import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Categorical, Composite, Unbounded

from torchrl_voila.envs.model import POMDPModel
from torchrl_voila.envs.problems.tiger import LISTEN, OPEN_LEFT, OPEN_RIGHT
from torchrl_voila.planners import plan
from torchrl_voila.planners.vopp.tree import add_edges, empty_tree, reserve_edges
from torchrl_voila.planners.vopp.widening import resample_within_children, widen_children

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


class GaussianTiger(POMDPModel):
    """Tiger whose LISTEN hears ``+-1 + N(0, sigma^2)`` (sign = the tiger's side: -1 left);
    opening a door gives an uninformative ``N(0, sigma^2)``. No ``observation_key``."""

    def __init__(self, sigma=1.0, **kw):
        super().__init__(**kw)
        self.sigma, self.discount, self.max_episode_steps = sigma, 0.95, 100
        self.state_spec = Composite(tiger=Categorical(2, shape=()))
        self.action_spec = Categorical(3, shape=())
        self.observation_spec = Unbounded(shape=(1,))

    def _initial_belief(self, n, task, generator):
        return TensorDict({"tiger": torch.randint(2, (n,), generator=generator)}, [n])

    def _step(self, state, action, generator):
        tiger = state["tiger"]
        n = tiger.numel()
        opened = action != LISTEN
        wrong = ((action == OPEN_LEFT) & (tiger == 0)) | ((action == OPEN_RIGHT) & (tiger == 1))
        reward = torch.where(opened, torch.where(wrong, -100.0, 10.0), -1.0)
        u = torch.rand(n, generator=generator)
        tiger = torch.where(opened, (u < 0.5).long(), tiger)
        mean = torch.where(opened, 0.0, 2.0 * tiger - 1.0)
        observation = (mean + self.sigma * torch.randn(n, generator=generator)).unsqueeze(1)
        return TensorDict({"state": {"tiger": tiger}, "observation": observation, "reward": reward,
                           "terminated": torch.zeros(n, dtype=torch.bool)}, [n])

    def _observation_log_prob(self, next_state, action, observation):
        mean = torch.where(action != LISTEN, 0.0, 2.0 * next_state["tiger"] - 1.0)
        return -0.5 * ((observation[:, 0] - mean) / self.sigma) ** 2

    def _leaf_value(self, state, depth, generator):
        return torch.zeros(state.batch_size[0])


def belief(p_left, num_particles=2000):
    left = round(p_left * num_particles)
    tiger = torch.cat([torch.zeros(left, dtype=torch.long), torch.ones(num_particles - left, dtype=torch.long)])
    return TensorDict({"state": TensorDict({"tiger": tiger}, [num_particles])}, [num_particles]).unsqueeze(0)


def test_model_has_continuous_observations():
    assert not GaussianTiger().has_discrete_observations


@pytest.mark.parametrize("p_left,expected", [(0.5, LISTEN), (0.99, OPEN_RIGHT), (0.01, OPEN_LEFT)])
def test_gaussian_tiger_actions(p_left, expected):
    model = GaussianTiger(seed=0)
    action, info = plan(model, belief(p_left), num_iterations=10, num_simulations=500,
                        generator=torch.Generator().manual_seed(0))
    assert action.item() == expected
    assert math.isfinite(info["root_value"].item())


@pytest.mark.parametrize("k,alpha", [(1.0, 0.5), (3.0, 0.25), (0.5, 1.0)])
def test_children_respect_the_widening_bound(k, alpha):
    model = GaussianTiger(seed=0)
    _, _, tree = plan(model, belief(0.5), num_iterations=6, num_simulations=400, widening_k=k,
                      widening_alpha=alpha, generator=torch.Generator().manual_seed(1), return_tree=True)
    m = tree.num_edges
    visits, children = tree.edge_visits[:m], tree.edge_num_children[:m]
    limit = torch.floor(k * visits**alpha).clamp(min=1)
    assert bool((children <= limit).all())
    assert bool((children[visits > 0] >= 1).all())  # every visited edge has a child (nothing terminates)
    # Children of an edge = nodes whose parent is that edge.
    n = tree.num_nodes
    per_edge = torch.bincount(tree.node_parent_edge[tree.num_roots : n], minlength=m)
    assert torch.equal(per_edge, children)


def test_widen_children_batch_counts():
    tree = empty_tree(1, 2, observation_base=1, observation_shape=(1,))
    reserve_edges(tree, 2)
    edges = add_edges(tree, torch.tensor([0, 0]), torch.tensor([0, 1]), torch.zeros(2, dtype=torch.float64))
    # 50 simulations on edge 0, 9 on edge 1, none earlier: max(1, floor(2 * m ** 0.5)) children.
    edge = torch.cat([edges[0].repeat(50), edges[1].repeat(9)])
    observation = torch.randn(59, 1)
    child, created = widen_children(tree, edge, observation, 1, eta=1.0, k=2.0, alpha=0.5,
                                    generator=torch.Generator().manual_seed(0))
    assert tree.edge_num_children[edges].tolist() == [14, 6]
    assert int(created.sum()) == 20 and bool((child >= 1).all())
    # Creators hold their own observation; joiners land on a child of their own edge.
    assert torch.equal(tree.node_observation[child[created]], observation[created])
    assert torch.equal(tree.node_parent_edge[child], edge)


def test_resampling_follows_the_child_observation_likelihood():
    # One child with observation +1 (heard "right"); arriving states: 300 left, 700 right.
    model = GaussianTiger(seed=0)
    num = 20_000
    tiger = (torch.arange(num) % 10 >= 3).long()
    state = TensorDict({"tiger": tiger}, [num])
    child = torch.zeros(num, dtype=torch.long)
    created = torch.zeros(num, dtype=torch.bool)
    created[0] = True
    observation = torch.ones(num, 1)
    source = resample_within_children(model, child, state, torch.full((num,), LISTEN), observation, created,
                                      torch.Generator().manual_seed(0))
    assert source[0] == 0  # the creator keeps its own state
    p_right = tiger[source[1:]].float().mean().item()
    # Posterior of "right" given o = +1: 0.7 e^0 / (0.7 e^0 + 0.3 e^-2).
    expected = 0.7 / (0.7 + 0.3 * math.exp(-2.0))
    assert abs(p_right - expected) < 5 * math.sqrt(expected * (1 - expected) / num)


def test_rollout_with_continuous_observations():
    from torchrl.envs import InitTracker, TransformedEnv

    from torchrl_voila.envs import POMDPEnv
    from torchrl_voila.planners import VOPPPlanner

    env = TransformedEnv(POMDPEnv(GaussianTiger(), batch_size=[2], seed=0), InitTracker())
    policy = VOPPPlanner(env.model, num_iterations=4, num_simulations=200, num_particles=300, seed=0)
    td = env.rollout(4, policy=policy)
    assert td["action"][:, 0].tolist() == [LISTEN, LISTEN]
    assert (td["tree_size"] > 1).all() and torch.isfinite(td["root_value"]).all()
