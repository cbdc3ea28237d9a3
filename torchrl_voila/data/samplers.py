"""Replay-buffer samplers for contrastive training.

:class:`NeighbourhoodSampler` builds each minibatch from clusters: random anchors, each with
its nearest neighbours in one entry (by default the observation). In-batch InfoNCE scores every state of a batch
against every observation of the batch; with uniform batches and a sharp sensor, two states
that could both have produced the same observation almost never meet in one batch, so the
loss never compares them, and the likelihood's offset between them (``l(s_A, o) - l(s_B, o)``
for a state ``s_A`` on one floor of FloorPositioning and its mirror image ``s_B`` on the
other) stays whatever the network's initialisation and extrapolation make it. A particle
filter multiplies that spurious evidence step after step. A cluster of tuples whose
observations are close holds the states that explain them alike, so the loss must rank them
by how well they explain each observation, exactly the comparison the filter makes. Nothing
in it is task specific: neighbours are found in the standardised entry.
"""
from __future__ import annotations

from typing import Any, Callable

import torch
from tensordict.utils import NestedKey
from torchrl.data.replay_buffers.samplers import Sampler
from torchrl.data.replay_buffers.storages import Storage

__all__ = ["NeighbourhoodSampler"]


class NeighbourhoodSampler(Sampler):
    """Minibatches made of clusters: random anchors, each with its nearest neighbours in ``key``.

    Each minibatch draws ``pool_size`` distinct indices uniformly; its first ``ceil(batch_size /
    cluster_size)`` entries are anchors, and each anchor in turn claims the ``cluster_size - 1``
    pool entries nearest to it that no cluster has claimed yet (Euclidean distance after
    standardising each feature over the pool). So no row appears twice in a minibatch: a
    duplicate would be its own negative, an InfoNCE false negative. Within a cluster the
    negatives are hard (alike observations); across clusters they are the usual random ones,
    so the loss keeps learning to reject far states too. ``cluster_size=1`` is uniform
    sampling without replacement. Randomness comes from the replay buffer's generator, so a
    seeded buffer samples reproducibly.

    Args:
        key: the entry neighbours are found in (default ``"observation"``).
        cluster_size: entries per anchor (default ``8``).
        pool_size: candidates the neighbours are picked from (default ``4096``; capped at the
            storage's length, raised to the batch size): the larger, the closer the neighbours.
        features: maps the pool's ``key`` entry to the float features neighbours are found in
            (default: the entry itself, flattened), e.g. a :class:`~torchrl_voila.data.SpecCodec`'s
            ``encode`` when the storage holds raw rows that training encodes per batch.

    Raises:
        ValueError: the storage holds fewer rows than a batch (distinct rows cannot fill it).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> data = TensorDict({"observation": torch.arange(1000.0).unsqueeze(-1)}, [1000])
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(1000), batch_size=8,
        ...                             sampler=NeighbourhoodSampler(cluster_size=4, pool_size=1000),
        ...                             generator=torch.Generator().manual_seed(0))
        >>> _ = rb.extend(data)
        >>> obs = rb.sample()["observation"].squeeze(-1)
        >>> spread = lambda x: float(x.max() - x.min())
        >>> spread(obs[:4]) < 20 and spread(obs[4:]) < 20  # two tight clusters
        True
        >>> obs.unique().numel()  # of eight distinct rows
        8
    """

    requires_shared_state = False

    def __init__(self, key: NestedKey = "observation", *, cluster_size: int = 8, pool_size: int = 4096,
                 features: Callable[[torch.Tensor], torch.Tensor] | None = None) -> None:
        if int(cluster_size) < 1:
            raise ValueError(f"NeighbourhoodSampler: cluster_size must be >= 1, got {cluster_size}")
        if int(pool_size) < 1:
            raise ValueError(f"NeighbourhoodSampler: pool_size must be >= 1, got {pool_size}")
        self.key = key
        self.cluster_size = int(cluster_size)
        self.pool_size = int(pool_size)
        self.features = features

    def sample(self, storage: Storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        length = len(storage)
        if length < batch_size:
            raise ValueError(
                f"NeighbourhoodSampler: a batch of {batch_size} distinct rows needs at least that many; the storage "
                f"holds {length}. Collect more transitions or lower the likelihood batch size"
            )
        device = getattr(storage, "device", None)
        gen_device = self._rng.device if self._rng is not None else None
        size = min(self.cluster_size, batch_size)
        num_clusters = -(-batch_size // size)
        pool_size = max(min(self.pool_size, length), batch_size)
        # distinct candidates: the first pool_size of a random permutation
        pool = torch.randperm(length, generator=self._rng, device=gen_device)[:pool_size].to(device)
        if size == 1:
            return pool[:batch_size], {}
        features = storage.get(pool).get(self.key)
        if self.features is not None:
            features = self.features(features)
        features = features.reshape(pool_size, -1).float()
        features = features / features.std(0).clamp_min(1e-6)
        distance = torch.cdist(features[:num_clusters], features)  # [clusters, pool]
        claimed = torch.zeros(pool_size, dtype=torch.bool, device=distance.device)
        claimed[:num_clusters] = True  # every anchor leads its own cluster
        anchors = torch.arange(num_clusters, device=distance.device)
        clusters, free = [], pool_size - num_clusters
        # Greedy, anchor by anchor, so clusters never share a row: a loop over the few clusters
        # of one minibatch (batch_size / cluster_size), each step one top-k over the pool.
        for cluster in range(num_clusters):
            k = min(size - 1, free)
            nearest = distance[cluster].masked_fill(claimed, float("inf")).topk(k, largest=False).indices
            claimed[nearest] = True
            free -= k
            clusters.append(torch.cat([anchors[cluster : cluster + 1], nearest]))
        return pool[torch.cat(clusters)[:batch_size]], {}

    def _empty(self) -> None:
        pass

    def dumps(self, path) -> None:  # stateless: the generator lives in the replay buffer
        pass

    def loads(self, path) -> None:
        pass

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        return
