"""What the VOiLA losses share: key reading with clear errors, in/out keys, reduction."""
from __future__ import annotations

import dataclasses

import torch
from tensordict import TensorDictBase
from torchrl.objectives import LossModule

__all__ = []

_REDUCTIONS = ("mean", "sum", "none")


class _VOiLALoss(LossModule):
    """Base of the VOiLA :class:`~torchrl.objectives.LossModule` s.

    Subclasses declare ``_AcceptedKeys`` (a dataclass of input keys), ``loss_key`` (the
    ``"loss_*"`` entry written) and ``metric_keys`` (extra, detached entries).
    """

    loss_key: str = "loss"
    metric_keys: tuple[str, ...] = ()
    #: input keys that may be absent (optional inputs), left out of the error check
    optional_keys: tuple[str, ...] = ()

    def __init__(self, *, reduction: str = "mean") -> None:
        self._in_keys_override = None
        self._out_keys_override = None
        super().__init__()
        if reduction not in _REDUCTIONS:
            raise ValueError(f"{type(self).__name__}: reduction must be one of {_REDUCTIONS}, got {reduction!r}")
        self.reduction = reduction

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass  # no value estimator: set_keys only renames the input entries

    @property
    def in_keys(self):
        if self._in_keys_override is not None:
            return self._in_keys_override
        return [getattr(self.tensor_keys, f.name) for f in dataclasses.fields(self.tensor_keys)]

    @in_keys.setter
    def in_keys(self, value):
        self._in_keys_override = value

    @property
    def out_keys(self):
        if self._out_keys_override is not None:
            return self._out_keys_override
        return [self.loss_key, *self.metric_keys]

    @out_keys.setter
    def out_keys(self, value):
        self._out_keys_override = value

    def _read(self, tensordict: TensorDictBase, field: str) -> torch.Tensor | None:
        """The entry of input ``field`` (``None`` for a missing optional one); clear KeyError otherwise."""
        key = getattr(self.tensor_keys, field)
        value = tensordict.get(key, None)
        if value is None and field not in self.optional_keys:
            present = sorted(str(k) for k in tensordict.keys(include_nested=True, leaves_only=True))
            raise KeyError(
                f"{type(self).__name__}: the input tensordict has no entry {key!r} (input '{field}'; "
                f"rename it with loss.set_keys({field}=...)). Present entries: {present}"
            )
        return value

    def _valid_mask(self, tensordict: TensorDictBase) -> torch.Tensor | None:
        """The validity mask TorchRL wrote into ``tensordict`` (see ``loss_mask_key``), if any."""
        mask = None
        for key in self._loss_mask_keys():
            entry = tensordict.get(key, None)
            if entry is not None:
                while entry.dim() > tensordict.batch_dims and entry.shape[-1] == 1:
                    entry = entry.squeeze(-1)
                mask = entry if mask is None else mask & entry
        return mask
