"""Batched particle filter over any :class:`~torchrl_voila.envs.POMDPModel`.

One update for a ``[B, P]`` belief: propagate and weigh every particle with the model's
proposal (:meth:`~torchrl_voila.envs.POMDPModel.propose`; by default the bootstrap one,
``model.step`` under the executed action, then ``model.observation_log_prob`` of the real
observation), give zero weight to particles that reached a terminal state (the real episode
went on), resample (with any per-particle filter memory the model keeps beside the state),
then apply the problem's own rejuvenation (given the proposal's per-particle
``"log_likelihood"`` at the resampled particles when the proposal returned one). All of it is
batched over ``B`` and ``P``.

Depletion (every weight of a row zero or NaN, i.e. the observation is impossible under all
particles) never crashes and never yields NaN: the row keeps its non-terminal propagated
particles with uniform weights (or, with ``depletion="prior"``, redraws them from the initial
belief), and a warning is issued once per filter. A row whose every propagated particle
reached a terminal state, although the real episode went on, keeps its particles from before
the step: the model expected the episode to end there, so its best guess is that the state
did not change (a learned model one step from a goal does this when its error puts every
particle inside the goal while the real robot stops just short of it; taking the terminal
particles instead would leave the planner a belief of finished episodes).

A static leaf (``model.state_leaf_roles``: a map, a wall layout, rock positions) never changes
under a step, so once resampling has dropped its true value no particle can return to it,
however strongly the later observations support it. ``static_refresh=eps`` (default 0, off)
gives the filter a share of model mismatch to recover from that: before each propagation,
``round(eps * P)`` particles of every row, chosen at random, get their static leaves redrawn
from ``model.initial_belief`` (their other leaves kept; derived leaves recomputed), and the
observation then weighs them with the rest. It is the filter of a transition that, with
probability ``eps``, redraws the static leaves from the prior; for a discrete static leaf the
belief over it is a mixture with the prior, so no value the prior holds ever reaches zero.
"""
from __future__ import annotations

import warnings

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_voila.envs.model import POMDPModel
from torchrl_voila.envs.validation import POMDPInputError, check_action, check_observation

__all__ = ["ParticleFilter", "systematic_resample", "multinomial_resample", "effective_sample_size"]


def effective_sample_size(log_weights: torch.Tensor) -> torch.Tensor:
    """``1 / sum(w_i^2)`` of the normalised weights along the last dim (0 for an all -inf row)."""
    w = torch.softmax(log_weights, dim=-1)
    ess = 1.0 / (w * w).sum(-1)
    return torch.nan_to_num(ess, nan=0.0)


def systematic_resample(weights: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
    """Systematic resampling indices ``[..., P]`` from normalised ``weights`` ``[..., P]``.

    Examples:
        >>> idx = systematic_resample(torch.tensor([[0.0, 1.0, 0.0, 0.0]]))
        >>> idx.tolist()
        [[1, 1, 1, 1]]
    """
    *batch, p = weights.shape
    offset = torch.rand(*batch, 1, generator=generator, device=weights.device, dtype=weights.dtype)
    positions = (offset + torch.arange(p, device=weights.device, dtype=weights.dtype)) / p
    cdf = weights.cumsum(-1)
    cdf = cdf / cdf[..., -1:]  # guard against round-off: the last bin ends exactly at 1
    return torch.searchsorted(cdf.contiguous(), positions.contiguous()).clamp_(max=p - 1)


def multinomial_resample(weights: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
    """Multinomial resampling indices ``[..., P]`` from normalised ``weights`` ``[..., P]``."""
    *batch, p = weights.shape
    flat = weights.reshape(-1, p)
    idx = torch.multinomial(flat, p, replacement=True, generator=generator)
    return idx.reshape(*batch, p)


_RESAMPLERS = {"systematic": systematic_resample, "multinomial": multinomial_resample}


class ParticleFilter(TensorDictModuleBase):
    """Particle filter: propose (bootstrap unless the problem does better), weight, resample, rejuvenate.

    As a TensorDict module it reads ``belief_key`` (``[B, P]``), ``action_key`` (``[B]``) and
    ``observation_key`` (``[B, *obs]``) and writes the updated belief and ``ess_key``
    (effective sample size of the importance weights before resampling, ``[B]``; 0 for a
    depleted row). :meth:`update` is the same on plain
    arguments.

    Args:
        model: the POMDP model.
        resampling: ``"systematic"`` (default) or ``"multinomial"``.
        depletion: what a row with no consistent particle falls back to: ``"propagated"``
            (default; its propagated particles, uniformly weighted) or ``"prior"``
            (fresh draws from ``model.initial_belief``, needs the episode's task).
        rejuvenate: apply ``model.rejuvenate`` after resampling.
        static_refresh: the share ``eps`` in ``[0, 1)`` of each row's particles whose static
            leaves are redrawn from the initial belief before each propagation (see the module
            docstring); 0 leaves the filter unchanged, bitwise. ``None`` (default): the model's
            own ``static_refresh`` attribute where it declares one (so a filter a planner builds
            with ``ParticleFilter(model)`` follows it), else 0.

    Examples:
        >>> from torchrl_voila.envs.problems import Tiger
        >>> model = Tiger(seed=0)
        >>> pf = ParticleFilter(model)
        >>> belief = model.initial_belief(10_000).unsqueeze(0)        # [B=1, P]
        >>> listen, hear_left = torch.tensor([0]), torch.tensor([0])
        >>> belief, ess = pf.update(belief, listen, hear_left)
        >>> p_left = (belief["state", "tiger"] == 0).float().mean()
        >>> bool(abs(p_left - 0.85) < 0.02)
        True
    """

    def __init__(
        self,
        model: POMDPModel,
        *,
        resampling: str = "systematic",
        depletion: str = "propagated",
        rejuvenate: bool = True,
        static_refresh: float | None = None,
        belief_key="belief",
        action_key="action",
        observation_key="observation",
        ess_key="ess",
    ) -> None:
        super().__init__()
        if resampling not in _RESAMPLERS:
            raise ValueError(f"resampling must be one of {sorted(_RESAMPLERS)}, got {resampling!r}")
        if depletion not in ("propagated", "prior"):
            raise ValueError(f"depletion must be 'propagated' or 'prior', got {depletion!r}")
        if static_refresh is None:
            static_refresh = float(getattr(model, "static_refresh", 0.0))
        if not 0.0 <= static_refresh < 1.0:
            raise ValueError(f"static_refresh must be in [0, 1), got {static_refresh!r}")
        self.model = model
        self.static_refresh = float(static_refresh)
        #: the state leaves that ``static_refresh`` redraws (``model.state_leaf_roles``)
        self.static_keys = tuple(k for k, role in getattr(model, "state_leaf_roles", {}).items() if role == "static")
        self.resampling = resampling
        self.depletion = depletion
        self.apply_rejuvenation = rejuvenate
        self.in_keys = [belief_key, action_key, observation_key]
        self.out_keys = [belief_key, ess_key]
        self._warned = False
        self.num_depleted = 0

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        belief_key, action_key, observation_key = self.in_keys
        belief, ess = self.update(
            tensordict.get(belief_key), tensordict.get(action_key), tensordict.get(observation_key)
        )
        tensordict.set(belief_key, belief)
        tensordict.set(self.out_keys[1], ess)
        return tensordict

    def update(
        self,
        belief: TensorDictBase,
        action: torch.Tensor,
        observation: torch.Tensor,
        *,
        task: TensorDictBase | None = None,
        generator: torch.Generator | None = None,
    ) -> tuple[TensorDictBase, torch.Tensor]:
        """Filter ``belief`` (``[B, P]``) with ``action`` (``[B]``) and ``observation``.

        Returns the new belief (same batch) and the effective sample size ``[B]`` of the
        importance weights. A :class:`~torchrl_voila.envs.POMDPInputError` names an action
        outside ``[0, |A|)`` or an observation outside its spec (a discrete one out of range,
        a NaN).
        """
        model = self.model
        if belief.batch_dims != 2:
            raise POMDPInputError(f"belief must have batch dims [B, P], got {tuple(belief.batch_size)}")
        b, p = belief.batch_size
        observation = model.encode_observation(observation)  # a learned image model weighs latents
        # Values too (one sync each): the propagation below skips the model's own checks, so
        # an action or a discrete observation out of range would otherwise be filtered as if
        # it were a real one.
        check_action(model, action, torch.Size([b]))
        check_observation(model, observation, torch.Size([b]))
        gen = model._gen(generator)
        if self.static_refresh > 0 and self.static_keys:
            belief = self.refresh_static(belief, task=task, generator=gen)

        proposal = model.propose(belief, action, observation, generator=gen)
        terminated = proposal["terminated"]
        # NaN means "impossible" too; neginf must stay -inf (nan_to_num's default would make
        # it finite, and then a depleted row would go unnoticed).
        log_w = torch.nan_to_num(proposal["log_weight"].float(), nan=-torch.inf, neginf=-torch.inf)
        log_w = log_w.masked_fill(terminated, -torch.inf)
        # The model's own per-particle log-likelihood, if it returned one: rejuvenation reuses it.
        log_likelihood = proposal.get("log_likelihood", None)
        proposal = proposal.exclude("terminated", "log_weight", "log_likelihood")

        # ESS of the real importance weights: 0 for a depleted row, before any fallback.
        ess = effective_sample_size(log_w)
        depleted = ~torch.isfinite(log_w).any(-1)  # [B]
        if depleted.any():
            self.num_depleted += int(depleted.sum())
            if not self._warned:
                warnings.warn(
                    f"ParticleFilter({model.name}): particle depletion in {int(depleted.sum())} of {b} "
                    f"beliefs (observation impossible under every particle); recovering with "
                    f"{self.depletion!r} particles. This warning is shown once.",
                    RuntimeWarning,
                    stacklevel=2,
                )
                self._warned = True
            # Uniform over the non-terminal propagated particles, or over all if none is.
            fallback = torch.where(terminated, -torch.inf, 0.0)
            fallback = torch.where(torch.isfinite(fallback).any(-1, keepdim=True), fallback, 0.0)
            log_w = torch.where(depleted.unsqueeze(-1), fallback, log_w)

        weights = torch.softmax(log_w, dim=-1)
        idx = _RESAMPLERS[self.resampling](weights, gen)
        rows = torch.arange(b, device=idx.device).unsqueeze(1)
        new_belief = proposal[rows, idx]
        if depleted.any():
            all_terminal = depleted & terminated.all(-1)
            if all_terminal.any():
                new_belief[all_terminal] = belief[all_terminal]

        if depleted.any() and self.depletion == "prior":
            fresh = model.initial_belief(p, task=task[depleted] if task is not None else None, generator=gen)
            if fresh.batch_dims == 1:
                fresh = fresh.unsqueeze(0).expand(int(depleted.sum()), p)
            new_belief[depleted] = fresh
        if self.apply_rejuvenation:
            if log_likelihood is not None and not depleted.any():  # a fallback row holds other particles
                log_likelihood = log_likelihood[rows, idx]
            else:
                log_likelihood = None
            new_belief = model.rejuvenate(new_belief, action, observation, prior=belief, generator=gen,
                                          log_likelihood=log_likelihood)
        return new_belief, ess

    def refresh_static(
        self, belief: TensorDictBase, *, task: TensorDictBase | None = None, generator: torch.Generator | None = None
    ) -> TensorDictBase:
        """``belief`` (``[B, P]``) with the static leaves of ``round(static_refresh * P)`` particles
        per row, chosen at random, redrawn from ``model.initial_belief`` (under ``task``, ``[B]``,
        where given; otherwise each from a task of its own, ``model.sample_task``). Every other
        leaf is kept, derived leaves are recomputed (``model.derive_state``); ``belief`` itself
        is not modified. A model with no static leaf, or a share below one particle, returns
        ``belief`` as it is.

        Examples:
            >>> from torchrl_voila.envs.problems import MARS
            >>> model = MARS(seed=0)
            >>> pf = ParticleFilter(model, static_refresh=0.1)
            >>> pf.static_keys
            ('rock_x', 'rock_y')
            >>> belief = model.initial_belief(50, task=model.sample_task(2))     # [B=2, P=50]
            >>> out = pf.refresh_static(belief, generator=torch.Generator().manual_seed(0))
            >>> moved = (out["state", "rock_x"] != belief["state", "rock_x"]).any(-1)
            >>> moved.sum(-1).tolist()      # 5 particles a row hold other tasks' rocks now
            [5, 5]
        """
        b, p = belief.batch_size
        k = int(round(self.static_refresh * p))
        if k == 0 or not self.static_keys:
            return belief
        model = self.model
        state = belief["state"]
        order = torch.rand(b, p, generator=generator, device=state.device).argsort(-1)
        chosen = order[:, :k]  # [B, k]: distinct particles per row
        if task is None:  # the prior over tasks too, one task per redrawn particle
            tasks = model.sample_task(b * k, generator=generator)
            fresh = model.initial_belief(1, task=tasks, generator=generator)["state"].reshape(b, k)
        else:
            fresh = model.initial_belief(k, task=task, generator=generator)["state"].reshape(b, k)
        rows = torch.arange(b, device=chosen.device).unsqueeze(1)
        picked = state[rows, chosen]  # a copy
        for key in self.static_keys:
            picked.set(key, fresh.get(key).to(picked.get(key).dtype))
        if "derived" in model.state_leaf_roles.values():
            picked = model.derive_state(picked)
        new_state = state.clone()
        new_state[rows, chosen] = picked
        out = belief.copy()
        out.set("state", new_state)
        return out
