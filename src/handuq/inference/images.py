"""Predict 3-D hands with their uncertainty from images: the library side of ``handuq predict``.

Example::

    from handuq.inference.images import HandBox, Predictor

    predictor = Predictor.from_checkpoint("run/last.ckpt", device="cpu")
    left = HandBox((120, 80, 260, 230), is_right=False)
    [hands] = predictor.predict(["photo.jpg"], boxes=[[left]])
    hands[0].joints_m, hands[0].joint_cov_m2, hands[0].joints_2d_px

Pipeline, per hand (HaMeR's, ``hamer/datasets/vitdet_dataset.py`` and ``demo.py``):

1. The crop box: :func:`handuq.data.crop.hamer_box` of the given box (scaled by
   ``rescale_factor``, grown to the ViT's aspect, made square); without a box, the whole image
   is the crop (the square of side ``max(W, H)`` centred on the image, zero padded).
2. Left hands (``is_right=False``): the image is mirrored before cropping, so the network sees a
   right hand. Its outputs are mirrored back: ``x -> -x`` for joints and vertices, the sign of the
   x rows and columns of every covariance (``Sigma -> D Sigma D``, ``D = diag(-1, 1, 1)`` per
   joint) and of the camera's ``tx``. Joint order is unchanged (the 21 joints are the same
   anatomical joints on either hand).
3. The camera: ``K`` if given, otherwise HaMeR's default, a focal of
   ``5000 / 256 * max(W, H)`` px with the principal point at the image centre
   (:func:`handuq.geometry.default_intrinsics`). The crop's weak-perspective camera becomes the
   translation ``cam_t_m`` of the hand in that camera (:func:`handuq.geometry.cam_crop_to_full`).
4. Frames: with a known ``K``, ``joints_m`` and ``vertices_m`` are in its camera frame (model
   output + ``cam_t_m``). Without one the depth is only HaMeR's guess, so they are
   root-relative: translated so that the predicted wrist (joint 0) is at the origin. Both are
   constant translations of the model's output, so the covariances are the model's, unchanged
   (in particular, in the root-relative frame ``joint_cov_m2[0]`` is the wrist's predicted
   uncertainty, not zero). ``joints_2d_px`` and ``joint_cov_2d_px2`` are the projections
   through ``K`` (default or given) of the camera-frame joints and covariances
   (:func:`handuq.geometry.project_covariance`).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Union

import numpy as np
import torch
from PIL import Image

from handuq.data.crop import crop_affine, hamer_box, warp_affine
from handuq.data.dataset import IMAGE_MEAN, IMAGE_STD, load_rgb
from handuq.errors import InputError
from handuq.geometry import (
    cam_crop_to_full,
    default_intrinsics,
    project_covariance,
    project_points,
)
from handuq.topology import JOINT_DIM, ROOT_JOINT

__all__ = [
    "HandBox",
    "HandPrediction",
    "ImageInput",
    "Predictor",
    "load_image",
    "mirror_covariance",
]

ImageInput = Union[str, os.PathLike, np.ndarray, Image.Image]  # noqa: UP007 - runtime alias


@dataclass(frozen=True)
class HandBox:
    """A hand to predict: ``box_xyxy_px (4,)`` = x0, y0, x1, y1 in full-image pixels."""

    box_xyxy_px: tuple[float, float, float, float]
    is_right: bool = True


@dataclass
class HandPrediction:
    """One predicted hand; numpy float64 arrays, metres and pixels (see the module docstring).

    ``joints_m (21, 3)``, ``vertices_m (778, 3)``: camera frame if ``frame == "camera"``, else
    root-relative. ``joint_cov_m2 (21, 3, 3)``: each joint's covariance; ``uncertainty_m2 (21,)``
    its trace (the paper's per-joint uncertainty); ``cov_m2 (63, 63)`` the full joint-major
    covariance when asked for, else ``None``. ``joints_2d_px (21, 2)``, ``joint_cov_2d_px2
    (21, 2, 2)``: projections through ``K (3, 3)``. ``cam_t_m (3,)``: the model-frame to
    camera-frame translation. ``box_xyxy_px (4,)``: the given box (or the whole image);
    ``crop_center_px (2,)``, ``crop_size_px``: the square crop the network saw.
    """

    joints_m: np.ndarray
    vertices_m: np.ndarray
    joint_cov_m2: np.ndarray
    uncertainty_m2: np.ndarray
    joints_2d_px: np.ndarray
    joint_cov_2d_px2: np.ndarray
    K: np.ndarray
    cam_t_m: np.ndarray
    frame: str
    is_right: bool
    box_xyxy_px: np.ndarray
    crop_center_px: np.ndarray
    crop_size_px: float
    cov_m2: np.ndarray | None = None

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict of nested lists (the schema of ``docs/predict.md``)."""
        out: dict[str, Any] = {
            "is_right": self.is_right,
            "box_xyxy_px": self.box_xyxy_px.tolist(),
            "crop_center_px": self.crop_center_px.tolist(),
            "crop_size_px": float(self.crop_size_px),
            "K": self.K.tolist(),
            "frame": self.frame,
            "cam_t_m": self.cam_t_m.tolist(),
            "joints_m": self.joints_m.tolist(),
            "joint_cov_m2": self.joint_cov_m2.tolist(),
            "uncertainty_m2": self.uncertainty_m2.tolist(),
            "vertices_m": self.vertices_m.tolist(),
            "joints_2d_px": self.joints_2d_px.tolist(),
            "joint_cov_2d_px2": self.joint_cov_2d_px2.tolist(),
        }
        if self.cov_m2 is not None:
            out["cov_m2"] = self.cov_m2.tolist()
        return out


def load_image(image: ImageInput, index: int | None = None) -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB from a path, an array or a PIL image.

    Paths that do not hold a readable image raise :class:`InputError` naming the file. Arrays
    must be ``(H, W, 3)`` uint8 (RGB); ``(H, W)`` greyscale and ``(H, W, 4)`` RGBA are
    converted.
    """
    if isinstance(image, Image.Image):
        return np.asarray(image.convert("RGB"))
    if isinstance(image, np.ndarray):
        if image.dtype != np.uint8:
            raise InputError(None, f"image array must be uint8, got {image.dtype}", sample=index)
        if image.ndim == 2:
            image = np.repeat(image[..., None], 3, axis=-1)
        if image.ndim != 3 or image.shape[2] not in (3, 4) or min(image.shape[:2]) < 1:
            raise InputError(
                None, f"image array must be (H, W, 3) RGB, got shape {image.shape}", sample=index
            )
        return np.ascontiguousarray(image[..., :3])
    if Path(image).is_dir():
        raise InputError(image, "is a folder, not an image")
    return load_rgb(image)


def mirror_covariance(cov: torch.Tensor) -> torch.Tensor:
    """Mirror ``x -> -x`` on covariances of 3-D points: flip the sign of every x row and column.

    Args:
        cov: ``(*, 3N, 3N)`` joint-major covariance, or ``(*, N, 3, 3)`` per-point blocks.
    """
    if cov.shape[-2:] == (JOINT_DIM, JOINT_DIM):
        sign = torch.tensor([-1.0, 1.0, 1.0], dtype=cov.dtype, device=cov.device)
    else:
        sign = torch.tensor([-1.0, 1.0, 1.0], dtype=cov.dtype, device=cov.device).repeat(
            cov.shape[-1] // JOINT_DIM
        )
    return cov * sign[:, None] * sign[None, :]


def _coerce_box(
    hand: HandBox | Sequence[float] | dict, where: str | None, index: int | None
) -> HandBox:
    """A :class:`HandBox` from a box object, ``{"box": [...], "is_right": ...}`` or a list."""
    if isinstance(hand, HandBox):
        return hand
    if isinstance(hand, dict):
        values, is_right = hand.get("box"), hand.get("is_right", True)
    else:
        values, is_right = hand, True
        if isinstance(values, (list, tuple)) and len(values) == 5:
            values, is_right = values[:4], values[4]
    try:
        box = tuple(float(v) for v in values)
    except (TypeError, ValueError):
        box = ()
    if len(box) != 4 or not isinstance(is_right, (bool, int, float)):
        raise InputError(
            where, f"a hand is [x0, y0, x1, y1] or {{'box': [...], 'is_right': 0|1}}, got {hand!r}",
            sample=index,
        )  # fmt: skip
    return HandBox(box, bool(is_right))


def _check_box(
    box: np.ndarray, image_rgb: np.ndarray, where: str | None, index: int | None
) -> None:
    """Boxes must be finite, non-empty and overlap the image (``[-0.5, W - 0.5] x ...``)."""
    height, width = image_rgb.shape[:2]
    text = "[" + ", ".join(f"{v:g}" for v in box) + "]"
    if box.shape != (4,) or not np.all(np.isfinite(box)):
        raise InputError(where, f"box {text} must be 4 finite numbers x0, y0, x1, y1", sample=index)
    x0, y0, x1, y1 = box
    if x1 <= x0 or y1 <= y0:
        raise InputError(where, f"box {text} is empty (needs x1 > x0 and y1 > y0)", sample=index)
    if x1 <= -0.5 or y1 <= -0.5 or x0 >= width - 0.5 or y0 >= height - 0.5:
        raise InputError(where, f"box {text} lies outside the {width}x{height} image", sample=index)


@dataclass
class _Crop:
    image_index: int
    hand: HandBox
    center_px: np.ndarray
    size_px: float
    crop: np.ndarray  # (3, S, S) normalised


class Predictor:
    """Runs a :class:`~handuq.models.HandPoseModel` on full images (see the module docstring).

    Args:
        model: the network; it is put in eval mode on ``device``.
        device: where the network runs.
        rescale_factor: HaMeR's box scale for given boxes (2.0 for tight keypoint boxes, as in
            its demo; use 2.5 for detector boxes). Must match the training crops' rule.
        batch_size: crops per forward pass.
    """

    def __init__(
        self,
        model: torch.nn.Module,
        device: str | torch.device = "cpu",
        rescale_factor: float = 2.0,
        batch_size: int = 16,
    ) -> None:
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.crop_size = int(model.config.crop_size)
        self.rescale_factor = float(rescale_factor)
        self.batch_size = int(batch_size)

    @classmethod
    def from_checkpoint(
        cls, path: str | os.PathLike[str], device: str | torch.device = "cpu", **kwargs: Any
    ) -> Predictor:
        """Load a handuq checkpoint (:func:`handuq.models.load_model`).

        Raises :class:`InputError` naming the file for other files, other format versions and
        checkpoints of the deterministic head (no uncertainty to predict).
        """
        from handuq.models import load_model

        model = load_model(path, map_location="cpu")
        if not model.predicts_uncertainty:
            raise InputError(
                path, "the checkpoint's head is deterministic: it predicts no uncertainty"
            )
        return cls(model, device=device, **kwargs)

    # --- crops ------------------------------------------------------------------------
    def crop(
        self, image_rgb: np.ndarray, hand: HandBox | None
    ) -> tuple[np.ndarray, np.ndarray, float]:
        """``(crop (3, S, S) float32 normalised, center_px (2,), size_px)`` for one hand.

        ``hand=None``: the whole image, as a right hand.
        """
        height, width = image_rgb.shape[:2]
        if hand is None:
            center = np.array([(width - 1) / 2.0, (height - 1) / 2.0])
            size = float(max(width, height))
            is_right = True
        else:
            center, size = hamer_box(
                np.asarray(hand.box_xyxy_px, dtype=np.float64), self.rescale_factor
            )
            is_right = hand.is_right
        M = crop_affine(center, size, self.crop_size, flip_width=None if is_right else width)
        # exactly the evaluation crops' arithmetic (handuq.data.dataset.make_sample)
        pixels = warp_affine(image_rgb, M, self.crop_size) / 255.0
        normalised = (pixels - IMAGE_MEAN) / IMAGE_STD
        return np.ascontiguousarray(normalised.transpose(2, 0, 1), dtype=np.float32), center, size

    # --- prediction -------------------------------------------------------------------
    def predict(
        self,
        images: ImageInput | Sequence[ImageInput],
        boxes: Sequence[Sequence[HandBox | Sequence[float] | dict] | None] | None = None,
        K: np.ndarray | Sequence[np.ndarray | None] | None = None,
        full_covariance: bool = False,
    ) -> list[list[HandPrediction]]:
        """Predict every hand of every image.

        Args:
            images: paths, ``(H, W, 3)`` uint8 RGB arrays or PIL images (one image alone is a
                list of one; an ``(N, H, W, 3)`` array is ``N`` images).
            boxes: per image, its hands (:class:`HandBox`, ``[x0, y0, x1, y1(, is_right)]`` or
                ``{"box": [...], "is_right": ...}``); ``None`` (for all or one image) makes the
                whole image one right-hand crop.
            K: ``(3, 3)`` intrinsics for all images, or one per image (``None`` entries
                unknown). Unknown: HaMeR's default camera and root-relative 3-D outputs.
            full_covariance: also return each hand's ``(63, 63)`` covariance.

        Returns:
            Per image, the list of its :class:`HandPrediction` in the order of its boxes.
        """
        if isinstance(images, np.ndarray) and images.ndim == 4:
            images = list(images)
        elif isinstance(images, (str, os.PathLike, np.ndarray, Image.Image)):
            images = [images]
        images = list(images)
        if boxes is not None and len(boxes) != len(images):
            raise ValueError(
                f"boxes: expected one entry per image ({len(images)}), got {len(boxes)}"
            )
        intrinsics = self._intrinsics_per_image(K, len(images))

        loaded = []
        crops: list[_Crop] = []
        for i, image in enumerate(images):
            where = str(image) if isinstance(image, (str, os.PathLike)) else None
            index = None if where else i
            rgb = load_image(image, index=index)
            loaded.append(rgb)
            given = None if boxes is None else boxes[i]
            hands = [None] if given is None else [_coerce_box(h, where, index) for h in given]
            for hand in hands:
                if hand is not None:
                    _check_box(np.asarray(hand.box_xyxy_px, dtype=np.float64), rgb, where, index)
                crop, center, size = self.crop(rgb, hand)
                hand = hand or HandBox(_whole_image_box(rgb), True)
                crops.append(_Crop(i, hand, center, size, crop))

        results: list[list[HandPrediction]] = [[] for _ in images]
        for start in range(0, len(crops), self.batch_size):
            chunk = crops[start : start + self.batch_size]
            for item, prediction in zip(
                chunk, self._predict_crops(chunk, loaded, intrinsics, full_covariance), strict=True
            ):
                results[item.image_index].append(prediction)
        return results

    @staticmethod
    def _intrinsics_per_image(K: Any, count: int) -> list[np.ndarray | None]:
        """One ``(3, 3)`` float64 matrix (or ``None``, unknown) per image."""
        if K is None:
            return [None] * count
        try:
            shared = np.asarray(K, dtype=np.float64)
        except (TypeError, ValueError):  # a list holding None entries
            shared = None
        if shared is not None and shared.shape == (3, 3):
            return [shared] * count
        per_image = list(K)
        if len(per_image) != count:
            raise ValueError(
                f"K: expected one (3, 3) matrix or one per image ({count}), got {len(per_image)}"
            )
        if any(k is not None and np.shape(k) != (3, 3) for k in per_image):
            raise ValueError(
                f"K: expected (3, 3) matrices, got shapes {[np.shape(k) for k in per_image]}"
            )
        return [None if k is None else np.asarray(k, dtype=np.float64) for k in per_image]

    def _camera(self, image_rgb: np.ndarray, K: np.ndarray | None) -> torch.Tensor:
        """``K`` as a float64 tensor, or HaMeR's default camera for the image's size."""
        if K is not None:
            return torch.as_tensor(K, dtype=torch.float64, device=self.device)
        height, width = image_rgb.shape[:2]
        size = torch.tensor([width, height], dtype=torch.float64, device=self.device)
        return default_intrinsics(size)

    @torch.no_grad()
    def _predict_crops(
        self,
        chunk: list[_Crop],
        images: list[np.ndarray],
        intrinsics: list[np.ndarray | None],
        full_covariance: bool,
    ) -> list[HandPrediction]:
        img = torch.from_numpy(np.stack([c.crop for c in chunk])).to(self.device)
        output = self.model(img)
        distribution = output.distribution
        f64 = {"dtype": torch.float64, "device": self.device}
        joints = output.joints_m.to(**f64)
        vertices = output.vertices_m.to(**f64)
        cam = output.cam.to(**f64)
        joint_cov = distribution.joint_covariance.to(**f64)
        uncertainty = distribution.uncertainty.to(**f64)
        cov = distribution.covariance.to(**f64) if full_covariance else None

        right = torch.tensor([c.hand.is_right for c in chunk], device=self.device)
        sign = torch.where(right, 1.0, -1.0).to(**f64)
        ones = torch.ones_like(sign)
        mirror = torch.stack([sign, ones, ones], -1)[:, None]  # x -> -x for left hands
        joints, vertices = joints * mirror, vertices * mirror
        cam = cam * torch.stack([ones, sign, ones], -1)  # (s, tx, ty): tx -> -tx
        left = ~right
        joint_cov = torch.where(left[:, None, None, None], mirror_covariance(joint_cov), joint_cov)
        if cov is not None:
            cov = torch.where(left[:, None, None], mirror_covariance(cov), cov)

        known = [intrinsics[c.image_index] is not None for c in chunk]
        K = torch.stack(
            [self._camera(images[c.image_index], intrinsics[c.image_index]) for c in chunk]
        )
        center = torch.as_tensor(np.stack([c.center_px for c in chunk]), **f64)
        size = torch.as_tensor([c.size_px for c in chunk], **f64)
        cam_t = cam_crop_to_full(cam, center, size, K)
        joints_cam = joints + cam_t[:, None]
        joints_2d = project_points(joints_cam, K)
        joint_cov_2d = project_covariance(joints_cam, joint_cov, K)
        root = joints[:, ROOT_JOINT : ROOT_JOINT + 1]

        predictions = []
        for i, item in enumerate(chunk):
            shift = cam_t[i] if known[i] else -root[i, 0]
            predictions.append(
                HandPrediction(
                    joints_m=(joints[i] + shift).cpu().numpy(),
                    vertices_m=(vertices[i] + shift).cpu().numpy(),
                    joint_cov_m2=joint_cov[i].cpu().numpy(),
                    uncertainty_m2=uncertainty[i].cpu().numpy(),
                    joints_2d_px=joints_2d[i].cpu().numpy(),
                    joint_cov_2d_px2=joint_cov_2d[i].cpu().numpy(),
                    K=K[i].cpu().numpy(),
                    cam_t_m=cam_t[i].cpu().numpy(),
                    frame="camera" if known[i] else "root_relative",
                    is_right=bool(item.hand.is_right),
                    box_xyxy_px=np.asarray(item.hand.box_xyxy_px, dtype=np.float64),
                    crop_center_px=np.asarray(item.center_px, dtype=np.float64),
                    crop_size_px=float(item.size_px),
                    cov_m2=None if cov is None else cov[i].cpu().numpy(),
                )
            )
        return predictions


def _whole_image_box(image_rgb: np.ndarray) -> tuple[float, float, float, float]:
    height, width = image_rgb.shape[:2]
    return (-0.5, -0.5, width - 0.5, height - 0.5)
