"""Crops: HaMeR's box rule, the affine, and the image warp agreeing with the point map."""

from __future__ import annotations

import numpy as np
import pytest

from handuq.data.crop import (
    apply_affine,
    box_from_points,
    crop_affine,
    expand_to_aspect_ratio,
    hamer_box,
    normalise_crop_points,
    warp_affine,
)


@pytest.mark.parametrize(
    ("size", "expected"),
    [((100, 100), (100, 400 / 3)), ((300, 100), (300, 400)), ((50, 200), (150, 200))],
)
def test_expand_to_aspect_ratio_hand_computed(size, expected):
    np.testing.assert_allclose(expand_to_aspect_ratio(np.array(size)), expected)


def test_hamer_box_hand_computed():
    center, size = hamer_box(np.array([10.0, 20.0, 50.0, 100.0]), rescale_factor=2.0)
    np.testing.assert_allclose(center, [30.0, 60.0])
    assert size == pytest.approx(160.0)  # 2 x (40, 80) -> aspect 192:256 gives (120, 160)


def test_box_from_points_uses_valid_only():
    pts = np.array([[0.0, 0.0], [10.0, 5.0], [100.0, 100.0]])
    np.testing.assert_allclose(box_from_points(pts, np.array([1, 1, 0])), [0, 0, 10, 5])


def test_affine_maps_box_to_normalised_square():
    M = crop_affine(np.array([40.0, 30.0]), 20.0, 64)
    corners = np.array([[30.0, 20.0], [50.0, 40.0], [40.0, 30.0]])
    np.testing.assert_allclose(
        normalise_crop_points(apply_affine(corners, M), 64), [[-0.5, -0.5], [0.5, 0.5], [0, 0]]
    )


def test_rotation_and_flip_of_the_affine():
    center = np.array([40.0, 30.0])
    p = np.array([[45.0, 30.0]])  # 5 px right of the centre
    rot = normalise_crop_points(apply_affine(p, crop_affine(center, 20.0, 64, rot_deg=90)), 64)
    # The box turns by +90 deg, so the content turns by -90 deg: right -> up.
    np.testing.assert_allclose(rot, [[0.0, -0.25]], atol=1e-12)
    flip = normalise_crop_points(apply_affine(p, crop_affine(center, 20.0, 64, flip_width=100)), 64)
    np.testing.assert_allclose(flip, [[-0.25, 0.0]], atol=1e-12)


def _blob(shape, point, sigma=2.0):
    yy, xx = np.mgrid[0 : shape[0], 0 : shape[1]]
    g = np.exp(-((xx - point[0]) ** 2 + (yy - point[1]) ** 2) / (2 * sigma**2))
    return np.repeat(g[..., None], 3, axis=2).astype(np.float32)


@pytest.mark.parametrize(("rot", "flip"), [(0.0, False), (25.0, False), (-40.0, True)])
def test_warped_image_and_mapped_point_agree(rot, flip):
    point = np.array([37.3, 52.6])
    image = _blob((90, 80), point)
    M = crop_affine(np.array([40.0, 45.0]), 50.0, 96, rot_deg=rot, flip_width=80 if flip else None)
    crop = warp_affine(image, M, 96)[..., 0]
    yy, xx = np.mgrid[0:96, 0:96]
    centroid = np.array([(crop * xx).sum(), (crop * yy).sum()]) / crop.sum()
    np.testing.assert_allclose(centroid, apply_affine(point[None], M)[0], atol=0.05)


def test_warp_matches_naive_bilinear_loop():
    rng = np.random.default_rng(0)
    image = rng.random((12, 15, 2)).astype(np.float32)
    M = crop_affine(np.array([7.0, 6.0]), 9.0, 10, rot_deg=17.0)
    fast = warp_affine(image, M, 10)
    inv = np.linalg.inv(np.vstack([M, [0, 0, 1]]))
    padded = np.pad(image.astype(np.float64), ((1, 1), (1, 1), (0, 0)))
    for y in range(10):
        for x in range(10):
            sx, sy, _ = inv @ [x, y, 1.0]
            x0, y0 = int(np.floor(sx)), int(np.floor(sy))
            fx, fy = sx - x0, sy - y0
            expected = np.zeros(2)
            for dy, dx, w in (
                (0, 0, (1 - fx) * (1 - fy)),
                (0, 1, fx * (1 - fy)),
                (1, 0, (1 - fx) * fy),
                (1, 1, fx * fy),
            ):
                yy, xx = y0 + dy + 1, x0 + dx + 1
                if 0 <= yy < 14 and 0 <= xx < 17:
                    expected += w * padded[yy, xx]
            np.testing.assert_allclose(fast[y, x], expected, atol=1e-5)
