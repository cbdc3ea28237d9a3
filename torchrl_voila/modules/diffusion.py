"""Continuous-time v-prediction diffusion: the noise schedule and the deterministic ODE sampler.

Paper section III-B-2 (and architecture.md 3.6). With ``t`` in ``[0, 1]``, a clean sample
``x_0`` (standardised) and ``eps ~ N(0, I)``::

    x_t = alpha_t x_0 + sigma_t eps,      v = alpha_t eps - sigma_t x_0,

and, because the schedule is variance preserving (``alpha_t^2 + sigma_t^2 = 1``), a velocity
estimate inverts exactly to ``x0_hat = alpha_t x_t - sigma_t v_hat`` and
``eps_hat = sigma_t x_t + alpha_t v_hat``. The sampler is DDIM with ``eta = 0`` (a
discretisation of the probability-flow ODE): deterministic, so a noise ``omega`` has one sample,
which is what distillation into a one-pass :class:`~torchrl_voila.modules.Generator` regresses on.
"""
from __future__ import annotations

import math

import torch

from torchrl_voila.modules.networks import Denoiser, _check_features

__all__ = ["NoiseSchedule", "ode_sample"]


class NoiseSchedule:
    """Cosine, variance-preserving schedule: ``alpha_t = cos(pi t / 2)``, ``sigma_t = sin(pi t / 2)``.

    ``t = 0`` is clean data, ``t = 1`` pure noise. ``t`` is ``[N]``; the ``x`` tensors are
    ``[N, D]`` (``t`` broadcasts over the feature dim).

    Examples:
        >>> schedule = NoiseSchedule()
        >>> t = torch.tensor([0.0, 0.5, 1.0])
        >>> (schedule.alpha(t) ** 2 + schedule.sigma(t) ** 2).tolist()
        [1.0, 1.0, 1.0]
        >>> x0, eps = torch.randn(3, 2), torch.randn(3, 2)
        >>> x_t = schedule.add_noise(x0, eps, t)
        >>> x0_hat, eps_hat = schedule.split_velocity(x_t, schedule.velocity(x0, eps, t), t)
        >>> bool(torch.allclose(x0_hat, x0, atol=1e-6) and torch.allclose(eps_hat, eps, atol=1e-6))
        True
    """

    def alpha(self, t: torch.Tensor) -> torch.Tensor:
        return torch.cos(0.5 * math.pi * t)

    def sigma(self, t: torch.Tensor) -> torch.Tensor:
        return torch.sin(0.5 * math.pi * t)

    def _coefficients(self, t: torch.Tensor, like: torch.Tensor):
        shape = t.shape + (1,) * (like.dim() - t.dim())
        return self.alpha(t).reshape(shape), self.sigma(t).reshape(shape)

    def add_noise(self, x0: torch.Tensor, eps: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """``x_t = alpha_t x_0 + sigma_t eps``."""
        alpha, sigma = self._coefficients(t, x0)
        return alpha * x0 + sigma * eps

    def velocity(self, x0: torch.Tensor, eps: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """The v-prediction target ``v = alpha_t eps - sigma_t x_0``."""
        alpha, sigma = self._coefficients(t, x0)
        return alpha * eps - sigma * x0

    def split_velocity(self, x_t: torch.Tensor, v: torch.Tensor, t: torch.Tensor):
        """``(x0_hat, eps_hat) = (alpha x_t - sigma v, sigma x_t + alpha v)``."""
        alpha, sigma = self._coefficients(t, x_t)
        return alpha * x_t - sigma * v, sigma * x_t + alpha * v

    def __repr__(self) -> str:
        return "NoiseSchedule(cosine)"


@torch.no_grad()
def ode_sample(
    denoiser: Denoiser,
    cond: torch.Tensor,
    action: torch.Tensor,
    noise: torch.Tensor,
    *,
    num_steps: int = 32,
    schedule: NoiseSchedule | None = None,
) -> torch.Tensor:
    """Deterministic DDIM sampler: ``x_1 = noise`` to ``x_0`` in ``num_steps`` uniform steps.

    Each step predicts ``(x0_hat, eps_hat)`` from ``v_hat`` and moves to the next time
    ``x_s = alpha_s x0_hat + sigma_s eps_hat``; the last step lands on ``x0_hat``. The result
    is returned in data units (the denoiser's ``sample_normalizer`` undone).

    Args:
        denoiser: the v-prediction network.
        cond: ``[*B, cond_dim]`` conditioning (data units).
        action: ``[*B]`` action ids.
        noise: ``[*B, sample_dim]`` standard normal ``omega``.
        num_steps: number of denoiser evaluations.
        schedule: the noise schedule (default cosine).

    Examples:
        >>> den = Denoiser(sample_dim=2, cond_dim=3, num_actions=4, hidden_dim=16)
        >>> out = ode_sample(den, torch.randn(5, 3), torch.randint(4, (5,)), torch.randn(5, 2), num_steps=4)
        >>> out.shape
        torch.Size([5, 2])
    """
    if int(num_steps) != num_steps or num_steps < 1:
        raise ValueError(f"ode_sample: num_steps must be an integer >= 1, got {num_steps}")
    schedule = NoiseSchedule() if schedule is None else schedule
    batch = denoiser.check_inputs(cond, action)
    _check_features("ode_sample", "noise", noise, batch, denoiser.sample_dim)
    encoded_cond = denoiser._encode_cond(cond)
    times = torch.linspace(1.0, 0.0, int(num_steps) + 1, device=noise.device, dtype=noise.dtype)
    x = noise
    for step in range(int(num_steps)):  # a loop over ODE steps; everything inside is batched
        t = times[step].expand(batch)
        t_next = times[step + 1].expand(batch)
        v_hat = denoiser.predict_velocity(x, t, encoded_cond, action)
        x0_hat, eps_hat = schedule.split_velocity(x, v_hat, t)
        x = schedule.add_noise(x0_hat, eps_hat, t_next)
    return denoiser.sample_normalizer.denormalize(x)
