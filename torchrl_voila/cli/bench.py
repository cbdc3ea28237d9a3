"""``voila bench``: planner x budget benchmark of one problem (the paper's Table I protocol).

For every planner and every planning budget (seconds per step) it runs ``--episodes``
episodes through :func:`torchrl_voila.trainers.evaluation.evaluate` (episode ``i`` seeded
``seed + i``, so every planner meets the same start states), then prints a markdown table of
the mean discounted return with its 95 % confidence interval and one of the success rate, and
writes to ``--out``:

* ``results.json``: the configuration, one summary per cell and every episode's result
  (rewritten atomically after each cell, so an interrupted run keeps what it finished);
* ``table.md``: the printed tables;
* ``return_vs_budget.png``: the headline metric against the budget (log x), one line per
  planner with its confidence band. The headline is the success rate for
  ``floor_positioning`` and the discounted return otherwise (``--metric`` overrides).

Planners without a budget (``random``) run once and fill every budget column.

Example (the paper's full Navigation row; the defaults finish in minutes on a laptop CPU)::

    voila bench --problem navigation --planner vopp pomcp --budget 0.01 0.05 0.1 1.0 --episodes 200
"""
from __future__ import annotations

import argparse
import ast
import os
import time
from pathlib import Path

from torchrl_voila.data.atomic import atomic_write, atomic_write_json

__all__ = ["configure", "run", "parse_key_values"]

SUCCESS_HEADLINE_PROBLEMS = ("floor_positioning",)


def parse_key_values(items: list[str] | None, *, flag: str = "--problem-kwargs") -> dict:
    """Parse ``["n=20", "name=x", "rate=0.1"]`` into a dict (values via ``ast.literal_eval``).

    Examples:
        >>> parse_key_values(["n=20", "rate=0.5", "rollout=heuristic", "flag=True"])
        {'n': 20, 'rate': 0.5, 'rollout': 'heuristic', 'flag': True}
        >>> parse_key_values(["n"])
        Traceback (most recent call last):
        ...
        ValueError: --problem-kwargs expects KEY=VALUE items, got 'n'
    """
    out = {}
    for item in items or []:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise ValueError(f"{flag} expects KEY=VALUE items, got {item!r}")
        try:
            value = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            value = text  # a bare word: keep it as a string
        out[key] = value
    return out


def split_planner_kwargs(items: list[str] | None, planners: list[str]) -> dict[str, dict]:
    """``--planner-kwargs num_particles=1000 pomcp.exploration=5`` -> kwargs per planner.

    A ``PLANNER.`` prefix targets one planner; other items go to every planner.

    Examples:
        >>> split_planner_kwargs(["num_particles=10", "pomcp.rollout=heuristic"], ["pomcp", "random"])
        {'pomcp': {'num_particles': 10, 'rollout': 'heuristic'}, 'random': {'num_particles': 10}}
    """
    parsed = parse_key_values(items, flag="--planner-kwargs")
    per_planner = {name: {} for name in planners}
    for key, value in parsed.items():
        prefix, dot, rest = key.partition(".")
        if dot:
            if prefix not in per_planner:
                raise ValueError(f"--planner-kwargs {key}=...: {prefix!r} is not one of the planners {planners}")
            per_planner[prefix][rest] = value
        else:
            for kwargs in per_planner.values():
                kwargs.setdefault(key, value)
    return per_planner


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--problem", default="navigation", help="registered problem (default: navigation)")
    parser.add_argument("--planner", nargs="+", default=["vopp", "pomcp"], help="planners (default: vopp pomcp)")
    parser.add_argument(
        "--budget", nargs="+", type=float, default=[0.01, 0.1],
        help="planning seconds per step (default: 0.01 0.1; the paper: 0.01 0.05 0.1 1.0)",
    )
    parser.add_argument("--episodes", type=int, default=10, help="episodes per cell (default 10; the paper: 200)")
    parser.add_argument("--problem-kwargs", nargs="*", default=[], metavar="KEY=VALUE", help="problem arguments, e.g. n=20 m=20")
    parser.add_argument(
        "--planner-kwargs", nargs="*", default=[], metavar="[PLANNER.]KEY=VALUE",
        help="planner arguments, e.g. num_particles=1000 pomcp.rollout=heuristic",
    )
    parser.add_argument("--workers", type=int, default=1, help="episode processes (default 1)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first episode (default 0)")
    parser.add_argument("--device", default="cpu", help="device of the env and the planners' models (default cpu)")
    parser.add_argument("--max-steps", type=int, default=None, help="truncate episodes (default: the problem's length)")
    parser.add_argument(
        "--metric", choices=["auto", "return", "success"], default="auto",
        help="headline of the plot (default: success for floor_positioning, else return)",
    )
    parser.add_argument("--out", default=None, help="output folder (default results/bench_<problem>_<time>)")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bars")


def _fail(message: str) -> int:
    print(f"voila bench: {message}")
    return 2


def run(args: argparse.Namespace) -> int:
    from torchrl_voila.envs import make_model
    from torchrl_voila.trainers.evaluation import evaluate, format_table, resolve_planner, planner_uses_budget, summarize

    budgets = [float(b) for b in args.budget]
    if any(not b > 0 for b in budgets):
        return _fail(f"--budget values must be positive seconds, got {budgets}")
    if args.episodes < 1 or args.workers < 1:
        return _fail("--episodes and --workers must be >= 1")
    try:
        problem_kwargs = parse_key_values(args.problem_kwargs)
        planner_kwargs = split_planner_kwargs(args.planner_kwargs, args.planner)
    except ValueError as err:
        return _fail(str(err))
    # Fail before any episode: an unknown problem/planner or bad kwargs should cost nothing.
    try:
        model = make_model(args.problem, **problem_kwargs)
        for name in args.planner:
            resolve_planner(name)
    except (KeyError, ImportError, TypeError, ValueError) as err:
        return _fail(str(err).strip('"'))

    metric = args.metric
    if metric == "auto":
        metric = "success" if args.problem.lower().replace("-", "_") in SUCCESS_HEADLINE_PROBLEMS else "return"
    out = Path(args.out) if args.out else Path("results") / f"bench_{args.problem}_{time.strftime('%Y%m%d-%H%M%S')}"
    out.mkdir(parents=True, exist_ok=True)
    report = {
        "config": {
            "problem": args.problem,
            "problem_kwargs": problem_kwargs,
            "model": model.name,
            "discount": model.discount,
            "max_episode_steps": model.max_episode_steps,
            "planners": list(args.planner),
            "planner_kwargs": planner_kwargs,
            "budgets": budgets,
            "episodes": args.episodes,
            "seed": args.seed,
            "workers": args.workers,
            "device": args.device,
            "max_steps": args.max_steps,
            "metric": metric,
        },
        "cells": [],
    }
    summaries: dict[str, dict[float, dict]] = {}
    progress = not args.no_progress
    for name in args.planner:
        summaries[name] = {}
        uses_budget = planner_uses_budget(name)
        for budget in budgets if uses_budget else budgets[:1]:
            kwargs = dict(planner_kwargs[name])
            if uses_budget:
                kwargs["time_budget"] = budget
            results = evaluate(
                args.problem, name, problem_kwargs=problem_kwargs, planner_kwargs=kwargs,
                episodes=args.episodes, seed=args.seed, workers=args.workers, progress=progress,
                device=args.device, max_steps=args.max_steps,
                desc=f"{name} @ {budget:g} s" if uses_budget else name,
            )
            summary = summarize(results)
            cell_budgets = [budget] if uses_budget else budgets
            for cell_budget in cell_budgets:
                summaries[name][cell_budget] = summary
                report["cells"].append({
                    "planner": name,
                    "budget": cell_budget,
                    "budget_independent": not uses_budget,
                    "summary": summary,
                    "episodes": [r.to_dict() for r in results],
                })
            label = f"{budget:g} s" if uses_budget else "any budget"
            print(
                f"{name} @ {label}: return {summary['mean_return']:.2f} ± {summary['ci95_return']:.2f}, "
                f"success {100 * summary['success_rate']:.0f} %, {summary['mean_steps']:.1f} steps, "
                f"{1000 * summary['mean_planning_time']:.1f} ms planning per step",
                flush=True,
            )
            atomic_write_json(out / "results.json", report)

    tables = (
        f"{model.name}: discounted return (mean ± 95 % CI, {args.episodes} episodes per cell)\n\n"
        + format_table(summaries, metric="return")
        + f"\n\n{model.name}: success rate (± 95 % CI)\n\n"
        + format_table(summaries, metric="success")
        + "\n"
    )
    print()
    print(tables)
    atomic_write(out / "table.md", lambda f: f.write(tables), mode="w")
    flat = {name for name in args.planner if not planner_uses_budget(name)}
    plot = save_plot(summaries, out / "return_vs_budget.png", metric=metric,
                     title=f"{model.name}, {args.episodes} episodes", budget_independent=flat)
    print(f"wrote {out / 'results.json'}, {out / 'table.md'}, {plot}")
    return 0


def save_plot(
    summaries: dict[str, dict[float, dict]],
    path: os.PathLike,
    *,
    metric: str = "return",
    title: str = "",
    budget_independent=(),
) -> Path:
    """Save the headline metric against the budget (log x), one line and CI band per planner.

    Planners in ``budget_independent`` (the random policy) are drawn dashed.
    """
    import matplotlib

    matplotlib.use("Agg")  # files only: no display needed
    import matplotlib.pyplot as plt

    mean_key, ci_key, scale, ylabel = {
        "return": ("mean_return", "ci95_return", 1.0, "discounted return"),
        "success": ("success_rate", "ci95_success", 100.0, "success rate (%)"),
    }[metric]
    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    for name, cells in summaries.items():
        budgets = sorted(cells)
        mean = [scale * cells[b][mean_key] for b in budgets]
        ci = [scale * cells[b][ci_key] for b in budgets]
        style = "--" if name in budget_independent else "-"
        (line,) = ax.plot(budgets, mean, style, marker="o", label=name)
        ax.fill_between(budgets, [m - c for m, c in zip(mean, ci)], [m + c for m, c in zip(mean, ci)],
                        color=line.get_color(), alpha=0.2)
    ax.set_xscale("log")
    ax.set_xlabel("planning time per step (s)")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path = Path(path)
    try:
        atomic_write(path, lambda f: fig.savefig(f, format="png"))
    finally:
        plt.close(fig)
    return path
