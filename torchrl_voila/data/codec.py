"""``SpecCodec``: the flat float-vector layout of a state or observation spec.

Networks learn on flat ``float32[N, D]`` vectors; models speak TensorDicts of specs. A codec
built from a spec (a :class:`~torchrl.data.Composite` state spec, or a plain tensor spec for
observations) maps one to the other: :meth:`SpecCodec.encode` concatenates the leaves, each
flattened and cast to float in the encoding its kind calls for; :meth:`SpecCodec.decode`
splits a vector back. The kind of a leaf comes from its spec:

* **categorical** (:class:`~torchrl.data.Categorical` of an integer dtype, e.g. a cell id):
  one-hot, ``n`` features per element, decoded by argmax. A number would put cell 12 "between"
  cells 11 and 13, which a diffusion model then interpolates.
* **bits** (:class:`~torchrl.data.Binary`, or any ``bool`` leaf): one 0/1 feature per element,
  decoded by thresholding at 0.5.
* **bitmask** (integer words declared in ``bitmasks``, e.g. Navigation's row masks): each word
  unpacked to its bits, decoded by threshold and re-packed. Diffusion over a packed integer
  would be meaningless: neighbouring values differ in unrelated cells.
* **one-hot** (:class:`~torchrl.data.OneHot`): as is, decoded by argmax.
* **continuous** (every other leaf): the value itself; decoding projects it into bounded specs
  (a learned sample may overshoot a wall) and rounds integer leaves.

A codec whose leaves are all *discrete* also has a class layout (:meth:`SpecCodec.class_layout`):
each element of a leaf is one categorical variable (a cell id: ``n`` classes; a bit, or a bit of
a bit mask: 2; a one-hot row: its width; a bounded integer such as MARS's coordinates: its
``high - low + 1`` values), and :meth:`SpecCodec.encode_classes` / :meth:`SpecCodec.decode_classes`
map a TensorDict to the class index of every element and back. That is what a categorical
transition head (:class:`~torchrl_voila.modules.TransitionClassifier`) predicts.

:func:`state_codecs` builds the two codecs a learned transition needs from a model's leaf
declarations (:attr:`~torchrl_voila.envs.model.POMDPModel.state_leaf_roles`): the network
*input* (dynamic leaves, then static ones; derived leaves are left out) and the *target*
(dynamic leaves only, a prefix of the input).
"""
from __future__ import annotations

import math
from typing import Mapping, NamedTuple, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Categorical, Composite, OneHot, TensorSpec

__all__ = ["ClassLayout", "SpecCodec", "StateCodecs", "flatten_transitions", "state_codecs"]

#: the roles a problem may declare for a state leaf (every other leaf is dynamic: learned)
LEAF_ROLES = ("static", "derived")
#: the most values a bounded integer leaf may take to count as discrete (a class per value)
MAX_INTEGER_CLASSES = 4096


def _leaf_kind(key, leaf: TensorSpec, bitmasks: Mapping) -> tuple[str, int]:
    """``(kind, features per element)`` of one leaf."""
    if key in bitmasks:
        bits = bitmasks[key]
        if int(bits) != bits or not 1 <= bits <= 62 or leaf.dtype.is_floating_point or leaf.dtype == torch.bool:
            raise ValueError(f"SpecCodec: bitmask leaf {key!r} needs an integer dtype and 1..62 bits, got "
                             f"{leaf.dtype} with {bits!r} bits")
        return "bitmask", int(bits)
    if isinstance(leaf, OneHot):
        return "onehot", 1
    if isinstance(leaf, Binary) or leaf.dtype == torch.bool:
        return "bits", 1
    if type(leaf) is Categorical and not leaf.dtype.is_floating_point:  # not MultiCategorical: numeric
        return "categorical", int(leaf.space.n)
    return "continuous", 1


class ClassLayout(NamedTuple):
    """The categorical variables of a discrete codec (:meth:`SpecCodec.class_layout`), in vector order."""

    #: classes of each element (one entry per categorical variable)
    num_classes: tuple
    #: elements of each leaf, in the codec's leaf order (they sum to ``len(num_classes)``)
    leaf_sizes: tuple
    #: the codec's leaf keys, one per entry of ``leaf_sizes``
    keys: tuple


def _integer_range(leaf: TensorSpec) -> tuple[torch.Tensor, torch.Tensor] | None:
    """``(low, high)`` of a bounded integer leaf with at most :data:`MAX_INTEGER_CLASSES` values per element."""
    space = getattr(leaf, "space", None)
    low, high = getattr(space, "low", None), getattr(space, "high", None)
    if leaf.dtype.is_floating_point or leaf.dtype == torch.bool or low is None or high is None:
        return None
    low, high = torch.as_tensor(low).expand(leaf.shape), torch.as_tensor(high).expand(leaf.shape)
    if not (torch.isfinite(low.double()).all() and torch.isfinite(high.double()).all()):
        return None
    if int((high - low).max()) + 1 > MAX_INTEGER_CLASSES:
        return None
    return low.long(), high.long()


class SpecCodec:
    """Flatten a spec's leaves to one float vector per row, and back, by the kind of each leaf.

    Args:
        spec: a :class:`~torchrl.data.Composite` (possibly nested; encodes TensorDicts) or a
            single tensor spec (encodes tensors), without batch dims.
        keys: the leaves to encode, in vector order (default: every leaf, in the spec's order).
        bitmasks: ``{key: bits}`` of integer leaves that are bit masks (encoded as their bits).

    Examples:
        >>> import torch
        >>> from torchrl.data import Bounded, Categorical, Composite, Unbounded
        >>> spec = Composite(
        ...     position=Bounded(low=torch.zeros(2), high=torch.tensor([2.0, 1.0]), shape=(2,)),
        ...     cell=Categorical(3, shape=()),
        ...     rows=Bounded(0, 15, shape=(2,), dtype=torch.int16),
        ... )
        >>> codec = SpecCodec(spec, bitmasks={"rows": 4})
        >>> codec.dim  # 2 continuous + 3 one-hot + 2 words of 4 bits
        13
        >>> state = spec.rand((4,))
        >>> vec = codec.encode(state)
        >>> vec.shape
        torch.Size([4, 13])
        >>> back = codec.decode(vec)
        >>> all(bool((back[k] == state[k]).all()) for k in ("position", "cell", "rows"))
        True
        >>> far = codec.decode(torch.full((1, 13), 9.0))  # projected into the spec
        >>> far["position"], far["rows"]
        (tensor([[2., 1.]]), tensor([[15, 15]], dtype=torch.int16))
    """

    def __init__(self, spec: TensorSpec, *, keys: Sequence | None = None, bitmasks: Mapping | None = None) -> None:
        self.spec = spec
        self.is_composite = isinstance(spec, Composite)
        bitmasks = dict(bitmasks or {})
        if self.is_composite:
            all_keys = list(spec.keys(include_nested=True, leaves_only=True))
            keys = all_keys if keys is None else list(keys)
            unknown = [key for key in list(keys) + list(bitmasks) if key not in all_keys]
            if unknown:
                raise KeyError(f"SpecCodec: keys {unknown} are not leaves of the spec; its leaves are {all_keys}")
            if not keys:
                raise ValueError("SpecCodec needs at least one leaf to encode; got an empty Composite or keys=[]")
            self.leaves = [(key, spec[key]) for key in keys]
        else:
            if keys is not None or bitmasks:
                raise ValueError("SpecCodec: keys= and bitmasks= apply to a Composite spec only")
            self.leaves = [(None, spec)]
        self.kinds = [_leaf_kind(key, leaf, bitmasks) for key, leaf in self.leaves]
        self.sizes = [max(1, math.prod(leaf.shape)) * width for (_, leaf), (_, width) in zip(self.leaves, self.kinds)]
        self.dim = sum(self.sizes)
        #: per leaf, ``(elements, classes per element [elements], offset per element [elements])``
        #: of its class layout, or ``None`` for a continuous leaf (see :meth:`class_layout`)
        self._classes = [self._leaf_classes(leaf, kind, width) for (_, leaf), (kind, width) in
                         zip(self.leaves, self.kinds)]
        # The layout is fixed by the spec: built once here, not on every encode / decode (hot paths).
        self._layout = None
        self._class_starts = None  # int64 [E]: where each element's classes start in encode_class_onehot
        if self.is_discrete:
            self._layout = ClassLayout(
                num_classes=tuple(int(c) for _, classes, _ in self._classes for c in classes.tolist()),
                leaf_sizes=tuple(int(count) for count, _, _ in self._classes),
                keys=tuple(self.keys),
            )
            counts = torch.tensor(self._layout.num_classes, dtype=torch.long)
            self._class_starts = torch.cumsum(counts, 0) - counts

    @staticmethod
    def _leaf_classes(leaf: TensorSpec, kind: str, width: int):
        elements = max(1, math.prod(leaf.shape))
        if kind in ("categorical", "bits", "bitmask"):
            count = elements * (width if kind == "bitmask" else 1)
            classes = width if kind == "categorical" else 2
            return count, torch.full((count,), classes, dtype=torch.long), torch.zeros(count, dtype=torch.long)
        if kind == "onehot":
            count = max(1, math.prod(leaf.shape[:-1]))
            return count, torch.full((count,), int(leaf.shape[-1]), dtype=torch.long), torch.zeros(count,
                                                                                                    dtype=torch.long)
        bounds = _integer_range(leaf)
        if bounds is None:
            return None
        low, high = (bound.reshape(elements).cpu() for bound in bounds)
        return elements, high - low + 1, low

    @property
    def is_discrete(self) -> bool:
        """Every leaf is a categorical variable per element (see :meth:`class_layout`)."""
        return all(info is not None for info in self._classes)

    @property
    def continuous_keys(self) -> list:
        """The leaves without a class layout (floating point, unbounded or too wide integers)."""
        return [key for (key, _), info in zip(self.leaves, self._classes) if info is None]

    def class_layout(self) -> ClassLayout:
        """Each leaf element as one categorical variable (the module docstring); raises
        ``ValueError`` naming the continuous leaves of a codec that is not :attr:`is_discrete`.

        Examples:
            >>> import torch
            >>> from torchrl.data import Binary, Bounded, Categorical, Composite
            >>> spec = Composite(cell=Categorical(5, shape=()), bits=Binary(n=3, shape=(3,)),
            ...                  x=Bounded(-1, 4, shape=(2,), dtype=torch.int16))
            >>> layout = SpecCodec(spec).class_layout()
            >>> layout.num_classes, layout.leaf_sizes
            ((5, 2, 2, 2, 6, 6), (1, 3, 2))
            >>> state = spec.rand((4,))
            >>> classes = SpecCodec(spec).encode_classes(state)
            >>> classes.shape, int(classes[:, 4:].min()) >= 0   # x = -1 is class 0
            (torch.Size([4, 6]), True)
            >>> back = SpecCodec(spec).decode_classes(classes)
            >>> all(bool((back[k] == state[k]).all()) for k in ("cell", "bits", "x"))
            True
        """
        if self._layout is None:
            raise ValueError(f"SpecCodec.class_layout: leaves {self.continuous_keys} are continuous (not categorical, "
                             f"bits, one-hot, or integers bounded to at most {MAX_INTEGER_CLASSES} values)")
        return self._layout

    def encode_classes(self, value: TensorDictBase) -> torch.Tensor:
        """``int64[*batch, E]``: the class index of every element (:meth:`class_layout`) of ``value``."""
        self.class_layout()  # the check, with its message
        parts = []
        for (key, leaf), (kind, width), (count, _, offset) in zip(self.leaves, self.kinds, self._classes):
            tensor = value if key is None else value.get(key)
            batch = tensor.shape[: tensor.ndim - len(leaf.shape)]
            if kind == "onehot":
                flat = tensor.reshape(*batch, count, leaf.shape[-1]).argmax(-1)
            else:
                flat = tensor.reshape(*batch, math.prod(leaf.shape)).long()
                if kind == "bitmask":
                    flat = (flat.unsqueeze(-1) >> torch.arange(width, device=flat.device)) & 1
                    flat = flat.reshape(*batch, count)
                elif kind not in ("categorical", "bits"):
                    flat = flat - offset.to(flat.device)
            parts.append(flat.long())
        return torch.cat(parts, dim=-1) if len(parts) > 1 else parts[0]

    def encode_class_onehot(self, value: TensorDictBase) -> torch.Tensor:
        """``float32[*batch, sum(num_classes)]``: every element's class (:meth:`encode_classes`) one-hot.

        Unlike :meth:`encode`, a bounded integer (MARS's coordinates) or a bit is one feature
        per value, so "this agent is in column 3" is one feature, not a number to compare.

        Examples:
            >>> import torch
            >>> from torchrl.data import Bounded, Composite
            >>> codec = SpecCodec(Composite(x=Bounded(-1, 1, shape=(2,), dtype=torch.int16)))
            >>> codec.encode_class_onehot(TensorDict({"x": torch.tensor([[-1, 1]], dtype=torch.int16)}, [1]))
            tensor([[1., 0., 0., 0., 0., 1.]])
        """
        classes = self.encode_classes(value)
        width = sum(self._layout.num_classes)
        out = torch.zeros(*classes.shape[:-1], width, device=classes.device)
        return out.scatter_(-1, classes + self._class_starts.to(classes.device), 1.0)

    def decode_classes(self, classes: torch.Tensor) -> TensorDict | torch.Tensor:
        """Inverse of :meth:`encode_classes`: a TensorDict (a tensor for a non-composite spec)."""
        layout = self.class_layout()
        if classes.shape[-1] != len(layout.num_classes):
            raise ValueError(f"SpecCodec.decode_classes: last dim {classes.shape[-1]}, expected "
                             f"{len(layout.num_classes)} elements")
        batch = classes.shape[:-1]
        out = {}
        for (key, leaf), (kind, width), (_, _, offset), part in zip(
                self.leaves, self.kinds, self._classes, classes.split(list(layout.leaf_sizes), dim=-1)):
            part = part.long()
            if kind == "onehot":
                tensor = torch.nn.functional.one_hot(part, leaf.shape[-1]).reshape(*batch, *leaf.shape)
            elif kind == "bitmask":
                bits = part.reshape(*batch, *leaf.shape, width)
                tensor = (bits << torch.arange(width, device=part.device)).sum(-1)
            else:
                if kind not in ("categorical", "bits"):
                    part = part + offset.to(part.device)
                tensor = part.reshape(*batch, *leaf.shape)
            tensor = tensor.to(leaf.dtype)
            if key is None:
                return tensor
            out[key] = tensor
        return _leaves_to_tensordict(out, batch, classes.device)

    @property
    def keys(self) -> list:
        """Leaf keys in vector order (``[None]`` for a non-composite spec)."""
        return [key for key, _ in self.leaves]

    def encode(self, value: TensorDictBase | torch.Tensor) -> torch.Tensor:
        """``float32[*batch, dim]`` from a TensorDict (composite spec) or tensor of ``[*batch, *shape]``."""
        parts = []
        for (key, leaf), (kind, width) in zip(self.leaves, self.kinds):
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
            # Explicit sizes, not -1: an empty batch (0 simulations) must encode too.
            flat = tensor.reshape(*batch, math.prod(leaf.shape))
            if kind == "categorical":
                flat = torch.nn.functional.one_hot(flat.long(), width)
            elif kind == "bitmask":
                shifts = torch.arange(width, device=flat.device)
                flat = (flat.long().unsqueeze(-1) >> shifts) & 1
            parts.append(flat.reshape(*batch, math.prod(leaf.shape) * width).float())
        return torch.cat(parts, dim=-1) if len(parts) > 1 else parts[0]

    def decode(self, vector: torch.Tensor, *, project: bool = True) -> TensorDict | torch.Tensor:
        """Inverse of :meth:`encode`; ``project`` clamps continuous leaves into their spec's space
        (discrete leaves always decode into it: argmax or threshold)."""
        if vector.shape[-1] != self.dim:
            raise ValueError(f"SpecCodec.decode: vector has last dim {vector.shape[-1]}, expected {self.dim}")
        batch = vector.shape[:-1]
        out = {}
        for (key, leaf), (kind, width), part in zip(self.leaves, self.kinds, vector.split(self.sizes, dim=-1)):
            if kind == "categorical":
                tensor = part.reshape(*batch, *leaf.shape, width).argmax(-1)
            elif kind == "bitmask":
                bits = (part.reshape(*batch, *leaf.shape, width) > 0.5).long()
                tensor = (bits << torch.arange(width, device=part.device)).sum(-1)
            elif kind == "bits":
                tensor = part.reshape(*batch, *leaf.shape) > 0.5
            elif kind == "onehot":
                tensor = part.reshape(*batch, *leaf.shape)
                tensor = torch.nn.functional.one_hot(tensor.argmax(-1), leaf.shape[-1])
            else:
                tensor = part.reshape(*batch, *leaf.shape)
                if not leaf.dtype.is_floating_point:
                    tensor = tensor.round()
                if project:
                    tensor = _clamp_to_space(tensor, leaf)
            tensor = tensor.to(leaf.dtype)
            if key is None:
                return tensor
            out[key] = tensor
        return _leaves_to_tensordict(out, batch, vector.device)

    def __repr__(self) -> str:
        return f"SpecCodec(dim={self.dim}, keys={self.keys})"


def _leaves_to_tensordict(leaves: dict, batch, device) -> TensorDict:
    """A TensorDict of ``batch`` from ``{key: tensor}`` (nested keys set as nested entries)."""
    td = TensorDict({}, batch_size=batch, device=device)
    for key, tensor in leaves.items():
        td.set(key, tensor)
    return td


def _clamp_to_space(tensor: torch.Tensor, leaf: TensorSpec) -> torch.Tensor:
    space = getattr(leaf, "space", None)
    low, high = getattr(space, "low", None), getattr(space, "high", None)
    if low is not None and high is not None:  # Bounded
        return torch.maximum(torch.minimum(tensor, high.to(tensor)), low.to(tensor))
    n = getattr(space, "n", None)
    if isinstance(n, int):  # a numeric discrete leaf (MultiCategorical)
        return tensor.clamp(0, n - 1)
    return tensor


class StateCodecs(NamedTuple):
    """The codecs of a learned transition over a model's state (:func:`state_codecs`)."""

    #: network input: dynamic leaves, then static ones (what f_T, f_Z and l are conditioned on)
    input: SpecCodec
    #: f_T's sample: the dynamic leaves only, the first ``target.dim`` features of ``input``
    target: SpecCodec
    #: leaves a step copies unchanged from ``s`` to ``s'``
    static_keys: tuple
    #: leaves the problem recomputes from the others (:meth:`POMDPModel.derive_state`)
    derived_keys: tuple


def state_codecs(model) -> StateCodecs:
    """The input and target codecs of a learned model of ``model``'s state, from its declarations.

    ``model.state_leaf_roles`` names the leaves that are ``"static"`` (a step never changes
    them) or ``"derived"`` (a function of the others); every other leaf is dynamic, the
    transition's to learn. ``model.state_bitmasks`` names the leaves that are bit masks.

    Examples:
        >>> from torchrl_voila.envs.problems import Navigation
        >>> codecs = state_codecs(Navigation())
        >>> codecs.input.dim, codecs.target.dim  # 169 one-hot cells + 2 x 169 map bits; the cell
        (507, 169)
        >>> codecs.static_keys, codecs.derived_keys
        (('occupancy', 'known_obstacles'), ('goal_distance',))
    """
    spec = model.state_spec
    leaves = list(spec.keys(include_nested=True, leaves_only=True))
    roles = dict(getattr(model, "state_leaf_roles", {}) or {})
    unknown = [key for key in roles if key not in leaves]
    bad = {key: role for key, role in roles.items() if role not in LEAF_ROLES}
    if unknown or bad:
        raise ValueError(
            f"{model.name}.state_leaf_roles: {f'keys {unknown} are not state leaves ({leaves}); ' if unknown else ''}"
            f"{f'roles {bad} are not among {LEAF_ROLES}' if bad else ''}".rstrip("; ")
        )
    dynamic = [key for key in leaves if key not in roles]
    if not dynamic:
        raise ValueError(f"{model.name}: every state leaf is static or derived; a learned transition has nothing to learn")
    static = tuple(key for key in leaves if roles.get(key) == "static")
    derived = tuple(key for key in leaves if roles.get(key) == "derived")
    bitmasks = dict(getattr(model, "state_bitmasks", {}) or {})
    bitmasks_used = {key: bits for key, bits in bitmasks.items() if key not in derived}
    return StateCodecs(
        input=SpecCodec(spec, keys=dynamic + list(static), bitmasks=bitmasks_used),
        target=SpecCodec(spec, keys=dynamic, bitmasks={k: b for k, b in bitmasks_used.items() if k in dynamic}),
        static_keys=static,
        derived_keys=derived,
    )


def flatten_transitions(
    data: TensorDictBase,
    state_codec: SpecCodec,
    observation_codec: SpecCodec,
    *,
    target_codec: SpecCodec | None = None,
    state_key="state",
    action_key="action",
    next_state_key=("next", "state"),
    observation_key=("next", "observation"),
) -> TensorDict:
    """Flat learning tuples from recorded transitions (TorchRL's ``"next"`` format).

    Returns a TensorDict ``[N]`` with ``state`` and ``next_state`` (``float32[N, S]``),
    ``action`` (``int64[N]``) and ``observation`` (``float32[N, O]``: the observation emitted
    from ``next_state``), the tuples of the transition model ``(s, a, s')`` and of the
    observation model ``(s', a, o)``. With ``target_codec`` (the dynamic leaves,
    :func:`state_codecs`) it adds ``state_target`` and ``next_target``, what ``f_T`` learns.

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
    state, next_state = data.get(state_key), data.get(next_state_key)
    columns = {
        "state": state_codec.encode(state),
        "action": action.reshape(data.batch_size).long(),
        "next_state": state_codec.encode(next_state),
        "observation": observation_codec.encode(data.get(observation_key)),
    }
    if target_codec is not None:
        columns["state_target"] = target_codec.encode(state)
        columns["next_target"] = target_codec.encode(next_state)
    return TensorDict(columns, batch_size=data.batch_size, device=data.device)
