"""Argument helpers shared by the ``voila`` subcommands: ``KEY=VALUE`` parsing, building the
problem and the planners with errors that name the flag, and output-path checks.

Every check raises an ordinary exception (``ValueError``, ``OSError``) whose message starts
with the flag it is about; :func:`torchrl_voila.cli.main.main` prints it as one line.
"""
from __future__ import annotations

import ast
import json
import math
import os
import tempfile
from pathlib import Path

__all__ = ["parse_key_values", "build_model", "build_policy", "check_output_folder", "check_output_file",
           "add_backend_arguments", "backend_from_args"]

#: Spellings of the non-finite floats, which neither Python literals nor JSON have.
_NON_FINITE = {"nan": math.nan, "inf": math.inf, "+inf": math.inf, "-inf": -math.inf,
               "infinity": math.inf, "+infinity": math.inf, "-infinity": -math.inf}
_JSON_WORDS = {"true": True, "false": False, "null": None}


def parse_value(text: str):
    """A ``KEY=VALUE`` value: a Python or JSON literal, ``nan``/``inf``, else the string itself.

    Numbers become numbers (so a constructor's range check sees ``nan`` as a float, not the
    string ``"nan"``); lists and tuples such as ``[0.1,1.9]`` become lists and tuples.

    Examples:
        >>> [parse_value(t) for t in ("20", "0.5", "1e-3", "nan", "-inf", "true", "[0.1,1.9]", "heuristic")]
        [20, 0.5, 0.001, nan, -inf, True, [0.1, 1.9], 'heuristic']
    """
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError, MemoryError, RecursionError):
        pass
    word = text.strip().lower()
    if word in _NON_FINITE:
        return _NON_FINITE[word]
    if word in _JSON_WORDS:
        return _JSON_WORDS[word]
    try:
        return json.loads(text)
    except ValueError:
        return text  # a bare word: keep it as a string


def parse_key_values(items: list[str] | None, *, flag: str = "--problem-kwargs") -> dict:
    """Parse ``["n=20", "name=x", "rate=0.1"]`` into a dict (values by :func:`parse_value`).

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
        if not sep or not key.strip():
            raise ValueError(f"{flag} expects KEY=VALUE items, got {item!r}")
        out[key.strip()] = parse_value(text)
    return out


def _render(kwargs: dict) -> str:
    return " ".join(f"{key}={value!r}" for key, value in kwargs.items())


def build_model(problem: str, kwargs: dict, *, flag: str):
    """``make_model(problem, **kwargs)``, its errors prefixed by the flag that set them.

    Examples:
        >>> build_model("tiger", {"discount": float("nan")}, flag="--problem-kwargs")
        Traceback (most recent call last):
        ...
        ValueError: --problem-kwargs: Tiger: discount must be a finite number in (0, 1], got nan
    """
    from torchrl_voila.envs import make_model

    try:
        return make_model(problem, **kwargs)
    except KeyError as err:  # an unknown problem name
        raise ValueError(f"--problem: {err.args[0] if err.args else err}") from err
    except TypeError as err:  # an unknown or missing keyword
        raise ValueError(f"{flag} {_render(kwargs)}: {err}") from err
    except ValueError as err:
        raise ValueError(f"{flag}: {err}") from err


def build_policy(planner: str, model, kwargs: dict, *, flag: str = "--planner-kwargs", given: dict | None = None):
    """Build ``planner`` on ``model`` once, so bad planner arguments fail before any episode.

    ``given``: the arguments the user wrote under ``flag`` (default ``kwargs``), quoted in errors.
    """
    from torchrl_voila.trainers.evaluation import build_planner

    try:
        return build_planner(planner, model, **kwargs)
    except KeyError as err:  # an unknown planner name
        raise ValueError(f"--planner: {err.args[0] if err.args else err}") from err
    except TypeError as err:
        raise ValueError(f"{flag} {_render(kwargs if given is None else given)}: {planner}: {err}") from err
    except ValueError as err:
        raise ValueError(f"{flag}: {planner}: {err}") from err


def _probe(folder: Path, flag: str, path: Path) -> None:
    """Create ``folder`` if needed and write and delete a file in it (works as root too)."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".voila-probe-"):
            pass
    except OSError as err:
        raise OSError(f"{flag} {path}: cannot write there ({err.strerror or err})") from None


def check_output_folder(path: str | os.PathLike, *, flag: str = "--out", create: bool = True) -> Path:
    """An output folder that exists or can be made, and is writable; a file is refused.

    With ``create`` the folder is made and a probe file written and deleted in it (``voila``'s
    ``main`` removes the folder again if the command then fails and leaves it empty);
    without, only a file in its place is refused (for commands that make the folder their way).
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{flag} {path} is a file, not a folder; give a folder path")
    if create:
        _probe(path, flag, path)
    return path


def check_output_file(path: str | os.PathLike, *, flag: str = "--out") -> Path:
    """An output file whose folder is writable (checked before any work); a folder is refused."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{flag} {path} is a folder; give a file path (e.g. {path / 'results.json'})")
    if path.parent.exists() and not path.parent.is_dir():
        raise ValueError(f"{flag} {path}: {path.parent} is a file, not a folder")
    _probe(path.parent, flag, path)
    return path


def add_backend_arguments(parser, *, unit: str = "episode task") -> None:
    """``--backend local|ray``, ``--ray-address`` and each Ray worker's ``--cpus-per-worker`` and
    ``--gpus-per-worker`` (``unit``: what one Ray worker is, for the help)."""
    parser.add_argument("--backend", choices=["local", "ray"], default="local",
                        help="local: this machine's processes (default); ray: a Ray cluster "
                             "(pip install \"torchrl_voila[ray]\"; see docs/distributed.md)")
    parser.add_argument("--ray-address", default=None, metavar="HOST:PORT",
                        help="with --backend ray: the cluster's head (what `ray start --head` prints, ray://HOST:PORT "
                             "or auto); default: start a local cluster")
    parser.add_argument("--cpus-per-worker", type=float, default=1.0,
                        help=f"with --backend ray: CPUs each {unit} reserves (default 1)")
    parser.add_argument("--gpus-per-worker", type=float, default=0.0,
                        help=f"with --backend ray: GPUs each {unit} reserves, e.g. 0.25 (default 0)")


def backend_from_args(args, *, connect: bool = True):
    """``"local"``, or the :class:`~torchrl_voila._ray.RayBackend` the flags describe, connected
    (with ``connect``) so that a bad ``--ray-address`` fails before any work.

    Examples:
        >>> import argparse
        >>> parser = argparse.ArgumentParser()
        >>> add_backend_arguments(parser)
        >>> backend_from_args(parser.parse_args([]))
        'local'
        >>> backend_from_args(parser.parse_args(["--backend", "ray", "--gpus-per-worker", "0.5"]), connect=False)
        RayBackend(address=None, num_cpus=1.0, num_gpus=0.5, max_retries=3, init_kwargs={})
        >>> backend_from_args(parser.parse_args(["--ray-address", "head:6379"]))
        Traceback (most recent call last):
        ...
        ValueError: --ray-address, --cpus-per-worker and --gpus-per-worker need --backend ray
        >>> backend_from_args(parser.parse_args(["--backend", "ray", "--cpus-per-worker", "0"]))
        Traceback (most recent call last):
        ...
        ValueError: --cpus-per-worker: RayBackend: num_cpus must be a finite number > 0, got 0.0
    """
    from torchrl_voila._ray import RayBackend, RayConnectionError

    if args.backend == "local":
        if args.ray_address is not None or args.cpus_per_worker != 1.0 or args.gpus_per_worker != 0.0:
            raise ValueError("--ray-address, --cpus-per-worker and --gpus-per-worker need --backend ray")
        return "local"
    for flag, name in (("--cpus-per-worker", "num_cpus"), ("--gpus-per-worker", "num_gpus")):
        try:
            RayBackend(**{name: getattr(args, flag[2:].replace("-", "_"))})
        except ValueError as err:
            raise ValueError(f"{flag}: {err}") from None
    try:
        backend = RayBackend(address=args.ray_address, num_cpus=args.cpus_per_worker, num_gpus=args.gpus_per_worker)
        if connect:
            backend.connect()
    except RayConnectionError as err:
        raise RayConnectionError(f"{'--ray-address' if args.ray_address else '--backend ray'}: {err}") from err
    return backend
