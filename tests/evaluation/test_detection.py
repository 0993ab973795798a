"""A hand detector's scores against known hands (``handuq.evaluation.detection``), on hand-made
truths: no renderer and no detector runtime needed."""

import math
from types import SimpleNamespace

import pytest

from handuq.evaluation.detection import box_iou_xyxy, score_detections


def _truth(box, is_right, view):
    return SimpleNamespace(joints_box_xyxy_px=box, is_right=is_right, view=view)


def _found(box, is_right):
    return SimpleNamespace(box_xyxy_px=box, is_right=is_right)


def test_box_iou_of_identical_disjoint_and_half_overlapping_boxes():
    assert box_iou_xyxy((0, 0, 10, 10), (0, 0, 10, 10)) == 1.0
    assert box_iou_xyxy((0, 0, 10, 10), (20, 20, 30, 30)) == 0.0
    assert box_iou_xyxy((0, 0, 10, 10), (5, 0, 15, 10)) == pytest.approx(50 / 150)
    assert box_iou_xyxy((0, 0, 0, 0), (0, 0, 0, 0)) == 0.0  # no area: no overlap


def test_scores_count_matches_misses_false_hands_and_sides_by_view():
    """Two scenes with hands (one palm view found with its side, one back view found with the
    other side, one missed) and one empty scene with a false hand."""
    palm, back = _truth((0, 0, 10, 10), True, "palm"), _truth((50, 50, 60, 60), False, "back")
    scenes = [
        SimpleNamespace(hands=(palm, back)),
        SimpleNamespace(hands=(_truth((0, 0, 10, 10), True, "edge"),)),
        SimpleNamespace(hands=()),
    ]
    found = [
        [_found((50, 50, 60, 60), True), _found((0, 0, 10, 10), True)],
        [],
        [_found((1, 1, 5, 5), False)],
    ]
    scores = score_detections(scenes, found)
    assert (scores.hands, scores.recall, scores.mean_iou) == (3, 2 / 3, 2 / 3)
    assert scores.false_per_empty_image == 1.0
    assert (scores.side_accuracy_palm, scores.side_accuracy_back) == (1.0, 0.0)
    assert scores.side_accuracy_all == 0.5
    assert (scores.palm_hands_matched, scores.back_hands_matched) == (1, 1)


def test_no_truth_gives_nan_scores_not_an_error():
    scores = score_detections([SimpleNamespace(hands=())], [[]])
    assert scores.hands == 0 and math.isnan(scores.recall) and math.isnan(scores.mean_iou)
    assert scores.false_per_empty_image == 0.0
