"""NeighbourhoodSampler: clustered minibatches, determinism, errors, and the spurious evidence
they remove from a contrastive likelihood."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer

from torchrl_voila.data import NeighbourhoodSampler
from torchrl_voila.modules import LikelihoodModel
from torchrl_voila.objectives import ContrastiveLikelihoodLoss


def line_buffer(sampler, n: int = 1000, batch_size: int = 16, seed: int = 0) -> TensorDictReplayBuffer:
    data = TensorDict({"observation": torch.arange(float(n)).unsqueeze(-1), "index": torch.arange(n)}, [n])
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(n), sampler=sampler, batch_size=batch_size,
        generator=torch.Generator().manual_seed(seed),
    )
    buffer.extend(data)
    return buffer


def spread(batch) -> float:
    obs = batch["observation"].squeeze(-1)
    return float(obs.max() - obs.min())


def test_batches_are_clusters_of_nearest_neighbours():
    buffer = line_buffer(NeighbourhoodSampler(cluster_size=4, pool_size=1000), batch_size=16)
    for _ in range(20):
        obs = buffer.sample()["observation"].squeeze(-1).reshape(4, 4)  # 4 clusters of 4
        # 4 nearest of ~632 distinct pool values on a line of 1000: a few units apart
        assert float((obs.max(1).values - obs.min(1).values).max()) < 30
        # the first entry of each cluster is its anchor, the others nearest first
        gaps = (obs - obs[:, :1]).abs()
        assert torch.all(gaps[:, 1:].diff(dim=1) >= 0)
    # clusters are spread like uniform draws: the anchors are
    anchors = torch.cat([buffer.sample()["observation"].squeeze(-1).reshape(4, 4)[:, 0] for _ in range(100)])
    assert 400 < float(anchors.mean()) < 600 and float(anchors.min()) < 100 and float(anchors.max()) > 900


def test_cluster_size_one_is_uniform_sampling():
    uniform = line_buffer(NeighbourhoodSampler(cluster_size=1))
    spreads = [spread(uniform.sample()) for _ in range(50)]
    assert min(spreads) > 300  # 16 uniform draws on [0, 1000) are rarely closer than that


def test_sampling_is_reproducible_from_the_buffer_generator():
    a, b = line_buffer(NeighbourhoodSampler(pool_size=500), seed=3), line_buffer(NeighbourhoodSampler(pool_size=500), seed=3)
    draws_a = torch.stack([a.sample()["index"] for _ in range(20)])
    assert torch.equal(draws_a, torch.stack([b.sample()["index"] for _ in range(20)]))
    other = line_buffer(NeighbourhoodSampler(pool_size=500), seed=4)
    assert not torch.equal(draws_a, torch.stack([other.sample()["index"] for _ in range(20)]))


def test_small_storages_and_odd_batch_sizes():
    # a pool smaller than a batch is raised to the batch: still distinct rows
    batch = line_buffer(NeighbourhoodSampler(cluster_size=8, pool_size=4), n=10, batch_size=8).sample()
    assert batch.batch_size == torch.Size([8]) and len(batch["index"].unique()) == 8
    # a storage smaller than a batch cannot give distinct rows: named, not silently repeated
    with pytest.raises(ValueError, match="8 distinct rows.*holds 5"):
        line_buffer(NeighbourhoodSampler(cluster_size=4), n=5, batch_size=8).sample()
    # a batch that is not a multiple of the cluster size is cut after the last full cluster
    batch = line_buffer(NeighbourhoodSampler(cluster_size=4, pool_size=1000), batch_size=10).sample()
    assert batch.batch_size == torch.Size([10])


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="cluster_size"):
        NeighbourhoodSampler(cluster_size=0)
    with pytest.raises(ValueError, match="pool_size"):
        NeighbourhoodSampler(pool_size=0)
    empty = TensorDictReplayBuffer(storage=LazyTensorStorage(4), sampler=NeighbourhoodSampler(), batch_size=2)
    with pytest.raises((RuntimeError, ValueError), match="holds 0|empty"):
        empty.sample()


@pytest.mark.parametrize("cluster_size, pool_size, batch_size", [(8, 4096, 192), (8, 192, 192), (4, 30, 30),
                                                                  (1, 64, 64), (5, 1000, 23)])
def test_the_cluster_sampler_never_repeats_a_row_within_a_batch(cluster_size, pool_size, batch_size):
    """A repeated row is its own negative (an InfoNCE false negative): the pool is drawn without
    replacement and clusters never share a row, even where observations tie (few distinct
    values, as with a discrete sensor) and the pool is exactly one batch."""
    n = 2000
    tied = torch.arange(n) % 7  # seven distinct observations: every anchor has hundreds of ties
    data = TensorDict({"observation": tied.float().unsqueeze(-1), "index": torch.arange(n)}, [n])
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(n), batch_size=batch_size, generator=torch.Generator().manual_seed(0),
        sampler=NeighbourhoodSampler(cluster_size=cluster_size, pool_size=pool_size),
    )
    buffer.extend(data)
    for _ in range(30):
        batch = buffer.sample()
        assert batch.batch_size == (batch_size,) and batch["index"].unique().numel() == batch_size
    if cluster_size > 1 and pool_size >= 10 * batch_size:  # still clusters: ties share the anchor's observation
        obs = batch["observation"].squeeze(-1)[: batch_size // cluster_size * cluster_size]
        clusters = obs.reshape(-1, cluster_size)
        assert bool((clusters == clusters[:, :1]).all())


def mirrored_data(n: int, generator: torch.Generator):
    """State ``[x, floor]``; the observation ``[x, 1 - x] + noise`` does not depend on the floor."""
    x = torch.rand(n, generator=generator)
    floor = torch.randint(2, (n,), generator=generator).float()
    observation = torch.stack([x, 1 - x], -1) + 0.01 * torch.randn(n, 2, generator=generator)
    return torch.stack([x, floor], -1), torch.zeros(n, dtype=torch.long), observation


def spurious_evidence_after_training(sampler, seed: int = 2) -> float:
    """Mean |l(s, o) - l(mirror(s), o)|: 0 for the true likelihood, which ignores the floor."""
    torch.manual_seed(0)
    state, action, observation = mirrored_data(20_000, torch.Generator().manual_seed(1))
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(20_000), sampler=sampler, batch_size=64, generator=torch.Generator().manual_seed(seed)
    )
    buffer.extend(TensorDict(next_state=state, action=action, observation=observation, batch_size=[20_000]))
    likelihood = LikelihoodModel(2, 1, 2, hidden_dim=32).fit_normalization(state, observation)
    loss_fn = ContrastiveLikelihoodLoss(likelihood)
    optimizer = torch.optim.Adam(likelihood.parameters(), lr=3e-3)
    for _ in range(600):
        loss = loss_fn(buffer.sample())["loss_likelihood"]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    test_state, test_action, test_obs = mirrored_data(2000, torch.Generator().manual_seed(3))
    mirror = test_state.clone()
    mirror[:, 1] = 1 - mirror[:, 1]
    with torch.no_grad():
        return float((likelihood(test_state, test_action, test_obs) - likelihood(mirror, test_action, test_obs)).abs().mean())


@pytest.mark.slow
def test_clustered_batches_remove_spurious_evidence_between_indistinguishable_states():
    # Uniform batches almost never hold two tuples whose states both explain one observation,
    # so the offset between mirrored states is left to chance; clusters of alike observations
    # hold both floors and make the loss compare them.
    # One 600-step training is noisy (the clustered figure ranged 0.10-1.01 over three batch
    # seeds), so the medians of three runs are compared.
    seeds = (2, 3, 4)
    uniform = [spurious_evidence_after_training(NeighbourhoodSampler(cluster_size=1), seed) for seed in seeds]
    clustered = [spurious_evidence_after_training(NeighbourhoodSampler(cluster_size=8, pool_size=4096), seed)
                 for seed in seeds]
    assert sorted(clustered)[1] < 0.7 * sorted(uniform)[1], (clustered, uniform)
