"""The transitions' on-disk storage: TorchRL's memory-mapped replay-buffer layout, verified on read.

A data set folder is laid out the way ``TensorDictReplayBuffer(storage=LazyMemmapStorage(n)).dumps``
writes one, so TorchRL reads it as it is (``buffer.loads(folder)``)::

    storage/meta.json, storage/**/meta.json     # tensordict's memmap layout, ``capacity`` rows
    storage/<key>/<leaf>.memmap                 # one raw file per leaf, rows in order
    storage/storage_metadata.json               # {"len": committed rows, ...}
    writer/metadata.json, buffer_metadata.json  # the round-robin writer's cursor, buffer settings

Rows are written in place (``write_rows``: plain file writes at the row offset, fsynced), and
:func:`leaf_records` describes the committed rows of every leaf: shape, dtype, byte size and
SHA-256, which the manifest (the commit point, see :mod:`~torchrl_voila.data.collection`)
stores. :func:`open_verified` trusts none of it: it checks every name, dtype and size, hashes
every leaf and maps it **read-only and private** (``torch.from_file(shared=False)``), so a
truncated, edited or foreign file is an error naming it, nothing unpickles, and writing to
the returned tensors never reaches the disk. Growing the capacity (a resumed collection with a
larger target) extends the files in place.
"""
from __future__ import annotations

import math
import os
import re
import shutil
from pathlib import Path

import torch
from tensordict import TensorDict

from torchrl_voila.io.atomic import atomic_write_json
from torchrl_voila.io.fileformat import file_checksum

__all__ = [
    "STORAGE",
    "StorageError",
    "create_storage",
    "grow_storage",
    "leaf_records",
    "open_verified",
    "recover_storage",
    "write_rows",
    "write_torchrl_metadata",
]

STORAGE = "storage"
_NEW = ".storage-new"  # our own scratch folder: the only thing ever removed
_KEY_PART = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
#: dtypes a data set may hold (by their manifest names); anything else is refused
DTYPES = {str(d).replace("torch.", ""): d for d in (
    torch.float16, torch.bfloat16, torch.float32, torch.float64, torch.uint8, torch.int8, torch.int16, torch.int32,
    torch.int64, torch.bool,
)}


class StorageError(RuntimeError):
    """The storage of a data set is missing, damaged or does not match its manifest."""


def _leaf_path(out_dir: Path, name: str) -> Path:
    parts = name.split("/")
    if not parts or not all(_KEY_PART.match(part) for part in parts):
        raise StorageError(f"data set leaf name {name!r} is not a plain key path (letters, digits, '_', '/')")
    return out_dir / STORAGE / Path(*parts[:-1]) / f"{parts[-1]}.memmap"


def _dtype(name: str, leaf: str) -> torch.dtype:
    if name not in DTYPES:
        raise StorageError(f"data set leaf {leaf!r} has dtype {name!r}; allowed: {', '.join(DTYPES)}")
    return DTYPES[name]


def _row_bytes(layout: dict) -> int:
    return math.prod(layout["shape"]) * _dtype(layout["dtype"], "?").itemsize


def _template(layout: dict[str, dict], capacity: int) -> TensorDict:
    td = TensorDict({}, batch_size=[1])
    for name, leaf in layout.items():
        td.set(tuple(name.split("/")), torch.zeros(1, *leaf["shape"], dtype=_dtype(leaf["dtype"], name)))
    return td.expand(capacity)  # memmap_like writes [capacity] files without allocating them in RAM


def _build(out_dir: Path, layout: dict[str, dict], capacity: int) -> Path:
    scratch = out_dir / _NEW
    if scratch.exists():
        shutil.rmtree(scratch)
    for name in layout:
        _leaf_path(out_dir, name)  # validates every name before anything is written
    _template(layout, capacity).memmap_like(prefix=scratch)
    return scratch


def create_storage(out_dir: str | os.PathLike, layout: dict[str, dict], capacity: int) -> None:
    """A new ``storage/`` of ``capacity`` rows with the leaves of ``layout`` (``{name: {shape, dtype}}``).

    Only for a data set whose manifest lists no leaf yet: an existing ``storage/`` is then the
    debris of a crash before the first commit and is replaced.
    """
    out_dir = Path(out_dir)
    scratch = _build(out_dir, layout, capacity)
    atomic_write_json(scratch / "storage_metadata.json", {"metadata": {}, "is_pytree": False, "len": 0})
    if (out_dir / STORAGE).exists():  # a crash before the manifest listed any leaf: our own, empty
        shutil.rmtree(out_dir / STORAGE)
    os.replace(scratch, out_dir / STORAGE)


def grow_storage(out_dir: str | os.PathLike, layout: dict[str, dict], rows: int, capacity: int) -> None:
    """Grow ``storage/`` in place to ``capacity`` rows; its first ``rows`` rows stay as they are.

    Each leaf file is extended (its bytes untouched), then tensordict's ``meta.json`` files
    for the larger shape replace the old ones. Repeating it after a crash is harmless, and
    nothing else in the folder is touched.
    """
    out_dir = Path(out_dir)
    for name, leaf in layout.items():
        path = _leaf_path(out_dir, name)
        if path.stat().st_size < rows * _row_bytes(leaf):
            raise StorageError(f"{path} is shorter than its {rows} committed rows")
        os.truncate(path, max(path.stat().st_size, capacity * _row_bytes(leaf)))
    scratch = _build(out_dir, layout, capacity)
    for meta in scratch.rglob("meta.json"):
        os.replace(meta, out_dir / STORAGE / meta.relative_to(scratch))
    shutil.rmtree(scratch)


def recover_storage(out_dir: str | os.PathLike) -> None:
    """Remove what a crash mid-write left behind: our own scratch folder only, nothing else."""
    scratch = Path(out_dir) / _NEW
    if scratch.exists():
        shutil.rmtree(scratch)


def write_rows(out_dir: str | os.PathLike, layout: dict[str, dict], start: int, data: TensorDict) -> None:
    """Write ``data`` (``[n]`` rows of ``layout``'s leaves) at rows ``start:start + n``, fsynced."""
    out_dir = Path(out_dir)
    for name, leaf in layout.items():
        value = data.get(tuple(name.split("/"))).contiguous()
        with open(_leaf_path(out_dir, name), "r+b") as file:
            file.seek(start * _row_bytes(leaf))
            file.write(value.reshape(-1).view(torch.uint8).numpy().tobytes())
            file.flush()
            os.fsync(file.fileno())


def leaf_records(out_dir: str | os.PathLike, layout: dict[str, dict], rows: int) -> dict[str, dict]:
    """``{name: {shape, dtype, file, bytes, sha256}}`` of the first ``rows`` rows of every leaf."""
    out_dir = Path(out_dir)
    records = {}
    for name, leaf in layout.items():
        path = _leaf_path(out_dir, name)
        nbytes = rows * _row_bytes(leaf)
        records[name] = {"shape": list(leaf["shape"]), "dtype": leaf["dtype"],
                         "file": str(path.relative_to(out_dir)), "bytes": nbytes,
                         "sha256": file_checksum(path, nbytes)}
    return records


def write_torchrl_metadata(out_dir: str | os.PathLike, rows: int, capacity: int) -> None:
    """The files TorchRL's ``ReplayBuffer.loads`` reads besides the memmaps (length and writer cursor)."""
    out_dir = Path(out_dir)
    atomic_write_json(out_dir / STORAGE / "storage_metadata.json", {"metadata": {}, "is_pytree": False, "len": rows})
    atomic_write_json(out_dir / "writer" / "metadata.json", {"cursor": rows % capacity, "write_count": rows})
    atomic_write_json(out_dir / "buffer_metadata.json", {"batch_size": None, "consume_after_n_samples": None,
                                                         "sample_calls": 0, "sampled_items": 0})


def open_verified(out_dir: str | os.PathLike, leaves: dict, rows: int, *, verify: bool = True) -> TensorDict:
    """The first ``rows`` rows of every leaf in ``leaves`` (manifest records), checked and mapped read-only.

    Each leaf's name, dtype, shape and byte size must be consistent, its file at least that
    long, and (``verify``) its SHA-256 equal to the record's. Returns a ``TensorDict[rows]``
    of private, read-only-file mappings: pages load on first touch, nothing is copied.
    """
    out_dir = Path(out_dir)
    if not isinstance(leaves, dict) or not leaves:
        raise StorageError(f"the manifest of {out_dir} lists no data leaves")
    td = TensorDict({}, batch_size=[rows])
    for name, record in leaves.items():
        if not isinstance(record, dict):
            raise StorageError(f"the manifest record of leaf {name!r} in {out_dir} is not an object")
        path = _leaf_path(out_dir, name)
        dtype = _dtype(record.get("dtype"), name)
        shape = record.get("shape")
        if not isinstance(shape, list) or not all(isinstance(d, int) and d >= 0 for d in shape):
            raise StorageError(f"data set leaf {name!r} has shape {shape!r}; expected a list of sizes")
        numel = rows * math.prod(shape)
        nbytes = numel * dtype.itemsize
        if record.get("bytes") != nbytes:
            raise StorageError(
                f"data set leaf {name!r}: the manifest says {record.get('bytes')} bytes, but {rows} rows of "
                f"{dtype} {shape} are {nbytes}; the manifest is damaged or was edited"
            )
        if not path.is_file():
            raise StorageError(f"data set leaf {name!r}: {path} does not exist")
        size = path.stat().st_size
        if size < nbytes:
            raise StorageError(f"data set leaf {name!r}: {path} is truncated ({size} bytes, the data set needs {nbytes})")
        if verify and file_checksum(path, nbytes) != record.get("sha256"):
            raise StorageError(
                f"data set leaf {name!r}: {path} does not match its checksum in the manifest (damaged or changed "
                "after collection); collect the data set again"
            )
        tensor = torch.from_file(str(path), shared=False, size=numel, dtype=dtype) if numel else torch.empty(0, dtype=dtype)
        td.set(tuple(name.split("/")), tensor.reshape(rows, *shape))
    return td
