"""Local negatives for the contrastive likelihood: displaced copies of the true state.

In-batch InfoNCE compares a tuple's state with the other states of the batch, nearly all of
them far away (another place, another heading). A likelihood trained only on those learns
to reject far states and stays flat near the truth: on LeggedNavigation's camera frames it
could not tell the true pose from one 0.5-2 m or 0.5 rad off (docs/results.md, "The
likelihood's localisation"). :class:`PoseShift` makes the comparison the filter needs: ``K``
copies of each tuple's ``s'`` with its planar pose moved, every other feature kept, which
:class:`~torchrl_voila.objectives.ContrastiveLikelihoodLoss` scores against the tuple's
observation beside ``s'`` itself.

The offsets are differences of i.i.d. draws, ``s'_m = s' + g_m - g_0`` with ``g_0 .. g_K ~
rho``, so ``s'`` is not the centre of its candidates. Then the candidates' joint density
given which one is true does not depend on which one it is (a translation of all ``g``
leaves it unchanged), and the softmax over the ``K + 1`` candidates has the optimum
``l(s', a, o) = log p(s' | a, o) + c(o) = log p(o | s', a) + log p(s' | a) + c'(o)``
(docs/voila.md, "The optimum of clustered InfoNCE", for how it combines with the in-batch term).
"""
from __future__ import annotations

import torch

from torchrl_voila.data.codec import SpecCodec

__all__ = ["PoseShift"]


class PoseShift:
    """``K`` copies of flat states ``[N, S]`` (a :class:`~torchrl_voila.data.SpecCodec`'s vectors)
    with the planar pose moved: ``x, y`` of the ``position`` leaf shifted, the ``orientation``
    leaf (6D: two columns of the rotation matrix), if any, turned about the vertical axis.

    Args:
        codec: the codec whose vectors the states are (the likelihood's state input).
        count: copies per state (``K >= 1``).
        shift: standard deviation of each offset draw in ``x`` and ``y`` (data units, metres
            for the robot problems); a copy's offset is the difference of two draws, so
            ``sqrt(2) * shift``.
        turn: the same for the heading (radians; ignored without an orientation leaf).
        position_key, orientation_key: the leaves holding the pose.

    Raises:
        ValueError: the codec has no continuous ``position`` leaf of at least 2 features, or
            an orientation leaf that is not 6D.

    Examples:
        >>> from torchrl.data import Composite, Unbounded
        >>> codec = SpecCodec(Composite(position=Unbounded(shape=(3,)), orientation=Unbounded(shape=(6,)),
        ...                             speed=Unbounded(shape=(1,))))
        >>> shift = PoseShift(codec, count=4, shift=0.5, turn=0.3)
        >>> state = torch.tensor([[1.0, 2.0, 0.35, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.7]])
        >>> copies = shift(state, torch.Generator().manual_seed(0))
        >>> copies.shape  # [N, K, S]
        torch.Size([1, 4, 10])
        >>> bool((copies[..., 2] == 0.35).all() and (copies[..., 9] == 0.7).all())  # z and speed kept
        True
        >>> bool(torch.allclose(copies[..., 3:5].norm(dim=-1), torch.ones(1, 4)))  # still a rotation
        True
    """

    def __init__(self, codec: SpecCodec, *, count: int, shift: float, turn: float = 0.0,
                 position_key="position", orientation_key="orientation") -> None:
        if int(count) < 1:
            raise ValueError(f"PoseShift: count must be >= 1, got {count}")
        if not shift >= 0 or not turn >= 0 or not (shift > 0 or turn > 0):
            raise ValueError(f"PoseShift: shift and turn must be >= 0 and not both 0, got {shift}, {turn}")
        offsets = dict(zip(codec.keys, _starts(codec.sizes)))
        kinds = dict(zip(codec.keys, (kind for kind, _ in codec.kinds)))
        sizes = dict(zip(codec.keys, codec.sizes))
        if position_key not in offsets or sizes[position_key] < 2 or kinds[position_key] != "continuous":
            raise ValueError(
                f"PoseShift: the state has no continuous leaf {position_key!r} with x and y (its leaves: "
                f"{codec.keys}); local likelihood negatives displace a planar pose"
            )
        self.x = offsets[position_key]
        self.rotation = None
        if orientation_key in offsets:
            if sizes[orientation_key] != 6 or kinds[orientation_key] != "continuous":
                raise ValueError(f"PoseShift: leaf {orientation_key!r} must be a 6D orientation, it has "
                                 f"{sizes[orientation_key]} features")
            self.rotation = offsets[orientation_key]
        self.count, self.shift, self.turn = int(count), float(shift), float(turn)

    def __call__(self, state: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        n, k = state.shape[0], self.count
        draws = torch.randn(n, k + 1, 3, generator=generator, device=state.device, dtype=state.dtype)
        offset = draws[:, 1:] - draws[:, :1]  # [N, K, 3]: differences with the true state's own draw
        out = state.unsqueeze(1).repeat(1, k, 1)
        out[..., self.x : self.x + 2] += self.shift * offset[..., :2]
        if self.rotation is not None and self.turn > 0:
            angle = self.turn * offset[..., 2]
            cos, sin = angle.cos(), angle.sin()
            for column in (self.rotation, self.rotation + 3):  # R_z(angle) @ column, both columns
                cx, cy = out[..., column].clone(), out[..., column + 1].clone()
                out[..., column] = cos * cx - sin * cy
                out[..., column + 1] = sin * cx + cos * cy
        return out

    def __repr__(self) -> str:
        return f"PoseShift(count={self.count}, shift={self.shift:g}, turn={self.turn:g})"


def _starts(sizes) -> list[int]:
    starts, total = [], 0
    for size in sizes:
        starts.append(total)
        total += size
    return starts

