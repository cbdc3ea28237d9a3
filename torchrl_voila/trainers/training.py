"""Training VOiLA's learned POMDP model (paper Sec. III-B.2): diffusion -> distill -> likelihood.

Stages (each can run alone; ``"all"`` runs the missing ones in order):

1. ``diffusion``: v-prediction denoisers for the transition ``(s, a) -> s'`` and the
   observation ``(s', a) -> o`` (:class:`~torchrl_voila.objectives.DiffusionLoss`).
2. ``distill``: one-pass generators ``f_T``, ``f_Z`` regress onto the frozen denoisers' ODE
   samples from the same noise (:class:`~torchrl_voila.objectives.DistillationLoss`); the
   teacher samples are precomputed once for ``distill_noise_draws`` noises per transition.
3. ``likelihood``: ``l(s', a, o)`` by in-batch InfoNCE
   (:class:`~torchrl_voila.objectives.ContrastiveLikelihoodLoss`).

For image observations (``uint8 [C, H, W]``) an ``autoencoder`` stage runs first
(:class:`~torchrl_voila.objectives.AutoencoderLoss` on the data's frames, a ``latent_dim``
latent); the data's observations are then encoded once by its frozen encoder, the other
three stages learn in that latent, their checkpoints record the encoder's checksum as an
upstream, and the learned model saves the encoder with its networks.

Minibatches come from a :class:`~torchrl.data.TensorDictReplayBuffer` over the data set's
own storage (``RandomSampler``, its own ``torch.Generator``), each gathered from the read-only
mappings and encoded on its own (:mod:`~torchrl_voila.trainers.learning_set`): the data set is
never encoded, nor copied, whole into memory, and the standardisation statistics come from one
streaming pass. Every ``checkpoint_every`` steps, and at a stage's end, the
stage's networks, optimizer, step and RNG states are written atomically to
``RUN/checkpoints/<stage>.pt``; a later call resumes from there and reproduces an
uninterrupted run bit for bit. Metrics go to any TorchRL :class:`~torchrl.record.loggers.Logger`
(default: CSV under ``RUN/logs``, plus TensorBoard when installed) and, as curves, to
``RUN/training_curves.png``; tqdm shows progress. When all three stages are trained,
``RUN/learned_model.pt`` is written, which :meth:`LearnedPOMDPModel.load` restores.

Provenance: every stage checkpoint records the data set's checksum, the stage's config
fields (:data:`~torchrl_voila.trainers.config.STAGE_FIELDS`) and their hash, and for
``distill`` the checksum of its diffusion teacher's networks. A stage reused (skipped or
continued) under a different provenance is a :class:`ProvenanceError` naming what differs,
or, with ``force=True``, is retrained. Training ``diffusion`` invalidates (removes) the
``distill`` checkpoint distilled from the old teacher, so it is retrained too.

Run folder::

    RUN/config.json              # data set, problem, config of the latest call
    RUN/checkpoints/<stage>.pt   # latest checkpoint of each stage (autoencoder.pt for images), with its provenance
    RUN/logs/scalars/*.csv       # metrics
    RUN/training_curves.png      # loss curves of every stage
    RUN/training_summary.json    # steps, wall time, steps/s and final metrics per stage
    RUN/learned_model.pt         # the model for planning
    RUN/.lock                    # held by the one training process (fcntl)
"""
from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any, Callable

import torch
from tensordict import TensorDict

from torchrl_voila.data.codec import SpecCodec, _integer_range, state_codecs
from torchrl_voila.data.collection import load_transitions, read_manifest
from torchrl_voila.envs.learned import LearnedPOMDPModel, latent_observation_spec
from torchrl_voila.envs.learned_discrete import LearnedDiscreteObservationModel
from torchrl_voila.envs.registry import make_model
from torchrl_voila.io.atomic import atomic_write_json
from torchrl_voila.io.fileformat import state_checksum
from torchrl_voila.io.lock import FolderLockedError, folder_lock
from torchrl_voila.trainers.checkpoint import CheckpointError, load_checkpoint
from torchrl_voila.trainers.config import (
    IMAGE_STAGE,
    STAGE_NETWORKS,
    STAGES,
    TRANSITION_STAGE,
    TrainingConfig,
    build_autoencoder,
    build_networks,
    observation_keys_for,
    stage_config,
    stages_for,
    transition_model_for,
    with_problem_defaults,
)
from torchrl_voila.trainers.curves import plot_training_curves
from torchrl_voila.trainers.learning_set import CHUNK_ROWS, transition_tuples
from torchrl_voila.trainers.stages import (
    TrainingDivergedError,
    fit_stage_normalization,
    restore_networks,
    stage_complete,
    train_stage,
)

__all__ = ["STAGES", "STAGE_NETWORKS", "ProvenanceError", "TrainingConfig", "TrainingDivergedError", "build_networks",
           "train_voila"]

#: ``logger=`` names: each a TorchRL logger (``"auto"``: CSV, plus TensorBoard when installed)
LOGGER_KINDS = ("auto", "csv", "tensorboard", "wandb", "mlflow", "none")


class ProvenanceError(ValueError):
    """A trained stage was made from other data, another config or another upstream stage."""


# ---------------------------------------------------------------------------- helpers
def _make_loggers(run_dir: Path, logger) -> list:
    """TorchRL loggers from ``logger``: a :class:`~torchrl.record.loggers.Logger`, a list of them, or a name."""
    from torchrl.record.loggers import Logger, get_logger
    from torchrl.record.loggers.csv import CSVLogger

    if isinstance(logger, Logger):
        return [logger]
    if isinstance(logger, (list, tuple)) and all(isinstance(item, Logger) for item in logger):
        return list(logger)
    if logger is None or logger == "none":
        return []
    if logger not in LOGGER_KINDS:
        raise ValueError(f"logger must be a torchrl Logger, a list of them, or one of {LOGGER_KINDS}; got {logger!r}")
    if logger in ("auto", "csv"):
        loggers = [CSVLogger(exp_name="logs", log_dir=str(run_dir))]
        if logger == "auto":
            try:
                import tensorboard  # noqa: F401
                from torchrl.record.loggers.tensorboard import TensorboardLogger

                loggers.append(TensorboardLogger(exp_name="tensorboard", log_dir=str(run_dir)))
            except ImportError:
                pass
        return loggers
    try:
        return [get_logger(logger, logger_name=str(run_dir / logger), experiment_name="logs")]
    except ImportError as exc:
        raise ValueError(f"logger {logger!r} needs a package that is not installed ({exc}); pip install it") from exc


#: the stage whose trained networks a stage is made from
DEPENDS_ON = {"distill": "diffusion"}


def _upstream(stage: str, stages: tuple) -> tuple[str, ...]:
    """The stages whose networks ``stage`` is made from: its teacher, and for image problems
    the autoencoder whose latent it learns in."""
    out = (DEPENDS_ON[stage],) if stage in DEPENDS_ON else ()
    if IMAGE_STAGE in stages and stage != IMAGE_STAGE:
        out += (IMAGE_STAGE,)
    return out


class _RunState:
    """The run folder: config, checkpoints, summary."""

    def __init__(self, run_dir: Path) -> None:
        self.dir = run_dir
        self.checkpoints = run_dir / "checkpoints"

    def checkpoint_path(self, stage: str) -> Path:
        return self.checkpoints / f"{stage}.pt"

    def invalidate_below(self, stage: str, stages: tuple) -> list[str]:
        """Remove the checkpoints made from ``stage``'s networks (distill from diffusion; every
        other stage from the autoencoder)."""
        removed = []
        for below in stages:
            if stage in _upstream(below, stages) and self.checkpoint_path(below).exists():
                self.checkpoint_path(below).unlink()
                removed.append(below)
        return removed

    def load_stage(self, stage: str, device) -> dict | None:
        path = self.checkpoint_path(stage)
        if not path.exists():
            return None
        state = load_checkpoint(path, kind="stage", map_location=device)
        if state.get("stage") != stage:
            raise CheckpointError(f"checkpoint {path} holds stage {state.get('stage')!r}, expected {stage!r}")
        return state


def _networks_checksum(checkpoint: dict) -> str:
    return state_checksum(checkpoint["networks"])


def _provenance(stage: str, config: TrainingConfig, data: dict, upstream: dict) -> dict:
    fields, digest = stage_config(config, stage)
    return {"data": data, "config": fields, "config_hash": digest, "upstream": upstream}


def _short(value) -> str:
    return f"{value[:12]}..." if isinstance(value, str) and len(value) == 64 else repr(value)


def _differences(recorded: dict | None, expected: dict) -> list[str]:
    """What differs between a checkpoint's provenance and this call's, in words ("" when alike)."""
    if not recorded:
        return ["no provenance (a checkpoint of an older torchrl_voila)"]
    out = []
    old_data, new_data = recorded.get("data", {}), expected["data"]
    if old_data.get("checksum") != new_data["checksum"]:
        out.append(f"the data set {_short(old_data.get('checksum'))} ({old_data.get('num_transitions')} transitions), "
                   f"now {_short(new_data['checksum'])} ({new_data['num_transitions']} transitions)")
    if recorded.get("config_hash") != expected["config_hash"]:
        old_config, new_config = recorded.get("config", {}), expected["config"]
        # both ways: an option recorded only when set (likelihood_state_keys) and now unset is
        # absent from this call's config, and still a difference
        fields = list(new_config) + [field for field in old_config if field not in new_config]
        changed = [field for field in fields if old_config.get(field, "<absent>") != new_config.get(field, "<absent>")]
        out += [f"{field}={old_config.get(field, '<absent>')!r}, now {field}={new_config.get(field, '<absent>')!r}"
                for field in changed]
        if not changed:  # a hash of something the recorded fields do not show
            out.append(f"the configuration {_short(recorded.get('config_hash'))}, now {_short(expected['config_hash'])}")
    for name, value in expected["upstream"].items():
        if recorded.get("upstream", {}).get(name) != value:
            out.append(f"the {name} networks {_short(recorded.get('upstream', {}).get(name))}, now {_short(value)}")
    return out


def train_voila(
    data_dir: str | os.PathLike,
    run_dir: str | os.PathLike,
    *,
    stage: str = "all",
    config: TrainingConfig | None = None,
    resume: bool = True,
    progress: bool = True,
    verbose: bool = True,
    logger: Any = "auto",
    force: bool = False,
    on_step: Callable[[str, int, dict], None] | None = None,
) -> dict[str, Any]:
    """Train the VOiLA model on the data set at ``data_dir`` into the run folder ``run_dir``.

    Args:
        data_dir: a data set written by :func:`~torchrl_voila.data.collect_transitions`.
        run_dir: the run folder (created; reused when resuming).
        stage: ``"all"`` or one of :data:`STAGES` (or ``"autoencoder"``, for image observations).
            ``distill`` needs a trained ``diffusion``; for image observations, the other
            stages need a trained ``autoencoder`` (:func:`~torchrl_voila.trainers.config.stages_for`).
        config: hyperparameters (default :class:`TrainingConfig()`).
        resume: continue from the stages' checkpoints (a trained stage is skipped; a larger
            step count continues it). ``False`` retrains the selected stages from scratch.
        progress: tqdm bars. verbose: print a per-stage line.
        logger: a TorchRL :class:`~torchrl.record.loggers.Logger` (or a list of them), or one
            of ``"auto"`` (CSV, plus TensorBoard when installed), ``"csv"``, ``"tensorboard"``,
            ``"wandb"``, ``"mlflow"``, ``"none"``.
        force: retrain every stage whose checkpoint's provenance (data set, stage config,
            upstream networks) differs from this call's, instead of raising :class:`ProvenanceError`.
        on_step: ``on_step(stage, step, metrics)`` after every optimizer step (hooks, tests).

    Raises:
        ProvenanceError: a stage to reuse was trained on other data, config or teacher.
        TrainingDivergedError: a non-finite loss (nothing non-finite is checkpointed).

    Examples:
        A custom TorchRL logger receives every stage's metrics:

        >>> import tempfile
        >>> from torchrl.record.loggers.csv import CSVLogger
        >>> from torchrl_voila.data import collect_transitions
        >>> folder = tempfile.mkdtemp()
        >>> _ = collect_transitions("floor_positioning", 64, f"{folder}/data", envs_per_worker=8,
        ...                         progress=False, verbose=False)
        >>> tiny = TrainingConfig(diffusion_steps=2, distill_steps=2, likelihood_steps=2, batch_size=16,
        ...                       likelihood_batch_size=8, hidden_dim=8, num_layers=1, num_ode_steps=2,
        ...                       distill_noise_draws=1, log_every=1, likelihood_ensemble=1)
        >>> logger = CSVLogger(exp_name="mine", log_dir=f"{folder}/logs")
        >>> summary = train_voila(f"{folder}/data", f"{folder}/run", config=tiny, logger=logger,
        ...                       progress=False, verbose=False)
        >>> sorted(p.name for p in (Path(folder) / "logs" / "mine" / "scalars" / "likelihood").iterdir())
        ['likelihood_accuracy.csv', 'loss_likelihood.csv']
        >>> (Path(folder) / "run" / "training_curves.png").is_file()
        True

    Returns:
        The training summary (also in ``RUN/training_summary.json``): per stage steps, wall
        time, steps/s and final metrics, and ``learned_model`` (its path, or ``None`` while
        a stage is missing).
    """
    config = (config or TrainingConfig()).validate()
    known = (IMAGE_STAGE,) + STAGES + (TRANSITION_STAGE,)
    if stage != "all" and stage not in known:
        raise ValueError(f"stage must be 'all' or one of {known}, got {stage!r}")
    data_dir, run = Path(data_dir), _RunState(Path(run_dir))
    manifest = read_manifest(data_dir)
    run.dir.mkdir(parents=True, exist_ok=True)
    try:
        with folder_lock(run.dir, what="training run"):
            return _train_locked(data_dir, run, manifest, stage, config, resume, progress, verbose, logger, force,
                                 on_step)
    except FolderLockedError as exc:
        raise RuntimeError(str(exc)) from None


def _train_locked(data_dir, run, manifest, stage, config, resume, progress, verbose, logger, force, on_step):
    loggers = _make_loggers(run.dir, logger)  # an unusable logger fails before any work
    task_model = make_model(manifest["problem"], **manifest["problem_kwargs"])
    config = with_problem_defaults(config, task_model)  # what the problem declares, recorded as used
    # The run records the observation model "auto" chose for this task, not "auto".
    categorical = observation_keys_for(task_model, config) is not None
    config = dataclasses.replace(config, observation_model="categorical" if categorical else "continuous")
    config = dataclasses.replace(config, transition_model=transition_model_for(task_model, config))  # likewise
    if config.likelihood_state_keys is None:  # likewise: the state leaves the problem declares its observation reads
        config = dataclasses.replace(config, likelihood_state_keys=declared_likelihood_keys(task_model, config,
                                                                                             categorical))
    record = {
        "data_dir": str(data_dir.resolve()),
        "problem": manifest["problem"],
        "problem_kwargs": manifest["problem_kwargs"],
        "data_collection_kwargs": manifest.get("collection_kwargs", {}),
        "data_num_transitions": manifest["num_transitions"],
        "data_seed": manifest["seed"],
        "data_checksum": manifest["checksum"],
        "config": dataclasses.asdict(config),
    }
    # Late in training, tiny gradients and Adam moments turn denormal, which slows CPU arithmetic
    # on them (docs/voila.md, "Training on a CPU"); flushing them to zero changes nothing that
    # matters. torch has no getter for the flag, so it is restored to torch's default (off).
    flush_denormal = torch.device(config.device).type == "cpu" and torch.set_flush_denormal(True)
    try:
        with torch.random.fork_rng(devices=[]):  # leave the caller's global RNG as it was
            return _run_stages(data_dir, run, manifest, task_model, stage, config, resume, progress, verbose,
                               loggers, force, record, on_step)
    finally:
        if flush_denormal:
            torch.set_flush_denormal(False)


def _run_stages(data_dir, run, manifest, task_model, stage, config, resume, progress, verbose, loggers, force,
                record, on_step):
    """The body of :func:`train_voila`: data, networks, the stages in order, the final model."""
    device = torch.device(config.device)
    codecs = state_codecs(task_model)  # f_T learns the dynamic leaves; static and derived ones are the task's
    stages = stages_for(task_model.observation_spec, config.transition_model)
    if stage != "all" and stage not in stages:
        if stage == IMAGE_STAGE:
            raise ValueError(f"stage {stage!r} is for image observations; {manifest['problem']} observes "
                             f"{task_model.observation_spec.dtype} {tuple(task_model.observation_spec.shape)}")
        raise ValueError(f"stage {stage!r} is not a stage of this run: its transition model is "
                         f"{config.transition_model!r}, whose stages are {stages} (--transition-model)")
    torch.manual_seed(config.seed)
    buffer = load_transitions(data_dir)  # verified against its checksums, mapped read-only
    data_info = {"checksum": buffer.checksum, "num_transitions": len(buffer), "problem": manifest["problem"]}
    raw = buffer.storage[:]
    del buffer

    summary_path = run.dir / "training_summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.exists() and resume else {}
    if not isinstance(summary, dict):
        raise CheckpointError(f"{summary_path} is not a training summary; move it away")
    summary.setdefault("stages", {})
    selected = stages if stage == "all" else (stage,)

    def run_stage(name: str, data: TensorDict, nets: dict) -> None:
        """Train ``name`` (when selected and not done) or restore its networks from its checkpoint."""
        upstream = {}
        for above in _upstream(name, stages):
            ckpt = run.load_stage(above, device)
            upstream[above] = _networks_checksum(ckpt) if ckpt is not None else None
        provenance = _provenance(name, config, data_info, upstream)
        checkpoint = run.load_stage(name, device) if (resume or name not in selected) else None
        retrain = name in selected
        if checkpoint is not None:
            differences = _differences(checkpoint.get("provenance"), provenance)
            if differences and not force:
                raise ProvenanceError(
                    f"the {name} checkpoint {run.checkpoint_path(name)} was trained with {'; '.join(differences)}. "
                    f"Pass force=True (voila train --force) to retrain {name}, or use another run folder"
                )
            if differences:
                if verbose:
                    print(f"stage {name}: retrained (--force): {'; '.join(differences)}")
                checkpoint, retrain = None, True
        # a stage stopped early (converged) is done; a larger step count continues the others
        done = checkpoint is not None and (checkpoint["step"] >= config.steps(name)
                                           or bool(checkpoint.get("stopped_early", False)))
        if not retrain or done:
            if checkpoint is not None:
                restore_networks(nets, checkpoint, name)
                if name in selected and verbose:
                    print(f"stage {name}: already trained ({checkpoint['step']} steps), skipped")
            return
        teachers = {}
        if name == "distill":
            teacher_ckpt = run.load_stage("diffusion", device)
            if teacher_ckpt is None or teacher_ckpt["step"] < teacher_ckpt["total_steps"]:
                raise RuntimeError(
                    f"stage 'distill' needs a trained diffusion stage in {run.checkpoint_path('diffusion')}; "
                    "run --stage diffusion (or all) first"
                )
            restore_networks(nets, teacher_ckpt, "diffusion")
            teachers = {name: nets[name].requires_grad_(False) for name in STAGE_NETWORKS["diffusion"] if name in nets}
            teachers["step"] = teacher_ckpt["step"]
        removed = run.invalidate_below(name, stages)  # made from the networks about to change
        if removed and verbose:
            print(f"stage {name}: removed the {', '.join(removed)} checkpoint made from its old networks")
        if checkpoint is None:
            fit_stage_normalization(nets, data, name)
        result = train_stage(
            name, data, nets, teachers, config, run.checkpoint_path(name), checkpoint, loggers, progress, on_step,
            provenance=provenance, state_codec=codecs.input,
        )
        summary["stages"][name] = result
        for below in (b for b in stages if name in _upstream(b, stages)):
            summary["stages"].pop(below, None)
        if verbose:
            rate = f", {result['steps_per_s']} steps/s" if result["steps_per_s"] else ""
            print(f"stage {name}: {result['steps']} steps in {result['wall_time_s']:.1f} s{rate}; {result['metrics']}")
        atomic_write_json(summary_path, summary)

    nets, network_kwargs, encoder = {}, {}, None
    observations = raw.get(("next", "observation"))
    if IMAGE_STAGE in stages:
        # Images: the autoencoder first, then every other stage learns in its frozen latent,
        # computed once for the whole data set (a 3x32x32 frame is 64 floats, not 3,072).
        nets[IMAGE_STAGE], network_kwargs["observation_encoder"] = build_autoencoder(
            task_model.observation_spec.shape, config)
        images = TensorDict({"image": observations}, batch_size=raw.batch_size, device=device)
        run_stage(IMAGE_STAGE, images, nets)
        del images
        trained = run.load_stage(IMAGE_STAGE, device)
        if trained is None or trained["step"] < trained["total_steps"]:
            if stage == IMAGE_STAGE:
                return _finish(run, summary, summary_path, record, stages, nets, None, network_kwargs, task_model,
                               manifest, config, device, verbose)
            raise RuntimeError(
                f"stage {stage!r} of an image problem needs a trained autoencoder stage in "
                f"{run.checkpoint_path(IMAGE_STAGE)}; run --stage autoencoder (or all) first"
            )
        encoder = nets[IMAGE_STAGE].encoder.eval()
        observations = encoder.encode_in_chunks(observations, device=device).cpu()
    observation_codec = SpecCodec(latent_observation_spec(encoder) if encoder is not None
                                  else task_model.observation_spec)
    state_codec = codecs.input
    # The learning tuples, gathered and encoded per minibatch from the raw rows (the data set's
    # read-only mappings, and for images the latents): no encoded copy of the data set is made.
    rows = TensorDict({"state": raw["state"], "action": raw["action"],
                       "next": {"state": raw["next", "state"], "observation": observations}}, batch_size=raw.batch_size)
    num_keys = observation_keys_for(task_model, config)
    if num_keys is not None:
        # A categorical observation model learns the task's ids of the observations (sampler and
        # likelihood in one) and keeps which observation each id stands for (its vocabulary).
        rows.set(("next", "observation_key"), _observation_ids(task_model, observations))
    categorical_transition = config.transition_model == "categorical"
    data = transition_tuples(rows, state_codec, observation_codec, codecs.target,
                             residual=config.transition_residual, classes=categorical_transition, device=device)
    feature_dim = _likelihood_feature_dim(task_model, config, num_keys)
    # the likelihood stage's rows: s' encoded, then the problem's features of it (when it reads them)
    likelihood_data = data if not feature_dim else transition_tuples(
        rows, state_codec, observation_codec, codecs.target, residual=config.transition_residual,
        classes=categorical_transition, next_state_features=task_model.likelihood_features, device=device)
    built = build_networks(state_codec.dim, observation_codec.dim, task_model.num_actions, config,
                           transition_dim=codecs.target.dim, num_observation_keys=num_keys,
                           transition_classes=codecs.target.class_layout() if categorical_transition else None,
                           transition_input_classes=codecs.input.class_layout() if (
                               categorical_transition and config.transition_input == "classes"
                               and codecs.input.is_discrete) else None,
                           likelihood_state_inputs=_likelihood_state_inputs(state_codec, config.likelihood_state_keys,
                                                                            feature_dim)
                           if config.likelihood_state_keys else None, likelihood_feature_dim=feature_dim)
    nets.update({name: net for name, (net, _) in built.items()})
    if config.likelihood_fourier_keys and hasattr(nets["likelihood"], "restrict_state_fourier"):
        flags = _leaf_features(state_codec, config.likelihood_fourier_keys, "likelihood_fourier_keys")
        nets["likelihood"].restrict_state_fourier(torch.cat([flags, flags.new_zeros(feature_dim)]))  # not the features
    network_kwargs.update({name: kwargs for name, (_, kwargs) in built.items()})
    if num_keys is not None:
        for start in range(0, len(data), CHUNK_ROWS):
            chunk = data[start : start + CHUNK_ROWS]
            nets["likelihood"].set_vocabulary(chunk["observation_key"], chunk["observation"])
    del raw, observations
    for name in (name for name in stages if name != IMAGE_STAGE):
        run_stage(name, likelihood_data if name == "likelihood" else data, nets)
    return _finish(run, summary, summary_path, record, stages, nets, encoder, network_kwargs, task_model, manifest,
                   config, device, verbose)


def declared_likelihood_keys(task_model, config: TrainingConfig, categorical: bool = False) -> tuple:
    """The state leaves a likelihood of ``task_model`` reads when ``config`` leaves
    ``likelihood_state_keys`` to the problem: its ``likelihood_state_keys`` (none for a categorical
    observation model, which reads the whole state), less its ``likelihood_features_replace``
    where ``config.likelihood_features`` puts those leaves' view in the input.

    Examples:
        >>> from torchrl_voila.envs import make_model
        >>> task = make_model("legged_navigation", seed=0)
        >>> declared_likelihood_keys(task, TrainingConfig(problem_defaults=False))
        ('position', 'orientation', 'wall_config')
        >>> declared_likelihood_keys(task, TrainingConfig(likelihood_features=True))
        ('position', 'orientation')
    """
    if categorical:
        return ()
    declared = tuple(getattr(task_model, "likelihood_state_keys", ()))
    if config.likelihood_features:  # the features stand in for some leaves (a layout's id)
        declared = tuple(k for k in declared if k not in getattr(task_model, "likelihood_features_replace", ()))
    return declared


def _leaf_features(codec: SpecCodec, keys, option: str) -> torch.Tensor:
    """Bool ``[codec.dim]``: the features of the leaves ``keys`` (a key names a leaf or its last part;
    ``option`` names the setting they came from, for the error)."""
    flags, named = [], set()
    for key, size in zip(codec.keys, codec.sizes):
        name = key if isinstance(key, str) else key[-1]
        flags += [name in keys] * size
        named.add(name)
    unknown = sorted(set(keys) - named)
    if unknown:
        raise ValueError(f"{option} {unknown} are not state leaves; the state has {sorted(named)}")
    return torch.tensor(flags, dtype=torch.bool)


#: bounded integer leaves with at most this many values are read one-hot by a selecting likelihood
LIKELIHOOD_ONEHOT_CLASSES = 64


def _likelihood_feature_dim(task_model, config: TrainingConfig, num_keys) -> int:
    """How many derived features of ``s'`` the likelihood reads after the state's encoding
    (``config.likelihood_features``: the problem's ``likelihood_feature_dim``; else 0)."""
    if not config.likelihood_features:
        return 0
    dim = int(getattr(task_model, "likelihood_feature_dim", 0))
    if dim < 1:
        raise ValueError(f"likelihood_features: {task_model.name} declares no likelihood features "
                         "(POMDPModel.likelihood_feature_dim is 0)")
    if num_keys is not None:
        raise ValueError("likelihood_features: the categorical observation model reads the state's encoding only")
    return dim


def _likelihood_state_inputs(codec: SpecCodec, keys, feature_dim: int = 0) -> tuple[list, list]:
    """``(state_features, state_classes)`` of :class:`~torchrl_voila.modules.LikelihoodModel` for the
    leaves ``keys``: a bounded integer leaf stored as a number (a configuration id) with at most
    :data:`LIKELIHOOD_ONEHOT_CLASSES` values is read one-hot, one ``(index, low, classes)`` row per
    element; every other selected feature as it is; and the ``feature_dim`` derived features that
    follow the encoding (``TrainingConfig.likelihood_features``), all of them."""
    selected = _leaf_features(codec, keys, "likelihood_state_keys")
    features, classes, start = [], [], 0
    for (_, leaf), (kind, _), size in zip(codec.leaves, codec.kinds, codec.sizes):
        rows = range(start, start + size)
        bounds = _integer_range(leaf) if kind == "continuous" else None
        if bounds is not None and int((bounds[1] - bounds[0]).max()) + 1 <= LIKELIHOOD_ONEHOT_CLASSES:
            low, high = (bound.reshape(-1).tolist() for bound in bounds)
            classes += [(i, lo, hi - lo + 1) for i, lo, hi in zip(rows, low, high) if selected[i]]
        else:
            features += [i for i in rows if selected[i]]
        start += size
    return features + list(range(codec.dim, codec.dim + int(feature_dim))), classes


def _observation_ids(task_model, observations: torch.Tensor) -> torch.Tensor:
    """The task's id of every recorded observation (``int64 [N]``), computed chunk by chunk."""
    return torch.cat([task_model.observation_key(observations[start : start + CHUNK_ROWS]).reshape(-1).long()
                      for start in range(0, observations.shape[0], CHUNK_ROWS)]) if observations.shape[0] else (
        torch.zeros(0, dtype=torch.long))


def _finish(run, summary, summary_path, record, stages, nets, encoder, network_kwargs, task_model, manifest, config,
            device, verbose):
    """Record the run's config and curves, and write the learned model once every stage is trained."""
    atomic_write_json(run.dir / "config.json", record)  # after the checks: the config this folder now holds
    summary["learned_model"] = None
    finals = {name: run.load_stage(name, device) for name in stages}
    histories = {name: ckpt.get("history", []) for name, ckpt in finals.items() if ckpt is not None}
    if any(histories.values()):
        summary["training_curves"] = str(plot_training_curves(histories, run.dir / "training_curves.png"))
    if all(stage_complete(ckpt) for ckpt in finals.values()):
        for name in stages:
            restore_networks(nets, finals[name], name)
        # f_T: the distilled generator, or the categorical head saved in its place (its class tells them apart)
        f_t = nets.get("transition_classifier", nets.get("transition_generator"))
        if "transition_classifier" in nets:
            network_kwargs = {**network_kwargs, "transition_generator": network_kwargs["transition_classifier"]}
        names = ("transition_generator",) + tuple(name for name in ("observation_generator", "likelihood")
                                                  if name in nets)
        names += ("observation_encoder",) if encoder is not None else ()
        if "observation_generator" in nets:
            model_class, observation_nets = LearnedPOMDPModel, (nets["observation_generator"], nets["likelihood"])
            extra = {"observation_encoder": encoder}
        else:  # the categorical observation model: one classifier samples and weighs observations
            model_class, observation_nets, extra = LearnedDiscreteObservationModel, (nets["likelihood"],), {}
        model = model_class(
            task_model,
            f_t,
            *observation_nets,
            **extra,
            network_kwargs={k: network_kwargs[k] for k in names},
            problem={"name": manifest["problem"], "kwargs": manifest["problem_kwargs"]},
            transition_residual=config.transition_residual,
            # the problem's flag, recorded with the model: exact dynamics are drawn at omega = 0
            transition_temperature=0.0 if task_model.deterministic_dynamics else 1.0,
            **({"likelihood_features": True} if config.likelihood_features else {}),
            **({} if config.likelihood_exponent is None else {"likelihood_exponent": config.likelihood_exponent}),
            device=device,
        )
        summary["transition_model"] = config.transition_model
        summary["deterministic_dynamics"] = model.deterministic_dynamics
        summary["transition_temperature"] = model.transition_temperature
        if encoder is not None:
            summary["latent_dim"] = encoder.latent_dim
        summary["learned_model_checksum"] = model.save(run.dir / "learned_model.pt")
        summary["learned_model"] = str(run.dir / "learned_model.pt")
        if verbose:
            print(f"learned model written to {summary['learned_model']}")
    atomic_write_json(summary_path, summary)
    return summary
