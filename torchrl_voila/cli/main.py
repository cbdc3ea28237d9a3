"""The ``voila`` command line: one subcommand per module, imported only when used.

Each subcommand module defines ``configure(parser)`` (adds its arguments) and
``run(args) -> int`` (the exit status).

Errors: every failure, a bad flag as much as an exception inside a command, is one line on
stderr, ``voila COMMAND: message``, with exit status 2; ``--debug`` shows the traceback
instead. A command that fails leaves no empty folder behind: an ``--out`` folder it created
and left without a file is removed (never anything that existed before, never a file).
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys
from pathlib import Path

__all__ = ["main", "SUBCOMMANDS", "EXIT_ERROR"]

#: subcommand -> (module, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("torchrl_voila.cli.demo", "run a short episode with the best planner and print its return"),
    "bench": ("torchrl_voila.cli.bench", "planner x problem x budget benchmark (Table I protocol)"),
    "collect": ("torchrl_voila.cli.collect", "collect offline random-policy transitions into a replay buffer"),
    "train": ("torchrl_voila.cli.train", "train VOiLA models (diffusion -> distill -> likelihood)"),
    "train-rl": ("torchrl_voila.cli.train_rl", "train recurrent SAC, the RL baseline (voila bench --planner rsac)"),
    "eval": ("torchrl_voila.cli.eval", "evaluate VOPP with a learned model in the real env"),
}

#: Exit status of every failed command (argparse's own for a bad flag).
EXIT_ERROR = 2

#: Errors whose message is the whole story; anything else also gets its type name.
_USER_ERRORS = (ValueError, TypeError, KeyError, OSError, RuntimeError, ArithmeticError,
                NotImplementedError, ImportError)

#: Arguments naming a path a command writes (a folder, or a file whose folder it makes).
_OUTPUT_ARGS = ("out",)


class _Parser(argparse.ArgumentParser):
    """An argparse parser whose errors are one line (``voila bench: argument --budget: ...``)."""

    def error(self, message: str):
        self.exit(EXIT_ERROR, f"{self.prog}: {message} (see {self.prog} --help)\n")


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    parser = _Parser(prog="voila", description="torchrl_voila command line")
    parser.add_argument("--debug", action="store_true", help="show the full traceback of an error")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        sp = sub.add_parser(name, help=help_text, description=help_text)
        # SUPPRESS: a subcommand's default must not override `voila --debug COMMAND`.
        sp.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                        help="show the full traceback of an error")
        if only is None or only == name:
            importlib.import_module(module_name).configure(sp)
    return parser


def _one_line(err: BaseException) -> str:
    """The exception's message on one line (KeyError's quotes dropped)."""
    text = err.args[0] if isinstance(err, KeyError) and len(err.args) == 1 else str(err)
    text = "; ".join(line.strip() for line in str(text).splitlines() if line.strip())
    if not isinstance(err, _USER_ERRORS) or not text:
        text = f"{type(err).__name__}: {text}" if text else type(err).__name__
    return text


def _new_paths(args: argparse.Namespace) -> list[Path]:
    """For each output argument, the outermost folder of its path that does not exist yet."""
    found = []
    for name in _OUTPUT_ARGS:
        value = getattr(args, name, None)
        if not value:
            continue
        path = Path(value).absolute()
        outermost = None
        while not path.exists() and path != path.parent:
            outermost, path = path, path.parent
        if outermost is not None:
            found.append(outermost)
    return found


def _remove_if_empty(root: Path) -> None:
    """Remove ``root`` if it is a folder tree holding no file (bottom-up, ``rmdir`` only)."""
    if not root.is_dir():
        return
    for folder, _, files in os.walk(root):
        if files:
            return
    for folder, _, _ in sorted(os.walk(root), key=lambda entry: -len(entry[0])):
        try:
            os.rmdir(folder)
        except OSError:  # something appeared meanwhile: keep it
            return


def main(argv: list[str] | None = None) -> int:
    # TorchRL logs every storage it allocates at INFO, which buries the command's own output;
    # it reads this variable when first imported, here and in every worker process we spawn.
    # Set RL_LOGGING_LEVEL=INFO to see those lines again.
    os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    command = command if command in SUBCOMMANDS else None
    parser = build_parser(only=command)
    try:
        args = parser.parse_args(argv)
    except SystemExit as done:  # --help (0) or a bad flag (2, its one line already printed)
        return done.code if isinstance(done.code, int) else EXIT_ERROR
    if args.command is None:
        parser.print_help()
        return EXIT_ERROR
    created = _new_paths(args)
    status = EXIT_ERROR
    try:
        if getattr(args, "device", None) is not None:
            from torchrl_voila.envs.validation import check_device

            check_device(args.device, "--device")
        module = importlib.import_module(SUBCOMMANDS[args.command][0])
        status = int(module.run(args) or 0)
    except KeyboardInterrupt:
        print(f"voila {args.command}: interrupted", file=sys.stderr)
        status = 130
    except Exception as err:  # noqa: BLE001 - every error becomes one line (or, --debug, a traceback)
        if args.debug:
            raise
        print(f"voila {args.command}: {_one_line(err)}", file=sys.stderr)
        status = EXIT_ERROR
    finally:
        if status != 0:
            for path in created:
                _remove_if_empty(path)
    return status


if __name__ == "__main__":
    sys.exit(main())
