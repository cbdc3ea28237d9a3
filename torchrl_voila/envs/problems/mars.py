"""Multi-Agent RockSample MARS(n, m) (Cai et al. 2018), VOPP convention (benchmarks.md section 2).

Two cooperating rovers on an ``n x n`` grid know where ``m`` rocks lie but not which are
good. Positions are ``(x, y)``: x is the east-west axis (EAST = x+1, the exit edge is
x = n-1), y the other one (NORTH = y-1, SOUTH = y+1). Agent 0 starts at ``(0, n//2 + 1)``,
agent 1 at ``(0, n//2 - 1)``.

* Per-agent actions: 0 EAST, 1 NORTH, 2 SOUTH, 3 WEST, 4 SAMPLE, ``5 + i`` CHECK rock i; the
  joint action id is ``a0 * (5 + m) + a1`` (``|A| = (5 + m) ** 2``).
* Per-agent observations: 0 NONE, 1 BAD, 2 GOOD; the observation is the pair ``int64[2]``,
  its discrete id ``o0 * 3 + o1`` (9 ids).
* Moves are deterministic; agents may share a cell. EAST from x = n-1 pays +10 and the agent
  leaves the map (position ``(-1, -1)``); from then on its actions are ignored, pay 0 and
  observe NONE. NORTH/SOUTH/WEST off the grid pay -100 and the agent stays.
* SAMPLE on a rock pays +10 if good (it turns bad), -10 if bad; elsewhere -100.
* CHECK i pays 0 and reports rock i's true state w.p. ``0.5 * (1 + 2 ** (-d / 20))``, d the
  Euclidean agent-rock distance, with independent noise per agent.
* Order within a step: both moves, then agent 0's SAMPLE, then agent 1's (both sampling the
  same good rock: +10 then -10), then both CHECKs (they see this step's samples).
* Terminal when both agents have exited. Discount 0.983.
* Rock positions are the episode's *task*: m distinct cells drawn uniformly at every reset,
  the two start cells excluded; each rock is good w.p. 0.5 in the initial belief.

Episode length: 90 steps for n <= 20 and ``17 * n - 250`` beyond (the VOPP lengths, 90 for
MARS(20, 20) and 600 for MARS(50, 50), joined by a straight line).
"""
from __future__ import annotations

import math

import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite

from torchrl_voila.envs.model import POMDPModel
from torchrl_voila.envs.validation import check_discount, check_number

__all__ = ["MARS", "default_episode_steps"]

NUM_AGENTS = 2
EAST, NORTH, SOUTH, WEST, SAMPLE = 0, 1, 2, 3, 4
FIRST_CHECK = 5
NONE, BAD, GOOD = 0, 1, 2
#: ``last_action`` of a state no action has led into yet.
NO_ACTION = -1
#: Agent coordinate once it has left the map.
EXITED = -1

EXIT_REWARD = 10.0
ILLEGAL_REWARD = -100.0
GOOD_ROCK_REWARD = 10.0
BAD_ROCK_REWARD = -10.0
HALF_EFFICIENCY_DISTANCE = 20.0

# VOPP's ``_greedy_heuristic_simple`` constants (benchmarks.md section 2).
HEURISTIC_ROCK_VALUE = 12.0
HEURISTIC_SENSE_PENALTY = 1.0
HEURISTIC_SENSE_HINGE = 2
#: Leaf heuristics: VOPP's (benchmarks.md; the default) and an exit-aware variant. On
#: MARS(20, 20) at 1 s/step (2,000 simulations, a handful of episodes) VOPP's scored 48.6
#: against 40.9: the variant is kept as an option, not the default.
HEURISTICS = ("vopp", "rock_then_exit")


def default_episode_steps(n: int) -> int:
    """Episode length of MARS(n, .): 90 up to n = 20, then a line through 600 at n = 50.

    Examples:
        >>> [default_episode_steps(n) for n in (5, 20, 36, 50, 60)]
        [90, 90, 362, 600, 770]
    """
    return max(90, 17 * int(n) - 250)


def _lookup(table: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``table[index]`` for a 1-d table (index_select: much faster than advanced indexing)."""
    return table.index_select(0, index.reshape(-1).long()).view(index.shape)


class MARS(POMDPModel):
    """The Multi-Agent RockSample MARS(n, m) problem.

    State keys (per simulation): ``"agent_x"``, ``"agent_y"`` (``int16[2]``, -1 once the
    agent has exited), ``"rock_good"`` (``bool[m]``), ``"last_action"`` (``int16[2]``, the
    per-agent actions that led into the state, -1 at the start; the leaf heuristic's
    sense-far penalty reads it), and the episode's rock layout ``"rock_x"``, ``"rock_y"``
    (``int16[m]``, copied from the task; :meth:`step` passes the same tensors through).
    Task: ``"rock_positions"`` (``int16[m, 2]``, rock i at ``(x, y)``).

    Args:
        n: grid side (at least 3, so that both start cells lie on the grid).
        m: number of rocks (1 to ``n * n - 2``).
        discount: discount factor.
        max_episode_steps: truncation length; default :func:`default_episode_steps`.
        device: where the model's tensors live.
        seed: seed of the model's generator.

    Examples:
        >>> model = MARS(5, 3, seed=0)
        >>> model.num_actions, model.num_observation_keys, model.max_episode_steps
        (64, 9, 90)
        >>> task = TensorDict({"rock_positions": torch.tensor([[1, 3], [2, 2], [4, 0]], dtype=torch.int16)})
        >>> belief = model.initial_belief(4, task=task)
        >>> belief["state", "agent_y"][0].tolist()
        [3, 1]
        >>> east_and_west = model.encode_action(torch.tensor(EAST), torch.tensor(WEST))
        >>> out = model.step(belief.set("action", east_and_west.expand(4)))
        >>> out["next", "reward"].tolist()          # agent 1 bumps into the west edge
        [-100.0, -100.0, -100.0, -100.0]
        >>> out["next", "state", "agent_x"][0].tolist()
        [1, 0]
    """

    #: the rock positions are the task's: a step never moves them
    state_leaf_roles = {"rock_x": "static", "rock_y": "static"}
    #: moves and samples are exact; only CHECK readings are noisy
    deterministic_dynamics = True

    def __init__(
        self,
        n: int = 20,
        m: int = 20,
        discount: float = 0.983,
        max_episode_steps: int | None = None,
        *,
        heuristic: str = "vopp",
        device="cpu",
        seed: int | None = 0,
    ) -> None:
        super().__init__(device=device, seed=seed)
        if heuristic not in HEURISTICS:
            raise ValueError(f"heuristic must be one of {HEURISTICS}, got {heuristic!r}")
        self.heuristic = heuristic
        # n >= 3: the two start cells are (0, n//2 +- 1); m rocks leave the start cells free.
        n = check_number("MARS", "n", n, low=3, integer=True)
        m = check_number("MARS", "m", m, low=1, high=n * n - NUM_AGENTS, integer=True)
        self.n, self.m = n, m
        self.discount = check_discount("MARS", discount)
        self.max_episode_steps = (
            default_episode_steps(n) if max_episode_steps is None
            else check_number("MARS", "max_episode_steps", max_episode_steps, low=1, integer=True)
        )
        self.num_agent_actions = FIRST_CHECK + m
        dev = self.device

        coord = dict(dtype=torch.int16, device=dev)
        self.state_spec = Composite(
            agent_x=Bounded(EXITED, n - 1, shape=(NUM_AGENTS,), **coord),
            agent_y=Bounded(EXITED, n - 1, shape=(NUM_AGENTS,), **coord),
            rock_good=Categorical(2, shape=(m,), dtype=torch.bool, device=dev),
            last_action=Bounded(NO_ACTION, self.num_agent_actions - 1, shape=(NUM_AGENTS,), **coord),
            rock_x=Bounded(0, n - 1, shape=(m,), **coord),
            rock_y=Bounded(0, n - 1, shape=(m,), **coord),
            device=dev,
        )
        self.task_spec = Composite(rock_positions=Bounded(0, n - 1, shape=(m, 2), **coord), device=dev)
        self.action_spec = Categorical(self.num_agent_actions**2, shape=(), device=dev)
        self.observation_spec = Categorical(3, shape=(NUM_AGENTS,), dtype=torch.long, device=dev)

        #: Start cells ``(x, y)`` of agents 0 and 1.
        self.start = torch.tensor([[0, n // 2 + 1], [0, n // 2 - 1]], **coord)
        # One lookup table indexed by joint action id: a single index_select per step yields
        # both agents' actions, move offsets and CHECK targets (integer division and advanced
        # indexing of int64 tensors are among the slowest small ops on CPU).
        per_agent = torch.arange(self.num_agent_actions)
        dx = torch.zeros(self.num_agent_actions, dtype=torch.int16)
        dy = torch.zeros(self.num_agent_actions, dtype=torch.int16)
        dx[EAST], dx[WEST], dy[NORTH], dy[SOUTH] = 1, -1, -1, 1
        checked_rock = torch.where(per_agent >= FIRST_CHECK, per_agent - FIRST_CHECK, -1).to(torch.int16)
        agent_table = torch.stack((per_agent.to(torch.int16), dx, dy, checked_rock), 0)  # [4, 5 + m]
        joint = torch.arange(self.num_agent_actions**2)
        first, second = joint // self.num_agent_actions, joint % self.num_agent_actions
        #: ``[|A|, 4, 2]``: (per-agent action, dx, dy, CHECKed rock or -1) x (agent 0, agent 1).
        self._joint_action_table = torch.stack((agent_table[:, first].T, agent_table[:, second].T), -1).to(dev)
        # CHECK efficiency by (|dx|, |dy|), flattened as |dx| * (n + 1) + |dy|; side n + 1 so an
        # exited agent's (-1, -1) stays in range (its entry is never used).
        offsets = torch.arange(n + 1, dtype=torch.float64)
        distance = torch.sqrt(offsets[:, None] ** 2 + offsets[None, :] ** 2)
        efficiency = 0.5 * (1.0 + torch.pow(2.0, -distance / HALF_EFFICIENCY_DISTANCE))
        self._efficiency = efficiency.reshape(-1).to(device=dev, dtype=torch.float32)
        # Leaf heuristic tables by Manhattan distance d. Bad rocks sit at distance >= 4n (more
        # than any distance from a cell or from (-1, -1)); entry 4n stands for "no good rock".
        self._far_distance = 4 * n
        powers = self.discount ** torch.arange(self._far_distance + 1, dtype=torch.float64)
        rock_term = HEURISTIC_ROCK_VALUE * powers
        rock_term[0] = max(HEURISTIC_ROCK_VALUE * self.discount, GOOD_ROCK_REWARD)
        rock_term[self._far_distance] = 0.0
        self._rock_term = rock_term.to(device=dev, dtype=torch.float32)
        self._exit_term = (EXIT_REWARD * powers[:n]).to(device=dev, dtype=torch.float32)
        # "rock_then_exit": gamma^d by Manhattan distance (0 at the far entry), and the
        # discounted exit bonus 1 + gamma^(n - x_rock) of a rock's column.
        discount_power = powers.clone()
        discount_power[self._far_distance] = 0.0
        self._discount_power = discount_power.to(device=dev, dtype=torch.float32)
        self._rock_exit_bonus = (1.0 + powers[1 : n + 1].flip(0)).to(device=dev, dtype=torch.float32)

    # ------------------------------------------------------------------ joint action / observation
    def encode_action(self, agent0: torch.Tensor, agent1: torch.Tensor) -> torch.Tensor:
        """Joint action id ``a0 * (5 + m) + a1`` (``int64``)."""
        return agent0.long() * self.num_agent_actions + agent1.long()

    def decode_action(self, action: torch.Tensor) -> torch.Tensor:
        """Per-agent actions ``int64[..., 2]`` of joint action ids ``action``."""
        action = action.long()
        return torch.stack((action // self.num_agent_actions, action % self.num_agent_actions), -1)

    def _action_facts(self, action):
        """Per-agent ``(action, dx, dy, checked rock or -1)``, each ``int16[N, 2]``."""
        facts = self._joint_action_table.index_select(0, action.reshape(-1).long())
        return facts.unbind(1)

    def _observation_key(self, observation):
        return observation[:, 0].long() * 3 + observation[:, 1].long()

    @property
    def num_observation_keys(self) -> int:
        return 9

    # ------------------------------------------------------------------ tasks and belief
    def _sample_task(self, num_tasks, generator):
        # m distinct cells, start cells excluded: the m smallest of iid uniform keys per cell
        # form a uniformly random ordered subset (one batched topk, no rejection loop).
        cells = self.n * self.n
        keys = torch.rand(num_tasks, cells, generator=generator, device=self.device)
        start_cells = (self.start[:, 0].long() * self.n + self.start[:, 1].long())
        keys[:, start_cells] = 2.0
        chosen = keys.topk(self.m, dim=-1, largest=False).indices
        positions = torch.stack((chosen // self.n, chosen % self.n), -1).to(torch.int16)
        return TensorDict({"rock_positions": positions}, batch_size=[num_tasks], device=self.device)

    def _initial_belief(self, num, task, generator):
        rocks = task["rock_positions"]  # [num, m, 2]: the task, already repeated per particle
        start = self.start
        return TensorDict(
            {
                "agent_x": start[:, 0].expand(num, NUM_AGENTS).clone(),
                "agent_y": start[:, 1].expand(num, NUM_AGENTS).clone(),
                "rock_good": torch.rand(num, self.m, generator=generator, device=self.device) < 0.5,
                "last_action": torch.full((num, NUM_AGENTS), NO_ACTION, dtype=torch.int16, device=self.device),
                "rock_x": rocks[..., 0].to(torch.int16).contiguous(),
                "rock_y": rocks[..., 1].to(torch.int16).contiguous(),
            },
            batch_size=[num],
            device=self.device,
        )

    # ------------------------------------------------------------------ dynamics
    def _transition(self, state, action):
        """Deterministic part of a step: next coordinates, rock bits, reward, per-agent actions.

        Returns ``(agent_x, agent_y, rock_good, reward, (agent_actions, checked_rock), active)``
        with ``active`` the agents on the map *before* the step.
        """
        agent_actions, move_x, move_y, checked_rock = self._action_facts(action)
        x, y = state["agent_x"], state["agent_y"]
        rock_x, rock_y, good = state["rock_x"], state["rock_y"], state["rock_good"]
        n = self.n
        active = x >= 0

        # 1. Both moves. Only EAST can leave through x = n-1; any other off-grid move is illegal.
        target_x = x + move_x
        target_y = y + move_y
        exits = active & (target_x >= n)
        illegal = active & ((target_x < 0) | (target_y < 0) | (target_y >= n))
        stay = ~active | illegal
        next_x = torch.where(stay, x, target_x).masked_fill_(exits, EXITED)
        next_y = torch.where(stay, y, target_y).masked_fill_(exits, EXITED)
        move_reward = exits * EXIT_REWARD + illegal * ILLEGAL_REWARD  # [N, 2]
        reward = move_reward[:, 0] + move_reward[:, 1]  # column sums: reductions over 2 are slow

        # 2. SAMPLE, agent 0 before agent 1. Only the (simulation, agent) pairs that sample
        # are matched against the rocks: comparisons and reductions over [N, m] are the
        # expensive ops on CPU, and few simulations sample at once.
        sampling = active & (agent_actions == SAMPLE)
        pairs = sampling.nonzero()  # [K, 2] (simulation, agent), agent 0 first within a simulation
        if pairs.shape[0]:
            sim, agent = pairs.unbind(1)
            cell = next_x[sim, agent] * n + next_y[sim, agent]  # [K]
            rock_cell = rock_x.index_select(0, sim) * n + rock_y.index_select(0, sim)  # [K, m]
            match = rock_cell == cell.unsqueeze(1)
            on_rock = match.any(-1)
            # Rock cells are distinct: an agent stands on at most one rock.
            rock = match.view(torch.uint8).argmax(-1)
            was_good = on_rock & good[sim, rock]
            # Agent 1 on the good rock agent 0 samples in the same step finds it bad.
            same_cell = sampling[:, 0] & sampling[:, 1] & (next_x[:, 0] == next_x[:, 1]) & (next_y[:, 0] == next_y[:, 1])
            hit_good = was_good & ~((agent == 1) & same_cell[sim])
            # -100 off-rock; -100 + 90 = -10 on a bad rock; -10 + 20 = +10 on a good one.
            sample_reward = (
                ILLEGAL_REWARD
                + on_rock * (BAD_ROCK_REWARD - ILLEGAL_REWARD)
                + hit_good * (GOOD_ROCK_REWARD - BAD_ROCK_REWARD)
            )
            reward = reward.index_add_(0, sim, sample_reward)
            good = good.clone()  # the input state is never modified
            good[sim[on_rock], rock[on_rock]] = False
        return next_x, next_y, good, reward, (agent_actions, checked_rock), active

    def _check_efficiency(self, x, y, rock_x, rock_y, rock_index):
        """CHECK efficiency ``[N, 2]`` of each agent at ``(x, y)`` for rock ``rock_index`` (int64)."""
        offset = (x - rock_x.gather(1, rock_index)).abs_().long() * (self.n + 1)
        offset += (y - rock_y.gather(1, rock_index)).abs_()
        return _lookup(self._efficiency, offset)

    def _step(self, state, action, generator):
        next_x, next_y, good, reward, (agent_actions, checked_rock), active = self._transition(state, action)
        rock_x, rock_y = state["rock_x"], state["rock_y"]
        num = action.shape[0]

        # 3. Both CHECKs, on the rock bits after this step's samples, independent noise.
        checking = active & (checked_rock >= 0)
        rock_index = checked_rock.clamp(min=0).long()
        efficiency = self._check_efficiency(next_x, next_y, rock_x, rock_y, rock_index)
        correct = torch.rand(num, NUM_AGENTS, generator=generator, device=self.device) < efficiency
        reports_good = good.gather(1, rock_index) == correct
        observation = (reports_good.long() + BAD).mul_(checking)  # NONE (0) unless checking

        next_state = TensorDict(
            {
                "agent_x": next_x,
                "agent_y": next_y,
                "rock_good": good,
                "last_action": agent_actions,
                "rock_x": rock_x,
                "rock_y": rock_y,
            },
            batch_size=[num],
            device=self.device,
        )
        return TensorDict(
            {
                "state": next_state,
                "observation": observation,
                "reward": reward,
                "terminated": (next_x[:, 0] < 0) & (next_x[:, 1] < 0),
            },
            batch_size=[num],
            device=self.device,
        )

    def reward_and_termination(self, state, action, next_state):
        """Reward (a deterministic function of ``(state, action)``) and both-exited termination."""
        reward = self._transition(state, action)[3]
        exited = next_state["agent_x"] < 0
        return reward, exited[:, 0] & exited[:, 1]

    def _observation_log_prob(self, next_state, action, observation):
        # Exact: per agent, a CHECK of an agent on the map reports the bit right w.p. eff and
        # never NONE; every other agent observes NONE w.p. 1.
        checked_rock = self._action_facts(action)[3]
        x, y = next_state["agent_x"], next_state["agent_y"]
        checking = (x >= 0) & (checked_rock >= 0)
        rock_index = checked_rock.clamp(min=0).long()
        efficiency = self._check_efficiency(x, y, next_state["rock_x"], next_state["rock_y"], rock_index)
        truth_good = next_state["rock_good"].gather(1, rock_index)
        observation = observation.long()
        p_check = torch.where((observation == GOOD) == truth_good, efficiency, 1.0 - efficiency)
        p_check = p_check.masked_fill(observation == NONE, 0.0)
        p = torch.where(checking, p_check, (observation == NONE).float()).log_()
        return p[:, 0] + p[:, 1]

    # ------------------------------------------------------------------ heuristics
    @property
    def leaf_value_bound(self) -> str:
        """``"upper"`` for ``"rock_then_exit"`` (approximately: it takes the rocks' states for
        granted, though it plans only one rock per agent); ``"none"`` for VOPP's heuristic,
        whose constants are neither."""
        return "upper" if self.heuristic == "rock_then_exit" else "none"

    def _leaf_value(self, state, depth, generator):
        if self.heuristic == "rock_then_exit":
            return self._rock_then_exit_value(state)
        return self._vopp_heuristic_value(state)

    def _rock_then_exit_value(self, state):
        """Exit-aware greedy heuristic (``heuristic="rock_then_exit"``; ``depth`` is unused).

        VOPP's heuristic values exiting only once no good rock is left, so a short search
        never sees the +10 exits behind a 20-column walk: on a CPU budget the rovers wander.
        Here each agent on the map is worth the better of exiting now, ``10 gamma^(n-1-x)``,
        and walking to one good rock r (Manhattan d_r), sampling it and then exiting:
        ``10 gamma^d_r (1 + gamma^(n - x_r))``. It is the exact return of a plan that is
        feasible when the particle's rock states are known (two agents may count the same
        rock, the one optimistic bit), minus the same sense-far penalty as VOPP's.
        """
        x, y = state["agent_x"], state["agent_y"]
        rock_x, rock_y, good = state["rock_x"], state["rock_y"], state["rock_good"]
        alive = x >= 0
        far = (~good).to(torch.int16).mul_(self._far_distance)
        bonus = _lookup(self._rock_exit_bonus, rock_x)  # [N, m]: 1 + gamma^(n - x_r)
        columns_to_exit = (self.n - 1 - x).clamp_(0, self.n - 1)
        exit_now = _lookup(self._exit_term, columns_to_exit)  # [N, 2]
        per_agent = []
        for i in range(NUM_AGENTS):  # two agents; every op is over contiguous [N, m]
            distance = (x[:, i : i + 1] - rock_x).abs_().add_((y[:, i : i + 1] - rock_y).abs_()).add_(far)
            distance = distance.clamp_max_(self._far_distance)
            via_rock = (_lookup(self._discount_power, distance) * bonus).amax(-1) * GOOD_ROCK_REWARD
            per_agent.append(torch.maximum(via_rock, exit_now[:, i]) * alive[:, i])
        value = per_agent[0] + per_agent[1]
        return value - self._sense_far_penalty(state, alive)

    def _sense_far_penalty(self, state, alive):
        x, y = state["agent_x"], state["agent_y"]
        last = state["last_action"].long()
        sensing = alive & (last >= FIRST_CHECK)
        target = (last - FIRST_CHECK).clamp_(min=0)
        rock_x, rock_y = state["rock_x"], state["rock_y"]
        sense_distance = (x - rock_x.gather(1, target)).abs_() + (y - rock_y.gather(1, target)).abs_()
        over = (sense_distance - HEURISTIC_SENSE_HINGE).clamp_(min=0) * sensing
        return HEURISTIC_SENSE_PENALTY * (over[:, 0] + over[:, 1])

    def _vopp_heuristic_value(self, state):
        """VOPP's ``_greedy_heuristic_simple`` (benchmarks.md section 2; the default).

        Per agent on the map: ``12 * gamma^d`` to its nearest good rock (Manhattan d;
        ``max(12 gamma, 10)`` at d = 0; 12 in total when both stand on the same good rock),
        minus ``max(0, Manhattan(agent, rock j) - 2)`` if it just CHECKed rock j, plus
        ``10 * gamma^(n-1-x)`` when no good rock is left.
        """
        x, y = state["agent_x"], state["agent_y"]
        rock_x, rock_y, good = state["rock_x"], state["rock_y"], state["rock_good"]
        alive = x >= 0
        # Bad rocks are pushed out of reach; one loop over the two agents keeps every op on
        # contiguous [N, m] tensors (broadcast [N, 2, m] ops are several times slower on CPU).
        far = (~good).to(torch.int16).mul_(self._far_distance)
        nearest = torch.stack(
            [
                (x[:, i : i + 1] - rock_x).abs_().add_((y[:, i : i + 1] - rock_y).abs_()).add_(far).amin(-1)
                for i in range(NUM_AGENTS)
            ],
            -1,
        ).clamp_max_(self._far_distance)  # [N, 2]
        # Even an exited agent's (-1, -1) is within 2n of every rock: "no good rock" is
        # read off agent 0's distance, whether or not it is on the map.
        no_good_rock = nearest[:, 0] == self._far_distance
        rock_term = _lookup(self._rock_term, nearest) * alive
        value = rock_term[:, 0] + rock_term[:, 1]  # column sums: reductions over 2 are slow
        # Both on one good rock: distinct rock cells, so "same rock" is "same cell".
        on_rock = alive & (nearest == 0)
        shared = on_rock[:, 0] & on_rock[:, 1] & (x[:, 0] == x[:, 1]) & (y[:, 0] == y[:, 1])
        value = torch.where(shared, HEURISTIC_ROCK_VALUE, value)
        value = value - self._sense_far_penalty(state, alive)

        columns_to_exit = (self.n - 1 - x).clamp_(0, self.n - 1)
        exit_term = _lookup(self._exit_term, columns_to_exit) * alive
        return value + (exit_term[:, 0] + exit_term[:, 1]) * no_good_rock

    # ------------------------------------------------------------------ rejuvenation
    def _rejuvenate(self, belief, action, observation, prior, generator):
        """Redraw every rock neither CHECKed nor SAMPLEd by an agent on the map in ``action``.

        Each such rock's bit is redrawn in every particle, independently, from its "good"
        frequency in ``prior`` (the pre-update particle set; ``belief`` itself if None). A
        rock counts as sampled where a SAMPLE-ing agent stands on it in the particle. Unlike
        VOPP's code, a CHECK by an agent that has already exited does not protect its rock
        (that action is ignored by the dynamics).
        """
        state = belief["state"]
        prior_state = state if prior is None else prior["state"]
        good = state["rock_good"]  # [B, P, m]
        b, p, m = good.shape
        agent_actions = self.decode_action(action).view(b, 1, NUM_AGENTS)  # same in every particle
        x, y = state["agent_x"], state["agent_y"]  # [B, P, 2]
        alive = x >= 0
        rocks = torch.arange(m, device=self.device)
        kept = torch.zeros(b, p, m, dtype=torch.bool, device=self.device)
        for agent in range(NUM_AGENTS):  # two agents; every op is batched over [B, P, m]
            own = agent_actions[..., agent]  # [B, 1]
            checks = alive[..., agent] & (own >= FIRST_CHECK)  # [B, P]
            kept |= checks.unsqueeze(-1) & ((own - FIRST_CHECK).unsqueeze(-1) == rocks)
            samples = alive[..., agent] & (own == SAMPLE)
            if samples.any():  # the [B, P, m] position match only when someone sampled
                on_rock = (state["rock_x"] == x[..., agent : agent + 1]) & (state["rock_y"] == y[..., agent : agent + 1])
                kept |= on_rock & samples.unsqueeze(-1)
        marginal = prior_state["rock_good"].sum(1, keepdim=True, dtype=torch.float32) / prior_state.batch_size[1]
        redrawn = torch.rand(b, p, m, generator=generator, device=self.device) < marginal
        new_state = state.clone(recurse=False)
        new_state.set("rock_good", torch.where(kept, good, redrawn))
        new_belief = belief.clone(recurse=False)
        new_belief.set("state", new_state)
        return new_belief

    def __repr__(self) -> str:
        return (
            f"MARS(n={self.n}, m={self.m}, num_actions={self.num_actions}, discount={self.discount}, "
            f"max_episode_steps={self.max_episode_steps}, device={self.device})"
        )
