"""How close a learned VOiLA model is to the true one, on held-out random-policy transitions.

Collects fresh transitions of the model's problem (a seed the training data did not use) with
the same random policy as ``voila collect``, then reports:

* transition error: ``|f_T(s, a, omega) - s'|`` in the state's flat encoding (for
  FloorPositioning, metres), against the recorded next state;
* observation error: ``|f_Z(s', a, omega) - o|`` per component, beside the same figure for a
  fresh draw of the true model (two independent noises: that is the floor);
* likelihood ranking, as the particle filter uses it: for each held-out observation ``o_j``
  (with its action), the recorded ``s'_j`` against the other candidates' states ``s'_i``.
  AUC = P(l(s'_j, a_j, o_j) > l(s'_i, a_j, o_j)), and top-1 = how often the recorded state
  scores highest, for the learned ``l`` and for the exact ``observation_log_prob``;
* stalled moves: held-out transitions whose state did not change although the action is not
  a no-op (an action that never moves anything in the data); for FloorPositioning, moves a
  wall blocked. Reports how often ``f_T`` also leaves such states put (recall: a learned
  model that walks through walls keeps the planner pushing against them) and how often it
  stalls a move that really happened;
* spurious evidence: over the (state, other state, observation) triples that the exact
  likelihood can hardly tell apart (log-ratio under 1 nat), the mean error of the learned
  log-ratio. The filter multiplies these ratios step after step, so a few nats per step
  become a confident belief in the wrong state (FloorPositioning's mirrored floors).

* per state leaf, the exact-match rate of ``f_T(s, a)`` (at the model's transition temperature)
  with the recorded ``s'``, on the rows where the data changes that leaf and on those where it
  does not (:func:`leaf_change_accuracy`): a rare change, such as RockSample's SAMPLE turning a
  good rock bad in 0.4 % of the rows, is invisible in a mean error. For a model of discrete
  observations (ids, a categorical observation model) only these figures are reported.

The likelihood figures are those of ``l`` as trained: the model is loaded with
``likelihood_exponent=1`` (the filter's tempering ``beta`` would scale the nats by ``beta``
and leave the rankings alone).

    python benchmarks/learned_model_accuracy.py --run runs/fp
    python benchmarks/learned_model_accuracy.py --run runs/fp/learned_model.pt --transitions 5000 --json acc.json
    python benchmarks/learned_model_accuracy.py --run runs/rs --data data/rs   # per leaf, on a data set
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import torch

from torchrl_voila.data import collect_transitions, load_transitions
from torchrl_voila.envs import LearnedDiscreteObservationModel, LearnedPOMDPModel


def pair_scores(log_likelihood, states, actions, observations, candidates: int) -> torch.Tensor:
    """``scores[j, i] = log_likelihood(state_i, action_j, observation_j)``, all pairs at once."""
    m = candidates
    i = torch.arange(m).repeat(m)  # state index, fastest
    j = torch.arange(m).repeat_interleave(m)  # observation index
    return log_likelihood(states[i], actions[j], observations[j]).reshape(m, m).double()


def ranking(scores: torch.Tensor) -> tuple[float, float]:
    """AUC and top-1 of the recorded state among the candidates, per observation.

    ``scores[j, i]``: score of state ``i`` for observation ``j`` (:func:`pair_scores`); the
    recorded state of observation ``j`` is ``i = j``.
    """
    m = scores.shape[0]
    positive = scores.diagonal().unsqueeze(1)
    off_diagonal = ~torch.eye(m, dtype=torch.bool)
    auc = ((positive > scores).float() + 0.5 * (positive == scores).float())[off_diagonal].mean()
    top1 = (scores.argmax(1) == torch.arange(m)).float().mean()
    return float(auc), float(top1)


def spurious_evidence(learned: torch.Tensor, exact: torch.Tensor, threshold: float = 1.0) -> tuple[float, int]:
    """Mean ``|learned log-ratio - exact log-ratio|`` over the pairs the exact one barely separates.

    ``learned[j, i]``, ``exact[j, i]``: scores of state ``i`` for observation ``j`` (the
    recorded state of ``j`` is ``i = j``). Returns the mean (NaN without such pairs) and the
    number of pairs with ``|exact log-ratio| < threshold``.
    """
    m = learned.shape[0]
    learned_ratio = learned.diagonal().unsqueeze(1) - learned
    exact_ratio = exact.diagonal().unsqueeze(1) - exact
    hard = (exact_ratio.abs() < threshold) & ~torch.eye(m, dtype=torch.bool)
    count = int(hard.sum())
    if count == 0:
        return float("nan"), 0
    return float((learned_ratio - exact_ratio).abs()[hard].mean()), count


def stalled_moves(state, next_state, learned_next, action) -> dict:
    """Recall and false-stall rate of ``f_T`` on transitions where the state stayed put.

    All arguments are flat state vectors ``[N, D]`` (and actions ``[N]``). A learned step
    counts as stalled when shorter than a fifth of the median true step.
    """
    true_step = (next_state - state).norm(dim=-1)
    learned_step = (learned_next - state).norm(dim=-1)
    stalled = true_step == 0
    no_op = torch.zeros_like(stalled)
    for a in action.unique():
        of_a = action == a
        no_op |= of_a & bool(stalled[of_a].all())
    moved = ~stalled
    if not moved.any():
        return {"stalled_moves": 0, "stalled_recall_learned": float("nan"), "false_stall_rate_learned": float("nan")}
    learned_stalled = learned_step < 0.2 * true_step[moved].median()
    blocked = stalled & ~no_op
    return {
        "stalled_moves": int(blocked.sum()),
        "stalled_recall_learned": float(learned_stalled[blocked].float().mean()) if blocked.any() else float("nan"),
        "false_stall_rate_learned": float(learned_stalled[moved].float().mean()),
    }


@torch.no_grad()
def leaf_change_accuracy(model: LearnedPOMDPModel, data, *, seed: int, chunk: int = 8192) -> dict:
    """Per state leaf: rows where the data changes it, and ``f_T``'s exact-match rate there and elsewhere.

    ``f_T(s, a)`` is drawn once per row (at ``model.transition_temperature``); a leaf matches
    when every element equals the recorded ``s'``. Returns ``{"leaf/<key>/changed": count,
    "leaf/<key>/exact_changed": rate, "leaf/<key>/exact_unchanged": rate}`` (NaN without such rows).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_voila.envs import LearnedPOMDPModel, make_model
        >>> class Stay(LearnedPOMDPModel):          # a "learned" model that never moves the tiger
        ...     def _transition(self, state, action, generator):
        ...         return state.clone()
        >>> from torchrl_voila.modules import Generator, LikelihoodModel
        >>> task = make_model("tiger")
        >>> model = Stay(task, Generator(2, 2, 3, hidden_dim=8), Generator(2, 2, 3, hidden_dim=8),
        ...              LikelihoodModel(2, 3, 2, hidden_dim=8))
        >>> state = TensorDict({"tiger": torch.tensor([0, 1, 0, 1])}, [4])
        >>> data = TensorDict({"state": state, "action": torch.zeros(4, dtype=torch.long),
        ...                    "next": {"state": TensorDict({"tiger": torch.tensor([0, 1, 1, 0])}, [4])}}, [4])
        >>> leaf_change_accuracy(model, data, seed=0)
        {'leaf/tiger/changed': 2, 'leaf/tiger/exact_changed': 0.0, 'leaf/tiger/exact_unchanged': 1.0}
    """
    gen = torch.Generator().manual_seed(seed)
    keys = list(model.target_codec.keys)
    changed = {key: [] for key in keys}
    exact = {key: [] for key in keys}
    n = data.batch_size[0]
    for start in range(0, n, chunk):
        part = data[start : start + chunk]
        state, recorded = part["state"], part["next", "state"]
        learned = model._transition(state, part["action"].reshape(-1).long(), gen)
        for key in keys:
            changed[key].append((recorded.get(key) != state.get(key)).reshape(len(part), -1).any(-1))
            exact[key].append((learned.get(key) == recorded.get(key)).reshape(len(part), -1).all(-1))
    out = {}
    for key in keys:
        moved, right = torch.cat(changed[key]), torch.cat(exact[key])
        name = "/".join(key) if isinstance(key, tuple) else key
        out[f"leaf/{name}/changed"] = int(moved.sum())
        out[f"leaf/{name}/exact_changed"] = float(right[moved].float().mean()) if moved.any() else float("nan")
        out[f"leaf/{name}/exact_unchanged"] = float(right[~moved].float().mean()) if (~moved).any() else float("nan")
    return out


def evaluate_accuracy(model: LearnedPOMDPModel, data, *, candidates: int, seed: int) -> dict:
    """The figures of the module docstring for ``model`` on the held-out ``data``."""
    task = model.task_model
    gen = torch.Generator().manual_seed(seed)
    action = data["action"]
    next_state, observation = data["next", "state"], data["next", "observation"]
    n = action.shape[0]
    learned_next = model.step(data.select("state", "action").clone(), generator=gen)["next"]
    state_error = (model.state_codec.encode(learned_next["state"]) - model.state_codec.encode(next_state)).norm(dim=-1)

    # Observations of the *recorded* next state (f_Z alone, without f_T's error), and the true
    # model stepped again from (s, a) for the same figure and the determinism check.
    omega = torch.randn(n, model.observation_codec.dim, generator=gen)
    learned_obs = model.observation_codec.decode(
        model.observation_generator(model.state_codec.encode(next_state), action, omega)
    )
    true_again = task.step(data.select("state", "action").clone(), generator=gen)["next"]
    codec = model.observation_codec
    learned_obs_error = (codec.encode(learned_obs) - codec.encode(observation)).abs()
    true_obs_error = (codec.encode(true_again["observation"]) - codec.encode(observation)).abs()
    deterministic = bool(torch.equal(model.state_codec.encode(true_again["state"]), model.state_codec.encode(next_state)))
    m = min(candidates, n)
    pick = torch.randperm(n, generator=gen)[:m]
    states_m, actions_m, obs_m = next_state[pick], action[pick], observation[pick]
    learned_scores = pair_scores(model.observation_log_prob, states_m, actions_m, obs_m, m)
    exact_scores = pair_scores(task.observation_log_prob, states_m, actions_m, obs_m, m)
    learned_auc, learned_top1 = ranking(learned_scores)
    exact_auc, exact_top1 = ranking(exact_scores)
    spurious, num_hard = spurious_evidence(learned_scores, exact_scores)
    encode = model.state_codec.encode
    stalled = stalled_moves(encode(data["state"]), encode(next_state), encode(learned_next["state"]), action)
    return {
        "held_out_transitions": n,
        "transition_error_mean": float(state_error.mean()),
        "transition_error_median": float(state_error.median()),
        "transition_error_p95": float(state_error.quantile(0.95)),
        "true_dynamics_deterministic": deterministic,
        **stalled,
        "observation_abs_error_learned": float(learned_obs_error.mean()),
        "observation_abs_error_true_model": float(true_obs_error.mean()),
        "likelihood_candidates": m,
        "likelihood_auc_learned": learned_auc,
        "likelihood_auc_exact": exact_auc,
        "likelihood_top1_learned": learned_top1,
        "likelihood_top1_exact": exact_top1,
        "hard_pairs": num_hard,
        "spurious_evidence_nats": spurious,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", required=True, help="run folder of `voila train` or a learned_model.pt")
    parser.add_argument("--transitions", type=int, default=5000, help="held-out transitions (default 5,000)")
    parser.add_argument("--candidates", type=int, default=256, help="states ranked per observation (default 256)")
    parser.add_argument("--seed", type=int, default=12345, help="seed of the held-out data (not the training seed)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", default=None, help="also write the figures to this file")
    parser.add_argument("--data", default=None,
                        help="measure on this data set of `voila collect` (e.g. the training data) instead of fresh "
                             "held-out transitions")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    path = Path(args.run)
    path = path / "learned_model.pt" if path.is_dir() else path
    if not path.is_file():
        print(f"learned_model_accuracy: no learned model at {path}", file=sys.stderr)
        return 2
    model = LearnedPOMDPModel.load(path, likelihood_exponent=1.0)  # l as trained, untempered
    problem = model.problem or {}
    if "name" not in problem:
        print(f"learned_model_accuracy: {path} records no problem", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as scratch, torch.no_grad():
        folder = Path(args.data) if args.data else Path(scratch) / "data"
        if not args.data:
            collect_transitions(problem["name"], args.transitions, folder, problem_kwargs=problem.get("kwargs", {}),
                                seed=args.seed, progress=False, verbose=False)
        buffer = load_transitions(folder)
        data = buffer[:]
        data = data.to_tensordict() if hasattr(data, "to_tensordict") else data
        figures = {"data": str(folder) if args.data else f"held out (seed {args.seed})",
                   "transitions": data.batch_size[0], "transition_temperature": model.transition_temperature}
        if not isinstance(model, LearnedDiscreteObservationModel):  # f_Z and l of a continuous observation model
            figures.update(evaluate_accuracy(model, data, candidates=args.candidates, seed=args.seed))
        figures.update(leaf_change_accuracy(model, data, seed=args.seed))
    figures = {"model": str(path), "problem": problem["name"], **figures}
    width = max(map(len, figures))
    for key, value in figures.items():
        print(f"{key:<{width}}  {value:.4g}" if isinstance(value, float) else f"{key:<{width}}  {value}")
    if args.json:
        from torchrl_voila.io.atomic import atomic_write_json

        atomic_write_json(args.json, figures)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
