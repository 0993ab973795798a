"""The HaMeR model with an uncertainty head, its presets, and checkpoints.

``build_model(preset, head, hand_layer)`` builds a :class:`HandPoseModel`, whose
``forward(img)`` returns one :class:`ModelOutput`; :func:`load_model` /
:func:`save_model_checkpoint` read and write handuq checkpoints, and :func:`import_checkpoint`
converts HaMeR's and the paper release's checkpoints. See ``docs/model.md``.
"""

from handuq.models.checkpoint import load_model, save_model_checkpoint
from handuq.models.config import ArchitectureConfig
from handuq.models.hamer import HandPoseModel, ModelOutput
from handuq.models.hamer_import import CheckpointImportError, ImportReport, import_checkpoint
from handuq.models.presets import MODEL_PRESETS, build_model, get_preset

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
