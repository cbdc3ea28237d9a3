"""The conditional samplers of VOiLA (paper section III-B-2): the diffusion teacher and its
distilled one-pass student.

- :class:`Denoiser`: ``v_hat(x_t, t, cond, a)``, the v-prediction diffusion network (T: sample
  ``s'``, cond ``s``; Z: sample ``o``, cond ``s'``).
- :class:`Generator`: the distilled one-pass sampler ``f(cond, a, omega)``, ``omega ~ N(0, I)``
  (the paper's ``f_T(s, a, omega_T)`` and ``f_Z(s', a, omega_Z)``).

Inputs and outputs are in data units; the networks work in standardised units
(:class:`~torchrl_voila.modules.FeatureNormalizer`, fitted by ``fit_normalization``).
"""
from __future__ import annotations

import torch

from torchrl_voila.envs.validation import POMDPInputError
from torchrl_voila.modules.noise import draw_normal
from torchrl_voila.modules.normalizer import FeatureNormalizer
from torchrl_voila.modules.trunk import ConditionalMLP, _check_features, _Wrappable

__all__ = ["Denoiser", "Generator"]


class _ConditionalSampler(_Wrappable):
    """What :class:`Denoiser` and :class:`Generator` share: a :class:`ConditionalMLP` from a
    sample of ``sample_dim`` to one, conditioned on ``cond`` (with optional Fourier features)
    and the action, and the sample's and condition's normalisers."""

    normalized_inputs = ("sample_normalizer", "cond_normalizer")

    def __init__(self, sample_dim: int, cond_dim: int, num_actions: int, hidden_dim: int, num_layers: int,
                 cond_fourier_features: int, fourier_scale: float, time_embedding_dim: int = 0) -> None:
        super().__init__()
        if sample_dim < 1:
            raise ValueError(f"{self.name}: sample_dim must be >= 1, got {sample_dim}")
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

    def check_inputs(self, cond, action, sample=None, *, sample_name: str = "sample") -> torch.Size:
        """Check ``cond`` ``[*B, cond_dim]``, ``action`` ``[*B]`` and optionally a sample ``[*B, sample_dim]``."""
        batch = self._check_action(action)
        if self.cond_dim:
            _check_features(self.name, "cond", cond, batch, self.cond_dim)
        if sample is not None:
            _check_features(self.name, sample_name, sample, batch, self.sample_dim)
        return batch


class Denoiser(_ConditionalSampler):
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
        super().__init__(sample_dim, cond_dim, num_actions, hidden_dim, num_layers, cond_fourier_features,
                         fourier_scale, time_embedding_dim)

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


class Generator(_ConditionalSampler):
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
        super().__init__(sample_dim, cond_dim, num_actions, hidden_dim, num_layers, cond_fourier_features,
                         fourier_scale)

    @torch.no_grad()
    def copy_normalization(self, denoiser: Denoiser) -> "Generator":
        """Use ``denoiser``'s statistics (the teacher's standardised space is the student's)."""
        self.sample_normalizer.load_state_dict(denoiser.sample_normalizer.state_dict())
        self.cond_normalizer.load_state_dict(denoiser.cond_normalizer.state_dict())
        return self

    def forward(self, cond, action, noise) -> torch.Tensor:
        self.check_inputs(cond, action, noise, sample_name="noise")
        z = self.net.run_body(self.net.first_layer(noise, self._encode_cond(cond), action))
        return self.sample_normalizer.denormalize(z)

    def sample(self, cond, action, *, generator: torch.Generator | None = None) -> torch.Tensor:
        """Draw ``omega ~ N(0, I)`` (from ``generator`` if given) and return ``f(cond, a, omega)``."""
        noise = draw_normal(tuple(action.shape) + (self.sample_dim,), generator, self.net.action_embedding.weight)
        return self(cond, action, noise)
