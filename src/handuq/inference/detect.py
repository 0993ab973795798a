"""Find every hand in a photo, with its side: MediaPipe's hand models, our own pipeline.

Example::

    from handuq.inference.detect import HandDetector

    detector = HandDetector(max_hands=4)
    for hand in detector.detect(image_rgb):  # (H, W, 3) uint8
        hand.box_xyxy_px, hand.is_right, hand.score

Pipeline (MediaPipe 0.10.14's ``HandLandmarkTrackingCpu`` for still images, model complexity
1, re-implemented in numpy; the two ``.tflite`` models ship in ``handuq/weights/detect/``
with their Apache-2.0 licence and a manifest each (``NAME.json``: sha256, size, source; checked
by :func:`handuq.weights.checked_file` before the runtime reads the file), and run through
``ai-edge-litert``, ``pip install handuq[detect]``):

1. Palms: the image letterboxed to 192 x 192 (zero border, RGB in [0, 1]) through
   ``palm_detection_full.tflite``, its 2016 anchors decoded and merged by weighted NMS
   (:mod:`.palm_anchors`); the best ``max_hands`` palms scoring at least ``min_score``.
2. Hand regions: each palm's box turned so that the wrist -> middle-finger-base keypoints point
   up (rotation ``90 deg - atan2(-(y2 - y0), x2 - x0)``), moved by half its height towards the
   fingers and made a square of 2.6 times its longer side; regions overlapping an earlier one
   by an IoU over 0.5 replace it (MediaPipe's ``AssociationNormRectCalculator``).
3. Landmarks: each region, rotated upright, resampled to 224 x 224 through
   ``hand_landmark_full.tflite``: 21 landmarks, a hand presence score (kept from 0.5) and the
   handedness.
4. The hand: ``box_xyxy_px`` is the tight box of the 21 landmarks in the image (a keypoint
   box: ``handuq predict`` expands it by ``--rescale-factor``, 2.0 as HaMeR does for keypoint
   boxes, so the crop holds the whole hand). MediaPipe's handedness assumes a mirrored selfie
   image: its "Left" is the right hand of an unmirrored photo, so ``is_right`` is its "Left".

Pixel convention: pixel centres at integer coordinates (``handuq.data.crop``).
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from handuq.data.crop import warp_affine
from handuq.errors import HandUQError
from handuq.geometry import box_iou
from handuq.inference.limits import DEFAULT_MAX_HANDS
from handuq.inference.palm_anchors import (
    INPUT_PX,
    decode_palms,
    palm_anchors,
    weighted_nms,
)
from handuq.topology import NUM_JOINTS

__all__ = [
    "DetectedHand",
    "HandDetector",
    "MODEL_NAMES",
    "detector_dir",
]

LANDMARK_PX = 224
ROI_SCALE = 2.6
ROI_SHIFT_Y = -0.5  # times the palm box's height, along the hand's up direction
ROI_ASSOCIATION_IOU = 0.5
WRIST_KEYPOINT, MIDDLE_BASE_KEYPOINT = 0, 2
PALM_MODEL, LANDMARK_MODEL = "palm_detection_full", "hand_landmark_full"
MODEL_NAMES = (PALM_MODEL, LANDMARK_MODEL)  # each is NAME.tflite and its manifest NAME.json
_INSTALL_HINT = "hand detection needs ai-edge-litert: pip install 'handuq[detect]'"


def detector_dir() -> Path:
    """The folder of the shipped detector models and their manifests."""
    from handuq.weights import SHIPPED_DIR

    return SHIPPED_DIR / "detect"


@dataclass(frozen=True)
class DetectedHand:
    """One hand found in an image.

    ``box_xyxy_px (4,)``: the tight box of its landmarks, full-image pixels. ``is_right``: its
    side in the (unmirrored) photo; ``side_score``: the probability of that side. ``score``:
    the palm detector's score; ``presence``: the landmark model's hand presence score.
    ``landmarks_px (21, 2)``: MediaPipe's 21 landmarks (the OpenPose order handuq uses).
    """

    box_xyxy_px: tuple[float, float, float, float]
    is_right: bool
    score: float
    side_score: float
    presence: float
    landmarks_px: np.ndarray


@dataclass(frozen=True)
class _Region:
    """A rotated square: ``centre_px (2,)`` and ``size_px`` in continuous pixels (the image
    spans ``[0, W] x [0, H]``), ``rotation_rad`` (image y down, clockwise positive)."""

    centre_px: np.ndarray
    size_px: float
    rotation_rad: float
    score: float

    def to_image(self, crop_px: np.ndarray, crop_size: int) -> np.ndarray:
        """``(N, 2)`` crop coordinates (continuous, ``[0, crop_size]``) to image ones."""
        c, s = math.cos(self.rotation_rad), math.sin(self.rotation_rad)
        offset = (crop_px / crop_size - 0.5) * self.size_px
        return self.centre_px + offset @ np.array([[c, s], [-s, c]])

    def box(self) -> np.ndarray:
        half = self.size_px / 2.0
        return np.concatenate([self.centre_px - half, self.centre_px + half])


def _normalise_radians(angle: float) -> float:
    return angle - 2.0 * math.pi * math.floor((angle + math.pi) / (2.0 * math.pi))


def _crop_matrix(region: _Region, crop_size: int) -> np.ndarray:
    """The ``(2, 3)`` map from image pixel centres to crop pixel centres of ``region``."""
    c, s = math.cos(region.rotation_rad), math.sin(region.rotation_rad)
    linear = (crop_size / region.size_px) * np.array([[c, s], [-s, c]])
    offset = crop_size / 2.0 - linear @ region.centre_px
    # continuous coordinates are pixel-centre coordinates + 0.5
    return np.hstack([linear, (offset + linear @ [0.5, 0.5] - 0.5)[:, None]])


def _letterbox(width: int, height: int) -> tuple[float, np.ndarray]:
    """``(scale, pad_px (2,))``: image continuous pixels ``p`` land at ``p * scale + pad``
    in the palm model's square input."""
    scale = INPUT_PX / max(width, height)
    return scale, (INPUT_PX - scale * np.array([width, height])) / 2.0


def _load_interpreter(name: str, num_threads: int) -> Any:
    """The runtime of shipped model ``name``, its file checked against its manifest."""
    try:
        from ai_edge_litert.interpreter import Interpreter
    except ImportError:
        raise HandUQError(_INSTALL_HINT) from None
    from handuq.weights import checked_file

    path = checked_file(detector_dir() / f"{name}.json")
    with _quiet_stderr():  # the runtime prints an "INFO: Created ... delegate" line
        interpreter = Interpreter(model_path=os.fspath(path), num_threads=num_threads)
        interpreter.allocate_tensors()
    return interpreter


@contextlib.contextmanager
def _quiet_stderr() -> Iterator[None]:
    """File descriptor 2 sent to ``os.devnull`` (the runtime's C++ logging bypasses
    ``sys.stderr``), restored after."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
            yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


class _Model:
    """A ``.tflite`` model with one float input: ``run(x (1, S, S, 3)) -> {name: array}``."""

    def __init__(self, name: str, num_threads: int) -> None:
        self.interpreter = _load_interpreter(name, num_threads)
        [self.input] = self.interpreter.get_input_details()
        self.outputs = {d["name"]: d["index"] for d in self.interpreter.get_output_details()}

    def run(self, x: np.ndarray) -> dict[str, np.ndarray]:
        self.interpreter.set_tensor(self.input["index"], x)
        self.interpreter.invoke()
        return {name: self.interpreter.get_tensor(i) for name, i in self.outputs.items()}


class HandDetector:
    """Every hand of an image, with its side (see the module docstring).

    Args:
        max_hands: the most hands reported per image.
        min_score: the palm detector's score threshold (MediaPipe's
            ``min_detection_confidence``).
        min_presence: the landmark model's hand presence threshold.
        num_threads: CPU threads of the runtime.
    """

    def __init__(
        self,
        max_hands: int = DEFAULT_MAX_HANDS,
        min_score: float = 0.5,
        min_presence: float = 0.5,
        num_threads: int = 2,
    ) -> None:
        if max_hands < 1:
            raise ValueError(f"max_hands must be at least 1, got {max_hands}")
        self.max_hands = int(max_hands)
        self.min_score = float(min_score)
        self.min_presence = float(min_presence)
        self._palm = _Model(PALM_MODEL, num_threads)
        self._landmark = _Model(LANDMARK_MODEL, num_threads)
        self._anchors = palm_anchors()

    def detect(self, image_rgb: np.ndarray) -> list[DetectedHand]:
        """The hands of ``image_rgb (H, W, 3)`` uint8, in the palm detector's order (best
        first, after regions replaced by overlapping later ones)."""
        hands = []
        for region in self._regions(image_rgb):
            crop = warp_affine(image_rgb, _crop_matrix(region, LANDMARK_PX), LANDMARK_PX) / 255.0
            out = self._landmark.run(crop[None].astype(np.float32))
            presence = float(out["Identity_1"].reshape(()))
            if presence < self.min_presence:
                continue
            landmarks = out["Identity"].reshape(NUM_JOINTS, 3)[:, :2].astype(np.float64)
            points = region.to_image(landmarks, LANDMARK_PX) - 0.5
            mediapipe_left = float(out["Identity_2"].reshape(()))  # P(MediaPipe says "Left")
            is_right = mediapipe_left >= 0.5
            x0, y0 = points.min(0)
            x1, y1 = points.max(0)
            hands.append(
                DetectedHand(
                    box_xyxy_px=(float(x0), float(y0), float(x1), float(y1)),
                    is_right=is_right,
                    score=region.score,
                    side_score=mediapipe_left if is_right else 1.0 - mediapipe_left,
                    presence=presence,
                    landmarks_px=points,
                )
            )
        return hands

    def _regions(self, image_rgb: np.ndarray) -> list[_Region]:
        """The hand regions of MediaPipe's palm stage (steps 1 and 2)."""
        height, width = image_rgb.shape[:2]
        scale, pad = _letterbox(width, height)
        M = np.hstack([np.eye(2) * scale, (pad + 0.5 * scale - 0.5)[:, None]])
        tensor = warp_affine(image_rgb, M, INPUT_PX) / 255.0
        out = self._palm.run(tensor[None].astype(np.float32))
        boxes, keypoints, scores = decode_palms(
            out["Identity"][0], out["Identity_1"][0, :, 0], self._anchors, self.min_score
        )
        regions: list[_Region] = []
        for palm in weighted_nms(boxes, keypoints, scores)[: self.max_hands]:
            box = (palm.box * INPUT_PX - np.tile(pad, 2)) / scale
            points = (palm.keypoints * INPUT_PX - pad) / scale
            (x0, y0), (x1, y1) = points[WRIST_KEYPOINT], points[MIDDLE_BASE_KEYPOINT]
            rotation = _normalise_radians(math.pi / 2.0 - math.atan2(-(y1 - y0), x1 - x0))
            size_wh = box[2:] - box[:2]
            c, s = math.cos(rotation), math.sin(rotation)
            shift = np.array([[c, -s], [s, c]]) @ np.array([0.0, ROI_SHIFT_Y * size_wh[1]])
            region = _Region((box[:2] + box[2:]) / 2.0 + shift, ROI_SCALE * float(size_wh.max()),
                             rotation, palm.score)  # fmt: skip
            regions = [
                r for r in regions if box_iou(r.box(), region.box())[0, 0] <= ROI_ASSOCIATION_IOU
            ]
            regions.append(region)
        return regions
