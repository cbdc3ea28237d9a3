"""torchrl_voila: vectorized online POMDP planning (VOPP) and learned POMDP models (VOiLA)."""
import os as _os
import sys as _sys

# MuJoCo picks its OpenGL platform when first imported, and importing torchrl imports it: a
# headless Linux machine (no display for the default GLFW) renders the robot problems' camera
# through EGL. Set before anything below imports torchrl; a user's own MUJOCO_GL wins.
if _sys.platform.startswith("linux"):
    _os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
