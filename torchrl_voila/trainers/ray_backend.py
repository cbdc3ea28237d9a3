"""Evaluation episodes as Ray tasks: :func:`~torchrl_voila.trainers.evaluation.evaluate` with
``backend="ray"`` (or a :class:`RayBackend`) comes here.

1. The driver puts the evaluation's spec (problem, planner, kwargs) into Ray's object store once.
2. Each episode is one task, ``_episode(spec, token, seed)``, with the backend's ``num_cpus``
   and ``num_gpus``; at most ``workers`` are in flight, new ones go out as others finish.
3. A worker process builds the env and the planner on its first task of an evaluation
   (``token``) and keeps them for the next ones, as the local pool's initializer does.
4. :func:`~torchrl_voila.trainers.evaluation.run_episode` reseeds everything from the episode's
   seed, so a result depends on the seed only, not on the worker or the order: Ray's results
   equal the local backend's for a fixed number of planner iterations.
5. A task whose worker died (node lost, out of memory, killed) is rerun by Ray on another worker
   (``max_retries``); only a returned result is recorded, once per seed, so a lost worker's
   episode is neither lost nor counted twice.

The whole package must be importable on every node (the same installation, or Ray's
``runtime_env``); ray itself is imported only when an evaluation on Ray starts.
"""
from __future__ import annotations

import uuid
from typing import Callable, Sequence

import torch

from torchrl_voila._ray import RayBackend, RayConnectionError, resolve_backend
from torchrl_voila.trainers.evaluation import EpisodeResult, run_episode

__all__ = ["RayBackend", "RayConnectionError", "resolve_backend", "run_episodes_on_ray"]

#: The env and policy a worker process built for the evaluation with this token.
_WORKER_CACHE: dict = {}


def _episode(spec, token: str, seed: int, torch_threads: int) -> EpisodeResult:
    """One episode in a Ray worker (the task's body); builds the spec once per evaluation."""
    if _WORKER_CACHE.get("token") != token:
        _WORKER_CACHE.clear()  # one evaluation's env and planner at a time per worker process
        torch.set_num_threads(torch_threads)
        env, policy = spec.build()
        _WORKER_CACHE.update(token=token, env=env, policy=policy)
    return run_episode(_WORKER_CACHE["env"], _WORKER_CACHE["policy"], seed=seed, max_steps=spec.max_steps)


_REMOTE: dict = {}


def _remote_episode(ray):
    """``_episode`` as a Ray remote function (made once per process)."""
    if "episode" not in _REMOTE:
        _REMOTE["episode"] = ray.remote(_episode)
    return _REMOTE["episode"]


def run_episodes_on_ray(
    spec,
    seeds: Sequence[int],
    *,
    backend: RayBackend,
    workers: int,
    record: Callable[[EpisodeResult], None],
) -> None:
    """Run one episode task per seed on Ray, at most ``workers`` at once, calling ``record``
    with each result as it arrives (completion order).

    Args:
        spec: the evaluation's ``_EvaluationSpec`` (picklable; built once per worker process).
        seeds: the episodes to play.
        backend: the cluster and each task's resources.
        workers: episode tasks in flight at once (the cluster may run fewer, if it has fewer
            free CPUs or GPUs than ``workers`` tasks reserve).
        record: called once per seed with its result.

    Raises:
        RuntimeError: an episode's worker died more than ``backend.max_retries`` times (the
            episodes recorded before stay recorded).
        The exception of an episode that raised (Ray wraps it in a ``RayTaskError`` that is
        also an instance of the original type).
    """
    ray = backend.connect()
    from ray.exceptions import NodeDiedError, OutOfMemoryError, WorkerCrashedError

    lost = (WorkerCrashedError, NodeDiedError, OutOfMemoryError)  # the worker died, not the episode

    episode = _remote_episode(ray).options(**backend.task_options(), max_retries=backend.max_retries,
                                           retry_exceptions=False)
    spec_ref = ray.put(spec)
    token = uuid.uuid4().hex
    queue = list(seeds)[::-1]
    pending: dict = {}

    def submit() -> None:
        seed = queue.pop()
        pending[episode.remote(spec_ref, token, seed, backend.torch_threads)] = seed

    try:
        while queue and len(pending) < workers:
            submit()
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                seed = pending.pop(ref)
                try:
                    result = ray.get(ref)
                except lost as err:
                    raise RuntimeError(
                        f"episode seed {seed}: its Ray worker died on each of its {backend.max_retries + 1} tries "
                        f"({type(err).__name__}); the episodes finished before were recorded. Look for the cause in "
                        "the workers' logs (/tmp/ray/session_latest/logs on their node), e.g. memory, or raise "
                        "RayBackend.max_retries"
                    ) from err
                record(result)
                if queue:
                    submit()
    except BaseException:
        # Ctrl-C or a failed episode: stop the other episodes now rather than let them run on.
        for ref in pending:
            ray.cancel(ref, force=True)
        raise
