"""A belief-level leaf: a node is worth the best commitment option on its belief.

A model may declare ``K`` commitment options (``POMDPModel.num_leaf_options``) with per-state
values ``V_k(s)`` (``model._leaf_option_values``): policies the agent can follow without
further information, such as FloorPositioning's "walk to the east end of my floor". A belief
``b`` that must commit now is worth ``C(b) = max_k E_b[V_k(s)]``, the value of a followable
policy, where a full-information leaf averages ``max_k V_k(s)``-like values: a belief split
between two floors is worth little under ``C`` (each option is a gamble) and a lot under the
full-information leaf. With ``VOPPConfig.belief_leaf`` the backup values a node without a
visited action by ``C(b)`` instead of the mean leaf value of the simulations that stopped
there, and raises what an internal node passes up to at least ``C(b)`` (committing is always
possible), so the search sees the value of the observations that tell the options apart.

The belief of a node is represented by the simulations that arrive at it, batched per level
(no loop over nodes):

* discrete observations: the states arriving at a child share its observation, so they are
  samples of its belief: their option values are summed into ``node_option_sum``;
* progressive widening: a child stands for one observation ``o_c`` and its own arrivals are a
  random share of its edge's (children are joined by visit counts, not by observation), so
  the child's belief is estimated from *all* states that reached its edge in this level,
  weighted by ``p(o_c | s', a)`` (self-normalised importance sampling over pairs (child,
  edge-mate), as in the particle filter; at most :data:`MAX_EDGE_MATES` of them), and added
  times the child's arrivals.

``C(b) = max_k node_option_sum[b, k] / node_visits[b]``: a visit-weighted mean of the levels'
estimates.
"""
from __future__ import annotations

import torch

from torchrl_voila.planners.vopp.tree import VOPPTree
from torchrl_voila.planners.vopp.widening import group_relative_weights

__all__ = ["MAX_EDGE_MATES", "add_option_values", "commit_values"]


def _option_values(model, state, dtype) -> torch.Tensor:
    return model._leaf_option_values(state).to(dtype)


def commit_values(tree: VOPPTree, nodes: torch.Tensor, shrink: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """``(C, known)`` for ``nodes``: ``C(b) = max_k node_option_sum[b, k] / node_visits[b]``
    and whether a simulation ever arrived at ``b`` (roots: never; ``C`` is 0 there).

    ``shrink = n0 > 0`` corrects the upward bias of a maximum over few-sample means: each
    option's mean ``m_k`` is shrunk towards the mean over the options ``m`` with weight
    ``n / (n + n0)`` (``n = node_visits[b]``, the arrivals the estimates rest on), so
    ``C(b) = m + n / (n + n0) * (max_k m_k - m)``: a node that few simulations reached is
    valued as if its options were still indistinguishable, a well-sampled one by ``max_k m_k``.

    Examples:
        >>> from torchrl_voila.planners.vopp.tree import empty_tree
        >>> tree = empty_tree(2, 3, observation_base=1, num_leaf_options=2)
        >>> tree.node_visits[1] = 4.0
        >>> tree.node_option_sum[1] = torch.tensor([-2.0, 6.0], dtype=torch.float64)
        >>> commit_values(tree, torch.tensor([0, 1]))
        (tensor([0.0000, 1.5000], dtype=torch.float64), tensor([False,  True]))
        >>> commit_values(tree, torch.tensor([1]), shrink=4.0)[0]  # 0.5 + 4 / 8 * (1.5 - 0.5)
        tensor([1.], dtype=torch.float64)
    """
    visits = tree.node_visits.index_select(0, nodes)
    sums = tree.node_option_sum.index_select(0, nodes)
    best = sums.amax(-1)
    if shrink > 0:
        average = sums.mean(-1)
        best = average + visits / (visits + shrink) * (best - average)
    known = visits > 0
    return torch.where(known, best / visits.clamp(min=1), 0.0), known


#: Edge-mates (simulations of the same edge in the same level) that value a widened child.
MAX_EDGE_MATES = 32


def add_option_values(tree: VOPPTree, model, sim_child: torch.Tensor, next_state, *, edge=None, action=None,
                      max_edge_mates: int = MAX_EDGE_MATES, temperature: float = 1.0) -> None:
    """Add this level's belief estimates of the option values at the children ``sim_child``.

    ``sim_child[i]`` is the child that simulation ``i`` arrived at, with state ``next_state[i]``
    (flat). Under progressive widening ``edge[i]`` and ``action[i]`` are the edge and action it
    took; each touched child is then valued on all states of its edge, weighted by the
    likelihood of the child's observation (see the module docstring), or on its first
    ``max_edge_mates`` of them; ``temperature`` raises the likelihood to that power
    (``VOPPConfig.widening_temperature``).
    """
    if sim_child.numel() == 0:
        return
    dtype = tree.node_option_sum.dtype
    values = _option_values(model, next_state, dtype)  # [n, K]
    if not tree.widening:
        tree.node_option_sum.index_add_(0, sim_child, values)
        return
    device = sim_child.device
    children, arrivals = torch.unique(sim_child, return_counts=True)
    # Group the simulations by edge; each child pairs with every simulation of its edge.
    edges, sim_group, edge_count = torch.unique(edge, return_inverse=True, return_counts=True)
    order = torch.argsort(sim_group, stable=True)
    edge_start = edge_count.cumsum(0) - edge_count
    child_group = torch.searchsorted(edges, tree.node_parent_edge.index_select(0, children))
    # The first `max_edge_mates` simulations of an edge (random draws of its outcome) value
    # each of its children: the pairs, hence the likelihood evaluations, grow with the
    # children, not with their product with the simulations.
    pairs_per_child = edge_count.clamp(max=max_edge_mates).index_select(0, child_group)
    total = int(pairs_per_child.sum())
    pair_child = torch.repeat_interleave(torch.arange(children.numel(), device=device), pairs_per_child,
                                         output_size=total)
    pair_start = pairs_per_child.cumsum(0) - pairs_per_child
    local = torch.arange(total, device=device) - pair_start.index_select(0, pair_child)
    pair_sim = order.index_select(0, edge_start.index_select(0, child_group).index_select(0, pair_child) + local)
    from torchrl_voila.planners.vopp.search import take_rows  # search imports this module

    pair_state = take_rows(next_state, pair_sim)
    observation = tree.node_observation.index_select(0, children.index_select(0, pair_child))
    log_weight = model._observation_log_prob(pair_state, action.index_select(0, pair_sim), observation).to(dtype)
    num = children.numel()
    weight = group_relative_weights(log_weight, pair_child, num, temperature)
    weighted = torch.zeros(num, values.shape[1], dtype=dtype, device=device)
    weighted.index_add_(0, pair_child, weight.unsqueeze(1) * values.index_select(0, pair_sim))
    mass = torch.zeros(num, dtype=dtype, device=device).index_add_(0, pair_child, weight)
    estimate = weighted / mass.unsqueeze(1)
    tree.node_option_sum.index_add_(0, children, estimate * arrivals.to(dtype).unsqueeze(1))
