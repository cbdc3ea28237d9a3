"""One training stage of VOiLA: its losses, its minibatch buffer and its checkpointed loop.

The loop samples minibatches from a :class:`~torchrl.data.TensorDictReplayBuffer` over the
data set's own storage, encoding each minibatch on its own (a
:class:`~torchrl_voila.trainers.learning_set.LearningSet`: the data set is never encoded whole
in memory), with ``RandomSampler``, or for the likelihood a
:class:`~torchrl_voila.data.NeighbourhoodSampler`, and the stage's own ``torch.Generator``;
it sums the stage's ``loss_*`` entries, steps Adam,
logs metrics, and every ``checkpoint_every`` steps (and at the end) writes networks,
optimizer, step, RNG states, the metric history and the stage's provenance atomically, so a
resumed stage continues exactly where the uninterrupted one would be.

A non-finite loss (or weights) stops the stage with :class:`TrainingDivergedError` naming the
stage and step; nothing non-finite is ever checkpointed. A likelihood that ends constant (it
tells no state from another) gets a warning.
"""
from __future__ import annotations

import dataclasses
import math
import time
import warnings
from pathlib import Path
from typing import Callable

import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from torchrl_voila.data.samplers import NeighbourhoodSampler
from torchrl_voila.trainers.checkpoint import (
    CheckpointError,
    capture_rng_state,
    restore_rng_state,
    save_checkpoint,
)
from torchrl_voila.trainers.config import IMAGE_STAGE, STAGE_NETWORKS, STAGES, TRANSITION_STAGE, TrainingConfig
from torchrl_voila.trainers.learning_set import CHUNK_ROWS, LearningSet

__all__ = ["TrainingDivergedError", "train_stage", "fit_stage_normalization", "restore_networks", "likelihood_spread",
           "stage_complete"]


class TrainingDivergedError(RuntimeError):
    """A training stage produced a non-finite loss or non-finite weights."""


def _learning_set(data: LearningSet | TensorDict) -> LearningSet:
    return data if isinstance(data, LearningSet) else LearningSet(data)


def _generator(seed: int, device) -> torch.Generator:
    gen = torch.Generator(device=device)
    gen.manual_seed(int(seed))
    return gen


def _stage_seed(config: TrainingConfig, stage: str, purpose: int) -> int:
    # Distinct, reproducible streams per stage and purpose (sampling, loss noise, teacher noise);
    # the image stage comes after the others here, so their streams are those of runs without it.
    index = STAGES.index(stage) if stage in STAGES else len(STAGES) + (stage == TRANSITION_STAGE)
    return config.seed * 1_000 + index * 10 + purpose


# ---------------------------------------------------------------------------- one stage
def _stage_losses(stage: str, nets: dict, teachers: dict, config: TrainingConfig, loss_rng: torch.Generator,
                  state_codec=None):
    from torchrl_voila.objectives import (
        AutoencoderLoss,
        ContrastiveLikelihoodLoss,
        DiffusionLoss,
        DistillationLoss,
        ObservationClassifierLoss,
    )

    continuous = "observation_denoiser" in nets  # else a categorical observation model (no denoiser)
    if stage == TRANSITION_STAGE:  # the categorical transition head (objectives.TransitionClassifierLoss)
        from torchrl_voila.objectives import TransitionClassifierLoss

        head = nets["transition_classifier"]
        loss = TransitionClassifierLoss(head, change_share=config.transition_change_share)
        loss.set_keys(state=_head_input(head))
        return {"transition": loss}
    if stage == IMAGE_STAGE:
        return {"autoencoder": AutoencoderLoss(nets["autoencoder"])}  # reads "image"
    if stage == "diffusion":
        transition = DiffusionLoss(nets["transition_denoiser"], generator=loss_rng)
        transition.set_keys(sample="transition_target", cond="state", action="action")
        if not continuous:
            return {"transition": transition}
        observation = DiffusionLoss(nets["observation_denoiser"], generator=loss_rng)
        observation.set_keys(sample="observation", cond="next_state", action="action")
        return {"transition": transition, "observation": observation}
    if stage == "distill":
        transition = DistillationLoss(
            nets["transition_generator"], teachers["transition_denoiser"], config.num_ode_steps, noise_generator=loss_rng
        )
        transition.set_keys(cond="state", action="action", noise="transition_noise", teacher_sample="transition_teacher")
        if not continuous:
            return {"transition": transition}
        observation = DistillationLoss(
            nets["observation_generator"], teachers["observation_denoiser"], config.num_ode_steps, noise_generator=loss_rng
        )
        observation.set_keys(
            cond="next_state", action="action", noise="observation_noise", teacher_sample="observation_teacher"
        )
        return {"transition": transition, "observation": observation}
    if not continuous:  # the classifier is the likelihood (and the observation sampler)
        return {"observation": ObservationClassifierLoss(nets["likelihood"])}
    members = getattr(nets["likelihood"], "members", None)
    models = {"likelihood": nets["likelihood"]} if members is None else {
        f"likelihood{k}": member for k, member in enumerate(members)
    }
    local = None
    if config.likelihood_local_negatives:
        from torchrl_voila.objectives.likelihood_negatives import PoseShift

        if state_codec is None:
            raise ValueError("likelihood_local_negatives needs the state codec (train_stage(state_codec=...))")
        local = PoseShift(state_codec, count=config.likelihood_local_negatives, shift=config.likelihood_local_shift,
                          turn=config.likelihood_local_turn)
    out = {}
    for name, model in models.items():
        out[name] = ContrastiveLikelihoodLoss(model, local_negatives=local, nll_weight=config.likelihood_nll_weight,
                                              contrastive_weight=config.likelihood_contrastive_weight, generator=loss_rng)
        out[name].set_keys(next_state="next_state", action="action", observation="observation")
    return out


def _head_input(head) -> str:
    """The learning-set column a categorical transition head reads (its ``input_encoding``)."""
    return "state_class_onehot" if head.input_encoding == "classes" else "state"


def _distillation_set(data: LearningSet, losses: dict, config: TrainingConfig, progress: bool) -> LearningSet:
    """``distill_noise_draws`` passes over the data with fixed noise and the teacher's samples.

    Only the row index, the noise and the teacher's sample are kept per draw; the row itself
    is gathered and encoded when a minibatch samples it (and here, chunk by chunk, for the
    teacher's ODE).
    """
    draws = config.distill_noise_draws
    rows = torch.arange(len(data)).repeat(draws)
    columns = TensorDict({"row": rows}, batch_size=rows.shape)
    teacher_rng = _generator(_stage_seed(config, "distill", 3), data.device)
    for loss in losses.values():
        saved, loss.rng = loss.rng, teacher_rng  # the teacher set has its own fixed noise stream
        try:
            noise = loss._draw_noise(rows.shape)  # at once: the stream does not depend on the chunking
        finally:
            loss.rng = saved
        keys = loss.tensor_keys
        teacher = torch.empty_like(noise)
        starts = range(0, rows.numel(), CHUNK_ROWS)
        for start in tqdm(starts, desc=f"teacher ODE samples ({keys.teacher_sample})", disable=not progress):
            chunk = data[rows[start : start + CHUNK_ROWS]]
            chunk.set(keys.noise, noise[start : start + CHUNK_ROWS])
            teacher[start : start + CHUNK_ROWS] = loss.precompute_teacher(chunk, chunk_size=CHUNK_ROWS).get(
                keys.teacher_sample)
        columns.set(keys.noise, noise.cpu())
        columns.set(keys.teacher_sample, teacher.cpu())

    def encode(batch: TensorDict) -> TensorDict:
        return data[batch["row"]].update(batch.exclude("row").to(data.device))

    return LearningSet(columns, encode, device=data.device)


def train_stage(
    stage: str,
    data: TensorDict,
    nets: dict,
    teachers: dict,
    config: TrainingConfig,
    checkpoint_path: Path,
    checkpoint: dict | None,
    loggers: list,
    progress: bool,
    on_step: Callable | None,
    provenance: dict | None = None,
    state_codec=None,
) -> dict:
    """Train ``stage``'s networks (in ``nets``) on ``data`` to ``config.steps(stage)`` steps.

    ``teachers`` holds the frozen denoisers (and their checkpoint step) for ``distill``;
    ``checkpoint`` is the stage's last checkpoint to resume from (``None``: start at step 0);
    ``provenance`` is written into every checkpoint; ``state_codec`` (the codec of the states'
    vectors) is needed by the likelihood's local negatives. Returns the stage's steps, wall time,
    steps/s and last metrics. Raises :class:`TrainingDivergedError` on a non-finite loss.
    """
    device = torch.device(config.device)
    data = _learning_set(data)
    total_steps = config.steps(stage)
    trained = {name: nets[name] for name in STAGE_NETWORKS[stage] if name in nets}
    categorical = "observation_denoiser" not in nets
    for net in trained.values():
        net.train()
    # the sampler draws row indices of the (CPU) storage; encoded minibatches go to the device
    sample_rng = _generator(_stage_seed(config, stage, 1), "cpu")
    loss_rng = _generator(_stage_seed(config, stage, 2), device)
    losses = _stage_losses(stage, nets, teachers, config, loss_rng, state_codec)
    cpu_start = time.process_time()
    if stage == "distill" and checkpoint is None and config.distill_init == "teacher":
        from torchrl_voila.objectives.distillation import warm_start_from_teacher

        for loss in losses.values():  # the student starts as its teacher's one-step sampler
            warm_start_from_teacher(loss.generator, loss.denoiser, schedule=loss.schedule)
    agreement = plateau = None
    if stage == "distill" and config.distill_patience:  # on the stage's own rows, before the teacher set
        from torchrl_voila.trainers.agreement import Plateau, TeacherAgreement

        agreement = TeacherAgreement(data, losses, config.distill_check_rows,
                                     _generator(_stage_seed(config, stage, 4), device))
        plateau = Plateau(config.distill_patience, config.distill_min_improvement)
    precompute_start = time.perf_counter()
    if stage == "distill" and config.distill_noise_draws > 0:
        data = _distillation_set(data, losses, config, progress)
    precompute_time = time.perf_counter() - precompute_start
    batch_size = {"likelihood": config.likelihood_batch_size, IMAGE_STAGE: config.autoencoder_batch_size}.get(
        stage, config.batch_size)
    if categorical and stage == "likelihood":  # a classifier: no in-batch negatives, no clusters
        batch_size = config.batch_size
    # The members of a likelihood ensemble each get their own minibatch (that is what keeps
    # their errors apart): one draw of len(losses) batches, split in order (whole clusters).
    split_batch = stage == "likelihood" and len(losses) > 1
    sampler = None  # RandomSampler
    if stage == "likelihood" and not categorical:  # its cluster_size=1 samples uniformly too
        key, features = data.source("observation")  # neighbours in the encoded observation
        sampler = NeighbourhoodSampler(
            key, cluster_size=config.likelihood_cluster_size, pool_size=config.likelihood_neighbour_pool,
            features=features,
        )
    buffer = data.replay_buffer(batch_size * (len(losses) if split_batch else 1), sample_rng, sampler)
    parameters = [p for net in trained.values() for p in net.parameters()]
    # fused: one kernel for every parameter's update (the per-tensor loop of the default was
    # about a tenth of a small network's CPU step); a checkpoint of either kind loads into it
    optimizer = torch.optim.Adam(parameters, lr=config.learning_rate,
                                 fused=all(p.device.type in ("cpu", "cuda") for p in parameters))
    generators = {"sampler": sample_rng, "loss": loss_rng}

    step, wall_time, metrics, history = 0, 0.0, {}, []
    if checkpoint is not None:
        for name, net in trained.items():
            _load_weights(net, checkpoint, name, stage)
        optimizer.load_state_dict(checkpoint["optimizer"])
        restore_rng_state(checkpoint["rng"], generators)
        step, wall_time, metrics = checkpoint["step"], checkpoint["wall_time_s"], checkpoint["metrics"]
        history = list(checkpoint.get("history", []))
        if plateau is not None and checkpoint.get("plateau") is not None:
            plateau.load_state_dict(checkpoint["plateau"])
    saved_step = step
    stopped_early = False

    def save(at_step: int, elapsed: float) -> None:
        nonlocal saved_step
        bad = [name for name, net in trained.items() if not all(torch.isfinite(p).all() for p in net.parameters())]
        if bad:
            raise TrainingDivergedError(
                f"training stage {stage!r} diverged at step {at_step}: the weights of {', '.join(bad)} are not finite; "
                f"nothing was saved ({_kept(saved_step)}). Lower learning_rate "
                f"(now {config.learning_rate:g}) or keep grad_clip on"
            )
        state = {
            "stage": stage,
            "step": at_step,
            "total_steps": total_steps,
            "networks": {name: net.state_dict() for name, net in trained.items()},
            "optimizer": optimizer.state_dict(),
            "rng": capture_rng_state(generators),
            "config": dataclasses.asdict(config),
            "wall_time_s": elapsed,
            "metrics": metrics,
            "history": history,
            "provenance": provenance or {},
            "plateau": None if plateau is None else plateau.state_dict(),
            "stopped_early": stopped_early,  # a converged stage is complete at fewer steps (stage_complete)
        }
        if stage == "distill":
            state["teacher_step"] = teachers["step"]
        save_checkpoint(checkpoint_path, state, kind="stage")
        saved_step = at_step

    start_step, session_start = step, time.perf_counter()
    bar = tqdm(total=total_steps, initial=step, desc=f"train {stage}", disable=not progress, dynamic_ncols=True)
    try:
        while step < total_steps:
            set_learning_rate(optimizer, config, step, total_steps)
            batch = buffer.sample()
            batches = batch.split(batch_size) if split_batch else [batch] * len(losses)
            outputs = {name: loss(part) for (name, loss), part in zip(losses.items(), batches)}
            total = sum(out[loss.loss_key] for out, loss in zip(outputs.values(), losses.values()))
            if not torch.isfinite(total):  # before the update: the weights stay as they were
                raise TrainingDivergedError(
                    f"training stage {stage!r} diverged at step {step + 1}: the loss is {float(total.detach())}; "
                    f"nothing was saved for it ({_kept(saved_step)}). Lower learning_rate "
                    f"(now {config.learning_rate:g}) or keep grad_clip on"
                )
            optimizer.zero_grad(set_to_none=True)
            total.backward()
            if config.grad_clip is not None:
                torch.nn.utils.clip_grad_norm_(parameters, config.grad_clip)
            optimizer.step()
            step += 1
            bar.update(1)
            if step % config.log_every == 0 or step == total_steps:
                metrics = {
                    f"{key}_{name}" if len(losses) > 1 else key: float(value.detach())
                    for name, out in outputs.items()
                    for key, value in out.items()
                }
                history.append([step, metrics])
                for logger in loggers:
                    for key, value in metrics.items():
                        logger.log_scalar(f"{stage}/{key}", value, step=step)
                bar.set_postfix({k: f"{v:.4g}" for k, v in metrics.items() if k.startswith("loss")})
            if agreement is not None and step % config.distill_check_every == 0 and step < total_steps:
                for net in trained.values():
                    net.eval()
                disagreement = agreement()
                for net in trained.values():
                    net.train()
                stopped_early = plateau.update(disagreement)
                history.append([step, {"heldout_disagreement": disagreement}])
                for logger in loggers:
                    logger.log_scalar(f"{stage}/heldout_disagreement", disagreement, step=step)
            if step % config.checkpoint_every == 0 or step == total_steps or stopped_early:
                save(step, wall_time + time.perf_counter() - session_start)
            if on_step is not None:
                on_step(stage, step, metrics)
            if stopped_early:
                break
    finally:
        bar.close()
    session_time = time.perf_counter() - session_start
    for net in trained.values():
        net.eval()
    if stage == "likelihood" and step > start_step and not categorical:  # a classifier reports its accuracy
        spread = likelihood_spread(nets["likelihood"], data)
        if spread < 1e-4:
            warnings.warn(
                f"training stage 'likelihood' ended with a constant likelihood (logits spread {spread:.2g} over the "
                "data): it cannot tell states apart, and a filter using it keeps its prior. Retrain it (force) with "
                "another learning_rate or seed", RuntimeWarning, stacklevel=2,
            )
    session_steps = step - start_step
    return {
        "steps": step,
        "wall_time_s": round(wall_time + session_time, 3),
        "session_steps": session_steps,
        "steps_per_s": round(session_steps / session_time, 2) if session_steps and session_time > 0 else None,
        "batch_size": batch_size,
        "teacher_precompute_s": round(precompute_time, 3) if stage == "distill" else None,
        # this session's CPU time (all of the process's threads), beside its wall time
        "cpu_time_s": round(time.process_time() - cpu_start, 3),
        "stopped_early_at": step if stopped_early else None,
        "metrics": metrics,
    }


def stage_complete(checkpoint: dict | None) -> bool:
    """Whether a stage checkpoint is a finished stage: all its steps, or stopped early (converged)."""
    return checkpoint is not None and (checkpoint["step"] >= checkpoint["total_steps"]
                                       or bool(checkpoint.get("stopped_early", False)))


def learning_rate_at(config: TrainingConfig, step: int, total_steps: int) -> float:
    """The learning rate of optimizer step ``step`` of ``total_steps`` under ``config.lr_schedule``.

    ``"cosine"`` decays from ``learning_rate`` to ``lr_final_fraction`` of it over the stage, so
    the last steps refine instead of jumping around the sharp parts of the learned functions
    (a wall blocks a move or not). A function of the step alone, so a resumed stage continues
    on the same curve (a stage continued to more steps follows the new, longer curve).

    Examples:
        >>> config = TrainingConfig(learning_rate=1e-3, lr_final_fraction=0.0)
        >>> learning_rate_at(config, 0, 100), learning_rate_at(config, 100, 100)
        (0.001, 0.0)
    """
    if config.lr_schedule == "constant" or total_steps <= 0:
        return config.learning_rate
    progress = min(max(step / total_steps, 0.0), 1.0)
    final = config.lr_final_fraction
    return config.learning_rate * (final + (1.0 - final) * 0.5 * (1.0 + math.cos(math.pi * progress)))


def set_learning_rate(optimizer: torch.optim.Optimizer, config: TrainingConfig, step: int, total_steps: int) -> None:
    lr = learning_rate_at(config, step, total_steps)
    for group in optimizer.param_groups:
        group["lr"] = lr


def _kept(saved_step: int) -> str:
    return f"the last checkpoint, step {saved_step}, is kept" if saved_step else "no checkpoint of this stage was written"


@torch.no_grad()
def likelihood_spread(likelihood: torch.nn.Module, data: TensorDict | LearningSet, rows: int = 1024) -> float:
    """Standard deviation of ``l(s', a, o)`` over up to ``rows`` data tuples, matched and shuffled.

    Zero (to float precision) means the likelihood is constant: it weighs every particle alike.
    """
    part = data[: min(rows, len(data))]
    observation = torch.cat([part["observation"], part["observation"].roll(1, 0)])
    logits = likelihood(part["next_state"].repeat(2, 1), part["action"].repeat(2), observation)
    return float(logits.float().std()) if logits.numel() > 1 else 0.0


# ---------------------------------------------------------------------------- weights and statistics
def _load_weights(net: torch.nn.Module, checkpoint: dict, name: str, stage: str) -> None:
    try:
        net.load_state_dict(checkpoint["networks"][name])
    except (KeyError, RuntimeError) as exc:  # e.g. a checkpoint of another architecture
        raise CheckpointError(
            f"the {stage} checkpoint does not fit network {name!r} of this run ({exc}); "
            "retrain that stage (resume=False) or use another run folder"
        ) from exc


def restore_networks(nets: dict, checkpoint: dict, stage: str) -> None:
    for name in (name for name in STAGE_NETWORKS[stage] if name in nets):
        _load_weights(nets[name], checkpoint, name, stage)
        nets[name].eval()


def fit_stage_normalization(nets: dict, data: TensorDict | LearningSet, stage: str) -> None:
    """Fit ``stage``'s networks' standardisation to the data (one streaming pass over chunks), through
    the networks' ``fit_normalization`` (that of :class:`~torchrl_voila.modules.trunk._Wrappable`)."""
    if stage == IMAGE_STAGE:  # images are scaled to [0, 1]; nothing to fit
        return
    if stage == TRANSITION_STAGE:  # the state's statistics, and how often each leaf changes
        data = _learning_set(data)
        head = nets["transition_classifier"]
        head.fit_normalization(data.moments([_head_input(head)])[_head_input(head)])
        chunks = [(chunk["state_classes"], chunk["transition_classes"]) for chunk in data.chunks()]
        head.fit_change_rates(*(torch.cat(part) for part in zip(*chunks)))
        return
    if stage == "distill":  # the student works in its teacher's standardised space
        nets["transition_generator"].copy_normalization(nets["transition_denoiser"])
        if "observation_generator" in nets:
            nets["observation_generator"].copy_normalization(nets["observation_denoiser"])
        return
    if stage == "diffusion":
        stats = _learning_set(data).moments(["transition_target", "state", "observation", "next_state"])
        nets["transition_denoiser"].fit_normalization(stats["transition_target"], stats["state"])
        if "observation_denoiser" in nets:
            nets["observation_denoiser"].fit_normalization(stats["observation"], stats["next_state"])
    elif "observation_denoiser" not in nets:  # the categorical observation model reads s' only
        nets["likelihood"].fit_normalization(_learning_set(data).moments(["next_state"])["next_state"])
    else:
        stats = _learning_set(data).moments(["next_state", "observation"])
        nets["likelihood"].fit_normalization(stats["next_state"], stats["observation"])
