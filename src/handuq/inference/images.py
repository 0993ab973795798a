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
   joint; :func:`handuq.geometry.mirror_covariance_x`) and of the camera's ``tx``. Joint order
   is unchanged (the 21 joints are the same anatomical joints on either hand).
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

import math
import numbers
import os
import reprlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Union

import numpy as np
import torch
from PIL import Image

from handuq.data.crop import crop_affine, hamer_box, warp_affine
from handuq.data.dataset import IMAGE_MEAN, IMAGE_STD
from handuq.data.image_io import read_rgb, rgb_array
from handuq.errors import InputError, check_each
from handuq.geometry import default_intrinsics, project_covariance, project_points
from handuq.inference.limits import (
    DEFAULT_MAX_PIXELS,
    MAX_ASPECT_RATIO,
    MAX_DECODABLE_PIXELS,
    MIN_SIDE_PX,
)
from handuq.inference.outputs import hands_from_output, mirrored_crop_geometry
from handuq.topology import ROOT_JOINT

__all__ = [
    "DEFAULT_MAX_PIXELS",
    "MAX_DECODABLE_PIXELS",
    "HandBox",
    "HandPrediction",
    "ImageInput",
    "NonFinitePrediction",
    "Predictor",
    "check_intrinsics",
    "hand_box",
    "load_image",
]

ImageInput = Union[str, os.PathLike, np.ndarray, Image.Image]  # noqa: UP007 - runtime alias

MAX_COORDINATE_PX = 1e6
MAX_BOX_PER_IMAGE_SIDE = 4  # a box's sides: at most this many times the image's longer side


class NonFinitePrediction(InputError):
    """The network's output for a hand holds a NaN or an infinity: the checkpoint's fault."""


@dataclass(frozen=True)
class HandBox:
    """A hand to predict: ``box_xyxy_px (4,)`` = x0, y0, x1, y1 in full-image pixels.

    Raises :class:`ValueError` unless the four are numbers (booleans are not) within
    ``MAX_COORDINATE_PX`` of the origin with ``x1 > x0`` and ``y1 > y0``, and ``is_right`` is
    a boolean. The coordinates are stored as a tuple of floats.
    """

    box_xyxy_px: tuple[float, float, float, float]
    is_right: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.is_right, (bool, np.bool_)):
            raise ValueError(f"is_right must be true or false, got {reprlib.repr(self.is_right)}")
        object.__setattr__(self, "is_right", bool(self.is_right))
        object.__setattr__(self, "box_xyxy_px", _box_coordinates(self.box_xyxy_px))


def _is_real(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def _numbers(values: Any, shape: tuple[int, ...], expected: str) -> np.ndarray:
    """``values`` (nested sequences or an array) as a float64 array of ``shape``; other shapes
    and entries that are not real numbers (booleans, strings, ``None``) raise
    :class:`ValueError` saying what was ``expected``. An integer beyond the float range is
    ``inf``."""
    try:
        cells = np.asarray(values, dtype=object)
    except ValueError:  # ragged nesting numpy cannot lay out
        cells = np.empty(0, dtype=object)
    if cells.shape != shape or not all(_is_real(v) for v in cells.flat):
        raise ValueError(f"expected {expected}, got {reprlib.repr(values)}")
    return np.array([_float(v) for v in cells.flat], dtype=np.float64).reshape(shape)


def _float(value: numbers.Real) -> float:
    try:
        return float(value)
    except OverflowError:
        return math.inf if value > 0 else -math.inf


def _box_text(box: np.ndarray | Sequence[float]) -> str:
    return "[" + ", ".join(f"{v:g}" for v in box) + "]"


def _box_coordinates(values: Any) -> tuple[float, float, float, float]:
    """The four coordinates of a box as floats, checked (see :class:`HandBox`)."""
    box = _numbers(values, (4,), "4 numbers [x0, y0, x1, y1]")
    if not np.all(np.abs(box) <= MAX_COORDINATE_PX):  # NaN fails too
        raise ValueError(
            f"{_box_text(box)} has a coordinate that is not finite or beyond "
            f"+-{MAX_COORDINATE_PX:g} px"
        )
    x0, y0, x1, y1 = box.tolist()
    if x1 <= x0 or y1 <= y0:
        raise ValueError(
            f"{_box_text(box)} has a zero or negative width or height (needs x1 > x0 and y1 > y0)"
        )
    return x0, y0, x1, y1


def hand_box(hand: HandBox | Sequence[Any] | Mapping[str, Any]) -> HandBox:
    """A :class:`HandBox` from one, from ``[x0, y0, x1, y1(, is_right)]`` or from
    ``{"box": [...], "is_right": bool}``; raises :class:`ValueError` saying what is wrong."""
    if isinstance(hand, HandBox):
        return hand
    if isinstance(hand, Mapping):
        if "box" not in hand or not set(hand) <= {"box", "is_right"}:
            raise ValueError(
                "a hand is {'box': [x0, y0, x1, y1], 'is_right': true|false}, got keys "
                + reprlib.repr(sorted(map(str, hand)))
            )
        return HandBox(hand["box"], hand.get("is_right", True))
    if isinstance(hand, (list, tuple)) and len(hand) == 5:
        return HandBox(hand[:4], hand[4])
    return HandBox(hand)


def check_intrinsics(K: Any) -> np.ndarray:
    """``K`` as a ``(3, 3)`` float64 pinhole matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``.

    Raises :class:`ValueError` unless it is a 3x3 matrix of finite numbers (booleans are not)
    with that last row, no skew (:func:`handuq.geometry.cam_crop_to_full` assumes none) and
    positive focal lengths.
    """
    matrix = _numbers(K, (3, 3), "K as a 3x3 matrix of numbers")
    if not np.all(np.isfinite(matrix)):
        raise ValueError(f"K must be finite, got {matrix.tolist()}")
    if matrix[2].tolist() != [0.0, 0.0, 1.0]:
        raise ValueError(f"K's last row must be [0, 0, 1], got {_box_text(matrix[2])}")
    if matrix[0, 1] != 0 or matrix[1, 0] != 0:
        raise ValueError(f"K must have no skew (K[0][1] = K[1][0] = 0), got {matrix.tolist()}")
    if not (matrix[0, 0] > 0 and matrix[1, 1] > 0):
        raise ValueError(
            f"K's focal lengths must be positive, got fx = {matrix[0, 0]:g}, fy = {matrix[1, 1]:g}"
        )
    return matrix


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
    ``detector_score``: the hand detector's score of a detected hand, ``None`` for a given box.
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
    detector_score: float | None = None

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict of nested lists (the schema of ``docs/predict.md``)."""
        out: dict[str, Any] = {
            "is_right": self.is_right,
            "side": "right" if self.is_right else "left",
            "box_xyxy_px": self.box_xyxy_px.tolist(),
            "detector_score": self.detector_score,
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


def load_image(
    image: ImageInput, index: int | None = None, max_pixels: int = DEFAULT_MAX_PIXELS
) -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB from a path, an array or a PIL image.

    Arrays must be ``(H, W, 3)`` uint8 (RGB); ``(H, W)`` greyscale and ``(H, W, 4)`` RGBA are
    converted; files and PIL images of any mode are brought to 8-bit RGB by their real range
    and turned upright by their EXIF orientation (:mod:`handuq.data.image_io`). Every image must
    have at most ``max_pixels`` pixels, sides of at least ``MIN_SIDE_PX`` and an aspect ratio of
    at most ``MAX_ASPECT_RATIO``; a file's size is checked from its header, before it is decoded.
    Files that are not regular files holding a readable image, and images of another size,
    raise :class:`InputError` naming the file (or, for arrays and PIL images, ``index`` as the
    sample).
    """
    if isinstance(image, Image.Image):
        _check_size(*image.size, max_pixels, None, index)
        return rgb_array(image, sample=index)
    if isinstance(image, np.ndarray):
        if image.dtype != np.uint8:
            raise InputError(None, f"image array must be uint8, got {image.dtype}", sample=index)
        if image.ndim == 2:
            image = np.repeat(image[..., None], 3, axis=-1)
        if image.ndim != 3 or image.shape[2] not in (3, 4):
            raise InputError(
                None, f"image array must be (H, W, 3) RGB, got shape {image.shape}", sample=index
            )
        _check_size(image.shape[1], image.shape[0], max_pixels, None, index)
        return np.ascontiguousarray(image[..., :3])
    return _read_image_file(image, max_pixels)


def _read_image_file(path: str | os.PathLike[str], max_pixels: int) -> np.ndarray:
    """Decode an image file (its first frame, upright) to ``(H, W, 3)`` uint8 RGB by the one
    reader (:func:`handuq.data.image_io.read_rgb`); the size is checked from the header
    first."""
    try:
        return read_rgb(path, check_size=lambda w, h: _check_size(w, h, max_pixels, path, None))
    except Image.DecompressionBombError:
        raise InputError(
            path, f"image of more than {MAX_DECODABLE_PIXELS} pixels, over the limit of "
            f"{max_pixels} pixels (--max-pixels)",
        ) from None  # fmt: skip


def _check_size(
    width: int, height: int, max_pixels: int, where: str | os.PathLike | None, index: int | None
) -> None:
    """Refuse an image of more than ``max_pixels``, a side under ``MIN_SIDE_PX`` or an aspect
    ratio over ``MAX_ASPECT_RATIO``."""
    size = f"{width}x{height} image"
    if width * height > max_pixels:
        problem = (
            f"{size} has {width * height} pixels, over the limit of {max_pixels} (--max-pixels)"
        )
    elif min(width, height) < MIN_SIDE_PX:
        problem = f"{size}: a side under {MIN_SIDE_PX} px"
    elif max(width, height) > MAX_ASPECT_RATIO * min(width, height):
        problem = f"{size}: an aspect ratio over {MAX_ASPECT_RATIO}:1"
    else:
        return
    raise InputError(where, problem, sample=index)


def _check_box_in_image(box: HandBox, image_rgb: np.ndarray) -> None:
    """A box must overlap the image (``[-0.5, W - 0.5] x [-0.5, H - 0.5]``) and its sides be
    at most ``MAX_BOX_PER_IMAGE_SIDE`` times the image's longer side; :class:`ValueError`."""
    height, width = image_rgb.shape[:2]
    x0, y0, x1, y1 = box.box_xyxy_px
    text = _box_text(box.box_xyxy_px)
    if x1 <= -0.5 or y1 <= -0.5 or x0 >= width - 0.5 or y0 >= height - 0.5:
        raise ValueError(f"{text} lies outside the {width}x{height} image")
    if max(x1 - x0, y1 - y0) > MAX_BOX_PER_IMAGE_SIDE * max(width, height):
        raise ValueError(
            f"{text} is over {MAX_BOX_PER_IMAGE_SIDE} times the size of the {width}x{height} image"
        )


def _image_hands(
    given: Sequence[Any] | None, image_rgb: np.ndarray, where: str | None, index: int | None
) -> list[HandBox | None]:
    """The checked hands of one image (``[None]``: the whole image); a bad one raises
    :class:`InputError` naming the image and the box's index."""
    if given is None:
        return [None]

    def checked(hand: Any) -> HandBox:
        box = hand_box(hand)
        _check_box_in_image(box, image_rgb)
        return box

    return check_each(where, "box", given, checked, sample=index)


@dataclass
class _Crop:
    image_index: int
    hand_index: int
    where: str | None  # the image file, or None for an array (then ``sample`` is its index)
    sample: int | None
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
        max_pixels: the largest image accepted (width x height), checked before decoding.
    """

    def __init__(
        self,
        model: torch.nn.Module,
        device: str | torch.device = "cpu",
        rescale_factor: float = 2.0,
        batch_size: int = 16,
        max_pixels: int = DEFAULT_MAX_PIXELS,
    ) -> None:
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.crop_size = int(model.config.crop_size)
        self.rescale_factor = float(rescale_factor)
        self.batch_size = int(batch_size)
        self.max_pixels = int(max_pixels)

    @classmethod
    def from_checkpoint(
        cls, path: str | os.PathLike[str], device: str | torch.device = "cpu", **kwargs: Any
    ) -> Predictor:
        """Load a handuq checkpoint (:func:`handuq.inference.loading.load_uncertainty_model`:
        other files, other format versions and deterministic heads raise :class:`InputError`
        naming the file)."""
        from handuq.inference.loading import load_uncertainty_model

        return cls(load_uncertainty_model(path), device=device, **kwargs)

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

        Raises:
            InputError: naming the image (a file, else its index as ``sample``) and the box or
                hand: an unreadable image or one of another size (:func:`load_image`), a bad
                box (:func:`hand_box`; one outside the image or over
                ``MAX_BOX_PER_IMAGE_SIDE`` times its size), a hand predicted behind the camera;
                :class:`NonFinitePrediction` for a NaN or infinite network output.
            ValueError: ``boxes`` or ``K`` of the wrong length, a bad ``K``
                (:func:`check_intrinsics`).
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
            rgb = load_image(image, index=index, max_pixels=self.max_pixels)
            loaded.append(rgb)
            hands = _image_hands(None if boxes is None else boxes[i], rgb, where, index)
            for k, hand in enumerate(hands):
                crop, center, size = self.crop(rgb, hand)
                hand = hand or HandBox(_whole_image_box(rgb), True)
                crops.append(_Crop(i, k, where, index, hand, center, size, crop))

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
        """One checked ``(3, 3)`` float64 matrix (:func:`check_intrinsics`; or ``None``,
        unknown) per image."""
        if K is None:
            return [None] * count
        if np.shape(K) == (3, 3):
            return [check_intrinsics(K)] * count
        per_image = list(K)
        if len(per_image) != count:
            raise ValueError(
                f"K: expected one (3, 3) matrix or one per image ({count}), got {len(per_image)}"
            )
        return [None if k is None else check_intrinsics(k) for k in per_image]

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
        f64 = {"dtype": torch.float64, "device": self.device}
        known = [intrinsics[c.image_index] is not None for c in chunk]
        K = torch.stack(
            [self._camera(images[c.image_index], intrinsics[c.image_index]) for c in chunk]
        )
        is_right = torch.tensor([c.hand.is_right for c in chunk], device=self.device)
        width = torch.tensor([images[c.image_index].shape[1] for c in chunk], **f64)
        center, K_seen = mirrored_crop_geometry(
            torch.as_tensor(np.stack([c.center_px for c in chunk]), **f64), K, width, is_right
        )
        size = torch.as_tensor([c.size_px for c in chunk], **f64)
        hands = hands_from_output(output, center, size, K_seen, is_right, full_covariance)
        joints_cam, vertices_cam, cam_t = hands.joints_m, hands.vertices_m, hands.cam_t_m
        joint_cov, uncertainty, cov = hands.joint_cov_m2, hands.uncertainty_m2, hands.cov_m2
        _check_outputs(chunk, joints_cam, vertices_cam, joint_cov, cov)
        joints_2d = project_points(joints_cam, K)
        joint_cov_2d = project_covariance(joints_cam, joint_cov, K)
        # without a known K the 3-D outputs are root-relative (the depth is only HaMeR's guess)
        shift = torch.where(
            torch.tensor(known, device=self.device)[:, None],
            torch.zeros_like(cam_t),
            -joints_cam[:, ROOT_JOINT],
        )[:, None]
        joints, vertices = joints_cam + shift, vertices_cam + shift

        predictions = []
        for i, item in enumerate(chunk):
            predictions.append(
                HandPrediction(
                    joints_m=joints[i].cpu().numpy(),
                    vertices_m=vertices[i].cpu().numpy(),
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


def _check_outputs(
    chunk: list[_Crop],
    joints_cam: torch.Tensor,
    vertices: torch.Tensor,
    joint_cov: torch.Tensor,
    cov: torch.Tensor | None,
) -> None:
    """Refuse a hand whose prediction is not finite (:class:`NonFinitePrediction`, by
    :meth:`~handuq.inference.datasets.DatasetPredictions.first_non_finite`, the check of
    ``handuq infer``) or lies behind the camera (a joint at a depth that is not positive).

    ``joints_cam (B, 21, 3)`` camera frame, ``vertices (B, 778, 3)``, ``joint_cov (B, 21, 3,
    3)``, ``cov (B, 63, 63)`` or ``None``; metres.
    """
    from handuq.inference.datasets import DatasetPredictions

    joints = joints_cam.cpu().numpy()
    no_labels = np.empty((len(chunk), 0))
    predictions = DatasetPredictions(
        joints_m=joints, vertices_m=vertices.cpu().numpy(), joint_cov_m2=joint_cov.cpu().numpy(),
        cov_m2=None if cov is None else cov.cpu().numpy(), gt_joints_m=no_labels,
        gt_vertices_m=no_labels, index=np.arange(len(chunk)), extras={},
    )  # fmt: skip
    bad = predictions.first_non_finite()
    if bad is not None:
        item, name = chunk[bad[0]], bad[1]
        raise NonFinitePrediction(
            item.where, f"hand {item.hand_index}: {name}: NaN or infinite prediction", item.sample
        )
    for item, hand_depth in zip(chunk, joints[..., 2], strict=True):
        joint = int(np.argmin(hand_depth))
        if not hand_depth[joint] > 0:
            raise InputError(
                item.where,
                f"hand {item.hand_index}: predicted behind the camera (joint {joint} at depth "
                f"{hand_depth[joint]:.3g} m); check its box and K",
                item.sample,
            )


def _whole_image_box(image_rgb: np.ndarray) -> tuple[float, float, float, float]:
    height, width = image_rgb.shape[:2]
    return (-0.5, -0.5, width - 0.5, height - 0.5)
