"""The search's sorts give torch's results on both paths (numpy on the CPU, torch elsewhere)."""
import pytest
import torch

from torchrl_voila.planners.vopp import sorting


@pytest.fixture(params=["numpy", "torch"])
def path(request, monkeypatch):
    # Force one path for every size.
    monkeypatch.setattr(sorting, "NUMPY_MIN_SIZE", 0 if request.param == "numpy" else 1 << 62)
    return request.param


@pytest.mark.parametrize("size,high", [(1, 5), (7, 3), (5000, 100), (12000, 1 << 30)])
def test_unique_inverse_equals_torch_unique(path, size, high):
    x = torch.randint(0, high, (size,), generator=torch.Generator().manual_seed(size))
    values, inverse = sorting.unique_inverse(x)
    expected_values, expected_inverse = torch.unique(x, return_inverse=True)
    assert torch.equal(values, expected_values)
    assert torch.equal(inverse, expected_inverse)
    assert values.dtype == inverse.dtype == torch.long


def test_unique_inverse_falls_back_where_composite_keys_overflow(monkeypatch):
    monkeypatch.setattr(sorting, "NUMPY_MIN_SIZE", 0)
    # Negative values and values whose composite key passes 2**62 go to torch.unique.
    for x in (torch.tensor([3, -1, 3, 0]), torch.tensor([2**61, 5, 2**61, 7])):
        values, inverse = sorting.unique_inverse(x)
        assert values.tolist() == sorted(set(x.tolist()))
        assert torch.equal(values.index_select(0, inverse), x)


def test_other_dtypes_take_torchs_path(monkeypatch):
    monkeypatch.setattr(sorting, "NUMPY_MIN_SIZE", 0)
    # int32 composite keys would overflow (70000 * 70000 > 2**31): torch's unique, in its own dtype.
    x = torch.randint(0, 70_000, (70_000,), dtype=torch.int32, generator=torch.Generator().manual_seed(0))
    values, inverse = sorting.unique_inverse(x)
    expected_values, expected_inverse = torch.unique(x, return_inverse=True)
    assert values.dtype == torch.int32 and torch.equal(values, expected_values)
    assert torch.equal(inverse, expected_inverse)


@pytest.mark.parametrize("size,bound", [(10, 3), (7000, 2048)])
def test_stable_sort_equals_torch_stable_sort(path, size, bound):
    x = torch.randint(0, bound, (size,), generator=torch.Generator().manual_seed(bound))
    values, order = sorting.stable_sort(x, bound)
    expected = torch.sort(x, stable=True)
    assert torch.equal(values, expected.values)
    assert torch.equal(order, expected.indices)  # ties keep their input order


def test_argsort_distinct_sorts(path):
    x = torch.randperm(9000, generator=torch.Generator().manual_seed(0)) * 7
    order = sorting.argsort_distinct(x)
    assert torch.equal(x.index_select(0, order), torch.arange(9000) * 7)


def test_host_sync_counter_counts_the_numpy_unique(monkeypatch):
    from torchrl_voila.planners.vopp.host_syncs import HostSyncCounter

    monkeypatch.setattr(sorting, "NUMPY_MIN_SIZE", 0)
    with HostSyncCounter() as syncs:
        sorting.unique_inverse(torch.tensor([2, 1, 2]))
    assert dict(syncs.by_kind) == {"unique": 1}


@pytest.mark.parametrize("problem", ["navigation", "tiger"])
def test_plans_do_not_depend_on_the_sort_path(monkeypatch, problem):
    from torchrl_voila.envs import make_model
    from torchrl_voila.planners.vopp.planner import plan

    model = make_model(problem, seed=0)
    belief = model.initial_belief(500, generator=torch.Generator().manual_seed(0)).unsqueeze(0)
    trees = []
    for minimum in (0, 1 << 62):
        monkeypatch.setattr(sorting, "NUMPY_MIN_SIZE", minimum)
        _, _, tree = plan(model, belief, num_iterations=4, num_simulations=300, return_tree=True,
                          generator=torch.Generator().manual_seed(1))
        trees.append(tree)
    numpy_tree, torch_tree = trees
    assert numpy_tree.num_nodes == torch_tree.num_nodes > 50
    for name in ("node_value", "node_visits", "node_parent_edge", "edge_preference", "edge_visits", "slot_edge"):
        assert torch.equal(getattr(numpy_tree, name), getattr(torch_tree, name)), name
