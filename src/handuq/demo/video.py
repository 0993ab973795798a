"""Hands in video: the side-by-side study of temporal fusion on synthetic sequences with ground
truth (``make demo``'s "Hands in video" table and ``benchmarks/track_study.py``).

Stages (every number from the same per-frame predictions of each checkpoint):

1. **Track** every validation and held-out video with each checkpoint, without fusion
   (:class:`~handuq.inference.tracker.Tracker`, ``smoother="none"``, the labels' camera).
2. **Fit** on the training labels the white-noise acceleration of the true wrist-relative
   hand and wrist (:func:`~handuq.temporal.motion.fit_acceleration_noise`); on the validation
   videos each fusion's observation scale and persistent offset, causal and offline apart
   (:func:`~handuq.temporal.motion.fit_observation_model`, on the predicted tracks' runs matched
   to one true hand), and the baselines' settings (1 euro, Savitzky-Golay).
3. **Fuse** every held-out track with each method of :data:`METHODS` and score it with
   :func:`~handuq.evaluation.tracks.evaluate_tracks` (the tracks written as ``handuq track``
   writes them, so the command's own scorer reads them).

The methods: per frame (no fusion); the 1 euro filter with MediaPipe's pose settings and with
the best settings on validation; Savitzky-Golay (offline); and the Kalman model of
:mod:`handuq.temporal` with four observation covariances: a constant one (the covariance of the
validation residuals: fusion without uncertainty), Diagonal's, the kinematic tree's per-joint
blocks and the tree's full covariance.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

from handuq.evaluation.temporal import box_iou
from handuq.evaluation.tracks import evaluate_tracks, load_sequence_labels
from handuq.fileio import read_json
from handuq.inference.images import Predictor
from handuq.inference.track_output import TrackOutputs
from handuq.inference.tracker import DEFAULT_DETECT_EVERY, TrackedHand, Tracker, TrackMotion
from handuq.inference.video import open_frames
from handuq.temporal.baselines import (
    MEDIAPIPE_ONE_EURO,
    one_euro_filter,
    savgol_smooth,
    tune_one_euro,
    tune_savgol,
)
from handuq.temporal.kalman import kalman_filter
from handuq.temporal.motion import (
    fit_acceleration_noise,
    fit_observation_model,
    wrist_relative,
)
from handuq.topology import JOINT_DIM, NUM_JOINTS, ROOT_JOINT

__all__ = [
    "METHODS",
    "VideoTracks",
    "fit_motion",
    "study",
    "track_split",
]

REL_DIM = (NUM_JOINTS - 1) * JOINT_DIM
MATCH_IOU = 0.3
# method -> (checkpoint, observation covariance, smoother); baselines have no covariance
METHODS: dict[str, tuple[str, str, str]] = {
    "per_frame": ("tree", "none", "none"),
    "one_euro_mediapipe": ("tree", "none", "causal"),
    "one_euro_tuned": ("tree", "none", "causal"),
    "savgol_tuned": ("tree", "none", "offline"),
    **{f"kalman_{cov}_{mode}": (ckpt, cov, mode)
       for mode in ("causal", "offline")
       for ckpt, cov in (("tree", "constant"), ("diagonal", "diagonal"), ("tree", "blocks"),
                         ("tree", "full"))},
}  # fmt: skip


@dataclass
class VideoTracks:
    """One video's per-frame hands (``frames[i]``: the hands of frame ``i``) and its size."""

    name: str
    frames: list[list[TrackedHand]]
    time_s: np.ndarray
    size_wh: tuple[int, int]
    fps: float


def track_split(
    predictor: Predictor,
    detector: object,
    seq_root: Path,
    split: str,
    names: Sequence[str] | None = None,
    detect_every: int = DEFAULT_DETECT_EVERY,
    progress: Callable[[str], None] | None = None,
) -> list[VideoTracks]:
    """Stage 1: every video of ``split`` tracked without fusion, with its labels' camera."""
    manifest = read_json(seq_root / "sequences.json")
    out = []
    for name in names or manifest["splits"][split]:
        labels = load_sequence_labels(seq_root / split / f"{name}.npz")
        tracker = Tracker(predictor, detector, None, smoother="none", max_hands=2,  # type: ignore[arg-type]
                          detect_every=detect_every, K=labels["K"])  # fmt: skip
        frames = []
        with open_frames(seq_root / split / f"{name}.mp4") as video:
            for frame in video:
                frames.append(tracker.update(frame.rgb, frame.time_s))
            size = (video.width, video.height)
            fps = video.fps
        out.append(VideoTracks(name, frames, labels["time_s"], size, fps))
        if progress is not None:
            progress(name)
    return out


# --------------------------------------------------------------------------- matching


@dataclass
class _Run:
    """A predicted track's consecutive frames matched to one true hand (for fitting)."""

    time_s: np.ndarray
    hands: list[TrackedHand]
    truth_m: np.ndarray  # (T, 21, 3)


def _tight(points_px: np.ndarray) -> np.ndarray:
    return np.concatenate([points_px.min(0), points_px.max(0)])


def matched_runs(video: VideoTracks, labels: dict[str, np.ndarray]) -> list[_Run]:
    """Each predicted track split into runs of frames matched (box IoU >= 0.3, Hungarian) to
    one true hand."""
    runs: dict[tuple[int, int], list[tuple[int, TrackedHand]]] = {}
    for t, hands in enumerate(video.frames):
        present = np.flatnonzero(labels["present"][t])
        if not hands or not len(present):
            continue
        pred = np.stack([_tight(h.prediction.joints_2d_px) for h in hands])
        iou = box_iou(pred, labels["box_xyxy_px"][t, present])
        rows, cols = linear_sum_assignment(-iou)
        for r, c in zip(rows, cols, strict=True):
            if iou[r, c] >= MATCH_IOU:
                runs.setdefault((hands[r].track_id, int(present[c])), []).append((t, hands[r]))
    out = []
    for (_, gt), items in runs.items():
        frames = np.array([t for t, _ in items])
        cuts = np.flatnonzero(np.diff(frames) != 1) + 1
        for part in np.split(np.arange(len(items)), cuts):
            if len(part) < 3:
                continue
            ts = frames[part]
            out.append(_Run(video.time_s[ts], [items[k][1] for k in part],
                            labels["joints_m"][ts, gt]))  # fmt: skip
    return out


# --------------------------------------------------------------------------- covariances


def _observations(hands: list[TrackedHand], kind: str, constant: np.ndarray | None) -> tuple:
    """``(rel (T, 60), rel_cov (T, 60, 60), wrist (T, 3), wrist_cov (T, 3, 3))`` of a track
    with its observation covariance of ``kind``."""
    joints = np.stack([h.prediction.joints_m for h in hands])
    cov = np.stack([h.prediction.cov_m2 for h in hands])
    rel, rel_cov = wrist_relative(joints, cov)
    wrist = joints[:, ROOT_JOINT]
    wrist_cov = cov[:, :JOINT_DIM, :JOINT_DIM]
    if kind == "blocks":
        mask = np.kron(np.eye(NUM_JOINTS - 1), np.ones((JOINT_DIM, JOINT_DIM)))
        rel_cov = rel_cov * mask
    elif kind == "constant":
        assert constant is not None
        rel_cov = np.broadcast_to(constant, rel_cov.shape).copy()
    return rel, rel_cov, wrist, wrist_cov


def residual_covariance(runs: list[_Run]) -> np.ndarray:
    """``(60, 60)`` the covariance of the wrist-relative residuals (prediction minus truth)
    over the runs' frames: the constant observation covariance fitted on validation."""
    residuals = []
    for run in runs:
        rel, _, _, _ = _observations(run.hands, "full", None)
        truth = (run.truth_m[:, 1:] - run.truth_m[:, :1]).reshape(len(rel), -1)
        residuals.append(rel - truth)
    stacked = np.concatenate(residuals)
    centred = stacked - stacked.mean(0)
    return centred.T @ centred / len(stacked) + 1e-10 * np.eye(REL_DIM)


def fit_motion(
    train_labels: Sequence[dict[str, np.ndarray]],
    runs: list[_Run],
    kind: str,
    mode: str,
    constant: np.ndarray | None = None,
) -> TrackMotion:
    """Stage 2 for one Kalman method: ``q`` from the training labels' true trajectories, the
    rest from the validation ``runs`` (their observations with covariance ``kind``)."""
    hand_tracks, wrist_tracks = [], []
    for labels in train_labels:
        for k in range(labels["present"].shape[1]):
            present = labels["present"][:, k]
            frames = np.flatnonzero(present)
            if len(frames) < 4:
                continue
            for part in np.split(frames, np.flatnonzero(np.diff(frames) != 1) + 1):
                if len(part) < 4:
                    continue
                joints = labels["joints_m"][part, k]
                rel = (joints[:, 1:] - joints[:, :1]).reshape(len(part), -1)
                hand_tracks.append((labels["time_s"][part], rel))
                wrist_tracks.append((labels["time_s"][part], joints[:, ROOT_JOINT]))
    q_hand = fit_acceleration_noise(hand_tracks)
    q_wrist = fit_acceleration_noise(wrist_tracks)
    hand_val, wrist_val = [], []
    for run in runs:
        rel, rel_cov, wrist, wrist_cov = _observations(run.hands, kind, constant)
        truth = (run.truth_m[:, 1:] - run.truth_m[:, :1]).reshape(len(rel), -1)
        hand_val.append((run.time_s, rel, rel_cov, truth))
        wrist_val.append((run.time_s, wrist, wrist_cov, run.truth_m[:, ROOT_JOINT]))
    hand = fit_observation_model(hand_val, q_hand, mode=mode)
    wrist = fit_observation_model(wrist_val, q_wrist, mode=mode)
    return TrackMotion(hand, wrist)


# --------------------------------------------------------------------------- fusion


def _tracks(video: VideoTracks) -> dict[int, list[TrackedHand]]:
    by_track: dict[int, list[TrackedHand]] = {}
    for hands in video.frames:
        for hand in hands:
            by_track.setdefault(hand.track_id, []).append(hand)
    return by_track


def _set_joints(hand: TrackedHand, joints_m: np.ndarray) -> None:
    """Fused joints without a covariance (a baseline)."""
    hand.fused_joints_m = joints_m
    hand.fused_joint_cov_m2 = hand.fused_rel_cov_m2 = hand.fused_wrist_cov_m2 = None
    hand.fused_joints_2d_px = hand.fused_joint_cov_2d_px2 = None


def fuse_video(
    video: VideoTracks,
    method: str,
    motion: TrackMotion | None,
    settings: dict[str, Any] | None,
    constant: np.ndarray | None,
) -> VideoTracks:
    """A copy of ``video`` whose hands carry ``method``'s fused values."""
    fused = copy.deepcopy(video)
    _, kind, mode = METHODS[method]
    for hands in _tracks(fused).values():
        time_s = np.array([h.time_s for h in hands])
        joints = _joints(hands)
        if method == "per_frame":
            continue
        if method.startswith("one_euro"):
            params = MEDIAPIPE_ONE_EURO if method == "one_euro_mediapipe" else settings
            smoothed = one_euro_filter(time_s, joints, **params)  # type: ignore[arg-type]
        elif method == "savgol_tuned":
            smoothed = savgol_smooth(joints, **settings)  # type: ignore[arg-type]
        else:
            assert motion is not None
            _fuse_kalman(hands, kind, mode, motion, constant)
            continue
        for hand, values in zip(hands, smoothed.reshape(len(hands), NUM_JOINTS, JOINT_DIM),
                                strict=True):  # fmt: skip
            _set_joints(hand, values)
    return fused


def _fuse_kalman(hands: list[TrackedHand], kind: str, mode: str, motion: TrackMotion,
                 constant: np.ndarray | None) -> None:  # fmt: skip
    from handuq.inference.tracker import set_fused
    from handuq.temporal.kalman import rts_smoother

    time_s = np.array([h.time_s for h in hands])
    rel, rel_cov, wrist, wrist_cov = _observations(hands, kind, constant)
    fuse = kalman_filter if mode == "causal" else rts_smoother
    hand_post = fuse(time_s, rel, rel_cov, motion.hand)
    wrist_post = fuse(time_s, wrist, wrist_cov, motion.wrist)
    for t, hand in enumerate(hands):
        set_fused(hand, hand_post.mean[t], hand_post.cov[t], wrist_post.mean[t],
                  wrist_post.cov[t], hand.prediction.K)  # fmt: skip


def write_tracks(video: VideoTracks, out: Path) -> None:
    """``out/{name}.jsonl`` (and its summary) as ``handuq track --full-covariance`` writes."""
    outputs = TrackOutputs(out, video.name, video.size_wh, video.fps, {"video": video.name},
                           full_covariance=True, overlay=False)  # fmt: skip
    with outputs:
        for index, hands in enumerate(video.frames):
            sides = {h.track_id: h.is_right for h in hands}
            outputs.write(index, float(video.time_s[index]), np.zeros((1, 1, 3), np.uint8),
                          hands, sides)  # fmt: skip


# --------------------------------------------------------------------------- the study


@dataclass
class StudyResult:
    """Per method: the pooled metrics of :func:`evaluate_tracks` on the held-out videos
    (``metrics[method]``), the fitted settings and motion models."""

    metrics: dict[str, dict[str, Any]]
    settings: dict[str, Any]
    motions: dict[str, TrackMotion]


def _joints(hands: list[TrackedHand]) -> np.ndarray:
    """``(T, 63)`` the hands' predicted camera-frame joints."""
    return np.stack([h.prediction.joints_m for h in hands]).reshape(len(hands), -1)


def study(
    seq_root: Path,
    tracked: dict[str, dict[str, list[VideoTracks]]],
    out: Path,
    methods: Sequence[str] = tuple(METHODS),
    progress: Callable[[str], None] | None = None,
) -> StudyResult:
    """Stages 2 and 3. ``tracked[checkpoint][split]``: :func:`track_split`'s videos for the
    checkpoints ``tree`` and ``diagonal`` and the splits ``validation`` and ``evaluation``.
    Writes each method's tracks into ``out/method/`` and returns the scores."""
    manifest = read_json(seq_root / "sequences.json")
    train_labels = [load_sequence_labels(seq_root / "training" / f"{name}.npz")
                    for name in manifest["splits"]["training"]]  # fmt: skip
    runs = {
        ckpt: [run for video in splits["validation"]
               for run in matched_runs(video, load_sequence_labels(
                   seq_root / "validation" / f"{video.name}.npz"))]
        for ckpt, splits in tracked.items()
    }  # fmt: skip
    constant = residual_covariance(runs["tree"])
    settings: dict[str, Any] = {"one_euro_mediapipe": dict(MEDIAPIPE_ONE_EURO)}
    baseline_runs = [
        (run.time_s, _joints(run.hands), run.truth_m.reshape(len(run.hands), -1))
        for run in runs["tree"]
    ]
    if "one_euro_tuned" in methods:
        settings["one_euro_tuned"], _ = tune_one_euro(baseline_runs)
    if "savgol_tuned" in methods:
        settings["savgol_tuned"], _ = tune_savgol(baseline_runs)
    motions: dict[str, TrackMotion] = {}
    metrics: dict[str, dict[str, Any]] = {}
    for method in methods:
        ckpt, kind, mode = METHODS[method]
        motion = None
        if method.startswith("kalman_"):
            motion = fit_motion(train_labels, runs[ckpt], kind, mode, constant)
            motions[method] = motion
        folder = out / method
        for video in tracked[ckpt]["evaluation"]:
            write_tracks(fuse_video(video, method, motion, settings.get(method), constant), folder)
        metrics[method] = evaluate_tracks(seq_root, "evaluation", folder)["pooled"]
        if progress is not None:
            progress(method)
    return StudyResult(metrics, settings, motions)
