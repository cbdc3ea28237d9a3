"""Recurrent SAC's success against training transitions (the paper's data-efficiency comparison).

One run folder is trained up to each ``--frames`` milestone in turn (``train_rsac`` continues
a run to a larger frame count) and, at each milestone, the trained policy is evaluated
through the benchmark harness (``evaluate(problem, "rsac", ...)``, seeds ``0 .. episodes-1``,
the seeds ``voila bench`` gives every planner). Written to ``--out``:

* ``data_efficiency.json``: per milestone the frames, cumulative training wall time, updates
  and the harness summary (success rate and return with 95 % CIs);
* ``data_efficiency.png``: success (%) against training transitions (log x), each point
  labelled with its cumulative wall time; ``--reference LABEL FRAMES SUCCESS SECONDS`` adds
  another method's point (e.g. VOiLA's 50K-transition result from docs/results.md).

The JSON is rewritten after every milestone, so an interrupted study keeps what it finished,
and a rerun continues the run folder from its checkpoint::

    python benchmarks/data_efficiency.py --problem floor_positioning --frames 50000 250000 \
        --out results/data_efficiency_floor --reference "VOiLA (VOPP, learned model, 1 s/step)" 50000 0.98 960
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from torchrl_voila.io.atomic import atomic_write, atomic_write_json  # noqa: E402


def parse(argv=None) -> argparse.Namespace:
    from torchrl_voila.cli.train_rl import _FIELDS

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problem", default="floor_positioning")
    parser.add_argument("--problem-kwargs", nargs="*", default=[], metavar="KEY=VALUE")
    parser.add_argument("--frames", nargs="+", type=int, default=[50_000, 250_000], help="training milestones")
    parser.add_argument("--episodes", type=int, default=100, help="harness episodes per milestone")
    parser.add_argument("--out", required=True, help="study folder (run folder inside: OUT/run)")
    parser.add_argument("--reference", nargs=4, action="append", default=[],
                        metavar=("LABEL", "FRAMES", "SUCCESS", "SECONDS"),
                        help="another method's point: label, training transitions, success in [0, 1], seconds")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--encoder", default=None, metavar="RUN_OR_FILE",
                        help="image problems: VOiLA's frozen image encoder (voila train-rl --encoder)")
    for field, kind in _FIELDS:
        parser.add_argument("--" + field.replace("_", "-"), type=kind, default=None)
    return parser.parse_args(argv)


def plot(rows: list[dict], references: list, path: Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    frames = [r["frames"] for r in rows]
    success = [100 * r["summary"]["success_rate"] for r in rows]
    ci = [100 * r["summary"]["ci95_success"] for r in rows]
    ax.errorbar(frames, success, yerr=ci, marker="o", capsize=3, label="recurrent SAC")
    for r, x, y in zip(rows, frames, success):
        ax.annotate(f"{r['wall_time_s'] / 60:.0f} min", (x, y), textcoords="offset points", xytext=(4, 6), fontsize=8)
    for label, x, y, seconds in references:
        ax.plot([float(x)], [100 * float(y)], marker="*", markersize=12, linestyle="none", label=label)
        ax.annotate(f"{float(seconds) / 60:.0f} min", (float(x), 100 * float(y)), textcoords="offset points",
                    xytext=(4, -12), fontsize=8)
    ax.set_xscale("log")
    ax.set_xlabel("training transitions")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(-5, 105)
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    try:
        return atomic_write(path, lambda f: fig.savefig(f, format="png"))
    finally:
        plt.close(fig)


def main(argv=None) -> int:
    import torch

    from torchrl_voila.cli.args import parse_key_values
    from torchrl_voila.cli.train_rl import _FIELDS
    from torchrl_voila.rl import RSACConfig
    from torchrl_voila.trainers.evaluation import evaluate, summarize
    from torchrl_voila.trainers.rsac import train_rsac

    args = parse(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    problem_kwargs = parse_key_values(args.problem_kwargs)
    overrides = {f: getattr(args, f) for f, _ in _FIELDS if getattr(args, f) is not None}
    config = dataclasses.replace(RSACConfig(), **overrides).validate()
    out = Path(args.out)
    run = out / "run"
    report = {"problem": args.problem, "problem_kwargs": problem_kwargs, "config": dataclasses.asdict(config),
              "episodes": args.episodes, "references": args.reference, "encoder": args.encoder, "milestones": []}
    for frames in sorted(args.frames):
        summary = train_rsac(args.problem, run, frames=frames, problem_kwargs=problem_kwargs, config=config,
                             encoder=args.encoder)
        results = evaluate(args.problem, "rsac", problem_kwargs=problem_kwargs, planner_kwargs={"run": str(run)},
                           episodes=args.episodes, desc=f"rsac @ {summary['frames']} frames")
        row = {"frames": summary["frames"], "updates": summary["updates"], "wall_time_s": summary["wall_time_s"],
               "summary": summarize(results), "episodes": [r.to_dict() for r in results]}
        report["milestones"].append(row)
        s = row["summary"]
        print(f"{args.problem} @ {row['frames']} frames ({row['wall_time_s']:.0f} s training): success "
              f"{100 * s['success_rate']:.1f} % ± {100 * s['ci95_success']:.1f}, return {s['mean_return']:.2f} ± "
              f"{s['ci95_return']:.2f}, {s['mean_steps']:.1f} steps", flush=True)
        atomic_write_json(out / "data_efficiency.json", report)
        plot(report["milestones"], args.reference, out / "data_efficiency.png",
             f"{args.problem}: recurrent SAC, {args.episodes} episodes per point")
    print(f"wrote {out / 'data_efficiency.json'} and {out / 'data_efficiency.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
