"""``TransitionClassifier``: a categorical transition head ``p(s' | s, a)`` for discrete state leaves.

Where every learned (dynamic) state leaf is discrete (cell ids, bits, one-hot rows, bounded
integers: :meth:`~torchrl_voila.data.SpecCodec.class_layout`), the transition is learned as one
softmax per leaf *element* instead of a diffusion model and its distilled generator: the logits
of every element of ``s'`` come from one network of ``(s, a)``, and ``p(s' | s, a)`` is their
product (the elements are independent given ``(s, a)``; for the deterministic problems that
is no restriction at all). Trained by cross-entropy
(:class:`~torchrl_voila.objectives.TransitionClassifierLoss`), a rare change of one bit
(RockSample's SAMPLE turning a good rock bad, 0.4 % of random-policy rows) is a class of its
own, which a regression onto the bit's residual averages away.

Sampling is Gumbel-max with the noise scaled by the transition temperature ``tau``:
``s'_e = argmax_k (logit_ek + tau * g_ek)``, ``g ~ Gumbel(0, 1)``. ``tau = 1`` draws from the
softmax exactly; ``tau = 0`` is the most likely class of every element (the same role as
scaling a diffusion sampler's noise).

The classifier also keeps, per element, how often its leaf changes in the training data
(:attr:`TransitionClassifier.change_rate`, filled by :meth:`~TransitionClassifier.fit_change_rates`),
which the loss uses to weight rare changes.
"""
from __future__ import annotations

from typing import Sequence

import torch

from torchrl_voila.envs.validation import POMDPInputError
from torchrl_voila.modules.noise import draw_uniform
from torchrl_voila.modules.normalizer import FeatureNormalizer
from torchrl_voila.modules.trunk import ConditionalMLP, _check_features, _Wrappable

__all__ = ["TransitionClassifier"]


class TransitionClassifier(_Wrappable):
    """Logits ``[..., E, K]`` of the ``E`` categorical elements of ``s'`` given ``(s, a)``.

    Args:
        state_dim: width of the encoded state ``s`` (the model's state codec).
        num_actions: number of discrete actions.
        num_classes: classes of each element of ``s'`` (``ClassLayout.num_classes`` of the
            target codec); ``K`` is their maximum, and an element's logits beyond its own
            classes are ``-inf``.
        leaf_sizes: elements per leaf (``ClassLayout.leaf_sizes``; default: one leaf per element),
            for :meth:`fit_change_rates`.
        hidden_dim, num_layers: the trunk (:class:`~torchrl_voila.modules.ConditionalMLP`).
        fourier_features, fourier_scale: random Fourier features of the standardised state
            (0: raw inputs).
        input_encoding: what the ``state`` input is, a declaration for the model that feeds it:
            ``"vector"`` (default) the model's state codec encoding (``SpecCodec.encode``), or
            ``"classes"`` every element's class one-hot (``SpecCodec.encode_class_onehot``; a
            discrete state only), which makes "this agent is in column 3" one feature.

    Examples:
        >>> net = TransitionClassifier(state_dim=4, num_actions=2, num_classes=[3, 2, 2], hidden_dim=16)
        >>> s, a = torch.randn(5, 4), torch.randint(2, (5,))
        >>> net(s, a).shape                                   # 3 elements, up to 3 classes
        torch.Size([5, 3, 3])
        >>> bool(torch.isinf(net(s, a)[:, 1:, 2]).all())      # the bits have no third class
        True
        >>> net.sample(s, a, temperature=0.0).equal(net(s, a).argmax(-1))
        True
        >>> drawn = net.sample(s, a, temperature=1.0, generator=torch.Generator().manual_seed(0))
        >>> drawn.shape, int(drawn[:, 1:].max()) <= 1
        (torch.Size([5, 3]), True)
        >>> net.log_prob(s, a, drawn).shape
        torch.Size([5])
    """

    default_in_keys = ("state", "action")
    default_out_keys = ("transition_logits",)
    normalized_inputs = ("cond_normalizer",)  # fit_normalization(state)

    def __init__(
        self,
        state_dim: int,
        num_actions: int,
        num_classes: Sequence[int],
        leaf_sizes: Sequence[int] | None = None,
        hidden_dim: int = 256,
        num_layers: int = 3,
        fourier_features: int = 0,
        fourier_scale: float = 5.0,
        input_encoding: str = "vector",
    ) -> None:
        super().__init__()
        if input_encoding not in ("vector", "classes"):
            raise ValueError(f"TransitionClassifier: input_encoding must be 'vector' or 'classes', got {input_encoding!r}")
        self.input_encoding = input_encoding
        num_classes = [int(c) for c in num_classes]
        if int(state_dim) != state_dim or state_dim < 1:
            raise ValueError(f"TransitionClassifier: state_dim must be an integer >= 1, got {state_dim}")
        if not num_classes or min(num_classes) < 1:
            raise ValueError(f"TransitionClassifier: num_classes must be a non-empty list of counts >= 1, got "
                             f"{num_classes}")
        leaf_sizes = [1] * len(num_classes) if leaf_sizes is None else [int(n) for n in leaf_sizes]
        if sum(leaf_sizes) != len(num_classes) or min(leaf_sizes) < 1:
            raise ValueError(f"TransitionClassifier: leaf_sizes {leaf_sizes} must be positive and sum to the "
                             f"{len(num_classes)} elements of num_classes")
        self.state_dim, self.num_actions = int(state_dim), int(num_actions)
        self.num_classes, self.leaf_sizes = tuple(num_classes), tuple(leaf_sizes)
        self.num_elements, self.max_classes = len(num_classes), max(num_classes)
        self.cond_dim = self.state_dim  # read by _Wrappable._encode_cond
        cond_width = self._register_cond_features(self.state_dim, fourier_features, fourier_scale)
        self.net = ConditionalMLP(0, self.num_elements * self.max_classes, num_actions=num_actions,
                                  cond_dim=cond_width, hidden_dim=hidden_dim, num_layers=num_layers)
        self.net.check_input_values = False
        self.cond_normalizer = FeatureNormalizer(self.state_dim)
        classes = torch.tensor(num_classes)
        mask = torch.arange(self.max_classes) >= classes.unsqueeze(-1)  # True: no such class
        self.register_buffer("logit_mask", torch.zeros(mask.shape).masked_fill(mask, -torch.inf), persistent=False)
        self.register_buffer("element_leaf", torch.repeat_interleave(torch.arange(len(leaf_sizes)),
                                                                     torch.tensor(leaf_sizes)), persistent=False)
        #: per element, the fraction of training rows in which its leaf changes (0: not fitted)
        self.register_buffer("change_rate", torch.zeros(self.num_elements))

    # ------------------------------------------------------------------ data
    @torch.no_grad()
    def fit_change_rates(self, state_classes: torch.Tensor, next_classes: torch.Tensor) -> "TransitionClassifier":
        """Record how often each leaf changes, ``P(any element of the leaf differs in s')``, from
        class indices ``[N, E]`` of ``s`` and ``s'``; returns ``self``."""
        changed = (state_classes != next_classes).float()
        per_leaf = torch.zeros(changed.shape[0], len(self.leaf_sizes), device=changed.device)
        per_leaf.index_add_(1, self.element_leaf.to(changed.device), changed)
        rate = (per_leaf > 0).float().mean(0) if changed.shape[0] else torch.zeros(len(self.leaf_sizes))
        self.change_rate.copy_(rate.to(self.change_rate)[self.element_leaf])
        return self

    # ------------------------------------------------------------------ the model
    def _check(self, state, action) -> torch.Size:
        batch = self._check_action(action)
        _check_features(self.name, "state", state, batch, self.state_dim)
        return batch

    def _logits(self, state, action) -> torch.Tensor:
        h = self.net.cond_projection(self._encode_cond(state))
        h = h + self.net.action_embedding(action) if torch.is_grad_enabled() else h.add_(self.net.action_embedding(action))
        out = self.net.run_body(h).float()
        return out.reshape(*out.shape[:-1], self.num_elements, self.max_classes) + self.logit_mask

    def forward(self, state, action) -> torch.Tensor:
        self._check(state, action)
        return self._logits(state, action)

    def log_prob(self, state, action, classes) -> torch.Tensor:
        """``log p(s' | s, a)`` ``[N]``: the sum over elements of ``log p(classes_e | s, a)``."""
        logits = self(state, action)
        if not isinstance(classes, torch.Tensor) or classes.shape != logits.shape[:-1]:
            raise POMDPInputError(f"{self.name}.log_prob: classes must be a tensor of shape {tuple(logits.shape[:-1])}")
        return torch.log_softmax(logits, -1).gather(-1, classes.long().unsqueeze(-1)).squeeze(-1).sum(-1)

    def sample(self, state, action, *, temperature: float = 1.0,
               generator: torch.Generator | None = None) -> torch.Tensor:
        """Class indices ``[..., E]``: ``argmax(logits + temperature * Gumbel noise)`` (0: the most
        likely class of each element, no noise drawn; 1: exact draws from the softmax)."""
        logits = self(state, action)
        if temperature:
            u = draw_uniform(logits.shape, generator, logits).clamp_min_(torch.finfo(logits.dtype).tiny)
            logits = logits - temperature * torch.log(-torch.log(u))
        return logits.argmax(-1)
