"""Losses of VOiLA's learned POMDP models, as TorchRL ``LossModule`` s."""
from torchrl_voila.objectives.autoencoder import AutoencoderLoss
from torchrl_voila.objectives.diffusion import DiffusionLoss
from torchrl_voila.objectives.distillation import DistillationLoss
from torchrl_voila.objectives.likelihood import ContrastiveLikelihoodLoss
from torchrl_voila.objectives.observation_classifier import ObservationClassifierLoss
from torchrl_voila.objectives.transition_classifier import TransitionClassifierLoss

__all__ = [
    "AutoencoderLoss",
    "ContrastiveLikelihoodLoss",
    "DiffusionLoss",
    "DistillationLoss",
    "ObservationClassifierLoss",
    "TransitionClassifierLoss",
]
