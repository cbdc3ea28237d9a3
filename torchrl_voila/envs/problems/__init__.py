"""Hand-crafted benchmark problems (benchmarks.md), each a vectorized ``POMDPModel``."""
from torchrl_voila.envs.problems.tiger import Tiger
from torchrl_voila.envs.problems.floor_positioning import FloorPositioning
from torchrl_voila.envs.problems.mars import MARS
from torchrl_voila.envs.problems.rocksample import RockSample
from torchrl_voila.envs.problems.navigation import Navigation

__all__ = ["Tiger", "MARS", "RockSample", "FloorPositioning", "Navigation"]
