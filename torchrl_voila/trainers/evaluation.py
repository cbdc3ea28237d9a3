"""The one evaluation harness: every planner, ``voila bench`` and ``voila eval`` go through it.

Protocol (benchmarks.md section 4c): an episode runs in a single (``batch_size=()``) env from
:func:`torchrl_voila.envs.make` until it terminates or reaches the problem's episode length;
its return is ``sum_t gamma^t r_t`` over the executed steps (the first reward undiscounted).
Episode ``i`` of an evaluation uses seed ``seed + i`` for the env and the policy, so every
planner meets the same true start states (and, for problems with one, the same task).

* :func:`run_episode` runs one episode of any TorchRL policy and returns an
  :class:`EpisodeResult`.
* :func:`evaluate` builds a planner by name (:data:`PLANNERS`) or from a factory and runs many
  episodes, in this process, in ``workers`` spawned processes, or as Ray tasks on a cluster
  (``backend="ray"``, :mod:`torchrl_voila.trainers.ray_backend`), with a progress bar.
* :func:`summarize` gives mean return with a 95 % confidence interval, success rate, steps and
  planning time; :func:`format_table` lays out a planner x budget table like the paper's
  Table I.
"""
from __future__ import annotations

import ctypes
import dataclasses
import importlib
import math
import multiprocessing
import os
import signal
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Callable, Iterable, Mapping, Sequence

import torch
from tqdm.auto import tqdm

from torchrl_voila._ray import RayBackend, resolve_backend
from torchrl_voila.envs import registry as problem_registry

__all__ = [
    "EpisodeResult",
    "PLANNERS",
    "build_planner",
    "discounted_return",
    "evaluate",
    "format_table",
    "paired_difference",
    "planner_uses_budget",
    "register_planner",
    "resolve_planner",
    "run_episode",
    "summarize",
]


@dataclasses.dataclass(frozen=True)
class PlannerEntry:
    """How to build a planner: ``"module:Class"`` and whether it takes a ``time_budget``."""

    target: str
    uses_budget: bool = True


#: Planner name -> entry. Imports happen only when a planner is built.
PLANNERS: dict[str, PlannerEntry] = {
    "vopp": PlannerEntry("torchrl_voila.planners:VOPPPlanner"),
    "pomcp": PlannerEntry("torchrl_voila.planners:POMCPPlanner"),
    "random": PlannerEntry("torchrl_voila.planners:RandomPlanner", uses_budget=False),
    "greedy": PlannerEntry("torchrl_voila.planners:GreedyPlanner", uses_budget=False),
    "rsac": PlannerEntry("torchrl_voila.rl:RSACPlanner", uses_budget=False),
}


def register_planner(name: str, target: str | type, *, uses_budget: bool = True) -> None:
    """Register a planner class (or ``"module:Class"``) under ``name`` for :func:`evaluate`.

    The class is called as ``cls(model, seed=..., [time_budget=...,] **planner_kwargs)``.
    """
    if not isinstance(target, str):
        target = f"{target.__module__}:{target.__qualname__}"
    PLANNERS[name] = PlannerEntry(target, uses_budget)


def _entry(name: str) -> PlannerEntry:
    if name not in PLANNERS:
        raise KeyError(f"unknown planner {name!r}; known planners: {', '.join(sorted(PLANNERS))}")
    return PLANNERS[name]


def planner_uses_budget(name: str) -> bool:
    """Whether planner ``name`` takes a ``time_budget`` (the random planner does not).

    Examples:
        >>> planner_uses_budget("pomcp"), planner_uses_budget("random")
        (True, False)
    """
    return _entry(name).uses_budget


def resolve_planner(name: str) -> type:
    """Import and return the class registered as planner ``name``.

    Examples:
        >>> resolve_planner("random").__name__
        'RandomPlanner'
    """
    entry = _entry(name)
    module_name, cls_name = entry.target.split(":")
    try:
        return getattr(importlib.import_module(module_name), cls_name)
    except (ImportError, AttributeError) as err:
        raise ImportError(f"planner {name!r} ({entry.target}) is not available: {err}") from err


def build_planner(planner: str | Callable, model, *, seed: int = 0, **planner_kwargs):
    """Build a planner for ``model``: a registered name or a class/factory.

    ``planner_kwargs`` may hold ``time_budget``; it is dropped for planners that take none.

    Examples:
        >>> from torchrl_voila.envs import make_model
        >>> build_planner("random", make_model("tiger"), time_budget=0.1, num_particles=10).num_particles
        10
        >>> build_planner("nope", make_model("tiger"))
        Traceback (most recent call last):
        ...
        KeyError: "unknown planner 'nope'; known planners: greedy, pomcp, random, rsac, vopp"
    """
    if isinstance(planner, str):
        cls = resolve_planner(planner)
        if not _entry(planner).uses_budget:
            planner_kwargs.pop("time_budget", None)
    else:
        cls = planner
    return cls(model, seed=seed, **planner_kwargs)


# ---------------------------------------------------------------------------- one episode
@dataclasses.dataclass
class EpisodeResult:
    """The outcome of one evaluation episode.

    Attributes:
        seed: the episode's seed (env and policy).
        discounted_return: ``sum_t gamma^t r_t``, first reward undiscounted.
        undiscounted_return: ``sum_t r_t``.
        num_steps: executed steps.
        terminated: whether the episode ended in a terminal state (not by truncation).
        success: terminated in a state the problem counts as a success (``model.is_success``).
        planning_time: mean seconds per step the policy spent choosing its action (the
            policy's ``"planning_time"`` output if it writes one, else wall time per step).
        wall_time: seconds for the whole episode (policy, belief update and env).
        belief_update_time: mean seconds per step of the policy's belief update (its
            ``"belief_update_time"`` output; 0 for a policy without one).
    """

    seed: int
    discounted_return: float
    undiscounted_return: float
    num_steps: int
    terminated: bool
    success: bool
    planning_time: float
    wall_time: float
    belief_update_time: float = 0.0

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping) -> "EpisodeResult":
        # Fields with a default may be missing from files written before they existed.
        return cls(**{field.name: data[field.name] for field in dataclasses.fields(cls)
                      if field.name in data or field.default is dataclasses.MISSING})


def discounted_return(rewards: torch.Tensor | Sequence[float], discount: float) -> float:
    """``sum_t discount^t * rewards[t]`` (benchmarks.md 4c: the first reward is undiscounted).

    Examples:
        >>> discounted_return([-1.0, -1.0, 10.0], 0.5)
        1.0
    """
    rewards = torch.as_tensor(rewards, dtype=torch.float64).reshape(-1).cpu()
    weights = discount ** torch.arange(rewards.numel(), dtype=torch.float64)
    return float((weights * rewards).sum())


def run_episode(env, policy, *, seed: int, max_steps: int | None = None) -> EpisodeResult:
    """Run one episode of ``policy`` in ``env`` (a single env from ``torchrl_voila.envs.make``).

    The env, its model, the policy and the policy's model are reseeded from ``seed`` and the
    policy is reset, so the result depends on ``seed`` only (up to wall-clock budgets).

    Args:
        env: an unbatched env with ``InitTracker`` (what ``make(name)`` returns).
        policy: any TorchRL policy; ``manual_seed``/``reset`` are used when it has them.
        seed: the episode's seed.
        max_steps: truncation; default (and at most, by the env) the problem's episode length.

    Examples:
        >>> from torchrl_voila.envs import make
        >>> from torchrl_voila.planners import RandomPlanner
        >>> env = make("tiger")
        >>> policy = RandomPlanner(env.model, num_particles=10)
        >>> result = run_episode(env, policy, seed=0, max_steps=10)
        >>> result.num_steps, result.terminated, result.success
        (10, False, False)
        >>> run_episode(env, policy, seed=0, max_steps=10).discounted_return == result.discounted_return
        True
    """
    if tuple(env.batch_size) != ():
        raise ValueError(f"run_episode needs an unbatched env (batch_size=()), got {tuple(env.batch_size)}")
    model = env.model
    max_steps = model.max_episode_steps if max_steps is None else int(max_steps)
    if max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    seed = int(seed)
    env.set_seed(seed)
    model.manual_seed(seed)
    if policy is not None:
        policy_model = getattr(policy, "model", None)
        if policy_model is not None and policy_model is not model and hasattr(policy_model, "manual_seed"):
            policy_model.manual_seed(seed)
        if hasattr(policy, "manual_seed"):
            policy.manual_seed(seed)
        if hasattr(policy, "reset"):
            policy.reset()
    start = time.perf_counter()
    with torch.no_grad():
        rollout = env.rollout(max_steps, policy=policy, break_when_any_done=True)
    wall_time = time.perf_counter() - start
    rewards = rollout.get(("next", "reward")).reshape(-1)
    num_steps = int(rewards.numel())
    terminated = bool(rollout.get(("next", "terminated")).reshape(num_steps, -1)[-1].any())
    success = terminated and bool(model.is_success(env.true_state).all())
    if "planning_time" in rollout.keys():
        planning_time = float(rollout.get("planning_time").double().mean())
    else:
        planning_time = wall_time / num_steps
    belief_update_time = 0.0
    if "belief_update_time" in rollout.keys():
        belief_update_time = float(rollout.get("belief_update_time").double().mean())
    return EpisodeResult(
        seed=seed,
        discounted_return=discounted_return(rewards, model.discount),
        undiscounted_return=float(rewards.double().sum()),
        num_steps=num_steps,
        terminated=terminated,
        success=success,
        planning_time=planning_time,
        wall_time=wall_time,
        belief_update_time=belief_update_time,
    )


# ---------------------------------------------------------------------------- many episodes
@dataclasses.dataclass(frozen=True)
class _EvaluationSpec:
    """Everything a worker process needs to rebuild the env and the planner (picklable)."""

    problem: str
    planner: str | Callable
    problem_kwargs: dict
    planner_kwargs: dict
    device: str | None
    max_steps: int | None
    planner_model: Callable | None
    problem_target: str | None  # so problems registered at run time resolve in workers too
    env_kwargs: dict = dataclasses.field(default_factory=dict)  # the env's only, on top of problem_kwargs

    def build(self):
        if self.problem_target is not None:
            problem_registry.register(self.problem, self.problem_target)
        env = problem_registry.make(self.problem, device=self.device, **{**self.problem_kwargs, **self.env_kwargs})
        if self.planner_model is not None:
            model = self.planner_model()
        else:  # the planner's own copy of the true model (hand-crafted problems)
            kwargs = dict(self.problem_kwargs)
            if self.device is not None:
                kwargs.setdefault("device", self.device)
            model = problem_registry.make_model(self.problem, **kwargs)
        policy = build_planner(self.planner, model, **self.planner_kwargs)
        return env, policy


_WORKER: dict = {}


def _die_with_parent(parent_pid: int) -> None:
    """Linux: have the kernel SIGTERM this worker when its parent process dies.

    A ``voila bench`` killed with SIGTERM/SIGKILL runs no cleanup, and its pool's workers
    would otherwise play out their episodes as orphans, holding the CPU.
    """
    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGTERM), 0, 0, 0)  # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() != parent_pid:  # the parent died before the request took effect
        os._exit(1)


def _worker_init(spec: _EvaluationSpec, parent_pid: int | None = None) -> None:
    if parent_pid is not None:
        _die_with_parent(parent_pid)
    torch.set_num_threads(1)  # one core per worker: workers share the machine
    _WORKER["spec"] = spec
    _WORKER["env"], _WORKER["policy"] = spec.build()


def _worker_episode(seed: int) -> EpisodeResult:
    return run_episode(_WORKER["env"], _WORKER["policy"], seed=seed, max_steps=_WORKER["spec"].max_steps)


def evaluate(
    problem: str,
    planner: str | Callable,
    *,
    problem_kwargs: Mapping | None = None,
    planner_kwargs: Mapping | None = None,
    episodes: int,
    seed: int = 0,
    workers: int = 1,
    progress: bool = True,
    device: str | None = None,
    max_steps: int | None = None,
    planner_model: Callable | None = None,
    desc: str | None = None,
    completed: Iterable[EpisodeResult] | None = None,
    on_result: Callable[[EpisodeResult], None] | None = None,
    backend: str | RayBackend = "local",
    env_kwargs: Mapping | None = None,
) -> list[EpisodeResult]:
    """Run ``episodes`` episodes of a planner on a registered problem.

    Args:
        problem: a registered problem name (``torchrl_voila.envs.registered_problems()``).
        planner: a name in :data:`PLANNERS` (``"vopp"``, ``"pomcp"``, ``"random"``) or a
            class/factory called as ``planner(model, seed=..., **planner_kwargs)``.
        problem_kwargs: constructor arguments of the problem (``{"n": 20, "m": 20}``).
        planner_kwargs: constructor arguments of the planner (``{"time_budget": 0.1}``).
        episodes: number of episodes; episode ``i`` uses seed ``seed + i``.
        seed: seed of the first episode.
        workers: processes (spawned; one torch thread each); 1 runs in this process. Every
            argument must then be picklable (names, kwargs, module-level factories). On Ray:
            the episode tasks in flight at once.
        progress: show a tqdm progress bar.
        device: device of the env and the planner's model.
        max_steps: episode truncation (default: the problem's episode length).
        planner_model: zero-argument factory of the model the planner plans with (e.g. a
            learned model); default: a fresh instance of the problem's own model.
        desc: progress bar label.
        completed: results of episodes already played (e.g. read back from an interrupted
            run's file): their seeds are not played again and their results are returned as
            given. Each must be one of this call's seeds.
        on_result: called with each newly finished episode's result as it arrives (in
            completion order, not seed order), e.g. to write partial results to disk.
        backend: ``"local"`` (this process or a local process pool), ``"ray"`` (episode tasks
            on the Ray cluster this process is connected to, else a new local one) or a
            :class:`~torchrl_voila._ray.RayBackend` (address, CPUs and GPUs per task, retries).
            Every backend gives the same results for the same seeds (fixed iterations).
        env_kwargs: constructor arguments of the *env* only, on top of ``problem_kwargs``: the
            world the episodes play in, while the planner's model keeps ``problem_kwargs`` (its
            prior). E.g. ``{"wall_config": 3}`` plays LeggedNavigation's third layout while the
            planner's belief stays uniform over all five, to be inferred from the camera.

    Returns:
        The episodes' results, in seed order.

    Examples:
        >>> results = evaluate("tiger", "random", planner_kwargs={"num_particles": 10},
        ...                    episodes=2, max_steps=5, progress=False)
        >>> [r.seed for r in results], [r.num_steps for r in results]
        ([0, 1], [5, 5])
    """
    if not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be a positive int, got {episodes!r}")
    if not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be a positive int, got {workers!r}")
    ray_backend = resolve_backend(backend)
    if isinstance(planner, str):
        resolve_planner(planner)  # fail fast on an unknown or broken planner, before any process starts
    key = problem.lower().replace("-", "_")
    spec = _EvaluationSpec(
        problem=problem,
        planner=planner,
        problem_kwargs=dict(problem_kwargs or {}),
        planner_kwargs=dict(planner_kwargs or {}),
        device=None if device is None else str(device),
        max_steps=max_steps,
        planner_model=planner_model,
        problem_target=problem_registry._REGISTRY.get(key) if workers > 1 or ray_backend else None,
        env_kwargs=dict(env_kwargs or {}),
    )
    seeds = [int(seed) + i for i in range(episodes)]
    done = {r.seed: r for r in (completed or ())}
    foreign = sorted(set(done) - set(seeds))
    if foreign:
        raise ValueError(f"completed holds episodes of seeds {foreign}, which are not among this call's seeds "
                         f"{seeds[0]}..{seeds[-1]}")
    todo = [s for s in seeds if s not in done]
    label = desc if desc is not None else f"{planner if isinstance(planner, str) else getattr(planner, '__name__', 'planner')} on {problem}"
    bar = tqdm(total=episodes, initial=len(done), desc=label, disable=not progress, leave=False, dynamic_ncols=True)
    results: dict[int, EpisodeResult] = dict(done)

    def record(result: EpisodeResult) -> None:
        results[result.seed] = result
        if on_result is not None:
            on_result(result)
        bar.update(1)
        bar.set_postfix(mean_return=f"{sum(r.discounted_return for r in results.values()) / len(results):.2f}")

    try:
        if todo and ray_backend is not None:
            from torchrl_voila.trainers.ray_backend import run_episodes_on_ray  # imports ray: only here

            run_episodes_on_ray(spec, todo, backend=ray_backend, workers=workers, record=record)
        elif todo and workers == 1:
            env, policy = spec.build()
            for episode_seed in todo:
                record(run_episode(env, policy, seed=episode_seed, max_steps=max_steps))
        elif todo:
            context = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(
                max_workers=min(workers, len(todo)), mp_context=context, initializer=_worker_init,
                initargs=(spec, os.getpid()),
            ) as pool:
                futures = [pool.submit(_worker_episode, episode_seed) for episode_seed in todo]
                try:
                    for future in as_completed(futures):
                        record(future.result())
                except BaseException:
                    # Ctrl-C or a failed episode: stop the other episodes now instead of
                    # waiting for them in the pool's shutdown (which forgets its processes,
                    # so take them first).
                    processes = list((getattr(pool, "_processes", None) or {}).values())
                    pool.shutdown(wait=False, cancel_futures=True)
                    for process in processes:
                        process.terminate()
                    raise
    finally:
        bar.close()
    return [results[s] for s in seeds]


# ---------------------------------------------------------------------------- summaries
def _mean_and_ci(values: Sequence[float]) -> tuple[float, float]:
    """Mean and 95 % CI half-width (1.96 standard errors, sample std; 0 for one value)."""
    n = len(values)
    mean = sum(values) / n
    if n < 2:
        return mean, 0.0
    variance = sum((v - mean) ** 2 for v in values) / (n - 1)
    return mean, 1.96 * math.sqrt(variance / n)


def summarize(results: Sequence[EpisodeResult]) -> dict:
    """Aggregate episodes: mean discounted return with its 95 % CI, success rate, steps, time.

    Examples:
        >>> rs = [EpisodeResult(i, float(i), float(i), 10, i > 0, i > 0, 0.1, 1.0) for i in range(3)]
        >>> s = summarize(rs)
        >>> s["mean_return"], round(s["ci95_return"], 3), round(s["success_rate"], 3)
        (1.0, 1.132, 0.667)
    """
    if not results:
        raise ValueError("summarize needs at least one EpisodeResult")
    mean_return, ci_return = _mean_and_ci([r.discounted_return for r in results])
    success_rate, ci_success = _mean_and_ci([float(r.success) for r in results])
    return {
        "episodes": len(results),
        "mean_return": mean_return,
        "ci95_return": ci_return,
        "mean_undiscounted_return": sum(r.undiscounted_return for r in results) / len(results),
        "success_rate": success_rate,
        "ci95_success": ci_success,
        "mean_steps": sum(r.num_steps for r in results) / len(results),
        "mean_planning_time": sum(r.planning_time for r in results) / len(results),
        "mean_wall_time": sum(r.wall_time for r in results) / len(results),
        "mean_belief_update_time": sum(r.belief_update_time for r in results) / len(results),
    }


def paired_difference(results: Sequence[EpisodeResult], baseline: Sequence[EpisodeResult]) -> dict:
    """Mean discounted-return difference ``results - baseline`` over the seeds both ran, with
    its 95 % CI (1.96 standard errors of the per-seed differences) and the number of pairs.

    Examples:
        >>> a = [EpisodeResult(i, 2.0 + i, 0.0, 1, True, True, 0.1, 1.0) for i in range(3)]
        >>> b = [EpisodeResult(i, 1.0 + i + 0.1 * i, 0.0, 1, True, True, 0.1, 1.0) for i in range(3)]
        >>> d = paired_difference(a, b)
        >>> round(d["mean"], 3), round(d["ci95"], 3), d["pairs"]
        (0.9, 0.113, 3)
    """
    by_seed = {r.seed: r.discounted_return for r in baseline}
    differences = [r.discounted_return - by_seed[r.seed] for r in results if r.seed in by_seed]
    if not differences:
        raise ValueError("paired_difference: the two result lists share no seed")
    mean, ci = _mean_and_ci(differences)
    return {"mean": mean, "ci95": ci, "pairs": len(differences)}


def format_table(
    summaries: Mapping[str, Mapping[float, Mapping]],
    *,
    metric: str = "return",
    digits: int = 1,
    title: str = "Planner",
) -> str:
    """A markdown table, one row per planner and one column per budget (the paper's Table I).

    Args:
        summaries: ``{planner: {budget_seconds: summarize(...)}}``.
        metric: ``"return"`` (mean +- 95 % CI) or ``"success"`` (success rate in %, +- CI).
        digits: decimals.
        title: header of the first column.

    Examples:
        >>> cell = {"mean_return": 8.84, "ci95_return": 1.02, "success_rate": 0.9, "ci95_success": 0.05}
        >>> print(format_table({"vopp": {0.01: cell, 0.1: cell}}))
        | Planner | 0.01 s | 0.1 s |
        |---|---|---|
        | vopp | 8.8 ± 1.0 | 8.8 ± 1.0 |
        >>> print(format_table({"vopp": {0.01: cell}}, metric="success"))
        | Planner | 0.01 s |
        |---|---|
        | vopp | 90.0 % ± 5.0 |
    """
    if metric not in ("return", "success"):
        raise ValueError(f"metric must be 'return' or 'success', got {metric!r}")
    budgets = sorted({float(b) for cells in summaries.values() for b in cells})
    lines = [
        "| " + " | ".join([title] + [f"{b:g} s" for b in budgets]) + " |",
        "|" + "---|" * (len(budgets) + 1),
    ]
    for planner, cells in summaries.items():
        by_budget = {float(b): s for b, s in cells.items()}
        row = [planner]
        for budget in budgets:
            s = by_budget.get(budget)
            if s is None:
                row.append("-")
            elif metric == "return":
                row.append(f"{s['mean_return']:.{digits}f} ± {s['ci95_return']:.{digits}f}")
            else:
                row.append(f"{100 * s['success_rate']:.{digits}f} % ± {100 * s['ci95_success']:.{digits}f}")
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)
