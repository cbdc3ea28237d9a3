"""``voila train``: train VOiLA's learned model (diffusion -> distill -> likelihood) on a data set.

For image observations an ``autoencoder`` stage runs first and the others learn in its latent
(``--latent-dim``, 64 by default as in the paper).

Defaults finish in a few minutes on a laptop CPU; ``--large`` selects wider networks and ten
times the steps (GPU scale; the paper states no training hyperparameters). Interrupted runs
resume from their checkpoints when rerun with the same ``--out``::

    voila train --data data/floor --out runs/floor
    voila train --data data/floor --out runs/floor --stage likelihood --steps 3000
"""
from __future__ import annotations

import argparse
import dataclasses

__all__ = ["configure", "run", "config_from_args"]

_STAGE_CHOICES = ("all", "autoencoder", "diffusion", "distill", "likelihood", "transition")
_STAGE_STEPS = _STAGE_CHOICES[1:]


def configure(parser: argparse.ArgumentParser) -> None:
    from torchrl_voila.trainers.training import TrainingConfig

    defaults = TrainingConfig()
    parser.add_argument("--data", required=True, help="data set folder written by `voila collect`")
    parser.add_argument("--out", required=True, help="run folder (checkpoints, logs, learned_model.pt)")
    parser.add_argument("--stage", default="all", choices=_STAGE_CHOICES)
    parser.add_argument("--steps", type=int, default=None, help="optimizer steps of every selected stage")
    parser.add_argument("--large", action="store_true", help="GPU-scale preset (width 256, larger batches, 4x the steps)")
    for stage in _STAGE_STEPS:
        parser.add_argument(f"--{stage}-steps", type=int, default=None,
                            help=f"steps of the {stage} stage (default {getattr(defaults, f'{stage}_steps')})"
                                 + {"autoencoder": " (image observations only)",
                                    "transition": " (a categorical transition model only)"}.get(stage, ""))
    for field, kind in (("batch_size", int), ("likelihood_batch_size", int), ("likelihood_cluster_size", int),
                        ("likelihood_neighbour_pool", int), ("likelihood_fourier_features", int),
                        ("likelihood_fourier_scale", float), ("likelihood_ensemble", int),
                        ("likelihood_local_negatives", int), ("likelihood_local_shift", float),
                        ("likelihood_local_turn", float), ("likelihood_form", str),
                        ("likelihood_nll_weight", float), ("likelihood_fourier_keys", str),
                        ("likelihood_contrastive_weight", float), ("likelihood_state_keys", str),
                        ("likelihood_hidden_dim", int), ("likelihood_exponent", float),
                        ("likelihood_features", _on_off),
                        ("sampler_fourier_features", int),
                        ("sampler_fourier_scale", float), ("generator_hidden_dim", int), ("learning_rate", float),
                        ("lr_schedule", str), ("lr_final_fraction", float),
                        ("hidden_dim", int), ("num_layers", int), ("num_ode_steps", int),
                        ("distill_noise_draws", int), ("distill_init", str), ("distill_patience", int),
                        ("distill_check_every", int), ("distill_check_rows", int), ("distill_min_improvement", float),
                        ("checkpoint_every", int), ("log_every", int),
                        ("seed", int), ("autoencoder_batch_size", int), ("latent_dim", int),
                        ("autoencoder_channels", str), ("observation_model", str),
                        ("transition_model", str), ("transition_change_share", float)):
        default = getattr(defaults, field)
        shown = ",".join(map(str, default)) if isinstance(default, tuple) else default  # channels: "32,64,128"
        if field == "likelihood_state_keys":
            shown = "the problem's declaration (all leaves unless it declares some); 'all': every leaf"
        if field == "likelihood_features":
            shown = ("off (on or off: the likelihood also reads the problem's derived features of the state; "
                     "LeggedNavigation's training defaults turn it on)")
        parser.add_argument("--" + field.replace("_", "-"), type=kind, default=None, help=f"default {shown}")
    parser.add_argument("--no-problem-defaults", dest="problem_defaults", action="store_const", const=False,
                        default=None, help="train with the package's defaults even where the problem declares its "
                                           "own (POMDPModel.training_defaults)")
    parser.add_argument("--device", default=None, help="cpu (default) or cuda")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch CPU threads (default: torch's; 1 is fastest on a busy shared CPU)")
    parser.add_argument("--no-resume", action="store_true", help="retrain the selected stages from scratch")
    parser.add_argument("--force", action="store_true",
                        help="retrain any stage whose checkpoint was made from other data, another stage config or "
                             "another teacher (default: refuse and name what differs)")
    parser.add_argument("--logger", default="auto", choices=["auto", "csv", "tensorboard", "wandb", "mlflow", "none"],
                        help="TorchRL logger for the metrics (auto: CSV, plus TensorBoard when installed)")
    parser.add_argument("--no-progress", action="store_true", help="hide progress bars")


def _on_off(text: str) -> bool:
    """A yes/no flag's value: ``on``/``true``/``1`` or ``off``/``false``/``0``."""
    words = {"on": True, "true": True, "1": True, "off": False, "false": False, "0": False}
    if text.strip().lower() not in words:
        raise argparse.ArgumentTypeError(f"expected on or off, got {text!r}")
    return words[text.strip().lower()]


def config_from_args(args: argparse.Namespace):
    """The :class:`~torchrl_voila.trainers.training.TrainingConfig` an argument namespace asks for."""
    from torchrl_voila.trainers.training import TrainingConfig

    config = TrainingConfig.large() if args.large else TrainingConfig()
    overrides = {}
    if args.steps is not None:  # a problem without images ignores autoencoder_steps
        for stage in _STAGE_STEPS if args.stage == "all" else (args.stage,):
            overrides[f"{stage}_steps"] = args.steps
    for field in [f.name for f in dataclasses.fields(TrainingConfig)]:
        value = getattr(args, field, None)
        if value is not None:
            overrides[field] = value
    # What the command line sets is chosen, even where it equals the package default: a
    # problem's training_defaults must not replace it.
    overrides["explicit_fields"] = tuple(sorted(overrides))
    return dataclasses.replace(config, **overrides)


def _checked_config(args: argparse.Namespace):
    """:func:`config_from_args`, validated, with errors naming the flag rather than the field."""
    flags = [("--steps", args.steps)] + [(f"--{stage}-steps", getattr(args, f"{stage}_steps"))
                                         for stage in _STAGE_STEPS]
    for flag, value in flags:
        if value is not None and value < 1:  # 0 steps would train nothing and then report "not trained"
            raise ValueError(f"{flag} must be >= 1, got {value}")
    config = config_from_args(args)
    try:
        return config.validate()
    except ValueError as err:
        field = str(err).split(" ", 1)[0]
        if field in {f.name for f in dataclasses.fields(config)}:
            raise ValueError(f"--{field.replace('_', '-')}{str(err)[len(field):]}") from err
        raise


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    import torch

    from torchrl_voila.cli.args import check_output_folder
    from torchrl_voila.trainers.training import train_voila

    # Checked before any work; `voila`'s main prints errors as one line on stderr.
    if not Path(args.data).is_dir():
        raise FileNotFoundError(f"--data {args.data}: no such folder; write a data set there with "
                                f"`voila collect --out {args.data}`")
    if args.threads is not None and args.threads < 1:
        raise ValueError(f"--threads must be >= 1, got {args.threads}")
    config = _checked_config(args)
    check_output_folder(args.out, create=False)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    summary = train_voila(
        args.data,
        args.out,
        stage=args.stage,
        config=config,
        resume=not args.no_resume,
        progress=not args.no_progress,
        logger=args.logger,
        force=args.force,
    )
    if summary["learned_model"] is None:
        print("no learned model yet: not every stage is trained; run `voila train --stage all` on this folder")
    return 0
