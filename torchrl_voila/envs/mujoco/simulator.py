"""Batched MuJoCo physics for the robot problems: one model, many states.

:class:`BatchSimulator` steps ``N`` independent copies of one ``MjModel`` from ``N`` states
with :func:`mujoco.rollout` (a C thread pool over a few ``MjData``, no Python loop over the
rows). The parts of a scene that differ between states (the walls of a LeggedNavigation
configuration, the boxes and target of TargetFinding) are mocap bodies, so one model serves
every state: their positions travel in rollout's control vectors (``control_spec`` with
``mjSTATE_MOCAP_POS``), row by row.

:meth:`BatchSimulator.posed` puts one ``MjData`` in each row's configuration in turn (a loop,
for the per-row work that MuJoCo only offers one pose at a time: rendering, ray casts).
"""
from __future__ import annotations

import os
from typing import Iterator

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from mujoco import rollout as mj_rollout  # noqa: E402

__all__ = ["BatchSimulator"]

_FULL = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)
_CONTROL = int(mujoco.mjtState.mjSTATE_CTRL) | int(mujoco.mjtState.mjSTATE_MOCAP_POS)


def _state_offsets(model: mujoco.MjModel, spec: int) -> dict[int, slice]:
    """Where each component of an ``mjtState`` spec lies in its vector (components in bit order)."""
    offsets, start = {}, 0
    for bit in range(int(mujoco.mjtState.mjNSTATE)):
        flag = 1 << bit
        if spec & flag:
            size = mujoco.mj_stateSize(model, flag)
            offsets[flag] = slice(start, start + size)
            start += size
    return offsets


class BatchSimulator:
    """Steps a batch of states of one MuJoCo model.

    Args:
        model: the compiled scene.
        num_threads: rollout threads (default: up to 2, the CPU count permitting; 0 runs on
            the calling thread).

    Examples:
        >>> model = mujoco.MjModel.from_xml_string(
        ...     '<mujoco><option gravity="0 0 0"/><worldbody><body><joint name="x" type="slide" axis="1 0 0"/>'
        ...     '<geom size=".1"/></body></worldbody><actuator><velocity joint="x" kv="100"/></actuator></mujoco>')
        >>> sim = BatchSimulator(model, num_threads=0)
        >>> qpos, qvel = sim.rollout(np.zeros((2, 1)), np.zeros((2, 1)), np.array([[1.0], [-1.0]]), nstep=500)
        >>> np.round(qvel, 2)
        array([[ 1.],
               [-1.]])
    """

    def __init__(self, model: mujoco.MjModel, num_threads: int | None = None) -> None:
        self.model = model
        if num_threads is None:
            num_threads = min(2, os.cpu_count() or 1)
        self.num_threads = int(num_threads)
        self._datas = [mujoco.MjData(model) for _ in range(max(1, self.num_threads))]
        self._pool: mj_rollout.Rollout | None = None
        self._offsets = _state_offsets(model, _FULL)
        self.state_size = mujoco.mj_stateSize(model, _FULL)

    @property
    def data(self) -> mujoco.MjData:
        """A scratch ``MjData`` (the first of the pool), for single poses."""
        return self._datas[0]

    def _rollout_pool(self) -> mj_rollout.Rollout:
        # Started lazily, in the process that steps: a model built before a fork (collector
        # workers) must not carry a thread pool across it.
        if self._pool is None:
            self._pool = mj_rollout.Rollout(nthread=self.num_threads)
        return self._pool

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_pool"] = None
        state["_datas"] = None
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._datas = [mujoco.MjData(self.model) for _ in range(max(1, self.num_threads))]

    def pack(self, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        """Full-physics state vectors ``[N, state_size]`` at time 0 with zero actuator state."""
        states = np.zeros((qpos.shape[0], self.state_size))
        states[:, self._offsets[int(mujoco.mjtState.mjSTATE_QPOS)]] = qpos
        states[:, self._offsets[int(mujoco.mjtState.mjSTATE_QVEL)]] = qvel
        return states

    def unpack(self, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(qpos, qvel)`` of full-physics state vectors ``[..., state_size]``."""
        return (
            states[..., self._offsets[int(mujoco.mjtState.mjSTATE_QPOS)]],
            states[..., self._offsets[int(mujoco.mjtState.mjSTATE_QVEL)]],
        )

    def rollout(
        self,
        qpos: np.ndarray,
        qvel: np.ndarray,
        ctrl: np.ndarray,
        *,
        nstep: int,
        mocap_pos: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Run ``nstep`` physics steps from every row and return the final ``(qpos, qvel)``.

        Args:
            qpos, qvel: ``[N, nq]``, ``[N, nv]``.
            ctrl: ``[N, nu]`` held for all steps, or ``[N, nstep, nu]`` per step.
            nstep: physics steps.
            mocap_pos: ``[N, nmocap, 3]`` per-row mocap body positions (default: the model's).
        """
        n, model = qpos.shape[0], self.model
        if ctrl.ndim == 2:
            ctrl = ctrl[:, None, :]
        if mocap_pos is None:
            mocap_pos = np.broadcast_to(model.body_pos[model.body_mocapid >= 0][None], (n, model.nmocap, 3))
        mocap = np.broadcast_to(mocap_pos.reshape(n, 1, -1), (n, ctrl.shape[1], model.nmocap * 3))
        control = np.ascontiguousarray(np.concatenate([ctrl, mocap], axis=-1), dtype=np.float64)
        states, _ = self._rollout_pool().rollout(
            model, self._datas, self.pack(qpos, qvel), control, control_spec=_CONTROL, nstep=int(nstep)
        )
        return self.unpack(states[:, -1])

    def posed(self, qpos: np.ndarray, mocap_pos: np.ndarray | None = None) -> Iterator[mujoco.MjData]:
        """Yield the scratch ``MjData`` posed at each row in turn (kinematics, cameras and lights
        updated; no dynamics). ``qpos`` ``[N, nq]``, ``mocap_pos`` ``[N, nmocap, 3]``."""
        model, data = self.model, self.data
        for row in range(qpos.shape[0]):
            data.qpos[:] = qpos[row]
            if mocap_pos is not None:
                data.mocap_pos[:] = mocap_pos[row]
            mujoco.mj_kinematics(model, data)
            mujoco.mj_camlight(model, data)
            yield data
