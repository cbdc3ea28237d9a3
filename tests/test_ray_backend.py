"""The Ray backend on a local 2-CPU cluster (started once for the module): evaluation, bench and
eval equal the local backend's results, a killed worker's episode is retried exactly once,
resources reach Ray, collection through TorchRL's RayCollector gives a valid data set, and a
bad address is named."""
from __future__ import annotations

import json
import os
import signal
import sys

import pytest
import torch

ray = pytest.importorskip("ray", reason="ray is not installed: the Ray backend's tests need "
                                         "`pip install -e \".[test]\"` (the test extra includes ray)")

from torchrl_voila.cli.main import main  # noqa: E402
from torchrl_voila.data import collect_transitions, load_transitions  # noqa: E402
from torchrl_voila.planners import RandomPlanner  # noqa: E402
from torchrl_voila.trainers.evaluation import evaluate  # noqa: E402
from torchrl_voila.trainers.ray_backend import RayBackend  # noqa: E402

TIMING = ("planning_time", "wall_time", "belief_update_time")  # wall-clock: the only fields that may differ


@pytest.fixture(scope="module", autouse=True)
def ray_cluster():
    """One small local cluster for the whole module (starting one takes seconds)."""
    if ray.is_initialized():
        ray.shutdown()
    # This module's planner factories are unpickled in the workers, which cannot import a test
    # module by name: ship them by value.
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    ray.init(num_cpus=2, num_gpus=0, include_dashboard=False, object_store_memory=100 * 1024**2,
             log_to_driver=False, configure_logging=False)
    yield
    ray.shutdown()
    ray.cloudpickle.unregister_pickle_by_value(sys.modules[__name__])


def _outcome(results):
    return [{k: v for k, v in r.to_dict().items() if k not in TIMING} for r in results]


def _cells(path):
    report = json.loads(path.read_text())
    return [(c["planner"], c["budget"], [{k: v for k, v in e.items() if k not in TIMING} for e in c["episodes"]])
            for c in report["cells"]]


def test_ray_episodes_equal_local_ones_and_stream_once_each():
    kwargs = dict(planner_kwargs={"num_particles": 32, "num_simulations": 16, "num_iterations": 2,
                                  "time_budget": 30.0}, episodes=4, seed=3, max_steps=5, progress=False)
    local = evaluate("tiger", "vopp", **kwargs)
    streamed = []
    on_ray = evaluate("tiger", "vopp", backend="ray", workers=2, on_result=streamed.append, **kwargs)
    assert _outcome(on_ray) == _outcome(local)
    assert sorted(r.seed for r in streamed) == [3, 4, 5, 6]
    # resumed on Ray from a local partial run: only the missing seeds are played
    streamed.clear()
    resumed = evaluate("tiger", "vopp", backend="ray", workers=2, completed=local[:3], on_result=streamed.append,
                       **kwargs)
    assert [r.seed for r in streamed] == [6] and _outcome(resumed) == _outcome(local)


class KillOnce(RandomPlanner):
    """A random planner whose process SIGKILLs itself on the third step of episode seed 1, once
    (the marker file says it happened), as a lost node or an OOM kill would."""

    def __init__(self, model, *, marker: str, **kwargs):
        super().__init__(model, **kwargs)
        self.marker, self.episode_seed, self.steps = marker, None, 0

    def manual_seed(self, seed):
        self.episode_seed, self.steps = seed, 0
        return super().manual_seed(seed)

    def act(self, belief, tensordict):
        self.steps += 1
        if self.episode_seed == 1 and self.steps == 3 and not os.path.exists(self.marker):
            open(self.marker, "w").close()
            os.kill(os.getpid(), signal.SIGKILL)
        return super().act(belief, tensordict)


def test_a_killed_worker_episode_is_retried_without_loss_or_duplicate(tmp_path):
    marker = tmp_path / "killed"
    kwargs = dict(episodes=4, max_steps=6, progress=False)
    reference = evaluate("tiger", RandomPlanner, planner_kwargs={"num_particles": 16}, **kwargs)
    streamed = []
    results = evaluate("tiger", KillOnce, planner_kwargs={"num_particles": 16, "marker": str(marker)},
                       backend=RayBackend(max_retries=2), workers=2, on_result=streamed.append, **kwargs)
    assert marker.exists()  # the worker did die mid-episode
    assert sorted(r.seed for r in streamed) == [0, 1, 2, 3]  # each seed recorded once
    assert _outcome(results) == _outcome(reference)


def test_a_worker_that_keeps_dying_is_an_error_not_a_missing_episode(tmp_path):
    class AlwaysDies(KillOnce):
        def act(self, belief, tensordict):
            if self.episode_seed == 1:
                os.kill(os.getpid(), signal.SIGKILL)
            return RandomPlanner.act(self, belief, tensordict)

    streamed = []
    with pytest.raises(RuntimeError, match=r"episode seed 1: its Ray worker died on each of its 1 tries"):
        evaluate("tiger", AlwaysDies, planner_kwargs={"num_particles": 8, "marker": str(tmp_path / "m")},
                 backend=RayBackend(max_retries=0), episodes=2, max_steps=3, progress=False,
                 on_result=streamed.append)
    assert [r.seed for r in streamed] in ([], [0])  # what finished is recorded, nothing twice


def resource_recorder(model, *, path: str, **kwargs):
    """A planner factory that writes the resources Ray assigned to its task."""
    with open(path, "w") as f:
        json.dump({"resources": ray.get_runtime_context().get_assigned_resources(),
                   "threads": torch.get_num_threads()}, f)
    return RandomPlanner(model, **kwargs)


def test_task_resources_reach_ray(tmp_path):
    path = tmp_path / "resources.json"
    evaluate("tiger", resource_recorder, planner_kwargs={"num_particles": 8, "path": str(path)},
             backend=RayBackend(num_cpus=2), episodes=1, max_steps=2, progress=False)
    recorded = json.loads(path.read_text())
    assert recorded["resources"] == {"CPU": 2.0} and recorded["threads"] == 2


def test_bench_on_ray_resumes_a_local_file_and_equals_local(tmp_path):
    common = ["bench", "--problem", "tiger", "--planner", "vopp", "pomcp", "--budget", "30", "--episodes", "3",
              "--max-steps", "4", "--planner-kwargs", "num_particles=32", "vopp.num_iterations=2",
              "vopp.num_simulations=16", "pomcp.num_simulations=16", "--no-progress"]
    assert main([*common, "--out", str(tmp_path / "local")]) == 0
    full = json.loads((tmp_path / "local" / "results.json").read_text())
    # a local run interrupted in its first cell, after two episodes, as it streams them
    (tmp_path / "ray").mkdir()
    vopp = full["cells"][0]
    interrupted = {**full, "cells": [], "in_progress": {"planner": "vopp", "budget": 30.0,
                                                        "episodes": vopp["episodes"][:2]}}
    (tmp_path / "ray" / "results.json").write_text(json.dumps(interrupted))
    assert main([*common, "--resume", "--backend", "ray", "--workers", "2", "--out", str(tmp_path / "ray")]) == 0
    resumed = json.loads((tmp_path / "ray" / "results.json").read_text())
    assert [c[:2] for c in _cells(tmp_path / "ray" / "results.json")] == [("vopp", 30.0), ("pomcp", 30.0)]
    assert _cells(tmp_path / "ray" / "results.json") == _cells(tmp_path / "local" / "results.json")
    assert resumed["cells"][0]["episodes"][:2] == vopp["episodes"][:2]  # kept as they were, timings too
    assert resumed["in_progress"] is None and resumed["config"]["backend"] == "ray"
    # another experiment's file is not mixed in
    assert main([*common, "--episodes", "4", "--resume", "--out", str(tmp_path / "ray")]) == 2


def test_eval_resumes_a_local_file_on_ray_with_the_same_episodes(tmp_path):
    from test_eval_results import _save_model

    model = tmp_path / "learned_model.pt"
    _save_model(model, seed=0)

    def run(out, episodes, *extra):
        return main(["eval", "--run", str(model), "--budget", "30", "--num-iterations", "2", "--num-particles", "16",
                     "--num-simulations", "16", "--no-progress", "--out", str(out), "--episodes", str(episodes),
                     *extra])

    assert run(tmp_path / "local.json", 3) == 0
    assert run(tmp_path / "mixed.json", 2) == 0
    assert run(tmp_path / "mixed.json", 3, "--resume", "--backend", "ray", "--workers", "2") == 0
    local, mixed = (json.loads((tmp_path / name).read_text()) for name in ("local.json", "mixed.json"))
    assert mixed["complete"] and [e["seed"] for e in mixed["episodes"]] == [0, 1, 2]
    strip = lambda file: [{k: v for k, v in e.items() if k not in TIMING} for e in file["episodes"]]  # noqa: E731
    assert strip(mixed) == strip(local)


def test_collect_on_ray_gives_a_valid_data_set_of_the_requested_size(tmp_path):
    kwargs = dict(problem_kwargs={"max_episode_steps": 4}, num_workers=2, envs_per_worker=2, frames_per_batch=16,
                  progress=False, verbose=False)
    summary = collect_transitions("floor_positioning", 40, tmp_path / "ray", backend="ray", **kwargs)
    local = collect_transitions("floor_positioning", 40, tmp_path / "local", **kwargs)
    assert summary["num_transitions"] == 40 and summary["keys"] == local["keys"]
    data = load_transitions(tmp_path / "ray")[:]  # checksums verified
    assert len(data) == 40
    # each trajectory id is one unbroken episode of one env: its rows chain state to next state
    traj, state, next_state = data["traj_id"], data["state"], data["next", "state"]
    done = data["next", "done"].reshape(-1)
    for trajectory in traj.unique():
        rows = (traj == trajectory).nonzero().reshape(-1)
        assert (next_state[rows[:-1]] == state[rows[1:]]).all()  # tensors or TensorDicts alike
        assert not done[rows[:-1]].any()
    assert summary["num_episodes"] == int(traj.unique().numel())


@pytest.mark.parametrize("address, message", [
    ("127.0.0.1:1", "--ray-address: no Ray cluster answers at '127.0.0.1:1'"),
    ("head", "--ray-address: Ray address 'head' is not HOST:PORT"),
])
def test_a_bad_ray_address_is_named(tmp_path, capsys, address, message):
    out = tmp_path / "bench"
    status = main(["bench", "--problem", "tiger", "--planner", "random", "--episodes", "1", "--no-progress",
                   "--backend", "ray", "--ray-address", address, "--out", str(out)])
    assert status == 2
    assert message in capsys.readouterr().err
    assert not out.exists()  # failed before the output folder
    with pytest.raises(ConnectionError, match="no Ray cluster answers|is not HOST:PORT"):
        collect_transitions("tiger", 8, tmp_path / "data", backend=RayBackend(address=address))
    assert not (tmp_path / "data").exists()
