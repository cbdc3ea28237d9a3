"""The VOPP belief tree: one :func:`~tensordict.tensorclass` of flat tensors.

Index conventions (all ids are ``int64``, assigned in creation order, never reused):

* **Nodes** (belief nodes) ``0 .. num_nodes-1``. Nodes ``0 .. num_roots-1`` are the roots, one
  per belief of the batch (node ``b`` is the root of batch row ``b``). Every other node is the
  observation child of exactly one action edge, ``node_parent_edge`` (``NO_EDGE`` = -1 for
  roots), found by its key ``edge * K + observation_key`` (``K = observation_base``): in the
  dense table ``edge_children[edge, observation_key]`` (holding ``node + 1``, 0 = none) when
  ``K <= DENSE_OBSERVATIONS``, else in the hash table ``children``
  (:class:`~torchrl_voila.planners.vopp.keys.KeyTable`).
* **Edges** (belief-action pairs ``(b, a)``) ``0 .. num_edges-1``. An edge exists only for an
  action that some simulation took at ``b``: memory grows with the visited ``(node, action)``
  pairs, never with ``nodes x |A|`` (MARS(50, 50) has 3,025 actions). All actions of a node
  without an edge share one preference, ``node_default_preference``.
* **Edge blocks**: the edges of node ``b`` are ``slot_edge[node_edge_start[b] :
  node_edge_start[b] + node_num_edges[b]]``, sorted by action. When a node gets new edges
  its whole block is rewritten, merged and sorted, at the end of the slot pool (the old block
  becomes garbage, compacted away when it outweighs the live slots): adding edges costs work
  proportional to the touched nodes' degrees, never to the tree.
* Per node: ``node_visits`` = ``N(b', a, o)`` (simulations that arrived through the parent
  edge), ``node_value`` = ``V(b)`` (eq. 3), ``node_value_ready`` (False until the node has a
  value estimate: a leaf mean or a first backup), leaf-value sums of the simulations that
  stopped at the node, and ``node_contribution`` = the ``N(b) * V(b)`` last added to the parent
  edge's ``edge_child_value_sum`` (so a backup updates the sum by a difference);
  ``node_bound_sum``, the leaf values of every simulation that arrived at the node, only
  with ``VOPPConfig.leaf_bound`` (its mean bounds the value the node passes up);
  ``node_option_sum`` (``[nodes, K]``, ``K = 0`` unless ``VOPPConfig.belief_leaf``), per
  commitment option the node's belief-level estimates of its value times the arrivals they
  rest on (:mod:`~torchrl_voila.planners.vopp.belief_leaf`).
* Per edge: ``edge_visits`` = ``N(b, a)`` (terminal outcomes included), ``edge_reward_sum``,
  ``edge_child_value_sum`` = ``sum_o N(b, a, o) V(b, a, o)``, ``edge_preference`` =
  ``Psi(b, a)`` (eq. 4), ``edge_num_children``.
* Progressive widening (continuous observations, ``widening``): children are keyed by
  ``edge * WIDENING_BASE + j`` (``j``-th child of the edge) and ``node_observation`` holds the
  observation each node stands for.

Capacity: every array is preallocated (zero-filled) and grown by doubling up to ``max_nodes``
/ ``max_edges``. At the cap, :func:`reserve_nodes` / :func:`reserve_edges` grant fewer ids
than asked; the search then stops the simulations that needed one (the tree degrades, it
never overflows or corrupts).
"""
from __future__ import annotations

import math

import torch
from tensordict import tensorclass

from torchrl_voila.planners.vopp.keys import KeyTable, empty_table, insert_or_grow, table_find
from torchrl_voila.planners.vopp import sorting

__all__ = [
    "DENSE_OBSERVATIONS",
    "NO_EDGE",
    "WIDENING_BASE",
    "VOPPTree",
    "add_edges",
    "add_nodes",
    "edge_segments",
    "empty_tree",
    "find_children",
    "reserve_edges",
    "reserve_nodes",
]

#: Parent edge of a root.
NO_EDGE = -1
#: Up to this many observation keys, children live in a dense ``[edges, K]`` table.
DENSE_OBSERVATIONS = 16

_NODE_FIELDS = (
    "node_parent_edge", "node_depth", "node_root", "node_visits", "node_value",
    "node_default_preference", "node_value_ready", "node_leaf_value_sum", "node_leaf_count",
    "node_contribution", "node_edge_start", "node_num_edges", "node_observation", "node_bound_sum",
    "node_option_sum",
)
_EDGE_FIELDS = (
    "edge_node", "edge_action", "edge_visits", "edge_reward_sum", "edge_child_value_sum",
    "edge_preference", "edge_children", "edge_num_children",
)
# Positions in VOPPTree.counters (a small CPU int64 tensor, read without a device sync).
_NUM_NODES, _NUM_EDGES, _NUM_SLOTS, _MAX_NODES, _MAX_EDGES, _NUM_ROOTS, _NUM_ACTIONS, _OBS_BASE, _WIDENING = range(9)
#: Children index bound of an edge under progressive widening (key ``edge * 2**20 + j``).
WIDENING_BASE = 1 << 20


@tensorclass
class VOPPTree:
    """The belief-tree tensors of one planning call (B roots); see the module docstring.

    Examples:
        >>> tree = empty_tree(num_roots=2, num_actions=3, observation_base=2)
        >>> tree.num_nodes, tree.num_edges, tree.num_actions
        (2, 0, 3)
        >>> tree.node_parent_edge[:2].tolist()
        [-1, -1]
    """

    node_parent_edge: torch.Tensor
    node_depth: torch.Tensor
    node_root: torch.Tensor
    node_visits: torch.Tensor
    node_value: torch.Tensor
    node_default_preference: torch.Tensor
    node_value_ready: torch.Tensor
    node_leaf_value_sum: torch.Tensor
    node_leaf_count: torch.Tensor
    node_contribution: torch.Tensor
    node_edge_start: torch.Tensor
    node_num_edges: torch.Tensor
    node_observation: torch.Tensor
    node_bound_sum: torch.Tensor
    node_option_sum: torch.Tensor
    edge_node: torch.Tensor
    edge_action: torch.Tensor
    edge_visits: torch.Tensor
    edge_reward_sum: torch.Tensor
    edge_child_value_sum: torch.Tensor
    edge_preference: torch.Tensor
    edge_children: torch.Tensor
    edge_num_children: torch.Tensor
    slot_edge: torch.Tensor
    children: KeyTable
    counters: torch.Tensor

    # ------------------------------------------------------------------ sizes
    # ``counters`` is the record; a Python copy (rebuilt after clone/load) spares a tensor read
    # per query: the search asks for these sizes several times per level.
    def _sizes(self) -> list[int]:
        sizes = self.__dict__.get("_size_cache")
        if sizes is None:
            sizes = self.counters.tolist()
            object.__setattr__(self, "_size_cache", sizes)
        return sizes

    def _set_size(self, index: int, value: int) -> None:
        self._sizes()[index] = value
        self.counters[index] = value

    @property
    def num_nodes(self) -> int:
        return self._sizes()[_NUM_NODES]

    @property
    def num_edges(self) -> int:
        return self._sizes()[_NUM_EDGES]

    @property
    def num_slots(self) -> int:
        return self._sizes()[_NUM_SLOTS]

    @property
    def max_nodes(self) -> int:
        return self._sizes()[_MAX_NODES]

    @property
    def max_edges(self) -> int:
        return self._sizes()[_MAX_EDGES]

    @property
    def num_roots(self) -> int:
        return self._sizes()[_NUM_ROOTS]

    @property
    def num_actions(self) -> int:
        return self._sizes()[_NUM_ACTIONS]

    @property
    def observation_base(self) -> int:
        """``K`` in the child key ``edge * K + observation_key``."""
        return self._sizes()[_OBS_BASE]

    @property
    def widening(self) -> bool:
        """Progressive widening: children keyed by ``edge * WIDENING_BASE + child index``, each
        holding the observation that created it in ``node_observation``."""
        return bool(self._sizes()[_WIDENING])

    @property
    def dense_children(self) -> bool:
        """Whether children are found in ``edge_children`` (else in the hash table)."""
        return self.edge_children.shape[1] > 0

    @property
    def node_capacity(self) -> int:
        return self.node_value.shape[0]

    @property
    def edge_capacity(self) -> int:
        return self.edge_visits.shape[0]

    @property
    def is_full(self) -> bool:
        """True once nodes or edges reached their cap."""
        return self.num_nodes >= self.max_nodes or self.num_edges >= self.max_edges


def empty_tree(
    num_roots: int,
    num_actions: int,
    *,
    observation_base: int,
    eta: float = 1.0,
    initial_nodes: int = 1024,
    initial_edges: int = 1024,
    max_nodes: int = 1 << 22,
    max_edges: int = 1 << 22,
    device=None,
    dtype: torch.dtype = torch.float64,
    observation_shape: tuple[int, ...] | None = None,
    observation_dtype: torch.dtype = torch.float32,
    num_leaf_options: int = 0,
) -> VOPPTree:
    """A tree holding only ``num_roots`` fresh roots.

    A fresh node has no edge, ``V = 0`` and ``Psi = (1/eta) log(1/|A|)`` for every action, so
    that its policy is uniform and ``V = (1/eta) logsumexp(eta Psi)`` holds (eq. 3).
    ``observation_shape`` switches on progressive widening (continuous observations): each
    node stores its observation and ``observation_base`` is ignored. ``num_leaf_options``
    sizes ``node_option_sum`` (VOPP's ``belief_leaf``; 0: off).
    """
    widening = observation_shape is not None
    if widening:
        observation_base = WIDENING_BASE
    if num_roots < 1:
        raise ValueError(f"num_roots must be >= 1, got {num_roots}")
    if num_actions < 1:
        raise ValueError(f"num_actions must be >= 1, got {num_actions}")
    if max_nodes < num_roots:
        raise ValueError(f"max_nodes ({max_nodes}) must be at least the number of roots ({num_roots})")
    if max_edges < 1:
        raise ValueError(f"max_edges must be >= 1, got {max_edges}")
    if observation_base < 1:
        raise ValueError(f"observation_base must be >= 1, got {observation_base}")
    if (max_edges + 1) * observation_base >= 2**63 or (max_nodes + 1) * num_actions >= 2**63:
        raise ValueError("tree capacity too large for int64 keys")
    node_cap = min(max(initial_nodes, num_roots), max_nodes)
    edge_cap = min(max(initial_edges, 1), max_edges)
    dense = observation_base if observation_base <= DENSE_OBSERVATIONS else 0
    observation_shape = tuple(observation_shape) if widening else (0,)
    long = dict(dtype=torch.long, device=device)
    real = dict(dtype=dtype, device=device)
    tree = VOPPTree(
        node_parent_edge=torch.full((node_cap,), NO_EDGE, **long),
        node_depth=torch.zeros(node_cap, **long),
        node_root=torch.zeros(node_cap, **long),
        node_visits=torch.zeros(node_cap, **real),
        node_value=torch.zeros(node_cap, **real),
        node_default_preference=torch.zeros(node_cap, **real),
        node_value_ready=torch.zeros(node_cap, dtype=torch.bool, device=device),
        node_leaf_value_sum=torch.zeros(node_cap, **real),
        node_leaf_count=torch.zeros(node_cap, **real),
        node_contribution=torch.zeros(node_cap, **real),
        node_edge_start=torch.zeros(node_cap, **long),
        node_num_edges=torch.zeros(node_cap, **long),
        node_observation=torch.zeros(node_cap, *observation_shape, dtype=observation_dtype, device=device),
        node_bound_sum=torch.zeros(node_cap, **real),
        node_option_sum=torch.zeros(node_cap, num_leaf_options, **real),
        edge_node=torch.zeros(edge_cap, **long),
        edge_action=torch.zeros(edge_cap, **long),
        edge_visits=torch.zeros(edge_cap, **real),
        edge_reward_sum=torch.zeros(edge_cap, **real),
        edge_child_value_sum=torch.zeros(edge_cap, **real),
        edge_preference=torch.zeros(edge_cap, **real),
        edge_children=torch.zeros(edge_cap, dense, **long),
        edge_num_children=torch.zeros(edge_cap, **long),
        slot_edge=torch.zeros(2 * edge_cap, **long),
        children=empty_table(node_cap if not dense else 1, device=device),
        counters=torch.tensor(
            [num_roots, 0, 0, max_nodes, max_edges, num_roots, num_actions, observation_base, int(widening)],
            dtype=torch.long,
        ),
        batch_size=[],
    )
    tree.node_root[:num_roots] = torch.arange(num_roots, device=device)
    tree.node_default_preference[:num_roots] = -math.log(num_actions) / eta
    return tree


# ---------------------------------------------------------------------- capacity
def _grown(tensor: torch.Tensor, capacity: int) -> torch.Tensor:
    out = torch.zeros(capacity, *tensor.shape[1:], dtype=tensor.dtype, device=tensor.device)
    out[: tensor.shape[0]] = tensor
    return out


def _doubled(current: int, needed: int, cap: int) -> int:
    capacity = max(current, 1)
    while capacity < needed:
        capacity *= 2
    return min(capacity, cap)


def reserve_nodes(tree: VOPPTree, count: int) -> int:
    """Make room for up to ``count`` new nodes; returns how many may be created (<= count)."""
    num_nodes, max_nodes, capacity = tree.num_nodes, tree.max_nodes, tree.node_capacity
    granted = max(0, min(count, max_nodes - num_nodes))
    if num_nodes + granted > capacity:
        capacity = _doubled(capacity, num_nodes + granted, max_nodes)
        for name in _NODE_FIELDS:
            setattr(tree, name, _grown(getattr(tree, name), capacity))
    return granted


def reserve_edges(tree: VOPPTree, count: int) -> int:
    """Make room for up to ``count`` new edges; returns how many may be created (<= count)."""
    num_edges, max_edges, capacity = tree.num_edges, tree.max_edges, tree.edge_capacity
    granted = max(0, min(count, max_edges - num_edges))
    if num_edges + granted > capacity:
        capacity = _doubled(capacity, num_edges + granted, max_edges)
        for name in _EDGE_FIELDS:
            setattr(tree, name, _grown(getattr(tree, name), capacity))
    return granted


def _reserve_slots(tree: VOPPTree, count: int) -> int:
    """First of ``count`` fresh slots at the end of the pool (compacting or growing it)."""
    start, pool = tree.num_slots, tree.slot_edge
    if start + count > pool.shape[0]:
        live = tree.num_edges - count  # the edges already in blocks
        if start - live > live:  # more garbage than live slots: rewrite every block compactly
            nodes = torch.arange(tree.num_nodes, device=pool.device)
            degree, segment_start, _, edges = edge_segments(tree, nodes)
            pool[: edges.numel()] = edges
            tree.node_edge_start[: nodes.numel()] = segment_start
            start = edges.numel()
        if start + count > pool.shape[0]:
            pool = tree.slot_edge = _grown(pool, _doubled(pool.shape[0], start + count, 1 << 62))
    tree._set_size(_NUM_SLOTS, start + count)
    return start


# ---------------------------------------------------------------------- nodes
def add_nodes(tree: VOPPTree, parent_edge: torch.Tensor, keys: torch.Tensor, depth: int, eta: float) -> torch.Tensor:
    """Create one fresh child node per ``parent_edge`` (room must be reserved); returns ids.

    ``keys`` are the children keys ``edge * K + observation_key``. Arrays are zero-filled when
    allocated and ids are never reused, so only the fields that differ from zero are written.
    """
    count = parent_edge.numel()
    start = tree.num_nodes
    end = start + count
    ids = torch.arange(start, end, device=parent_edge.device)
    tree.node_parent_edge[start:end] = parent_edge
    tree.node_depth[start:end] = depth
    tree.node_root[start:end] = tree.node_root.index_select(0, tree.edge_node.index_select(0, parent_edge))
    tree.node_default_preference[start:end] = -math.log(tree.num_actions) / eta
    if tree.dense_children:
        tree.edge_children.view(-1).index_copy_(0, keys, ids + 1)
    else:
        tree.children = insert_or_grow(tree.children, keys, ids, num_items=start - tree.num_roots)
    tree._set_size(_NUM_NODES, end)
    return ids


def find_children(tree: VOPPTree, keys: torch.Tensor) -> torch.Tensor:
    """Node ids of the children keys ``edge * K + observation_key`` (-1 where absent)."""
    if tree.dense_children:
        return tree.edge_children.view(-1).index_select(0, keys) - 1
    return table_find(tree.children, keys)


# ---------------------------------------------------------------------- edges
def edge_segments(tree: VOPPTree, nodes: torch.Tensor):
    """Gather the edge blocks of ``nodes`` (distinct) into one flat, node-major array.

    Returns ``(degree, segment_start, segment_of, edges)``: ``edges[segment_start[i] :
    segment_start[i] + degree[i]]`` are the edges of ``nodes[i]`` sorted by action and
    ``segment_of[j]`` is the position in ``nodes`` of the owner of ``edges[j]``.

    Examples:
        >>> tree = empty_tree(1, 4, observation_base=1)
        >>> _ = reserve_edges(tree, 2)
        >>> _ = add_edges(tree, torch.tensor([0, 0]), torch.tensor([1, 3]), torch.zeros(2, dtype=torch.float64))
        >>> _ = reserve_edges(tree, 1)
        >>> _ = add_edges(tree, torch.tensor([0]), torch.tensor([2]), torch.zeros(1, dtype=torch.float64))
        >>> degree, start, owner, edges = edge_segments(tree, torch.tensor([0]))
        >>> tree.edge_action[edges].tolist(), edges.tolist()
        ([1, 2, 3], [0, 2, 1])
    """
    degree = tree.node_num_edges.index_select(0, nodes)
    segment_end = degree.cumsum(0)
    segment_start = segment_end - degree
    total = int(segment_end[-1]) if nodes.numel() else 0
    segment_of = torch.repeat_interleave(torch.arange(nodes.numel(), device=nodes.device), degree, output_size=total)
    # Slot of entry j: block start of its owner + (j - segment start of its owner).
    shift = tree.node_edge_start.index_select(0, nodes) - segment_start
    slots = torch.arange(total, device=nodes.device) + shift.index_select(0, segment_of)
    edges = tree.slot_edge.index_select(0, slots)
    return degree, segment_start, segment_of, edges


def add_edges(tree: VOPPTree, node: torch.Tensor, action: torch.Tensor, node_preference: torch.Tensor) -> torch.Tensor:
    """Create edges ``(node[i], action[i])`` (distinct, absent; room reserved); returns ids.

    ``(node, action)`` must be sorted by ``node * |A| + action`` (as ``torch.unique`` returns
    keys). Each new edge starts with ``N = 0`` and ``node_preference[i]``, the node's shared
    preference of unvisited actions, so adding it changes neither the node's policy nor its
    value. Each touched node's block is rewritten, merged and sorted by action.
    """
    count = node.numel()
    start = tree.num_edges
    end = start + count
    ids = torch.arange(start, end, device=node.device)
    tree.edge_node[start:end] = node
    tree.edge_action[start:end] = action
    tree.edge_preference[start:end] = node_preference
    tree._set_size(_NUM_EDGES, end)
    if count == 0:
        return ids
    touched, new_count = torch.unique_consecutive(node, return_counts=True)
    old_degree = tree.node_num_edges.index_select(0, touched)
    degree = old_degree + new_count
    if bool(old_degree.any()):
        # Merge the old edges with the new ones, per node, sorted by (node, action).
        _, _, _, old_edges = edge_segments(tree, touched)
        num_actions = tree.num_actions
        merged_key = torch.cat([tree.edge_node.index_select(0, old_edges) * num_actions
                                + tree.edge_action.index_select(0, old_edges), node * num_actions + action])
        merged_edge = torch.cat([old_edges, ids]).index_select(0, sorting.argsort_distinct(merged_key))
    else:  # fresh nodes only: the new edges are already in (node, action) order
        merged_edge = ids
    slot = _reserve_slots(tree, merged_edge.numel())
    tree.slot_edge[slot : slot + merged_edge.numel()] = merged_edge
    tree.node_edge_start.index_copy_(0, touched, degree.cumsum(0) - degree + slot)
    tree.node_num_edges.index_copy_(0, touched, degree)
    return ids
