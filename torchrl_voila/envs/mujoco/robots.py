"""Robots of the MuJoCo problems and the state layout they share.

A :class:`Robot` adds its body to a scene (an ``MjSpec``), converts between the problem's
state TensorDict and MuJoCo's ``qpos`` / ``qvel``, and executes one body-velocity command for
one decision. Both robots are stand-ins for the paper's legged robots (ANYmal-C in
LeggedNavigation, Unitree Go2 in TargetFinding) driven by an Isaac Lab locomotion policy:
that stack is not available here, so the decision-level interface (six velocity commands,
tracked for a fixed time) is kept and the body under it is swapped.

* :class:`BaseRobot` (``robot="base"``): a velocity-tracking floating base. Slide ``x`` /
  slide ``y`` / hinge ``yaw`` joints carry a cylinder body (the collision footprint) hovering
  above the ground; three velocity actuators on a site at the body's origin track the
  command's forward, lateral and yaw rate *in the body frame* (site transmission), so a
  command held for a decision is an open-loop control and :func:`mujoco.rollout` runs the
  decision in one call.
* :class:`~torchrl_voila.envs.mujoco.quadruped.QuadrupedRobot` (``robot="quadruped"``):
  dm-control's quadruped scaled to the footprint, on a scripted walking gait with body-velocity
  feedback; its 16 joint positions and velocities are in the state.

State keys (per simulation, no batch dims), shared by every robot:

* ``position`` ``float32[3]``: the body origin in the world (m).
* ``orientation`` ``float32[6]``: the first two columns of the body's rotation matrix (the
  continuous 6D representation).
* ``linear_velocity`` ``float32[3]``: world frame (m/s); ``angular_velocity`` ``float32[3]``:
  body frame (rad/s), as MuJoCo's free joint and a body-mounted gyro report them.
* joint robots add ``joint_position`` / ``joint_velocity`` ``float32[J]``.
"""
from __future__ import annotations

import abc
import math

import numpy as np
import torch
from torchrl.data import Unbounded

from torchrl_voila.envs.mujoco.geometry import yaw_from_6d, yaw_to_6d
from torchrl_voila.envs.mujoco.simulator import BatchSimulator, mujoco

__all__ = ["Robot", "BaseRobot", "make_robot", "ROBOT_NAMES", "PREFIX"]

#: Name prefix of everything a robot adds to a scene.
PREFIX = "robot/"
ROBOT_NAMES = ("base", "quadruped")


class Robot(abc.ABC):
    """A robot body and its velocity-command controller.

    Args:
        radius: the footprint disc's radius (m): the collision shape of the task.
        camera_height: height of the onboard camera above the ground (m).
        sensor_height: height of the lidar's ray origin above the ground (m).
        camera_fovy: the camera's vertical field of view (degrees).
    """

    name: str
    #: Number of actuated joint coordinates that enter the state (0 for the base).
    num_joints: int = 0
    #: Physics step (s); a decision runs ``round(decision_time / timestep)`` of them.
    timestep: float
    #: The oracle's default clearance beyond the footprint, as a fraction of the radius: room
    #: for how far a decision lands off the command's ideal arc.
    oracle_clearance: float = 0.5
    #: How the oracle's lookahead predicts a decision (:func:`~torchrl_voila.envs.mujoco.oracle.motion_table`):
    #: ``"ideal"`` (the commands' arcs) or ``"measured"`` (a simulated table of each command's motion).
    oracle_motion: str = "ideal"
    #: Commands the oracle looks ahead, and how many draws of the motion table's spread it
    #: predicts each sequence for (1: the mean only).
    oracle_horizon: int = 2
    oracle_samples: int = 1

    def __init__(self, radius: float, camera_height: float, sensor_height: float, camera_fovy: float = 90.0) -> None:
        if not radius > 0:
            raise ValueError(f"robot radius must be positive, got {radius}")
        self.radius = float(radius)
        self.camera_height = float(camera_height)
        self.sensor_height = float(sensor_height)
        self.camera_fovy = float(camera_fovy)

    # ------------------------------------------------------------------ scene
    @abc.abstractmethod
    def attach(self, spec: "mujoco.MjSpec") -> None:
        """Add the robot (bodies, joints, actuators, camera ``robot/camera``, ray site
        ``robot/lidar``) to the scene, everything named with :data:`PREFIX`."""

    def bind(self, model: "mujoco.MjModel") -> None:
        """Look up indices in the compiled model."""
        self.camera_id = model.camera(PREFIX + "camera").id
        self.lidar_site = model.site(PREFIX + "lidar").id
        self.root_body = model.body(PREFIX + "base").id

    # ------------------------------------------------------------------ state
    def state_specs(self, device) -> dict:
        """The robot's state leaves (see the module docstring)."""
        f32 = torch.float32
        specs = {
            "position": Unbounded(shape=(3,), dtype=f32, device=device),
            "orientation": Unbounded(shape=(6,), dtype=f32, device=device),
            "linear_velocity": Unbounded(shape=(3,), dtype=f32, device=device),
            "angular_velocity": Unbounded(shape=(3,), dtype=f32, device=device),
        }
        if self.num_joints:
            specs["joint_position"] = Unbounded(shape=(self.num_joints,), dtype=f32, device=device)
            specs["joint_velocity"] = Unbounded(shape=(self.num_joints,), dtype=f32, device=device)
        return specs

    @abc.abstractmethod
    def initial_state(self, xy: torch.Tensor, yaw: torch.Tensor) -> dict:
        """The robot's state leaves at rest at planar poses ``xy`` ``[N, 2]``, ``yaw`` ``[N]``."""

    @abc.abstractmethod
    def to_physics(self, state) -> tuple[np.ndarray, np.ndarray]:
        """``(qpos [N, nq], qvel [N, nv])`` (float64) of a flat state TensorDict."""

    @abc.abstractmethod
    def from_physics(self, qpos: np.ndarray, qvel: np.ndarray, device) -> dict:
        """The robot's state leaves of ``qpos`` / ``qvel``."""

    # ------------------------------------------------------------------ control
    @abc.abstractmethod
    def execute(
        self, sim: BatchSimulator, qpos: np.ndarray, qvel: np.ndarray, command: np.ndarray,
        decision_time: float, mocap_pos: np.ndarray | None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Track body-velocity commands ``[N, 3]`` (forward, lateral, yaw rate) for one decision."""

    def steps_per_decision(self, decision_time: float) -> int:
        steps = round(decision_time / self.timestep)
        if steps < 1 or not math.isclose(steps * self.timestep, decision_time, rel_tol=1e-6):
            raise ValueError(
                f"decision_time {decision_time} s must be a positive multiple of the {self.name} "
                f"robot's physics step {self.timestep} s"
            )
        return steps


class BaseRobot(Robot):
    """The velocity-tracking floating base (see the module docstring).

    Its ``position`` z is fixed (the base slides in the plane: terrain under it is scenery);
    ``linear_velocity`` z and ``angular_velocity`` x, y are zero.

    Examples:
        >>> robot = BaseRobot(radius=0.4, camera_height=0.6, sensor_height=0.3)
        >>> sorted(robot.initial_state(torch.zeros(2, 2), torch.zeros(2)))
        ['angular_velocity', 'linear_velocity', 'orientation', 'position']
    """

    name = "base"
    timestep = 0.05
    #: Time constant of the velocity tracking (s): the actuator gain is mass / tau.
    tracking_time_constant = 0.05

    def __init__(self, radius: float, camera_height: float, sensor_height: float, camera_fovy: float = 90.0,
                 mass: float = 30.0) -> None:
        super().__init__(radius, camera_height, sensor_height, camera_fovy)
        self.mass = float(mass)
        # The body hovers: its bottom stays clear of the ground and of the bumps of rough terrain.
        self.half_height = 0.5 * max(camera_height, sensor_height) - 0.05
        self.body_height = self.half_height + 0.1

    def attach(self, spec) -> None:
        r, h, z = self.radius, self.half_height, self.body_height
        inertia_yaw = 0.5 * self.mass * r * r
        kv, kv_yaw = self.mass / self.tracking_time_constant, inertia_yaw / self.tracking_time_constant
        child = mujoco.MjSpec.from_string(f"""
<mujoco>
  <worldbody>
    <body name="base" pos="0 0 {z}">
      <joint name="x" type="slide" axis="1 0 0"/>
      <joint name="y" type="slide" axis="0 1 0"/>
      <joint name="yaw" type="hinge" axis="0 0 1"/>
      <geom name="footprint" type="cylinder" size="{r} {h}" mass="{self.mass}" rgba=".15 .15 .18 1"
            contype="1" conaffinity="0" group="3"/>
      <geom name="nose" type="box" pos="{0.8 * r} 0 {0.6 * h}" size="{0.25 * r} {0.3 * r} {0.2 * h}"
            rgba=".9 .5 .1 1" contype="0" conaffinity="0" mass="0" group="3"/>
      <site name="control"/>
      <site name="lidar" pos="0 0 {self.sensor_height - z}" size=".02"/>
      <camera name="camera" pos="{r + 0.02} 0 {self.camera_height - z}" xyaxes="0 -1 0 0 0 1"
              fovy="{self.camera_fovy}"/>
    </body>
  </worldbody>
  <actuator>
    <velocity name="forward" site="control" gear="1 0 0 0 0 0" kv="{kv}"/>
    <velocity name="lateral" site="control" gear="0 1 0 0 0 0" kv="{kv}"/>
    <velocity name="turn" site="control" gear="0 0 0 0 0 1" kv="{kv_yaw}"/>
  </actuator>
</mujoco>""")
        spec.worldbody.add_frame().attach_body(child.body("base"), PREFIX, "")

    def initial_state(self, xy, yaw):
        n, device = xy.shape[0], xy.device
        zeros = torch.zeros(n, 3, device=device)
        position = torch.cat([xy, torch.full((n, 1), self.body_height, device=device)], -1)
        return {"position": position, "orientation": yaw_to_6d(yaw), "linear_velocity": zeros,
                "angular_velocity": zeros.clone()}

    def to_physics(self, state):
        position = state["position"].double()
        yaw = yaw_from_6d(state["orientation"].double())
        qpos = torch.stack([position[:, 0], position[:, 1], yaw], -1)
        qvel = torch.stack([state["linear_velocity"][:, 0], state["linear_velocity"][:, 1],
                            state["angular_velocity"][:, 2]], -1).double()
        return qpos.cpu().numpy(), qvel.cpu().numpy()

    def from_physics(self, qpos, qvel, device):
        qpos = torch.as_tensor(qpos, dtype=torch.float32, device=device)
        qvel = torch.as_tensor(qvel, dtype=torch.float32, device=device)
        n, zero = qpos.shape[0], torch.zeros(qpos.shape[0], device=device)
        position = torch.stack([qpos[:, 0], qpos[:, 1], torch.full((n,), self.body_height, device=device)], -1)
        # The yaw joint winds up past +-pi; the 6D form forgets the winding.
        return {
            "position": position,
            "orientation": yaw_to_6d(qpos[:, 2]),
            "linear_velocity": torch.stack([qvel[:, 0], qvel[:, 1], zero], -1),
            "angular_velocity": torch.stack([zero, zero, qvel[:, 2]], -1),
        }

    def execute(self, sim, qpos, qvel, command, decision_time, mocap_pos):
        return sim.rollout(qpos, qvel, command, nstep=self.steps_per_decision(decision_time), mocap_pos=mocap_pos)


def make_robot(name: str, **kwargs) -> Robot:
    """The robot called ``name`` (:data:`ROBOT_NAMES`)."""
    if name == "base":
        return BaseRobot(**kwargs)
    if name == "quadruped":
        # Imported here: the quadruped module builds on this one.
        from torchrl_voila.envs.mujoco.quadruped import QuadrupedRobot

        return QuadrupedRobot(**kwargs)
    raise ValueError(f"unknown robot {name!r}; expected one of {ROBOT_NAMES}")
