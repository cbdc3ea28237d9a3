"""Evaluate two policies on the same seeded episodes: VOPP with the exact model against VOPP
with a trained (learned) model, or any policy factory of your own.

Episode ``i`` is seeded ``seed + i`` for every policy, so both meet the same start states and
the same env noise; the harness runs them in worker processes if asked.

    python examples/evaluate_same_seeds.py --run runs/fp --episodes 20 --budget 0.5
    python examples/evaluate_same_seeds.py --train-steps 50      # trains a tiny model first
"""
from __future__ import annotations

import argparse
import functools
import tempfile
from pathlib import Path

from torchrl_voila.cli.eval import load_learned_model
from torchrl_voila.trainers.evaluation import evaluate, summarize


def _train_tiny(problem: str, steps: int, transitions: int) -> Path:
    """A deliberately small learned model (minutes of CPU at most), for trying the script."""
    from torchrl_voila.data import collect_transitions
    from torchrl_voila.trainers import TrainingConfig, train_voila

    folder = Path(tempfile.mkdtemp(prefix="voila-eval-"))
    collect_transitions(problem, transitions, folder / "data", envs_per_worker=16, progress=False, verbose=False)
    config = TrainingConfig(diffusion_steps=steps, distill_steps=steps, likelihood_steps=steps, hidden_dim=32,
                            num_layers=2, batch_size=64, likelihood_batch_size=32, num_ode_steps=4)
    train_voila(folder / "data", folder / "run", config=config, progress=False)
    return folder / "run" / "learned_model.pt"


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problem", default="floor_positioning")
    parser.add_argument("--run", default=None, help="learned_model.pt or a `voila train` folder")
    parser.add_argument("--train-steps", type=int, default=50, help="without --run: steps of a tiny model")
    parser.add_argument("--train-transitions", type=int, default=2000, help="without --run: its data set size")
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--budget", type=float, default=0.1, help="planning seconds per step")
    parser.add_argument("--max-steps", type=int, default=None, help="truncate episodes")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    model_path = Path(args.run) if args.run else _train_tiny(args.problem, args.train_steps, args.train_transitions)
    if model_path.is_dir():
        model_path = model_path / "learned_model.pt"
    learned = functools.partial(load_learned_model, str(model_path), args.problem, {}, None)  # picklable
    common = dict(planner_kwargs={"time_budget": args.budget}, episodes=args.episodes, seed=args.seed,
                  max_steps=args.max_steps, progress=False)
    results = {
        "VOPP, exact model": evaluate(args.problem, "vopp", **common),
        "VOPP, learned model": evaluate(args.problem, "vopp", planner_model=learned, **common),
    }
    for name, episodes in results.items():
        assert [r.seed for r in episodes] == list(range(args.seed, args.seed + args.episodes))  # same seeds
        s = summarize(episodes)
        print(f"{name}: return {s['mean_return']:.2f} ± {s['ci95_return']:.2f}, success {100 * s['success_rate']:.0f} %")
    return results


if __name__ == "__main__":
    main()
