"""``voila train-rl``: train recurrent discrete SAC (the paper's RL baseline) on a problem.

Interrupted runs resume from their checkpoint when rerun with the same ``--out`` (``--no-resume``
starts again); a larger ``--frames`` continues a finished run. The trained policy is
evaluated through the benchmark harness with ``voila bench --planner rsac --planner-kwargs
rsac.run=RUN``::

    voila train-rl --problem floor_positioning --frames 250000 --out runs/rsac_floor
    voila bench --problem floor_positioning --planner rsac greedy --planner-kwargs rsac.run=runs/rsac_floor

Image problems read VOiLA's frozen encoder with ``--encoder RUN_OR_FILE`` (a ``voila train``
run folder, even one that ran only ``--stage autoencoder``, or its ``learned_model.pt``)::

    voila train-rl --problem legged_navigation --encoder runs/voila_legged --frames 50000 --out runs/rsac_legged
"""
from __future__ import annotations

import argparse
import dataclasses

__all__ = ["configure", "run", "config_from_args"]

#: RSACConfig fields with a flag of their own (``--hidden-dim``, ...), and their types.
_FIELDS = (("hidden_dim", int), ("mlp_cells", int), ("num_envs", int), ("frames_per_batch", int), ("slice_len", int),
           ("burn_in", int), ("batch_size", int), ("buffer_size", int), ("learning_rate", float), ("updates_per_frame", float),
           ("learning_starts", int), ("tau", float), ("target_entropy_weight", float), ("alpha_init", float),
           ("reward_scale", float), ("lr_schedule", str), ("lr_final", float), ("target_entropy_final", float),
           ("decay_frames", int), ("updates_per_frame_final", float), ("batch_size_final", int),
           ("actor_ema", float), ("eval_every", int), ("eval_episodes", int), ("seed", int))


def configure(parser: argparse.ArgumentParser) -> None:
    from torchrl_voila.rl.config import PRESETS, RSACConfig

    defaults = RSACConfig()
    parser.add_argument("--problem", required=True, help="registered problem, e.g. tiger, floor_positioning")
    parser.add_argument("--problem-kwargs", nargs="*", default=[], metavar="KEY=VALUE", help="problem arguments")
    parser.add_argument("--frames", type=int, required=True, help="environment transitions to train on")
    parser.add_argument("--preset", default=None, choices=sorted(PRESETS),
                        help="start from the settings found for a problem (docs/rl.md); the flags below override them")
    parser.add_argument("--out", required=True, help="run folder (checkpoint, logs, summary)")
    for field, kind in _FIELDS:
        parser.add_argument("--" + field.replace("_", "-"), type=kind, default=None,
                            help=f"default {getattr(defaults, field)} (or the preset's)")
    parser.add_argument("--encoder", default=None, metavar="RUN_OR_FILE",
                        help="image problems: VOiLA's frozen image encoder (a `voila train` run folder or its "
                             "learned_model.pt); the networks then read its latent instead of the frames")
    parser.add_argument("--device", default=None, help="cpu (default) or cuda")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument("--no-resume", action="store_true", help="start the run again instead of continuing it")
    parser.add_argument("--logger", default="csv", choices=["auto", "csv", "tensorboard", "wandb", "mlflow", "none"],
                        help="TorchRL logger (default csv, under RUN/logs)")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def config_from_args(args: argparse.Namespace):
    """The validated :class:`~torchrl_voila.rl.RSACConfig` the flags ask for (errors name the flag)."""
    from torchrl_voila.rl.config import RSACConfig

    overrides = {field: getattr(args, field) for field, _ in _FIELDS if getattr(args, field, None) is not None}
    if args.device is not None:
        overrides["device"] = args.device
    base = RSACConfig() if getattr(args, "preset", None) is None else RSACConfig.preset(args.preset)
    config = dataclasses.replace(base, **overrides)
    try:
        return config.validate()
    except ValueError as err:
        field = str(err).split(" ", 1)[0]
        raise ValueError(f"--{field.replace('_', '-')}{str(err)[len(field):]}") from err


def run(args: argparse.Namespace) -> int:
    import torch

    from torchrl_voila.cli.args import build_model, check_output_folder, parse_key_values
    from torchrl_voila.trainers.rsac import train_rsac

    if args.frames < 1:
        raise ValueError(f"--frames must be >= 1, got {args.frames}")
    if args.threads is not None and args.threads < 1:
        raise ValueError(f"--threads must be >= 1, got {args.threads}")
    config = config_from_args(args)
    problem_kwargs = parse_key_values(args.problem_kwargs)
    model = build_model(args.problem, problem_kwargs, flag="--problem-kwargs")  # a bad problem fails before any work
    if args.encoder is not None:
        from torchrl_voila.rl.encoder import load_encoder

        load_encoder(args.encoder, image_shape=model.observation_spec.shape)  # so does a missing or wrong encoder
    check_output_folder(args.out, create=False)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    summary = train_rsac(args.problem, args.out, frames=args.frames, problem_kwargs=problem_kwargs, config=config,
                         resume=not args.no_resume, progress=not args.no_progress, logger=args.logger,
                         encoder=args.encoder)
    final = summary["final"]
    if final is not None:
        print(f"{args.problem}: {summary['frames']} frames, {summary['updates']} updates, "
              f"{summary['wall_time_s']:.1f} s: return {final['mean_return']:.2f} ± {final['ci95_return']:.2f}, "
              f"success {100 * final['success_rate']:.0f} % ({final['episodes']} episodes); run folder {args.out}")
    return 0
