"""The recurrent SAC networks: an LSTM actor and an LSTM critic, from TorchRL's modules.

1. ``InputFeatures`` turns one step's observation and the previous action into a vector
   (a one-hot for discrete observations, the values for vectors, a small CNN for images),
   with one extra slot of the action one-hot for "no previous action" (an episode start).
2. An :class:`~torchrl.modules.LSTMModule` carries the history; its hidden state lives in the
   tensordict (``make_tensordict_primer``), resets where ``"is_init"`` is set and, in
   recurrent mode (``torchrl.modules.set_recurrent_mode``), runs over slices.
3. An MLP maps the LSTM output to the action logits (actor, a
   :class:`~torchrl.modules.ProbabilisticActor` over a categorical) or to one Q-value per
   action (critic, ``"action_value"``, as :class:`~torchrl.objectives.DiscreteSACLoss` reads it).

The actor and the critic have separate LSTMs (as in recurrent SAC, Ni et al. 2022); the loss
keeps two critic copies and their targets.
"""
from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Categorical, TensorSpec
from torchrl.modules import MLP, LSTMModule, ProbabilisticActor

from torchrl_voila.modules.autoencoder import ImageEncoder
from torchrl_voila.rl.config import RSACConfig

__all__ = ["InputFeatures", "RecurrentSACNetworks", "make_networks", "observation_kind",
           "ACTOR_STATE_KEYS", "CRITIC_STATE_KEYS", "LAST_ACTION_KEY", "NO_ACTION"]

#: The actor's and the critic's LSTM hidden-state keys (``(h, c)``).
ACTOR_STATE_KEYS = ("rsac_actor_h", "rsac_actor_c")
CRITIC_STATE_KEYS = ("rsac_critic_h", "rsac_critic_c")
#: Where the previous action is read (``torchrl.envs.transforms.LastAction`` writes it).
LAST_ACTION_KEY = "last_action"
#: The previous action at an episode start.
NO_ACTION = -1


def observation_kind(spec: TensorSpec) -> str:
    """``"discrete"`` (a categorical id), ``"image"`` (uint8 ``[C, H, W]``) or ``"vector"``.

    Examples:
        >>> from torchrl.data import Unbounded
        >>> observation_kind(Categorical(2)), observation_kind(Unbounded(shape=(4,)))
        ('discrete', 'vector')
    """
    if isinstance(spec, Categorical) and len(spec.shape) == 0:
        return "discrete"
    if spec.dtype == torch.uint8 and len(spec.shape) == 3:
        return "image"
    if spec.dtype.is_floating_point:
        return "vector"
    raise ValueError(
        f"recurrent SAC reads a scalar categorical, a uint8 [C, H, W] image or a float observation; got "
        f"{type(spec).__name__} of shape {tuple(spec.shape)} and dtype {spec.dtype}"
    )


class InputFeatures(nn.Module):
    """One step's input vector: observation features and the previous action's one-hot.

    Args:
        observation_spec: the env's observation spec (without batch dims).
        num_actions: size of the discrete action space.
        image_latent_dim: width of the CNN's output for image observations.

    Examples:
        >>> features = InputFeatures(Categorical(2), num_actions=3)
        >>> features(torch.tensor([1, 0]), torch.tensor([-1, 2]))
        tensor([[0., 1., 1., 0., 0., 0.],
                [1., 0., 0., 0., 0., 1.]])
    """

    def __init__(self, observation_spec: TensorSpec, num_actions: int, image_latent_dim: int = 64) -> None:
        super().__init__()
        self.kind = observation_kind(observation_spec)
        self.num_actions = int(num_actions)
        self.event_shape = tuple(observation_spec.shape)
        if self.kind == "discrete":
            self.num_observations = int(observation_spec.space.n)
            self.observation_dim = self.num_observations
        elif self.kind == "image":
            # Without VOiLA's frozen encoder (train_rsac(encoder=...) makes frames latent vectors first),
            # a small CNN learned end to end with each network.
            self.encoder = ImageEncoder(self.event_shape, image_latent_dim, channels=(16, 32))
            self.observation_dim = image_latent_dim
        else:
            self.observation_dim = int(torch.Size(self.event_shape).numel())
        self.out_features = self.observation_dim + self.num_actions + 1

    def forward(self, observation: torch.Tensor, last_action: torch.Tensor) -> torch.Tensor:
        if self.kind == "discrete":
            obs = nn.functional.one_hot(observation.long(), self.num_observations).float()
        elif self.kind == "image":
            obs = self.encoder(observation)
        else:
            obs = observation.float().flatten(observation.dim() - len(self.event_shape))
        previous = nn.functional.one_hot(last_action.long() - NO_ACTION, self.num_actions + 1).float()
        return torch.cat([obs, previous], -1)


class RecurrentSACNetworks:
    """The actor and the critic of recurrent discrete SAC (built by :func:`make_networks`).

    Attributes:
        actor: ``ProbabilisticActor`` writing ``"action"`` (an ``int64`` index) and
            ``"logits"``; its LSTM state is :data:`ACTOR_STATE_KEYS`.
        qvalue: ``TensorDictSequential`` writing ``"action_value"`` ``[..., num_actions]``;
            its LSTM state is :data:`CRITIC_STATE_KEYS` (stored as zeros: each sampled slice
            starts the critic afresh).
        actor_lstm, critic_lstm: the two ``LSTMModule``s (for their primers).
    """

    def __init__(self, actor, qvalue, actor_lstm, critic_lstm) -> None:
        self.actor, self.qvalue = actor, qvalue
        self.actor_lstm, self.critic_lstm = actor_lstm, critic_lstm

    def primers(self) -> list:
        """The ``TensorDictPrimer`` transforms an env needs for both LSTMs' states."""
        return [self.actor_lstm.make_tensordict_primer(), self.critic_lstm.make_tensordict_primer()]


def _recurrent_head(features: InputFeatures, state_keys, config: RSACConfig, out_dim: int, prefix: str, out_key: str):
    lstm = LSTMModule(
        input_size=features.out_features, hidden_size=config.hidden_dim,
        in_keys=[f"{prefix}_features", *state_keys], out_keys=[f"{prefix}_memory", *[("next", k) for k in state_keys]],
    )
    inputs = TensorDictModule(features, in_keys=["observation", LAST_ACTION_KEY], out_keys=[f"{prefix}_features"])
    head = TensorDictModule(MLP(in_features=config.hidden_dim, out_features=out_dim, num_cells=[config.mlp_cells],
                                activation_class=nn.ReLU),
                            in_keys=[f"{prefix}_memory"], out_keys=[out_key])
    return TensorDictSequential(inputs, lstm, head), lstm


def make_networks(observation_spec: TensorSpec, action_spec: TensorSpec, config: RSACConfig) -> RecurrentSACNetworks:
    """Build the actor and the critic for a problem's (unbatched) observation and action specs.

    Examples:
        >>> from torchrl_voila.envs import make_model
        >>> model = make_model("tiger")
        >>> nets = make_networks(model.observation_spec, model.action_spec, RSACConfig(hidden_dim=8, mlp_cells=8))
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"observation": torch.tensor([0, 1]), "last_action": torch.tensor([-1, 0]),
        ...                  "is_init": torch.tensor([[True], [False]])}, [2])
        >>> nets.actor(td)["action"].shape, nets.qvalue(td)["action_value"].shape
        (torch.Size([2]), torch.Size([2, 3]))
    """
    if not isinstance(action_spec, Categorical):
        raise ValueError(f"recurrent discrete SAC needs a Categorical action spec, got {type(action_spec).__name__}")
    num_actions = int(action_spec.space.n)
    with torch.random.fork_rng(devices=[]):  # seeded initial weights, the caller's RNG left as it was
        torch.manual_seed(config.seed)
        actor_module, actor_lstm = _recurrent_head(InputFeatures(observation_spec, num_actions), ACTOR_STATE_KEYS,
                                                   config, num_actions, "actor", "logits")
        qvalue, critic_lstm = _recurrent_head(InputFeatures(observation_spec, num_actions), CRITIC_STATE_KEYS,
                                              config, num_actions, "critic", "action_value")
    actor = ProbabilisticActor(actor_module, in_keys=["logits"], out_keys=["action"],
                               distribution_class=torch.distributions.Categorical, spec=action_spec)
    return RecurrentSACNetworks(actor.to(config.device), qvalue.to(config.device), actor_lstm, critic_lstm)
