"""VOiLA's learned observation likelihood ``l(s', a, o)`` (paper section III-B-2), one model or
an ensemble of them.

``exp(l)`` is a relative weight: the networks are trained contrastively
(:class:`~torchrl_voila.objectives.LikelihoodLoss`), so ``l`` is the log-likelihood up to a
function of ``o``, which cancels when a filter normalises its weights.
"""
from __future__ import annotations

import torch
from torch import nn

from torchrl_voila.envs.validation import POMDPInputError
from torchrl_voila.modules.features import fourier_encode, fourier_frequencies
from torchrl_voila.modules.normalizer import FeatureNormalizer
from torchrl_voila.modules.trunk import ConditionalMLP, _check_features, _Wrappable

__all__ = ["LIKELIHOOD_FORMS", "LikelihoodEnsemble", "LikelihoodModel"]


#: the forms of :class:`LikelihoodModel` (``"gaussian_shared"``: one scale per observation feature)
LIKELIHOOD_FORMS = ("joint", "gaussian", "gaussian_shared")


class LikelihoodModel(_Wrappable):
    """Unnormalised observation log-likelihood ``l(s', a, o)`` (``exp(l)``: relative particle weights).

    ``form="joint"`` (default) scores the pair with one MLP of ``(s', a, o)``. ``form="gaussian"``
    restricts it to a diagonal Gaussian over the standardised observation: an MLP of ``(s', a)``
    predicts the mean ``mu`` and log-scale ``rho`` of each feature and
    ``l = -1/2 sum(((o - mu) / exp(rho))^2) - sum(rho)`` (the log-density up to a constant). The
    network then learns what ``s'`` should look like, as a regression, instead of a comparison
    of every state with every observation; ``o`` enters only through that distance, so its
    Fourier features are not used. ``form="gaussian_shared"`` learns one log-scale per feature,
    shared by every state (a homoscedastic sensor), instead of ``rho(s', a)``.

    ``state_features`` (indices into ``s'``; default ``None``: every feature) is the part of the
    state the network reads, for problems whose observation depends on only some of it (a
    camera sees a robot's pose and the walls, not its velocities or joints): the other features
    cannot change ``l``, and their noise does not enter the first layer or the Fourier features.
    ``state_classes`` (rows ``(index, low, classes)``, with ``state_features``) adds integer
    features read one-hot, ``low`` the first class: a configuration id that the data hold only
    some values of then gives an unseen value an input of zeros, not a standardised number
    beyond the data's range that the first layer extrapolates.

    Examples:
        >>> lik = LikelihoodModel(state_dim=3, num_actions=2, obs_dim=4, hidden_dim=16)
        >>> s, a, o = torch.randn(5, 3), torch.randint(2, (5,)), torch.randn(6, 4)
        >>> lik(s, a, o[:5]).shape, lik.pairwise_logits(s, a, o).shape
        (torch.Size([5]), torch.Size([5, 6]))
        >>> gauss = LikelihoodModel(state_dim=3, num_actions=2, obs_dim=4, hidden_dim=16, form="gaussian")
        >>> torch.allclose(gauss.pairwise_logits(s, a, o)[torch.arange(5), torch.arange(5)], gauss(s, a, o[:5]))
        True
        >>> pose_only = LikelihoodModel(state_dim=3, num_actions=2, obs_dim=4, hidden_dim=16, state_features=[0, 2])
        >>> moved = s.clone(); moved[:, 1] += 10.0  # feature 1 is not read
        >>> torch.equal(pose_only(s, a, o[:5]), pose_only(moved, a, o[:5]))
        True
        >>> with_id = LikelihoodModel(state_dim=3, num_actions=2, obs_dim=4, hidden_dim=16, state_features=[0],
        ...                           state_classes=[(2, 1, 5)])  # feature 2: an id in 1..5, read one-hot
        >>> with_id._state_classes_onehot(torch.tensor([[0.0, 0.0, 3.0]])).tolist()
        [[0.0, 0.0, 1.0, 0.0, 0.0]]
    """

    default_in_keys = ("next_state", "action", "observation")
    #: bounds of the gaussian form's log-scale (standardised units), so no feature gets infinite weight
    log_scale_bounds = (-5.0, 3.0)
    default_out_keys = ("log_likelihood",)
    normalized_inputs = ("state_normalizer", "observation_normalizer")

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
        form: str = "joint",
        state_features=None,
        state_classes=None,
    ) -> None:
        super().__init__()
        if obs_dim < 1:
            raise ValueError(f"LikelihoodModel: obs_dim must be >= 1, got {obs_dim}")
        if form not in LIKELIHOOD_FORMS:
            raise ValueError(f"LikelihoodModel: form must be one of {LIKELIHOOD_FORMS}, got {form!r}")
        self.form = form
        if fourier_features < 0:
            raise ValueError(f"LikelihoodModel: fourier_features must be >= 0, got {fourier_features}")
        self.state_dim, self.num_actions, self.obs_dim = int(state_dim), int(num_actions), int(obs_dim)
        self.fourier_features = int(fourier_features)
        read_dim, onehot_dim = self._select_state_features(state_features, state_classes)
        extra = 2 * self.fourier_features
        gaussian = form != "joint"
        outputs = {"joint": 1, "gaussian": 2 * obs_dim, "gaussian_shared": obs_dim}[form]
        self.net = ConditionalMLP(
            0 if gaussian else obs_dim + extra, outputs, num_actions=num_actions,
            cond_dim=read_dim + extra + onehot_dim if read_dim + onehot_dim else 0, hidden_dim=hidden_dim, num_layers=num_layers,
        )
        if form == "gaussian_shared":
            self.log_scale = nn.Parameter(torch.zeros(obs_dim))
        # Random Fourier features of the standardised inputs (fixed, part of the state_dict):
        # a sharp sensor makes l vary over a few hundredths of a standard deviation, which a
        # plain MLP on raw inputs smooths over.
        if self.fourier_features:
            gen = torch.Generator().manual_seed(int(fourier_seed))
            self.register_buffer("state_frequencies",
                                 fourier_frequencies(read_dim, self.fourier_features, fourier_scale, gen))
            self.register_buffer("observation_frequencies",
                                 fourier_frequencies(self.obs_dim, self.fourier_features, fourier_scale, gen))
        self.net.check_input_values = False
        self.state_normalizer = FeatureNormalizer(state_dim)
        self.observation_normalizer = FeatureNormalizer(obs_dim)

    def _select_state_features(self, state_features, state_classes) -> tuple[int, int]:
        """Keep ``state_features`` (indices into ``s'``; ``None``: all of them) as the buffer
        ``state_index`` and ``state_classes`` (``(index, low, classes)`` rows) as the buffer
        ``class_features``; return how many numeric features and one-hot entries the network reads."""
        self.register_buffer("state_index", None)  # None: not in the state_dict (older models load as before)
        self.register_buffer("class_features", None)
        classes = [tuple(int(v) for v in row) for row in (state_classes or ())]
        self._class_rows = tuple(classes)  # the rows on the host: no device-to-host copy per forward
        if state_features is None:
            if classes:
                raise ValueError("LikelihoodModel: state_classes needs state_features (the numeric features read)")
            return self.state_dim, 0
        index = torch.as_tensor(list(state_features), dtype=torch.long).reshape(-1)
        every = index.tolist() + [row[0] for row in classes]
        if not every or min(every) < 0 or max(every) >= self.state_dim or len(set(every)) != len(every) or any(
                len(row) != 3 or row[2] < 1 for row in classes):
            raise ValueError(f"LikelihoodModel: state_features and the state_classes' indices must be distinct indices "
                             f"in [0, {self.state_dim}), at least one, each class row (index, low, classes >= 1); got "
                             f"{index.tolist()} and {classes}")
        self.state_index = index
        if classes:
            self.class_features = torch.tensor(classes, dtype=torch.long)
        return int(index.numel()), sum(row[2] for row in classes)

    def _state_classes_onehot(self, next_state: torch.Tensor) -> torch.Tensor:
        """The one-hot ``[..., sum(classes)]`` of the ``state_classes`` features (all zeros out of range)."""
        blocks = []
        for index, low, count in self._class_rows:  # a loop over leaves, not over states
            value = next_state[..., index : index + 1].round() - low
            blocks.append((value == torch.arange(count, device=value.device, dtype=value.dtype)).to(next_state.dtype))
        return torch.cat(blocks, -1)

    def restrict_state_fourier(self, features: torch.Tensor) -> "LikelihoodModel":
        """Keep the state's Fourier features to the state features where ``features`` (bool
        ``[state_dim]``) is true: the other features' frequencies become 0 (saved with the
        weights). Why: the frequencies mix every state feature, and where the observation does not
        depend on some (a robot's velocities seen by a camera), their phases are noise to it."""
        if not self.fourier_features or not self.state_dim:
            return self
        features = torch.as_tensor(features, dtype=torch.bool).reshape(-1)
        if features.numel() != self.state_dim:
            raise ValueError(f"{self.name}.restrict_state_fourier: needs {self.state_dim} flags, got {features.numel()}")
        if self.state_index is not None:  # the frequencies are over the features it reads
            features = features[self.state_index.cpu()]
        self.state_frequencies[~features.to(self.state_frequencies.device)] = 0.0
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
        state = self.state_normalizer.normalize(next_state)
        if self.state_index is not None:
            state = state.index_select(-1, self.state_index)
        state = self._features(state, "state_frequencies")
        if self.class_features is not None:
            state = torch.cat([state, self._state_classes_onehot(next_state)], -1)
        return self.net.cond_projection(state)

    def observation_projection(self, observation) -> torch.Tensor:
        """First-layer contribution of ``o`` ``[..., obs_dim]`` (unchecked)."""
        obs = self._features(self.observation_normalizer.normalize(observation), "observation_frequencies")
        return self.net.project_input(obs)

    def _gaussian_logits(self, state_part: torch.Tensor, observation: torch.Tensor) -> torch.Tensor:
        """The gaussian form's ``l`` from the first layer's ``(s', a)`` part ``[..., H]`` and the
        observation ``[..., obs_dim]`` (broadcast against each other)."""
        if self.form == "gaussian_shared":
            mean, log_scale = self.net.run_body(state_part), self.log_scale
        else:
            mean, log_scale = self.net.run_body(state_part).chunk(2, dim=-1)
        log_scale = log_scale.clamp(*self.log_scale_bounds)
        z = (self.observation_normalizer.normalize(observation) - mean) * torch.exp(-log_scale)
        return -0.5 * z.square().sum(-1) - log_scale.sum(-1)

    def forward(self, next_state, action, observation) -> torch.Tensor:
        self._check(next_state, action, observation)
        if self.form != "joint":
            return self._gaussian_logits(self.state_projection(next_state) + self.net.action_embedding(action), observation)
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
        if self.form != "joint":
            return self._gaussian_logits(state_part.unsqueeze(1), observation.unsqueeze(0))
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
        if self.form != "joint":
            h = state_part + self.net.action_embedding(action).unsqueeze(-2)
            return self._gaussian_logits(h, observation.unsqueeze(-2))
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
    so the mean of ``K`` shrinks that error by about ``sqrt(K)`` (docs/voila.md, "A likelihood
    ensemble"). Each member is trained with its own contrastive loss (the trainer does it).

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

    def restrict_state_fourier(self, features: torch.Tensor) -> "LikelihoodEnsemble":
        """:meth:`LikelihoodModel.restrict_state_fourier` for every member."""
        for member in self.members:
            member.restrict_state_fourier(features)
        return self

    def fit_normalization(self, *data) -> "LikelihoodEnsemble":
        """Fit every member's statistics (:meth:`LikelihoodModel.fit_normalization`)."""
        for member in self.members:
            member.fit_normalization(*data)
        return self

    def forward(self, next_state, action, observation) -> torch.Tensor:
        return torch.stack([member(next_state, action, observation) for member in self.members]).mean(0)

    def grouped_logits(self, next_state, action, observation) -> torch.Tensor:
        """The members' mean :meth:`LikelihoodModel.grouped_logits` ``[B, P]`` (unchecked).

        The members run one after the other: on a CPU, stacking their weights into one
        batched matmul per layer was slower (docs/voila.md, "Inference speed").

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
