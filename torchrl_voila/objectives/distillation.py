"""Distillation of the diffusion ODE sampler into a one-pass generator (paper section III-B-2).

The teacher maps a noise ``omega`` deterministically to ``ode_sample(denoiser, cond, a, omega)``;
the student :class:`~torchrl_voila.modules.Generator` regresses on it from the same ``omega``,
``E ||f(cond, a, omega) - ode_sample(cond, a, omega)||^2`` (in the standardised units of the
generator's ``sample_normalizer``, so every feature counts alike).

:func:`warm_start_from_teacher` starts the student as its teacher's one-step ODE sampler
instead of from random weights (the two networks have the same trunk), so distillation
refines a sampler that is already close rather than learning one from nothing.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from tqdm.auto import tqdm

from torchrl_voila.envs.validation import POMDPInputError
from torchrl_voila.modules.diffusion import NoiseSchedule, ode_sample
from torchrl_voila.modules.features import sinusoidal_embedding
from torchrl_voila.modules.networks import Denoiser, Generator, _check_features, draw_normal
from torchrl_voila.objectives._base import _VOiLALoss

__all__ = ["DistillationLoss", "warm_start_from_teacher"]


class DistillationLoss(_VOiLALoss):
    """MSE between the student generator and the teacher ODE sampler on shared noise.

    Args:
        generator: the student :class:`~torchrl_voila.modules.Generator` (the one to optimise:
            pass ``generator.parameters()`` to the optimiser; the teacher runs without grad).
        denoiser: the trained teacher :class:`~torchrl_voila.modules.Denoiser`.
        num_ode_steps: steps of the teacher's ODE sampler.
        schedule: the noise schedule (default cosine).
        noise_generator: the ``torch.Generator`` for ``omega`` (default: the global RNG).
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"`` over the batch.

    Reads ``cond``, ``action`` and, when present, ``noise`` (``omega``) and ``teacher_sample``
    (a teacher output precomputed from that noise, e.g. by :meth:`precompute_teacher`: the
    expensive ODE is then skipped); writes ``"loss_distillation"``.

    Examples:
        >>> from torchrl_voila.modules import Denoiser, Generator
        >>> teacher, student = Denoiser(1, 2, 3, hidden_dim=8), Generator(1, 2, 3, hidden_dim=8)
        >>> loss = DistillationLoss(student, teacher, num_ode_steps=4)
        >>> td = TensorDict({"cond": torch.randn(5, 2), "action": torch.zeros(5, dtype=torch.long)}, [5])
        >>> td = loss.precompute_teacher(td)  # writes "noise" and "teacher_sample"
        >>> loss(td)["loss_distillation"].requires_grad
        True
    """

    @dataclass
    class _AcceptedKeys:
        """Input entries.

        Attributes:
            cond: the conditioning vector. Default ``"cond"``.
            action: the action ids. Default ``"action"``.
            noise: optional ``omega`` ``[*B, D]``; drawn when absent. Default ``"noise"``.
            teacher_sample: optional precomputed teacher output for ``noise``. Default
                ``"teacher_sample"``.
        """

        cond: NestedKey = "cond"
        action: NestedKey = "action"
        noise: NestedKey = "noise"
        teacher_sample: NestedKey = "teacher_sample"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    loss_key = "loss_distillation"
    optional_keys = ("noise", "teacher_sample")

    def __init__(
        self,
        generator: Generator,
        denoiser: Denoiser,
        num_ode_steps: int = 32,
        *,
        schedule: NoiseSchedule | None = None,
        noise_generator: torch.Generator | None = None,
        reduction: str = "mean",
    ) -> None:
        super().__init__(reduction=reduction)
        if generator.sample_dim != denoiser.sample_dim or generator.cond_dim != denoiser.cond_dim:
            raise ValueError(
                f"DistillationLoss: generator (sample_dim={generator.sample_dim}, cond_dim={generator.cond_dim}) "
                f"and denoiser (sample_dim={denoiser.sample_dim}, cond_dim={denoiser.cond_dim}) must match"
            )
        if int(num_ode_steps) != num_ode_steps or num_ode_steps < 1:
            raise ValueError(f"DistillationLoss: num_ode_steps must be an integer >= 1, got {num_ode_steps}")
        self.generator = generator
        self.denoiser = denoiser
        self.num_ode_steps = int(num_ode_steps)
        self.schedule = NoiseSchedule() if schedule is None else schedule
        self.rng = noise_generator

    def _draw_noise(self, batch: torch.Size) -> torch.Tensor:
        like = self.generator.net.action_embedding.weight
        return draw_normal(tuple(batch) + (self.generator.sample_dim,), self.rng, like)

    def teacher(self, cond, action, noise) -> torch.Tensor:
        """The teacher's sample for ``omega = noise`` (no grad)."""
        return ode_sample(
            self.denoiser, cond, action, noise, num_steps=self.num_ode_steps, schedule=self.schedule
        )

    @torch.no_grad()
    def precompute_teacher(
        self, tensordict: TensorDictBase, *, chunk_size: int = 8192, progress: bool = False
    ) -> TensorDictBase:
        """Write ``noise`` (if absent) and ``teacher_sample`` into a 1-D ``tensordict``, in chunks.

        Returns the same tensordict, so a fixed distillation set is built once, e.g. over a
        replay buffer's storage, and the training loop never runs the ODE.
        """
        if tensordict.batch_dims != 1:
            raise POMDPInputError(
                f"DistillationLoss.precompute_teacher: needs a 1-D tensordict, got batch {tuple(tensordict.batch_size)}"
            )
        cond = self._read(tensordict, "cond")
        action = self._read(tensordict, "action")
        batch = self.denoiser.check_inputs(cond, action)
        noise = tensordict.get(self.tensor_keys.noise, None)
        if noise is None:
            noise = self._draw_noise(batch)
            tensordict.set(self.tensor_keys.noise, noise)
        _check_features(type(self).__name__, "noise", noise, batch, self.generator.sample_dim)
        chunks = []
        starts = range(0, batch[0], int(chunk_size))
        for start in tqdm(starts, desc="teacher ODE samples", disable=not progress):
            stop = start + int(chunk_size)
            chunk_cond = cond[start:stop] if self.denoiser.cond_dim else cond
            chunks.append(self.teacher(chunk_cond, action[start:stop], noise[start:stop]))
        tensordict.set(self.tensor_keys.teacher_sample, torch.cat(chunks) if chunks else noise.clone())
        return tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        cond = self._read(tensordict, "cond")
        action = self._read(tensordict, "action")
        noise = self._read(tensordict, "noise")
        teacher = self._read(tensordict, "teacher_sample")
        batch = self.denoiser.check_inputs(cond, action)
        if teacher is not None and noise is None:
            raise POMDPInputError(
                f"DistillationLoss: a precomputed teacher sample ({self.tensor_keys.teacher_sample!r}) needs "
                f"the noise that produced it under {self.tensor_keys.noise!r}"
            )
        if noise is None:
            noise = self._draw_noise(batch)
        if teacher is None:
            teacher = self.teacher(cond, action, noise)
        else:
            _check_features(type(self).__name__, "teacher_sample", teacher, batch, self.generator.sample_dim)
        student = self.generator(cond, action, noise)
        normalizer = self.generator.sample_normalizer
        error = normalizer.normalize(student) - normalizer.normalize(teacher.detach())
        loss = self._reduce_loss(error.pow(2).mean(-1), tensordict)
        return TensorDict({self.loss_key: loss}, batch_size=[])


@torch.no_grad()
def warm_start_from_teacher(generator: Generator, denoiser: Denoiser, *,
                            schedule: NoiseSchedule | None = None) -> Generator:
    """Set ``generator``'s weights so that it computes ``denoiser``'s one-step ODE sampler.

    The first DDIM step from pure noise (``t = 1``, ``x_1 = omega``) predicts
    ``x0_hat = alpha_1 omega - sigma_1 v_hat(omega, 1, cond, a)``; with the cosine schedule
    ``alpha_1 = 0`` (to float precision) and ``sigma_1 = 1``, so ``x0_hat = -v_hat(omega, 1, ...)``.
    Both networks are a :class:`~torchrl_voila.modules.trunk.ConditionalMLP` with the same
    layers except the teacher's time input, so the student takes the teacher's weights, the
    constant ``W_t emb(1)`` folded into its per-action bias (the action embedding), and its
    output layer scaled by ``-sigma_1``; the normalisers and the condition's Fourier
    frequencies are copied too. Afterwards ``generator(cond, a, omega)`` equals
    ``ode_sample(denoiser, cond, a, omega, num_steps=1)``: for a deterministic transition that
    is already the teacher's estimate of ``E[s' | s, a]``.

    Raises:
        ValueError: the two networks' layers differ in shape (e.g. a ``generator_hidden_dim``
            other than the teacher's width), naming the first that differs.

    Examples:
        >>> teacher, student = Denoiser(2, 3, 4, hidden_dim=16), Generator(2, 3, 4, hidden_dim=16)
        >>> cond, action, omega = torch.randn(5, 3), torch.randint(4, (5,)), torch.randn(5, 2)
        >>> _ = warm_start_from_teacher(student, teacher)
        >>> one_step = ode_sample(teacher, cond, action, omega, num_steps=1)
        >>> torch.allclose(student(cond, action, omega), one_step, atol=1e-5)
        True
    """
    schedule = NoiseSchedule() if schedule is None else schedule
    student, teacher = generator.net, denoiser.net
    weights = {k: v for k, v in teacher.state_dict().items() if not k.startswith("time_projection.")}
    shapes = [{k: tuple(v.shape) for k, v in state.items()} for state in (student.state_dict(), weights)]
    frequencies = [getattr(net, "cond_frequencies", None) for net in (generator, denoiser)]
    shapes += [[None if f is None else tuple(f.shape) for f in frequencies]]
    if shapes[0] != shapes[1] or shapes[2][0] != shapes[2][1]:
        differ = sorted(k for k in shapes[0].keys() | shapes[1].keys() if shapes[0].get(k) != shapes[1].get(k))
        differ += ["cond_frequencies"] if shapes[2][0] != shapes[2][1] else []
        raise ValueError(
            f"warm_start_from_teacher: the student's and the teacher's {', '.join(differ)} differ in shape; a warm "
            "start needs the teacher's layers (the same hidden_dim, num_layers and condition features: "
            "generator_hidden_dim None), or start from scratch (TrainingConfig(distill_init='scratch'))"
        )
    student.load_state_dict(weights)
    if frequencies[0] is not None:
        frequencies[0].copy_(frequencies[1])
    like = teacher.action_embedding.weight
    if teacher.time_projection is not None:  # W_t emb(1) is the same for every input: a per-action bias
        one = torch.ones((), dtype=like.dtype, device=like.device)
        student.action_embedding.weight.add_(teacher.time_projection(sinusoidal_embedding(one, teacher.time_embedding_dim)))
    sigma = float(schedule.sigma(torch.ones((), dtype=like.dtype)))
    student.body[-1].weight.mul_(-sigma)
    student.body[-1].bias.mul_(-sigma)
    return generator.copy_normalization(denoiser)
