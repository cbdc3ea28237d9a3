"""Neural and belief building blocks as TensorDict modules."""
from torchrl_voila.modules.particle_filter import (
    ParticleFilter,
    effective_sample_size,
    multinomial_resample,
    systematic_resample,
)
from torchrl_voila.modules.belief_policy import BeliefPolicy

__all__ = [
    "BeliefPolicy",
    "ParticleFilter",
    "effective_sample_size",
    "multinomial_resample",
    "systematic_resample",
]
