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

from typing import Any

import torch
from tensordict.utils import NestedKey
from torchrl.data.replay_buffers.samplers import Sampler
from torchrl.data.replay_buffers.storages import Storage

__all__ = ["NeighbourhoodSampler"]


class NeighbourhoodSampler(Sampler):
    """Minibatches made of clusters: random anchors, each with its nearest neighbours in ``key``.

    Each minibatch draws ``pool_size`` indices uniformly; its first ``ceil(batch_size /
    cluster_size)`` entries are anchors, and each anchor brings the ``cluster_size`` pool
    entries nearest to it (itself included; Euclidean distance after standardising each
    feature over the pool). Within a cluster the negatives are hard (alike observations);
    across clusters they are the usual random ones, so the loss keeps learning to reject far
    states too. ``cluster_size=1`` is uniform sampling. Randomness comes from the replay
    buffer's generator, so a seeded buffer samples reproducibly.

    Args:
        key: the entry neighbours are found in (default ``"observation"``).
        cluster_size: entries per anchor (default ``8``).
        pool_size: candidates the neighbours are picked from (default ``4096``; capped at the
            storage's length): the larger, the closer the neighbours.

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
    """

    requires_shared_state = False

    def __init__(self, key: NestedKey = "observation", *, cluster_size: int = 8, pool_size: int = 4096) -> None:
        if int(cluster_size) < 1:
            raise ValueError(f"NeighbourhoodSampler: cluster_size must be >= 1, got {cluster_size}")
        if int(pool_size) < 1:
            raise ValueError(f"NeighbourhoodSampler: pool_size must be >= 1, got {pool_size}")
        self.key = key
        self.cluster_size = int(cluster_size)
        self.pool_size = int(pool_size)

    def sample(self, storage: Storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        length = len(storage)
        if length == 0:
            raise RuntimeError("NeighbourhoodSampler: cannot sample from an empty storage")
        device = getattr(storage, "device", None)
        gen_device = self._rng.device if self._rng is not None else None
        size = min(self.cluster_size, batch_size)
        num_clusters = -(-batch_size // size)
        if size == 1:
            return torch.randint(0, length, (batch_size,), generator=self._rng, device=gen_device).to(device), {}
        pool_size = max(min(self.pool_size, length), num_clusters)
        pool = torch.randint(0, length, (pool_size,), generator=self._rng, device=gen_device).to(device)
        features = storage.get(pool).get(self.key)
        features = features.reshape(pool_size, -1).float()
        features = features / features.std(0).clamp_min(1e-6) if pool_size > 1 else features
        distance = torch.cdist(features[:num_clusters], features)  # [clusters, pool]
        distance[torch.arange(num_clusters), torch.arange(num_clusters)] = -1.0  # the anchor comes first
        k = min(size, pool_size)
        nearest = distance.topk(k, dim=1, largest=False).indices  # [clusters, k], nearest first
        if k < size:  # fewer candidates than a cluster: repeat them, nearest first
            nearest = nearest.repeat(1, -(-size // k))[:, :size]
        return pool[nearest.reshape(-1)[:batch_size]], {}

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
