"""Problem registry: ``make("navigation")``, ``make("mars", n=20, m=20)``, ...

Entries are import paths, so listing the registry imports nothing heavy.
"""
from __future__ import annotations

import importlib

from torchrl.envs import InitTracker, TransformedEnv

from torchrl_voila.envs.env import POMDPEnv
from torchrl_voila.envs.model import POMDPModel
from torchrl_voila.envs.validation import check_device

__all__ = ["make", "make_model", "problem_class", "register", "registered_problems"]

_REGISTRY: dict[str, str] = {
    "tiger": "torchrl_voila.envs.problems.tiger:Tiger",
    "rocksample": "torchrl_voila.envs.problems.rocksample:RockSample",
    "navigation": "torchrl_voila.envs.problems.navigation:Navigation",
    "mars": "torchrl_voila.envs.problems.mars:MARS",
    "floor_positioning": "torchrl_voila.envs.problems.floor_positioning:FloorPositioning",
    "legged_navigation": "torchrl_voila.envs.mujoco.legged_navigation:LeggedNavigation",
    "target_finding": "torchrl_voila.envs.mujoco.target_finding:TargetFinding",
}


def register(name: str, target: str | type) -> None:
    """Register a problem under ``name``: a ``POMDPModel`` subclass or ``"module:Class"``."""
    if not isinstance(target, str):
        target = f"{target.__module__}:{target.__qualname__}"
    _REGISTRY[name] = target


def registered_problems() -> list[str]:
    """Names accepted by :func:`make` and :func:`make_model`."""
    return sorted(_REGISTRY)


def problem_class(name: str) -> type[POMDPModel]:
    """The ``POMDPModel`` subclass registered as ``name`` (imported, not instantiated).

    Examples:
        >>> problem_class("tiger").__name__
        'Tiger'
    """
    key = name.lower().replace("-", "_")
    if key not in _REGISTRY:
        raise KeyError(f"unknown problem {name!r}; known problems: {', '.join(registered_problems())}")
    module_name, cls_name = _REGISTRY[key].split(":")
    return getattr(importlib.import_module(module_name), cls_name)


def make_model(name: str, **kwargs) -> POMDPModel:
    """Build the problem's ``POMDPModel`` (``kwargs`` go to its constructor).

    Examples:
        >>> make_model("tiger").num_actions
        3
        >>> make_model("nope")
        Traceback (most recent call last):
        ...
        KeyError: "unknown problem 'nope'; known problems: ..."
    """
    cls = problem_class(name)
    if kwargs.get("device") is not None:
        # before the constructor: torch's own error for a missing CUDA is an AssertionError
        kwargs["device"] = check_device(kwargs["device"], f"{cls.__name__}: device")
    return cls(**kwargs)


def make(
    name: str,
    *,
    batch_size=(),
    device=None,
    seed: int | None = None,
    expose_state: bool = False,
    init_tracker: bool = True,
    **kwargs,
):
    """Build a ``POMDPEnv`` for a registered problem, with ``InitTracker`` applied by default.

    The returned env's ``.model`` is the problem's ``POMDPModel`` (a ``TransformedEnv``
    forwards the attribute to its base env).

    Examples:
        >>> env = make("tiger", batch_size=[4], seed=0)
        >>> env.model.discount
        0.95
        >>> sorted(env.reset().keys())
        ['done', 'is_init', 'observation', 'step_count', 'terminated', 'truncated']
    """
    model_kwargs = dict(kwargs)
    if device is not None:
        model_kwargs.setdefault("device", device)
    model = make_model(name, **model_kwargs)
    env = POMDPEnv(model, batch_size=batch_size, device=device, expose_state=expose_state, seed=seed)
    return TransformedEnv(env, InitTracker()) if init_tracker else env
