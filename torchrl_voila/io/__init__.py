"""The ground layer of file handling: atomic writes, sealed checkpoints, safe network loading, locks.

Imports nothing else of torchrl_voila, so every layer above (envs, data, trainers, cli) can
use it.
"""
from torchrl_voila.io.atomic import atomic_torch_save, atomic_write, atomic_write_json
from torchrl_voila.io.fileformat import (
    CheckpointError,
    check_plain_kwargs,
    file_checksum,
    load_checkpoint,
    read_checkpoint,
    resolve_network_class,
    save_checkpoint,
    state_checksum,
)
from torchrl_voila.io.lock import FolderLockedError, folder_lock

__all__ = [
    "CheckpointError",
    "FolderLockedError",
    "atomic_torch_save",
    "atomic_write",
    "atomic_write_json",
    "check_plain_kwargs",
    "file_checksum",
    "folder_lock",
    "load_checkpoint",
    "read_checkpoint",
    "resolve_network_class",
    "save_checkpoint",
    "state_checksum",
]
