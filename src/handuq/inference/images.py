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

import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from PIL import Image

from handuq.data.crop import crop_affine, hamer_box, warp_affine
from handuq.data.dataset import IMAGE_MEAN, IMAGE_STD
from handuq.errors import InputError, NonFinitePrediction, check_each
from handuq.geometry import default_intrinsics, project_covariance, project_points
from handuq.inference.inputs import (
    HandBox,
    ImageInput,
    check_box_in_image,
    check_intrinsics,
    hand_box,
    load_image,
)
from handuq.inference.limits import (
    DEFAULT_MAX_PIXELS,
    MAX_DECODABLE_PIXELS,
)
from handuq.inference.outputs import HandArrays, hands_from_output, mirrored_crop_geometry
from handuq.topology import ROOT_JOINT

__all__ = [
    "DEFAULT_MAX_PIXELS",
    "MAX_DECODABLE_PIXELS",
    "HandBox",
    "HandPrediction",
    "Predictor",
    "check_intrinsics",
    "hand_box",
]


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
    For a head with a vertex Gaussian (the MANO tangent heads): ``vertex_sigma_m (778, 3)``,
    each vertex coordinate's standard deviation relative to the wrist, and with the full
    covariance its factor ``vertex_factor_m (2334, R)`` and noise ``vertex_noise_m2``
    (``Sigma = F F^T + s^2 I``), and ``vertices_2d_px (778, 2)``, the vertices' projections
    through ``K`` (for the overlay's mesh); ``None`` otherwise.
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
    vertex_sigma_m: np.ndarray | None = None
    vertex_factor_m: np.ndarray | None = None
    vertex_noise_m2: float | None = None
    vertices_2d_px: np.ndarray | None = None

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
        if self.vertex_sigma_m is not None:
            out["vertex_sigma_m"] = self.vertex_sigma_m.tolist()
            out["vertices_2d_px"] = self.vertices_2d_px.tolist()
        if self.vertex_factor_m is not None:
            out["vertex_factor_m"] = self.vertex_factor_m.tolist()
            out["vertex_noise_m2"] = self.vertex_noise_m2
        return out


def _image_hands(
    given: Sequence[Any] | None, image_rgb: np.ndarray, where: str | None, index: int | None
) -> list[HandBox | None]:
    """The checked hands of one image (``[None]``: the whole image); a bad one raises
    :class:`InputError` naming the image and the box's index."""
    if given is None:
        return [None]

    def checked(hand: Any) -> HandBox:
        box = hand_box(hand)
        check_box_in_image(box, image_rgb)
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

    @property
    def covers_vertices(self) -> bool:
        """Whether the head gives the mesh its uncertainty (``vertex_sigma_m``, the overlay's
        coloured mesh): the MANO tangent heads."""
        return self.model.uncertainty_head.readout.covers_vertices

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
        vertices_2d = None if hands.vertex_cov_m2 is None else project_points(vertices_cam, K)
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
                    **_vertex_fields(hands, i, vertices_2d),
                )
            )
        return predictions


def _vertex_fields(hands: HandArrays, i: int, vertices_2d: torch.Tensor | None) -> dict[str, Any]:
    """Hand ``i``'s vertex uncertainty for :class:`HandPrediction`, where the head has one:
    each vertex coordinate's sigma relative to the wrist, and the factor and noise with the
    full covariance."""
    if hands.vertex_cov_m2 is None:
        return {}
    variance = torch.diagonal(hands.vertex_cov_m2[i], dim1=-2, dim2=-1)
    fields: dict[str, Any] = {
        "vertex_sigma_m": variance.sqrt().cpu().numpy(),
        "vertices_2d_px": vertices_2d[i].cpu().numpy(),
    }
    if hands.vertex_factor_m is not None:
        fields["vertex_factor_m"] = hands.vertex_factor_m[i].cpu().numpy()
        fields["vertex_noise_m2"] = float(hands.vertex_noise_m2[i])
    return fields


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
