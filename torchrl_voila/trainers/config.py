"""Configuration of VOiLA training: the stages, their networks and the hyperparameters."""
from __future__ import annotations

import dataclasses
import hashlib
import json

__all__ = ["STAGES", "IMAGE_STAGE", "TRANSITION_STAGE", "TRANSITION_MODELS", "STAGE_NETWORKS", "ARCHITECTURE_FIELDS", "STAGE_FIELDS", "OBSERVATION_MODELS",
           "MAX_CATEGORICAL_KEYS", "TrainingConfig", "build_autoencoder", "build_networks", "observation_keys_for",
           "transition_model_for",
           "stage_config", "stages_for"]

#: The stages of every problem, in order.
STAGES = ("diffusion", "distill", "likelihood")
#: The stage run first when the observation is an image (``uint8 [C, H, W]``): the other
#: stages then learn in its latent (:func:`stages_for`).
IMAGE_STAGE = "autoencoder"
#: The stage that trains a categorical transition head (``TrainingConfig.transition_model``):
#: it replaces ``diffusion`` and ``distill`` (:func:`stages_for`).
TRANSITION_STAGE = "transition"
#: ``TrainingConfig.transition_model`` values: ``"categorical"`` learns ``f_T`` as one softmax per
#: element of the dynamic state leaves (:class:`~torchrl_voila.modules.TransitionClassifier`,
#: cross-entropy, the ``transition`` stage); ``"diffusion"`` the transition diffusion model and
#: its distilled generator; ``"auto"`` picks categorical where every dynamic state leaf is
#: discrete (:meth:`~torchrl_voila.data.SpecCodec.class_layout`).
TRANSITION_MODELS = ("auto", "categorical", "diffusion")
#: ``TrainingConfig.observation_model`` values: ``"categorical"`` learns one softmax over a task's
#: observation ids (sampler and likelihood at once, :class:`~torchrl_voila.modules.ObservationClassifier`,
#: trained in the likelihood stage: VOPP then branches on the ids exactly); ``"continuous"`` the
#: observation diffusion model, its distilled generator and the contrastive likelihood;
#: ``"auto"`` picks categorical where the task names its observations by ids (at most
#: :data:`MAX_CATEGORICAL_KEYS` of them, not images).
OBSERVATION_MODELS = ("auto", "categorical", "continuous")
#: the largest id space a categorical observation model is built for (a softmax of that width)
MAX_CATEGORICAL_KEYS = 4096
#: Networks trained by each stage (a categorical observation model has no observation
#: denoiser or generator: the stages train the networks of this list that the run has).
STAGE_NETWORKS = {
    "autoencoder": ("autoencoder",),
    "diffusion": ("transition_denoiser", "observation_denoiser"),
    "distill": ("transition_generator", "observation_generator"),
    "likelihood": ("likelihood",),
    TRANSITION_STAGE: ("transition_classifier",),
}
#: Config fields a resumed run must share with the run that wrote its checkpoints.
ARCHITECTURE_FIELDS = (
    "hidden_dim", "num_layers", "seed", "num_ode_steps", "distill_noise_draws", "transition_residual",
    "likelihood_fourier_features", "likelihood_fourier_scale", "likelihood_ensemble", "sampler_fourier_features",
    "sampler_fourier_scale", "generator_hidden_dim", "observation_model",
)
_OPTIMISATION = ("seed", "hidden_dim", "num_layers", "learning_rate", "lr_schedule", "lr_final_fraction", "grad_clip")
_SAMPLER = ("batch_size", "transition_residual", "sampler_fourier_features", "sampler_fourier_scale")
#: Distillation's options and their "off" values (the behaviour of runs before they existed):
#: recorded in its provenance only when set, so those runs' checkpoints keep their hashes.
DISTILL_OPTION_DEFAULTS = {"distill_init": "scratch", "distill_patience": 0}
#: The early-stopping fields, recorded with ``distill_patience`` when it is on.
DISTILL_CHECK_FIELDS = ("distill_check_every", "distill_check_rows", "distill_min_improvement")
#: The config fields a stage's result depends on: a stage checkpoint records them (its
#: provenance), and reusing it under other values is an error (or a retrain with ``force``).
#: Step counts are not among them (a larger count continues a stage), nor are ``device``,
#: ``checkpoint_every`` and ``log_every``.
STAGE_FIELDS = {
    "autoencoder": ("seed", "learning_rate", "lr_schedule", "lr_final_fraction", "grad_clip", "autoencoder_batch_size",
                    "latent_dim", "autoencoder_channels"),
    "diffusion": _OPTIMISATION + _SAMPLER,
    "distill": _OPTIMISATION + _SAMPLER + ("generator_hidden_dim", "num_ode_steps", "distill_noise_draws"),
    "likelihood": _OPTIMISATION + ("likelihood_batch_size", "likelihood_cluster_size", "likelihood_neighbour_pool",
                                   "likelihood_fourier_features", "likelihood_fourier_scale", "likelihood_ensemble"),
    TRANSITION_STAGE: _OPTIMISATION + ("batch_size", "transition_change_share", "transition_input"),
}

#: The likelihood's local-negative fields, recorded in its provenance only when they are used.
LOCAL_NEGATIVE_FIELDS = ("likelihood_local_negatives", "likelihood_local_shift", "likelihood_local_turn")
#: The likelihood's other options and their "off" values: recorded in its provenance only when set.
LIKELIHOOD_OPTION_DEFAULTS = {"likelihood_form": "joint", "likelihood_fourier_keys": (), "likelihood_nll_weight": 0.0,
                              "likelihood_state_keys": (), "likelihood_contrastive_weight": 1.0,
                              "likelihood_hidden_dim": None, "likelihood_features": False}


@dataclasses.dataclass
class TrainingConfig:
    """Hyperparameters of VOiLA training (defaults chosen on FloorPositioning; docs/voila.md says why).

    The paper gives no training hyperparameters; :meth:`large` is the networks' default
    width (256) with larger batches and more steps, for a GPU.
    """

    diffusion_steps: int = 40_000
    #: the one-pass student needs far more steps than its loss suggests to be as sharp at
    #: walls as its ODE teacher (docs/voila.md, "Longer distillation"; benchmarks/floor_wall_leaks.py)
    distill_steps: int = 80_000
    likelihood_steps: int = 9000
    #: the categorical transition head (``transition_model``; replaces diffusion and distill)
    transition_steps: int = 3000
    #: the image autoencoder (image problems only; see :func:`stages_for`)
    autoencoder_steps: int = 4000
    autoencoder_batch_size: int = 64
    #: the image latent the other stages learn in (64 in the paper)
    latent_dim: int = 64
    #: widths of the encoder's strided convolutions (each halves the image; the decoder mirrors them)
    autoencoder_channels: tuple = (32, 64, 128)
    batch_size: int = 256
    #: in-batch InfoNCE scores an N x N matrix: its cost grows about as N^2
    likelihood_batch_size: int = 64
    #: likelihood minibatches are clusters of this many nearest neighbours in observation
    #: (hard negatives: the states that explain alike observations; data.NeighbourhoodSampler);
    #: 1 samples uniformly
    likelihood_cluster_size: int = 8
    #: candidates the clusters are picked from
    likelihood_neighbour_pool: int = 4096
    #: how observations are learned (:data:`OBSERVATION_MODELS`; the run records what ``"auto"`` chose)
    observation_model: str = "auto"
    #: how transitions are learned (:data:`TRANSITION_MODELS`; the run records what ``"auto"`` chose)
    transition_model: str = "auto"
    #: the categorical head's weight on rare changes: an element that changes in a row weighs
    #: ``max(1, share / rate)``, ``rate`` how often its leaf changes in the data (0: plain
    #: cross-entropy; objectives.TransitionClassifierLoss)
    transition_change_share: float = 0.05
    #: what the categorical head reads: ``"classes"`` every state element's class one-hot where
    #: every input leaf is discrete (else the vector), ``"vector"`` the state codec's encoding
    #: (modules.TransitionClassifier's ``input_encoding``)
    transition_input: str = "classes"
    #: random Fourier features of the likelihood's standardised inputs (0: raw inputs), and the
    #: standard deviation of their frequencies (cycles per standard deviation of the input)
    likelihood_fourier_features: int = 32
    likelihood_fourier_scale: float = 5.0
    #: independently initialised likelihood models, each on its own minibatches, averaged
    #: (modules.LikelihoodEnsemble; 1: a single LikelihoodModel). Costs that many times the
    #: likelihood's training and evaluation time.
    likelihood_ensemble: int = 3
    #: displaced copies of each tuple's ``s'`` (its planar pose moved; objectives.PoseShift) that
    #: its observation must rank below ``s'``, a term beside in-batch InfoNCE (0: none), and the
    #: standard deviation of the offset draws in position (data units) and heading (rad)
    #: (docs/voila.md, "Local negatives")
    likelihood_local_negatives: int = 0
    #: ``"joint"`` (an MLP of ``(s', a, o)``), ``"gaussian"`` (an MLP of ``(s', a)`` predicting a
    #: diagonal Gaussian over the standardised observation) or ``"gaussian_shared"`` (its mean only,
    #: one scale per feature); modules.LikelihoodModel
    likelihood_form: str = "joint"
    #: state leaves whose features the likelihood's Fourier features see (empty: every feature),
    #: e.g. ``("position", "orientation")`` for a camera that sees the pose and not the velocities
    likelihood_fourier_keys: tuple = ()
    #: weight of the matching tuples' negative log-likelihood beside InfoNCE (gaussian form only; 0: none)
    likelihood_nll_weight: float = 0.0
    #: weight of the in-batch InfoNCE terms (0 with likelihood_nll_weight > 0: maximum likelihood alone)
    likelihood_contrastive_weight: float = 1.0
    #: apply the problem's ``training_defaults`` (POMDPModel) to the fields this config leaves at
    #: their default values (False: the package's defaults for every problem)
    problem_defaults: bool = True
    #: fields the caller chose on purpose: the problem's ``training_defaults`` never replace
    #: them, even where the chosen value equals the package default (``voila train`` lists
    #: every flag given on its command line here)
    explicit_fields: tuple = ()
    #: state leaves the likelihood reads (a key names a leaf or its last part); None: the problem's
    #: declaration (``POMDPModel.likelihood_state_keys``, every leaf unless it declares some);
    #: ``()`` or ``"all"``: every leaf. Training records the keys it used.
    likelihood_state_keys: tuple | None = None
    #: the likelihood also reads the problem's derived features of ``s'``
    #: (``POMDPModel.likelihood_features``, e.g. a camera's view of the scene's geometry), appended
    #: to the state's encoding; False: the leaves alone
    likelihood_features: bool = False
    likelihood_local_shift: float = 0.5
    likelihood_local_turn: float = 0.35
    #: random Fourier features of the state that the denoisers and generators are conditioned
    #: on (0: raw inputs): a wall makes f_T a step function of the state (blocked or moved).
    #: Low frequencies generalise best to held-out states (docs/voila.md, "Fourier features
    #: of the samplers' condition")
    sampler_fourier_features: int = 32
    sampler_fourier_scale: float = 0.6
    #: the distilled generators' own width (None: ``hidden_dim``). The teacher runs
    #: ``num_ode_steps`` evaluations and can refine a sharp wall; a one-pass student needs
    #: capacity or steps to match it (docs/results.md, "Distillation and walls")
    generator_hidden_dim: int | None = None
    #: width of the likelihood's MLP (None: hidden_dim)
    likelihood_hidden_dim: int | None = None
    #: the tempering ``beta`` the learned model is saved with (``exp(l)^beta``; None: the model's
    #: default, ``LearnedPOMDPModel``'s 0.3); not a stage's input, so outside the provenance
    likelihood_exponent: float | None = None
    learning_rate: float = 1e-3
    #: ``"cosine"`` (decay to ``lr_final_fraction * learning_rate`` over each stage) or ``"constant"``
    lr_schedule: str = "cosine"
    lr_final_fraction: float = 0.02
    grad_clip: float | None = 1.0
    hidden_dim: int = 128
    num_layers: int = 3
    num_ode_steps: int = 32
    #: f_T learns the step ``s' - s`` instead of ``s'``: standardised, a step's scale is a
    #: fraction of the state's range, so the same relative error is that much smaller in
    #: state units (docs/voila.md, "Residual transitions")
    transition_residual: bool = True
    #: teacher ODE samples precomputed per transition for distillation (0: run the ODE every step)
    distill_noise_draws: int = 4
    #: how the distilled generators start: ``"teacher"``, as their diffusion teacher's one-step
    #: ODE sampler (the same trunk; objectives.warm_start_from_teacher; needs
    #: ``generator_hidden_dim`` None), or ``"scratch"``, from random weights
    distill_init: str = "scratch"
    #: early stopping of distillation (0: off). Every ``distill_check_every`` steps the students'
    #: disagreement with their teachers is measured on ``distill_check_rows`` data rows, each
    #: with a noise draw of its own that training never uses (the mean squared error in the
    #: teacher's standardised units, summed over the generators); the stage ends once
    #: ``distill_patience`` checks in a row have not lowered the best one by a relative
    #: ``distill_min_improvement``
    distill_patience: int = 0
    distill_check_every: int = 1000
    distill_check_rows: int = 4096
    distill_min_improvement: float = 0.02
    checkpoint_every: int = 500
    log_every: int = 50
    seed: int = 0
    device: str = "cpu"

    @classmethod
    def large(cls, **overrides) -> "TrainingConfig":
        """Wider networks and longer training (GPU scale)."""
        base = dict(diffusion_steps=160_000, distill_steps=80_000, likelihood_steps=30_000, batch_size=1024,
                    likelihood_batch_size=256, hidden_dim=256, distill_noise_draws=8, checkpoint_every=2000)
        base.update(overrides)
        return cls(**base)

    def steps(self, stage: str) -> int:
        return int(getattr(self, f"{stage}_steps"))

    def validate(self) -> "TrainingConfig":
        names = {f.name for f in dataclasses.fields(TrainingConfig)}
        explicit = (self.explicit_fields,) if isinstance(self.explicit_fields, str) else tuple(self.explicit_fields)
        if not set(explicit) <= names:
            raise ValueError(f"explicit_fields must name TrainingConfig fields, got {sorted(set(explicit) - names)}")
        self.explicit_fields = explicit
        channels = self.autoencoder_channels
        if isinstance(channels, str):  # a command line's "32,64,128"
            channels = [part for part in channels.replace(" ", "").split(",") if part]
        try:
            channels = tuple(int(c) for c in channels)
        except (TypeError, ValueError):
            channels = ()
        if not channels or min(channels) < 1:
            raise ValueError(f"autoencoder_channels must be a non-empty list of positive widths, got "
                             f"{self.autoencoder_channels!r}")
        keys = self.likelihood_fourier_keys
        if isinstance(keys, str):  # a command line's "position,orientation"
            keys = [part for part in keys.replace(" ", "").split(",") if part]
        self.likelihood_fourier_keys = tuple(str(key) for key in keys)
        keys = self.likelihood_state_keys
        if isinstance(keys, str):  # a command line's "position,orientation,wall_config" or "all"
            keys = [] if keys.strip() == "all" else [part for part in keys.replace(" ", "").split(",") if part]
        self.likelihood_state_keys = None if keys is None else tuple(str(key) for key in keys)
        self.autoencoder_channels = channels  # one form (a tuple of ints), so provenance compares alike
        for field in ("diffusion_steps", "distill_steps", "likelihood_steps", "autoencoder_steps", "transition_steps",
                      "distill_noise_draws", "sampler_fourier_features", "likelihood_fourier_features"):
            if int(getattr(self, field)) < 0:
                raise ValueError(f"{field} must be >= 0, got {getattr(self, field)}")
        for field in ("batch_size", "autoencoder_batch_size", "latent_dim", "hidden_dim", "num_layers", "num_ode_steps",
                      "checkpoint_every", "log_every",
                      "likelihood_cluster_size", "likelihood_neighbour_pool", "likelihood_ensemble"):
            if int(getattr(self, field)) < 1:
                raise ValueError(f"{field} must be >= 1, got {getattr(self, field)}")
        if self.likelihood_form not in ("joint", "gaussian", "gaussian_shared"):
            raise ValueError(f"likelihood_form must be 'joint', 'gaussian' or 'gaussian_shared', got "
                             f"{self.likelihood_form!r}")
        if not self.likelihood_nll_weight >= 0 or (self.likelihood_nll_weight and self.likelihood_form == "joint"):
            raise ValueError(f"likelihood_nll_weight must be >= 0, and 0 unless likelihood_form='gaussian'; got "
                             f"{self.likelihood_nll_weight} with {self.likelihood_form!r}")
        if not self.likelihood_contrastive_weight >= 0 or not (
                self.likelihood_contrastive_weight or self.likelihood_nll_weight or self.likelihood_local_negatives):
            raise ValueError(f"likelihood_contrastive_weight must be >= 0, and > 0 unless likelihood_nll_weight or "
                             f"likelihood_local_negatives is; got {self.likelihood_contrastive_weight}")
        if not isinstance(self.likelihood_features, bool):
            raise ValueError(f"likelihood_features must be True or False, got {self.likelihood_features!r}")
        if self.likelihood_features and self.likelihood_local_negatives:
            raise ValueError("likelihood_features and likelihood_local_negatives do not combine: a local negative "
                             "moves the pose in the state's encoding and would keep the features of the unmoved pose")
        if int(self.likelihood_local_negatives) < 0:
            raise ValueError(f"likelihood_local_negatives must be >= 0, got {self.likelihood_local_negatives}")
        if not (self.likelihood_local_shift >= 0 and self.likelihood_local_turn >= 0):
            raise ValueError(f"likelihood_local_shift and likelihood_local_turn must be >= 0, got "
                             f"{self.likelihood_local_shift} and {self.likelihood_local_turn}")
        if self.likelihood_batch_size < 2:
            raise ValueError(f"likelihood_batch_size must be >= 2 (in-batch negatives), got {self.likelihood_batch_size}")
        for field in ("sampler_fourier_scale", "likelihood_fourier_scale", "learning_rate"):
            if not getattr(self, field) > 0:
                raise ValueError(f"{field} must be positive, got {getattr(self, field)}")
        if self.generator_hidden_dim is not None and int(self.generator_hidden_dim) < 1:
            raise ValueError(f"generator_hidden_dim must be >= 1 or None, got {self.generator_hidden_dim}")
        if self.likelihood_hidden_dim is not None and int(self.likelihood_hidden_dim) < 1:
            raise ValueError(f"likelihood_hidden_dim must be >= 1 or None, got {self.likelihood_hidden_dim}")
        if self.likelihood_exponent is not None and not 0 < self.likelihood_exponent <= 1:
            raise ValueError(f"likelihood_exponent must be in (0, 1] or None, got {self.likelihood_exponent}")
        if self.transition_model not in TRANSITION_MODELS:
            raise ValueError(f"transition_model must be one of {TRANSITION_MODELS}, got {self.transition_model!r}")
        if self.transition_input not in ("classes", "vector"):
            raise ValueError(f"transition_input must be 'classes' or 'vector', got {self.transition_input!r}")
        if not 0.0 <= self.transition_change_share <= 1.0:
            raise ValueError(f"transition_change_share must be in [0, 1], got {self.transition_change_share}")
        if self.observation_model not in OBSERVATION_MODELS:
            raise ValueError(f"observation_model must be one of {OBSERVATION_MODELS}, got {self.observation_model!r}")
        if self.lr_schedule not in ("cosine", "constant"):
            raise ValueError(f"lr_schedule must be 'cosine' or 'constant', got {self.lr_schedule!r}")
        if not 0.0 <= self.lr_final_fraction <= 1.0:
            raise ValueError(f"lr_final_fraction must be in [0, 1], got {self.lr_final_fraction}")
        if self.distill_init not in ("teacher", "scratch"):
            raise ValueError(f"distill_init must be 'teacher' or 'scratch', got {self.distill_init!r}")
        if self.distill_init == "teacher" and self.generator_hidden_dim not in (None, self.hidden_dim):
            raise ValueError(f"distill_init='teacher' copies the teacher's layers, so generator_hidden_dim must be None "
                             f"or hidden_dim ({self.hidden_dim}), got {self.generator_hidden_dim}; or use "
                             "distill_init='scratch'")
        if int(self.distill_patience) < 0:
            raise ValueError(f"distill_patience must be >= 0 (0: no early stopping), got {self.distill_patience}")
        for field in ("distill_check_every", "distill_check_rows"):
            if int(getattr(self, field)) < 1:
                raise ValueError(f"{field} must be >= 1, got {getattr(self, field)}")
        if not self.distill_min_improvement >= 0:
            raise ValueError(f"distill_min_improvement must be >= 0, got {self.distill_min_improvement}")
        return self


def with_problem_defaults(config: TrainingConfig, task_model) -> TrainingConfig:
    """``config`` with the problem's ``training_defaults`` (``{field: value}``) for every field it
    leaves at the :class:`TrainingConfig` default and does not name in ``explicit_fields`` (a
    field set to another value keeps it), unless ``config.problem_defaults`` is False.

    Examples:
        >>> class Task:
        ...     training_defaults = {"likelihood_steps": 12000, "likelihood_form": "gaussian_shared"}
        >>> out = with_problem_defaults(TrainingConfig(likelihood_steps=50), Task())
        >>> out.likelihood_steps, out.likelihood_form
        (50, 'gaussian_shared')
        >>> with_problem_defaults(TrainingConfig(problem_defaults=False), Task()).likelihood_form
        'joint'
        >>> with_problem_defaults(TrainingConfig(explicit_fields=("likelihood_form",)), Task()).likelihood_form
        'joint'
    """
    declared = dict(getattr(task_model, "training_defaults", None) or {})
    if not config.problem_defaults or not declared:
        return config
    names = {f.name for f in dataclasses.fields(TrainingConfig)}
    unknown = sorted(set(declared) - names)
    if unknown:
        raise ValueError(f"{type(task_model).__name__}.training_defaults: {unknown} are not TrainingConfig fields")
    defaults = TrainingConfig().validate()
    unset = {name: value for name, value in declared.items()
             if name not in config.explicit_fields and getattr(config, name) == getattr(defaults, name)}
    return dataclasses.replace(config, **unset).validate()


def stage_config(config: TrainingConfig, stage: str) -> tuple[dict, str]:
    """``(fields, hash)``: the :data:`STAGE_FIELDS` of ``stage`` in ``config`` and their SHA-256.

    Examples:
        >>> fields, digest = stage_config(TrainingConfig(), "likelihood")
        >>> fields["likelihood_ensemble"], len(digest)
        (3, 64)
        >>> stage_config(TrainingConfig(likelihood_steps=1), "likelihood")[1] == digest  # steps continue a stage
        True
    """
    fields = {name: getattr(config, name) for name in STAGE_FIELDS[stage]}
    if stage in STAGES and config.observation_model == "categorical":
        # recorded only when it is not the model every earlier run trained (their checkpoints stay valid)
        fields["observation_model"] = "categorical"
    if stage == "distill":  # likewise: distillation's options, each only when it is not off
        fields.update({name: getattr(config, name) for name, off in DISTILL_OPTION_DEFAULTS.items()
                       if getattr(config, name) != off})
        if config.distill_patience:
            fields.update({name: getattr(config, name) for name in DISTILL_CHECK_FIELDS})
    if stage == "likelihood":  # likewise: the likelihood's options, each only when it is not off
        if config.likelihood_local_negatives:
            fields.update({name: getattr(config, name) for name in LOCAL_NEGATIVE_FIELDS})
        for name, off in LIKELIHOOD_OPTION_DEFAULTS.items():
            value = getattr(config, name)
            if value is not None and value != off:  # None: not resolved yet (the problem's keys)
                fields[name] = list(value) if isinstance(value, tuple) else value  # as JSON holds it
    return fields, hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()


def stages_for(observation_spec, transition_model: str = "diffusion") -> tuple[str, ...]:
    """The stages of a problem with this observation spec: :data:`IMAGE_STAGE` first for images;
    with ``transition_model="categorical"`` (:func:`transition_model_for`) :data:`TRANSITION_STAGE`
    instead of ``diffusion`` and ``distill``.

    Examples:
        >>> import torch
        >>> from torchrl.data import Bounded, Unbounded
        >>> stages_for(Unbounded(shape=(4,)))
        ('diffusion', 'distill', 'likelihood')
        >>> stages_for(Bounded(0, 255, shape=(3, 32, 32), dtype=torch.uint8))
        ('autoencoder', 'diffusion', 'distill', 'likelihood')
        >>> stages_for(Unbounded(shape=(4,)), "categorical")
        ('transition', 'likelihood')
    """
    from torchrl_voila.modules.autoencoder import image_shape_of

    learned = (TRANSITION_STAGE, "likelihood") if transition_model == "categorical" else STAGES
    return ((IMAGE_STAGE,) if image_shape_of(observation_spec) is not None else ()) + learned


def transition_model_for(task_model, config: TrainingConfig) -> str:
    """``"categorical"`` or ``"diffusion"``: how ``config.transition_model`` learns ``task_model``'s
    transitions (``"auto"``: categorical where every dynamic state leaf is discrete and the
    observations are learned by the categorical observation model too: the ``diffusion`` and
    ``distill`` stages are then not needed at all; a continuous observation model with a
    categorical transition is not built yet).

    Examples:
        >>> from torchrl_voila.envs import make_model
        >>> [transition_model_for(make_model(name), TrainingConfig()) for name in ("rocksample", "floor_positioning")]
        ['categorical', 'diffusion']
        >>> transition_model_for(make_model("rocksample"), TrainingConfig(transition_model="diffusion"))
        'diffusion'
    """
    from torchrl_voila.data.codec import state_codecs

    choice = config.transition_model
    if choice == "diffusion":
        return choice
    target = state_codecs(task_model).target
    categorical_observations = observation_keys_for(task_model, config) is not None
    if choice == "categorical" and not (target.is_discrete and categorical_observations):
        raise ValueError(
            f"transition_model='categorical' needs discrete dynamic state leaves and a categorical observation model; "
            + (f"{task_model.name}'s {target.continuous_keys} are continuous" if not target.is_discrete else
               f"{task_model.name}'s observations are learned as continuous")
            + " (use 'diffusion' or 'auto')")
    return "categorical" if target.is_discrete and categorical_observations else "diffusion"


def observation_keys_for(task_model, config: TrainingConfig) -> int | None:
    """The number of observation ids a categorical observation model of ``task_model`` has
    (``None``: the observations are learned as continuous), per ``config.observation_model``.

    Examples:
        >>> from torchrl_voila.envs import make_model
        >>> observation_keys_for(make_model("tiger"), TrainingConfig())
        2
        >>> observation_keys_for(make_model("tiger"), TrainingConfig(observation_model="continuous")) is None
        True
        >>> observation_keys_for(make_model("floor_positioning"), TrainingConfig()) is None
        True
    """
    from torchrl_voila.modules.autoencoder import image_shape_of

    choice = config.observation_model
    if choice == "continuous":
        return None
    keys = task_model.num_observation_keys if task_model.has_discrete_observations else None
    usable = keys is not None and keys <= MAX_CATEGORICAL_KEYS and image_shape_of(task_model.observation_spec) is None
    if choice == "categorical" and not usable:
        raise ValueError(
            f"observation_model='categorical' needs a task whose observations are ids (observation_key, at most "
            f"{MAX_CATEGORICAL_KEYS} of them, not images); {task_model.name} has "
            f"{'no observation ids' if keys is None else f'{keys} ids'}"
        )
    return int(keys) if usable else None


# ---------------------------------------------------------------------------- networks
def build_autoencoder(image_shape, config: TrainingConfig):
    """``(ImageAutoencoder, its encoder's constructor kwargs)`` for images of ``image_shape``."""
    from torchrl_voila.modules.autoencoder import ImageAutoencoder

    autoencoder = ImageAutoencoder(tuple(image_shape), config.latent_dim, channels=tuple(config.autoencoder_channels))
    return autoencoder.to(config.device), autoencoder.encoder.constructor_kwargs()


def build_networks(state_dim: int, observation_dim: int, num_actions: int, config: TrainingConfig,
                   transition_dim: int | None = None, num_observation_keys: int | None = None,
                   transition_classes=None, transition_input_classes=None, likelihood_state_inputs=None,
                   likelihood_feature_dim: int = 0) -> dict:
    """``{name: (network, constructor kwargs)}`` of the five VOiLA networks (untrained).

    ``likelihood_state_inputs`` (``(state_features, state_classes)``; ``None``: every feature as
    it is) is what the continuous likelihood reads (:class:`~torchrl_voila.modules.LikelihoodModel`);
    ``likelihood_feature_dim`` derived features of ``s'`` follow the state's encoding in its input
    (``TrainingConfig.likelihood_features``).

    ``state_dim`` is the networks' state input, ``transition_dim`` the part of it the
    transition samples (the dynamic leaves; default: all of it). With ``num_observation_keys``
    (a categorical observation model, :func:`observation_keys_for`) there are three: the
    transition's denoiser and generator, and an
    :class:`~torchrl_voila.modules.ObservationClassifier` as the ``"likelihood"``. With
    ``transition_classes`` (the target codec's :class:`~torchrl_voila.data.codec.ClassLayout`, a
    categorical transition model) a ``"transition_classifier"`` replaces the transition's denoiser
    and generator; with ``transition_input_classes`` (the input codec's layout) it reads the
    state's classes one-hot instead of the ``state_dim`` vector.
    """
    transition_dim = state_dim if transition_dim is None else int(transition_dim)
    from torchrl_voila.modules.networks import Denoiser, Generator, LikelihoodEnsemble, LikelihoodModel

    width = dict(hidden_dim=config.hidden_dim, num_layers=config.num_layers)
    sampler = dict(cond_dim=state_dim, cond_fourier_features=config.sampler_fourier_features,
                   fourier_scale=config.sampler_fourier_scale)
    student = dict(sampler)
    if config.generator_hidden_dim is not None:
        student["hidden_dim"] = int(config.generator_hidden_dim)
    specs = {
        "transition_denoiser": (Denoiser, dict(sample_dim=transition_dim, **sampler)),
        "observation_denoiser": (Denoiser, dict(sample_dim=observation_dim, **sampler)),
        "transition_generator": (Generator, dict(sample_dim=transition_dim, **student)),
        "observation_generator": (Generator, dict(sample_dim=observation_dim, **student)),
        "likelihood": (LikelihoodModel, dict(state_dim=state_dim + int(likelihood_feature_dim), obs_dim=observation_dim,
                                             fourier_features=config.likelihood_fourier_features,
                                             fourier_scale=config.likelihood_fourier_scale)),
    }
    if config.likelihood_form != "joint":  # older runs' saved kwargs stay as they were
        specs["likelihood"][1]["form"] = config.likelihood_form
    if config.likelihood_hidden_dim is not None:
        specs["likelihood"][1]["hidden_dim"] = int(config.likelihood_hidden_dim)
    if likelihood_state_inputs is not None:
        if num_observation_keys is not None:
            raise ValueError("likelihood_state_keys: the categorical observation model reads the whole state; "
                             "pass likelihood_state_keys='all' (or none) for it")
        features, classes = likelihood_state_inputs
        specs["likelihood"][1]["state_features"] = [int(i) for i in features]
        if classes:
            specs["likelihood"][1]["state_classes"] = [[int(v) for v in row] for row in classes]
    if num_observation_keys is not None:
        from torchrl_voila.modules.observation_classifier import ObservationClassifier

        del specs["observation_denoiser"], specs["observation_generator"]
        specs["likelihood"] = (ObservationClassifier, dict(
            state_dim=state_dim, num_keys=int(num_observation_keys), obs_dim=observation_dim,
            fourier_features=config.likelihood_fourier_features, fourier_scale=config.likelihood_fourier_scale))
    elif config.likelihood_ensemble > 1:
        cls, kwargs = specs["likelihood"]
        specs["likelihood"] = (LikelihoodEnsemble, dict(kwargs, members=config.likelihood_ensemble))
    if transition_classes is not None:
        from torchrl_voila.modules.transition_classifier import TransitionClassifier

        del specs["transition_denoiser"], specs["transition_generator"]
        # raw inputs: with the samplers' smooth Fourier features the head confused a rock's cell with
        # its neighbours on held-out states (docs/results.md, "A categorical transition head")
        one_hot = transition_input_classes is not None
        specs["transition_classifier"] = (TransitionClassifier, dict(
            state_dim=sum(transition_input_classes.num_classes) if one_hot else state_dim,
            num_classes=list(transition_classes.num_classes), leaf_sizes=list(transition_classes.leaf_sizes),
            fourier_features=0, input_encoding="classes" if one_hot else "vector"))
    out = {}
    for name, (cls, kwargs) in specs.items():
        kwargs = dict(width, **kwargs, num_actions=num_actions)  # a network's own width wins
        out[name] = (cls(**kwargs).to(config.device), kwargs)
    return out
