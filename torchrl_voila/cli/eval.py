"""``voila eval``: VOPP planning with a learned model, scored in the real env.

The planner plans and filters with the run's :class:`~torchrl_voila.envs.LearnedPOMDPModel`
(learned transitions, observations and likelihood; the evaluated problem's rewards, initial
belief and heuristic); episodes run in the real problem's env through the evaluation harness
(:func:`~torchrl_voila.trainers.evaluation.evaluate`). Prints the success rate and the mean
discounted return with 95 % CIs and writes them, with every episode, to a JSON file::

    voila eval --run runs/floor --problem floor_positioning --episodes 100 --budget 1.0

The file is rewritten (atomically) after every finished episode with ``"complete": false``,
so an interrupted run loses only the episodes in progress; ``--resume`` plays only the seeds
that file lacks, provided it was written with the same settings. ``--backend ray`` plays the
episodes as Ray tasks (same results, same file; the model's path must be readable on every
node): see docs/distributed.md.
"""
from __future__ import annotations

import argparse
import functools
import json
import sys
from pathlib import Path

__all__ = ["configure", "run", "load_learned_model"]


def configure(parser: argparse.ArgumentParser) -> None:
    from torchrl_voila.cli.args import add_backend_arguments

    parser.add_argument("--run", required=True, help="run folder of `voila train` (or a learned_model.pt file)")
    parser.add_argument("--problem", default=None, help="problem to evaluate on (default: the one trained on)")
    parser.add_argument("--problem-arg", action="append", metavar="KEY=VALUE", help="problem constructor argument")
    parser.add_argument("--env-arg", action="append", metavar="KEY=VALUE",
                        help="constructor argument of the env only, on top of the problem's: the world played, while "
                             "the planner's model keeps the problem's (its prior); e.g. --env-arg wall_config=3 "
                             "--problem-arg wall_config=None plays layout 3 with a belief over all five")
    parser.add_argument("--episodes", type=int, default=20, help="episodes (paper: 100)")
    parser.add_argument("--budget", type=float, default=0.1, help="planning time per step in seconds (paper: 1.0)")
    parser.add_argument("--num-simulations", type=int, default=None, help="VOPP simulations per iteration")
    parser.add_argument("--num-particles", type=int, default=None, help="belief particles")
    parser.add_argument("--num-iterations", type=int, default=None,
                        help="VOPP iterations per step (default: as many as the budget allows); fixed "
                             "iterations make results repeat exactly, on any backend, with the budget as a cap")
    parser.add_argument("--rejuvenation-scale", type=float, default=None,
                        help="the filter's learned-model roughening, a fraction of each state feature's std "
                             "(default: the model's, 0.03; 0 turns it off)")
    parser.add_argument("--likelihood-exponent", type=float, default=None,
                        help="the power beta of the tempered learned likelihood exp(l)^beta, in (0, 1] "
                             "(default: the model's, 0.3; 1 is the likelihood as trained)")
    parser.add_argument("--observation-check", type=float, default=None,
                        help="tolerance, in observation feature stds, beyond which a state whose f_Z "
                             "prediction misses the observation is penalised (default: the model's; 0 turns it off)")
    parser.add_argument("--observation-check-penalty", type=float, default=None,
                        help="nats taken off a state that misses by twice the tolerance or more (default: the model's)")
    parser.add_argument("--transition-temperature", type=float, default=None,
                        help="scale of f_T's noise in [0, 1] (default: the model's, 1; 0 draws the central, "
                             "deterministic transition)")
    parser.add_argument("--workers", type=int, default=1,
                        help="episode worker processes, or with --backend ray episode tasks at once")
    add_backend_arguments(parser)
    parser.add_argument("--seed", type=int, default=0, help="seed of the first episode")
    parser.add_argument("--device", default=None, help="cpu (default) or cuda")
    parser.add_argument("--out", default=None, help="results JSON (default RUN/eval_<problem>_<budget>s.json), "
                        "rewritten after every episode so an interrupted run keeps what it played")
    parser.add_argument("--force", action="store_true",
                        help="overwrite an existing --out file, or with --resume drop its episodes outside "
                             "--seed/--episodes (default: refuse, so no results are lost)")
    parser.add_argument("--resume", action="store_true",
                        help="keep the episodes already in --out (from an interrupted run of the same settings) "
                             "and play only the missing ones")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.add_argument("--render", default=None, metavar="PNG",
                        help="robot problems: also write the first episode (seed --seed) from above with its "
                             "trajectory and camera frames or lidar scan to this PNG")


def load_learned_model(path: str, problem: str, problem_kwargs: dict, device: str | None,
                       inference_options: dict | None = None):
    """The learned model at ``path`` with ``problem`` as its task (a picklable factory's body).

    ``inference_options`` override the saved :data:`~torchrl_voila.envs.learned_persistence.INFERENCE_OPTIONS`.
    """
    from torchrl_voila.envs import LearnedPOMDPModel, make_model

    kwargs = dict(problem_kwargs)
    if device is not None:
        kwargs.setdefault("device", device)
    return LearnedPOMDPModel.load(path, make_model(problem, **kwargs), device=device, **(inference_options or {}))


def run(args: argparse.Namespace) -> int:
    from torchrl_voila.cli.args import backend_from_args, build_model, check_output_file
    from torchrl_voila.cli.collect import parse_problem_args
    from torchrl_voila.envs.validation import check_budget
    from torchrl_voila.io.atomic import atomic_write_json
    from torchrl_voila.envs import LearnedPOMDPModel
    from torchrl_voila.envs.learned_persistence import INFERENCE_OPTIONS
    from torchrl_voila.trainers.evaluation import evaluate, summarize

    try:
        from torchrl_voila.planners import VOPPPlanner  # noqa: F401
    except ImportError as err:
        print(f"voila eval: the VOPP planner is not available in this installation ({err})", file=sys.stderr)
        return 2
    run_path = Path(args.run)
    model_path = run_path / "learned_model.pt" if run_path.is_dir() else run_path
    if not model_path.is_file():
        print(f"voila eval: no learned model at {model_path}; run `voila train --out {args.run}` first",
              file=sys.stderr)
        return 2
    args.inference_options = {name: getattr(args, name) for name in INFERENCE_OPTIONS if getattr(args, name) is not None}
    # validates the file and the flags before any episode; carries the inference options as the
    # workers will use them
    try:
        saved = LearnedPOMDPModel.load(model_path, **args.inference_options)
    except ValueError as err:  # a flag out of range (the constructor names it)
        print(f"voila eval: {err}", file=sys.stderr)
        return 2
    recorded = saved.problem or {}
    problem = args.problem or recorded.get("name")
    if problem is None:
        print(f"voila eval: {model_path} records no problem; pass --problem", file=sys.stderr)
        return 2
    problem_kwargs = parse_problem_args(args.problem_arg)
    if args.problem is None and not args.problem_arg:
        problem_kwargs = dict(recorded.get("kwargs", {}))
    problem_model = build_model(problem, problem_kwargs, flag="--problem-arg")  # a bad argument fails here, named
    env_kwargs = parse_problem_args(args.env_arg, "--env-arg") if args.env_arg else {}
    if env_kwargs:
        build_model(problem, {**problem_kwargs, **env_kwargs}, flag="--env-arg")
    args.env_kwargs = env_kwargs
    if getattr(args, "render", None):
        from torchrl_voila.cli.render import check_renderable

        check_renderable(problem_model, problem)
        check_output_file(args.render, flag="--render")

    planner_kwargs = {"time_budget": check_budget("", args.budget, "--budget")}
    if args.num_simulations is not None:
        planner_kwargs["num_simulations"] = args.num_simulations
    if args.num_particles is not None:
        planner_kwargs["num_particles"] = args.num_particles
    if args.num_iterations is not None:
        planner_kwargs["num_iterations"] = args.num_iterations
    out = Path(args.out) if args.out else (model_path.parent / f"eval_{problem}_{args.budget:g}s.json")
    check_output_file(out, flag="--out")  # before the first episode, not after it
    settings = {
        "model": str(model_path),
        "model_checksum": saved.checksum,  # a retrained model at the same path is another experiment
        "problem": problem,
        "problem_kwargs": problem_kwargs,
        **({"env_kwargs": env_kwargs} if env_kwargs else {}),  # absent when unused: older results still resume
        "planner": "vopp",
        "planner_kwargs": planner_kwargs,
        **{name: getattr(saved, name) for name in INFERENCE_OPTIONS},  # the values the model used
        "seed": args.seed,
    }
    if not args.resume and not args.force and _holds_episodes(out):
        print(f"voila eval: {out} already holds results; pass --resume to continue them, --force to overwrite "
              "them, or another --out", file=sys.stderr)
        return 2
    try:
        completed = _resumed_episodes(out, settings, args.seed, args.episodes, args.force) if args.resume else []
    except ValueError as err:
        print(f"voila eval: cannot resume: {err}", file=sys.stderr)
        return 2
    finished = {r.seed: r for r in completed}

    def write(complete: bool) -> None:
        episodes = [finished[s] for s in sorted(finished)]
        atomic_write_json(out, {**settings, "complete": complete, "episodes_planned": args.episodes,
                                "summary": summarize(episodes) if episodes else None,
                                "episodes": [r.to_dict() for r in episodes]})

    def on_result(result) -> None:
        finished[result.seed] = result
        write(complete=False)

    backend = backend_from_args(args)  # a bad --ray-address fails here, before any episode
    if completed:
        print(f"resuming: {len(completed)} of {args.episodes} episodes already in {out}")
    try:
        results = _evaluate(evaluate, problem, problem_kwargs, planner_kwargs, model_path, args,
                            completed=completed, on_result=on_result, backend=backend)
    except NotImplementedError as err:  # e.g. a planner without continuous-observation support
        print(f"voila eval: VOPP cannot plan with this model: {err}", file=sys.stderr)
        return 2
    summary = summarize(results)
    print(
        f"{problem}: VOPP with the learned model at {args.budget:g} s/step, {summary['episodes']} episodes: "
        f"success {100 * summary['success_rate']:.1f} % ± {100 * summary['ci95_success']:.1f}, "
        f"return {summary['mean_return']:.2f} ± {summary['ci95_return']:.2f} "
        f"({summary['mean_steps']:.1f} steps per episode)"
    )
    write(complete=True)
    print(f"results written to {out}")
    if getattr(args, "render", None):
        from torchrl_voila.cli.render import render_first_episode

        picture = render_first_episode(
            problem, problem_kwargs, "vopp", planner_kwargs, seed=args.seed, device=args.device, path=Path(args.render),
            env_kwargs=env_kwargs,
            planner_model=functools.partial(load_learned_model, str(model_path), problem, problem_kwargs, args.device,
                                            args.inference_options))
        print(f"first episode drawn to {picture}")
    return 0


def _holds_episodes(out: Path) -> bool:
    """Whether ``out`` exists as anything but an empty results file (which nothing is lost by replacing)."""
    if not out.exists():
        return False
    try:
        return bool(json.loads(out.read_text()).get("episodes"))
    except (OSError, ValueError, AttributeError):
        return True  # not ours, or unreadable: never overwrite it silently


def _resumed_episodes(out: Path, settings: dict, seed: int, episodes: int, force: bool = False) -> list:
    """The episodes of an earlier run's ``out`` file that this run can keep (none if no file).

    Raises ValueError when the file was written with other settings (its episodes would mix
    two experiments, e.g. another model at the same path: ``model_checksum``), cannot be
    read, or holds episodes outside ``seed .. seed + episodes - 1`` that rewriting it would
    drop (unless ``force``).
    """
    from torchrl_voila.trainers.evaluation import EpisodeResult

    if not out.is_file():
        return []
    try:
        previous = json.loads(out.read_text())
        settings = json.loads(json.dumps(settings))  # as the file holds them (tuples become lists)
        different = sorted(key for key, value in settings.items() if previous.get(key) != value)
        records = [EpisodeResult.from_dict(e) for e in previous["episodes"]]
    except (json.JSONDecodeError, KeyError, TypeError, AttributeError) as err:
        raise ValueError(f"{out} is not a results file of `voila eval` ({err!r})") from err
    if different:
        raise ValueError(f"{out} was written with other settings ({', '.join(different)} differ); "
                         "pass another --out or drop --resume")
    wanted = range(seed, seed + episodes)
    dropped = sorted(r.seed for r in records if r.seed not in wanted)
    if dropped and not force:
        raise ValueError(f"{out} holds {len(dropped)} episode(s) outside seeds {seed}..{seed + episodes - 1} "
                         f"(seeds {dropped[:5]}{'...' if len(dropped) > 5 else ''}) that rewriting it would drop; "
                         "raise --episodes to keep them, or pass --force to drop them")
    return [r for r in records if r.seed in wanted]


def _evaluate(evaluate, problem, problem_kwargs, planner_kwargs, model_path, args, completed=(), on_result=None,
              backend="local"):
    """Run the harness: the real problem's env, VOPP planning with the learned model."""
    return evaluate(
        problem,
        "vopp",
        problem_kwargs=problem_kwargs,
        planner_kwargs=planner_kwargs,
        episodes=args.episodes,
        seed=args.seed,
        workers=args.workers,
        progress=not args.no_progress,
        device=args.device,
        planner_model=functools.partial(load_learned_model, str(model_path), problem, problem_kwargs, args.device,
                                        args.inference_options),
        desc=f"VOPP + learned model on {problem}",
        env_kwargs=getattr(args, "env_kwargs", None),
        completed=completed,
        on_result=on_result,
        backend=backend,
    )
