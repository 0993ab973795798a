"""Corruption: occluders along fingers, blur, noise, low light, visibility, severity draws."""

from __future__ import annotations

import numpy as np
import pytest

from handuq.data.corruption import (
    Corruption,
    apply_corruption,
    joint_visibility,
    sample_corruption,
    tissue_tolerance,
)
from handuq.topology import FINGER_JOINTS, NUM_JOINTS

SIZE = 200


def _spread_hand():
    """2-D joints of a hand with fingers fanned far apart (wrist at the bottom centre)."""
    joints = np.zeros((NUM_JOINTS, 2))
    joints[0] = (100, 190)
    for f, ids in enumerate(FINGER_JOINTS.values()):
        angle = np.deg2rad(-150 + 30 * f)
        for k, j in enumerate(ids):
            joints[j] = joints[0] + (30 + 22 * k) * np.array([np.cos(angle), np.sin(angle)])
    return joints


def test_finger_occluder_hides_the_finger_from_its_start_to_the_tip():
    joints_2d = _spread_hand()
    index = FINGER_JOINTS["index"]
    occ = {"kind": "finger", "joints": list(index[1:]), "width_px": 6.0, "colour": [0.1, 0.2, 0.3]}
    image = np.full((SIZE, SIZE, 3), 0.5, np.float32)
    out, mask = apply_corruption(image, Corruption(0.5, [occ]), joints_2d, np.random.default_rng(0))
    joints_m = np.column_stack([joints_2d, np.full(NUM_JOINTS, 0.5)])
    depth = np.full((SIZE, SIZE), 0.49)  # the surface just in front of every joint
    visible = joint_visibility(joints_m, joints_2d, depth, mask, 0.02)
    expected = np.ones(NUM_JOINTS, bool)
    expected[list(index[1:])] = False
    np.testing.assert_array_equal(visible, expected)
    assert np.abs(out[~mask] - 0.5).max() == 0  # nothing else changed
    assert np.abs(out[mask].mean(0) - [0.1, 0.2, 0.3]).max() < 0.1


def test_visibility_self_occlusion_and_bounds():
    joints_2d = np.array([[10.0, 10.0], [20.0, 20.0], [-3.0, 5.0]] + [[30.0, 30.0]] * 18)
    joints_m = np.column_stack([joints_2d, np.full(NUM_JOINTS, 0.5)])
    depth = np.full((50, 50), 0.49)
    depth[20, 20] = 0.45  # another part 5 cm in front of joint 1
    visible = joint_visibility(joints_m, joints_2d, depth, np.zeros((50, 50), bool), 0.02)
    assert visible[0] and not visible[1] and not visible[2] and visible[3:].all()
    tolerance = np.full(NUM_JOINTS, 0.02)
    tolerance[1] = 0.06  # a thick part: 5 cm of own tissue in front is fine
    assert joint_visibility(joints_m, joints_2d, depth, np.zeros((50, 50), bool), tolerance)[1]


def test_tissue_tolerance_hand_computed():
    joints = np.zeros((NUM_JOINTS, 3))
    joints[1] = (1.0, 0.0, 0.0)
    ring = 0.008 * np.column_stack([np.zeros(8), np.cos(np.arange(8)), np.sin(np.arange(8))])
    verts = np.vstack([ring, ring + joints[1] * 0.5 + [0.5, 0.0, 0.0], np.full((4, 3), 9.0)])
    tol = tissue_tolerance(joints, verts)
    # Joint 0 is the centre of the first ring of radius 8 mm, joint 1 of the second.
    np.testing.assert_allclose(tol[[0, 1]], [2 * 0.008 + 0.005, 2 * 0.008 + 0.005])


def test_clean_sample_is_unchanged():
    image = np.random.default_rng(0).random((32, 32, 3)).astype(np.float32)
    out, mask = apply_corruption(
        image, Corruption(0.0), _spread_hand() / 8, np.random.default_rng(1)
    )
    np.testing.assert_array_equal(out, image)
    assert not mask.any()


def test_low_light_noise_and_blur():
    rng = np.random.default_rng(0)
    flat = np.full((64, 64, 3), 0.5, np.float32)
    dark, _ = apply_corruption(flat, Corruption(0.5, light_gain=0.4), np.zeros((21, 2)), rng)
    np.testing.assert_allclose(dark, 0.2, atol=1e-6)
    noisy, _ = apply_corruption(flat, Corruption(0.5, noise_sigma=0.05), np.zeros((21, 2)), rng)
    expected_sigma = 0.05 * (0.5 + np.sqrt(0.5))
    assert abs(noisy.std() - expected_sigma) < 0.005 and abs(noisy.mean() - 0.5) < 0.005
    edge = np.zeros((40, 40, 3), np.float32)
    edge[:, 20:] = 1.0  # a vertical edge
    along, _ = apply_corruption(
        edge, Corruption(0.5, blur_px=9.0, blur_angle_rad=np.pi / 2), np.zeros((21, 2)), rng
    )
    across, _ = apply_corruption(
        edge, Corruption(0.5, blur_px=9.0, blur_angle_rad=0.0), np.zeros((21, 2)), rng
    )
    np.testing.assert_allclose(along, edge, atol=1e-6)  # vertical blur leaves a vertical edge
    assert 0.3 < across[20, 19, 0] < 0.7 and across[20, 5, 0] == 0 and across[20, 35, 0] == 1


def test_severity_draws_scale_the_components():
    draws = [sample_corruption(np.random.default_rng([2, i]), 224) for i in range(600)]
    sev = np.array([d.severity for d in draws])
    assert 0.15 < (sev == 0).mean() < 0.35 and sev.max() <= 1.0
    blur = np.array([d.blur_px for d in draws])
    noise = np.array([d.noise_sigma for d in draws])
    gain = np.array([d.light_gain for d in draws])
    occluders = np.array([len(d.occluders) for d in draws])
    low, high = (sev > 0) & (sev < 0.3), sev > 0.7
    assert blur[high].mean() > 3 * blur[low].mean()
    assert noise[high].mean() > 2 * noise[low].mean()
    assert gain[high].mean() < gain[low].mean()
    assert occluders[high].mean() > occluders[low].mean()
    assert draws[5] == sample_corruption(np.random.default_rng([2, 5]), 224)
    for d in draws:
        for o in d.occluders:
            if o["kind"] == "finger":  # a finger occluder always reaches the tip
                finger = next(ids for ids in FINGER_JOINTS.values() if o["joints"][-1] in ids)
                assert o["joints"] == list(finger[finger.index(o["joints"][0]) :])


def test_occluder_scale_multiplies_the_radii_and_keeps_every_other_draw():
    for i in range(200):
        base = sample_corruption(np.random.default_rng([3, i]), 224)
        scaled = sample_corruption(np.random.default_rng([3, i]), 224, occluder_scale=2.5)
        assert [o["width_px"] * 2.5 for o in base.occluders] == pytest.approx(
            [o["width_px"] for o in scaled.occluders], rel=1e-12
        )
        for o in base.occluders:
            o.pop("width_px")
        for o in scaled.occluders:
            o.pop("width_px")
        assert base == scaled


def test_a_larger_occluder_reaches_the_neighbouring_finger():
    joints_2d = _spread_hand()
    index, middle, ring = FINGER_JOINTS["index"], FINGER_JOINTS["middle"], FINGER_JOINTS["ring"]
    occ = {"kind": "finger", "joints": list(index[1:]), "width_px": 15.0, "colour": [0.1, 0.2, 0.3]}
    joints_m = np.column_stack([joints_2d, np.full(NUM_JOINTS, 0.5)])
    depth = np.full((SIZE, SIZE), 0.49)
    hidden = {}
    for scale in (1.0, 2.0):
        drawn = {**occ, "width_px": occ["width_px"] * scale}
        image = np.full((SIZE, SIZE, 3), 0.5, np.float32)
        _, mask = apply_corruption(
            image, Corruption(0.5, [drawn]), joints_2d, np.random.default_rng(0)
        )
        hidden[scale] = ~joint_visibility(joints_m, joints_2d, depth, mask, 0.02)
    assert hidden[1.0][list(index[1:])].all() and hidden[2.0][list(index[1:])].all()
    # middle's PIP lies 26.9 px from the index polyline, its other joints over 30 px
    assert not hidden[1.0][list(middle)].any()
    assert hidden[2.0][list(middle)].tolist() == [False, True, False, False]
    assert not hidden[2.0][list(ring)].any()
