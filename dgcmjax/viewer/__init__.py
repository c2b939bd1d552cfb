"""The interactive 3D view in a browser (viser): grasp proposals with their experiences (``python -m
dgcmjax.commands.view``) and, through ``robot.experiments.replay``, recorded grasp trials.

``shapes`` builds meshes and colours with numpy alone; ``server`` starts viser and serves until
Ctrl-C; ``proposals`` turns ``python -m dgcmjax.commands.propose --json`` output into a scene.
"""
