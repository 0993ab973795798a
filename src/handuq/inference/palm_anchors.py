"""MediaPipe's palm detector as plain numpy: its SSD anchors, box decoding and weighted NMS.

The numbers are those of MediaPipe's ``palm_detection_cpu.pbtxt`` (0.10.14, the full model):
``SsdAnchorsCalculator`` (4 layers, strides 8, 16, 16, 16, one aspect ratio, fixed anchor size,
input 192 x 192: 2 anchors per cell, 24 x 24 + 12 x 12 x 3 cells, 2016 anchors),
``TensorsToDetectionsCalculator`` (18 numbers per anchor: box centre and size, then 7 keypoints,
x before y, in 192-px units; sigmoid scores clipped at +-100) and
``NonMaxSuppressionCalculator`` (weighted, IoU 0.3).

Convention: coordinates are normalised to the model's square input, ``[0, 1]``, ``x`` right,
``y`` down.
"""

from __future__ import annotations

import numpy as np

from handuq.geometry import box_iou

__all__ = [
    "INPUT_PX",
    "MIN_SUPPRESSION_IOU",
    "PalmDetection",
    "decode_palms",
    "palm_anchors",
    "weighted_nms",
]

INPUT_PX = 192
STRIDES = (8, 16, 16, 16)
ANCHORS_PER_LAYER = 2  # aspect ratio 1 plus the interpolated scale, both of size 1
NUM_KEYPOINTS = 7
SCORE_CLIP = 100.0
MIN_SUPPRESSION_IOU = 0.3


def palm_anchors() -> np.ndarray:
    """``(2016, 2)`` anchor centres ``(x, y)``, in the model's output order: layers of one
    stride together, then rows, columns and the anchors of a cell."""
    centres = []
    layer = 0
    while layer < len(STRIDES):
        stride = STRIDES[layer]
        same = sum(1 for s in STRIDES[layer:] if s == stride)
        cells = int(np.ceil(INPUT_PX / stride))
        y, x = np.meshgrid(np.arange(cells), np.arange(cells), indexing="ij")
        grid = np.stack([(x + 0.5) / cells, (y + 0.5) / cells], axis=-1).reshape(-1, 1, 2)
        centres.append(np.repeat(grid, same * ANCHORS_PER_LAYER, axis=1).reshape(-1, 2))
        layer += same
    return np.concatenate(centres)


class PalmDetection:
    """One palm: ``box (4,)`` = x0, y0, x1, y1 and ``keypoints (7, 2)`` (0 the wrist centre, 2
    the middle finger's base), normalised; ``score`` in (0, 1)."""

    __slots__ = ("box", "keypoints", "score")

    def __init__(self, box: np.ndarray, keypoints: np.ndarray, score: float) -> None:
        self.box, self.keypoints, self.score = box, keypoints, float(score)


def decode_palms(
    raw_boxes: np.ndarray, raw_scores: np.ndarray, anchors: np.ndarray, min_score: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The anchors scoring at least ``min_score``: ``boxes (N, 4)`` x0, y0, x1, y1,
    ``keypoints (N, 7, 2)`` and ``scores (N,)``, from the model's ``raw_boxes (2016, 18)``
    and ``raw_scores (2016,)`` (logits)."""
    scores = 1.0 / (1.0 + np.exp(-np.clip(raw_scores, -SCORE_CLIP, SCORE_CLIP)))
    keep = scores >= min_score
    raw, anchor = raw_boxes[keep].astype(np.float64) / INPUT_PX, anchors[keep]
    centre, half = raw[:, :2] + anchor, raw[:, 2:4] / 2.0
    boxes = np.concatenate([centre - half, centre + half], axis=1)
    keypoints = raw[:, 4:].reshape(-1, NUM_KEYPOINTS, 2) + anchor[:, None]
    return boxes, keypoints, scores[keep]


def weighted_nms(
    boxes: np.ndarray,
    keypoints: np.ndarray,
    scores: np.ndarray,
    min_suppression_iou: float = MIN_SUPPRESSION_IOU,
) -> list[PalmDetection]:
    """MediaPipe's weighted non-maximum suppression: the best remaining palm and those
    overlapping it by more than ``min_suppression_iou`` become one palm, their boxes and
    keypoints averaged with their scores as weights, the best score kept; best first."""
    order = np.argsort(-scores, kind="stable")
    boxes, keypoints, scores = boxes[order], keypoints[order], scores[order]
    remaining = np.arange(len(scores))
    palms = []
    while remaining.size:
        overlap = box_iou(boxes[remaining[0]], boxes[remaining])[0] > min_suppression_iou
        overlap[0] = True
        group, remaining = remaining[overlap], remaining[~overlap]
        weights = scores[group] / scores[group].sum()
        palms.append(
            PalmDetection(
                weights @ boxes[group],
                np.einsum("n,nkc->kc", weights, keypoints[group]),
                scores[group[0]],
            )
        )
    return palms
