"""Camera geometry against independent references: per-point loops, explicit matrices,
hand-computed cases and HaMeR's formulas, in float64."""

import math

import numpy as np
import pytest
import torch
from scipy import stats

from handuq.geometry import (
    HAMER_FOCAL_PX,
    HAMER_IMAGE_SIZE_PX,
    cam_crop_to_full,
    chi2_2dof_quantile,
    covariance_to_ellipse,
    crop_translation,
    default_intrinsics,
    flip_covariance,
    flip_factor,
    focal_length_px,
    handuq_to_ho3d_covariance,
    handuq_to_ho3d_points,
    ho3d_to_handuq_covariance,
    ho3d_to_handuq_points,
    mirror_covariance_x,
    mirror_factor_x,
    mirror_points_x,
    project_covariance,
    project_points,
    projection_jacobian,
)
from handuq.topology import JOINT_NAMES

K_SKEW = np.array([[820.0, 3.5, 310.0], [0.0, 790.0, 250.0], [0.0, 0.0, 1.0]])
K_PLAIN = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])


def _naive_project(point, K):
    """Per-point loop: homogeneous pixel, divide by its third coordinate."""
    u, v, w = K @ point
    return np.array([u / w, v / w])


def _random_points(rng, n):
    xy = rng.uniform(-0.15, 0.15, size=(n, 2))
    z = rng.uniform(0.3, 0.9, size=(n, 1))
    return np.concatenate([xy, z], axis=1)


def _random_spd(rng, n, scale):
    a = rng.normal(size=(n, 3, 3)) * scale
    return a @ a.transpose(0, 2, 1) + 1e-3 * scale**2 * np.eye(3)


@pytest.mark.parametrize("K", [K_SKEW, K_PLAIN])
def test_project_points_matches_per_point_loop(K):
    rng = np.random.default_rng(0)
    points = _random_points(rng, 21)
    expected = np.stack([_naive_project(p, K) for p in points])
    got = project_points(torch.from_numpy(points), torch.from_numpy(K)).numpy()
    np.testing.assert_allclose(got, expected, rtol=1e-12)


def test_project_points_takes_arrays_and_returns_float64_arrays():
    rng = np.random.default_rng(9)
    points = _random_points(rng, 21).reshape(3, 7, 3)
    expected = np.stack([_naive_project(p, K_SKEW) for p in points.reshape(-1, 3)])
    single = points.astype(np.float32)
    got = project_points(single, K_SKEW)  # computed in float64
    assert isinstance(got, np.ndarray) and got.dtype == np.float64 and got.shape == (3, 7, 2)
    expected_single = np.stack([_naive_project(p, K_SKEW) for p in single.reshape(-1, 3)])
    np.testing.assert_allclose(got.reshape(-1, 2), expected_single, rtol=1e-12)
    np.testing.assert_allclose(project_points(points, K_SKEW).reshape(-1, 2), expected, rtol=1e-12)
    with pytest.raises(ValueError, match="K must have shape"):
        project_points(points, np.eye(2))


@pytest.mark.parametrize("K", [K_SKEW, K_PLAIN])
def test_jacobian_matches_autograd(K):
    rng = np.random.default_rng(1)
    points = torch.from_numpy(_random_points(rng, 21))
    K_t = torch.from_numpy(K)
    got = projection_jacobian(points, K_t)
    for i, point in enumerate(points):
        auto = torch.autograd.functional.jacobian(lambda x: project_points(x[None], K_t)[0], point)
        torch.testing.assert_close(got[i], auto, rtol=1e-12, atol=1e-9)


def test_jacobian_closed_form_without_skew():
    X, Y, Z = 0.05, -0.02, 0.6
    fx, fy = K_PLAIN[0, 0], K_PLAIN[1, 1]
    expected = np.array([[fx / Z, 0.0, -fx * X / Z**2], [0.0, fy / Z, -fy * Y / Z**2]])
    got = projection_jacobian(
        torch.tensor([[X, Y, Z]], dtype=torch.float64), torch.from_numpy(K_PLAIN)
    )
    np.testing.assert_allclose(got[0].numpy(), expected, rtol=1e-12)


def _monte_carlo_cov_2d(mean, cov, K, n, rng):
    samples = rng.multivariate_normal(mean, cov, size=n)
    pixels = samples @ K.T
    pixels = pixels[:, :2] / pixels[:, 2:3]
    return np.cov(pixels, rowvar=False)


@pytest.mark.parametrize("K", [K_SKEW, K_PLAIN])
def test_2d_covariance_is_the_linearised_projection_of_monte_carlo_samples(K):
    """Samples of a small 3-D Gaussian pushed through the camera have covariance J S J^T."""
    rng = np.random.default_rng(2)
    # Off-axis joint with an elongated covariance that has a large depth component, so the
    # z column of J matters: a model that ignored it (weak perspective) would fail below.
    mean = np.array([0.12, -0.09, 0.45])
    rotation = stats.special_ortho_group.rvs(3, random_state=3)
    cov = rotation @ np.diag([6e-6, 1.5e-6, 0.3e-6]) @ rotation.T + np.diag([0, 0, 8e-6])
    predicted = project_covariance(
        torch.from_numpy(mean[None]), torch.from_numpy(cov[None]), torch.from_numpy(K)
    )[0].numpy()
    empirical = _monte_carlo_cov_2d(mean, cov, K, 400_000, rng)
    # Relative error of the entries, measured against the largest variance.
    scale = np.abs(predicted).max()
    assert np.abs(empirical - predicted).max() / scale < 0.01
    # The test is sensitive: dropping the depth column of J is far off.
    jacobian = projection_jacobian(torch.from_numpy(mean[None]), torch.from_numpy(K))[0].numpy()
    jacobian_no_depth = jacobian.copy()
    jacobian_no_depth[:, 2] = 0.0
    weak = jacobian_no_depth @ cov @ jacobian_no_depth.T
    assert np.abs(empirical - weak).max() / scale > 0.05


def test_project_covariance_batched_matches_per_joint_loop():
    rng = np.random.default_rng(4)
    points = _random_points(rng, 2 * 21).reshape(2, 21, 3)
    cov = _random_spd(rng, 2 * 21, 0.004).reshape(2, 21, 3, 3)
    K = np.stack([K_PLAIN, K_SKEW])
    got = project_covariance(
        torch.from_numpy(points), torch.from_numpy(cov), torch.from_numpy(K)
    ).numpy()
    for b in range(2):
        for j in range(21):
            w = K[b, 2] @ points[b, j]
            u, v = _naive_project(points[b, j], K[b])
            J = (K[b, :2] - np.array([[u], [v]]) * K[b, 2][None]) / w
            np.testing.assert_allclose(got[b, j], J @ cov[b, j] @ J.T, rtol=1e-10)


def test_project_covariance_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="cov_m2 must have shape"):
        project_covariance(torch.zeros(21, 3), torch.zeros(20, 3, 3), torch.eye(3))


@pytest.mark.parametrize("confidence", [0.3935, 0.5, 0.9, 0.95, 0.99])
def test_chi2_quantile_matches_scipy(confidence):
    assert chi2_2dof_quantile(confidence) == pytest.approx(stats.chi2.ppf(confidence, 2), rel=1e-12)


def test_chi2_quantile_rejects_bad_confidence():
    with pytest.raises(ValueError, match="confidence"):
        chi2_2dof_quantile(1.0)


def test_ellipse_matches_eigendecomposition():
    rng = np.random.default_rng(5)
    a = rng.normal(size=(50, 2, 2))
    cov = a @ a.transpose(0, 2, 1)
    semi_axes, angle = covariance_to_ellipse(torch.from_numpy(cov), confidence=0.9)
    q = stats.chi2.ppf(0.9, 2)
    for i in range(50):
        values, vectors = np.linalg.eigh(cov[i])
        np.testing.assert_allclose(semi_axes[i].numpy(), np.sqrt(q * values[::-1]), rtol=1e-9)
        major = np.array([math.cos(angle[i]), math.sin(angle[i])])
        # The major axis is the eigenvector of the largest eigenvalue (up to sign).
        assert abs(abs(major @ vectors[:, 1]) - 1.0) < 1e-9


def test_ellipse_hand_computed_axis_aligned():
    semi_axes, angle = covariance_to_ellipse(torch.tensor([[4.0, 0.0], [0.0, 9.0]]), 0.95)
    k = math.sqrt(-2 * math.log(0.05))
    torch.testing.assert_close(semi_axes, torch.tensor([3 * k, 2 * k]))
    assert abs(abs(float(angle)) - math.pi / 2) < 1e-6


def test_ellipse_coverage_of_samples():
    """The fraction of 2-D Gaussian samples inside the ellipse equals the confidence."""
    rng = np.random.default_rng(6)
    cov = np.array([[30.0, 12.0], [12.0, 9.0]])
    samples = rng.multivariate_normal([0, 0], cov, size=200_000)
    semi_axes, angle = covariance_to_ellipse(torch.from_numpy(cov), confidence=0.8)
    c, s = math.cos(angle), math.sin(angle)
    along = samples @ np.array([c, s])
    across = samples @ np.array([-s, c])
    inside = (along / float(semi_axes[0])) ** 2 + (across / float(semi_axes[1])) ** 2 <= 1
    assert inside.mean() == pytest.approx(0.8, abs=0.005)


def test_default_intrinsics_hand_computed():
    K = default_intrinsics(torch.tensor([640.0, 480.0]))
    focal = HAMER_FOCAL_PX / HAMER_IMAGE_SIZE_PX * 640
    expected = torch.tensor([[focal, 0, 319.5], [0, focal, 239.5], [0, 0, 1.0]])
    torch.testing.assert_close(K, expected)


def _hamer_cam_crop_to_full(cam_bbox, box_center, box_size, img_size, focal_length):
    """HaMeR's formula, written out for one sample (principal point at the image centre)."""
    s, tx, ty = cam_bbox
    bs = box_size * s + 1e-9
    return np.array(
        [
            2 * (box_center[0] - img_size[0] / 2) / bs + tx,
            2 * (box_center[1] - img_size[1] / 2) / bs + ty,
            2 * focal_length / bs,
        ]
    )


def test_cam_crop_to_full_matches_hamer_for_its_camera():
    rng = np.random.default_rng(7)
    image_size = np.array([640.0, 480.0])
    focal = HAMER_FOCAL_PX / HAMER_IMAGE_SIZE_PX * image_size.max()
    # HaMeR's demo camera: principal point at (w / 2, h / 2).
    K = torch.tensor([[focal, 0, 320.0], [0, focal, 240.0], [0, 0, 1]], dtype=torch.float64)
    for _ in range(10):
        cam = np.array([rng.uniform(0.5, 1.5), *rng.uniform(-0.05, 0.05, 2)])
        center = rng.uniform(50, 400, 2)
        size = rng.uniform(40, 300)
        got = cam_crop_to_full(
            torch.from_numpy(cam),
            torch.from_numpy(center),
            torch.tensor(size, dtype=torch.float64),
            K,
        ).numpy()
        expected = _hamer_cam_crop_to_full(cam, center, size, image_size, float(K[0, 0]))
        np.testing.assert_allclose(got, expected, rtol=1e-12)


@pytest.mark.parametrize(
    "K", [K_PLAIN, np.array([[700.0, 0, 300.0], [0, 650.0, 260.0], [0, 0, 1]])]
)
def test_cam_crop_to_full_puts_the_origin_where_the_crop_camera_does(K):
    """The model-frame origin projects to the same full-image pixel through either camera."""
    focal_crop = HAMER_FOCAL_PX / HAMER_IMAGE_SIZE_PX  # in crop widths
    cam = np.array([0.8, 0.03, -0.02])
    center, size = np.array([400.0, 180.0]), 150.0
    t_full = cam_crop_to_full(
        torch.from_numpy(cam), torch.from_numpy(center), torch.tensor(size, dtype=torch.float64),
        torch.from_numpy(K),
    ).numpy()  # fmt: skip
    t_crop = np.array([cam[1], cam[2], 2 * focal_crop / cam[0]])
    crop_xy = focal_crop * t_crop[:2] / t_crop[2]  # in crop widths from the crop centre
    np.testing.assert_allclose(_naive_project(t_full, K), center + size * crop_xy, rtol=1e-12)


def test_whole_image_crop_projects_exactly_like_the_crop_camera():
    """With the crop = the square of side max(w, h) and HaMeR's camera, both projections agree."""
    focal_crop = HAMER_FOCAL_PX / HAMER_IMAGE_SIZE_PX
    image_size = np.array([300.0, 200.0])
    K = default_intrinsics(torch.from_numpy(image_size)).numpy()
    center, size = (image_size - 1) / 2, image_size.max()
    cam = np.array([1.1, 0.01, 0.02])
    t_crop = np.array([cam[1], cam[2], 2 * focal_crop / cam[0]])
    t_full = cam_crop_to_full(
        torch.from_numpy(cam), torch.from_numpy(center), torch.tensor(size, dtype=torch.float64),
        torch.from_numpy(K),
    ).numpy()  # fmt: skip
    rng = np.random.default_rng(8)
    for point in rng.uniform(-0.08, 0.08, size=(21, 3)):
        crop = focal_crop * (point + t_crop)[:2] / (point + t_crop)[2]
        np.testing.assert_allclose(
            _naive_project(point + t_full, K), center + size * crop, rtol=1e-9
        )


def test_focal_length_and_crop_translation_hand_computed():
    assert focal_length_px(256) == 5000.0
    assert focal_length_px(128) == 2500.0
    assert focal_length_px(300, focal_px=1000.0, crop_size_px=100) == 3000.0
    cam = torch.tensor([[0.8, 0.03, -0.02], [1.25, -0.01, 0.04]], dtype=torch.float64)
    got = crop_translation(cam, 5000.0, 256)
    expected = torch.tensor(
        [[0.03, -0.02, 10000.0 / (204.8 + 1e-9)], [-0.01, 0.04, 10000.0 / (320.0 + 1e-9)]],
        dtype=torch.float64,
    )
    torch.testing.assert_close(got, expected, rtol=1e-15, atol=0)
    with pytest.raises(ValueError, match="cam must have shape"):
        crop_translation(torch.zeros(2, 2), 5000.0, 256)


def test_cam_crop_to_full_of_the_crop_camera_is_the_crop_translation():
    """A box that is the whole crop, seen by the crop's own camera, needs no shift."""
    crop = 128
    focal = focal_length_px(crop)
    K = torch.tensor(
        [[focal, 0, (crop - 1) / 2], [0, focal, (crop - 1) / 2], [0, 0, 1]], dtype=torch.float64
    )
    cam = torch.tensor([0.9, 0.02, -0.03], dtype=torch.float64)
    center = torch.tensor([(crop - 1) / 2, (crop - 1) / 2], dtype=torch.float64)
    size = torch.tensor(float(crop), dtype=torch.float64)
    torch.testing.assert_close(
        cam_crop_to_full(cam, center, size, K), crop_translation(cam, focal, crop), rtol=0, atol=0
    )


# --- mirroring --------------------------------------------------------------------------


def _block_diagonal(d3: np.ndarray, joints: int = 21) -> np.ndarray:
    """The (3J, 3J) matrix with ``d3`` on each diagonal block, written as a loop."""
    D = np.zeros((3 * joints, 3 * joints))
    for j in range(joints):
        D[3 * j : 3 * j + 3, 3 * j : 3 * j + 3] = d3
    return D


def _random_cov(rng, batch, dim):
    a = rng.normal(size=(batch, dim, dim))
    return a @ a.transpose(0, 2, 1)


def _blocks(cov: np.ndarray) -> np.ndarray:
    """The (B, 21, 3, 3) diagonal blocks of (B, 63, 63) covariances."""
    return np.stack([cov[:, 3 * j : 3 * j + 3, 3 * j : 3 * j + 3] for j in range(21)], axis=1)


def test_mirror_points_hand_computed():
    points = np.array([[[0.1, -0.2, 0.5], [-0.3, 0.4, 0.6]], [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]])
    expected = np.array(
        [[[-0.1, -0.2, 0.5], [0.3, 0.4, 0.6]], [[-1.0, 2.0, 3.0], [-4.0, 5.0, 6.0]]]
    )
    np.testing.assert_array_equal(mirror_points_x(points), expected)
    left = np.array([False, True])
    np.testing.assert_array_equal(mirror_points_x(points, left), [points[0], expected[1]])
    got = mirror_points_x(torch.from_numpy(points), torch.from_numpy(left))
    np.testing.assert_array_equal(got.numpy(), [points[0], expected[1]])


def test_mirror_covariance_is_d_sigma_d():
    rng = np.random.default_rng(0)
    cov = _random_cov(rng, 3, 63)
    D = _block_diagonal(np.diag([-1.0, 1.0, 1.0]))
    expected = np.stack([D @ c @ D for c in cov])
    np.testing.assert_allclose(mirror_covariance_x(cov), expected, rtol=1e-15)
    np.testing.assert_allclose(mirror_covariance_x(torch.from_numpy(cov)).numpy(), expected)
    d3 = np.diag([-1.0, 1.0, 1.0])
    blocks = _blocks(cov)
    np.testing.assert_allclose(mirror_covariance_x(blocks), d3 @ blocks @ d3, rtol=1e-15)
    np.testing.assert_allclose(mirror_covariance_x(blocks), _blocks(expected), rtol=1e-15)
    left = np.array([True, False, True])
    masked = mirror_covariance_x(torch.from_numpy(cov), torch.from_numpy(left)).numpy()
    np.testing.assert_array_equal(masked[1], cov[1])
    np.testing.assert_allclose(masked[[0, 2]], expected[[0, 2]], rtol=1e-15)
    masked_blocks = mirror_covariance_x(blocks, left)
    np.testing.assert_array_equal(masked_blocks[1], blocks[1])
    np.testing.assert_allclose(masked_blocks[0], d3 @ blocks[0] @ d3, rtol=1e-15)


def test_mirror_then_project_is_the_mirrored_projection():
    """x -> -x commutes with a centred camera: mirrored points land at the mirrored pixels."""
    rng = np.random.default_rng(10)
    points = _random_points(rng, 21)
    cov = _random_spd(rng, 21, 0.004)
    K = torch.from_numpy(K_PLAIN)
    cx = K_PLAIN[0, 2]
    pixels = project_points(torch.from_numpy(points), K).numpy()
    mirrored = project_points(mirror_points_x(torch.from_numpy(points)), K).numpy()
    np.testing.assert_allclose(mirrored[:, 0], 2 * cx - pixels[:, 0], rtol=1e-12)
    np.testing.assert_allclose(mirrored[:, 1], pixels[:, 1], rtol=1e-12)
    cov_2d = project_covariance(torch.from_numpy(points), torch.from_numpy(cov), K).numpy()
    cov_2d_mirrored = project_covariance(
        mirror_points_x(torch.from_numpy(points)), mirror_covariance_x(torch.from_numpy(cov)), K
    ).numpy()
    d2 = np.diag([-1.0, 1.0])
    np.testing.assert_allclose(cov_2d_mirrored, d2 @ cov_2d @ d2, rtol=1e-10)


def test_flip_covariance_rejects_other_shapes():
    for shape in [(4, 5), (2, 62, 62), (21, 3, 4)]:
        with pytest.raises(ValueError, match="cov must have shape"):
            flip_covariance(np.zeros(shape), (1.0, -1.0, -1.0))


# --- HO3D -------------------------------------------------------------------------------

# HO3D's slots by name: the 16 MANO joints, then the tips, written out here.
HO3D_NAMES = (
    "wrist",
    "index_mcp", "index_pip", "index_dip",
    "middle_mcp", "middle_pip", "middle_dip",
    "little_mcp", "little_pip", "little_dip",
    "ring_mcp", "ring_pip", "ring_dip",
    "thumb_mcp", "thumb_pip", "thumb_dip",
    "thumb_tip", "index_tip", "middle_tip", "ring_tip", "little_tip",
)  # fmt: skip
# The OpenPose joint at each HO3D slot, from the names.
SLOT_JOINT = [JOINT_NAMES.index(name) for name in HO3D_NAMES]


def test_ho3d_points_by_name_and_frame():
    rng = np.random.default_rng(11)
    joints = rng.normal(size=(2, 21, 3))
    ho3d = handuq_to_ho3d_points(joints)
    for slot, joint in enumerate(SLOT_JOINT):
        x, y, z = joints[:, joint].T
        np.testing.assert_array_equal(ho3d[:, slot], np.stack([x, -y, -z], axis=-1))
    np.testing.assert_array_equal(ho3d_to_handuq_points(ho3d), joints)
    vertices = rng.normal(size=(778, 3))
    np.testing.assert_array_equal(
        handuq_to_ho3d_points(vertices, joints=False), vertices * [1, -1, -1]
    )
    np.testing.assert_array_equal(
        ho3d_to_handuq_points(vertices, joints=False), vertices * [1, -1, -1]
    )
    got = ho3d_to_handuq_points(torch.from_numpy(ho3d)).numpy()
    np.testing.assert_array_equal(got, joints)


def _ho3d_matrix() -> np.ndarray:
    """``A (63, 63)`` with ``x_ho3d = A x_handuq``: the slot permutation, then diag(1, -1, -1)."""
    P = np.zeros((63, 63))
    for slot, joint in enumerate(SLOT_JOINT):
        P[3 * slot : 3 * slot + 3, 3 * joint : 3 * joint + 3] = np.eye(3)
    return _block_diagonal(np.diag([1.0, -1.0, -1.0])) @ P


def test_ho3d_covariance_is_the_linear_map_of_the_points():
    rng = np.random.default_rng(12)
    cov = _random_cov(rng, 3, 63)
    A = _ho3d_matrix()
    expected = np.stack([A @ c @ A.T for c in cov])
    np.testing.assert_allclose(handuq_to_ho3d_covariance(cov), expected, rtol=1e-15)
    np.testing.assert_allclose(handuq_to_ho3d_covariance(_blocks(cov)), _blocks(expected))
    np.testing.assert_allclose(ho3d_to_handuq_covariance(expected), cov, rtol=1e-15)
    np.testing.assert_allclose(ho3d_to_handuq_covariance(_blocks(expected)), _blocks(cov))
    got = ho3d_to_handuq_covariance(torch.from_numpy(expected)).numpy()
    np.testing.assert_allclose(got, cov, rtol=1e-15)
    # A is also the map of the points, so the two conversions agree
    points = rng.normal(size=(4, 21, 3))
    converted = handuq_to_ho3d_points(points).reshape(4, 63)
    np.testing.assert_allclose(converted, points.reshape(4, 63) @ A.T, rtol=1e-15)


def test_a_flipped_factor_gives_the_flipped_covariance():
    """``(D F)(D F)^T = D F F^T D``; a left hand's factor changes the sign of its x rows only."""
    rng = np.random.default_rng(4)
    factor = rng.standard_normal((2, 12, 5))
    cov = factor @ np.swapaxes(factor, -1, -2)
    for sign in ((1.0, -1.0, -1.0), (-1.0, 1.0, 1.0)):
        flipped = flip_factor(factor, sign)
        np.testing.assert_allclose(flipped @ np.swapaxes(flipped, -1, -2),
                                   flip_covariance(cov, sign), rtol=1e-14)  # fmt: skip
    left = torch.tensor([False, True])
    mirrored = mirror_factor_x(torch.from_numpy(factor), left).numpy()
    np.testing.assert_array_equal(mirrored[0], factor[0])
    np.testing.assert_array_equal(mirrored[1, 0::3], -factor[1, 0::3])
    np.testing.assert_array_equal(mirrored[1, 1::3], factor[1, 1::3])
