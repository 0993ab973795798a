"""Loading a trained model for inference: a handuq checkpoint whose head predicts uncertainty."""

from __future__ import annotations

import os

import torch

from handuq.errors import InputError
from handuq.models import HandPoseModel, load_model

__all__ = ["load_uncertainty_model"]


def load_uncertainty_model(
    path: str | os.PathLike[str], map_location: str | torch.device = "cpu"
) -> HandPoseModel:
    """The model of the handuq checkpoint ``path`` (:func:`handuq.models.load_model`).

    Raises :class:`InputError` naming the file for other files, other format versions and
    checkpoints of the deterministic head (no uncertainty to predict).
    """
    model = load_model(path, map_location=map_location)
    if not model.predicts_uncertainty:
        raise InputError(path, "the checkpoint's head is deterministic: it predicts no uncertainty")
    return model
