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

The methods: per frame (no fusion; the tree's, and Diagonal's for reference); the 1 euro
filter with MediaPipe's pose settings and with the best settings on validation;
Savitzky-Golay (offline); and the Kalman model of :mod:`handuq.temporal` with five observation
covariances: a constant one (the covariance of the validation residuals: fusion without
uncertainty), Diagonal's, the kinematic tree's per-joint blocks, the tree's full covariance,
and the tree's full covariance plus the constant one (a floor for the error the head does not
predict on video).
"""

from __future__ import annotations

import copy
import multiprocessing
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

from handuq.data.sequences import sequence_labels
from handuq.evaluation.temporal import frame_rr_mpjpe_mm
from handuq.evaluation.tracks import evaluate_tracks, load_sequence_labels
from handuq.fileio import read_json
from handuq.geometry import box_iou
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
    "TrackTrace",
    "VideoTracks",
    "fit_motion",
    "scored_output",
    "study",
    "track_split",
    "track_trace",
]

REL_DIM = (NUM_JOINTS - 1) * JOINT_DIM
MATCH_IOU = 0.3
# method -> (checkpoint, observation covariance, smoother); baselines have no covariance
METHODS: dict[str, tuple[str, str, str]] = {
    "per_frame": ("tree", "none", "none"),
    "per_frame_diagonal": ("diagonal", "none", "none"),
    "one_euro_mediapipe": ("tree", "none", "causal"),
    "one_euro_tuned": ("tree", "none", "causal"),
    "savgol_tuned": ("tree", "none", "offline"),
    **{f"kalman_{cov}_{mode}": (ckpt, cov, mode)
       for mode in ("causal", "offline")
       for ckpt, cov in (("tree", "constant"), ("diagonal", "diagonal"), ("tree", "blocks"),
                         ("tree", "full"), ("tree", "full_floor"))},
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
    """A predicted track's consecutive frames matched to one true hand (for fitting): the
    frames' indices ``frames (T,)`` and the true hand's index ``hand`` in the labels."""

    time_s: np.ndarray
    hands: list[TrackedHand]
    truth_m: np.ndarray  # (T, 21, 3)
    frames: np.ndarray  # (T,) int
    hand: int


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
                            labels["joints_m"][ts, gt], ts, gt))  # fmt: skip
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
    elif kind == "full_floor":  # the head's covariance plus the validation residuals'
        assert constant is not None
        rel_cov = rel_cov + constant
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


def truth_noise(train_labels: Sequence[dict[str, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """``q`` of the hand ``(60,)`` and of the wrist ``(3,)``: the acceleration noise of the
    training labels' true trajectories (every run of at least 4 frames of a hand)."""
    hand_tracks, wrist_tracks = [], []
    for labels in train_labels:
        for k in range(labels["present"].shape[1]):
            frames = np.flatnonzero(labels["present"][:, k])
            for part in np.split(frames, np.flatnonzero(np.diff(frames) != 1) + 1):
                if len(part) < 4:
                    continue
                joints = labels["joints_m"][part, k]
                rel = (joints[:, 1:] - joints[:, :1]).reshape(len(part), -1)
                hand_tracks.append((labels["time_s"][part], rel))
                wrist_tracks.append((labels["time_s"][part], joints[:, ROOT_JOINT]))
    return fit_acceleration_noise(hand_tracks), fit_acceleration_noise(wrist_tracks)


def validation_tracks(runs: list[_Run], kind: str, constant: np.ndarray | None) -> tuple:
    """The validation ``runs`` as :func:`~handuq.temporal.motion.fit_observation_model` takes
    them, with the observation covariance ``kind``: ``(hand, wrist)`` lists of ``(time_s,
    observations, obs_cov, truth)``."""
    hand_val, wrist_val = [], []
    for run in runs:
        rel, rel_cov, wrist, wrist_cov = _observations(run.hands, kind, constant)
        truth = (run.truth_m[:, 1:] - run.truth_m[:, :1]).reshape(len(rel), -1)
        hand_val.append((run.time_s, rel, rel_cov, truth))
        wrist_val.append((run.time_s, wrist, wrist_cov, run.truth_m[:, ROOT_JOINT]))
    return hand_val, wrist_val


def fit_motion(q: tuple[np.ndarray, np.ndarray], tracks: tuple, mode: str) -> TrackMotion:
    """Stage 2 for one Kalman method: the hand's and the wrist's observation models fitted on
    :func:`validation_tracks`' ``tracks`` with :func:`truth_noise`'s ``q``."""
    (q_hand, q_wrist), (hand_val, wrist_val) = q, tracks
    hand = fit_observation_model(hand_val, q_hand, mode=mode)
    return TrackMotion(hand, fit_observation_model(wrist_val, q_wrist, mode=mode))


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
        if method.startswith("per_frame"):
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


def scored_output(pooled: dict[str, Any]) -> dict[str, Any]:
    """A method's scores (``StudyResult.metrics[method]``) of its output: the fused one, or
    the model's own for no fusion (``{}`` where no hand was scored)."""
    return pooled.get("fused") or pooled.get("raw") or {}


def _joints(hands: list[TrackedHand]) -> np.ndarray:
    """``(T, 63)`` the hands' predicted camera-frame joints."""
    return np.stack([h.prediction.joints_m for h in hands]).reshape(len(hands), -1)


def study(
    seq_root: Path,
    tracked: dict[str, dict[str, list[VideoTracks]]],
    out: Path,
    methods: Sequence[str] = tuple(METHODS),
    progress: Callable[[str], None] | None = None,
    workers: int = 1,
) -> StudyResult:
    """Stages 2 and 3. ``tracked[checkpoint][split]``: :func:`track_split`'s videos for the
    checkpoints ``tree`` and ``diagonal`` and the splits ``validation`` and ``evaluation``.
    Writes each method's tracks into ``out/method/`` and returns the scores. ``workers > 1``
    fits the Kalman methods in that many processes (each fit is one thread)."""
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
    q = truth_noise(train_labels)
    kalman = [m for m in methods if m.startswith("kalman_")]
    jobs = {m: (q, validation_tracks(runs[METHODS[m][0]], METHODS[m][1], constant), METHODS[m][2])
            for m in kalman}  # fmt: skip
    motions: dict[str, TrackMotion] = {}
    metrics: dict[str, dict[str, Any]] = {}
    # spawned: the parent has run torch, whose thread pools a fork would copy mid-state
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max(1, workers), mp_context=context) as pool:
        fits = {m: pool.submit(fit_motion, *job) for m, job in jobs.items()} if workers > 1 else {}
        for method in methods:
            ckpt, _, _ = METHODS[method]
            motion = None
            if method in jobs:
                motion = fits[method].result() if fits else fit_motion(*jobs[method])
                motions[method] = motion
            folder = out / method
            for video in tracked[ckpt]["evaluation"]:
                fused = fuse_video(video, method, motion, settings.get(method), constant)
                write_tracks(fused, folder)
            metrics[method] = evaluate_tracks(seq_root, "evaluation", folder)["pooled"]
            if progress is not None:
                progress(method)
    return StudyResult(metrics, settings, motions)


# --------------------------------------------------------------------------- one track


@dataclass
class TrackTrace:
    """One held-out track through its video, per frame (``T`` frames matched to one true
    hand): ``frames (T,)`` their indices, ``error_mm`` the RR-MPJPE and ``sigma_mm`` the
    predicted sigma (sqrt of the mean trace over joints 1-20 of the wrist-relative
    covariance), each ``{"per_frame": (T,), "fused": (T,)}``, and the labels' ``corrupted``
    and ``occluded`` flags ``(T,)``. ``fused``: the whole video with the fusion's hands."""

    video: str
    track_id: int
    method: str
    frames: np.ndarray
    error_mm: dict[str, np.ndarray]
    sigma_mm: dict[str, np.ndarray]
    corrupted: np.ndarray
    occluded: np.ndarray
    fused: VideoTracks

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready, without ``fused``."""
        return {
            "video": self.video, "track_id": self.track_id, "method": self.method,
            "frames": self.frames.tolist(),
            "error_mm": {k: v.tolist() for k, v in self.error_mm.items()},
            "sigma_mm": {k: v.tolist() for k, v in self.sigma_mm.items()},
            "corrupted": self.corrupted.tolist(), "occluded": self.occluded.tolist(),
        }  # fmt: skip


def _rel_sigma_mm(rel_cov_m2: np.ndarray) -> np.ndarray:
    """``(T,)`` sqrt of the mean trace over joints 1-20 of ``rel_cov_m2 (T, 60, 60)``, mm."""
    return 1e3 * np.sqrt(np.trace(rel_cov_m2, axis1=-2, axis2=-1) / (NUM_JOINTS - 1))


def _pick_run(
    seq_root: Path, videos: Sequence[VideoTracks]
) -> tuple[VideoTracks, dict[str, np.ndarray], _Run] | None:
    """The longest run (:func:`matched_runs`) with corrupted frames of the held-out
    ``videos``, else the longest; ``None`` where no hand was matched."""
    candidates = []
    for video in videos:
        labels = sequence_labels(seq_root / "evaluation" / f"{video.name}.npz")  # all labels
        for run in matched_runs(video, labels):
            corrupted = bool(labels["corrupted"][run.frames, run.hand].any())
            candidates.append(((corrupted, len(run.frames)), video, labels, run))
    if not candidates:
        return None
    _, video, labels, run = max(candidates, key=lambda candidate: candidate[0])
    return video, labels, run


def track_trace(
    seq_root: Path, videos: Sequence[VideoTracks], method: str, motion: TrackMotion
) -> TrackTrace | None:
    """The per-frame output against Kalman ``method``'s fusion (with ``motion``; not the
    constant covariance) on the held-out track of :func:`_pick_run`."""
    picked = _pick_run(seq_root, videos)
    if picked is None:
        return None
    video, labels, run = picked
    fused = fuse_video(video, method, motion, None, None)
    by_frame = {(h.frame_index, h.track_id): h for hands in fused.frames for h in hands}
    smoothed = [by_frame[h.frame_index, h.track_id] for h in run.hands]
    joints = np.stack([h.prediction.joints_m for h in run.hands])
    _, rel_cov = wrist_relative(joints, np.stack([h.prediction.cov_m2 for h in run.hands]))
    fused_joints = np.stack([h.fused_joints_m for h in smoothed])
    fused_rel_cov = np.stack([h.fused_rel_cov_m2 for h in smoothed])
    return TrackTrace(
        video.name, run.hands[0].track_id, method, run.frames,
        {"per_frame": frame_rr_mpjpe_mm(run.truth_m, joints),
         "fused": frame_rr_mpjpe_mm(run.truth_m, fused_joints)},
        {"per_frame": _rel_sigma_mm(rel_cov), "fused": _rel_sigma_mm(fused_rel_cov)},
        labels["corrupted"][run.frames, run.hand], labels["occluded"][run.frames, run.hand],
        fused,
    )  # fmt: skip
