"""Samples per second: the distilled one-pass Generator vs the diffusion ODE sampler.

Paper section III-B-2: distillation cuts sampling cost by up to 283x; the paper's distilled
samplers reach about 5.9e4 samples/s on LeggedNavigation (GPU), its diffusion models 2.1e2
and 7.2e2. Both samplers are timed side by side in one run, on the same batch, on CPU and,
when present, CUDA. By default the networks are the configuration ``voila train`` trains
(:class:`~torchrl_voila.trainers.TrainingConfig`: width, layers, the conditioning's Fourier
features, the generator's own width, the teacher's ``num_ode_steps``) with FloorPositioning's
dimensions (state 2, observation 4, 9 actions); ``--sample-dim`` etc. change them.
Throughput does not depend on the weights, so the networks are untrained. The ratio to the
teacher at its trained step count is mostly that step count (each ODE step also embeds the
diffusion time); a smaller student (``--generator-hidden``) raises it further.

    python benchmarks/sampler_throughput.py                     # batch 10,000, the trained configuration
    python benchmarks/sampler_throughput.py --ode-steps 32 128 --json results.json
"""
from __future__ import annotations

import argparse
import os
import statistics
import time

import torch
from tqdm.auto import tqdm

from torchrl_voila.io.atomic import atomic_write_json
from torchrl_voila.modules import Denoiser, Generator, ode_sample
from torchrl_voila.trainers.config import TrainingConfig

#: the paper's distilled samplers on LeggedNavigation (GPU), samples per second
PAPER_SAMPLES_PER_SECOND = 5.9e4


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_interleaved(calls: dict, device: torch.device, rounds: int, progress: bool) -> dict:
    """Median wall time per call of each ``calls[name]()``, the calls interleaved round by round.

    Interleaving makes the ratios fair on a shared machine: a load spike hits every sampler
    of a round, not just the one being timed.
    """
    for fn in calls.values():  # warm-up
        fn()
    _sync(device)
    times = {name: [] for name in calls}
    for _ in tqdm(range(rounds), desc=f"{device.type} rounds", disable=not progress, leave=False):
        for name, fn in calls.items():
            start = time.perf_counter()
            fn()
            _sync(device)
            times[name].append(time.perf_counter() - start)
    return {name: statistics.median(values) for name, values in times.items()}


def benchmark(args, device: torch.device) -> list[dict]:
    torch.manual_seed(0)
    fourier = dict(cond_fourier_features=args.fourier_features, fourier_scale=args.fourier_scale)
    denoiser = Denoiser(
        args.sample_dim, args.cond_dim, args.num_actions, hidden_dim=args.hidden, num_layers=args.layers, **fourier
    ).to(device).eval()
    generator = Generator(
        args.sample_dim, args.cond_dim, args.num_actions,
        hidden_dim=args.generator_hidden or args.hidden, num_layers=args.layers, **fourier
    ).to(device).eval()
    rng = torch.Generator(device=device).manual_seed(0)
    cond = torch.randn(args.batch, args.cond_dim, device=device, generator=rng)
    action = torch.randint(args.num_actions, (args.batch,), device=device, generator=rng)
    noise = torch.randn(args.batch, args.sample_dim, device=device, generator=rng)
    # planner-style calls: no grad, no value checks (a device sync on CUDA)
    denoiser.check_input_values = generator.check_input_values = False

    def run_generator():
        with torch.no_grad():
            return generator(cond, action, noise)

    calls = {"generator": run_generator}
    for steps in args.ode_steps:
        calls[steps] = lambda steps=steps: ode_sample(denoiser, cond, action, noise, num_steps=steps)
    median = time_interleaved(calls, device, args.rounds, not args.no_progress)
    gen_time = median["generator"]
    rows = [dict(device=str(device), sampler="generator", ode_steps=None, seconds_per_batch=gen_time,
                 samples_per_second=args.batch / gen_time, ratio=1.0)]
    for steps in args.ode_steps:
        rows.append(dict(device=str(device), sampler="ode", ode_steps=steps, seconds_per_batch=median[steps],
                         samples_per_second=args.batch / median[steps], ratio=median[steps] / gen_time))
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    trained = TrainingConfig()
    parser.add_argument("--batch", type=int, default=10_000)
    parser.add_argument("--ode-steps", type=int, nargs="+", default=[trained.num_ode_steps],
                        help=f"ODE steps to time (the teacher's at training: {trained.num_ode_steps})")
    parser.add_argument("--hidden", type=int, default=trained.hidden_dim)
    parser.add_argument("--generator-hidden", type=int, default=trained.generator_hidden_dim,
                        help="student width (default: the trained one, else --hidden)")
    parser.add_argument("--layers", type=int, default=trained.num_layers)
    parser.add_argument("--fourier-features", type=int, default=trained.sampler_fourier_features,
                        help="random Fourier features of the condition (0: none)")
    parser.add_argument("--fourier-scale", type=float, default=trained.sampler_fourier_scale)
    parser.add_argument("--sample-dim", type=int, default=2, help="default: FloorPositioning's transition")
    parser.add_argument("--cond-dim", type=int, default=2)
    parser.add_argument("--num-actions", type=int, default=9)
    parser.add_argument("--rounds", type=int, default=7, help="timed rounds (each calls every sampler once)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument("--devices", nargs="+", default=None, help="default: cpu, and cuda when available")
    parser.add_argument("--json", default=None, help="write the rows to this file")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    devices = args.devices or (["cpu"] + (["cuda"] if torch.cuda.is_available() else []))
    rows = []
    for name in devices:
        rows += benchmark(args, torch.device(name))
    for row in rows:
        row["of_paper"] = row["samples_per_second"] / PAPER_SAMPLES_PER_SECOND
    print(f"batch {args.batch}, hidden {args.hidden} x {args.layers} layers "
          f"(generator hidden {args.generator_hidden or args.hidden}), {args.fourier_features} Fourier features "
          f"(scale {args.fourier_scale}), sample {args.sample_dim} | cond {args.cond_dim} | {args.num_actions} actions, "
          f"CPU threads {torch.get_num_threads()}, load average {os.getloadavg()[0]:.2f}")
    print(f"paper (LeggedNavigation, GPU): distilled {PAPER_SAMPLES_PER_SECOND:.1e} samples/s; "
          f"'of paper' is samples/s over that; 'ratio' is the time over the generator's")
    print(f"{'device':<8}{'sampler':<10}{'steps':>6}{'s/batch':>12}{'samples/s':>14}{'of paper':>10}{'ratio':>9}")
    for row in rows:
        steps = "-" if row["ode_steps"] is None else row["ode_steps"]
        print(f"{row['device']:<8}{row['sampler']:<10}{steps:>6}{row['seconds_per_batch']:>12.5f}"
              f"{row['samples_per_second']:>14.3e}{row['of_paper']:>10.2f}{row['ratio']:>9.1f}")
    if args.json:
        atomic_write_json(args.json, dict(args=vars(args), rows=rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
