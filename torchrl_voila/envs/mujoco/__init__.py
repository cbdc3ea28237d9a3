"""MuJoCo robot problems: LeggedNavigation (onboard camera) and TargetFinding (lidar).

Batched POMDP models over MuJoCo physics (paper Sec. IV-A), registered as
``make("legged_navigation", ...)`` and ``make("target_finding", ...)``. Rendering is headless
(``MUJOCO_GL=egl``, set by :mod:`torchrl_voila` on Linux unless already set).
"""
from torchrl_voila.envs.mujoco.commands import COMMAND_NAMES, CommandSet
from torchrl_voila.envs.mujoco.legged_navigation import LeggedNavigation
from torchrl_voila.envs.mujoco.target_finding import TargetFinding
from torchrl_voila.envs.mujoco.top_view import render_top_view

__all__ = ["COMMAND_NAMES", "CommandSet", "LeggedNavigation", "TargetFinding", "render_top_view"]
