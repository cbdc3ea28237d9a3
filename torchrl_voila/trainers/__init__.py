"""Training loops, checkpoints and the evaluation harness."""
from torchrl_voila.trainers.evaluation import (
    EpisodeResult,
    build_planner,
    evaluate,
    format_table,
    register_planner,
    run_episode,
    summarize,
)
from torchrl_voila.trainers.checkpoint import (
    CheckpointError,
    capture_rng_state,
    load_checkpoint,
    restore_rng_state,
    save_checkpoint,
)
from torchrl_voila.trainers.training import STAGES, TrainingConfig, build_networks, train_voila

__all__ = [
    "EpisodeResult",
    "build_planner",
    "evaluate",
    "format_table",
    "register_planner",
    "run_episode",
    "summarize",
    "CheckpointError",
    "capture_rng_state",
    "load_checkpoint",
    "restore_rng_state",
    "save_checkpoint",
    "STAGES",
    "TrainingConfig",
    "build_networks",
    "train_voila",
]
