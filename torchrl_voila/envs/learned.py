"""``LearnedPOMDPModel``: VOiLA's neural POMDP model behind the ordinary model contract.

Paper Sec. III-B.2/3: the transition sampler ``s' = f_T(s, a, omega_T)``, the observation
sampler ``o = f_Z(s', a, omega_Z)`` (``omega ~ N(0, I)``) and the likelihood ``l(s', a, o)``
are learned from offline data; rewards, terminals, the initial belief, tasks, success and
leaf heuristics are task knowledge and come from the real problem's model (the *task
model*). Because it is a :class:`~torchrl_voila.envs.model.POMDPModel`, VOPP, the particle
filter and :class:`~torchrl_voila.envs.POMDPEnv` use it unchanged. Observations are treated
as continuous (no ``observation_key``): the planner uses progressive widening.

Image observations (``uint8 [C, H, W]``) are learned in the latent of a frozen
:class:`~torchrl_voila.modules.ImageEncoder` (the ``autoencoder`` training stage), given as
``observation_encoder``: :attr:`~LearnedPOMDPModel.observation_spec` is then that latent
(``float32 [latent_dim]``), ``f_Z`` samples latents for the planner's tree, the likelihood
scores latents, and a real camera frame is encoded by the same encoder where it enters
(:meth:`~LearnedPOMDPModel.encode_observation`: the particle filter's update, the planner's
tree reuse, and :meth:`~LearnedPOMDPModel.observation_log_prob` or
:meth:`~LearnedPOMDPModel.rejuvenate` called with frames).

States and observations cross the networks as flat float vectors
(:class:`~torchrl_voila.data.SpecCodec` of the task's specs: categorical leaves one-hot,
bit masks as bits); the networks standardise internally with statistics fitted on the
training data, which live in their ``state_dict`` and hence in :meth:`LearnedPOMDPModel.save`'s
file. Only the task's *dynamic* state leaves are learned (:func:`~torchrl_voila.data.state_codecs`):
``f_T`` samples them, the *static* ones (maps, rock positions) are copied from ``s`` and the
*derived* ones are recomputed by the task (:meth:`~torchrl_voila.envs.model.POMDPModel.derive_state`).
Where every dynamic leaf is discrete, ``f_T`` may instead be a categorical head
(:class:`~torchrl_voila.modules.TransitionClassifier`): one softmax per leaf element, drawn by
Gumbel-max with the noise scaled by ``transition_temperature`` (0: the most likely ``s'``).

How the networks weigh and move particles (the tempered likelihood, the observation check,
the Metropolis rejuvenation) is in :mod:`~torchrl_voila.envs.learned_inference`, and how the
model is saved and loaded (the file's content, the network allow-list, the options a file
carries) in :mod:`~torchrl_voila.envs.learned_persistence`; both are mixed in.
"""
from __future__ import annotations

import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import Unbounded

from torchrl_voila.data.codec import SpecCodec, state_codecs
from torchrl_voila.envs.learned_inference import LearnedInference
from torchrl_voila.envs.learned_persistence import INFERENCE_OPTIONS, NETWORK_CLASSES, LearnedPersistence
from torchrl_voila.envs.model import POMDPModel
from torchrl_voila.modules.noise import draw_normal
from torchrl_voila.modules.transition_classifier import TransitionClassifier

# INFERENCE_OPTIONS and NETWORK_CLASSES live in envs.learned_persistence; re-exported here
__all__ = ["LearnedPOMDPModel", "INFERENCE_OPTIONS", "NETWORK_CLASSES", "latent_observation_spec"]


def latent_observation_spec(encoder: nn.Module, device=None) -> Unbounded:
    """The spec of an image encoder's latent: ``float32 [encoder.latent_dim]``, unbounded.

    Examples:
        >>> from torchrl_voila.modules import ImageEncoder
        >>> latent_observation_spec(ImageEncoder((3, 8, 8), 16, channels=(4,))).shape
        torch.Size([16])
    """
    return Unbounded(shape=(int(encoder.latent_dim),), dtype=torch.float32, device=device)


class LearnedPOMDPModel(LearnedInference, LearnedPersistence, POMDPModel):
    """A POMDP model whose dynamics and observations are learned networks.

    Args:
        task_model: the real problem's model: specs, discount, episode length, tasks,
            ``initial_belief``, ``reward_and_termination`` (required), ``is_success`` and
            ``leaf_value`` (when the problem defines its own heuristic; otherwise the default
            random rollout runs on the *learned* dynamics).
        transition_generator: ``f_T``, called as ``f(cond=s, action, noise) -> s'`` on flat
            vectors in data units (e.g. :class:`~torchrl_voila.modules.Generator`), or
            ``-> s' - s`` with ``transition_residual=True``; its sample is the encoding of the
            dynamic leaves (:attr:`target_codec`, a prefix of :attr:`state_codec`'s vector).
            Or a :class:`~torchrl_voila.modules.TransitionClassifier` over the class layout of
            those leaves (every one discrete): their classes are drawn, and ``transition_residual``
            does not apply.
        observation_generator: ``f_Z``, ``f(cond=s', action, noise) -> o``.
        likelihood: ``l(s', a, o) -> logit[N]`` (e.g. :class:`~torchrl_voila.modules.LikelihoodModel`).
        observation_encoder: for a task with image observations, the frozen
            :class:`~torchrl_voila.modules.ImageEncoder` whose latent ``f_Z`` and ``l`` were
            trained in (``None``: they work on the task's observations). See the module docstring.
        network_kwargs: constructor kwargs of each network (by name), so :meth:`save` can
            rebuild them; the trainer fills it in.
        problem: ``{"name": ..., "kwargs": {...}}`` of the task (lets :meth:`load` rebuild it).
        transition_residual: ``f_T`` returns the step ``s' - s`` (default ``False``: ``s'``).
        rejuvenation_scale: the particle filter's roughening after resampling, as a fraction
            of each state feature's standard deviation in the training data (default 0.03;
            0 turns it off). See :meth:`_metropolis_rejuvenate`.
        likelihood_exponent: the power ``beta`` of the tempered likelihood ``exp(l)^beta``
            that weights particles in the filter, the planner's tree and rejuvenation (default
            0.3; 1 is the likelihood as trained). See :meth:`_observation_log_prob`.
        observation_check: the tolerance of the observation check, in standard deviations of
            each observation feature in the training data: a state whose ``f_Z`` prediction
            ``f_Z(s', a, 0)`` misses a feature of the observation by more than this loses
            weight (default 0: off; 1.5 is the value measured in docs/results.md). See
            :meth:`_observation_check_penalty`.
        observation_check_penalty: the nats a state loses when its prediction misses by twice
            the tolerance or more (default 10; linear in between).
        transition_temperature: the scale ``tau`` of ``f_T``'s noise, ``s' = f_T(s, a, tau *
            omega)`` with ``omega ~ N(0, I)`` (default 1: the learned distribution; 0: its
            central sample, a deterministic transition). In [0, 1]. Why lower it: where the
            learned transition is wrong with a small probability (a move through a wall it
            lets through for a few percent of the noise draws), a planner learns that
            *repeating* the move eventually succeeds, and pushes into the wall for the rest
            of the episode; with ``tau = 0`` such a move fails every time from the same
            state. Use it for systems known to be (nearly) deterministic.
        likelihood_features: the likelihood reads the task's derived features of ``s'``
            (:meth:`~torchrl_voila.envs.POMDPModel.likelihood_features`, e.g. a camera's view
            profile) after the state's encoding (default ``False``: the encoding alone); what
            ``TrainingConfig.likelihood_features`` trained it with (saved with the model).
        device, seed: as for every model (default device: the task model's).

    Examples:
        >>> import torch
        >>> from torchrl_voila.envs.problems.floor_positioning import FloorPositioning
        >>> from torchrl_voila.modules import Generator, LikelihoodModel
        >>> task = FloorPositioning(seed=0)
        >>> model = LearnedPOMDPModel(
        ...     task,
        ...     Generator(2, 2, 9, hidden_dim=16, num_layers=1),
        ...     Generator(4, 2, 9, hidden_dim=16, num_layers=1),
        ...     LikelihoodModel(2, 9, 4, hidden_dim=16, num_layers=1),
        ... )
        >>> td = model.initial_belief(5)
        >>> td["action"] = torch.zeros(5, dtype=torch.long)
        >>> out = model.step(td)
        >>> out["next", "state", "position"].shape, out["next", "observation"].shape
        (torch.Size([5, 2]), torch.Size([5, 4]))
        >>> model.observation_log_prob(out["next", "state"], td["action"], out["next", "observation"]).shape
        torch.Size([5])
    """

    def __init__(
        self,
        task_model: POMDPModel,
        transition_generator: nn.Module,
        observation_generator: nn.Module,
        likelihood: nn.Module,
        *,
        observation_encoder: nn.Module | None = None,
        network_kwargs: dict[str, dict] | None = None,
        problem: dict | None = None,
        transition_residual: bool = False,
        rejuvenation_scale: float = 0.03,
        likelihood_exponent: float = 0.3,
        observation_check: float = 0.0,
        observation_check_penalty: float = 10.0,
        transition_temperature: float = 1.0,
        likelihood_features: bool = False,
        device=None,
        seed: int | None = 0,
    ) -> None:
        if not isinstance(task_model, POMDPModel):
            raise TypeError(f"LearnedPOMDPModel needs a POMDPModel as task model, got {type(task_model).__name__}")
        if isinstance(task_model, LearnedPOMDPModel):
            raise TypeError("the task model of a LearnedPOMDPModel must be the real problem, not another learned model")
        if type(task_model).reward_and_termination is POMDPModel.reward_and_termination:
            # Rewards and terminals are task knowledge: the task must expose them.
            raise TypeError(
                f"{task_model.name} does not implement reward_and_termination(state, action, next_state), "
                "which a LearnedPOMDPModel takes its rewards and terminals from"
            )
        device = task_model.device if device is None else torch.device(device)
        super().__init__(device=device, seed=seed)
        self.task_model = task_model.to(device)
        self.state_spec = self.task_model.state_spec
        self.action_spec = self.task_model.action_spec
        #: what the real env emits; the model's :attr:`observation_spec` is the latent for images
        self.raw_observation_spec = self.task_model.observation_spec
        self.observation_encoder = None
        if observation_encoder is not None:
            shape = getattr(observation_encoder, "image_shape", None)
            if shape is None or tuple(shape) != tuple(self.raw_observation_spec.shape):
                raise ValueError(
                    f"LearnedPOMDPModel: observation_encoder reads images of shape {shape}, but {task_model.name} "
                    f"observes {tuple(self.raw_observation_spec.shape)}"
                )
            self.observation_encoder = observation_encoder.to(device).eval().requires_grad_(False)
        self.observation_spec = (self.raw_observation_spec if observation_encoder is None
                                 else latent_observation_spec(observation_encoder, device))
        self.task_spec = self.task_model.task_spec
        self.discount = self.task_model.discount
        self.max_episode_steps = self.task_model.max_episode_steps
        self.rollout_depth = self.task_model.rollout_depth
        self.state_leaf_roles = dict(self.task_model.state_leaf_roles)
        self.state_bitmasks = dict(self.task_model.state_bitmasks)
        self.deterministic_dynamics = bool(self.task_model.deterministic_dynamics)
        self.likelihood_feature_dim = int(self.task_model.likelihood_feature_dim)
        #: the likelihood's input is the state's encoding followed by the task's likelihood features
        self.uses_likelihood_features = bool(likelihood_features)
        if self.uses_likelihood_features and not self.likelihood_feature_dim:
            raise ValueError(f"LearnedPOMDPModel: likelihood_features=True, but {task_model.name} declares no "
                             "likelihood features (likelihood_feature_dim = 0)")
        self._build_codecs()
        self.transition_generator = transition_generator.to(device).eval()
        #: ``f_T`` is a categorical head over the dynamic leaves' classes (not a generator of their encoding)
        self.categorical_transition = isinstance(transition_generator, TransitionClassifier)
        self.observation_generator = observation_generator.to(device).eval()
        self.likelihood = likelihood.to(device).eval()
        for net in (self.transition_generator, self.observation_generator, self.likelihood):
            if hasattr(net, "check_input_values"):
                net.check_input_values = False  # the model validates once, at its public entry points
            net.requires_grad_(False)
        self.network_kwargs = {name: dict(kw) for name, kw in (network_kwargs or {}).items()}
        self.problem = dict(problem) if problem is not None else None
        self.transition_residual = bool(transition_residual)
        if not rejuvenation_scale >= 0:
            raise ValueError(f"LearnedPOMDPModel: rejuvenation_scale must be >= 0, got {rejuvenation_scale}")
        self.rejuvenation_scale = float(rejuvenation_scale)
        if not 0 < likelihood_exponent <= 1:
            raise ValueError(f"LearnedPOMDPModel: likelihood_exponent must be in (0, 1], got {likelihood_exponent}")
        self.likelihood_exponent = float(likelihood_exponent)
        if not observation_check >= 0:
            raise ValueError(f"LearnedPOMDPModel: observation_check must be >= 0, got {observation_check}")
        if not observation_check_penalty >= 0:
            raise ValueError(
                f"LearnedPOMDPModel: observation_check_penalty must be >= 0, got {observation_check_penalty}"
            )
        self.observation_check = float(observation_check)
        self.observation_check_penalty = float(observation_check_penalty)
        if not 0 <= transition_temperature <= 1:
            raise ValueError(f"LearnedPOMDPModel: transition_temperature must be in [0, 1], got {transition_temperature}")
        self.transition_temperature = float(transition_temperature)
        #: checksum of the file this model was loaded from or last saved to (None: never on disk)
        self.checksum: str | None = None
        self._check_network_dims()

    def _build_codecs(self) -> None:
        codecs = state_codecs(self.task_model)
        #: the networks' state input (dynamic, then static leaves) and f_T's sample (dynamic leaves)
        self.state_codec, self.target_codec = codecs.input, codecs.target
        self.static_keys, self.derived_keys = codecs.static_keys, codecs.derived_keys
        self.observation_codec = SpecCodec(self.observation_spec)

    def _check_network_dims(self) -> None:
        expected = {
            "transition_generator": ("sample_dim", self.target_codec.dim, "cond_dim", self.state_codec.dim),
            "observation_generator": ("sample_dim", self.observation_codec.dim, "cond_dim", self.state_codec.dim),
            "likelihood": ("obs_dim", self.observation_codec.dim, "state_dim", self.state_codec.dim
                           + (self.likelihood_feature_dim if self.uses_likelihood_features else 0)),
        }
        if self.categorical_transition:  # checked below, against the class layouts
            del expected["transition_generator"]
        for name, (out_attr, out_dim, in_attr, in_dim) in expected.items():
            net = getattr(self, name)
            for attr, dim in ((out_attr, out_dim), (in_attr, in_dim)):
                if hasattr(net, attr) and getattr(net, attr) != dim:
                    raise ValueError(
                        f"LearnedPOMDPModel: {name}.{attr} is {getattr(net, attr)}, but the task "
                        f"{self.task_model.name} needs {dim} (state dim {self.state_codec.dim}, "
                        f"learned-leaf dim {self.target_codec.dim}, observation dim {self.observation_codec.dim})"
                    )
        if self.categorical_transition:
            layout = self.target_codec.class_layout() if self.target_codec.is_discrete else None
            head = self.transition_generator
            one_hot = head.input_encoding == "classes"
            if one_hot and not self.state_codec.is_discrete:
                raise ValueError(f"LearnedPOMDPModel: the TransitionClassifier reads one-hot classes, but "
                                 f"{self.task_model.name}'s state leaves {self.state_codec.continuous_keys} are continuous")
            width = sum(self.state_codec.class_layout().num_classes) if one_hot else self.state_codec.dim
            if layout is None or tuple(head.num_classes) != layout.num_classes or head.state_dim != width:
                raise ValueError(
                    f"LearnedPOMDPModel: the TransitionClassifier reads states of {head.state_dim} features and "
                    f"predicts classes {list(head.num_classes)}, but {self.task_model.name} has {width} "
                    + (f"and the classes {list(layout.num_classes)} ({', '.join(map(str, layout.keys))})" if layout
                       else f"and continuous dynamic leaves {self.target_codec.continuous_keys}")
                )
        num_actions = getattr(self.transition_generator, "num_actions", self.num_actions)
        if num_actions != self.num_actions:
            raise ValueError(f"LearnedPOMDPModel: networks take {num_actions} actions, the task has {self.num_actions}")

    @property
    def name(self) -> str:
        return f"Learned{self.task_model.name}"

    # ------------------------------------------------------------------ device
    def to(self, device) -> "LearnedPOMDPModel":
        device = torch.device(device)
        if device == self.device:
            return self
        self.task_model = self.task_model.to(device)
        super().to(device)
        self._build_codecs()
        return self

    # ------------------------------------------------------------------ task knowledge
    def _sample_task(self, n, generator):
        return self.task_model._sample_task(n, generator)

    def _initial_belief(self, n, task, generator):
        return self.task_model._initial_belief(n, task, generator)

    def reward_and_termination(self, state, action, next_state):
        return self.task_model.reward_and_termination(state, action, next_state)

    def _likelihood_features(self, state):
        return self.task_model._likelihood_features(state)

    def _is_success(self, state):
        return self.task_model._is_success(state)

    @property
    def leaf_value_bound(self) -> str:
        """The task's, where its heuristic is the leaf (on learned states it is only as good as them)."""
        if type(self.task_model)._leaf_value is POMDPModel._leaf_value:
            return "none"
        return self.task_model.leaf_value_bound

    @property
    def num_leaf_options(self) -> int:
        """The task's commitment options (VOPP's ``belief_leaf``), valued on the learned states."""
        return self.task_model.num_leaf_options

    def _leaf_option_values(self, state):
        return self.task_model._leaf_option_values(state)

    def _leaf_value(self, state, depth, generator):
        if type(self.task_model)._leaf_value is POMDPModel._leaf_value:
            # The task has no heuristic of its own: roll out on the learned dynamics.
            return super()._leaf_value(state, depth, generator)
        return self.task_model._leaf_value(state, depth, generator)

    # ------------------------------------------------------------------ observations
    def encode_observation(self, observation: torch.Tensor) -> torch.Tensor:
        """A real observation in the model's own form: camera frames ``uint8 [*B, C, H, W]``
        become latents ``float32 [*B, latent_dim]`` (the frozen encoder); latents, and every
        observation of a model without an encoder, are returned as they are."""
        if self.observation_encoder is None or not self._is_raw_observation(observation):
            return observation
        with torch.no_grad():
            return self.observation_encoder(observation.to(self.device)).float()

    def _is_raw_observation(self, observation) -> bool:
        # a frame has the camera's dtype (uint8) and trailing shape; a latent is float [..., latent_dim]
        raw, event = self.raw_observation_spec, len(self.raw_observation_spec.shape)
        return (isinstance(observation, torch.Tensor) and observation.dtype == raw.dtype
                and observation.ndim >= event and observation.shape[observation.ndim - event:] == raw.shape)

    def observation_log_prob(self, next_state, action, observation, *, validate=None):
        """As for every model; with an image encoder, ``observation`` may be frames (encoded
        here, one per row: the particle filter encodes its one frame first) or latents."""
        return super().observation_log_prob(next_state, action, self.encode_observation(observation), validate=validate)

    # ------------------------------------------------------------------ learned parts
    def _noise(self, n: int, dim: int, generator: torch.Generator) -> torch.Tensor:
        """``N(0, I)`` draws ``[n, dim]`` on the model's device (:func:`~torchrl_voila.modules.noise.draw_normal`)."""
        return draw_normal((n, dim), generator, torch.empty((), device=self.device))

    def _transition(self, state, action, generator):
        """``s' = f_T(s, a, tau * omega_T)`` for flat rows ``[N]`` (no observation drawn)."""
        n = action.shape[0]
        if self.categorical_transition:  # the classes of every dynamic leaf element, Gumbel noise scaled by tau
            head_input = (self.state_codec.encode_class_onehot(state) if self.transition_generator.input_encoding
                          == "classes" else self.state_codec.encode(state))  # one encoding, the one the head reads
            classes = self.transition_generator.sample(head_input, action, temperature=self.transition_temperature,
                                                       generator=generator)
            return self._complete_state(state, self.target_codec.decode_classes(classes))
        state_vector = self.state_codec.encode(state)
        omega_t = self._noise(n, self.target_codec.dim, generator)
        if self.transition_temperature != 1.0:
            omega_t = omega_t * self.transition_temperature
        sample = self.transition_generator(state_vector, action, omega_t)  # s' = f_T(s, a, omega_T)
        if self.transition_residual:  # f_T gave the step s' - s (the target is the input's prefix)
            sample = state_vector[:, : self.target_codec.dim] + sample
        return self._next_state(state, sample)

    def _sample_observation(self, next_state, action, generator):
        """``o = f_Z(s', a, omega_Z)`` for flat rows ``[N]``, decoded into the observation spec."""
        # Condition f_Z on the state actually returned (projected into the state space).
        next_vector = self.state_codec.encode(next_state)
        omega_z = self._noise(action.shape[0], self.observation_codec.dim, generator)
        return self.observation_codec.decode(self.observation_generator(next_vector, action, omega_z))

    @torch.no_grad()
    def _step(self, state, action, generator):
        n = action.shape[0]
        next_state = self._transition(state, action, generator)
        observation = self._sample_observation(next_state, action, generator)
        reward, terminated = self.task_model.reward_and_termination(state, action, next_state)
        return TensorDict(
            {
                "state": next_state,
                "observation": observation,
                "reward": reward.float(),
                "terminated": terminated.bool(),
            },
            batch_size=[n],
            device=self.device,
        )

    @torch.no_grad()
    def _propose(self, belief, action, observation, generator):
        """The bootstrap proposal without ``f_Z``: the filter needs ``s'`` and its weight, not a
        simulated observation. The weight ``log_weight`` is also returned as
        ``"log_likelihood"`` so that :meth:`rejuvenate` reuses it at the resampled particles."""
        b, p = belief.batch_size
        state = belief["state"].reshape(b * p)
        flat_action = action.reshape(b, 1).expand(b, p).reshape(b * p)
        next_state = self._transition(state, flat_action, generator)
        _, terminated = self.task_model.reward_and_termination(state, flat_action, next_state)
        next_state = next_state.reshape(b, p)
        log_w = self._grouped_log_prob(next_state, action, observation)
        out = belief.copy()  # filter memory, if any, carried unchanged
        out.set("state", next_state)
        out.set("terminated", terminated.bool().reshape(b, p))
        out.set("log_weight", log_w)
        out.set("log_likelihood", log_w)
        return out

    def _next_state(self, state, target_vector: torch.Tensor):
        """``s'`` from an encoding of its dynamic leaves: decoded into the spec, then completed
        (:meth:`_complete_state`)."""
        return self._complete_state(state, self.target_codec.decode(target_vector))

    def _complete_state(self, state, next_state):
        """``s'`` from its dynamic leaves ``next_state``: static leaves copied from ``s`` (bitwise:
        never learned), derived ones recomputed by the task."""
        for key in self.static_keys:
            next_state.set(key, state.get(key))
        if self.derived_keys:
            next_state = self.task_model.derive_state(next_state, previous=state)
        return next_state
