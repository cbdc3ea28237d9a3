"""ray is an optional extra: the local backend never imports it and works where it is missing.

TorchRL itself tries ``import ray`` when its data package loads (and uses it if installed), so
``"ray" in sys.modules`` says nothing about this package; the check below blocks ray in a fresh
interpreter, as if it were not installed, and records every ``import ray`` that torchrl_voila's
own modules make.
"""
from __future__ import annotations

import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent("""
    import builtins, sys, tempfile

    sys.modules["ray"] = None  # `import ray` now raises ImportError, as where ray is not installed
    ours = []
    real_import = builtins.__import__

    def recording_import(name, globals=None, locals=None, fromlist=(), level=0):
        caller = (globals or {}).get("__name__", "")
        if (name == "ray" or name.startswith("ray.")) and caller.startswith("torchrl_voila"):
            ours.append(caller)
        return real_import(name, globals, locals, fromlist, level)

    builtins.__import__ = recording_import
    from torchrl_voila.trainers.evaluation import evaluate
    from torchrl_voila.data import collect_transitions, load_transitions
    import torchrl_voila.cli.bench, torchrl_voila.cli.eval, torchrl_voila.cli.collect

    results = evaluate("tiger", "random", planner_kwargs={"num_particles": 8}, episodes=2, max_steps=3,
                       progress=False)
    folder = tempfile.mkdtemp()
    collect_transitions("tiger", 16, folder, envs_per_worker=4, frames_per_batch=8, progress=False, verbose=False)
    print(len(results), len(load_transitions(folder)), "ours:", ours)
    try:
        evaluate("tiger", "random", episodes=1, max_steps=1, progress=False, backend="ray")
    except ImportError as err:
        print(err)
""")


def test_the_local_backend_never_imports_ray():
    done = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    counts, message = done.stdout.strip().splitlines()[-2:]
    assert counts == "2 16 ours: []"  # both ran, and nothing of ours asked for ray
    assert "pip install \"torchrl_voila[ray]\"" in message  # asking for Ray says how to get it
