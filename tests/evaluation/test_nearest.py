import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from handuq.evaluation.nearest import coverage_masks, squared_bound


def _kdtree_masks(pred, gt, radii):
    """The reference: exact nearest distances from scipy's k-d tree, one sample at a time."""
    to_gt = np.stack([cKDTree(g).query(p)[0] for p, g in zip(pred, gt, strict=True)])
    to_pred = np.stack([cKDTree(p).query(g)[0] for p, g in zip(pred, gt, strict=True)])
    return np.stack([to_gt < r for r in radii]), np.stack([to_pred < r for r in radii])


def _assert_matches_kdtree(pred, gt, radii):
    gt_found, pred_found = coverage_masks(gt, pred, radii)
    ref_pred, ref_gt = _kdtree_masks(pred, gt, radii)
    np.testing.assert_array_equal(pred_found, ref_pred)
    np.testing.assert_array_equal(gt_found, ref_gt)


def test_random_clouds_match_the_kdtree():
    rng = np.random.default_rng(0)
    gt = rng.normal(size=(30, 400, 3)) * [0.05, 0.03, 0.015] + rng.normal(size=(30, 1, 3))
    pred = gt + rng.normal(size=gt.shape) * 0.006
    pred[0] += 1.0  # nothing covered
    pred[1] = gt[1][::-1]  # the same set in another order: everything covered
    pred[2, :200] = gt[2, :200]
    _assert_matches_kdtree(pred, gt, (0.002, 0.005, 0.015, 0.05))


def test_points_exactly_at_the_radius_are_not_covered():
    # multiples of 2^-10 and a radius of 2^-6: differences, squares and sums are all exact, so
    # many distances are exactly the radius and only the strict < separates them
    rng = np.random.default_rng(1)
    gt = rng.integers(-64, 64, size=(12, 300, 3)) / 1024.0
    shift = np.zeros((12, 300, 3))
    shift[np.arange(12)[:, None], np.arange(300)[None, :], rng.integers(0, 3, (12, 300))] = 1 / 64
    pred = gt + shift * rng.choice([-1.0, 1.0], size=(12, 300, 1))
    radius = 1 / 64
    ref_pred, _ = _kdtree_masks(pred, gt, (radius,))
    assert not ref_pred.all()  # exact-radius pairs exist and are not covered
    _assert_matches_kdtree(pred, gt, (radius, 2 * radius, 3 / 64))


def test_distances_rounding_across_the_radius_match_the_kdtree():
    # pairs offset by the radius itself along a random direction: computed distances fall on
    # both sides of it by an ulp or so
    rng = np.random.default_rng(2)
    gt = rng.normal(size=(10, 500, 3)) * 0.2 + 0.6
    direction = rng.normal(size=gt.shape)
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    pred = gt + direction * 0.005
    _, ref_gt = _kdtree_masks(pred, gt, (0.005,))
    assert 0 < ref_gt.sum() < ref_gt.size
    _assert_matches_kdtree(pred, gt, (0.005,))


def test_extreme_extents_and_radii():
    rng = np.random.default_rng(3)
    wide = rng.uniform(-50.0, 50.0, size=(3, 600, 3))  # the grid caps its cells per axis
    flat = rng.normal(size=(3, 600, 3)) * [0.05, 0.05, 0.0]  # a zero-extent axis
    offset = rng.normal(size=(3, 600, 3)) * 0.03 + 1e4  # far from the origin
    for gt in (wide, flat, offset):
        pred = gt + rng.normal(size=gt.shape) * 0.01
        _assert_matches_kdtree(pred, gt, (1e-4, 0.01, 1e3))


def test_squared_bound_is_the_sqrt_decision():
    rng = np.random.default_rng(4)
    for radius in (0.005, 0.015, 1 / 64, 1e-7, 3.0):
        bound = squared_bound(radius)
        assert math.sqrt(bound) >= radius > math.sqrt(np.nextafter(bound, 0.0))
        d2 = radius * radius * (1 + rng.uniform(-1e-14, 1e-14, 2000))
        np.testing.assert_array_equal(np.sqrt(d2) < radius, d2 < bound)


def test_bad_inputs_name_the_problem():
    points = np.zeros((2, 5, 3))
    with pytest.raises(ValueError, match="N, V, 3"):
        coverage_masks(np.zeros((2, 4, 3)), points, (0.01,))
    with pytest.raises(ValueError, match="ascending"):
        coverage_masks(points, points, (0.02, 0.01))
    with pytest.raises(ValueError, match="finite"):
        coverage_masks(np.full((2, 5, 3), np.nan), points, (0.01,))


def test_queries_beside_the_grid_match_the_kdtree():
    # queries within the rows of the other set's grid but beside all of its columns: a set
    # collapsed to one point (an all-zero prediction after Procrustes) and hands moved along
    # their widest axis, a little or by 1e6 m
    rng = np.random.default_rng(5)
    gt = rng.uniform(size=(4, 778, 3)) * [0.2, 0.1, 0.03]
    collapsed = np.zeros_like(gt) + gt.mean(axis=1, keepdims=True)
    for pred, target in (
        (collapsed, gt),
        (gt, collapsed),
        (gt + [0.03, 0.0, 0.0], gt),
        (gt + [1e6, 0.0, 0.0], gt),
    ):
        _assert_matches_kdtree(pred, target, (0.005, 0.015))
