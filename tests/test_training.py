"""VOiLA training: stages, exact resume, damaged checkpoints, logs, the final model."""
from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from torchrl_voila.data import collect_transitions
from torchrl_voila.envs import LearnedPOMDPModel
from torchrl_voila.trainers.checkpoint import (
    CheckpointError,
    capture_rng_state,
    load_checkpoint,
    restore_rng_state,
    save_checkpoint,
)
from torchrl_voila.trainers.stages import learning_rate_at
from torchrl_voila.trainers.training import STAGE_NETWORKS, STAGES, TrainingConfig, train_voila

TINY = TrainingConfig(
    diffusion_steps=6, distill_steps=4, likelihood_steps=4, batch_size=32, likelihood_batch_size=16,
    hidden_dim=16, num_layers=2, num_ode_steps=3, distill_noise_draws=1, checkpoint_every=2, log_every=2,
)
QUIET = dict(progress=False, verbose=False, logger="csv")


class Interrupt(Exception):
    pass


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("data") / "floor"
    collect_transitions("floor_positioning", 384, folder, envs_per_worker=8, frames_per_batch=128,
                        progress=False, verbose=False)
    return folder


def _weights(run_dir) -> dict:
    out = {}
    for stage in STAGES:
        state = load_checkpoint(run_dir / "checkpoints" / f"{stage}.pt", kind="stage")
        for name in STAGE_NETWORKS[stage]:
            out.update({f"{name}.{k}": v for k, v in state["networks"][name].items()})
        out.update({f"{stage}.optimizer.{k}": v for k, v in _flat_optimizer(state["optimizer"]).items()})
    return out


def _flat_optimizer(state_dict) -> dict:
    return {f"{i}.{k}": v for i, entry in state_dict["state"].items() for k, v in entry.items()}


def _assert_same_weights(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key


def test_end_to_end_all_stages(data_dir, tmp_path):
    run = tmp_path / "run"
    steps = []
    summary = train_voila(data_dir, run, config=TINY, on_step=lambda s, k, m: steps.append((s, k)), **QUIET)
    assert steps == [(s, k) for s in STAGES for k in range(1, TINY.steps(s) + 1)]
    for stage in STAGES:
        result = summary["stages"][stage]
        assert result["steps"] == TINY.steps(stage) and result["steps_per_s"] > 0
        assert all(torch.isfinite(torch.tensor(v)) for v in result["metrics"].values())
    assert set(summary["stages"]["diffusion"]["metrics"]) == {"loss_diffusion_transition", "loss_diffusion_observation"}
    # the default likelihood is an ensemble of three, one contrastive loss each
    assert set(summary["stages"]["likelihood"]["metrics"]) == {
        f"{key}_likelihood{k}" for key in ("loss_likelihood", "likelihood_accuracy") for k in range(3)
    }
    assert json.loads((run / "training_summary.json").read_text()) == summary
    # metrics logged through TorchRL's CSV logger, one row per log_every steps
    rows = (run / "logs" / "scalars" / "diffusion" / "loss_diffusion_transition.csv").read_text().split()
    assert [int(r.split(",")[0]) for r in rows] == [2, 4, 6]
    # the final model is the distilled generators + likelihood, loadable for planning
    model = LearnedPOMDPModel.load(summary["learned_model"])
    distill = load_checkpoint(run / "checkpoints" / "distill.pt", kind="stage")
    for key, value in distill["networks"]["transition_generator"].items():
        assert torch.equal(model.transition_generator.state_dict()[key], value)
    td = model.initial_belief(16)
    td["action"] = torch.randint(9, (16,))
    assert torch.isfinite(model.step(td)["next", "observation"]).all()
    # f_T learned the step s' - s (the default): its denoiser standardised steps, not positions
    assert model.transition_residual is True
    denoiser = load_checkpoint(run / "checkpoints" / "diffusion.pt", kind="stage")["networks"]["transition_denoiser"]
    step_scale = {k: v for k, v in denoiser.items() if k.startswith("sample_normalizer") and "scale" in k}
    assert step_scale and all(float(v.max()) < 0.1 for v in step_scale.values())  # steps are <= 0.05; positions ~0.3-0.6
    # normalisation statistics were fitted on the data and travel with the model
    members = model.likelihood.members
    assert len(members) == 3 and not torch.equal(members[0].observation_normalizer.scale, torch.ones(4))
    assert not torch.equal(members[0].state_frequencies, members[1].state_frequencies)


def test_single_likelihood_and_ensemble_members_on_their_own_minibatches(data_dir, tmp_path, monkeypatch):
    from torchrl_voila.modules import LikelihoodModel
    from torchrl_voila.objectives import ContrastiveLikelihoodLoss

    single = train_voila(data_dir, tmp_path / "single", config=dataclasses.replace(TINY, likelihood_ensemble=1), **QUIET)
    assert set(single["stages"]["likelihood"]["metrics"]) == {"loss_likelihood", "likelihood_accuracy"}
    assert type(LearnedPOMDPModel.load(single["learned_model"]).likelihood) is LikelihoodModel
    # each member's loss gets its own whole clusters of one draw: disjoint anchors, full size
    seen = []
    forward = ContrastiveLikelihoodLoss.forward

    def spy(self, tensordict):
        seen.append((id(self.likelihood), tensordict["index"].clone()))
        return forward(self, tensordict)

    monkeypatch.setattr(ContrastiveLikelihoodLoss, "forward", spy)
    train_voila(data_dir, tmp_path / "ens", stage="likelihood", config=TINY, **QUIET)
    assert len(seen) == 3 * TINY.likelihood_steps and len({member for member, _ in seen[:3]}) == 3
    for k in range(0, len(seen), 3):
        parts = [index for _, index in seen[k:k + 3]]
        assert all(p.numel() == TINY.likelihood_batch_size for p in parts)
        anchors = [set(p[:: TINY.likelihood_cluster_size].tolist()) for p in parts]
        assert not (anchors[0] & anchors[1] or anchors[0] & anchors[2] or anchors[1] & anchors[2])


@pytest.mark.parametrize("stop_at", [("diffusion", 3), ("distill", 3), ("likelihood", 3)])
def test_resume_after_a_crash_reproduces_the_uninterrupted_run(data_dir, tmp_path, stop_at):
    train_voila(data_dir, tmp_path / "reference", config=TINY, **QUIET)

    def crash(stage, step, metrics):
        if (stage, step) == stop_at:
            raise Interrupt

    with pytest.raises(Interrupt):
        train_voila(data_dir, tmp_path / "resumed", config=TINY, on_step=crash, **QUIET)
    resumed_steps = []
    train_voila(data_dir, tmp_path / "resumed", config=TINY, on_step=lambda s, k, m: resumed_steps.append((s, k)),
                **QUIET)
    # the crashed stage restarts from its last checkpoint (every 2 steps), earlier stages are kept
    stage, step = stop_at
    assert resumed_steps[0] == (stage, step - step % TINY.checkpoint_every + 1)
    _assert_same_weights(_weights(tmp_path / "reference"), _weights(tmp_path / "resumed"))


def test_stages_run_one_by_one_equal_all(data_dir, tmp_path):
    train_voila(data_dir, tmp_path / "all", config=TINY, **QUIET)
    with pytest.raises(RuntimeError, match="needs a trained diffusion stage"):
        train_voila(data_dir, tmp_path / "split", stage="distill", config=TINY, **QUIET)
    summary = None
    for stage in ("likelihood", "diffusion", "distill"):
        summary = train_voila(data_dir, tmp_path / "split", stage=stage, config=TINY, **QUIET)
    assert summary["learned_model"] is not None
    _assert_same_weights(_weights(tmp_path / "all"), _weights(tmp_path / "split"))


def test_trained_stages_are_skipped_and_longer_runs_continue(data_dir, tmp_path):
    run = tmp_path / "run"
    train_voila(data_dir, run, config=TINY, **QUIET)
    calls = []
    train_voila(data_dir, run, config=TINY, on_step=lambda s, k, m: calls.append((s, k)), **QUIET)
    assert calls == []
    longer = dataclasses.replace(TINY, likelihood_steps=6)
    train_voila(data_dir, run, config=longer, on_step=lambda s, k, m: calls.append((s, k)), **QUIET)
    assert calls == [("likelihood", 5), ("likelihood", 6)]
    with pytest.raises(ValueError, match="hidden_dim=16, now hidden_dim=32"):
        train_voila(data_dir, run, config=dataclasses.replace(TINY, hidden_dim=32), **QUIET)
    # resume=False retrains the selected stage from scratch
    train_voila(data_dir, run, stage="likelihood", config=TINY, resume=False,
                on_step=lambda s, k, m: calls.append((s, k)), **QUIET)
    assert calls[-1] == ("likelihood", 4) and calls[2] == ("likelihood", 1)


def test_cosine_learning_rate_ends_every_stage_at_its_final_fraction(data_dir, tmp_path):
    run = tmp_path / "run"
    train_voila(data_dir, run, config=TINY, **QUIET)
    for stage in STAGES:
        state = load_checkpoint(run / "checkpoints" / f"{stage}.pt", kind="stage")
        steps = TINY.steps(stage)
        assert state["optimizer"]["param_groups"][0]["lr"] == pytest.approx(learning_rate_at(TINY, steps - 1, steps))
    assert learning_rate_at(TINY, 0, 10) == TINY.learning_rate
    assert learning_rate_at(TINY, 10, 10) == pytest.approx(TINY.learning_rate * TINY.lr_final_fraction)
    assert learning_rate_at(TINY, 5, 10) == pytest.approx(TINY.learning_rate * (1 + TINY.lr_final_fraction) / 2)
    assert learning_rate_at(dataclasses.replace(TINY, lr_schedule="constant"), 9, 10) == TINY.learning_rate
    with pytest.raises(ValueError, match="lr_schedule"):
        dataclasses.replace(TINY, lr_schedule="linear").validate()
    with pytest.raises(ValueError, match="lr_final_fraction"):
        dataclasses.replace(TINY, lr_final_fraction=1.5).validate()


@pytest.mark.parametrize("damage", ["truncate", "garbage"])
def test_damaged_checkpoint_gives_a_clear_error_naming_the_file(data_dir, tmp_path, damage):
    run = tmp_path / "run"
    with pytest.raises(Interrupt):
        train_voila(data_dir, run, config=TINY, on_step=_raise_at("diffusion", 3), **QUIET)
    path = run / "checkpoints" / "diffusion.pt"
    blob = path.read_bytes()
    path.write_bytes(blob[: len(blob) // 2] if damage == "truncate" else b"\x00garbage" * 10)
    with pytest.raises(CheckpointError, match=r"checkpoints/diffusion.pt is corrupt or truncated"):
        train_voila(data_dir, run, config=TINY, **QUIET)


def _raise_at(stage, step):
    def hook(s, k, m):
        if (s, k) == (stage, step):
            raise Interrupt

    return hook


def test_bad_arguments(data_dir, tmp_path):
    with pytest.raises(ValueError, match="stage must be"):
        train_voila(data_dir, tmp_path / "r", stage="everything", config=TINY, **QUIET)
    with pytest.raises(ValueError, match="likelihood_batch_size"):
        train_voila(data_dir, tmp_path / "r", config=dataclasses.replace(TINY, likelihood_batch_size=1), **QUIET)
    with pytest.raises(Exception, match="does not exist"):
        train_voila(tmp_path / "no-data", tmp_path / "r", config=TINY, **QUIET)


# ---------------------------------------------------------------------------- checkpoint helpers
def test_checkpoint_round_trip_kinds_and_rng(tmp_path):
    path = tmp_path / "c.pt"
    gen = torch.Generator().manual_seed(3)
    torch.manual_seed(5)
    state = capture_rng_state({"g": gen})
    expected = (torch.rand(3), torch.rand(3, generator=gen))
    save_checkpoint(path, {"rng": state, "w": torch.arange(4)}, kind="stage")
    assert not list(tmp_path.glob(".*tmp"))  # no temp file left behind
    loaded = load_checkpoint(path, kind="stage")
    restore_rng_state(loaded["rng"], {"g": gen})
    assert torch.equal(torch.rand(3), expected[0]) and torch.equal(torch.rand(3, generator=gen), expected[1])
    assert torch.equal(loaded["w"], torch.arange(4))
    with pytest.raises(CheckpointError, match="holds a 'stage', expected a 'learned_model'"):
        load_checkpoint(path, kind="learned_model")
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt", kind="stage")
    torch.save({"something": "else"}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="not a torchrl_voila checkpoint"):
        load_checkpoint(tmp_path / "foreign.pt", kind="stage")


def test_online_teacher_distillation_runs(data_dir, tmp_path):
    config = dataclasses.replace(TINY, distill_noise_draws=0)  # the ODE runs inside every step
    summary = train_voila(data_dir, tmp_path / "run", config=config, **QUIET)
    assert summary["stages"]["distill"]["steps"] == TINY.distill_steps
    assert all(torch.isfinite(torch.tensor(v)) for v in summary["stages"]["distill"]["metrics"].values())


# ---------------------------------------------------------------------------- command line
def test_voila_collect_train_eval_command_line(tmp_path, capsys):
    from torchrl_voila.cli.main import main

    data, run = tmp_path / "data", tmp_path / "run"
    assert main(["collect", "--problem", "floor_positioning", "--transitions", "256", "--out", str(data),
                 "--envs-per-worker", "8", "--frames-per-batch", "128", "--no-progress"]) == 0
    assert json.loads((data / "summary.json").read_text())["num_transitions"] == 256
    assert main(["train", "--data", str(data), "--out", str(run), "--steps", "2", "--hidden-dim", "16",
                 "--num-layers", "1", "--num-ode-steps", "2", "--batch-size", "16", "--likelihood-batch-size", "8",
                 "--distill-noise-draws", "1", "--logger", "csv", "--no-progress"]) == 0
    assert (run / "learned_model.pt").is_file()
    record = json.loads((run / "config.json").read_text())
    # the problem's exploration start is the data's, not the trained model's task
    assert record["problem_kwargs"] == {} and record["data_collection_kwargs"]["initial_x_range"] == [0.1, 1.9]
    assert LearnedPOMDPModel.load(run / "learned_model.pt").problem == {"name": "floor_positioning", "kwargs": {}}
    config = record["config"]
    assert (config["diffusion_steps"], config["likelihood_steps"], config["hidden_dim"]) == (2, 2, 16)
    capsys.readouterr()
    code = main(["eval", "--run", str(run), "--episodes", "1", "--budget", "0.01", "--num-particles", "64",
                 "--num-simulations", "64", "--no-progress"])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert "success" in out and (run / "eval_floor_positioning_0.01s.json").is_file()
    written = json.loads((run / "eval_floor_positioning_0.01s.json").read_text())
    assert (written["rejuvenation_scale"], written["likelihood_exponent"]) == (0.03, 0.3)  # the model's own
    assert (written["observation_check"], written["observation_check_penalty"]) == (0.0, 10.0)
    # FloorPositioning's moves are exact: training recorded temperature 0 with the model, no eval flag
    assert written["transition_temperature"] == 0.0
    assert written["complete"] and [e["seed"] for e in written["episodes"]] == [0]
    # --resume keeps the episode on file and plays only the missing seed
    eval_args = ["eval", "--run", str(run), "--budget", "0.01", "--num-particles", "64",
                 "--num-simulations", "64", "--no-progress", "--resume"]
    capsys.readouterr()
    assert main(eval_args + ["--episodes", "2"]) == 0
    assert "resuming: 1 of 2 episodes" in capsys.readouterr().out
    resumed = json.loads((run / "eval_floor_positioning_0.01s.json").read_text())
    assert [e["seed"] for e in resumed["episodes"]] == [0, 1] and resumed["complete"]
    assert resumed["episodes"][0] == written["episodes"][0]
    # ... but not from a file written with other settings
    assert main(eval_args + ["--episodes", "2", "--likelihood-exponent", "0.5"]) == 2
    assert "likelihood_exponent differ" in capsys.readouterr().err
    # the wall-leak benchmark reads the run folder, teacher included
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "floor_wall_leaks.py"
    spec = importlib.util.spec_from_file_location("floor_wall_leaks", path)
    leaks = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(leaks)
    assert leaks.main(["--run", str(run), "--pushes", "20", "--ode-steps", "2", "--temperatures", "0",
                       "--json", str(tmp_path / "leaks.json")]) == 0
    rows = json.loads((tmp_path / "leaks.json").read_text())["rows"]
    assert len(rows) == len(leaks.PUSHES) and all(set(r["teacher"]) == {"0"} for r in rows)
    for r in rows:  # shares of the pushes the true model blocks: whole counts of the 20, some in every region
        blocked = r["blocked_by_the_true_model"] * 20
        assert blocked == pytest.approx(round(blocked)) and round(blocked) > 0
        crossed = r["teacher"]["0"]["crossed"] * round(blocked)
        assert crossed == pytest.approx(round(crossed))
    assert main(["eval", "--run", str(tmp_path / "nowhere")]) == 2
    for flag, bad in (("--likelihood-exponent", "0"), ("--likelihood-exponent", "1.5"), ("--rejuvenation-scale", "-1"),
                      ("--observation-check", "-1"), ("--observation-check-penalty", "-2"),
                      ("--transition-temperature", "2")):
        capsys.readouterr()
        assert main(["eval", "--run", str(run), flag, bad]) == 2
        assert flag.lstrip("-").replace("-", "_") in capsys.readouterr().err


def test_generators_can_have_their_own_width():
    from torchrl_voila.trainers.config import build_networks

    plain = build_networks(2, 4, 9, TINY)
    own = build_networks(2, 4, 9, dataclasses.replace(TINY, generator_hidden_dim=24))
    for name in ("transition_generator", "observation_generator"):
        net, kwargs = own[name]
        assert kwargs["hidden_dim"] == 24 and any(p.shape[0] == 24 for p in net.parameters())
        assert plain[name][1]["hidden_dim"] == TINY.hidden_dim
        assert dict(kwargs, hidden_dim=TINY.hidden_dim) == plain[name][1]
    for name in ("transition_denoiser", "observation_denoiser", "likelihood"):  # the teachers and l keep theirs
        assert own[name][1] == plain[name][1]
    with pytest.raises(ValueError, match="generator_hidden_dim"):
        dataclasses.replace(TINY, generator_hidden_dim=0).validate()


# ---------------------------------------------------------------------------- provenance, NaN guard, loggers
def _steps(calls):
    return lambda s, k, m: calls.append((s, k))


def test_provenance_differences_name_an_option_recorded_before_and_unset_now():
    from torchrl_voila.trainers.training import _differences

    data = {"checksum": "c" * 64, "num_transitions": 10}
    before = {"data": data, "config_hash": "a" * 64, "upstream": {},
              "config": {"likelihood_steps": 5, "likelihood_state_keys": ["position"]}}
    now = {"data": data, "config_hash": "b" * 64, "upstream": {}, "config": {"likelihood_steps": 5}}
    assert _differences(before, now) == ["likelihood_state_keys=['position'], now likelihood_state_keys='<absent>'"]
    assert _differences(before, dict(before)) == []
    # a hash change the recorded fields do not explain is still a difference
    assert _differences(dict(before, config=now["config"]), now) == ["the configuration aaaaaaaaaaaa..., now bbbbbbbbbbbb..."]


def test_a_stage_reused_under_another_config_is_an_error_or_retrained_with_force(data_dir, tmp_path):
    run = tmp_path / "run"
    train_voila(data_dir, run, config=TINY, **QUIET)
    plain = dataclasses.replace(TINY, transition_residual=False)
    # the case: only the likelihood is retrained, but the other stages would be reused as they are
    with pytest.raises(ValueError, match=r"diffusion checkpoint .* was trained with transition_residual=True, "
                                         r"now transition_residual=False.*--force"):
        train_voila(data_dir, run, stage="likelihood", config=plain, resume=False, **QUIET)
    calls = []
    train_voila(data_dir, run, config=plain, force=True, on_step=_steps(calls), **QUIET)
    assert {s for s, _ in calls} == {"diffusion", "distill"}  # the likelihood does not depend on the field
    assert calls[0] == ("diffusion", 1) and ("distill", 1) in calls
    assert LearnedPOMDPModel.load(run / "learned_model.pt").transition_residual is False
    for stage in ("diffusion", "distill"):
        state = load_checkpoint(run / "checkpoints" / f"{stage}.pt", kind="stage")
        assert state["provenance"]["config"]["transition_residual"] is False


def test_retraining_the_teacher_invalidates_its_distillation(data_dir, tmp_path):
    run = tmp_path / "run"
    train_voila(data_dir, run, config=TINY, **QUIET)
    old_teacher = load_checkpoint(run / "checkpoints" / "diffusion.pt", kind="stage")
    train_voila(data_dir, run, stage="diffusion", config=dataclasses.replace(TINY, seed=1), resume=False, force=True,
                **QUIET)
    assert not (run / "checkpoints" / "distill.pt").exists()  # made from the old teacher: removed
    calls = []
    summary = train_voila(data_dir, run, config=dataclasses.replace(TINY, seed=1), force=True, on_step=_steps(calls),
                          **QUIET)
    assert [k for s, k in calls if s == "distill"] == list(range(1, TINY.distill_steps + 1))
    distill = load_checkpoint(run / "checkpoints" / "distill.pt", kind="stage")
    teacher = load_checkpoint(run / "checkpoints" / "diffusion.pt", kind="stage")
    from torchrl_voila.io import state_checksum

    assert distill["provenance"]["upstream"]["diffusion"] == state_checksum(teacher["networks"])
    assert state_checksum(teacher["networks"]) != state_checksum(old_teacher["networks"])
    assert summary["learned_model"] is not None


def test_more_steps_continue_the_teacher_and_redo_the_distillation(data_dir, tmp_path):
    run = tmp_path / "run"
    train_voila(data_dir, run, config=TINY, **QUIET)
    longer = dataclasses.replace(TINY, diffusion_steps=8, distill_steps=6, likelihood_steps=6)
    calls = []
    summary = train_voila(data_dir, run, config=longer, on_step=_steps(calls), **QUIET)  # `voila train --steps`
    assert [k for s, k in calls if s == "diffusion"] == [7, 8]
    assert [k for s, k in calls if s == "distill"] == list(range(1, 7))  # its teacher changed: from scratch
    assert [k for s, k in calls if s == "likelihood"] == [5, 6]
    assert summary["learned_model"] is not None


def test_a_changed_data_set_is_named(tmp_path):
    data = tmp_path / "data"
    collect_transitions("floor_positioning", 256, data, envs_per_worker=8, frames_per_batch=128, progress=False,
                        verbose=False)
    config = dataclasses.replace(TINY, distill_steps=0, likelihood_steps=0)
    train_voila(data, tmp_path / "run", config=config, **QUIET)
    collect_transitions("floor_positioning", 384, data, envs_per_worker=8, frames_per_batch=128, progress=False,
                        verbose=False)
    with pytest.raises(ValueError, match=r"the data set .* \(256 transitions\), now .* \(384 transitions\)"):
        train_voila(data, tmp_path / "run", config=config, **QUIET)


def test_a_non_finite_loss_stops_training_and_nothing_non_finite_is_written(data_dir, tmp_path):
    from torchrl_voila.trainers.training import TrainingDivergedError

    run = tmp_path / "run"
    wild = dataclasses.replace(TINY, learning_rate=1e6, grad_clip=None, diffusion_steps=20)
    with pytest.raises(TrainingDivergedError, match=r"training stage 'diffusion' diverged at step \d+: the loss is "
                                                    r"(nan|inf).*Lower learning_rate \(now 1e\+06\)"):
        train_voila(data_dir, run, config=wild, **QUIET)
    assert not (run / "learned_model.pt").exists()
    path = run / "checkpoints" / "diffusion.pt"
    if path.exists():  # a checkpoint from before the divergence holds finite weights only
        state = load_checkpoint(path, kind="stage")
        assert all(torch.isfinite(v).all() for net in state["networks"].values() for v in net.values()
                   if v.is_floating_point())


def test_a_constant_likelihood_is_detected():
    from torchrl_voila.modules import LikelihoodModel
    from torchrl_voila.trainers.stages import likelihood_spread

    from tensordict import TensorDict

    torch.manual_seed(0)
    data = TensorDict({"next_state": torch.rand(64, 2), "action": torch.randint(9, (64,)),
                       "observation": torch.rand(64, 4)}, [64])
    net = LikelihoodModel(2, 9, 4, hidden_dim=8, num_layers=1)
    assert likelihood_spread(net, data) > 1e-3
    with torch.no_grad():
        for p in net.parameters():
            p.zero_()
    assert likelihood_spread(net, data) < 1e-6


def test_loggers_curves_and_one_trainer_per_run(data_dir, tmp_path):
    import fcntl
    import os

    from torchrl.record.loggers import Logger

    class Recorder(Logger):
        def __init__(self):
            super().__init__(exp_name="recorder", log_dir=str(tmp_path))
            self.rows = []

        def _create_experiment(self):
            return None

        def log_scalar(self, name, value, step=None):
            self.rows.append((name, step))

        def log_video(self, *args, **kwargs):
            pass

        def log_hparams(self, *args, **kwargs):
            pass

        def __repr__(self):
            return "Recorder()"

        def log_histogram(self, *args, **kwargs):
            pass

    recorder = Recorder()
    summary = train_voila(data_dir, tmp_path / "run", config=TINY, progress=False, verbose=False, logger=recorder)
    assert ("diffusion/loss_diffusion_transition", 2) in recorder.rows
    assert ("likelihood/loss_likelihood_likelihood0", 4) in recorder.rows
    png = tmp_path / "run" / "training_curves.png"
    assert summary["training_curves"] == str(png) and png.read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(ValueError, match="logger must be a torchrl Logger"):
        train_voila(data_dir, tmp_path / "run2", config=TINY, progress=False, verbose=False, logger="excel")
    fd = os.open(tmp_path / "run" / ".lock", os.O_RDWR)
    fcntl.flock(fd, fcntl.LOCK_EX)
    try:
        with pytest.raises(RuntimeError, match="another process is writing the training run"):
            train_voila(data_dir, tmp_path / "run", config=TINY, **QUIET)
    finally:
        os.close(fd)


def test_stage_checkpoints_are_sealed(data_dir, tmp_path):
    run = tmp_path / "run"
    train_voila(data_dir, run, config=dataclasses.replace(TINY, distill_steps=0, likelihood_steps=0), **QUIET)
    path = run / "checkpoints" / "diffusion.pt"
    payload = torch.load(path, weights_only=True)
    assert len(payload["checksum"]) == 64
    next(iter(payload["state"]["networks"]["transition_denoiser"].values())).view(-1)[0] += 1.0
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match="diffusion.pt is damaged"):
        train_voila(data_dir, run, config=TINY, **QUIET)
