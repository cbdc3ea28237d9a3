"""RockSample(n, k) (Smith & Simmons 2004), in the DESPOT / POMCP version of benchmarks.md section 3.

A rover on an ``n x n`` grid knows where ``k`` rocks lie but not which are good. Coordinates
are ``(x, y)``: x is the column (EAST = x+1, the exit edge is x = n-1), y the row
(NORTH = y+1). Actions (DESPOT numbering): 0 NORTH, 1 EAST, 2 SOUTH, 3 WEST, 4 SAMPLE,
``5 + i`` CHECK rock i. Observations: 0 BAD, 1 GOOD, 2 NONE (NONE after every non-CHECK action).

* Moves are deterministic. EAST from x = n-1 pays +10 and ends the episode (the absorbing
  ``exited`` state); NORTH/SOUTH/WEST off the grid pay -100 and leave the rover in place.
* SAMPLE on a rock pays +10 if it is good (it then turns bad) and -10 if bad; elsewhere -100.
* CHECK i pays 0, does not move, and reports rock i's true state with probability
  ``eff = 0.5 * (1 + 2 ** (-d / half_efficiency_distance))``, d the Euclidean rover-rock distance.
* Initial belief: rover at the start cell, each rock good independently w.p. 0.5.

Layouts: (7, 8) and (11, 11) use the standard ones of the table in benchmarks.md. Any other
size starts at ``(0, n // 2)`` and draws ``k`` distinct rock cells uniformly over the grid (the
start cell is not excluded) from a generator seeded with the model's seed: the
layout is fixed for the model's lifetime and known to the planner, so it is a model attribute
(:attr:`RockSample.rock_positions`), not a per-episode task.
"""
from __future__ import annotations

import math

import torch
from tensordict import TensorDict
from torchrl.data import Binary, Categorical, Composite

from torchrl_voila.envs.model import POMDPModel
from torchrl_voila.envs.validation import check_discount, check_number

__all__ = ["RockSample"]

NORTH, EAST, SOUTH, WEST, SAMPLE = 0, 1, 2, 3, 4
FIRST_CHECK = 5
BAD, GOOD, NONE = 0, 1, 2

EXIT_REWARD = 10.0
#: Leaf heuristics: ``"tour"`` (the default: greedy full-information tour, optimistic) or
#: ``"exit"`` (walk east at once: DESPOT's lower bound, which assumes no information). With
#: VOPP's leaf bound (``leaf_value_bound``) the tour is the better leaf: 17.4 against 15.2 at
#: 0.1 s/step over 50 episodes (docs/results.md). Without it, a leaf that takes the rocks'
#: states for granted makes one more CHECK always look better than leaving (9.8, most
#: episodes running the full 90 steps). ``"mdp"`` is the exact full-information optimum (the
#: tour's best order), a table lookup instead of the tour's loop over the rocks. The tour
#: spends ``tour_check_steps`` (default 2) more steps at each rock: with VOPP's common
#: particles 20.55 against 18.79 with 0 at 8 iterations per step over seeds 0-49
#: (docs/results.md 'RockSample(7, 8) toward 18 / 20').
HEURISTICS = ("exit", "tour", "mdp")
#: ``heuristic="mdp"`` (the exact fully observable optimum, one table lookup) is built for at
#: most this many rocks (its table holds ``n * n * 2 ** k`` values).
MAX_MDP_ROCKS = 12
ILLEGAL_REWARD = -100.0
GOOD_ROCK_REWARD = 10.0
BAD_ROCK_REWARD = -10.0
#: Commitment options (VOPP's ``belief_leaf``) are the ``2 ** k`` subsets of rocks, declared
#: only up to this many rocks (the tree stores one sum per option and node).
MAX_OPTION_ROCKS = 8

#: Standard layouts (benchmarks.md section 3): size -> (start (x, y), rock cells (x, y)).
STANDARD_LAYOUTS = {
    (7, 8): ((0, 3), ((2, 0), (0, 1), (3, 1), (6, 3), (2, 4), (3, 4), (5, 5), (1, 6))),
    (11, 11): (
        (0, 5),
        ((0, 3), (0, 7), (1, 8), (2, 4), (3, 3), (3, 8), (4, 3), (5, 8), (6, 1), (9, 3), (9, 9)),
    ),
}


class RockSample(POMDPModel):
    """The RockSample(n, k) problem.

    State keys: ``"position"`` (``int64[2]``, the rover's ``(x, y)``), ``"rocks"``
    (``bool[k]``, True = good) and ``"exited"`` (``bool``, the absorbing terminal state;
    stepping it gives reward 0, observation NONE, ``terminated=True``).

    Args:
        n: grid side.
        k: number of rocks.
        discount: discount factor (DESPOT default 0.95).
        max_episode_steps: truncation length (DESPOT ``sim_len`` 90).
        half_efficiency_distance: distance at which a CHECK is right with probability 0.75.
        heuristic: leaf value: ``"tour"`` (default: the greedy full-information tour of
            :meth:`_leaf_value`), ``"mdp"`` (the fully observable optimum, the best order of
            the good rocks: one table lookup, :meth:`_mdp_values`; ``k <= 12``) or ``"exit"``
            (walk east at once, ``10 * gamma ** (n - 1 - x)``).
        tour_check_steps: with ``heuristic="tour"``, the tour spends this many more steps at
            each rock before sampling it (the CHECKs a rover that does not know the rock would
            make): a less optimistic leaf. Default 2 (measured on RockSample(7, 8) with VOPP,
            docs/results.md 'RockSample(7, 8) toward 18 / 20'); 0: the full-information tour.
        device: where the model's tensors live.
        seed: seed of the model's generator; for non-standard sizes also of the rock layout.

    Examples:
        >>> model = RockSample(7, 8)
        >>> model.num_actions, model.start.tolist(), model.rock_positions[0].tolist()
        (13, [0, 3], [2, 0])
        >>> belief = model.initial_belief(4)
        >>> belief["state", "position"].tolist()
        [[0, 3], [0, 3], [0, 3], [0, 3]]
        >>> td = belief.set("action", torch.full((4,), 3))   # WEST off the grid
        >>> model.step(td)["next", "reward"]
        tensor([-100., -100., -100., -100.])
        >>> empty = belief["state"].clone().set("rocks", torch.zeros(4, 8, dtype=torch.bool))
        >>> round(float(model.leaf_value(empty)[0]), 4)   # walk east and exit: 10 * 0.95 ** 6
        7.3509
    """

    #: moves and samples are exact; only CHECK readings are noisy
    deterministic_dynamics = True

    def __init__(
        self,
        n: int = 7,
        k: int = 8,
        discount: float = 0.95,
        max_episode_steps: int = 90,
        *,
        half_efficiency_distance: float = 20.0,
        heuristic: str = "tour",
        tour_check_steps: int = 2,
        device="cpu",
        seed: int | None = 0,
    ) -> None:
        super().__init__(device=device, seed=seed)
        n = check_number("RockSample", "n", n, low=1, integer=True)
        k = check_number("RockSample", "k", k, low=1, high=n * n, integer=True)
        half_efficiency_distance = check_number(
            "RockSample", "half_efficiency_distance", half_efficiency_distance, low=0, low_open=True
        )
        if heuristic not in HEURISTICS:
            raise ValueError(f"RockSample: heuristic must be one of {HEURISTICS}, got {heuristic!r}")
        if heuristic == "mdp" and k > MAX_MDP_ROCKS:
            raise ValueError(f"RockSample: heuristic='mdp' tabulates 2 ** k values per cell and is built for "
                             f"k <= {MAX_MDP_ROCKS}, got k = {k}; use heuristic='tour'")
        self.heuristic = heuristic
        self.tour_check_steps = check_number("RockSample", "tour_check_steps", tour_check_steps, low=0, integer=True)
        self.n, self.k = n, k
        self.discount = check_discount("RockSample", discount)
        self.max_episode_steps = check_number("RockSample", "max_episode_steps", max_episode_steps, low=1, integer=True)
        self.half_efficiency_distance = half_efficiency_distance

        if (n, k) in STANDARD_LAYOUTS:
            start, rocks = STANDARD_LAYOUTS[(n, k)]
            start, rocks = torch.tensor(start), torch.tensor(rocks)
        else:
            # A private CPU generator: the layout depends only on the seed, not on the device
            # or on how much of the model's own stream was consumed.
            layout_gen = torch.Generator().manual_seed(self.generator.initial_seed())
            cells = torch.randperm(n * n, generator=layout_gen)[:k]
            start = torch.tensor([0, n // 2])
            rocks = torch.stack([cells // n, cells % n], dim=-1)
        #: Start cell ``(x, y)``, ``int64[2]``.
        self.start = start.long().to(self.device)
        #: Rock cells ``(x, y)``, ``int64[k, 2]``.
        self.rock_positions = rocks.long().to(self.device)
        # Cell -> rock id (-1 for none), indexed by x * n + y: SAMPLE looks its rock up in O(1).
        rock_at_cell = torch.full((n * n,), -1, dtype=torch.long)
        rock_at_cell[rocks[:, 0] * n + rocks[:, 1]] = torch.arange(k)
        self.rock_at_cell = rock_at_cell.to(self.device)
        # (dx, dy) of every action: the four moves, zero for SAMPLE and the CHECKs.
        move_delta = torch.zeros(FIRST_CHECK + k, 2, dtype=torch.long)
        move_delta[[NORTH, EAST, SOUTH, WEST]] = torch.tensor([[0, 1], [1, 0], [0, -1], [-1, 0]])
        self._move_delta = move_delta.to(self.device)
        # Leaf-heuristic tables (int32: small, and fast on CPU and CUDA).
        rock_xy = self.rock_positions.to(torch.int32)
        self._rock_xy = rock_xy
        self._rock_x = rock_xy[:, 0].float()
        self._rock_ids = torch.arange(k, dtype=torch.int32, device=self.device)
        between = (rock_xy.unsqueeze(1) - rock_xy.unsqueeze(0)).abs().sum(-1, dtype=torch.int32)
        self._rock_to_rock_key = between * k + self._rock_ids
        self._no_rock_key = torch.tensor(2 * n * k + k, dtype=torch.int32, device=self.device)
        #: ``2 ** k`` commitment options (rock subsets, :meth:`_leaf_option_values`) for
        #: ``k <= MAX_OPTION_ROCKS``, else 0 (none declared).
        self.num_leaf_options = 2**k if k <= MAX_OPTION_ROCKS else 0
        if self.num_leaf_options:
            self._option_rock_discount, self._option_exit_discount = self._option_tour_discounts()
        if heuristic == "mdp":
            self._rock_bits = 1 << torch.arange(k, device=self.device)
            self._mdp_value = self._mdp_values().to(self.device)

        dev = self.device
        self.state_spec = Composite(
            position=Categorical(n, shape=(2,), device=dev),
            rocks=Binary(n=k, shape=(k,), device=dev, dtype=torch.bool),
            exited=Categorical(2, shape=(), device=dev, dtype=torch.bool),
            device=dev,
        )
        self.action_spec = Categorical(FIRST_CHECK + k, shape=(), device=dev)
        self.observation_spec = Categorical(3, shape=(), device=dev)

    @property
    def name(self) -> str:
        return f"RockSample({self.n},{self.k})"

    # ------------------------------------------------------------------ belief
    def _initial_belief(self, n, task, generator):
        dev = self.device
        rocks = torch.rand(n, self.k, generator=generator, device=dev) < 0.5
        return TensorDict(
            {
                "position": self.start.expand(n, 2).clone(),
                "rocks": rocks,
                "exited": torch.zeros(n, dtype=torch.bool, device=dev),
            },
            batch_size=[n],
            device=dev,
        )

    # ------------------------------------------------------------------ dynamics
    def check_efficiency(self, position: torch.Tensor, rock: torch.Tensor) -> torch.Tensor:
        """Probability that CHECK ``rock`` (``int64[N]``) from ``position`` (``[N, 2]``) is right."""
        delta = (self.rock_positions[rock] - position).float()
        distance = delta.square().sum(-1).sqrt()
        return 0.5 * (1.0 + torch.exp2(-distance / self.half_efficiency_distance))

    def _transition(self, state, action):
        """Deterministic part of a step: ``(next_state, reward, terminated)`` on a flat batch."""
        position, rocks, exited = state["position"], state["rocks"], state["exited"]
        x, y = position[:, 0], position[:, 1]
        # Where each action would take the rover; leaving the grid is the exit (EAST) or illegal.
        target = position + self._move_delta[action]
        outside = ((target < 0) | (target >= self.n)).any(-1)
        leaves = outside & (action == EAST)
        off_grid = outside & ~leaves
        next_position = torch.where((outside | exited).unsqueeze(-1), position, target)

        rock = self.rock_at_cell[x * self.n + y]  # -1 where the rover is on no rock
        sampling = (action == SAMPLE) & ~exited
        on_rock = rock >= 0
        rock_index = rock.clamp(min=0)
        rows = torch.arange(action.shape[0], device=self.device)
        rock_bit = rocks[rows, rock_index]
        rock_good = rock_bit & on_rock
        # SAMPLE turns a good rock bad (a bad one stays bad): one write per row.
        next_rocks = rocks.clone()
        next_rocks[rows, rock_index] = rock_bit & ~(sampling & on_rock)

        reward = torch.zeros(action.shape[0], device=self.device)
        reward = torch.where(off_grid, ILLEGAL_REWARD, reward)
        reward = torch.where(leaves, EXIT_REWARD, reward)
        sample_reward = torch.where(
            on_rock, torch.where(rock_good, GOOD_ROCK_REWARD, BAD_ROCK_REWARD), ILLEGAL_REWARD
        )
        reward = torch.where(sampling, sample_reward, reward)
        reward = torch.where(exited, 0.0, reward)
        next_exited = exited | leaves
        next_state = TensorDict(
            {"position": next_position, "rocks": next_rocks, "exited": next_exited},
            batch_size=state.batch_size,
            device=self.device,
        )
        # A separate tensor: callers may write into the state in place.
        return next_state, reward, next_exited.clone()

    def _step(self, state, action, generator):
        n = action.shape[0]
        next_state, reward, terminated = self._transition(state, action)
        checking = (action >= FIRST_CHECK) & ~state["exited"]
        rock = (action - FIRST_CHECK).clamp(0, self.k - 1)
        truth = next_state["rocks"].gather(1, rock.unsqueeze(1)).squeeze(1).long()  # 1 GOOD, 0 BAD
        correct = torch.rand(n, generator=generator, device=self.device) < self.check_efficiency(
            next_state["position"], rock
        )
        reading = torch.where(correct, truth, 1 - truth)
        observation = torch.where(checking, reading, torch.full_like(reading, NONE))
        return TensorDict(
            {"state": next_state, "observation": observation, "reward": reward, "terminated": terminated},
            batch_size=[n],
            device=self.device,
        )

    def reward_and_termination(self, state, action, next_state):
        """Reward of ``(state, action)`` and whether ``next_state`` is the exited state."""
        _, reward, _ = self._transition(state, action)
        return reward, next_state["exited"].clone()

    def _observation_log_prob(self, next_state, action, observation):
        # A CHECK (from a non-exited state; CHECK does not move, so next_state is on the map)
        # reports the rock bit of next_state w.p. eff; every other action reports NONE.
        checking = (action >= FIRST_CHECK) & ~next_state["exited"]
        rock = (action - FIRST_CHECK).clamp(0, self.k - 1)
        truth = next_state["rocks"].gather(1, rock.unsqueeze(1)).squeeze(1).long()
        eff = self.check_efficiency(next_state["position"], rock)
        p_check = torch.where(observation == truth, eff, 1.0 - eff) * (observation != NONE)
        p_none = (observation == NONE).float()
        return torch.where(checking, p_check, p_none).log()

    def _observation_key(self, observation):
        return observation.long()

    @property
    def num_observation_keys(self) -> int:
        return 3

    # ------------------------------------------------------------------ heuristic
    @property
    def leaf_value_bound(self) -> str:
        """``"lower"`` for ``"exit"`` (a policy any belief can follow); ``"upper"`` for
        ``"tour"``, which takes the rocks' states for granted (approximately: it is the greedy
        tour, so where the greedy order is far from the best one it can fall below; and with
        ``tour_check_steps > 0`` it charges steps for CHECKs that a rover knowing the rocks would
        not make, so it is a declared cap rather than a strict bound: the cap is what was
        measured, docs/results.md 'RockSample(7, 8) toward 18 / 20')."""
        return "lower" if self.heuristic == "exit" else "upper"  # "mdp": exactly the full-information optimum

    def _option_tour_discounts(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Per cell ``x * n + y`` and rock subset ``S`` (bit ``r`` of the option id: rock ``r``
        is in ``S``): the discount at which the option's tour samples each rock
        (``float32[n * n, 2 ** k, k]``, 0 for rocks outside ``S``) and at which it exits
        (``float32[n * n, 2 ** k]``).

        The tour walks (Manhattan) from the cell to the nearest unvisited rock of ``S`` (ties
        by rock id), samples it, repeats until ``S`` is done, then walks east and exits: a
        SAMPLE reached after ``t`` steps is discounted by ``gamma ** t``, as is the exit's
        EAST step from ``x = n - 1``. Batched over every (cell, subset) pair; the loop runs
        over the ``k`` picks only.
        """
        n, k, gamma, dev = self.n, self.k, self.discount, self.device
        cells = torch.arange(n * n, device=dev)
        subsets = torch.arange(2**k, device=dev)
        in_subset = (subsets.unsqueeze(1) >> torch.arange(k, device=dev)) & 1 == 1  # [2^k, k]
        position = torch.stack([cells // n, cells % n], -1).to(torch.int32)  # [n*n, 2]
        distance = (self._rock_xy - position.unsqueeze(1)).abs().sum(-1, dtype=torch.int32)
        key = (distance * k + self._rock_ids).unsqueeze(1).expand(-1, 2**k, -1).reshape(-1, k)
        remaining = in_subset.expand(n * n, -1, -1).reshape(-1, k)
        rows = remaining.shape[0]
        x = position[:, 0].float().repeat_interleave(2**k)
        rock_discount = torch.zeros(rows, k, device=dev)
        for has_rock, nearest, sample_step, elapsed, x in self._tour_picks(remaining, key, x, check_steps=0):
            rock_discount[torch.arange(rows, device=dev), nearest] += torch.where(has_rock, gamma**sample_step, 0.0)
        exit_discount = gamma ** (elapsed + (n - 1) - x)
        return rock_discount.reshape(n * n, 2**k, k), exit_discount.reshape(n * n, 2**k)

    def _mdp_values(self) -> torch.Tensor:
        """The fully observable optimum, ``float32[n * n, 2 ** k]``: the value of cell
        ``x * n + y`` when the rocks of set ``G`` (bit ``r`` = rock ``r`` good) are good and
        known, not exited.

        With the rocks known, CHECKs are worthless and a bad rock is never sampled, so the
        optimum visits some of the good rocks in some order (Manhattan walks), samples each
        and walks east to exit: ``V(c, G) = max(10 gamma^(n-1-x_c), max_{i in G} gamma^d(c, i)
        (10 + gamma V(rock i, G - i)))``. A dynamic programme over the sets by size (``k``
        vectorised layers), then one layer for every cell.

        Examples:
            >>> model = RockSample(7, 8, heuristic="mdp")
            >>> table = model._mdp_values()
            >>> table.shape, round(float(table[0 * 7 + 3, 0]), 4)   # no good rock: walk east, 10 * 0.95 ** 6
            (torch.Size([49, 256]), 7.3509)
            >>> round(float(table[1 * 7 + 6, 1 << 7]), 4)   # on good rock 7 at (1, 6): sample, walk east
            17.3509
        """
        n, k, gamma = self.n, self.k, self.discount
        rock_xy = self.rock_positions.cpu().long()
        sets = torch.arange(2**k)
        members = (sets.unsqueeze(1) >> torch.arange(k)) & 1 == 1  # [2^k, k]
        without = sets.unsqueeze(1) ^ (1 << torch.arange(k))  # [2^k, k]: G - i (for i in G)
        size = members.sum(-1)

        def best(distance, exit_value, after_rock):
            # distance [M, k] to each rock, exit_value [M]; after_rock [2^k, k] = V(rock i, G - i).
            via = gamma ** distance.double().unsqueeze(1) * (GOOD_ROCK_REWARD + gamma * after_rock)  # [M, 2^k, k]
            via = torch.where(members, via, -math.inf).amax(-1)
            return torch.maximum(via, exit_value.double().unsqueeze(1).expand_as(via))

        rock_exit = EXIT_REWARD * gamma ** (n - 1 - rock_xy[:, 0]).double()
        between = (rock_xy.unsqueeze(1) - rock_xy.unsqueeze(0)).abs().sum(-1)  # [k, k]
        at_rock = rock_exit.unsqueeze(1).repeat(1, 2**k)  # V(rock j, G): size 0 is the exit
        for layer in range(1, k + 1):  # V(rock j, G) for |G| = layer from the sets one smaller
            after = at_rock.gather(1, without.T).T  # [G, i] = V(rock i, G - i)
            at_rock = torch.where(size == layer, best(between, rock_exit, after), at_rock)
        cells = torch.arange(n * n)
        cell_xy = torch.stack([cells // n, cells % n], -1)
        distance = (rock_xy.unsqueeze(0) - cell_xy.unsqueeze(1)).abs().sum(-1)  # [n*n, k]
        after = at_rock.gather(1, without.T).T
        return best(distance, EXIT_REWARD * gamma ** (n - 1 - cell_xy[:, 0]).double(), after).float()

    def _leaf_option_values(self, state):
        """``[N, 2 ** k]``: option ``S`` (a rock subset, bit ``r`` = rock ``r``) walks a
        nearest-neighbour tour through the rocks of ``S`` from the rover's cell, samples each
        (+10 if the state has it good, -10 if bad, as an already sampled rock is), then walks
        east and exits (+10); its discounted return on the state (tables of
        :meth:`_option_tour_discounts`). A policy followable without information: on a
        belief, option ``S``'s mean values the rocks of ``S`` at their probability of being
        good, where the ``"tour"`` leaf samples each particle's own good rocks. ``S = {}``
        is the exit leaf. Exited states: 0.

        Examples:
            >>> model = RockSample(7, 8)
            >>> state = model.initial_belief(2)["state"]
            >>> state["rocks"] = torch.tensor([[True] * 8, [False] * 8])
            >>> values = model.leaf_option_values(state)
            >>> values.shape, round(float(values[1, 0]), 4), round(float(values[1].max()), 4)
            (torch.Size([2, 256]), 7.3509, 7.3509)
        """
        cell = state["position"][:, 0] * self.n + state["position"][:, 1]
        sign = torch.where(state["rocks"], GOOD_ROCK_REWARD, BAD_ROCK_REWARD)  # [N, k]
        rocks = torch.bmm(self._option_rock_discount[cell], sign.unsqueeze(-1)).squeeze(-1)
        values = rocks + EXIT_REWARD * self._option_exit_discount[cell]
        return torch.where(state["exited"].unsqueeze(-1), 0.0, values)

    def _leaf_value(self, state, depth, generator):
        """``heuristic="exit"``: walk east at once. ``"mdp"``: the fully observable optimum
        (DESPOT's "MDP" bound, :meth:`_mdp_values`). ``"tour"``: greedy full-information tour
        ("APPROX" in DESPOT), best truncation.

        In a particle the rock states are known, so the rover can follow this executable
        policy: repeatedly walk (Manhattan) to the nearest remaining good rock and sample it;
        at some point walk east and exit. Its discounted return is computed for every
        stopping point ``j = 0..k`` (exit right after the j-th greedy pick) and the best one
        is taken. It is the exact return of a feasible policy when the rock states are
        known: never below walking east at once (DESPOT's "EAST" lower bound), never above
        the fully observable optimum ("MDP" upper bound). Against the POMDP value it is
        optimistic by the value of the information it takes for granted and pessimistic
        where the greedy order is suboptimal. Exited states are worth 0. ``depth`` is not
        used: the value counts from the leaf onwards.
        """
        gamma, k = self.discount, self.k
        last = self.n - 1
        if self.heuristic == "exit":
            return torch.where(state["exited"], 0.0, EXIT_REWARD * gamma ** (last - state["position"][:, 0].float()))
        if self.heuristic == "mdp":
            cell = state["position"][:, 0] * self.n + state["position"][:, 1]
            good = (state["rocks"].long() * self._rock_bits).sum(-1)
            return torch.where(state["exited"], 0.0, self._mdp_value.view(-1)[cell * 2**k + good])
        position = state["position"].to(torch.int32)
        remaining = state["rocks"]
        # Tie-break keys distance * k + rock id (unique per row, so the nearest rock is the same
        # on every device): from the rover's cell now, and from rock to rock after each pick.
        distance = (self._rock_xy - position.unsqueeze(1)).abs().sum(-1, dtype=torch.int32)  # [N, k]
        key = distance * k + self._rock_ids
        x = position[:, 0].float()
        collected = torch.zeros_like(x)  # discounted rock rewards so far
        best = EXIT_REWARD * gamma ** (last - x)  # j = 0: exit at once
        for has_rock, _, sample_step, elapsed, x in self._tour_picks(remaining, key, x, self.tour_check_steps):
            collected = torch.where(has_rock, collected + GOOD_ROCK_REWARD * gamma**sample_step, collected)
            best = torch.maximum(best, collected + EXIT_REWARD * gamma ** (elapsed + last - x))
        return torch.where(state["exited"], 0.0, best)

    def _tour_picks(self, remaining: torch.Tensor, key: torch.Tensor, x: torch.Tensor, check_steps: int):
        """The picks of the nearest-neighbour tour through the ``remaining`` rocks (``bool[N, k]``,
        not modified), batched over rows: ``k`` times ``(has_rock, nearest, sample_step, elapsed,
        x)``, ``[N]`` each. ``key`` (``[N, k]``, ``distance * k + rock id``: unique per row, so the
        nearest rock is the same on every device) is from the start cell; ``x`` the start column.
        Each pick walks to the nearest remaining rock, spends ``check_steps`` more steps and
        SAMPLEs it on step ``sample_step``; ``elapsed`` (steps taken after the SAMPLE) and ``x``
        are where the tour then stands. A row without a rock left stays put (``has_rock``
        False). The loop runs over the ``k`` picks only, with no early exit (it would cost a
        device sync per pick and rarely triggers on a large batch)."""
        k = self.k
        remaining = remaining.clone()
        elapsed = torch.zeros_like(x)
        for _ in range(k):
            nearest_key = torch.where(remaining, key, self._no_rock_key).amin(-1)
            has_rock = nearest_key < self._no_rock_key
            nearest = torch.where(has_rock, nearest_key % k, 0).long()
            sample_step = elapsed + (nearest_key // k).float() + check_steps
            elapsed = torch.where(has_rock, sample_step + 1.0, elapsed)
            x = torch.where(has_rock, self._rock_x[nearest], x)
            remaining &= self._rock_ids != nearest.unsqueeze(1)  # rows without a rock have none left
            key = self._rock_to_rock_key[nearest]
            yield has_rock, nearest, sample_step, elapsed, x
