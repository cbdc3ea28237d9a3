"""``SpecCodec``: the flat float-vector layout of a state or observation spec.

Networks learn on flat ``float32[N, D]`` vectors; models speak TensorDicts of specs. A codec
built from a spec (a :class:`~torchrl.data.Composite` state spec, or a plain tensor spec for
observations) maps one to the other: :meth:`SpecCodec.encode` concatenates the leaves in the
spec's key order, each flattened and cast to float; :meth:`SpecCodec.decode` splits a vector
back, reshapes each leaf, projects it into bounded specs (a learned sample may overshoot a
wall) and casts it back to the leaf's dtype (integer leaves are rounded).
"""
from __future__ import annotations

import math

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Composite, TensorSpec

__all__ = ["SpecCodec", "flatten_transitions"]


class SpecCodec:
    """Flatten a spec's leaves to one float vector per row, and back.

    Args:
        spec: a :class:`~torchrl.data.Composite` (possibly nested; encodes TensorDicts) or a
            single tensor spec (encodes tensors), without batch dims.

    Examples:
        >>> import torch
        >>> from torchrl.data import Bounded, Composite, Unbounded
        >>> spec = Composite(
        ...     position=Bounded(low=torch.zeros(2), high=torch.tensor([2.0, 1.0]), shape=(2,)),
        ...     velocity=Unbounded(shape=(3,)),
        ... )
        >>> codec = SpecCodec(spec)
        >>> codec.dim
        5
        >>> state = spec.rand((4,))
        >>> vec = codec.encode(state)
        >>> vec.shape
        torch.Size([4, 5])
        >>> back = codec.decode(vec)
        >>> bool((back["position"] == state["position"]).all())
        True
        >>> codec.decode(torch.full((1, 5), 9.0))["position"]
        tensor([[2., 1.]])
    """

    def __init__(self, spec: TensorSpec) -> None:
        self.spec = spec
        self.is_composite = isinstance(spec, Composite)
        if self.is_composite:
            keys = list(spec.keys(include_nested=True, leaves_only=True))
            if not keys:
                raise ValueError("SpecCodec needs a spec with at least one leaf; got an empty Composite")
            self.leaves = [(key, spec[key]) for key in keys]
        else:
            self.leaves = [(None, spec)]
        self.sizes = [max(1, math.prod(leaf.shape)) for _, leaf in self.leaves]
        self.dim = sum(self.sizes)

    @property
    def keys(self) -> list:
        """Leaf keys in vector order (``[None]`` for a non-composite spec)."""
        return [key for key, _ in self.leaves]

    def encode(self, value: TensorDictBase | torch.Tensor) -> torch.Tensor:
        """``float32[*batch, dim]`` from a TensorDict (composite spec) or tensor of ``[*batch, *shape]``."""
        parts = []
        for key, leaf in self.leaves:
            if key is None:
                if not isinstance(value, torch.Tensor):
                    raise TypeError(f"SpecCodec over a tensor spec encodes tensors, got {type(value).__name__}")
                tensor = value
            else:
                if not isinstance(value, TensorDictBase):
                    raise TypeError(f"SpecCodec over a Composite encodes TensorDicts, got {type(value).__name__}")
                tensor = value.get(key, None)
                if tensor is None:
                    raise KeyError(f"SpecCodec.encode: missing key {key!r}; expected {self.keys}")
            event_ndim = len(leaf.shape)
            batch = tensor.shape[: tensor.ndim - event_ndim]
            if tuple(tensor.shape[tensor.ndim - event_ndim:]) != tuple(leaf.shape):
                raise ValueError(
                    f"SpecCodec.encode: leaf {key!r} has shape {tuple(tensor.shape)}, expected "
                    f"[*batch, {', '.join(map(str, leaf.shape))}]"
                )
            # Explicit size, not -1: an empty batch (0 simulations) must encode too.
            parts.append(tensor.reshape(*batch, math.prod(leaf.shape)).float())
        return torch.cat(parts, dim=-1) if len(parts) > 1 else parts[0]

    def decode(self, vector: torch.Tensor, *, project: bool = True) -> TensorDict | torch.Tensor:
        """Inverse of :meth:`encode`; ``project`` clamps leaves into their spec's space."""
        if vector.shape[-1] != self.dim:
            raise ValueError(f"SpecCodec.decode: vector has last dim {vector.shape[-1]}, expected {self.dim}")
        batch = vector.shape[:-1]
        out = {}
        for (key, leaf), part in zip(self.leaves, vector.split(self.sizes, dim=-1)):
            tensor = part.reshape(*batch, *leaf.shape)
            if not leaf.dtype.is_floating_point:
                tensor = tensor.round()
            if project:
                tensor = _clamp_to_space(tensor, leaf)
            tensor = tensor.to(leaf.dtype)
            if key is None:
                return tensor
            out[key] = tensor
        td = TensorDict({}, batch_size=batch, device=vector.device)
        for key, tensor in out.items():
            td.set(key, tensor)
        return td

    def __repr__(self) -> str:
        return f"SpecCodec(dim={self.dim}, keys={self.keys})"


def _clamp_to_space(tensor: torch.Tensor, leaf: TensorSpec) -> torch.Tensor:
    space = getattr(leaf, "space", None)
    low, high = getattr(space, "low", None), getattr(space, "high", None)
    if low is not None and high is not None:  # Bounded
        return torch.maximum(torch.minimum(tensor, high.to(tensor)), low.to(tensor))
    n = getattr(space, "n", None)
    if isinstance(n, int):  # Categorical
        return tensor.clamp(0, n - 1)
    return tensor


def flatten_transitions(
    data: TensorDictBase,
    state_codec: SpecCodec,
    observation_codec: SpecCodec,
    *,
    state_key="state",
    action_key="action",
    next_state_key=("next", "state"),
    observation_key=("next", "observation"),
) -> TensorDict:
    """Flat learning tuples from recorded transitions (TorchRL's ``"next"`` format).

    Returns a TensorDict ``[N]`` with ``state`` and ``next_state`` (``float32[N, S]``),
    ``action`` (``int64[N]``) and ``observation`` (``float32[N, O]``: the observation emitted
    from ``next_state``), the tuples of the transition model ``(s, a, s')`` and of the
    observation model ``(s', a, o)``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Composite, Unbounded
        >>> codec = SpecCodec(Composite(position=Unbounded(shape=(2,))))
        >>> obs_codec = SpecCodec(Unbounded(shape=(4,)))
        >>> data = TensorDict({"state": {"position": torch.zeros(3, 2)}, "action": torch.zeros(3, dtype=torch.long),
        ...                    "next": {"state": {"position": torch.ones(3, 2)}, "observation": torch.ones(3, 4)}}, [3])
        >>> flatten_transitions(data, codec, obs_codec)["next_state"].shape
        torch.Size([3, 2])
    """
    if data.batch_dims != 1:
        data = data.reshape(-1)
    action = data.get(action_key)
    return TensorDict(
        {
            "state": state_codec.encode(data.get(state_key)),
            "action": action.reshape(data.batch_size).long(),
            "next_state": state_codec.encode(data.get(next_state_key)),
            "observation": observation_codec.encode(data.get(observation_key)),
        },
        batch_size=data.batch_size,
        device=data.device,
    )
