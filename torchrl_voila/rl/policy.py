"""``RSACPlanner``: a trained recurrent-SAC actor as a step-by-step TorchRL policy (``voila bench --planner rsac``).

The evaluation harness hands a policy one step at a time (``observation``, ``"is_init"``).
Like :class:`~torchrl_voila.modules.BeliefPolicy` keeps its belief, this policy keeps its
memory between calls: the actor's LSTM state and the previous action, both reset on the rows
flagged ``"is_init"`` (TorchRL's :class:`~torchrl.envs.InitTracker`). Actions are the actor's
most likely ones (``deterministic=True``) or samples from it.

It is registered as planner ``"rsac"``: ``voila bench --problem floor_positioning --planner
rsac --planner-kwargs rsac.run=RUN`` runs a trained run folder through the same harness and
seeds as VOPP. A run folder is what :func:`torchrl_voila.trainers.rsac.train_rsac` writes.
"""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_voila.envs.encoder_transform import ImageEncoderTransform
from torchrl_voila.io.fileformat import CheckpointError, check_plain_kwargs, load_checkpoint
from torchrl_voila.rl.config import RSACConfig
from torchrl_voila.envs.learned import latent_observation_spec
from torchrl_voila.rl.encoder import encoder_from_record, load_encoder
from torchrl_voila.rl.networks import ACTOR_STATE_KEYS, LAST_ACTION_KEY, NO_ACTION, make_networks

__all__ = ["RSACPlanner", "RUN_CHECKPOINT", "CHECKPOINT_KIND", "load_run"]

#: The run folder's checkpoint (relative to the run folder) and its kind in the sealed file format.
RUN_CHECKPOINT = Path("checkpoints") / "rsac.pt"
CHECKPOINT_KIND = "rsac"


def load_run(run: str | os.PathLike, map_location="cpu") -> dict:
    """The verified checkpoint state of a recurrent-SAC run folder, or a clear error.

    Examples:
        >>> import tempfile
        >>> load_run(tempfile.mkdtemp())
        Traceback (most recent call last):
        ...
        torchrl_voila.io.fileformat.CheckpointError: ... is not a recurrent-SAC run folder (no checkpoints/rsac.pt); train one with `voila train-rl --problem PROBLEM --out ...`
    """
    run = Path(run)
    if not run.is_dir():
        raise CheckpointError(f"recurrent-SAC run folder {run} does not exist; train one with "
                              f"`voila train-rl --problem PROBLEM --out {run}`")
    path = run / RUN_CHECKPOINT
    if not path.is_file():
        raise CheckpointError(f"{run} is not a recurrent-SAC run folder (no {RUN_CHECKPOINT}); train one with "
                              f"`voila train-rl --problem PROBLEM --out {run}`")
    state = load_checkpoint(path, kind=CHECKPOINT_KIND, map_location=map_location)
    for key in ("problem", "config", "actor", "frames"):
        if key not in state:
            raise CheckpointError(f"checkpoint {path} has no {key!r}: not written by train_rsac")
    return state


def config_from_record(record: dict, where: str) -> RSACConfig:
    """The :class:`RSACConfig` a checkpoint recorded (plain values only, unknown fields refused)."""
    check_plain_kwargs(record, where)
    known = {field.name for field in dataclasses.fields(RSACConfig)}
    unknown = sorted(set(record) - known)
    if unknown:
        raise CheckpointError(f"{where}: unknown recurrent-SAC config fields {unknown}")
    return RSACConfig(**record)


class RSACPlanner(TensorDictModuleBase):
    """A recurrent-SAC actor that keeps its LSTM state across calls (a drop-in policy).

    Args:
        model: the problem's POMDP model (its specs must match the run's).
        run: a run folder written by :func:`~torchrl_voila.trainers.rsac.train_rsac`.
        actor: instead of ``run``, an actor from :func:`~torchrl_voila.rl.make_networks`
            (shared, not copied: training-time evaluation uses the live weights).
        encoder: with ``actor``, the frozen image encoder its inputs pass through (a run
            trained with one keeps it in its checkpoint: ``run`` needs none).
        deterministic: act with the most likely action (default) or sample.
        seed: seed of the sampling (``deterministic=False``).
        device: where the actor runs (default: the model's device).

    Examples:
        >>> from torchrl_voila.envs import make, make_model
        >>> from torchrl_voila.rl import RSACConfig, make_networks
        >>> model = make_model("tiger")
        >>> nets = make_networks(model.observation_spec, model.action_spec, RSACConfig(hidden_dim=8, mlp_cells=8))
        >>> policy = RSACPlanner(model, actor=nets.actor)
        >>> rollout = make("tiger", seed=0).rollout(5, policy=policy)
        >>> rollout["action"].shape, policy.state[ACTOR_STATE_KEYS[0]].shape
        (torch.Size([5]), torch.Size([1, 1, 8]))
    """

    def __init__(self, model, *, run: str | os.PathLike | None = None, actor=None, encoder=None,
                 deterministic: bool = True, seed: int | None = 0, device=None, observation_key="observation",
                 action_key="action", is_init_key="is_init") -> None:
        super().__init__()
        if (run is None) == (actor is None):
            raise ValueError("RSACPlanner needs exactly one of run= (a `voila train-rl` run folder) or actor=")
        self.device = torch.device(device) if device is not None else model.device
        self.record: dict = {}
        if run is not None:
            state = load_run(run, map_location=self.device)
            expected = state["problem"].get("model")
            if expected is not None and expected != model.name:
                raise ValueError(f"RSACPlanner: the run {run} was trained on {expected}, not on {model.name}; "
                                 "evaluate it on its own problem")
            config = dataclasses.replace(config_from_record(state["config"], f"run {run}"), device=str(self.device))
            if state.get("encoder") is not None:  # the frozen VOiLA encoder the run was trained through
                encoder = encoder_from_record(state["encoder"], f"run {run}")
            try:
                spec = model.observation_spec if encoder is None else latent_observation_spec(encoder)
                actor = make_networks(spec, model.action_spec, config).actor
                actor.load_state_dict(state["actor"])
            except (RuntimeError, ValueError, KeyError) as err:
                raise ValueError(f"RSACPlanner: the run {run} does not fit {model.name}'s specs "
                                 f"(problem kwargs {state['problem'].get('kwargs')}?): {err}") from err
            self.record = {"run": str(run), "frames": state["frames"], "problem": state["problem"]}
        self.actor = actor
        # frames become the encoder's latent, as ImageEncoderTransform made them during training
        self.encode = None if encoder is None else ImageEncoderTransform(
            load_encoder(encoder).to(self.device), in_keys=["observation"], out_keys=["observation"])
        self.model = model
        self.deterministic = bool(deterministic)
        self.generator_seed = 0 if seed is None else int(seed)
        self.observation_key, self.action_key, self.is_init_key = observation_key, action_key, is_init_key
        self.in_keys = [observation_key, is_init_key]
        self.out_keys = [action_key]
        self.state: TensorDict | None = None

    def reset(self) -> None:
        """Forget the memory; the next call starts every row afresh."""
        self.state = None

    def manual_seed(self, seed: int) -> "RSACPlanner":
        # sampling (deterministic=False) uses torch's global RNG, as TorchRL's actors do
        self.generator_seed = int(seed)
        if not self.deterministic:
            torch.manual_seed(self.generator_seed)
        return self

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        flat = tensordict.reshape(-1) if tensordict.batch_dims else tensordict.unsqueeze(0)
        rows = flat.batch_size[0]
        if self.is_init_key not in flat.keys():
            raise KeyError(f"RSACPlanner needs {self.is_init_key!r} to know when an episode starts: "
                           "apply torchrl.envs.InitTracker to the env (torchrl_voila.envs.make does by default)")
        is_init = flat.get(self.is_init_key).reshape(rows, 1).bool().to(self.device)
        if self.state is None or self.state.batch_size[0] != rows:
            is_init = torch.ones_like(is_init)
            self.state = TensorDict({LAST_ACTION_KEY: torch.full((rows,), NO_ACTION, dtype=torch.long)},
                                    [rows], device=self.device)
        step = TensorDict({
            "observation": flat.get(self.observation_key).to(self.device),
            "is_init": is_init,
            LAST_ACTION_KEY: torch.where(is_init.squeeze(-1), NO_ACTION, self.state[LAST_ACTION_KEY]),
        }, [rows], device=self.device)
        for key in ACTOR_STATE_KEYS:
            if key in self.state.keys():
                step.set(key, self.state[key])  # the LSTM zeroes the rows flagged is_init
        mode = ExplorationType.DETERMINISTIC if self.deterministic else ExplorationType.RANDOM
        with torch.no_grad(), set_exploration_type(mode):
            if self.encode is not None:
                step = self.encode(step)
            self.actor(step)
        action = step.get("action").long()
        self.state = TensorDict({LAST_ACTION_KEY: action, **{k: step.get(("next", k)) for k in ACTOR_STATE_KEYS}},
                                [rows], device=self.device)
        tensordict.set(self.action_key, action.reshape(tensordict.batch_size).to(tensordict.device))
        return tensordict
