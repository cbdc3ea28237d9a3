"""Atomic file writes (moved to :mod:`torchrl_voila.io.atomic`, the ground layer; kept as an alias)."""
from torchrl_voila.io.atomic import atomic_torch_save, atomic_write, atomic_write_json

__all__ = ["atomic_write", "atomic_write_json", "atomic_torch_save"]
