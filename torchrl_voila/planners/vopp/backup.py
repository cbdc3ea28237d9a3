"""Vectorised preference backup (paper Sec. III-A, eqs. 3-5; PORPP's reference-policy update).

Deepest depth first, every touched node of one depth at once:

* ``Q(b, a) = R_sum(b, a) / N(b, a) + gamma * sum_o N(b, a, o) / N(b, a) * V(b, a, o)``; terminal
  outcomes count in ``N(b, a)`` and add no future value.
* ``Psi(b, a) <- Psi(b, a) - V_old(b) + Q(b, a)`` for every action with ``N(b, a) > 0``. Since
  ``Psi - V = (1/eta) log pi``, this is ``pi_new(a|b) ∝ pi_old(a|b) exp(eta Q(b, a))``: mirror
  descent with the previous policy as PORPP's reference policy.
* ``V(b) = (1/eta) logsumexp(eta Psi(b, :))`` (eq. 3) over the node's edges and its
  ``|A| - degree`` unvisited actions, which share ``Psi_default(b)``.

Decisions (see also :mod:`~torchrl_voila.planners.vopp.planner`):

* Only the nodes that a simulation reached in this iteration are backed up (their subtree is
  the only one whose statistics changed); re-applying the update elsewhere would only sharpen
  policies without new information, at a cost proportional to the whole tree.
* Initial preference: ``Psi(b, a) = h(b) + (1/eta) log(1/|A|)`` for every action, so that
  ``V = h`` for a node that has just been given a value and the policy is uniform. For a node
  first reached at the depth limit, ``h`` is the mean leaf value of the simulations that stopped
  there (recomputed while the node stays a leaf). For a node expanded in the iteration that
  created it (no leaf value), ``h`` is chosen at its first backup as the eta-soft mean
  ``(1/eta) log mean_a exp(eta Q(b, a))`` of its visited actions: unvisited actions are then
  valued like the visited ones, neither optimistically nor pessimistically. ``h`` is frozen
  once the node has a visited action: it is the value assumed for its unvisited actions.
* ``sum_o N(b, a, o) V(b, a, o)`` is kept per edge and updated by differences
  (``node_contribution``), so a backup never walks an edge's children.
"""
from __future__ import annotations

import math

import torch

from torchrl_voila.planners.vopp.belief_leaf import commit_values
from torchrl_voila.planners.vopp.tree import VOPPTree, edge_segments

__all__ = ["LEAF_BOUNDS", "VALUE_BACKUPS", "backup_nodes", "backup_tree"]


def _segment_max(values: torch.Tensor, owner: torch.Tensor, num_segments: int) -> torch.Tensor:
    out = torch.full((num_segments,), -math.inf, dtype=values.dtype, device=values.device)
    return out.scatter_reduce_(0, owner, values, "amax", include_self=True)


def _segment_sum(values: torch.Tensor, owner: torch.Tensor, num_segments: int) -> torch.Tensor:
    return torch.zeros(num_segments, dtype=values.dtype, device=values.device).index_add_(0, owner, values)


#: ``VOPPConfig.value_backup`` values: what a node passes up to its parent edge's ``Q``.
VALUE_BACKUPS = ("soft", "mean", "policy")
#: ``VOPPConfig.leaf_bound`` values: what the problem's leaf value is known to be.
LEAF_BOUNDS = ("none", "upper", "lower")


def backup_nodes(tree: VOPPTree, nodes: torch.Tensor, *, eta: float, discount: float,
                 value_backup: str = "soft", leaf_bound: str = "none", belief_leaf: bool = False,
                 belief_leaf_shrink: float = 0.0) -> torch.Tensor:
    """Back up the distinct ``nodes`` (their children's values must be current).

    Returns the value each node passes up to its parent: ``V(b)`` (eq. 3, ``"soft"``) or the
    visit-weighted mean ``sum_a N(b, a) Q(b, a) / sum_a N(b, a)`` of its actions
    (``"mean"``: the return of the simulated policy, free of the optimism that a soft
    maximum over few-sample estimates adds at every level), or ``"policy"``, the new
    policy's expectation ``sum_a pi(a|b) Q(b, a)`` over the visited actions.

    ``leaf_bound="upper"`` (the leaf value never underestimates a state's value, e.g. a
    full-information value such as Navigation's) caps what a node passes up at the mean leaf
    value of every simulation that arrived at it, ``h(b)`` (``node_bound_sum / N(b)``): an
    estimate of an upper bound on ``V(b)`` from all of the node's samples, where the backed-up
    value rests on the few samples of each action and a (soft) maximum over them is biased
    upwards. ``"lower"`` (the leaf is the value of a policy that can always be followed, e.g.
    RockSample's walk east and exit) raises it to at least ``h(b)``. The node's own ``V`` and
    preferences are not changed.

    ``belief_leaf`` (:mod:`~torchrl_voila.planners.vopp.belief_leaf`): a leaf node that
    simulations arrived at is valued by its commitment value ``C(b) = max_k mean V_k`` instead
    of the mean leaf value of the simulations that stopped there, and what any node passes up
    is raised to at least ``C(b)`` (after ``leaf_bound``); ``belief_leaf_shrink`` is
    :func:`~torchrl_voila.planners.vopp.belief_leaf.commit_values`'s ``shrink``.
    """
    num = nodes.numel()
    num_actions = tree.num_actions
    log_uniform = -math.log(num_actions) / eta
    degree, _, owner, edges = edge_segments(tree, nodes)
    node_value = tree.node_value.index_select(0, nodes)
    ready = tree.node_value_ready.index_select(0, nodes)
    default = tree.node_default_preference.index_select(0, nodes)

    # Leaves (no visited action): V is the mean leaf value while the node stays a leaf.
    leaf_count = tree.node_leaf_count.index_select(0, nodes)
    has_leaf = leaf_count > 0
    leaf_mean = tree.node_leaf_value_sum.index_select(0, nodes) / leaf_count.clamp(min=1)
    if belief_leaf:
        commit, known = commit_values(tree, nodes, belief_leaf_shrink)
        leaf_mean = torch.where(known, commit, leaf_mean)
    leaf_value = torch.where(has_leaf, leaf_mean, node_value)

    if edges.numel() == 0:  # only leaves
        tree.node_value.index_copy_(0, nodes, leaf_value)
        tree.node_default_preference.index_copy_(0, nodes, leaf_value + log_uniform)
        tree.node_value_ready.index_copy_(0, nodes, ready | has_leaf)
        return _raise_to_commit(leaf_value, commit, known) if belief_leaf else leaf_value

    visits = tree.edge_visits.index_select(0, edges)
    visited = visits > 0
    q = (tree.edge_reward_sum.index_select(0, edges) + discount * tree.edge_child_value_sum.index_select(0, edges))
    q = q / visits.clamp(min=1)
    num_visited = _segment_sum(visited.to(q.dtype), owner, num)
    internal = num_visited > 0

    initialise = internal & ~ready
    old_value = node_value
    if bool(initialise.any()):
        # First value of a node expanded in the iteration that created it (roots; every node
        # without single expansion): the eta-soft mean of its visited actions' Q.
        eta_q = (eta * q).masked_fill_(~visited, -math.inf)
        q_max = _segment_max(eta_q, owner, num).masked_fill_(~internal, 0.0)
        q_sum = _segment_sum(torch.exp(eta_q - q_max.index_select(0, owner)), owner, num)
        soft_mean = (q_max + torch.log(q_sum.clamp(min=1e-300) / num_visited.clamp(min=1))) / eta
        old_value = torch.where(initialise, soft_mean, node_value)
        default = torch.where(initialise, soft_mean + log_uniform, default)
    default = torch.where(internal, default, leaf_value + log_uniform)

    preference = tree.edge_preference.index_select(0, edges)
    refresh = (initialise | ~internal).index_select(0, owner)  # edges still at the initial preference
    preference = torch.where(refresh, default.index_select(0, owner), preference)
    preference = preference + (q - old_value.index_select(0, owner)).mul_(visited)

    # eq. (3): V = (1/eta) logsumexp over the edges and the |A| - degree unvisited actions
    # (log 0 = -inf drops the term of a node without any).
    eta_default = torch.log((num_actions - degree).to(q.dtype)) + eta * default
    eta_preference = eta * preference
    top = torch.maximum(_segment_max(eta_preference, owner, num), eta_default)
    total = _segment_sum(torch.exp(eta_preference - top.index_select(0, owner)), owner, num)
    total = total + torch.exp(eta_default - top)
    value = torch.where(internal, (top + torch.log(total)) / eta, leaf_value)

    tree.edge_preference.index_copy_(0, edges, preference)
    tree.node_value.index_copy_(0, nodes, value)
    tree.node_default_preference.index_copy_(0, nodes, default)
    tree.node_value_ready.index_copy_(0, nodes, ready | internal | has_leaf)
    if value_backup == "soft":
        passed_up = value
    else:
        if value_backup == "mean":
            weight = visits
        else:  # "policy": the new policy's expectation of Q over the visited actions
            weight = torch.exp(eta_preference - top.index_select(0, owner)).mul_(visited)
        total = _segment_sum(weight * q, owner, num) / _segment_sum(weight, owner, num).clamp(min=1e-300)
        passed_up = torch.where(internal, total, leaf_value)
    passed_up = _apply_leaf_bound(tree, nodes, passed_up, leaf_bound)
    return _raise_to_commit(passed_up, commit, known) if belief_leaf else passed_up


def _raise_to_commit(passed_up: torch.Tensor, commit: torch.Tensor, known: torch.Tensor) -> torch.Tensor:
    # Committing now is a followable policy: a node is worth at least its commitment value.
    return torch.where(known, torch.maximum(passed_up, commit), passed_up)


def _apply_leaf_bound(tree: VOPPTree, nodes: torch.Tensor, passed_up: torch.Tensor, leaf_bound: str):
    if leaf_bound == "none":
        return passed_up
    arrivals = tree.node_visits.index_select(0, nodes)
    bound = tree.node_bound_sum.index_select(0, nodes) / arrivals.clamp(min=1)
    clipped = torch.minimum(passed_up, bound) if leaf_bound == "upper" else torch.maximum(passed_up, bound)
    return torch.where(arrivals > 0, clipped, passed_up)  # roots: nothing arrives, nothing to clip


def backup_tree(tree: VOPPTree, touched: list[torch.Tensor], *, eta: float, discount: float,
                value_backup: str = "soft", leaf_bound: str = "none", belief_leaf: bool = False,
                belief_leaf_shrink: float = 0.0) -> None:
    """Back up ``touched[d]`` (distinct nodes of depth ``d``) from the deepest depth to the roots.

    After a node's value changes, its parent edge's ``sum_o N V`` moves by the difference of
    the node's ``N * V``, so the next (shallower) depth sees current children values.

    Examples:
        >>> from torchrl_voila.planners.vopp.tree import add_edges, add_nodes, empty_tree, reserve_edges, reserve_nodes
        >>> tree = empty_tree(1, 1, observation_base=1)          # one root, one action
        >>> _ = reserve_edges(tree, 1)
        >>> edge = add_edges(tree, torch.tensor([0]), torch.tensor([0]), torch.zeros(1, dtype=torch.float64))
        >>> _ = reserve_nodes(tree, 1)
        >>> child = add_nodes(tree, edge, edge * 1 + 0, depth=1, eta=1.0)
        >>> tree.edge_visits[edge] = 1.0; tree.edge_reward_sum[edge] = 1.0      # one step, reward 1
        >>> tree.node_visits[child] = 1.0
        >>> tree.node_leaf_value_sum[child] = 2.0; tree.node_leaf_count[child] = 1.0  # leaf value 2
        >>> backup_tree(tree, [torch.tensor([0]), child], eta=1.0, discount=0.5)
        >>> tree.node_value[:2].tolist()                          # V(child) = 2, V(root) = 1 + 0.5 * 2
        [2.0, 2.0]
    """
    for depth in range(len(touched) - 1, -1, -1):
        nodes = touched[depth]
        if nodes.numel() == 0:
            continue
        passed_up = backup_nodes(tree, nodes, eta=eta, discount=discount, value_backup=value_backup,
                                 leaf_bound=leaf_bound, belief_leaf=belief_leaf,
                                 belief_leaf_shrink=belief_leaf_shrink)
        if depth > 0:
            contribution = tree.node_visits.index_select(0, nodes) * passed_up
            delta = contribution - tree.node_contribution.index_select(0, nodes)
            tree.edge_child_value_sum.index_add_(0, tree.node_parent_edge.index_select(0, nodes), delta)
            tree.node_contribution.index_copy_(0, nodes, contribution)
