"""An oracle reference for the robot problems: a scripted policy that sees the true state.

It shows that a task is solvable and gives the upper row of a results table; it is not a
POMDP solver (it never looks at an observation). For each state:

1. an occupancy grid of the state's scene (every rectangle the robot must not touch,
   inflated by the footprint radius plus a clearance) and the geodesic distance from every
   free cell to the goal (8-connected, by repeated relaxation of the whole grid at once);
2. every sequence of ``horizon`` commands is predicted with the commands' ideal kinematics
   (:meth:`~torchrl_voila.envs.mujoco.commands.CommandSet.unicycle`);
3. the first command of the sequence that ends nearest the goal (by the distance field)
   without entering an occupied cell is executed. When every sequence enters one (tracking
   error has carried the robot into the inflation margin), the one whose deepest point is
   nearest a free cell is executed instead (a second field: the distance to the free cells),
   so the robot turns away from the obstacle rather than pressing on into it.

Distance fields are cached per scene (LeggedNavigation's five wall configurations;
TargetFinding's box and target places), so an episode computes its field once.
"""
from __future__ import annotations

import itertools
import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_voila.envs.mujoco.geometry import disc_hits_rectangles

__all__ = ["OraclePolicy", "distance_field"]


def distance_field(free: torch.Tensor, goal: torch.Tensor, cell: float) -> torch.Tensor:
    """Geodesic distances (m) to the ``goal`` cells over the ``free`` cells, 8-connected.

    Args:
        free, goal: ``bool[N, H, W]`` grids.
        cell: the cell size (m).

    Returns:
        ``float32[N, H, W]``, ``inf`` where no path exists or the cell is occupied.

    Examples:
        >>> free = torch.ones(1, 3, 4, dtype=torch.bool)
        >>> free[0, :2, 1] = False
        >>> goal = torch.zeros_like(free)
        >>> goal[0, 0, 3] = True
        >>> distance_field(free, goal, 1.0)[0]
        tensor([[5.2426,    inf, 1.0000, 0.0000],
                [4.2426,    inf, 1.4142, 1.0000],
                [3.8284, 2.8284, 2.4142, 2.0000]])
    """
    inf = torch.tensor(math.inf, device=free.device)
    dist = torch.where(goal & free, torch.zeros((), device=free.device), inf).float()
    moves = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx]
    costs = [cell * math.hypot(dy, dx) for dy, dx in moves]
    n, h, w = free.shape
    # Each sweep lengthens every shortest path by one cell; a path has fewer than H * W cells.
    for _ in range(h * w):
        padded = torch.nn.functional.pad(dist, (1, 1, 1, 1), value=math.inf)
        best = dist
        for (dy, dx), cost in zip(moves, costs):
            neighbour = padded[:, 1 + dy: 1 + dy + h, 1 + dx: 1 + dx + w]
            best = torch.minimum(best, neighbour + cost)
        best = torch.where(free, best, inf)
        if torch.equal(best, dist):
            break
        dist = best
    return dist


class OraclePolicy(TensorDictModuleBase):
    """Follow the planned route from the true ``"state"`` (see the module docstring).

    Args:
        model: a :class:`~torchrl_voila.envs.mujoco.problem.RobotProblem` (``scene_rectangles``,
            ``goal_circles``, ``world_bounds``, ``commands``).
        cell: grid cell size (m).
        clearance: extra inflation beyond the footprint radius (m); default the robot's
            ``oracle_clearance`` times the radius (half of it for the base: room for actuation
            noise; all of it for the quadruped, whose decisions land farther off the commands'
            arcs), at most the problem's ``oracle_max_clearance`` (TargetFinding: 0.125 m, a
            way behind its boxes).
        horizon: commands looked ahead.

    The env must expose the state (``make(..., expose_state=True)``).

    Examples:
        >>> from torchrl_voila.envs import make
        >>> env = make("target_finding", batch_size=[2], expose_state=True, seed=0)
        >>> policy = OraclePolicy(env.model)
        >>> policy(env.reset())["action"].shape
        torch.Size([2])
    """

    in_keys = ["state"]
    out_keys = ["action"]

    def __init__(self, model, *, cell: float | None = None, clearance: float | None = None, horizon: int = 2) -> None:
        super().__init__()
        x_lo, x_hi, y_lo, y_hi = model.world_bounds
        self.model = model
        self.cell = float(cell if cell is not None else max(x_hi - x_lo, y_hi - y_lo) / 100)
        if clearance is None:
            clearance = min(model.robot.oracle_clearance * model.robot.radius, getattr(model, "oracle_max_clearance", math.inf))
        self.clearance = float(clearance)
        self.horizon = int(horizon)
        self.shape = (math.ceil((y_hi - y_lo) / self.cell), math.ceil((x_hi - x_lo) / self.cell))
        ys = y_lo + self.cell * (torch.arange(self.shape[0]) + 0.5)
        xs = x_lo + self.cell * (torch.arange(self.shape[1]) + 0.5)
        grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
        self.centres = torch.stack([grid_x, grid_y], -1).reshape(-1, 2)  # [H * W, 2]
        self.sequences = torch.tensor(list(itertools.product(range(model.num_actions), repeat=self.horizon)))
        self._cache: dict[bytes, tuple[torch.Tensor, torch.Tensor]] = {}

    def _scene_field(self, rectangles: torch.Tensor, goal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(distance to the goal, distance to a free cell)`` grids of one scene (m; the
        second is 0 on the free cells)."""
        key = rectangles.cpu().numpy().tobytes() + goal.cpu().numpy().tobytes()
        if key not in self._cache:
            x_lo, x_hi, y_lo, y_hi = self.model.world_bounds
            inflate = self.model.robot.radius + self.clearance
            c = self.centres
            inside = (c[:, 0] > x_lo + inflate) & (c[:, 0] < x_hi - inflate) & (c[:, 1] > y_lo + inflate) & (c[:, 1] < y_hi - inflate)
            free = inside & ~disc_hits_rectangles(c, inflate, rectangles.cpu())
            gx, gy, radius = goal.cpu().tolist()
            in_goal = (c - torch.tensor([gx, gy])).norm(dim=-1) <= 0.8 * radius
            shape = (1, *self.shape)
            field = distance_field(free.reshape(shape), in_goal.reshape(shape), self.cell)[0]
            escape = distance_field(torch.ones(shape, dtype=torch.bool), free.reshape(shape), self.cell)[0]
            self._cache[key] = (field, escape)
        return self._cache[key]

    def _lookup(self, grid: torch.Tensor, xy: torch.Tensor, outside) -> torch.Tensor:
        x_lo, _, y_lo, _ = self.model.world_bounds
        col = ((xy[..., 0] - x_lo) / self.cell).floor().long()
        row = ((xy[..., 1] - y_lo) / self.cell).floor().long()
        valid = (row >= 0) & (row < self.shape[0]) & (col >= 0) & (col < self.shape[1])
        values = grid[row.clamp(0, self.shape[0] - 1), col.clamp(0, self.shape[1] - 1)]
        return torch.where(valid, values, torch.as_tensor(outside, dtype=grid.dtype))

    def act(self, state: TensorDictBase) -> torch.Tensor:
        """Action ids ``int64[N]`` for a flat batch of true states."""
        state = state.cpu()
        rectangles = self.model.scene_rectangles(state)
        goals = self.model.goal_circles(state)[:, 0]
        xy, yaw = self.model.robot_xy_yaw(state)
        commands = self.model.commands
        actions = torch.empty(xy.shape[0], dtype=torch.long)
        num = self.sequences.shape[0]
        for row in range(xy.shape[0]):  # one scene per row; the candidates are batched
            field, escape = self._scene_field(rectangles[row], goals[row])
            pose_xy, pose_yaw = xy[row].expand(num, 2), yaw[row].expand(num)
            deepest = torch.zeros(num)  # how far into the occupied cells each sequence reaches
            for depth in range(self.horizon):
                start = pose_xy
                pose_xy, pose_yaw = commands.unicycle(pose_xy, pose_yaw, self.sequences[:, depth])
                midway = 0.5 * (start + pose_xy)
                deepest = torch.maximum(deepest, torch.maximum(self._lookup(escape, pose_xy, math.inf),
                                                               self._lookup(escape, midway, math.inf)))
            to_goal = self._lookup(field, pose_xy, math.inf)
            cost = torch.where(deepest > 0, math.inf, to_goal)
            if torch.isinf(cost).all():
                # Inside the margin already: the sequence that goes least deep (ties: nearest
                # the goal, a tie-break below one cell), not whatever the first one drives into.
                cost = deepest + 1e-4 * to_goal.clamp(max=1e3)
            actions[row] = self.sequences[int(torch.argmin(cost)), 0]
        return actions.to(self.model.device)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if "state" not in tensordict.keys():
            raise KeyError("OraclePolicy reads the true 'state': build the env with expose_state=True")
        state = tensordict["state"]
        batch = state.batch_size
        flat = state.reshape(-1) if len(batch) else state.unsqueeze(0)
        action = self.act(flat)
        tensordict.set("action", action.reshape(batch))
        return tensordict
