"""The inference heuristics of :class:`~torchrl_voila.envs.LearnedPOMDPModel`: how its learned
networks weigh and move particles.

- the **tempered likelihood** ``beta * l(s', a, o)`` (``likelihood_exponent``), computed for
  ``P`` particles per observation with the observation's half of the first layer once
  (:meth:`LearnedInference._grouped_log_prob`);
- the **observation check** against ``f_Z``'s central prediction (``observation_check``);
- the **Metropolis rejuvenation** under the tempered likelihood (``rejuvenation_scale``),
  reusing the filter's ``l(s')`` of the resampled particles when it is given.

(The fourth, the transition temperature, is part of drawing ``f_T``'s noise in the model.)
They are a mixin of the model: they read its networks (``likelihood``,
``observation_generator``, ``transition_generator``), codecs and options, and a subclass may
override any of them (a discrete-observation model replaces the likelihood).
"""
from __future__ import annotations

import torch

from torchrl_voila.modules.noise import draw_uniform

__all__ = ["LearnedInference"]


class LearnedInference:
    """The particle weighting and rejuvenation of a learned model (see the module docstring)."""

    def rejuvenate(self, belief, action, observation, *, prior=None, generator=None, log_likelihood=None):
        """As for every model; ``observation`` may be frames or latents (see :meth:`observation_log_prob`).

        ``log_likelihood`` ``[B, P]``, when given, is the current particles' tempered
        log-likelihood (what :meth:`propose` returned, at the resampled particles): the
        Metropolis test then computes ``l`` at the proposed moves only.
        """
        return self._metropolis_rejuvenate(belief, action, self.encode_observation(observation),
                                           self._gen(generator), log_likelihood)

    def _grouped_log_prob(self, next_state, action, observation) -> torch.Tensor:
        """:meth:`_observation_log_prob` ``[B, P]`` of ``P`` states per row's ``(a, o)``
        (``next_state`` ``[B, P]``, ``action`` ``[B]``, ``observation`` ``[B, *obs]``).

        A likelihood with ``grouped_logits`` (:class:`~torchrl_voila.modules.LikelihoodModel`,
        :class:`~torchrl_voila.modules.LikelihoodEnsemble`) computes the ``(a, o)`` half of
        its first layer once per row; any other is called on rows expanded to ``[B * P]``.
        """
        b, p = next_state.batch_size
        flat = next_state.reshape(b * p)
        state_vector = self.state_codec.encode(flat).reshape(b, p, -1)
        likelihood_input = self._likelihood_input(flat, state_vector.reshape(b * p, -1)).reshape(b, p, -1)
        observation_vector = self.observation_codec.encode(observation)
        if hasattr(self.likelihood, "grouped_logits"):
            logits = self.likelihood.grouped_logits(likelihood_input, action, observation_vector)
        else:
            logits = self.likelihood(
                likelihood_input.reshape(b * p, -1), action.reshape(b, 1).expand(b, p).reshape(b * p),
                observation_vector.unsqueeze(1).expand(b, p, -1).reshape(b * p, -1),
            ).reshape(b, p)
        log_w = self.likelihood_exponent * logits.float()
        if self.observation_check > 0:
            flat_action = action.reshape(b, 1).expand(b, p).reshape(b * p)
            flat_observation = observation_vector.unsqueeze(1).expand(b, p, -1).reshape(b * p, -1)
            log_w = log_w - self._observation_check_penalty(
                state_vector.reshape(b * p, -1), flat_action, flat_observation).reshape(b, p)
        return log_w

    @torch.no_grad()
    def _observation_log_prob(self, next_state, action, observation):
        """``beta * l(s', a, o)``: an unnormalised, tempered log-likelihood (relative weights).

        Why tempered (docs/voila.md, "A tempered likelihood"): the learned ``l`` errs by a
        few tenths of a nat where the real sensor
        cannot tell two states apart (FloorPositioning's mirrored floors), and along a path
        the errors of neighbouring positions share a sign, so a filter that multiplies them
        step after step grows sure of one floor where the exact posterior stays at 0.5. The
        power ``beta = likelihood_exponent`` scales that drift down by ``beta``; where the
        readings differ by far more than their noise (the floors' stub rows) the learned
        evidence is still many nats and still decides. It is the usual remedy for a
        misspecified likelihood (a "power posterior"). Its cost: where ``l`` itself is too
        flat (across a wall, docs/results.md) it weakens what evidence there is; the
        observation check (:meth:`_observation_check_penalty`, subtracted here) supplies
        that evidence from ``f_Z``.
        """
        state_vector = self.state_codec.encode(next_state)
        observation_vector = self.observation_codec.encode(observation)
        likelihood_input = self._likelihood_input(next_state, state_vector)
        log_w = self.likelihood_exponent * self.likelihood(likelihood_input, action, observation_vector).float()
        if self.observation_check > 0:
            log_w = log_w - self._observation_check_penalty(state_vector, action, observation_vector)
        return log_w

    def _likelihood_input(self, next_state, state_vector: torch.Tensor) -> torch.Tensor:
        """What the likelihood reads of flat states ``next_state`` ``[N]``: their encoding
        ``state_vector`` ``[N, D]``, followed by the task's likelihood features where the model
        was trained with them (``uses_likelihood_features``)."""
        if not getattr(self, "uses_likelihood_features", False):
            return state_vector
        features = self.task_model.likelihood_features(next_state).to(state_vector.dtype)
        return torch.cat([state_vector, features], -1)

    def _observation_check_penalty(self, state_vector, action, observation_vector) -> torch.Tensor:
        """``penalty * clamp(max_k |o_k - f_Z(s', a, 0)_k| / (tol * std_k) - 1, 0, 1)``, ``[N]``.

        A gross-error test against the observation generator, in the spirit of approximate
        Bayesian computation: a state is implausible if what ``f_Z`` predicts there (its
        central sample, ``omega = 0``) is far from what was observed. Why it is needed: the
        contrastive ``l`` is smooth over centimetres, so it hardly tells the two sides of a
        thin wall apart where the exact likelihood differs by thousands of nats, while
        ``f_Z``, trained to regress the readings, does predict the jump. ``f_Z`` is not
        precise enough to *be* the likelihood (where the sensor cannot tell states apart its
        errors cost far more than ``l``'s; docs/results.md, "Walls and the filter"), so it
        only vetoes: within ``tol`` standard deviations it costs nothing and ``l`` alone
        ranks the states; the penalty grows linearly to ``observation_check_penalty`` at
        ``2 * tol``. ``tol = observation_check``; ``std_k`` the training data's, from the
        networks' normalisers (ones if they have none).
        """
        n = action.shape[0]
        centre = self.observation_generator(
            state_vector, action, torch.zeros(n, self.observation_codec.dim, device=self.device)
        )
        scale = self._feature_scale(self.observation_codec.dim, (
            (self.observation_generator, "sample_normalizer"), (self.likelihood, "observation_normalizer")))
        excess = ((observation_vector - centre).abs() / scale).amax(-1) / self.observation_check - 1.0
        return self.observation_check_penalty * excess.clamp(0.0, 1.0)

    def _state_feature_scale(self) -> torch.Tensor:
        """Per-feature standard deviation of the training states (the likelihood's statistics)."""
        return self._feature_scale(self.state_codec.dim, (
            (self.likelihood, "state_normalizer"), (self.transition_generator, "cond_normalizer")))

    def _feature_scale(self, dim: int, sources) -> torch.Tensor:
        """The first ``(network, normalizer attribute)`` of ``sources`` with a ``[dim]`` scale, else ones."""
        for net, attr in sources:
            normalizer = getattr(net, attr, None)
            if normalizer is not None and normalizer.scale.shape == (dim,):
                return normalizer.scale.to(self.device)
        return torch.ones(dim, device=self.device)

    def _rejuvenate(self, belief, action, observation, prior, generator):
        return self._metropolis_rejuvenate(belief, action, observation, generator, None)

    @torch.no_grad()
    def _metropolis_rejuvenate(self, belief, action, observation, generator, log_likelihood):
        """Roughening with a likelihood check: one Metropolis move per particle.

        After resampling, a sharp learned ``f_T`` on deterministic dynamics leaves copies of a
        few particles that never move apart again; once none sits where the system is, the
        observations can only pick the least wrong copy (FloorPositioning: each floor's cloud
        collapsed to a point, so the floor's evidence rested on one position's likelihood
        error, and the robot pushed against walls it believed itself clear of). The task's own
        jitter uses task knowledge (its walls), so the learned model does its own: each particle proposes
        ``s* = s + rejuvenation_scale * std * N(0, I)`` (in the flat state encoding, projected
        into the state spec) and moves there with probability ``min(1, l(s*, a, o) / l(s, a, o))``
        under the current observation (``l`` tempered, as in :meth:`_observation_log_prob`),
        so the cloud spreads only where the observation allows.
        A proposal the task calls terminal (``reward_and_termination(s, a, s*)``) is refused:
        the real episode has not ended. ``log_likelihood`` ``[B, P]`` is the tempered ``l`` of
        the current particles when the caller has it (``None``: computed here).
        """
        if self.rejuvenation_scale == 0.0:
            return belief
        b, p = belief.batch_size
        state = belief["state"].reshape(b * p)
        flat_action = action.reshape(b, 1).expand(b, p).reshape(b * p)
        vector = self.state_codec.encode(state)
        dim = self.target_codec.dim  # only the dynamic leaves move (the input's prefix)
        scale = self._state_feature_scale()[:dim]
        step = self._noise(b * p, dim, generator) * (self.rejuvenation_scale * scale)
        proposal = self._next_state(state, vector[:, :dim] + step)
        if log_likelihood is None:
            log_likelihood = self._grouped_log_prob(belief["state"], action, observation)
        log_ratio = (self._grouped_log_prob(proposal.reshape(b, p), action, observation)
                     - log_likelihood).reshape(b * p)
        log_u = draw_uniform((b * p,), generator, vector).log()
        _, terminal = self.task_model.reward_and_termination(state, flat_action, proposal)
        accept = (log_u < log_ratio) & ~terminal.reshape(b * p).bool()
        new_state = proposal.apply(
            lambda new, old: torch.where(accept.reshape(-1, *(1,) * (old.dim() - 1)), new, old), state
        )
        out = belief.copy()
        out.set("state", new_state.reshape(b, p))
        return out
