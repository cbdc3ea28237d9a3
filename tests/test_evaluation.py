"""The evaluation harness: return bookkeeping, seeding, workers, summaries and tables."""
from __future__ import annotations

import functools
import os
import subprocess
import sys
import time
import math

import pytest
import torch

from torchrl_voila.envs import make, make_model
from torchrl_voila.modules import BeliefPolicy
from torchrl_voila.planners import POMCPPlanner, RandomPlanner
from torchrl_voila.trainers.evaluation import (
    EpisodeResult,
    build_planner,
    discounted_return,
    evaluate,
    format_table,
    planner_uses_budget,
    run_episode,
    summarize,
)


class ConstantPolicy(BeliefPolicy):
    """Always the same action; optionally records the env's true state at every call."""

    def __init__(self, model, action, *, env=None, seed=0, **kwargs):
        super().__init__(model, 10, seed=seed, **kwargs)
        self.action, self.env, self.first_states = action, env, []

    def act(self, belief, tensordict):
        if self.env is not None and bool(tensordict["is_init"].all()):
            self.first_states.append(self.env.true_state.clone())
        return torch.full((belief.batch_size[0],), self.action, dtype=torch.long), {}


def test_discounted_return_of_always_listen_in_tiger():
    env = make("tiger")
    steps = 30
    result = run_episode(env, ConstantPolicy(env.model, 0), seed=0, max_steps=steps)
    gamma = env.model.discount
    assert result.num_steps == steps
    assert result.undiscounted_return == -steps
    # sum_{t<T} gamma^t * (-1), the first reward undiscounted
    assert result.discounted_return == pytest.approx(-(1 - gamma**steps) / (1 - gamma))
    assert not result.terminated and not result.success
    full = run_episode(env, ConstantPolicy(env.model, 0), seed=0)
    assert full.num_steps == env.model.max_episode_steps == 100


def test_blind_east_in_rocksample_terminates_with_success():
    # RockSample(7, 8) starts at x = 0: six moves east, the seventh exits (+10, terminal).
    env = make("rocksample", n=7, k=8)
    result = run_episode(env, ConstantPolicy(env.model, 1), seed=3)
    assert result.num_steps == 7 and result.terminated and result.success
    assert result.discounted_return == pytest.approx(10 * 0.95**6)  # 7.35, benchmarks.md 6.3
    assert result.undiscounted_return == pytest.approx(10.0)


def test_discounted_return_helper():
    assert discounted_return(torch.tensor([[1.0], [1.0], [1.0]]), 0.5) == pytest.approx(1.75)
    assert discounted_return([], 0.9) == 0.0


def test_same_seed_same_result_and_same_start_states():
    env = make("rocksample", n=7, k=8)
    listen_like = ConstantPolicy(env.model, 0, env=env)
    other = ConstantPolicy(env.model, 2, env=env)
    for seed in (0, 1, 2):
        run_episode(env, listen_like, seed=seed, max_steps=2)
        run_episode(env, other, seed=seed, max_steps=2)
    for a, b in zip(listen_like.first_states, other.first_states):
        assert torch.equal(a["rocks"], b["rocks"])  # every planner meets the same start state
    rocks = [s["rocks"] for s in listen_like.first_states]
    assert not (torch.equal(rocks[0], rocks[1]) and torch.equal(rocks[1], rocks[2]))


def test_evaluate_is_reproducible_and_indexed_by_seed():
    kwargs = dict(planner_kwargs={"num_particles": 20}, max_steps=15, progress=False)
    first = evaluate("tiger", "random", episodes=3, seed=5, **kwargs)
    again = evaluate("tiger", "random", episodes=3, seed=5, **kwargs)
    shifted = evaluate("tiger", "random", episodes=2, seed=6, **kwargs)
    assert [r.seed for r in first] == [5, 6, 7]
    assert [r.discounted_return for r in first] == [r.discounted_return for r in again]
    assert [r.discounted_return for r in first[1:]] == [r.discounted_return for r in shifted]
    assert len({r.discounted_return for r in first}) > 1



def test_evaluate_keeps_completed_episodes_and_reports_new_ones():
    kwargs = dict(planner_kwargs={"num_particles": 20}, max_steps=15, progress=False)
    full = evaluate("tiger", "random", episodes=3, seed=5, **kwargs)
    # A stand-in for seed 6 read back from disk: it must be returned as given, not replayed.
    kept = EpisodeResult(6, -123.0, -123.0, 1, False, False, 0.0, 0.0)
    reported = []
    resumed = evaluate("tiger", "random", episodes=3, seed=5, completed=[kept], on_result=reported.append, **kwargs)
    assert resumed[1] is kept
    assert sorted(r.seed for r in reported) == [5, 7]
    assert [r.discounted_return for r in (resumed[0], resumed[2])] == [full[0].discounted_return, full[2].discounted_return]
    everything = evaluate("tiger", "random", episodes=3, seed=5, completed=full, on_result=reported.append, **kwargs)
    assert everything == full and len(reported) == 2  # nothing left to play
    with pytest.raises(ValueError, match=r"seeds \[9\]"):
        evaluate("tiger", "random", episodes=3, seed=5, completed=[EpisodeResult(9, 0.0, 0.0, 1, False, False, 0.0, 0.0)])

def _outcome(results):
    return [(r.seed, r.discounted_return, r.undiscounted_return, r.num_steps, r.success) for r in results]


def test_workers_give_the_same_results():
    kwargs = dict(
        planner_kwargs={"num_simulations": 20, "num_particles": 50, "max_depth": 4}, episodes=3, max_steps=6,
        seed=0, progress=False,
    )
    serial = evaluate("tiger", "pomcp", **kwargs)
    parallel = evaluate("tiger", "pomcp", workers=2, **kwargs)
    assert _outcome(serial) == _outcome(parallel)


def test_planning_time_comes_from_the_policy():
    results = evaluate("tiger", "pomcp", planner_kwargs={"num_simulations": 10, "num_particles": 20},
                       episodes=1, max_steps=3, progress=False)
    (result,) = results
    assert 0 < result.planning_time <= result.wall_time / result.num_steps


def test_planner_factory_and_planner_model():
    results = evaluate(
        "tiger", RandomPlanner, planner_kwargs={"num_particles": 10}, episodes=2, max_steps=4, progress=False,
        planner_model=functools.partial(make_model, "tiger", listen_accuracy=0.9),
    )
    assert [r.num_steps for r in results] == [4, 4]


def test_build_planner_by_name():
    model = make_model("tiger")
    planner = build_planner("pomcp", model, seed=3, time_budget=0.5, num_particles=10)
    assert isinstance(planner, POMCPPlanner) and planner.time_budget == 0.5
    assert planner_uses_budget("vopp") and not planner_uses_budget("random")
    with pytest.raises(KeyError, match="unknown planner 'mcts'"):
        evaluate("tiger", "mcts", episodes=1)


@pytest.mark.parametrize("kwargs, error", [(dict(episodes=0), ValueError), (dict(episodes=1, workers=0), ValueError)])
def test_bad_evaluate_arguments(kwargs, error):
    with pytest.raises(error):
        evaluate("tiger", "random", **kwargs)


def test_run_episode_rejects_a_batched_env():
    env = make("tiger", batch_size=[2])
    with pytest.raises(ValueError, match="unbatched"):
        run_episode(env, RandomPlanner(env.model, num_particles=10), seed=0)


def test_summarize_statistics():
    returns = [1.0, 2.0, 6.0, 3.0]
    results = [EpisodeResult(i, r, 2 * r, 10 + i, i % 2 == 0, i % 2 == 0, 0.01 * i, 1.0) for i, r in enumerate(returns)]
    summary = summarize(results)
    std = math.sqrt(sum((r - 3.0) ** 2 for r in returns) / 3)
    assert summary["episodes"] == 4
    assert summary["mean_return"] == pytest.approx(3.0)
    assert summary["ci95_return"] == pytest.approx(1.96 * std / 2)
    assert summary["success_rate"] == pytest.approx(0.5)
    assert summary["mean_steps"] == pytest.approx(11.5)
    assert summary["mean_planning_time"] == pytest.approx(0.015)
    assert summary["mean_undiscounted_return"] == pytest.approx(6.0)
    assert summarize(results[:1])["ci95_return"] == 0.0
    with pytest.raises(ValueError):
        summarize([])
    assert EpisodeResult.from_dict(results[1].to_dict()) == results[1]


def test_format_table_rows_and_columns():
    cell = lambda m, c: {"mean_return": m, "ci95_return": c, "success_rate": 0.5, "ci95_success": 0.1}
    table = format_table({"vopp": {0.01: cell(8.84, 1.04), 1.0: cell(11.9, 0.6)}, "pomcp": {1.0: cell(-0.5, 1.0)}})
    lines = table.splitlines()
    assert lines[0] == "| Planner | 0.01 s | 1 s |"
    assert lines[2] == "| vopp | 8.8 ± 1.0 | 11.9 ± 0.6 |"
    assert lines[3] == "| pomcp | - | -0.5 ± 1.0 |"
    assert "50.0 % ± 10.0" in format_table({"vopp": {0.1: cell(0, 0)}}, metric="success")
    with pytest.raises(ValueError, match="metric"):
        format_table({}, metric="median")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux-only")
def test_workers_die_with_a_killed_parent(tmp_path):
    # A parent running evaluate() with 2 workers is SIGKILLed mid-episode: no worker may outlive it.
    script = tmp_path / "parent.py"
    # Its episodes never end (the policy sleeps), so a worker that survives is an orphan.
    script.write_text(
        "import time\n"
        "from tensordict.nn import TensorDictModuleBase\n"
        "from torchrl_voila.trainers.evaluation import evaluate\n"
        "class Sleeper(TensorDictModuleBase):\n"
        "    in_keys, out_keys = ['observation'], ['action']\n"
        "    def __init__(self, model, seed=0):\n"
        "        super().__init__()\n"
        "    def forward(self, td):\n"
        "        time.sleep(3600)\n"
        "if __name__ == '__main__':\n"
        "    evaluate('tiger', Sleeper, episodes=4, workers=2, progress=False)\n"
    )
    parent = subprocess.Popen([sys.executable, str(script)])
    try:
        deadline = time.monotonic() + 120
        children = []
        while time.monotonic() < deadline and len(children) < 2:
            time.sleep(0.5)
            children = _child_pids(parent.pid)
        assert len(children) >= 2, "the pool's workers did not start"
        time.sleep(1.0)  # let them get into their episodes
    finally:
        parent.kill()
        parent.wait()
    deadline = time.monotonic() + 30
    alive = children
    while alive and time.monotonic() < deadline:
        time.sleep(0.2)
        alive = [pid for pid in alive if _is_alive(pid)]
    assert not alive, f"workers {alive} outlived their parent"


def _child_pids(parent_pid):
    pids = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as stat:
                    fields = stat.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == parent_pid and b"spawn_main" in _cmdline(entry):
                pids.append(int(entry))
    return pids


def _cmdline(pid):
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as cmdline:
            return cmdline.read()
    except OSError:
        return b""


def _is_alive(pid):
    try:
        with open(f"/proc/{pid}/stat") as stat:
            return stat.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False
