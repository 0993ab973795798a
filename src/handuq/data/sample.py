"""The record every source yields before image loading, cropping and augmentation.

Loaders (:mod:`handuq.data.freihand`, :mod:`handuq.data.ho3d`) return :class:`RawSample`
objects; :class:`handuq.data.dataset.HandDataset` turns them into the sample dict of
``docs/ARCHITECTURE.md``. Convention: camera frame OpenCV, metres; MANO pose is the full
articulated axis-angle pose (``flat_hand_mean=True``: the pose the rotations describe, with
MANO's mean pose already added), right-hand MANO for ``is_right`` and left-hand MANO otherwise.
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["RawSample", "check_split"]


@dataclass
class RawSample:
    """One labelled image.

    ``K (3, 3)``; ``joints_m (21, 3)`` OpenPose order or ``None``; ``vertices_m (778, 3)`` or
    ``None``; ``mano_global_orient (3,)``, ``mano_hand_pose (45,)``, ``mano_betas (10,)`` or
    ``None``; ``box_xyxy (4,)`` a given hand box (else the box of the projected joints);
    ``visibility (21,)`` and ``severity`` from the synthetic generator, else ``None``.
    """

    image_path: Path
    K: np.ndarray
    index: int
    joints_m: np.ndarray | None = None
    vertices_m: np.ndarray | None = None
    mano_global_orient: np.ndarray | None = None
    mano_hand_pose: np.ndarray | None = None
    mano_betas: np.ndarray | None = None
    is_right: bool = True
    box_xyxy: np.ndarray | None = None
    visibility: np.ndarray | None = None
    severity: float | None = None


def check_split(split: str, splits: Collection[str]) -> str:
    """``split`` if it is one of a loader's ``splits``; ``ValueError`` naming them otherwise."""
    if split not in splits:
        raise ValueError(f"split must be one of {tuple(splits)}, got {split!r}")
    return split
