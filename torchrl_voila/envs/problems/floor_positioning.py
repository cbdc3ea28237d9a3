"""FloorPositioning (DualSMC / VTS; VOiLA paper Sec. IV-A): localise the floor, then walk to its goal.

benchmarks.md section 4b. A robot in the world ``[0, 2] x [0, 1]`` is on one of two floors split
by a middle wall at ``y = 0.5`` (bottom ``y < 0.5``, top ``y > 0.5``). It senses only its
distances to the nearest wall in the ``+x, +y, -x, -y`` directions, so the two floors look alike
except near the short vertical wall stubs, which stand at ``x = 0.4`` on the bottom floor and at
``x = 1.2`` on the top floor. The correct goal is at the right end of the bottom floor and at
the left end of the top floor; the other end of each floor holds a wrong goal.

Chosen values (all defaults; the ones in ``FloorPositioning.__init__`` are configurable):

* World ``[0, 2] x [0, 1]``; walls: the outer boundary, the middle wall ``y = 0.5`` (full
  width) and the stubs ``(x, y_from, y_to)`` = ``(0.4, 0.0, 0.1)``, ``(0.4, 0.4, 0.5)`` (bottom),
  ``(1.2, 0.5, 0.6)``, ``(1.2, 0.9, 1.0)`` (top) (``stubs``).
* Actions (9): ``EAST, NORTHEAST, NORTH, NORTHWEST, WEST, SOUTHWEST, SOUTH, SOUTHEAST`` (ids
  0-7, counter-clockwise from ``+x``) move ``step_size = 0.05`` along the direction (diagonals
  by ``0.05 / sqrt(2)`` on each axis); ``STAY`` (id 8) does not move.
* Transition: deterministic; a move whose segment crosses a wall, or ends on one (stub ends
  included), or leaves the world, is blocked and the robot stays where it was.
* Observation ``float32[4]``: ``[east, north, west, south]`` distances to the nearest wall
  (a wall's end points count; a robot touching a wall reads 0), each plus independent
  ``N(0, observation_noise^2)`` noise, ``observation_noise = 0.01`` (additive per reading, not
  scaled by distance). Positions outside the world are clamped into it before ray casting.
* Goals: discs of ``goal_radius = 0.1`` (closed). Bottom floor: correct ``(2.0, 0.25)``,
  wrong ``(0.0, 0.25)``; top floor: correct ``(0.0, 0.75)``, wrong ``(2.0, 0.75)``. A state's
  floor is ``y > 0.5``, and only its own floor's goals count.
* Rewards: ``+100`` entering the correct goal, ``-100`` the wrong goal (both terminal), ``-1``
  otherwise; discount ``0.99``; episodes of ``max_episode_steps = 200``.
* Initial belief: ``x ~ U[0.8, 1.2]``, ``y ~ U[0.1, 0.4]`` (bottom) or ``U[0.6, 0.9]`` (top),
  each floor with probability 0.5. That region avoids the stub rows, so the first
  observations cannot tell the floors apart: the robot must move to a floor edge
  (``y < 0.1`` bottom, ``y < 0.6`` top, or the upper edges) where the stubs shorten a reading.
* Particle filter rejuvenation: every particle moves by ``N(0, rejuvenation_noise^2)`` per axis
  (``0.01``), except where that would cross a wall or enter a goal (see ``_rejuvenate``).

Continuous observations: no ``observation_key`` (the planner uses progressive widening).
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded

from torchrl_voila.envs.model import POMDPModel
from torchrl_voila.envs.validation import check_discount, check_number

__all__ = [
    "FloorPositioning",
    "ACTION_NAMES",
    "DEFAULT_STUBS",
    "EAST",
    "NORTHEAST",
    "NORTH",
    "NORTHWEST",
    "WEST",
    "SOUTHWEST",
    "SOUTH",
    "SOUTHEAST",
    "STAY",
]

EAST, NORTHEAST, NORTH, NORTHWEST, WEST, SOUTHWEST, SOUTH, SOUTHEAST, STAY = range(9)
ACTION_NAMES = ("east", "northeast", "north", "northwest", "west", "southwest", "south", "southeast", "stay")
#: Unit displacement of each action, in action-id order.
_DIRECTIONS = (
    (1.0, 0.0),
    (math.sqrt(0.5), math.sqrt(0.5)),
    (0.0, 1.0),
    (-math.sqrt(0.5), math.sqrt(0.5)),
    (-1.0, 0.0),
    (-math.sqrt(0.5), -math.sqrt(0.5)),
    (0.0, -1.0),
    (math.sqrt(0.5), -math.sqrt(0.5)),
    (0.0, 0.0),
)

WORLD_WIDTH, WORLD_HEIGHT, MIDDLE_WALL_Y = 2.0, 1.0, 0.5
#: Vertical wall stubs ``(x, y_from, y_to)``; benchmarks.md section 4b.
DEFAULT_STUBS = ((0.4, 0.0, 0.1), (0.4, 0.4, 0.5), (1.2, 0.5, 0.6), (1.2, 0.9, 1.0))
#: Goal centres indexed by floor (0 bottom, 1 top).
_CORRECT_GOALS = ((2.0, 0.25), (0.0, 0.75))
_WRONG_GOALS = ((0.0, 0.25), (2.0, 0.75))
GOAL_REWARD, WRONG_GOAL_REWARD, STEP_REWARD = 100.0, -100.0, -1.0


def _crossed_walls(start: torch.Tensor, end: torch.Tensor, walls: torch.Tensor, axis: int) -> torch.Tensor:
    """Which walls each segment ``start -> end`` (``[N, 2]``) crosses or ends on: ``bool[N, W]``.

    ``walls[w] = (c, lo, hi)`` is the wall ``coordinate[axis] == c`` spanning
    ``coordinate[1 - axis]`` in ``[lo, hi]``. Sides are compared on the actual end point (not
    on a crossing parameter), so a blocked-move test can never leave a robot on a wall; a
    segment starting on a wall's line may leave it.
    """
    other = 1 - axis
    c, lo, hi = walls.unbind(-1)
    side_start = start[:, axis, None] - c
    side_end = end[:, axis, None] - c
    crosses = ((side_start > 0) & (side_end <= 0)) | ((side_start < 0) & (side_end >= 0))
    gap = torch.where(crosses, side_start - side_end, torch.ones_like(side_start))
    fraction = side_start / gap  # in (0, 1] where it crosses
    across = start[:, other, None] + fraction * (end[:, other, None] - start[:, other, None])
    return crosses & (across >= lo) & (across <= hi)


class FloorPositioning(POMDPModel):
    """The FloorPositioning problem (continuous state and observations).

    State: ``td["state", "position"]``, ``float32[2]`` = ``(x, y)``. Observation: ``float32[4]``.

    Args:
        step_size: length of a compass move.
        observation_noise: standard deviation of the Gaussian noise on each distance reading.
        goal_radius: radius of the goal discs.
        discount: discount factor.
        max_episode_steps: truncation length.
        stubs: vertical wall stubs ``(x, y_from, y_to)`` (default :data:`DEFAULT_STUBS`).
        initial_x_range, initial_y_range: the initial belief's uniform ranges (``y`` on the
            bottom floor; the top floor's range is shifted by ``+0.5``).
        rejuvenation_noise: standard deviation of the particle filter's jitter (see
            :meth:`rejuvenate`); ``0`` turns it off.

    Examples:
        >>> model = FloorPositioning(seed=0)
        >>> model.wall_distances(torch.tensor([[1.0, 0.25], [1.0, 0.75], [1.0, 0.05]]))
        tensor([[1.0000, 0.2500, 1.0000, 0.2500],
                [1.0000, 0.2500, 1.0000, 0.2500],
                [1.0000, 0.4500, 0.6000, 0.0500]])
        >>> td = model.initial_belief(1000)
        >>> td["action"] = torch.full((1000,), SOUTH)
        >>> out = model.step(td)
        >>> out["next", "observation"].shape, out["next", "reward"].unique()
        (torch.Size([1000, 4]), tensor([-1.]))
        >>> state = TensorDict({"position": torch.tensor([[1.88, 0.25]])}, batch_size=[1])
        >>> model.step(TensorDict({"state": state, "action": torch.tensor([EAST])}, [1]))["next", "reward"]
        tensor([100.])
    """

    #: Task-agnostic data start anywhere on either floor, away from the outer walls, not only
    #: where the task's initial belief puts the robot (x in [0.8, 1.2]): from there a random
    #: walk hardly reaches the stubs at x = 0.4, and the learned transition walks through
    #: them (docs/results.md, "Walls and the filter").
    exploration_kwargs = {"initial_x_range": (0.1, 1.9), "initial_y_range": (0.02, 0.48)}

    #: moves are exact (a blocked move stays put); only the readings are noisy
    deterministic_dynamics = True

    def __init__(
        self,
        step_size: float = 0.05,
        observation_noise: float = 0.01,
        goal_radius: float = 0.1,
        discount: float = 0.99,
        max_episode_steps: int = 200,
        *,
        stubs: Sequence[Sequence[float]] = DEFAULT_STUBS,
        initial_x_range: tuple[float, float] = (0.8, 1.2),
        initial_y_range: tuple[float, float] = (0.1, 0.4),
        rejuvenation_noise: float = 0.01,
        device="cpu",
        seed: int | None = 0,
    ) -> None:
        super().__init__(device=device, seed=seed)
        owner = "FloorPositioning"
        step_size = check_number(owner, "step_size", step_size, low=0, low_open=True)
        observation_noise = check_number(owner, "observation_noise", observation_noise, low=0, low_open=True)
        goal_radius = check_number(owner, "goal_radius", goal_radius, low=0, low_open=True)
        discount = check_discount(owner, discount)
        max_episode_steps = check_number(owner, "max_episode_steps", max_episode_steps, low=1, integer=True)
        rejuvenation_noise = check_number(owner, "rejuvenation_noise", rejuvenation_noise, low=0)
        stubs = [tuple(float(v) for v in stub) for stub in stubs]
        for stub in stubs:
            if len(stub) != 3 or not (0.0 < stub[0] < WORLD_WIDTH and 0.0 <= stub[1] < stub[2] <= WORLD_HEIGHT):
                raise ValueError(
                    f"each stub must be (x, y_from, y_to) with 0 < x < {WORLD_WIDTH} and "
                    f"0 <= y_from < y_to <= {WORLD_HEIGHT}; got {stub}"
                )
        (x_lo, x_hi), (y_lo, y_hi) = initial_x_range, initial_y_range
        if not (0.0 <= x_lo <= x_hi <= WORLD_WIDTH and 0.0 <= y_lo <= y_hi <= MIDDLE_WALL_Y):
            raise ValueError(
                f"initial ranges must lie inside the bottom floor; got x {initial_x_range}, y {initial_y_range}"
            )
        self.step_size = float(step_size)
        self.observation_noise = float(observation_noise)
        self.goal_radius = float(goal_radius)
        self.discount = float(discount)
        self.max_episode_steps = int(max_episode_steps)
        self.rejuvenation_noise = float(rejuvenation_noise)
        self.stubs = tuple(stubs)
        self.initial_x_range = (float(x_lo), float(x_hi))
        self.initial_y_range = (float(y_lo), float(y_hi))

        dev, f32 = self.device, torch.float32
        self.state_spec = Composite(
            position=Bounded(
                low=torch.zeros(2), high=torch.tensor([WORLD_WIDTH, WORLD_HEIGHT]), shape=(2,), dtype=f32, device=dev
            ),
            device=dev,
        )
        self.action_spec = Categorical(len(ACTION_NAMES), shape=(), device=dev)
        self.observation_spec = Unbounded(shape=(4,), dtype=f32, device=dev)

        self.action_deltas = torch.tensor(_DIRECTIONS, dtype=f32, device=dev) * self.step_size
        self.stub_walls = torch.tensor(stubs, dtype=f32, device=dev).reshape(-1, 3)
        outer_vertical = torch.tensor([[0.0, 0.0, WORLD_HEIGHT], [WORLD_WIDTH, 0.0, WORLD_HEIGHT]], dtype=f32, device=dev)
        # Lines x = c over y in [lo, hi], and y = c over x in [lo, hi].
        self.vertical_walls = torch.cat([outer_vertical, self.stub_walls])
        self.horizontal_walls = torch.tensor(
            [[c, 0.0, WORLD_WIDTH] for c in (0.0, MIDDLE_WALL_Y, WORLD_HEIGHT)], dtype=f32, device=dev
        )
        self.world_high = torch.tensor([WORLD_WIDTH, WORLD_HEIGHT], dtype=f32, device=dev)
        self.correct_goals = torch.tensor(_CORRECT_GOALS, dtype=f32, device=dev)
        self.wrong_goals = torch.tensor(_WRONG_GOALS, dtype=f32, device=dev)
        # A stub end is free (a detour can pass around it) unless it touches a horizontal wall.
        free_ends = [
            (index, (x, y))
            for index, (x, y0, y1) in enumerate(stubs)
            for y in (y0, y1)
            if not any(math.isclose(y, c) for c in (0.0, MIDDLE_WALL_Y, WORLD_HEIGHT))
        ]
        self.free_stub_ends = torch.tensor([end for _, end in free_ends], dtype=f32, device=dev).reshape(-1, 2)
        self.free_end_stub = torch.tensor([index for index, _ in free_ends], dtype=torch.long, device=dev)
        self._log_normaliser = math.log(self.observation_noise) + 0.5 * math.log(2.0 * math.pi)

    # ------------------------------------------------------------------ geometry
    def wall_distances(self, position: torch.Tensor) -> torch.Tensor:
        """Noise-free readings ``[east, north, west, south]`` (``[..., 4]``) at ``position`` (``[..., 2]``)."""
        batch = position.shape[:-1]
        return self._wall_distances(position.reshape(-1, 2)).reshape(*batch, 4)

    def _wall_distances(self, position: torch.Tensor) -> torch.Tensor:
        position = torch.minimum(position.clamp(min=0.0), self.world_high)
        x, y = position[:, 0:1], position[:, 1:2]
        readings = []
        for along, across, walls in ((x, y, self.vertical_walls), (y, x, self.horizontal_walls)):
            c, lo, hi = walls.unbind(-1)
            gap = c - along  # [N, W]: signed distance along the ray's axis
            in_span = (across >= lo) & (across <= hi)
            forward = torch.where(in_span & (gap >= 0), gap, math.inf).amin(-1)
            backward = torch.where(in_span & (gap <= 0), -gap, math.inf).amin(-1)
            readings.append((forward, backward))
        (east, west), (north, south) = readings
        return torch.stack([east, north, west, south], dim=-1)

    def move_blocked(self, position: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Whether the move ``position -> target`` (``[N, 2]`` each) hits a wall or leaves the world."""
        hits_vertical = _crossed_walls(position, target, self.vertical_walls, axis=0).any(-1)
        hits_horizontal = _crossed_walls(position, target, self.horizontal_walls, axis=1).any(-1)
        outside = (target < 0).any(-1) | (target > self.world_high).any(-1)
        return hits_vertical | hits_horizontal | outside

    def floor_index(self, position: torch.Tensor) -> torch.Tensor:
        """``int64[...]``: 0 on the bottom floor (``y <= 0.5``), 1 on the top floor."""
        return (position[..., 1] > MIDDLE_WALL_Y).long()

    def _goal_membership(self, position: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        floor = self.floor_index(position)
        in_correct = (position - self.correct_goals[floor]).norm(dim=-1) <= self.goal_radius
        in_wrong = (position - self.wrong_goals[floor]).norm(dim=-1) <= self.goal_radius
        return in_correct, in_wrong

    # ------------------------------------------------------------------ model hooks
    def _initial_belief(self, n, task, generator):
        uniform = torch.rand(n, 2, generator=generator, device=self.device)
        top = torch.randint(2, (n,), generator=generator, device=self.device)
        (x_lo, x_hi), (y_lo, y_hi) = self.initial_x_range, self.initial_y_range
        x = x_lo + (x_hi - x_lo) * uniform[:, 0]
        y = y_lo + (y_hi - y_lo) * uniform[:, 1] + MIDDLE_WALL_Y * top
        return TensorDict({"position": torch.stack([x, y], -1)}, batch_size=[n], device=self.device)

    def reward_and_termination(self, state, action, next_state):
        """``+100`` / ``-100`` (terminal) on entering the correct / wrong goal of the floor, else ``-1``."""
        in_correct, in_wrong = self._goal_membership(next_state["position"])
        reward = torch.where(in_correct, GOAL_REWARD, torch.where(in_wrong, WRONG_GOAL_REWARD, STEP_REWARD))
        return reward.float(), in_correct | in_wrong

    def _step(self, state, action, generator):
        position = state["position"]
        n = position.shape[0]
        target = position + self.action_deltas[action]
        blocked = self.move_blocked(position, target)
        next_position = torch.where(blocked.unsqueeze(-1), position, target)
        next_state = TensorDict({"position": next_position}, batch_size=[n], device=self.device)
        reward, terminated = self.reward_and_termination(state, action, next_state)
        noise = torch.randn(n, 4, generator=generator, device=self.device) * self.observation_noise
        observation = self._wall_distances(next_position) + noise
        return TensorDict(
            {"state": next_state, "observation": observation, "reward": reward, "terminated": terminated},
            batch_size=[n],
            device=self.device,
        )

    def _observation_log_prob(self, next_state, action, observation):
        # Exact: four independent Gaussian readings around the noise-free distances.
        z = (observation - self._wall_distances(next_state["position"])) / self.observation_noise
        return (-0.5 * z.square() - self._log_normaliser).sum(-1)

    def _is_success(self, state):
        return self._goal_membership(state["position"])[0]

    def _rejuvenate(self, belief, action, observation, prior, generator):
        """Roughening: move every particle by ``N(0, rejuvenation_noise^2)`` per axis.

        The dynamics are deterministic, so without it resampling collapses the belief onto a
        few points that never move apart again; once none of them sits where the robot is,
        the sharp readings (noise 0.01) can only pick the least wrong point, which may be on
        the other floor. Measured with the exact model at 0.1 s/step over 100 episodes: 95 %
        success without jitter (four wrong goals; a loaded machine), 100 % with it. A jitter that would
        cross or touch a wall, leave the world or enter a goal (a terminal state the real
        episode has not reached) is not applied, so a particle never changes floor.
        """
        if self.rejuvenation_noise == 0.0:
            return belief
        position = belief["state", "position"]
        flat = position.reshape(-1, 2)
        noise = torch.randn(flat.shape, generator=generator, device=flat.device, dtype=flat.dtype)
        target = flat + noise * self.rejuvenation_noise
        in_correct, in_wrong = self._goal_membership(target)
        stay = self.move_blocked(flat, target) | in_correct | in_wrong
        moved = torch.where(stay.unsqueeze(-1), flat, target).reshape(position.shape)
        state = belief["state"].copy()
        state.set("position", moved)
        out = belief.copy()
        out.set("state", state)
        return out

    # ------------------------------------------------------------------ heuristics
    def path_length_to_goal(self, position: torch.Tensor) -> torch.Tensor:
        """Length of the walk from ``position`` (``[N, 2]``) to its floor's correct goal centre.

        The straight segment, or, where a stub blocks it, the shortest two-leg detour around a
        free end of a blocking stub (``inf`` if no blocking stub has a free end). Exact for the
        default geometry (a floor's stubs share one ``x``, so one detour suffices); with custom
        stubs where several block the same segment it is an optimistic estimate.
        """
        return self.path_length(position, self.correct_goals[self.floor_index(position)])

    def path_length(self, position: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Length of the walk ``position -> target`` (``[N, 2]`` each, on one floor), around a
        free end of a blocking stub where one blocks the straight segment (see
        :meth:`path_length_to_goal`)."""
        direct = (target - position).norm(dim=-1)
        if self.stub_walls.shape[0] == 0:
            return direct
        blocking = _crossed_walls(position, target, self.stub_walls, axis=0)  # [N, S]
        ends = self.free_stub_ends  # [E, 2]
        if ends.shape[0] == 0:  # no stub can be walked around
            return torch.where(blocking.any(-1), math.inf, direct)
        legs = (ends - position[:, None]).norm(dim=-1) + (target[:, None] - ends).norm(dim=-1)  # [N, E]
        # inf where no blocking stub has a free end
        detour = torch.where(blocking[:, self.free_end_stub], legs, math.inf).amin(-1)
        return torch.where(blocking.any(-1), detour, direct)

    def _walk_value(self, length: torch.Tensor, goal_reward: torch.Tensor | float) -> torch.Tensor:
        # A walk of `length` at full step length into a goal disc paying `goal_reward`:
        # k = ceil((length - radius) / step) steps, k - 1 pay -1, the k-th pays the goal, so
        # V = -(1 - g^(k-1)) / (1 - g) + R g^(k-1).
        steps = torch.ceil((length - self.goal_radius).clamp(min=0.0) / self.step_size).clamp(min=1.0)
        g = self.discount
        paying = steps - 1.0
        if g < 1.0:
            discount_at_goal = torch.pow(g, paying)
            return STEP_REWARD * (1.0 - discount_at_goal) / (1.0 - g) + goal_reward * discount_at_goal
        return STEP_REWARD * paying + goal_reward

    def _leaf_value(self, state, depth, generator):
        # The particle's position, hence its floor, is known: value of walking straight (around
        # a stub if one is in the way) to that floor's correct goal at full step length, an
        # optimistic estimate. Goal (terminal) states: 0. Ignores depth and the episode's
        # truncation.
        position = state["position"]
        value = self._walk_value(self.path_length_to_goal(position), GOAL_REWARD)
        in_correct, in_wrong = self._goal_membership(position)
        return torch.where(in_correct | in_wrong, 0.0, value).float()

    #: Two commitment options (VOPP's ``belief_leaf``): walk to the east end of the floor, or to
    #: the west end, without further information.
    num_leaf_options = 2

    def _leaf_option_values(self, state):
        """``[N, 2]``: the value of walking to the east end's goal of the state's floor (``+100``
        on the bottom floor, ``-100`` on the top), and to the west end's (``-100`` / ``+100``),
        as in :meth:`_leaf_value` (around a stub where one is in the way). Goal states: 0.

        On a belief split between the floors the best option's mean is low (a gamble on the
        floor), where the full-information leaf is high: so a search on it values the moves
        that tell the floors apart.
        """
        position = state["position"]
        floor = self.floor_index(position)
        bottom = floor == 0
        # Goals at the east end (x = 2) and the west end (x = 0) of each floor.
        east = torch.where(bottom.unsqueeze(-1), self.correct_goals[0], self.wrong_goals[1])
        west = torch.where(bottom.unsqueeze(-1), self.wrong_goals[0], self.correct_goals[1])
        sign = torch.where(bottom, 1.0, -1.0)
        values = torch.stack([
            self._walk_value(self.path_length(position, east), GOAL_REWARD * sign),
            self._walk_value(self.path_length(position, west), -GOAL_REWARD * sign),
        ], dim=-1)
        in_correct, in_wrong = self._goal_membership(position)
        return torch.where((in_correct | in_wrong).unsqueeze(-1), 0.0, values).float()
