"""The MLPs of VOiLA's learned POMDP model (paper section III-B-2).

All four networks share one trunk, :class:`ConditionalMLP`: an MLP on a main input ``x``
conditioned on a continuous vector ``cond``, a discrete action and optionally a diffusion time.
The first layer is a sum of per-input projections (an action embedding plays the role of the
one-hot columns of a concatenating layer, so the two are the same function class); keeping the
projections apart lets :meth:`LikelihoodModel.pairwise_logits` score all ``N x M`` tuples of a
batch without materialising ``N x M`` concatenated inputs.

- :class:`Denoiser`: ``v_hat(x_t, t, cond, a)``, the v-prediction diffusion network (T: sample
  ``s'``, cond ``s``; Z: sample ``o``, cond ``s'``).
- :class:`Generator`: the distilled one-pass sampler ``f(cond, a, omega)``, ``omega ~ N(0, I)``
  (the paper's ``f_T(s, a, omega_T)`` and ``f_Z(s', a, omega_Z)``).
- :class:`LikelihoodModel`: the unnormalised log-likelihood ``l(s', a, o)``.

Every network stores per-feature standardisation statistics (:class:`FeatureNormalizer`,
identity until :meth:`fit_normalization` is called): inputs and outputs are in data units, the
networks work in standardised units, and the statistics travel in the ``state_dict``.
Each has :meth:`as_module` to wrap it in a :class:`~tensordict.nn.TensorDictModule`.
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_voila.envs.validation import POMDPInputError, check_action

__all__ = [
    "ConditionalMLP",
    "Denoiser",
    "FeatureMoments",
    "FeatureNormalizer",
    "Generator",
    "LikelihoodEnsemble",
    "LikelihoodModel",
    "fourier_encode",
    "fourier_frequencies",
    "sinusoidal_embedding",
]


def sinusoidal_embedding(t: torch.Tensor, dim: int, max_frequency: float = 1000.0) -> torch.Tensor:
    """Sin/cos features ``[*t.shape, dim]`` of a diffusion time ``t`` in ``[0, 1]``.

    Frequencies are geometric from 1 to ``max_frequency`` so both coarse and fine changes of
    ``t`` are visible to the network.

    Examples:
        >>> sinusoidal_embedding(torch.tensor([0.0, 0.5]), 8).shape
        torch.Size([2, 8])
    """
    if dim <= 0 or dim % 2:
        raise ValueError(f"time embedding dim must be a positive even number, got {dim}")
    half = dim // 2
    frequencies = torch.exp(
        torch.linspace(0.0, math.log(max_frequency), half, device=t.device, dtype=t.dtype)
    )
    angles = t.unsqueeze(-1) * frequencies
    return torch.cat([torch.sin(angles), torch.cos(angles)], dim=-1)


def fourier_frequencies(
    in_dim: int, features: int, scale: float, generator: torch.Generator | None = None
) -> torch.Tensor:
    """Random Fourier frequencies ``[in_dim, features]``, ``N(0, scale^2)``, for :func:`fourier_encode`.

    Networks keep them as fixed buffers (so they travel in the ``state_dict``).

    Examples:
        >>> fourier_frequencies(2, 8, 5.0, torch.Generator().manual_seed(0)).shape
        torch.Size([2, 8])
    """
    if int(features) != features or features < 1:
        raise ValueError(f"fourier features must be a positive integer, got {features}")
    if not scale > 0:
        raise ValueError(f"fourier scale must be positive, got {scale}")
    return scale * torch.randn(max(int(in_dim), 1), int(features), generator=generator)


def fourier_encode(x: torch.Tensor, frequencies: torch.Tensor) -> torch.Tensor:
    """``[x, sin(2 pi x B), cos(2 pi x B)]``: ``x`` ``[..., d]`` with ``2 F`` random Fourier features.

    Why: a sensor or a wall makes the learned functions change over a few hundredths of a
    standard deviation of the (standardised) input; an MLP on raw inputs is biased towards
    smooth functions and blurs such steps, Fourier features let the first layer see them.

    Examples:
        >>> b = fourier_frequencies(2, 8, 5.0, torch.Generator().manual_seed(0))
        >>> fourier_encode(torch.zeros(3, 2), b).shape
        torch.Size([3, 18])
    """
    angle = 2 * math.pi * (x @ frequencies)
    if torch.is_grad_enabled():
        return torch.cat([x, angle.sin(), angle.cos()], dim=-1)
    # Inference: write the parts into one buffer (a cat of three copies costs as much as sin)
    d, f = x.shape[-1], angle.shape[-1]
    out = x.new_empty(*x.shape[:-1], d + 2 * f)
    out[..., :d] = x
    torch.sin(angle, out=out[..., d:d + f])
    torch.cos(angle, out=out[..., d + f:])
    return out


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


class FeatureMoments:
    """Per-feature mean and standard deviation of rows seen chunk by chunk (float64).

    Each chunk's mean and sum of squared deviations are merged into the running ones (the
    pairwise update of Chan, Golub and LeVeque), which is as accurate as one pass over all
    rows at once: statistics of a data set on disk without loading it whole.

    Examples:
        >>> x = torch.randn(1000, 3, generator=torch.Generator().manual_seed(0)) * 4 + 2
        >>> moments = FeatureMoments(3).update(x[:300]).update(x[300:])
        >>> moments.count
        1000
        >>> bool(torch.allclose(moments.mean, x.double().mean(0)))
        True
        >>> bool(torch.allclose(moments.std, x.double().std(0, unbiased=False)))
        True
    """

    def __init__(self, dim: int) -> None:
        self.dim = int(dim)
        self.count = 0
        self.mean = torch.zeros(self.dim, dtype=torch.float64)
        self._squares = torch.zeros(self.dim, dtype=torch.float64)  # sum of squared deviations

    @torch.no_grad()
    def update(self, data: torch.Tensor) -> "FeatureMoments":
        """Add the rows of ``data`` ``[..., dim]``; returns ``self``."""
        if data.shape[-1:] != (self.dim,):
            raise POMDPInputError(f"FeatureMoments: data must be [..., {self.dim}], got shape {tuple(data.shape)}")
        flat = data.detach().reshape(-1, self.dim).to("cpu", torch.float64)
        if not torch.isfinite(flat).all():
            raise POMDPInputError("FeatureMoments: data contains NaN or infinite values")
        n = flat.shape[0]
        if n == 0:
            return self
        mean = flat.mean(0)
        squares = (flat - mean).square().sum(0)
        total = self.count + n
        delta = mean - self.mean
        self.mean = self.mean + delta * (n / total)
        self._squares = self._squares + squares + delta.square() * (self.count * n / total)
        self.count = total
        return self

    @property
    def std(self) -> torch.Tensor:
        """The population standard deviation (``unbiased=False``) of the rows seen."""
        return (self._squares / max(self.count, 1)).sqrt()


class FeatureNormalizer(nn.Module):
    """Per-feature standardisation ``(x - loc) / scale`` with statistics kept as buffers.

    Identity until :meth:`fit`; features that are constant in the data keep scale 1 (so they
    are centred, never blown up).

    Examples:
        >>> norm = FeatureNormalizer(2).fit(torch.tensor([[0.0, 5.0], [2.0, 5.0]]))
        >>> norm.normalize(torch.tensor([[2.0, 5.0]])).tolist()
        [[1.0, 0.0]]
        >>> norm.denormalize(torch.tensor([[1.0, 0.0]])).tolist()
        [[2.0, 5.0]]
    """

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = int(dim)
        self.register_buffer("loc", torch.zeros(self.dim))
        self.register_buffer("scale", torch.ones(self.dim))

    @torch.no_grad()
    def fit(self, data: "torch.Tensor | FeatureMoments") -> "FeatureNormalizer":
        """Set ``loc``/``scale`` to the mean/std of ``data`` ``[..., dim]`` (or of the chunks a
        :class:`FeatureMoments` has seen, so a data set never has to be in memory at once); returns ``self``."""
        moments = data
        if not isinstance(moments, FeatureMoments):
            if data.shape[-1:] != (self.dim,) or data.numel() == 0:
                raise POMDPInputError(f"FeatureNormalizer: data must be a non-empty [..., {self.dim}] tensor, got "
                                      f"shape {tuple(data.shape)}")
            moments = FeatureMoments(self.dim).update(data)
        elif moments.dim != self.dim or moments.count == 0:
            raise POMDPInputError(f"FeatureNormalizer: needs the moments of {self.dim} features over at least one "
                                  f"row, got {moments.count} rows of {moments.dim} features")
        std = moments.std
        self.loc.copy_(moments.mean)
        self.scale.copy_(torch.where(std > 1e-6, std, torch.ones_like(std)))
        return self

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.loc) / self.scale

    def denormalize(self, z: torch.Tensor) -> torch.Tensor:
        return z * self.scale + self.loc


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


class Denoiser(_Wrappable):
    """v-prediction network ``v_hat(x_t, t, cond, a)`` of a conditional diffusion model.

    ``x_t`` is the noisy sample in standardised units (``x_t = alpha_t x_0 + sigma_t eps``
    with ``x_0 = sample_normalizer.normalize(sample)``); ``cond`` is in data units.
    :func:`~torchrl_voila.modules.diffusion.ode_sample` returns samples in data units.

    Examples:
        >>> den = Denoiser(sample_dim=2, cond_dim=3, num_actions=4, hidden_dim=16)
        >>> v = den(torch.randn(5, 2), torch.rand(5), torch.randn(5, 3), torch.randint(4, (5,)))
        >>> v.shape
        torch.Size([5, 2])
    """

    default_in_keys = ("noisy_sample", "time", "cond", "action")
    default_out_keys = ("velocity",)

    def __init__(
        self,
        sample_dim: int,
        cond_dim: int,
        num_actions: int,
        hidden_dim: int = 256,
        num_layers: int = 3,
        *,
        time_embedding_dim: int = 64,
        cond_fourier_features: int = 0,
        fourier_scale: float = 5.0,
    ) -> None:
        super().__init__()
        if sample_dim < 1:
            raise ValueError(f"Denoiser: sample_dim must be >= 1, got {sample_dim}")
        self.sample_dim, self.cond_dim, self.num_actions = int(sample_dim), int(cond_dim), int(num_actions)
        self.net = ConditionalMLP(
            sample_dim,
            sample_dim,
            num_actions=num_actions,
            cond_dim=self._register_cond_features(self.cond_dim, cond_fourier_features, fourier_scale),
            hidden_dim=hidden_dim,
            num_layers=num_layers,
            time_embedding_dim=time_embedding_dim,
        )
        self.net.check_input_values = False  # checked once here
        self.sample_normalizer = FeatureNormalizer(sample_dim)
        self.cond_normalizer = FeatureNormalizer(cond_dim)

    def fit_normalization(self, sample: torch.Tensor | None = None, cond: torch.Tensor | None = None) -> "Denoiser":
        """Fit the standardisation statistics to training data (before training)."""
        if sample is not None:
            self.sample_normalizer.fit(sample)
        if cond is not None and self.cond_dim:
            self.cond_normalizer.fit(cond)
        return self

    def check_inputs(self, cond, action, sample=None, *, sample_name: str = "sample") -> torch.Size:
        """Check ``cond`` ``[*B, cond_dim]``, ``action`` ``[*B]`` and optionally a sample ``[*B, sample_dim]``."""
        batch = self._check_action(action)
        if self.cond_dim:
            _check_features(self.name, "cond", cond, batch, self.cond_dim)
        if sample is not None:
            _check_features(self.name, sample_name, sample, batch, self.sample_dim)
        return batch

    def predict_velocity(self, x_t, t, encoded_cond, action) -> torch.Tensor:
        """``v_hat`` without input checks, ``cond`` already encoded by ``_encode_cond`` (the sampler's hot loop)."""
        return self.net.run_body(self.net.first_layer(x_t, encoded_cond, action, t))

    def forward(self, x_t, t, cond, action) -> torch.Tensor:
        batch = self.check_inputs(cond, action, x_t, sample_name="x_t")
        if not isinstance(t, torch.Tensor) or t.shape != batch or not t.dtype.is_floating_point:
            raise POMDPInputError(
                f"Denoiser: t must be a float tensor of shape {tuple(batch)} (diffusion time in [0, 1])"
            )
        return self.predict_velocity(x_t, t, self._encode_cond(cond), action)


class Generator(_Wrappable):
    """One-pass sampler ``sample = f(cond, a, omega)``, ``omega ~ N(0, I)`` ``[*B, sample_dim]``.

    Distilled from a :class:`Denoiser`'s ODE sampler (same ``omega`` in, same sample out), so
    it should share that denoiser's normalisation (:meth:`copy_normalization`).

    Examples:
        >>> gen = Generator(sample_dim=2, cond_dim=3, num_actions=4, hidden_dim=16)
        >>> gen(torch.randn(5, 3), torch.randint(4, (5,)), torch.randn(5, 2)).shape
        torch.Size([5, 2])
        >>> g = torch.Generator().manual_seed(0)
        >>> gen.sample(torch.randn(5, 3), torch.randint(4, (5,)), generator=g).shape
        torch.Size([5, 2])
    """

    default_in_keys = ("cond", "action", "noise")
    default_out_keys = ("sample",)

    def __init__(
        self,
        sample_dim: int,
        cond_dim: int,
        num_actions: int,
        hidden_dim: int = 256,
        num_layers: int = 3,
        *,
        cond_fourier_features: int = 0,
        fourier_scale: float = 5.0,
    ) -> None:
        super().__init__()
        if sample_dim < 1:
            raise ValueError(f"Generator: sample_dim must be >= 1, got {sample_dim}")
        self.sample_dim, self.cond_dim, self.num_actions = int(sample_dim), int(cond_dim), int(num_actions)
        self.net = ConditionalMLP(
            sample_dim, sample_dim, num_actions=num_actions,
            cond_dim=self._register_cond_features(self.cond_dim, cond_fourier_features, fourier_scale),
            hidden_dim=hidden_dim, num_layers=num_layers,
        )
        self.net.check_input_values = False
        self.sample_normalizer = FeatureNormalizer(sample_dim)
        self.cond_normalizer = FeatureNormalizer(cond_dim)

    def fit_normalization(self, sample: torch.Tensor | None = None, cond: torch.Tensor | None = None) -> "Generator":
        """Fit the standardisation statistics to training data."""
        if sample is not None:
            self.sample_normalizer.fit(sample)
        if cond is not None and self.cond_dim:
            self.cond_normalizer.fit(cond)
        return self

    @torch.no_grad()
    def copy_normalization(self, denoiser: Denoiser) -> "Generator":
        """Use ``denoiser``'s statistics (the teacher's standardised space is the student's)."""
        self.sample_normalizer.load_state_dict(denoiser.sample_normalizer.state_dict())
        self.cond_normalizer.load_state_dict(denoiser.cond_normalizer.state_dict())
        return self

    def forward(self, cond, action, noise) -> torch.Tensor:
        batch = self._check_action(action)
        if self.cond_dim:
            _check_features(self.name, "cond", cond, batch, self.cond_dim)
        _check_features(self.name, "noise", noise, batch, self.sample_dim)
        z = self.net.run_body(self.net.first_layer(noise, self._encode_cond(cond), action))
        return self.sample_normalizer.denormalize(z)

    def sample(self, cond, action, *, generator: torch.Generator | None = None) -> torch.Tensor:
        """Draw ``omega ~ N(0, I)`` (from ``generator`` if given) and return ``f(cond, a, omega)``."""
        noise = draw_normal(tuple(action.shape) + (self.sample_dim,), generator, self.net.action_embedding.weight)
        return self(cond, action, noise)


class LikelihoodModel(_Wrappable):
    """Unnormalised observation log-likelihood ``l(s', a, o)`` (``exp(l)``: relative particle weights).

    Examples:
        >>> lik = LikelihoodModel(state_dim=3, num_actions=2, obs_dim=4, hidden_dim=16)
        >>> s, a, o = torch.randn(5, 3), torch.randint(2, (5,)), torch.randn(6, 4)
        >>> lik(s, a, o[:5]).shape, lik.pairwise_logits(s, a, o).shape
        (torch.Size([5]), torch.Size([5, 6]))
    """

    default_in_keys = ("next_state", "action", "observation")
    default_out_keys = ("log_likelihood",)

    def __init__(
        self,
        state_dim: int,
        num_actions: int,
        obs_dim: int,
        hidden_dim: int = 256,
        num_layers: int = 3,
        fourier_features: int = 0,
        fourier_scale: float = 5.0,
        fourier_seed: int = 0,
    ) -> None:
        super().__init__()
        if obs_dim < 1:
            raise ValueError(f"LikelihoodModel: obs_dim must be >= 1, got {obs_dim}")
        if fourier_features < 0:
            raise ValueError(f"LikelihoodModel: fourier_features must be >= 0, got {fourier_features}")
        self.state_dim, self.num_actions, self.obs_dim = int(state_dim), int(num_actions), int(obs_dim)
        self.fourier_features = int(fourier_features)
        extra = 2 * self.fourier_features
        self.net = ConditionalMLP(
            obs_dim + extra, 1, num_actions=num_actions, cond_dim=state_dim + extra if state_dim else 0,
            hidden_dim=hidden_dim, num_layers=num_layers,
        )
        # Random Fourier features of the standardised inputs (fixed, part of the state_dict):
        # a sharp sensor makes l vary over a few hundredths of a standard deviation, which a
        # plain MLP on raw inputs smooths over.
        if self.fourier_features:
            gen = torch.Generator().manual_seed(int(fourier_seed))
            self.register_buffer("state_frequencies",
                                 fourier_frequencies(self.state_dim, self.fourier_features, fourier_scale, gen))
            self.register_buffer("observation_frequencies",
                                 fourier_frequencies(self.obs_dim, self.fourier_features, fourier_scale, gen))
        self.net.check_input_values = False
        self.state_normalizer = FeatureNormalizer(state_dim)
        self.observation_normalizer = FeatureNormalizer(obs_dim)

    def fit_normalization(
        self, next_state: torch.Tensor | None = None, observation: torch.Tensor | None = None
    ) -> "LikelihoodModel":
        """Fit the standardisation statistics to training data."""
        if next_state is not None and self.state_dim:
            self.state_normalizer.fit(next_state)
        if observation is not None:
            self.observation_normalizer.fit(observation)
        return self

    def _check(self, next_state, action, observation, obs_batch=None) -> torch.Size:
        batch = self._check_action(action)
        if self.state_dim:
            _check_features(self.name, "next_state", next_state, batch, self.state_dim)
        _check_features(self.name, "observation", observation, batch if obs_batch is None else obs_batch, self.obs_dim)
        return batch

    def _features(self, x: torch.Tensor, name: str) -> torch.Tensor:
        return fourier_encode(x, getattr(self, name)) if self.fourier_features else x

    def state_projection(self, next_state) -> torch.Tensor | float:
        """First-layer contribution of ``s'`` ``[..., state_dim]`` (unchecked; 0 without a state)."""
        if not self.state_dim:
            return 0.0
        state = self._features(self.state_normalizer.normalize(next_state), "state_frequencies")
        return self.net.cond_projection(state)

    def observation_projection(self, observation) -> torch.Tensor:
        """First-layer contribution of ``o`` ``[..., obs_dim]`` (unchecked)."""
        obs = self._features(self.observation_normalizer.normalize(observation), "observation_frequencies")
        return self.net.project_input(obs)

    def forward(self, next_state, action, observation) -> torch.Tensor:
        self._check(next_state, action, observation)
        h = self.state_projection(next_state) + self.net.action_embedding(action) + self.observation_projection(observation)
        return self.net.run_body(h).squeeze(-1)

    def pairwise_logits(self, next_state, action, observation) -> torch.Tensor:
        """``l(s'_i, a_i, o_j)`` for every ``i < N``, ``j < M``: ``[N, M]`` in one batched call.

        Cost and memory scale with ``N * M * hidden_dim``: keep contrastive batches moderate.
        """
        if not isinstance(action, torch.Tensor) or action.dim() != 1:
            raise POMDPInputError("LikelihoodModel.pairwise_logits: action must be a 1-D tensor [N]")
        if not isinstance(observation, torch.Tensor) or observation.dim() != 2:
            raise POMDPInputError(
                f"LikelihoodModel.pairwise_logits: observation must be [M, {self.obs_dim}], got "
                f"{tuple(observation.shape) if isinstance(observation, torch.Tensor) else type(observation).__name__}"
            )
        self._check(next_state, action, observation, obs_batch=observation.shape[:1])
        state_part = self.state_projection(next_state) + self.net.action_embedding(action)  # [N, H]
        obs_part = self.observation_projection(observation)  # [M, H]
        return self.net.run_body(state_part.unsqueeze(1) + obs_part.unsqueeze(0)).squeeze(-1)

    def shared_projection(self, action, observation) -> torch.Tensor:
        """First-layer contribution of ``(a, o)`` ``[B, H]``: the part every particle of a row shares."""
        return self.net.action_embedding(action) + self.observation_projection(observation)

    def grouped_logits(self, next_state, action, observation) -> torch.Tensor:
        """``l(s'_bp, a_b, o_b)`` ``[B, P]`` of ``P`` states per ``(a, o)``: a particle filter's weights.

        ``next_state`` is ``[B, P, state_dim]``, ``action`` ``[B]``, ``observation``
        ``[B, obs_dim]``. The first layer's ``(a, o)`` half is computed once per row, not
        once per particle (unchecked: for hot paths whose inputs are trusted).

        Examples:
            >>> lik = LikelihoodModel(state_dim=3, num_actions=2, obs_dim=4, hidden_dim=16)
            >>> s, a, o = torch.randn(2, 5, 3), torch.tensor([0, 1]), torch.randn(2, 4)
            >>> expanded = lik(s, a[:, None].expand(2, 5), o[:, None].expand(2, 5, 4))
            >>> torch.allclose(lik.grouped_logits(s, a, o), expanded, atol=1e-5)
            True
        """
        state_part = self.state_projection(next_state)
        shared = self.shared_projection(action, observation).unsqueeze(-2)
        if isinstance(state_part, torch.Tensor) and not torch.is_grad_enabled():
            h = state_part.add_(shared)  # a fresh tensor: no second [B, P, H] buffer
        else:
            h = (state_part + shared).expand(*next_state.shape[:-1], -1)
        return self.net.run_body(h).squeeze(-1)


class LikelihoodEnsemble(_Wrappable):
    """The mean logit of ``members`` :class:`LikelihoodModel` s, each with its own init and Fourier features.

    Why: a learned likelihood's error on states the sensor cannot tell apart (FloorPositioning's
    mirrored floors) is about half a nat per update with no consistent sign, and the filter
    multiplies the updates; members trained on their own minibatches err nearly independently,
    so the mean of ``K`` shrinks that error by about ``sqrt(K)`` (measured: 0.59 -> 0.39 nats
    with three). Each member is trained with its own contrastive loss (the trainer does it).

    Examples:
        >>> lik = LikelihoodEnsemble(state_dim=3, num_actions=2, obs_dim=4, members=3, hidden_dim=16)
        >>> s, a, o = torch.randn(5, 3), torch.randint(2, (5,)), torch.randn(6, 4)
        >>> lik(s, a, o[:5]).shape, lik.pairwise_logits(s, a, o).shape
        (torch.Size([5]), torch.Size([5, 6]))
    """

    default_in_keys = LikelihoodModel.default_in_keys
    default_out_keys = LikelihoodModel.default_out_keys

    def __init__(self, state_dim: int, num_actions: int, obs_dim: int, members: int = 3, **member_kwargs) -> None:
        super().__init__()
        if int(members) != members or members < 1:
            raise ValueError(f"LikelihoodEnsemble: members must be an integer >= 1, got {members}")
        if "fourier_seed" in member_kwargs:
            raise ValueError("LikelihoodEnsemble: member k draws its Fourier features with seed k; do not pass fourier_seed")
        self.members = nn.ModuleList(
            LikelihoodModel(state_dim, num_actions, obs_dim, fourier_seed=k, **member_kwargs) for k in range(int(members))
        )
        self.state_dim, self.num_actions, self.obs_dim = int(state_dim), int(num_actions), int(obs_dim)

    @property
    def check_input_values(self) -> bool:
        return all(member.check_input_values for member in self.members)

    @check_input_values.setter
    def check_input_values(self, value: bool) -> None:
        for member in self.members:
            member.check_input_values = value

    @property
    def state_normalizer(self) -> FeatureNormalizer:
        """The members' (shared) state statistics."""
        return self.members[0].state_normalizer

    def fit_normalization(
        self, next_state: torch.Tensor | None = None, observation: torch.Tensor | None = None
    ) -> "LikelihoodEnsemble":
        """Fit every member's standardisation statistics to training data."""
        for member in self.members:
            member.fit_normalization(next_state, observation)
        return self

    def forward(self, next_state, action, observation) -> torch.Tensor:
        return torch.stack([member(next_state, action, observation) for member in self.members]).mean(0)

    def grouped_logits(self, next_state, action, observation) -> torch.Tensor:
        """The members' mean :meth:`LikelihoodModel.grouped_logits` ``[B, P]`` (unchecked).

        The members run one after the other: on this CPU, stacking their weights into one
        batched matmul per layer was slower (0.35 s against 0.23 s for a 20K-particle filter
        update, benchmarks/filter_update.py's network sizes).

        Examples:
            >>> lik = LikelihoodEnsemble(state_dim=3, num_actions=2, obs_dim=4, members=3, hidden_dim=16)
            >>> s, a, o = torch.randn(2, 5, 3), torch.tensor([0, 1]), torch.randn(2, 4)
            >>> expanded = lik(s, a[:, None].expand(2, 5), o[:, None].expand(2, 5, 4))
            >>> torch.allclose(lik.grouped_logits(s, a, o), expanded, atol=1e-5)
            True
        """
        total = self.members[0].grouped_logits(next_state, action, observation)
        for member in self.members[1:]:
            total = total + member.grouped_logits(next_state, action, observation)
        return total / len(self.members)

    def pairwise_logits(self, next_state, action, observation) -> torch.Tensor:
        """The members' mean :meth:`LikelihoodModel.pairwise_logits` ``[N, M]``."""
        return torch.stack([member.pairwise_logits(next_state, action, observation) for member in self.members]).mean(0)


def draw_normal(shape, generator: torch.Generator | None, like: torch.Tensor) -> torch.Tensor:
    """Standard normal draws of ``shape`` on ``like``'s device/dtype, from ``generator`` if given.

    The draws are made on the generator's own device (a CPU generator may feed CUDA tensors),
    so results are reproducible from the generator's seed alone.
    """
    if generator is None:
        return torch.randn(shape, device=like.device, dtype=like.dtype)
    out = torch.randn(shape, generator=generator, device=generator.device, dtype=like.dtype)
    return out.to(like.device)


def draw_uniform(shape, generator: torch.Generator | None, like: torch.Tensor) -> torch.Tensor:
    """Uniform ``[0, 1)`` draws, same conventions as :func:`draw_normal`."""
    if generator is None:
        return torch.rand(shape, device=like.device, dtype=like.dtype)
    out = torch.rand(shape, generator=generator, device=generator.device, dtype=like.dtype)
    return out.to(like.device)
