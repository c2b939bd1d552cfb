"""The model files shipped inside the package (``dgcmjax/models/``), as paths.

A module of its own, importing nothing of the project, so that :mod:`dgcmjax.network.loading`
and both inference backends (:mod:`dgcmjax.network.numpy_model`,
:mod:`dgcmjax.network.jax_model`) can name them without importing each other.
"""

from __future__ import annotations

from pathlib import Path

MODELS_DIR = Path(__file__).resolve().parents[1] / "models"
#: The bundled small model (64 px, half width), shipped inside the package: every ``--model``'s default.
BUNDLED_MODEL = MODELS_DIR / "small.npz"
#: The 128 px quarter-width model of ``configs/train/handles.py``, shipped too: it resolves a
#: mug's handle (``evaluate.py semantic``'s default), the small model does not.
HANDLES_MODEL = MODELS_DIR / "handles128.npz"
