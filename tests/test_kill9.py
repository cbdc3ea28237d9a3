"""Real ``kill -9`` (SIGKILL) of ``voila collect``, ``voila bench`` and ``voila train`` in the middle of a run.

The other crash tests raise exceptions inside the process; these kill a real child process
with no chance to clean up, at a moment chosen by watching its output files, and then check
that what is on disk is whole (it loads, its checksums verify) and that a rerun finishes the
job without losing or repeating anything.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from torchrl_voila.data.collection import load_transitions, read_manifest

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="SIGKILL is POSIX")


def _voila(*args: str) -> list[str]:
    return [sys.executable, "-m", "torchrl_voila", *args]


def _env() -> dict:
    return {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}


def _kill_when(process: subprocess.Popen, ready, timeout: float = 120.0) -> None:
    """SIGKILL ``process`` as soon as ``ready()`` holds (fail if it ends or times out first)."""
    deadline = time.monotonic() + timeout
    while not ready():
        if process.poll() is not None:
            out = process.stdout.read() if process.stdout else ""
            pytest.fail(f"the child ended (rc {process.returncode}) before it could be killed:\n{out}")
        if time.monotonic() > deadline:
            process.kill()
            pytest.fail("the child never reached the state to kill it in")
        time.sleep(0.02)
    process.send_signal(signal.SIGKILL)
    process.wait(timeout=30)
    assert process.returncode == -signal.SIGKILL


def _committed_rows(folder: Path) -> int:
    try:
        return int(read_manifest(folder)["num_transitions"])
    except Exception:  # not written yet (or being replaced: the rename is atomic, so retry)
        return 0


def test_kill_9_during_collect_keeps_a_whole_data_set_and_the_rerun_completes_it(tmp_path):
    folder = tmp_path / "ds"
    args = ("collect", "--problem", "floor_positioning", "--transitions", "60000", "--frames-per-batch", "128",
            "--envs-per-worker", "8", "--out", str(folder), "--no-progress")
    child = subprocess.Popen(_voila(*args), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=_env())
    _kill_when(child, lambda: _committed_rows(folder) >= 256)

    committed = _committed_rows(folder)
    assert 256 <= committed < 60000
    data = load_transitions(folder)  # verifies every leaf's SHA-256 against the manifest
    assert len(data) == committed

    target = committed + 256
    rerun = subprocess.run(_voila(*args[:4], str(target), *args[5:]), capture_output=True, text=True, env=_env(),
                           timeout=300)
    assert rerun.returncode == 0, rerun.stdout + rerun.stderr
    resumed = load_transitions(folder)
    assert len(resumed) == target
    # The rows committed before the kill are kept as they were, not collected again.
    assert (resumed.storage[:committed] == data.storage[:committed]).all()


def test_kill_9_during_bench_keeps_finished_episodes_and_resume_plays_only_the_rest(tmp_path):
    out = tmp_path / "bench"
    args = ("bench", "--problem", "tiger", "--planner", "random", "--episodes", "20", "--workers", "1",
            "--budget", "0.1", "--planner-kwargs", "random.num_particles=10", "--max-steps", "20", "--out", str(out), "--no-progress")
    results = out / "results.json"

    def episodes(report: dict) -> list[dict]:  # finished cells and the cell in progress
        cells = list(report.get("cells", [])) + ([report["in_progress"]] if report.get("in_progress") else [])
        return [episode for cell in cells for episode in cell["episodes"]]

    def episodes_done() -> int:
        try:
            return len(episodes(json.loads(results.read_text())))
        except (OSError, ValueError):  # not there yet (written by atomic rename: never half a file)
            return 0

    child = subprocess.Popen(_voila(*args), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=_env())
    _kill_when(child, lambda: episodes_done() >= 3)
    kept = episodes(json.loads(results.read_text()))  # whole JSON: atomic writes only
    assert 3 <= len(kept) < 20

    rerun = subprocess.run(_voila(*args, "--resume"), capture_output=True, text=True, env=_env(), timeout=120)
    assert rerun.returncode == 0, rerun.stdout + rerun.stderr
    final = json.loads(results.read_text())
    assert final["in_progress"] is None
    seeds = [episode["seed"] for episode in episodes(final)]
    assert sorted(seeds) == list(range(20))  # none lost, none twice
    after = {episode["seed"]: episode for episode in episodes(final)}
    # Kept, not replayed: a replayed episode would have new wall-clock times.
    assert all(after[episode["seed"]] == episode for episode in kept)



def test_kill_9_during_train_keeps_whole_checkpoints_and_the_rerun_continues_from_them(tmp_path, one_thread):
    from torchrl_voila.data import collect_transitions
    from torchrl_voila.envs import LearnedPOMDPModel
    from torchrl_voila.trainers import TrainingConfig, train_voila
    from torchrl_voila.trainers.checkpoint import load_checkpoint

    data, run = tmp_path / "ds", tmp_path / "run"
    collect_transitions("floor_positioning", 128, data, envs_per_worker=8, progress=False, verbose=False)
    # Tiny networks; a diffusion stage long enough to be killed in its middle, a checkpoint
    # every 5 steps (so the kill may land while one is being written).
    config = TrainingConfig(diffusion_steps=400, distill_steps=4, likelihood_steps=4, batch_size=8,
                            likelihood_batch_size=8, hidden_dim=8, num_layers=1, num_ode_steps=2,
                            distill_noise_draws=1, likelihood_ensemble=1, checkpoint_every=5, log_every=5)
    flags = [f"--{name.replace('_', '-')}={getattr(config, name)}" for name in (
        "diffusion_steps", "distill_steps", "likelihood_steps", "batch_size", "likelihood_batch_size", "hidden_dim",
        "num_layers", "num_ode_steps", "distill_noise_draws", "likelihood_ensemble", "checkpoint_every", "log_every")]
    args = ("train", "--data", str(data), "--out", str(run), *flags, "--threads", "1", "--logger", "none",
            "--no-progress")
    checkpoint = run / "checkpoints" / "diffusion.pt"
    child = subprocess.Popen(_voila(*args), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=_env())
    _kill_when(child, checkpoint.exists)

    # Every file under its own name is whole: the checkpoint loads and its checksum verifies;
    # a write cut short by the kill can only be one of atomic_write's hidden temp files.
    killed = load_checkpoint(checkpoint, kind="stage")
    assert killed["stage"] == "diffusion" and 5 <= killed["step"] < 400 and killed["step"] % 5 == 0
    for path in run.rglob("*.json"):
        json.loads(path.read_text())
    leftovers = [p.name for p in run.rglob("*") if p.is_file() and p.suffix not in (".pt", ".json") and p.name != ".lock"]
    assert all(name.startswith(".") and name.endswith(".tmp") for name in leftovers), leftovers
    assert not (run / "learned_model.pt").exists()

    # The rerun (here in this process, with the same config: the dead process's lock went with
    # it) continues diffusion from the kept step instead of starting over, then trains the
    # other stages and writes the model.
    summary = train_voila(data, run, config=config, progress=False, verbose=False, logger="none")
    assert summary["stages"]["diffusion"]["steps"] == 400
    assert summary["stages"]["diffusion"]["session_steps"] == 400 - killed["step"]
    assert summary["stages"]["distill"]["steps"] == summary["stages"]["likelihood"]["steps"] == 4
    final = load_checkpoint(checkpoint, kind="stage")
    assert final["history"][: len(killed["history"])] == killed["history"]  # the kept steps' log, continued
    model = LearnedPOMDPModel.load(summary["learned_model"])
    assert model.transition_generator.sample_dim == 2  # FloorPositioning's (x, y) step
