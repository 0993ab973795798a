"""Torch datasets: any :class:`RawSample` source to the sample dict, and a weighted mix.

The sample dict (``docs/ARCHITECTURE.md``), float32 tensors unless noted:
``img (3, S, S)`` ImageNet-normalised RGB crop (HaMeR's mean/std); ``joints_m (21, 3)``;
``joints_2d_px (21, 2)`` full-image pixels; ``joints_2d_crop (21, 2)`` in ``[-0.5, 0.5]``;
``vertices_m (778, 3)``; ``mano_global_orient (3,)``, ``mano_hand_pose (45,)``,
``mano_betas (10,)``; ``K (3, 3)``; ``box_center_px (2,)``, ``box_size_px ()``; ``is_right ()``;
``mask_joints_3d (21,)``, ``mask_joints_2d (21,)``, ``has_vertices ()``, ``has_mano ()`` (the
MANO pose labels), ``has_betas ()`` (the shape label; here equal to ``has_mano``);
``index ()`` int64; synthetic sources add ``visibility (21,)`` and ``severity ()``.
Missing labels are zeros with a zero mask.

A left hand (``is_right == 0``) is mirrored into a right hand: then the image, every 3-D label,
the 2-D joints, ``K`` (``c_x -> W - 1 - c_x``) and the box centre describe the mirrored image;
``is_right`` keeps the original handedness so predictions can be mirrored back. With rotation
augmentation, the 3-D labels are turned about the optical axis with the crop (see
:mod:`handuq.data.augment`) while ``joints_2d_px`` and ``K`` stay those of the full image.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import numpy as np
import torch
from PIL.Image import DecompressionBombError
from torch.utils.data import Dataset

from handuq.data.augment import (
    Augmentation,
    AugmentConfig,
    flip_axis_angle,
    rotate_axis_angle_z,
    rotation_z,
    sample_augmentation,
)
from handuq.data.crop import (
    apply_affine,
    box_from_points,
    crop_affine,
    hamer_box,
    normalise_crop_points,
    warp_affine,
)
from handuq.data.image_io import read_rgb
from handuq.data.sample import RawSample
from handuq.errors import InputError
from handuq.geometry import project_points
from handuq.topology import NUM_BETAS, NUM_HAND_POSE_JOINTS, NUM_JOINTS, NUM_VERTICES

__all__ = [
    "IMAGE_MEAN",
    "IMAGE_STD",
    "CropDataset",
    "HandDataset",
    "MixedDataset",
    "augmented_crop",
    "load_rgb",
]

IMAGE_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)  # HaMeR's, RGB in [0, 1]
IMAGE_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)
SYNTHETIC_KEYS = ("visibility", "severity")
DEFAULT_AUGMENT = AugmentConfig()
NO_AUGMENTATION = Augmentation()


def load_rgb(
    path,  # noqa: ANN001 - str | PathLike
    sample: int | None = None,
    data: bytes | None = None,
    member: str = "",
) -> np.ndarray:
    """Read an image as ``(H, W, 3)`` uint8 RGB, upright, by the one reader
    (:func:`handuq.data.image_io.read_rgb`), from the file ``path`` or, given ``data``, from
    those bytes (the ``member`` of the archive ``path``); an unreadable image raises
    :class:`InputError` naming the file (and the member) and the sample."""
    try:
        return read_rgb(path, data=data, member=member, sample=sample)
    except DecompressionBombError as error:
        where = f"{member}: " if member else ""
        raise InputError(path, f"{where}cannot read image ({error})", sample=sample) from None


class CropDataset(Dataset):
    """The shared behaviour of the datasets that crop a labelled image: HaMeR's augmentation
    drawn from ``(seed, epoch, index)``, and unreadable images skipped or raised.

    A subclass reads item ``i``'s image with :meth:`read_image` (raising :class:`InputError`
    for an unreadable one) and builds its sample dict with :meth:`build_sample`.

    Args:
        crop_size: side of the square crop in pixels (256 for HaMeR).
        train: draw augmentation (seeded by ``seed``, the epoch and the index).
        augment: augmentation factors (HaMeR's by default).
        seed: augmentation seed.
        on_corrupt: ``"skip"`` (the next readable sample is returned instead, counted in
            ``skipped`` and in a warning) or ``"raise"`` (:class:`InputError`).
    """

    def __init__(
        self,
        crop_size: int = 256,
        train: bool = False,
        augment: AugmentConfig = DEFAULT_AUGMENT,
        seed: int = 0,
        on_corrupt: str = "skip",
    ) -> None:
        if on_corrupt not in ("skip", "raise"):
            raise ValueError(f"on_corrupt must be 'skip' or 'raise', got {on_corrupt!r}")
        self.crop_size = int(crop_size)
        self.train = train
        self.augment = augment
        self.seed = seed
        self.on_corrupt = on_corrupt
        self.epoch = 0
        self.skipped = 0

    def set_epoch(self, epoch: int) -> None:
        """Change the augmentation draw (call once per training epoch)."""
        self.epoch = int(epoch)

    def read_image(self, i: int) -> np.ndarray:
        """``(H, W, 3)`` uint8 RGB of item ``i``; :class:`InputError` if unreadable."""
        raise NotImplementedError

    def build_sample(self, i: int, image: np.ndarray, aug: Augmentation) -> dict[str, torch.Tensor]:
        """The sample dict of item ``i`` from its image and augmentation draw."""
        raise NotImplementedError

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        if not 0 <= i < len(self):
            raise IndexError(f"sample {i} out of range for {len(self)} samples")
        for attempt in range(len(self)):
            item = (i + attempt) % len(self)
            try:
                image = self.read_image(item)
            except InputError as error:
                if self.on_corrupt == "raise":
                    raise
                self.skipped += 1
                warnings.warn(f"{error} (skipped; {self.skipped} so far)", stacklevel=2)
                continue
            rng = np.random.default_rng([self.seed, self.epoch, item])
            aug = sample_augmentation(rng, self.augment) if self.train else NO_AUGMENTATION
            return self.build_sample(item, image, aug)
        raise InputError(None, f"all {len(self)} images of the dataset are unreadable")


class HandDataset(CropDataset):
    """Crops and labels from a sequence of :class:`RawSample` (FreiHAND, HO3D, synthetic).

    Args:
        source: any ``Sequence[RawSample]``.
        rescale_factor: HaMeR's box expansion (2.0 for boxes from 2-D joints).
        crop_size, train, augment, seed, on_corrupt: as :class:`CropDataset`.
    """

    def __init__(
        self,
        source: Sequence[RawSample],
        crop_size: int = 256,
        train: bool = False,
        augment: AugmentConfig = DEFAULT_AUGMENT,
        rescale_factor: float = 2.0,
        seed: int = 0,
        on_corrupt: str = "skip",
    ) -> None:
        super().__init__(crop_size, train, augment, seed, on_corrupt)
        self.source = source
        self.rescale_factor = rescale_factor
        self.synthetic = len(source) > 0 and source[0].visibility is not None

    def __len__(self) -> int:
        return len(self.source)

    def read_image(self, i: int) -> np.ndarray:
        raw = self.source[i]
        return load_rgb(raw.image_path, sample=raw.index)

    def build_sample(self, i: int, image: np.ndarray, aug: Augmentation) -> dict[str, torch.Tensor]:
        raw = self.source[i]
        return make_sample(raw, image, self.crop_size, aug, self.rescale_factor, self.synthetic)


def augmented_crop(
    image: np.ndarray,
    center_px: np.ndarray,
    box_size_px: float,
    crop_size: int,
    aug: Augmentation,
    flip: bool,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """HaMeR's crop of ``image (H, W, 3)`` uint8 about the box ``center_px (2,)`` of side
    ``box_size_px``, moved and scaled by ``aug``, rotated by ``aug.rot_deg`` and mirrored when
    ``flip``, colour-scaled and ImageNet-normalised. Returns ``(img (S, S, 3) float32, M (2, 3)
    image-to-crop affine, the box centre (px) and side (px) after the augmentation)``."""
    center = center_px + box_size_px * np.asarray(aug.shift)
    box_size = box_size_px * aug.scale
    width = image.shape[1]
    M = crop_affine(center, box_size, crop_size, aug.rot_deg, flip_width=width if flip else None)
    crop = warp_affine(image, M, crop_size) / 255.0
    crop = np.clip(crop * np.asarray(aug.colour, dtype=np.float32), 0.0, 1.0)
    return (crop - IMAGE_MEAN) / IMAGE_STD, M, center, box_size


def make_sample(
    raw: RawSample,
    image: np.ndarray,
    crop_size: int,
    aug: Augmentation = NO_AUGMENTATION,
    rescale_factor: float = 2.0,
    synthetic: bool = False,
) -> dict[str, torch.Tensor]:
    """Build the sample dict from a record and its ``image (H, W, 3)`` uint8."""
    height, width = image.shape[:2]
    K = np.asarray(raw.K, dtype=np.float64)
    has_joints = raw.joints_m is not None
    joints_m = (
        np.asarray(raw.joints_m, dtype=np.float64) if has_joints else np.zeros((NUM_JOINTS, 3))
    )
    joints_2d = project_points(joints_m, K) if has_joints else np.zeros((NUM_JOINTS, 2))
    if raw.box_xyxy is not None:
        box = np.asarray(raw.box_xyxy, dtype=np.float64)
    elif has_joints:
        box = box_from_points(joints_2d)
    else:
        raise InputError(
            raw.image_path, "sample has neither 3-D joints nor a hand box", sample=raw.index
        )
    center, box_size = hamer_box(box, rescale_factor)
    flip = (not raw.is_right) != aug.flip
    img, M, center, box_size = augmented_crop(image, center, box_size, crop_size, aug, flip)
    joints_2d_crop = normalise_crop_points(apply_affine(joints_2d, M), crop_size)

    has_vertices = raw.vertices_m is not None
    vertices = (
        np.asarray(raw.vertices_m, dtype=np.float64)
        if has_vertices
        else np.zeros((NUM_VERTICES, 3))
    )
    has_mano = raw.mano_hand_pose is not None
    orient = np.asarray(raw.mano_global_orient, dtype=np.float64) if has_mano else np.zeros(3)
    hand_pose = (
        np.asarray(raw.mano_hand_pose, dtype=np.float64)
        if has_mano
        else np.zeros(3 * NUM_HAND_POSE_JOINTS)
    )
    betas = np.asarray(raw.mano_betas, dtype=np.float64) if has_mano else np.zeros(NUM_BETAS)
    if flip:
        mirror = np.array([-1.0, 1.0, 1.0])
        joints_m, vertices = joints_m * mirror, vertices * mirror
        orient, hand_pose = flip_axis_angle(orient), flip_axis_angle(hand_pose)
        joints_2d = joints_2d.copy()
        joints_2d[:, 0] = width - 1.0 - joints_2d[:, 0]
        K = K.copy()
        K[0, 2] = width - 1.0 - K[0, 2]
        K[0, 1] *= -1
        center = np.array([width - 1.0 - center[0], center[1]])
    if aug.rot_deg != 0.0:
        rz = rotation_z(aug.rot_deg)
        joints_m, vertices = joints_m @ rz, vertices @ rz
        if has_mano:
            orient = rotate_axis_angle_z(orient, aug.rot_deg)

    mask_3d = np.full(NUM_JOINTS, float(has_joints))
    sample = {
        "img": torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1), dtype=np.float32)),
        "joints_m": _f32(joints_m),
        "joints_2d_px": _f32(joints_2d),
        "joints_2d_crop": _f32(joints_2d_crop),
        "vertices_m": _f32(vertices),
        "mano_global_orient": _f32(orient),
        "mano_hand_pose": _f32(hand_pose),
        "mano_betas": _f32(betas),
        "K": _f32(K),
        "box_center_px": _f32(center),
        "box_size_px": torch.tensor(box_size, dtype=torch.float32),
        "is_right": torch.tensor(float(raw.is_right)),
        "mask_joints_3d": _f32(mask_3d),
        "mask_joints_2d": _f32(mask_3d),
        "has_vertices": torch.tensor(float(has_vertices)),
        "has_mano": torch.tensor(float(has_mano)),
        "has_betas": torch.tensor(float(has_mano)),
        "index": torch.tensor(raw.index, dtype=torch.int64),
    }
    if synthetic:
        visibility = (
            np.zeros(NUM_JOINTS)
            if raw.visibility is None
            else np.asarray(raw.visibility, dtype=np.float64)
        )
        sample["visibility"] = _f32(visibility)
        sample["severity"] = torch.tensor(float(raw.severity or 0.0))
    return sample


def _f32(array: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(array, dtype=np.float32))


class MixedDataset(Dataset):
    """A weighted mix: item ``i`` draws its dataset by ``weights`` and an item of it, seeded.

    ``length`` defaults to the sum of the datasets' lengths. Keys that not every dataset
    yields (the synthetic ``visibility`` and ``severity``) are dropped so batches collate.
    """

    def __init__(
        self,
        datasets: Sequence[HandDataset],
        weights: Sequence[float],
        length: int | None = None,
        seed: int = 0,
    ) -> None:
        if len(datasets) != len(weights) or not datasets:
            raise ValueError(
                f"need one weight per dataset, got {len(datasets)} datasets, {len(weights)} weights"
            )
        w = np.asarray(weights, dtype=np.float64)
        if np.any(w < 0) or w.sum() <= 0:
            raise ValueError(
                f"weights must be non-negative with a positive sum, got {list(weights)}"
            )
        self.datasets = list(datasets)
        self.probabilities = w / w.sum()
        self.length = int(length if length is not None else sum(len(d) for d in datasets))
        self.seed = seed
        self.drop_synthetic = not all(getattr(d, "synthetic", False) for d in datasets)

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        rng = np.random.default_rng([self.seed, i])
        which = int(rng.choice(len(self.datasets), p=self.probabilities))
        dataset = self.datasets[which]
        sample = dataset[int(rng.integers(0, len(dataset)))]
        if self.drop_synthetic:
            for key in SYNTHETIC_KEYS:
                sample.pop(key, None)
        return sample
