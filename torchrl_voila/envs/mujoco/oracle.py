"""An oracle reference for the robot problems: a scripted policy that sees the true state.

It shows that a task is solvable and gives the upper row of a results table; it is not a
POMDP solver (it never looks at an observation). For each state:

1. a route: the cost-weighted geodesic distance from every grid cell to the goal
   (8-connected, by repeated relaxation of the whole grid at once) over the cells whose
   centre is ``hard_clearance`` (0.05 m) clear of every rectangle the robot must not touch;
   a metre inside the ``clearance`` costs up to ``1 + route_weight`` metres, so the route
   keeps the clearance where there is room and still threads a narrow way;
2. every sequence of ``horizon`` commands is predicted with a motion table
   (:mod:`~torchrl_voila.envs.mujoco.motion`): the commands' ideal arcs for the base robot; for
   the quadruped, whose walk misses those arcs by 0.1-0.3 m, the measured mean motion of each
   (previous command, command) pair (the oracle remembers the command it chose last), for
   the mean and ``samples - 1`` fixed draws of the measured spread (``Robot.oracle_*``);
3. a sequence is refused if any predicted point (each decision's end and midpoint, in any
   draw) comes within ``hard_clearance`` of a rectangle (exact distances, not the grid); of
   the others, the first command of the one with the least route distance at its end (mean
   over the draws) plus ``margin_weight`` times how far its points lie inside the clearance
   is executed. When every sequence is refused (tracking error has carried the robot that
   close), the one whose closest point stays farthest from the rectangles is executed, so
   the robot turns away from the obstacle rather than pressing on into it.

Distance fields are cached per scene (LeggedNavigation's five wall configurations;
TargetFinding's box and target places), so an episode computes its field once.
"""
from __future__ import annotations

import itertools
import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_voila.envs.mujoco.geometry import disc_hits_rectangles, grid_cells, grid_index, rectangle_distance
from torchrl_voila.envs.mujoco.motion import REST, UNKNOWN, MotionTable

__all__ = ["OraclePolicy", "distance_field", "motion_table"]


def motion_table(model, motion: MotionTable | str) -> MotionTable:
    """``motion`` as a :class:`MotionTable` for ``model``; a measured table is simulated once
    per model and kept on it (``model._measured_motion``).

    Examples:
        >>> from torchrl_voila.envs import make_model
        >>> motion_table(make_model("target_finding", seed=0), "ideal").table[0, 0]
        tensor([0.2500, 0.0000, 0.0000])
    """
    if isinstance(motion, MotionTable):
        return motion
    if motion == "ideal":
        return MotionTable.ideal(model.commands)
    if motion == "measured":
        if getattr(model, "_measured_motion", None) is None:
            model._measured_motion = MotionTable.measure(model)
        return model._measured_motion
    raise ValueError(f"motion must be a MotionTable, 'ideal' or 'measured', got {motion!r}")


def distance_field(free: torch.Tensor, goal: torch.Tensor, cell: float, cost: torch.Tensor | None = None) -> torch.Tensor:
    """Geodesic distances (m) to the ``goal`` cells over the ``free`` cells, 8-connected.

    Args:
        free, goal: ``bool[N, H, W]`` grids.
        cell: the cell size (m).
        cost: ``float[N, H, W]`` (>= 1), how much a step out of each cell (towards the
            goal) costs per metre (default 1: plain distance).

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
    scale = torch.ones((), device=free.device) if cost is None else cost
    # Each sweep lengthens every shortest path by one cell; a path has fewer than H * W cells.
    for _ in range(h * w):
        padded = torch.nn.functional.pad(dist, (1, 1, 1, 1), value=math.inf)
        best = dist
        for (dy, dx), step in zip(moves, costs):
            neighbour = padded[:, 1 + dy: 1 + dy + h, 1 + dx: 1 + dx + w]
            best = torch.minimum(best, neighbour + step * scale)
        best = torch.where(free, best, inf)
        if torch.equal(best, dist):
            break
        dist = best
    return dist



def route_field(free: torch.Tensor, goal: torch.Tensor, cell: float) -> tuple[torch.Tensor, torch.Tensor]:
    """``(distance, heading)``, ``float32[N, H, W]`` each: :func:`distance_field`'s geodesic
    distance (m) to the ``goal`` cells over the ``free`` ones, and the heading (rad, world frame)
    of its steepest descent, i.e. the direction that follows the route (cells without a path
    count as one cell beyond the farthest reachable one, so the heading leads back onto it).

    Examples:
        >>> free = torch.ones(1, 2, 3, dtype=torch.bool)
        >>> goal = torch.zeros_like(free)
        >>> goal[0, :, 2] = True  # the last column
        >>> distance, heading = route_field(free, goal, 1.0)
        >>> distance[0].tolist(), heading[0].abs().tolist()  # the route runs along +x (columns)
        ([[2.0, 1.0, 0.0], [2.0, 1.0, 0.0]], [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    """
    distance = distance_field(free, goal, cell)
    finite = torch.where(torch.isfinite(distance), distance, distance[torch.isfinite(distance)].max() + cell)
    d_row, d_col = torch.gradient(finite, dim=(1, 2))
    return distance, torch.atan2(-d_row, -d_col)

class OraclePolicy(TensorDictModuleBase):
    """Follow the planned route from the true ``"state"`` (see the module docstring).

    Args:
        model: a :class:`~torchrl_voila.envs.mujoco.problem.RobotProblem` (``scene_rectangles``,
            ``goal_circles``, ``world_bounds``, ``commands``).
        cell: grid cell size (m).
        clearance: the clearance the route keeps beyond the footprint radius where there is
            room (m); default the robot's ``oracle_clearance`` times the radius (half of it for
            the base: room for actuation noise; twice it for the quadruped, whose decisions
            land farther off their mean), at most the problem's ``oracle_max_clearance``
            (TargetFinding: 0.125 m).
        horizon: commands looked ahead (default the robot's ``oracle_horizon``: 2, the quadruped 3).
        motion: how the lookahead predicts a decision: a
            :class:`~torchrl_voila.envs.mujoco.motion.MotionTable`, ``"ideal"`` (the commands'
            arcs), ``"measured"`` (simulated once per model, :meth:`MotionTable.measure`), or
            ``None``: the robot's ``oracle_motion`` (``"ideal"`` for the base, ``"measured"``
            for the quadruped).
        hard_clearance: how close beyond the radius a predicted point may come to a rectangle (m).
        margin_weight: cost per metre a predicted point lies inside the clearance.
        route_weight: extra route cost per metre at the rectangles' edge of the clearance.
        samples: draws of the motion's spread each sequence is predicted for (the first: the
            mean); default the robot's ``oracle_samples`` (1, the quadruped 8).
        seed: the draws' seed.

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

    def __init__(self, model, *, cell: float | None = None, clearance: float | None = None, horizon: int | None = None,
                 motion: MotionTable | str | None = None, hard_clearance: float = 0.05,
                 margin_weight: float = 1.0, route_weight: float = 4.0, samples: int | None = None,
                 seed: int = 0) -> None:
        super().__init__()
        x_lo, x_hi, y_lo, y_hi = model.world_bounds
        self.model = model
        self.cell = float(cell if cell is not None else min(0.1, max(x_hi - x_lo, y_hi - y_lo) / 100))
        if clearance is None:
            clearance = min(model.robot.oracle_clearance * model.robot.radius, getattr(model, "oracle_max_clearance", math.inf))
        self.clearance = float(clearance)
        self.hard_clearance = float(hard_clearance)
        self.margin_weight = float(margin_weight)
        self.route_weight = float(route_weight)
        self.horizon = int(model.robot.oracle_horizon if horizon is None else horizon)
        self.samples = int(model.robot.oracle_samples if samples is None else samples)
        for name, value in (("horizon", self.horizon), ("samples", self.samples)):
            if value < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        noise = torch.randn(self.samples, self.horizon, 3, generator=torch.Generator().manual_seed(int(seed)))
        noise[0] = 0.0
        self._noise = noise  # [samples, horizon, 3]
        self.motion = motion_table(model, model.robot.oracle_motion if motion is None else motion)
        self.shape, self.centres = grid_cells(model.world_bounds, self.cell)  # centres [H * W, 2]
        self.sequences = torch.tensor(list(itertools.product(range(model.num_actions), repeat=self.horizon)))
        self._cache: dict[bytes, torch.Tensor] = {}
        self._last_actions: torch.Tensor | None = None

    def _scene_field(self, rectangles: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """The route's grid of one scene: the cost-weighted geodesic distance to the goal (m)
        over the cells whose centre is ``hard_clearance`` clear of every rectangle (``inf``
        elsewhere), a metre inside the clearance costing up to ``1 + route_weight`` metres."""
        key = rectangles.cpu().numpy().tobytes() + goal.cpu().numpy().tobytes()
        if key not in self._cache:
            x_lo, x_hi, y_lo, y_hi = self.model.world_bounds
            inflate = self.model.robot.radius + self.hard_clearance
            c = self.centres
            inside = (c[:, 0] > x_lo + inflate) & (c[:, 0] < x_hi - inflate) & (c[:, 1] > y_lo + inflate) & (c[:, 1] < y_hi - inflate)
            free = inside & ~disc_hits_rectangles(c, inflate, rectangles.cpu())
            gx, gy, radius = goal.cpu().tolist()
            in_goal = (c - torch.tensor([gx, gy])).norm(dim=-1) <= 0.8 * radius
            shape = (1, *self.shape)
            # A costmap: a metre inside the clearance costs up to 1 + route_weight metres, so the
            # route keeps the clearance where there is room and still threads a narrow way.
            gap = rectangle_distance(c, rectangles.cpu()).amin(-1) - self.model.robot.radius
            depth = ((self.clearance - gap) / max(self.clearance, 1e-6)).clamp(0, 1)
            cost = (1 + self.route_weight * depth).reshape(shape)
            field = distance_field(free.reshape(shape), in_goal.reshape(shape), self.cell, cost)[0]
            self._cache[key] = field
        return self._cache[key]

    def _lookup(self, grid: torch.Tensor, xy: torch.Tensor, outside) -> torch.Tensor:
        row, col, valid = grid_index(xy, self.model.world_bounds, self.cell, self.shape)
        return torch.where(valid, grid[row, col], torch.as_tensor(outside, dtype=grid.dtype))

    def sequence_costs(self, xy: torch.Tensor, yaw: torch.Tensor, rectangles: torch.Tensor,
                       goal: torch.Tensor, previous: int = UNKNOWN) -> torch.Tensor:
        """``float[S]``: the cost of each of :attr:`sequences` from one pose (``xy`` ``[2]``,
        ``yaw`` ``[]``) in one scene (``rectangles`` ``[R, 4]``, ``goal`` ``[3]``), after the
        command ``previous`` (or :data:`~torchrl_voila.envs.mujoco.motion.REST`, ``UNKNOWN``): the geodesic
        distance from its end to the goal plus ``margin_weight`` times how far each point (every
        decision's end and midpoint) lies inside the clearance; ``inf`` where a point comes
        within ``hard_clearance`` of a rectangle or off the grid's way."""
        field = self._scene_field(rectangles, goal)
        num, samples = self.sequences.shape[0], self.samples
        # Every sequence is predicted for the same ``samples`` draws of the motion's spread
        # (the first draw: the mean), so the sequences are compared on common outcomes.
        count = num * samples
        pose_xy, pose_yaw = xy.expand(count, 2), yaw.expand(count)
        previous = torch.full((count,), int(previous), dtype=torch.long)
        points = []
        for depth in range(self.horizon):
            start, command = pose_xy, self.sequences[:, depth].repeat_interleave(samples)
            noise = self._noise[:, depth].repeat(num, 1)
            pose_xy, pose_yaw = self.motion.predict(pose_xy, pose_yaw, command, previous, noise)
            previous = command
            points += [0.5 * (start + pose_xy), pose_xy]
        points = torch.stack(points, 1).reshape(num, -1, 2)  # [S, samples * P, 2]
        # Exact clearance to the rectangles (the grid is only for the route).
        gap = rectangle_distance(points.reshape(-1, 2), rectangles).amin(-1).reshape(num, -1) - self.model.robot.radius
        reachable = torch.isfinite(self._lookup(field, points, math.inf)).all(-1)
        blocked = (gap < self.hard_clearance).any(-1) | ~reachable
        penalty = self.margin_weight * (self.clearance - gap).clamp(min=0).sum(-1) / samples
        to_goal = self._lookup(field, pose_xy.reshape(num, samples, 2), math.inf).mean(-1)
        cost = torch.where(blocked, math.inf, to_goal + penalty)
        if torch.isinf(cost).all():
            # Tracking error has carried the robot into the hard margin: the sequence whose
            # closest point stays farthest from the rectangles (ties: the lower cost), not
            # whatever the first one drives into.
            cost = -gap.amin(-1) + 1e-4 * (to_goal.clamp(max=1e3) + penalty)
        return cost

    def act(self, state: TensorDictBase) -> torch.Tensor:
        """Action ids ``int64[N]`` for a flat batch of true states."""
        state = state.cpu()
        rectangles = self.model.scene_rectangles(state)
        goals = self.model.goal_circles(state)[:, 0]
        xy, yaw = self.model.robot_xy_yaw(state)
        previous = self.previous_commands(state)
        actions = torch.empty(xy.shape[0], dtype=torch.long)
        for row in range(xy.shape[0]):  # one scene per row; the candidates are batched
            cost = self.sequence_costs(xy[row], yaw[row], rectangles[row], goals[row], int(previous[row]))
            actions[row] = self.sequences[int(torch.argmin(cost)), 0]
        self._last_actions = actions.clone()
        return actions.to(self.model.device)

    def previous_commands(self, state: TensorDictBase) -> torch.Tensor:
        """``int64[N]``: the command each row's robot last executed, as far as the oracle knows:
        :data:`~torchrl_voila.envs.mujoco.motion.REST` where it stands still (an episode's
        start: every velocity exactly 0), else the command this policy chose for that row on
        its last call (``UNKNOWN`` on a first call or a batch of another size)."""
        n = state.batch_size[0]
        last = self._last_actions
        previous = last.clone() if last is not None and last.shape[0] == n else torch.full((n,), UNKNOWN)
        keys = [key for key in ("linear_velocity", "angular_velocity", "joint_velocity") if key in state.keys()]
        at_rest = torch.stack([(state[key] == 0).all(-1) for key in keys]).all(0).cpu()
        return torch.where(at_rest, REST, previous)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if "state" not in tensordict.keys():
            raise KeyError("OraclePolicy reads the true 'state': build the env with expose_state=True")
        state = tensordict["state"]
        batch = state.batch_size
        flat = state.reshape(-1) if len(batch) else state.unsqueeze(0)
        action = self.act(flat)
        tensordict.set("action", action.reshape(batch))
        return tensordict
