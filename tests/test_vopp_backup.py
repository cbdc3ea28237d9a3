"""VOPP tree internals against plain Python references: key table, edge blocks, sampling, backup.

The vectorised backup is compared with a scalar implementation of the same update (paper
eqs. 3-5, PORPP's reference-policy step) on random trees drawn by hypothesis.
"""
import math
import random

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchrl_voila.planners.vopp.backup import backup_tree
from torchrl_voila.planners.vopp.keys import empty_table, insert_or_grow, table_find
from torchrl_voila.planners.vopp.planner import root_action
from torchrl_voila.planners.vopp.search import sample_actions
from torchrl_voila.planners.vopp.tree import (
    add_edges,
    add_nodes,
    edge_segments,
    empty_tree,
    reserve_edges,
    reserve_nodes,
)

SETTINGS = dict(max_examples=60, deadline=None)

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


# ---------------------------------------------------------------------- key table
@settings(**SETTINGS)
@given(
    batches=st.lists(st.lists(st.integers(0, 2**40), min_size=0, max_size=200), min_size=1, max_size=6),
    queries=st.lists(st.integers(0, 2**40), max_size=100),
)
def test_key_table_matches_dict(batches, queries):
    table = empty_table(1)
    reference = {}
    for batch in batches:
        fresh = sorted({k for k in batch if k not in reference})
        values = list(range(len(reference), len(reference) + len(fresh)))
        table = insert_or_grow(table, torch.tensor(fresh, dtype=torch.long), torch.tensor(values, dtype=torch.long))
        reference.update(zip(fresh, values))
    probe = list(reference)[:50] + queries
    found = table_find(table, torch.tensor(probe, dtype=torch.long)).tolist()
    assert found == [reference.get(k, -1) for k in probe]
    assert int(table.bucket_fill.sum()) == len(reference)


def test_key_table_grows_under_adversarial_buckets():
    # Many keys in one batch, all distinct: the table must regrow rather than overflow a bucket.
    table = insert_or_grow(empty_table(1), torch.arange(0, 50_000 * 64, 64), torch.arange(50_000))
    assert table_find(table, torch.tensor([64 * 49_999, 1])).tolist() == [49_999, -1]


# ---------------------------------------------------------------------- random trees
def build_random_tree(seed, num_roots, num_actions, num_nodes, eta):
    """A random tree built through the tree API (several batches, so blocks relocate)."""
    rng = random.Random(seed)
    base = 3
    tree = empty_tree(num_roots, num_actions, observation_base=base, eta=eta, initial_nodes=2, initial_edges=1)
    edges = {}  # (node, action) -> edge
    children = {}  # (edge, obs) -> node
    depth = {b: 0 for b in range(num_roots)}
    while len(depth) < num_roots + num_nodes:
        batch_nodes, batch_actions = [], []
        for _ in range(rng.randint(1, 4)):
            b = rng.choice(sorted(depth))
            a = rng.randrange(num_actions)
            if (b, a) not in edges and (b, a) not in zip(batch_nodes, batch_actions):
                batch_nodes.append(b)
                batch_actions.append(a)
        order = sorted(range(len(batch_nodes)), key=lambda i: (batch_nodes[i], batch_actions[i]))
        nodes_t = torch.tensor([batch_nodes[i] for i in order], dtype=torch.long)
        actions_t = torch.tensor([batch_actions[i] for i in order], dtype=torch.long)
        assert reserve_edges(tree, len(order)) == len(order)
        ids = add_edges(tree, nodes_t, actions_t, tree.node_default_preference[nodes_t])
        for b, a, e in zip(nodes_t.tolist(), actions_t.tolist(), ids.tolist()):
            edges[(b, a)] = e
        # Children of random edges.
        new_parents, new_keys = [], []
        for _ in range(rng.randint(0, 3)):
            e = rng.choice(sorted(edges.values()))
            o = rng.randrange(base)
            if (e, o) not in children and e * base + o not in new_keys:
                new_parents.append(e)
                new_keys.append(e * base + o)
        if new_parents:
            node_depth = {}
            for e, key in zip(new_parents, new_keys):
                parent = int(tree.edge_node[e])
                node_depth.setdefault(depth[parent] + 1, []).append((e, key))
            for d, pairs in sorted(node_depth.items()):
                assert reserve_nodes(tree, len(pairs)) == len(pairs)
                ids = add_nodes(tree, torch.tensor([p for p, _ in pairs]), torch.tensor([k for _, k in pairs]), d, eta)
                for (e, key), c in zip(pairs, ids.tolist()):
                    children[(e, key % base)] = c
                    depth[c] = d
    return tree, edges, children, depth, rng


def randomise_statistics(tree, edges, children, depth, rng, touched_nodes):
    """Random but consistent statistics; the touched nodes' visits changed since their last backup."""
    num_nodes, num_edges = tree.num_nodes, tree.num_edges
    node_visits = [float(rng.randint(1, 6)) for _ in range(num_nodes)]
    values = [rng.uniform(-20, 20) for _ in range(num_nodes)]
    for c in range(num_nodes):
        tree.node_visits[c] = node_visits[c]
        tree.node_value[c] = values[c]
        tree.node_value_ready[c] = rng.random() < 0.7
        tree.node_default_preference[c] = rng.uniform(-20, 20)
        count = rng.choice([0, 0, 1, 3])
        tree.node_leaf_count[c] = count
        tree.node_leaf_value_sum[c] = rng.uniform(-30, 30) * count
        old_visits = node_visits[c] - (rng.randint(0, 1) if c in touched_nodes else 0)
        tree.node_contribution[c] = old_visits * values[c]
    child_sum = [0.0] * num_edges
    child_visits = [0.0] * num_edges
    for (e, _), c in children.items():
        child_sum[e] += float(tree.node_contribution[c])
        child_visits[e] += node_visits[c]
    for e in range(num_edges):
        terminal = rng.choice([0, 0, 1, 2])
        visits = child_visits[e] + terminal if rng.random() < 0.85 else 0.0
        tree.edge_visits[e] = visits
        tree.edge_reward_sum[e] = rng.uniform(-5, 5) * visits
        tree.edge_child_value_sum[e] = child_sum[e]
        tree.edge_preference[e] = rng.uniform(-20, 20)


def reference_backup(tree, edges, children, touched, eta, discount):
    """The backup from the paper's equations, one node at a time: eq. (4)'s Q from the
    children's values and visit frequencies (no incremental sums), PORPP's update, eq. (3) over
    a dense row of all |A| actions (no shared-default shortcut). The project's decisions
    (a node's first value is the eta-soft mean of its Q; a leaf's value is its mean leaf value)
    are the documented ones of planners/vopp/backup.py."""
    num_actions = tree.num_actions
    log_uniform = -math.log(num_actions) / eta
    value = tree.node_value.tolist()
    default = tree.node_default_preference.tolist()
    ready = tree.node_value_ready.tolist()
    preference = tree.edge_preference.tolist()
    visits = tree.edge_visits.tolist()
    rewards = tree.edge_reward_sum.tolist()
    node_visits = tree.node_visits.tolist()
    leaf_sum, leaf_count = tree.node_leaf_value_sum.tolist(), tree.node_leaf_count.tolist()
    edges_of = {}
    for (b, _), e in sorted(edges.items()):
        edges_of.setdefault(b, []).append(e)
    children_of = {}
    for (e, _), c in children.items():
        children_of.setdefault(e, []).append(c)
    for depth in range(len(touched) - 1, -1, -1):
        for b in touched[depth]:
            node_edges = edges_of.get(b, [])
            visited = [e for e in node_edges if visits[e] > 0]
            q = {}
            for e in visited:  # eq. (4): p(o | b, a) = N(b, a, o) / N(b, a); terminal outcomes add 0
                future = sum(node_visits[c] / visits[e] * value[c] for c in children_of.get(e, []))
                q[e] = rewards[e] / visits[e] + discount * future
            if visited:
                if not ready[b]:
                    soft_mean = math.log(sum(math.exp(eta * q[e]) for e in visited) / len(visited)) / eta
                    old_value = soft_mean
                    default[b] = soft_mean + log_uniform
                    for e in node_edges:
                        preference[e] = default[b]
                else:
                    old_value = value[b]
                for e in visited:  # PORPP: Psi(b, a) <- Psi(b, a) - V(b) + Q(b, a)
                    preference[e] = preference[e] - old_value + q[e]
                # eq. (3) over the dense row of all |A| actions (unvisited: the shared default).
                row = [default[b]] * num_actions
                for e in node_edges:
                    row[int(tree.edge_action[e])] = preference[e]
                value[b] = math.log(sum(math.exp(eta * psi) for psi in row)) / eta
                ready[b] = True
            else:
                if leaf_count[b] > 0:
                    value[b] = leaf_sum[b] / leaf_count[b]
                    ready[b] = True
                default[b] = value[b] + log_uniform
                for e in node_edges:
                    preference[e] = default[b]
    return value, default, ready, preference


@settings(**SETTINGS)
@given(
    seed=st.integers(0, 10_000),
    num_roots=st.integers(1, 3),
    num_actions=st.integers(1, 5),
    num_nodes=st.integers(0, 25),
    eta=st.sampled_from([0.5, 2.0]),
    discount=st.sampled_from([0.9, 1.0]),
)
def test_vectorised_backup_equals_scalar_reference(seed, num_roots, num_actions, num_nodes, eta, discount):
    tree, edges, children, depth, rng = build_random_tree(seed, num_roots, num_actions, num_nodes, eta)
    # A touched set closed under ancestors, as a forward search leaves it.
    parent = {c: int(tree.edge_node[e]) for (e, _), c in children.items()}
    touched_nodes = set(range(num_roots))
    for c in rng.sample(sorted(parent), k=min(len(parent), rng.randint(0, len(parent)))):
        while c not in touched_nodes:
            touched_nodes.add(c)
            c = parent[c]
    randomise_statistics(tree, edges, children, depth, rng, touched_nodes)
    max_depth = max(depth[c] for c in touched_nodes)
    touched = [sorted(c for c in touched_nodes if depth[c] == d) for d in range(max_depth + 1)]
    expected = reference_backup(tree, edges, children, touched, eta, discount)

    backup_tree(tree, [torch.tensor(t, dtype=torch.long) for t in touched], eta=eta, discount=discount)
    n, m = tree.num_nodes, tree.num_edges
    value, default, ready, preference = (part[:limit] for part, limit in zip(expected, (n, n, n, m)))
    torch.testing.assert_close(tree.node_value[:n], torch.tensor(value, dtype=torch.float64), rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(
        tree.node_default_preference[:n], torch.tensor(default, dtype=torch.float64), rtol=1e-9, atol=1e-9
    )
    assert tree.node_value_ready[:n].tolist() == ready
    torch.testing.assert_close(tree.edge_preference[:m], torch.tensor(preference, dtype=torch.float64), rtol=1e-9, atol=1e-9)
    # The incremental children sums stay equal to sums from scratch.
    for e in range(m):
        expected_sum = sum(float(tree.node_contribution[c]) for (f, _), c in children.items() if f == e)
        assert math.isclose(float(tree.edge_child_value_sum[e]), expected_sum, rel_tol=1e-9, abs_tol=1e-9)


@settings(**SETTINGS)
@given(seed=st.integers(0, 10_000), num_actions=st.integers(1, 6), num_nodes=st.integers(0, 20))
def test_edge_blocks_sorted_and_complete(seed, num_actions, num_nodes):
    tree, edges, _, depth, _ = build_random_tree(seed, 2, num_actions, num_nodes, 1.0)
    nodes = torch.tensor(sorted(depth), dtype=torch.long)
    degree, start, owner, gathered = edge_segments(tree, nodes)
    for i, b in enumerate(nodes.tolist()):
        block = gathered[start[i] : start[i] + degree[i]].tolist()
        assert block == [edges[(b, a)] for a in range(num_actions) if (b, a) in edges]
    assert int(owner.numel()) == len(edges)


def dense_policy(tree, node):
    """The node's policy over all actions, softmax(eta Psi), from the sparse storage."""
    num_actions = tree.num_actions
    psi = [float(tree.node_default_preference[node])] * num_actions
    _, _, _, gathered = edge_segments(tree, torch.tensor([node]))
    for e in gathered.tolist():
        psi[int(tree.edge_action[e])] = float(tree.edge_preference[e])
    return torch.tensor(psi, dtype=torch.float64)


@pytest.mark.parametrize("num_actions,actions_with_edges", [(5, [1, 3]), (4, []), (3, [0, 1, 2]), (1, [0]), (7, [6])])
def test_sample_actions_follows_the_policy(num_actions, actions_with_edges):
    eta = 2.0
    tree = empty_tree(1, num_actions, observation_base=1, eta=eta)
    count = len(actions_with_edges)
    if count:
        reserve_edges(tree, count)
        ids = add_edges(tree, torch.zeros(count, dtype=torch.long), torch.tensor(actions_with_edges),
                        tree.node_default_preference[torch.zeros(count, dtype=torch.long)])
        tree.edge_preference[ids] = torch.linspace(-1.0, 1.0, count, dtype=torch.float64)
    tree.node_default_preference[0] = -0.3
    psi = dense_policy(tree, 0)
    tree.node_value[0] = torch.logsumexp(eta * psi, 0) / eta  # eq. (3)
    expected = torch.softmax(eta * psi, 0)
    num_samples = 200_000
    generator = torch.Generator().manual_seed(0)
    action, edge = sample_actions(tree, torch.tensor([0]), torch.zeros(num_samples, dtype=torch.long), eta, generator)
    frequency = torch.bincount(action, minlength=num_actions).double() / num_samples
    assert torch.allclose(frequency, expected, atol=5 * math.sqrt(0.25 / num_samples))
    has_edge = torch.tensor([a in actions_with_edges for a in range(num_actions)])
    assert bool(((edge >= 0) == has_edge[action]).all())  # edges are reported exactly when they exist
    assert bool((tree.edge_action[edge[edge >= 0]] == action[edge >= 0]).all())


@settings(**SETTINGS)
@given(seed=st.integers(0, 10_000), num_actions=st.integers(1, 6), num_nodes=st.integers(0, 10))
def test_root_action_is_dense_argmax(seed, num_actions, num_nodes):
    tree, _, _, _, rng = build_random_tree(seed, 3, num_actions, num_nodes, 1.0)
    tree.edge_preference[: tree.num_edges] = torch.tensor(
        [float(rng.randint(-3, 3)) for _ in range(tree.num_edges)], dtype=torch.float64
    )
    tree.node_default_preference[:3] = torch.tensor([float(rng.randint(-3, 3)) for _ in range(3)], dtype=torch.float64)
    action, preference = root_action(tree)
    for root in range(3):
        psi = dense_policy(tree, root)
        assert int(action[root]) == int(torch.argmax(psi))  # first maximum, like torch.argmax
        assert float(preference[root]) == float(psi.max())
