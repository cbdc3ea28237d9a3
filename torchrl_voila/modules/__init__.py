"""Neural and belief building blocks as TensorDict modules."""
from torchrl_voila.modules.particle_filter import (
    ParticleFilter,
    effective_sample_size,
    multinomial_resample,
    systematic_resample,
)
from torchrl_voila.modules.belief_policy import BeliefPolicy
from torchrl_voila.modules.networks import (
    ConditionalMLP,
    Denoiser,
    FeatureNormalizer,
    Generator,
    LikelihoodEnsemble,
    LikelihoodModel,
    sinusoidal_embedding,
)
from torchrl_voila.modules.diffusion import NoiseSchedule, ode_sample
from torchrl_voila.modules.autoencoder import ImageAutoencoder, ImageDecoder, ImageEncoder
from torchrl_voila.modules.observation_classifier import ObservationClassifier
from torchrl_voila.modules.transition_classifier import TransitionClassifier

__all__ = [
    "ConditionalMLP",
    "Denoiser",
    "FeatureNormalizer",
    "Generator",
    "ImageAutoencoder",
    "ImageDecoder",
    "ImageEncoder",
    "LikelihoodEnsemble",
    "LikelihoodModel",
    "NoiseSchedule",
    "ObservationClassifier",
    "TransitionClassifier",
    "ode_sample",
    "sinusoidal_embedding",
    "BeliefPolicy",
    "ParticleFilter",
    "effective_sample_size",
    "multinomial_resample",
    "systematic_resample",
]
