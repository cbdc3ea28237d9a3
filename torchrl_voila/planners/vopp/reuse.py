"""Tree reuse: the next planning call starts from the subtree the real step went into.

After the executed action ``a`` and the received observation ``o``, the belief node
``tau(root, a, o)`` of the last search is, in distribution, the new root: its simulations
came from the old belief pushed through ``a`` and kept where they saw ``o``, which is what the
particle filter does to the belief. So the subtree under it is kept with its visits, rewards,
values and preferences unchanged and its depths shifted up by one; the rest is dropped.

* :func:`child_under` finds, per root, the child ``(root, a, o)``: by its observation key, or
  (progressive widening) the widened child whose observation is nearest to ``o``; -1 where
  the search never simulated that outcome.
* :func:`extract_subtrees` builds the new tree: roots first (row ``b``'s new root is node
  ``b``; a row without a child gets a fresh root), the other kept nodes in their old order
  (parents still before children), edges renumbered, edge blocks and the children table
  rebuilt. One loop over depths (not nodes) marks the descendants.
"""
from __future__ import annotations

import math

import torch

from torchrl_voila.planners.vopp.keys import EMPTY, empty_table, insert_or_grow
from torchrl_voila.planners.vopp.search import root_edges
from torchrl_voila.planners.vopp.tree import (
    _EDGE_FIELDS,
    _NODE_FIELDS,
    NO_EDGE,
    VOPPTree,
    find_children,
)

__all__ = ["child_under", "extract_subtrees"]


def child_under(tree: VOPPTree, model, action: torch.Tensor, observation: torch.Tensor) -> torch.Tensor:
    """Per root ``b``, the node ``tau(b, action[b], observation[b])`` of ``tree`` (-1: none).

    Discrete observations look the child up by its key; with progressive widening the
    child of the edge whose stored observation is nearest (Euclidean) to ``observation[b]``.
    """
    edge = root_edges(tree, torch.arange(tree.num_roots, device=action.device), action.long())
    found = edge >= 0
    child = torch.full_like(edge, -1)
    if not bool(found.any()):
        return child
    rows = found.nonzero().squeeze(1)
    edge, observation = edge.index_select(0, rows), observation.index_select(0, rows)
    if not tree.widening:
        keys = edge * tree.observation_base + model._observation_key(observation).long()
        child.index_copy_(0, rows, find_children(tree, keys))
        return child
    count = tree.edge_num_children.index_select(0, edge)
    total = int(count.sum())
    if total == 0:
        return child
    owner = torch.repeat_interleave(torch.arange(edge.numel(), device=edge.device), count, output_size=total)
    start = count.cumsum(0) - count
    index = torch.arange(total, device=edge.device) - start.index_select(0, owner)
    candidates = find_children(tree, edge.index_select(0, owner) * tree.observation_base + index)
    stored = tree.node_observation.index_select(0, candidates).reshape(total, -1).double()
    wanted = observation.reshape(edge.numel(), -1).double().index_select(0, owner)
    distance = (stored - wanted).square().sum(1)
    best = torch.full((edge.numel(),), math.inf, dtype=distance.dtype, device=edge.device)
    best = best.scatter_reduce_(0, owner, distance, "amin", include_self=True)
    position = torch.arange(total, device=edge.device)
    first = torch.full((edge.numel(),), total, dtype=torch.long, device=edge.device)
    first = first.scatter_reduce_(0, owner, torch.where(distance == best.index_select(0, owner), position, total),
                                  "amin", include_self=True)
    nearest = candidates.index_select(0, first.clamp(max=total - 1))
    child.index_copy_(0, rows, torch.where(count > 0, nearest, -1))
    return child


def extract_subtrees(tree: VOPPTree, new_roots: torch.Tensor, *, eta: float) -> VOPPTree:
    """A tree whose root ``b`` is ``new_roots[b]`` of ``tree`` (or a fresh root where -1).

    Kept nodes and edges keep every statistic; depths move up by one level (the new roots
    sit at depth 0). ``eta`` gives a fresh root its uniform preference.

    Examples:
        >>> from torchrl_voila.planners.vopp import plan
        >>> from torchrl_voila.envs.problems import Tiger
        >>> model = Tiger(seed=0)
        >>> _, _, tree = plan(model, model.initial_belief(500), num_iterations=4, num_simulations=200,
        ...                   return_tree=True)
        >>> child = child_under(tree, model, torch.tensor([0]), torch.tensor([1]))   # listened, heard right
        >>> sub = extract_subtrees(tree, child, eta=2.0)
        >>> sub.num_roots, int(sub.node_depth[0]), bool(sub.node_value[0] == tree.node_value[child[0]])
        (1, 0, True)
    """
    device = new_roots.device
    num_roots, num_actions = tree.num_roots, tree.num_actions
    if new_roots.shape != (num_roots,):
        raise ValueError(f"new_roots must hold one node per root ({num_roots}), got shape {tuple(new_roots.shape)}")
    num_nodes, num_edges = tree.num_nodes, tree.num_edges
    depth = tree.node_depth[:num_nodes]
    parent_edge = tree.node_parent_edge[:num_nodes]
    parent_node = torch.where(parent_edge >= 0, tree.edge_node.index_select(0, parent_edge.clamp(min=0)), -1)

    # owner[n] = the row whose new root n descends from (-1: dropped).
    owner = torch.full((num_nodes,), -1, dtype=torch.long, device=device)
    valid = new_roots >= 0
    rows = valid.nonzero().squeeze(1)
    owner.index_copy_(0, new_roots.index_select(0, rows), rows)
    if rows.numel():
        order = torch.argsort(depth, stable=True)
        sorted_depth = depth.index_select(0, order)
        low = int(depth.index_select(0, new_roots.index_select(0, rows)).min())
        for level in range(low + 1, int(sorted_depth[-1]) + 1):  # a loop over depths, not nodes
            span = torch.searchsorted(sorted_depth, torch.tensor([level, level + 1], device=device))
            nodes = order[int(span[0]) : int(span[1])]
            inherited = owner.index_select(0, parent_node.index_select(0, nodes))
            owner.index_copy_(0, nodes, torch.maximum(owner.index_select(0, nodes), inherited))
    is_new_root = torch.zeros(num_nodes, dtype=torch.bool, device=device)
    is_new_root[new_roots.index_select(0, rows)] = True
    others = ((owner >= 0) & ~is_new_root).nonzero().squeeze(1)  # in creation order
    count = num_roots + others.numel()

    new_id = torch.full((num_nodes,), -1, dtype=torch.long, device=device)
    new_id.index_copy_(0, new_roots.index_select(0, rows), rows)
    new_id.index_copy_(0, others, torch.arange(num_roots, count, device=device))
    # Old id of every new node; a fresh root borrows node 0's row and is reset below.
    source = torch.cat([torch.where(valid, new_roots, 0), others])
    fresh = torch.cat([~valid, torch.zeros(others.numel(), dtype=torch.bool, device=device)])

    kept_edges = (owner.index_select(0, tree.edge_node[:num_edges]) >= 0).nonzero().squeeze(1)
    num_kept = kept_edges.numel()
    new_edge = torch.full((num_edges,), -1, dtype=torch.long, device=device)
    new_edge.index_copy_(0, kept_edges, torch.arange(num_kept, device=device))

    node_capacity = min(max(2 * count, 1024), tree.max_nodes)
    edge_capacity = min(max(2 * num_kept, 1024), tree.max_edges)
    fields = {}
    for name in _NODE_FIELDS:
        old = getattr(tree, name)
        out = torch.zeros(node_capacity, *old.shape[1:], dtype=old.dtype, device=device)
        out[:count] = old.index_select(0, source)
        fields[name] = out
    for name in _EDGE_FIELDS:
        old = getattr(tree, name)
        out = torch.zeros(edge_capacity, *old.shape[1:], dtype=old.dtype, device=device)
        out[:num_kept] = old.index_select(0, kept_edges)
        fields[name] = out

    # Fresh roots: the state of empty_tree's roots.
    fresh_rows = fresh[:num_roots].nonzero().squeeze(1)
    for name in ("node_visits", "node_value", "node_leaf_value_sum", "node_leaf_count", "node_contribution",
                 "node_bound_sum"):
        fields[name][fresh_rows] = 0
    fields["node_value_ready"][fresh_rows] = False
    fields["node_default_preference"][fresh_rows] = -math.log(num_actions) / eta

    # Re-link: parents, depths, roots, edge owners, children.
    parents = fields["node_parent_edge"][:count]
    fields["node_parent_edge"][:count] = torch.where(parents >= 0, new_edge.index_select(0, parents.clamp(min=0)), NO_EDGE)
    fields["node_parent_edge"][:num_roots] = NO_EDGE
    fields["node_depth"][:count] = (fields["node_depth"][:count] - 1).clamp(min=0)
    fields["node_depth"][:num_roots] = 0
    fields["node_root"][:count] = torch.cat([torch.arange(num_roots, device=device), owner.index_select(0, others)])
    fields["node_contribution"][:num_roots] = 0  # a root has no parent edge to contribute to
    edge_node = new_id.index_select(0, fields["edge_node"][:num_kept])
    fields["edge_node"][:num_kept] = edge_node
    if tree.dense_children:
        table = fields["edge_children"][:num_kept]
        renumbered = new_id.index_select(0, (table - 1).clamp(min=0).reshape(-1)).view_as(table) + 1
        fields["edge_children"][:num_kept] = torch.where(table > 0, renumbered, 0)

    # Edge blocks, written compactly: the edges of a node sorted by action.
    degree = torch.bincount(edge_node, minlength=count)
    slot_edge = torch.argsort(edge_node * num_actions + fields["edge_action"][:num_kept])
    fields["node_num_edges"][:count] = degree
    fields["node_edge_start"][:count] = degree.cumsum(0) - degree
    slots = torch.zeros(2 * edge_capacity, dtype=torch.long, device=device)
    slots[:num_kept] = slot_edge

    children = empty_table(1, device=device)
    if not tree.dense_children:
        # Each kept child's key edge * K + obs, with its parent edge renumbered.
        table = tree.children
        used = table.slot_keys != EMPTY
        node_key = torch.full((num_nodes,), -1, dtype=torch.long, device=device)
        node_key.index_copy_(0, table.slot_values[used], table.slot_keys[used])
        old_children = others
        base = tree.observation_base
        observation = node_key.index_select(0, old_children) - parent_edge.index_select(0, old_children) * base
        keys = fields["node_parent_edge"][num_roots:count] * base + observation
        children = insert_or_grow(empty_table(max(2 * others.numel(), 1), device=device), keys,
                                  torch.arange(num_roots, count, device=device), num_items=0)

    counters = tree.counters.clone()
    counters[:3] = torch.tensor([count, num_kept, num_kept])
    return VOPPTree(**fields, slot_edge=slots, children=children, counters=counters, batch_size=[])
