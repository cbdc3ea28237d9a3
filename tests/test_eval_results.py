"""`voila eval`'s results file: the model's checksum recorded, nothing overwritten or shrunk silently."""
from __future__ import annotations

import json

import pytest
import torch

from torchrl_voila.cli.main import main
from torchrl_voila.envs import LearnedPOMDPModel
from torchrl_voila.envs.problems.floor_positioning import FloorPositioning
from torchrl_voila.modules import Generator, LikelihoodModel

TINY = dict(hidden_dim=8, num_layers=1)
KWARGS = {
    "transition_generator": dict(sample_dim=2, cond_dim=2, num_actions=9, **TINY),
    "observation_generator": dict(sample_dim=4, cond_dim=2, num_actions=9, **TINY),
    "likelihood": dict(state_dim=2, num_actions=9, obs_dim=4, **TINY),
}


def _save_model(path, seed: int) -> str:
    torch.manual_seed(seed)
    model = LearnedPOMDPModel(
        FloorPositioning(seed=0), Generator(**KWARGS["transition_generator"]),
        Generator(**KWARGS["observation_generator"]), LikelihoodModel(**KWARGS["likelihood"]),
        network_kwargs=KWARGS, problem={"name": "floor_positioning", "kwargs": {"max_episode_steps": 3}},
    )
    return model.save(path)


def _eval(model, out, *extra):
    return main(["eval", "--run", str(model), "--budget", "0.005", "--num-particles", "16", "--num-simulations", "16",
                 "--no-progress", "--out", str(out), *extra])


def test_results_are_never_overwritten_shrunk_or_mixed_silently(tmp_path, capsys):
    model, out = tmp_path / "learned_model.pt", tmp_path / "results.json"
    checksum = _save_model(model, seed=0)
    assert _eval(model, out, "--episodes", "2") == 0
    first = json.loads(out.read_text())
    assert first["model_checksum"] == checksum == LearnedPOMDPModel.load(model).checksum
    assert [e["seed"] for e in first["episodes"]] == [0, 1]
    before = out.read_text()
    capsys.readouterr()
    # a second run onto the same file without --resume
    assert _eval(model, out, "--episodes", "2") == 2
    assert "already holds results; pass --resume" in capsys.readouterr().err
    # --resume with fewer episodes would rewrite the file with one
    assert _eval(model, out, "--episodes", "1", "--resume") == 2
    assert "outside seeds 0..0 (seeds [1])" in capsys.readouterr().err
    assert out.read_text() == before
    # a different model retrained at the same path
    _save_model(model, seed=1)
    assert _eval(model, out, "--episodes", "3", "--resume") == 2
    assert "model_checksum differ" in capsys.readouterr().err
    assert out.read_text() == before
    # --force says so explicitly
    assert _eval(model, out, "--episodes", "1", "--force") == 0
    forced = json.loads(out.read_text())
    assert [e["seed"] for e in forced["episodes"]] == [0] and forced["model_checksum"] != checksum


def test_a_foreign_file_at_out_is_not_overwritten(tmp_path, capsys):
    model, out = tmp_path / "learned_model.pt", tmp_path / "notes.json"
    _save_model(model, seed=0)
    out.write_text("my notes")
    assert _eval(model, out, "--episodes", "1") == 2
    assert out.read_text() == "my notes"
    capsys.readouterr()
