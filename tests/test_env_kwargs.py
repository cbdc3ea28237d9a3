"""The env may play another world than the planner's model assumes (``env_kwargs``): Table II's
protocol, a fixed wall layout played while the planner's belief spans all five."""
import json

import pytest

from torchrl_voila.cli.main import main
from torchrl_voila.trainers.evaluation import _EvaluationSpec, evaluate


def test_env_kwargs_reach_the_env_only():
    spec = _EvaluationSpec(problem="tiger", planner="random", problem_kwargs={"listen_accuracy": 0.85},
                           planner_kwargs={"num_particles": 10}, device=None, max_steps=None, planner_model=None,
                           problem_target=None, env_kwargs={"listen_accuracy": 0.5})
    env, policy = spec.build()
    assert env.model.listen_accuracy == 0.5 and policy.model.listen_accuracy == 0.85


def test_evaluate_builds_its_env_from_env_kwargs():
    """evaluate() passes env_kwargs to the env it plays (a bad one is the env's error), and the
    episodes run with a valid one."""
    kwargs = dict(planner_kwargs={"num_particles": 10}, episodes=2, max_steps=5, progress=False)
    with pytest.raises(ValueError, match="listen_accuracy"):
        evaluate("tiger", "random", env_kwargs={"listen_accuracy": 2.0}, **kwargs)
    assert [r.num_steps for r in evaluate("tiger", "random", env_kwargs={"listen_accuracy": 0.5}, **kwargs)] == [5, 5]


def test_bench_records_env_kwargs_and_names_a_bad_one(tmp_path, capsys):
    out = tmp_path / "bench"
    assert main(["bench", "--problem", "tiger", "--planner", "random", "--episodes", "1", "--max-steps", "3",
                 "--env-kwargs", "listen_accuracy=0.6", "--out", str(out), "--no-progress"]) == 0
    report = json.loads((out / "results.json").read_text())
    assert report["config"]["env_kwargs"] == {"listen_accuracy": 0.6}
    assert main(["bench", "--problem", "tiger", "--planner", "random", "--episodes", "1",
                 "--env-kwargs", "listen_accuracy=2", "--out", str(tmp_path / "bad"), "--no-progress"]) != 0
    assert "--env-kwargs" in capsys.readouterr().err
