"""Planar geometry of the MuJoCo problems, on batched tensors.

The tasks' rewards and terminals are known functions of the state (the learned models take
them from the task, see :meth:`~torchrl_voila.envs.POMDPModel.reward_and_termination`), so
collision is decided here, in torch, from the robot's footprint disc and the scene's
axis-aligned rectangles, not from MuJoCo's contact list. MuJoCo's contacts stop the body at a
wall, which leaves the footprint overlapping it by the contact's penetration, and the
``margin`` makes a body resting against a wall count as touching it.

Orientation uses the continuous 6D representation (Zhou et al., 2019): the first two columns
of the rotation matrix, ``[r00, r10, r20, r01, r11, r21]``.
"""
from __future__ import annotations

import torch

__all__ = [
    "disc_hits_rectangles",
    "rectangle_distance",
    "yaw_to_6d",
    "yaw_from_6d",
    "rotation_from_6d",
    "rotation_to_6d",
]


def rectangle_distance(points: torch.Tensor, rectangles: torch.Tensor) -> torch.Tensor:
    """Euclidean distance from each point to each axis-aligned rectangle (0 inside).

    Args:
        points: ``[N, 2]``.
        rectangles: ``[R, 4]`` shared by all points, or ``[N, R, 4]`` per point, rows
            ``(centre_x, centre_y, half_x, half_y)``.

    Returns:
        ``[N, R]``.

    Examples:
        >>> rectangle_distance(torch.tensor([[0.0, 0.0], [3.0, 4.0]]), torch.tensor([[0.0, 0.0, 1.0, 1.0]]))
        tensor([[0.0000],
                [3.6056]])
    """
    if rectangles.dim() == 2:
        rectangles = rectangles.unsqueeze(0)
    centre, half = rectangles[..., :2], rectangles[..., 2:]
    outside = ((points.unsqueeze(1) - centre).abs() - half).clamp(min=0.0)
    return outside.norm(dim=-1)


def disc_hits_rectangles(
    points: torch.Tensor, radius: float, rectangles: torch.Tensor, margin: float = 0.0
) -> torch.Tensor:
    """Whether a disc of ``radius`` at each point overlaps any rectangle (``bool[N]``).

    ``rectangles`` as in :func:`rectangle_distance`; an empty set never overlaps.

    Examples:
        >>> walls = torch.tensor([[2.0, 0.0, 0.5, 5.0]])
        >>> disc_hits_rectangles(torch.tensor([[1.0, 0.0], [1.2, 3.0], [0.0, 0.0]]), 0.4, walls)
        tensor([False,  True, False])
    """
    if rectangles.shape[-2] == 0:
        return torch.zeros(points.shape[0], dtype=torch.bool, device=points.device)
    return (rectangle_distance(points, rectangles) < radius + margin).any(-1)


def yaw_to_6d(yaw: torch.Tensor) -> torch.Tensor:
    """The 6D orientation ``[..., 6]`` of a rotation by ``yaw`` about the vertical axis.

    Examples:
        >>> yaw_to_6d(torch.tensor([0.0]))
        tensor([[1., 0., 0., 0., 1., 0.]])
    """
    c, s, z = yaw.cos(), yaw.sin(), torch.zeros_like(yaw)
    return torch.stack([c, s, z, -s, c, z], dim=-1)


def yaw_from_6d(orientation: torch.Tensor) -> torch.Tensor:
    """Heading of the body's forward axis in the ground plane, ``atan2(r10, r00)``.

    Examples:
        >>> yaw_from_6d(yaw_to_6d(torch.tensor([0.5, -2.0])))
        tensor([ 0.5000, -2.0000])
    """
    return torch.atan2(orientation[..., 1], orientation[..., 0])


def rotation_from_6d(orientation: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``[..., 3, 3]`` from 6D orientations by Gram-Schmidt.

    Examples:
        >>> rotation_from_6d(yaw_to_6d(torch.tensor([0.0])))[0]
        tensor([[1., 0., 0.],
                [0., 1., 0.],
                [0., 0., 1.]])
    """
    a, b = orientation[..., :3], orientation[..., 3:]
    x = torch.nn.functional.normalize(a, dim=-1)
    y = torch.nn.functional.normalize(b - (x * b).sum(-1, keepdim=True) * x, dim=-1)
    z = torch.linalg.cross(x, y, dim=-1)
    return torch.stack([x, y, z], dim=-1)


def rotation_to_6d(rotation: torch.Tensor) -> torch.Tensor:
    """The 6D orientation ``[..., 6]`` (first two columns) of rotation matrices ``[..., 3, 3]``."""
    return torch.cat([rotation[..., :, 0], rotation[..., :, 1]], dim=-1)
