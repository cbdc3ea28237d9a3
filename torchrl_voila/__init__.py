"""torchrl_voila: vectorized online POMDP planning (VOPP) and learned POMDP models (VOiLA)."""
__version__ = "0.1.0"
