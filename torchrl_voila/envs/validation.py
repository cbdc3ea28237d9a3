"""Input checks shared by every model, env, filter, planner and the command line.

One place that turns wrong shapes, dtypes, out-of-range actions and NaN into errors that say
what is wrong and what was expected. Value checks (range, NaN) read tensor values, which costs
a device sync on CUDA; callers on a trusted hot path pass ``values=False``.

Constructor arguments (a discount, a probability, a grid size, an episode length, a planning
budget) go through :func:`check_number` and its named forms, so every problem and planner
rejects NaN, infinities, booleans and fractional sizes the same way and names the argument.
"""
from __future__ import annotations

import math
import numbers

import torch
from tensordict import TensorDictBase
from torchrl.data import Binary, Categorical, MultiCategorical

__all__ = [
    "MAX_TIME_BUDGET",
    "NonFiniteModelError",
    "POMDPInputError",
    "check_action",
    "check_budget",
    "check_device",
    "check_discount",
    "check_model",
    "check_number",
    "check_observation",
    "check_probability",
    "check_state",
]

#: The longest planning budget accepted anywhere (planners, ``voila demo|bench|eval --budget``),
#: in seconds per step: 60 times the paper's largest budget (1 s). A larger or infinite budget
#: would never play a step.
MAX_TIME_BUDGET = 60.0


class POMDPInputError(ValueError):
    """A tensor handed to a POMDP model, env, filter or planner is malformed."""


class NonFiniteModelError(FloatingPointError):
    """A model returned a NaN or infinite reward or leaf value to a planner.

    Raised instead of planning on it: a NaN return makes every action comparison false, so a
    search would pick an arbitrary action (or fail far from the cause).

    Examples:
        >>> from torchrl_voila.envs.problems import Tiger
        >>> raise NonFiniteModelError(Tiger(), "reward", float("nan"))
        Traceback (most recent call last):
        ...
        torchrl_voila.envs.validation.NonFiniteModelError: Tiger returned a non-finite reward (nan) ...
    """

    def __init__(self, model, what: str, value) -> None:
        super().__init__(
            f"{model.name} returned a non-finite {what} ({value}) during planning: a planner needs "
            "finite rewards and leaf values; check the model (a learned model trained to NaN weights?)"
        )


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
    """Check that ``observation`` has shape ``batch + observation_spec.shape``, no NaN, and for
    discrete specs (``Categorical``, ``MultiCategorical``, ``Binary``) values inside the spec."""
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
    spec = model.observation_spec
    if values and observation.numel() and isinstance(spec, (Categorical, MultiCategorical, Binary)):
        # A discrete observation outside its spec has no likelihood; the filter would
        # otherwise weight it like a real one (Tiger's observation 7 read as "right").
        high = _discrete_high(spec, observation.device)
        fractional = observation.dtype.is_floating_point and bool((observation != observation.round()).any())
        if fractional or bool((observation < 0).any()) or bool((observation > high).any()):
            raise POMDPInputError(
                f"{model.name}: observation values must be integers in [0, {_describe_high(high)}] "
                f"({type(spec).__name__} spec), got range [{observation.min().item()}, {observation.max().item()}]"
            )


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


def _discrete_high(spec, device) -> torch.Tensor | int:
    """The largest value of a discrete spec (per element for a ``MultiCategorical``)."""
    if isinstance(spec, Binary):
        return 1
    if isinstance(spec, MultiCategorical):
        return spec.nvec.to(device) - 1
    return int(spec.space.n) - 1


def _describe_high(high) -> str:
    return str(high) if isinstance(high, int) else f"{high.min().item()}..{high.max().item()}"


# ---------------------------------------------------------------------- constructor arguments
def check_number(
    owner: str,
    name: str,
    value,
    *,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
    integer: bool = False,
):
    """Return ``value`` as a float (an int with ``integer=True``) after checking it.

    ``value`` must be a real number (not a bool, not a string), finite, within
    ``[low, high]`` (``low_open`` / ``high_open`` exclude the bound) and, with ``integer``,
    integral: ``3.0`` is accepted as ``3``, ``2.7`` is refused rather than truncated.

    ``owner`` (the class or command, may be empty) and ``name`` start the error message.

    Examples:
        >>> check_number("RockSample", "n", 7.0, low=1, integer=True)
        7
        >>> check_number("RockSample", "n", 2.7, low=1, integer=True)
        Traceback (most recent call last):
        ...
        ValueError: RockSample: n must be an integer, got 2.7
        >>> check_number("Tiger", "discount", float("nan"), low=0, high=1, low_open=True)
        Traceback (most recent call last):
        ...
        ValueError: Tiger: discount must be a finite number in (0, 1], got nan
    """
    where = _interval(low, high, low_open, high_open)
    wanted = "an integer" if integer else "a finite number"
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{_prefix(owner)}{name} must be {wanted}{where}, got {value!r}")
    number = float(value)
    if not math.isfinite(number):
        raise ValueError(f"{_prefix(owner)}{name} must be {wanted}{where}, got {value!r}")
    if integer:
        if not number.is_integer():
            raise ValueError(f"{_prefix(owner)}{name} must be an integer, got {value!r}")
        number = int(value) if isinstance(value, numbers.Integral) else int(number)
    too_low = low is not None and (number <= low if low_open else number < low)
    too_high = high is not None and (number >= high if high_open else number > high)
    if too_low or too_high:
        raise ValueError(f"{_prefix(owner)}{name} must be {'an integer' if integer else 'a number'}{where}, got {value!r}")
    return number


def _prefix(owner: str) -> str:
    return f"{owner}: " if owner else ""


def _interval(low, high, low_open, high_open) -> str:
    """`` in [0, 1]``, `` >= 1``, ... (empty without bounds), to follow "must be a number"."""
    if low is None and high is None:
        return ""
    if high is None:
        return f" {'>' if low_open else '>='} {low:g}"
    if low is None:
        return f" {'<' if high_open else '<='} {high:g}"
    return f" in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"


def check_probability(owner: str, name: str, value) -> float:
    """A probability in ``[0, 1]`` (see :func:`check_number`)."""
    return check_number(owner, name, value, low=0.0, high=1.0)


def check_discount(owner: str, value, name: str = "discount") -> float:
    """A discount factor in ``(0, 1]`` (see :func:`check_number`)."""
    return check_number(owner, name, value, low=0.0, high=1.0, low_open=True)


def check_budget(owner: str, value, name: str = "time_budget", *, allow_none: bool = True) -> float | None:
    """A planning budget: positive seconds per step, at most :data:`MAX_TIME_BUDGET`.

    ``None`` (no time limit) passes when ``allow_none``. An infinite or huge budget is refused:
    a planner would never return an action.

    Examples:
        >>> check_budget("voila bench", 0.1, "--budget")
        0.1
        >>> check_budget("voila bench", float("inf"), "--budget")
        Traceback (most recent call last):
        ...
        ValueError: voila bench: --budget must be positive seconds per step, at most MAX_TIME_BUDGET = 60 (a longer budget would never play a step), got inf
    """
    if value is None and allow_none:
        return None
    try:
        return check_number(owner, name, value, low=0.0, high=MAX_TIME_BUDGET, low_open=True)
    except ValueError:
        raise ValueError(
            f"{_prefix(owner)}{name} must be positive seconds per step, at most MAX_TIME_BUDGET = "
            f"{MAX_TIME_BUDGET:g} (a longer budget would never play a step), got {value!r}"
        ) from None


def check_device(device, owner: str = "device") -> torch.device:
    """``device`` as a ``torch.device``, refusing one this PyTorch build cannot use.

    Examples:
        >>> check_device("cpu")
        device(type='cpu')
        >>> check_device("gpu")
        Traceback (most recent call last):
        ...
        ValueError: device: 'gpu' is not a torch device (use 'cpu', 'cuda' or 'cuda:N')
    """
    try:
        device = torch.device(device)
    except (RuntimeError, TypeError):
        raise ValueError(f"{owner}: {device!r} is not a torch device (use 'cpu', 'cuda' or 'cuda:N')") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            build = "this PyTorch build has no CUDA" if torch.version.cuda is None else "no CUDA GPU is visible"
            raise ValueError(f"{owner}: {str(device)!r} is not available ({build}); use 'cpu'")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ValueError(
                f"{owner}: {str(device)!r} is not available ({torch.cuda.device_count()} CUDA device(s) visible)"
            )
    return device


def check_model(owner: str, model):
    """Return ``model`` if it is a :class:`~torchrl_voila.envs.POMDPModel`, else a clear TypeError.

    A list (what ``SerialEnv(...).model`` and ``ParallelEnv(...).model`` return: one model per
    sub-env) gets a pointer to :func:`~torchrl_voila.envs.make_model`.
    """
    from torchrl_voila.envs.model import POMDPModel  # model.py imports this module

    if isinstance(model, POMDPModel):
        return model
    if isinstance(model, (list, tuple)):
        raise TypeError(
            f"{owner} needs one POMDPModel, got a {type(model).__name__} of {len(model)} (what "
            "SerialEnv/ParallelEnv.model returns, one per sub-env): pass "
            "torchrl_voila.envs.make_model(problem, **kwargs) for the sub-envs' problem, or env.model[0]"
        )
    raise TypeError(f"{owner} needs a POMDPModel, got {type(model).__name__}")
