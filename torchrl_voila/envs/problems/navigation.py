"""Navigation in a partially known 13x13 map (benchmarks.md section 1, VOPP convention).

A robot starts on row 0 and must reach the goal cell (12, 6). Row 6 is a wall with one open
gate, at column 3 or 9. Per episode, 31 *known* obstacles are drawn (the task, shared by every
particle and the true state); each of the 124 remaining cells is an obstacle w.p. 0.1, and the
gate's corridor (rows 5-7 of the gate column) is forced free. Actions 0..7 move to the eight
neighbours (N, NE, E, SE, S, SW, W, NW; "N" is row - 1), 8 is STAY; a move becomes STAY
w.p. 0.03. The robot senses the occupancy of its eight neighbours after moving (off-grid reads
free), each bit flipped w.p. 0.03. Rewards: -0.1 per step, -0.2 for a commanded STAY, -1.0 for
a commanded move that is blocked (off the grid or into an obstacle), +20 for entering the goal
(replacing the rest; terminal). Discount 0.983, 60-step episodes.

State layout (per simulation; chosen so that a step, a leaf value and a particle copy are cheap):

* ``position``: ``int64`` cell id ``row * 13 + col``.
* ``occupancy``: ``int16[13]`` row bitmasks, bit ``c`` of word ``r`` set iff cell ``(r, c)`` is
  an obstacle (26 bytes instead of a 169-byte grid; a step reads three words).
* ``known_obstacles``: ``int16[13]`` bitmasks of the task's known obstacles (rejuvenation must
  never flip them, and it only sees the state).
* ``goal_distance``: ``uint8[13, 13]`` 8-connected BFS distance from the goal over the state's
  own map (255 = unreachable or an obstacle). It depends only on the map, which a step never
  changes, so it is computed when a map is made (initial belief, rejuvenation,
  :meth:`Navigation.make_state`) and the leaf heuristic is a single gather.

A step passes ``occupancy``, ``known_obstacles`` and ``goal_distance`` to the next state *by
reference* (no copy): never modify a state's map tensors in place.

Use :meth:`Navigation.make_state` and :meth:`Navigation.occupancy_grid` to convert from and to
plain ``bool[..., 13, 13]`` grids.
"""
from __future__ import annotations

import functools
import math
import sys

import torch
from tensordict import TensorDict
from torchrl.data import Binary, Bounded, Categorical, Composite

from torchrl_voila.envs.model import POMDPModel
from torchrl_voila.envs.validation import check_discount, check_number, check_probability

__all__ = [
    "Navigation",
    "goal_distance_field",
    "pack_rows",
    "unpack_rows",
    "ACTION_DELTAS",
    "STAY",
    "GOAL",
    "UNREACHABLE",
]

SIZE = 13
NUM_CELLS = SIZE * SIZE
ROW_MASK = (1 << SIZE) - 1
GOAL = (12, 6)
GOAL_CELL = GOAL[0] * SIZE + GOAL[1]
WALL_ROW = 6
GATE_COLUMNS = (3, 9)
#: (d_row, d_col) of actions 0..8: N, NE, E, SE, S, SW, W, NW, STAY ("N" is row - 1).
ACTION_DELTAS = ((-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1), (0, 0))
STAY = 8
#: ``goal_distance`` value of obstacles and cells from which the goal cannot be reached.
UNREACHABLE = 255

STEP_REWARD, STAY_REWARD, BLOCKED_REWARD, GOAL_REWARD = -0.1, -0.2, -1.0, 20.0
#: VOPP's leaf value for a state whose goal is unreachable (``unreachable_value="vopp"``).
UNREACHABLE_VALUE = -100.0
# Byte i of a 4-byte word (bit 8i) -> bit 31 - i: sum of 2**(31 - 9i), i = 0..3.
_NIBBLE_GATHER = (1 << 31) | (1 << 22) | (1 << 13) | (1 << 4)


# ---------------------------------------------------------------------- bit helpers
def pack_rows(grid: torch.Tensor) -> torch.Tensor:
    """``bool[..., 13, 13]`` grid -> ``int16[..., 13]`` row bitmasks (bit ``c`` = column ``c``).

    Examples:
        >>> grid = torch.zeros(13, 13, dtype=torch.bool); grid[0, 2] = grid[5, 0] = True
        >>> pack_rows(grid)[[0, 5]].tolist()
        [4, 1]
    """
    weights = torch.ones((), dtype=torch.int16, device=grid.device) << torch.arange(
        SIZE, dtype=torch.int16, device=grid.device
    )
    return (grid.to(torch.int16) * weights).sum(-1, dtype=torch.int16)  # distinct bits: sum = OR


def unpack_rows(rows: torch.Tensor) -> torch.Tensor:
    """``int16[..., 13]`` row bitmasks -> ``bool[..., 13, 13]`` grid (inverse of :func:`pack_rows`)."""
    shifts = torch.arange(SIZE, device=rows.device, dtype=torch.int16)
    return ((rows.unsqueeze(-1) >> shifts) & 1).bool()


@functools.lru_cache(maxsize=None)
def _word_tables(device: torch.device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Tables over all 8192 row words, built once per device (``device`` must be a
    ``torch.device``, for the cache key):

    * ``uint8[9, 8192, 13]`` distance bytes: for ``k < 8`` the word's 13 bits as bytes
      ``bit << k`` (distance bit plane ``k``), entry 8 as ``bit * 255`` (the unreachable mark);
    * ``uint8[8192]`` popcount;
    * ``int64[8192, 13]`` the columns of the set bits in increasing order (k-th set bit).
    """
    words = torch.arange(1 << SIZE, dtype=torch.int16)
    bits = unpack_rows(words).to(torch.uint8)
    scale = torch.tensor([1 << k for k in range(8)] + [UNREACHABLE], dtype=torch.uint8)
    distance_bytes = bits.unsqueeze(0) * scale.view(9, 1, 1)
    kth_set_bit = torch.sort(bits, dim=1, descending=True, stable=True).indices
    return distance_bytes.to(device), bits.sum(-1).to(torch.uint8).to(device), kth_set_bit.to(device)


def goal_distance_field(occupancy: torch.Tensor) -> torch.Tensor:
    """8-connected BFS distance from the goal over each map, ``uint8[M, 13, 13]``.

    ``occupancy`` is ``int16[M, 13]`` row bitmasks. The goal counts as free; obstacles and
    free cells that cannot reach the goal get :data:`UNREACHABLE` (255). Diagonal steps need
    only their target cell free (as the moves do: no corner-cutting rule).

    The BFS runs on the row bitmasks of all maps at once: one level is a 3x3 dilation of the
    frontier (two shifts for the columns, two shifted ORs for the rows) masked by the unvisited
    free cells, about 10 ops on ``[M, 13]`` int16 words. Distances are kept as 8 bit planes
    (cells reached at level ``d`` join plane ``k`` iff bit ``k`` of ``d`` is set) and expanded
    to bytes once at the end, by table lookups.

    Examples:
        >>> open_map = torch.zeros(1, 13, dtype=torch.int16)
        >>> field = goal_distance_field(open_map)
        >>> field[0, 12, 6].item(), field[0, 0, 0].item(), field[0, 0, 12].item()
        (0, 12, 12)
        >>> walled = open_map.clone(); walled[0, 6] = 0x1FFF        # row 6 fully blocked
        >>> goal_distance_field(walled)[0, 0, 6].item()
        255
    """
    if occupancy.dtype != torch.int16 or occupancy.ndim != 2 or occupancy.shape[1] != SIZE:
        raise ValueError(f"occupancy must be int16[M, {SIZE}] row bitmasks, got {occupancy.dtype}{list(occupancy.shape)}")
    device = occupancy.device
    m = occupancy.shape[0]
    byte_tables = _word_tables(device)[0]
    goal_bit = 1 << GOAL[1]
    frontier = torch.zeros_like(occupancy)
    frontier[:, GOAL[0]] = goal_bit
    unvisited = ~occupancy & ROW_MASK
    unvisited[:, GOAL[0]] &= ~goal_bit
    free = unvisited | frontier
    planes: list[torch.Tensor] = []
    level = 0
    while m:  # one iteration per BFS level (<= 168), each batched over all maps
        level += 1
        spread = frontier | (frontier << 1) | (frontier >> 1)
        dilated = spread.clone()
        dilated[:, 1:] |= spread[:, :-1]
        dilated[:, :-1] |= spread[:, 1:]
        new = dilated & unvisited
        if not bool(new.amax() > 0):  # words are non-negative; amax is the fast reduction
            break
        unvisited ^= new
        for bit in range(level.bit_length()):
            if bit == len(planes):
                planes.append(torch.zeros_like(occupancy))
            if (level >> bit) & 1:
                planes[bit] |= new
        frontier = new

    def expand(words, table):  # [M, 13] words -> [M, 13, 13] bytes
        return table.index_select(0, words.reshape(-1).long()).reshape(m, SIZE, SIZE)

    unreached = (~free | unvisited) & ROW_MASK  # obstacles and free cells never reached
    distance = expand(unreached, byte_tables[8])
    for bit, plane in enumerate(planes):
        distance |= expand(plane, byte_tables[bit])
    return distance


def _bernoulli_positions(total: int, prob: float, generator: torch.Generator, device) -> torch.Tensor:
    """Sorted indices of the successes among ``total`` i.i.d. Bernoulli(prob) trials.

    Exact and cheap for small ``prob``: the gaps between successes are geometric, so about
    ``total * prob`` uniforms are drawn instead of ``total``.
    """
    if total == 0 or prob <= 0.0:
        return torch.zeros(0, dtype=torch.long, device=device)
    if prob >= 1.0:
        return torch.arange(total, device=device)
    scale = 1.0 / math.log1p(-prob)
    expected = total * prob
    chunk = int(expected + 6.0 * math.sqrt(expected) + 16)
    pieces, last = [], -1
    while True:  # almost always one pass; a second only in the far tail of the count
        u = torch.rand(chunk, dtype=torch.float64, generator=generator, device=device)
        # Failures before each success: floor(log(1 - u) / log(1 - p)) ~ Geometric(p)
        # (truncation is floor here: the ratio is >= 0).
        steps = (torch.log1p(-u) * scale).long() + 1
        positions = steps.cumsum(0) + last
        pieces.append(positions)
        last = int(positions[-1])
        if last >= total:
            break
    positions = pieces[0] if len(pieces) == 1 else torch.cat(pieces)
    # Sorted, so the successes inside the range are a prefix.
    return positions[: int(torch.searchsorted(positions, total))]


def _toggle_cells(state: TensorDict, toggles: torch.Tensor, changed: torch.Tensor) -> TensorDict:
    """A copy of the flat ``state`` with the row words ``toggles`` (``int16[N, 13]``, zero for
    the particles not in ``changed``) XORed into its maps and the distance fields of the
    ``changed`` particles recomputed. New tensors: maps are shared by reference between states."""
    occupancy = state["occupancy"] ^ toggles
    goal_distance = state["goal_distance"].clone()
    goal_distance[changed] = goal_distance_field(occupancy[changed])
    out = state.copy()
    out.set("occupancy", occupancy)
    out.set("goal_distance", goal_distance)
    return out


def _log(x: float) -> float:
    return math.log(x) if x > 0 else -math.inf


# ---------------------------------------------------------------------- the model
class Navigation(POMDPModel):
    """Navigation in a partially known 13x13 map (VOPP's ``unc_navigation``).

    Args:
        size: grid side; only the benchmark's 13 is supported (the wall, gates and goal are
            placed for that layout), anything else raises ``ValueError``.
        num_known_obstacles: known obstacles drawn per episode (the task), from the 155 cells
            outside the wall row and the goal.
        unknown_obstacle_prob: prior probability that an unknown cell is an obstacle.
        action_noise: probability that the executed action is STAY.
        observation_noise: flip probability of each of the 8 occupancy bits.
        discount: discount factor.
        max_episode_steps: truncation length.
        rejuvenation_flip_prob: per-particle, per-cell flip probability of :meth:`rejuvenate`
            (VOPP's ``postprocess_belief_particles``); 0 disables it.
        filter_proposal: ``"posterior"`` (default) draws each newly sensed unknown cell of a
            particle from its posterior given the bit (see :meth:`_propose`); ``"bootstrap"``
            keeps the prior maps and only weighs them (VOPP's filter).

    Observations are ``bool[8]`` bits (N, NE, E, SE, S, SW, W, NW); :meth:`observation_key`
    reads them as a binary number with N as the most significant bit (ids 0..255).

    Examples:
        >>> model = Navigation(seed=0)
        >>> belief = model.initial_belief(1000)
        >>> rows, cols = belief["state", "position"] // 13, belief["state", "position"] % 13
        >>> bool((rows == 0).all()), model.num_observation_keys
        (True, 256)
        >>> td = belief.set("action", torch.full((1000,), 4))        # everyone moves S
        >>> out = model.step(td)["next"]
        >>> sorted(set(out["reward"].tolist()))                      # moved, slipped, or blocked
        [-1.0, -0.10000000149011612]
        >>> model.observation_key(out["observation"]).max() < 256
        tensor(True)
        >>> value = model.leaf_value(out["state"])                   # a gather, no search
        >>> value.shape
        torch.Size([1000])
    """

    #: the map never changes within an episode; the distance field is a function of it
    state_leaf_roles = {"occupancy": "static", "known_obstacles": "static", "goal_distance": "derived"}
    #: row words of 13 cells (a learned model sees the 169 cell bits)
    state_bitmasks = {"occupancy": SIZE, "known_obstacles": SIZE}
    #: the leaf is the particle's own known-map value (noise-free moves, no episode limit):
    #: never below what a policy that must discover the map can get
    leaf_value_bound = "upper"

    def __init__(
        self,
        size: int = SIZE,
        num_known_obstacles: int = 31,
        unknown_obstacle_prob: float = 0.1,
        action_noise: float = 0.03,
        observation_noise: float = 0.03,
        discount: float = 0.983,
        max_episode_steps: int = 60,
        *,
        rejuvenation_flip_prob: float = 0.001,
        filter_proposal: str = "posterior",
        unreachable_value: float | str = "step_cost",
        device="cpu",
        seed: int | None = 0,
    ) -> None:
        super().__init__(device=device, seed=seed)
        if size != SIZE:
            raise ValueError(
                f"Navigation implements the benchmark's 13x13 layout only (wall row 6, gates at "
                f"columns 3 and 9, goal (12, 6)); got size={size}"
            )
        num_candidates = NUM_CELLS - SIZE - 1
        self.size = SIZE
        self.num_known_obstacles = check_number(
            "Navigation", "num_known_obstacles", num_known_obstacles, low=0, high=num_candidates, integer=True
        )
        self.unknown_obstacle_prob = check_probability("Navigation", "unknown_obstacle_prob", unknown_obstacle_prob)
        self.action_noise = check_probability("Navigation", "action_noise", action_noise)
        self.observation_noise = check_probability("Navigation", "observation_noise", observation_noise)
        self.rejuvenation_flip_prob = check_probability("Navigation", "rejuvenation_flip_prob", rejuvenation_flip_prob)
        self.discount = check_discount("Navigation", discount)
        if filter_proposal not in ("posterior", "bootstrap"):
            raise ValueError(f"Navigation: filter_proposal must be 'posterior' or 'bootstrap', got {filter_proposal!r}")
        self.filter_proposal = filter_proposal
        self.max_episode_steps = check_number("Navigation", "max_episode_steps", max_episode_steps, low=1, integer=True)

        dev = self.device
        self.state_spec = Composite(
            position=Categorical(NUM_CELLS, shape=(), device=dev),
            occupancy=Bounded(0, ROW_MASK, shape=(SIZE,), dtype=torch.int16, device=dev),
            known_obstacles=Bounded(0, ROW_MASK, shape=(SIZE,), dtype=torch.int16, device=dev),
            goal_distance=Bounded(0, UNREACHABLE, shape=(SIZE, SIZE), dtype=torch.uint8, device=dev),
            device=dev,
        )
        self.action_spec = Categorical(len(ACTION_DELTAS), shape=(), device=dev)
        self.observation_spec = Binary(n=8, shape=(8,), dtype=torch.bool, device=dev)
        self._bit_weights = (torch.ones((), dtype=torch.long) << torch.arange(7, -1, -1)).to(dev)
        self.task_spec = Composite(
            known_obstacles=Binary(shape=(SIZE, SIZE), dtype=torch.bool, device=dev), device=dev
        )
        if unreachable_value == "step_cost":
            unreachable_value = STEP_REWARD / (1.0 - self.discount) if self.discount < 1.0 else STEP_REWARD * self.max_episode_steps
        elif unreachable_value == "vopp":
            unreachable_value = UNREACHABLE_VALUE
        #: Leaf value of a state whose goal is unreachable (see :meth:`_build_tables`).
        self.unreachable_value = float(unreachable_value)
        self._build_tables()

    # ------------------------------------------------------------------ lookup tables
    def _build_tables(self) -> None:
        """Precompute every per-cell / per-action quantity, so that a step is a few gathers.

        Tables are read with ``index_select`` (several times faster on CPU than ``table[idx]``).
        """
        dev = self.device
        cells = torch.arange(NUM_CELLS)
        row, col = cells // SIZE, cells % SIZE
        num_actions = len(ACTION_DELTAS)
        deltas = torch.tensor(ACTION_DELTAS)
        # Moves, flat over (cell, executed action): [target cell, its row, its column, off-grid].
        # An off-grid target stays on the cell (flagged); STAY reads column 13, a bit that is
        # never set, so a STAY is never blocked (even on a cell rejuvenation made an obstacle).
        target_row = row.unsqueeze(1) + deltas[:, 0]
        target_col = col.unsqueeze(1) + deltas[:, 1]
        off_grid = (target_row < 0) | (target_row >= SIZE) | (target_col < 0) | (target_col >= SIZE)
        target_row = torch.where(off_grid, row.unsqueeze(1), target_row)
        target_col = torch.where(off_grid, col.unsqueeze(1), target_col)
        target = target_row * SIZE + target_col
        read_col = target_col.clone()
        read_col[:, STAY] = SIZE
        self._move_table = torch.stack([target, target_row, read_col, off_grid.long()], -1).reshape(-1, 4).to(dev)
        # Sensing: the three row words around a cell (clamped row ids) and the right shift of
        # each (the cell's column; 15 for a row off the grid, which shifts it out entirely).
        sense_rows = row.unsqueeze(1) + torch.tensor([-1, 0, 1])
        on_grid = (sense_rows >= 0) & (sense_rows < SIZE)
        self._sense_rows = sense_rows.clamp(0, SIZE - 1).to(dev)
        self._sense_shift = torch.where(on_grid, col.unsqueeze(1), 15).to(torch.int16).to(dev)
        # 3x3 window (bit 3*(dr+1) + (dc+1)) -> observation id (direction i has weight 2**(7-i)).
        windows = torch.arange(512)
        obs_id = torch.zeros(512, dtype=torch.long)
        for i, (dr, dc) in enumerate(ACTION_DELTAS[:8]):
            obs_id |= ((windows >> (3 * (dr + 1) + (dc + 1))) & 1) << (7 - i)
        self._window_to_observation = obs_id.to(dev)
        # The eight neighbours of each cell in observation order (row, column, on the grid),
        # and the row words of the 3x3 window around it (the neighbours and the cell itself):
        # the cells a sensing or a move from there reads (the filter's proposal).
        neighbour_row = row.unsqueeze(1) + deltas[:8, 0]
        neighbour_col = col.unsqueeze(1) + deltas[:8, 1]
        on_board = (neighbour_row >= 0) & (neighbour_row < SIZE) & (neighbour_col >= 0) & (neighbour_col < SIZE)
        self._neighbour_rows = neighbour_row.clamp(0, SIZE - 1).to(dev)
        self._neighbour_cols = neighbour_col.clamp(0, SIZE - 1).to(torch.int16).to(dev)
        self._neighbour_on_grid = on_board.to(dev)
        window = torch.zeros(NUM_CELLS, SIZE, SIZE, dtype=torch.bool)
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                r, c = row + dr, col + dc
                ok = (r >= 0) & (r < SIZE) & (c >= 0) & (c < SIZE)
                window[cells[ok], r[ok], c[ok]] = True
        self._window_rows = pack_rows(window).to(dev)
        self._gate_bits = torch.tensor(sum(1 << g for g in GATE_COLUMNS), dtype=torch.int16, device=dev)
        self._id_to_bits = ((torch.arange(256).unsqueeze(1) >> torch.arange(7, -1, -1)) & 1).bool().to(dev)
        # log p(observation | state) depends only on the number of flipped bits.
        flips = ((torch.arange(256).unsqueeze(-1) >> torch.arange(8)) & 1).sum(-1).double()
        p = self.observation_noise
        log_p = math.log(p) if p > 0 else -math.inf
        log_q = math.log1p(-p) if p < 1 else -math.inf
        # Written per count so that 0 * -inf never appears (p = 0 or p = 1).
        log_table = torch.where(flips > 0, flips * log_p, 0.0) + torch.where(flips < 8, (8 - flips) * log_q, 0.0)
        self._flip_log_prob = log_table.float().to(dev)
        _, self._popcount, self._kth_set_bit = _word_tables(self.device)
        # Reward by code = commanded action + 9 * blocked + 18 * reached_goal.
        reward = torch.full((4, num_actions), STEP_REWARD)
        reward[:, STAY] = STAY_REWARD
        reward[1] = BLOCKED_REWARD  # only executed moves can be blocked
        reward[2:] = GOAL_REWARD  # entering the goal replaces the other terms
        self._reward_table = reward.reshape(-1).to(dev)
        # Cells never flipped by rejuvenation: the goal and the wall except the two gates.
        never = torch.zeros(NUM_CELLS, dtype=torch.bool)
        never[WALL_ROW * SIZE : (WALL_ROW + 1) * SIZE] = True
        for gate in GATE_COLUMNS:
            never[WALL_ROW * SIZE + gate] = False
        never[GOAL_CELL] = True
        self._never_flip = never.to(dev)
        # Candidate cells of the known obstacles: outside the wall row, not the goal.
        self._known_candidates = torch.nonzero((row != WALL_ROW) & (cells != GOAL_CELL)).squeeze(1).to(dev)
        eligible = torch.full((SIZE,), ROW_MASK, dtype=torch.int16)
        eligible[WALL_ROW] = 0
        eligible[GOAL[0]] &= ~(1 << GOAL[1])
        self._unknown_eligible_rows = eligible.to(dev)
        # Leaf heuristic per distance d: -0.1 * (1 - g^d) / (1 - g) + 20 g^d; 255 -> -100.
        d = torch.arange(UNREACHABLE + 1, dtype=torch.float64)
        g = self.discount
        step_costs = STEP_REWARD * ((1.0 - g**d) / (1.0 - g) if g < 1.0 else d)
        value = step_costs + GOAL_REWARD * g**d
        # Unreachable goal: by default the true value of such a state, the step cost paid
        # forever, -0.1 / (1 - g) = -5.9. VOPP's -100 ("vopp") is an outlier 110 below the
        # typical leaf; with ~3 % of initial particles unreachable it makes the leaf std ~20
        # and swamps the differences between actions unless every action gets thousands of
        # simulations (a GPU's 50K per iteration do; a CPU's 1K do not).
        value[UNREACHABLE] = self.unreachable_value
        self._distance_value = value.float().to(dev)

    # ------------------------------------------------------------------ conversions
    def make_state(self, row, col, occupancy: torch.Tensor, known_obstacles: torch.Tensor | None = None) -> TensorDict:
        """Build states from plain grids (for tests, scripted scenarios and visualisation).

        Args:
            row, col: robot cell (ints or int tensors broadcastable to the batch).
            occupancy: ``bool[..., 13, 13]`` obstacle grid (the goal must be free).
            known_obstacles: ``bool[..., 13, 13]`` known obstacles (default: none).

        Returns a TensorDict of batch ``occupancy.shape[:-2]`` following :attr:`state_spec`.

        Examples:
            >>> model = Navigation()
            >>> state = model.make_state(0, 6, torch.zeros(13, 13, dtype=torch.bool))
            >>> state["position"].item(), state["goal_distance"][0, 6].item()
            (6, 12)
        """
        occupancy = torch.as_tensor(occupancy, device=self.device).bool()
        if occupancy.shape[-2:] != (SIZE, SIZE):
            raise ValueError(f"occupancy must have shape [..., {SIZE}, {SIZE}], got {list(occupancy.shape)}")
        if occupancy[..., GOAL[0], GOAL[1]].any():
            raise ValueError(f"the goal cell {GOAL} cannot be an obstacle")
        batch = occupancy.shape[:-2]
        row = torch.as_tensor(row, device=self.device).long().expand(batch)
        col = torch.as_tensor(col, device=self.device).long().expand(batch)
        if ((row < 0) | (row >= SIZE) | (col < 0) | (col >= SIZE)).any():
            raise ValueError(f"robot cell must lie on the {SIZE}x{SIZE} grid")
        if known_obstacles is None:
            known_obstacles = torch.zeros_like(occupancy)
        known = torch.as_tensor(known_obstacles, device=self.device).bool().expand(occupancy.shape)
        n = math.prod(batch)
        rows = pack_rows(occupancy).reshape(n, SIZE)
        state = TensorDict(
            {
                "position": (row * SIZE + col).reshape(n),
                "occupancy": rows,
                "known_obstacles": pack_rows(known).reshape(n, SIZE),
                "goal_distance": goal_distance_field(rows),
            },
            batch_size=[n],
            device=self.device,
        )
        return state.reshape(batch)

    def _derive_state(self, state, previous):
        """``goal_distance`` of each state's map; kept from ``previous`` where the map is the same."""
        occupancy = state["occupancy"]
        if previous is None:
            state.set("goal_distance", goal_distance_field(occupancy))
            return state
        goal_distance = previous["goal_distance"]
        changed = (occupancy != previous["occupancy"]).any(-1).nonzero().squeeze(-1)
        if changed.numel():  # BFS only over the maps that changed
            goal_distance = goal_distance.clone()
            goal_distance[changed] = goal_distance_field(occupancy[changed])
        state.set("goal_distance", goal_distance)
        return state

    @staticmethod
    def occupancy_grid(state) -> torch.Tensor:
        """The obstacle grid ``bool[..., 13, 13]`` of states (the goal reads as free)."""
        return unpack_rows(state["occupancy"])

    # ------------------------------------------------------------------ task and belief
    def _sample_task(self, n, generator):
        k = self.num_known_obstacles
        candidates = self._known_candidates
        scores = torch.rand(n, candidates.numel(), generator=generator, device=self.device)
        chosen = candidates[scores.argsort(dim=1)[:, :k]]  # k distinct cells per task
        grid = torch.zeros(n, NUM_CELLS, dtype=torch.bool, device=self.device)
        grid.scatter_(1, chosen, True)
        return TensorDict({"known_obstacles": grid.reshape(n, SIZE, SIZE)}, batch_size=[n], device=self.device)

    def _initial_belief(self, n, task, generator):
        dev = self.device
        known = pack_rows(task["known_obstacles"])
        # Unknown cells: Bernoulli over all n * 169 (map, cell) trials, drawn as success
        # positions, then thinned to the cells that are unknown (exact: trials are independent).
        hits = _bernoulli_positions(n * NUM_CELLS, self.unknown_obstacle_prob, generator, dev)
        word, col = hits // SIZE, hits % SIZE  # word = map * 13 + row
        sampled = torch.zeros(n * SIZE, dtype=torch.int16, device=dev)
        sampled.index_add_(0, word, (torch.ones_like(col) << col).to(torch.int16))  # distinct bits
        occupancy = (sampled.reshape(n, SIZE) & self._unknown_eligible_rows & ~known) | known
        # Gate column uniform on {3, 9}; the gate and the cells above and below it are free.
        u = torch.rand(2, n, generator=generator, device=dev)
        gate = torch.where(u[0] < 0.5, GATE_COLUMNS[0], GATE_COLUMNS[1])
        open_bit = (torch.ones_like(gate) << gate).to(torch.int16)
        occupancy[:, WALL_ROW] = ROW_MASK
        occupancy[:, WALL_ROW - 1 : WALL_ROW + 2] &= ~open_bit.unsqueeze(1)
        # Start: uniform over the free cells of row 0. If row 0 is fully blocked (probability
        # ~1e-13), start on a uniform row-0 cell made free (HyP's rule) rather than fail.
        free0 = (~occupancy[:, 0] & ROW_MASK).long()
        count = self._popcount.index_select(0, free0).long()
        k = (u[1] * count).long().clamp_(max=SIZE - 1)
        kth_free = self._kth_set_bit.reshape(-1).index_select(0, free0 * SIZE + k)
        fallback = (u[1] * SIZE).long().clamp_(max=SIZE - 1)
        start_col = torch.where(count > 0, kth_free, fallback)
        occupancy[:, 0] &= ~(torch.ones_like(start_col) << start_col).to(torch.int16)
        return TensorDict(
            {
                "position": start_col,  # row 0: cell id = column
                "occupancy": occupancy,
                "known_obstacles": known,
                "goal_distance": goal_distance_field(occupancy),
            },
            batch_size=[n],
            device=dev,
        )

    # ------------------------------------------------------------------ filter proposal
    def _initial_filter_memory(self, state):
        # Row 0 counts as sensed from the start: the start cell is drawn among its free
        # cells, so their values are not independent of the position (and not redrawn).
        if self.filter_proposal == "bootstrap":
            return {}
        sensed = torch.zeros(state.batch_size[0], SIZE, dtype=torch.int16, device=self.device)
        sensed[:, 0] = ROW_MASK
        return {"sensed": sensed}

    def _propose(self, belief, action, observation, generator):
        """Move every particle, then draw each newly sensed unknown cell from its posterior.

        The bootstrap proposal keeps each particle's prior map and weighs it by the 8 bits:
        every obstacle the robot senses keeps about a tenth of the particles, so a few
        obstacles along the path leave a handful of distinct maps, often none right. Here an
        unknown cell that no earlier observation or move of that particle has read (the
        ``"sensed"`` row words, the filter memory) is still distributed as its prior given
        everything so far, independently of the rest; so when its bit arrives it is drawn
        from ``p(occupied | bit)`` and the particle's weight gets the bit's marginal
        likelihood, which is the same for every such particle. Cells sensed before (and the
        known obstacles, the wall, the particle's own gate corridor, the goal) are weighed by
        the bit as before. The result is the exact posterior for the newly sensed cells: the
        weights then differ only through the position and the cells seen earlier.
        """
        if "sensed" not in belief.keys():  # a belief built without the memory: bootstrap
            return super()._propose(belief, action, observation, generator)
        b, p = belief.batch_size
        n = b * p
        flat = belief.reshape(n)
        state = flat["state"]
        actions = action.unsqueeze(1).expand(b, p).reshape(n)
        nxt = self._step(state, actions, generator)
        next_state = nxt["state"]
        next_position = next_state["position"]
        occupancy = next_state["occupancy"]
        # The move read its target cell (blocked or not): that value is committed now. (A
        # STAY's read column is 13, outside the map; an off-grid move marks its own cell.)
        move = self._move_table.index_select(0, state["position"] * len(ACTION_DELTAS) + actions)
        target_bit = (torch.ones_like(move[:, 2]) << move[:, 2]).to(torch.int16).unsqueeze(1)
        read = torch.zeros(n, SIZE, dtype=torch.int16, device=self.device).scatter_(1, move[:, 1:2], target_bit)
        sensed = flat["sensed"] | read
        redrawable = self._unknown_eligible_rows & ~next_state["known_obstacles"] & ~sensed
        gate_open = ~occupancy[:, WALL_ROW] & self._gate_bits  # the particle's own corridor is free
        redrawable[:, WALL_ROW - 1] &= ~gate_open
        redrawable[:, WALL_ROW + 1] &= ~gate_open

        rows = self._neighbour_rows.index_select(0, next_position)  # [n, 8]
        cols = self._neighbour_cols.index_select(0, next_position)
        on_grid = self._neighbour_on_grid.index_select(0, next_position)
        occupied = ((occupancy.gather(1, rows) >> cols) & 1).bool() & on_grid  # off-grid reads free
        redraw = ((redrawable.gather(1, rows) >> cols) & 1).bool() & on_grid
        bits = observation.bool().unsqueeze(1).expand(b, p, 8).reshape(n, 8)
        q, eps = self.unknown_obstacle_prob, self.observation_noise
        evidence = (q * (1.0 - eps), (1.0 - q) * eps)  # p(bit = 1, occupied), p(bit = 1, free)
        marginal_1, marginal_0 = sum(evidence), 1.0 - sum(evidence)
        # (A bit of zero marginal probability, e.g. 1 with q = eps = 0, weighs its particle 0.)
        p_occupied = torch.where(bits, evidence[0] / marginal_1 if marginal_1 > 0 else 0.0,
                                 q * eps / marginal_0 if marginal_0 > 0 else 0.0)
        drawn = torch.rand(n, 8, generator=generator, device=self.device) < p_occupied
        new_occupied = torch.where(redraw, drawn, occupied)
        log_bit = torch.where(new_occupied == bits, _log(1.0 - eps), _log(eps))
        log_marginal = torch.where(bits, _log(marginal_1), _log(marginal_0))
        log_weight = torch.where(redraw, log_marginal, log_bit).sum(-1)

        toggles = torch.zeros(n, SIZE, dtype=torch.int16, device=self.device)
        # Distinct cells of one row word have distinct bits, so the sum is their OR.
        toggles.scatter_add_(1, rows, (new_occupied ^ occupied).to(torch.int16) << cols)
        changed = toggles.ne(0).any(-1).nonzero().squeeze(1)
        if changed.numel():
            next_state = _toggle_cells(next_state, toggles, changed)
        out = flat.copy()
        out.set("state", next_state)
        out.set("sensed", sensed | self._window_rows.index_select(0, next_position))
        out.set("terminated", nxt["terminated"])
        out.set("log_weight", log_weight.float())
        return out.reshape(b, p)

    # ------------------------------------------------------------------ dynamics
    def _true_observation_id(self, occupancy: torch.Tensor, position: torch.Tensor) -> torch.Tensor:
        """Noise-free id (0..255) of the 8 neighbour bits at ``position`` (off-grid reads free)."""
        rows = occupancy.gather(1, self._sense_rows.index_select(0, position))  # [N, 3] int16
        # (word << 1) puts column c - 1 at bit c (column -1 reads a zero bit), so shifting right
        # by c leaves columns c-1, c, c+1 in bits 0..2; a row off the grid is shifted by 15,
        # i.e. read as free (VOPP's convention). The three triplets form the 3x3 window.
        triplets = ((rows << 1) >> self._sense_shift.index_select(0, position)) & 7
        window = triplets[:, 0] | (triplets[:, 1] << 3) | (triplets[:, 2] << 6)
        return self._window_to_observation.index_select(0, window.long())

    def _noise_positions(self, n: int, generator) -> tuple[torch.Tensor, torch.Tensor]:
        """Which of ``n`` simulations slip to STAY, and which of their ``8 n`` bits flip.

        Only the (rare) successes are drawn, as Bernoulli success positions; with equal action
        and observation noise (the default) both come from one draw over ``9 n`` trials.
        """
        dev = self.device
        if self.action_noise == self.observation_noise:
            trials = _bernoulli_positions(9 * n, self.action_noise, generator, dev)
            split = int(torch.searchsorted(trials, n))
            return trials[:split], trials[split:] - n
        return (
            _bernoulli_positions(n, self.action_noise, generator, dev),
            _bernoulli_positions(8 * n, self.observation_noise, generator, dev),
        )

    def _step(self, state, action, generator):
        n = action.shape[0]
        dev = self.device
        position, occupancy = state["position"], state["occupancy"]
        slips, flips = self._noise_positions(n, generator)
        executed = action.index_fill(0, slips, STAY) if slips.numel() else action
        move = self._move_table.index_select(0, position * len(ACTION_DELTAS) + executed)  # [N, 4]
        target = move[:, 0]
        target_word = occupancy.gather(1, move[:, 1:2]).squeeze(1)
        # Only the target cell is checked (no corner-cutting rule).
        blocked = ((target_word >> move[:, 2]) & 1) | move[:, 3]  # int64 0/1
        next_position = torch.where(blocked.bool(), position, target)
        reached_goal = next_position == GOAL_CELL
        code = action + blocked * len(ACTION_DELTAS) + reached_goal * (2 * len(ACTION_DELTAS))
        reward = self._reward_table.index_select(0, code)
        observation_id = self._true_observation_id(occupancy, next_position)
        if flips.numel():
            # Distinct bits of one observation: their sum is their OR.
            flip_mask = torch.zeros(n, dtype=torch.long, device=dev).index_add_(0, flips >> 3, 1 << (flips & 7))
            observation_id = observation_id ^ flip_mask
        observation = self._id_to_bits.index_select(0, observation_id)
        next_state = TensorDict(
            {
                "position": next_position,
                # The map never changes within a step: shared by reference, not copied.
                "occupancy": occupancy,
                "known_obstacles": state["known_obstacles"],
                "goal_distance": state["goal_distance"],
            },
            batch_size=[n],
        )
        return TensorDict(
            {"state": next_state, "observation": observation, "reward": reward, "terminated": reached_goal},
            batch_size=[n],
        )

    def _observation_log_prob(self, next_state, action, observation):
        true_id = self._true_observation_id(next_state["occupancy"], next_state["position"])
        return self._flip_log_prob.index_select(0, true_id ^ self._observation_key(observation))

    def _observation_key(self, observation):
        # Bits (0/1, N first) -> id with N as the most significant bit.
        bits = observation if observation.dtype in (torch.bool, torch.uint8) else observation.to(torch.uint8)
        bits = bits.contiguous()
        if sys.byteorder != "little" or bits.storage_offset() % 4:
            return (bits.long() * self._bit_weights).sum(-1)
        # Read the 8 bytes as two int32 words (bytes 0..3 and 4..7, little-endian); one
        # multiply per word gathers its four 0/1 bytes into bits 28..31, N first (no overflow:
        # the product stays below 2**56).
        words = bits.view(torch.uint8).view(torch.int32).long()  # [N, 2]
        nibbles = ((words * _NIBBLE_GATHER) >> 28) & 15
        return (nibbles[:, 0] << 4) | nibbles[:, 1]

    @property
    def num_observation_keys(self) -> int:
        return 256

    # ------------------------------------------------------------------ heuristics
    def reward_and_termination(self, state, action, next_state):
        """The reward of ``(s, a, s')`` (its conditional mean where it is random) and reaching the goal.

        Exact everywhere but one case: a commanded move into an obstacle or off the grid leaves
        ``s' = s`` both when it is blocked (-1.0, w.p. ``1 - action_noise``) and when noise
        turned it into STAY (-0.1), so there the reward is not a function of ``(s, a, s')``
        and this returns its mean given them, ``(1 - p)(-1.0) + p(-0.1)``. Expected returns,
        hence the values a planner estimates, are unchanged by the substitution (the tower
        property); only the spread of sampled returns shrinks.
        """
        move = self._move_table.index_select(0, state["position"] * len(ACTION_DELTAS) + action)
        target_word = state["occupancy"].gather(1, move[:, 1:2]).squeeze(1)
        blocked = (((target_word >> move[:, 2]) & 1) | move[:, 3]).bool()  # the commanded move's target
        reached_goal = next_state["position"] == GOAL_CELL
        reward = self._reward_table.index_select(0, action + reached_goal * (2 * len(ACTION_DELTAS)))
        blocked_mean = (1.0 - self.action_noise) * BLOCKED_REWARD + self.action_noise * STEP_REWARD
        reward = torch.where(blocked & ~reached_goal, torch.full_like(reward, blocked_mean), reward)
        return reward, reached_goal

    def _leaf_value(self, state, depth, generator):
        """VOPP's heuristic: with d the 8-connected BFS distance to the goal over the state's own
        map, ``-0.1 (1 - g^d) / (1 - g) + 20 g^d``; -100 if the goal is unreachable (or the
        robot's cell is an obstacle). ``depth`` is ignored.

        The distance field is carried in the state, so this is one gather and one table
        lookup. At the goal (d = 0) the value is 20, the entry reward: goal states are
        terminal, and a planner must not add a leaf value after a terminal step.
        """
        n = state.batch_size[0]
        distance = state["goal_distance"].reshape(n, NUM_CELLS).gather(1, state["position"].unsqueeze(1))
        return self._distance_value.index_select(0, distance.squeeze(1).long())

    def _rejuvenate(self, belief, action, observation, prior, generator):
        """Flip every non-known cell 0<->1 w.p. ``rejuvenation_flip_prob`` per particle.

        Known obstacles and the wall (except the gate cells (6, 3) and (6, 9)) never flip,
        nor does the goal. Flips are drawn over all ``P * 169`` (particle, cell) trials with
        geometric gaps and thinned to the eligible cells; only maps that changed get a new
        distance field. The input belief is not modified.
        """
        if self.rejuvenation_flip_prob == 0.0:
            return belief
        state = belief["state"]
        batch = state.batch_size
        n = math.prod(batch)
        flat = state.reshape(n)
        known = flat["known_obstacles"]
        trials = _bernoulli_positions(n * NUM_CELLS, self.rejuvenation_flip_prob, generator, self.device)
        particle, cell = trials // NUM_CELLS, trials % NUM_CELLS
        row, col = cell // SIZE, cell % SIZE
        is_known = ((known[particle, row] >> col) & 1).bool()
        keep = ~(is_known | self._never_flip[cell])
        particle, row, col = particle[keep], row[keep], col[keep]
        if particle.numel() == 0:
            return belief
        # Distinct cells of one word have distinct bits, so their sum is their OR.
        word = particle * SIZE + row
        toggles = torch.zeros(n * SIZE, dtype=torch.int16, device=self.device)
        toggles.index_add_(0, word, (torch.ones_like(col) << col).to(torch.int16))
        changed = torch.unique_consecutive(particle)  # trials are sorted, so particles are too
        new_state = _toggle_cells(flat, toggles.reshape(n, SIZE), changed)
        out = belief.copy()
        out.set("state", new_state.reshape(batch))
        return out
