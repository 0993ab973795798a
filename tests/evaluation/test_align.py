import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from handuq.evaluation.align import (
    align,
    procrustes_align,
    root_align,
    scale_translation_align,
)

from .reference import procrustes_one


def _points(n=5, p=21, seed=0):
    return np.random.default_rng(seed).normal(size=(n, p, 3)) * 0.05


def test_perfect_prediction_is_unchanged():
    gt = _points()
    # exact up to the protocol's +1e-8 on each norm (a relative scale change of ~1e-8 / |gt|)
    np.testing.assert_allclose(procrustes_align(gt, gt), gt, atol=1e-8)


def test_known_rotation_scale_translation_is_undone():
    gt = _points()
    rot = Rotation.random(len(gt), random_state=1).as_matrix()
    pred = 2.5 * np.einsum("nij,npj->npi", rot, gt) + np.array([0.3, -0.1, 0.7])
    np.testing.assert_allclose(procrustes_align(gt, pred), gt, atol=1e-9)


def test_reflection_wins_officially_but_not_with_the_fix():
    gt = _points()
    mirrored = gt * np.array([-1.0, 1.0, 1.0])  # a pure reflection, no rotation undoes it
    np.testing.assert_allclose(procrustes_align(gt, mirrored), gt, atol=1e-9)
    fixed = procrustes_align(gt, mirrored, fix_reflection=True)
    assert np.abs(fixed - gt).max() > 1e-3
    # the proper-rotation variant agrees with the official one when no reflection is involved
    rot = Rotation.random(len(gt), random_state=2).as_matrix()
    pred = np.einsum("nij,npj->npi", rot, gt) + 0.01 * _points(seed=3)
    np.testing.assert_allclose(
        procrustes_align(gt, pred, fix_reflection=True), procrustes_align(gt, pred), atol=1e-12
    )


@pytest.mark.parametrize("points", [21, 778])
def test_batched_matches_scipy_per_sample(points):
    gt, noise = _points(8, points, 4), _points(8, points, 5)
    rot = Rotation.random(8, random_state=6).as_matrix()
    pred = 1.3 * np.einsum("nij,npj->npi", rot, gt) + 0.2 * noise
    fast = procrustes_align(gt, pred)
    for i in range(len(gt)):
        np.testing.assert_allclose(fast[i], procrustes_one(gt[i], pred[i]), rtol=1e-9, atol=1e-12)


def test_scale_translation_by_hand():
    gt = np.zeros((1, 21, 3))
    gt[0, 9] = [0.0, 0.1, 0.0]  # wrist-to-middle-MCP length 0.1
    gt[0, 0] = [1.0, 1.0, 1.0]
    gt[0, 9] += gt[0, 0]
    pred = np.zeros((1, 21, 3))
    pred[0, 9] = [0.2, 0.0, 0.0]  # length 0.2
    pred[0, 4] = [0.0, 0.0, 0.4]
    out = scale_translation_align(gt, pred)
    np.testing.assert_allclose(out[0, 0], [1, 1, 1])
    np.testing.assert_allclose(out[0, 9], [1.1, 1.0, 1.0])
    np.testing.assert_allclose(out[0, 4], [1.0, 1.0, 1.2])


def test_root_and_none():
    pred, gt = _points(seed=7), _points(seed=8)
    g, p = align(gt, pred, "root")
    assert np.all(p[:, 0] == 0) and np.all(g[:, 0] == 0)
    np.testing.assert_array_equal(root_align(pred)[:, 3], pred[:, 3] - pred[:, 0])
    g, p = align(gt, pred, "none")
    np.testing.assert_array_equal(p, pred)
    with pytest.raises(ValueError, match="alignment"):
        align(gt, pred, "similarity")
