"""Offline, task-agnostic data collection (paper Sec. III-B.1) into a replay buffer on disk.

:func:`collect_transitions` runs TorchRL's :class:`~torchrl.collectors.Collector` (or a
:class:`~torchrl.collectors.MultiSyncCollector` over worker processes, or with
``backend="ray"`` a :class:`~torchrl.collectors.distributed.RayCollector` over Ray actors on a
cluster, docs/distributed.md) with a uniform
:class:`~torchrl.envs.utils.RandomPolicy` on the real env built with ``expose_state=True``,
so every transition records the hidden true state: ``state``, ``action``, ``observation``
and, under ``"next"``, ``state``, ``observation``, ``reward``, ``done``, ``terminated``,
``truncated`` (TorchRL's transition format), plus a data-set-wide ``traj_id``.

On-disk layout of ``out_dir`` (the manifest is the commit point)::

    manifest.json      # committed rows, every leaf's shape, dtype, bytes and SHA-256, config
    storage/ writer/ buffer_metadata.json   # TorchRL's LazyMemmapStorage layout (data/storage.py)
    summary.json       # counts, episodes, per-key shapes, wall time
    .lock              # held by the one writer (fcntl); a second writer fails at once

Each collector batch is written into the storage's next free rows and fsynced *before* the
manifest (replaced atomically) counts and checksums it, so a crash at any point leaves the
manifest describing complete rows only. Re-running with a larger target appends only the
missing transitions, in a new *segment* (a fresh collector run whose seed is derived from
``seed`` and the segment index, starting new episodes). Nothing but the project's own
scratch folders is ever removed, and a non-empty folder that is not a data set is refused.

:func:`load_transitions` trusts nothing on disk: it checks the manifest, every leaf's size
and checksum, and maps the files read-only into a :class:`~torchrl.data.TensorDictReplayBuffer`
without copying them; TorchRL reads the same folder with its own
``TensorDictReplayBuffer(storage=LazyMemmapStorage(capacity)).loads(out_dir)``.
"""
from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import os
import time
import warnings
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import RandomSampler, TensorDictReplayBuffer, TensorStorage
from tqdm.auto import tqdm

from torchrl_voila._ray import RayBackend, resolve_backend
from torchrl_voila.data import storage as disk
from torchrl_voila.io.atomic import atomic_write_json
from torchrl_voila.io.lock import LOCK_NAME, FolderLockedError, folder_lock

__all__ = ["collect_transitions", "load_transitions", "read_manifest", "TransitionDataError"]

FORMAT = "torchrl_voila.transitions"
VERSION = 2
MANIFEST = "manifest.json"
SUMMARY = "summary.json"
#: Seeds of successive segments are this far apart (any odd stride works; it only has to
#: keep segments of one data set from replaying each other's random streams).
SEGMENT_SEED_STRIDE = 1_000_003


class TransitionDataError(RuntimeError):
    """A transition data set on disk is missing, corrupt, locked or does not match the request."""


# ---------------------------------------------------------------------------- manifest
def read_manifest(out_dir: str | os.PathLike) -> dict:
    """The committed state of a data set folder, checked for consistency (raises :class:`TransitionDataError`)."""
    path = Path(out_dir) / MANIFEST
    if not path.exists():
        raise TransitionDataError(f"no transition data set at {Path(out_dir)}: {path} does not exist")
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise TransitionDataError(f"corrupt data set manifest {path}: {exc}") from exc
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise TransitionDataError(f"{path} is not a {FORMAT} manifest")
    if manifest.get("version") != VERSION:
        raise TransitionDataError(
            f"{path} has format version {manifest.get('version')}, expected {VERSION} (version 1 data sets carry no "
            "checksums and are not TorchRL's layout); collect the data set again into a new folder"
        )
    count, capacity, chunks = manifest.get("num_transitions"), manifest.get("capacity"), manifest.get("chunks")
    if not (isinstance(count, int) and isinstance(capacity, int) and 0 <= count <= capacity and isinstance(chunks, list)
            and all(isinstance(c, dict) and isinstance(c.get("num_transitions"), int) for c in chunks)
            and sum(c["num_transitions"] for c in chunks) == count):
        raise TransitionDataError(
            f"{path} is inconsistent (num_transitions={count!r}, capacity={capacity!r}, chunks that do not add up); "
            "the manifest is damaged or was edited"
        )
    return manifest


def data_set_checksum(manifest: dict) -> str:
    """One SHA-256 for the committed content of a data set (row count and every leaf's checksum)."""
    leaves = {name: record["sha256"] for name, record in (manifest.get("leaves") or {}).items()}
    text = json.dumps({"num_transitions": manifest["num_transitions"], "leaves": leaves}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def _new_manifest(problem, problem_kwargs, collection_kwargs, seed, envs_per_worker, num_workers,
                  frames_per_batch) -> dict:
    return {
        "format": FORMAT,
        "version": VERSION,
        "problem": problem,
        "problem_kwargs": problem_kwargs,
        "collection_kwargs": collection_kwargs,
        "seed": seed,
        "envs_per_worker": envs_per_worker,
        "num_workers": num_workers,
        "frames_per_batch": frames_per_batch,
        "num_transitions": 0,
        "capacity": 0,
        "num_segments": 0,
        "next_traj_id": 0,
        "wall_time_s": 0.0,
        "leaves": None,
        "checksum": None,
        "chunks": [],
    }


def _check_compatible(manifest: dict, problem: str, problem_kwargs: dict, collection_kwargs: dict, seed: int,
                      path: Path) -> None:
    manifest = {"collection_kwargs": {}, **manifest}  # data sets from before the option collected with none
    for field, wanted in (("problem", problem), ("problem_kwargs", problem_kwargs),
                          ("collection_kwargs", collection_kwargs), ("seed", seed)):
        if manifest.get(field) != wanted:
            raise TransitionDataError(
                f"{path / MANIFEST} holds a data set with {field}={manifest.get(field)!r}, but "
                f"{field}={wanted!r} was requested; use another out_dir to collect a different data set"
            )


def _key_name(key) -> str:
    return "/".join(key) if isinstance(key, tuple) else str(key)


def _key_layout(td: TensorDictBase) -> dict:
    return {
        _key_name(key): {"shape": list(value.shape[td.batch_dims:]), "dtype": str(value.dtype).replace("torch.", "")}
        for key, value in td.items(include_nested=True, leaves_only=True)
    }


# ---------------------------------------------------------------------------- collection
def _env_factory(problem: str, problem_kwargs: dict, envs_per_worker: int, seed: int, device=None):
    from torchrl_voila.envs.registry import make

    return functools.partial(
        make, problem, batch_size=[envs_per_worker], expose_state=True, seed=seed, device=device, **problem_kwargs
    )


def _seeded_random_policy(action_spec, seed: int, torch_threads: int):
    """A RandomPolicy for a Ray collector actor, whose global RNG (which the policy draws
    from) is seeded here, in the actor's own process."""
    from torchrl.envs.utils import RandomPolicy

    torch.set_num_threads(torch_threads)
    torch.manual_seed(seed)
    return RandomPolicy(action_spec)


def _build_ray_collector(env_fn, action_spec, backend: RayBackend, num_workers, frames_per_batch, total_frames,
                         seed):
    """TorchRL's RayCollector: ``num_workers`` collector actors with the backend's resources,
    stepped together (``sync``), so a batch stacks one rollout per actor in actor order."""
    from torchrl.collectors import Collector
    from torchrl.collectors.distributed import RayCollector

    factories = [functools.partial(_seeded_random_policy, action_spec, seed + i,
                                   backend.torch_threads) for i in range(num_workers)]
    with warnings.catch_warnings():
        # A RandomPolicy has no weights to ship to the actors; TorchRL warns about that.
        warnings.filterwarnings("ignore", message="The policy is not an nn.Module")
        return RayCollector(
            [env_fn] * num_workers, policy_factory=factories, collector_class=Collector,
            frames_per_batch=frames_per_batch, total_frames=total_frames, sync=True,
            remote_configs=backend.task_options(),
        )


def _build_collector(problem, problem_kwargs, envs_per_worker, num_workers, frames_per_batch, total_frames, seed,
                     backend: RayBackend | None = None, device=None):
    from torchrl.collectors import Collector, MultiSyncCollector
    from torchrl.envs.utils import RandomPolicy

    env_fn = _env_factory(problem, problem_kwargs, envs_per_worker, seed, device)
    probe = env_fn()
    policy = RandomPolicy(probe.action_spec)
    if backend is not None:
        action_spec = probe.action_spec
        probe.close()
        collector = _build_ray_collector(env_fn, action_spec, backend, num_workers, frames_per_batch, total_frames,
                                         seed)
    elif num_workers == 1:
        collector = Collector(probe, policy, frames_per_batch=frames_per_batch, total_frames=total_frames)
    else:
        probe.close()
        collector = MultiSyncCollector(
            [env_fn] * num_workers, policy, frames_per_batch=frames_per_batch, total_frames=total_frames,
            cat_results="stack",
        )
    collector.set_seed(seed)
    return collector


def _to_transitions(batch: TensorDictBase, traj_offset: int, per_worker_ids: bool = False) -> TensorDict:
    """Flatten a collector batch ``[..., T]`` to ``[N]`` transitions with global trajectory ids.

    ``per_worker_ids``: the batch is ``[workers, ..., T]`` from collectors that each number their
    trajectories from 0 (Ray's actors); worker ``w``'s id ``i`` becomes ``i * workers + w``.
    """
    traj_ids = batch.get(("collector", "traj_ids"))
    if per_worker_ids:
        workers = traj_ids.shape[0]
        worker = torch.arange(workers, device=traj_ids.device).reshape(-1, *[1] * (traj_ids.dim() - 1))
        traj_ids = traj_ids.long() * workers + worker
    flat = batch.exclude("collector").reshape(-1).to_tensordict()
    flat.set("traj_id", traj_ids.reshape(-1).long() + traj_offset)
    return flat


@contextlib.contextmanager
def _data_set_lock(out_dir: Path, *, shared: bool = False):
    try:
        with folder_lock(out_dir, what="data set", shared=shared):
            yield
    except FolderLockedError as exc:
        raise TransitionDataError(str(exc)) from None


def _layout(leaves: dict | None) -> dict | None:
    return None if leaves is None else {name: {"shape": r["shape"], "dtype": r["dtype"]} for name, r in leaves.items()}


def _refuse_foreign_folder(out_dir: Path) -> None:
    found = sorted(p.name for p in out_dir.iterdir() if p.name != LOCK_NAME)
    if found:
        shown = ", ".join(found[:5]) + (", ..." if len(found) > 5 else "")
        raise TransitionDataError(
            f"{out_dir} is not empty and holds no data set (no {MANIFEST}; found {shown}); nothing was changed: "
            "collect into a new or empty folder"
        )


def _commit(out_dir: Path, manifest: dict) -> None:
    atomic_write_json(out_dir / MANIFEST, manifest)  # the commit point
    if manifest["leaves"] is not None:
        disk.write_torchrl_metadata(out_dir, manifest["num_transitions"], manifest["capacity"])


def _collect_missing(out_dir, manifest, problem, problem_kwargs, collection_kwargs, num_transitions,
                     envs_per_worker, num_workers, frames_per_batch, seed, progress, backend=None,
                     device=None) -> None:
    """Run a collector segment for the transitions ``manifest`` lacks, committing batch by batch."""
    committed = manifest["num_transitions"]
    missing = num_transitions - committed
    if missing <= 0:
        return
    layout = _layout(manifest["leaves"])
    if committed:  # never append to (and re-checksum) damaged rows
        _open_data(out_dir, manifest, verify=True)
    if layout is not None and manifest["capacity"] < num_transitions:  # room for the larger target
        disk.grow_storage(out_dir, layout, committed, num_transitions)
        manifest["capacity"] = num_transitions
        _commit(out_dir, manifest)
    session_start = time.perf_counter()
    segment = manifest["num_segments"]
    segment_seed = seed + SEGMENT_SEED_STRIDE * segment
    traj_offset = manifest["next_traj_id"]
    bar = tqdm(total=num_transitions, initial=committed, disable=not progress,
               desc=f"collect {problem}", unit="tr", dynamic_ncols=True)
    with torch.random.fork_rng(devices=[]), warnings.catch_warnings():
        # RayCollector asks for a weight sync first; a RandomPolicy has no weights to sync.
        warnings.filterwarnings("ignore", message="RayCollector iteration started before weight synchronization")
        torch.manual_seed(segment_seed)  # RandomPolicy draws from the global RNG
        collector = _build_collector(
            problem, {**problem_kwargs, **collection_kwargs}, envs_per_worker, num_workers, frames_per_batch,
            total_frames=-(-missing // frames_per_batch) * frames_per_batch, seed=segment_seed, backend=backend,
            device=device,
        )
        manifest["num_segments"] = segment + 1
        try:
            for batch in collector:
                batch = batch.to("cpu")  # the data set lives on disk, written from host memory
                chunk = _to_transitions(batch, traj_offset, per_worker_ids=backend is not None)[
                    : num_transitions - manifest["num_transitions"]]
                chunk_layout = _key_layout(chunk)
                if layout is None:
                    layout = chunk_layout
                    disk.create_storage(out_dir, layout, num_transitions)
                    manifest["capacity"] = num_transitions
                elif chunk_layout != layout:
                    raise TransitionDataError(f"collected keys/shapes {chunk_layout} differ from the data set's {layout}")
                start, rows = manifest["num_transitions"], chunk.batch_size[0]
                disk.write_rows(out_dir, layout, start, chunk)  # durable before the manifest counts it
                manifest["leaves"] = disk.leaf_records(out_dir, layout, start + rows)
                manifest["chunks"].append({"start": start, "num_transitions": rows, "segment": segment,
                                           "backend": "local" if backend is None else "ray"})
                manifest["num_transitions"] = start + rows
                manifest["checksum"] = data_set_checksum(manifest)
                manifest["next_traj_id"] = max(manifest["next_traj_id"], int(chunk["traj_id"].max()) + 1)
                manifest["wall_time_s"] += time.perf_counter() - session_start
                session_start = time.perf_counter()
                _commit(out_dir, manifest)
                bar.update(rows)
                if manifest["num_transitions"] >= num_transitions:
                    break
        finally:
            collector.shutdown()
            bar.close()


def collect_transitions(
    problem: str,
    num_transitions: int,
    out_dir: str | os.PathLike,
    *,
    problem_kwargs: dict | None = None,
    collection_kwargs: dict | None = None,
    num_workers: int = 1,
    envs_per_worker: int = 64,
    frames_per_batch: int = 4096,
    seed: int = 0,
    progress: bool = True,
    verbose: bool = True,
    backend: str | RayBackend = "local",
    device: str | torch.device = "cpu",
) -> dict:
    """Collect ``num_transitions`` uniform-random-policy transitions of ``problem`` into ``out_dir``.

    Resumable: if ``out_dir`` already holds a data set of the same problem, kwargs and seed,
    only the missing transitions are collected and appended (a target at or below the
    committed count collects nothing).

    Args:
        problem: a registered problem name (:func:`~torchrl_voila.envs.make`).
        num_transitions: target size of the data set.
        out_dir: the data set folder (created if needed).
        problem_kwargs: constructor arguments of the problem (JSON-serialisable): the task
            the data describe, which ``voila train`` records as the trained model's task.
        collection_kwargs: further constructor arguments used *only while collecting*, e.g. a
            start region wider than the task's initial belief so that a random policy covers
            the whole world (FloorPositioning: ``{"initial_x_range": [0.1, 1.9]}``). They
            override ``problem_kwargs`` for the collecting envs, are recorded separately in
            the manifest, and are not inherited by a model trained on the data. Default
            (``None``): the data set's own when resuming one, else the problem's
            :attr:`~torchrl_voila.envs.POMDPModel.exploration_kwargs`; ``{}`` collects from
            the task's own start.
        num_workers: collector processes (``> 1`` uses ``MultiSyncCollector``).
        envs_per_worker: batch size of each worker's env (independent episodes; keep
            ``num_transitions / (envs_per_worker * num_workers)`` above the episode length so
            the data hold whole episodes, not only their starts).
        frames_per_batch: transitions per collector batch, i.e. per committed chunk.
        seed: seed of envs and policy (collection runs in a forked global RNG state, so the
            caller's torch RNG is left untouched).
        progress: show a tqdm bar.
        verbose: print the summary.
        backend: ``"local"``, or ``"ray"`` / a :class:`~torchrl_voila._ray.RayBackend`:
            ``num_workers`` collector actors of TorchRL's ``RayCollector`` on a Ray cluster (each
            reserving the backend's CPUs and GPUs), writing the same format from this process.
        device: where the envs step (``"cuda"`` for GPU-side problems); batches are moved to
            the CPU before they are written. A device this build cannot use is refused before
            the folder is touched. The data depend on the device's random streams, so resume
            a data set on the device that started it.

    Returns:
        The summary dict (also saved as ``out_dir/summary.json``).

    Examples:
        >>> import tempfile
        >>> folder = tempfile.mkdtemp()
        >>> summary = collect_transitions("tiger", 64, folder, frames_per_batch=32,
        ...                               envs_per_worker=4, progress=False, verbose=False)
        >>> summary["num_transitions"], summary["num_chunks"]
        (64, 2)
        >>> len(load_transitions(folder))
        64
    """
    from torchrl_voila.envs.registry import problem_class

    from torchrl_voila.envs.validation import check_device

    device = check_device(device, "collect_transitions(device=...)")
    ray_backend = resolve_backend(backend)
    if ray_backend is not None:
        # before the folder is touched, and before RayCollector, which would start a default cluster
        ray_backend.connect()
    out_dir = Path(out_dir)
    manifest = read_manifest(out_dir) if (out_dir / MANIFEST).exists() else None  # a data set to resume
    if collection_kwargs is None:
        collection_kwargs = (manifest.get("collection_kwargs", {}) if manifest is not None
                             else problem_class(problem).exploration_kwargs)
    kwargs_in = {"problem_kwargs": problem_kwargs or {}, "collection_kwargs": collection_kwargs}
    for name, kwargs in kwargs_in.items():
        try:
            # as the manifest will hold them (tuples become lists), so a resumed run compares alike
            kwargs_in[name] = json.loads(json.dumps(dict(kwargs)))
        except TypeError as exc:
            raise TypeError(f"{name} must be JSON-serialisable (they go in the manifest): {exc}") from exc
    problem_kwargs, collection_kwargs = kwargs_in["problem_kwargs"], kwargs_in["collection_kwargs"]
    for name, value in (("num_transitions", num_transitions), ("num_workers", num_workers),
                        ("envs_per_worker", envs_per_worker), ("frames_per_batch", frames_per_batch)):
        if not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be a positive int, got {value!r}")
    rows_per_step = envs_per_worker * num_workers
    if frames_per_batch % rows_per_step:
        # The collector steps all envs together; a batch is a whole number of such steps.
        frames_per_batch = max(rows_per_step, (frames_per_batch // rows_per_step) * rows_per_step)

    if manifest is None and out_dir.is_dir():
        _refuse_foreign_folder(out_dir)  # before the lock file, so a refused folder is left exactly as it was
    out_dir.mkdir(parents=True, exist_ok=True)
    with _data_set_lock(out_dir):
        manifest = read_manifest(out_dir) if (out_dir / MANIFEST).exists() else None  # again, under the lock
        if manifest is not None:
            _check_compatible(manifest, problem, problem_kwargs, collection_kwargs, seed, out_dir)
        else:
            _refuse_foreign_folder(out_dir)
            manifest = _new_manifest(problem, problem_kwargs, collection_kwargs, seed, envs_per_worker, num_workers,
                                     frames_per_batch)
            _commit(out_dir, manifest)  # from here on the folder is a (still empty) data set
        disk.recover_storage(out_dir)
        _collect_missing(out_dir, manifest, problem, problem_kwargs, collection_kwargs, num_transitions,
                         envs_per_worker, num_workers, frames_per_batch, seed, progress, ray_backend, device)
        summary = summarize_transitions(out_dir, _locked=True)
        atomic_write_json(out_dir / SUMMARY, summary)
    if verbose:
        print(format_summary(summary))
    return summary


# ---------------------------------------------------------------------------- loading
def _open_data(out_dir: Path, manifest: dict, verify: bool) -> "TensorDictBase":
    try:
        return disk.open_verified(out_dir, manifest["leaves"], manifest["num_transitions"], verify=verify)
    except disk.StorageError as exc:
        raise TransitionDataError(f"the data set at {out_dir} cannot be used: {exc}") from exc


def load_transitions(
    out_dir: str | os.PathLike,
    *,
    batch_size: int | None = None,
    generator: torch.Generator | None = None,
    verify: bool = True,
) -> TensorDictReplayBuffer:
    """The committed transitions of ``out_dir`` in a ``TensorDictReplayBuffer``, checked and read-only.

    The data set is untrusted: the manifest must be consistent, every leaf's file as long as
    its rows and (``verify``, default) equal to its checksum, else :class:`TransitionDataError`
    names the leaf and file. The buffer's :class:`~torchrl.data.TensorStorage` maps the files
    read-only and private: nothing is copied up front, and writing to the buffer never touches
    the data set. ``batch_size`` and ``generator`` set the buffer's default sample size and
    sampling RNG. The buffer's ``checksum`` attribute is the data set's
    (:func:`data_set_checksum`).

    Examples:
        >>> import tempfile
        >>> folder = tempfile.mkdtemp()
        >>> _ = collect_transitions("tiger", 32, folder, envs_per_worker=4, progress=False, verbose=False)
        >>> buffer = load_transitions(folder, batch_size=8)
        >>> len(buffer), buffer.sample()["next", "observation"].shape
        (32, torch.Size([8]))
    """
    out_dir = Path(out_dir)
    with _data_set_lock(out_dir, shared=True):
        manifest = read_manifest(out_dir)
        if manifest["num_transitions"] < 1:
            raise TransitionDataError(f"the data set at {out_dir} is empty")
        data = _open_data(out_dir, manifest, verify)
    buffer = TensorDictReplayBuffer(
        storage=TensorStorage(data), sampler=RandomSampler(), batch_size=batch_size, generator=generator,
    )
    buffer.checksum = manifest["checksum"]
    return buffer


# ---------------------------------------------------------------------------- summary
def summarize_transitions(out_dir: str | os.PathLike, *, _locked: bool = False) -> dict[str, Any]:
    """Counts, episodes, per-key shapes and wall time of a data set folder (verified)."""
    out_dir = Path(out_dir)
    if not _locked:
        with _data_set_lock(out_dir, shared=True):
            return summarize_transitions(out_dir, _locked=True)
    manifest = read_manifest(out_dir)
    summary: dict[str, Any] = {
        "problem": manifest["problem"],
        "problem_kwargs": manifest["problem_kwargs"],
        "collection_kwargs": manifest.get("collection_kwargs", {}),
        "seed": manifest["seed"],
        "num_transitions": manifest["num_transitions"],
        "num_chunks": len(manifest["chunks"]),
        "num_segments": manifest["num_segments"],
        "num_workers": manifest["num_workers"],
        "envs_per_worker": manifest["envs_per_worker"],
        "wall_time_s": round(manifest["wall_time_s"], 3),
        "transitions_per_s": (
            round(manifest["num_transitions"] / manifest["wall_time_s"], 1) if manifest["wall_time_s"] > 0 else None
        ),
        "keys": _layout(manifest["leaves"]),
        "checksum": manifest["checksum"],
    }
    if manifest["num_transitions"]:
        data = _open_data(out_dir, manifest, verify=True)
        traj_id = data["traj_id"]
        terminated, truncated = data["next", "terminated"].reshape(-1), data["next", "truncated"].reshape(-1)
        summary.update(
            num_episodes=int(traj_id.unique().numel()),
            num_terminated=int(terminated.sum()),
            num_truncated=int(truncated.sum()),
        )
    return summary


def format_summary(summary: dict) -> str:
    lines = [
        f"data set: {summary['num_transitions']} transitions of {summary['problem']} "
        f"({summary.get('num_episodes', 0)} episodes, {summary.get('num_terminated', 0)} terminated, "
        f"{summary.get('num_truncated', 0)} truncated) in {summary['num_chunks']} chunks",
        f"wall time {summary['wall_time_s']:.1f} s ({summary['transitions_per_s']} transitions/s)",
    ]
    if summary.get("collection_kwargs"):
        lines.insert(1, f"collected with {summary['collection_kwargs']} (collection only; the task keeps "
                        f"{summary['problem_kwargs']})")
    for key, layout in (summary["keys"] or {}).items():
        lines.append(f"  {key:<22} {layout['dtype']:<8} {layout['shape']}")
    return "\n".join(lines)
