"""Planners: VOPP, POMCP, the one-step-lookahead and random baselines, all belief-tracking TorchRL policies."""
from torchrl_voila.planners.random import RandomPlanner
from torchrl_voila.planners.greedy import GreedyPlanner
from torchrl_voila.planners.pomcp import POMCPPlanner
from torchrl_voila.planners.vopp import VOPPConfig, VOPPPlanner, plan

__all__ = ["GreedyPlanner", "RandomPlanner", "POMCPPlanner", "VOPPPlanner", "VOPPConfig", "plan"]
