"""Per-command motion tables: where one decision of a command takes a robot, in its body frame.

A scripted policy that looks ahead (the oracle, :mod:`~torchrl_voila.envs.mujoco.oracle`)
needs a prediction of each command's decision. The commands' ideal arcs
(:meth:`~torchrl_voila.envs.mujoco.commands.CommandSet.unicycle`) are exact for the base
robot up to its actuation noise, but the quadruped's walk reaches about 0.6 of ``forward``'s
speed, drifts to the left and starts slowly after a turn. A :class:`MotionTable` holds, for
every pair (previous command, command), the mean body-frame displacement ``(forward,
lateral)`` (m) and heading change (rad) of one decision, and for every command its motion
from rest (:data:`REST`, the episode's first decision); the pairs matter because a walking
robot carries the previous decision's motion into the next one (the quadruped's ``forward``
covers 0.36 m after a ``forward`` but 0.15 m after a ``turn_left`` in LeggedNavigation, and
its ``turn_right`` 0.2 m forward after an ``arc_right``).

* :meth:`MotionTable.ideal`: the commands' exact arcs, the same for every previous command.
* :meth:`MotionTable.measure`: simulated with the problem's own model, from its
  ``open_ground`` (a place no decision pair reaches an obstacle from): ``rollouts`` robots per
  pair start at rest, take the previous command, then the command; the second decision's
  motion is averaged (the first gives the row of :data:`REST`). Deterministic (its own
  seeded generator).

:meth:`MotionTable.predict` moves poses by a table entry; with no previous command known
(``-1``) it uses the mean over the six previous commands.
"""
from __future__ import annotations

import math

import torch
from tensordict import TensorDict

from torchrl_voila.envs.mujoco.commands import COMMAND_NAMES, CommandSet

__all__ = ["MotionTable", "body_motion", "REST", "UNKNOWN"]

#: The "previous command" of a robot at rest (the table's last row); :data:`UNKNOWN`: not known.
REST, UNKNOWN = len(COMMAND_NAMES), -1


def _wrap(angle: torch.Tensor) -> torch.Tensor:
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi


def body_motion(xy0: torch.Tensor, yaw0: torch.Tensor, xy1: torch.Tensor, yaw1: torch.Tensor) -> torch.Tensor:
    """``float[N, 3]``: ``(forward, lateral, heading change)`` from pose 0 to pose 1, in pose 0's frame.

    Examples:
        >>> body_motion(torch.zeros(1, 2), torch.tensor([math.pi / 2]), torch.tensor([[0.0, 1.0]]), torch.tensor([0.0]))
        tensor([[ 1.0000,  0.0000, -1.5708]])
    """
    delta = xy1 - xy0
    cos, sin = yaw0.cos(), yaw0.sin()
    forward = cos * delta[..., 0] + sin * delta[..., 1]
    lateral = -sin * delta[..., 0] + cos * delta[..., 1]
    return torch.stack([forward, lateral, _wrap(yaw1 - yaw0)], -1)


class MotionTable:
    """Mean body-frame motion of one decision per (previous command, command).

    Args:
        table: ``float[7, 6, 3]``, ``table[previous, command] = (forward m, lateral m, heading
            change rad)``; ``previous`` is a command or :data:`REST`.
        spread: ``float[6, 3]``, the standard deviation of each command's motion about its
            table entry (default 0: a deterministic robot).

    Examples:
        >>> table = MotionTable.ideal(CommandSet(1.0, 1.0, 0.5))
        >>> table.table.shape
        torch.Size([7, 6, 3])
        >>> xy, yaw = table.predict(torch.zeros(1, 2), torch.zeros(1), torch.tensor([0]))
        >>> xy, yaw
        (tensor([[0.5000, 0.0000]]), tensor([0.]))
    """

    def __init__(self, table: torch.Tensor, spread: torch.Tensor | None = None) -> None:
        num = len(COMMAND_NAMES)
        table = torch.as_tensor(table, dtype=torch.float32)
        spread = torch.zeros(num, 3) if spread is None else torch.as_tensor(spread, dtype=torch.float32)
        if spread.shape != (num, 3) or not (spread >= 0).all():
            raise ValueError(f"a motion table's spread has shape ({num}, 3) and no negative entry, got {tuple(spread.shape)}")
        if table.shape != (num + 1, num, 3):
            raise ValueError(f"a motion table has shape ({num + 1}, {num}, 3) (previous command or rest, command, "
                             f"motion), got {tuple(table.shape)}")
        if not torch.isfinite(table).all():
            raise ValueError("a motion table must be finite")
        self.table, self.spread = table, spread
        #: ``float[6, 3]``: the mean over the previous command, for a pose whose previous command is unknown.
        self.marginal = table[:num].mean(0)

    @classmethod
    def ideal(cls, commands: CommandSet) -> "MotionTable":
        """The commands' exact arcs (:meth:`CommandSet.unicycle`), whatever came before."""
        num = len(COMMAND_NAMES)
        xy, yaw = commands.unicycle(torch.zeros(num, 2), torch.zeros(num), torch.arange(num))
        motion = torch.cat([xy, yaw.unsqueeze(-1)], -1)
        return cls(motion.expand(num + 1, num, 3).clone())

    @classmethod
    def measure(cls, model, rollouts: int = 4, seed: int = 0) -> "MotionTable":
        """Simulate every (previous command, command) pair ``rollouts`` times with ``model``
        (a :class:`~torchrl_voila.envs.mujoco.problem.RobotProblem`; see the module docstring).

        Costs ``2 * 36 * rollouts`` robot decisions in two batched ``model.step`` calls (about
        1.5 CPU s for the quadruped in LeggedNavigation at ``rollouts=4``).
        """
        if int(rollouts) < 1:
            raise ValueError(f"rollouts must be >= 1, got {rollouts}")
        num, rollouts = len(COMMAND_NAMES), int(rollouts)
        n = num * num * rollouts
        generator = torch.Generator(device=model.device).manual_seed(int(seed))
        state = model.initial_belief(n, generator=generator)["state"]
        xy = torch.tensor(model.open_ground, dtype=torch.float32, device=model.device).expand(n, 2)
        for key, value in model.robot.initial_state(xy, torch.zeros(n, device=model.device)).items():
            state.set(key, value)
        pairs = torch.arange(num * num, device=model.device).repeat_interleave(rollouts)
        previous, command = pairs // num, pairs % num
        middle = model.step(TensorDict({"state": state, "action": previous}, batch_size=[n]),
                            generator=generator)["next", "state"]
        end = model.step(TensorDict({"state": middle, "action": command}, batch_size=[n]),
                         generator=generator)["next", "state"]
        start = body_motion(*model.robot_xy_yaw(state), *model.robot_xy_yaw(middle)).reshape(num, num * rollouts, 3)
        motion = body_motion(*model.robot_xy_yaw(middle), *model.robot_xy_yaw(end)).reshape(num, num, rollouts, 3)
        mean = motion.mean(2)
        # Each command's spread, pooled over the previous commands (4 rollouts alone say little).
        residual = (motion - mean.unsqueeze(2)).transpose(0, 1).reshape(num, -1, 3)
        spread = (residual.square().sum(1) / max(residual.shape[1] - num, 1)).sqrt()
        return cls(torch.cat([mean, start.mean(1).unsqueeze(0)]).cpu(), spread.cpu())

    def predict(self, xy: torch.Tensor, yaw: torch.Tensor, action: torch.Tensor,
                previous: torch.Tensor | None = None, noise: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Poses after one decision of ``action`` (``xy`` ``[N, 2]``, ``yaw``, ``action``
        ``[N]``); ``previous`` ``[N]`` the command before it, :data:`REST` or :data:`UNKNOWN`
        (``None``: all unknown); ``noise`` ``[N, 3]``: standard normal draws scaled by the
        spread and added to the motion (a sampled outcome instead of the mean)."""
        marginal = self.marginal.to(xy.device)[action]
        if previous is None:
            motion = marginal
        else:
            known = (previous != UNKNOWN).unsqueeze(-1)
            motion = torch.where(known, self.table.to(xy.device)[previous.clamp(min=0), action], marginal)
        if noise is not None:
            motion = motion + noise * self.spread.to(xy.device)[action]
        cos, sin = yaw.cos(), yaw.sin()
        dx = cos * motion[:, 0] - sin * motion[:, 1]
        dy = sin * motion[:, 0] + cos * motion[:, 1]
        return xy + torch.stack([dx, dy], -1), yaw + motion[:, 2]
