"""The Ray backend's configuration and its connection to a cluster (``pip install "torchrl_voila[ray]"``).

Kept at the package's ground, beside :mod:`torchrl_voila._gymnasium`, because two layers use
it: :func:`torchrl_voila.data.collect_transitions` (through TorchRL's ``RayCollector``) and
:func:`torchrl_voila.trainers.evaluate` (episodes as Ray tasks,
:mod:`torchrl_voila.trainers.ray_backend`). Nothing here imports ray until a backend
connects, so the local backend runs on an installation without it.

* :class:`RayBackend`: where to run (``address``) and what each task or collector worker
  reserves (``num_cpus``, ``num_gpus``); ``backend="ray"`` is ``RayBackend()``.
* :func:`resolve_backend`: ``"local"`` -> ``None``, ``"ray"`` / a :class:`RayBackend` -> one.
* :meth:`RayBackend.connect`: join the cluster this process is already connected to, the one
  at ``address``, or start a local one; a bad address fails at once with
  :class:`RayConnectionError`, naming the address and what to do.
"""
from __future__ import annotations

import dataclasses
import math
import socket
from typing import Any, Mapping

__all__ = ["BACKENDS", "RayBackend", "RayConnectionError", "import_ray", "resolve_backend"]

#: The names ``backend=`` accepts.
BACKENDS = ("local", "ray")

#: Seconds to wait for a TCP answer from a cluster head before calling its address bad
#: (ray.init itself retries a dead address for minutes).
PROBE_TIMEOUT_S = 5.0


class RayConnectionError(ConnectionError):
    """No Ray cluster could be reached at the given address."""


def import_ray():
    """The ``ray`` module, or an ImportError that says how to install it."""
    try:
        import ray
    except ImportError as err:
        raise ImportError(
            f"the Ray backend needs the ray package ({err}); install it with "
            "`pip install \"torchrl_voila[ray]\"` (or `pip install ray`), or use the local backend"
        ) from err
    return ray


def _host_and_port(address: str) -> tuple[str, int] | None:
    """``"host:port"`` or ``"ray://host:port"`` -> ``(host, port)``; ``None`` for ``"auto"`` and
    ``"local"``, which ray resolves itself. Anything else is refused.

    Examples:
        >>> _host_and_port("10.0.0.5:6379"), _host_and_port("ray://head:10001"), _host_and_port("auto")
        (('10.0.0.5', 6379), ('head', 10001), None)
        >>> _host_and_port("head")
        Traceback (most recent call last):
        ...
        torchrl_voila._ray.RayConnectionError: Ray address 'head' is not HOST:PORT, ray://HOST:PORT or auto ...
    """
    if address in ("auto", "local"):
        return None
    rest = address[len("ray://"):] if address.startswith("ray://") else address
    host, sep, port = rest.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise RayConnectionError(
            f"Ray address {address!r} is not HOST:PORT, ray://HOST:PORT or auto (e.g. 10.0.0.5:6379, the address "
            "`ray start --head` prints); leave it out to start a local cluster"
        )
    return host.strip("[]"), int(port)


@dataclasses.dataclass(frozen=True)
class RayBackend:
    """Run episodes (or collector workers) on a Ray cluster.

    Attributes:
        address: the cluster: ``"HOST:PORT"`` of its head (what ``ray start --head`` prints),
            ``"ray://HOST:PORT"`` (Ray Client), ``"auto"`` (the cluster running on this machine),
            or ``None``: the cluster this process is already connected to, else a new local one.
        num_cpus: CPUs each episode task (or collector worker) reserves; its torch threads.
        num_gpus: GPUs each one reserves (a fraction shares a GPU: ``0.25`` fits four per GPU);
            Ray sets ``CUDA_VISIBLE_DEVICES``, so ``device="cuda"`` is the task's own GPU.
        max_retries: times an episode is rerun after its worker process died (node lost,
            out of memory, killed); an episode that raises is not retried.
        init_kwargs: further :func:`ray.init` arguments (e.g. ``num_cpus`` of a new local
            cluster, ``runtime_env``).

    Examples:
        >>> RayBackend(num_gpus=0.25).task_options()
        {'num_cpus': 1.0, 'num_gpus': 0.25}
        >>> RayBackend(num_cpus=0)
        Traceback (most recent call last):
        ...
        ValueError: RayBackend: num_cpus must be a finite number > 0, got 0
    """

    address: str | None = None
    num_cpus: float = 1.0
    num_gpus: float = 0.0
    max_retries: int = 3
    init_kwargs: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        for name, low_ok in (("num_cpus", False), ("num_gpus", True)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
                    or value < 0 or (value == 0 and not low_ok):
                raise ValueError(f"RayBackend: {name} must be a finite number {'>= 0' if low_ok else '> 0'}, got {value!r}")
        if isinstance(self.max_retries, bool) or not isinstance(self.max_retries, int) or self.max_retries < 0:
            raise ValueError(f"RayBackend: max_retries must be an int >= 0, got {self.max_retries!r}")
        if self.address is not None:
            _host_and_port(self.address)  # a malformed address fails here, before any work

    @property
    def torch_threads(self) -> int:
        """The torch threads a task uses: its whole CPUs, at least one."""
        return max(1, int(self.num_cpus))

    def task_options(self) -> dict:
        """The resources of one task or actor, as ``ray.remote(...).options`` takes them."""
        return {"num_cpus": float(self.num_cpus), "num_gpus": float(self.num_gpus)}

    def connect(self):
        """Connect this process to the cluster and return the ``ray`` module.

        Reuses a connection this process already has (a ``HOST:PORT`` address is still checked
        to answer). A new local cluster (no ``address``)
        has no dashboard and keeps the workers' logs out of this terminal; it lives until
        this process exits, so the cells of one ``voila bench`` share it.
        """
        ray = import_ray()
        target = None if self.address is None else _host_and_port(self.address)
        if target is not None:
            self._probe(*target)  # even when connected: a wrong address is a mistake worth naming
        if ray.is_initialized():
            return ray
        kwargs = {"include_dashboard": False, "log_to_driver": False, **dict(self.init_kwargs)}
        if self.address is not None:
            kwargs["address"] = self.address
        try:
            ray.init(**kwargs)
        except (ConnectionError, ValueError, RuntimeError, TimeoutError) as err:
            where = f"at {self.address!r}" if self.address else "locally"
            raise RayConnectionError(
                f"could not connect to a Ray cluster {where}: {err}. Start one with `ray start --head` and pass "
                "the address it prints, or leave the address out to start a local cluster"
            ) from err
        return ray

    def _probe(self, host: str, port: int) -> None:
        try:
            socket.create_connection((host, port), timeout=PROBE_TIMEOUT_S).close()
        except OSError as err:
            raise RayConnectionError(
                f"no Ray cluster answers at {self.address!r} ({err.strerror or err}); check the head's address and "
                "port (`ray status` on the head prints them), start one there with `ray start --head`, or leave "
                "the address out to start a local cluster"
            ) from None


def resolve_backend(backend: "str | RayBackend | None") -> RayBackend | None:
    """``"local"`` (or ``None``) -> ``None``; ``"ray"`` -> ``RayBackend()``; a :class:`RayBackend` as given.

    Examples:
        >>> resolve_backend("local") is None, resolve_backend("ray")
        (True, RayBackend(address=None, num_cpus=1.0, num_gpus=0.0, max_retries=3, init_kwargs={}))
        >>> resolve_backend("dask")
        Traceback (most recent call last):
        ...
        ValueError: backend must be 'local', 'ray' or a RayBackend, got 'dask'
    """
    if backend is None or backend == "local":
        return None
    if backend == "ray":
        return RayBackend()
    if isinstance(backend, RayBackend):
        return backend
    raise ValueError(f"backend must be 'local', 'ray' or a RayBackend, got {backend!r}")
