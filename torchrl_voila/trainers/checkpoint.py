"""Atomic, validated training checkpoints and the RNG state that makes resuming exact.

A checkpoint is one ``torch.save`` dict written atomically (temp file + ``os.replace``), with
a format tag so a foreign or damaged file is caught at load time. :func:`load_checkpoint`
turns every failure (truncated zip, garbage bytes, wrong format) into a
:class:`CheckpointError` that names the file.

:func:`capture_rng_state` / :func:`restore_rng_state` save and restore torch's global CPU
(and CUDA) RNG plus any named ``torch.Generator``: with model, optimizer and step, that is
everything a training step's randomness depends on, so a resumed run reproduces an
uninterrupted one bit for bit.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from torchrl_voila.data.atomic import atomic_torch_save

__all__ = [
    "CheckpointError",
    "save_checkpoint",
    "load_checkpoint",
    "capture_rng_state",
    "restore_rng_state",
]

FORMAT = "torchrl_voila.checkpoint"


class CheckpointError(RuntimeError):
    """A checkpoint file cannot be used (missing, truncated, corrupt or of another kind)."""


def save_checkpoint(path: str | os.PathLike, state: dict[str, Any], *, kind: str) -> Path:
    """Write ``state`` (tensors, dicts, lists, numbers, strings) atomically to ``path``.

    ``kind`` tags what the file holds (e.g. ``"stage"``, ``"learned_model"``); loading
    checks it.

    Examples:
        >>> import tempfile, os
        >>> path = os.path.join(tempfile.mkdtemp(), "ckpt.pt")
        >>> _ = save_checkpoint(path, {"step": 3}, kind="demo")
        >>> load_checkpoint(path, kind="demo")["step"]
        3
        >>> _ = open(path, "wb").write(b"not a checkpoint")
        >>> load_checkpoint(path, kind="demo")
        Traceback (most recent call last):
        ...
        torchrl_voila.trainers.checkpoint.CheckpointError: checkpoint .../ckpt.pt is corrupt or truncated ...
    """
    if not isinstance(state, dict):
        raise TypeError(f"a checkpoint state must be a dict, got {type(state).__name__}")
    return atomic_torch_save({"format": FORMAT, "kind": kind, "state": state}, path)


def load_checkpoint(path: str | os.PathLike, *, kind: str, map_location: Any = "cpu") -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint`; raise :class:`CheckpointError` if unusable."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # noqa: BLE001 - zip, pickle and EOF errors all mean "damaged"
        raise CheckpointError(
            f"checkpoint {path} is corrupt or truncated ({type(exc).__name__}: {exc}); "
            "delete it to start this part of training over"
        ) from exc
    if not isinstance(payload, dict) or payload.get("format") != FORMAT or "state" not in payload:
        raise CheckpointError(f"{path} is not a torchrl_voila checkpoint")
    if payload.get("kind") != kind:
        raise CheckpointError(f"checkpoint {path} holds a {payload.get('kind')!r}, expected a {kind!r}")
    return payload["state"]


def capture_rng_state(generators: dict[str, torch.Generator] | None = None) -> dict[str, Any]:
    """Global torch RNG state (CPU, and CUDA when initialised) plus the named generators."""
    state: dict[str, Any] = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    state["generators"] = {name: gen.get_state() for name, gen in (generators or {}).items()}
    return state


def restore_rng_state(state: dict[str, Any], generators: dict[str, torch.Generator] | None = None) -> None:
    """Inverse of :func:`capture_rng_state` (the generators are set in place)."""
    torch.set_rng_state(state["torch"].cpu())
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([s.cpu() for s in state["cuda"]])
    saved = state.get("generators", {})
    for name, gen in (generators or {}).items():
        if name not in saved:
            raise CheckpointError(f"the checkpoint has no RNG state for generator {name!r}")
        gen.set_state(saved[name].cpu())  # generator states are CPU byte tensors on every device
