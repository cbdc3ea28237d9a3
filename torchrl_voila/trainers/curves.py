"""Training curves as a PNG: one panel per stage, every ``loss*`` metric against the step.

The histories are the ``[step, metrics]`` rows each stage checkpoint keeps (so a resumed
stage's curve is whole); the figure is written atomically.
"""
from __future__ import annotations

import os
from pathlib import Path

from torchrl_voila.io.atomic import atomic_write

__all__ = ["plot_training_curves"]


def plot_training_curves(histories: dict[str, list], path: str | os.PathLike) -> Path:
    """Plot ``{stage: [[step, {metric: value}], ...]}`` into ``path`` (PNG); returns the path.

    Examples:
        >>> import tempfile, os
        >>> path = os.path.join(tempfile.mkdtemp(), "curves.png")
        >>> out = plot_training_curves({"diffusion": [[1, {"loss_a": 2.0}], [2, {"loss_a": 1.0}]]}, path)
        >>> out.read_bytes()[:4]
        b'\\x89PNG'
    """
    import matplotlib

    matplotlib.use("Agg", force=False)  # files only; never needs a display
    import matplotlib.pyplot as plt

    stages = [stage for stage, rows in histories.items() if rows]
    figure, axes = plt.subplots(1, max(1, len(stages)), figsize=(4.5 * max(1, len(stages)), 3.4), squeeze=False)
    for ax, stage in zip(axes[0], stages):
        rows = histories[stage]
        names = sorted({key for _, metrics in rows for key in metrics if key.startswith("loss")})
        for name in names:
            points = [(step, metrics[name]) for step, metrics in rows if name in metrics]
            ax.plot([p[0] for p in points], [p[1] for p in points], label=name.removeprefix("loss_"), linewidth=1)
        ax.set_title(stage)
        ax.set_xlabel("step")
        ax.set_ylabel("loss")
        if names:
            ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    figure.tight_layout()
    try:
        return atomic_write(path, lambda file: figure.savefig(file, format="png", dpi=100))
    finally:
        plt.close(figure)
