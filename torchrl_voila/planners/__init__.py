"""Planners: VOPP, POMCP and the random baseline, all belief-tracking TorchRL policies."""
from torchrl_voila.planners.random import RandomPlanner

__all__ = ["RandomPlanner"]
