"""Pickling for objects that hold ``torch.Generator`` attributes (models, planners).

TorchRL's multi-process collectors send the policy to every worker by pickling it. Under the
default ``spawn`` start method a ``torch.Generator`` pickles its state as a fresh tensor, which
``torch.multiprocessing`` shares through a file descriptor; the tensor is freed before the
worker starts, so the start fails with ``bad value(s) in fds_to_keep``. :class:`PicklableGenerators`
stores each generator as its device and state *bytes* instead and recreates it on unpickling,
with the same state: a pickled and restored object draws the same numbers as the original.
"""
from __future__ import annotations

import torch

__all__ = ["PicklableGenerators"]


class _GeneratorState:
    """A ``torch.Generator`` as plain data: its device and its state bytes."""

    __slots__ = ("device", "state")

    def __init__(self, generator: torch.Generator) -> None:
        self.device = str(generator.device)
        self.state = generator.get_state().numpy().tobytes()

    def __getstate__(self):
        return self.device, self.state

    def __setstate__(self, data) -> None:
        self.device, self.state = data

    def restore(self) -> torch.Generator:
        generator = torch.Generator(device=self.device)
        generator.set_state(torch.frombuffer(bytearray(self.state), dtype=torch.uint8))
        return generator


class PicklableGenerators:
    """Mixin: pickle ``torch.Generator`` attributes as bytes; leave caches out.

    Attributes whose name starts with one of :attr:`_transient_prefixes` (caches such as a
    reused search tree) are not pickled; the restored object has them set to ``None``.

    Examples:
        >>> import pickle
        >>> from torchrl_voila.envs.problems import Tiger   # POMDPModel is a PicklableGenerators
        >>> a = Tiger(seed=0)
        >>> b = pickle.loads(pickle.dumps(a))
        >>> bool(torch.equal(torch.rand(3, generator=a.generator), torch.rand(3, generator=b.generator)))
        True
    """

    #: Name prefixes of attributes left out of the pickled state.
    _transient_prefixes: tuple[str, ...] = ()

    def __getstate__(self) -> dict:
        state = {}
        for key, value in self.__dict__.items():
            if self._transient_prefixes and key.startswith(self._transient_prefixes):
                state[key] = None
            elif isinstance(value, torch.Generator):
                state[key] = _GeneratorState(value)
            else:
                state[key] = value
        return state

    def __setstate__(self, state: dict) -> None:
        state = {k: v.restore() if isinstance(v, _GeneratorState) else v for k, v in state.items()}
        parent = getattr(super(), "__setstate__", None)
        if parent is not None:  # nn.Module's fills in attributes of older pickles
            parent(state)
        else:
            self.__dict__.update(state)
