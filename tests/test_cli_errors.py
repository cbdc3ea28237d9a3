"""Every ``voila`` error is one line on stderr with exit status 2, naming the flag; a failed
command leaves no empty folder; ``--debug`` shows the traceback (issue 15, "Inputs").

Before: most of these were tracebacks, ``bench`` printed its errors to stdout, ``nan`` reached
a constructor as a string, ``--steps 0`` reported "not every stage is trained", and
``eval --out`` on an unwritable path failed only after the first episode.
"""
from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from torchrl_voila.cli.args import parse_key_values
from torchrl_voila.cli.main import main


def _one_error_line(capsys, command: str) -> str:
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith(f"voila {command}: ")
    assert "Traceback" not in captured.err and "Traceback" not in captured.out
    return lines[0]


@pytest.mark.parametrize(
    "argv, message",
    [
        (["bench", "--problem", "tiger", "--planner", "pomcp", "--planner-kwargs", "foo=1"],
         "--planner-kwargs foo=1: pomcp: "),
        (["bench", "--problem", "mars", "--planner", "random", "--problem-kwargs", "m=abc"],
         "--problem-kwargs: MARS: m must be an integer"),
        (["bench", "--problem", "tiger", "--planner", "random", "--problem-kwargs", "discount=nan"],
         "--problem-kwargs: Tiger: discount must be a finite number in (0, 1], got nan"),
        (["bench", "--problem", "tiger", "--planner", "random", "--budget", "inf"], "--budget must be positive seconds"),
        (["bench", "--problem", "tiger", "--planner", "random", "--budget", "1e9"], "MAX_TIME_BUDGET = 60"),
        (["bench", "--problem", "tiger", "--planner", "random", "--episodes", "0"], "--episodes must be >= 1"),
        (["bench", "--budget", "soon"], "argument --budget: invalid float value: 'soon'"),
        (["demo", "--problem", "tiger", "--budget", "inf"], "--budget must be positive seconds"),
        (["collect", "--problem", "tiger", "--problem-arg", "foo"], "--problem-arg expects KEY=VALUE items, got 'foo'"),
        (["collect", "--problem", "tiger", "--problem-arg", "foo=1"], "--problem-arg foo=1: "),
        (["collect", "--problem", "tiger", "--problem-arg", "discount=nan"], "--problem-arg: Tiger: discount"),
        (["collect", "--problem", "tiger", "--transitions", "0"], "--transitions must be >= 1"),
    ],
)
def test_bad_arguments_are_one_named_line_and_create_nothing(tmp_path, capsys, argv, message):
    out = tmp_path / "new" / "out"
    assert main([*argv, "--out", str(out)] if argv[0] != "demo" else argv) == 2
    assert message in _one_error_line(capsys, argv[0])
    assert not (tmp_path / "new").exists()


def test_missing_data_and_zero_steps_name_the_flag(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", "--data", str(tmp_path / "nowhere"), "--out", str(out)]) == 2
    assert "--data " in _one_error_line(capsys, "train") and not out.exists()
    data = tmp_path / "data"
    data.mkdir()
    assert main(["train", "--data", str(data), "--out", str(out), "--steps", "0"]) == 2
    assert "--steps must be >= 1, got 0" in _one_error_line(capsys, "train") and not out.exists()
    assert main(["train", "--data", str(data), "--out", str(out), "--batch-size", "0"]) == 2
    assert "--batch-size must be >= 1" in _one_error_line(capsys, "train")


def test_out_on_a_file_is_refused(tmp_path, capsys):
    a_file = tmp_path / "results.txt"
    a_file.write_text("mine")
    assert main(["bench", "--problem", "tiger", "--planner", "random", "--out", str(a_file), "--no-progress"]) == 2
    assert "is a file, not a folder" in _one_error_line(capsys, "bench")
    assert main(["collect", "--problem", "tiger", "--out", str(a_file)]) == 2
    assert "is a file, not a folder" in _one_error_line(capsys, "collect")
    assert a_file.read_text() == "mine"


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_device_cuda_on_a_cpu_build(tmp_path, capsys):
    for argv in (["demo", "--problem", "tiger"], ["bench", "--problem", "tiger", "--planner", "random",
                                                  "--out", str(tmp_path / "b")]):
        assert main([*argv, "--device", "cuda"]) == 2
        assert "--device: 'cuda' is not available" in _one_error_line(capsys, argv[0])
    assert not (tmp_path / "b").exists()


def test_a_failure_after_the_folder_was_made_removes_it_but_keeps_files(tmp_path, capsys, monkeypatch):
    import torchrl_voila.trainers.evaluation as evaluation

    def broken(*args, **kwargs):
        raise RuntimeError("worker died")

    monkeypatch.setattr(evaluation, "evaluate", broken)
    out = tmp_path / "deep" / "bench"
    argv = ["bench", "--problem", "tiger", "--planner", "random", "--out", str(out), "--no-progress"]
    assert main(argv) == 2
    assert "worker died" in _one_error_line(capsys, "bench")
    assert not (tmp_path / "deep").exists()  # made by the run, left empty: removed
    out.mkdir(parents=True)
    (out / "keep.txt").write_text("x")
    assert main(argv) == 2
    capsys.readouterr()
    assert (out / "keep.txt").read_text() == "x"  # existed before: untouched


def test_debug_shows_the_traceback(capsys):
    with pytest.raises(ValueError, match="--episodes must be >= 1"):
        main(["--debug", "demo", "--episodes", "0"])
    with pytest.raises(ValueError, match="--episodes must be >= 1"):
        main(["demo", "--episodes", "0", "--debug"])


def test_numbers_parse_as_numbers():
    parsed = parse_key_values(["a=nan", "b=-inf", "c=1e-3", "d=[0.1,1.9]", "e=true", "f=word", "g=3"])
    assert parsed["a"] != parsed["a"] and parsed["b"] == float("-inf")
    assert parsed["c"] == 0.001 and parsed["d"] == [0.1, 1.9] and parsed["e"] is True
    assert parsed["f"] == "word" and parsed["g"] == 3 and isinstance(parsed["g"], int)


def _tiny_learned_model(path):
    from torchrl_voila.envs import LearnedPOMDPModel
    from torchrl_voila.envs.problems import FloorPositioning
    from torchrl_voila.modules import Generator, LikelihoodModel

    tiny = dict(hidden_dim=8, num_layers=1)
    kwargs = {
        "transition_generator": dict(sample_dim=2, cond_dim=2, num_actions=9, **tiny),
        "observation_generator": dict(sample_dim=4, cond_dim=2, num_actions=9, **tiny),
        "likelihood": dict(state_dim=2, num_actions=9, obs_dim=4, **tiny),
    }
    torch.manual_seed(0)
    LearnedPOMDPModel(
        FloorPositioning(seed=0), Generator(**kwargs["transition_generator"]),
        Generator(**kwargs["observation_generator"]), LikelihoodModel(**kwargs["likelihood"]),
        network_kwargs=kwargs, problem={"name": "floor_positioning", "kwargs": {}},
    ).save(path)


def test_eval_out_that_cannot_be_written_fails_before_the_first_episode(tmp_path, capsys, monkeypatch):
    import torchrl_voila.trainers.evaluation as evaluation

    played = []
    monkeypatch.setattr(evaluation, "evaluate", lambda *a, **k: played.append(1) or [])
    model = tmp_path / "learned_model.pt"
    _tiny_learned_model(model)
    blocker = tmp_path / "blocker"
    blocker.write_text("a file where a folder should be")
    for out, message in ((blocker / "results.json", "is a file, not a folder"), (tmp_path, "is a folder")):
        argv = ["eval", "--run", str(model), "--episodes", "1", "--out", str(out), "--no-progress"]
        assert main(argv) == 2
        line = _one_error_line(capsys, "eval")
        assert f"--out {out}" in line and message in line
    assert played == []  # no episode was started
    assert main(["eval", "--run", str(model), "--budget", "inf", "--out", str(tmp_path / "r.json")]) == 2
    assert "--budget must be positive seconds" in _one_error_line(capsys, "eval")
    assert not (tmp_path / "r.json").exists()


def test_python_dash_m_runs_the_cli(capsys):
    done = subprocess.run([sys.executable, "-m", "torchrl_voila", "bench", "--budget", "x"],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 2
    assert done.stderr.strip() == "voila bench: argument --budget: invalid float value: 'x' (see voila bench --help)"
    assert main(["--help"]) == 0
    assert "--debug" in capsys.readouterr().out
