"""``POMCPPlanner``: textbook POMCP (Silver & Veness, NeurIPS 2010), the sequential baseline.

Partially Observable Monte-Carlo Planning runs one simulation at a time from the current
belief: draw a state from the belief particles, descend the history tree choosing actions
by UCB1, ``a* = argmax_a Q(h, a) + c * sqrt(log N(h) / N(h, a))`` (untried actions first),
step the generative model once per level, and when the simulation leaves the tree add one
new history node and estimate its value with a rollout. The return is then backed up along
the path as a running mean. Each history node keeps the states that simulations brought to
it (its particle set, Silver & Veness' ``B(h)``); the root's particle set is the belief
tracked by :class:`~torchrl_voila.modules.BeliefPolicy`.

This is the in-house reference planner: sequential by nature, with a dict-based tree in plain
Python, on the same :class:`~torchrl_voila.envs.POMDPModel` contract as VOPP (each model call
is a flat batch of one, through the model's ``_step`` hook to skip the public method's
validation). A ``[B, P]`` belief is planned row by row: one independent search per row, each
with the full ``time_budget`` (a call with B rows takes about B budgets).

Continuous observations (models without ``observation_key``) use observation progressive
widening as in POMCP-DPW (Sunberg & Kochenderfer, 2018): an action edge gets a new child only
while ``children <= widening_k * N(h, a) ** widening_alpha``; otherwise the simulation joins
an existing child drawn in proportion to its visits plus one, keeping its own simulated state.
"""
from __future__ import annotations

import math
import random
import time

import numpy as np
import torch

from torchrl_voila.envs.validation import NonFiniteModelError, check_budget
from torchrl_voila.modules.belief_policy import BeliefPolicy

__all__ = ["POMCPPlanner", "HistoryNode"]

#: Diagnostics written into the tensordict, one value per belief row.
DIAGNOSTIC_KEYS = ("planning_time", "num_simulations", "num_simulated_steps", "root_value", "tree_size")

#: The search clock (wall time, seconds); a module attribute so tests can drive it.
_clock = time.perf_counter


class HistoryNode:
    """One history ``h`` of the search tree: visit statistics per action and children.

    Attributes:
        visits: ``N(h)``, simulations that passed through ``h``.
        action_visits: ``N(h, a)`` (``int64[|A|]``).
        action_values: ``Q(h, a)``, running mean of the returns after ``a`` (``float64[|A|]``).
        children: ``{action: {observation_key: HistoryNode}}``.
        particles: states (TensorDicts of batch ``[1]``) that simulations brought to ``h``,
            at most ``max_particles`` of them.
    """

    __slots__ = ("visits", "num_tried", "action_visits", "action_values", "children", "particles")

    def __init__(self, num_actions: int) -> None:
        self.visits = 0
        self.num_tried = 0
        self.action_visits = np.zeros(num_actions, dtype=np.int64)
        self.action_values = np.zeros(num_actions, dtype=np.float64)
        self.children: dict[int, dict[int, HistoryNode]] = {}
        self.particles: list = []

    def best_action(self) -> int:
        """The tried action with the highest ``Q(h, a)`` (the executed action at the root)."""
        values = np.where(self.action_visits > 0, self.action_values, -np.inf)
        return int(np.argmax(values))

    def value(self) -> float:
        """``max_a Q(h, a)`` over tried actions (NaN for a node never visited)."""
        if self.num_tried == 0:
            return math.nan
        return float(self.action_values[self.action_visits > 0].max())


class POMCPPlanner(BeliefPolicy):
    """POMCP with UCB1 action selection, particle sets at nodes and rollouts.

    Args:
        model: the POMDP model (planning and belief tracking).
        num_particles: particles of the tracked belief (the root's particle set).
        time_budget: seconds of search per step (wall clock), at most
            :data:`~torchrl_voila.envs.validation.MAX_TIME_BUDGET`; ``None`` for no time limit.
        num_simulations: cap on simulations per step; ``None`` for no cap. With neither
            given, 1,000 simulations. With both, whichever comes first.
        max_depth: depth limit of a simulation (tree plus rollout); default the model's
            ``max_episode_steps``.
        exploration: UCB1 constant ``c``; ``"auto"`` (default) sets it, at every decision,
            to the range ``R_hi - R_lo`` of the simulation returns seen so far in this search,
            the scale Silver & Veness used (1.0 until two returns differ).
        rollout: leaf estimate of a new node: ``"random"`` (default, the textbook uniform
            random rollout of ``rollout_depth`` steps, ``model.random_rollout_value``) or
            ``"heuristic"`` (the model's ``leaf_value``).
        rollout_depth: steps of a random rollout; default ``model.rollout_depth``.
        max_nodes: tree capacity; once full, simulations leaving the tree are evaluated by a
            rollout without adding a node (the search degrades, never fails).
        max_node_particles: states kept per node (0 keeps none).
        widening_k, widening_alpha: observation progressive widening (continuous
            observations only).
        seed: seed of the planner's generator (root sampling, tie breaks, model noise).
        **kwargs: passed to :class:`~torchrl_voila.modules.BeliefPolicy` (``device``,
            ``particle_filter``, keys).

    Diagnostics (each ``[B]``, written next to the action): ``planning_time`` (seconds),
    ``num_simulations``, ``num_simulated_steps`` (model steps in the tree and in random
    rollouts; a heuristic leaf counts none), ``root_value`` (``max_a Q(root, a)``) and
    ``tree_size`` (nodes). After each call, :attr:`last_tree` holds the root
    :class:`HistoryNode` of the last row.

    A NaN or infinite reward or leaf value from the model raises a
    :class:`~torchrl_voila.envs.validation.NonFiniteModelError` naming the model.

    Examples:
        >>> from torchrl_voila.envs import make
        >>> env = make("tiger", seed=0)
        >>> planner = POMCPPlanner(env.model, num_simulations=200, rollout="heuristic", seed=0)
        >>> td = env.rollout(2, policy=planner)
        >>> td["action"][0].item()  # listen first: the belief is uniform
        0
        >>> td["num_simulations"].tolist()
        [200, 200]
    """

    def __init__(
        self,
        model,
        num_particles: int = 10_000,
        *,
        time_budget: float | None = None,
        num_simulations: int | None = None,
        max_depth: int | None = None,
        exploration: float | str = "auto",
        rollout: str = "random",
        rollout_depth: int | None = None,
        max_nodes: int = 100_000,
        max_node_particles: int = 64,
        widening_k: float = 1.0,
        widening_alpha: float = 0.5,
        **kwargs,
    ) -> None:
        kwargs.setdefault("diagnostic_keys", DIAGNOSTIC_KEYS)
        super().__init__(model, num_particles, **kwargs)
        time_budget = check_budget("POMCPPlanner", time_budget)
        if num_simulations is not None and (not isinstance(num_simulations, int) or num_simulations < 1):
            raise ValueError(f"num_simulations must be a positive int or None, got {num_simulations!r}")
        if time_budget is None and num_simulations is None:
            num_simulations = 1000
        max_depth = self.model.max_episode_steps if max_depth is None else max_depth
        if not isinstance(max_depth, int) or max_depth < 1:
            raise ValueError(f"max_depth must be a positive int, got {max_depth!r}")
        if exploration != "auto" and not (isinstance(exploration, (int, float)) and exploration >= 0):
            raise ValueError(f"exploration must be 'auto' or a non-negative number, got {exploration!r}")
        if rollout not in ("random", "heuristic"):
            raise ValueError(f"rollout must be 'random' or 'heuristic', got {rollout!r}")
        rollout_depth = self.model.rollout_depth if rollout_depth is None else rollout_depth
        if not isinstance(rollout_depth, int) or rollout_depth < 0:
            raise ValueError(f"rollout_depth must be a non-negative int, got {rollout_depth!r}")
        if not isinstance(max_nodes, int) or max_nodes < 1:
            raise ValueError(f"max_nodes must be a positive int, got {max_nodes!r}")
        if not isinstance(max_node_particles, int) or max_node_particles < 0:
            raise ValueError(f"max_node_particles must be a non-negative int, got {max_node_particles!r}")
        self.time_budget = time_budget
        self.num_simulations = num_simulations
        self.max_depth = max_depth
        self.exploration = exploration
        self.rollout = rollout
        self.rollout_depth = rollout_depth
        self.max_nodes = max_nodes
        self.max_node_particles = max_node_particles
        self.widening_k = float(widening_k)
        self.widening_alpha = float(widening_alpha)
        self.discount = float(self.model.discount)
        self._discrete = self.model.has_discrete_observations
        # One reusable [1]-shaped action tensor per action id: no tensor creation per step.
        self._actions = torch.arange(self.model.num_actions, device=self.device).view(-1, 1).unbind(0)
        self.last_tree: HistoryNode | None = None

    # ------------------------------------------------------------------ acting
    def act(self, belief, tensordict):
        """Search once per belief row (``[B, P]``); returns actions ``[B]`` and diagnostics."""
        rows = belief.batch_size[0]
        actions, info = [], {key: [] for key in DIAGNOSTIC_KEYS}
        for row in range(rows):  # sequential baseline: one independent search per row
            action, row_info = self.plan(belief[row])
            actions.append(action)
            for key in DIAGNOSTIC_KEYS:
                info[key].append(row_info[key])
        action = torch.tensor(actions, dtype=torch.long, device=self.device)
        out = {
            "planning_time": torch.tensor(info["planning_time"], dtype=torch.float32, device=self.device),
            "num_simulations": torch.tensor(info["num_simulations"], dtype=torch.long, device=self.device),
            "num_simulated_steps": torch.tensor(info["num_simulated_steps"], dtype=torch.long, device=self.device),
            "root_value": torch.tensor(info["root_value"], dtype=torch.float32, device=self.device),
            "tree_size": torch.tensor(info["tree_size"], dtype=torch.long, device=self.device),
        }
        return action, out

    def plan(self, particles) -> tuple[int, dict]:
        """Run one POMCP search from a belief of batch ``[P]``; returns the action and diagnostics."""
        start = _clock()
        if particles.batch_dims != 1 or particles.batch_size[0] < 1:
            raise ValueError(f"POMCPPlanner.plan needs a belief of batch [P] with P >= 1, got {tuple(particles.batch_size)}")
        states = particles["state"]
        num_particles = states.batch_size[0]
        # Tree-side randomness (root draws, tie breaks) from a Python RNG seeded by the
        # planner's generator: reproducible, and far cheaper than a torch call per decision.
        seed = torch.randint(2**62, (1,), generator=self.generator, device=self.generator.device)
        rng = random.Random(int(seed.item()))
        search = _Search(self, rng)
        deadline = None if self.time_budget is None else start + self.time_budget
        cap = self.num_simulations
        done = 0
        while True:
            index = rng.randrange(num_particles)
            search.simulate(states[index : index + 1])
            done += 1
            if cap is not None and done >= cap:
                break
            if deadline is not None and _clock() >= deadline:
                break
        root = search.root
        self.last_tree = root
        info = {
            "planning_time": _clock() - start,
            "num_simulations": done,
            "num_simulated_steps": search.num_steps,
            "root_value": root.value(),
            "tree_size": search.num_nodes,
        }
        return root.best_action(), info


class _Search:
    """The state of one POMCP search: the tree, the return range, the RNGs."""

    def __init__(self, planner: POMCPPlanner, rng: random.Random) -> None:
        self.planner = planner
        self.model = planner.model
        self.generator = planner.generator
        self.rng = rng
        self.num_actions = planner.model.num_actions
        self.root = HistoryNode(self.num_actions)
        self.num_nodes = 1
        self.num_steps = 0  # model steps simulated: tree steps plus random-rollout steps
        self.return_low = math.inf
        self.return_high = -math.inf

    # ------------------------------------------------------------------ UCB1
    def exploration(self) -> float:
        c = self.planner.exploration
        if c != "auto":
            return float(c)
        spread = self.return_high - self.return_low
        return spread if spread > 0 else 1.0

    def select(self, node: HistoryNode) -> int:
        """UCB1 (Silver & Veness, eq. 1 of UCT): untried actions first, in random order."""
        if node.num_tried < self.num_actions:
            # Rejection sampling is O(1) while few actions are tried; otherwise enumerate.
            if node.num_tried * 2 < self.num_actions:
                while True:
                    action = self.rng.randrange(self.num_actions)
                    if node.action_visits[action] == 0:
                        break
            else:
                untried = np.flatnonzero(node.action_visits == 0)
                action = int(untried[self.rng.randrange(len(untried))])
            node.num_tried += 1
            return action
        bonus = self.exploration() * np.sqrt(math.log(node.visits) / node.action_visits)
        scores = node.action_values + bonus
        best = np.flatnonzero(scores == scores.max())
        return int(best[0] if len(best) == 1 else best[self.rng.randrange(len(best))])

    # ------------------------------------------------------------------ children
    def child(self, node: HistoryNode, action: int, observation) -> tuple[HistoryNode | None, bool]:
        """The child of ``(node, action)`` for ``observation``: ``(child, is_new)``.

        ``child`` is None when the tree is full and the history is not in it.
        """
        edges = node.children.setdefault(action, {})
        if self.planner._discrete:
            key = int(self.model._observation_key(observation).item())
            found = edges.get(key)
            if found is not None:
                return found, False
        else:
            # Observation progressive widening: few children per edge, shared by many draws.
            limit = self.planner.widening_k * float(node.action_visits[action]) ** self.planner.widening_alpha
            if edges and len(edges) > limit:
                children = list(edges.values())
                weights = [c.visits + 1 for c in children]
                return self.rng.choices(children, weights=weights)[0], False
            key = len(edges)
        if self.num_nodes >= self.planner.max_nodes:
            return None, True
        new = HistoryNode(self.num_actions)
        edges[key] = new
        self.num_nodes += 1
        return new, True

    # ------------------------------------------------------------------ leaves
    def leaf_value(self, state, depth: int) -> float:
        planner = self.planner
        if planner.rollout == "heuristic":
            value = float(self.model._leaf_value(state, depth, self.generator).item())
        else:
            horizon = min(planner.rollout_depth, planner.max_depth - depth)
            if horizon <= 0:
                return 0.0
            self.num_steps += horizon
            value = float(self.model.random_rollout_value(state, horizon, self.generator).item())
        if not math.isfinite(value):
            raise NonFiniteModelError(self.model, f"{planner.rollout} leaf value", value)
        return value

    # ------------------------------------------------------------------ one simulation
    def simulate(self, state) -> float:
        """One simulation from a root state (batch ``[1]``); returns its discounted return."""
        planner, model, gamma = self.planner, self.model, self.planner.discount
        path: list[tuple[HistoryNode, int, float]] = []
        node, depth, tail = self.root, 0, 0.0
        while True:
            if depth > 0 and len(node.particles) < planner.max_node_particles:
                node.particles.append(state)  # B(h) <- B(h) + {s}
            action = self.select(node)
            out = model._step(state, planner._actions[action], self.generator)
            reward = float(out["reward"].item())
            if not math.isfinite(reward):  # else UCB1 compares NaNs and picks no action at all
                raise NonFiniteModelError(model, "reward", reward)
            path.append((node, action, reward))
            depth += 1
            self.num_steps += 1
            if bool(out["terminated"].item()) or depth >= planner.max_depth:
                break
            state = out["state"]
            child, is_new = self.child(node, action, out["observation"])
            if is_new:  # left the tree: a new leaf (unless full), valued by a rollout
                tail = self.leaf_value(state, depth)
                break
            node = child
        # Back up the return along the path (running means of Q(h, a)).
        ret = tail
        for node, action, reward in reversed(path):
            ret = reward + gamma * ret
            node.visits += 1
            node.action_visits[action] += 1
            node.action_values[action] += (ret - node.action_values[action]) / node.action_visits[action]
        self.return_low = min(self.return_low, ret)
        self.return_high = max(self.return_high, ret)
        return ret
