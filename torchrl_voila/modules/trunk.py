"""The trunk every VOiLA network is built on, and what the networks share.

:class:`ConditionalMLP` is an MLP on a main input ``x`` conditioned on a continuous vector
``cond``, a discrete action and optionally a diffusion time. Its first layer is a sum of
per-input projections (an action embedding plays the role of the one-hot columns of a
concatenating layer, so the two are the same function class); keeping the projections apart
lets a network compute a part once and broadcast it (:meth:`LikelihoodModel.pairwise_logits
<torchrl_voila.modules.LikelihoodModel.pairwise_logits>` scores ``N x M`` tuples without
``N x M`` concatenated inputs; ``grouped_logits`` computes the observation's part once per
filter update).

The base class of the networks (:meth:`as_module`, input checks, the condition's Fourier
features and the one :meth:`fit_normalization`) lives here too.
"""
from __future__ import annotations

from typing import Sequence

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_voila.envs.validation import POMDPInputError, check_action
from torchrl_voila.modules.features import fourier_encode, fourier_frequencies, sinusoidal_embedding

__all__ = ["ConditionalMLP"]


def _add_into(h: torch.Tensor, other: torch.Tensor) -> torch.Tensor:
    """``h + other`` written into ``h`` when the result has ``h``'s shape (``h`` a fresh
    intermediate, no autograd), else a new tensor (``other`` broadcasts ``h`` up)."""
    if torch.broadcast_shapes(h.shape, other.shape) == h.shape:
        return h.add_(other)
    return h + other


def _check_features(owner: str, name: str, value, batch: torch.Size, dim: int) -> None:
    """Shape/dtype check of a feature tensor ``[*batch, dim]`` (one place for the networks)."""
    if not isinstance(value, torch.Tensor):
        raise POMDPInputError(f"{owner}: {name} must be a torch.Tensor, got {type(value).__name__}")
    if not value.dtype.is_floating_point:
        raise POMDPInputError(f"{owner}: {name} must be a floating-point tensor, got dtype {value.dtype}")
    expected = torch.Size(batch) + (dim,)
    if value.shape != expected:
        raise POMDPInputError(
            f"{owner}: {name} has shape {tuple(value.shape)}, expected {tuple(expected)} "
            f"(batch {tuple(batch)} + feature dim {dim})"
        )


class _hybridmethod:
    """A method that works on the class (build, then wrap) and on an instance (wrap)."""

    def __init__(self, func):
        self.func = func

    def __get__(self, obj, owner):
        def bound(*args, **kwargs):
            return self.func(owner, obj, *args, **kwargs)

        bound.__doc__ = self.func.__doc__
        bound.__name__ = self.func.__name__
        return bound


class _Wrappable(nn.Module):
    """Shared :meth:`as_module` and input checks of the VOiLA networks."""

    #: Default TensorDict keys of :meth:`as_module`; subclasses override.
    default_in_keys: tuple = ()
    default_out_keys: tuple = ()
    #: Range-check action ids (reads values: a device sync on CUDA; hot paths may turn it off).
    check_input_values: bool = True
    #: The :class:`~torchrl_voila.modules.FeatureNormalizer` attributes that
    #: :meth:`fit_normalization` fits, in the order of its arguments; subclasses set it.
    normalized_inputs: tuple = ()

    def fit_normalization(self, *data):
        """Fit the standardisation statistics to training data (before training); returns ``self``.

        One argument per entry of :attr:`normalized_inputs`, in that order: a tensor
        ``[..., dim]`` or a :class:`~torchrl_voila.modules.FeatureMoments`; ``None`` (or a
        missing trailing argument) leaves that normaliser as it is, as does a 0-wide input.
        """
        if len(data) > len(self.normalized_inputs):
            raise TypeError(f"{self.name}.fit_normalization takes at most {len(self.normalized_inputs)} inputs "
                            f"({', '.join(self.normalized_inputs)}), got {len(data)}")
        for value, attr in zip(data, self.normalized_inputs):
            normalizer = getattr(self, attr)
            if value is not None and normalizer.dim:
                normalizer.fit(value)
        return self

    @property
    def name(self) -> str:  # read by the shared validation helpers
        return type(self).__name__

    @_hybridmethod
    def as_module(
        cls,
        self,
        *args,
        in_keys: Sequence | None = None,
        out_keys: Sequence | None = None,
        **kwargs,
    ) -> TensorDictModule:
        """Wrap in a :class:`~tensordict.nn.TensorDictModule` reading ``in_keys``, writing ``out_keys``.

        On an instance it wraps that network; on the class, ``args``/``kwargs`` build a new one.
        ``in_keys`` are matched positionally to :meth:`forward`'s arguments.
        """
        if self is None:
            self = cls(*args, **kwargs)
        elif args or kwargs:
            raise TypeError(f"{cls.__name__}.as_module on an instance takes only in_keys/out_keys")
        in_keys = list(self.default_in_keys if in_keys is None else in_keys)
        out_keys = list(self.default_out_keys if out_keys is None else out_keys)
        if len(in_keys) != len(self.default_in_keys):
            raise ValueError(
                f"{cls.__name__}.as_module needs {len(self.default_in_keys)} in_keys "
                f"(for {list(self.default_in_keys)}), got {in_keys}"
            )
        if len(out_keys) != 1:
            raise ValueError(f"{cls.__name__}.as_module needs exactly one out_key, got {out_keys}")
        return TensorDictModule(self, in_keys=in_keys, out_keys=out_keys)

    def _register_cond_features(self, cond_dim: int, fourier_features: int, fourier_scale: float) -> int:
        """Set up the condition's Fourier features (a fixed buffer); return the first layer's cond width."""
        if int(fourier_features) != fourier_features or fourier_features < 0:
            raise ValueError(f"{self.name}: cond_fourier_features must be an integer >= 0, got {fourier_features}")
        self.cond_fourier_features = int(fourier_features) if cond_dim else 0
        if self.cond_fourier_features:
            frequencies = fourier_frequencies(cond_dim, self.cond_fourier_features, fourier_scale,
                                              torch.Generator().manual_seed(0))
            self.register_buffer("cond_frequencies", frequencies)
        return cond_dim + 2 * self.cond_fourier_features

    def _encode_cond(self, cond):
        """First-layer input of ``cond``: standardised with ``self.cond_normalizer``, then its
        Fourier features when the network has them (``None`` when there is no condition)."""
        if not self.cond_dim:
            return None
        z = self.cond_normalizer.normalize(cond)
        return fourier_encode(z, self.cond_frequencies) if self.cond_fourier_features else z

    def _check_action(self, action, batch: torch.Size | None = None) -> torch.Size:
        if not isinstance(action, torch.Tensor):
            raise POMDPInputError(f"{self.name}: action must be a torch.Tensor, got {type(action).__name__}")
        batch = action.shape if batch is None else batch
        check_action(self, action, batch, values=self.check_input_values)
        return batch


class ConditionalMLP(_Wrappable):
    """MLP ``y = g(x, cond, a[, t])``: the common trunk of every VOiLA network.

    Layer 1 is ``W_x x + W_c cond + E[a] (+ W_t emb(t))`` (the action embedding ``E`` is the
    per-action bias); then ``num_layers - 1`` hidden ``SiLU -> Linear`` layers and a linear
    output. Inputs may carry any leading batch shape (the action's shape).

    Args:
        in_dim: size of the main input ``x`` (0 for none).
        out_dim: output size.
        num_actions: number of discrete actions.
        cond_dim: size of the conditioning vector (0 for none).
        hidden_dim: width of the hidden layers.
        num_layers: number of hidden layers (>= 1).
        time_embedding_dim: size of the sinusoidal embedding of ``t`` (0: no time input).

    Examples:
        >>> net = ConditionalMLP(2, 3, num_actions=4, cond_dim=5, hidden_dim=16)
        >>> net(torch.randn(7, 2), torch.randn(7, 5), torch.randint(4, (7,))).shape
        torch.Size([7, 3])
    """

    default_out_keys = ("output",)

    @property
    def default_in_keys(self) -> tuple:  # forward's arguments: t only when time-conditioned
        return ("x", "cond", "action") + (("time",) if self.time_embedding_dim else ())

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        *,
        num_actions: int,
        cond_dim: int,
        hidden_dim: int = 256,
        num_layers: int = 3,
        time_embedding_dim: int = 0,
    ) -> None:
        super().__init__()
        for arg, value, low in (
            ("in_dim", in_dim, 0),
            ("out_dim", out_dim, 1),
            ("num_actions", num_actions, 1),
            ("cond_dim", cond_dim, 0),
            ("hidden_dim", hidden_dim, 1),
            ("num_layers", num_layers, 1),
            ("time_embedding_dim", time_embedding_dim, 0),
        ):
            if int(value) != value or value < low:
                raise ValueError(f"ConditionalMLP: {arg} must be an integer >= {low}, got {value}")
        if time_embedding_dim % 2:
            raise ValueError(f"ConditionalMLP: time_embedding_dim must be even, got {time_embedding_dim}")
        self.in_dim, self.out_dim, self.cond_dim = int(in_dim), int(out_dim), int(cond_dim)
        self.num_actions, self.time_embedding_dim = int(num_actions), int(time_embedding_dim)
        self.input_projection = nn.Linear(in_dim, hidden_dim, bias=False) if in_dim else None
        self.cond_projection = nn.Linear(cond_dim, hidden_dim, bias=False) if cond_dim else None
        self.action_embedding = nn.Embedding(num_actions, hidden_dim)
        self.time_projection = (
            nn.Linear(time_embedding_dim, hidden_dim, bias=False) if time_embedding_dim else None
        )
        layers: list[nn.Module] = []
        for _ in range(num_layers - 1):
            layers += [nn.SiLU(), nn.Linear(hidden_dim, hidden_dim)]
        layers += [nn.SiLU(), nn.Linear(hidden_dim, out_dim)]
        self.body = nn.Sequential(*layers)

    def check_inputs(self, x, cond, action, t=None) -> torch.Size:
        """Raise :class:`POMDPInputError` on wrong shapes/dtypes; return the batch shape."""
        batch = self._check_action(action)
        if self.in_dim:
            _check_features(self.name, "x", x, batch, self.in_dim)
        if self.cond_dim:
            _check_features(self.name, "cond", cond, batch, self.cond_dim)
        if self.time_embedding_dim:
            if not isinstance(t, torch.Tensor) or t.shape != batch or not t.dtype.is_floating_point:
                raise POMDPInputError(
                    f"{self.name}: t must be a float tensor of shape {tuple(batch)}, got "
                    f"{tuple(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__}"
                )
        return batch

    def project_input(self, x: torch.Tensor) -> torch.Tensor | float:
        """First-layer contribution of ``x`` (unchecked)."""
        return self.input_projection(x) if self.input_projection is not None else 0.0

    def project_condition(self, cond, action, t=None) -> torch.Tensor:
        """First-layer contribution of ``cond``, ``action`` and ``t`` (unchecked; a fresh tensor)."""
        h = self.action_embedding(action)
        add = _add_into if not torch.is_grad_enabled() else torch.add
        if self.cond_projection is not None:
            h = add(h, self.cond_projection(cond))
        if self.time_projection is not None:
            h = add(h, self.time_projection(sinusoidal_embedding(t, self.time_embedding_dim)))
        return h

    def run_body(self, h: torch.Tensor) -> torch.Tensor:
        """The layers after the first, on the first layer's pre-activation ``h`` (unchecked).

        Without autograd the activations overwrite ``h``, which must then be a tensor nobody
        else holds (a fresh first-layer sum): at 20K particles, a new buffer per activation
        costs about as much as the activation itself.
        """
        if torch.is_grad_enabled():
            return self.body(h)
        for layer in self.body:
            h = nn.functional.silu(h, inplace=True) if isinstance(layer, nn.SiLU) else layer(h)
        return h

    def first_layer(self, x, cond, action, t=None) -> torch.Tensor:
        """``W_x x + W_c cond + E[a] (+ W_t emb(t))``, unchecked."""
        h = self.project_condition(cond, action, t)
        x_part = self.project_input(x)
        if not isinstance(x_part, torch.Tensor):
            return h
        return _add_into(h, x_part) if not torch.is_grad_enabled() else h + x_part

    def forward(self, x, cond, action, t=None) -> torch.Tensor:
        self.check_inputs(x, cond, action, t)
        return self.run_body(self.first_layer(x, cond, action, t))
