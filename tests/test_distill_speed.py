"""Faster distillation: the student warm-started from its teacher, early stopping on agreement."""
from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from torchrl_voila.envs import LearnedPOMDPModel
from torchrl_voila.modules import Denoiser, Generator, ode_sample
from torchrl_voila.objectives import DistillationLoss
from torchrl_voila.objectives.distillation import warm_start_from_teacher
from torchrl_voila.trainers.agreement import Plateau, TeacherAgreement
from torchrl_voila.trainers.checkpoint import load_checkpoint
from torchrl_voila.trainers.config import stage_config
from torchrl_voila.trainers.training import TrainingConfig, train_voila

TINY = TrainingConfig(
    diffusion_steps=60, distill_steps=400, likelihood_steps=2, batch_size=32, likelihood_batch_size=16,
    hidden_dim=16, num_layers=2, num_ode_steps=3, distill_noise_draws=1, checkpoint_every=7, log_every=5,
    likelihood_ensemble=1,
)
QUIET = dict(progress=False, verbose=False, logger="none")


def _teacher(hidden_dim=16, seed=0) -> Denoiser:
    torch.manual_seed(seed)
    teacher = Denoiser(2, 3, 4, hidden_dim=hidden_dim, num_layers=2, cond_fourier_features=4, fourier_scale=0.6)
    teacher.fit_normalization(torch.randn(100, 2) * 0.1 + 0.3, torch.randn(100, 3) * 2.0 - 1.0)
    with torch.no_grad():  # a time input that matters: the fold into the action bias must be right
        teacher.net.time_projection.weight.mul_(5.0)
    return teacher


# ---------------------------------------------------------------------------- warm start
def test_warm_start_makes_the_student_the_teachers_one_step_sampler():
    teacher = _teacher()
    student = Generator(2, 3, 4, hidden_dim=16, num_layers=2, cond_fourier_features=4, fourier_scale=0.6)
    cond, action, omega = torch.randn(64, 3) * 2.0 - 1.0, torch.randint(4, (64,)), torch.randn(64, 2)
    before = student(cond, action, omega)
    one_step = ode_sample(teacher, cond, action, omega, num_steps=1)
    assert not torch.allclose(before, one_step, atol=1e-2)
    assert warm_start_from_teacher(student, teacher) is student
    torch.testing.assert_close(student(cond, action, omega), one_step, atol=1e-5, rtol=1e-5)
    # what it copies: the trunk as it is, the teacher's normalisers; the output layer negated
    ours, theirs = student.net.state_dict(), teacher.net.state_dict()
    for key in ("input_projection.weight", "cond_projection.weight", "body.1.weight", "body.1.bias"):
        assert torch.equal(ours[key], theirs[key]), key
    assert torch.equal(ours["body.3.weight"], -theirs["body.3.weight"])
    assert not torch.equal(ours["action_embedding.weight"], theirs["action_embedding.weight"])  # + W_t emb(1)
    assert torch.equal(student.sample_normalizer.scale, teacher.sample_normalizer.scale)
    assert torch.equal(student.cond_normalizer.loc, teacher.cond_normalizer.loc)


def test_warm_start_refuses_a_student_of_another_width():
    teacher = _teacher()
    wide = Generator(2, 3, 4, hidden_dim=24, num_layers=2, cond_fourier_features=4, fourier_scale=0.6)
    with pytest.raises(ValueError, match=r"input_projection.weight.*distill_init='scratch'"):
        warm_start_from_teacher(wide, teacher)
    with pytest.raises(ValueError, match="generator_hidden_dim must be None or hidden_dim"):
        TrainingConfig(distill_init="teacher", generator_hidden_dim=256).validate()
    with pytest.raises(ValueError, match="distill_init must be"):
        TrainingConfig(distill_init="copy").validate()


def test_the_distill_stage_starts_from_the_teacher_when_asked(floor_data_dir, tmp_path):
    """One step at a negligible learning rate: the saved students are the warm-started teachers."""
    from torchrl_voila.trainers.config import build_networks

    config = dataclasses.replace(TINY, distill_steps=1, learning_rate=1e-12, lr_schedule="constant")
    for init in ("scratch", "teacher"):
        run = tmp_path / init
        summary = train_voila(floor_data_dir, run, config=dataclasses.replace(config, distill_init=init), **QUIET)
        assert summary["stages"]["distill"]["cpu_time_s"] > 0
        state = load_checkpoint(run / "checkpoints" / "distill.pt", kind="stage")
        assert state["provenance"]["config"].get("distill_init") == (None if init == "scratch" else "teacher")
        teachers = load_checkpoint(run / "checkpoints" / "diffusion.pt", kind="stage")["networks"]
        nets = {name: net for name, (net, _) in build_networks(2, 4, 9, config).items()}
        for kind in ("transition", "observation"):
            nets[f"{kind}_denoiser"].load_state_dict(teachers[f"{kind}_denoiser"])
            expected = warm_start_from_teacher(nets[f"{kind}_generator"], nets[f"{kind}_denoiser"]).state_dict()
            saved = state["networks"][f"{kind}_generator"]
            close = all(torch.allclose(saved[k], v, atol=1e-6) for k, v in expected.items())
            assert close is (init == "teacher"), (init, kind)


# ---------------------------------------------------------------------------- early stopping
def test_plateau_counts_checks_without_relative_improvement():
    plateau = Plateau(patience=3, min_improvement=0.05)
    decisions = [plateau.update(v) for v in (2.0, 1.0, 0.97, 0.96, 0.90, 0.89, 0.88, 0.88)]
    assert decisions == [False, False, False, False, False, False, False, True]
    assert plateau.best == 0.90 and plateau.stale == 3
    again = Plateau(patience=3, min_improvement=0.05)
    again.load_state_dict(plateau.state_dict())
    assert again.update(0.87) is True and again.update(0.5) is False
    with pytest.raises(ValueError, match="patience"):
        Plateau(patience=0, min_improvement=0.1)


def test_teacher_agreement_is_zero_for_the_teacher_itself_and_fixed():
    teacher = _teacher()
    student = warm_start_from_teacher(Generator(2, 3, 4, hidden_dim=16, num_layers=2, cond_fourier_features=4,
                                                fourier_scale=0.6), teacher)
    loss = DistillationLoss(student, teacher, num_ode_steps=1)
    from tensordict import TensorDict

    data = TensorDict({"cond": torch.randn(300, 3), "action": torch.randint(4, (300,))}, [300])
    check = TeacherAgreement(data, {"t": loss}, rows=128, generator=torch.Generator().manual_seed(3))
    assert check.batch.batch_size == torch.Size([128]) and check() < 1e-9  # a 1-step teacher: the student is it
    loss.num_ode_steps = 3
    check3 = TeacherAgreement(data, {"t": loss}, rows=128, generator=torch.Generator().manual_seed(3))
    assert check3() > 1e-6 and check3() == check3()
    assert torch.equal(check3.batch["noise"], check.batch["noise"])  # the same draws from the same stream


def test_distillation_stops_on_a_plateau_and_the_run_is_complete(floor_data_dir, tmp_path):
    # a threshold no check can meet after the first: it stops after exactly `patience` more checks
    config = dataclasses.replace(TINY, distill_patience=2, distill_check_every=10, distill_min_improvement=0.99)
    steps = []
    summary = train_voila(floor_data_dir, tmp_path / "a", config=config, on_step=lambda s, k, m: steps.append((s, k)), **QUIET)
    result = summary["stages"]["distill"]
    assert result["stopped_early_at"] == 30 and result["steps"] == 30
    assert max(k for s, k in steps if s == "distill") == 30
    state = load_checkpoint(tmp_path / "a" / "checkpoints" / "distill.pt", kind="stage")
    assert state["step"] == 30 and state["stopped_early"] is True and state["plateau"]["stale"] == 2
    checks = [(k, m["heldout_disagreement"]) for k, m in state["history"] if "heldout_disagreement" in m]
    assert [k for k, _ in checks] == [10, 20, 30] and all(math.isfinite(v) and v > 0 for _, v in checks)
    fields = state["provenance"]["config"]
    assert fields["distill_patience"] == 2 and fields["distill_min_improvement"] == 0.99
    assert summary["learned_model"] is not None
    LearnedPOMDPModel.load(summary["learned_model"])
    # resumed, the converged stage is not trained again
    again = []
    train_voila(floor_data_dir, tmp_path / "a", config=config, on_step=lambda s, k, m: again.append(s), **QUIET)
    assert again == []
    # deterministic: a second run stops at the same step with the same weights
    other = train_voila(floor_data_dir, tmp_path / "b", config=config, **QUIET)["stages"]["distill"]
    assert other["stopped_early_at"] == 30
    state_b = load_checkpoint(tmp_path / "b" / "checkpoints" / "distill.pt", kind="stage")
    for key, value in state["networks"]["transition_generator"].items():
        assert torch.equal(value, state_b["networks"]["transition_generator"][key]), key


def test_early_stopping_that_never_fires_changes_nothing(floor_data_dir, tmp_path):
    """The checks draw from their own stream: a run with them trains the same weights."""
    short = dataclasses.replace(TINY, distill_steps=25)
    plain = train_voila(floor_data_dir, tmp_path / "plain", config=short, **QUIET)
    checked = dataclasses.replace(short, distill_patience=100, distill_check_every=10)
    train_voila(floor_data_dir, tmp_path / "checked", config=checked, **QUIET)
    a = load_checkpoint(tmp_path / "plain" / "checkpoints" / "distill.pt", kind="stage")
    b = load_checkpoint(tmp_path / "checked" / "checkpoints" / "distill.pt", kind="stage")
    assert b["stopped_early"] is False and b["step"] == a["step"] == 25 and plain["learned_model"]
    for key, value in a["networks"]["observation_generator"].items():
        assert torch.equal(value, b["networks"]["observation_generator"][key]), key


def test_old_distillation_provenance_hash_is_unchanged():
    """The options' off values add nothing to the stage's fields, so older checkpoints stay valid."""
    fields, digest = stage_config(TrainingConfig(distill_init="scratch", distill_patience=0), "distill")
    assert not any(name.startswith(("distill_init", "distill_patience", "distill_check")) for name in fields)
    changed = stage_config(TrainingConfig(distill_init="teacher", distill_patience=0), "distill")
    assert changed[0]["distill_init"] == "teacher" and changed[1] != digest
    assert stage_config(TrainingConfig(distill_check_every=5), "distill")[1] == digest  # off: not recorded
