"""DGCM-Net in JAX/Flax: the network, its training, and grasps from experience.

Sub-packages hold the library (``network``, ``training``, ``experience``, ``viewer``); the command
lines are the modules of ``commands`` (``python -m dgcmjax.commands.<command>``), which no
library module imports.
"""
