"""Planners: VOPP, POMCP and the random baseline, all belief-tracking TorchRL policies."""
from torchrl_voila.planners.random import RandomPlanner
from torchrl_voila.planners.pomcp import POMCPPlanner
from torchrl_voila.planners.vopp import VOPPConfig, VOPPPlanner, plan

__all__ = ["RandomPlanner", "POMCPPlanner", "VOPPPlanner", "VOPPConfig", "plan"]
