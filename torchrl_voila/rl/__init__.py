"""Recurrent discrete SAC, the paper's RL baseline, assembled from TorchRL's components.

:func:`make_networks` builds the LSTM actor and critic, :func:`make_loss` wires them into
:class:`~torchrl_voila.rl.loss.RecurrentDiscreteSACLoss` (TorchRL's ``DiscreteSACLoss`` with a
TD target that unrolls each slice plus one step) with a :class:`~torchrl.objectives.SoftUpdate`,
:func:`make_training_env` adds ``LastAction`` and the LSTM primers to a problem's env, and
:class:`RSACPlanner` runs a trained actor step by step (planner ``"rsac"`` of ``voila bench``).
Training is :func:`torchrl_voila.trainers.rsac.train_rsac` (``voila train-rl``).
"""
from torchrl_voila.rl.config import RSACConfig
from torchrl_voila.rl.networks import InputFeatures, RecurrentSACNetworks, make_networks
from torchrl_voila.rl.policy import RSACPlanner, load_run

__all__ = ["InputFeatures", "RSACConfig", "RSACPlanner", "RecurrentSACNetworks", "load_run", "make_networks"]
