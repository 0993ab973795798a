"""Training augmentation (HaMeR's recipe): box scale, in-plane rotation, box shift, colour.

Left hands are mirrored into right hands (HaMeR's model sees right hands only); a random
extra flip is off by default, as in HaMeR's hand configs.

Convention (camera frame, OpenCV): an in-plane rotation ``rot_deg`` of the crop box turns the
crop content by ``-rot_deg``; the 3-D labels follow with a rotation about the optical axis,
``p' = Rz(rot)^T p``, applied to joints, vertices and the MANO global orientation. A mirror
negates ``x`` of 3-D points and maps an axis-angle ``(x, y, z)`` to ``(x, -y, -z)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = [
    "AugmentConfig",
    "Augmentation",
    "flip_axis_angle",
    "rotate_axis_angle_z",
    "rotation_z",
    "sample_augmentation",
]


@dataclass(frozen=True)
class AugmentConfig:
    """HaMeR's augmentation factors (``hamer/configs`` ``DATASETS.CONFIG``)."""

    scale_factor: float = 0.3
    rot_factor_deg: float = 30.0
    rot_aug_rate: float = 0.6
    trans_factor: float = 0.02
    color_scale: float = 0.2
    flip_aug_rate: float = 0.0


@dataclass(frozen=True)
class Augmentation:
    """One drawn augmentation; the identity by default."""

    scale: float = 1.0
    rot_deg: float = 0.0
    shift: tuple[float, float] = (0.0, 0.0)  # box-size units
    colour: tuple[float, float, float] = (1.0, 1.0, 1.0)
    flip: bool = False


def sample_augmentation(
    rng: np.random.Generator, config: AugmentConfig = AugmentConfig()
) -> Augmentation:
    """Draw HaMeR's augmentation: clipped normals for scale, rotation and shift."""
    shift = tuple(
        float(np.clip(rng.standard_normal(), -1, 1) * config.trans_factor) for _ in range(2)
    )
    scale = float(np.clip(rng.standard_normal(), -1, 1) * config.scale_factor + 1.0)
    rot_draw = float(np.clip(rng.standard_normal(), -2, 2) * config.rot_factor_deg)
    rot = rot_draw if rng.random() <= config.rot_aug_rate else 0.0
    flip = bool(rng.random() <= config.flip_aug_rate) if config.flip_aug_rate > 0 else False
    colour = tuple(float(c) for c in rng.uniform(1 - config.color_scale, 1 + config.color_scale, 3))
    return Augmentation(scale=scale, rot_deg=rot, shift=shift, colour=colour, flip=flip)  # type: ignore[arg-type]


def rotation_z(rot_deg: float) -> np.ndarray:
    """``(3, 3)`` rotation about the camera's z axis by ``rot_deg`` (x towards y)."""
    rad = np.deg2rad(rot_deg)
    c, s = np.cos(rad), np.sin(rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotate_axis_angle_z(axis_angle: np.ndarray, rot_deg: float) -> np.ndarray:
    """Global orientation ``(3,)`` axis-angle pre-multiplied by ``Rz(rot)^T``."""
    rotmat = rotation_z(rot_deg).T @ Rotation.from_rotvec(axis_angle).as_matrix()
    return Rotation.from_matrix(rotmat).as_rotvec()


def flip_axis_angle(axis_angle: np.ndarray) -> np.ndarray:
    """Mirror axis-angle rotations ``(*, 3k)`` in x: ``(x, y, z) -> (x, -y, -z)`` per joint."""
    aa = np.asarray(axis_angle, dtype=np.float64).reshape(-1, 3).copy()
    aa[:, 1:] *= -1
    return aa.reshape(np.shape(axis_angle))
