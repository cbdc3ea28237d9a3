"""Hand-crafted benchmark problems (benchmarks.md), each a vectorized ``POMDPModel``."""
from torchrl_voila.envs.problems.tiger import Tiger

__all__ = ["Tiger"]
