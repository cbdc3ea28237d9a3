"""``RobotProblem``: the part of a MuJoCo robot POMDP that does not depend on the task.

One ``model.step`` for ``N`` states:

1. the action ids pick body-velocity commands; Gaussian actuation noise is added per
   simulation (one draw per decision, held for the decision);
2. the states become MuJoCo ``qpos`` / ``qvel`` (the robot's conversion) and per-row mocap
   positions (the task's movable scene parts);
3. the robot's controller runs the decision's physics steps for the whole batch
   (:meth:`~torchrl_voila.envs.mujoco.robots.Robot.execute`);
4. the final physics states become the next states; the task adds its observation, reward
   and termination (known functions of the state, :meth:`reward_and_termination`).

Subclasses build the scene (:meth:`_build_scene`), add their state leaves
(:meth:`_task_state_specs`), place the mocap bodies (:meth:`_mocap_positions`), and define
the initial belief, the observation and its likelihood, the rewards and the world's bounds.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import Categorical, Composite

from torchrl_voila.envs.model import POMDPModel
from torchrl_voila.envs.mujoco.commands import COMMAND_NAMES, CommandSet
from torchrl_voila.envs.mujoco.geometry import disc_hits_rectangles
from torchrl_voila.envs.mujoco.robots import PREFIX, Robot, make_robot
from torchrl_voila.envs.mujoco.sensors import ROBOT_GEOM_GROUP
from torchrl_voila.envs.mujoco.simulator import BatchSimulator
from torchrl_voila.envs.validation import POMDPInputError

__all__ = ["RobotProblem"]


class RobotProblem(POMDPModel):
    """Base class of the MuJoCo robot problems (see the module docstring).

    Args:
        robot: a name of :func:`~torchrl_voila.envs.mujoco.robots.make_robot` (``"base"``, ``"quadruped"``).
        robot_kwargs: the robot's geometry (footprint radius, sensor heights).
        commands: the six commands' speeds and decision time.
        actuation_noise: standard deviations of the noise added to a command's
            ``(forward, lateral, yaw rate)``.
        discount, max_episode_steps: as in :class:`~torchrl_voila.envs.POMDPModel`.
        num_threads: physics threads (:class:`~torchrl_voila.envs.mujoco.simulator.BatchSimulator`).
    """

    #: ``(x_low, x_high, y_low, y_high)`` of the world's floor; states outside are refused.
    world_bounds: tuple[float, float, float, float]
    #: ``(x, y)`` of open ground: at least 1 m from every obstacle, wall and box of any scene
    #: and more than 1.5 m of it ahead along ``+x``, so robots starting there facing ``+x`` can
    #: take a few decisions of any command without touching one (motion tables, tracking).
    open_ground: tuple[float, float]

    def __init__(
        self,
        *,
        robot: str,
        robot_kwargs: dict,
        commands: CommandSet,
        actuation_noise: tuple[float, float, float],
        discount: float,
        max_episode_steps: int,
        num_threads: int | None,
        device,
        seed,
    ) -> None:
        super().__init__(device=device, seed=seed)
        if not 0.0 < discount <= 1.0:
            raise ValueError(f"discount must lie in (0, 1], got {discount}")
        if int(max_episode_steps) < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}")
        if len(actuation_noise) != 3 or any(not s >= 0 for s in actuation_noise):
            raise ValueError(
                f"actuation_noise must be three non-negative standard deviations (forward, lateral, "
                f"yaw rate), got {actuation_noise}"
            )
        self.discount = float(discount)
        self.max_episode_steps = int(max_episode_steps)
        self.commands = commands
        self.actuation_noise = torch.tensor([float(s) for s in actuation_noise], device=self.device)
        self.robot: Robot = make_robot(robot, **robot_kwargs)
        self.robot.steps_per_decision(commands.decision_time)  # refuse a decision time off the physics step

        spec = self._build_scene()
        self.robot.attach(spec)
        for geom in spec.geoms:
            if geom.name.startswith(PREFIX):
                geom.group = ROBOT_GEOM_GROUP
        spec.option.timestep = self.robot.timestep
        self.mj_model = spec.compile()
        self.robot.bind(self.mj_model)
        self.simulator = BatchSimulator(self.mj_model, num_threads=num_threads)

        dev = self.device
        self.state_spec = Composite({**self.robot.state_specs(dev), **self._task_state_specs()}, device=dev)
        self.action_spec = Categorical(len(COMMAND_NAMES), shape=(), device=dev)

    # ------------------------------------------------------------------ subclass hooks
    def _build_scene(self):
        """The scene's ``MjSpec`` without the robot."""
        raise NotImplementedError

    def _task_state_specs(self) -> dict:
        """State leaves of the task beside the robot's."""
        return {}

    @property
    def state_leaf_roles(self) -> dict:
        """The task's leaves (a wall configuration, box and target positions) never change
        within an episode: a learned transition copies them instead of predicting them."""
        return {key: "static" for key in self._task_state_specs()}

    def _mocap_positions(self, state: TensorDict) -> np.ndarray | None:
        """``float64[N, nmocap, 3]`` positions of the mocap bodies in each state (None: no mocap)."""
        return None

    def _observe(self, state: TensorDict, qpos: np.ndarray, mocap: np.ndarray | None, generator) -> torch.Tensor:
        """The (noisy) observation of each next state."""
        raise NotImplementedError

    def _check_task_values(self, state: TensorDict) -> None:
        """Raise :class:`POMDPInputError` for task leaves out of their domain."""

    # ------------------------------------------------------------------ physics
    def physics(self, state: TensorDict) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """``(qpos, qvel, mocap_pos)`` of a flat batch of states."""
        qpos, qvel = self.robot.to_physics(state)
        return qpos, qvel, self._mocap_positions(state)

    def robot_xy_yaw(self, state: TensorDict) -> tuple[torch.Tensor, torch.Tensor]:
        """The robot's planar pose: ``xy`` ``[..., 2]`` and heading ``[...]``."""
        orientation = state["orientation"]
        return state["position"][..., :2], torch.atan2(orientation[..., 1], orientation[..., 0])

    def route_return(self, distance: torch.Tensor, yaw: torch.Tensor, heading: torch.Tensor,
                     goal_reward: float) -> torch.Tensor:
        """The discounted return of turning from ``yaw`` onto ``heading`` in place, then driving
        ``distance`` metres at the forward command's speed to a goal worth ``goal_reward``, one
        step cost (-1) per decision: ``n = d / (v dt) + |turn| / (w dt)`` decisions (fractional),
        ``-sum_{i<n} gamma^i + gamma^n * goal_reward``. The robot problems' leaf values.

        Examples:
            >>> from torchrl_voila.envs.mujoco import TargetFinding
            >>> model = TargetFinding(seed=0)
            >>> at_goal = model.route_return(torch.zeros(1), torch.zeros(1), torch.zeros(1), 100.0)
            >>> far = model.route_return(torch.ones(1), torch.zeros(1), torch.zeros(1), 100.0)
            >>> float(at_goal), bool(far < at_goal)
            (100.0, True)
        """
        turn = (torch.remainder(yaw - heading + math.pi, 2 * math.pi) - math.pi).abs()
        dt = self.commands.decision_time
        n = distance / (self.commands.forward_speed * dt) + turn / (self.commands.turn_rate * dt)
        gamma = self.discount
        return -(1 - gamma ** n) / (1 - gamma) + gamma ** n * goal_reward

    def check_state_values(self, state: TensorDict) -> None:
        """Refuse states no episode can reach: non-finite values, a degenerate orientation, a
        robot off the floor, task leaves out of their domain (flat or batched ``state``)."""
        for key in self.robot.state_specs(self.device):
            value = state.get(key)
            if value.dtype.is_floating_point and not torch.isfinite(value).all():
                raise POMDPInputError(f"{self.name}: state {key!r} contains NaN or infinite values")
        orientation = state["orientation"]
        norms = torch.stack([orientation[..., :3].norm(dim=-1), orientation[..., 3:].norm(dim=-1)])
        if ((norms - 1.0).abs() > 1e-2).any():
            raise POMDPInputError(
                f"{self.name}: state 'orientation' must hold two unit columns of a rotation matrix "
                f"(6D representation); column norms range over [{norms.min():.3g}, {norms.max():.3g}]"
            )
        xy = state["position"][..., :2]
        x_lo, x_hi, y_lo, y_hi = self.world_bounds
        outside = (xy[..., 0] < x_lo) | (xy[..., 0] > x_hi) | (xy[..., 1] < y_lo) | (xy[..., 1] > y_hi)
        if outside.any():
            bad = xy[outside][0].tolist()
            raise POMDPInputError(
                f"{self.name}: robot position {bad} lies outside the world x in [{x_lo}, {x_hi}], "
                f"y in [{y_lo}, {y_hi}]"
            )
        self._check_task_values(state)

    def step(self, td, *, generator=None, validate=None):
        validate = self.validate_inputs if validate is None else validate
        state = td.get("state", None)
        if validate and state is not None and all(k in state.keys() for k in self.state_spec.keys()):
            self.check_state_values(state)
        return super().step(td, generator=generator, validate=validate)

    def _step(self, state, action, generator):
        n, dev = state.batch_size[0], self.device
        noise = torch.randn(n, 3, generator=generator, device=dev) * self.actuation_noise
        command = self.commands.velocities.to(dev)[action] + noise
        qpos, qvel, mocap = self.physics(state)
        qpos, qvel = self.robot.execute(
            self.simulator, qpos, qvel, command.double().cpu().numpy(), self.commands.decision_time, mocap
        )
        next_state = state.clone()
        for key, value in self.robot.from_physics(qpos, qvel, dev).items():
            next_state.set(key, value)
        observation = self._observe(next_state, qpos, mocap, generator)
        reward, terminated = self.reward_and_termination(state, action, next_state)
        return TensorDict(
            {"state": next_state, "observation": observation, "reward": reward, "terminated": terminated},
            batch_size=[n],
            device=dev,
        )

    @staticmethod
    def _uniform(n, low, high, generator, device) -> torch.Tensor:
        return low + (high - low) * torch.rand(n, generator=generator, device=device)

    def _free_starts(self, n, rectangles, margin, excluded, generator) -> torch.Tensor:
        """``n`` start positions ``[n, 2]`` uniform over ``start_region`` whose footprint is
        ``margin`` clear of ``rectangles`` (``[n, R, 4]``) and where ``excluded(xy)`` is False.

        Starts that fail are redrawn (only a wide, data-collection region has any); a fixed
        number of rounds keeps the draw count, hence the random stream, deterministic.
        """
        dev = self.device
        x_lo, x_hi, y_lo, y_hi = self.start_region
        xy = torch.empty(n, 2, device=dev)
        todo = torch.ones(n, dtype=torch.bool, device=dev)
        for _ in range(64):
            fresh = torch.stack([self._uniform(n, x_lo, x_hi, generator, dev), self._uniform(n, y_lo, y_hi, generator, dev)], -1)
            xy = torch.where(todo.unsqueeze(-1), fresh, xy)
            todo = disc_hits_rectangles(xy, self.robot.radius, rectangles, margin=margin) | excluded(xy)
            if not todo.any():
                break
        if todo.any():
            raise RuntimeError(f"{self.name}: start_region {self.start_region} has no free place for the robot")
        return xy
