"""LeggedNavigation (VOiLA paper Sec. IV-A): reach a goal across a walled scene seen by a camera.

A robot starts on the left of a 20x20 m scene (``x, y`` in ``[-10, 10]``) with rough terrain,
obstacles and two internal walls, and must reach the goal disc of radius 2 m at
``(7.5, -7.5)``. The two walls stand at ``x = -3`` (wall A) and ``x = 3`` (wall B); each is 14 m
long, and the configuration decides which end of each leaves the gap (Figure 2 of the paper
shows the paper's five; these are this package's):

===  ================  ================  =========================================
cfg  wall A (x = -3)   wall B (x = 3)    route
===  ================  ================  =========================================
1    gap at the bottom  gap at the top    down through A, up through B, down to goal
2    gap at the bottom  gap at the bottom along the bottom
3    gap at the top     gap at the top    up, across the top, down to the goal
4    gap at the top     gap at the bottom up through A, down through B
5    centred (3 m gaps at both ends)      either end of each wall
===  ================  ================  =========================================

Chosen values (defaults; see :class:`LeggedNavigation`'s arguments):

* Robot: footprint radius 0.4 m, camera 0.6 m above the ground looking ahead (90 degree
  field of view), ``robot="base"`` (the floating base) or ``"quadruped"`` (dm-control's
  quadruped scaled to the footprint, on a scripted walking gait)
  (:mod:`~torchrl_voila.envs.mujoco.robots`, :mod:`~torchrl_voila.envs.mujoco.quadruped`).
* Commands (:mod:`~torchrl_voila.envs.mujoco.commands`): forward 1.0 m/s, slow forward
  0.5 m/s, turns in place at 1.0 rad/s, arcs at 0.7 m/s and 0.6 rad/s; each tracked for
  ``decision_time = 0.5`` s. Actuation noise: ``N(0, 0.05^2)`` m/s forward, ``N(0, 0.03^2)``
  m/s lateral, ``N(0, 0.05^2)`` rad/s yaw rate, drawn once per decision.
* Rough terrain: 30 low slabs (boxes 2-6 cm high) at fixed places. The base robot slides
  over them (scenery); a legged robot would walk on them (they collide for any robot
  but the base).
* Obstacles: seven fixed boxes (:data:`OBSTACLES`), none in a wall gap or the goal.
* Start: ``x ~ U[-9.0, -6.7]``, ``y ~ U[-2.625, 2.625]`` (2.3 x 5.25 m), heading ``+x``, at
  rest; wall configuration uniform over the allowed ones (``wall_config``).
* Rewards: ``+500`` entering the goal disc, ``-500`` on a collision (the footprint within
  2 cm of a wall, an obstacle or the outer wall), ``-1`` per step; both terminal (the goal
  wins when both hold). Discount 0.99, ``max_episode_steps = 200``.
* State (:mod:`~torchrl_voila.envs.mujoco.robots`): position, 6D orientation, linear and
  angular velocities, joint positions and velocities (for a robot with joints), and ``wall_config``
  (``int64``, 1..5).
* Observation: the onboard camera's 32x32 RGB frame, ``uint8[3, 32, 32]``, plus independent
  per-pixel ``N(0, pixel_noise^2)`` noise (``pixel_noise = 4`` grey levels), rounded and
  clipped to ``[0, 255]``.
* Likelihood (:meth:`observation_log_prob`, for the particle filter): the frame of each
  particle is rendered noise-free; frame and observation are averaged over 4x4 pixel blocks
  (``float[3, 8, 8]``) and compared with independent Gaussians of standard deviation
  ``likelihood_std = 12`` grey levels. That is wider than the pixel noise alone (4 / 4 = 1
  after averaging) on purpose: neighbouring particles see slightly shifted frames, and a
  likelihood as sharp as the noise would keep only the particle nearest the truth.
* View profile (:meth:`LeggedNavigation.likelihood_features`, for a learned likelihood): 32
  planar rays from the camera over its 90 degrees, one per image column, cast against the
  scene's rectangles (obstacles, outer walls, the goal's markers, the state's walls); per ray
  the inverse distance of what it meets, in the slot of that thing's colour class
  (:data:`VIEW_CLASSES`). A function of the state that the camera's frame depends on, in the
  camera's own terms, so an unseen wall layout is walls at distances the data have shown.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import Bounded

from torchrl_voila.envs.mujoco.commands import CommandSet
from torchrl_voila.envs.mujoco.geometry import cast_rays, disc_hits_rectangles, grid_cells, grid_index
from torchrl_voila.envs.mujoco.problem import RobotProblem
from torchrl_voila.envs.mujoco.scene import Box, box_rectangles, build_scene
from torchrl_voila.envs.mujoco.sensors import Camera
from torchrl_voila.envs.validation import POMDPInputError

__all__ = ["LeggedNavigation", "WALL_CONFIGS", "OBSTACLES", "GOAL_CENTRE", "GOAL_RADIUS", "START_REGION",
           "parse_wall_configs"]

HALF_SIZE = 10.0
GOAL_CENTRE = (7.5, -7.5)
GOAL_RADIUS = 2.0
#: ``(x_low, x_high, y_low, y_high)`` of the task's start region (2.3 x 5.25 m).
START_REGION = (-9.0, -6.7, -2.625, 2.625)
WALL_X = (-3.0, 3.0)
WALL_HALF = (0.15, 7.0)
WALL_HEIGHT = 1.5
#: Centre ``y`` of walls A and B in each configuration (a wall centred at y = 3 leaves its
#: gap at the bottom, -3 at the top, 0 at both ends).
WALL_CONFIGS = {1: (3.0, -3.0), 2: (3.0, 3.0), 3: (-3.0, -3.0), 4: (-3.0, 3.0), 5: (0.0, 0.0)}
OBSTACLES = (
    Box("obstacle_0", (-6.0, 6.0), (0.6, 0.6), 1.0, (0.2, 0.35, 0.75, 1)),
    Box("obstacle_1", (-6.0, -6.5), (0.7, 0.5), 1.0, (0.85, 0.75, 0.15, 1)),
    Box("obstacle_2", (0.0, 5.5), (0.8, 0.5), 1.0, (0.2, 0.6, 0.6, 1)),
    Box("obstacle_3", (0.0, -5.0), (0.6, 0.6), 1.0, (0.6, 0.3, 0.7, 1)),
    Box("obstacle_4", (0.0, 0.0), (0.7, 0.7), 1.0, (0.85, 0.75, 0.15, 1)),
    Box("obstacle_5", (6.5, 3.0), (0.6, 0.9), 1.0, (0.2, 0.35, 0.75, 1)),
    Box("obstacle_6", (6.0, -2.0), (0.5, 0.5), 1.0, (0.6, 0.3, 0.7, 1)),
)
_OUTER = (
    Box("outer_north", (0.0, HALF_SIZE + 0.1), (HALF_SIZE + 0.2, 0.1), 1.2, (0.55, 0.55, 0.6, 1)),
    Box("outer_south", (0.0, -HALF_SIZE - 0.1), (HALF_SIZE + 0.2, 0.1), 1.2, (0.55, 0.55, 0.6, 1)),
    Box("outer_east", (HALF_SIZE + 0.1, 0.0), (0.1, HALF_SIZE), 1.2, (0.5, 0.5, 0.55, 1)),
    Box("outer_west", (-HALF_SIZE - 0.1, 0.0), (0.1, HALF_SIZE), 1.2, (0.5, 0.5, 0.55, 1)),
)
_WALL_RGBA = (0.75, 0.25, 0.2, 1.0)
#: ground-plane centres of the three green spheres (radius 0.25 m, 0.8 m up) around the goal disc
GOAL_MARKERS = tuple((GOAL_CENTRE[0] + 1.2 * math.cos(a), GOAL_CENTRE[1] + 1.2 * math.sin(a)) for a in (0.0, 2.1, 4.2))
_GOAL_MARKER_RGBA = (0.1, 0.9, 0.2, 1.0)
#: rays of the camera's view profile (:meth:`LeggedNavigation.likelihood_features`): one per image column
VIEW_RAYS = 32
#: what a ray can meet, told apart by colour as the camera tells them: the two walls, then each
#: colour of the outer walls, the obstacles and the goal's markers
VIEW_CLASSES = tuple(dict.fromkeys(
    (_WALL_RGBA,) + tuple(box.rgba for box in _OUTER + OBSTACLES) + (_GOAL_MARKER_RGBA,)))
#: a ray's feature is the inverse of its distance (the apparent size of what it meets), at most 1 / this (m)
VIEW_NEAREST = 0.25
GOAL_REWARD, COLLISION_REWARD, STEP_REWARD = 500.0, -500.0, -1.0
COLLISION_MARGIN = 0.02
NUM_BUMPS = 30


def parse_wall_configs(wall_config) -> tuple[int, ...]:
    """The allowed wall configurations: ``None`` (all five), an int, a sequence of ints, or a
    comma-separated string (``"1,2"``, as a command line passes it).

    Examples:
        >>> parse_wall_configs(None), parse_wall_configs(3), parse_wall_configs("1,2")
        ((1, 2, 3, 4, 5), (3,), (1, 2))
        >>> parse_wall_configs(7)
        Traceback (most recent call last):
        ...
        ValueError: wall_config must be None or configurations among (1, 2, 3, 4, 5); got 7
    """
    if wall_config is None:
        return tuple(WALL_CONFIGS)
    values = wall_config
    if isinstance(values, str):
        values = [part for part in values.replace(" ", "").split(",") if part]
    if isinstance(values, (int, np.integer)) and not isinstance(values, bool):
        values = [values]
    try:
        configs = tuple(int(v) for v in values)
        exact = all(not isinstance(v, bool) and float(v) == int(v) for v in values)
    except (TypeError, ValueError):
        configs, exact = (), False
    if not configs or not exact or any(c not in WALL_CONFIGS for c in configs):
        raise ValueError(
            f"wall_config must be None or configurations among {tuple(WALL_CONFIGS)}; got {wall_config!r}"
        )
    return tuple(sorted(set(configs)))


def _bumps(count: int, seed: int, collide: bool) -> str:
    """Low slabs at fixed places and headings: the rough terrain (boxes: a few triangles
    each, where ellipsoids would triple the software renderer's time per frame)."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-HALF_SIZE + 0.5, HALF_SIZE - 0.5, size=(count, 2))
    half = rng.uniform(0.2, 0.5, size=(count, 2))
    height = rng.uniform(0.02, 0.06, size=count)
    yaw = rng.uniform(0.0, 180.0, size=count)
    shade = rng.uniform(0.28, 0.4, size=count)
    conaffinity = 1 if collide else 0
    return "\n".join(
        f'<geom name="bump_{i}" type="box" pos="{x:.3f} {y:.3f} 0" size="{hx:.3f} {hy:.3f} {h:.3f}" '
        f'euler="0 0 {a:.1f}" rgba="{s + 0.1:.3f} {s:.3f} {s - 0.08:.3f} 1" contype="0" conaffinity="{conaffinity}"/>'
        for i, ((x, y), (hx, hy), h, a, s) in enumerate(zip(xy, half, height, yaw, shade))
    )


class LeggedNavigation(RobotProblem):
    """The LeggedNavigation problem (see the module docstring).

    Args:
        wall_config: ``None`` (uniform over the five), one configuration, or several
            (:func:`parse_wall_configs`).
        robot: ``"base"`` (velocity-tracking floating base) or ``"quadruped"`` (dm-control's
            quadruped on a scripted walking gait; its joints join the state).
        start_region: ``(x_low, x_high, y_low, y_high)`` of the uniform start position.
        initial_yaw: the known start heading (rad), or ``None`` for a uniform heading (data).
        pixel_noise, likelihood_std: observation noise and the filter's likelihood width (grey levels).
        image_size: side of the square camera frame.
        forward_speed, turn_rate, decision_time, actuation_noise: the commands.
        discount, max_episode_steps: as usual.
        num_threads: physics threads.
        robot_options: further arguments of the robot (e.g. the quadruped's ``gait``).

    Examples:
        >>> model = LeggedNavigation(wall_config=2, seed=0)
        >>> belief = model.initial_belief(3)
        >>> belief["state", "wall_config"]
        tensor([2, 2, 2])
        >>> out = model.step(belief.set("action", torch.zeros(3, dtype=torch.long)))
        >>> out["next", "observation"].shape, out["next", "observation"].dtype
        (torch.Size([3, 3, 32, 32]), torch.uint8)
        >>> out["next", "reward"]
        tensor([-1., -1., -1.])
    """

    world_bounds = (-HALF_SIZE, HALF_SIZE, -HALF_SIZE, HALF_SIZE)
    open_ground = (-8.0, -4.0)
    #: The last rectangles of :meth:`scene_rectangles` that differ between states (the walls).
    num_movable_rectangles = 2
    #: Random-policy data start anywhere free, facing anywhere: from the task's start a
    #: random walk of 200 steps hardly leaves the left third of the scene.
    exploration_kwargs = {"start_region": (-9.5, 9.5, -9.5, 9.5), "initial_yaw": None}
    #: The camera sees the robot's pose and the walls, not its velocities or joints.
    likelihood_state_keys = ("position", "orientation", "wall_config")
    #: the camera's view profile (:meth:`likelihood_features`): per ray, the inverse distance in
    #: the slot of what it meets
    likelihood_feature_dim = VIEW_RAYS * len(VIEW_CLASSES)
    #: the profile shows the walls: a likelihood reading it does not read the configuration's id
    likelihood_features_replace = ("wall_config",)
    #: The learned likelihood: a gaussian of the frame's latent given the pose and the camera's
    #: view profile (:meth:`likelihood_features`, in place of the wall configuration's id), fit
    #: by maximum likelihood (a regression), Fourier features of the position only, on uniform
    #: minibatches. Trained on walls 1-2, the localisation test ranks the true pose first in
    #: 50 / 52 / 57 / 53 / 42 % of frames of walls 1-5 (with the id instead of the profile:
    #: 27 / 22 / 17 / 10 / 15 %), and the filter keeps the true walls in the unseen layouts
    #: too. Tempered at 0.1: it is sharper than the InfoNCE likelihood the model's default
    #: tempering (0.3) suits (docs/results.md, "The likelihood's localisation").
    training_defaults = {
        "likelihood_form": "gaussian_shared", "likelihood_nll_weight": 1.0, "likelihood_contrastive_weight": 0.0,
        "likelihood_hidden_dim": 256, "likelihood_batch_size": 256, "likelihood_cluster_size": 1,
        "likelihood_fourier_keys": ("position",), "likelihood_fourier_scale": 1.5, "likelihood_steps": 12000,
        "likelihood_ensemble": 1, "likelihood_exponent": 0.1, "likelihood_features": True,
    }

    def __init__(
        self,
        wall_config=None,
        robot: str = "base",
        *,
        robot_options: dict | None = None,
        start_region: Sequence[float] = START_REGION,
        initial_yaw: float | None = 0.0,
        pixel_noise: float = 4.0,
        likelihood_std: float = 12.0,
        image_size: int = 32,
        forward_speed: float = 1.0,
        turn_rate: float = 1.0,
        decision_time: float = 0.5,
        actuation_noise: Sequence[float] = (0.05, 0.03, 0.05),
        discount: float = 0.99,
        max_episode_steps: int = 200,
        num_threads: int | None = None,
        device="cpu",
        seed: int | None = 0,
    ) -> None:
        self.wall_configs = parse_wall_configs(wall_config)
        start_region = tuple(float(v) for v in start_region)
        if len(start_region) != 4 or not (
            -HALF_SIZE <= start_region[0] <= start_region[1] <= HALF_SIZE
            and -HALF_SIZE <= start_region[2] <= start_region[3] <= HALF_SIZE
        ):
            raise ValueError(f"start_region must be (x_low, x_high, y_low, y_high) inside [-10, 10]^2, got {start_region}")
        for name, value in (("pixel_noise", pixel_noise), ("likelihood_std", likelihood_std)):
            if not value >= 0 or (name == "likelihood_std" and not value > 0):
                raise ValueError(f"{name} must be {'positive' if name == 'likelihood_std' else 'non-negative'}, got {value}")
        if int(image_size) < 4 or int(image_size) % 4:
            raise ValueError(f"image_size must be a multiple of 4 (the likelihood's pooling), got {image_size}")
        self.start_region = start_region
        self.initial_yaw = None if initial_yaw is None else float(initial_yaw)
        self.pixel_noise = float(pixel_noise)
        self.likelihood_std = float(likelihood_std)
        self.image_size = int(image_size)
        self._robot_name = robot
        super().__init__(
            robot=robot,
            robot_kwargs={**{"radius": 0.4, "camera_height": 0.6, "sensor_height": 0.4}, **(robot_options or {})},
            commands=CommandSet(forward_speed, turn_rate, decision_time),
            actuation_noise=tuple(actuation_noise),
            discount=discount,
            max_episode_steps=max_episode_steps,
            num_threads=num_threads,
            device=device,
            seed=seed,
        )
        dev = self.device
        self.observation_spec = Bounded(0, 255, shape=(3, self.image_size, self.image_size), dtype=torch.uint8, device=dev)
        self.camera = Camera(self.robot.camera_id, self.image_size, self.image_size)
        self.static_rectangles = box_rectangles(OBSTACLES + _OUTER, device=dev)
        # [6, 2, 4]: the two walls' rectangles per configuration (row 0 unused).
        walls = torch.zeros(6, 2, 4)
        for config, (ya, yb) in WALL_CONFIGS.items():
            walls[config] = torch.tensor([[WALL_X[0], ya, *WALL_HALF], [WALL_X[1], yb, *WALL_HALF]])
        self.wall_rectangles = walls.to(dev)
        self.goal_centre = torch.tensor(GOAL_CENTRE, device=dev)
        self._build_view()
        self._mocap_ids = [int(self.mj_model.body(name).mocapid[0]) for name in ("wall_a", "wall_b")]

    # ------------------------------------------------------------------ scene
    def _build_scene(self):
        walls = (Box("wall_a", (WALL_X[0], 0.0), WALL_HALF, WALL_HEIGHT, _WALL_RGBA),
                 Box("wall_b", (WALL_X[1], 0.0), WALL_HALF, WALL_HEIGHT, _WALL_RGBA))
        gx, gy = GOAL_CENTRE
        goal = (
            f'<geom name="goal" type="cylinder" pos="{gx} {gy} 0.004" size="{GOAL_RADIUS} 0.004" '
            f'rgba=".2 .8 .3 1" contype="0" conaffinity="0"/>'
            + "".join(
                f'<geom name="goal_marker_{i}" type="sphere" pos="{mx:.3f} {my:.3f} 0.8" '
                f'size="0.25" rgba="{" ".join(f"{c:g}" for c in _GOAL_MARKER_RGBA)}" contype="0" conaffinity="0"/>'
                for i, (mx, my) in enumerate(GOAL_MARKERS)
            )
        )
        return build_scene(
            floor_centre=(0.0, 0.0),
            floor_half=(HALF_SIZE, HALF_SIZE),
            static_boxes=OBSTACLES + _OUTER,
            mocap_boxes=walls,
            extra_worldbody=_bumps(NUM_BUMPS, seed=16, collide=self._robot_name != "base") + goal,
        )

    def _task_state_specs(self):
        return {"wall_config": Bounded(1, 5, shape=(), dtype=torch.int64, device=self.device)}

    def _mocap_positions(self, state):
        rect = self.wall_rectangles[state["wall_config"]].cpu().double().numpy()  # [N, 2, 4]
        mocap = np.zeros((rect.shape[0], self.mj_model.nmocap, 3))
        for wall, mocap_id in enumerate(self._mocap_ids):
            mocap[:, mocap_id, :2] = rect[:, wall, :2]
            mocap[:, mocap_id, 2] = 0.5 * WALL_HEIGHT
        return mocap

    def scene_rectangles(self, state) -> torch.Tensor:
        """``float32[N, R, 4]`` every rectangle the robot must not touch in each state."""
        walls = self.wall_rectangles[state["wall_config"]]
        static = self.static_rectangles.expand(walls.shape[0], *self.static_rectangles.shape)
        return torch.cat([static, walls], dim=1)

    def _build_view(self) -> None:
        """The constants of :meth:`likelihood_features`: the static rectangles a ray can meet (the
        goal's markers as squares) with their classes, the rays' angles and the camera's place."""
        dev = self.device
        markers = torch.tensor([[x, y, 0.25, 0.25] for x, y in GOAL_MARKERS], device=dev)
        self._view_rectangles = torch.cat([self.static_rectangles, markers])
        colours = [box.rgba for box in OBSTACLES + _OUTER] + [_GOAL_MARKER_RGBA] * len(GOAL_MARKERS)
        wall = VIEW_CLASSES.index(_WALL_RGBA)
        # the classes of the static rectangles, then of the two walls (cast_rays' indices)
        self._view_classes = torch.tensor([VIEW_CLASSES.index(c) for c in colours] + [wall, wall], device=dev)
        # column c of the frame looks tan(fov/2) * (1 - 2 (c + 1/2) / W) to the left of the heading
        half = math.tan(math.radians(self.robot.camera_fovy) / 2)
        columns = (torch.arange(VIEW_RAYS, dtype=torch.float32) + 0.5) / VIEW_RAYS
        self._view_angles = torch.atan(half * (1 - 2 * columns)).to(dev)
        self._camera_ahead = float(self.mj_model.cam_pos[self.robot.camera_id][0])

    def _likelihood_features(self, state):
        """The camera's view profile ``float32[N, VIEW_RAYS * len(VIEW_CLASSES)]``: a planar ray per
        image column, from the camera over its field of view, against the scene's rectangles
        (obstacles, outer walls, the goal's markers, the state's two walls); per ray the inverse
        distance ``1 / max(d, VIEW_NEAREST)`` of what it meets, in the slot of that thing's class
        (:data:`VIEW_CLASSES`), 0 in the others.

        Why: the frame is a function of what is in view and how far, so a likelihood that reads
        this profile (not the wall configuration's id) sees an unseen layout's walls as walls it
        has seen at other places (docs/results.md, "The likelihood's localisation").

        Examples:
            >>> model = LeggedNavigation(wall_config=1, seed=0)
            >>> state = model.initial_belief(1)[0]["state"].unsqueeze(0)
            >>> state["position"][:, :2] = torch.tensor([[-5.0, 5.0]])  # facing +x: wall A (x = -3) ahead
            >>> profile = model.likelihood_features(state).reshape(VIEW_RAYS, len(VIEW_CLASSES))
            >>> wall = VIEW_CLASSES.index(_WALL_RGBA)
            >>> ahead = profile[VIEW_RAYS // 2, wall]  # the wall's face at x = -3.15, the camera at x = -4.58
            >>> round(1 / float(ahead), 3)
            1.43
        """
        xy, yaw = self.robot_xy_yaw(state)
        camera = xy + self._camera_ahead * torch.stack([yaw.cos(), yaw.sin()], -1)
        rectangles = torch.cat([self._view_rectangles.expand(xy.shape[0], -1, -1),
                                self.wall_rectangles[state["wall_config"].reshape(-1)]], 1)
        distance, index = cast_rays(camera, yaw.unsqueeze(-1) + self._view_angles, rectangles)
        classes = self._view_classes[index.clamp(min=0)]
        inverse = torch.where(index >= 0, 1.0 / distance.clamp(min=VIEW_NEAREST), torch.zeros_like(distance))
        out = torch.zeros(*distance.shape, len(VIEW_CLASSES), device=distance.device)
        return out.scatter_(-1, classes.unsqueeze(-1), inverse.unsqueeze(-1)).flatten(1)

    def goal_circles(self, state) -> torch.Tensor:
        """``float32[N, 1, 3]`` rows ``(x, y, radius)`` of the goal disc."""
        goal = torch.tensor([[*GOAL_CENTRE, GOAL_RADIUS]], device=self.device)
        return goal.expand(state.batch_size[0], 1, 3)

    # ------------------------------------------------------------------ model hooks
    def _check_task_values(self, state):
        config = state["wall_config"]
        if config.dtype.is_floating_point or ((config < 1) | (config > 5)).any():
            raise POMDPInputError(
                f"{self.name}: state 'wall_config' must hold int64 configurations in 1..5, got "
                f"{config.unique().tolist()[:5]} ({config.dtype})"
            )

    def _initial_belief(self, n, task, generator):
        dev = self.device
        configs = torch.tensor(self.wall_configs, device=dev)
        config = configs[torch.randint(len(configs), (n,), generator=generator, device=dev)]
        rects = torch.cat([self.static_rectangles.expand(n, -1, -1), self.wall_rectangles[config]], 1)
        xy = self._free_starts(n, rects, 0.1, self._in_goal, generator)
        if self.initial_yaw is None:
            yaw = self._uniform(n, -math.pi, math.pi, generator, dev)
        else:
            yaw = torch.full((n,), self.initial_yaw, device=dev)
        state = self.robot.initial_state(xy, yaw)
        state["wall_config"] = config.long()
        return TensorDict(state, batch_size=[n], device=dev)

    def _in_goal(self, xy):
        return (xy - self.goal_centre).norm(dim=-1) <= GOAL_RADIUS

    def _observe(self, state, qpos, mocap, generator):
        frames = self.camera.render(self.simulator, qpos, mocap).to(self.device)
        if self.pixel_noise == 0:
            return frames
        noise = torch.randn(frames.shape, generator=generator, device=self.device) * self.pixel_noise
        return (frames.float() + noise).round().clamp(0, 255).to(torch.uint8)

    def render_frames(self, state) -> torch.Tensor:
        """Noise-free camera frames ``uint8[N, 3, H, W]`` of a flat batch of states."""
        qpos, _, mocap = self.physics(state)
        return self.camera.render(self.simulator, qpos, mocap).to(self.device)

    def _observation_log_prob(self, next_state, action, observation):
        expected = self._pooled(self.render_frames(next_state))
        z = (self._pooled(observation) - expected) / self.likelihood_std
        count = z[0].numel()
        return -0.5 * z.square().flatten(1).sum(-1) - count * (math.log(self.likelihood_std) + 0.5 * math.log(2 * math.pi))

    @staticmethod
    def _pooled(frames: torch.Tensor) -> torch.Tensor:
        return torch.nn.functional.avg_pool2d(frames.float(), kernel_size=4)

    def reward_and_termination(self, state, action, next_state):
        """``+500`` in the goal disc, ``-500`` on touching anything, ``-1`` otherwise."""
        xy = next_state["position"][:, :2]
        in_goal = self._in_goal(xy)
        collided = disc_hits_rectangles(xy, self.robot.radius, self.scene_rectangles(next_state), COLLISION_MARGIN)
        reward = torch.where(in_goal, GOAL_REWARD, torch.where(collided, COLLISION_REWARD, STEP_REWARD))
        return reward.float(), in_goal | collided

    def _is_success(self, state):
        return self._in_goal(state["position"][:, :2])

    # ------------------------------------------------------------------ leaf value
    #: cell of the leaf value's distance grid (m): a decision moves the robot about 0.5 m
    leaf_cell: float = 0.2

    def _goal_fields(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(distance, heading)``, ``float32[6, H, W]`` each, by wall configuration (row 0 unused):
        the geodesic distance (m) from each cell centre to the goal disc over the cells the
        robot's disc fits (``inf`` elsewhere), and the direction of steepest descent of that
        distance (the heading that follows the route). Built once per model (about 0.1 s)."""
        cached = self.__dict__.get("_goal_field_cache")
        if cached is not None and cached[0].device == self.device:
            return cached
        from torchrl_voila.envs.mujoco.oracle import route_field

        x_lo, x_hi, y_lo, y_hi = self.world_bounds
        cell = self.leaf_cell
        (rows, cols), centres = grid_cells(self.world_bounds, cell)
        radius = self.robot.radius
        inside = ((centres[:, 0] > x_lo + radius) & (centres[:, 0] < x_hi - radius)
                  & (centres[:, 1] > y_lo + radius) & (centres[:, 1] < y_hi - radius))
        configs = torch.arange(1, 6)
        rectangles = torch.cat([self.static_rectangles.cpu().expand(5, *self.static_rectangles.shape),
                                self.wall_rectangles.cpu()[configs]], 1)
        free = torch.stack([inside & ~disc_hits_rectangles(centres, radius, rectangles[k]) for k in range(5)])
        goal = ((centres - torch.tensor(GOAL_CENTRE)).norm(dim=-1) <= GOAL_RADIUS).expand(5, -1)
        distance, heading = route_field(free.reshape(5, rows, cols), goal.reshape(5, rows, cols), cell)
        pad = lambda t: torch.cat([t[:1], t]).to(self.device)  # noqa: E731 - index = configuration
        cached = (pad(distance), pad(heading))
        object.__setattr__(self, "_goal_field_cache", cached)
        return cached

    def _leaf_value(self, state, depth, generator):
        """The return of driving the route to the goal at ``forward``'s speed, after turning to it.

        ``n = d / (v * dt) + |heading error| / (w * dt)`` decisions for a route of ``d`` metres
        (the geodesic distance around the walls of the state's configuration,
        :meth:`_goal_fields`) and the turn that faces it; the value is ``-sum_{i<n} gamma^i +
        gamma^n * 500``. A state off the grid's free cells (its disc overlaps a wall) is worth
        the collision's -500. Full-information and collision-free, so optimistic where the way
        is narrow, and far more informative than a random rollout, which scores every leaf
        40-80 decisions from the goal alike (docs/results.md).
        """
        distance, heading = self._goal_fields()
        xy, yaw = self.robot_xy_yaw(state)
        row, col, _ = grid_index(xy, self.world_bounds, self.leaf_cell, distance.shape[1:])
        config = state["wall_config"].reshape(-1).long()
        d = distance[config, row, col]
        value = self.route_return(d, yaw, heading[config, row, col], GOAL_REWARD)
        return torch.where(torch.isfinite(d), value, torch.full_like(value, COLLISION_REWARD)).float()
