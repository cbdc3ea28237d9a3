"""The project's file format: sealed ``torch.save`` files and networks rebuilt from an allow-list.

Every file a user hands the project is untrusted. Three rules make reading one safe:

1. **No code from a file runs.** Files are read with ``torch.load(weights_only=True)`` (tensors,
   dicts, lists, numbers, strings: no pickled objects), and a network a file describes is built
   only from an allow-list of the project's own classes, checked *before* anything is
   imported or called (:func:`resolve_network_class`); its constructor arguments must be plain
   JSON values (:func:`check_plain_kwargs`).
2. **Damage is caught.** :func:`save_checkpoint` seals the state with a SHA-256 checksum of
   every tensor's bytes, dtype and shape and of every other value (:func:`state_checksum`);
   :func:`load_checkpoint` recomputes it, so a flipped bit in a weight is an error, not a
   silently different model.
3. **Nothing is half-written.** Writes go through :func:`~torchrl_voila.io.atomic.atomic_torch_save`.

A file is ``{"format": "torchrl_voila.checkpoint", "kind": KIND, "state": {...}, "checksum": HEX}``;
``kind`` names what it holds (``"stage"``, ``"learned_model"``) and is checked on load.
"""
from __future__ import annotations

import hashlib
import importlib
import math
import os
from pathlib import Path
from typing import Any, Iterable

import torch

from torchrl_voila.io.atomic import atomic_torch_save

__all__ = [
    "CheckpointError",
    "FORMAT",
    "save_checkpoint",
    "load_checkpoint",
    "read_checkpoint",
    "state_checksum",
    "file_checksum",
    "check_plain_kwargs",
    "resolve_network_class",
]

FORMAT = "torchrl_voila.checkpoint"


class CheckpointError(RuntimeError):
    """A checkpoint file cannot be used (missing, truncated, corrupt, tampered or of another kind)."""


# ---------------------------------------------------------------------------- checksums
def _feed(digest, value: Any, path: str) -> None:
    # Type tags keep e.g. the string "1" and the int 1 (or a list and a tuple) apart.
    if isinstance(value, torch.Tensor):
        tensor = value.detach().to("cpu").contiguous()
        digest.update(f"T{tensor.dtype}{tuple(tensor.shape)};".encode())
        digest.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes())
    elif isinstance(value, dict):
        digest.update(f"D{len(value)};".encode())
        for key in sorted(value, key=lambda k: (type(k).__name__, str(k))):
            digest.update(f"K{type(key).__name__}:{key!s};".encode())
            _feed(digest, value[key], f"{path}/{key}")
    elif isinstance(value, (list, tuple)):
        digest.update(f"{'L' if isinstance(value, list) else 'U'}{len(value)};".encode())
        for i, item in enumerate(value):
            _feed(digest, item, f"{path}/{i}")
    elif value is None or isinstance(value, (bool, int, float, str, torch.dtype, torch.Size)):
        digest.update(f"V{type(value).__name__}:{value!r};".encode())
    else:
        raise TypeError(
            f"cannot checksum {type(value).__name__} at {path or '/'}: a checkpoint holds tensors, dicts, lists, "
            "numbers and strings only"
        )


def state_checksum(state: Any) -> str:
    """SHA-256 (hex) of a nested state: every tensor's dtype, shape and bytes, every other value.

    Equal for equal states wherever they live (device, memory layout); any changed bit differs.

    Examples:
        >>> import torch
        >>> a = state_checksum({"w": torch.zeros(3), "step": 1})
        >>> a == state_checksum({"step": 1, "w": torch.zeros(3)})
        True
        >>> a == state_checksum({"w": torch.tensor([0.0, 0.0, 1e-45]), "step": 1})
        False
    """
    digest = hashlib.sha256()
    _feed(digest, state, "")
    return digest.hexdigest()


def file_checksum(path: str | os.PathLike, num_bytes: int | None = None, *, block: int = 1 << 22) -> str:
    """SHA-256 (hex) of a file's first ``num_bytes`` bytes (default: all), read in blocks."""
    digest = hashlib.sha256()
    remaining = math.inf if num_bytes is None else int(num_bytes)
    with open(path, "rb") as file:
        while remaining > 0:
            chunk = file.read(int(min(block, remaining)))
            if not chunk:
                break
            digest.update(chunk)
            remaining -= len(chunk)
    return digest.hexdigest()


# ---------------------------------------------------------------------------- save / load
def save_checkpoint(path: str | os.PathLike, state: dict[str, Any], *, kind: str) -> str:
    """Write ``state`` (tensors, dicts, lists, numbers, strings), sealed with its checksum, atomically.

    Returns the checksum. ``kind`` tags what the file holds; :func:`load_checkpoint` checks it.

    Examples:
        >>> import tempfile, os, torch
        >>> path = os.path.join(tempfile.mkdtemp(), "ckpt.pt")
        >>> checksum = save_checkpoint(path, {"step": 3, "w": torch.ones(2)}, kind="demo")
        >>> load_checkpoint(path, kind="demo")["step"]
        3
        >>> _ = open(path, "wb").write(b"not a checkpoint")
        >>> load_checkpoint(path, kind="demo")
        Traceback (most recent call last):
        ...
        torchrl_voila.io.fileformat.CheckpointError: checkpoint .../ckpt.pt is corrupt or truncated...
    """
    if not isinstance(state, dict):
        raise TypeError(f"a checkpoint state must be a dict, got {type(state).__name__}")
    checksum = state_checksum(state)  # also rejects what weights_only loading could not read back
    atomic_torch_save({"format": FORMAT, "kind": kind, "state": state, "checksum": checksum}, path)
    return checksum


def read_checkpoint(path: str | os.PathLike, *, kind: str, map_location: Any = "cpu",
                    require_checksum: bool = True) -> tuple[dict[str, Any], str]:
    """``(state, checksum)`` of a file written by :func:`save_checkpoint`, verified.

    Raises :class:`CheckpointError` naming the file when it is missing, not a ``torch.save``
    file of plain data (a pickled object is refused, never run), of another kind, or when its
    content does not match its checksum. ``require_checksum=False`` accepts an unsealed file
    written before checksums existed (only for a file you trust).
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # noqa: BLE001 - zip, unpickler and EOF errors all mean "unusable"
        raise CheckpointError(
            f"checkpoint {path} is corrupt or truncated, or holds more than plain data "
            f"({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}); delete it or write it again"
        ) from exc
    if not isinstance(payload, dict) or payload.get("format") != FORMAT or not isinstance(payload.get("state"), dict):
        raise CheckpointError(f"{path} is not a torchrl_voila checkpoint")
    if payload.get("kind") != kind:
        raise CheckpointError(f"checkpoint {path} holds a {payload.get('kind')!r}, expected a {kind!r}")
    state, recorded = payload["state"], payload.get("checksum")
    try:
        actual = state_checksum(state)
    except TypeError as exc:
        raise CheckpointError(f"checkpoint {path} holds unexpected content: {exc}") from exc
    if recorded is None:
        if require_checksum:
            raise CheckpointError(
                f"checkpoint {path} carries no checksum (written by an older torchrl_voila), so damage cannot be "
                "ruled out; write it again (retrain), or if you trust it re-seal it with "
                "save_checkpoint(path, load_checkpoint(path, kind=..., require_checksum=False), kind=...)"
            )
    elif recorded != actual:
        raise CheckpointError(
            f"checkpoint {path} is damaged: its content does not match the checksum it was written with "
            f"(recorded {str(recorded)[:12]}..., found {actual[:12]}...); delete it or write it again"
        )
    return state, actual


def load_checkpoint(path: str | os.PathLike, *, kind: str, map_location: Any = "cpu",
                    require_checksum: bool = True) -> dict[str, Any]:
    """The verified state of a file written by :func:`save_checkpoint` (see :func:`read_checkpoint`)."""
    return read_checkpoint(path, kind=kind, map_location=map_location, require_checksum=require_checksum)[0]


# ---------------------------------------------------------------------------- networks from files
_PLAIN = (bool, int, float, str, type(None))


def check_plain_kwargs(kwargs: Any, where: str) -> dict:
    """``kwargs`` if it is a dict of str -> plain JSON values (numbers, strings, None, lists of them).

    Examples:
        >>> check_plain_kwargs({"hidden_dim": 16, "dims": [1, 2]}, "net")
        {'hidden_dim': 16, 'dims': [1, 2]}
        >>> check_plain_kwargs({"act": {"relu"}}, "net")
        Traceback (most recent call last):
        ...
        torchrl_voila.io.fileformat.CheckpointError: net: constructor argument 'act' is a set; only numbers, strings, None and lists of them are allowed
    """
    if not isinstance(kwargs, dict):
        raise CheckpointError(f"{where}: constructor arguments must be a dict, got {type(kwargs).__name__}")

    def plain(value) -> bool:
        return isinstance(value, _PLAIN) or (isinstance(value, (list, tuple)) and all(plain(v) for v in value))

    for key, value in kwargs.items():
        if not isinstance(key, str) or not key.isidentifier():
            raise CheckpointError(f"{where}: constructor argument name {key!r} is not an identifier")
        if not plain(value):
            raise CheckpointError(
                f"{where}: constructor argument {key!r} is a {type(value).__name__}; only numbers, strings, None "
                "and lists of them are allowed"
            )
    return kwargs


def resolve_network_class(recorded: Any, allowed: Iterable[str], package: str, where: str) -> type:
    """The class named by ``recorded`` (``"Class"`` or ``"module:Class"``), if it is on the allow-list.

    Only the class *name* is taken from the file; it must be one of ``allowed``, and the class
    is looked up in ``package`` (a fixed, trusted module), never in a module the file names.
    A ``"module:Class"`` entry (older files) must name a module inside ``package``. Nothing is
    imported before these checks pass.

    Examples:
        >>> resolve_network_class("collections:OrderedDict", ["OrderedDict"], "collections", "net").__name__
        'OrderedDict'
        >>> resolve_network_class("os:system", ["OrderedDict"], "collections", "net")
        Traceback (most recent call last):
        ...
        torchrl_voila.io.fileformat.CheckpointError: net: class 'os:system' is not one of the allowed network classes (OrderedDict); refusing to build it
    """
    allowed = tuple(allowed)
    if not isinstance(recorded, str):
        raise CheckpointError(f"{where}: the network class must be a string, got {type(recorded).__name__}")
    module, sep, name = recorded.rpartition(":")
    in_package = not sep or module == package or module.startswith(package + ".")
    if name not in allowed or not in_package:
        raise CheckpointError(
            f"{where}: class {recorded!r} is not one of the allowed network classes ({', '.join(allowed)}); "
            "refusing to build it"
        )
    return getattr(importlib.import_module(package), name)
