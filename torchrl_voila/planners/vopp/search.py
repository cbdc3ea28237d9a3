"""Vectorised forward search: all simulations of one iteration advance one level at a time.

One level for every live simulation at once (paper Sec. III-A, "vectorized forward search"):

1. sample an action from its node's policy ``softmax(eta * Psi(b, :))`` (eq. 5)
   (:func:`sample_actions`); actions without an edge get one (sort/unique of the new
   ``(node, action)`` keys);
2. one batched model step over the live simulations;
3. find-or-insert the observation children by the key ``edge * K + observation_key`` (or
   progressive widening, :mod:`~torchrl_voila.planners.vopp.widening`), count ``N(b, a)``,
   the rewards and ``N(b, a, o)``;
4. drop the simulations that terminated (their outcome counts in ``N(b, a)`` with no
   future) and, with single expansion, those that created their node (valued by
   ``model.leaf_value`` there).

At the depth limit the survivors add ``model.leaf_value`` of their state to their node. A
simulation that needs a new edge or node when the tree is full stops where it stands and adds
its leaf value there instead (its unfinished step is not counted). A search can also be cut at
a level boundary by a wall-clock ``deadline``, when the next level (timed as the last one)
would end past it; the simulations stop like at the depth limit.

Nodes of one depth are only ever visited at that level of an iteration, so the edges created
at a node in one iteration are all created in one batch: no lookup of edges is needed (a
sampled visited edge is read from the node's block, a sampled unvisited action is new).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import torch
from tensordict import TensorDictBase

from torchrl_voila.envs.validation import POMDPInputError
from torchrl_voila.planners.vopp import sorting
from torchrl_voila.planners.vopp.belief_leaf import add_option_values
from torchrl_voila.planners.vopp.tree import (
    VOPPTree,
    add_edges,
    add_nodes,
    edge_segments,
    find_children,
    reserve_edges,
    reserve_nodes,
)
from torchrl_voila.planners.vopp.widening import resample_within_children, widen_children

__all__ = ["SearchRecord", "allocate_root_actions", "root_edge_table", "root_edges", "root_policy", "sample_actions", "simulate",
           "take_rows"]


@dataclass
class SearchRecord:
    """What one forward search touched, for the backup and the diagnostics.

    ``touched[d]`` holds the distinct nodes of depth ``d`` that simulations stood on (roots
    first); ``num_steps[b]`` counts the model steps simulated for root ``b``;
    ``first_level_seconds`` is the wall time of the first level (measured only under a
    deadline: the planner does not start an iteration whose first level would overrun).
    """

    touched: list[torch.Tensor] = field(default_factory=list)
    num_steps: torch.Tensor | None = None
    depth_reached: int = 0
    cut_by_deadline: bool = False
    first_level_seconds: float = 0.0


def sample_actions(
    tree: VOPPTree, nodes: torch.Tensor, group: torch.Tensor, eta: float, generator: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample one action per simulation from its node's policy (eq. 5).

    ``nodes`` are distinct node ids and simulation ``i`` stands on ``nodes[group[i]]``. The
    policy of node ``b`` is the mixture of its edges, ``exp(eta (Psi(b, a) - V(b)))`` each, and
    of its ``|A| - degree`` unvisited actions sharing ``exp(eta (Psi_default(b) - V(b)))``: a
    per-node cumulative sum (float64) over the gathered edge blocks and one ``searchsorted``
    pick the visited edges; an unvisited draw takes the ``r``-th action missing from the
    node's sorted block.

    Returns ``(action, edge)``; ``edge`` is -1 where the action has no edge yet.
    """
    num_actions = tree.num_actions
    num_sims = group.numel()
    device = group.device
    degree, segment_start, owner, edges = edge_segments(tree, nodes)
    value = tree.node_value.index_select(0, nodes)
    unvisited_count = num_actions - degree
    # Mass of the unvisited actions: exactly 0 without any (guards exp overflow * 0 = NaN);
    # any positive mass for a node without edges (it draws an unvisited action anyway).
    unvisited_mass = torch.exp(eta * (tree.node_default_preference.index_select(0, nodes) - value))
    unvisited_mass = unvisited_mass.mul_(unvisited_count).masked_fill_(unvisited_count == 0, 0.0)
    unvisited_mass = unvisited_mass.masked_fill_(degree == 0, 1.0)
    u = torch.rand(num_sims, dtype=value.dtype, device=device, generator=generator)
    no_edge = torch.full((num_sims,), -1, dtype=torch.long, device=device)
    if edges.numel() == 0:  # fresh nodes only: uniform over all actions
        count = unvisited_count.index_select(0, group)
        return torch.minimum((u * count).long(), count - 1), no_edge

    weight = torch.exp(eta * (tree.edge_preference.index_select(0, edges) - value.index_select(0, owner)))
    cumulative = torch.cumsum(weight, 0)
    cumulative0 = torch.cat([cumulative.new_zeros(1), cumulative])
    base_mass = cumulative0.index_select(0, segment_start)
    total_mass = cumulative0.index_select(0, segment_start + degree) - base_mass + unvisited_mass
    u = u.mul_(total_mass.index_select(0, group))
    # Nodes without edges always draw an unvisited action (u < inf).
    pick_unvisited = u < unvisited_mass.masked_fill(degree == 0, math.inf).index_select(0, group)
    action = torch.empty(num_sims, dtype=torch.long, device=device)
    edge = no_edge

    visited_sims = (~pick_unvisited).nonzero().squeeze(1)
    if visited_sims.numel():
        g = group.index_select(0, visited_sims)
        # u >= unvisited mass here, so the offset is exact and >= 0: searchsorted(right) lands
        # at or after the segment's first edge; round-off may step past its last one: clamp.
        target = base_mass.index_select(0, g) + (u.index_select(0, visited_sims) - unvisited_mass.index_select(0, g))
        position = torch.searchsorted(cumulative, target, right=True)
        position = torch.minimum(position, (segment_start + degree - 1).index_select(0, g))
        chosen = edges.index_select(0, position)
        edge.index_copy_(0, visited_sims, chosen)
        action.index_copy_(0, visited_sims, tree.edge_action.index_select(0, chosen))
    unvisited_sims = pick_unvisited.nonzero().squeeze(1)
    if unvisited_sims.numel():
        g = group.index_select(0, unvisited_sims)
        count = unvisited_count.index_select(0, g)
        # u < unvisited mass here, so u / mass is again uniform on [0, 1).
        r = (u.index_select(0, unvisited_sims) / unvisited_mass.index_select(0, g)).mul_(count)
        r = torch.minimum(r.long(), count - 1)
        # The r-th action missing from sorted actions v_0 < v_1 < ... is r + #{i : v_i - i <= r}.
        local = torch.arange(edges.numel(), device=device) - segment_start.index_select(0, owner)
        gap_key = owner * num_actions + (tree.edge_action.index_select(0, edges) - local)
        below = torch.searchsorted(gap_key, g * num_actions + r, right=True) - segment_start.index_select(0, g)
        action.index_copy_(0, unvisited_sims, r + below)
    return action, edge


def root_edge_table(tree: VOPPTree) -> torch.Tensor:
    """The roots' edges as a dense ``[B, |A|]`` table of edge ids (-1: no edge yet).

    Only the roots are ever laid out densely (``B x |A|`` is small even for MARS(50, 50)).
    """
    num_roots, num_actions = tree.num_roots, tree.num_actions
    roots = torch.arange(num_roots, device=tree.node_value.device)
    _, _, owner, edges = edge_segments(tree, roots)
    table = torch.full((num_roots * num_actions,), -1, dtype=torch.long, device=roots.device)
    table.index_copy_(0, owner * num_actions + tree.edge_action.index_select(0, edges), edges)
    return table.view(num_roots, num_actions)


def root_policy(tree: VOPPTree, eta: float) -> torch.Tensor:
    """The roots' policies ``softmax(eta Psi(root, :))`` (eq. 5), ``[B, |A|]``."""
    table = root_edge_table(tree)
    default = tree.node_default_preference[: tree.num_roots].unsqueeze(1)
    preference = torch.where(table >= 0, tree.edge_preference[table.clamp(min=0)], default)
    return torch.softmax(eta * preference, dim=1)


def allocate_root_actions(
    policy: torch.Tensor, num_sims: int, uniform_share: float, generator: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """Root actions of one iteration with common particles (common random numbers).

    ``num_sims`` simulations per root are shared out over the actions in proportion to
    ``(1 - uniform_share) * policy + uniform_share / |A|`` by systematic sampling (one uniform
    draw per root, so the counts differ from their expectation by less than one), and the
    ``j``-th simulation of *every* action starts from the root's ``j``-th particle of the
    iteration's block. Two actions are then compared on the same particles: the spread of
    the belief (Navigation's maps, MARS's rocks) cancels out of their difference.

    Returns ``(action, block)``: per simulation (root-major, ``[B * num_sims]``) its action and
    its position in the root's particle block (``< num_sims``).

    Examples:
        >>> g = torch.Generator().manual_seed(0)
        >>> action, block = allocate_root_actions(torch.tensor([[0.5, 0.25, 0.25]]), 8, 0.0, g)
        >>> torch.bincount(action, minlength=3).tolist(), block[action == 1].tolist()
        ([4, 2, 2], [0, 1])
    """
    num_roots, num_actions = policy.shape
    device = policy.device
    mixed = policy.double() * (1.0 - uniform_share) + uniform_share / num_actions
    cumulative = torch.cumsum(mixed / mixed.sum(1, keepdim=True), 1) * num_sims
    offset = torch.rand(num_roots, 1, dtype=cumulative.dtype, device=device, generator=generator)
    # Points offset + k (k < num_sims) in each action's slice of [0, num_sims): the boundaries
    # are monotone, start at floor(offset) = 0 and end at num_sims, so the counts are >= 0 and
    # add up to num_sims.
    boundaries = torch.floor(cumulative + offset).long().clamp_(max=num_sims)
    boundaries[:, -1] = num_sims  # round-off in the last cumulative sum
    counts = torch.diff(boundaries, dim=1, prepend=boundaries.new_zeros(num_roots, 1))
    flat_counts = counts.reshape(-1)
    action = torch.arange(num_actions, device=device).repeat(num_roots)
    action = torch.repeat_interleave(action, flat_counts, output_size=num_roots * num_sims)
    start = torch.cumsum(flat_counts, 0) - flat_counts
    group = torch.repeat_interleave(torch.arange(flat_counts.numel(), device=device), flat_counts,
                                    output_size=num_roots * num_sims)
    block = torch.arange(num_roots * num_sims, device=device) - start.index_select(0, group)
    return action, block


def root_edges(tree: VOPPTree, sim_root: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """The edge ``(sim_root[i], action[i])`` per simulation, -1 where it does not exist yet."""
    return root_edge_table(tree).view(-1).index_select(0, sim_root * tree.num_actions + action)


def take_rows(td: TensorDictBase, index: torch.Tensor) -> TensorDictBase:
    """Rows ``index`` of a (nested) TensorDict; ``index_select`` per leaf is much faster on CPU
    than TensorDict's advanced indexing."""
    return td.apply(lambda tensor: tensor.index_select(0, index), batch_size=[index.numel()], device=td.device)


def _leaf_values(tree, model, state, depth, generator) -> torch.Tensor:
    # The flat hook: the batch is already flat and trusted (saves the public wrapper's reshapes).
    return model._leaf_value(state, depth, generator).to(tree.node_leaf_value_sum.dtype)


def _add_leaf_values(tree, model, nodes, state, depth, generator, value=None) -> None:
    if nodes.numel() == 0:
        return
    if value is None:
        value = _leaf_values(tree, model, state, depth, generator)
    tree.node_leaf_value_sum.index_add_(0, nodes, value)
    tree.node_leaf_count.index_add_(0, nodes, torch.ones_like(value))


def _observation_keys(model, observation, base: int) -> torch.Tensor:
    keys = model._observation_key(observation).long()
    # One host sync per level for the check; the range is read only for the error message.
    if keys.numel() and bool(((keys < 0) | (keys >= base)).any()):
        low, high = (int(bound) for bound in torch.aminmax(keys))
        raise POMDPInputError(
            f"{model.name}.observation_key returned ids outside [0, {base}) (range [{low}, {high}]); "
            "num_observation_keys must bound them"
        )
    return keys


def _discrete_children(tree, model, edge, observation, depth, eta, first_new_edge=None):
    """Find-or-insert the children ``edge * K + observation_key``; -1 where the tree is full.

    Returns ``(child, inverse, sim_child, created, refused)``: the distinct children (sorted by
    key), each simulation's position among them and its child, whether it created it (None
    when no node was created), and whether some child was refused (known on the host: no
    device read is needed to tell whether ``sim_child`` holds a -1).

    Edges ``>= first_new_edge`` were created in this level and have no child yet: their keys
    (a suffix of the sorted keys, new edges having the largest ids) skip the hash lookup.
    """
    base = tree.observation_base
    keys, inverse = sorting.unique_inverse(edge * base + _observation_keys(model, observation, base))
    if first_new_edge is None or tree.dense_children:
        child = find_children(tree, keys)
    else:
        num_old = int(torch.searchsorted(keys, first_new_edge * base))
        child = torch.full_like(keys, -1)
        if num_old:
            child[:num_old] = find_children(tree, keys[:num_old])
    missing = (child < 0).nonzero().squeeze(1)
    first_new_node = tree.num_nodes
    refused = False  # whether some key got no node (the tree is full)
    if missing.numel():
        granted = reserve_nodes(tree, missing.numel())
        refused = granted < missing.numel()
        created = missing[:granted]
        child.index_copy_(0, created, add_nodes(tree, keys.index_select(0, created) // base,
                                                keys.index_select(0, created), depth, eta))
    sim_child = child.index_select(0, inverse)
    created = sim_child >= first_new_node if missing.numel() else None
    return child, inverse, sim_child, created, refused


def simulate(
    tree: VOPPTree,
    model,
    root_state: TensorDictBase,
    sim_root: torch.Tensor,
    depth: int,
    *,
    eta: float,
    generator: torch.Generator,
    single_expansion: bool = True,
    widening_k: float = 1.0,
    widening_alpha: float = 0.5,
    widening_temperature: float = 1.0,
    deadline: float | None = None,
    synchronize=None,
    root_actions: torch.Tensor | None = None,
    leaf_bound: bool = False,
    belief_leaf: bool = False,
) -> SearchRecord:
    """Run one iteration's simulations from the roots to ``depth`` (or to termination).

    ``root_state`` (flat ``[S]``) holds one sampled state per simulation and ``sim_root[i]``
    its root (batch row). With ``single_expansion`` a simulation ends at the first node it
    creates (evaluated by its leaf value, as in MCTS); without it, it goes on to ``depth``,
    creating a node at every level (the official VOPP). A tree with ``widening`` assigns
    children by progressive widening (:mod:`~torchrl_voila.planners.vopp.widening`), its
    children's states weighted by their observation's likelihood to the power
    ``widening_temperature``. ``root_actions`` (one per simulation) replaces the first level's sampled actions
    (:func:`allocate_root_actions`). With ``leaf_bound`` every simulation that arrives at a
    node adds its leaf value to ``node_bound_sum`` (``VOPPConfig.leaf_bound``). With
    ``belief_leaf`` every level adds its arrivals' belief estimates of the model's commitment
    options to ``node_option_sum`` (:mod:`~torchrl_voila.planners.vopp.belief_leaf`). Returns
    the :class:`SearchRecord` the backup needs.
    """
    device = sim_root.device
    num_roots, num_actions = tree.num_roots, tree.num_actions
    widening = tree.widening
    real = tree.edge_reward_sum.dtype
    record = SearchRecord(num_steps=torch.zeros(num_roots, dtype=torch.long, device=device))
    nodes = torch.arange(num_roots, device=device)  # roots are nodes 0..B-1
    group = sim_root  # simulation i stands on nodes[group[i]]
    state = root_state
    state_value = None  # leaf values of `state`, where the bound already computed them
    ones = torch.ones(sim_root.numel(), dtype=real, device=device)
    record.touched.append(nodes)
    level = 0
    started = time.perf_counter() if deadline is not None else 0.0
    level_start, level_seconds = started, 0.0
    while level < depth and group.numel():
        if deadline is not None and level > 0:
            if synchronize is not None:
                synchronize()
            now = time.perf_counter()
            level_seconds, level_start = now - level_start, now
            if level == 1:
                record.first_level_seconds = level_seconds
            # Levels only shrink within an iteration (simulations stop, none start), so the
            # last one's time bounds the next one's: stop if it would end past the deadline.
            if now + level_seconds >= deadline:
                record.cut_by_deadline = True
                break
        num_sims = group.numel()
        sim_node = nodes.index_select(0, group)
        if level == 0 and root_actions is not None:
            action, edge = root_actions, root_edges(tree, sim_node, root_actions)
        else:
            action, edge = sample_actions(tree, nodes, group, eta, generator)

        # New edges for the actions sampled outside the nodes' blocks.
        first_new_edge = tree.num_edges
        new = (edge < 0).nonzero().squeeze(1)
        if new.numel():
            keys, inverse = sorting.unique_inverse(sim_node.index_select(0, new) * num_actions
                                                   + action.index_select(0, new))
            granted = reserve_edges(tree, keys.numel())
            key_node = keys[:granted] // num_actions
            ids = add_edges(tree, key_node, keys[:granted] - key_node * num_actions,
                            tree.node_default_preference.index_select(0, key_node))
            if granted < keys.numel():
                ids = torch.cat([ids, ids.new_full((keys.numel() - granted,), -1)])
            edge.index_copy_(0, new, ids.index_select(0, inverse))
            if granted < keys.numel():  # edges full: these simulations stop at their node
                keep = edge >= 0
                stop = (~keep).nonzero().squeeze(1)
                _add_leaf_values(tree, model, sim_node.index_select(0, stop), take_rows(state, stop), level, generator)
                keep = keep.nonzero().squeeze(1)
                state, sim_root = take_rows(state, keep), sim_root.index_select(0, keep)
                action, edge = action.index_select(0, keep), edge.index_select(0, keep)
                group, sim_node = group.index_select(0, keep), sim_node.index_select(0, keep)
                num_sims = group.numel()
                if num_sims == 0:
                    break

        # One batched step of the live simulations (the flat hook: no reshape or validation).
        nxt = model._step(state, action, generator)
        reward = nxt.get("reward").reshape(-1).to(real)
        terminated = nxt.get("terminated").reshape(-1)
        alive = (~terminated).nonzero().squeeze(1) if bool(terminated.any()) else None
        observation = nxt.get("observation")
        next_state = nxt.get("state")
        alive_edge = edge
        if alive is not None:
            observation, alive_edge = observation.index_select(0, alive), edge.index_select(0, alive)

        # Observation children (eq. 4's tau(b, a, o)): find-or-insert, or progressive widening.
        source = None  # per live simulation: the row of next_state it goes on from (widening)
        if widening:
            sim_child, created = widen_children(tree, alive_edge, observation, level + 1, eta=eta, k=widening_k,
                                                alpha=widening_alpha, generator=generator)
            child = inverse = None
            refused = True  # widening tells only through its -1s
        else:
            first_new_node = tree.num_nodes
            child, inverse, sim_child, created, refused = _discrete_children(
                tree, model, alive_edge, observation, level + 1, eta, first_new_edge)

        counted = None  # every simulation of this level counts, unless the tree ran out of nodes
        if refused and bool((sim_child < 0).any()):  # nodes full: undo these steps, stop at the node
            if alive is None:
                alive = torch.arange(num_sims, device=device)
            accepted = sim_child >= 0
            rejected = alive[~accepted]
            keep = torch.ones(num_sims, dtype=torch.bool, device=device)
            keep[rejected] = False
            counted = keep.nonzero().squeeze(1)
            _add_leaf_values(tree, model, sim_node.index_select(0, rejected), take_rows(state, rejected),
                             level, generator)
            accepted = accepted.nonzero().squeeze(1)
            alive, sim_child = alive.index_select(0, accepted), sim_child.index_select(0, accepted)
            if created is not None:
                created = created.index_select(0, accepted)
            if inverse is not None:
                kept_keys = child >= 0
                inverse = (torch.cumsum(kept_keys.long(), 0) - 1).index_select(0, inverse.index_select(0, accepted))
                child = child.index_select(0, kept_keys.nonzero().squeeze(1))
        if widening:
            rows = alive if alive is not None else torch.arange(num_sims, device=device)
            arrived_state, arrived_action = take_rows(next_state, rows), action.index_select(0, rows)
            source = resample_within_children(
                model, sim_child, arrived_state, arrived_action,
                tree.node_observation.index_select(0, sim_child), created, generator,
                temperature=widening_temperature,
            )
            child, inverse = torch.unique(sim_child, return_inverse=True)
            if belief_leaf:
                add_option_values(tree, model, sim_child, arrived_state, edge=edge.index_select(0, rows),
                                  action=arrived_action, temperature=widening_temperature)
        elif belief_leaf:
            add_option_values(tree, model, sim_child, next_state if alive is None else take_rows(next_state, alive))

        # N(b, a) (terminal outcomes included), the rewards, N(b, a, o).
        counted_edge = edge if counted is None else edge.index_select(0, counted)
        counted_reward = reward if counted is None else reward.index_select(0, counted)
        tree.edge_visits.index_add_(0, counted_edge, ones[: counted_edge.numel()])
        tree.edge_reward_sum.index_add_(0, counted_edge, counted_reward)
        tree.node_visits.index_add_(0, sim_child, ones[: sim_child.numel()])
        arrived_value = None  # leaf values of the arrived simulations (alive's rows of next_state)
        if leaf_bound:
            arrived = next_state if alive is None else take_rows(next_state, alive)
            arrived_value = _leaf_values(tree, model, arrived, level + 1, generator)
            tree.node_bound_sum.index_add_(0, sim_child, arrived_value)
        if num_roots == 1:
            record.num_steps += counted_edge.numel()
        else:
            counted_root = sim_root if counted is None else sim_root.index_select(0, counted)
            record.num_steps.index_add_(0, counted_root, torch.ones_like(counted_root))
        level += 1
        record.touched.append(child)

        # Who goes on, and from which state.
        go_on = None  # positions among the live simulations
        next_nodes = child  # the distinct nodes the simulations that go on stand on
        if single_expansion and created is not None:
            # A simulation that created a node ends there with a leaf value (one new node per
            # simulation and iteration); the others go on.
            stop = created.nonzero().squeeze(1)
            if stop.numel():
                if arrived_value is None:  # their states are copied only to be valued
                    stop_rows = stop if alive is None else alive.index_select(0, stop)
                    stop_state, stop_value = take_rows(next_state, stop_rows), None
                else:  # already valued on arrival (the leaf bound)
                    stop_state, stop_value = None, arrived_value.index_select(0, stop)
                _add_leaf_values(tree, model, sim_child.index_select(0, stop), stop_state, level, generator,
                                 value=stop_value)
                go_on = (~created).nonzero().squeeze(1)
                inverse = inverse.index_select(0, go_on)
                if not widening:
                    # Only the children found (not created) in this level still hold a
                    # simulation: the next level works on those alone (new nodes have no edges,
                    # so the action sampling's sums are unchanged).
                    found = child < first_new_node
                    inverse = (torch.cumsum(found, 0) - 1).index_select(0, inverse)
                    # How many were found is known on the host (the others are this level's new
                    # nodes): a fixed-size nonzero, no device read.
                    num_found = child.numel() - (tree.num_nodes - first_new_node)
                    next_nodes = child.index_select(0, torch.nonzero_static(found, size=num_found).squeeze(1))
        rows = alive
        if source is not None:  # widening: continue from the resampled states
            source = source if go_on is None else source.index_select(0, go_on)
            rows = source if alive is None else alive.index_select(0, source)
        elif go_on is not None:
            rows = go_on if alive is None else alive.index_select(0, go_on)
        if go_on is not None or alive is not None:
            keep_rows = go_on if alive is None else (alive if go_on is None else alive.index_select(0, go_on))
            sim_root = sim_root.index_select(0, keep_rows)
        state = next_state if rows is None else take_rows(next_state, rows)
        # The survivors' leaf values, already computed on arrival for the bound: reused if the
        # search ends here (not under widening, whose survivors go on from resampled states).
        state_value = None
        if arrived_value is not None and source is None:
            state_value = arrived_value if go_on is None else arrived_value.index_select(0, go_on)
        nodes, group = next_nodes, inverse
    record.depth_reached = level
    if deadline is not None and level == 1:  # the search stopped after its first level
        if synchronize is not None:
            synchronize()
        record.first_level_seconds = time.perf_counter() - started
    if group.numel():  # the frontier (depth limit or deadline): leaf values, eq. (4)'s tail
        _add_leaf_values(tree, model, nodes.index_select(0, group), state, level, generator, value=state_value)
    return record
