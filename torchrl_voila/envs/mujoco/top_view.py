"""``render_top_view``: a bird's-eye picture of a robot problem's state, for docs and episode strips.

Drawn with matplotlib from the same rectangles the collision test uses
(:meth:`scene_rectangles`), so the picture shows what the task checks: fixed obstacles and
outer walls in grey, the parts that differ between states (LeggedNavigation's walls,
TargetFinding's boxes) in red, the goal (or target) in green, the robot's footprint with its
heading, and optionally a trajectory and lidar rays.
"""
from __future__ import annotations

import io
import math

import numpy as np
import torch

from torchrl_voila.io.atomic import atomic_write

__all__ = ["render_top_view", "save_png"]


def render_top_view(
    model,
    state,
    *,
    trajectory: torch.Tensor | None = None,
    lidar: torch.Tensor | None = None,
    size_px: int = 320,
    path: str | None = None,
    title: str | None = None,
) -> np.ndarray:
    """An RGB picture ``uint8[H, W, 3]`` of one state (a TensorDict with no batch dims).

    Args:
        model: a :class:`~torchrl_voila.envs.mujoco.problem.RobotProblem`.
        state: one state of ``model``.
        trajectory: ``[T, 2]`` robot positions to draw as a line.
        lidar: ``[num_rays]`` ranges to draw as rays from the robot (counter-clockwise from
            its heading, as :class:`~torchrl_voila.envs.mujoco.sensors.Lidar` reads them).
        size_px: the picture's longer side in pixels.
        path: also write it there as a PNG.
        title: a caption above the map.

    Examples:
        >>> from torchrl_voila.envs.mujoco import LeggedNavigation
        >>> model = LeggedNavigation(wall_config=1)
        >>> state = model.initial_belief(1)["state"][0]
        >>> render_top_view(model, state, size_px=160).shape
        (160, 160, 3)
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib import patches
    from matplotlib.figure import Figure

    flat = state.unsqueeze(0)
    x_lo, x_hi, y_lo, y_hi = model.world_bounds
    width, height = x_hi - x_lo, y_hi - y_lo
    scale = size_px / max(width, height)
    dpi = 100
    fig = Figure(figsize=(width * scale / dpi, height * scale / dpi), dpi=dpi)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.set_xlim(x_lo - 0.3, x_hi + 0.3)
    ax.set_ylim(y_lo - 0.3, y_hi + 0.3)
    ax.set_aspect("equal")
    ax.axis("off")
    ax.add_patch(patches.Rectangle((x_lo, y_lo), width, height, color=(0.93, 0.91, 0.86)))
    rectangles = model.scene_rectangles(flat)[0].cpu()
    movable = model.num_movable_rectangles
    for index, (cx, cy, hx, hy) in enumerate(rectangles.tolist()):
        colour = (0.8, 0.25, 0.2) if index >= len(rectangles) - movable else (0.45, 0.45, 0.5)
        ax.add_patch(patches.Rectangle((cx - hx, cy - hy), 2 * hx, 2 * hy, color=colour))
    for gx, gy, radius in model.goal_circles(flat)[0].cpu().tolist():
        ax.add_patch(patches.Circle((gx, gy), radius, color=(0.2, 0.75, 0.3), alpha=0.5))
    xy, yaw = model.robot_xy_yaw(flat)
    (rx, ry), heading = xy[0].tolist(), float(yaw[0])
    if lidar is not None:
        ranges = lidar.detach().cpu().reshape(-1).tolist()
        for k, distance in enumerate(ranges):
            angle = heading + 2 * math.pi * k / len(ranges)
            ax.plot([rx, rx + distance * math.cos(angle)], [ry, ry + distance * math.sin(angle)],
                    color=(0.95, 0.6, 0.1), linewidth=0.6)
    if trajectory is not None:
        points = trajectory.detach().cpu().reshape(-1, 2).numpy()
        ax.plot(points[:, 0], points[:, 1], color=(0.1, 0.3, 0.9), linewidth=1.2)
    radius = model.robot.radius
    ax.add_patch(patches.Circle((rx, ry), radius, color=(0.1, 0.1, 0.15)))
    ax.plot([rx, rx + 1.6 * radius * math.cos(heading)], [ry, ry + 1.6 * radius * math.sin(heading)],
            color=(0.95, 0.55, 0.1), linewidth=2)
    if title:
        ax.text(x_lo + 0.02 * width, y_hi - 0.02 * height, title, va="top", fontsize=8)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi)
    buffer.seek(0)
    from PIL import Image

    image = np.asarray(Image.open(buffer).convert("RGB"))
    if path is not None:
        save_png(image, path)
    return image


def save_png(image: np.ndarray, path) -> None:
    """Write an RGB ``uint8[H, W, 3]`` picture as a PNG, atomically."""
    from PIL import Image

    atomic_write(path, lambda file: Image.fromarray(image).save(file, format="PNG", optimize=True))
