"""Early stopping of distillation on the students' agreement with their teachers.

:class:`TeacherAgreement` measures how far the distilled generators are from their diffusion
teachers on a fixed held-out set: data rows, each with a noise draw of its own that the
training set never holds, and the teacher's ODE sample for it. The figure is the
distillation loss itself (the mean squared error in the teacher's standardised units), summed
over the generators, on those draws. :class:`Plateau` turns a series of such checks into a
decision to stop: ``patience`` checks in a row that did not lower the best one by a relative
``min_improvement``.
"""
from __future__ import annotations

import math

import torch
from tensordict import TensorDict

__all__ = ["Plateau", "TeacherAgreement"]


class Plateau:
    """Stop once ``patience`` values in a row fail to beat the best by a relative ``min_improvement``.

    Examples:
        >>> plateau = Plateau(patience=2, min_improvement=0.1)
        >>> [plateau.update(v) for v in (1.0, 0.5, 0.48, 0.47, 0.2)]
        [False, False, False, True, False]
        >>> plateau.best, plateau.stale
        (0.2, 0)
    """

    def __init__(self, patience: int, min_improvement: float) -> None:
        if int(patience) != patience or patience < 1:
            raise ValueError(f"Plateau: patience must be an integer >= 1, got {patience}")
        if not min_improvement >= 0:
            raise ValueError(f"Plateau: min_improvement must be >= 0, got {min_improvement}")
        self.patience, self.min_improvement = int(patience), float(min_improvement)
        self.best, self.stale = math.inf, 0

    def update(self, value: float) -> bool:
        """Record one check's ``value``; ``True`` when the last ``patience`` checks did not improve."""
        if value < self.best * (1.0 - self.min_improvement) or self.best == math.inf:
            self.best, self.stale = float(value), 0
        else:
            self.stale += 1
        return self.stale >= self.patience

    def state_dict(self) -> dict:
        return {"best": self.best, "stale": self.stale}

    def load_state_dict(self, state: dict) -> None:
        self.best, self.stale = float(state["best"]), int(state["stale"])


class TeacherAgreement:
    """Held-out disagreement of distilled generators with their teachers.

    Args:
        data: the stage's encoded data (anything indexable by a row tensor into a TensorDict
            with the losses' ``cond`` and ``action`` entries, e.g. a
            :class:`~torchrl_voila.trainers.learning_set.LearningSet`).
        losses: ``{name: DistillationLoss}``; each one's student, teacher and keys.
        rows: how many data rows (drawn without replacement; all when the data has fewer).
        generator: the stream of the row choice and the noise draws (its own: the training
            set's noise comes from another).

    Calling it returns the summed held-out loss of the students as they are now (no grad).

    Examples:
        >>> from torchrl_voila.modules import Denoiser, Generator
        >>> from torchrl_voila.objectives import DistillationLoss
        >>> loss = DistillationLoss(Generator(1, 2, 3, hidden_dim=8), Denoiser(1, 2, 3, hidden_dim=8), num_ode_steps=2)
        >>> data = TensorDict({"cond": torch.randn(50, 2), "action": torch.randint(3, (50,))}, [50])
        >>> check = TeacherAgreement(data, {"t": loss}, rows=16, generator=torch.Generator().manual_seed(0))
        >>> check() > 0 and check() == check()
        True
    """

    def __init__(self, data, losses: dict, rows: int, generator: torch.Generator) -> None:
        self.losses = losses
        count = min(int(rows), len(data))
        order = torch.randperm(len(data), generator=torch.Generator().manual_seed(int(generator.initial_seed())))
        batch = data[order[:count]]
        saved = {name: loss.rng for name, loss in losses.items()}
        try:
            for loss in losses.values():
                loss.rng = generator
                keys = loss.tensor_keys
                batch = batch.exclude(keys.noise, keys.teacher_sample)
                batch = loss.precompute_teacher(batch)  # draws the check's own noise, then the teacher's ODE
        finally:
            for name, loss in losses.items():
                loss.rng = saved[name]
        self.batch: TensorDict = batch

    @torch.no_grad()
    def __call__(self) -> float:
        return float(sum(loss(self.batch)[loss.loss_key] for loss in self.losses.values()))
