"""``voila collect``: random-policy transitions of a problem into a replay buffer on disk.

Example (the paper's data set size; resumable: rerun with a larger ``--transitions``)::

    voila collect --problem floor_positioning --transitions 50000 --out data/floor

``--backend ray --workers N`` collects with TorchRL's ``RayCollector`` (N collector actors on a
Ray cluster) into the same data-set format (docs/distributed.md).
"""
from __future__ import annotations

import argparse

from torchrl_voila.cli.args import add_backend_arguments, backend_from_args, parse_key_values

__all__ = ["configure", "run", "parse_problem_args"]


def parse_problem_args(items: list[str] | None, flag: str = "--problem-arg") -> dict:
    """``["step_size=0.1", "name=x"]`` -> ``{"step_size": 0.1, "name": "x"}`` (see
    :func:`~torchrl_voila.cli.args.parse_key_values`).

    Examples:
        >>> parse_problem_args(["n=20", "noise=0.5", "label=a", "discount=nan"])
        {'n': 20, 'noise': 0.5, 'label': 'a', 'discount': nan}
    """
    return parse_key_values(items, flag=flag)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--problem", default="floor_positioning", help="registered problem name")
    parser.add_argument("--transitions", type=int, default=50_000, help="target data set size (paper: 50000)")
    parser.add_argument("--out", required=True, help="data set folder (created; resumed if it exists)")
    parser.add_argument("--workers", type=int, default=1,
                        help="collector processes (MultiSyncCollector if > 1), or with --backend ray collector actors")
    add_backend_arguments(parser, unit="collector actor")
    parser.add_argument("--envs-per-worker", type=int, default=64, help="batched envs per worker")
    parser.add_argument("--frames-per-batch", type=int, default=4096, help="transitions per committed chunk")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cpu",
                        help="device the envs step on (default cpu); the data set is written from the CPU")
    parser.add_argument("--problem-arg", action="append", metavar="KEY=VALUE", help="problem constructor argument")
    start = parser.add_mutually_exclusive_group()
    start.add_argument("--collect-arg", action="append", metavar="KEY=VALUE",
                        help="problem constructor argument for collection only, on top of the problem's "
                             "exploration_kwargs (e.g. wall_config=1,2 keeps LeggedNavigation's start-anywhere "
                             "region; a start region: initial_x_range=[0.1,1.9]); not inherited by models trained "
                             "on the data (default: the exploration_kwargs alone, or the data set's own when "
                             "resuming)")
    start.add_argument("--task-start", action="store_true",
                        help="collect from the task's own initial belief instead of the problem's exploration start")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def run(args: argparse.Namespace) -> int:
    from torchrl_voila.cli.args import build_model, check_output_folder
    from torchrl_voila.data import collect_transitions

    # Fail before any worker starts, naming the flag; `voila`'s main prints one line.
    problem_kwargs = parse_problem_args(args.problem_arg)
    build_model(args.problem, problem_kwargs, flag="--problem-arg")
    collection_kwargs = None  # the library's default: the exploration start, or a resumed data set's own
    if args.collect_arg:
        from torchrl_voila.envs.registry import problem_class

        # On top of the exploration start, not instead of it, so that `--collect-arg wall_config=1,2`
        # keeps LeggedNavigation's start-anywhere region (its task start would leave most of the scene unseen).
        collection_kwargs = {**problem_class(args.problem).exploration_kwargs,
                             **parse_problem_args(args.collect_arg, "--collect-arg")}
    if collection_kwargs:
        build_model(args.problem, {**problem_kwargs, **collection_kwargs}, flag="--collect-arg")
    for flag, value in (("--transitions", args.transitions), ("--workers", args.workers),
                        ("--envs-per-worker", args.envs_per_worker), ("--frames-per-batch", args.frames_per_batch)):
        if value < 1:
            raise ValueError(f"{flag} must be >= 1, got {value}")
    check_output_folder(args.out, create=False)
    backend = backend_from_args(args)  # a bad --ray-address fails here, before the data set
    collect_transitions(
        args.problem,
        args.transitions,
        args.out,
        problem_kwargs=problem_kwargs,
        collection_kwargs={} if args.task_start else collection_kwargs,
        num_workers=args.workers,
        envs_per_worker=args.envs_per_worker,
        frames_per_batch=args.frames_per_batch,
        seed=args.seed,
        progress=not args.no_progress,
        backend=backend,
        device=args.device,
    )
    return 0
