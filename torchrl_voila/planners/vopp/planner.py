"""VOPP: the vectorised online POMDP planner (paper Sec. III-A) as a function and a policy.

:func:`plan` is the pure planning function: a batch of B particle beliefs in, B actions and
``[B]`` diagnostics out. :class:`VOPPPlanner` wraps it as a belief-tracking TorchRL policy
(:class:`~torchrl_voila.modules.BeliefPolicy`) for ``env.rollout`` and collectors.

One planning call builds a fresh tree with one root per belief and repeats, until the time
budget (wall clock, CUDA-synchronised) or the iteration cap, at least once:

1. draw ``num_simulations`` states per root from its particles (uniformly, with replacement);
2. simulate them level by level to the depth ``min(floor(beta * k**alpha) + 1, max_depth)``
   of iteration ``k`` (:func:`~torchrl_voila.planners.vopp.search.simulate`);
3. back the preferences up from the deepest level (:func:`~torchrl_voila.planners.vopp.backup.backup_tree`).

The executed action is ``argmax_a Psi(root, a)`` (an unvisited action shares the node's default
preference; ties go to the lowest action id).

Decisions (architecture.md 3.4 asks for them to be written down):

* **Unvisited actions** have no edge; they share the node's preference
  ``Psi_default(b) = h(b) + (1/eta) log(1/|A|)``, so a node that just got its value ``h`` has
  ``V = h`` and a uniform policy. ``h`` is the mean leaf value of the simulations that
  stopped at the node, or, for a node expanded before it had one (the roots, and every node
  without single expansion), the eta-soft mean of its first visited ``Q`` values
  (:mod:`~torchrl_voila.planners.vopp.backup`). In-tree actions are *sampled* from
  ``softmax(eta Psi)`` (eq. 5): a mixture of the visited edges and a uniform draw over the
  unvisited actions.
* **Single expansion** (default, ``expansion="single"``): a simulation ends at the first
  node it creates and is valued there by ``model.leaf_value``, as in MCTS; so every node is
  valued by the heuristic rather than by one random continuation, and the tree grows by at
  most one node per simulation and iteration. The depth schedule still caps the depth.
  ``expansion="paper"`` runs every simulation to the depth limit, creating a node per
  level, as the official VOPP code does. On Tiger (leaf 0) the official scheme's values
  collapse with depth (-32 after 20 iterations against +7.9; exact 20-step value about 12).
* **Terminal outcomes** count in ``N(b, a)`` (and their reward in ``R_sum``) with zero future
  value; they create no child.
* **Backup** touches only the nodes that a simulation reached in the iteration, deepest depth
  first (other nodes' ``Q`` did not change). ``sum_o N V`` is kept per edge and updated by
  differences, so no backup walks an edge's children.
* **Ids and keys** are ``int64``: edges ``node * |A| + action``, children ``edge * K + obs_key``
  with ``K = model.num_observation_keys`` (``2**31`` when unknown; ids must lie below, else a
  ``POMDPInputError``). With ``K <= 16`` children live in a dense ``[edges, K]`` table, else in
  a vectorised two-choice hash table (:mod:`~torchrl_voila.planners.vopp.keys`).
* **Continuous observations** (no ``model.observation_key``): progressive widening, switched
  on automatically (:mod:`~torchrl_voila.planners.vopp.widening`).
* **Empty belief** (no particle): :func:`plan` raises a ``ValueError``; ``BeliefPolicy`` never
  produces one (the particle filter recovers from depletion).
* **Full tree** (``max_nodes`` / ``max_edges`` reached): no node or edge is created any more,
  the simulations that needed one stop and add a leaf value where they stand (an unfinished
  step is not counted), iterations and backups go on; ``tree_full`` reports it. With no
  visited root action the lowest action id is returned.
* **Time budget**: wall clock (``torch.cuda.synchronize`` on CUDA), checked between levels;
  the iteration in progress is cut at a level boundary (its simulations stop as at the depth
  limit) early enough for its backup (the last backup's duration is kept in reserve). A new
  iteration starts only if its first level (which always runs) and a backup fit, at the
  last iteration's first-level time; the very first iteration always runs, sized to the
  budget from the previous call's cost per step (``target_iterations``), or, in a planner's
  first call, as a probe of at most 64 simulations that measures that cost.
* The model is called through its flat hooks (``_step``, ``_observation_key``,
  ``_leaf_value``, ``_observation_log_prob``): the batches are flat and trusted, and the
  public wrappers' reshapes and checks cost as much as a small model step. Planning runs in
  ``torch.inference_mode``.
"""
from __future__ import annotations

import contextlib
import dataclasses
import math
import time
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase

from torchrl_voila.envs.model import POMDPModel
from torchrl_voila.envs.validation import NonFiniteModelError, check_budget, check_model
from torchrl_voila.modules.belief_policy import BeliefPolicy
from torchrl_voila.planners.vopp.backup import LEAF_BOUNDS, VALUE_BACKUPS, backup_tree
from torchrl_voila.planners.vopp.reuse import child_under, extract_subtrees
from torchrl_voila.planners.vopp.search import allocate_root_actions, root_edge_table, root_policy, simulate, take_rows
from torchrl_voila.planners.vopp.tree import VOPPTree, edge_segments, empty_tree

__all__ = [
    "DIAGNOSTIC_KEYS", "EXPANSIONS", "FINAL_ACTIONS", "VOPPConfig", "VOPPPlanner", "cpu_threads", "default_config",
    "iteration_size", "plan", "root_action", "select_root_action",
]

#: Diagnostics written by :class:`VOPPPlanner` (each ``[B]``).
DIAGNOSTIC_KEYS = (
    "root_value", "num_iterations", "num_levels", "num_simulated_steps", "tree_size", "search_depth",
    "planning_time", "tree_full",
)

_UNKNOWN_OBSERVATION_BASE = 2**31
#: ``VOPPConfig.expansion`` values.
EXPANSIONS = ("single", "paper")
#: ``VOPPConfig.final_action`` values.
FINAL_ACTIONS = ("psi", "q", "visits")


@dataclass
class VOPPConfig:
    """Settings of one planning call (benchmarks.md section 5 for the paper's values).

    Args:
        eta: temperature of eqs. (3)-(5).
        num_simulations: simulations per root per iteration.
        num_particles: particles of the tracked belief (:class:`VOPPPlanner` only).
        time_budget: seconds of wall clock per call (None: no limit; at most
            :data:`~torchrl_voila.envs.validation.MAX_TIME_BUDGET`).
        target_iterations: under a time budget, iterations are sized so that about this many
            fit in it (:class:`VOPPPlanner` measures the seconds per simulated step of its
            previous calls; ``num_simulations`` is the most an iteration gets): a budget
            too small for one full-size level is kept instead of overrun. Default 1: no
            iteration is planned to outlast the budget (more iterations of fewer
            simulations rank the root actions on fewer samples).
        num_iterations: iteration cap (None: no cap). With neither limit, 1 s.
        max_depth: deepest search level (None: the model's ``max_episode_steps``).
        depth_alpha, depth_beta: iteration ``k`` searches to ``floor(beta * k**alpha) + 1``.
        expansion: ``"single"``: a simulation ends at the first node it creates, valued by
            ``model.leaf_value``; ``"paper"``: it goes on to the depth limit, creating a node
            per level (the paper's and the official VOPP code's scheme).
        common_particles: the root level's actions are shared out systematically over each
            iteration's simulations and every action meets the same particles
            (:func:`~torchrl_voila.planners.vopp.search.allocate_root_actions`); False: each
            simulation draws its own particle and samples its root action (eq. 5).
        root_uniform_share: with ``common_particles``, the share of the root simulations
            spread uniformly over the actions (the rest follow the root's policy).
        final_action: the executed action: ``"psi"``, ``argmax_a Psi(root, a)``; ``"q"``,
            the best root ``Q(root, a)`` among the actions with at least
            ``final_visit_floor`` times the most visited action's visits; ``"visits"``, the
            most visited root action.
        value_backup: what a node passes up to its parent's ``Q``: ``"soft"``, its value
            ``V(b)`` (eq. 3); ``"mean"``, the visit-weighted mean of its actions' ``Q``
            (:func:`~torchrl_voila.planners.vopp.backup.backup_nodes`).
        leaf_bound: what the model's leaf value is known to be, for the backup
            (:func:`~torchrl_voila.planners.vopp.backup.backup_nodes`): ``"upper"`` caps the
            value a node passes up at the mean leaf value of the simulations that arrived at
            it, ``"lower"`` raises it to at least that; ``"none"`` (default) leaves it alone;
            ``"model"`` takes the model's declaration (``POMDPModel.leaf_value_bound``).
            Costs one leaf evaluation per simulated step.
        belief_leaf: value a node by the best of the model's commitment options on the node's
            belief, ``max_k mean V_k`` (``POMDPModel.num_leaf_options``;
            :mod:`~torchrl_voila.planners.vopp.belief_leaf`), instead of the mean of its
            simulations' leaf values, and pass up at least that. A model without options
            cannot take it. Costs one option evaluation per simulated step (with progressive
            widening, one likelihood per child and state of its edge in the level).
        belief_leaf_shrink: ``n0 >= 0``; with ``belief_leaf``, each option's mean at a node
            that ``n`` simulations reached is shrunk towards the mean over the options with
            weight ``n / (n + n0)`` before the maximum (a maximum over few-sample means is
            biased upwards); 0 (default): no correction
            (:func:`~torchrl_voila.planners.vopp.belief_leaf.commit_values`).
        reuse_tree: :class:`VOPPPlanner` starts each call from the subtree of the last
            search under the executed action and the received observation
            (:mod:`~torchrl_voila.planners.vopp.reuse`), instead of a fresh tree.
        widening_k, widening_alpha: progressive widening for continuous observations (models
            without ``observation_key``): an edge has at most ``max(1, k * N(b, a)**alpha)``
            observation children.
        widening_temperature: ``tau`` in ``(0, 1]``: under progressive widening a child's
            states (those its simulations go on from, and its belief estimate for
            ``belief_leaf``) are weighted by ``p(o_child | s', a) ** tau`` instead of the
            likelihood itself, a kernel ``1 / sqrt(tau)`` times as wide as the sensor's
            noise. With a sharp sensor (FloorPositioning's 0.01) and a few dozen states per
            edge, the likelihood puts all weight on the state nearest to the child's
            observation, so an observation that cannot tell two states apart (the floors'
            mirrored readings) still yields a child whose subtree plans for one known state.
            1 (default): the likelihood.
        max_nodes, max_edges: tree caps; initial_nodes, initial_edges: first allocation.
        dtype: floating type of the tree statistics.
        num_threads: torch intra-op threads while planning on CPU (restored afterwards; None
            leaves them alone). VOPP's tensors are small, so extra threads only add
            synchronisation: on the busy 2-core benchmark CPU two threads made planning 10-25x
            slower than one.
    """

    eta: float = 2.0
    num_simulations: int = 1000
    num_particles: int = 20_000
    time_budget: float | None = None
    target_iterations: float = 1.0
    num_iterations: int | None = None
    max_depth: int | None = None
    depth_alpha: float = 1.0
    depth_beta: float = 1.0
    expansion: str = "single"
    common_particles: bool = False
    root_uniform_share: float = 0.0
    final_action: str = "psi"
    final_visit_floor: float = 0.1
    reuse_tree: bool = False
    value_backup: str = "soft"
    leaf_bound: str = "none"
    belief_leaf: bool = False
    belief_leaf_shrink: float = 0.0
    widening_k: float = 1.0
    widening_alpha: float = 0.5
    widening_temperature: float = 1.0
    max_nodes: int = 1 << 22
    max_edges: int = 1 << 22
    initial_nodes: int = 1 << 14
    initial_edges: int = 1 << 14
    dtype: torch.dtype = torch.float64
    num_threads: int | None = 1

    def __post_init__(self) -> None:
        if not self.eta > 0:
            raise ValueError(f"eta must be > 0, got {self.eta}")
        for name in ("num_simulations", "num_particles", "max_nodes", "max_edges", "initial_nodes", "initial_edges"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        check_budget("VOPPConfig", self.time_budget)
        if not self.target_iterations >= 1:
            raise ValueError(f"target_iterations must be >= 1, got {self.target_iterations}")
        if self.num_threads is not None and (not isinstance(self.num_threads, int) or self.num_threads < 1):
            raise ValueError(f"num_threads must be a positive int or None, got {self.num_threads!r}")
        if self.num_iterations is not None and (not isinstance(self.num_iterations, int) or self.num_iterations < 1):
            raise ValueError(f"num_iterations must be a positive int, got {self.num_iterations!r}")
        if self.max_depth is not None and (not isinstance(self.max_depth, int) or self.max_depth < 1):
            raise ValueError(f"max_depth must be a positive int, got {self.max_depth!r}")
        if not self.widening_k > 0 or not 0 <= self.widening_alpha <= 1:
            raise ValueError(f"widening_k must be > 0 and widening_alpha in [0, 1], got {self.widening_k}, "
                             f"{self.widening_alpha}")
        if not 0 < self.widening_temperature <= 1:
            raise ValueError(f"widening_temperature must lie in (0, 1], got {self.widening_temperature!r}")
        if self.expansion not in EXPANSIONS:
            raise ValueError(f"expansion must be one of {EXPANSIONS}, got {self.expansion!r}")
        if self.value_backup not in VALUE_BACKUPS:
            raise ValueError(f"value_backup must be one of {VALUE_BACKUPS}, got {self.value_backup!r}")
        if self.leaf_bound not in (*LEAF_BOUNDS, "model"):
            raise ValueError(f"leaf_bound must be one of {(*LEAF_BOUNDS, 'model')}, got {self.leaf_bound!r}")
        if not isinstance(self.belief_leaf, bool):
            raise ValueError(f"belief_leaf must be True or False, got {self.belief_leaf!r}")
        if not self.belief_leaf_shrink >= 0:
            raise ValueError(f"belief_leaf_shrink must be >= 0, got {self.belief_leaf_shrink!r}")
        if self.final_action not in FINAL_ACTIONS:
            raise ValueError(f"final_action must be one of {FINAL_ACTIONS}, got {self.final_action!r}")
        if not 0 <= self.root_uniform_share <= 1 or not 0 <= self.final_visit_floor <= 1:
            raise ValueError(f"root_uniform_share and final_visit_floor must lie in [0, 1], got "
                             f"{self.root_uniform_share}, {self.final_visit_floor}")
        if not self.depth_alpha >= 0 or not self.depth_beta >= 0:
            raise ValueError(f"depth_alpha and depth_beta must be >= 0, got {self.depth_alpha}, {self.depth_beta}")

    def replace(self, **changes) -> "VOPPConfig":
        """A copy with ``changes`` applied (``None`` values are ignored)."""
        return dataclasses.replace(self, **{k: v for k, v in changes.items() if v is not None})


# Per-problem settings (benchmarks.md section 5), keyed by model class name. CPU values are
# chosen by measurement on a 2-core CPU; CUDA values are the paper's.
_PROBLEM_SETTINGS = {
    "Navigation": dict(eta=2.0, depth_alpha=1.0, depth_beta=1.0, max_depth=60),
    "MARS": dict(eta=2.0, depth_alpha=0.5, depth_beta=1.0, max_depth=90),
}
_DEVICE_SETTINGS = {
    # CPU values were chosen by measurement on the 2-core benchmark CPU (docs/results.md has
    # the tables and the variants tried). Navigation: an iteration of 12,000 simulations costs
    # little more than one of 1,000 there (the per-level overhead dominates); the uniform root
    # share over common particles makes the first iteration a paired one-step comparison of
    # the actions. leaf_bound="model" uses what a problem declares its leaf to be (Navigation:
    # an upper bound; RockSample: a lower one for "exit", an upper one for "tour"); capping the
    # soft backup at Navigation's is what made its return rise with the budget. FloorPositioning:
    # the belief-level leaf (its full-information leaf valued an ambiguous belief as if the
    # floor were known, so the search saw no value in looking at the stubs). RockSample(7, 8):
    # common particles at the root (the root policy's shares, no uniform part): +1.40 +- 0.97
    # at 8 fixed iterations over seeds 0-49 (a suspect, not measured: under the tour leaf the
    # CHECKs of a settled rock are all worth one step of waiting, and an argmax over their
    # independent noisy estimates beats a move more often than one over shared particles).
    "cpu": {
        "default": dict(num_simulations=1000, num_particles=20_000, leaf_bound="model"),
        "FloorPositioning": dict(belief_leaf=True),
        "MARS": dict(num_simulations=4000),
        "RockSample(7,8)": dict(common_particles=True),
        "Navigation": dict(num_simulations=12_000, depth_alpha=0.5, common_particles=True, root_uniform_share=1.0,
                           final_action="q"),
    },
    "cuda": {
        "default": dict(num_simulations=30_000, num_particles=100_000),
        "Navigation": dict(num_simulations=50_000, num_particles=300_000),
        "MARS": dict(num_simulations=60_000, num_particles=500_000),
    },
}


def default_config(model: POMDPModel, device=None) -> VOPPConfig:
    """Good settings for ``model`` on ``device`` (paper settings on CUDA, measured ones on CPU).

    Examples:
        >>> from torchrl_voila.envs.problems import Tiger
        >>> default_config(Tiger()).eta
        2.0
    """
    device = torch.device(device) if device is not None else model.device
    per_device = _DEVICE_SETTINGS["cuda" if device.type == "cuda" else "cpu"]
    settings = dict(per_device["default"])
    settings.update(_PROBLEM_SETTINGS.get(model.name, {}))
    settings.update(per_device.get(model.name, {}))
    return VOPPConfig(**settings)


# ---------------------------------------------------------------------- root action
def root_action(tree: VOPPTree) -> tuple[torch.Tensor, torch.Tensor]:
    """``argmax_a Psi(root, a)`` per root and that preference (ties: lowest action id)."""
    num_roots, num_actions = tree.num_roots, tree.num_actions
    roots = torch.arange(num_roots, device=tree.node_value.device)
    degree, segment_start, owner, edges = edge_segments(tree, roots)
    preference = tree.edge_preference[edges]
    best = torch.full((num_roots,), -math.inf, dtype=preference.dtype, device=roots.device)
    best = best.scatter_reduce_(0, owner, preference, "amax", include_self=True)
    position = torch.arange(edges.numel(), device=roots.device)
    first = torch.full((num_roots,), edges.numel(), dtype=torch.long, device=roots.device)
    first = first.scatter_reduce_(0, owner, torch.where(preference == best[owner], position, edges.numel()),
                                  "amin", include_self=True)
    safe_first = first.clamp(max=max(edges.numel() - 1, 0))
    best_action = tree.edge_action[edges[safe_first]] if edges.numel() else torch.zeros_like(roots)
    # The lowest action without an edge: #{i : v_i - i <= 0} over the sorted block.
    local = position - segment_start[owner]
    gap_key = owner * num_actions + (tree.edge_action[edges] - local)
    first_unvisited = torch.searchsorted(gap_key, roots * num_actions, right=True) - segment_start
    default = tree.node_default_preference[roots]
    take_unvisited = (degree < num_actions) & ((default > best) | ((default == best) & (first_unvisited < best_action)))
    action = torch.where(take_unvisited, first_unvisited, best_action)
    return action, torch.where(take_unvisited, default, best)


def select_root_action(tree: VOPPTree, rule: str = "psi", *, discount: float = 1.0,
                       visit_floor: float = 0.1) -> torch.Tensor:
    """The action to execute per root by ``rule`` (``VOPPConfig.final_action``).

    ``"psi"``: :func:`root_action`. ``"q"``: the largest ``Q(root, a) = (R_sum + gamma sum_o N
    V) / N`` among the actions visited at least ``visit_floor`` times as often as the most
    visited one (a rarely tried action's lucky estimate does not win). ``"visits"``: the most
    visited action. Ties go to the lowest action id; a root without a visited action falls
    back to :func:`root_action`.
    """
    fallback, _ = root_action(tree)
    if rule == "psi":
        return fallback
    table = root_edge_table(tree)
    has_edge = table >= 0
    edge = table.clamp(min=0)
    visits = torch.where(has_edge, tree.edge_visits[edge], 0.0)
    if rule == "visits":
        score, eligible = visits, visits > 0
    else:
        q = (tree.edge_reward_sum[edge] + discount * tree.edge_child_value_sum[edge]) / visits.clamp(min=1)
        most = visits.max(1, keepdim=True).values
        eligible = (visits > 0) & (visits >= visit_floor * most)
        score = q
    best, action = torch.where(eligible, score, -math.inf).max(1)
    return torch.where(torch.isfinite(best), action, fallback)


# ---------------------------------------------------------------------- planning
@contextlib.contextmanager
def cpu_threads(num_threads: int | None):
    """Run the block with ``num_threads`` torch intra-op threads (None: unchanged)."""
    previous = torch.get_num_threads()
    if num_threads is not None and num_threads != previous:
        torch.set_num_threads(num_threads)
    try:
        yield
    finally:
        if torch.get_num_threads() != previous:
            torch.set_num_threads(previous)


def _synchronizer(device: torch.device):
    if device.type == "cuda":
        return lambda: torch.cuda.synchronize(device)
    return None


def plan(
    model: POMDPModel,
    belief: TensorDictBase,
    config: VOPPConfig | None = None,
    *,
    generator: torch.Generator | None = None,
    return_tree: bool = False,
    step_seconds: float | None = None,
    tree: VOPPTree | None = None,
    **overrides,
):
    """Plan one action for each belief of the batch with one VOPP tree per belief.

    Args:
        model: the POMDP model (on the belief's device).
        belief: particles, a TensorDict ``[B, P]`` (or ``[P]``) with key ``"state"``.
        config: settings (default :func:`default_config`); keyword ``overrides`` replace fields.
        generator: randomness (default: the model's generator).
        return_tree: also return the :class:`~torchrl_voila.planners.vopp.tree.VOPPTree`.
        step_seconds: measured seconds per simulated step (e.g. ``planning_time /
            num_simulated_steps`` of an earlier call); with a time budget it sizes the
            iterations (``VOPPConfig.target_iterations``). Without it, a budgeted call starts
            with a probe iteration of at most 64 simulations that measures the cost.
        tree: a tree to go on growing in place (one root per belief row), e.g. the subtree
            :func:`~torchrl_voila.planners.vopp.reuse.extract_subtrees` kept from the last
            call; its iterations count on from its depth.

    Returns:
        ``(action int64[B], diagnostics)`` with ``[B]`` tensors: ``root_value`` (``V(root)``),
        ``num_iterations``, ``num_levels`` (search levels run, over all iterations: the unit
        of :class:`~torchrl_voila.planners.vopp.host_syncs.HostSyncCounter` budgets),
        ``num_simulated_steps``, ``tree_size`` (nodes), ``search_depth``
        (deepest node), ``planning_time`` (seconds), ``tree_full``; then the tree if asked.

    Examples:
        >>> from torchrl_voila.envs.problems import Tiger
        >>> model = Tiger(seed=0)
        >>> belief = model.initial_belief(1000).unsqueeze(0)
        >>> action, info = plan(model, belief, num_iterations=5, num_simulations=200)
        >>> action.tolist(), info["num_iterations"].tolist()
        ([0], [5])
    """
    device = belief.device if belief.device is not None else model.device
    config = (config if config is not None else default_config(model, device)).replace(**overrides)
    with torch.inference_mode(), cpu_threads(config.num_threads if device.type == "cpu" else None):
        action, info, tree = _plan(model, belief, config, generator, step_seconds, tree)
    # Plain tensors out: inference tensors refuse in-place use outside inference mode.
    action, info = action.clone(), {key: value.clone() for key, value in info.items()}
    return (action, info, tree.clone()) if return_tree else (action, info)


def iteration_size(config: VOPPConfig, time_budget: float | None, step_seconds: float | None) -> int:
    """Simulations per root and iteration: ``num_simulations``, or fewer where a time budget
    would not hold ``target_iterations`` iterations of them at ``step_seconds`` each step
    (never fewer than ``min(num_simulations, 64)``). A budget that cannot afford one
    simulation per root action (MARS(20, 20)'s 625 at 0.01 s) tries a sample of them: the
    budget comes first.

    Examples:
        >>> iteration_size(VOPPConfig(num_simulations=1000, target_iterations=4), 0.01, 4e-6)
        625
        >>> iteration_size(VOPPConfig(num_simulations=1000, target_iterations=4), 0.01, 1e-4)   # the floor
        64
        >>> iteration_size(VOPPConfig(num_simulations=1000), 1.0, 4e-6)
        1000
    """
    num_sims = config.num_simulations
    if time_budget is None or not step_seconds or not math.isfinite(step_seconds) or step_seconds <= 0:
        return num_sims
    affordable = int(time_budget / (config.target_iterations * step_seconds))
    return max(min(num_sims, 64), min(num_sims, affordable))


def _first_capacity(count: int) -> int:
    """The power of two (at least 1,024) that holds ``count`` items."""
    return max(1024, 1 << max(count - 1, 0).bit_length())


def _plan(model, belief, config, generator, step_seconds=None, tree=None):
    if belief.batch_dims == 1:
        belief = belief.unsqueeze(0)
    if belief.batch_dims != 2:
        raise ValueError(f"belief must have batch dims [B, P] or [P], got {tuple(belief.batch_size)}")
    num_roots, num_particles = belief.batch_size
    if num_roots == 0:
        raise ValueError("belief has no batch row (B = 0): nothing to plan for")
    if num_particles == 0:
        raise ValueError("empty belief: every batch row has 0 particles; cannot sample root states")
    if "state" not in belief.keys():
        raise KeyError(f"belief needs the key 'state', got {list(belief.keys())}")
    device = belief.device if belief.device is not None else model.device
    generator = model.generator if generator is None else generator
    synchronize = _synchronizer(device)
    time_budget, num_iterations = config.time_budget, config.num_iterations
    if time_budget is None and num_iterations is None:
        time_budget = 1.0
    max_depth = config.max_depth if config.max_depth is not None else max(int(model.max_episode_steps), 1)
    widening = not model.has_discrete_observations
    base = model.num_observation_keys if not widening else None
    base = int(base) if base is not None else _UNKNOWN_OBSERVATION_BASE

    if synchronize is not None:
        synchronize()
    start = time.perf_counter()
    deadline = start + time_budget if time_budget is not None else None
    iteration = 0
    sizing_budget = time_budget if num_iterations is None else None
    # Under a budget with no measured cost per step (a planner's first call), the first
    # iteration is a probe of at most 64 simulations that measures it; the others are sized
    # from the probe. Otherwise a full-size first level could take several small budgets.
    probe = sizing_budget is not None and not step_seconds
    num_sims = min(iteration_size(config, sizing_budget, step_seconds), 64 if probe else config.num_simulations)
    if tree is None:
        tree = empty_tree(
            num_roots, model.num_actions, observation_base=base, eta=config.eta,
            # Sized to the first iteration (it creates at most one node per simulation), so
            # that a small budget does not pay for zero-filling a large tree; it grows by doubling.
            initial_nodes=min(config.initial_nodes, _first_capacity(num_roots * (num_sims + 1))),
            initial_edges=min(config.initial_edges, _first_capacity(num_roots * min(num_sims, 2 * model.num_actions))),
            max_nodes=config.max_nodes, max_edges=config.max_edges, device=device, dtype=config.dtype,
            observation_shape=tuple(model.observation_spec.shape) if widening else None,
            observation_dtype=model.observation_spec.dtype if widening else torch.float32,
            num_leaf_options=model.num_leaf_options if config.belief_leaf else 0,
        )
    else:
        if (tree.num_roots, tree.num_actions, tree.widening) != (num_roots, model.num_actions, widening):
            raise ValueError(
                f"the given tree (roots {tree.num_roots}, actions {tree.num_actions}, widening {tree.widening}) "
                f"does not fit this belief and model (roots {num_roots}, actions {model.num_actions}, "
                f"widening {widening})")
        # A kept subtree is already this deep: the depth schedule goes on from there.
        iteration = int(tree.node_depth[: tree.num_nodes].max())
    sim_root = torch.arange(num_roots, device=device).repeat_interleave(num_sims)
    # Flat particle ids row * P + particle: one index_select per state leaf per iteration.
    row_offset = (torch.arange(num_roots, device=device) * num_particles).unsqueeze(1)
    particles_flat = belief.get("state").reshape(num_roots * num_particles)
    num_steps = torch.zeros(num_roots, dtype=torch.long, device=device)
    num_levels = 0
    first_iteration = iteration
    leaf_bound = model.leaf_value_bound if config.leaf_bound == "model" else config.leaf_bound
    if leaf_bound not in LEAF_BOUNDS:
        raise ValueError(f"{model.name}.leaf_value_bound must be one of {LEAF_BOUNDS}, got {leaf_bound!r}")
    if config.belief_leaf and not 0 < model.num_leaf_options == tree.node_option_sum.shape[1]:
        raise ValueError(
            f"belief_leaf needs the model's commitment options, but {model.name} declares "
            f"num_leaf_options = {model.num_leaf_options} (the tree holds {tree.node_option_sum.shape[1]})")
    backup_seconds = 0.0  # the last backup's duration: the search stops early enough for one
    while True:
        depth = min(int(config.depth_beta * iteration**config.depth_alpha) + 1, max_depth)
        particles = torch.randint(num_particles, (num_roots, num_sims), device=device, generator=generator)
        first_actions = None
        if config.common_particles:
            first_actions, block = allocate_root_actions(root_policy(tree, config.eta), num_sims,
                                                         config.root_uniform_share, generator)
            particles = particles.gather(1, block.view(num_roots, num_sims))
        state = take_rows(particles_flat, (particles + row_offset).reshape(-1))
        search_deadline = deadline - backup_seconds if deadline is not None else None
        record = simulate(tree, model, state, sim_root, depth, eta=config.eta, generator=generator,
                          single_expansion=config.expansion == "single", widening_k=config.widening_k,
                          widening_alpha=config.widening_alpha, widening_temperature=config.widening_temperature,
                          deadline=search_deadline, synchronize=synchronize,
                          root_actions=first_actions, leaf_bound=leaf_bound != "none",
                          belief_leaf=config.belief_leaf)
        backup_start = time.perf_counter()
        backup_tree(tree, record.touched, eta=config.eta, discount=float(model.discount),
                    value_backup=config.value_backup, leaf_bound=leaf_bound, belief_leaf=config.belief_leaf,
                    belief_leaf_shrink=config.belief_leaf_shrink)
        # A NaN or infinite reward or leaf value reaches the roots' values in this backup: one
        # check per iteration instead of one per level.
        root_values = tree.node_value[:num_roots]
        if not bool(torch.isfinite(root_values).all()):
            raise NonFiniteModelError(model, "reward or leaf value", root_values[~torch.isfinite(root_values)][0].item())
        if synchronize is not None:
            synchronize()
        backup_seconds = time.perf_counter() - backup_start
        num_steps += record.num_steps
        num_levels += record.depth_reached
        iteration += 1
        if probe:
            probe_steps = int(num_steps.sum())
            if probe_steps:
                num_sims = iteration_size(config, sizing_budget, (time.perf_counter() - start) / probe_steps)
                sim_root = torch.arange(num_roots, device=device).repeat_interleave(num_sims)
            probe = False
        if num_iterations is not None and iteration - first_iteration >= num_iterations:
            break
        if deadline is not None:
            if synchronize is not None:
                synchronize()
            # The next iteration's first level always runs (a level is never cut): start it
            # only if it and a backup fit, so that a small budget is not overrun by a level.
            if time.perf_counter() + record.first_level_seconds + backup_seconds >= deadline:
                break
    action = select_root_action(tree, config.final_action, discount=float(model.discount),
                                visit_floor=config.final_visit_floor)
    num_nodes = tree.num_nodes
    node_root = tree.node_root[:num_nodes]
    tree_size = torch.bincount(node_root, minlength=num_roots)
    search_depth = torch.zeros(num_roots, dtype=torch.long, device=device).scatter_reduce_(
        0, node_root, tree.node_depth[:num_nodes], "amax", include_self=True
    )
    if synchronize is not None:
        synchronize()
    elapsed = time.perf_counter() - start
    full = torch.full((num_roots,), tree.is_full, dtype=torch.bool, device=device)
    info = {
        "root_value": tree.node_value[:num_roots].float(),
        "num_iterations": torch.full((num_roots,), iteration - first_iteration, dtype=torch.long, device=device),
        "num_levels": torch.full((num_roots,), num_levels, dtype=torch.long, device=device),
        "num_simulated_steps": num_steps,
        "tree_size": tree_size,
        "search_depth": search_depth,
        "planning_time": torch.full((num_roots,), elapsed, dtype=torch.float32, device=device),
        "tree_full": full,
    }
    return action, info, tree


# ---------------------------------------------------------------------- policy
class VOPPPlanner(BeliefPolicy):
    """VOPP as a belief-tracking TorchRL policy: filter the belief, then :func:`plan`.

    Args:
        model: the POMDP model (moved to ``device``).
        config: a full :class:`VOPPConfig` instead of :func:`default_config`.
        device: where the belief and the tree live (default: the model's device).
        seed: seed of the policy's generator (belief filter and planning).
        generator: use this generator instead of a seeded one.
        **kwargs: any :class:`VOPPConfig` field (``eta``, ``num_simulations``,
            ``time_budget``, ``expansion``, ``final_action``, ...) overrides the config; the
            rest goes to :class:`~torchrl_voila.modules.BeliefPolicy` (keys, filter).

    Examples:
        >>> from torchrl_voila.envs import make
        >>> env = make("tiger", batch_size=[2], seed=0)
        >>> policy = VOPPPlanner(env.model, num_iterations=3, num_simulations=100, num_particles=500,
        ...                      expansion="paper")
        >>> td = env.rollout(3, policy=policy)
        >>> td["action"].shape, td["root_value"].shape, policy.config.expansion
        (torch.Size([2, 3]), torch.Size([2, 3]), 'paper')
    """

    def __init__(
        self,
        model: POMDPModel,
        *,
        config: VOPPConfig | None = None,
        device=None,
        seed: int | None = 0,
        generator: torch.Generator | None = None,
        **kwargs,
    ) -> None:
        model = check_model("VOPPPlanner", model)  # before default_config reads its device
        fields = {field.name for field in dataclasses.fields(VOPPConfig)}
        overrides = {key: kwargs.pop(key) for key in list(kwargs) if key in fields}
        config = config if config is not None else default_config(model, device)
        config = config.replace(**overrides)
        super().__init__(model, config.num_particles, seed=seed, device=device,
                         diagnostic_keys=DIAGNOSTIC_KEYS, **kwargs)
        if generator is not None:
            self.generator = generator
        self.config = config
        self._step_seconds: float | None = None  # measured by the previous call (sizes iterations)
        self._reuse_tree: VOPPTree | None = None  # the last search (reuse_tree); never pickled

    @classmethod
    def default_config(cls, model: POMDPModel, device=None) -> VOPPConfig:
        """The settings used when none are given (see :func:`default_config`)."""
        return default_config(model, device)

    def forward(self, tensordict):
        # The belief update as well as the search run on small tensors: same thread policy.
        on_cpu = self.device.type == "cpu"
        with cpu_threads(self.config.num_threads if on_cpu else None):
            return super().forward(tensordict)

    def reset(self) -> None:
        super().reset()
        self._reuse_tree = None

    def _kept_subtree(self, belief, tensordict) -> VOPPTree | None:
        """The last tree's subtree under the executed action and the new observation, rows
        at an episode start getting a fresh root; None without a tree to reuse."""
        tree, previous = self._reuse_tree, self._previous_action
        if tree is None or previous is None or tree.num_roots != belief.batch_size[0]:
            return None
        # the tree holds the model's observations (a learned image model's latents)
        observation = self.model.encode_observation(tensordict.get(self.observation_key).to(self.device))
        child = child_under(tree, self.model, previous, observation)
        is_init = tensordict.get(self.is_init_key).reshape(-1).to(self.device).bool()
        child = torch.where(is_init, -1, child)
        if not bool((child >= 0).any()):
            return None
        return extract_subtrees(tree, child, eta=self.config.eta)

    def act(self, belief, tensordict):
        if not self.config.reuse_tree:
            action, info = plan(self.model, belief, self.config, generator=self.generator,
                                step_seconds=self._step_seconds)
        else:
            with torch.inference_mode():
                kept = self._kept_subtree(belief, tensordict)
            action, info, self._reuse_tree = plan(self.model, belief, self.config, generator=self.generator,
                                                  step_seconds=self._step_seconds, tree=kept, return_tree=True)
        steps = int(info["num_simulated_steps"].sum())
        if steps:  # the cost of a step here, for the next call's iteration size
            self._step_seconds = float(info["planning_time"][0]) / steps
        return action, info
