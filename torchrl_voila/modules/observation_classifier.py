"""``ObservationClassifier``: a learned categorical observation model ``p(o | s', a)``.

A problem whose observations are discrete names each one by an id (``model.observation_key``,
below ``model.num_observation_keys``): Tiger's two growls, RockSample's three readings,
Navigation's 256 neighbour bit patterns. For such a problem the learned observation model is
one softmax over those ids, and it serves both as the sampler ``f_Z`` (draw an id, emit the
observation it stands for) and as the likelihood (``log p(id(o) | s', a)``, normalised: a
filter multiplies exact probabilities, not the contrastive scores a continuous sensor needs).
Because the ids are the task's own, VOPP branches on them exactly, as with the real model.

The classifier also keeps its *vocabulary*: for every id seen in the training data, the
encoded observation it stands for (``vocabulary[id]``, in the flat layout of
:class:`~torchrl_voila.data.SpecCodec`), so a sampled id can be turned back into an
observation of the task's spec; ids never seen in training are never sampled.
"""
from __future__ import annotations

import torch

from torchrl_voila.envs.validation import POMDPInputError
from torchrl_voila.modules.networks import ConditionalMLP, FeatureNormalizer, _check_features, _Wrappable

__all__ = ["ObservationClassifier"]


class ObservationClassifier(_Wrappable):
    """Logits ``[..., num_keys]`` of ``p(o | s', a)`` over a task's observation ids.

    Args:
        state_dim: width of the encoded state ``s'``.
        num_actions: number of discrete actions.
        num_keys: number of observation ids (the task's ``num_observation_keys``).
        obs_dim: width of an encoded observation (what :attr:`vocabulary` rows hold).
        hidden_dim, num_layers: the trunk (:class:`~torchrl_voila.modules.ConditionalMLP`).
        fourier_features, fourier_scale: random Fourier features of the standardised state
            (0: raw inputs), as for the other VOiLA networks' conditions.

    Examples:
        >>> net = ObservationClassifier(state_dim=3, num_actions=2, num_keys=4, obs_dim=2, hidden_dim=16)
        >>> s, a = torch.randn(5, 3), torch.randint(2, (5,))
        >>> net(s, a).shape
        torch.Size([5, 4])
        >>> net.set_vocabulary(torch.tensor([0, 2, 2]), torch.tensor([[0.0, 0.0], [1.0, 0.0], [9.0, 9.0]]))
        >>> net.seen.tolist(), net.vocabulary[2].tolist()     # the first observation of each id
        ([True, False, True, False], [1.0, 0.0])
        >>> key = net.sample(s, a, generator=torch.Generator().manual_seed(0))
        >>> sorted(set(key.tolist()) - {0, 2})                # unseen ids are never drawn
        []
        >>> bool(torch.allclose(net.log_prob(s, a, key).exp(), net(s, a).softmax(-1).gather(1, key[:, None])[:, 0]))
        True
    """

    default_in_keys = ("next_state", "action")
    default_out_keys = ("observation_logits",)
    normalized_inputs = ("cond_normalizer",)  # fit_normalization(next_state)

    def __init__(
        self,
        state_dim: int,
        num_actions: int,
        num_keys: int,
        obs_dim: int,
        hidden_dim: int = 256,
        num_layers: int = 3,
        fourier_features: int = 0,
        fourier_scale: float = 5.0,
    ) -> None:
        super().__init__()
        for arg, value, low in (("state_dim", state_dim, 1), ("num_keys", num_keys, 1), ("obs_dim", obs_dim, 1)):
            if int(value) != value or value < low:
                raise ValueError(f"ObservationClassifier: {arg} must be an integer >= {low}, got {value}")
        self.state_dim, self.num_actions = int(state_dim), int(num_actions)
        self.num_keys, self.obs_dim = int(num_keys), int(obs_dim)
        self.cond_dim = self.state_dim  # read by _Wrappable._encode_cond
        cond_width = self._register_cond_features(self.state_dim, fourier_features, fourier_scale)
        self.net = ConditionalMLP(0, self.num_keys, num_actions=num_actions, cond_dim=cond_width,
                                  hidden_dim=hidden_dim, num_layers=num_layers)
        self.net.check_input_values = False
        self.cond_normalizer = FeatureNormalizer(self.state_dim)
        self.register_buffer("vocabulary", torch.zeros(self.num_keys, self.obs_dim))
        self.register_buffer("seen", torch.zeros(self.num_keys, dtype=torch.bool))

    # ------------------------------------------------------------------ data
    @torch.no_grad()
    def set_vocabulary(self, keys: torch.Tensor, observations: torch.Tensor) -> None:
        """Record, for each id in ``keys`` ``[M]``, the first of its ``observations`` ``[M, obs_dim]``
        (in row order); an id already recorded keeps its observation."""
        keys = keys.reshape(-1).long().to(self.seen.device)
        if keys.numel() and (int(keys.min()) < 0 or int(keys.max()) >= self.num_keys):
            raise ValueError(f"ObservationClassifier.set_vocabulary: ids must lie in [0, {self.num_keys}), got "
                             f"[{int(keys.min())}, {int(keys.max())}]")
        observations = observations.reshape(keys.numel(), self.obs_dim).to(self.vocabulary)
        position = torch.arange(keys.numel(), device=keys.device)
        first = torch.full((self.num_keys,), keys.numel(), dtype=torch.long, device=keys.device)
        first = first.scatter_reduce_(0, keys, position, "amin", include_self=True)
        new = (first < keys.numel()) & ~self.seen
        self.vocabulary[new] = observations[first[new]]
        self.seen |= new

    # ------------------------------------------------------------------ the model
    def _check(self, next_state, action) -> torch.Size:
        batch = self._check_action(action)
        _check_features(self.name, "next_state", next_state, batch, self.state_dim)
        return batch

    def _hidden(self, next_state) -> torch.Tensor:
        return self.net.cond_projection(self._encode_cond(next_state))

    def forward(self, next_state, action) -> torch.Tensor:
        self._check(next_state, action)
        return self.net.run_body(self._hidden(next_state) + self.net.action_embedding(action))

    def log_prob(self, next_state, action, key) -> torch.Tensor:
        """``log p(key | s', a)`` ``[N]`` (normalised over the ids)."""
        logits = self(next_state, action)
        if not isinstance(key, torch.Tensor) or key.shape != logits.shape[:-1]:
            raise POMDPInputError(f"{self.name}.log_prob: key must be a tensor of shape {tuple(logits.shape[:-1])}")
        return torch.log_softmax(logits.float(), -1).gather(-1, key.long().unsqueeze(-1)).squeeze(-1)

    def grouped_log_prob(self, next_state, action, key) -> torch.Tensor:
        """``log p(key_b | s'_bp, a_b)`` ``[B, P]`` of ``P`` states per row (a filter's weights;
        unchecked: for hot paths). ``next_state`` ``[B, P, state_dim]``, ``action`` and ``key`` ``[B]``."""
        h = self._hidden(next_state) + self.net.action_embedding(action).unsqueeze(-2)
        logits = self.net.run_body(h).float()
        index = key.long().reshape(-1, 1, 1).expand(*logits.shape[:-1], 1)
        return (logits.gather(-1, index).squeeze(-1) - torch.logsumexp(logits, -1))

    def sample(self, next_state, action, *, generator: torch.Generator | None = None) -> torch.Tensor:
        """One id per row, drawn from ``p(. | s', a)`` restricted to the ids seen in training
        (a classifier never trained on any id draws uniformly)."""
        logits = self(next_state, action).float()
        if bool(self.seen.any()):
            logits = logits.masked_fill(~self.seen, -torch.inf)
        flat = torch.softmax(logits.reshape(-1, self.num_keys), -1)
        draws = torch.multinomial(flat.to(generator.device) if generator is not None else flat, 1,
                                  generator=generator).squeeze(-1)
        return draws.to(logits.device).reshape(logits.shape[:-1])

    def observation_of(self, key: torch.Tensor) -> torch.Tensor:
        """The encoded observation ``[..., obs_dim]`` each id stands for (its vocabulary row)."""
        return self.vocabulary[key.long()]

