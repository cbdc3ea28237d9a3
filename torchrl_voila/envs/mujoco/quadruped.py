"""``robot="quadruped"``: dm-control's quadruped, scaled to the task, on a scripted walking gait.

The body is the quadruped that ships inside ``dm_control`` (``dm_control/suite/quadruped.xml``,
read from the installed package; nothing is downloaded): a torso with four legs of hip yaw,
hip pitch, knee and ankle hinges (16 joints, pitch/knee/ankle coupled by an equality), driven
by 12 position servos (per leg: ``yaw``, ``lift``, ``extend``). It stands in for the paper's
ANYmal-C / Go2 with an Isaac Lab locomotion policy.

Changes to dm-control's model, and why:

* **Scaled** by ``s = radius / 0.92`` so that the standing robot (toe circle 0.85 m plus the
  0.08 m toe at ``s = 1``) fits the task's footprint disc: lengths by ``s``, masses follow
  from the unchanged densities (``s^3``), servo gains by ``s^4`` (torque ~ weight x lever),
  joint damping by ``s^4.5`` and armature by ``s^5`` (dynamic similarity, time ~ ``sqrt(s)``).
* Servos act **directly** (no first-order filter), so the physical state is exactly
  ``qpos`` / ``qvel`` and enters the problem's state whole.
* Its sensors, cameras, lights and range-finder sites are dropped (the task adds its own
  camera and lidar mount); its geoms collide with the scene but not with each other.

**Gait controller** (:meth:`QuadrupedRobot.execute`): a walk (``gait="walk"``, the default: one
leg swings at a time, in the order back-left, front-left, back-right, front-right, a quarter
period apart, so three feet always stand) or a trot (``gait="trot"``: diagonal legs together,
two feet stand), period ``gait_period``. In stance each hip yaw sweeps linearly from ``+A_leg``
to ``-A_leg`` (the toes push the body), in swing it returns on a half cosine while the ``lift``
servo raises the toe by a half sine. The amplitude of each leg is
``A_leg = -a_forward * sign(sin theta_leg) + a_turn`` (``theta_leg`` the leg's mounting angle,
45, -45, -135, 135 degrees), so ``a_forward`` walks straight ahead and ``a_turn`` turns on the
spot. A hip-yaw sweep moves a toe on a circle about its hip, i.e. diagonally at these mounting
angles: as much sideways as backwards. So that the forward stroke runs along the body's axis,
the ``extend`` servo lengthens the leg (front legs at the stroke's start, back legs at its end)
by ``reach_gain * a_forward`` times the sweep. Why: with the toes slipping sideways, the trot
rolled the body +-15 degrees each step and 81 % of 64 robots fell over within 30 decisions of
random commands; the walk with the reach term kept all 64 upright
(``benchmarks/mujoco_tracking.py --falls 30``, docs/problems.md). Both
amplitudes start each decision from a feed-forward of the command and are corrected after
every half period by integral feedback on the body velocity measured over that half period
(forward speed and yaw rate in the body frame): ``a += gain * (commanded - measured)``; the
turn also steers back (a fraction ``heading_feedback`` of) the heading the decision has lost
against the commanded yaw rate's integral. A decision is a whole number of gait periods, so every
decision starts at the same gait phase and the gait adds no hidden state. The physics of each
half period is one :func:`mujoco.rollout` call over the whole batch.
"""
from __future__ import annotations

import functools
import math
import os

import numpy as np
import torch

from torchrl_voila.envs.mujoco.geometry import (
    quaternion_to_rotation, rotation_from_6d, rotation_to_6d, rotation_to_quaternion, yaw_to_6d,
)
from torchrl_voila.envs.mujoco.robots import PREFIX, Robot
from torchrl_voila.envs.mujoco.simulator import BatchSimulator, mujoco

__all__ = ["QuadrupedRobot", "quadruped_xml_path"]

#: Legs in dm-control's actuator order, with their mounting angles (rad) about the torso's z.
LEGS = ("front_left", "front_right", "back_right", "back_left")
_MOUNT = np.radians([45.0, -45.0, -135.0, 135.0])
_FORWARD_SIGN = np.sign(np.sin(_MOUNT))
#: ``gait``: each leg's phase offset (fraction of a period, legs as :data:`LEGS`) and the duty
#: factor (the fraction of a period a foot stands). The walk swings one leg at a time
#: (back-left, front-left, back-right, front-right); the trot swings diagonal pairs.
GAITS = {"walk": ((0.25, 0.75, 0.5, 0.0), 0.75), "trot": ((0.0, 0.5, 0.0, 0.5), 0.5)}
#: ``sign(cos theta_leg)``: front legs reach out at the start of a forward stroke, back legs at its end.
_REACH_SIGN = np.sign(np.cos(_MOUNT))
#: Radius of dm-control's standing quadruped (toe circle plus toe) at scale 1 (m).
NATURAL_RADIUS = 0.92
#: Camera orientation looking along the torso's +x, image up = +z (MuJoCo cameras look along
#: their -z): the columns of its frame are x = -y_body, y = +z_body, z = -x_body.
_LOOK_AHEAD = np.empty(4)
mujoco.mju_mat2Quat(_LOOK_AHEAD, np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]).reshape(-1))
_CTRL_LOW = np.array([-1.0, -1.0, -0.8] * 4)
_CTRL_HIGH = np.array([1.0, 1.1, 0.8] * 4)


def quadruped_xml_path() -> str:
    """Where the installed ``dm_control`` keeps ``suite/quadruped.xml``."""
    try:
        import dm_control
    except ImportError as error:  # pragma: no cover - dm-control is a dependency
        raise ImportError("robot='quadruped' reads its body from dm-control: pip install dm-control") from error
    return os.path.join(os.path.dirname(dm_control.__file__), "suite", "quadruped.xml")


def _scaled(values, factor):
    return np.asarray(values, dtype=float) * factor


def quadruped_spec(scale: float, visual: "mujoco.MjSpec | None" = None) -> "mujoco.MjSpec":
    """dm-control's quadruped, scaled by ``scale`` and adapted (see the module docstring).

    Its torso is the body ``base``. ``visual``: the spec it will be attached to; the child
    copies its visual settings and physics step, so attaching raises no conflict (the problem
    sets the robot's step on the whole scene afterwards).
    """
    s = float(scale)
    spec = mujoco.MjSpec.from_file(quadruped_xml_path())
    for element in [*spec.sensors, *spec.cameras, *spec.lights]:
        spec.delete(element)
    for site in list(spec.sites):
        if site.name.startswith("rf_") or site.name in ("workspace", "torso_touch"):
            spec.delete(site)
    torso = spec.body("torso")
    torso.name = "base"
    for body in spec.bodies:
        if body.name != "world":
            body.pos = _scaled(body.pos, s)
    for element in [*spec.geoms, *spec.sites]:
        if element.parent.name == "world":
            continue
        element.size = _scaled(element.size, s)
        element.pos = _scaled(element.pos, s)
        if not np.isnan(element.fromto[0]):
            element.fromto = _scaled(element.fromto, s)
    for geom in spec.geoms:
        geom.contype, geom.conaffinity = 1, 0  # touches the scene, not itself
    for joint in spec.joints:
        if joint.type == mujoco.mjtJoint.mjJNT_HINGE:
            joint.damping = joint.damping * s ** 4.5
            joint.armature = joint.armature * s ** 5
    for actuator in spec.actuators:
        actuator.dyntype = mujoco.mjtDyn.mjDYN_NONE
        gain, bias = np.array(actuator.gainprm), np.array(actuator.biasprm)
        gain[0] *= s ** 4
        bias[1] *= s ** 4
        actuator.gainprm, actuator.biasprm = gain, bias
    if visual is not None:
        spec.visual.map.znear, spec.visual.map.zfar = visual.visual.map.znear, visual.visual.map.zfar
        spec.option.timestep = visual.option.timestep
    return spec


def _world_geoms_to_drop(spec) -> None:
    for geom in list(spec.geoms):
        if geom.parent.name == "world":
            spec.delete(geom)


@functools.lru_cache(maxsize=8)
def standing_pose(scale: float, timestep: float, stance_lift: float) -> tuple[float, tuple[float, ...]]:
    """``(torso height, joint positions)`` of the robot settled on flat ground holding its stance
    posture (1.5 s of physics from a drop): the known initial configuration."""
    floor = mujoco.MjSpec.from_string(
        f'<mujoco><option timestep="{timestep}" integrator="implicitfast"/><worldbody>'
        f'<geom name="floor" type="plane" size="5 5 1" contype="0" conaffinity="1"/></worldbody></mujoco>'
    )
    child = quadruped_spec(scale, visual=floor)
    _world_geoms_to_drop(child)
    floor.worldbody.add_frame().attach_body(child.body("base"), PREFIX, "")
    model = floor.compile()
    data = mujoco.MjData(model)
    data.qpos[2] = 0.6 * scale
    data.ctrl[:] = np.tile([0.0, stance_lift, 0.0], 4)
    for _ in range(round(1.5 / timestep)):
        mujoco.mj_step(model, data)
    return float(data.qpos[2]), tuple(float(v) for v in data.qpos[7:])


class QuadrupedRobot(Robot):
    """dm-control's quadruped with a scripted, velocity-feedback gait (see the module docstring).

    Args:
        radius, camera_height, sensor_height, camera_fovy: as :class:`~torchrl_voila.envs.mujoco.robots.Robot`;
            the body is scaled to ``radius``.
        gait: ``"walk"`` (one leg swings at a time) or ``"trot"`` (diagonal pairs); :data:`GAITS`.
        gait_period: one gait cycle (s); a decision must be a whole number of them.
        stance_lift, swing_lift: the ``lift`` servo's stance target and how far a swing
            lowers it (dm-control's ``lift``: positive pushes the toe down). The default
            stance crouches more as the body shrinks: 0.3 from scale 0.43 up (LeggedNavigation),
            0.1 at 0.27 and below (TargetFinding), linear between; a taller stance tipped the
            walking robot over (32 % of TargetFinding's at 0.3).
        reach_gain: ``extend`` servo offset per rad of forward amplitude, times the sweep, that
            straightens the toes' stroke (0: the pure hip-yaw sweep).
        forward_gain, turn_gain: feed-forward yaw amplitudes (rad) per m/s of forward speed
            (at scale 1; it grows as ``1 / sqrt(scale)``) and per rad/s of yaw rate.
        feedback: integral gain of the half-period correction (fraction of the feed-forward gain).
        heading_feedback: fraction of the decision's heading error (against the commanded yaw
            rate's integral) steered back over the next half period.
        max_amplitude: bound on ``|a_forward|`` and ``|a_turn|`` (rad); larger sweeps stumble.

    Examples:
        >>> robot = QuadrupedRobot(radius=0.4, camera_height=0.6, sensor_height=0.4)
        >>> state = robot.initial_state(torch.zeros(2, 2), torch.zeros(2))
        >>> state["joint_position"].shape, robot.num_joints
        (torch.Size([2, 16]), 16)
    """

    name = "quadruped"
    num_joints = 16
    timestep = 0.005
    #: The oracle's settings for a walk that lands 0.1-0.3 m and up to 0.3 rad off its mean
    #: motion per decision (docs/problems.md): the measured motion table and its spread (8
    #: draws), three commands ahead (two see 0.6 m ahead at its pace), and a route that keeps
    #: twice the radius of clearance where there is room (the whole radius: 75 % of 20
    #: episodes of wall configuration 1 reached the goal, twice: 100 %).
    oracle_clearance = 2.0
    oracle_motion = "measured"
    oracle_horizon = 3
    oracle_samples = 8

    def __init__(self, radius: float, camera_height: float, sensor_height: float, camera_fovy: float = 90.0, *,
                 gait: str = "walk", gait_period: float = 0.25, stance_lift: float | None = None,
                 swing_lift: float = 1.0, reach_gain: float = 1.5, forward_gain: float = 0.25,
                 turn_gain: float = 0.075, feedback: float = 0.5, heading_feedback: float = 1.0,
                 max_amplitude: float = 0.3) -> None:
        super().__init__(radius, camera_height, sensor_height, camera_fovy)
        if gait not in GAITS:
            raise ValueError(f"unknown gait {gait!r}; expected one of {tuple(GAITS)}")
        for name, value in (("gait_period", gait_period), ("forward_gain", forward_gain),
                            ("turn_gain", turn_gain), ("max_amplitude", max_amplitude)):
            if not value > 0:
                raise ValueError(f"{name} must be positive, got {value}")
        for name, value in (("feedback", feedback), ("heading_feedback", heading_feedback)):
            if not value >= 0:
                raise ValueError(f"{name} must be non-negative, got {value}")
        self.scale = self.radius / NATURAL_RADIUS
        if stance_lift is None:
            stance_lift = float(np.interp(self.scale, [0.27, 0.43], [0.1, 0.3]))
        self.gait = gait
        self.phase_offset, self.duty_factor = np.array(GAITS[gait][0]), GAITS[gait][1]
        self.reach_gain = float(reach_gain)
        self.gait_period = float(gait_period)
        self.stance_lift, self.swing_lift = float(stance_lift), float(swing_lift)
        self.forward_gain = float(forward_gain) / math.sqrt(self.scale)
        self.turn_gain = float(turn_gain)
        self.feedback = float(feedback)
        self.heading_feedback = float(heading_feedback)
        self.max_amplitude = float(max_amplitude)
        self.half_steps = self.steps_per_half_period()
        height, joints = standing_pose(self.scale, self.timestep, self.stance_lift)
        self.standing_height = height
        self.standing_joints = torch.tensor(joints, dtype=torch.float32)

    def steps_per_half_period(self) -> int:
        steps = round(0.5 * self.gait_period / self.timestep)
        if steps < 1 or not math.isclose(2 * steps * self.timestep, self.gait_period, rel_tol=1e-6):
            raise ValueError(f"gait_period {self.gait_period} s must be an even multiple of the physics step {self.timestep} s")
        return steps

    # ------------------------------------------------------------------ scene
    def attach(self, spec) -> None:
        child = quadruped_spec(self.scale, visual=spec)
        _world_geoms_to_drop(child)
        base = child.body("base")
        front = 0.3 * self.scale + 0.02  # just ahead of the torso ellipsoid
        base.add_camera(name="camera", pos=[front, 0.0, self.camera_height - self.standing_height],
                        fovy=self.camera_fovy, quat=_LOOK_AHEAD)
        base.add_site(name="lidar", pos=[0.0, 0.0, self.sensor_height - self.standing_height], size=[0.02, 0, 0])
        if self.camera_height - self.standing_height > 0.05:  # a mast holds the raised sensors
            top = max(self.camera_height, self.sensor_height) - self.standing_height
            base.add_geom(name="mast", type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.02, 0, 0],
                          fromto=[0, 0, 0, front - 0.02, 0, top], rgba=[0.2, 0.2, 0.25, 1],
                          contype=0, conaffinity=0, mass=0)
        spec.worldbody.add_frame().attach_body(base, PREFIX, "")

    # ------------------------------------------------------------------ state
    def initial_state(self, xy, yaw):
        n, device = xy.shape[0], xy.device
        zeros = torch.zeros(n, 3, device=device)
        position = torch.cat([xy, torch.full((n, 1), self.standing_height, device=device)], -1)
        return {
            "position": position,
            "orientation": yaw_to_6d(yaw),
            "linear_velocity": zeros,
            "angular_velocity": zeros.clone(),
            "joint_position": self.standing_joints.to(device).expand(n, -1).clone(),
            "joint_velocity": torch.zeros(n, self.num_joints, device=device),
        }

    def to_physics(self, state):
        quaternion = rotation_to_quaternion(rotation_from_6d(state["orientation"].double()))
        qpos = torch.cat([state["position"].double(), quaternion, state["joint_position"].double()], -1)
        qvel = torch.cat([state["linear_velocity"], state["angular_velocity"], state["joint_velocity"]], -1).double()
        return qpos.cpu().numpy(), qvel.cpu().numpy()

    def from_physics(self, qpos, qvel, device):
        qpos = torch.as_tensor(qpos, dtype=torch.float64)
        qvel = torch.as_tensor(qvel, dtype=torch.float32, device=device)
        rotation = quaternion_to_rotation(torch.nn.functional.normalize(qpos[:, 3:7], dim=-1))
        return {
            "position": qpos[:, :3].float().to(device),
            "orientation": rotation_to_6d(rotation).float().to(device),
            "linear_velocity": qvel[:, :3],
            "angular_velocity": qvel[:, 3:6],
            "joint_position": qpos[:, 7:].float().to(device),
            "joint_velocity": qvel[:, 6:],
        }

    # ------------------------------------------------------------------ control
    def gait_controls(self, a_forward: np.ndarray, a_turn: np.ndarray, start: float, steps: int) -> np.ndarray:
        """Servo targets ``[N, steps, 12]`` of the gait from gait time ``start`` (s), for
        amplitudes ``a_forward``, ``a_turn`` ``[N]`` held over the steps."""
        amplitude = -a_forward[:, None] * _FORWARD_SIGN + a_turn[:, None]  # [N, 4]
        t = start + self.timestep * np.arange(steps)
        phase = (t[:, None] / self.gait_period + self.phase_offset) % 1.0  # [S, 4]
        duty = self.duty_factor
        stance = phase < duty
        progress = np.where(stance, phase / duty, (phase - duty) / (1.0 - duty))
        sweep = np.where(stance, 1.0 - 2.0 * progress, -np.cos(math.pi * progress))  # +1 -> -1 -> +1
        yaw = amplitude[:, None, :] * sweep[None]  # [N, S, 4]
        lift = np.broadcast_to(self.stance_lift - self.swing_lift * np.where(stance, 0.0, np.sin(math.pi * progress)), yaw.shape)
        extend = (self.reach_gain * a_forward[:, None] * _REACH_SIGN)[:, None, :] * sweep[None]
        controls = np.stack([yaw, lift, extend], -1).reshape(yaw.shape[0], steps, 12)
        return np.clip(controls, _CTRL_LOW, _CTRL_HIGH)

    def execute(self, sim: BatchSimulator, qpos, qvel, command, decision_time, mocap_pos):
        steps = self.steps_per_decision(decision_time)
        halves, rest = divmod(steps, self.half_steps)
        if rest or halves % 2:
            raise ValueError(
                f"decision_time {decision_time} s must be a whole number of the quadruped's gait periods "
                f"({self.gait_period} s)"
            )
        v_cmd, w_cmd = command[:, 0], command[:, 2]
        a_forward, a_turn = self.forward_gain * v_cmd, self.turn_gain * w_cmd
        dt = self.half_steps * self.timestep
        limit = self.max_amplitude
        start_yaw, heading_error = _heading(qpos), np.zeros_like(w_cmd)
        for half in range(halves):
            before_xy, before_yaw = qpos[:, :2].copy(), _heading(qpos)
            # The heading term steers back (a fraction of) the heading the decision has lost so far.
            turn = a_turn + self.turn_gain * self.heading_feedback * heading_error / dt
            controls = self.gait_controls(np.clip(a_forward, -limit, limit), np.clip(turn, -limit, limit),
                                          half * dt, self.half_steps)
            qpos, qvel = sim.rollout(qpos, qvel, controls, nstep=self.half_steps, mocap_pos=mocap_pos)
            # Body-frame forward speed and yaw rate over the half period (a stance of one pair).
            delta = qpos[:, :2] - before_xy
            forward = (np.cos(before_yaw) * delta[:, 0] + np.sin(before_yaw) * delta[:, 1]) / dt
            rate = _wrap(_heading(qpos) - before_yaw) / dt
            a_forward = a_forward + self.feedback * self.forward_gain * (v_cmd - forward)
            a_turn = a_turn + self.feedback * self.turn_gain * (w_cmd - rate)
            heading_error = _wrap(start_yaw + w_cmd * (half + 1) * dt - _heading(qpos))
        return qpos, qvel


def _heading(qpos: np.ndarray) -> np.ndarray:
    """Yaw of the torso's forward axis, from the free joint's quaternion ``qpos[:, 3:7]``."""
    w, x, y, z = qpos[:, 3], qpos[:, 4], qpos[:, 5], qpos[:, 6]
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _wrap(angle: np.ndarray) -> np.ndarray:
    return (angle + np.pi) % (2 * np.pi) - np.pi
