"""The HaMeR model with an uncertainty head, its presets, and checkpoints.

``build_model(preset, head, hand_layer)`` builds a :class:`HandPoseModel`, whose
``forward(img)`` returns one :class:`ModelOutput`; :func:`load_model` /
:func:`save_model_checkpoint` read and write handuq checkpoints, and :func:`import_checkpoint`
converts HaMeR's and the paper release's checkpoints. See ``docs/model.md``.

The names are imported on first use, so that a light module of the package (the run config
reads :data:`MODEL_PRESETS`) does not import torch.
"""

from __future__ import annotations

from handuq.lazy import lazy_names

__all__ = [
    "MODEL_PRESETS",
    "CheckpointImportError",
    "HandPoseModel",
    "ImportReport",
    "ArchitectureConfig",
    "ModelOutput",
    "build_model",
    "get_preset",
    "import_checkpoint",
    "load_model",
    "save_model_checkpoint",
]

# name -> its module
_LAZY = {
    "MODEL_PRESETS": "presets",
    "CheckpointImportError": "hamer_import",
    "HandPoseModel": "hamer",
    "ImportReport": "hamer_import",
    "ArchitectureConfig": "config",
    "ModelOutput": "hamer",
    "build_model": "presets",
    "get_preset": "presets",
    "import_checkpoint": "hamer_import",
    "load_model": "checkpoint",
    "save_model_checkpoint": "checkpoint",
}


__getattr__ = lazy_names(__name__, _LAZY)
