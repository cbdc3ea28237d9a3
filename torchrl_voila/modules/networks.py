"""The MLPs of VOiLA's learned POMDP model (paper section III-B-2), by concept:

- :mod:`~torchrl_voila.modules.features`: the diffusion time's embedding, random Fourier features;
- :mod:`~torchrl_voila.modules.normalizer`: :class:`FeatureMoments`, :class:`FeatureNormalizer`;
- :mod:`~torchrl_voila.modules.trunk`: :class:`ConditionalMLP`, the trunk of every network;
- :mod:`~torchrl_voila.modules.samplers`: :class:`Denoiser` and its distilled :class:`Generator`;
- :mod:`~torchrl_voila.modules.likelihood`: :class:`LikelihoodModel`, :class:`LikelihoodEnsemble`;
- :mod:`~torchrl_voila.modules.noise`: :func:`draw_normal`, :func:`draw_uniform`.

This module re-exports them under their old path (saved models of older versions name
``torchrl_voila.modules.networks:Generator``; the loader looks the class up in
``torchrl_voila.modules`` by name, so both paths load).
"""
from torchrl_voila.modules.features import fourier_encode, fourier_frequencies, sinusoidal_embedding
from torchrl_voila.modules.likelihood import LikelihoodEnsemble, LikelihoodModel
from torchrl_voila.modules.noise import draw_normal, draw_uniform
from torchrl_voila.modules.normalizer import FeatureMoments, FeatureNormalizer
from torchrl_voila.modules.samplers import Denoiser, Generator
from torchrl_voila.modules.trunk import ConditionalMLP, _check_features, _hybridmethod, _Wrappable

__all__ = [
    "ConditionalMLP",
    "Denoiser",
    "FeatureMoments",
    "FeatureNormalizer",
    "Generator",
    "LikelihoodEnsemble",
    "LikelihoodModel",
    "draw_normal",
    "draw_uniform",
    "fourier_encode",
    "fourier_frequencies",
    "sinusoidal_embedding",
]

# the private helpers other modules of the package import from here
_ = (_check_features, _hybridmethod, _Wrappable)
