"""The scripts in ``examples/`` run, at a tiny size, and do what they say."""
from __future__ import annotations

import math
import runpy
from pathlib import Path

import pytest
import torch

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _main(name: str):
    return runpy.run_path(str(EXAMPLES / f"{name}.py"), run_name="example")["main"]


def test_plan_with_collector_collects_planned_frames(capsys):
    out = _main("plan_with_collector")(["--workers", "1", "--frames", "8", "--frames-per-batch", "4",
                                        "--iterations", "1"])
    assert out["frames"] == 8
    assert -100.0 <= out["mean_reward"] <= 10.0  # Tiger's rewards
    assert "8 transitions planned by VOPP" in capsys.readouterr().out


@pytest.mark.slow
def test_plan_with_collector_in_two_spawned_workers():
    out = _main("plan_with_collector")(["--workers", "2", "--frames", "8", "--frames-per-batch", "4",
                                        "--iterations", "1"])
    assert out["frames"] >= 8


def test_train_own_loop_steps_both_losses_on_the_replay_buffer(tmp_path):
    out = _main("train_own_loop")(["--data", str(tmp_path / "data"), "--transitions", "64", "--steps", "3",
                                   "--batch-size", "16", "--hidden-dim", "8"])
    history = out["history"]
    assert len(history) == 3 and set(history[0]) == {"loss_diffusion", "loss_likelihood"}
    assert all(math.isfinite(v) for row in history for v in row.values())
    for net in out["networks"].values():  # both losses reached every weight
        assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in net.parameters())
    assert (tmp_path / "data" / "manifest.json").is_file()


def test_evaluate_same_seeds_trains_a_tiny_model_and_compares_on_the_same_seeds(capsys):
    results = _main("evaluate_same_seeds")(["--train-steps", "2", "--train-transitions", "200", "--episodes", "2", "--budget", "0.01",
                                            "--max-steps", "3"])
    assert set(results) == {"VOPP, exact model", "VOPP, learned model"}
    for episodes in results.values():
        assert [r.seed for r in episodes] == [0, 1] and all(r.num_steps <= 3 for r in episodes)
    printed = capsys.readouterr().out
    assert "VOPP, exact model: return" in printed and "VOPP, learned model: return" in printed
