"""``LearnedDiscreteObservationModel``: a learned model that keeps the task's observation ids.

For a task whose observations are discrete (``observation_key`` below
``num_observation_keys``: Tiger, RockSample, MARS, Navigation), VOiLA learns ``p(o | s', a)``
as one softmax over the ids (:class:`~torchrl_voila.modules.ObservationClassifier`) instead
of a diffusion sampler plus a contrastive likelihood. The classifier is both:

* the observation sampler ``f_Z``: an id is drawn and the observation it stands for (the
  classifier's vocabulary, recorded from the training data) is emitted in the task's spec;
* the likelihood: ``log p(id(o) | s', a)``, normalised (raised to ``likelihood_exponent``,
  1 by default for this model), which the particle filter and rejuvenation use.

Because the model keeps the task's ``observation_key`` and ``num_observation_keys``, VOPP
branches on observations exactly, as with the real model, rather than by progressive
widening. Transitions, rewards, tasks and heuristics are as in
:class:`~torchrl_voila.envs.learned.LearnedPOMDPModel`.
"""
from __future__ import annotations

import torch
from torch import nn

from torchrl_voila.envs.learned import LearnedPOMDPModel
from torchrl_voila.envs.learned_persistence import OBSERVATION_MODEL_KEY
from torchrl_voila.envs.model import POMDPModel
from torchrl_voila.modules.observation_classifier import ObservationClassifier

__all__ = ["LearnedDiscreteObservationModel", "OBSERVATION_MODEL_KEY"]


class LearnedDiscreteObservationModel(LearnedPOMDPModel):
    """A :class:`~torchrl_voila.envs.learned.LearnedPOMDPModel` whose observation model is
    an :class:`~torchrl_voila.modules.ObservationClassifier` over the task's ids.

    Args:
        task_model: the real problem's model (it must name its observations by ids).
        transition_generator: ``f_T`` (as for :class:`LearnedPOMDPModel`).
        observation_classifier: ``p(o | s', a)`` over ``task_model.num_observation_keys`` ids.
        likelihood_exponent: the power of the likelihood in the filter and the tree (default 1:
            the classifier's probabilities as trained).
        **kwargs: the other options of :class:`LearnedPOMDPModel` (``observation_check`` is
            not available: the classifier is the likelihood itself).

    Examples:
        >>> import torch
        >>> from torchrl_voila.envs.problems import Tiger
        >>> from torchrl_voila.modules import Generator, ObservationClassifier
        >>> task = Tiger(seed=0)
        >>> classifier = ObservationClassifier(2, 3, num_keys=2, obs_dim=2, hidden_dim=16)
        >>> classifier.set_vocabulary(torch.tensor([0, 1]), torch.eye(2))
        >>> model = LearnedDiscreteObservationModel(task, Generator(2, 2, 3, hidden_dim=16), classifier)
        >>> model.has_discrete_observations, model.num_observation_keys
        (True, 2)
        >>> td = model.initial_belief(4)
        >>> td["action"] = torch.zeros(4, dtype=torch.long)
        >>> out = model.step(td)
        >>> model.observation_key(out["next", "observation"]).tolist() == out["next", "observation"].tolist()
        True
    """

    def __init__(
        self,
        task_model: POMDPModel,
        transition_generator: nn.Module,
        observation_classifier: nn.Module,
        *,
        likelihood_exponent: float = 1.0,
        **kwargs,
    ) -> None:
        if not isinstance(observation_classifier, ObservationClassifier):
            raise TypeError(f"LearnedDiscreteObservationModel needs an ObservationClassifier, got "
                            f"{type(observation_classifier).__name__}")
        if kwargs.get("observation_encoder") is not None:
            raise ValueError("LearnedDiscreteObservationModel: image observations are not ids; use LearnedPOMDPModel")
        if kwargs.get("observation_check", 0.0):
            raise ValueError("LearnedDiscreteObservationModel: observation_check is for continuous observation "
                             "models; the classifier is the likelihood itself")
        if isinstance(task_model, POMDPModel) and not task_model.has_discrete_observations:
            raise ValueError(f"LearnedDiscreteObservationModel: {task_model.name} does not name its observations by "
                             "ids (no observation_key); learn its observations as continuous (LearnedPOMDPModel)")
        keys = task_model.num_observation_keys if isinstance(task_model, POMDPModel) else None
        if keys is not None and observation_classifier.num_keys != keys:
            raise ValueError(f"LearnedDiscreteObservationModel: the classifier has {observation_classifier.num_keys} "
                             f"ids, but {task_model.name} has {keys}")
        # The classifier is the observation sampler and the likelihood at once.
        super().__init__(task_model, transition_generator, observation_classifier, observation_classifier,
                         likelihood_exponent=likelihood_exponent, **kwargs)

    @property
    def observation_classifier(self) -> ObservationClassifier:
        return self.likelihood

    # ------------------------------------------------------------------ observation ids
    @property
    def num_observation_keys(self) -> int:
        return self.observation_classifier.num_keys

    def _observation_key(self, observation: torch.Tensor) -> torch.Tensor:
        return self.task_model._observation_key(observation)

    # ------------------------------------------------------------------ sampling and weighing
    def _sample_observation(self, next_state, action, generator):
        """An id drawn from ``p(. | s', a)``, emitted as the observation it stands for."""
        key = self.observation_classifier.sample(self.state_codec.encode(next_state), action, generator=generator)
        return self.observation_codec.decode(self.observation_classifier.observation_of(key))

    @torch.no_grad()
    def _observation_log_prob(self, next_state, action, observation):
        key = self._observation_key(observation).long()
        log_p = self.observation_classifier.log_prob(self.state_codec.encode(next_state), action, key)
        return self.likelihood_exponent * log_p

    @torch.no_grad()
    def _grouped_log_prob(self, next_state, action, observation) -> torch.Tensor:
        b, p = next_state.batch_size
        state_vector = self.state_codec.encode(next_state.reshape(b * p)).reshape(b, p, -1)
        key = self._observation_key(observation).reshape(b).long()
        return self.likelihood_exponent * self.observation_classifier.grouped_log_prob(state_vector, action, key)

    # ------------------------------------------------------------------ persistence
    #: the classifier is saved once, as ``"likelihood"`` (:mod:`~torchrl_voila.envs.learned_persistence`)
    saved_networks = ("transition_generator", "likelihood")
    saved_observation_model = "categorical"

    @classmethod
    def _from_networks(cls, task_model, networks, **kwargs):
        return cls(task_model, networks["transition_generator"], networks["likelihood"], **kwargs)
