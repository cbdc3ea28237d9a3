"""VOiLA's frozen image encoder for the RL baseline: the same 64-d latent the learned model plans in.

The paper's recurrent SAC sees a camera frame through the encoder VOiLA's autoencoder stage
trained, frozen. :func:`load_encoder` finds that encoder (a learned model file, or a ``voila
train`` run folder: its ``learned_model.pt``, or, when only ``--stage autoencoder`` ran, the
finished ``checkpoints/autoencoder.pt``); :func:`encoder_record` and :func:`encoder_from_record`
put it in a recurrent-SAC checkpoint and take it out again, so a trained run needs nothing
else to act (``voila bench --planner rsac``). In the env it is applied by
:class:`~torchrl_voila.envs.ImageEncoderTransform`, which replaces the frame by its latent.
"""
from __future__ import annotations

import os
from pathlib import Path

import torch

from torchrl_voila.io.fileformat import CheckpointError, check_plain_kwargs, state_checksum
from torchrl_voila.modules.autoencoder import ImageEncoder

__all__ = ["encoder_from_record", "encoder_record", "load_encoder"]


def load_encoder(source: str | os.PathLike | torch.nn.Module, image_shape=None) -> ImageEncoder:
    """The frozen :class:`~torchrl_voila.modules.ImageEncoder` of a VOiLA model or training run.

    Args:
        source: an ``ImageEncoder``; a learned model file (``RUN/learned_model.pt``); or a
            ``voila train`` run folder of an image problem, whose ``learned_model.pt`` is used,
            or, if there is none yet (the run stopped after ``--stage autoencoder``, or is
            still training later stages), its finished autoencoder stage checkpoint.
        image_shape: the problem's frame shape ``(C, H, W)``, needed to rebuild an encoder
            from a stage checkpoint (which records the widths, not the frames).

    Examples:
        >>> import tempfile
        >>> load_encoder(tempfile.mkdtemp(), image_shape=(3, 32, 32))
        Traceback (most recent call last):
        ...
        torchrl_voila.io.fileformat.CheckpointError: ... holds no image encoder: neither learned_model.pt nor a finished checkpoints/autoencoder.pt; train one with `voila train --data DATA --out ... --stage autoencoder`
    """
    if isinstance(source, ImageEncoder):
        return source.eval().requires_grad_(False)
    if isinstance(source, torch.nn.Module):
        raise TypeError(f"an encoder must be an ImageEncoder, got {type(source).__name__}")
    from torchrl_voila.envs.learned import LearnedPOMDPModel

    path = Path(source)
    if path.is_file():
        return LearnedPOMDPModel.load_observation_encoder(path)
    if not path.is_dir():
        raise CheckpointError(f"encoder {path} does not exist: give a learned model file or a `voila train` run folder")
    if (path / "learned_model.pt").is_file():
        return LearnedPOMDPModel.load_observation_encoder(path / "learned_model.pt")
    return _stage_encoder(path, image_shape)


def _stage_encoder(run: Path, image_shape) -> ImageEncoder:
    """The encoder of a run folder's finished autoencoder stage, built from the stage's recorded config."""
    from torchrl_voila.io.fileformat import load_checkpoint
    from torchrl_voila.trainers.config import IMAGE_STAGE, TrainingConfig, build_autoencoder
    from torchrl_voila.trainers.stages import restore_networks

    path = run / "checkpoints" / f"{IMAGE_STAGE}.pt"
    stage = load_checkpoint(path, kind="stage") if path.is_file() else None
    if stage is None or stage.get("stage") != IMAGE_STAGE or stage.get("step", 0) < stage.get("total_steps", 1):
        raise CheckpointError(f"{run} holds no image encoder: neither learned_model.pt nor a finished "
                              f"checkpoints/{IMAGE_STAGE}.pt; train one with `voila train --data DATA --out {run} "
                              f"--stage {IMAGE_STAGE}`")
    if image_shape is None:
        raise ValueError(f"rebuilding the encoder of {path} needs the problem's image_shape (C, H, W)")
    recorded = check_plain_kwargs({k: list(v) if isinstance(v, tuple) else v for k, v in stage["config"].items()},
                                  str(path))
    config = TrainingConfig(**{**recorded, "device": "cpu"}).validate()
    autoencoder, _ = build_autoencoder(tuple(image_shape), config)
    restore_networks({IMAGE_STAGE: autoencoder}, stage, IMAGE_STAGE)
    return autoencoder.encoder.eval().requires_grad_(False)


def encoder_record(encoder: ImageEncoder, source) -> dict:
    """What a checkpoint keeps of the encoder: where it came from, its arguments, weights and checksum."""
    weights = {k: v.detach().cpu().clone() for k, v in encoder.state_dict().items()}
    return {"source": str(source) if not isinstance(source, torch.nn.Module) else None,
            "kwargs": encoder.constructor_kwargs(), "weights": weights, "checksum": state_checksum(weights)}


def encoder_from_record(record: dict, where: str) -> ImageEncoder:
    """Rebuild the frozen encoder :func:`encoder_record` saved (plain arguments only)."""
    try:
        encoder = ImageEncoder(**check_plain_kwargs(record["kwargs"], where))
        encoder.load_state_dict(record["weights"])
    except (KeyError, TypeError, RuntimeError) as err:
        raise CheckpointError(f"{where}: its image encoder cannot be rebuilt ({err})") from err
    return encoder.eval().requires_grad_(False)
