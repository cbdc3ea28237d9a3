"""Real ``kill -9`` (SIGKILL) of ``voila collect`` and ``voila bench`` in the middle of a run.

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
