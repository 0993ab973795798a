import numpy as np
import pytest

from handuq.evaluation.pose import (
    PCK_THRESHOLDS_M,
    auc,
    f_scores,
    pck_curves,
    point_errors,
    pose_metrics,
)

from .conftest import make_hands
from .reference import fscore_one, pose_reference


def test_perfect_prediction():
    gt_j, gt_v, _, _ = make_hands(6)
    m = pose_metrics(gt_j, gt_j, gt_v, gt_v)["metrics"]
    assert m["mpjpe_mm"] == 0.0
    assert m["pa_mpjpe_mm"] < 1e-5 and m["pa_mpvpe_mm"] < 1e-5
    # aligned errors are ~1e-9 m (the protocol's +1e-8), not 0: PCK is 0 at the 0 mm threshold
    # and 1 from the next one on, so the AUC is 1 - half of one of the 99 intervals
    assert m["auc_j"] == pytest.approx(1 - 0.5 / 99) and m["auc_v"] == pytest.approx(1 - 0.5 / 99)
    assert m["f_at_5mm"] == 1.0 and m["f_at_15mm"] == 1.0


def test_point_errors_are_euclidean_and_broadcast():
    rng = np.random.default_rng(2)
    pred, gt = rng.normal(size=(5, 21, 3)), rng.normal(size=(21, 3))
    np.testing.assert_array_equal(point_errors(gt, pred), np.sqrt(((pred - gt) ** 2).sum(-1)))
    assert point_errors(gt, gt).shape == (21,)
    with pytest.raises(ValueError, match="3"):
        point_errors(np.zeros((4, 2)), np.zeros((4, 2)))


def test_pck_counts_errors_equal_to_a_threshold():
    thresholds = np.array([0.0, 0.01, 0.02])
    errors = np.array([[0.0, 0.01], [0.01, 0.03]])
    np.testing.assert_array_equal(pck_curves(errors, thresholds), [[0.5, 1.0, 1.0], [0, 0.5, 0.5]])


def test_auc_by_hand():
    # one point, half the samples at 0 error, half beyond 50 mm: PCK 0.5 everywhere -> AUC 0.5
    errors = np.array([[0.0], [1.0]])
    assert auc(errors) == pytest.approx(0.5)
    # error 25 mm exactly: PCK 0 below, 1 from the threshold at or above 25 mm
    first = np.searchsorted(PCK_THRESHOLDS_M, 0.025)
    expected = np.trapezoid((np.arange(100) >= first).astype(float), PCK_THRESHOLDS_M) / 0.05
    assert auc(np.array([[0.025]])) == pytest.approx(expected, rel=1e-12)


def test_fscores_match_brute_force():
    rng = np.random.default_rng(3)
    n = 40
    gt = rng.normal(size=(n, 778, 3)) * [0.05, 0.03, 0.015]
    pred = gt + rng.normal(size=gt.shape) * 0.004
    pred[0] += 1.0  # far away: F = 0
    pred[1, :400] = gt[1, :400]  # half exact
    pred[2] = gt[2][::-1]  # same set, other order: F = 1
    fast = f_scores(gt, pred, (0.002, 0.005, 0.015))
    for i in range(n):
        for t, threshold in enumerate((0.002, 0.005, 0.015)):
            assert fast[i, t] == pytest.approx(fscore_one(gt[i], pred[i], threshold), rel=1e-12)
    assert fast[0].max() == 0.0 and fast[2].min() == 1.0


def test_pose_metrics_match_the_per_sample_loop():
    gt_j, gt_v, pred_j, pred_v = make_hands(20, seed=5)
    fast = pose_metrics(gt_j, pred_j, gt_v, pred_v)["metrics"]
    slow = pose_reference(gt_j, gt_v, pred_j, pred_v)
    for key, value in slow.items():
        assert fast[key] == pytest.approx(value, rel=1e-9), key


def test_scale_translation_error_only_when_asked():
    gt_j, gt_v, pred_j, pred_v = make_hands(4)
    assert "sc_tr_mpjpe_mm" not in pose_metrics(gt_j, pred_j)["metrics"]
    m = pose_metrics(gt_j, gt_j * 2.0, scale_translation=True)["metrics"]
    assert m["sc_tr_mpjpe_mm"] == pytest.approx(0.0, abs=1e-9)


def test_fscores_thresholds_in_any_order():
    # the search runs over ascending thresholds; the columns keep the caller's order
    rng = np.random.default_rng(8)
    gt = rng.normal(size=(6, 778, 3)) * [0.05, 0.03, 0.015]
    pred = gt + rng.normal(size=gt.shape) * 0.006
    shuffled = f_scores(gt, pred, (0.015, 0.002, 0.005))
    for i in range(len(gt)):
        for t, threshold in enumerate((0.015, 0.002, 0.005)):
            assert shuffled[i, t] == fscore_one(gt[i], pred[i], threshold)
