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

import math

import torch

__all__ = [
    "cast_rays",
    "disc_hits_rectangles",
    "grid_cells",
    "grid_index",
    "rectangle_distance",
    "yaw_to_6d",
    "yaw_from_6d",
    "rotation_from_6d",
    "rotation_to_6d",
    "quaternion_to_rotation",
    "rotation_to_quaternion",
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


#: rows of :func:`cast_rays` computed at once: its ``[rows, R, K]`` temporaries then stay in cache
#: (20,000 rows x 32 rays x 16 rectangles: 0.09 CPU s in blocks of 1,024, 0.35 s in one)
RAY_BLOCK_ROWS = 1024


def cast_rays(origins: torch.Tensor, angles: torch.Tensor,
              rectangles: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The first axis-aligned rectangle each planar ray meets: ``(distance, index)``, ``[N, R]`` each.

    Ray ``r`` of row ``n`` starts at ``origins[n]`` and points along ``angles[n, r]`` (rad);
    ``rectangles`` are as in :func:`rectangle_distance` (``[K, 4]`` shared, or ``[N, K, 4]``).
    A ray that meets none gets ``inf`` and index ``-1``; an origin inside a rectangle is at
    distance 0 from it. Slab intersection, every ray against every rectangle as tensor ops
    (``[N, R, K]``), in blocks of :data:`RAY_BLOCK_ROWS` rows.

    Examples:
        >>> wall = torch.tensor([[3.0, 0.0, 0.5, 2.0], [6.0, 0.0, 0.5, 9.0]])  # faces at x = 2.5 and 5.5
        >>> distance, index = cast_rays(torch.zeros(1, 2), torch.tensor([[0.0, 0.5, 3.1416]]), wall)
        >>> distance.round(decimals=3), index
        (tensor([[2.5000, 2.8490,    inf]]), tensor([[ 0,  0, -1]]))
    """
    if rectangles.dim() == 2:
        rectangles = rectangles.unsqueeze(0)
    if not rectangles.shape[-2]:  # nothing to meet
        return origins.new_full(angles.shape, float("inf")), torch.full(angles.shape, -1, device=angles.device)
    if origins.shape[0] <= RAY_BLOCK_ROWS:  # one block (no rows included: a planner may ask for none)
        return _cast_block(origins, angles, rectangles)
    shared = rectangles.shape[0] == 1
    blocks = [_cast_block(origins[i : i + RAY_BLOCK_ROWS], angles[i : i + RAY_BLOCK_ROWS],
                          rectangles if shared else rectangles[i : i + RAY_BLOCK_ROWS])
              for i in range(0, origins.shape[0], RAY_BLOCK_ROWS)]  # blocks of rows, not a loop over rows
    return torch.cat([d for d, _ in blocks]), torch.cat([i for _, i in blocks])


def _cast_block(origins, angles, rectangles):
    """:func:`cast_rays` of one block of rows (``rectangles`` ``[1 or N, K, 4]``)."""
    def inverse(component):  # 1 / component without division by zero (a ray along an axis stays in its slab)
        return 1.0 / torch.where(component.abs() < 1e-12, torch.full_like(component, 1e-12), component)

    inv_x, inv_y = inverse(angles.cos()).unsqueeze(-1), inverse(angles.sin()).unsqueeze(-1)  # [N, R, 1]
    to_x = (rectangles[..., 0] - origins[:, None, 0]).unsqueeze(1)  # [N, 1, K]: centre minus origin
    to_y = (rectangles[..., 1] - origins[:, None, 1]).unsqueeze(1)
    # the face a ray enters a slab by is the one on its side: centre - sign(direction) * half
    half_x = inv_x.sign() * rectangles[..., 2].unsqueeze(-2)  # [N, R, K]
    half_y = inv_y.sign() * rectangles[..., 3].unsqueeze(-2)
    near = torch.maximum((to_x - half_x) * inv_x, (to_y - half_y) * inv_y)  # entering both slabs
    far = torch.minimum((to_x + half_x).mul_(inv_x), (to_y + half_y).mul_(inv_y))  # leaving the first
    distance = torch.where((far >= near) & (far >= 0), near.clamp_(min=0.0), float("inf"))
    nearest, index = distance.min(-1)
    return nearest, torch.where(torch.isfinite(nearest), index, -1)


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


def quaternion_to_rotation(quaternion: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``[..., 3, 3]`` of unit quaternions ``[..., 4]`` in MuJoCo's order ``(w, x, y, z)``.

    Examples:
        >>> half = torch.tensor([[0.5 ** 0.5, 0.0, 0.0, 0.5 ** 0.5]])  # 90 degrees about z
        >>> rotation_to_6d(quaternion_to_rotation(half)).round(decimals=4)
        tensor([[ 0.,  1.,  0., -1.,  0.,  0.]])
    """
    w, x, y, z = quaternion.unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]
    return torch.stack(rows, -1).reshape(*quaternion.shape[:-1], 3, 3)


def rotation_to_quaternion(rotation: torch.Tensor) -> torch.Tensor:
    """Unit quaternions ``[..., 4]`` ``(w, x, y, z)`` with ``w >= 0`` of rotation matrices ``[..., 3, 3]``.

    Each matrix is read through the largest of ``1 + trace`` and ``1 +- 2 r_ii - trace`` (the
    component that cannot be near zero), so the result is accurate for every rotation.

    Examples:
        >>> q = torch.tensor([[0.0, 1.0, 0.0, 0.0], [0.8, 0.0, 0.6, 0.0]])
        >>> rotation_to_quaternion(quaternion_to_rotation(q))
        tensor([[0.0000, 1.0000, 0.0000, 0.0000],
                [0.8000, 0.0000, 0.6000, 0.0000]])
    """
    r = rotation
    r00, r11, r22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    # 4 * q_i^2 for (w, x, y, z): pick the largest to divide by.
    squares = torch.stack([1 + r00 + r11 + r22, 1 + r00 - r11 - r22, 1 - r00 + r11 - r22, 1 - r00 - r11 + r22], -1)
    d21, d02, d10 = r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]
    s21, s02, s10 = r[..., 2, 1] + r[..., 1, 2], r[..., 0, 2] + r[..., 2, 0], r[..., 1, 0] + r[..., 0, 1]
    # Row k: 4 * q_k * (w, x, y, z).
    candidates = torch.stack([
        torch.stack([squares[..., 0], d21, d02, d10], -1),
        torch.stack([d21, squares[..., 1], s10, s02], -1),
        torch.stack([d02, s10, squares[..., 2], s21], -1),
        torch.stack([d10, s02, s21, squares[..., 3]], -1),
    ], -2)
    best = squares.argmax(-1)
    picked = torch.gather(candidates, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = picked / (2 * squares.gather(-1, best[..., None]).clamp(min=1e-12).sqrt())
    q = torch.where(q[..., :1] < 0, -q, q)
    return torch.nn.functional.normalize(q, dim=-1)


def grid_cells(bounds, cell: float) -> tuple[tuple[int, int], torch.Tensor]:
    """``((rows, cols), centres)`` of a square-cell grid over ``bounds = (x_lo, x_hi, y_lo, y_hi)``:
    the centres ``float32[rows * cols, 2]`` row-major, ``(x, y)`` each (row = y, column = x).

    Examples:
        >>> shape, centres = grid_cells((0.0, 2.0, 0.0, 1.0), 1.0)
        >>> shape, centres.tolist()
        ((1, 2), [[0.5, 0.5], [1.5, 0.5]])
    """
    x_lo, x_hi, y_lo, y_hi = bounds
    shape = (math.ceil((y_hi - y_lo) / cell), math.ceil((x_hi - x_lo) / cell))
    ys = y_lo + cell * (torch.arange(shape[0]) + 0.5)
    xs = x_lo + cell * (torch.arange(shape[1]) + 0.5)
    grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
    return shape, torch.stack([grid_x, grid_y], -1).reshape(-1, 2)


def grid_index(xy: torch.Tensor, bounds, cell: float, shape) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(row, col, inside)`` of the cells of :func:`grid_cells` holding points ``xy`` ``[..., 2]``:
    indices clamped onto the grid, and whether each point lies on it.

    Examples:
        >>> grid_index(torch.tensor([[1.2, 0.3], [5.0, 0.3]]), (0.0, 2.0, 0.0, 1.0), 1.0, (1, 2))
        (tensor([0, 0]), tensor([1, 1]), tensor([ True, False]))
    """
    x_lo, _, y_lo, _ = bounds
    col = ((xy[..., 0] - x_lo) / cell).floor().long()
    row = ((xy[..., 1] - y_lo) / cell).floor().long()
    inside = (row >= 0) & (row < shape[0]) & (col >= 0) & (col < shape[1])
    return row.clamp(0, shape[0] - 1), col.clamp(0, shape[1] - 1), inside
