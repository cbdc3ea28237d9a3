"""Training checkpoints: the sealed file format (from :mod:`torchrl_voila.io`) and the RNG state.

Checkpoints are :func:`~torchrl_voila.io.save_checkpoint` files: atomic, tagged with their
kind and sealed with a checksum that :func:`~torchrl_voila.io.load_checkpoint` verifies,
turning every failure (truncated zip, garbage bytes, flipped bits, wrong kind) into a
:class:`~torchrl_voila.io.CheckpointError` that names the file.

:func:`capture_rng_state` / :func:`restore_rng_state` save and restore torch's global CPU
(and CUDA) RNG plus any named ``torch.Generator``: with model, optimizer and step, that is
everything a training step's randomness depends on, so a resumed run reproduces an
uninterrupted one bit for bit.
"""
from __future__ import annotations

from typing import Any

import torch

from torchrl_voila.io.fileformat import CheckpointError, load_checkpoint, read_checkpoint, save_checkpoint

__all__ = [
    "CheckpointError",
    "save_checkpoint",
    "load_checkpoint",
    "read_checkpoint",
    "capture_rng_state",
    "restore_rng_state",
]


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
