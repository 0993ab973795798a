"""Follow every hand through a video and fuse each one over time with its predicted covariance:
the library side of ``handuq track``.

Example (live use: one frame at a time, the causal filter)::

    from handuq.inference.tracker import Tracker

    tracker = Tracker.from_checkpoint("handuq-wide-synth-tree", max_hands=2)
    for frame in frames:  # (H, W, 3) uint8 and its time stamp
        for hand in tracker.update(frame.rgb, frame.time_s):
            hand.track_id, hand.is_right, hand.fused_joints_m, hand.fused_joint_cov_m2

Pipeline, per frame:

1. Crops. Each live track's box follows its image patch from the previous frame
   (:func:`~handuq.inference.patch_tracking.follow_patch`, normalised cross-correlation; the
   model's own 2-D joints largely echo the crop they come from, so they cannot steer it), as
   MediaPipe's tracking crops the next frame from the current hand. The detector
   (:class:`~handuq.inference.detect.HandDetector`) runs on the first frame, on every frame
   while no hand is tracked, on the frame after a track ended, and every ``detect_every``
   frames; its hands are matched to the tracks by box IoU (Hungarian, at least
   :data:`MATCH_IOU`): a matched detection re-seats its track's box and votes on its side,
   an unmatched one (overlapping no track) starts a track while fewer than ``max_hands`` live.
2. The model (:class:`~handuq.inference.images.Predictor`, one batch for all tracks) gives each
   hand's joints and their full covariance, in float64 (:mod:`.outputs`).
3. A track ends when its box leaves the image (less than :data:`MIN_INSIDE` of it inside), when
   its patch is found nowhere (an NCC under :data:`MIN_PATCH_SCORE`), when
   no detection matched it at ``max_misses`` detection rounds in a row, or when it covers the
   same hand as an older track (box IoU over :data:`DUPLICATE_IOU`).
4. The side, decided over the track: a side vote in log-odds, whose sign is the track's side (so
   one frame's evidence does not flip the hand). Each matched detection adds its side's
   log-odds, at most :data:`DETECTOR_SIDE_CAP`; at a track's first :data:`SIDE_CHECK_FRAMES`
   frames and at each detection round the crop is also read as the other side, and the model's
   own uncertainty votes: ``model_side_weight * log(sigma_left^2 / sigma_right^2)`` (the mean
   per-joint variance of joints 1-20), since a crop mirrored to the wrong side is a hand the
   model has not seen (measured on synthetic front views: the model is surer of the true side in
   33 of 40 crops of still images and in 87 % of 142 video frames, where MediaPipe's handedness
   called 19 of 21 detected right palms "left"). A side given with a box is kept.
5. Fusion (:mod:`handuq.temporal`): the wrist-relative hand (joints 1-20 minus the wrist, 60
   coordinates) with the head's covariance pushed through the same map as the observation
   noise, and the wrist itself (3 coordinates, the wrist's covariance block) each through a
   :class:`~handuq.temporal.kalman.CausalFilter` of its :class:`~handuq.temporal.motion.
   MotionModel`. The fused joints are the fused wrist plus the fused wrist-relative hand; each
   fused joint's covariance is the sum of the two blocks (the two filters are independent).

Frames: with a known ``K`` the 3-D outputs are in its camera frame; without one, in HaMeR's
default camera for the frame size (:func:`handuq.geometry.default_intrinsics`), whose depth is
only the model's guess (the wrist-relative hand does not depend on it).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from handuq.geometry import box_iou, default_intrinsics, project_covariance, project_points
from handuq.inference.detect import HandDetector
from handuq.inference.images import HandBox, HandPrediction, Predictor, check_intrinsics
from handuq.inference.patch_tracking import follow_patch, grey
from handuq.temporal.kalman import CausalFilter
from handuq.temporal.motion import MotionModel, wrist_relative
from handuq.topology import JOINT_DIM, NUM_JOINTS, ROOT_JOINT
from handuq.weights import DEFAULT_CHECKPOINT

__all__ = [
    "DEFAULT_CHECKPOINT",
    "default_motion",
    "DEFAULT_DETECT_EVERY",
    "MATCH_IOU",
    "MAX_MISSES",
    "MIN_INSIDE",
    "SMOOTHERS",
    "TrackMotion",
    "TrackedHand",
    "Tracker",
    "set_fused",
]

DEFAULT_DETECT_EVERY = 10
MATCH_IOU = 0.2
MAX_MISSES = 6
DUPLICATE_IOU = 0.5
MODEL_SIDE_WEIGHT = 4.0  # log-odds per unit of log(sigma_left^2 / sigma_right^2)
DETECTOR_SIDE_CAP = 1.0  # the most log-odds one detection adds to a side vote
GIVEN_SIDE_LOGIT = 1e6  # a side given with a box is kept
SIDE_CHECK_FRAMES = 8  # a track's first frames read both ways, for the side vote
MIN_INSIDE = 0.3
MIN_PATCH_SCORE = 0.3  # below it the patch is not in the frame any more: the track ends
SMOOTHERS = ("causal", "offline", "none")
REL_DIM = (NUM_JOINTS - 1) * JOINT_DIM  # 60


@dataclass(frozen=True)
class TrackMotion:
    """The two motion models of a track: ``hand`` over the 60 wrist-relative coordinates and
    ``wrist`` over the wrist's 3 (:class:`~handuq.temporal.motion.MotionModel`)."""

    hand: MotionModel
    wrist: MotionModel

    def to_dict(self) -> dict:
        return {"hand": self.hand.to_dict(), "wrist": self.wrist.to_dict()}

    @classmethod
    def from_dict(cls, data: dict) -> TrackMotion:
        if not isinstance(data, dict) or set(data) != {"hand", "wrist"}:
            raise ValueError("a track motion model holds exactly 'hand' and 'wrist'")
        return cls(MotionModel.from_dict(data["hand"]), MotionModel.from_dict(data["wrist"]))


def default_motion(mode: str = "offline") -> TrackMotion:
    """The motion models fitted for :data:`DEFAULT_CHECKPOINT` and fusion ``mode``
    (``"offline"`` or ``"causal"``; its manifest's ``motion``), the defaults for any
    checkpoint (``benchmarks/RESULTS_tracking.md`` says how they were fitted)."""
    from handuq.weights import manifest

    fits = manifest(DEFAULT_CHECKPOINT)["motion"]
    if mode not in fits:
        raise ValueError(f"no motion model for mode {mode!r}; fitted: {sorted(fits)}")
    return TrackMotion.from_dict(fits[mode])


@dataclass
class TrackedHand:
    """One hand of one frame.

    ``prediction``: the model's own output for this frame (:class:`~handuq.inference.images.
    HandPrediction`, with ``cov_m2 (63, 63)``); ``detected``: a detection matched it this
    frame. The fused values (``None`` with ``smoother="none"``): ``fused_joints_m (21, 3)``,
    ``fused_joint_cov_m2 (21, 3, 3)``, ``fused_rel_m (60,)`` and ``fused_rel_cov_m2 (60, 60)``
    (the wrist-relative hand), ``fused_wrist_cov_m2 (3, 3)``, and their projections
    ``fused_joints_2d_px (21, 2)``, ``fused_joint_cov_2d_px2 (21, 2, 2)``.
    """

    frame_index: int
    time_s: float
    track_id: int
    is_right: bool
    detected: bool
    prediction: HandPrediction
    fused_joints_m: np.ndarray | None = None
    fused_joint_cov_m2: np.ndarray | None = None
    fused_rel_m: np.ndarray | None = None
    fused_rel_cov_m2: np.ndarray | None = None
    fused_wrist_cov_m2: np.ndarray | None = None
    fused_joints_2d_px: np.ndarray | None = None
    fused_joint_cov_2d_px2: np.ndarray | None = None

    @property
    def observation(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(rel (60,), rel_cov (60, 60), wrist (3,), wrist_cov (3, 3))`` of the prediction:
        what the fusion observes."""
        return _observation(self.prediction)


def _observation(
    prediction: HandPrediction,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    cov = prediction.cov_m2
    assert cov is not None
    [rel], [rel_cov] = wrist_relative(prediction.joints_m[None], cov[None])
    wrist = slice(ROOT_JOINT * JOINT_DIM, ROOT_JOINT * JOINT_DIM + JOINT_DIM)
    return rel, 0.5 * (rel_cov + rel_cov.T), prediction.joints_m[ROOT_JOINT], cov[wrist, wrist]


def _inside_fraction(box: np.ndarray, width: int, height: int) -> float:
    w = max(0.0, min(box[2], width - 0.5) - max(box[0], -0.5))
    h = max(0.0, min(box[3], height - 0.5) - max(box[1], -0.5))
    area = max((box[2] - box[0]) * (box[3] - box[1]), 1e-12)
    return w * h / area


@dataclass
class _Track:
    track_id: int
    box_xyxy_px: np.ndarray
    side_vote: float
    hand_filter: CausalFilter | None
    wrist_filter: CausalFilter | None
    misses: int = 0
    frames: int = 0
    patch_score: float = 1.0  # the patch tracking's last NCC

    @property
    def is_right(self) -> bool:
        return self.side_vote >= 0.0

    def vote(self, is_right: bool, probability: float, cap: float = DETECTOR_SIDE_CAP) -> None:
        """A detection's side, its log-odds capped at ``cap``."""
        p = min(max(probability, 1e-6), 1.0 - 1e-6)
        logit = min(math.log(p / (1.0 - p)), cap)
        self.add_logit(logit if is_right else -logit)

    def add_logit(self, logit: float) -> None:
        """Evidence for the right side (negative: for the left) in log-odds."""
        self.side_vote += logit


class Tracker:
    """Hands through a video, one frame at a time (see the module docstring).

    Args:
        predictor: the model on crops; detector: finds hands (``None``: ``boxes`` must seed
            the tracks through :meth:`update`).
        motion: the fusion's motion models; smoother: ``"causal"`` (fused values at each
            frame from frames up to it) or ``"none"`` (the model's per-frame output only;
            :meth:`update` never smooths offline: see :func:`handuq.temporal.kalman.rts_smoother`
            over a finished track's :attr:`TrackedHand.observation`).
        max_hands: the most hands tracked at once; detect_every: frames between detection
            rounds; K: ``(3, 3)`` intrinsics (``None``: HaMeR's default camera).
    """

    def __init__(
        self,
        predictor: Predictor,
        detector: HandDetector | None,
        motion: TrackMotion | None,
        smoother: str = "causal",
        max_hands: int = 2,
        detect_every: int = DEFAULT_DETECT_EVERY,
        K: np.ndarray | None = None,
        max_misses: int = MAX_MISSES,
        model_side_weight: float = MODEL_SIDE_WEIGHT,
    ) -> None:
        if smoother not in ("causal", "none"):
            raise ValueError(f"smoother must be 'causal' or 'none' per frame, got {smoother!r}")
        if smoother == "causal" and motion is None:
            raise ValueError("the causal smoother needs a motion model")
        if max_hands < 1 or detect_every < 1:
            raise ValueError("max_hands and detect_every must be at least 1")
        self.predictor = predictor
        self.detector = detector
        self.motion = motion
        self.smoother = smoother
        self.max_hands = int(max_hands)
        self.detect_every = int(detect_every)
        self.K = None if K is None else check_intrinsics(K)
        self.max_misses = int(max_misses)
        self.model_side_weight = float(model_side_weight)
        self._tracks: list[_Track] = []
        self._next_id = 0
        self._frame_index = -1
        self._last_detection = -(10**9)
        self._lost = True  # detect on the first frame
        self._grey: np.ndarray | None = None  # the previous frame, for the patch tracking
        self.sides: dict[int, bool] = {}  # track id -> its side as last decided

    @classmethod
    def from_checkpoint(
        cls,
        checkpoint: str | os.PathLike[str],
        motion: TrackMotion | None = None,
        **kwargs: object,
    ) -> Tracker:
        """A tracker on a checkpoint file or a shipped checkpoint's name, with the detector
        and, unless given, the motion models shipped with it."""
        from handuq.weights import resolve_checkpoint

        path = resolve_checkpoint(checkpoint)
        predictor = Predictor.from_checkpoint(path)
        max_hands = int(kwargs.pop("max_hands", 2))  # type: ignore[call-overload]
        detector = HandDetector(max_hands=max_hands)
        return cls(predictor, detector, motion or default_motion("causal"), max_hands=max_hands,
                   **kwargs)  # type: ignore[arg-type]  # fmt: skip

    @property
    def live_tracks(self) -> int:
        return len(self._tracks)

    def _camera(self, rgb: np.ndarray) -> np.ndarray:
        if self.K is not None:
            return self.K
        height, width = rgb.shape[:2]
        size = torch.tensor([width, height], dtype=torch.float64)
        return default_intrinsics(size).numpy()

    def _new_track(self, box: np.ndarray, side_logit: float) -> _Track:
        causal = self.smoother == "causal"
        track = _Track(
            self._next_id,
            np.asarray(box, dtype=np.float64),
            0.0,
            CausalFilter(self.motion.hand, REL_DIM) if causal and self.motion else None,
            CausalFilter(self.motion.wrist, JOINT_DIM) if causal and self.motion else None,
        )
        track.add_logit(side_logit)
        self._next_id += 1
        return track

    def update(
        self,
        rgb: np.ndarray,
        time_s: float,
        boxes: Sequence[HandBox] | None = None,
    ) -> list[TrackedHand]:
        """The hands of the next frame ``rgb (H, W, 3)`` uint8 at ``time_s`` (increasing).

        ``boxes``: hands to add as new tracks this frame (besides the detector's).
        """
        self._frame_index += 1
        index = self._frame_index
        height, width = rgb.shape[:2]
        detected: set[int] = set()
        due = (
            self._lost
            or not self._tracks  # nothing to follow: look for hands in every frame
            or index - self._last_detection >= self.detect_every
        )
        if self.detector is not None and due:
            detected = self._detection_round(rgb)
            self._last_detection, self._lost = index, False
        for box in boxes or ():
            if len(self._tracks) < self.max_hands:
                side = GIVEN_SIDE_LOGIT if box.is_right else -GIVEN_SIDE_LOGIT
                track = self._new_track(np.asarray(box.box_xyxy_px), side)
                self._tracks.append(track)
                detected.add(track.track_id)
        current = grey(rgb)
        if self._grey is not None and self._grey.shape == current.shape:
            for track in self._tracks:
                if track.track_id not in detected:
                    track.box_xyxy_px, track.patch_score = follow_patch(
                        self._grey, current, track.box_xyxy_px
                    )
        self._grey = current
        if not self._tracks:
            return []
        K = self._camera(rgb)
        both = [t.track_id in detected or t.frames < SIDE_CHECK_FRAMES for t in self._tracks]
        crops = [HandBox(tuple(t.box_xyxy_px), t.is_right) for t in self._tracks]
        crops += [HandBox(tuple(t.box_xyxy_px), not t.is_right)
                  for t, check in zip(self._tracks, both, strict=True) if check]  # fmt: skip
        [predictions] = self.predictor.predict([rgb], boxes=[crops], K=K, full_covariance=True)
        others = iter(predictions[len(self._tracks) :])
        chosen: list[tuple[_Track, HandPrediction]] = []
        for track, prediction, check in zip(self._tracks, predictions, both, strict=False):
            if check:  # the side the model is surer of votes (module docstring, step 4)
                other = next(others)
                right, left = (prediction, other) if track.is_right else (other, prediction)
                track.add_logit(self.model_side_weight * _log_sigma_ratio(left, right))
                prediction = right if track.is_right else left
            inside = _inside_fraction(track.box_xyxy_px, width, height)
            lost = track.patch_score < MIN_PATCH_SCORE or track.misses >= self.max_misses
            if inside < MIN_INSIDE or lost:
                continue
            track.frames += 1
            chosen.append((track, prediction))
        chosen = _without_duplicates(chosen)
        self._lost = len(chosen) < len(self._tracks)
        self._tracks = [track for track, _ in chosen]
        hands = []
        for track, prediction in chosen:
            self.sides[track.track_id] = track.is_right
            hand = TrackedHand(index, float(time_s), track.track_id, track.is_right,
                               track.track_id in detected, prediction)  # fmt: skip
            if track.hand_filter is not None and track.wrist_filter is not None:
                _fuse(hand, track.hand_filter, track.wrist_filter, prediction.K)
            hands.append(hand)
        return hands

    def _detection_round(self, rgb: np.ndarray) -> set[int]:
        """Match the detector's hands to the tracks; returns the ids of the matched tracks."""
        assert self.detector is not None
        found = self.detector.detect(rgb)
        boxes = np.array([h.box_xyxy_px for h in found]).reshape(-1, 4)
        tracks = np.array([t.box_xyxy_px for t in self._tracks]).reshape(-1, 4)
        iou = box_iou(tracks, boxes)
        matched_tracks: set[int] = set()
        used: set[int] = set()
        if iou.size:
            rows, cols = linear_sum_assignment(-iou)
            for r, c in zip(rows, cols, strict=True):
                if iou[r, c] >= MATCH_IOU:
                    track, hand = self._tracks[r], found[c]
                    track.box_xyxy_px = np.asarray(hand.box_xyxy_px, dtype=np.float64)
                    track.vote(hand.is_right, hand.side_score)
                    track.misses = 0
                    matched_tracks.add(track.track_id)
                    used.add(c)
        for track in self._tracks:
            if track.track_id not in matched_tracks:
                track.misses += 1
        for c, hand in enumerate(found):
            overlaps = iou[:, c].max() if iou.size else 0.0
            if c in used or overlaps > 0.0 or len(self._tracks) >= self.max_hands:
                continue
            track = self._new_track(np.asarray(hand.box_xyxy_px), 0.0)
            track.vote(hand.is_right, hand.side_score)
            self._tracks.append(track)
            matched_tracks.add(track.track_id)
        return matched_tracks


def _log_sigma_ratio(left: HandPrediction, right: HandPrediction) -> float:
    """``log(sigma_left^2 / sigma_right^2)``, the mean per-joint variance over joints 1-20 of
    the same crop read as a left and as a right hand: positive when the model is surer of the
    right hand."""
    others = [j for j in range(NUM_JOINTS) if j != ROOT_JOINT]
    return float(np.log(left.uncertainty_m2[others].mean() / right.uncertainty_m2[others].mean()))


def _without_duplicates(
    chosen: list[tuple[_Track, HandPrediction]],
) -> list[tuple[_Track, HandPrediction]]:
    """Drop the younger of two tracks whose boxes overlap by more than :data:`DUPLICATE_IOU`
    (two tracks on one hand)."""
    boxes = np.array([t.box_xyxy_px for t, _ in chosen]).reshape(-1, 4)
    iou = box_iou(boxes, boxes)
    keep = []
    for i, (track, _) in enumerate(chosen):
        older = [j for j, (t, _) in enumerate(chosen) if t.track_id < track.track_id]
        if not any(iou[i, j] > DUPLICATE_IOU for j in older):
            keep.append(chosen[i])
    return keep


def _tight_box(points_px: np.ndarray) -> np.ndarray:
    return np.concatenate([points_px.min(0), points_px.max(0)])


def _fuse(hand: TrackedHand, hand_filter: CausalFilter, wrist_filter: CausalFilter,
          K: np.ndarray) -> None:  # fmt: skip
    """The causal filters' posterior at this frame, written into ``hand``."""
    rel, rel_cov, wrist, wrist_cov = hand.observation
    rel_mean, rel_post = hand_filter.update(hand.time_s, rel, rel_cov)
    wrist_mean, wrist_post = wrist_filter.update(hand.time_s, wrist, wrist_cov)
    set_fused(hand, rel_mean, rel_post, wrist_mean, wrist_post, K)


def set_fused(
    hand: TrackedHand,
    rel_m: np.ndarray,
    rel_cov_m2: np.ndarray,
    wrist_m: np.ndarray,
    wrist_cov_m2: np.ndarray,
    K: np.ndarray,
) -> None:
    """Write a fused posterior (wrist-relative ``rel_m (60,)``, ``rel_cov_m2 (60, 60)``; wrist
    ``wrist_m (3,)``, ``wrist_cov_m2 (3, 3)``) into ``hand`` as joints, blocks and projections."""
    joints = np.empty((NUM_JOINTS, JOINT_DIM))
    joints[ROOT_JOINT] = wrist_m
    others = [j for j in range(NUM_JOINTS) if j != ROOT_JOINT]
    joints[others] = wrist_m + rel_m.reshape(-1, JOINT_DIM)
    blocks = np.empty((NUM_JOINTS, JOINT_DIM, JOINT_DIM))
    blocks[ROOT_JOINT] = wrist_cov_m2
    for k, j in enumerate(others):
        s = slice(JOINT_DIM * k, JOINT_DIM * k + JOINT_DIM)
        blocks[j] = wrist_cov_m2 + rel_cov_m2[s, s]
    hand.fused_joints_m, hand.fused_joint_cov_m2 = joints, blocks
    hand.fused_rel_m, hand.fused_rel_cov_m2, hand.fused_wrist_cov_m2 = (
        rel_m,
        rel_cov_m2,
        wrist_cov_m2,
    )
    points, K64 = torch.from_numpy(joints), torch.as_tensor(K, dtype=torch.float64)
    hand.fused_joints_2d_px = project_points(points, K64).numpy()
    hand.fused_joint_cov_2d_px2 = project_covariance(points, torch.from_numpy(blocks), K64).numpy()
