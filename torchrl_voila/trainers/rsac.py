"""Training recurrent discrete SAC (the paper's RL baseline) into a resumable run folder.

One iteration, repeated until ``frames`` transitions are collected:

1. a :class:`~torchrl.collectors.Collector` plays ``config.num_envs`` envs with the actor
   (sampling), starting every batch with a reset, and the batch goes into a
   :class:`~torchrl.data.TensorDictReplayBuffer` of trajectories;
2. ``updates_per_frame`` gradient steps per new transition (or the ratio of
   ``updates_per_frame_final``'s schedule): a :class:`~torchrl.data.SliceSampler` batch of
   slices (``burn_in + slice_len`` steps each; ``batch_size_final``'s schedule, when asked for),
   :class:`~torchrl.objectives.DiscreteSACLoss` in recurrent mode (:func:`torchrl_voila.rl.loss.slice_loss`), one Adam step, a ``SoftUpdate``,
   with the target entropy of ``config.target_entropy_final``'s schedule, then a step of the
   learning-rate schedule (``config.lr_schedule``) and of the actor's Polyak average
   (``config.actor_ema``), when asked for;
3. every ``eval_every`` transitions (and at the end): a batched evaluation
   (:func:`torchrl_voila.rl.evaluation.evaluate_actor`) of the actor's average (with
   ``actor_ema``; the live actor's result beside it, ``"online"``) or of the live actor, metrics to a TorchRL logger, and a
   sealed checkpoint of everything the next iteration depends on (networks, targets,
   temperature, optimizer, schedule, averaged actor, replay buffer, every RNG), written atomically.

Because a batch starts with a reset, a checkpoint between batches is the whole state: a run
resumed from it reproduces the uninterrupted run bit for bit.

Run folder::

    RUN/config.json              # problem, config, frames asked for
    RUN/checkpoints/rsac.pt      # the latest checkpoint (kind "rsac"); RSACPlanner reads it
    RUN/logs/scalars/*.csv       # losses, temperature, entropy, evaluations (TorchRL CSVLogger)
    RUN/training_curves.png      # losses against collected frames
    RUN/training_summary.json    # frames, updates, wall time, evaluations
    RUN/.lock                    # held by the one training process
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import time
import warnings
from pathlib import Path
from typing import Any, Callable

import torch
from torch.optim.lr_scheduler import CosineAnnealingLR, LinearLR
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer
from torchrl.envs.utils import ExplorationType
from tqdm.auto import tqdm

from torchrl_voila.envs.registry import make_model
from torchrl_voila.io.atomic import atomic_write_json
from torchrl_voila.io.lock import FolderLockedError, folder_lock
from torchrl_voila.rl.config import RSACConfig
from torchrl_voila.envs.learned import latent_observation_spec
from torchrl_voila.rl.encoder import encoder_from_record, encoder_record, load_encoder
from torchrl_voila.rl.env import make_training_env
from torchrl_voila.rl.evaluation import evaluate_actor
from torchrl_voila.rl.loss import make_loss, slice_loss
from torchrl_voila.rl.networks import make_networks
from torchrl_voila.rl.policy import CHECKPOINT_KIND, RUN_CHECKPOINT, config_from_record, load_run
from torchrl_voila.trainers.checkpoint import capture_rng_state, restore_rng_state, save_checkpoint
from torchrl_voila.trainers.curves import plot_training_curves
from torchrl_voila.trainers.training import _make_loggers

__all__ = ["train_rsac", "RunMismatchError", "RSACConfig"]

#: What ``RUN/config.json`` of a recurrent-SAC run says it is.
RUN_KIND = "rsac"
#: Keys the collector writes that the loss recomputes: not kept in the replay buffer.
_RECOMPUTED = ("actor_features", "actor_memory", "logits")
#: Where a batch's trajectories end: an episode's end, or the batch's end (the next batch resets).
_END_KEYS = [("next", "done"), ("next", "truncated")]


class RunMismatchError(ValueError):
    """A run folder holds a run of another problem or another configuration."""


def _check_folder(run: Path) -> None:
    """Refuse a folder that holds something else than a recurrent-SAC run."""
    if run.exists() and not run.is_dir():
        raise NotADirectoryError(f"run folder {run} is a file; give a folder path")
    config_path = run / "config.json"
    if not config_path.is_file():
        if (run / "checkpoints").is_dir() and not (run / RUN_CHECKPOINT).exists():
            raise RunMismatchError(f"{run} holds other checkpoints ({run / 'checkpoints'}) but no recurrent-SAC run; "
                                   "use another run folder")
        return
    try:
        record = json.loads(config_path.read_text())
    except (OSError, ValueError) as err:
        raise RunMismatchError(f"{config_path} is not readable JSON ({err}); move it away or use another folder") from err
    if not isinstance(record, dict) or record.get("kind") != RUN_KIND:
        raise RunMismatchError(f"{run} is not a recurrent-SAC run folder ({config_path} is of another kind, e.g. a "
                               "`voila train` run); use another run folder")


def _differences(state: dict, problem: dict, config: RSACConfig) -> list[str]:
    out = []
    if state["problem"].get("name") != problem["name"] or state["problem"].get("kwargs") != problem["kwargs"]:
        out.append(f"problem {state['problem'].get('name')} {state['problem'].get('kwargs')}, now "
                   f"{problem['name']} {problem['kwargs']}")
    recorded = config_from_record(state["config"], "checkpoint").architecture()
    for field, value in config.architecture().items():
        if recorded.get(field) != value:
            out.append(f"{field}={recorded.get(field)!r}, now {field}={value!r}")
    return out


def _lr_scheduler(optimizer, config: RSACConfig):
    """The ``torch.optim.lr_scheduler`` of ``config.lr_schedule`` (``None``: constant), stepped once per update.

    Stepped for the first ``config.decay_updates`` updates only, then left alone: the step
    size stays at ``lr_final * learning_rate`` (a cosine stepped past ``T_max`` would rise again).
    """
    if config.lr_schedule == "linear":
        return LinearLR(optimizer, start_factor=1.0, end_factor=config.lr_final, total_iters=config.decay_updates)
    if config.lr_schedule == "cosine":
        return CosineAnnealingLR(optimizer, T_max=config.decay_updates, eta_min=config.lr_final * config.learning_rate)
    return None


def _actor_average(actor, config: RSACConfig):
    """The actor's Polyak average (``AveragedModel``, exponential, decay ``config.actor_ema``), or ``None``."""
    if config.actor_ema is None:
        return None
    return AveragedModel(actor, multi_avg_fn=get_ema_multi_avg_fn(config.actor_ema))


def _generators(env) -> dict[str, torch.Generator]:
    base = env.base_env
    return {"env": base._generator, "env_model": base.model.generator}


def train_rsac(
    problem: str,
    run_dir: str | os.PathLike,
    *,
    frames: int,
    problem_kwargs: dict | None = None,
    config: RSACConfig | None = None,
    resume: bool = True,
    progress: bool = True,
    verbose: bool = True,
    logger: Any = "csv",
    on_batch: Callable[[int, dict], None] | None = None,
    encoder: Any = None,
) -> dict:
    """Train recurrent SAC on ``problem`` for ``frames`` transitions into ``run_dir``.

    Args:
        problem: a registered problem (``torchrl_voila.envs.registered_problems()``).
        run_dir: the run folder (created; continued when it holds a checkpoint and ``resume``).
        frames: transitions to collect in total (a larger value continues a finished run).
            Rounded up to whole collector batches.
        problem_kwargs: the problem's constructor arguments.
        config: hyperparameters (default :class:`~torchrl_voila.rl.RSACConfig()`).
        resume: continue from ``RUN/checkpoints/rsac.pt`` (default). ``False`` starts afresh.
        progress: a tqdm bar over frames. verbose: a line per evaluation.
        logger: a TorchRL ``Logger``, a list of them, or ``"csv"``, ``"auto"``, ``"tensorboard"``,
            ``"wandb"``, ``"mlflow"``, ``"none"``.
        on_batch: ``on_batch(frames, metrics)`` after each collector batch (hooks, tests).
        encoder: for image observations, VOiLA's frozen image encoder (an ``ImageEncoder``, a
            learned model file or a ``voila train`` run folder; :func:`~torchrl_voila.rl.encoder.load_encoder`):
            the env's :class:`~torchrl_voila.envs.ImageEncoderTransform` replaces each frame by
            its latent, the networks read that, and the checkpoint keeps the encoder. ``None``
            on a run that has one continues with it; without any, frames go through a CNN
            trained with each network.

    Raises:
        RunMismatchError: the folder holds another kind of run, or a run of another problem
            or architecture.
        CheckpointError: the checkpoint is missing pieces, corrupt or tampered with.

    Returns:
        The training summary (also ``RUN/training_summary.json``).

    Examples:
        >>> import tempfile
        >>> tiny = RSACConfig(hidden_dim=8, mlp_cells=8, num_envs=2, slice_len=4, batch_size=16,
        ...                   learning_starts=8, eval_every=40, eval_episodes=4)
        >>> summary = train_rsac("tiger", tempfile.mkdtemp(), frames=40, problem_kwargs={"max_episode_steps": 10},
        ...                      config=tiny, progress=False, verbose=False)
        >>> summary["frames"], summary["updates"], len(summary["evaluations"])
        (40, 2, 1)
    """
    config = (config or RSACConfig()).validate()
    if not isinstance(frames, int) or isinstance(frames, bool) or frames < 1:
        raise ValueError(f"frames must be a positive int, got {frames!r}")
    run = Path(run_dir)
    _check_folder(run)
    run.mkdir(parents=True, exist_ok=True)
    try:
        with folder_lock(run, what="training run"):
            return _train_locked(problem, run, frames, dict(problem_kwargs or {}), config, resume, progress, verbose,
                                 logger, on_batch, encoder)
    except FolderLockedError as exc:
        raise RuntimeError(str(exc)) from None


def _train_locked(problem, run, frames, problem_kwargs, config, resume, progress, verbose, logger, on_batch, encoder):
    loggers = _make_loggers(run, logger)
    model = make_model(problem, **problem_kwargs)
    problem_record = {"name": problem, "kwargs": problem_kwargs, "model": model.name}
    encoder_state = None if encoder is None else encoder_record(
        load_encoder(encoder, image_shape=model.observation_spec.shape), encoder)
    state = None
    if resume and (run / RUN_CHECKPOINT).exists():
        state = load_run(run, map_location=config.device)
        differences = _differences(state, problem_record, config)
        stored = state.get("encoder")
        if encoder_state is None:
            encoder_state = stored  # the run continues through the encoder it was trained with
        elif (stored or {}).get("checksum") != encoder_state["checksum"]:
            differences.append(f"image encoder {'none' if stored is None else stored.get('source')}, now {encoder}")
        if differences:
            raise RunMismatchError(f"the run in {run} was trained with {'; '.join(differences)}; use the same "
                                   "settings to continue it, --no-resume to start it again, or another run folder")
    atomic_write_json(run / "config.json", {
        "kind": RUN_KIND, "problem": problem_record, "config": dataclasses.asdict(config), "frames": frames,
        "encoder": None if encoder_state is None else {k: encoder_state[k] for k in ("source", "kwargs", "checksum")}})
    with torch.random.fork_rng(devices=[]):  # leave the caller's global RNG as it was
        return _run(problem, run, frames, problem_kwargs, problem_record, model, config, state, progress, verbose,
                    loggers, on_batch, encoder_state)


def _run(problem, run, frames, problem_kwargs, problem_record, model, config, state, progress, verbose, loggers,
         on_batch, encoder_state):
    device = torch.device(config.device)
    torch.manual_seed(config.seed)
    encoder = None if encoder_state is None else encoder_from_record(encoder_state, "the image encoder").to(device)
    nets = make_networks(model.observation_spec if encoder is None else latent_observation_spec(encoder), model.action_spec,
                         config)
    loss, target_updater = make_loss(nets, model.num_actions, model.discount, config)
    optimizer = torch.optim.Adam(loss.parameters(), lr=config.learning_rate)
    scheduler = _lr_scheduler(optimizer, config)
    average = _actor_average(nets.actor, config)
    eval_actor = nets.actor if average is None else average.module
    buffer_rng = torch.Generator(device=device)
    buffer_rng.manual_seed(config.seed + 1)
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(config.buffer_size, device=device),
        sampler=SliceSampler(slice_len=config.sampled_slice_len, end_keys=_END_KEYS, strict_length=False),
        batch_size=config.sampled_batch_size, generator=buffer_rng,
    )
    env = make_training_env(problem, nets, config, problem_kwargs=problem_kwargs, seed=config.seed, encoder=encoder)
    batch_frames = config.batch_frames(model.max_episode_steps)
    done_frames, updates, wall_time, history, evaluations = 0, 0, 0.0, [], []
    if state is not None:
        loss.load_state_dict(state["loss"])
        optimizer.load_state_dict(state["optimizer"])
        if scheduler is not None:
            scheduler.load_state_dict(state["lr_scheduler"])
        if average is not None:
            average.load_state_dict(state["actor_average"])
        buffer.load_state_dict(state["buffer"])
        done_frames, updates, wall_time = state["frames"], state["updates"], state["wall_time_s"]
        history, evaluations = list(state["history"]), list(state["evaluations"])
    target = -(-frames // batch_frames) * batch_frames  # whole batches
    summary = _summary(problem_record, done_frames, updates, wall_time, evaluations)
    if done_frames >= target:
        if verbose:
            print(f"train-rl: {run} already holds {done_frames} frames (asked for {frames}); nothing to do")
        return summary

    collector = Collector(env, nets.actor, frames_per_batch=batch_frames, total_frames=target - done_frames,
                          reset_at_each_iter=True, set_truncated=True, exploration_type=ExplorationType.RANDOM,
                          device=device)
    if state is not None:
        # After the collector's construction, whose reset (and RNG draws) the first batch's own
        # reset replaces: the batches then draw exactly what the uninterrupted run drew.
        restore_rng_state(state["rng"], {"buffer": buffer_rng, **_generators(env)})
    next_eval = (done_frames // config.eval_every + 1) * config.eval_every
    bar = tqdm(total=target, initial=done_frames, desc=f"train-rl {problem}", unit="frame", disable=not progress,
               dynamic_ncols=True)
    start = time.perf_counter()
    try:
        for batch in collector:
            done_frames += batch.numel()
            buffer.extend(batch.exclude(*_RECOMPUTED).reshape(-1))
            metrics = {}
            due = config.updates_due(done_frames) - updates  # updates_per_frame(_final)'s integral
            for _ in range(max(0, due)):
                if config.target_entropy_final is not None:  # TorchRL's formula: -weight * log(1 / num_actions)
                    loss.target_entropy.fill_(config.target_entropy_weight_at(updates) * math.log(model.num_actions))
                metrics = _update(loss, optimizer, target_updater, buffer, config, metrics, updates)
                if scheduler is not None and updates < config.decay_updates:
                    scheduler.step()
                if average is not None:
                    average.update_parameters(nets.actor)
                updates += 1
            metrics = {k: v / max(1, due) for k, v in metrics.items()}
            if metrics:
                history.append([done_frames, metrics])
            for logger in loggers:
                for key, value in metrics.items():
                    logger.log_scalar(f"train/{key}", value, step=done_frames)
            bar.update(batch.numel())
            last = done_frames >= target
            if done_frames >= next_eval or last:
                evaluation = dict(episodes=config.eval_episodes, seed=config.seed + 10_000, problem_kwargs=problem_kwargs,
                                  device=device, encoder=encoder)
                result = {"frames": done_frames, "updates": updates, "learning_rate": optimizer.param_groups[0]["lr"],
                          **evaluate_actor(problem, eval_actor, **evaluation)}
                if average is not None:  # the live actor beside its average, on the same episodes
                    result["online"] = evaluate_actor(problem, nets.actor, **evaluation)
                evaluations.append(result)
                for logger in loggers:
                    for key in ("mean_return", "success_rate", "mean_steps"):
                        logger.log_scalar(f"eval/{key}", result[key], step=done_frames)
                    if average is not None:
                        logger.log_scalar("eval/online_mean_return", result["online"]["mean_return"], step=done_frames)
                bar.set_postfix(ret=f"{result['mean_return']:.2f}", success=f"{100 * result['success_rate']:.0f}%")
                if verbose:
                    tqdm.write(f"train-rl {problem}: {done_frames} frames, {updates} updates: return "
                               f"{result['mean_return']:.2f} ± {result['ci95_return']:.2f}, success "
                               f"{100 * result['success_rate']:.0f} %")
                while next_eval <= done_frames:
                    next_eval += config.eval_every
                elapsed = wall_time + time.perf_counter() - start
                _save(run, problem_record, config, frames, done_frames, updates, elapsed, eval_actor, loss, optimizer,
                      scheduler, average, buffer, buffer_rng, env, history, evaluations, encoder_state)
            if on_batch is not None:
                on_batch(done_frames, metrics)
    finally:
        bar.close()
        collector.shutdown()
    wall_time += time.perf_counter() - start
    summary = _summary(problem_record, done_frames, updates, wall_time, evaluations)
    if history:
        summary["training_curves"] = str(plot_training_curves({"rsac": history}, run / "training_curves.png"))
    atomic_write_json(run / "training_summary.json", summary)
    return summary


def _update(loss, optimizer, target_updater, buffer, config, metrics, update) -> dict:
    with warnings.catch_warnings():
        # slices of episodes shorter than slice_len make a shorter batch: expected, not news every step
        warnings.filterwarnings("ignore", message="SliceSampler returned a short flat batch")
        if config.batch_size_final is None:
            batch = buffer.sample()
        else:  # the schedule's batch, not the constructor's (which TorchRL would warn about once)
            warnings.filterwarnings("ignore", message="Got conflicting batch_sizes")
            batch = buffer.sample(batch_size=config.sampled_batch_size_at(update))
    out = slice_loss(loss, batch, config.sampled_slice_len, burn_in=config.burn_in)
    total = out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]
    if not torch.isfinite(total):
        raise FloatingPointError(f"recurrent SAC: a non-finite loss ({ {k: float(v) for k, v in out.items()} }); "
                                 "lower learning_rate or reward_scale")
    optimizer.zero_grad(set_to_none=True)
    total.backward()
    if config.grad_clip is not None:
        torch.nn.utils.clip_grad_norm_(loss.parameters(), config.grad_clip)
    optimizer.step()
    target_updater.step()
    for key in ("loss_actor", "loss_qvalue", "loss_alpha", "alpha", "entropy"):
        metrics[key] = metrics.get(key, 0.0) + float(out[key].detach())
    metrics["target_entropy"] = metrics.get("target_entropy", 0.0) + float(loss.target_entropy)
    return metrics


def _summary(problem_record, frames, updates, wall_time, evaluations) -> dict:
    return {"problem": problem_record, "frames": frames, "updates": updates, "wall_time_s": wall_time,
            "frames_per_s": frames / wall_time if wall_time > 0 else None,
            "evaluations": evaluations, "final": evaluations[-1] if evaluations else None}


def _save(run, problem_record, config, frames, done_frames, updates, elapsed, actor, loss, optimizer, scheduler,
          average, buffer, buffer_rng, env, history, evaluations, encoder_state) -> None:
    state = {
        "problem": problem_record,
        "config": dataclasses.asdict(config),
        "frames_asked": frames,
        "frames": done_frames,
        "updates": updates,
        "wall_time_s": elapsed,
        "actor": actor.state_dict(),  # what RSACPlanner plays: the average with actor_ema, else the live actor
        "loss": loss.state_dict(),  # the live actor's weights are among the loss's
        "optimizer": optimizer.state_dict(),
        "lr_scheduler": None if scheduler is None else scheduler.state_dict(),
        "actor_average": None if average is None else average.state_dict(),
        "buffer": buffer.state_dict(),
        "rng": capture_rng_state({"buffer": buffer_rng, **_generators(env)}),
        "history": history,
        "evaluations": evaluations,
        "encoder": encoder_state,
    }
    save_checkpoint(run / RUN_CHECKPOINT, state, kind=CHECKPOINT_KIND)
    atomic_write_json(run / "training_summary.json", _summary(problem_record, done_frames, updates, elapsed,
                                                              evaluations))
