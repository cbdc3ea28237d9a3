"""Vectorised progressive widening for continuous observations (paper Sec. III-A, [18]).

A continuous observation never repeats, so an action edge ``(b, a)`` may only get a new
observation child while it has fewer than ``k * N(b, a)**alpha`` of them; the other
simulations *join* an existing child. Batched over one search level:

* Per edge, with ``m`` simulations arriving, ``N`` earlier visits and ``C`` children, the
  children allowed after this level are ``max(1, floor(k (N + m)**alpha))``; that many minus
  ``C`` (at most ``m``) of its simulations (the first ones in simulation order, whose states
  are random draws) create children holding their own observation.
* The others pick an existing child of their edge with probability proportional to its visit
  count (POMCPOW, PFT-DPW), with one segment cdf and ``searchsorted`` for all of them.
* A child's belief is represented by the states that arrive at it in this level: each is
  weighted by the likelihood of the child's observation, ``model.observation_log_prob(s', a,
  o_child)``, and every simulation that goes on from the child continues from a state drawn
  from those weights (resampling within each child). A simulation that created its child is
  consistent with it and keeps its own state.

Children are keyed by ``edge * WIDENING_BASE + child index`` (creation order within the edge).
"""
from __future__ import annotations

import math

import torch

from torchrl_voila.planners.vopp.tree import VOPPTree, add_nodes, find_children, reserve_nodes

__all__ = ["widen_children", "resample_within_children", "group_relative_weights"]


def _rank_within(group: torch.Tensor, counts: torch.Tensor) -> torch.Tensor:
    """Position of each element among the elements of its group, in index order."""
    order = torch.argsort(group, stable=True)
    start = counts.cumsum(0) - counts
    rank = torch.empty_like(group)
    rank[order] = torch.arange(group.numel(), device=group.device) - start.index_select(0, group.index_select(0, order))
    return rank


def widen_children(
    tree: VOPPTree,
    edge: torch.Tensor,
    observation: torch.Tensor,
    depth: int,
    *,
    eta: float,
    k: float,
    alpha: float,
    generator: torch.Generator,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Assign each simulation (that took ``edge`` and saw ``observation``) an observation child.

    Returns ``(child, created)``: the child node per simulation (-1 where none could be given:
    the edge has no child and the tree is full) and whether the simulation created it.
    """
    device = edge.device
    num = edge.numel()
    edges, edge_of, arrivals = torch.unique(edge, return_inverse=True, return_counts=True)
    old_children = tree.edge_num_children.index_select(0, edges)
    visits = tree.edge_visits.index_select(0, edges)  # before this level's visits
    allowed = torch.floor(k * (visits + arrivals.to(visits.dtype)) ** alpha).long().clamp_(min=1)
    new_children = (allowed - old_children).clamp_(min=0).minimum(arrivals)
    rank = _rank_within(edge_of, arrivals)
    created = rank < new_children.index_select(0, edge_of)
    creators = created.nonzero().squeeze(1)
    granted = reserve_nodes(tree, creators.numel())
    if granted < creators.numel():  # tree full: the other would-be creators join instead
        created[creators[granted:]] = False
        creators = creators[:granted]
    child = torch.full((num,), -1, dtype=torch.long, device=device)
    if creators.numel():
        creator_edge = edge.index_select(0, creators)
        index = old_children.index_select(0, edge_of.index_select(0, creators)) + rank.index_select(0, creators)
        ids = add_nodes(tree, creator_edge, creator_edge * tree.observation_base + index, depth, eta)
        tree.node_observation[ids] = observation.index_select(0, creators).to(tree.node_observation.dtype)
        tree.edge_num_children.index_add_(0, creator_edge, torch.ones_like(creator_edge))
        child.index_copy_(0, creators, ids)
    joiners = (~created).nonzero().squeeze(1)
    if joiners.numel():
        child.index_copy_(0, joiners, _join_existing(tree, edges, edge_of.index_select(0, joiners), generator))
    return child, created


def _join_existing(tree: VOPPTree, edges: torch.Tensor, edge_of: torch.Tensor, generator) -> torch.Tensor:
    """An existing child of ``edges[edge_of[i]]`` per joiner, chosen with probability ∝ its visits."""
    device = edges.device
    num_children = tree.edge_num_children.index_select(0, edges)
    total = int(num_children.sum())
    if total == 0:
        return torch.full((edge_of.numel(),), -1, dtype=torch.long, device=device)
    segment_end = num_children.cumsum(0)
    segment_start = segment_end - num_children
    owner = torch.repeat_interleave(torch.arange(edges.numel(), device=device), num_children, output_size=total)
    index = torch.arange(total, device=device) - segment_start.index_select(0, owner)
    children = find_children(tree, edges.index_select(0, owner) * tree.observation_base + index)
    weight = tree.node_visits.index_select(0, children).clamp(min=1.0)  # a child created now counts once
    cumulative = weight.cumsum(0)
    cumulative0 = torch.cat([cumulative.new_zeros(1), cumulative])
    base = cumulative0.index_select(0, segment_start)
    mass = cumulative0.index_select(0, segment_end) - base
    u = torch.rand(edge_of.numel(), dtype=cumulative.dtype, device=device, generator=generator)
    target = base.index_select(0, edge_of) + u * mass.index_select(0, edge_of)
    position = torch.searchsorted(cumulative, target, right=True)
    position = torch.minimum(position, (segment_end - 1).index_select(0, edge_of))
    chosen = children.index_select(0, position.clamp(min=0))
    # Edges without any child (tree full) have none to join.
    return torch.where(num_children.index_select(0, edge_of) > 0, chosen, -1)


def group_relative_weights(log_weight: torch.Tensor, group: torch.Tensor, num_groups: int,
                           temperature: float = 1.0) -> torch.Tensor:
    """``exp(t * log_weight - max of its group)``: importance weights raised to the power
    ``t = temperature`` (``VOPPConfig.widening_temperature``), each group's largest 1.

    NaN log-weights count as ``-inf``; a group where every weight vanishes gets equal weights
    (no state explains the observation: fall back to uniform rather than divide by zero).

    Examples:
        >>> group_relative_weights(torch.tensor([0.0, -1.0, -math.inf, -math.inf]), torch.tensor([0, 0, 1, 1]), 2)
        tensor([1.0000, 0.3679, 1.0000, 1.0000])
    """
    if temperature != 1.0:
        log_weight = log_weight * temperature
    log_weight = torch.nan_to_num(log_weight, nan=-math.inf)
    top = torch.full((num_groups,), -math.inf, dtype=log_weight.dtype, device=log_weight.device)
    top = top.scatter_reduce_(0, group, log_weight, "amax", include_self=True)
    degenerate = ~torch.isfinite(top)
    top = top.masked_fill_(degenerate, 0.0)
    weight = torch.exp(log_weight - top.index_select(0, group))
    return torch.where(degenerate.index_select(0, group), 1.0, weight)


def resample_within_children(
    model,
    child: torch.Tensor,
    next_state,
    action: torch.Tensor,
    child_observation: torch.Tensor,
    created: torch.Tensor,
    generator: torch.Generator,
    temperature: float = 1.0,
) -> torch.Tensor:
    """Per simulation, the row of ``next_state`` it continues from at its child.

    The states that arrived at a child are weighted by ``p(o_child | s', a) ** temperature``
    and resampled within the child; a creator keeps its own state. Rows whose child's weights
    all vanish are resampled uniformly. Returns ``int64`` row indices.

    ``temperature < 1`` flattens the weights (``VOPPConfig.widening_temperature``): with a
    sharp sensor a child's few arrivals are otherwise resampled onto the one nearest to its
    observation, so its subtree plans for a single state.
    """
    device = child.device
    num = child.numel()
    log_weight = model._observation_log_prob(next_state, action, child_observation).to(torch.float64)
    nodes, group = torch.unique(child, return_inverse=True)
    num_groups = nodes.numel()
    weight = group_relative_weights(log_weight, group, num_groups, temperature)
    order = torch.argsort(group, stable=True)
    sorted_weight = weight.index_select(0, order)
    counts = torch.bincount(group, minlength=num_groups)
    segment_end = counts.cumsum(0)
    segment_start = segment_end - counts
    cumulative = sorted_weight.cumsum(0)
    cumulative0 = torch.cat([cumulative.new_zeros(1), cumulative])
    base = cumulative0.index_select(0, segment_start)
    mass = cumulative0.index_select(0, segment_end) - base
    u = torch.rand(num, dtype=cumulative.dtype, device=device, generator=generator)
    target = base.index_select(0, group) + u * mass.index_select(0, group)
    position = torch.searchsorted(cumulative, target, right=True)
    position = torch.minimum(torch.maximum(position, segment_start.index_select(0, group)),
                             (segment_end - 1).index_select(0, group))
    source = order.index_select(0, position)
    return torch.where(created, torch.arange(num, device=device), source)
