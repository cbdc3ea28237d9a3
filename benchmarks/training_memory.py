"""Peak memory and speed of ``train_voila`` on a data set on disk.

Training draws every minibatch from the data set's storage (its read-only memory maps) and
encodes it on its own; nothing encodes or copies the whole data set. This script trains a
short run and reports, as JSON:

* ``maxrss_mb``: the process's peak resident set (``getrusage``; file-backed pages of the
  mapped data set count in it once touched),
* ``peak_anon_mb`` / ``peak_file_mb``: peaks of the anonymous (heap: tensors) and the
  file-backed resident memory, sampled every 20 ms from ``/proc/self/status``,
* per stage ``steps_per_s`` (wall clock, as the training summary) and ``steps_per_cpu_s``
  (steps per second of this process's CPU time, between its first and last step: much less
  sensitive to other processes on a shared machine).

Example (the numbers in docs/results.md)::

    voila collect --problem navigation --transitions 50000 --out /tmp/nav50k
    OMP_NUM_THREADS=1 python benchmarks/training_memory.py --data /tmp/nav50k --steps 200 \\
        --config distill_noise_draws=1 num_ode_steps=8 likelihood_ensemble=1
"""
from __future__ import annotations

import argparse
import json
import resource
import tempfile
import threading
import time


def _watch_rss(peaks: dict, stop: threading.Event) -> None:
    while not stop.is_set():
        with open("/proc/self/status") as status:
            for line in status:
                for key, field in (("anon", "RssAnon:"), ("file", "RssFile:")):
                    if line.startswith(field):
                        peaks[key] = max(peaks[key], int(line.split()[1]))
        stop.wait(0.02)


def _value(text: str):
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return {"true": True, "false": False, "none": None}.get(text.lower(), text)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, help="a data set folder written by voila collect")
    parser.add_argument("--out", default=None, help="run folder (default: a temporary one)")
    parser.add_argument("--steps", type=int, default=200, help="steps of every stage")
    parser.add_argument("--config", nargs="*", default=[], metavar="KEY=VALUE", help="TrainingConfig fields")
    parser.add_argument("--json", default=None, help="also write the result here")
    args = parser.parse_args(argv)

    peaks, stop = {"anon": 0, "file": 0}, threading.Event()
    watcher = threading.Thread(target=_watch_rss, args=(peaks, stop), daemon=True)
    watcher.start()
    import torch

    from torchrl_voila.trainers import TrainingConfig, train_voila

    torch.set_num_threads(1)
    fields = {key: _value(value) for key, value in (item.split("=", 1) for item in args.config)}
    config = TrainingConfig(diffusion_steps=args.steps, distill_steps=args.steps, likelihood_steps=args.steps,
                            **fields)
    cpu_times: dict[str, list[float]] = {}

    def on_step(stage, step, metrics):
        cpu_times.setdefault(stage, []).append(time.process_time())

    out = args.out or tempfile.mkdtemp(prefix="training_memory_")
    start = time.perf_counter()
    summary = train_voila(args.data, out, config=config, progress=False, verbose=False, logger="none",
                          on_step=on_step)
    wall = time.perf_counter() - start
    stop.set()
    watcher.join()
    result = {
        "data": args.data,
        "steps": args.steps,
        "config": fields,
        "wall_s": round(wall, 1),
        "maxrss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "peak_anon_mb": round(peaks["anon"] / 1024, 1),
        "peak_file_mb": round(peaks["file"] / 1024, 1),
        "stages": {
            name: {
                "steps_per_s": stage["steps_per_s"],
                "steps_per_cpu_s": round((len(cpu_times[name]) - 1) / (cpu_times[name][-1] - cpu_times[name][0]), 2)
                if len(cpu_times.get(name, [])) > 1 and cpu_times[name][-1] > cpu_times[name][0] else None,
                "metrics": stage["metrics"],
            }
            for name, stage in summary["stages"].items()
        },
    }
    print(json.dumps(result, indent=1))
    if args.json:
        from torchrl_voila.io.atomic import atomic_write_json

        atomic_write_json(args.json, result)
    return result


if __name__ == "__main__":
    main()
