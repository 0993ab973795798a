"""Metrics over time (``handuq.evaluation.temporal``) against hand-computed tracks and videos,
VIBE's acceleration error written out, ``scipy.stats.chi2`` and sampling."""

import warnings

import numpy as np
import pytest
from scipy import stats
from scipy.spatial.transform import Rotation

from handuq.evaluation import (
    FrameHands,
    acceleration_error_mm,
    bone_covariance_m2,
    bone_length_spread_mm,
    bone_length_std_mm,
    box_iou,
    frame_mpjpe_mm,
    frame_pa_mpjpe_mm,
    frame_rr_mpjpe_mm,
    identity_metrics,
    jitter_mm,
    present_frames,
    track_coverage,
    wrist_relative_bone_map,
)
from handuq.topology import BONES, FINGER_JOINTS

from .reference import procrustes_one

MM = 1e-3  # one millimetre in metres


def _hand(seed: int = 0) -> np.ndarray:
    """A random hand ``(21, 3)``, metres: joints spread about 4 cm around (0, 0, 0.5)."""
    rng = np.random.default_rng(seed)
    return rng.normal(size=(21, 3)) * 0.04 + [0.0, 0.0, 0.5]


def _moving_track(t: int, seed: int = 0) -> np.ndarray:
    """``(t, 21, 3)``: each joint at its own constant velocity (a hand deforming linearly)."""
    rng = np.random.default_rng(seed)
    velocity = rng.normal(size=(21, 3)) * 2 * MM
    return _hand(seed) + np.arange(t)[:, None, None] * velocity


# --- per-frame errors -------------------------------------------------------------------------


def test_frame_errors_hand_computed():
    """The truth shifted by (5, 0, 0) mm at every joint: camera-frame MPJPE 5 mm, RR-MPJPE 0,
    PA-MPJPE 0. Joints 1-20 shifted by (0, 3, 0) mm, wrist in place: RR-MPJPE 3 mm, camera-frame
    MPJPE 3 * 20 / 21 = 2.857 mm, PA-MPJPE the FreiHAND per-frame loop's. A rotated, scaled
    (x 1.1) and translated truth: PA-MPJPE 0."""
    gt = np.stack([_hand(s) for s in range(4)])
    shifted = gt + [5 * MM, 0.0, 0.0]
    np.testing.assert_allclose(frame_mpjpe_mm(gt, shifted), 5.0, rtol=1e-12)
    np.testing.assert_allclose(frame_rr_mpjpe_mm(gt, shifted), 0.0, atol=1e-12)
    np.testing.assert_allclose(frame_pa_mpjpe_mm(gt, shifted), 0.0, atol=1e-5)

    fingers = gt.copy()
    fingers[:, 1:] += [0.0, 3 * MM, 0.0]
    np.testing.assert_allclose(frame_rr_mpjpe_mm(gt, fingers), 3.0, rtol=1e-12)
    np.testing.assert_allclose(frame_mpjpe_mm(gt, fingers), 3.0 * 20 / 21, rtol=1e-12)
    loop = [
        np.linalg.norm(procrustes_one(g, p) - g, axis=1).mean() / MM
        for g, p in zip(gt, fingers, strict=True)
    ]
    np.testing.assert_allclose(frame_pa_mpjpe_mm(gt, fingers), loop, rtol=1e-9)

    rot = Rotation.random(4, random_state=0).as_matrix()
    similar = 1.1 * np.einsum("tij,tpj->tpi", rot, gt) + [0.1, -0.2, 0.3]
    np.testing.assert_allclose(frame_pa_mpjpe_mm(gt, similar), 0.0, atol=1e-5)


def test_frame_errors_skip_missing_frames():
    """Frame 1's prediction is NaN at one joint only and frame 3 is masked out by ``valid``:
    every per-frame error is NaN there and equal to the full track's elsewhere. With no frame
    present the errors are all NaN, without a warning."""
    gt = np.stack([_hand(s) for s in range(5)])
    pred = gt + np.random.default_rng(1).normal(size=gt.shape) * 4 * MM
    holed = pred.copy()
    holed[1, 7, 2] = np.nan
    valid = np.array([True, True, True, False, True])
    for metric in (frame_mpjpe_mm, frame_pa_mpjpe_mm, frame_rr_mpjpe_mm):
        full, cut = metric(gt, pred), metric(gt, holed, valid=valid)
        assert np.isnan(cut[[1, 3]]).all()
        np.testing.assert_allclose(cut[[0, 2, 4]], full[[0, 2, 4]], rtol=1e-12)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            assert np.isnan(metric(gt, np.full_like(gt, np.nan))).all()


# --- acceleration and jitter ------------------------------------------------------------------


def test_acceleration_error_hand_computed():
    """A truth at constant velocity (each joint its own) has second difference 0; the truth
    plus a linear drift per joint has acceleration error 0 at frames 1..7 of 9 (NaN at 0 and 8)
    though its MPJPE grows. Joints 1-20 of frame 4 displaced by d = (0, 0, 1) mm, wrist in
    place: the second differences at frames 3, 4, 5 see d, -2d, d, so errors 1, 2, 1 mm/frame^2
    and 0 elsewhere. The whole hand of frame 4 displaced by 1 mm, wrist included, is only a
    translation of the hand: error 0 (wrist-relative joints)."""
    gt = _moving_track(9)
    drift = gt + np.arange(9)[:, None, None] * np.random.default_rng(2).normal(size=(21, 3)) * MM
    accel = acceleration_error_mm(gt, drift)
    assert np.isnan(accel[[0, 8]]).all()
    np.testing.assert_allclose(accel[1:-1], 0.0, atol=1e-9)
    np.testing.assert_allclose(acceleration_error_mm(gt, gt)[1:-1], 0.0, atol=1e-9)

    bumped = gt.copy()
    bumped[4, 1:] += [0.0, 0.0, 1 * MM]
    expected = [np.nan, 0, 0, 1, 2, 1, 0, 0, np.nan]
    np.testing.assert_allclose(acceleration_error_mm(gt, bumped), expected, atol=1e-9)

    moved = gt.copy()
    moved[4] += [0.0, 0.0, 1 * MM]
    np.testing.assert_allclose(acceleration_error_mm(gt, moved)[1:-1], 0.0, atol=1e-9)


def _vibe_accel_error(joints_gt, joints_pred, vis):
    """VIBE's ``compute_error_accel`` (lib/utils/eval_utils.py), as released."""
    accel_gt = joints_gt[:-2] - 2 * joints_gt[1:-1] + joints_gt[2:]
    accel_pred = joints_pred[:-2] - 2 * joints_pred[1:-1] + joints_pred[2:]
    normed = np.linalg.norm(accel_pred - accel_gt, axis=2)
    invis = np.logical_not(vis)
    invis1 = np.roll(invis, -1)
    invis2 = np.roll(invis, -2)
    new_invis = np.logical_or(invis, np.logical_or(invis1, invis2))[:-2]
    new_vis = np.logical_not(new_invis)
    return np.mean(normed[new_vis], axis=1), new_vis


def test_acceleration_error_matches_vibe():
    """Random 40-frame tracks, frames 5, 6 and 20 of the prediction NaN and frame 31 masked:
    ours equals VIBE's ``compute_error_accel`` on the wrist-relative joints 1-20 in mm with
    that visibility, frame for frame (ours centred, at ``t + 1``), so the means agree too; the
    frames next to a missing one are NaN in ours."""
    rng = np.random.default_rng(3)
    gt = _moving_track(40) + rng.normal(size=(40, 21, 3)) * 2 * MM
    pred = gt + rng.normal(size=gt.shape) * 3 * MM
    pred[[5, 6, 20]] = np.nan
    valid = np.ones(40, bool)
    valid[31] = False
    ours = acceleration_error_mm(gt, pred, valid=valid)
    vis = valid & ~np.isnan(pred).any(axis=(1, 2))
    rel_gt, rel_pred = [(x[:, 1:] - x[:, :1]) / MM for x in (gt, pred)]
    vibe, counted = _vibe_accel_error(rel_gt, rel_pred, vis)
    np.testing.assert_array_equal(~np.isnan(ours[1:-1]), counted)
    np.testing.assert_allclose(ours[1:-1][counted], vibe, rtol=1e-12)
    np.testing.assert_allclose(np.nanmean(ours), vibe.mean(), rtol=1e-12)
    assert np.isnan(ours[[4, 5, 6, 7, 19, 20, 21, 30, 31, 32]]).all()


def test_jitter_hand_computed():
    """Every joint on ``x_t = 0.5 a t^2``, ``a = (2, 0, 0)`` mm/frame^2: the camera-frame jitter
    is ``|a| = 2`` at frames 1..7 and the wrist-relative one 0 (the whole hand accelerates). A
    constant-velocity track: 0. Joints 1-20 of frame 4 displaced by 1 mm: wrist-relative
    jitter 1, 2, 1 at frames 3, 4, 5. Frame 6 missing (NaN, or masked): NaN at 5, 6, 7."""
    t = np.arange(9)[:, None, None]
    falling = _hand() + 0.5 * t**2 * np.array([2 * MM, 0.0, 0.0])
    np.testing.assert_allclose(jitter_mm(falling, root_relative=False)[1:-1], 2.0, rtol=1e-9)
    np.testing.assert_allclose(jitter_mm(falling)[1:-1], 0.0, atol=1e-9)
    np.testing.assert_allclose(jitter_mm(_moving_track(9))[1:-1], 0.0, atol=1e-9)

    bumped = _moving_track(9)
    bumped[4, 1:] += [1 * MM, 0.0, 0.0]
    expected = [np.nan, 0, 0, 1, 2, 1, 0, 0, np.nan]
    np.testing.assert_allclose(jitter_mm(bumped), expected, atol=1e-9)
    holed = bumped.copy()
    holed[6] = np.nan
    gap = [np.nan, 0, 0, 1, 2, np.nan, np.nan, np.nan, np.nan]
    np.testing.assert_allclose(jitter_mm(holed), gap, atol=1e-9)
    valid = np.ones(9, bool)
    valid[6] = False
    np.testing.assert_allclose(jitter_mm(bumped, valid=valid), gap, atol=1e-9)


# --- bone lengths -----------------------------------------------------------------------------


def test_bone_length_spread_hand_computed():
    """A rigid hand rotated and translated differently in each of 10 frames: every bone keeps
    its length, spread 0. The thumb tip (joint 4, a leaf) moved along its bone so that bone
    3-4 is L and L + 2 mm in alternate frames of four: that bone's population std is 1 mm,
    the others' 0, the spread 1 / 20 = 0.05 mm. A frame with one NaN coordinate and a masked
    frame with bone 3-4 at L + 10 mm added: the same numbers."""
    hand = _hand()
    rot = Rotation.random(10, random_state=1).as_matrix()
    rigid = np.einsum("tij,pj->tpi", rot, hand) + np.random.default_rng(0).normal(size=(10, 1, 3))
    assert bone_length_spread_mm(rigid) == pytest.approx(0.0, abs=1e-9)

    direction = (hand[4] - hand[3]) / np.linalg.norm(hand[4] - hand[3])
    track = np.repeat(hand[None], 4, axis=0)
    track[[1, 3], 4] += 2 * MM * direction
    expected = np.zeros(20)
    expected[BONES.index((3, 4))] = 1.0
    np.testing.assert_allclose(bone_length_std_mm(track), expected, atol=1e-9)
    assert bone_length_spread_mm(track) == pytest.approx(0.05, abs=1e-9)

    nan_frame, far_frame = hand.copy(), hand.copy()
    nan_frame[9, 1] = np.nan
    far_frame[4] += 10 * MM * direction
    longer = np.concatenate([track, nan_frame[None], far_frame[None]])
    valid = np.array([True] * 5 + [False])
    np.testing.assert_allclose(bone_length_std_mm(longer, valid=valid), expected, atol=1e-9)
    assert bone_length_spread_mm(longer, valid=valid) == pytest.approx(0.05, abs=1e-9)
    assert np.isnan(bone_length_std_mm(longer, valid=np.zeros(6, bool))).all()


# --- coverage of a fused posterior ------------------------------------------------------------


def _finger_cov_m2(shared_m: float = 10 * MM, own_m: float = 1 * MM) -> np.ndarray:
    """``(60, 60)`` over the wrist-relative joints 1-20: each finger's 4 joints share one
    translation of std ``shared_m``, plus independent noise of std ``own_m`` per coordinate.
    Bones inside a finger then vary by only ``sqrt(2) own_m`` per axis."""
    owner = np.zeros((20, 5))
    for f, joints in enumerate(FINGER_JOINTS.values()):
        owner[[j - 1 for j in joints], f] = 1.0
    return np.kron(owner @ owner.T * shared_m**2 + np.eye(20) * own_m**2, np.eye(3))


def _bones_of(rel_flat: np.ndarray) -> np.ndarray:
    """Bone vectors ``(..., 20, 3)`` from flat wrist-relative joints ``(..., 60)``, joint by
    joint: the wrist put back at 0, then ``child - parent`` for each of ``topology.BONES``."""
    joints = rel_flat.reshape(*rel_flat.shape[:-1], 20, 3)
    full = np.concatenate([np.zeros_like(joints[..., :1, :]), joints], axis=-2)
    return np.stack([full[..., c, :] - full[..., p, :] for p, c in BONES], axis=-2)


def _posterior_track(t: int, cov_m2: np.ndarray, seed: int):
    """A truth drawn from the posterior itself: per frame a random mean ``(20, 3)`` and the
    truth ``gt (t, 21, 3)`` with ``rel(gt) ~ N(mean, cov_m2)``; returns ``gt, mean, cov``."""
    rng = np.random.default_rng(seed)
    mean = rng.normal(size=(t, 20, 3)) * 0.04
    draws = rng.multivariate_normal(np.zeros(60), cov_m2, size=t).reshape(t, 20, 3)
    wrist = rng.normal(size=(t, 1, 3)) * 0.1 + [0.0, 0.0, 0.5]
    gt = np.concatenate([wrist, wrist + mean + draws], axis=1)
    return gt, mean, np.broadcast_to(cov_m2, (t, 60, 60)).copy()


@pytest.mark.parametrize("level", [0.5, 0.95])
@pytest.mark.parametrize("scale", [1.0, 0.25])
def test_track_coverage_of_a_known_gaussian(level, scale):
    """The truth drawn from ``N(mean_t, Sigma)`` over 3000 frames, ``Sigma`` strongly correlated
    within fingers (:func:`_finger_cov_m2`). Every joint's and every bone's squared Mahalanobis
    distance under the posterior ``s Sigma`` is ``chi2(3) / s``, so the coverage at ``level``
    is ``chi2(3).cdf(s chi2(3).ppf(level))``: the level itself for ``s = 1`` (0.5, 0.95) and
    0.102 and 0.418 for the overconfident ``s = 1/4``. Per joint, per bone and pooled, within
    4.5 binomial standard errors of one joint's 3000 frames (0.015 at 0.95, 0.041 at most)."""
    gt, mean, cov = _posterior_track(3000, _finger_cov_m2(), seed=4)
    result = track_coverage(gt, mean, cov * scale, level=level)
    expected = stats.chi2.cdf(scale * stats.chi2.ppf(level, 3), 3)
    tolerance = 4.5 * np.sqrt(expected * (1 - expected) / 3000)
    assert result.level == level and result.num_frames == 3000
    assert result.joint.shape == result.bone.shape == (20,)
    np.testing.assert_allclose(result.joint, expected, atol=tolerance)
    np.testing.assert_allclose(result.bone, expected, atol=tolerance)
    assert result.joint_pooled == pytest.approx(expected, abs=tolerance)
    assert result.bone_pooled == pytest.approx(expected, abs=tolerance)


def test_bone_covariance_matches_sampling():
    """Bone vectors of 40,000 draws from ``N(0, Sigma)`` over the 60 wrist-relative coordinates,
    built joint by joint (:func:`_bones_of`): their sample covariance per bone matches the
    blocks of ``M Sigma M^T`` (``bone_covariance_m2``) within 6 standard errors entry by entry
    (``sqrt((S_ii S_jj + S_ij^2) / n)``). ``Sigma`` is the finger-shared covariance plus a
    random dense one, so ignoring the cross-joint terms would be far off (inner bones' true
    variance is about 2 mm^2 per axis, the blocks' sum above 200). ``M`` applied to a vector
    equals the bones built joint by joint; a wrist-parented bone is the joint itself."""
    rng = np.random.default_rng(5)
    a = rng.normal(size=(60, 60)) / np.sqrt(60)
    sigma = _finger_cov_m2() + a @ a.T * MM**2
    n = 40_000
    draws = rng.multivariate_normal(np.zeros(60), sigma, size=n)
    bones = _bones_of(draws)
    sample = np.einsum("nki,nkj->kij", bones, bones) / n
    predicted = bone_covariance_m2(sigma[None])[0]
    diag = np.diagonal(predicted, axis1=-2, axis2=-1)
    stderr = np.sqrt((diag[:, :, None] * diag[:, None, :] + predicted**2) / n)
    assert np.all(np.abs(sample - predicted) <= 6 * stderr)
    inner = [k for k, (p, _) in enumerate(BONES) if p != 0]
    assert np.trace(predicted[inner], axis1=-2, axis2=-1).max() < 20 * MM**2

    vector = rng.normal(size=60)
    np.testing.assert_allclose(
        (wrist_relative_bone_map() @ vector).reshape(20, 3), _bones_of(vector), atol=1e-15
    )
    base = BONES.index((0, 5))
    np.testing.assert_array_equal(_bones_of(vector)[base], vector.reshape(20, 3)[4])


def test_track_coverage_skips_missing_frames():
    """Frames with a NaN in the mean (frame 2), in the covariance (5), in the truth (7), or
    masked out (9) are not scored: ``num_frames`` is 36 of 40 and the shares equal those of the
    track cut to the other frames. No frame left: NaN shares, ``num_frames`` 0, no warning. A
    covariance that is not positive definite raises ``ValueError`` naming its frame."""
    gt, mean, cov = _posterior_track(40, _finger_cov_m2(), seed=6)
    keep = np.setdiff1d(np.arange(40), [2, 5, 7, 9])
    cut = track_coverage(gt[keep], mean[keep], cov[keep])
    mean[2, 3, 1] = np.nan
    cov[5, 10, 11] = np.nan
    gt[7, 0, 0] = np.nan
    valid = np.ones(40, bool)
    valid[9] = False
    holed = track_coverage(gt, mean, cov, valid=valid)
    assert holed.num_frames == cut.num_frames == 36
    np.testing.assert_array_equal(holed.joint, cut.joint)
    np.testing.assert_array_equal(holed.bone, cut.bone)
    assert (holed.joint_pooled, holed.bone_pooled) == (cut.joint_pooled, cut.bone_pooled)

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        empty = track_coverage(gt, mean, cov, valid=np.zeros(40, bool))
    assert empty.num_frames == 0 and np.isnan(empty.joint).all() and np.isnan(empty.bone).all()
    assert np.isnan(empty.joint_pooled) and np.isnan(empty.bone_pooled)

    cov[11, :3, :3] = -np.eye(3) * MM**2
    with pytest.raises(ValueError, match="frame 11"):
        track_coverage(gt, mean, cov, valid=valid)


# --- identity and side ------------------------------------------------------------------------


def _frame(*hands) -> FrameHands:
    """``(id, is_right, box)`` triples as one frame's :class:`FrameHands`."""
    if not hands:
        return FrameHands([], [], [])
    ids, sides, boxes = zip(*hands, strict=True)
    return FrameHands(list(ids), list(sides), list(boxes))


def test_box_iou_hand_computed():
    """Unit squares overlapping in one quarter of each: 1 / (4 + 4 - 1) = 1/7; boxes touching
    along an edge: 0; a box and itself: 1; a zero-area box and itself: 0 (no union);
    [0, 0, 10, 3] inside [0, 0, 10, 10]: 30 / 100 = 0.3 exactly."""
    a = [[0, 0, 2, 2], [0, 0, 10, 10], [5, 5, 5, 5]]
    b = [[1, 1, 3, 3], [2, 0, 4, 2], [0, 0, 2, 2], [0, 0, 10, 3], [5, 5, 5, 5]]
    iou = box_iou(a, b)
    assert iou.shape == (3, 5)
    np.testing.assert_allclose(iou[0, :3], [1 / 7, 0.0, 1.0], rtol=1e-15)
    assert iou[1, 3] == 0.3 and iou[2, 4] == 0.0


LEFT_BOX, RIGHT_BOX = [100, 0, 110, 10], [0, 0, 10, 10]


def test_identity_metrics_two_hands_swap():
    """Hands A (id 1, right, box at x 0-10) and B (id 2, left, x 100-110); tracks 7 and 8.

    frame 0, 1: 7 on A (right), 8 on B (left): 2 matches each, all correct.
    frame 2: the tracks swap: 8 on A still saying left, 7 on B saying right: 2 ID switches
             (A 7 -> 8, B 8 -> 7) and 2 side errors.
    frame 3: as frame 2 but 8 now says right: a side flip of 8, 1 side error (B and 7).
    frame 4: B absent, 7 still at B's box: a false hand; A with 8, right.
    frame 5: B back, no track on it: a miss; A with 8.
    frame 6: 7 back on B, saying left (a flip of 7; B's last match was 7: no switch); A with 8.
    Totals: 13 ground-truth and 13 predicted hands, 12 matches, 1 miss, 1 false hand,
    2 ID switches, 2 side flips, 3 side errors; MOTA 1 - 4 / 13 = 9 / 13; side error rate
    3 / 12. The order of the hands inside a frame does not matter.
    """
    a_right, b_left = (1, True, RIGHT_BOX), (2, False, LEFT_BOX)
    gt = [_frame(a_right, b_left)] * 4 + [_frame(a_right)] + [_frame(b_left, a_right)] * 2
    pred = [
        _frame((7, True, RIGHT_BOX), (8, False, LEFT_BOX)),
        _frame((8, False, LEFT_BOX), (7, True, RIGHT_BOX)),
        _frame((8, False, RIGHT_BOX), (7, True, LEFT_BOX)),
        _frame((8, True, RIGHT_BOX), (7, True, LEFT_BOX)),
        _frame((7, True, LEFT_BOX), (8, True, RIGHT_BOX)),
        _frame((8, True, RIGHT_BOX)),
        _frame((8, True, RIGHT_BOX), (7, False, LEFT_BOX)),
    ]
    result = identity_metrics(gt, pred)
    counts = (result.num_frames, result.num_gt, result.num_pred, result.matches)
    assert counts == (7, 13, 13, 12)
    assert (result.misses, result.false_hands, result.id_switches) == (1, 1, 2)
    assert (result.side_flips, result.side_errors) == (2, 3)
    assert result.mota == pytest.approx(9 / 13)
    assert result.side_error_rate == pytest.approx(3 / 12)


def test_identity_metrics_clear_mot_rules():
    """One hand A (id 1) at [0, 0, 10, 10].

    frame 0: track 1 on A's box: a match.
    frame 1: track 1 at IoU 0.6, track 2 at IoU 1: CLEAR-MOT keeps A with 1 (a fresh
             Hungarian assignment would take 2: a switch); 2 is a false hand.
    frame 2: track 1 at IoU 1, 2 at 0.6: A stays with 1 (fresh assignment: a switch back).
    frame 3: no hands at all.
    frame 4: track 3 on A's box, track 1 at IoU 0.29 < 0.3 (not kept, not matched): A goes
             to 3, a switch, since its last match (frame 2, before the gap) was 1.
    Totals: 4 ground-truth and 7 predicted hands, 4 matches, 0 misses, 3 false hands,
    1 ID switch (3 without the keep rule, 0 if a gap reset the identity).
    """
    box = [0, 0, 10, 10]
    gt = [_frame((1, True, box))] * 3 + [_frame()] + [_frame((1, True, box))]
    pred = [
        _frame((1, True, box)),
        _frame((1, True, [0, 0, 10, 6]), (2, True, box)),
        _frame((2, True, [0, 0, 10, 6]), (1, True, box)),
        _frame(),
        _frame((1, True, [0, 0, 10, 2.9]), (3, True, box)),
    ]
    result = identity_metrics(gt, pred)
    assert (result.num_gt, result.num_pred, result.matches) == (4, 7, 4)
    assert (result.misses, result.false_hands, result.id_switches) == (0, 3, 1)
    assert (result.side_flips, result.side_errors) == (0, 0)


def test_identity_threshold_is_inclusive():
    """IoU exactly 0.3 (box [0, 0, 10, 3] against [0, 0, 10, 10]) matches; 0.29 does not (one
    miss and one false hand); with ``iou_threshold=0.25`` it does."""
    gt = [_frame((1, True, [0, 0, 10, 10]))]
    at = identity_metrics(gt, [_frame((5, True, [0, 0, 10, 3]))])
    below = identity_metrics(gt, [_frame((5, True, [0, 0, 10, 2.9]))])
    looser = identity_metrics(gt, [_frame((5, True, [0, 0, 10, 2.9]))], iou_threshold=0.25)
    assert (at.matches, at.misses, at.false_hands) == (1, 0, 0)
    assert (below.matches, below.misses, below.false_hands) == (0, 1, 1)
    assert looser.matches == 1


# --- refusals ---------------------------------------------------------------------------------


def test_bad_inputs_are_refused():
    """Shapes, frame counts, masks and hands that break the contract raise ``ValueError``
    naming what was expected and what came."""
    track = _moving_track(5)
    with pytest.raises(ValueError, match=r"pred_joints_m must be \(T, 21, 3\), got \(5, 20, 3\)"):
        frame_mpjpe_mm(track, track[:, 1:])
    with pytest.raises(ValueError, match="5 frames, pred_joints_m 4"):
        acceleration_error_mm(track, track[:4])
    with pytest.raises(ValueError, match=r"valid must be a bool mask \(5,\), got int64"):
        jitter_mm(track, valid=np.ones(5, dtype=np.int64))
    with pytest.raises(ValueError, match=r"cov_rel_m2 must be \(T, 60, 60\)"):
        track_coverage(track, track[:, 1:], np.zeros((5, 63, 63)))
    with pytest.raises(ValueError, match="level must lie in"):
        track_coverage(track, track[:, 1:], np.zeros((5, 60, 60)), level=95)
    with pytest.raises(ValueError, match="unique"):
        _frame((1, True, [0, 0, 1, 1]), (1, False, [2, 2, 3, 3]))
    with pytest.raises(ValueError, match="max >= min"):
        _frame((1, True, [2, 0, 1, 1]))
    with pytest.raises(ValueError, match=r"boxes_px must be finite \(1, 4\)"):
        FrameHands([1], [True], [[0, 0, 1]])
    with pytest.raises(ValueError, match="is_right must be bool"):
        FrameHands([1], [1], [[0, 0, 1, 1]])
    with pytest.raises(ValueError, match="2 frames, pred_hands 1"):
        identity_metrics([_frame(), _frame()], [_frame()])
    assert present_frames(track, track[:, :1], valid=np.array([1, 1, 0, 1, 1], bool)).sum() == 4
