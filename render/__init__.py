"""Synthetic training data for DGCM-Net: MuJoCo off-screen depth of procedural and user meshes.

Importing this package selects MuJoCo's headless EGL back end unless ``MUJOCO_GL`` is already
set (it must be chosen before ``mujoco`` is first imported).
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
