"""The training env of recurrent SAC: a problem's env plus what the recurrent actor reads.

``torchrl_voila.envs.make`` (with :class:`~torchrl.envs.InitTracker`), with an image encoder
:class:`~torchrl_voila.envs.ImageEncoderTransform` (the frame replaced by its frozen latent), then
:class:`~torchrl.envs.transforms.LastAction` (the previous action, ``-1`` at a reset), the two
LSTMs' :class:`~torchrl.envs.transforms.TensorDictPrimer` s, and, when ``reward_scale != 1``,
:class:`~torchrl.envs.transforms.RewardScaling`.
"""
from __future__ import annotations

from torchrl.envs.transforms import LastAction, RewardScaling

from torchrl_voila.envs.encoder_transform import ImageEncoderTransform
from torchrl_voila.envs.registry import make
from torchrl_voila.rl.config import RSACConfig
from torchrl_voila.rl.networks import LAST_ACTION_KEY, NO_ACTION, RecurrentSACNetworks

__all__ = ["make_training_env"]


def make_training_env(problem: str, networks: RecurrentSACNetworks, config: RSACConfig, *,
                      problem_kwargs: dict | None = None, seed: int = 0, encoder=None):
    """A batched (``config.num_envs``) env of ``problem`` ready for a collector of ``networks.actor``.

    Examples:
        >>> from torchrl_voila.envs import make_model
        >>> from torchrl_voila.rl import RSACConfig, make_networks
        >>> config = RSACConfig(hidden_dim=8, mlp_cells=8, num_envs=2)
        >>> model = make_model("tiger")
        >>> env = make_training_env("tiger", make_networks(model.observation_spec, model.action_spec, config), config)
        >>> td = env.reset()
        >>> td["last_action"].tolist(), td["rsac_actor_h"].shape
        ([-1, -1], torch.Size([2, 1, 8]))
    """
    env = make(problem, batch_size=[config.num_envs], device=config.device, seed=seed, **(problem_kwargs or {}))
    if encoder is not None:
        env.append_transform(ImageEncoderTransform(encoder.to(config.device), out_keys=["observation"]))
    env.append_transform(LastAction(out_keys=[LAST_ACTION_KEY], default=NO_ACTION))
    for primer in networks.primers():
        env.append_transform(primer)
    if config.reward_scale != 1.0:
        env.append_transform(RewardScaling(loc=0.0, scale=config.reward_scale))
    return env
