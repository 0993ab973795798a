"""Augmentation: draws, left-hand flip consistency, rotation of the labels with the crop."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from handuq.data.augment import (
    Augmentation,
    AugmentConfig,
    flip_axis_angle,
    rotate_axis_angle_z,
    rotation_z,
    sample_augmentation,
)
from handuq.data.dataset import make_sample
from handuq.data.sample import RawSample
from handuq.geometry import project_points

from .fixtures import random_hand

W = 80


def _np(tensor):
    return tensor.double().numpy()


def _raw(rng, is_right=True):
    joints, verts = random_hand(rng, depth_m=0.6)
    K = np.array([[150.0, 0.0, 37.0], [0.0, 150.0, 41.0], [0.0, 0.0, 1.0]])
    raw = RawSample(
        image_path=None,
        K=K,
        index=7,
        joints_m=joints,
        vertices_m=verts,
        mano_global_orient=rng.normal(0, 1, 3),
        mano_hand_pose=rng.normal(0, 0.3, 45),
        mano_betas=rng.normal(0, 1, 10),
        is_right=is_right,
    )
    image = rng.integers(0, 256, (60, W, 3), dtype=np.uint8)
    return raw, image


def test_draws_are_seeded_and_within_hamer_ranges():
    config = AugmentConfig()
    draws = [sample_augmentation(np.random.default_rng([3, i]), config) for i in range(300)]
    again = sample_augmentation(np.random.default_rng([3, 0]), config)
    assert draws[0] == again
    assert all(0.7 <= d.scale <= 1.3 for d in draws)
    assert all(abs(d.rot_deg) <= 60 for d in draws)
    assert 0.25 < np.mean([d.rot_deg == 0 for d in draws]) < 0.55  # rot_aug_rate 0.6
    assert all(max(map(abs, d.shift)) <= 0.02 for d in draws)
    assert all(0.8 <= c <= 1.2 for d in draws for c in d.colour)
    assert not any(d.flip for d in draws)


def test_flip_axis_angle_is_the_mirror_conjugation():
    aa = np.random.default_rng(0).normal(size=(5, 3))
    mirror = np.diag([-1.0, 1.0, 1.0])
    flipped = flip_axis_angle(aa.reshape(-1)).reshape(5, 3)
    for a, f in zip(aa, flipped, strict=True):
        expected = mirror @ Rotation.from_rotvec(a).as_matrix() @ mirror
        np.testing.assert_allclose(Rotation.from_rotvec(f).as_matrix(), expected, atol=1e-12)
    np.testing.assert_allclose(flip_axis_angle(flipped), aa)


def test_left_hand_equals_mirrored_right_hand():
    rng = np.random.default_rng(5)
    raw, image = _raw(rng, is_right=False)
    left = make_sample(raw, image, 48)
    mirrored = RawSample(
        image_path=None,
        K=np.array([[150.0, 0.0, W - 1 - 37.0], [0.0, 150.0, 41.0], [0.0, 0.0, 1.0]]),
        index=7,
        joints_m=raw.joints_m * [-1, 1, 1],
        vertices_m=raw.vertices_m * [-1, 1, 1],
        mano_global_orient=flip_axis_angle(raw.mano_global_orient),
        mano_hand_pose=flip_axis_angle(raw.mano_hand_pose),
        mano_betas=raw.mano_betas,
        is_right=True,
    )
    right = make_sample(mirrored, image[:, ::-1].copy(), 48)
    for key in left:
        if key != "is_right":
            np.testing.assert_allclose(left[key], right[key], atol=1e-4, err_msg=key)
    assert left["is_right"] == 0 and right["is_right"] == 1
    # The mirrored full-image 2-D joints are still the projection of the mirrored 3-D joints.
    np.testing.assert_allclose(
        left["joints_2d_px"],
        project_points(left["joints_m"].double().numpy(), left["K"].double().numpy()),
        atol=1e-3,
    )


@pytest.mark.parametrize("rot", [30.0, -50.0])
def test_rotation_turns_crop_points_and_labels_together(rot):
    rng = np.random.default_rng(2)
    raw, image = _raw(rng)
    base = make_sample(raw, image, 64)
    turned = make_sample(raw, image, 64, Augmentation(rot_deg=rot))
    rz = rotation_z(rot)
    np.testing.assert_allclose(
        turned["joints_2d_crop"], _np(base["joints_2d_crop"]) @ rz[:2, :2], atol=1e-5
    )
    np.testing.assert_allclose(turned["joints_m"], _np(base["joints_m"]) @ rz, atol=1e-6)
    expected = rz.T @ Rotation.from_rotvec(raw.mano_global_orient).as_matrix()
    got = Rotation.from_rotvec(turned["mano_global_orient"].double().numpy()).as_matrix()
    np.testing.assert_allclose(got, expected, atol=1e-5)
    np.testing.assert_allclose(
        rotate_axis_angle_z(raw.mano_global_orient, rot), turned["mano_global_orient"], atol=1e-6
    )


def test_scale_shift_and_colour():
    rng = np.random.default_rng(4)
    raw, image = _raw(rng)
    base = make_sample(raw, image, 64)
    aug = make_sample(
        raw, image, 64, Augmentation(scale=1.25, shift=(0.01, -0.02), colour=(1.1, 0.9, 1.0))
    )
    size = float(base["box_size_px"])
    assert float(aug["box_size_px"]) == pytest.approx(1.25 * size, rel=1e-6)
    np.testing.assert_allclose(
        aug["box_center_px"], _np(base["box_center_px"]) + size * np.array([0.01, -0.02]), atol=1e-4
    )
    expected = (_np(base["joints_2d_crop"]) - np.array([0.01, -0.02])) / 1.25
    np.testing.assert_allclose(aug["joints_2d_crop"], expected, atol=1e-5)
