"""The robots' onboard sensors: an RGB camera and a planar lidar, for a batch of states.

MuJoCo renders and casts rays for one pose at a time, so both loop over the rows of a batch
(posed by :meth:`~torchrl_voila.envs.mujoco.simulator.BatchSimulator.posed`); the physics
steps before them are batched. Robot geoms are in geom group 3, which neither the camera
(groups 0-2 drawn) nor the rays (groups 0-2 hit) see, so a sensor never sees its own body.
"""
from __future__ import annotations

import math
import os
import sys

import numpy as np
import torch

from torchrl_voila.envs.mujoco.simulator import BatchSimulator, mujoco

__all__ = ["Camera", "Lidar", "ROBOT_GEOM_GROUP"]

#: Geom group of every robot geom (hidden from both sensors).
ROBOT_GEOM_GROUP = 3
_SCENE_GROUPS = np.array([1, 1, 1, 0, 0, 0], dtype=np.uint8)


def _use_egl_without_display() -> None:
    """Render through EGL on a Linux machine without a display, even when MuJoCo was imported
    (by ``import torchrl``) before ``MUJOCO_GL=egl`` was set and so picked GLFW, which needs one.

    MuJoCo's ``Renderer`` reads the context class from ``gl_context.GLContext`` when it is
    built, so swapping that attribute is enough; nothing changes where a display exists or
    the user chose a platform.
    """
    if not sys.platform.startswith("linux") or os.environ.get("DISPLAY"):
        return
    from mujoco.rendering.classic import gl_context

    current = getattr(gl_context, "GLContext", None)
    if current is not None and current.__module__.startswith("mujoco.glfw"):
        from mujoco.egl import GLContext

        gl_context.GLContext = GLContext


class Camera:
    """An onboard RGB camera rendering ``uint8[3, height, width]`` frames.

    The ``mujoco.Renderer`` (an EGL context) is made on the first render, in the process that
    renders, and dropped on pickling: collector workers each make their own.
    """

    def __init__(self, camera_id: int, height: int = 32, width: int = 32) -> None:
        self.camera_id = int(camera_id)
        self.height, self.width = int(height), int(width)
        self._renderer = None

    def __getstate__(self):
        return {**self.__dict__, "_renderer": None}

    def _get_renderer(self, model):
        if self._renderer is None:
            _use_egl_without_display()
            self._renderer = mujoco.Renderer(model, self.height, self.width)
        return self._renderer

    def render(self, sim: BatchSimulator, qpos: np.ndarray, mocap_pos: np.ndarray | None = None) -> torch.Tensor:
        """Frames ``uint8[N, 3, height, width]`` of the rows' poses."""
        renderer = self._get_renderer(sim.model)
        frames = np.empty((qpos.shape[0], self.height, self.width, 3), dtype=np.uint8)
        for row, data in enumerate(sim.posed(qpos, mocap_pos)):
            renderer.update_scene(data, camera=self.camera_id)
            renderer.render(out=frames[row])
        return torch.from_numpy(frames).permute(0, 3, 1, 2).contiguous()

    def render_view(self, sim: BatchSimulator, data, camera) -> np.ndarray:
        """One frame ``uint8[H, W, 3]`` of ``data`` from any camera (a name, id or ``MjvCamera``)."""
        renderer = self._get_renderer(sim.model)
        renderer.update_scene(data, camera=camera)
        return renderer.render()


class Lidar:
    """A planar ring of ``num_rays`` ranges from a site, counter-clockwise from the heading.

    Ranges are clipped at ``max_range`` (a ray that hits nothing reads ``max_range``).
    """

    def __init__(self, site_id: int, num_rays: int = 36, max_range: float = 6.0) -> None:
        self.site_id = int(site_id)
        self.num_rays = int(num_rays)
        self.max_range = float(max_range)
        angles = 2.0 * math.pi * np.arange(self.num_rays) / self.num_rays
        #: Ray directions in the site's frame, ``[num_rays, 3]``.
        self.local_directions = np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], -1)

    def ranges(self, sim: BatchSimulator, qpos: np.ndarray, mocap_pos: np.ndarray | None = None) -> torch.Tensor:
        """Noise-free ranges ``float32[N, num_rays]`` of the rows' poses."""
        model = sim.model
        out = np.empty((qpos.shape[0], self.num_rays))
        geomid = np.empty(self.num_rays, dtype=np.int32)
        for row, data in enumerate(sim.posed(qpos, mocap_pos)):
            origin = data.site_xpos[self.site_id].copy()
            # Keep the rays horizontal even when the body pitches or rolls (a levelled lidar).
            heading = data.site_xmat[self.site_id].reshape(3, 3)[:, 0]
            yaw = math.atan2(heading[1], heading[0])
            c, s = math.cos(yaw), math.sin(yaw)
            d = self.local_directions
            world = np.stack([c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1], d[:, 2]], -1)
            mujoco.mj_multiRay(model, data, origin, world.reshape(-1), _SCENE_GROUPS, 1, -1,
                               geomid, out[row], None, self.num_rays, self.max_range)
        out[(out < 0) | (out > self.max_range)] = self.max_range
        return torch.from_numpy(out).float()
