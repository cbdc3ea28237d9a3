"""``voila bench``: planner x budget benchmark of one problem (the paper's Table I protocol).

For every planner and every planning budget (seconds per step) it runs ``--episodes``
episodes through :func:`torchrl_voila.trainers.evaluation.evaluate` (episode ``i`` seeded
``seed + i``, so every planner meets the same start states), then prints a markdown table of
the mean discounted return with its 95 % confidence interval and one of the success rate, and
writes to ``--out``:

* ``results.json``: the configuration, one summary per cell and every episode's result
  (rewritten atomically after every episode, the cell being played under ``"in_progress"``,
  so an interrupted run keeps what it finished; ``--resume`` plays only what it lacks);
* ``table.md``: the printed tables;
* ``return_vs_budget.png``: the headline metric against the budget (log x), one line per
  planner with its confidence band. The headline is the success rate for
  ``floor_positioning`` and the discounted return otherwise (``--metric`` overrides);
* with ``--render`` (robot problems): ``episode_<planner>_<budget>s.png``, each cell's first
  episode replayed and drawn (:mod:`torchrl_voila.cli.render`).

Planners without a budget (``random``) run once and fill every budget column.

Example (the paper's full Navigation row; the defaults finish in minutes on a laptop CPU)::

    voila bench --problem navigation --planner vopp pomcp --budget 0.01 0.05 0.1 1.0 --episodes 200

``--backend ray`` runs the episodes as Ray tasks on a cluster (``--ray-address``, default a
new local one), ``--workers`` of them at once, with the same results (docs/distributed.md).
"""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

from torchrl_voila.cli.args import add_backend_arguments, backend_from_args, parse_key_values
from torchrl_voila.io.atomic import atomic_write, atomic_write_json

__all__ = ["configure", "run", "parse_key_values"]

SUCCESS_HEADLINE_PROBLEMS = ("floor_positioning",)
#: The floor of every table: each other planner's paired difference to it is reported.
BASELINE_PLANNER = "greedy"


def paired_tables(cells: list[dict], *, baseline: str = BASELINE_PLANNER) -> str:
    """A markdown table of every planner's paired return difference to ``baseline`` per budget
    (mean ± 95 % CI over the seeds both ran); empty when ``baseline`` did not run.

    Examples:
        >>> episode = lambda seed, ret: {"seed": seed, "discounted_return": ret, "undiscounted_return": 0.0,
        ...     "num_steps": 1, "terminated": True, "success": True, "planning_time": 0.1, "wall_time": 1.0}
        >>> cells = [{"planner": "greedy", "budget": 0.1, "episodes": [episode(0, 1.0), episode(1, 2.0)]},
        ...          {"planner": "vopp", "budget": 0.1, "episodes": [episode(0, 2.0), episode(1, 3.5)]}]
        >>> print(paired_tables(cells))
        <BLANKLINE>
        paired return difference to greedy (same seeds, mean ± 95 % CI)
        <BLANKLINE>
        | Planner | 0.1 s |
        |---|---|
        | vopp - greedy | 1.25 ± 0.49 (2 pairs) |
        <BLANKLINE>
    """
    from torchrl_voila.trainers.evaluation import EpisodeResult, paired_difference

    floor = {cell["budget"]: cell for cell in cells if cell["planner"] == baseline}
    others = [cell for cell in cells if cell["planner"] != baseline and cell["budget"] in floor]
    if not others:
        return ""
    budgets = sorted({cell["budget"] for cell in others})
    rows: dict[str, dict[float, str]] = {}
    for cell in others:
        difference = paired_difference([EpisodeResult.from_dict(e) for e in cell["episodes"]],
                                       [EpisodeResult.from_dict(e) for e in floor[cell["budget"]]["episodes"]])
        rows.setdefault(cell["planner"], {})[cell["budget"]] = (
            f"{difference['mean']:.2f} ± {difference['ci95']:.2f} ({difference['pairs']} pairs)")
    lines = [f"\npaired return difference to {baseline} (same seeds, mean ± 95 % CI)\n",
             "| " + " | ".join(["Planner"] + [f"{b:g} s" for b in budgets]) + " |",
             "|" + "---|" * (len(budgets) + 1)]
    for name, by_budget in rows.items():
        lines.append("| " + " | ".join([f"{name} - {baseline}"] + [by_budget.get(b, "-") for b in budgets]) + " |")
    return "\n".join(lines) + "\n"


#: Settings that change how a bench runs, not its results: a run may resume with others.
RUN_ONLY_SETTINGS = ("workers", "backend")


def resumable_cells(path: Path, config: dict) -> dict[tuple[str, float], list[dict]]:
    """The episodes of an earlier ``results.json`` that a run of ``config`` can keep, by
    ``(planner, budget)`` (empty when there is no file).

    Raises ValueError when the file is not a bench report or was written with other settings
    (``--workers`` and ``--backend`` aside), so two experiments' episodes never mix.

    Examples:
        >>> import json, tempfile
        >>> path = Path(tempfile.mkdtemp()) / "results.json"
        >>> config = {"problem": "tiger", "episodes": 3, "workers": 1, "backend": "local"}
        >>> path.write_text(json.dumps({"config": config, "cells": [],
        ...     "in_progress": {"planner": "vopp", "budget": 0.1, "episodes": [{"seed": 0}]}}))  # doctest: +ELLIPSIS
        1...
        >>> resumable_cells(path, {**config, "workers": 4, "backend": "ray"})
        {('vopp', 0.1): [{'seed': 0}]}
        >>> resumable_cells(path, {**config, "episodes": 5})
        Traceback (most recent call last):
        ...
        ValueError: --resume: ... was written with other settings (episodes differ); pass another --out or drop --resume
    """
    if not path.is_file():
        return {}
    try:
        previous = json.loads(path.read_text())
        wanted = json.loads(json.dumps(config))  # as the file holds it (tuples become lists)
        different = sorted(key for key in set(wanted) | set(previous["config"])
                           if key not in RUN_ONLY_SETTINGS and previous["config"].get(key) != wanted.get(key))
        cells = {(cell["planner"], float(cell["budget"])): cell["episodes"]
                 for cell in [*previous["cells"], previous.get("in_progress")] if cell}
    except (ValueError, KeyError, TypeError, AttributeError) as err:
        raise ValueError(f"--resume: {path} is not a results file of `voila bench` ({err!r})") from err
    if different:
        raise ValueError(f"--resume: {path} was written with other settings ({', '.join(different)} differ); "
                         "pass another --out or drop --resume")
    return cells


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
    parser.add_argument("--env-kwargs", nargs="*", default=[], metavar="KEY=VALUE",
                        help="arguments of the env only, on top of --problem-kwargs: the world played, while the "
                             "planners' model keeps the problem's (its prior), e.g. wall_config=3")
    parser.add_argument(
        "--planner-kwargs", nargs="*", default=[], metavar="[PLANNER.]KEY=VALUE",
        help="planner arguments, e.g. num_particles=1000 pomcp.rollout=heuristic",
    )
    parser.add_argument("--workers", type=int, default=1,
                        help="episode processes, or with --backend ray episode tasks at once (default 1)")
    add_backend_arguments(parser)
    parser.add_argument("--seed", type=int, default=0, help="seed of the first episode (default 0)")
    parser.add_argument("--device", default="cpu", help="device of the env and the planners' models (default cpu)")
    parser.add_argument("--max-steps", type=int, default=None, help="truncate episodes (default: the problem's length)")
    parser.add_argument(
        "--metric", choices=["auto", "return", "success"], default="auto",
        help="headline of the plot (default: success for floor_positioning, else return)",
    )
    parser.add_argument("--out", default=None, help="output folder (default results/bench_<problem>_<time>)")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    parser.add_argument("--resume", action="store_true",
                        help="keep the episodes already in OUT/results.json (an interrupted run of the same settings; "
                             "--workers and --backend may differ) and play only the missing ones")
    parser.add_argument("--render", action="store_true",
                        help="robot problems: also write OUT/episode_<planner>_<budget>s.png, the first episode "
                             "of each cell from above with its trajectory and camera frames or lidar scan")


def run(args: argparse.Namespace) -> int:
    from torchrl_voila.cli.args import build_model, build_policy, check_output_folder
    from torchrl_voila.envs.validation import check_budget
    from torchrl_voila.trainers.evaluation import (EpisodeResult, evaluate, format_table, planner_uses_budget,
                                                   summarize)

    # Errors are raised, naming the flag; `voila`'s main prints them as one line on stderr.
    budgets = [check_budget("", b, "--budget") for b in args.budget]
    for flag, value in (("--episodes", args.episodes), ("--workers", args.workers)):
        if value < 1:
            raise ValueError(f"{flag} must be >= 1, got {value}")
    problem_kwargs = parse_key_values(args.problem_kwargs)
    planner_kwargs = split_planner_kwargs(args.planner_kwargs, args.planner)
    # Fail before any episode: an unknown problem/planner or bad kwargs should cost nothing.
    model = build_model(args.problem, problem_kwargs, flag="--problem-kwargs")
    env_kwargs = parse_key_values(args.env_kwargs, flag="--env-kwargs")
    if env_kwargs:
        build_model(args.problem, {**problem_kwargs, **env_kwargs}, flag="--env-kwargs")
    if getattr(args, "render", False):
        from torchrl_voila.cli.render import check_renderable

        check_renderable(model, args.problem)
    for name in args.planner:
        build_policy(name, model, {**planner_kwargs[name], "time_budget": budgets[0]}, given=planner_kwargs[name])

    backend = backend_from_args(args)  # a bad --ray-address fails here, before the output folder

    metric = args.metric
    if metric == "auto":
        metric = "success" if args.problem.lower().replace("-", "_") in SUCCESS_HEADLINE_PROBLEMS else "return"
    out = Path(args.out) if args.out else Path("results") / f"bench_{args.problem}_{time.strftime('%Y%m%d-%H%M%S')}"
    out = check_output_folder(out)
    report = {
        "config": {
            "problem": args.problem,
            "problem_kwargs": problem_kwargs,
            **({"env_kwargs": env_kwargs} if env_kwargs else {}),  # absent when unused: older results still resume
            "model": model.name,
            "discount": model.discount,
            "max_episode_steps": model.max_episode_steps,
            "planners": list(args.planner),
            "planner_kwargs": planner_kwargs,
            "budgets": budgets,
            "episodes": args.episodes,
            "seed": args.seed,
            "workers": args.workers,
            "backend": args.backend,
            "device": args.device,
            "max_steps": args.max_steps,
            "metric": metric,
        },
        "cells": [],
        "in_progress": None,
    }
    previous = resumable_cells(out / "results.json", report["config"]) if args.resume else {}
    summaries: dict[str, dict[float, dict]] = {}
    progress = not args.no_progress
    for name in args.planner:
        summaries[name] = {}
        uses_budget = planner_uses_budget(name)
        for budget in budgets if uses_budget else budgets[:1]:
            kwargs = dict(planner_kwargs[name])
            if uses_budget:
                kwargs["time_budget"] = budget
            completed = [EpisodeResult.from_dict(e) for e in previous.get((name, budget), [])]
            partial = {"planner": name, "budget": budget, "episodes": [r.to_dict() for r in completed]}
            report["in_progress"] = partial

            def stream(result, partial=partial) -> None:
                partial["episodes"].append(result.to_dict())
                atomic_write_json(out / "results.json", report)

            results = evaluate(
                args.problem, name, problem_kwargs=problem_kwargs, planner_kwargs=kwargs,
                episodes=args.episodes, seed=args.seed, workers=args.workers, progress=progress,
                device=args.device, max_steps=args.max_steps, backend=backend, env_kwargs=env_kwargs,
                desc=f"{name} @ {budget:g} s" if uses_budget else name, completed=completed, on_result=stream,
            )
            report["in_progress"] = None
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
                f"{1000 * summary['mean_planning_time']:.1f} ms planning + "
                f"{1000 * summary['mean_belief_update_time']:.1f} ms belief update per step",
                flush=True,
            )
            atomic_write_json(out / "results.json", report)
            if getattr(args, "render", False):
                from torchrl_voila.cli.render import render_first_episode

                picture = render_first_episode(
                    args.problem, problem_kwargs, name, kwargs, seed=args.seed, device=args.device,
                    max_steps=args.max_steps, path=out / f"episode_{name}_{budget:g}s.png", env_kwargs=env_kwargs)
                print(f"wrote {picture}", flush=True)

    tables = (
        f"{model.name}: discounted return (mean ± 95 % CI, {args.episodes} episodes per cell)\n\n"
        + format_table(summaries, metric="return")
        + f"\n\n{model.name}: success rate (± 95 % CI)\n\n"
        + format_table(summaries, metric="success")
        + "\n"
        + paired_tables(report["cells"], baseline=BASELINE_PLANNER)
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
