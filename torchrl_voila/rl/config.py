"""Hyperparameters of recurrent discrete SAC (the paper's RL baseline), as one dataclass.

The VOiLA paper uses the official recurrent-SAC code (Ni et al., 2022) and states none of its
hyperparameters. These defaults are a starting point; the Tiger settings that reach 87 % of
the optimum are in docs/rl.md ("Tiger") and in the long test of tests/test_rsac.py.
"""
from __future__ import annotations

import dataclasses
import math

__all__ = ["RSACConfig", "ARCHITECTURE_FIELDS"]

#: Fields a run folder's networks and data depend on: resuming under other values is refused.
#: ``frames``, evaluation and checkpoint spacing may change between calls.
ARCHITECTURE_FIELDS = (
    "hidden_dim", "mlp_cells", "num_envs", "frames_per_batch", "slice_len", "burn_in", "batch_size", "buffer_size",
    "learning_rate", "updates_per_frame", "learning_starts", "tau", "target_entropy_weight", "alpha_init",
    "reward_scale", "loss_function", "grad_clip", "seed",
)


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
    eval_every: int = 10_000
    eval_episodes: int = 100
    seed: int = 0
    device: str = "cpu"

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
        if self.loss_function not in ("smooth_l1", "l2", "l1"):
            raise ValueError(f"loss_function must be 'smooth_l1', 'l2' or 'l1', got {self.loss_function!r}")
        return self

    def batch_frames(self, max_episode_steps: int) -> int:
        """Transitions per collector batch: ``frames_per_batch``, or ``num_envs`` whole episodes."""
        return self.frames_per_batch if self.frames_per_batch is not None else self.num_envs * int(max_episode_steps)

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

    def architecture(self) -> dict:
        """The :data:`ARCHITECTURE_FIELDS` and their values."""
        return {name: getattr(self, name) for name in ARCHITECTURE_FIELDS}
