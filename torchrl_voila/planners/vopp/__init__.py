"""VOPP, the vectorised online POMDP planner (paper Sec. III-A).

``tree`` holds the belief tree (a tensorclass), ``keys`` the vectorised find-or-insert of
``int64`` keys, ``search`` the forward search, ``widening`` progressive widening for
continuous observations, ``backup`` the preference backup, ``planner`` the planning function
:func:`plan` and the policy :class:`VOPPPlanner`.

Examples:
    >>> from torchrl_voila.envs import make
    >>> env = make("tiger", batch_size=[2], seed=0)
    >>> policy = VOPPPlanner(env.model, time_budget=0.05, num_particles=500)
    >>> td = env.rollout(3, policy=policy)
    >>> td["action"][:, 0].tolist()        # listen first at the uniform belief
    [0, 0]
"""
from torchrl_voila.planners.vopp.backup import backup_nodes, backup_tree
from torchrl_voila.planners.vopp.planner import (
    DIAGNOSTIC_KEYS,
    VOPPConfig,
    VOPPPlanner,
    default_config,
    plan,
    root_action,
)
from torchrl_voila.planners.vopp.search import SearchRecord, sample_actions, simulate
from torchrl_voila.planners.vopp.tree import VOPPTree, empty_tree
from torchrl_voila.planners.vopp.widening import resample_within_children, widen_children

__all__ = [
    "DIAGNOSTIC_KEYS",
    "SearchRecord",
    "VOPPConfig",
    "VOPPPlanner",
    "VOPPTree",
    "backup_tree",
    "backup_nodes",
    "default_config",
    "empty_tree",
    "plan",
    "root_action",
    "sample_actions",
    "resample_within_children",
    "simulate",
    "widen_children",
]
