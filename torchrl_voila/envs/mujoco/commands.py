"""The six discrete body-velocity commands of the robot problems (paper Sec. IV-A).

An action id picks a command ``(forward m/s, lateral m/s, yaw rate rad/s)`` in the robot's
body frame; the robot's controller tracks it for one decision (:class:`CommandSet`'s
``decision_time``). The problems scale the linear speeds to their world: a 20 m scene and
a 5 m room want different strides.
"""
from __future__ import annotations

import torch

__all__ = [
    "COMMAND_NAMES",
    "FORWARD",
    "SLOW_FORWARD",
    "TURN_LEFT",
    "TURN_RIGHT",
    "ARC_LEFT",
    "ARC_RIGHT",
    "CommandSet",
]

FORWARD, SLOW_FORWARD, TURN_LEFT, TURN_RIGHT, ARC_LEFT, ARC_RIGHT = range(6)
COMMAND_NAMES = ("forward", "slow_forward", "turn_left", "turn_right", "arc_left", "arc_right")


class CommandSet:
    """Body-velocity targets of the six commands.

    Args:
        forward_speed: speed of ``forward`` (m/s); ``slow_forward`` runs at half of it and
            the arcs at 0.7 of it.
        turn_rate: yaw rate of the turns in place (rad/s); the arcs turn at 0.6 of it.
        decision_time: how long one command is tracked (s).

    Examples:
        >>> commands = CommandSet(forward_speed=1.0, turn_rate=1.0, decision_time=0.5)
        >>> commands.velocities[ARC_LEFT]
        tensor([0.7000, 0.0000, 0.6000])
        >>> commands.velocities.shape
        torch.Size([6, 3])
    """

    def __init__(self, forward_speed: float, turn_rate: float, decision_time: float) -> None:
        for name, value in (("forward_speed", forward_speed), ("turn_rate", turn_rate), ("decision_time", decision_time)):
            if not value > 0:
                raise ValueError(f"{name} must be positive, got {value}")
        self.forward_speed = float(forward_speed)
        self.turn_rate = float(turn_rate)
        self.decision_time = float(decision_time)
        v, w = self.forward_speed, self.turn_rate
        self.velocities = torch.tensor(
            [
                [v, 0.0, 0.0],
                [0.5 * v, 0.0, 0.0],
                [0.0, 0.0, w],
                [0.0, 0.0, -w],
                [0.7 * v, 0.0, 0.6 * w],
                [0.7 * v, 0.0, -0.6 * w],
            ]
        )

    def __len__(self) -> int:
        return len(COMMAND_NAMES)

    def unicycle(self, xy: torch.Tensor, yaw: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Where ideal tracking of ``action`` for one decision takes a pose (exact arcs).

        A noise-free kinematic prediction, for scripted policies and tests; the problems step
        MuJoCo. ``xy`` ``[N, 2]``, ``yaw`` and ``action`` ``[N]``.

        Examples:
            >>> commands = CommandSet(1.0, 1.0, 0.5)
            >>> xy, yaw = commands.unicycle(torch.zeros(1, 2), torch.zeros(1), torch.tensor([FORWARD]))
            >>> xy, yaw
            (tensor([[0.5000, 0.0000]]), tensor([0.]))
        """
        velocity = self.velocities.to(xy.device)[action]
        speed, rate, t = velocity[:, 0], velocity[:, 2], self.decision_time
        new_yaw = yaw + rate * t
        straight = rate.abs() < 1e-9
        safe_rate = torch.where(straight, torch.ones_like(rate), rate)
        # Exact integration of a constant (speed, rate): a circular arc, or a segment.
        dx = torch.where(straight, speed * t * yaw.cos(), speed / safe_rate * (new_yaw.sin() - yaw.sin()))
        dy = torch.where(straight, speed * t * yaw.sin(), speed / safe_rate * (yaw.cos() - new_yaw.cos()))
        return xy + torch.stack([dx, dy], -1), new_yaw
