"""Hyperparameters of recurrent discrete SAC (the paper's RL baseline), as one dataclass.

The VOiLA paper uses the official recurrent-SAC code (Ni et al., 2022) and states none of its
hyperparameters. These defaults are a starting point; the Tiger settings (83-94 % of the
optimum at 16,000 transitions over seeds 0-4) are the preset ``RSACConfig.preset("tiger")``
(docs/rl.md "Tiger"), which the long test of tests/test_rsac.py trains.
"""
from __future__ import annotations

import dataclasses
import math

__all__ = ["RSACConfig", "ARCHITECTURE_FIELDS", "LR_SCHEDULES", "PRESETS"]

#: Fields a run folder's networks and data depend on: resuming under other values is refused.
#: ``frames``, evaluation and checkpoint spacing may change between calls.
ARCHITECTURE_FIELDS = (
    "hidden_dim", "mlp_cells", "num_envs", "frames_per_batch", "slice_len", "burn_in", "batch_size", "buffer_size",
    "learning_rate", "updates_per_frame", "learning_starts", "tau", "target_entropy_weight", "alpha_init",
    "reward_scale", "loss_function", "grad_clip", "lr_schedule", "lr_final", "target_entropy_final", "decay_frames", "actor_ema",
    "updates_per_frame_final", "batch_size_final", "seed",
)
#: Named settings (:meth:`RSACConfig.preset`, ``voila train-rl --preset NAME``): what was found to
#: learn each problem (docs/rl.md), with ``decay_frames`` the run length they were measured at.
PRESETS: dict[str, dict] = {
    # 20-step training episodes, each slice a whole one (16 envs x 20 steps a batch), 64 of them an update;
    # docs/rl.md "Tiger" and docs/results.md "Tiger to 90 %": 89.7 / 93.9 / 90.3 / 83.1 / 84.1 % of the optimum (seeds 0-4)
    "tiger": dict(hidden_dim=32, mlp_cells=32, num_envs=16, frames_per_batch=320, slice_len=20, batch_size=1280,
                  reward_scale=0.1, learning_starts=1600, learning_rate=3e-3, tau=0.05, updates_per_frame=0.25,
                  target_entropy_final=0.02, lr_schedule="linear", lr_final=0.1, decay_frames=16_000,
                  actor_ema=0.99),
}

#: Learning-rate schedules (``lr_schedule``): ``torch.optim.lr_scheduler`` classes, stepped once per update.
LR_SCHEDULES = ("constant", "linear", "cosine")


@dataclasses.dataclass
class RSACConfig:
    """Recurrent discrete SAC: LSTM actor and critics, slices of trajectories, soft target updates.

    Attributes:
        hidden_dim: LSTM width of the actor and of each critic.
        mlp_cells: width of the one hidden layer between an LSTM and its output.
        num_envs: environments stepped together by the collector.
        frames_per_batch: transitions per collector batch (a multiple of ``num_envs``);
            ``None``: ``num_envs`` full episodes. Every batch starts with a reset (so a
            checkpoint between batches holds all the state there is), which truncates
            episodes longer than ``frames_per_batch / num_envs``.
        slice_len: trained steps per sampled slice (``SliceSampler``); shorter episodes give
            shorter slices.
        burn_in: steps sampled before each slice's ``slice_len`` (R2D2's burn-in, Kapturowski
            et al. 2019): every LSTM unrolls over them, but their losses are masked out, so a
            slice that starts inside an episode reaches its trained steps with a memory of the
            recent past instead of the zeros (critics) or stale stored state (actor) it would
            start from. A slice that starts at an episode start has the true history already:
            all of its steps are trained. ``0``: none.
        batch_size: trained transitions per gradient step (a multiple of ``slice_len``): each
            step samples ``batch_size // slice_len`` slices of ``slice_len + burn_in`` steps.
        buffer_size: replay buffer capacity in transitions.
        learning_rate: Adam's step size for the actor, the critics and the temperature.
        updates_per_frame: gradient steps per collected transition.
        learning_starts: transitions collected before the first gradient step.
        tau: soft target update rate (``SoftUpdate(eps=1 - tau)``).
        target_entropy_weight: the target entropy as a fraction of the uniform policy's
            (``DiscreteSACLoss``; its default 0.98 keeps the policy near uniform).
        alpha_init: initial temperature. It should be of the order of the gaps between the
            (scaled) Q-values: the temperature moves by at most about ``learning_rate`` in log
            space per step, so one started far too low (0.1 on Tiger) lets the policy collapse
            to a deterministic one in a few hundred steps, long before it can catch up.
        reward_scale: rewards are multiplied by this for learning (``RewardScaling``);
            evaluation reports the env's own rewards.
        loss_function: the critics' regression loss (``"l2"``, ``"smooth_l1"``, ``"l1"``). Only
            ``"l2"`` regresses to the mean of the TD targets: ``"smooth_l1"`` (TorchRL's
            default) is a median-like fit of targets more than 1 apart, and learns that an
            action paying +10 w.p. 0.85 and -100 otherwise (Tiger's door after one listen) is
            worth about +10.
        grad_clip: gradient norm clip (``None``: none).
        lr_schedule: how the step size of every optimizer group moves over the first
            ``decay_frames`` transitions: ``"constant"`` (no schedule), ``"linear"``
            (``torch.optim.lr_scheduler.LinearLR``) or ``"cosine"`` (``CosineAnnealingLR``),
            from ``learning_rate`` to ``lr_final * learning_rate``, held there afterwards.
        lr_final: the step size at the end of the decay, as a fraction of ``learning_rate``.
        target_entropy_final: where the target entropy goes over the first ``decay_frames``
            transitions, as a fraction of the uniform policy's: it moves linearly from
            ``target_entropy_weight`` (the loss's ``target_entropy`` buffer, set before each
            update), then stays. ``None``: ``target_entropy_weight`` throughout. A low target
            from the start stops exploration before anything is learnt; lowered late, it
            lets the temperature fall, so the policy's softmax stops mixing in actions whose
            values are close to the best one's.
        decay_frames: transitions over which the schedules run (the updates due by then:
            ``int(decay_frames * updates_per_frame)``); needed by either. A run continued
            past it trains on at the final values.
        updates_per_frame_final: where the update-to-data ratio goes over the first
            ``decay_frames`` transitions: it moves linearly (per transition) from
            ``updates_per_frame`` to this, then stays, so the updates due after ``F``
            transitions are the integral of that ratio (:meth:`updates_due`). ``None``:
            ``updates_per_frame`` throughout.
        batch_size_final: where the batch goes over the first ``decay_frames`` transitions
            (a multiple of ``slice_len``): its number of slices moves linearly (per update)
            from ``batch_size // slice_len`` to ``batch_size_final // slice_len``, then stays
            (:meth:`batch_size_at`). ``None``: ``batch_size`` throughout.
        actor_ema: decay of a Polyak (exponential moving) average of the actor's weights,
            updated after every gradient step (``torch.optim.swa_utils.AveragedModel``):
            the evaluations and the run's checkpointed actor (what ``voila bench --planner
            rsac`` plays) use the average, while the collector acts with the live actor.
            ``None``: no average, the live actor everywhere.
        eval_every: transitions between evaluations (and checkpoints).
        eval_episodes: episodes of each evaluation (run together in one batched env).
        seed: seed of the networks, the envs and the sampling.
        device: where networks, envs and buffer live.
    """

    hidden_dim: int = 64
    mlp_cells: int = 64
    num_envs: int = 8
    frames_per_batch: int | None = None
    slice_len: int = 16
    burn_in: int = 0
    batch_size: int = 256
    buffer_size: int = 100_000
    learning_rate: float = 1e-3
    updates_per_frame: float = 0.0625
    learning_starts: int = 1_000
    tau: float = 0.01
    target_entropy_weight: float = 0.2
    alpha_init: float = 1.0
    reward_scale: float = 1.0
    loss_function: str = "l2"
    grad_clip: float | None = 10.0
    lr_schedule: str = "constant"
    lr_final: float = 1.0
    target_entropy_final: float | None = None
    decay_frames: int | None = None
    actor_ema: float | None = None
    updates_per_frame_final: float | None = None
    batch_size_final: int | None = None
    eval_every: int = 10_000
    eval_episodes: int = 100
    seed: int = 0
    device: str = "cpu"

    @classmethod
    def preset(cls, name: str, **overrides) -> "RSACConfig":
        """The settings :data:`PRESETS` names, with ``overrides`` on top.

        Examples:
            >>> RSACConfig.preset("tiger", seed=1).slice_len, RSACConfig.preset("tiger", seed=1).seed
            (20, 1)
        """
        if name not in PRESETS:
            raise ValueError(f"unknown recurrent-SAC preset {name!r}; known: {', '.join(sorted(PRESETS))}")
        return cls(**{**PRESETS[name], **overrides})

    def validate(self) -> "RSACConfig":
        """Check every field; raise ``ValueError`` naming the field and what it accepts."""
        for name in ("hidden_dim", "mlp_cells", "num_envs", "slice_len", "batch_size", "buffer_size",
                     "eval_every", "eval_episodes"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if self.frames_per_batch is not None and (
                not isinstance(self.frames_per_batch, int) or self.frames_per_batch < self.num_envs
                or self.frames_per_batch % self.num_envs):
            raise ValueError(f"frames_per_batch must be a positive multiple of num_envs={self.num_envs} (or None), "
                             f"got {self.frames_per_batch!r}")
        if self.batch_size % self.slice_len:
            raise ValueError(f"batch_size must be a multiple of slice_len={self.slice_len}, got {self.batch_size}")
        if not isinstance(self.burn_in, int) or isinstance(self.burn_in, bool) or self.burn_in < 0:
            raise ValueError(f"burn_in must be an int >= 0, got {self.burn_in!r}")
        if not isinstance(self.learning_starts, int) or self.learning_starts < 0:
            raise ValueError(f"learning_starts must be an int >= 0, got {self.learning_starts!r}")
        for name, low, high in (("learning_rate", 0.0, math.inf), ("updates_per_frame", 0.0, math.inf),
                                ("tau", 0.0, 1.0), ("target_entropy_weight", 0.0, 1.0),
                                ("alpha_init", 0.0, math.inf), ("reward_scale", 0.0, math.inf)):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not (low < value <= high) or not math.isfinite(value):
                raise ValueError(f"{name} must be a finite number in ({low:g}, {high:g}], got {value!r}")
        if self.grad_clip is not None and not (isinstance(self.grad_clip, (int, float)) and self.grad_clip > 0):
            raise ValueError(f"grad_clip must be a positive number or None, got {self.grad_clip!r}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"lr_schedule must be one of {', '.join(map(repr, LR_SCHEDULES))}, got {self.lr_schedule!r}")
        if not isinstance(self.lr_final, (int, float)) or not 0.0 <= self.lr_final <= 1.0:
            raise ValueError(f"lr_final must be a number in [0, 1] (a fraction of learning_rate), got {self.lr_final!r}")
        if self.decay_frames is not None and (not isinstance(self.decay_frames, int)
                                                 or isinstance(self.decay_frames, bool) or self.decay_frames < 1):
            raise ValueError(f"decay_frames must be a positive int or None, got {self.decay_frames!r}")
        if self.target_entropy_final is not None and (not isinstance(self.target_entropy_final, (int, float))
                                                      or not 0.0 < self.target_entropy_final <= 1.0):
            raise ValueError(f"target_entropy_final must be a number in (0, 1] (a fraction of the uniform policy's "
                             f"entropy) or None, got {self.target_entropy_final!r}")
        if self.updates_per_frame_final is not None and (
                not isinstance(self.updates_per_frame_final, (int, float)) or isinstance(self.updates_per_frame_final, bool)
                or not 0.0 < self.updates_per_frame_final < math.inf):
            raise ValueError(f"updates_per_frame_final must be a positive finite number or None, "
                             f"got {self.updates_per_frame_final!r}")
        if self.batch_size_final is not None and (
                not isinstance(self.batch_size_final, int) or isinstance(self.batch_size_final, bool)
                or self.batch_size_final < self.slice_len or self.batch_size_final % self.slice_len):
            raise ValueError(f"batch_size_final must be a positive multiple of slice_len={self.slice_len} or None, "
                             f"got {self.batch_size_final!r}")
        for name, on in (("lr_schedule", self.lr_schedule != "constant"),
                         ("target_entropy_final", self.target_entropy_final is not None),
                         ("updates_per_frame_final", self.updates_per_frame_final is not None),
                         ("batch_size_final", self.batch_size_final is not None)):
            if on and self.decay_updates < 1:  # 0 without decay_frames
                raise ValueError(f"{name}={getattr(self, name)!r} needs decay_frames (transitions over which it "
                                 f"decays) with at least one update by then (decay_frames * updates_per_frame >= 1), "
                                 f"got {self.decay_frames!r}")
        if self.actor_ema is not None and not (isinstance(self.actor_ema, float) and 0.0 < self.actor_ema < 1.0):
            raise ValueError(f"actor_ema must be a float in (0, 1) (the average's decay per update) or None, "
                             f"got {self.actor_ema!r}")
        if self.loss_function not in ("smooth_l1", "l2", "l1"):
            raise ValueError(f"loss_function must be 'smooth_l1', 'l2' or 'l1', got {self.loss_function!r}")
        return self

    def batch_frames(self, max_episode_steps: int) -> int:
        """Transitions per collector batch: ``frames_per_batch``, or ``num_envs`` whole episodes."""
        return self.frames_per_batch if self.frames_per_batch is not None else self.num_envs * int(max_episode_steps)

    @property
    def decay_updates(self) -> int:
        """Updates over which the schedules run (``0`` without ``decay_frames``).

        Examples:
            >>> RSACConfig(lr_schedule="linear", lr_final=0.1, decay_frames=12_800, updates_per_frame=0.25).decay_updates
            3200
            >>> RSACConfig(decay_frames=16_000, updates_per_frame=0.25, updates_per_frame_final=0.5).decay_updates
            6000
        """
        return 0 if self.decay_frames is None else self._cumulative_updates(self.decay_frames)

    def _cumulative_updates(self, frames: int) -> int:
        """``int`` of the integral of the update-to-data ratio over the first ``frames`` transitions."""
        if self.updates_per_frame_final is None:
            return int(frames * self.updates_per_frame)
        ramp = min(frames, self.decay_frames)
        extra = (self.updates_per_frame_final - self.updates_per_frame) * (
            ramp * ramp / (2 * self.decay_frames) + (frames - ramp))
        return int(frames * self.updates_per_frame + extra)

    def updates_due(self, frames: int) -> int:
        """Gradient steps due once ``frames`` transitions are collected (none before ``learning_starts``).

        Examples:
            >>> config = RSACConfig(learning_starts=1600, updates_per_frame=0.25, decay_frames=16_000,
            ...                     updates_per_frame_final=0.5)
            >>> [config.updates_due(f) for f in (1000, 1600, 8000, 16_000, 20_000)]
            [0, 420, 2500, 6000, 8000]
            >>> RSACConfig(learning_starts=1600, updates_per_frame=0.25).updates_due(16_000)
            4000
        """
        return self._cumulative_updates(frames) if frames >= self.learning_starts else 0

    def batch_size_at(self, update: int) -> int:
        """Trained transitions of the update numbered ``update`` (from 0): :attr:`batch_size_final`'s schedule.

        Examples:
            >>> config = RSACConfig(slice_len=20, batch_size=1280, batch_size_final=2560, decay_frames=16_000,
            ...                     updates_per_frame=0.25)
            >>> [config.batch_size_at(u) for u in (0, 2000, 4000, 9000)]
            [1280, 1920, 2560, 2560]
        """
        if self.batch_size_final is None:
            return self.batch_size
        first, last = self.batch_size // self.slice_len, self.batch_size_final // self.slice_len
        progress = min(1.0, update / self.decay_updates)
        return self.slice_len * round(first + progress * (last - first))

    def target_entropy_weight_at(self, update: int) -> float:
        """The target entropy (a fraction of the uniform policy's) of the update numbered ``update`` (from 0).

        Examples:
            >>> config = RSACConfig(target_entropy_weight=0.2, target_entropy_final=0.05, decay_frames=400,
            ...                     updates_per_frame=0.25)
            >>> [round(config.target_entropy_weight_at(u), 4) for u in (0, 50, 100, 500)]
            [0.2, 0.125, 0.05, 0.05]
        """
        if self.target_entropy_final is None:
            return self.target_entropy_weight
        progress = min(1.0, update / self.decay_updates)
        return self.target_entropy_weight + progress * (self.target_entropy_final - self.target_entropy_weight)

    @property
    def sampled_slice_len(self) -> int:
        """Steps of each sampled slice: the burn-in and the trained steps."""
        return self.slice_len + self.burn_in

    @property
    def sampled_batch_size(self) -> int:
        """Transitions per sampled batch: ``batch_size // slice_len`` slices of :attr:`sampled_slice_len`.

        Examples:
            >>> RSACConfig(slice_len=16, burn_in=8, batch_size=256).sampled_batch_size
            384
        """
        return self.batch_size // self.slice_len * self.sampled_slice_len

    def sampled_batch_size_at(self, update: int) -> int:
        """Transitions sampled for the update numbered ``update``: :meth:`batch_size_at`'s slices, burn-in included."""
        return self.batch_size_at(update) // self.slice_len * self.sampled_slice_len

    def architecture(self) -> dict:
        """The :data:`ARCHITECTURE_FIELDS` and their values."""
        return {name: getattr(self, name) for name in ARCHITECTURE_FIELDS}
