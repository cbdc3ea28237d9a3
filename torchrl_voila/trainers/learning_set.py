"""``LearningSet``: training minibatches drawn from a TorchRL storage and encoded per batch.

A data set on disk stays there: :func:`~torchrl_voila.data.load_transitions` maps its leaves
read-only, and training never builds an encoded copy of it. A :class:`LearningSet` holds the
raw rows (a ``TensorDict`` of those mappings, or any 1-D ``TensorDict``) and the function that
turns a handful of them into learning tuples. Its :meth:`~LearningSet.replay_buffer` is a
:class:`~torchrl.data.TensorDictReplayBuffer` over a :class:`~torchrl.data.TensorStorage` of
the raw rows, with the encoding as the buffer's transform, so each sampled minibatch is
gathered from the mapped files and encoded on its own; the statistics the networks
standardise with come from one streaming pass over chunks (:meth:`~LearningSet.moments`).
Memory is the minibatch, not the data set: an encoded Navigation row is 1,350 floats (one-hot
cells, unpacked bit masks) where its raw row is 121 bytes.

:func:`transition_tuples` is the learning set of the VOiLA stages: ``state``, ``action``,
``next_state``, ``observation`` (:func:`~torchrl_voila.data.flatten_transitions`) and
``transition_target``, what ``f_T`` samples (the step ``s' - s`` of the dynamic leaves, or
``s'``).
"""
from __future__ import annotations

from typing import Callable, Iterator, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import RandomSampler, TensorDictReplayBuffer, TensorStorage
from torchrl.data.replay_buffers.samplers import Sampler

from torchrl_voila.data.codec import SpecCodec, flatten_transitions
from torchrl_voila.modules.networks import FeatureMoments

__all__ = ["LearningSet", "transition_tuples"]

#: rows encoded at once by the streaming passes (statistics, teacher samples)
CHUNK_ROWS = 8192


class LearningSet:
    """Raw rows and their per-batch encoding: what a training stage samples from.

    Args:
        rows: a 1-D ``TensorDict`` of raw rows (e.g. memory-mapped leaves; never copied whole).
        encode: maps a ``TensorDict`` of rows to the learning tuples (default: the rows as they are).
        device: where encoded rows go (default: the rows' own).
        sources: ``{encoded key: (raw key, function)}``: where a sampler reading an encoded
            column finds it in the raw rows, and how to encode it alone (see :meth:`source`).

    Examples:
        >>> rows = TensorDict({"x": torch.arange(10.0).unsqueeze(-1)}, [10])  # 10 rows of 1 feature
        >>> data = LearningSet(rows, lambda td: TensorDict({"y": 2 * td["x"]}, td.batch_size))
        >>> len(data), data[3:5]["y"].flatten().tolist()
        (10, [6.0, 8.0])
        >>> buffer = data.replay_buffer(4, torch.Generator().manual_seed(0))
        >>> buffer.sample()["y"].shape
        torch.Size([4, 1])
        >>> float(data.moments(["y"])["y"].mean[0])  # one streaming pass
        9.0
    """

    def __init__(
        self,
        rows: TensorDictBase,
        encode: Callable[[TensorDictBase], TensorDictBase] | None = None,
        *,
        device: torch.device | str | None = None,
        sources: dict | None = None,
    ) -> None:
        if not isinstance(rows, TensorDictBase) or rows.batch_dims != 1:
            raise ValueError(f"LearningSet needs a 1-D TensorDict of rows, got {type(rows).__name__}"
                             f"{f' of batch {tuple(rows.batch_size)}' if isinstance(rows, TensorDictBase) else ''}")
        self.rows = rows
        self._encode = encode
        self.device = torch.device(device) if device is not None else rows.device
        self.sources = dict(sources or {})
        self._moments: dict = {}

    def __len__(self) -> int:
        return self.rows.batch_size[0]

    def encode(self, rows: TensorDictBase) -> TensorDictBase:
        """The learning tuples of ``rows`` (raw rows of this set), on :attr:`device`."""
        out = rows if self._encode is None else self._encode(rows)
        return out if self.device is None else out.to(self.device)

    def __getitem__(self, index) -> TensorDictBase:
        return self.encode(self.rows[index])

    def chunks(self, chunk_rows: int = CHUNK_ROWS) -> Iterator[TensorDictBase]:
        """The encoded rows in order, ``chunk_rows`` at a time."""
        for start in range(0, len(self), int(chunk_rows)):
            yield self[start : start + int(chunk_rows)]

    def moments(self, keys: Sequence[NestedKey], chunk_rows: int = CHUNK_ROWS) -> dict:
        """``{key: FeatureMoments}`` of encoded ``[N, D]`` columns over every row, from one pass over chunks (cached)."""
        missing = [key for key in keys if key not in self._moments]
        if missing:
            found = {}
            for chunk in self.chunks(chunk_rows):
                for key in missing:
                    column = chunk.get(key)
                    if key not in found:
                        found[key] = FeatureMoments(column.shape[-1])
                    found[key].update(column)
            self._moments.update(found)
        return {key: self._moments[key] for key in keys}

    def source(self, key: NestedKey) -> tuple[NestedKey, Callable | None]:
        """``(raw key, encoding)`` of encoded column ``key`` (``(key, None)`` when not declared)."""
        return self.sources.get(key, (key, None))

    def replay_buffer(self, batch_size: int, generator: torch.Generator,
                      sampler: Sampler | None = None) -> TensorDictReplayBuffer:
        """A buffer over a :class:`~torchrl.data.TensorStorage` of the raw rows (no copy) that
        encodes each sample (``RandomSampler`` unless ``sampler``; draws from ``generator``)."""
        return TensorDictReplayBuffer(
            storage=TensorStorage(self.rows),
            sampler=RandomSampler() if sampler is None else sampler,
            batch_size=batch_size,
            generator=generator,
            transform=self.encode,
        )


def transition_tuples(
    rows: TensorDictBase,
    state_codec: SpecCodec,
    observation_codec: SpecCodec,
    target_codec: SpecCodec,
    *,
    residual: bool,
    classes: bool = False,
    next_state_features: Callable[[TensorDictBase], torch.Tensor] | None = None,
    device: torch.device | str | None = None,
) -> LearningSet:
    """The VOiLA stages' learning set over raw transitions (TorchRL's ``"next"`` format).

    ``rows`` holds ``state``, ``action``, ``("next", "state")`` and ``("next", "observation")``
    (other leaves are left out, unread). Encoded rows hold ``state``, ``action``,
    ``next_state``, ``observation`` and ``transition_target``: ``next - state`` of the
    ``target_codec`` leaves when ``residual``, else their next value. Rows that also hold
    ``("next", "observation_key")`` (the task's observation ids, for a categorical observation
    model) pass it on as ``observation_key``. With ``classes`` (a categorical transition head; every
    ``target_codec`` leaf discrete) they also hold ``transition_classes`` and ``state_classes``,
    the class indices ``int64 [N, E]`` of the dynamic leaves of ``s'`` and ``s``
    (:meth:`~torchrl_voila.data.SpecCodec.encode_classes`), and for a discrete ``state_codec``
    ``state_class_onehot``, every class of ``s`` one-hot (:meth:`~torchrl_voila.data.SpecCodec.encode_class_onehot`). A sampler reading ``"observation"`` finds it as
    ``("next", "observation")``, encoded by ``observation_codec``. With ``next_state_features``
    (a function of the raw ``s'`` TensorDict to ``float[N, F]``, e.g. the problem's
    :meth:`~torchrl_voila.envs.POMDPModel.likelihood_features`) ``next_state`` is the encoding
    of ``s'`` followed by those ``F`` features: the likelihood stage's input.

    Examples:
        >>> from torchrl_voila.data import collect_transitions, load_transitions, state_codecs
        >>> from torchrl_voila.envs import make_model
        >>> import tempfile
        >>> folder = tempfile.mkdtemp()
        >>> _ = collect_transitions("floor_positioning", 64, folder, envs_per_worker=8, progress=False, verbose=False)
        >>> model, raw = make_model("floor_positioning"), load_transitions(folder).storage[:]
        >>> codecs = state_codecs(model)
        >>> data = transition_tuples(raw, codecs.input, SpecCodec(model.observation_spec), codecs.target,
        ...                          residual=True)
        >>> batch = data[:3]
        >>> sorted(batch.keys())
        ['action', 'next_state', 'observation', 'state', 'transition_target']
        >>> bool((batch["transition_target"] == batch["next_state"] - batch["state"]).all())
        True
    """
    keys = ("state", "action", ("next", "state"), ("next", "observation"))
    if classes:
        target_codec.class_layout()  # a clear error now, not in the first minibatch
    with_ids = ("next", "observation_key") in rows.keys(include_nested=True)
    absent = [key for key in keys if key not in rows.keys(include_nested=True)]
    if absent:
        raise KeyError(f"transition_tuples: the rows have no {absent}; they hold {sorted(map(str, rows.keys(True, True)))}")

    def encode(batch: TensorDictBase) -> TensorDict:
        tuples = flatten_transitions(batch, state_codec, observation_codec, target_codec=target_codec)
        target, now = tuples.pop("next_target"), tuples.pop("state_target")
        tuples["transition_target"] = target - now if residual else target
        if next_state_features is not None:
            extra = next_state_features(batch.get(("next", "state"))).to(tuples["next_state"].dtype)
            tuples["next_state"] = torch.cat([tuples["next_state"], extra], -1)
        if with_ids:
            tuples["observation_key"] = batch.get(("next", "observation_key")).reshape(batch.batch_size).long()
        if classes:
            tuples["transition_classes"] = target_codec.encode_classes(batch.get(("next", "state")))
            tuples["state_classes"] = target_codec.encode_classes(batch.get("state"))
            if state_codec.is_discrete:
                tuples["state_class_onehot"] = state_codec.encode_class_onehot(batch.get("state"))
        return tuples

    keys = keys + ((("next", "observation_key"),) if with_ids else ())
    return LearningSet(rows.select(*keys), encode, device=device,
                       sources={"observation": (("next", "observation"), observation_codec.encode)})
