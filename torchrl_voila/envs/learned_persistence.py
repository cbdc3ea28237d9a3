"""How a :class:`~torchrl_voila.envs.LearnedPOMDPModel` is saved and loaded.

The file is a sealed checkpoint (:mod:`torchrl_voila.io.fileformat`) of kind
:data:`MODEL_KIND` whose state holds:

- ``"networks"``: per saved network (:attr:`LearnedPersistence.saved_networks`, plus
  ``"observation_encoder"`` for an image model) its class name (one of
  :data:`NETWORK_CLASSES`), its plain constructor kwargs and its ``state_dict``;
- ``"state_dim"``, ``"transition_dim"``, ``"observation_dim"``, ``"num_actions"``: the widths
  the networks were trained for, checked against the task on load;
- ``"problem"``: ``{"name", "kwargs"}`` of the task, so :meth:`~LearnedPersistence.load`
  can rebuild it;
- ``"transition_residual"`` and every :data:`INFERENCE_OPTIONS` value;
- ``"observation_model": "categorical"`` for a
  :class:`~torchrl_voila.envs.LearnedDiscreteObservationModel` (absent: continuous);
- ``"likelihood_features": True`` for a likelihood that reads the task's derived features
  of ``s'`` after its encoding (absent: it reads the encoding alone).

Older files lack newer entries and get the constructor's defaults (a file without
``"transition_dim"`` learned every state leaf). The persistence is a mixin of the model, as
the inference heuristics are (:mod:`~torchrl_voila.envs.learned_inference`).
"""
from __future__ import annotations

import os
from typing import Any

from torch import nn

from torchrl_voila.io.fileformat import (
    CheckpointError,
    check_plain_kwargs,
    read_checkpoint,
    resolve_network_class,
    save_checkpoint,
)

__all__ = ["LearnedPersistence", "INFERENCE_OPTIONS", "NETWORK_CLASSES", "NETWORK_PACKAGE", "MODEL_KIND",
           "OBSERVATION_MODEL_KEY"]

#: The constructor options that shape how the trained networks are used: how the model draws
#: transitions and how it weighs and moves particles (saved with the model;
#: :meth:`LearnedPersistence.load` and ``voila eval`` can override each).
INFERENCE_OPTIONS = ("rejuvenation_scale", "likelihood_exponent", "observation_check", "observation_check_penalty",
                     "transition_temperature")

#: The only classes a saved model's networks may be built from (looked up in
#: :data:`NETWORK_PACKAGE` by name, never imported from a path the file names).
NETWORK_CLASSES = ("Generator", "Denoiser", "LikelihoodModel", "LikelihoodEnsemble", "ImageEncoder",
                   "ObservationClassifier", "TransitionClassifier")
NETWORK_PACKAGE = "torchrl_voila.modules"
#: the checkpoint kind of a learned model's file
MODEL_KIND = "learned_model"
#: the entry of a saved model that names its observation model (absent: continuous)
OBSERVATION_MODEL_KEY = "observation_model"
#: the entry of a saved model whose likelihood reads the task's likelihood features (absent: it does not)
LIKELIHOOD_FEATURES_KEY = "likelihood_features"
#: saved only when the model has it (image observations)
_ENCODER = "observation_encoder"


def _class_name(module: nn.Module, name: str) -> str:
    cls = type(module)
    if cls.__name__ not in NETWORK_CLASSES or not cls.__module__.startswith(NETWORK_PACKAGE):
        raise ValueError(
            f"LearnedPOMDPModel can save only networks of {NETWORK_PACKAGE} ({', '.join(NETWORK_CLASSES)}); "
            f"{name} is a {cls.__module__}.{cls.__qualname__}, which load would refuse to build"
        )
    return cls.__name__


def _rebuild_network(saved: dict, name: str, where: str) -> tuple[nn.Module, dict]:
    """``(network, kwargs)`` of entry ``name`` of a saved model's networks, built from the allow-list."""
    entry = saved.get(name)
    if not isinstance(entry, dict) or not isinstance(entry.get("state_dict"), dict):
        raise CheckpointError(f"{where} is missing from the file")
    # the allow-list and the plain arguments are checked before any import or call
    net_cls = resolve_network_class(entry.get("class"), NETWORK_CLASSES, NETWORK_PACKAGE, where)
    net_kwargs = check_plain_kwargs(entry.get("kwargs", {}), where)
    try:
        net = net_cls(**net_kwargs)
        net.load_state_dict(entry["state_dict"])
    except Exception as exc:  # noqa: BLE001 - report which network does not fit
        raise CheckpointError(f"{where}: cannot rebuild it as {net_cls.__name__}: {exc}") from exc
    return net, net_kwargs


def _model_class(state: dict, default: type) -> type:
    """The class a file's state is a model of: the categorical model by its entry, else ``default``."""
    if state.get(OBSERVATION_MODEL_KEY) == "categorical":
        from torchrl_voila.envs.learned_discrete import LearnedDiscreteObservationModel

        return LearnedDiscreteObservationModel
    return default


class LearnedPersistence:
    """:meth:`save`, :meth:`load` and :meth:`state_dict` of a learned model (see the module docstring).

    A subclass with other networks sets :attr:`saved_networks` and :attr:`saved_observation_model`
    and rebuilds itself from them in :meth:`_from_networks`.

    Examples:
        >>> import tempfile, os, torch
        >>> from torchrl_voila.envs import LearnedPOMDPModel
        >>> from torchrl_voila.envs.problems.floor_positioning import FloorPositioning
        >>> from torchrl_voila.modules import Generator, LikelihoodModel
        >>> kwargs = {"transition_generator": dict(sample_dim=2, cond_dim=2, num_actions=9, hidden_dim=8),
        ...           "observation_generator": dict(sample_dim=4, cond_dim=2, num_actions=9, hidden_dim=8),
        ...           "likelihood": dict(state_dim=2, num_actions=9, obs_dim=4, hidden_dim=8)}
        >>> model = LearnedPOMDPModel(
        ...     FloorPositioning(seed=0), Generator(**kwargs["transition_generator"]),
        ...     Generator(**kwargs["observation_generator"]), LikelihoodModel(**kwargs["likelihood"]),
        ...     network_kwargs=kwargs, problem={"name": "floor_positioning", "kwargs": {}},
        ...     transition_temperature=0.0)
        >>> path = os.path.join(tempfile.mkdtemp(), "learned_model.pt")
        >>> checksum = model.save(path)
        >>> loaded = LearnedPOMDPModel.load(path)
        >>> loaded.checksum == checksum, loaded.transition_temperature
        (True, 0.0)
        >>> LearnedPOMDPModel.load(path, transition_temperature=1.0).transition_temperature
        1.0
    """

    #: the networks a file of this class holds, besides an image model's encoder
    saved_networks: tuple[str, ...] = ("transition_generator", "observation_generator", "likelihood")
    #: the file's :data:`OBSERVATION_MODEL_KEY` entry (``None``: not written, a continuous model)
    saved_observation_model: str | None = None

    @classmethod
    def _from_networks(cls, task_model, networks: dict[str, nn.Module], **kwargs):
        """The model of ``task_model`` with the rebuilt ``networks`` (by saved name) and options ``kwargs``."""
        return cls(task_model, **networks, **kwargs)

    def state_dict(self) -> dict[str, Any]:
        """Everything :meth:`load` needs: network classes, kwargs and weights, dims, problem."""
        names = self.saved_networks + ((_ENCODER,) if self.observation_encoder is not None else ())
        missing = [name for name in names if name not in self.network_kwargs]
        if missing:
            raise ValueError(
                f"LearnedPOMDPModel cannot be saved without the constructor kwargs of {missing}: "
                "pass network_kwargs={name: {...}} when building it"
            )
        state = {
            "networks": {
                name: {
                    "class": _class_name(getattr(self, name), name),
                    "kwargs": self.network_kwargs[name],
                    "state_dict": {k: v.detach().cpu() for k, v in getattr(self, name).state_dict().items()},
                }
                for name in names
            },
            "state_dim": self.state_codec.dim,
            "transition_dim": self.target_codec.dim,
            "observation_dim": self.observation_codec.dim,
            "num_actions": self.num_actions,
            "problem": self.problem,
            "transition_residual": self.transition_residual,
            **{name: getattr(self, name) for name in INFERENCE_OPTIONS},
        }
        if self.saved_observation_model is not None:
            state[OBSERVATION_MODEL_KEY] = self.saved_observation_model
        if getattr(self, "uses_likelihood_features", False):  # absent otherwise: older files stay alike
            state[LIKELIHOOD_FEATURES_KEY] = True
        return state

    def save(self, path: str | os.PathLike) -> str:
        """Write the model atomically to ``path``, sealed with a checksum (restore with :meth:`load`).

        Returns the checksum (also :attr:`checksum` of the model :meth:`load` returns).
        """
        self.checksum = save_checkpoint(path, self.state_dict(), kind=MODEL_KIND)
        return self.checksum

    @staticmethod
    def load_observation_encoder(path: str | os.PathLike, device=None) -> nn.Module:
        """The frozen image encoder of a model saved by :meth:`save` (checked as :meth:`load`
        checks every network), without building the model; for an env transform
        (:class:`~torchrl_voila.envs.ImageEncoderTransform`) or another learner that shares it.

        Raises :class:`~torchrl_voila.io.CheckpointError` when the file holds no encoder (a
        model of a problem without image observations).
        """
        state, _ = read_checkpoint(path, kind=MODEL_KIND)
        saved = state.get("networks") if isinstance(state.get("networks"), dict) else {}
        if _ENCODER not in saved:
            raise CheckpointError(f"{path} holds no {_ENCODER}: it is a model of a problem without image observations")
        encoder, _ = _rebuild_network(saved, _ENCODER, f"{path}: network {_ENCODER!r}")
        return encoder.to(device if device is not None else "cpu").eval().requires_grad_(False)

    @classmethod
    def load(
        cls,
        path: str | os.PathLike,
        task_model=None,
        *,
        device=None,
        seed: int | None = 0,
        **inference_options: float | None,
    ):
        """Restore a model saved by :meth:`save`.

        A file of a model of discrete observations gives a
        :class:`~torchrl_voila.envs.learned_discrete.LearnedDiscreteObservationModel`.
        ``task_model`` defaults to the problem recorded in the file (``make_model(name, **kwargs)``).
        ``inference_options`` (any of :data:`INFERENCE_OPTIONS`; ``None`` keeps the file's value)
        override the saved ones; a file older than an option gets the constructor's default.
        The file is untrusted: it is read without unpickling objects, its checksum is verified,
        and its networks (an image model's encoder too) are built only from
        :data:`NETWORK_CLASSES` with plain-value arguments,
        checked before anything is imported or called. A damaged or crafted file raises
        :class:`~torchrl_voila.io.CheckpointError` naming it. The returned model's
        :attr:`checksum` identifies the file's content (``voila eval`` records it).
        """
        from torchrl_voila.envs.registry import make_model

        unknown = sorted(set(inference_options) - set(INFERENCE_OPTIONS))
        if unknown:
            raise TypeError(f"LearnedPOMDPModel.load: unknown options {unknown}; the inference options are {list(INFERENCE_OPTIONS)}")
        state, checksum = read_checkpoint(path, kind=MODEL_KIND)
        problem = state.get("problem")
        if task_model is None:
            if not problem:
                raise ValueError(f"{path} records no problem: pass the task model to LearnedPOMDPModel.load")
            if not isinstance(problem, dict) or not isinstance(problem.get("name"), str):
                raise CheckpointError(f"{path}: the recorded problem must be {{'name': str, 'kwargs': {{...}}}}")
            task_model = make_model(problem["name"], **check_plain_kwargs(problem.get("kwargs", {}),
                                                                          f"{path}: problem"))
        if device is not None:
            task_model = task_model.to(device)
        model_class = _model_class(state, cls)
        networks, kwargs = {}, {}
        saved = state.get("networks") if isinstance(state.get("networks"), dict) else {}
        for name in model_class.saved_networks + ((_ENCODER,) if _ENCODER in saved else ()):
            networks[name], kwargs[name] = _rebuild_network(saved, name, f"{path}: network {name!r}")
        # Inference options: the caller's, else the file's; a file older than an option gets the
        # constructor's default (one place for it).
        options = {name: state[name] for name in INFERENCE_OPTIONS if name in state}
        residual = state.get("transition_residual", False)
        for name, value in {**options, "transition_residual": residual}.items():
            if not isinstance(value, (int, float)):
                raise CheckpointError(f"{path}: {name} must be a number, got {type(value).__name__}")
        options.update({name: value for name, value in inference_options.items() if value is not None})
        if state.get(LIKELIHOOD_FEATURES_KEY, False) is not False:
            if state[LIKELIHOOD_FEATURES_KEY] is not True:
                raise CheckpointError(f"{path}: {LIKELIHOOD_FEATURES_KEY} must be true, got "
                                      f"{state[LIKELIHOOD_FEATURES_KEY]!r}")
            options[LIKELIHOOD_FEATURES_KEY] = True
        model = model_class._from_networks(task_model, networks, network_kwargs=kwargs, problem=problem,
                                           transition_residual=residual, **options, device=device, seed=seed)
        transition_dim = state.get("transition_dim", state["state_dim"])  # older files learned every leaf
        if (model.state_codec.dim, model.target_codec.dim, model.observation_codec.dim) != (
                state["state_dim"], transition_dim, state["observation_dim"]):
            raise ValueError(
                f"{path} was trained for state dim {state['state_dim']} (learned leaves {transition_dim}) and "
                f"observation dim {state['observation_dim']}, but {task_model.name} has {model.state_codec.dim} "
                f"({model.target_codec.dim}) and {model.observation_codec.dim}"
            )
        model.checksum = checksum
        return model
