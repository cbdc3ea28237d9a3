"""Training VOiLA's learned POMDP model (paper Sec. III-B.2): diffusion -> distill -> likelihood.

Stages (each can run alone; ``"all"`` runs the missing ones in order):

1. ``diffusion``: v-prediction denoisers for the transition ``(s, a) -> s'`` and the
   observation ``(s', a) -> o`` (:class:`~torchrl_voila.objectives.DiffusionLoss`).
2. ``distill``: one-pass generators ``f_T``, ``f_Z`` regress onto the frozen denoisers' ODE
   samples from the same noise (:class:`~torchrl_voila.objectives.DistillationLoss`); the
   teacher samples are precomputed once for ``distill_noise_draws`` noises per transition.
3. ``likelihood``: ``l(s', a, o)`` by in-batch InfoNCE
   (:class:`~torchrl_voila.objectives.ContrastiveLikelihoodLoss`).

Minibatches come from a :class:`~torchrl.data.TensorDictReplayBuffer` (``RandomSampler``,
its own ``torch.Generator``). Every ``checkpoint_every`` steps, and at a stage's end, the
stage's networks, optimizer, step and RNG states are written atomically to
``RUN/checkpoints/<stage>.pt``; a later call resumes from there and reproduces an
uninterrupted run bit for bit. Metrics go to TorchRL loggers (CSV under ``RUN/logs``, plus
TensorBoard when installed); tqdm shows progress. When all three stages are trained,
``RUN/learned_model.pt`` is written, which :meth:`LearnedPOMDPModel.load` restores.

Run folder::

    RUN/config.json              # data set, problem, architecture (checked on resume)
    RUN/checkpoints/<stage>.pt   # latest checkpoint of each stage
    RUN/logs/scalars/*.csv       # metrics
    RUN/training_summary.json    # steps, wall time, steps/s and final metrics per stage
    RUN/learned_model.pt         # the model for planning
"""
from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any, Callable

import torch

from torchrl_voila.data.atomic import atomic_write_json
from torchrl_voila.data.codec import SpecCodec, flatten_transitions
from torchrl_voila.data.collection import load_transitions, read_manifest
from torchrl_voila.envs.learned import LearnedPOMDPModel
from torchrl_voila.envs.registry import make_model
from torchrl_voila.trainers.checkpoint import CheckpointError, load_checkpoint
from torchrl_voila.trainers.config import (
    ARCHITECTURE_FIELDS,
    STAGE_NETWORKS,
    STAGES,
    TrainingConfig,
    build_networks,
)
from torchrl_voila.trainers.stages import fit_normalization, restore_networks, train_stage

__all__ = ["STAGES", "STAGE_NETWORKS", "TrainingConfig", "build_networks", "train_voila"]


# ---------------------------------------------------------------------------- helpers
def _make_loggers(run_dir: Path, kind: str) -> list:
    from torchrl.record.loggers.csv import CSVLogger

    if kind == "none":
        return []
    loggers = [CSVLogger(exp_name="logs", log_dir=str(run_dir))]
    if kind == "auto":
        try:
            import tensorboard  # noqa: F401
            from torchrl.record.loggers.tensorboard import TensorboardLogger

            loggers.append(TensorboardLogger(exp_name="tensorboard", log_dir=str(run_dir)))
        except ImportError:
            pass
    return loggers


class _RunState:
    """The run folder: config, checkpoints, summary."""

    def __init__(self, run_dir: Path) -> None:
        self.dir = run_dir
        self.checkpoints = run_dir / "checkpoints"

    def checkpoint_path(self, stage: str) -> Path:
        return self.checkpoints / f"{stage}.pt"

    def load_stage(self, stage: str, device) -> dict | None:
        path = self.checkpoint_path(stage)
        if not path.exists():
            return None
        state = load_checkpoint(path, kind="stage", map_location=device)
        if state.get("stage") != stage:
            raise CheckpointError(f"checkpoint {path} holds stage {state.get('stage')!r}, expected {stage!r}")
        return state


def _check_run_config(run: _RunState, record: dict, resume: bool) -> None:
    path = run.dir / "config.json"
    if path.exists() and resume:
        try:
            previous = json.loads(path.read_text())
        except ValueError as exc:
            raise CheckpointError(f"corrupt run config {path}: {exc}") from exc
        previous.setdefault("data_collection_kwargs", {})  # runs from before the option
        for field in ("problem", "problem_kwargs", "data_collection_kwargs", "data_num_transitions", "data_seed"):
            if previous.get(field) != record[field]:
                raise ValueError(
                    f"{run.dir} was trained on data with {field}={previous.get(field)!r}, but the data given "
                    f"has {field}={record[field]!r}; use another run folder"
                )
        for field in ARCHITECTURE_FIELDS:
            if previous["config"].get(field) != record["config"][field]:
                raise ValueError(
                    f"{run.dir} was trained with {field}={previous['config'].get(field)!r}, now "
                    f"{field}={record['config'][field]!r}; use another run folder (or the same setting)"
                )
    atomic_write_json(path, record)


def train_voila(
    data_dir: str | os.PathLike,
    run_dir: str | os.PathLike,
    *,
    stage: str = "all",
    config: TrainingConfig | None = None,
    resume: bool = True,
    progress: bool = True,
    verbose: bool = True,
    logger: str = "auto",
    on_step: Callable[[str, int, dict], None] | None = None,
) -> dict[str, Any]:
    """Train the VOiLA model on the data set at ``data_dir`` into the run folder ``run_dir``.

    Args:
        data_dir: a data set written by :func:`~torchrl_voila.data.collect_transitions`.
        run_dir: the run folder (created; reused when resuming).
        stage: ``"all"`` or one of :data:`STAGES`. ``distill`` needs a trained ``diffusion``.
        config: hyperparameters (default :class:`TrainingConfig()`).
        resume: continue from the stages' checkpoints (a trained stage is skipped; a larger
            step count continues it). ``False`` retrains the selected stages from scratch.
        progress: tqdm bars. verbose: print a per-stage line.
        logger: ``"auto"`` (CSV, plus TensorBoard when installed), ``"csv"`` or ``"none"``.
        on_step: ``on_step(stage, step, metrics)`` after every optimizer step (hooks, tests).

    Returns:
        The training summary (also in ``RUN/training_summary.json``): per stage steps, wall
        time, steps/s and final metrics, and ``learned_model`` (its path, or ``None`` while
        a stage is missing).
    """
    config = (config or TrainingConfig()).validate()
    if stage != "all" and stage not in STAGES:
        raise ValueError(f"stage must be 'all' or one of {STAGES}, got {stage!r}")
    if logger not in ("auto", "csv", "none"):
        raise ValueError(f"logger must be 'auto', 'csv' or 'none', got {logger!r}")
    data_dir, run = Path(data_dir), _RunState(Path(run_dir))
    manifest = read_manifest(data_dir)
    run.dir.mkdir(parents=True, exist_ok=True)
    record = {
        "data_dir": str(data_dir.resolve()),
        "problem": manifest["problem"],
        "problem_kwargs": manifest["problem_kwargs"],
        "data_collection_kwargs": manifest.get("collection_kwargs", {}),
        "data_num_transitions": manifest["num_transitions"],
        "data_seed": manifest["seed"],
        "config": dataclasses.asdict(config),
    }
    _check_run_config(run, record, resume)

    task_model = make_model(manifest["problem"], **manifest["problem_kwargs"])
    # Late in training, tiny gradients and Adam moments turn denormal, which made CPU training
    # up to 5x slower (measured on the likelihood stage); flushing them to zero changes nothing
    # that matters. torch has no getter for the flag, so it is restored to torch's default (off).
    flush_denormal = torch.device(config.device).type == "cpu" and torch.set_flush_denormal(True)
    try:
        with torch.random.fork_rng(devices=[]):  # leave the caller's global RNG as it was
            return _run_stages(data_dir, run, manifest, task_model, stage, config, resume, progress, verbose,
                               logger, on_step)
    finally:
        if flush_denormal:
            torch.set_flush_denormal(False)


def _run_stages(data_dir, run, manifest, task_model, stage, config, resume, progress, verbose, logger, on_step):
    """The body of :func:`train_voila`: data, networks, the stages in order, the final model."""
    device = torch.device(config.device)
    state_codec, observation_codec = SpecCodec(task_model.state_spec), SpecCodec(task_model.observation_spec)
    torch.manual_seed(config.seed)
    data = flatten_transitions(load_transitions(data_dir)[:], state_codec, observation_codec).to(device)
    # What f_T's diffusion model samples: the step s' - s, or s' itself.
    data["transition_target"] = data["next_state"] - data["state"] if config.transition_residual else data["next_state"]
    built = build_networks(state_codec.dim, observation_codec.dim, task_model.num_actions, config)
    nets = {name: net for name, (net, _) in built.items()}
    network_kwargs = {name: kwargs for name, (_, kwargs) in built.items()}
    loggers = _make_loggers(run.dir, logger)

    summary_path = run.dir / "training_summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.exists() and resume else {}
    summary.setdefault("stages", {})
    selected = STAGES if stage == "all" else (stage,)
    for name in STAGES:
        checkpoint = run.load_stage(name, device) if (resume or name not in selected) else None
        done = checkpoint is not None and checkpoint["step"] >= config.steps(name)
        if name not in selected or done:
            if checkpoint is not None:
                restore_networks(nets, checkpoint, name)
                if name in selected and verbose:
                    print(f"stage {name}: already trained ({checkpoint['step']} steps), skipped")
            continue
        teachers = {}
        if name == "distill":
            teacher_ckpt = run.load_stage("diffusion", device)
            if teacher_ckpt is None or teacher_ckpt["step"] < teacher_ckpt["total_steps"]:
                raise RuntimeError(
                    f"stage 'distill' needs a trained diffusion stage in {run.checkpoint_path('diffusion')}; "
                    "run --stage diffusion (or all) first"
                )
            restore_networks(nets, teacher_ckpt, "diffusion")
            teachers = {
                "transition_denoiser": nets["transition_denoiser"].requires_grad_(False),
                "observation_denoiser": nets["observation_denoiser"].requires_grad_(False),
                "step": teacher_ckpt["step"],
            }
            if checkpoint is not None and checkpoint.get("teacher_step") != teacher_ckpt["step"]:
                raise RuntimeError(
                    f"the distill checkpoint {run.checkpoint_path('distill')} was made with a diffusion teacher "
                    f"at step {checkpoint.get('teacher_step')}, the diffusion checkpoint is now at step "
                    f"{teacher_ckpt['step']}: retrain distill (resume=False / --no-resume --stage distill)"
                )
        if checkpoint is None:
            fit_normalization(nets, data, name)
        result = train_stage(
            name, data, nets, teachers, config, run.checkpoint_path(name), checkpoint, loggers, progress, on_step
        )
        summary["stages"][name] = result
        if verbose:
            rate = f", {result['steps_per_s']} steps/s" if result["steps_per_s"] else ""
            print(f"stage {name}: {result['steps']} steps in {result['wall_time_s']:.1f} s{rate}; {result['metrics']}")
        atomic_write_json(summary_path, summary)

    summary["learned_model"] = None
    finals = {name: run.load_stage(name, device) for name in STAGES}
    if all(ckpt is not None and ckpt["step"] >= ckpt["total_steps"] for ckpt in finals.values()):
        for name in STAGES:
            restore_networks(nets, finals[name], name)
        model = LearnedPOMDPModel(
            task_model,
            nets["transition_generator"],
            nets["observation_generator"],
            nets["likelihood"],
            network_kwargs={k: network_kwargs[k] for k in ("transition_generator", "observation_generator", "likelihood")},
            problem={"name": manifest["problem"], "kwargs": manifest["problem_kwargs"]},
            transition_residual=config.transition_residual,
            device=device,
        )
        model.save(run.dir / "learned_model.pt")
        summary["learned_model"] = str(run.dir / "learned_model.pt")
        if verbose:
            print(f"learned model written to {summary['learned_model']}")
    atomic_write_json(summary_path, summary)
    return summary
