"""POMDP models, the TorchRL env over them, and the problem registry."""
from torchrl_voila.envs.model import POMDPModel
from torchrl_voila.envs.validation import POMDPInputError
from torchrl_voila.envs.env import POMDPEnv
from torchrl_voila.envs.registry import make, make_model, register, registered_problems
from torchrl_voila.envs.learned import LearnedPOMDPModel
from torchrl_voila.envs.learned_discrete import LearnedDiscreteObservationModel
from torchrl_voila.envs.encoder_transform import ImageEncoderTransform

__all__ = [
    "POMDPModel",
    "LearnedDiscreteObservationModel",
    "LearnedPOMDPModel",
    "ImageEncoderTransform",
    "POMDPEnv",
    "POMDPInputError",
    "make",
    "make_model",
    "register",
    "registered_problems",
]
