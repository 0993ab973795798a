"""What ``handuq track`` writes for one video, and the offline smoother over finished tracks.

Per video ``STEM`` (schema in ``docs/predict.md``, "Hands in video")::

    OUT/STEM.jsonl        one line per frame: {"frame", "time_s", "hands": [...]}, each hand
                          with its track id, side, crop box, the model's joints and covariances
                          and the fused ones (the wrist-relative hand's 60 x 60 covariance and
                          the raw 63 x 63 with --full-covariance)
    OUT/STEM.json         the summary: the video, the settings, each track (id, side, frames)
    OUT/STEM_overlay.mp4  the frames with each hand's fused 95 % ellipses, its id and side
    OUT/STEM_sigma.png    each track's sigma over time, per frame and fused

Each file is written to a temporary name and renamed when complete
(:func:`handuq.fileio.atomic_path`), so a stopped run leaves complete files for the frames it
finished, and no partial file under a final name.
"""

from __future__ import annotations

import contextlib
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import av
import numpy as np
from PIL import Image, ImageDraw

from handuq import signals
from handuq.fileio import atomic_path, json_bytes, write_json
from handuq.inference.detect import HandDetector
from handuq.inference.images import Predictor
from handuq.inference.limits import DEFAULT_MAX_PIXELS
from handuq.inference.overlay import ellipse_polygon
from handuq.inference.tracker import (
    DEFAULT_DETECT_EVERY,
    SMOOTHERS,
    TrackedHand,
    Tracker,
    TrackMotion,
    set_fused,
)
from handuq.inference.video import VideoDamaged, open_frames
from handuq.temporal.kalman import rts_smoother
from handuq.topology import BONES, ROOT_JOINT

__all__ = ["TrackOutputs", "hand_record", "smooth_offline", "track_video"]

TRACK_COLOURS = ((230, 80, 60), (60, 140, 230), (90, 200, 90), (230, 180, 40), (180, 90, 220))


def smooth_offline(hands: list[TrackedHand], motion: TrackMotion) -> None:
    """Rauch-Tung-Striebel over each track of ``hands`` (all frames of a video), written into
    every hand's fused fields."""
    by_track: dict[int, list[TrackedHand]] = {}
    for hand in hands:
        by_track.setdefault(hand.track_id, []).append(hand)
    for track in by_track.values():
        time_s = np.array([h.time_s for h in track])
        observed = [h.observation for h in track]
        rel, rel_cov, wrist, wrist_cov = (np.stack([o[k] for o in observed]) for k in range(4))
        fused_rel = rts_smoother(time_s, rel, rel_cov, motion.hand)
        fused_wrist = rts_smoother(time_s, wrist, wrist_cov, motion.wrist)
        for t, hand in enumerate(track):
            set_fused(hand, fused_rel.mean[t], fused_rel.cov[t], fused_wrist.mean[t],
                      fused_wrist.cov[t], hand.prediction.K)  # fmt: skip


def hand_record(hand: TrackedHand, is_right: bool, full_covariance: bool) -> dict[str, Any]:
    """One hand's JSON record (``is_right``: the side to report, the track's decided one)."""
    p = hand.prediction
    record: dict[str, Any] = {
        "track_id": hand.track_id,
        "side": "right" if is_right else "left",
        "is_right": is_right,
        "detected": hand.detected,
        "box_xyxy_px": p.box_xyxy_px,
        "K": p.K,
        "joints_m": p.joints_m,
        "joint_cov_m2": p.joint_cov_m2,
        "joints_2d_px": p.joints_2d_px,
    }
    fused = {
        "fused_joints_m": hand.fused_joints_m,
        "fused_joint_cov_m2": hand.fused_joint_cov_m2,
        "fused_joints_2d_px": hand.fused_joints_2d_px,
        "fused_joint_cov_2d_px2": hand.fused_joint_cov_2d_px2,
    }
    if full_covariance:
        record["cov_m2"] = p.cov_m2
        fused["fused_rel_cov_m2"] = hand.fused_rel_cov_m2
    record.update({key: value for key, value in fused.items() if value is not None})
    return record


def _sigma_mm(joint_cov_m2: np.ndarray) -> float:
    """``sqrt(mean_j trace Sigma_j)`` over joints 1-20, mm."""
    traces = np.trace(joint_cov_m2, axis1=-2, axis2=-1)
    others = [j for j in range(len(traces)) if j != ROOT_JOINT]
    return 1000.0 * math.sqrt(float(traces[others].mean()))


@dataclass
class _TrackSummary:
    first_frame: int
    last_frame: int
    frames: int = 0
    detected: int = 0
    sides: list[bool] = field(default_factory=list)


class TrackOutputs:
    """The files of one video, written frame by frame; use as a context manager, whose exit
    completes every file (also when a stop signal ends the loop early)."""

    def __init__(
        self,
        out: Path,
        stem: str,
        size_wh: tuple[int, int],
        fps: float,
        header: dict[str, Any],
        full_covariance: bool,
        overlay: bool,
    ) -> None:
        self.out, self.stem = Path(out), stem
        self.width, self.height = size_wh
        self.fps = fps
        self.header = header
        self.full_covariance = full_covariance
        self.overlay = overlay
        self.frames = 0
        self.hands = 0
        self.tracks: dict[int, _TrackSummary] = {}
        self._sigma: dict[int, list[tuple[float, float, float]]] = {}
        self._stack = contextlib.ExitStack()
        self._lines: IO[bytes] | None = None
        self._video: _VideoWriter | None = None

    @property
    def paths(self) -> dict[str, Path]:
        names = {"frames": ".jsonl", "summary": ".json", "sigma": "_sigma.png"}
        if self.overlay:
            names["overlay"] = "_overlay.mp4"
        return {key: self.out / f"{self.stem}{suffix}" for key, suffix in names.items()}

    def __enter__(self) -> TrackOutputs:
        paths = self.paths
        lines = self._stack.enter_context(atomic_path(paths["frames"]))
        self._lines = self._stack.enter_context(open(lines, "wb"))
        if self.overlay:
            video = self._stack.enter_context(atomic_path(paths["overlay"]))
            self._video = self._stack.enter_context(
                _VideoWriter(video, self.width, self.height, self.fps)
            )
        return self

    def write(
        self, index: int, time_s: float, rgb: np.ndarray, hands: list[TrackedHand],
        sides: dict[int, bool],
    ) -> None:  # fmt: skip
        """One frame's hands; ``sides``: each track's side to report."""
        assert self._lines is not None
        records = [hand_record(h, sides.get(h.track_id, h.is_right), self.full_covariance)
                   for h in hands]  # fmt: skip
        line = json_bytes({"frame": index, "time_s": time_s, "hands": records}) + b"\n"
        self._lines.write(line)  # one write: a stop signal never splits a line
        self.frames += 1
        self.hands += len(hands)
        for hand in hands:
            summary = self.tracks.setdefault(hand.track_id, _TrackSummary(index, index))
            summary.last_frame, summary.frames = index, summary.frames + 1
            summary.detected += int(hand.detected)
            summary.sides.append(sides.get(hand.track_id, hand.is_right))
            fused = (
                np.nan if hand.fused_joint_cov_m2 is None else _sigma_mm(hand.fused_joint_cov_m2)
            )
            raw = _sigma_mm(hand.prediction.joint_cov_m2)
            self._sigma.setdefault(hand.track_id, []).append((time_s, raw, fused))
        if self._video is not None:
            self._video.write(draw_frame(rgb, hands, sides))

    def __exit__(self, *exc: object) -> None:
        with signals.held():  # a stop now waits until every file is complete
            self._stack.close()  # the frames and the overlay complete: renamed into place
            self._write_summary()  # after an error or a stop too: the frames done are complete

    def _write_summary(self) -> None:
        paths = self.paths
        summary = {
            **self.header,
            "frames_written": self.frames,
            "hands_written": self.hands,
            "tracks": [
                {"track_id": track_id, "side": "right" if s.sides[-1] else "left",
                 "side_flips": int(np.count_nonzero(np.diff(np.asarray(s.sides, dtype=int)))),
                 "first_frame": s.first_frame, "last_frame": s.last_frame, "frames": s.frames,
                 "detected_frames": s.detected}
                for track_id, s in sorted(self.tracks.items())
            ],
            "files": {key: path.name for key, path in paths.items()},
        }  # fmt: skip
        _plot_sigma(paths["sigma"], self._sigma)
        write_json(paths["summary"], summary, pretty=True)


def draw_frame(rgb: np.ndarray, hands: list[TrackedHand], sides: dict[int, bool]) -> np.ndarray:
    """``rgb`` with each hand's skeleton and 95 % ellipses (fused where there are fused
    values, else the model's), its id and side."""
    image = Image.fromarray(rgb)
    draw = ImageDraw.Draw(image)
    for hand in hands:
        colour = TRACK_COLOURS[hand.track_id % len(TRACK_COLOURS)]
        if hand.fused_joints_2d_px is not None and hand.fused_joint_cov_2d_px2 is not None:
            points, covs = hand.fused_joints_2d_px, hand.fused_joint_cov_2d_px2
        else:
            points, covs = hand.prediction.joints_2d_px, hand.prediction.joint_cov_2d_px2
        if not (np.isfinite(points).all() and np.isfinite(covs).all()):
            continue
        for parent, child in BONES:
            draw.line([tuple(points[parent]), tuple(points[child])], fill=colour, width=2)
        for point, cov in zip(points, covs, strict=True):
            polygon = ellipse_polygon(point, cov, 0.95, num_points=24)
            draw.polygon([tuple(p) for p in polygon], outline=colour)
        side = "right" if sides.get(hand.track_id, hand.is_right) else "left"
        x0, y0 = points.min(0)
        draw.text((float(x0), max(0.0, float(y0) - 12.0)), f"#{hand.track_id} {side}", fill=colour)
    return np.asarray(image)


class _VideoWriter:
    """H.264 (yuv420p) frames to ``path`` through PyAV; odd sizes padded by one pixel."""

    def __init__(self, path: Path, width: int, height: int, fps: float) -> None:
        self.container = av.open(str(path), mode="w", format="mp4")
        rate = max(1, round(fps))
        self.stream = self.container.add_stream("libx264", rate=rate)
        self.stream.width, self.stream.height = width + width % 2, height + height % 2
        self.stream.pix_fmt = "yuv420p"
        self.stream.options = {"crf": "23", "preset": "veryfast"}

    def write(self, rgb: np.ndarray) -> None:
        pad = (
            (0, self.stream.height - rgb.shape[0]),
            (0, self.stream.width - rgb.shape[1]),
            (0, 0),
        )
        frame = av.VideoFrame.from_ndarray(np.pad(rgb, pad), format="rgb24")
        for packet in self.stream.encode(frame):
            self.container.mux(packet)

    def __enter__(self) -> _VideoWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            for packet in self.stream.encode():
                self.container.mux(packet)
        finally:
            self.container.close()


def _plot_sigma(path: Path, sigma: dict[int, list[tuple[float, float, float]]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from handuq.fileio import atomic_open

    figure, axis = plt.subplots(figsize=(8, 3.2), dpi=100)
    for track_id, rows in sorted(sigma.items()):
        t, raw, fused = np.asarray(rows).T
        colour = np.asarray(TRACK_COLOURS[track_id % len(TRACK_COLOURS)]) / 255.0
        axis.plot(t, raw, color=colour, alpha=0.45, lw=1, label=f"#{track_id} per frame")
        if np.isfinite(fused).any():
            axis.plot(t, fused, color=colour, lw=1.8, label=f"#{track_id} fused")
    axis.set_xlabel("time (s)")
    axis.set_ylabel("sigma (mm), joints 1-20")
    if sigma:
        axis.legend(fontsize=7, ncol=2)
    figure.tight_layout()
    with atomic_open(path, "wb") as handle:
        figure.savefig(handle, format="png")
    plt.close(figure)


def track_video(
    path: str | os.PathLike[str],
    predictor: Predictor,
    detector: HandDetector | None,
    motion: TrackMotion,
    out: str | os.PathLike[str],
    smoother: str = "offline",
    max_hands: int = 2,
    detect_every: int = DEFAULT_DETECT_EVERY,
    K: np.ndarray | None = None,
    full_covariance: bool = False,
    overlay: bool = True,
    fps: float | None = None,
    max_pixels: int = DEFAULT_MAX_PIXELS,
    progress: bool = False,
    settings: dict[str, Any] | None = None,
) -> dict[str, Path]:
    """Track the video (or image folder) ``path`` and write its files into ``out`` (the module
    docstring); returns their paths.

    ``smoother``: ``"causal"`` and ``"none"`` stream (memory does not grow with the video);
    ``"offline"`` keeps every hand of the video in memory (about 50 kB a hand and frame), then
    smooths each track and reads the frames a second time for the overlay. A stop signal or a
    video damaged part way ends the loop: the files are written for the frames done, then the
    stop (or :class:`~handuq.inference.video.VideoDamaged`) is raised.
    """
    from tqdm.auto import tqdm

    path = Path(path)
    if smoother not in SMOOTHERS:
        raise ValueError(f"smoother must be one of {SMOOTHERS}, got {smoother!r}")
    per_frame = "none" if smoother == "offline" else smoother
    tracker = Tracker(predictor, detector, motion, per_frame, max_hands, detect_every, K)
    ended: BaseException | None = None
    with open_frames(path, max_pixels=max_pixels, fps=fps) as frames:
        header = {
            "video": str(path), "width": frames.width, "height": frames.height,
            "fps": frames.fps, "smoother": smoother, **(settings or {}),
        }  # fmt: skip
        outputs = TrackOutputs(Path(out), path.stem, (frames.width, frames.height), frames.fps,
                               header, full_covariance, overlay)  # fmt: skip
        bar = tqdm(total=frames.num_frames, unit="frame", desc=path.name, disable=not progress,
                   leave=False)  # fmt: skip
        if smoother != "offline":
            with outputs, bar:
                try:
                    for frame in frames:
                        hands = tracker.update(frame.rgb, frame.time_s)
                        with signals.held():
                            outputs.write(frame.index, frame.time_s, frame.rgb, hands,
                                          tracker.sides)  # fmt: skip
                        bar.update()
                except (signals.Stopped, VideoDamaged) as error:
                    ended = error
        else:
            done: list[tuple[int, float, list[TrackedHand]]] = []
            with bar:
                try:
                    for frame in frames:
                        done.append((frame.index, frame.time_s,
                                     tracker.update(frame.rgb, frame.time_s)))  # fmt: skip
                        bar.update()
                except (signals.Stopped, VideoDamaged) as error:
                    ended = error
            smooth_offline([h for _, _, hands in done for h in hands], motion)
    if smoother == "offline":
        with outputs, open_frames(path, max_pixels=max_pixels, fps=fps) as again:
            frames_again = iter(again)
            for index, time_s, hands in done:
                rgb = next(frames_again).rgb if overlay else _NO_IMAGE
                with signals.held():
                    outputs.write(index, time_s, rgb, hands, tracker.sides)
    if ended is not None:
        raise ended
    return outputs.paths


_NO_IMAGE = np.zeros((1, 1, 3), dtype=np.uint8)
