"""One writer per folder: an ``fcntl`` lock file that a second writer finds taken at once.

``folder_lock(folder)`` holds an exclusive ``flock`` on ``folder/.lock`` for the duration of
a ``with`` block; a second process (or a second open in the same process) gets
:class:`FolderLockedError` immediately instead of waiting or interleaving its writes. The
lock dies with its process (``kill -9`` included), so a crash never leaves a folder locked;
the empty ``.lock`` file itself stays (removing it would race with a writer opening it).
``shared=True`` takes a reader's lock: many readers together, none while a writer holds it;
a reader without write access to a folder with no lock file reads unlocked.
"""
from __future__ import annotations

import contextlib
import fcntl
import os
from pathlib import Path
from typing import Iterator

__all__ = ["FolderLockedError", "folder_lock", "LOCK_NAME"]

LOCK_NAME = ".lock"


class FolderLockedError(RuntimeError):
    """Another process is writing the folder."""


@contextlib.contextmanager
def folder_lock(folder: str | os.PathLike, *, what: str = "folder", shared: bool = False) -> Iterator[Path]:
    """Hold ``folder``'s lock file (exclusive, or ``shared`` for readers) inside the block.

    Examples:
        >>> import tempfile
        >>> folder = tempfile.mkdtemp()
        >>> with folder_lock(folder, what="data set"):
        ...     with folder_lock(folder, what="data set"):
        ...         pass
        Traceback (most recent call last):
        ...
        torchrl_voila.io.lock.FolderLockedError: another process is writing the data set at ... (it holds .../.lock); wait for it to finish, or use another folder
    """
    folder = Path(folder)
    path = folder / LOCK_NAME
    try:
        fd = os.open(path, os.O_RDONLY if shared else os.O_RDWR | os.O_CREAT, 0o644)
    except FileNotFoundError:
        if shared:  # nothing ever wrote here with a lock: nobody to wait for
            yield path
            return
        raise
    except PermissionError:
        if shared:
            yield path
            return
        raise
    try:
        try:
            fcntl.flock(fd, (fcntl.LOCK_SH if shared else fcntl.LOCK_EX) | fcntl.LOCK_NB)
        except BlockingIOError:
            raise FolderLockedError(
                f"another process is writing the {what} at {folder} (it holds {path}); wait for it to finish, "
                "or use another folder"
            ) from None
        yield path
    finally:
        os.close(fd)  # releases the lock
