"""Metrics over time: one hand tracked through a video (per-frame errors, acceleration error,
jitter, bone-length spread, coverage of a fused posterior) and every hand's identity and side.

Convention:
    A track is one hand's frames in time order, ``joints_m (T, 21, 3)`` in metres in the camera
    frame (OpenCV). A frame where the hand is absent or not predicted is *missing*: a row with
    any non-finite coordinate (NaN), or ``False`` in the optional mask ``valid (T,)``. A frame
    is scored only where every array the metric reads is present (:func:`present_frames`), so
    a hand partly NaN counts as absent, not as a hand with fewer joints. Per-frame metrics
    return ``(T,)`` with NaN at the frames they cannot score; a track's value is their
    ``np.nanmean``, and several tracks pool by concatenating the per-frame values first (so
    every scored frame weighs the same, as VIBE pools its test set). Wrist-relative joints are
    joints 1-20 minus joint 0, ``(T, 20, 3)`` (the wrist itself is 0 after centring); their
    flat form ``(T, 60)`` and covariance ``(T, 60, 60)`` are joint-major ``[x1, y1, z1, x2, ...]``.
    Errors are in mm; accelerations in mm/frame^2 at the video's frame rate, which is to be
    reported beside them (multiply by ``fps^2`` for mm/s^2). Everything runs in float64.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats
from scipy.optimize import linear_sum_assignment

from handuq.evaluation.align import procrustes_align, root_align
from handuq.evaluation.calibration import joint_mahalanobis_sq
from handuq.evaluation.correlation import bone_lengths_m, bone_map
from handuq.evaluation.pose import M_TO_MM, point_errors
from handuq.evaluation.uncertainty import CORRELATION_JOINTS
from handuq.geometry import box_iou
from handuq.topology import BONES, JOINT_DIM, NUM_JOINTS

__all__ = [
    "IOU_THRESHOLD",
    "FrameHands",
    "IdentityMetrics",
    "TrackCoverage",
    "acceleration_error_mm",
    "bone_covariance_m2",
    "bone_length_spread_mm",
    "bone_length_std_mm",
    "frame_mpjpe_mm",
    "frame_pa_mpjpe_mm",
    "frame_rr_mpjpe_mm",
    "identity_metrics",
    "jitter_mm",
    "present_frames",
    "track_coverage",
    "wrist_relative_bone_map",
]

IOU_THRESHOLD = 0.3  # a ground-truth and a predicted box match when their IoU is at least this
_NUM_REL = len(CORRELATION_JOINTS)  # 20 joints relative to the wrist
_REL_DIM = _NUM_REL * JOINT_DIM  # 60
_NUM_BONES = len(BONES)


def _track(name: str, joints_m: np.ndarray, joints: int = NUM_JOINTS) -> np.ndarray:
    array = np.asarray(joints_m, dtype=np.float64)
    if array.ndim != 3 or array.shape[1:] != (joints, JOINT_DIM):
        raise ValueError(f"{name} must be (T, {joints}, {JOINT_DIM}), got {array.shape}")
    return array


def _pair(gt_joints_m: np.ndarray, pred_joints_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    gt, pred = _track("gt_joints_m", gt_joints_m), _track("pred_joints_m", pred_joints_m)
    if len(gt) != len(pred):
        raise ValueError(f"gt_joints_m has {len(gt)} frames, pred_joints_m {len(pred)}")
    return gt, pred


def present_frames(*arrays: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """``(T,)`` bool: frames where every one of ``arrays (T, ...)`` is finite throughout and
    ``valid (T,)`` (a boolean mask, default all ``True``) holds."""
    lengths = {len(a) for a in arrays}
    if len(lengths) != 1:
        raise ValueError(f"arrays must share the number of frames, got {sorted(lengths)}")
    (t,) = lengths
    present = np.ones(t, dtype=bool)
    for array in arrays:
        finite = np.isfinite(np.asarray(array, dtype=np.float64))
        present &= finite.reshape(t, finite[:1].size).all(axis=1)
    if valid is not None:
        valid = np.asarray(valid)
        if valid.dtype != bool or valid.shape != (t,):
            raise ValueError(f"valid must be a bool mask ({t},), got {valid.dtype} {valid.shape}")
        present &= valid
    return present


def _per_frame(values: np.ndarray, present: np.ndarray) -> np.ndarray:
    """``(T,)``: ``values`` (one per present frame) at the present frames, NaN elsewhere."""
    out = np.full(len(present), np.nan)
    out[present] = values
    return out


def frame_mpjpe_mm(
    gt_joints_m: np.ndarray, pred_joints_m: np.ndarray, valid: np.ndarray | None = None
) -> np.ndarray:
    """Per-frame camera-frame MPJPE ``(T,)``, mm: the mean over the 21 joints of
    ``|pred - gt|`` with no alignment, so the hand's position counts. NaN at missing frames.

    (The single-image ``pose_metrics`` ``mpjpe_mm`` is root-relative instead; see
    :func:`frame_rr_mpjpe_mm`.)
    """
    gt, pred = _pair(gt_joints_m, pred_joints_m)
    present = present_frames(gt, pred, valid=valid)
    errors = point_errors(gt[present], pred[present]).mean(axis=-1) * M_TO_MM
    return _per_frame(errors, present)


def frame_pa_mpjpe_mm(
    gt_joints_m: np.ndarray, pred_joints_m: np.ndarray, valid: np.ndarray | None = None
) -> np.ndarray:
    """Per-frame PA-MPJPE ``(T,)``, mm: the mean over the 21 joints after the FreiHAND
    Procrustes alignment of each frame's prediction onto its truth
    (:func:`~handuq.evaluation.align.procrustes_align`, reflections allowed). NaN at missing
    frames."""
    gt, pred = _pair(gt_joints_m, pred_joints_m)
    present = present_frames(gt, pred, valid=valid)
    if not present.any():
        return _per_frame(np.empty(0), present)
    aligned = procrustes_align(gt[present], pred[present])
    return _per_frame(point_errors(gt[present], aligned).mean(axis=-1) * M_TO_MM, present)


def frame_rr_mpjpe_mm(
    gt_joints_m: np.ndarray, pred_joints_m: np.ndarray, valid: np.ndarray | None = None
) -> np.ndarray:
    """Per-frame wrist-relative MPJPE (RR-MPJPE) ``(T,)``, mm: both hands translated so that
    joint 0 is at the origin, then the mean error over joints 1-20 (the wrist, zero by
    construction, left out: ``pose_metrics``' ``mpjpe_mm`` keeps it and is 20/21 of this).
    NaN at missing frames."""
    gt, pred = _pair(gt_joints_m, pred_joints_m)
    present = present_frames(gt, pred, valid=valid)
    rel_gt, rel_pred = root_align(gt[present])[:, 1:], root_align(pred[present])[:, 1:]
    return _per_frame(point_errors(rel_gt, rel_pred).mean(axis=-1) * M_TO_MM, present)


def _zero_missing(joints: np.ndarray, present: np.ndarray) -> np.ndarray:
    """``joints (T, P, 3)`` with the missing frames set to 0 (no NaN or inf arithmetic)."""
    return np.where(present[:, None, None], joints, 0.0)


def _second_difference(points: np.ndarray, present: np.ndarray) -> np.ndarray:
    """Centred second difference ``x[t-1] - 2 x[t] + x[t+1]`` of ``points (T, ...)`` at frame
    ``t``; NaN at the first and last frame and wherever one of the three frames is missing."""
    out = np.full_like(points, np.nan)
    triple = np.zeros(len(points), dtype=bool)
    triple[1:-1] = present[:-2] & present[1:-1] & present[2:]
    inner = points[:-2] - 2.0 * points[1:-1] + points[2:]
    out[1:-1][triple[1:-1]] = inner[triple[1:-1]]
    return out


def acceleration_error_mm(
    gt_joints_m: np.ndarray, pred_joints_m: np.ndarray, valid: np.ndarray | None = None
) -> np.ndarray:
    """Acceleration error per frame ``(T,)``, mm/frame^2, as HMMR, VIBE and TCMR compute it.

    Both tracks are made wrist-relative (joints 1-20 minus joint 0; joint 0 is then 0 and left
    out), and at frame ``t`` the second difference ``a[t] = x[t-1] - 2 x[t] + x[t+1]`` of each
    is taken; the value is the mean over joints 1-20 of ``|a_pred[t] - a_gt[t]|``. It needs the
    three consecutive frames ``t-1, t, t+1`` present in both (VIBE's visibility rule), so it is
    NaN at the first and last frame and next to every missing one. Per frame, at the video's
    frame rate (report it beside the number); a track's value is the ``np.nanmean``.
    """
    gt, pred = _pair(gt_joints_m, pred_joints_m)
    present = present_frames(gt, pred, valid=valid)
    accel_gt = _second_difference(root_align(_zero_missing(gt, present))[:, 1:], present)
    accel_pred = _second_difference(root_align(_zero_missing(pred, present))[:, 1:], present)
    return np.linalg.norm(accel_pred - accel_gt, axis=-1).mean(axis=-1) * M_TO_MM


def jitter_mm(
    joints_m: np.ndarray, valid: np.ndarray | None = None, root_relative: bool = True
) -> np.ndarray:
    """The track's own acceleration per frame ``(T,)``, mm/frame^2: the mean over joints of
    ``|x[t-1] - 2 x[t] + x[t+1]|``.

    With ``root_relative`` (default) over the wrist-relative joints 1-20, the joints of
    :func:`acceleration_error_mm`, so that a prediction's jitter reads beside the truth's;
    otherwise over all 21 joints in the camera frame (the hand's global motion included). NaN
    where one of the three frames is missing, as there; a track's value is the ``np.nanmean``.
    """
    joints = _track("joints_m", joints_m)
    present = present_frames(joints, valid=valid)
    joints = _zero_missing(joints, present)
    points = root_align(joints)[:, 1:] if root_relative else joints
    return np.linalg.norm(_second_difference(points, present), axis=-1).mean(axis=-1) * M_TO_MM


def bone_length_std_mm(joints_m: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """Per bone (``topology.BONES`` order), the population std (``ddof=0``) over the track's
    present frames of its length, ``(20,)`` mm; NaN when no frame is present. Missing frames
    are left out. A rigid hand, however it moves, gives 0."""
    joints = _track("joints_m", joints_m)
    present = present_frames(joints, valid=valid)
    if not present.any():
        return np.full(_NUM_BONES, np.nan)
    return bone_lengths_m(joints[present]).std(axis=0) * M_TO_MM


def bone_length_spread_mm(joints_m: np.ndarray, valid: np.ndarray | None = None) -> float:
    """Within-track bone-length spread, mm: the mean over the 20 bones of
    :func:`bone_length_std_mm` (0 for the rigid hand of a ground truth)."""
    return float(bone_length_std_mm(joints_m, valid).mean())


def wrist_relative_bone_map() -> np.ndarray:
    """``M (60, 60)``: the 20 bone vectors (``topology.BONES`` order, joint-major rows) as a
    linear map of the flat wrist-relative joints 1-20. Bone ``child - parent`` is
    ``x_child - x_parent``; for a parent at the wrist (relative coordinate 0) it is
    ``x_child`` itself. It is :func:`~handuq.evaluation.correlation.bone_map` without the
    wrist's columns."""
    return bone_map()[:, :, JOINT_DIM:].reshape(_REL_DIM, _REL_DIM)


def _diagonal_blocks(cov: np.ndarray) -> np.ndarray:
    """The ``3 x 3`` diagonal blocks ``(N, Q, 3, 3)`` of ``cov (N, 3Q, 3Q)``."""
    n, q = len(cov), cov.shape[-1] // JOINT_DIM
    split = cov.reshape(n, q, JOINT_DIM, q, JOINT_DIM)
    k = np.arange(q)
    return split[:, k, :, k, :].transpose(1, 0, 2, 3)


def _rel_cov(cov_rel_m2: np.ndarray) -> np.ndarray:
    cov = np.asarray(cov_rel_m2, dtype=np.float64)
    if cov.ndim != 3 or cov.shape[1:] != (_REL_DIM, _REL_DIM):
        raise ValueError(f"cov_rel_m2 must be (T, {_REL_DIM}, {_REL_DIM}), got {cov.shape}")
    return cov


def bone_covariance_m2(cov_rel_m2: np.ndarray) -> np.ndarray:
    """Covariances ``(T, 20, 3, 3)``, m^2, of the 20 bone vectors: the diagonal ``3 x 3`` blocks
    of ``M Sigma M^T`` for ``Sigma = cov_rel_m2 (T, 60, 60)``, the covariance of the flat
    wrist-relative joints 1-20, and ``M`` :func:`wrist_relative_bone_map`. Block ``k`` is
    ``S_cc + S_pp - S_cp - S_pc`` of child ``c`` and parent ``p`` (``S_cc`` for a parent at
    the wrist)."""
    cov = _rel_cov(cov_rel_m2)
    bone = wrist_relative_bone_map()
    return _diagonal_blocks(bone @ cov @ bone.T)


@dataclass(frozen=True)
class TrackCoverage:
    """Coverage of a posterior over a track at one nominal ``level``.

    ``joint (20,)``: per joint 1-20, the share of scored frames whose joint lies in the
    level's ellipsoid; ``bone (20,)``: the same per bone vector (``topology.BONES`` order);
    ``joint_pooled``, ``bone_pooled``: over all scored frames x joints (bones);
    ``num_frames``: frames scored. NaN everywhere when no frame was scored.
    """

    level: float
    joint: np.ndarray
    bone: np.ndarray
    joint_pooled: float
    bone_pooled: float
    num_frames: int


def _mahalanobis_sq(values: np.ndarray, cov: np.ndarray, frames: np.ndarray, what: str):
    """``v^T S^-1 v (N, Q)`` for ``values (N, Q, 3)``, ``cov (N, Q, 3, 3)``; a covariance that is
    not positive definite raises ``ValueError`` naming its frame (``frames (N,)``)."""
    try:
        return joint_mahalanobis_sq(values, cov)
    except np.linalg.LinAlgError:
        worst = np.unravel_index(np.argmin(np.linalg.eigvalsh(cov)[..., 0]), cov.shape[:2])
        raise ValueError(
            f"cov_rel_m2: {what} {worst[1]} of frame {frames[worst[0]]} has a covariance that "
            "is not positive definite"
        ) from None


def track_coverage(
    gt_joints_m: np.ndarray,
    mean_rel_m: np.ndarray,
    cov_rel_m2: np.ndarray,
    level: float = 0.95,
    valid: np.ndarray | None = None,
) -> TrackCoverage:
    """Coverage of a fused posterior over a track: how often the truth lies in its ellipsoids.

    ``gt_joints_m (T, 21, 3)`` is the truth in the camera frame (made wrist-relative here);
    ``mean_rel_m (T, 20, 3)`` and ``cov_rel_m2 (T, 60, 60)`` the posterior of the
    wrist-relative joints 1-20 (flat joint-major). Joint ``j`` at frame ``t`` is covered when
    ``r^T S^-1 r <= chi2(3).ppf(level)``, ``r`` the mean minus the truth and ``S`` its ``3 x 3``
    block; bone ``k`` the same with ``r`` and ``S`` mapped by ``M``
    (:func:`wrist_relative_bone_map`, :func:`bone_covariance_m2`). Frames missing in any of the
    three arrays, or masked out by ``valid``, are left out; a calibrated posterior covers
    ``level`` of the rest within binomial error.
    """
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must lie in (0, 1), got {level}")
    gt = _track("gt_joints_m", gt_joints_m)
    mean = _track("mean_rel_m", mean_rel_m, joints=_NUM_REL)
    cov = _rel_cov(cov_rel_m2)
    present = present_frames(gt, mean, cov, valid=valid)
    frames = np.flatnonzero(present)
    if not len(frames):
        nan = np.full(_NUM_REL, np.nan)
        return TrackCoverage(level, nan, nan.copy(), float("nan"), float("nan"), 0)
    residual = mean[present] - root_align(gt[present])[:, 1:]  # (N, 20, 3)
    bone_residual = (residual.reshape(-1, _REL_DIM) @ wrist_relative_bone_map().T).reshape(
        residual.shape
    )
    joint_m2 = _mahalanobis_sq(residual, _diagonal_blocks(cov[present]), frames, "joint block")
    bone_m2 = _mahalanobis_sq(bone_residual, bone_covariance_m2(cov[present]), frames, "bone")
    bound = stats.chi2.ppf(level, JOINT_DIM)
    joint_hit, bone_hit = joint_m2 <= bound, bone_m2 <= bound
    return TrackCoverage(
        level=level,
        joint=joint_hit.mean(axis=0),
        bone=bone_hit.mean(axis=0),
        joint_pooled=float(joint_hit.mean()),
        bone_pooled=float(bone_hit.mean()),
        num_frames=len(frames),
    )


@dataclass(frozen=True)
class FrameHands:
    """The hands of one video frame: ``ids (K,)`` integers, unique in the frame (a ground-truth
    hand's identity, or a predicted track's id), ``is_right (K,)`` bool, and ``boxes_px (K, 4)``
    as ``x_min, y_min, x_max, y_max`` in pixels. ``K = 0`` for a frame without hands."""

    ids: np.ndarray
    is_right: np.ndarray
    boxes_px: np.ndarray

    def __post_init__(self):
        ids, is_right = np.asarray(self.ids), np.asarray(self.is_right)
        boxes = np.asarray(self.boxes_px, dtype=np.float64)
        if ids.size == 0:
            ids, is_right, boxes = np.zeros(0, np.int64), np.zeros(0, bool), boxes.reshape(0, 4)
        if ids.ndim != 1 or ids.dtype.kind not in "iu":
            raise ValueError(f"ids must be integers (K,), got {ids.dtype} {ids.shape}")
        if len(np.unique(ids)) != len(ids):
            raise ValueError(f"ids must be unique within a frame, got {ids.tolist()}")
        if is_right.dtype != bool or is_right.shape != ids.shape:
            got = f"{is_right.dtype} {is_right.shape}"
            raise ValueError(f"is_right must be bool {ids.shape}, got {got}")
        if boxes.shape != (len(ids), 4) or not np.isfinite(boxes).all():
            raise ValueError(f"boxes_px must be finite ({len(ids)}, 4), got {boxes.shape}")
        if (boxes[:, 2] < boxes[:, 0]).any() or (boxes[:, 3] < boxes[:, 1]).any():
            raise ValueError("boxes_px must be x_min, y_min, x_max, y_max with max >= min")
        object.__setattr__(self, "ids", ids)
        object.__setattr__(self, "is_right", is_right)
        object.__setattr__(self, "boxes_px", boxes)


@dataclass(frozen=True)
class IdentityMetrics:
    """Identity and side counts of a video (CLEAR-MOT's counts, plus sides).

    ``num_gt``, ``num_pred``: ground-truth and predicted hands summed over frames;
    ``matches``: matched pairs; ``misses``: ground-truth hands left unmatched; ``false_hands``:
    predicted hands left unmatched; ``id_switches``: matches whose predicted id differs from
    the one the ground-truth hand had at its previous match; ``side_flips``: changes of side
    of a predicted track between its successive frames; ``side_errors``: matches whose
    predicted side differs from the truth's.
    """

    num_frames: int
    num_gt: int
    num_pred: int
    matches: int
    misses: int
    false_hands: int
    id_switches: int
    side_flips: int
    side_errors: int

    @property
    def mota(self) -> float:
        """CLEAR-MOT accuracy ``1 - (misses + false_hands + id_switches) / num_gt`` (NaN
        without ground-truth hands)."""
        if self.num_gt == 0:
            return float("nan")
        return 1.0 - (self.misses + self.false_hands + self.id_switches) / self.num_gt

    @property
    def side_error_rate(self) -> float:
        """``side_errors / matches`` (NaN without matches)."""
        return self.side_errors / self.matches if self.matches else float("nan")


def _match_frame(
    gt: FrameHands, pred: FrameHands, last: dict[int, int], iou_threshold: float
) -> list[tuple[int, int]]:
    """CLEAR-MOT's correspondences ``(gt index, pred index)`` of one frame: first every
    ground-truth hand keeps the predicted id of its previous match where that hand is still
    within the threshold, then the Hungarian assignment (maximal number of pairs, then maximal
    total IoU) over the rest, pairs below the threshold dropped."""
    iou = box_iou(gt.boxes_px, pred.boxes_px)
    allowed = iou >= iou_threshold
    gt_free, pred_free = np.ones(len(gt.ids), bool), np.ones(len(pred.ids), bool)
    where = {int(pid): j for j, pid in enumerate(pred.ids)}
    pairs = []
    for i, gid in enumerate(gt.ids.tolist()):
        j = where.get(last.get(gid, -1))
        if j is not None and pred_free[j] and allowed[i, j]:
            pairs.append((i, j))
            gt_free[i] = pred_free[j] = False
    rows, cols = np.flatnonzero(gt_free), np.flatnonzero(pred_free)
    if len(rows) and len(cols):
        sub = np.ix_(rows, cols)
        # a disallowed pair costs more than any set of allowed ones (each costs 1 - IoU < 1)
        cost = np.where(allowed[sub], 1.0 - iou[sub], min(len(rows), len(cols)) + 1.0)
        for a, b in zip(*linear_sum_assignment(cost), strict=True):
            if allowed[sub][a, b]:
                pairs.append((int(rows[a]), int(cols[b])))
    return pairs


def identity_metrics(
    gt_hands: Sequence[FrameHands],
    pred_hands: Sequence[FrameHands],
    iou_threshold: float = IOU_THRESHOLD,
) -> IdentityMetrics:
    """Identity and side metrics of a video, ``gt_hands`` and ``pred_hands`` one
    :class:`FrameHands` per frame (the same number of frames; a frame without hands is empty).

    Per frame, ground-truth and predicted hands are matched on box IoU, a pair allowed when
    ``IoU >= iou_threshold``, the CLEAR-MOT way (Bernardin and Stiefelhagen 2008, as
    py-motmetrics does): a ground-truth hand whose previous match's predicted id is in the
    frame and still allowed keeps it; the others go to the Hungarian assignment
    (``scipy.optimize.linear_sum_assignment``: the most pairs, then the largest total IoU).
    An ID switch is a match to a predicted id other than the hand's previous match, however
    many frames ago that was. Sides are compared per match (``side_errors``) and along each
    predicted track (``side_flips``, between the frames where the track appears).
    """
    if len(gt_hands) != len(pred_hands):
        raise ValueError(f"gt_hands has {len(gt_hands)} frames, pred_hands {len(pred_hands)}")
    if not 0.0 < iou_threshold <= 1.0:
        raise ValueError(f"iou_threshold must lie in (0, 1], got {iou_threshold}")
    last_match: dict[int, int] = {}
    last_side: dict[int, bool] = {}
    num_gt = sum(len(frame.ids) for frame in gt_hands)
    num_pred = sum(len(frame.ids) for frame in pred_hands)
    matches = switches = flips = side_errors = 0
    for gt, pred in zip(gt_hands, pred_hands, strict=True):
        for pid, right in zip(pred.ids.tolist(), pred.is_right.tolist(), strict=True):
            flips += int(pid in last_side and last_side[pid] != right)
            last_side[pid] = right
        pairs = _match_frame(gt, pred, last_match, iou_threshold)
        for i, j in pairs:
            gid, pid = int(gt.ids[i]), int(pred.ids[j])
            switches += int(gid in last_match and last_match[gid] != pid)
            last_match[gid] = pid
            side_errors += int(gt.is_right[i] != pred.is_right[j])
        matches += len(pairs)
    return IdentityMetrics(
        num_frames=len(gt_hands),
        num_gt=num_gt,
        num_pred=num_pred,
        matches=matches,
        misses=num_gt - matches,
        false_hands=num_pred - matches,
        id_switches=switches,
        side_flips=flips,
        side_errors=side_errors,
    )
