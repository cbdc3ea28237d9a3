"""Input checks shared by every model, env, filter and planner.

One place that turns wrong shapes, dtypes, out-of-range actions and NaN into errors that say
what is wrong and what was expected. Value checks (range, NaN) read tensor values, which costs
a device sync on CUDA; callers on a trusted hot path pass ``values=False``.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase

__all__ = ["check_action", "check_observation", "check_state", "POMDPInputError"]


class POMDPInputError(ValueError):
    """A tensor handed to a POMDP model, env, filter or planner is malformed."""


def check_action(model, action, batch: torch.Size, *, values: bool = True) -> None:
    """Check that ``action`` is an integer tensor of shape ``batch`` within ``[0, |A|)``."""
    if not isinstance(action, torch.Tensor):
        raise POMDPInputError(f"{model.name}: action must be a torch.Tensor, got {type(action).__name__}")
    if action.dtype.is_floating_point or action.dtype == torch.bool or action.is_complex():
        raise POMDPInputError(
            f"{model.name}: action must be an integer tensor (action ids), got dtype {action.dtype}"
        )
    if action.shape != batch:
        raise POMDPInputError(
            f"{model.name}: action has shape {tuple(action.shape)}, expected {tuple(batch)} "
            "(one action id per simulation; one-hot actions are not accepted)"
        )
    if values and action.numel():
        lo, hi = int(action.min()), int(action.max())
        if lo < 0 or hi >= model.num_actions:
            raise POMDPInputError(
                f"{model.name}: action ids must lie in [0, {model.num_actions}), got range [{lo}, {hi}]"
            )


def check_observation(model, observation, batch: torch.Size, *, values: bool = True) -> None:
    """Check that ``observation`` has shape ``batch + observation_spec.shape`` and no NaN."""
    if not isinstance(observation, torch.Tensor):
        raise POMDPInputError(
            f"{model.name}: observation must be a torch.Tensor, got {type(observation).__name__}"
        )
    expected = torch.Size(batch) + model.observation_spec.shape
    if observation.shape != expected:
        raise POMDPInputError(
            f"{model.name}: observation has shape {tuple(observation.shape)}, expected "
            f"{tuple(expected)} (batch {tuple(batch)} + observation_spec {tuple(model.observation_spec.shape)})"
        )
    if values and observation.dtype.is_floating_point and observation.numel():
        if not torch.isfinite(observation).all():
            raise POMDPInputError(f"{model.name}: observation contains NaN or infinite values")


def check_state(model, state, batch: torch.Size) -> None:
    """Check that ``state`` is a TensorDict with batch ``batch`` and the spec's keys."""
    if not isinstance(state, TensorDictBase):
        raise POMDPInputError(f"{model.name}: state must be a TensorDict, got {type(state).__name__}")
    if state.batch_size != batch:
        raise POMDPInputError(
            f"{model.name}: state has batch size {tuple(state.batch_size)}, expected {tuple(batch)}"
        )
    missing = [k for k in model.state_spec.keys() if k not in state.keys()]
    if missing:
        raise POMDPInputError(
            f"{model.name}: state is missing keys {missing}; expected {sorted(model.state_spec.keys())}"
        )
