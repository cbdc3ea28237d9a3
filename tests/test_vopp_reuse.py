"""Tree reuse: the kept subtree is exactly the one under (action, observation), statistics
unchanged, depths shifted up by one; the rest is dropped; planning goes on from it."""
import pytest
import torch

from torchrl_voila.envs import make
from torchrl_voila.envs.problems import Tiger
from torchrl_voila.planners import VOPPPlanner, plan
from torchrl_voila.planners.vopp.reuse import child_under, extract_subtrees
from torchrl_voila.planners.vopp.tree import edge_segments, find_children
from test_vopp_planner import CoinChain, check_tree_invariants
from test_vopp_widening import GaussianTiger

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


def descendants(tree, root):
    """Node ids under ``root`` (root included), by walking parent links one node at a time."""
    n = tree.num_nodes
    parent = [-1] * n
    for node in range(tree.num_roots, n):
        parent[node] = int(tree.edge_node[int(tree.node_parent_edge[node])])
    kept = []
    for node in range(n):
        walk = node
        while walk != -1 and walk != root:
            walk = parent[walk]
        if walk == root:
            kept.append(node)
    return kept


def child_under_node(tree, model, node, action, observation):
    """The child (node, action, observation): the edge found by scanning the node's block,
    the child by its key in the tree's own lookup (dense table or hash)."""
    _, _, _, edges = edge_segments(tree, torch.tensor([node]))
    edge = [int(e) for e in edges if int(tree.edge_action[e]) == action]
    if not edge:
        return torch.tensor([-1])
    key = edge[0] * tree.observation_base + model._observation_key(observation).long()
    return find_children(tree, key)


def grown_tree(model, iterations=6, sims=300, seed=0):
    belief = model.initial_belief(1000, generator=torch.Generator().manual_seed(seed)).unsqueeze(0)
    _, _, tree = plan(model, belief, num_iterations=iterations, num_simulations=sims, return_tree=True,
                      generator=torch.Generator().manual_seed(seed))
    return belief, tree


@pytest.mark.parametrize("model_factory,action,observation", [
    (lambda: Tiger(seed=0), 0, torch.tensor([1])),
    (lambda: CoinChain(num_actions=3, declare_keys=False, key_offset=12345), 2, torch.tensor([0])),
    (lambda: GaussianTiger(seed=0), 0, None),
])
def test_kept_subtree_is_exactly_the_chosen_one(model_factory, action, observation):
    model = model_factory()
    _, tree = grown_tree(model)
    if observation is None:  # widening: ask for (near) the observation of the most visited child
        n = tree.num_nodes
        depth_one = (tree.node_depth[:n] == 1).nonzero().squeeze(1)
        best = depth_one[tree.node_visits[depth_one].argmax()]
        observation = tree.node_observation[best].unsqueeze(0) + 1e-4
    child = child_under(tree, model, torch.tensor([action]), observation)
    assert child.item() >= tree.num_roots
    old = descendants(tree, child.item())
    assert len(old) > 1
    sub = extract_subtrees(tree, child, eta=2.0)
    assert sub.num_nodes == len(old)
    old_t = torch.tensor(old)
    # Node statistics unchanged, depths one up, in the same order (the new root first).
    for name in ("node_visits", "node_value", "node_default_preference", "node_leaf_value_sum", "node_leaf_count"):
        torch.testing.assert_close(getattr(sub, name)[: len(old)][1:], getattr(tree, name)[old_t][1:])
    assert sub.node_value[0] == tree.node_value[child.item()]
    assert torch.equal(sub.node_depth[: len(old)], tree.node_depth[old_t] - 1)
    # The edges of the kept nodes, and only those, with their statistics.
    _, _, old_owner, old_edges = edge_segments(tree, old_t)
    _, _, new_owner, new_edges = edge_segments(sub, torch.arange(len(old)))
    assert sub.num_edges == old_edges.numel()
    assert torch.equal(old_owner, new_owner)
    for name in ("edge_action", "edge_visits", "edge_reward_sum", "edge_child_value_sum", "edge_preference",
                 "edge_num_children"):
        torch.testing.assert_close(getattr(sub, name)[new_edges], getattr(tree, name)[old_edges])
    # Parent links: the new parent of node i is the renumbered old parent.
    position = {node: i for i, node in enumerate(old)}
    for i, node in enumerate(old[1:], start=1):
        old_parent = int(tree.edge_node[int(tree.node_parent_edge[node])])
        assert int(sub.edge_node[int(sub.node_parent_edge[i])]) == position[old_parent]
    # Children lookups are rebuilt: a grandchild is found again from the new root.
    if not tree.widening:
        grandchild = child_under(sub, model, torch.tensor([action]), observation)
        deeper = [position.get(int(n), -1) for n in
                  child_under_node(tree, model, child.item(), action, observation).tolist()]
        assert grandchild.tolist() == deeper
    check_tree_invariants(sub)
    # Planning goes on from the kept tree and grows it.
    belief = model.initial_belief(500).unsqueeze(0)
    kept_nodes = sub.num_nodes
    _, info, grown = plan(model, belief, num_iterations=2, num_simulations=200, tree=sub, return_tree=True)
    assert grown.num_nodes > kept_nodes and info["num_iterations"].item() == 2
    check_tree_invariants(grown)


def test_rows_without_a_simulated_outcome_get_a_fresh_root():
    model = Tiger(seed=0)
    belief = model.initial_belief(200, task=model.sample_task(2))
    _, _, tree = plan(model, belief, num_iterations=4, num_simulations=200, return_tree=True)
    child = child_under(tree, model, torch.tensor([0, 0]), torch.tensor([0, 1]))
    sub = extract_subtrees(tree, torch.stack([child[0], torch.tensor(-1)]), eta=2.0)
    assert sub.num_roots == 2 and int(sub.node_num_edges[1]) == 0 and float(sub.node_visits[1]) == 0.0
    assert bool((sub.node_root[: sub.num_nodes][2:] == 0).all())  # every kept node belongs to row 0


def test_planner_reuses_its_tree_across_steps():
    env = make("tiger", seed=0)
    policy = VOPPPlanner(env.model, num_iterations=3, num_simulations=200, num_particles=500, reuse_tree=True)
    td = env.rollout(3, policy=policy)
    assert policy._reuse_tree is not None
    # With reuse, later calls start from a tree that is already several levels deep.
    assert td["search_depth"][1:].min() > td["search_depth"][0] or td["search_depth"][1:].max() >= 4
