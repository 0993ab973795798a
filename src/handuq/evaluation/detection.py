"""Scoring a hand detector against photos with known hands: box overlap, recall, false hands
and sides.

Example::

    from handuq.data.detection_scenes import detection_scenes
    from handuq.evaluation.detection import score_detections

    scenes = detection_scenes(24, seed=7)
    scores = score_detections(scenes, [detector.detect(s.image_rgb) for s in scenes])
    scores.recall, scores.mean_iou, scores.side_accuracy_back

Boxes are ``(x0, y0, x1, y1)`` in pixels. The truth is any scene with ``hands``, each with
``joints_box_xyxy_px``, ``is_right`` and ``view`` (``"palm"``, ``"back"`` or ``"edge"``), as
:class:`handuq.data.detection_scenes.DetectionScene` holds it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from handuq.geometry import box_iou

__all__ = ["DetectionScores", "box_iou_xyxy", "score_detections"]


def box_iou_xyxy(a: Sequence[float], b: Sequence[float]) -> float:
    """IoU of two boxes ``(x0, y0, x1, y1)`` (:func:`handuq.geometry.box_iou`)."""
    return float(box_iou(a, b)[0, 0])


@dataclass(frozen=True)
class DetectionScores:
    """A detector against the truth of
    :func:`handuq.data.detection_scenes.detection_scenes`.

    A true hand is matched to the unmatched found box of highest IoU with its joints' box
    (greedy, true hands in order); ``recall`` is the share matched at IoU >= 0.5 and
    ``mean_iou`` the mean best IoU over all true hands (0 for a missed one);
    ``false_per_empty_image`` the found hands per hand-free image; ``side_accuracy_palm`` the
    share of matched palm-view hands given the right side (``side_accuracy_back``: back views,
    ``side_accuracy_all``: every view).
    """

    hands: int
    recall: float
    mean_iou: float
    false_per_empty_image: float
    side_accuracy_palm: float
    side_accuracy_back: float
    side_accuracy_all: float
    palm_hands_matched: int
    back_hands_matched: int


def score_detections(
    scenes: Sequence[Any], found: Sequence[Sequence[Any]], min_iou: float = 0.5
) -> DetectionScores:
    """Score ``found`` (per scene, hands with ``box_xyxy_px`` and ``is_right``) against
    ``scenes`` (each with its true ``hands``, see the module docstring)."""
    ious, sides, empty, false = [], [], 0, 0
    by_view: dict[str, list[bool]] = {"palm": [], "back": [], "edge": []}
    for scene, hands in zip(scenes, found, strict=True):
        if not scene.hands:
            empty += 1
            false += len(hands)
        free = list(range(len(hands)))
        for truth in scene.hands:
            overlaps = [box_iou_xyxy(truth.joints_box_xyxy_px, hands[k].box_xyxy_px) for k in free]
            best = int(np.argmax(overlaps)) if overlaps else -1
            ious.append(overlaps[best] if overlaps else 0.0)
            if overlaps and overlaps[best] >= min_iou:
                correct = bool(hands[free.pop(best)].is_right) == truth.is_right
                sides.append(correct)
                by_view[truth.view].append(correct)
    matched = np.asarray(ious) >= min_iou
    return DetectionScores(
        hands=len(ious),
        recall=float(matched.mean()) if ious else float("nan"),
        mean_iou=float(np.mean(ious)) if ious else float("nan"),
        false_per_empty_image=false / empty if empty else float("nan"),
        side_accuracy_palm=_share(by_view["palm"]),
        side_accuracy_back=_share(by_view["back"]),
        side_accuracy_all=_share(sides),
        palm_hands_matched=len(by_view["palm"]),
        back_hands_matched=len(by_view["back"]),
    )


def _share(flags: list[bool]) -> float:
    return float(np.mean(flags)) if flags else float("nan")
