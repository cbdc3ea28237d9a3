"""TargetFinding (VOiLA paper Sec. IV-A): find a target hidden behind one of two boxes, by lidar.

A robot in a 4.9 x 3.6 m room (``x`` in ``[0, 4.9]``, ``y`` in ``[0, 3.6]``) with two fixed
obstacles and two movable boxes must reach a target (the paper's jerry can) hidden behind
one of the boxes. It senses only a ring of 36 lidar ranges.

Chosen values (defaults; see :class:`TargetFinding`'s arguments):

* Robot: footprint radius 0.25 m (a Go2-sized body), lidar 0.25 m above the ground,
  ``robot="base"`` or ``"quadruped"`` (:mod:`~torchrl_voila.envs.mujoco.robots`,
  :mod:`~torchrl_voila.envs.mujoco.quadruped`).
* Commands: forward 0.5 m/s, slow forward 0.25 m/s, turns in place at 1.0 rad/s, arcs at
  0.35 m/s and 0.6 rad/s, ``decision_time = 0.5`` s; actuation noise ``N(0, 0.03^2)`` m/s
  forward, ``N(0, 0.02^2)`` lateral, ``N(0, 0.05^2)`` rad/s yaw rate per decision.
* Obstacles (fixed, known): :data:`OBSTACLES`. Boxes (0.5 x 0.6 x 0.5 m): box 0 centred
  uniformly in ``[3.3, 3.7] x [0.8, 1.2]``, box 1 in ``[3.3, 3.7] x [2.4, 2.8]``.
* Target: a cylinder (radius 0.1 m, 0.35 m high) 0.5 m behind (``+x`` of) the centre of one
  box, the box drawn uniformly; it blocks rays but not the robot.
* Start: ``x ~ U[0.4, 1.2]``, ``y ~ U[0.5, 3.1]``, heading ``~ U[-pi/4, pi/4]``, at rest.
* Rewards: ``+100`` when the robot's centre comes within ``reach_radius = 0.45`` m of the
  target's, ``-500`` on a collision (the footprint within 2 cm of a wall, an obstacle or a
  box), ``-1`` per step; both terminal (reaching wins). Discount 0.99,
  ``max_episode_steps = 100``.
* State: the robot's leaves, ``box_positions`` ``float32[2, 2]`` and ``target_position``
  ``float32[2]``.
* Observation ``float32[36]``: ranges (m) of horizontal rays every 10 degrees,
  counter-clockwise from the heading, from MuJoCo's ray caster, each plus
  ``N(0, range_noise^2)`` (``range_noise = 0.03``), clipped to ``[0, max_range = 6.5]``.
* Likelihood: independent Gaussians of ``likelihood_std`` (default: ``range_noise``, the
  exact noise model but for the clipping) around each particle's noise-free ranges.
* Leaf value (planners): the return of driving the route around the obstacles and boxes to
  the state's target, less a penalty within ``leaf_clearance`` of anything it could touch
  (:meth:`TargetFinding._leaf_value`).
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Unbounded

from torchrl_voila.envs.mujoco.commands import CommandSet
from torchrl_voila.envs.mujoco.geometry import disc_hits_rectangles, grid_cells, grid_index, rectangle_distance
from torchrl_voila.envs.mujoco.problem import RobotProblem
from torchrl_voila.envs.mujoco.scene import Box, box_rectangles, build_scene
from torchrl_voila.envs.mujoco.sensors import Lidar
from torchrl_voila.envs.validation import POMDPInputError

__all__ = ["TargetFinding", "ROOM", "OBSTACLES", "BOX_REGIONS", "TARGET_OFFSET"]

ROOM = (4.9, 3.6)
OBSTACLES = (
    Box("obstacle_0", (2.0, 0.45), (0.3, 0.2), 0.6, (0.3, 0.45, 0.7, 1)),
    Box("obstacle_1", (1.9, 3.1), (0.2, 0.3), 0.6, (0.3, 0.45, 0.7, 1)),
)
_OUTER = (
    Box("outer_south", (ROOM[0] / 2, -0.05), (ROOM[0] / 2 + 0.1, 0.05), 0.8, (0.6, 0.6, 0.62, 1)),
    Box("outer_north", (ROOM[0] / 2, ROOM[1] + 0.05), (ROOM[0] / 2 + 0.1, 0.05), 0.8, (0.6, 0.6, 0.62, 1)),
    Box("outer_west", (-0.05, ROOM[1] / 2), (0.05, ROOM[1] / 2), 0.8, (0.55, 0.55, 0.58, 1)),
    Box("outer_east", (ROOM[0] + 0.05, ROOM[1] / 2), (0.05, ROOM[1] / 2), 0.8, (0.55, 0.55, 0.58, 1)),
)
BOX_HALF = (0.25, 0.3)
BOX_HEIGHT = 0.5
#: ``(x_low, x_high, y_low, y_high)`` of each box's centre.
BOX_REGIONS = ((3.3, 3.7, 0.8, 1.2), (3.3, 3.7, 2.4, 2.8))
TARGET_OFFSET = 0.5
TARGET_RADIUS, TARGET_HEIGHT = 0.1, 0.35
START_REGION = (0.4, 1.2, 0.5, 3.1)
GOAL_REWARD, COLLISION_REWARD, STEP_REWARD = 100.0, -500.0, -1.0
COLLISION_MARGIN = 0.02


class TargetFinding(RobotProblem):
    """The TargetFinding problem (see the module docstring).

    Args:
        robot: ``"base"`` (velocity-tracking floating base) or ``"quadruped"`` (dm-control's
            quadruped on a scripted walking gait; its joints join the state).
        start_region: ``(x_low, x_high, y_low, y_high)`` of the uniform start position.
        initial_yaw_range: the start heading's uniform range (rad).
        range_noise: standard deviation of the lidar's range noise (m).
        likelihood_std: the filter's likelihood width (m); default ``range_noise``.
        num_rays, max_range: the lidar.
        reach_radius: how close to the target counts as reaching it (m).
        forward_speed, turn_rate, decision_time, actuation_noise: the commands.
        discount, max_episode_steps, num_threads: as usual.
        robot_options: further arguments of the robot (e.g. the quadruped's ``gait``).

    Examples:
        >>> model = TargetFinding(seed=0)
        >>> belief = model.initial_belief(2)
        >>> belief["state", "box_positions"].shape, belief["state", "target_position"].shape
        (torch.Size([2, 2, 2]), torch.Size([2, 2]))
        >>> out = model.step(belief.set("action", torch.zeros(2, dtype=torch.long)))
        >>> out["next", "observation"].shape
        torch.Size([2, 36])
    """

    world_bounds = (0.0, ROOM[0], 0.0, ROOM[1])
    open_ground = (1.0, 1.8)
    #: The last rectangles of :meth:`scene_rectangles` that differ between states (the boxes).
    num_movable_rectangles = 2
    #: The oracle's widest default clearance (m): the ways to the target pass 0.6-1.0 m gaps (the
    #: old inflated grid closed them from 6 of 8 starts at 0.25); on the costmap route the
    #: quadruped's oracle reached the target in 9, 10 and 10 of 20 episodes at 0.25, 0.5 and 0.125.
    oracle_max_clearance = 0.125
    #: Random-policy data start anywhere free in the room, facing anywhere.
    exploration_kwargs = {"start_region": (0.3, 4.6, 0.3, 3.3), "initial_yaw_range": (-math.pi, math.pi)}
    #: The lidar sees the robot's pose, the boxes and the target, not the velocities.
    likelihood_state_keys = ("position", "orientation", "box_positions", "target_position")
    #: The learned likelihood: LeggedNavigation's recipe (a gaussian of the 36 ranges given the
    #: state, fit by maximum likelihood, Fourier features of the position only, uniform
    #: minibatches), at the model's default tempering (0.3). On the localisation test it ranks
    #: the true pose first in 37 / 47 % of frames (task start / anywhere; the exact model 100 %),
    #: the package's default InfoNCE likelihood in 19 / 14 % (docs/results.md, "TargetFinding's
    #: likelihood and episodes").
    training_defaults = {
        "likelihood_form": "gaussian_shared", "likelihood_nll_weight": 1.0, "likelihood_contrastive_weight": 0.0,
        "likelihood_hidden_dim": 256, "likelihood_batch_size": 256, "likelihood_cluster_size": 1,
        "likelihood_fourier_keys": ("position",), "likelihood_fourier_scale": 1.5, "likelihood_steps": 12000,
        "likelihood_ensemble": 1,
    }

    def __init__(
        self,
        robot: str = "base",
        *,
        robot_options: dict | None = None,
        start_region: Sequence[float] = START_REGION,
        initial_yaw_range: Sequence[float] = (-math.pi / 4, math.pi / 4),
        range_noise: float = 0.03,
        likelihood_std: float | None = None,
        num_rays: int = 36,
        max_range: float = 6.5,
        reach_radius: float = 0.45,
        forward_speed: float = 0.5,
        turn_rate: float = 1.0,
        decision_time: float = 0.5,
        actuation_noise: Sequence[float] = (0.03, 0.02, 0.05),
        discount: float = 0.99,
        max_episode_steps: int = 100,
        num_threads: int | None = None,
        device="cpu",
        seed: int | None = 0,
    ) -> None:
        start_region = tuple(float(v) for v in start_region)
        if len(start_region) != 4 or not (
            0.0 <= start_region[0] <= start_region[1] <= ROOM[0] and 0.0 <= start_region[2] <= start_region[3] <= ROOM[1]
        ):
            raise ValueError(f"start_region must be (x_low, x_high, y_low, y_high) inside the room {ROOM}, got {start_region}")
        yaw_range = tuple(float(v) for v in initial_yaw_range)
        if len(yaw_range) != 2 or not yaw_range[0] <= yaw_range[1]:
            raise ValueError(f"initial_yaw_range must be (low, high) with low <= high, got {initial_yaw_range}")
        likelihood_std = range_noise if likelihood_std is None else likelihood_std
        for name, value in (("range_noise", range_noise), ("likelihood_std", likelihood_std),
                            ("max_range", max_range), ("reach_radius", reach_radius)):
            if not value > 0:
                raise ValueError(f"{name} must be positive, got {value}")
        if int(num_rays) < 1:
            raise ValueError(f"num_rays must be >= 1, got {num_rays}")
        self.start_region = start_region
        self.initial_yaw_range = yaw_range
        self.range_noise = float(range_noise)
        self.likelihood_std = float(likelihood_std)
        self.reach_radius = float(reach_radius)
        super().__init__(
            robot=robot,
            robot_kwargs={**{"radius": 0.25, "camera_height": 0.4, "sensor_height": 0.25}, **(robot_options or {})},
            commands=CommandSet(forward_speed, turn_rate, decision_time),
            actuation_noise=tuple(actuation_noise),
            discount=discount,
            max_episode_steps=max_episode_steps,
            num_threads=num_threads,
            device=device,
            seed=seed,
        )
        dev = self.device
        self.lidar = Lidar(self.robot.lidar_site, num_rays=num_rays, max_range=max_range)
        self.observation_spec = Bounded(0.0, float(max_range), shape=(int(num_rays),), dtype=torch.float32, device=dev)
        self.static_rectangles = box_rectangles(OBSTACLES + _OUTER, device=dev)
        self.box_half = torch.tensor(BOX_HALF, device=dev)
        self.box_regions = torch.tensor(BOX_REGIONS, device=dev)
        names = ("box_0", "box_1", "target")
        self._mocap_ids = [int(self.mj_model.body(name).mocapid[0]) for name in names]

    # ------------------------------------------------------------------ scene
    def _build_scene(self):
        boxes = tuple(
            Box(f"box_{i}", (0.5 * (r[0] + r[1]), 0.5 * (r[2] + r[3])), BOX_HALF, BOX_HEIGHT, (0.72, 0.55, 0.35, 1))
            for i, r in enumerate(BOX_REGIONS)
        )
        target = (
            f'<body name="target" mocap="true" pos="4.0 1.0 {TARGET_HEIGHT / 2}">'
            f'<geom name="target" type="cylinder" size="{TARGET_RADIUS} {TARGET_HEIGHT / 2}" rgba=".85 .15 .1 1" '
            f'contype="0" conaffinity="0"/></body>'
        )
        return build_scene(
            floor_centre=(ROOM[0] / 2, ROOM[1] / 2),
            floor_half=(ROOM[0] / 2 + 0.1, ROOM[1] / 2 + 0.1),
            static_boxes=OBSTACLES + _OUTER,
            mocap_boxes=boxes,
            extra_worldbody=target,
            checker_size=0.5,
        )

    def _task_state_specs(self):
        f32 = torch.float32
        return {
            "box_positions": Unbounded(shape=(2, 2), dtype=f32, device=self.device),
            "target_position": Unbounded(shape=(2,), dtype=f32, device=self.device),
        }

    def _mocap_positions(self, state):
        boxes = state["box_positions"].cpu().double().numpy()
        target = state["target_position"].cpu().double().numpy()
        mocap = np.zeros((boxes.shape[0], self.mj_model.nmocap, 3))
        for index, mocap_id in enumerate(self._mocap_ids[:2]):
            mocap[:, mocap_id, :2] = boxes[:, index]
            mocap[:, mocap_id, 2] = 0.5 * BOX_HEIGHT
        mocap[:, self._mocap_ids[2], :2] = target
        mocap[:, self._mocap_ids[2], 2] = 0.5 * TARGET_HEIGHT
        return mocap

    def scene_rectangles(self, state) -> torch.Tensor:
        """``float32[N, R, 4]`` every rectangle the robot must not touch in each state."""
        boxes = state["box_positions"]
        n = boxes.shape[0]
        movable = torch.cat([boxes, self.box_half.expand(n, 2, 2)], dim=-1)
        return torch.cat([self.static_rectangles.expand(n, -1, -1), movable], dim=1)

    def goal_circles(self, state) -> torch.Tensor:
        """``float32[N, 1, 3]``: the target and its reach radius."""
        target = state["target_position"]
        radius = torch.full((target.shape[0], 1, 1), self.reach_radius, device=target.device)
        return torch.cat([target.unsqueeze(1), radius], dim=-1)

    # ------------------------------------------------------------------ model hooks
    def _check_task_values(self, state):
        for key in ("box_positions", "target_position"):
            if not torch.isfinite(state[key]).all():
                raise POMDPInputError(f"{self.name}: state {key!r} contains NaN or infinite values")

    def _initial_belief(self, n, task, generator):
        dev = self.device
        regions = self.box_regions
        low, high = regions[:, [0, 2]], regions[:, [1, 3]]
        boxes = low + (high - low) * torch.rand(n, 2, 2, generator=generator, device=dev)
        hidden_behind = torch.randint(2, (n,), generator=generator, device=dev)
        target = boxes[torch.arange(n, device=dev), hidden_behind] + torch.tensor([TARGET_OFFSET, 0.0], device=dev)
        movable = torch.cat([boxes, self.box_half.expand(n, 2, 2)], dim=-1)
        rectangles = torch.cat([self.static_rectangles.expand(n, -1, -1), movable], dim=1)
        # Starts must also keep clear of the target.
        near_target = lambda xy: (xy - target).norm(dim=-1) <= self.reach_radius + 0.1  # noqa: E731
        xy = self._free_starts(n, rectangles, 0.05, near_target, generator)
        yaw = self._uniform(n, *self.initial_yaw_range, generator, dev)
        state = self.robot.initial_state(xy, yaw)
        state["box_positions"] = boxes
        state["target_position"] = target
        return TensorDict(state, batch_size=[n], device=dev)

    def lidar_ranges(self, state) -> torch.Tensor:
        """Noise-free ranges ``float32[N, num_rays]`` of a flat batch of states."""
        qpos, _, mocap = self.physics(state)
        return self.lidar.ranges(self.simulator, qpos, mocap).to(self.device)

    def _observe(self, state, qpos, mocap, generator):
        ranges = self.lidar.ranges(self.simulator, qpos, mocap).to(self.device)
        noise = torch.randn(ranges.shape, generator=generator, device=self.device) * self.range_noise
        return (ranges + noise).clamp(0.0, self.lidar.max_range)

    def _observation_log_prob(self, next_state, action, observation):
        z = (observation - self.lidar_ranges(next_state)) / self.likelihood_std
        return (-0.5 * z.square() - math.log(self.likelihood_std) - 0.5 * math.log(2 * math.pi)).sum(-1)

    def _reached(self, state):
        return (state["position"][:, :2] - state["target_position"]).norm(dim=-1) <= self.reach_radius

    def reward_and_termination(self, state, action, next_state):
        """``+100`` on reaching the target, ``-500`` on touching anything, ``-1`` otherwise."""
        reached = self._reached(next_state)
        xy = next_state["position"][:, :2]
        collided = disc_hits_rectangles(xy, self.robot.radius, self.scene_rectangles(next_state), COLLISION_MARGIN)
        reward = torch.where(reached, GOAL_REWARD, torch.where(collided, COLLISION_REWARD, STEP_REWARD))
        return reward.float(), reached | collided

    def _is_success(self, state):
        return self._reached(state)

    # ------------------------------------------------------------------ leaf value
    #: cell of the leaf value's distance grid (m): a decision moves the robot at most 0.25 m
    leaf_cell: float = 0.1
    #: the leaf's clearance (m): a state whose footprint comes closer than this to a wall, an
    #: obstacle or one of its boxes loses up to ``leaf_clearance_penalty`` (quadratically in the
    #: shortfall), so that routes keep room for the actuation noise and the belief's spread
    leaf_clearance: float = 0.2
    leaf_clearance_penalty: float = 50.0

    def _goal_fields(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(distance, heading, targets)``: for a target behind box 0 and behind box 1, with both
        boxes at the centres of their regions, the geodesic distance (m, ``float32[2, H, W]``)
        from each cell centre to the target's reach disc over the cells the robot's disc fits
        (``inf`` elsewhere), the heading of steepest descent of that distance, and the two
        nominal targets ``float32[2, 2]``. Built once per model."""
        cached = self.__dict__.get("_goal_field_cache")
        if cached is not None and cached[0].device == self.device:
            return cached
        from torchrl_voila.envs.mujoco.oracle import route_field

        cell = self.leaf_cell
        (rows, cols), centres = grid_cells(self.world_bounds, cell)
        regions = torch.tensor(BOX_REGIONS)
        boxes = torch.stack([regions[:, :2].mean(-1), regions[:, 2:].mean(-1)], -1)  # [2, 2] region centres
        rectangles = torch.cat([self.static_rectangles.cpu(), torch.cat([boxes, torch.tensor(BOX_HALF).expand(2, 2)], -1)])
        free = ~disc_hits_rectangles(centres, self.robot.radius, rectangles)
        targets = boxes + torch.tensor([TARGET_OFFSET, 0.0])
        goal = (centres.unsqueeze(0) - targets.unsqueeze(1)).norm(dim=-1) <= self.reach_radius  # [2, cells]
        distance, heading = route_field(free.expand(2, -1).reshape(2, rows, cols), goal.reshape(2, rows, cols), cell)
        cached = (distance.to(self.device), heading.to(self.device), targets.to(self.device))
        object.__setattr__(self, "_goal_field_cache", cached)
        return cached

    def _leaf_value(self, state, depth, generator):
        """The return of driving to the state's target at ``forward``'s speed, after turning to the route.

        ``n = d / (v * dt) + |heading error| / (w * dt)`` decisions; the value is
        ``-sum_{i<n} gamma^i + gamma^n * 100``. ``d`` is a lower bound of the route's length
        around the obstacles and boxes: the larger of the straight distance to the reach disc
        and the geodesic distance of the nominal scene (:meth:`_goal_fields`, the target's side
        picked by the nearer nominal target) less how far the state's target lies from the
        nominal one; the heading is the nominal route's. Less up to ``leaf_clearance_penalty``
        where the footprint is within ``leaf_clearance`` of the state's walls, obstacles and
        boxes. Full-information, so optimistic about the target's side; where a random rollout
        of 10 decisions almost never reaches a target 3 m away, this ranks the ways to it
        (docs/results.md, "TargetFinding's likelihood and episodes").

        Examples:
            >>> model = TargetFinding(seed=0)
            >>> state = model.initial_belief(2)["state"]  # two task starts
            >>> state["position"][1, :2] = state["target_position"][1] + torch.tensor([0.3, 0.3])  # beside it
            >>> value = model.leaf_value(state)
            >>> bool(60 < value[0] < 80 < value[1] <= 100)
            True
        """
        distance, heading, nominal = self._goal_fields()
        xy, yaw = self.robot_xy_yaw(state)
        target = state["target_position"]
        side = ((target - nominal[1]).norm(dim=-1) < (target - nominal[0]).norm(dim=-1)).long()
        row, col, _ = grid_index(xy, self.world_bounds, self.leaf_cell, distance.shape[1:])
        routed = distance[side, row, col] - (target - nominal[side]).norm(dim=-1)
        straight = ((xy - target).norm(dim=-1) - self.reach_radius).clamp_min(0.0)
        # off the nominal scene's free cells (a box elsewhere in the state): the straight distance
        d = torch.where(torch.isfinite(routed), torch.maximum(routed, straight), straight)
        value = self.route_return(d, yaw, heading[side, row, col], GOAL_REWARD)
        gap = rectangle_distance(xy, self.scene_rectangles(state)).min(-1).values - self.robot.radius
        shortfall = ((self.leaf_clearance - gap) / self.leaf_clearance).clamp(0.0, 1.0)
        return (value - self.leaf_clearance_penalty * shortfall.square()).float()
