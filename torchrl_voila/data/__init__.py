"""Offline data: random-policy collection into replay buffers on disk, spec codecs.

(Atomic file writes are :mod:`torchrl_voila.io.atomic`'s.)
"""
from torchrl_voila.data.codec import SpecCodec, StateCodecs, flatten_transitions, state_codecs
from torchrl_voila.data.collection import (
    TransitionDataError,
    collect_transitions,
    load_transitions,
    read_manifest,
)
from torchrl_voila.data.samplers import NeighbourhoodSampler

__all__ = [
    "NeighbourhoodSampler",
    "SpecCodec",
    "StateCodecs",
    "TransitionDataError",
    "collect_transitions",
    "flatten_transitions",
    "load_transitions",
    "read_manifest",
    "state_codecs",
]
