"""Seconds per particle-filter update with a learned model: the bootstrap path beside the fused one.

Issue 17 item 5: a filter update of a learned FloorPositioning model at 20K particles. Two
ways of running the same :class:`~torchrl_voila.modules.ParticleFilter` on the same model,
timed interleaved round by round in one process (a load spike hits both):

- ``bootstrap``: what the filter did before the learned model had its own proposal: the
  generic :meth:`POMDPModel._propose <torchrl_voila.envs.POMDPModel.propose>` (``model.step``,
  which also samples ``f_Z`` and throws it away, then ``observation_log_prob`` with the
  observation copied to every particle), rejuvenation recomputing ``l`` of the current
  particles, the likelihood ensemble's members called one after the other;
- ``fused``: the model's :meth:`~torchrl_voila.envs.LearnedPOMDPModel.propose` (``f_T``
  only), ``l(s')`` of the weighting step reused at the resampled particles, the members in
  one batched matmul per layer, the ``(a, o)`` half of the first layer once per update.

The networks are the architecture ``voila train``'s defaults build (``TrainingConfig()``:
width 128 x 3 layers, 32 Fourier features, a 3-member likelihood ensemble), untrained unless
``--run`` names a trained model folder (timing hardly depends on the weights; the accepted
share of rejuvenation moves does not change the work). Reports the median wall and CPU
(``time.process_time``) seconds per update and the ratio.

With ``FROZEN=DIR`` it times the package in ``DIR`` instead of the installed one (``git archive
REV torchrl_voila | tar -x -C DIR``): on a revision from before the model had its own
proposal, its ``fused`` row is that revision's filter update, to compare across commits.

    python benchmarks/filter_update.py                        # 20,000 particles, 1 thread
    python benchmarks/filter_update.py --particles 5000 20000 --run runs/fp --json filter.json
    FROZEN=/tmp/before python benchmarks/filter_update.py     # another revision's package
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

if os.environ.get("FROZEN"):  # before anything imports the installed (editable) package
    sys.meta_path[:] = [finder for finder in sys.meta_path if "editable" not in type(finder).__module__
                        and "_EditableFinder" not in type(finder).__name__]
    sys.path.insert(0, os.environ["FROZEN"])

import torch  # noqa: E402

from torchrl_voila.envs.learned import LearnedPOMDPModel  # noqa: E402
from torchrl_voila.envs.model import POMDPModel  # noqa: E402
from torchrl_voila.envs.problems.floor_positioning import FloorPositioning  # noqa: E402
from torchrl_voila.io.atomic import atomic_write_json  # noqa: E402
from torchrl_voila.modules import ParticleFilter  # noqa: E402
from torchrl_voila.trainers.config import TrainingConfig, build_networks  # noqa: E402


class _MembersOneByOne(torch.nn.Module):
    """A likelihood ensemble called member by member on per-particle rows (no grouped path)."""

    def __init__(self, ensemble) -> None:
        super().__init__()
        self.members = getattr(ensemble, "members", [ensemble])
        self.normalizer = ensemble.state_normalizer

    @property
    def state_normalizer(self):
        return self.normalizer

    def forward(self, next_state, action, observation):
        return torch.stack([member(next_state, action, observation) for member in self.members]).mean(0)


class _BootstrapLearned(LearnedPOMDPModel):
    """The same networks behind the generic bootstrap proposal and an uncached rejuvenation."""

    def _propose(self, belief, action, observation, generator):
        return POMDPModel._propose(self, belief, action, observation, generator)

    def rejuvenate(self, belief, action, observation, *, prior=None, generator=None, log_likelihood=None):
        return super().rejuvenate(belief, action, observation, prior=prior, generator=generator)


def build_models(run: str | None) -> tuple[LearnedPOMDPModel, LearnedPOMDPModel]:
    if run is not None:
        fused = LearnedPOMDPModel.load(os.path.join(run, "learned_model.pt"))
    else:
        task = FloorPositioning(seed=0)
        nets = build_networks(2, 4, task.num_actions, TrainingConfig())
        fused = LearnedPOMDPModel(task, nets["transition_generator"][0], nets["observation_generator"][0],
                                  nets["likelihood"][0], network_kwargs={k: v[1] for k, v in nets.items()},
                                  transition_residual=True)
    options = dict(transition_residual=fused.transition_residual,
                   rejuvenation_scale=fused.rejuvenation_scale, likelihood_exponent=fused.likelihood_exponent,
                   observation_check=fused.observation_check,
                   observation_check_penalty=fused.observation_check_penalty,
                   transition_temperature=fused.transition_temperature)
    bootstrap = _BootstrapLearned(fused.task_model, fused.transition_generator, fused.observation_generator,
                                  _MembersOneByOne(fused.likelihood), **options)
    return bootstrap, fused


def time_updates(filters: dict, belief, action, observation, rounds: int) -> dict:
    """Median wall and CPU seconds of one update per filter, interleaved round by round."""
    for pf in filters.values():  # warm-up
        pf.update(belief, action, observation, generator=torch.Generator().manual_seed(0))
    wall = {name: [] for name in filters}
    cpu = {name: [] for name in filters}
    for r in range(rounds):
        for name, pf in filters.items():
            gen = torch.Generator().manual_seed(r)
            start, start_cpu = time.perf_counter(), time.process_time()
            pf.update(belief, action, observation, generator=gen)
            wall[name].append(time.perf_counter() - start)
            cpu[name].append(time.process_time() - start_cpu)
    return {name: (statistics.median(wall[name]), statistics.median(cpu[name])) for name in filters}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--particles", type=int, nargs="+", default=[20_000])
    parser.add_argument("--run", default=None, help="a voila train run folder (default: untrained default networks)")
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    bootstrap, fused = build_models(args.run)
    filters = {"bootstrap": ParticleFilter(bootstrap), "fused": ParticleFilter(fused)}
    action = torch.tensor([1])
    # a reading from a true state, so the weights are those of a real update
    true_state = fused.task_model.initial_belief(1, generator=torch.Generator().manual_seed(1))
    step = fused.task_model.step(true_state.set("action", action), generator=torch.Generator().manual_seed(2))
    observation = step["next", "observation"]
    rows = []
    for p in args.particles:
        belief = fused.initial_belief(p, generator=torch.Generator().manual_seed(3)).unsqueeze(0)
        result = time_updates(filters, belief, action, observation, args.rounds)
        for name, (wall, cpu) in result.items():
            rows.append(dict(particles=p, path=name, wall_s=wall, cpu_s=cpu,
                             ratio_cpu=result["bootstrap"][1] / cpu))
    import torchrl_voila

    print(f"package {os.path.dirname(torchrl_voila.__file__)}")
    print(f"learned FloorPositioning ({'untrained defaults' if args.run is None else args.run}), "
          f"CPU threads {torch.get_num_threads()}, load average {os.getloadavg()[0]:.2f}")
    print(f"{'particles':>10} {'path':<10}{'wall s':>9}{'CPU s':>9}{'speed-up (CPU)':>16}")
    for row in rows:
        print(f"{row['particles']:>10} {row['path']:<10}{row['wall_s']:>9.3f}{row['cpu_s']:>9.3f}"
              f"{row['ratio_cpu']:>16.2f}")
    if args.json:
        atomic_write_json(args.json, dict(args=vars(args), rows=rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
