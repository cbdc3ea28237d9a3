"""torchrl_voila: vectorized online POMDP planning (VOPP) and learned POMDP models (VOiLA)."""
import os as _os
import sys as _sys

# MuJoCo picks its OpenGL platform when first imported, and importing torchrl imports it: a
# headless Linux machine (no display for the default GLFW) renders the robot problems' camera
# through EGL. Set before anything below imports torchrl; a user's own MUJOCO_GL wins.
if _sys.platform.startswith("linux"):
    _os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"

# gymnasium.make("torchrl_voila/Navigation-v0") after `import torchrl_voila` (gymnasium 1.x
# loads no plugin entry points); registering imports gymnasium only, not torch.
from torchrl_voila._gymnasium import register_gymnasium_envs as _register_gymnasium_envs

_register_gymnasium_envs()
