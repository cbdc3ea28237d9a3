"""The ``voila`` command line: one subcommand per module, imported only when used.

Each subcommand module defines ``configure(parser)`` (adds its arguments) and
``run(args) -> int`` (the exit status).
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

__all__ = ["main", "SUBCOMMANDS"]

#: subcommand -> (module, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("torchrl_voila.cli.demo", "run a short episode with the best planner and print its return"),
    "bench": ("torchrl_voila.cli.bench", "planner x problem x budget benchmark (Table I protocol)"),
    "collect": ("torchrl_voila.cli.collect", "collect offline random-policy transitions into a replay buffer"),
    "train": ("torchrl_voila.cli.train", "train VOiLA models (diffusion -> distill -> likelihood)"),
    "eval": ("torchrl_voila.cli.eval", "evaluate VOPP with a learned model in the real env"),
}


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="voila", description="torchrl_voila command line")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        sp = sub.add_parser(name, help=help_text, description=help_text)
        if only is None or only == name:
            importlib.import_module(module_name).configure(sp)
    return parser


def main(argv: list[str] | None = None) -> int:
    # TorchRL logs every storage it allocates at INFO, which buries the command's own output;
    # it reads this variable when first imported, here and in every worker process we spawn.
    # Set RL_LOGGING_LEVEL=INFO to see those lines again.
    os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")
    argv = list(sys.argv[1:] if argv is None else argv)
    command = argv[0] if argv and argv[0] in SUBCOMMANDS else None
    parser = build_parser(only=command)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    module = importlib.import_module(SUBCOMMANDS[args.command][0])
    return int(module.run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
