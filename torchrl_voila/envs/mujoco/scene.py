"""Scene building blocks shared by the MuJoCo problems.

A scene is a floor, lights, and upright axis-aligned boxes (walls, obstacles, movable boxes):
static boxes belong to the world body, boxes whose place differs between states are mocap
bodies (see :mod:`~torchrl_voila.envs.mujoco.simulator`). The same :class:`Box` list gives the
MuJoCo geometry and the torch rectangles of the collision test, so the two cannot disagree.

Rendering settings: shadows off and no multisampling. Rendering is software (Mesa llvmpipe
behind EGL) on a CPU machine; the default shadow map and 4x multisampling make a 32x32 frame
several times slower for nothing a 32x32 frame can show.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch

from torchrl_voila.envs.mujoco.simulator import mujoco

__all__ = ["Box", "build_scene", "box_rectangles"]


@dataclass(frozen=True)
class Box:
    """An upright box standing on the ground.

    ``centre`` is its ground-plane centre (for a mocap box, its default place), ``half`` its
    half extents along x and y, ``height`` its full height.
    """

    name: str
    centre: tuple[float, float]
    half: tuple[float, float]
    height: float
    rgba: tuple[float, float, float, float] = (0.6, 0.6, 0.6, 1.0)

    def xml(self, mocap: bool = False) -> str:
        (x, y), (hx, hy), hz = self.centre, self.half, 0.5 * self.height
        rgba = " ".join(f"{c:g}" for c in self.rgba)
        # Scene geoms only receive contacts (conaffinity): two scene parts never touch.
        geom = f'<geom name="{self.name}" type="box" size="{hx:g} {hy:g} {hz:g}" rgba="{rgba}" contype="0" conaffinity="1"'
        if mocap:
            return f'<body name="{self.name}" mocap="true" pos="{x:g} {y:g} {hz:g}">{geom}/></body>'
        return f'{geom} pos="{x:g} {y:g} {hz:g}"/>'


def box_rectangles(boxes: Sequence[Box], device=None) -> torch.Tensor:
    """``float32[len(boxes), 4]`` rows ``(centre_x, centre_y, half_x, half_y)``."""
    rows = [(*box.centre, *box.half) for box in boxes]
    return torch.tensor(rows, dtype=torch.float32, device=device).reshape(-1, 4)


def build_scene(
    *,
    floor_centre: tuple[float, float],
    floor_half: tuple[float, float],
    static_boxes: Sequence[Box],
    mocap_boxes: Sequence[Box] = (),
    extra_worldbody: str = "",
    floor_rgb: tuple[tuple[float, float, float], tuple[float, float, float]] = ((0.42, 0.40, 0.35), (0.50, 0.48, 0.42)),
    checker_size: float = 1.0,
    timestep: float = 0.01,
) -> "mujoco.MjSpec":
    """The scene as an ``MjSpec`` (the robot is attached to it afterwards).

    The floor has a checker texture of ``checker_size`` squares, so a camera sees its own
    motion; ``extra_worldbody`` is raw XML added to the world body (decorations).
    """
    (cx, cy), (hx, hy) = floor_centre, floor_half
    (r1, g1, b1), (r2, g2, b2) = floor_rgb
    statics = "\n    ".join(box.xml() for box in static_boxes)
    mocaps = "\n    ".join(box.xml(mocap=True) for box in mocap_boxes)
    return mujoco.MjSpec.from_string(f"""
<mujoco model="scene">
  <option timestep="{timestep}" integrator="implicitfast"/>
  <visual>
    <quality shadowsize="0" offsamples="0" numslices="12" numstacks="6" numquads="1"/>
    <global offwidth="256" offheight="256"/>
    <headlight ambient=".35 .35 .35" diffuse=".5 .5 .5" specular="0 0 0"/>
    <map znear="0.02" zfar="60"/>
  </visual>
  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1=".55 .7 .9" rgb2=".9 .93 .97" width="16" height="16"/>
    <texture name="floor" type="2d" builtin="checker" width="64" height="64"
             rgb1="{r1} {g1} {b1}" rgb2="{r2} {g2} {b2}"/>
    <material name="floor" texture="floor" texrepeat="{hx / checker_size:g} {hy / checker_size:g}"/>
  </asset>
  <worldbody>
    <light directional="true" pos="0 0 10" dir="-.3 -.2 -1" castshadow="false" diffuse=".6 .6 .6"/>
    <geom name="floor" type="plane" pos="{cx:g} {cy:g} 0" size="{hx:g} {hy:g} {max(hx, hy):g}" material="floor"
          contype="0" conaffinity="1"/>
    {statics}
    {mocaps}
    {extra_worldbody}
  </worldbody>
</mujoco>""")
