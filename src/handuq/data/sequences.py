"""Synthetic video with ground truth: one or two hands moving smoothly, corrupted in episodes.

The default data of the hand tracker (``handuq track``) and of the temporal fusion that reads
per-frame predicted covariances. Each sequence is drawn from its own seed
``(seed, split, index)``; its frames are the procedural hand (or a MANO file) rendered by
:mod:`handuq.data.render` and corrupted by :mod:`handuq.data.corruption`, so that each hand's
crop looks like an image of the demo's scene (:data:`handuq.data.scenes.SCENES`
``front-occluded``: front views, 70 % clean, occluders of twice the default radius).

Design (the defaults of :class:`SequenceConfig`; fixed from that scene, not from a tracker):

* **Camera**: one pinhole ``K`` per sequence, ``f = min(W, H) * U(1.8, 2.6)`` px (synth's
  factor: 2.2 on average), principal point at the image centre ``((W - 1) / 2, (H - 1) / 2)``;
  ``fps`` frames per second (30), ``W x H`` = 640 x 480.
* **Hands**: one, or two in a third of the sequences (a right hand in the image's left half and
  a left hand in its right half, thumbs to the middle, as a person facing the camera holds
  them; each hand's box centre is kept 0.6 spans inside its half, so the boxes do not
  overlap). A single hand is left or right with equal odds. Shape ``betas`` and skin tone are
  fixed per hand (the first keyframe's draw of :func:`handuq.data.synth.sample_parameters`).
  A left hand is the right hand model mirrored ``x -> -x`` (its ``mano_pose`` is the right
  hand's, HaMeR's convention for left hands).
* **Motion**: keyframes every ``U(0.5, 1.5)`` s, each a pose of synth's PCA prior with the
  ``front`` views (fingers up, palm to the camera, ``in_plane_deg = tilt_std_deg = 0``), turned
  by a small rotation (each axis-angle component ``N(0, 5 deg)``, clipped at 10 deg), a box
  centre in the hand's region and a hand span of ``U(150, 300) * H / 480`` px at the hand's mean
  pose (the depth follows from it); between keyframes every quantity (the 45 joint angles, the
  turn, the wrist's 3-D position) follows a minimum-jerk curve
  ``x0 + (x1 - x0)(10 s^3 - 15 s^4 + 6 s^5)``, whose peak speed is ``1.875 |x1 - x0| / D``. A
  segment's duration ``D`` is lengthened where needed so that no joint angle turns faster
  than :data:`MAX_JOINT_ANGLE_SPEED_RAD_S` (5 rad/s, about 290 deg/s), the wrist moves no
  faster than :data:`MAX_WRIST_SPEED_M_S` (0.5 m/s) and the hand turns no faster than
  :data:`MAX_TURN_SPEED_RAD_S` (1 rad/s): the speeds of everyday hand movement (peak wrist
  speeds of reaching and gesturing are a few tenths of a metre per second, finger flexion peaks
  at a few hundred degrees per second). Every joint then moves slower than
  :data:`JOINT_SPEED_BOUND_M_S` (2 m/s: the wrist's bound plus the turn's and the finger
  angles' speeds times their lever arms, about 0.2 m at most).
* **Entering and leaving**: a quarter of the hands (``enter_exit_rate``) enter the frame (from
  outside their half's outer side or the bottom, still until ``U(0.1, 0.6)`` of the
  sequence, then moving in) or leave it (moving out from ``U(0.2, 0.7)`` of the sequence on,
  then still outside). A hand is *present* in a frame when at least one of its joints projects
  into the image; frames where it is not are absent in the labels (NaN joints and boxes).
* **Aleatoric corruption, in episodes**: an alternating renewal process (started 10 s before
  the first frame, so that frame 0 is in its stationary state) of clean gaps
  (``Gamma(2, mean / 2)``, mean ``0.9 s (1 - c) / c``) and corrupted episodes of ``U(0.3, 1.5)``
  s, so that a share ``c = corrupted_fraction`` (0.3) of the frames is corrupted. Within an
  episode the severity ``s(t)`` varies slowly: ``s = F^-1(Phi(z(t)))`` with ``F`` the
  ``Beta(1.3, 1.3)`` of :func:`handuq.data.corruption.sample_corruption`, ``Phi`` the normal
  CDF and ``z(t) = sum_m a_m cos(w_m t) + b_m sin(w_m t)`` (8 terms, ``a, b ~ N(0, 1/8)``,
  ``w ~ N(0, (1 / 0.3 s)^2)``): exactly standard normal at every frame, so every corrupted
  frame's severity has the image generator's distribution. Given ``s(t)`` each component has
  synth's law, thresholded by a uniform drawn once per episode (so it switches on and off
  with ``s`` rather than flickering): low light with probability ``0.2 + 0.6 s`` (gain
  ``1 - 0.75 s U(0.3, 1)``, gamma ``1 + 0.6 s U(0, 1)``), sensor noise ``0.08 s U(0.2, 1)``
  (always), motion blur with probability ``0.2 + 0.6 s`` whose length is the hand's image speed
  (its joints' mean, the faster hand's) times the exposure, ``U(0.5, 1)`` frame intervals
  drawn per sequence (a 180-360 degree shutter, as auto-exposure sets in dim light; kernels
  under 2 px are not applied), and up to three occluders
  (``Binomial(3, 0.25 + 0.6 s)`` at the episode's mean severity; 70 % along a finger from a
  random joint to its tip, 30 % over a part of the palm; radius ``U(6, 16)`` or ``U(10, 24)``
  px ``(0.6 + s) occluder_scale`` at synth's hand span of 140 px, scaled to the hand's span)
  that pass over one hand during the episode, sliding across it from ``r + span / 4`` on one
  side of their target to as far on the other. Light, noise and blur act on the whole frame
  (as in the image generator), occluders on their hand.

Layout (``name`` = ``%05d`` of the sequence's index)::

    OUT/sequences.json       {"seed", "fps", "width", "height", "frames", "scene": the
                             SequenceConfig's fields, "splits": {"training": [names],
                             "validation": [names], "evaluation": [names]}}
    OUT/{split}/{name}.npz   the labels below, every split
    OUT/{split}/{name}.mp4   validation and evaluation only: H.264 (libx264, yuv420p, crf 18,
                             one thread, mbtree off), the fps as the stream rate, frame i at
                             pts i / fps

The training split holds labels only: the tracker's motion prior is fitted on the true joints.
Labels (``T`` frames, ``Hn`` hands; :func:`sequence_labels` loads and checks them)::

    time_s (T,) float64            i / fps
    K (3, 3) float64               intrinsics, pixel centres at integer coordinates
    track_id (Hn,) int64           0 .. Hn - 1
    is_right (Hn,) bool
    present (T, Hn) bool           at least one joint projects into the image
    joints_m (T, Hn, 21, 3) f64    camera frame (OpenCV), OpenPose order; NaN where absent
    vertices_m (T, Hn, 778, 3) f32 NaN where absent
    box_xyxy_px (T, Hn, 4) f64     tight box of the projected joints (not clipped); NaN absent
    visibility (T, Hn, 21) bool    :func:`handuq.data.corruption.joint_visibility`
    severity (T, Hn) float64       the frame's severity (0 clean or absent)
    occluded (T, Hn) bool          an occluder covers one of the hand's joints in the image
    blur_px (T,) float64           the motion-blur kernel applied (0: none)
    corrupted (T, Hn) bool         present and in a corrupted episode (any aleatoric source)
    mano_pose (T, Hn, 48) float64  global orient (3) + full articulated pose (45), axis-angle,
                                   of the right hand model (mirrored for a left hand)
    betas (Hn, 10) float64

Deterministic: the same arguments give the same bytes, whatever ``workers`` (each sequence from
its own seed; the ``.npz`` members carry a fixed time stamp; x264 runs on one thread without
its macroblock tree, the one part of it found to vary from run to run). Atomic:
written into a hidden ``.OUT.partial-PID`` folder renamed onto ``OUT`` at the end, as
:func:`handuq.data.synth.generate_dataset` does.
"""

from __future__ import annotations

import contextlib
import functools
import os
import zipfile
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation
from scipy.special import betaincinv, ndtr

from handuq import signals
from handuq.data.corruption import (
    PALM_PARTS,
    Corruption,
    _capsule_mask,
    apply_corruption,
    joint_visibility,
    tissue_tolerance,
)
from handuq.data.field_ranges import check_ranges, field_ranges, ranged
from handuq.data.output_folder import check_free_space, check_new_folder, partial_folder
from handuq.data.render import facing_camera, procedural_background, render_mesh
from handuq.data.scenes import SCENE_RANGES, SceneConfig
from handuq.data.synth import (
    CANONICAL_VIEW,
    MAX_SIZE_PX,
    MIN_SIZE_PX,
    sample_parameters,
)
from handuq.data.workers import in_processes
from handuq.errors import InputError
from handuq.fileio import atomic_open, atomic_path, check_finite, write_json
from handuq.geometry import MIRROR_X, project_points
from handuq.hand.mano_io import ManoData
from handuq.topology import (
    FINGER_JOINTS,
    NUM_JOINTS,
    NUM_VERTICES,
    SEQUENCE_LABEL_SHAPES,
)

__all__ = [
    "JOINT_SPEED_BOUND_M_S",
    "LABEL_SHAPES",
    "MAX_FRAMES",
    "MAX_JOINT_ANGLE_SPEED_RAD_S",
    "MAX_TURN_SPEED_RAD_S",
    "MAX_WRIST_SPEED_M_S",
    "SEQUENCE_RANGES",
    "SPLITS",
    "VIDEO_SPLITS",
    "SequenceConfig",
    "SequencePlan",
    "draw_labels",
    "draw_sequence",
    "generate_sequences",
    "render_frames",
    "sequence_labels",
    "write_video",
]

SPLITS = ("training", "validation", "evaluation")
SPLIT_CODES = {split: code for code, split in enumerate(SPLITS)}
VIDEO_SPLITS = ("validation", "evaluation")
STREAM = 7  # sets sequence draws apart from the image generator's draws of the same seed
MAX_FRAMES = 9000  # five minutes at 30 fps; a sequence's labels stay in memory (~40 kB/frame)
MAX_WRIST_SPEED_M_S = 0.5
MAX_JOINT_ANGLE_SPEED_RAD_S = 5.0
MAX_TURN_SPEED_RAD_S = 1.0
JOINT_SPEED_BOUND_M_S = 2.0
KEYFRAME_GAP_S = (0.5, 1.5)
MIN_JERK_PEAK = 1.875  # max of d/ds (10 s^3 - 15 s^4 + 6 s^5) on [0, 1]
SPAN_PX_AT_480 = (150.0, 300.0)  # hand span in a 480 px high frame
FOCAL_PER_SIDE = (1.8, 2.6)  # synth's focal length per image side
HALF_SPAN_MARGIN = 0.6  # a box centre keeps this many spans from its region's edges
OUTSIDE_SPANS = 0.75  # an entering or leaving hand waits this many spans beyond the edge
HAND_GAP = 0.04  # of the width, between the two hands' regions
TURN_CLIP = 2.0  # the turns' components are clipped at this many standard deviations
EPISODE_S = (0.3, 1.5)
BURN_IN_S = 10.0
SEVERITY_BETA = 1.3  # sample_corruption's Beta(1.3, 1.3)
SEVERITY_TIMESCALE_S = 0.3
SEVERITY_TERMS = 8
EXPOSURE_FRAMES = (0.5, 1.0)  # exposure of a blurred frame, in frame intervals (180-360 deg)
SYNTH_SPAN_PX = 140.0  # the image generator's mean hand span at 224 px (fill 0.625)
OCCLUDER_SWEEP_SPANS = 0.25
BACKGROUND_MARGIN = 0.04  # of the shorter side: how far the background pans
MIN_BLUR_PX = 2.0  # apply_corruption's smallest blur kernel
CRF = 18
# Macroblock-tree rate control off: with it, the libx264 of PyAV 18 gives different bytes
# from run to run for some inputs, even on one thread.
X264_PARAMS = "mbtree=0"
VERTEX_LABEL_BYTES = NUM_VERTICES * 3 * 4  # one hand's float32 vertices per frame
POSE_CHUNK = 256

LABEL_SHAPES = SEQUENCE_LABEL_SHAPES  # name -> (shape, dtype kind) of every label array
_NAN_WHERE_ABSENT = ("joints_m", "vertices_m", "box_xyxy_px")


@dataclass(frozen=True)
class SequenceConfig:
    """What a synthetic video shows (defaults: the demo's ``front-occluded`` scene in motion).

    ``fps``, ``width``, ``height``: the video (integers; even sizes, for yuv420p);
    ``two_hand_rate``: share of sequences with two hands; ``enter_exit_rate``: share of hands
    that enter or leave the frame; ``corrupted_fraction``: long-run share of corrupted frames;
    ``occluder_scale``: multiplies the occluders' radii; ``pose_scale``: the size of the pose
    prior (:data:`handuq.data.synth.PCA_STD`); ``turn_std_deg``: std of the small turns away
    from the front view. Each must lie in :data:`SEQUENCE_RANGES`.
    """

    fps: int = ranged(30, 1, 240)
    width: int = ranged(640, MIN_SIZE_PX, MAX_SIZE_PX)  # the image generator's sizes
    height: int = ranged(480, MIN_SIZE_PX, MAX_SIZE_PX)
    two_hand_rate: float = ranged(1.0 / 3.0, 0.0, 1.0)
    enter_exit_rate: float = ranged(0.25, 0.0, 1.0)
    corrupted_fraction: float = ranged(0.3, 0.0, 0.9)
    occluder_scale: float = ranged(2.0, *SCENE_RANGES["occluder_scale"])  # scene()'s
    pose_scale: float = ranged(1.0, *SCENE_RANGES["pose_scale"])
    turn_std_deg: float = ranged(5.0, 0.0, 15.0)

    def __post_init__(self) -> None:
        check_ranges(self)
        for name in ("width", "height"):
            if getattr(self, name) % 2:
                raise ValueError(f"{name} must be even (yuv420p), got {getattr(self, name)}")

    def scene(self) -> SceneConfig:
        """The image generator's scene of one frame: the ``front`` views, this pose prior, the
        share of clean frames and the occluders' size (at the defaults:
        ``SCENES["front-occluded"]``)."""
        return SceneConfig(
            pose_scale=self.pose_scale,
            in_plane_deg=0.0,
            tilt_std_deg=0.0,
            back_view_rate=0.0,
            clean_fraction=1.0 - self.corrupted_fraction,
            occluder_scale=self.occluder_scale,
        )


SEQUENCE_RANGES = field_ranges(SequenceConfig)  # the values each SequenceConfig field accepts
DEFAULT_CONFIG = SequenceConfig()


@dataclass
class SequencePlan:
    """One drawn sequence: its labels and what rendering it needs (``T`` frames, ``Hn``
    hands; arrays float64 unless said). Joints and vertices are defined in every frame (the
    hand moves on outside the image); :meth:`labels` puts NaN where it is absent.

    ``occluders[i]``: frame ``i``'s occluders, dicts with ``hand``, ``kind``, ``joints`` (its
    target joints), ``points_px (N, 2)`` (the capsule's polyline), ``width_px`` (radius),
    ``colour`` and ``seed`` (of its shading, fixed over its episode).
    """

    config: SequenceConfig
    K: np.ndarray  # (3, 3)
    time_s: np.ndarray  # (T,)
    is_right: np.ndarray  # (Hn,) bool
    betas: np.ndarray  # (Hn, 10)
    tones: np.ndarray  # (Hn, 3) skin albedo
    mano_pose: np.ndarray  # (T, Hn, 48)
    joints_m: np.ndarray  # (T, Hn, 21, 3)
    vertices_m: np.ndarray  # (T, Hn, 778, 3)
    joints_2d_px: np.ndarray  # (T, Hn, 21, 2)
    present: np.ndarray  # (T, Hn) bool
    visibility: np.ndarray  # (T, Hn, 21) bool
    occluded: np.ndarray  # (T, Hn) bool
    severity: np.ndarray  # (T,)
    blur_px: np.ndarray  # (T,)
    blur_angle_rad: np.ndarray  # (T,)
    light_gain: np.ndarray  # (T,)
    gamma: np.ndarray  # (T,)
    noise_sigma: np.ndarray  # (T,)
    occluders: list[list[dict]]
    faces: np.ndarray  # (F, 3) int64
    look_seed: np.random.SeedSequence  # background, light, albedo jitter
    frame_seed: np.random.SeedSequence  # per-frame sensor noise

    @property
    def num_frames(self) -> int:
        return len(self.time_s)

    @property
    def num_hands(self) -> int:
        return len(self.is_right)

    def labels(self) -> dict[str, np.ndarray]:
        """The label arrays of :data:`LABEL_SHAPES` (NaN joints, vertices and boxes where a
        hand is absent)."""
        absent = ~self.present
        joints = self.joints_m.copy()
        joints[absent] = np.nan
        vertices = self.vertices_m.astype(np.float32)
        vertices[absent] = np.nan
        box = np.concatenate([self.joints_2d_px.min(2), self.joints_2d_px.max(2)], axis=-1)
        box[absent] = np.nan
        severity = np.where(self.present, self.severity[:, None], 0.0)
        return {
            "time_s": self.time_s.copy(),
            "K": self.K.copy(),
            "track_id": np.arange(self.num_hands, dtype=np.int64),
            "is_right": self.is_right.copy(),
            "present": self.present.copy(),
            "joints_m": joints,
            "vertices_m": vertices,
            "box_xyxy_px": box,
            "visibility": self.visibility & self.present[..., None],
            "severity": severity,
            "occluded": self.occluded & self.present,
            "blur_px": self.blur_px.copy(),
            "corrupted": self.present & (self.severity[:, None] > 0.0),
            "mano_pose": self.mano_pose.copy(),
            "betas": self.betas.copy(),
        }


@dataclass(frozen=True)
class _Rest:
    """A hand at its mean pose in the front view: the vector from its wrist to its mesh's box
    centre ``(3,)`` (m, camera axes, mirrored for a left hand) and the mesh's extent in the
    image plane (m)."""

    centre_offset_m: np.ndarray
    extent_m: float


@dataclass(frozen=True)
class _Region:
    """Where a hand's box centre may go: ``x_lo_px .. x_hi_px`` across the full height, and
    the image sides it may enter from or leave to."""

    x_lo_px: float
    x_hi_px: float
    sides: tuple[str, ...]


@dataclass
class _Track:
    """A hand's drawn motion: per frame ``hand_pose (T, 45)``, ``turn_rotvec (T, 3)`` and the
    wrist ``wrist_m (T, 3)``; its ``betas (10,)``, ``tone (3,)`` and :class:`_Rest`."""

    is_right: bool
    betas: np.ndarray
    tone: np.ndarray
    rest: _Rest
    hand_pose: np.ndarray
    turn_rotvec: np.ndarray
    wrist_m: np.ndarray


@functools.lru_cache(maxsize=4)
def _hand_model(mano: str | None) -> tuple[object, ManoData]:
    """``(HandLayer, ManoData)`` of a MANO file (``None``: the procedural hand), built once
    per process."""
    from handuq.hand import HandLayer, load_mano, procedural_mano

    data = procedural_mano() if mano is None else load_mano(mano)
    return HandLayer(data, flat_hand_mean=True), data


def _pose(layer: object, orient: np.ndarray, pose: np.ndarray, betas: np.ndarray) -> tuple:
    """Right-hand ``joints (B, 21, 3)`` and ``vertices (B, 778, 3)`` (float64, m, no
    translation) of axis-angle ``orient (B, 3)``, ``pose (B, 45)`` and ``betas (10,)``, posed
    in chunks of :data:`POSE_CHUNK` frames (bounded memory)."""
    import torch

    joints, vertices = [], []
    shape = torch.tensor(betas, dtype=torch.float32)[None]
    with torch.no_grad():
        for start in range(0, len(orient), POSE_CHUNK):
            stop = min(start + POSE_CHUNK, len(orient))
            out = layer.forward_axis_angle(  # type: ignore[attr-defined]
                torch.tensor(orient[start:stop], dtype=torch.float32),
                torch.tensor(pose[start:stop], dtype=torch.float32),
                shape.expand(stop - start, -1),
            )
            joints.append(out.joints_m.double().numpy())
            vertices.append(out.vertices_m.double().numpy())
    return np.concatenate(joints), np.concatenate(vertices)


def _mirror(points: np.ndarray, is_right: bool) -> np.ndarray:
    return points if is_right else points * np.asarray(MIRROR_X)


def _rest(layer: object, mano: ManoData, betas: np.ndarray, is_right: bool) -> _Rest:
    orient = CANONICAL_VIEW.as_rotvec()[None]
    joints, vertices = _pose(layer, orient, mano.hands_mean[None], betas)
    joints, vertices = _mirror(joints[0], is_right), _mirror(vertices[0], is_right)
    centre = (vertices.min(0) + vertices.max(0)) / 2.0
    extent = float(max(np.ptp(vertices[:, 0]), np.ptp(vertices[:, 1])))
    return _Rest(centre_offset_m=centre - joints[0], extent_m=extent)


def _regions(two_hands: bool, width: int) -> list[_Region]:
    """Hand 0's and (with two hands) hand 1's regions: the image's left and right halves."""
    if not two_hands:
        return [_Region(0.0, float(width), ("left", "right", "bottom"))]
    gap = HAND_GAP * width
    return [
        _Region(0.0, width / 2.0 - gap / 2.0, ("left", "bottom")),
        _Region(width / 2.0 + gap / 2.0, float(width), ("right", "bottom")),
    ]


def _span_range(region: _Region, height: int) -> tuple[float, float]:
    """``(low, high)`` hand spans (px) that fit the region with :data:`HALF_SPAN_MARGIN`."""
    low, high = (s * height / 480.0 for s in SPAN_PX_AT_480)
    fit = min(region.x_hi_px - region.x_lo_px, height) / (2.0 * HALF_SPAN_MARGIN)
    high = min(high, fit)
    return min(low, high), high


def _min_jerk(s: np.ndarray) -> np.ndarray:
    return s**3 * (10.0 - 15.0 * s + 6.0 * s**2)


def _interpolate(key_times_s: np.ndarray, keys: np.ndarray, t_s: np.ndarray) -> np.ndarray:
    """Minimum-jerk interpolation of ``keys (N, D)`` at ``key_times_s (N,)`` to ``t_s (T,)``."""
    segment = np.clip(np.searchsorted(key_times_s, t_s, side="right") - 1, 0, len(keys) - 2)
    start, stop = key_times_s[segment], key_times_s[segment + 1]
    weight = _min_jerk(np.clip((t_s - start) / (stop - start), 0.0, 1.0))[:, None]
    return keys[segment] + weight * (keys[segment + 1] - keys[segment])


def _draw_track(
    rng: np.random.Generator,
    layer: object,
    mano: ManoData,
    K: np.ndarray,
    region: _Region,
    is_right: bool,
    time_s: np.ndarray,
    config: SequenceConfig,
) -> _Track:
    """Draw one hand's keyframes and interpolate them to the frame times (module docstring)."""
    duration = len(time_s) / config.fps
    scene = config.scene()
    height = config.height
    entering_or_leaving = rng.random() < config.enter_exit_rate
    enters = rng.random() < 0.5
    side = region.sides[int(rng.integers(len(region.sides)))]
    if not entering_or_leaving:
        anchor_s = rng.uniform(0.0, KEYFRAME_GAP_S[1])
    elif enters:
        anchor_s = rng.uniform(0.1, 0.6) * duration
    else:
        anchor_s = rng.uniform(0.2, 0.7) * duration
    before = int(np.ceil(anchor_s / KEYFRAME_GAP_S[0])) + 1
    after = int(np.ceil((duration - anchor_s) / KEYFRAME_GAP_S[0])) + 1
    count = before + 1 + after
    span_low, span_high = _span_range(region, height)
    poses, turns, centres, spans = [], [], [], []
    betas = tone = None
    for _ in range(count):
        drawn = sample_parameters(rng, mano.hands_components, mano.hands_mean, height, scene)
        if betas is None:
            betas, tone = drawn.betas, drawn.tone
        poses.append(drawn.hand_pose)
        turn = np.clip(rng.standard_normal(3), -TURN_CLIP, TURN_CLIP)
        turns.append(np.deg2rad(config.turn_std_deg) * turn)
        span = rng.uniform(span_low, span_high)
        margin = HALF_SPAN_MARGIN * span
        centres.append(
            [
                rng.uniform(region.x_lo_px + margin, region.x_hi_px - margin),
                rng.uniform(margin, height - margin),
            ]
        )
        spans.append(span)
    centres_px, spans_px = np.array(centres), np.array(spans)
    if entering_or_leaving:
        outside = np.arange(count) <= before if enters else np.arange(count) > before
        inside_key = before + 1 if enters else before
        centres_px[outside] = _outside(centres_px[inside_key], spans_px[inside_key], side, config)
        spans_px[outside] = spans_px[inside_key]
    rest = _rest(layer, mano, betas, is_right)
    depth = K[0, 0] * rest.extent_m / spans_px
    rays = np.linalg.solve(K, np.concatenate([centres_px, np.ones((count, 1))], 1).T).T
    wrists = depth[:, None] * rays - rest.centre_offset_m
    poses_rad, turns_rad = np.array(poses), np.array(turns)
    gaps = rng.uniform(*KEYFRAME_GAP_S, count - 1)
    joint_step = np.linalg.norm(np.diff(poses_rad, axis=0).reshape(count - 1, -1, 3), axis=2)
    needed = MIN_JERK_PEAK * np.stack(
        [
            joint_step.max(1) / MAX_JOINT_ANGLE_SPEED_RAD_S,
            np.linalg.norm(np.diff(wrists, axis=0), axis=1) / MAX_WRIST_SPEED_M_S,
            np.linalg.norm(np.diff(turns_rad, axis=0), axis=1) / MAX_TURN_SPEED_RAD_S,
        ]
    ).max(0)
    gaps = np.maximum(gaps, needed)
    key_times = anchor_s + np.concatenate([[0.0], np.cumsum(gaps)]) - gaps[:before].sum()
    return _Track(
        is_right=is_right,
        betas=betas,
        tone=tone,
        rest=rest,
        hand_pose=_interpolate(key_times, poses_rad, time_s),
        turn_rotvec=_interpolate(key_times, turns_rad, time_s),
        wrist_m=_interpolate(key_times, wrists, time_s),
    )


def _outside(centre_px: np.ndarray, span_px: float, side: str, config: SequenceConfig) -> list:
    """The box centre ``[x, y]`` of a hand waiting beyond ``side`` of the image, level with
    (or below) ``centre_px``."""
    distance = OUTSIDE_SPANS * span_px
    x, y = centre_px
    if side == "left":
        return [-distance, y]
    if side == "right":
        return [config.width + distance, y]
    return [x, config.height + distance]


def _place(layer: object, track: _Track) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera-frame ``joints (T, 21, 3)``, ``vertices (T, 778, 3)`` and ``mano_pose (T, 48)``
    of a track: posed, mirrored for a left hand, moved so that the wrist is ``wrist_m``."""
    orient = (Rotation.from_rotvec(track.turn_rotvec) * CANONICAL_VIEW).as_rotvec()
    joints, vertices = _pose(layer, orient, track.hand_pose, track.betas)
    joints, vertices = _mirror(joints, track.is_right), _mirror(vertices, track.is_right)
    shift = track.wrist_m - joints[:, 0]
    mano_pose = np.concatenate([orient, track.hand_pose], axis=1)
    return joints + shift[:, None], vertices + shift[:, None], mano_pose


def _inside(points_px: np.ndarray, width: int, height: int) -> np.ndarray:
    """``(...)`` bool: the pixel a point rounds to lies in the image (joint_visibility's rule)."""
    cols, rows = np.rint(points_px[..., 0]), np.rint(points_px[..., 1])
    return (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height)


def _episodes(rng: np.random.Generator, duration_s: float, fraction: float) -> list[tuple]:
    """``(start_s, stop_s)`` of the corrupted episodes that overlap ``[0, duration_s)``."""
    if fraction <= 0.0:
        return []
    mean_episode = sum(EPISODE_S) / 2.0
    mean_gap = mean_episode * (1.0 - fraction) / fraction
    episodes, t = [], -BURN_IN_S
    while t < duration_s:
        t += rng.gamma(2.0, mean_gap / 2.0)
        length = rng.uniform(*EPISODE_S)
        if t + length > 0.0 and t < duration_s:
            episodes.append((t, t + length))
        t += length
    return episodes


def _severity(rng: np.random.Generator, t_s: np.ndarray) -> np.ndarray:
    """A slowly varying severity ``(n,)`` whose value at every time is ``Beta(1.3, 1.3)``."""
    freq = rng.standard_normal(SEVERITY_TERMS) / SEVERITY_TIMESCALE_S
    a, b = rng.standard_normal((2, SEVERITY_TERMS)) / np.sqrt(SEVERITY_TERMS)
    phase = t_s[:, None] * freq[None]
    z = (a * np.cos(phase) + b * np.sin(phase)).sum(1)
    u = np.clip(ndtr(z), 1e-9, 1.0 - 1e-9)
    return betaincinv(SEVERITY_BETA, SEVERITY_BETA, u)


def _draw_occluder(rng: np.random.Generator, num_hands: int) -> dict:
    """One occluder slot of an episode: synth's target and base radius, plus the hand it
    passes over, its direction of travel and its shading seed."""
    presence = rng.random()
    colour = rng.random(3).tolist()
    if rng.random() < 0.7:
        finger = FINGER_JOINTS[tuple(FINGER_JOINTS)[rng.integers(0, 5)]]
        joints = list(finger[int(rng.integers(0, 4)) :])
        kind, base = "finger", rng.uniform(6, 16)
    else:
        joints = list(PALM_PARTS[rng.integers(0, len(PALM_PARTS))])
        kind, base = "palm", rng.uniform(10, 24)
    angle = rng.uniform(0.0, 2.0 * np.pi)
    return {
        "presence": presence,
        "kind": kind,
        "joints": joints,
        "base_px": float(base),
        "colour": colour,
        "hand": int(rng.integers(num_hands)),
        "direction": np.array([np.cos(angle), np.sin(angle)]),
        "seed": int(rng.integers(2**63)),
    }


@dataclass
class _Corruption:
    """Per-frame corruption ``(T,)`` arrays and occluders (see :class:`SequencePlan`)."""

    severity: np.ndarray
    blur_px: np.ndarray
    blur_angle_rad: np.ndarray
    light_gain: np.ndarray
    gamma: np.ndarray
    noise_sigma: np.ndarray
    occluders: list[list[dict]]


def _draw_corruption(
    rng: np.random.Generator,
    time_s: np.ndarray,
    config: SequenceConfig,
    joints_2d_px: np.ndarray,
    span_px: np.ndarray,
    present: np.ndarray,
) -> _Corruption:
    """The episodes and their per-frame components (module docstring). ``joints_2d_px (T, Hn,
    21, 2)``, ``span_px (T, Hn)`` (each hand's span at its mean pose), ``present (T, Hn)``."""
    frames, num_hands = present.shape
    exposure_s = rng.uniform(*EXPOSURE_FRAMES) / config.fps
    out = _Corruption(
        severity=np.zeros(frames),
        blur_px=np.zeros(frames),
        blur_angle_rad=np.zeros(frames),
        light_gain=np.ones(frames),
        gamma=np.ones(frames),
        noise_sigma=np.zeros(frames),
        occluders=[[] for _ in range(frames)],
    )
    velocity = np.gradient(joints_2d_px, axis=0).mean(2) * config.fps  # (T, Hn, 2) px/s
    speed = np.where(present, np.linalg.norm(velocity, axis=2), -1.0)
    fastest = speed.argmax(1)
    hand_velocity = velocity[np.arange(frames), fastest]  # (T, 2)
    for start_s, stop_s in _episodes(rng, len(time_s) / config.fps, config.corrupted_fraction):
        dark, blur = rng.random(2)
        noise_factor, gain_factor = rng.uniform(0.2, 1.0), rng.uniform(0.3, 1.0)
        gamma_factor = rng.random()
        slots = [_draw_occluder(rng, num_hands) for _ in range(3)]
        index = np.flatnonzero((time_s >= start_s) & (time_s < stop_s))
        severity = _severity(rng, time_s[index] - start_s)
        if index.size == 0:
            continue
        out.severity[index] = severity
        out.noise_sigma[index] = 0.08 * severity * noise_factor
        is_dark = dark < 0.2 + 0.6 * severity
        out.light_gain[index] = np.where(is_dark, 1.0 - 0.75 * severity * gain_factor, 1.0)
        out.gamma[index] = np.where(is_dark, 1.0 + 0.6 * severity * gamma_factor, 1.0)
        length = exposure_s * np.linalg.norm(hand_velocity[index], axis=1)
        applied = (blur < 0.2 + 0.6 * severity) & (length >= MIN_BLUR_PX) & present[index].any(1)
        out.blur_px[index] = np.where(applied, length, 0.0)
        out.blur_angle_rad[index] = np.arctan2(hand_velocity[index, 1], hand_velocity[index, 0])
        chance = min(1.0, 0.25 + 0.6 * float(severity.mean()))
        phase = 2.0 * (time_s[index] - start_s) / (stop_s - start_s) - 1.0
        for slot in (s for s in slots if s["presence"] < chance):
            hand = slot["hand"]
            for k, i in enumerate(index):
                scale = span_px[i, hand] / SYNTH_SPAN_PX
                radius = slot["base_px"] * scale * (0.6 + severity[k]) * config.occluder_scale
                sweep = radius + OCCLUDER_SWEEP_SPANS * span_px[i, hand]
                shift = phase[k] * sweep * slot["direction"]
                out.occluders[i].append(
                    {
                        "hand": hand,
                        "kind": slot["kind"],
                        "joints": slot["joints"],
                        "points_px": joints_2d_px[i, hand, slot["joints"]] + shift,
                        "width_px": float(radius),
                        "colour": slot["colour"],
                        "seed": slot["seed"],
                    }
                )
    return out


def _depth_at(
    vertices_m: np.ndarray, faces: np.ndarray, K: np.ndarray, pixels: np.ndarray
) -> np.ndarray:
    """The z-buffer ``(P,)`` (m, ``inf`` where uncovered) of the mesh's front faces at the
    pixel centres ``pixels (P, 2)`` (x, y): :func:`handuq.data.render.render_mesh`'s depth
    there, from a barycentric test of every face (no raster)."""
    front = facing_camera(vertices_m, faces)
    tri = vertices_m[faces[front]]  # (F, 3, 3)
    uv = project_points(tri.reshape(-1, 3), K).reshape(-1, 3, 2)
    x0, y0 = uv[:, 0, 0], uv[:, 0, 1]
    e1x, e1y = uv[:, 1, 0] - x0, uv[:, 1, 1] - y0
    e2x, e2y = uv[:, 2, 0] - x0, uv[:, 2, 1] - y0
    area = e1x * e2y - e2x * e1y
    keep = (np.abs(area) > 1e-12) & (tri[..., 2].min(1) > 1e-3)
    x0, y0, e1x, e1y, e2x, e2y, area = (a[keep] for a in (x0, y0, e1x, e1y, e2x, e2y, area))
    inv_z = 1.0 / tri[keep, :, 2]
    dx, dy = pixels[:, :1] - x0, pixels[:, 1:] - y0  # (P, F)
    l1 = (dx * e2y - e2x * dy) / area
    l2 = (e1x * dy - dx * e1y) / area
    inside = (l1 >= -1e-9) & (l2 >= -1e-9) & (l1 + l2 <= 1.0 + 1e-9)
    with np.errstate(divide="ignore"):
        depth = 1.0 / (
            inv_z[:, 0] + l1 * (inv_z[:, 1] - inv_z[:, 0]) + l2 * (inv_z[:, 2] - inv_z[:, 0])
        )
    return np.where(inside, depth, np.inf).min(1, initial=np.inf)


def _visibility(
    joints_m: np.ndarray,
    vertices_m: np.ndarray,
    joints_2d_px: np.ndarray,
    present: np.ndarray,
    occluders: list[list[dict]],
    faces: np.ndarray,
    K: np.ndarray,
    size_hw: tuple[int, int],
) -> tuple[np.ndarray, np.ndarray]:
    """``visibility (T, Hn, 21)`` (:func:`joint_visibility`, the z-buffer of every hand) and
    ``occluded (T, Hn)`` (an occluder covers one of the hand's joints in the image)."""
    frames, num_hands = present.shape
    visibility = np.zeros((frames, num_hands, NUM_JOINTS), dtype=bool)
    occluded = np.zeros((frames, num_hands), dtype=bool)
    depth = np.full(size_hw, np.inf)
    no_occluder = np.zeros(size_hw, dtype=bool)
    for i in range(frames):
        mask = no_occluder
        if occluders[i]:
            mask = np.zeros(size_hw, dtype=bool)
            for occ in occluders[i]:
                mask |= _capsule_mask(occ["points_px"], occ["width_px"], size_hw)
        hands = np.flatnonzero(present[i])
        inside = _inside(joints_2d_px[i, hands], size_hw[1], size_hw[0])  # (h, 21)
        pixels = np.rint(joints_2d_px[i, hands][inside])  # every hand's joints in the image
        cols, rows = pixels[:, 0].astype(int), pixels[:, 1].astype(int)
        depth[rows, cols] = np.min(
            [_depth_at(vertices_m[i, g], faces, K, pixels) for g in range(num_hands)], axis=0
        )
        for k, h in enumerate(hands):
            tolerance = tissue_tolerance(joints_m[i, h], vertices_m[i, h])
            visibility[i, h] = joint_visibility(
                joints_m[i, h], joints_2d_px[i, h], depth, mask, tolerance
            )
            own = np.rint(joints_2d_px[i, h, inside[k]]).astype(int)
            occluded[i, h] = bool(mask[own[:, 1], own[:, 0]].any())
        depth[rows, cols] = np.inf
    return visibility, occluded


def _seeds(seed: int, split: str, index: int) -> list[np.random.SeedSequence]:
    """The motion, corruption, appearance and frame streams of sequence ``index``."""
    if split not in SPLIT_CODES:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    return np.random.SeedSequence([int(seed), STREAM, SPLIT_CODES[split], int(index)]).spawn(4)


def draw_sequence(
    seed: int,
    split: str,
    index: int,
    frames: int,
    config: SequenceConfig = DEFAULT_CONFIG,
    mano: str | os.PathLike[str] | None = None,
) -> SequencePlan:
    """Draw sequence ``index`` of ``split`` (``frames`` frames): its motion, corruption and
    labels, everything but the pixels (:func:`render_frames` renders them). ``mano``: a MANO
    ``.pkl`` / ``.npz`` (``None``: the procedural hand)."""
    if not 2 <= frames <= MAX_FRAMES:
        raise ValueError(f"frames must be in [2, {MAX_FRAMES}], got {frames}")
    layer, data = _hand_model(None if mano is None else str(mano))
    motion_seq, corruption_seq, look_seq, frame_seq = _seeds(seed, split, index)
    rng = np.random.default_rng(motion_seq)
    time_s = np.arange(frames) / config.fps
    focal = min(config.width, config.height) * rng.uniform(*FOCAL_PER_SIDE)
    K = np.array(
        [
            [focal, 0.0, (config.width - 1) / 2.0],
            [0.0, focal, (config.height - 1) / 2.0],
            [0.0, 0.0, 1.0],
        ]
    )
    two_hands = rng.random() < config.two_hand_rate
    single_right = rng.random() < 0.5
    sides = [True, False] if two_hands else [single_right]
    regions = _regions(two_hands, config.width)
    tracks = [
        _draw_track(rng, layer, data, K, region, is_right, time_s, config)
        for region, is_right in zip(regions, sides, strict=True)
    ]
    placed = [_place(layer, track) for track in tracks]
    joints = np.stack([p[0] for p in placed], axis=1)
    vertices = np.stack([p[1] for p in placed], axis=1)
    joints_2d = project_points(joints, K)
    present = _inside(joints_2d, config.width, config.height).any(2) & (joints[..., 2] > 0).all(2)
    extent = np.array([track.rest.extent_m for track in tracks])
    span_px = focal * extent[None] / joints[:, :, 0, 2]
    corruption = _draw_corruption(
        np.random.default_rng(corruption_seq), time_s, config, joints_2d, span_px, present
    )
    faces = np.asarray(data.f, dtype=np.int64)
    visibility, occluded = _visibility(
        joints, vertices, joints_2d, present, corruption.occluders, faces, K,
        (config.height, config.width),
    )  # fmt: skip
    return SequencePlan(
        config=config,
        K=K,
        time_s=time_s,
        is_right=np.array(sides, dtype=bool),
        betas=np.stack([track.betas for track in tracks]),
        tones=np.stack([track.tone for track in tracks]),
        mano_pose=np.stack([p[2] for p in placed], axis=1),
        joints_m=joints,
        vertices_m=vertices,
        joints_2d_px=joints_2d,
        present=present,
        visibility=visibility,
        occluded=occluded,
        **vars(corruption),
        faces=faces,
        look_seed=look_seq,
        frame_seed=frame_seq,
    )


def draw_labels(
    seed: int,
    split: str,
    index: int,
    frames: int,
    config: SequenceConfig = DEFAULT_CONFIG,
    mano: str | os.PathLike[str] | None = None,
) -> dict[str, np.ndarray]:
    """The labels of sequence ``index`` of ``split`` without rendering a pixel: the arrays of
    its ``.npz`` (:data:`LABEL_SHAPES`), equal to what :func:`generate_sequences` writes."""
    return draw_sequence(seed, split, index, frames, config, mano).labels()


def _draw_hand(
    image: np.ndarray,
    vertices_m: np.ndarray,
    faces: np.ndarray,
    K: np.ndarray,
    albedo: np.ndarray,
    light_dir: np.ndarray,
) -> None:
    """Render the hand into ``image (H, W, 3)`` in place, rasterising only its box."""
    height, width = image.shape[:2]
    if vertices_m[:, 2].min() <= 1e-3:
        return
    uv = project_points(vertices_m, K)
    x0, y0 = (max(int(np.floor(v)) - 1, 0) for v in uv.min(0))
    x1 = min(int(np.ceil(uv[:, 0].max())) + 2, width)
    y1 = min(int(np.ceil(uv[:, 1].max())) + 2, height)
    if x1 <= x0 or y1 <= y0:
        return
    shifted = K.copy()
    shifted[0, 2] -= x0
    shifted[1, 2] -= y0
    patch, _ = render_mesh(vertices_m, faces, shifted, image[y0:y1, x0:x1], albedo, light_dir)
    image[y0:y1, x0:x1] = patch


def _child(seed: np.random.SeedSequence, i: int) -> np.random.SeedSequence:
    """Child ``i`` of ``seed`` (what ``seed.spawn`` gives, without counting spawns in it)."""
    return np.random.SeedSequence(seed.entropy, spawn_key=(*seed.spawn_key, i))


def render_frames(plan: SequencePlan, hands: bool = True) -> Iterator[np.ndarray]:
    """The sequence's frames ``(H, W, 3)`` uint8 RGB, one at a time.

    One textured background per sequence (:func:`procedural_background`, drawn
    :data:`BACKGROUND_MARGIN` larger and panning slowly in whole pixels), one light, each
    hand's skin tone with per-vertex jitter; hands drawn farthest first, then the frame's
    occluders (each shaded from its own seed, so it keeps its shade over its episode), then
    light, blur and noise (:func:`apply_corruption`). ``hands=False``: the same frames without
    the hands (what is behind them).
    """
    config = plan.config
    height, width = config.height, config.width
    look = np.random.default_rng(plan.look_seed)
    light_dir = np.array([look.uniform(-1, 1), look.uniform(-1, 1), -look.uniform(0.3, 1.5)])
    margin = max(int(round(BACKGROUND_MARGIN * min(height, width))), 1)
    background = procedural_background(look, (height + 2 * margin, width + 2 * margin))
    pan_start, pan_stop = look.integers(0, 2 * margin + 1, (2, 2))
    albedo = [
        np.clip(tone * (1.0 + 0.04 * look.standard_normal((NUM_VERTICES, 1))), 0.0, 1.0)
        for tone in plan.tones
    ]
    no_joints = np.zeros((NUM_JOINTS, 2))
    for i in range(plan.num_frames):
        x, y = np.rint(pan_start + (pan_stop - pan_start) * i / (plan.num_frames - 1)).astype(int)
        image = background[y : y + height, x : x + width].copy()
        if hands:
            for h in np.argsort(-plan.joints_m[i, :, 0, 2], kind="stable"):
                _draw_hand(image, plan.vertices_m[i, h], plan.faces, plan.K, albedo[h], light_dir)
        for occ in plan.occluders[i]:
            spec = {**occ, "joints": list(range(len(occ["points_px"])))}
            shading = np.random.default_rng(occ["seed"])
            shape = Corruption(severity=float(plan.severity[i]), occluders=[spec])
            image, _ = apply_corruption(image, shape, occ["points_px"], shading)
        if plan.severity[i] > 0.0:
            camera = Corruption(
                severity=float(plan.severity[i]),
                blur_px=float(plan.blur_px[i]),
                blur_angle_rad=float(plan.blur_angle_rad[i]),
                noise_sigma=float(plan.noise_sigma[i]),
                light_gain=float(plan.light_gain[i]),
                gamma=float(plan.gamma[i]),
            )
            noise = np.random.default_rng(_child(plan.frame_seed, i))
            image, _ = apply_corruption(image, camera, no_joints, noise)
        yield np.rint(image * 255.0).astype(np.uint8)


def write_video(
    path: str | os.PathLike[str], frames: Iterable[np.ndarray], fps: int, width: int, height: int
) -> Path:
    """Encode ``frames`` (each ``(height, width, 3)`` uint8 RGB) as H.264 in ``.mp4`` at
    ``path`` (atomically): libx264, yuv420p (FFmpeg's BT.601 conversion), crf 18, one thread
    and no macroblock tree (:data:`X264_PARAMS`: the same bytes on every run), stream rate
    ``fps``, frame ``i`` at ``pts = i / fps``."""
    import av

    rate = Fraction(int(fps))
    with atomic_path(path) as tmp, av.open(str(tmp), "w", format="mp4") as container:
        stream = container.add_stream("libx264", rate=rate)
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        stream.options = {"crf": str(CRF), "x264-params": X264_PARAMS}
        stream.codec_context.thread_count = 1
        for i, frame in enumerate(frames):
            if frame.shape != (height, width, 3) or frame.dtype != np.uint8:
                raise ValueError(
                    f"frame {i}: expected ({height}, {width}, 3) uint8, got {frame.shape} "
                    f"{frame.dtype}"
                )
            video = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
            video.pts, video.time_base = i, 1 / rate
            container.mux(stream.encode(video))
        container.mux(stream.encode(None))
    return Path(path)


def _check_labels(path: Path, labels: dict[str, np.ndarray]) -> None:
    """Refuse labels that are not finite where a hand is present (NaN only where absent)."""
    present = labels["present"]
    for name, array in labels.items():
        if name in _NAN_WHERE_ABSENT:
            check_finite(array[present], path, name)
        else:
            check_finite(array, path, name)


def _write_npz(path: Path, labels: dict[str, np.ndarray]) -> None:
    """An uncompressed ``.npz`` (atomically) whose members carry a fixed time stamp, so that
    the same arrays give the same bytes (``np.savez`` stamps the current time)."""
    _check_labels(path, labels)
    with atomic_open(path, "wb") as handle, zipfile.ZipFile(handle, "w") as archive:
        for name, array in labels.items():
            member = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            with archive.open(member, "w", force_zip64=True) as stream:
                np.lib.format.write_array(stream, np.asanyarray(array), allow_pickle=False)


def sequence_labels(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """Load a sequence's labels (``OUT/{split}/{name}.npz``) as a dict of arrays.

    Read with ``allow_pickle=False``; every array of :data:`LABEL_SHAPES` must be there with
    its shape (``T`` from ``time_s``, ``Hn`` from ``track_id``) and kind, else
    :class:`InputError` names the file and the array.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as archive:
            labels = {name: archive[name] for name in archive.files}
    except FileNotFoundError:
        raise InputError(path, "no such file") from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as error:
        raise InputError(path, f"not a readable .npz of sequence labels ({error})") from None
    missing = [name for name in LABEL_SHAPES if name not in labels]
    if missing:
        raise InputError(path, f"missing label arrays: {', '.join(missing)}")
    sizes = {"T": labels["time_s"].shape[:1], "Hn": labels["track_id"].shape[:1]}
    sizes = {key: value[0] if value else -1 for key, value in sizes.items()}
    for name, (shape, kind) in LABEL_SHAPES.items():
        array = labels[name]
        expected = tuple(sizes.get(d, d) if isinstance(d, str) else d for d in shape)
        if array.shape != expected:
            raise InputError(path, f"{name}: expected shape {expected}, got {array.shape}")
        if array.dtype.kind != kind:
            raise InputError(path, f"{name}: expected dtype kind {kind!r}, got {array.dtype}")
    return {name: labels[name] for name in LABEL_SHAPES}


@dataclass(frozen=True)
class _Job:
    """What the sequences of one run share; ``root`` is the hidden folder being written."""

    seed: int
    frames: int
    config: SequenceConfig
    mano: str | None
    root: Path

    def write(self, split: str, index: int) -> None:
        """Draw sequence ``index`` of ``split`` and write its labels (and video)."""
        plan = draw_sequence(self.seed, split, index, self.frames, self.config, self.mano)
        name = f"{index:05d}"
        _write_npz(self.root / split / f"{name}.npz", plan.labels())
        if split in VIDEO_SPLITS:
            config = self.config
            write_video(
                self.root / split / f"{name}.mp4", render_frames(plan), config.fps,
                config.width, config.height,
            )  # fmt: skip


def _check_request(out: Path, counts: dict[str, int], frames: int, seed: int, workers: int) -> None:
    """The checks that cost nothing, before anything is loaded or created."""
    check_new_folder(out)
    if min(counts.values()) < 0 or sum(counts.values()) == 0:
        got = ", ".join(str(n) for n in counts.values())
        raise InputError(
            out, f"need n_train, n_val, n_eval >= 0 and at least one sequence, got {got}"
        )
    if not 2 <= frames <= MAX_FRAMES:
        raise InputError(out, f"frames must be in [2, {MAX_FRAMES}], got {frames}")
    if not 0 <= seed < 2**32:
        raise InputError(out, f"the seed must be in [0, {2**32 - 1}], got {seed}")
    if workers < 1:
        raise InputError(out, f"workers must be at least 1, got {workers}")


def generate_sequences(
    out: str | os.PathLike[str],
    n_train: int,
    n_val: int = 0,
    n_eval: int = 0,
    frames: int = 90,
    seed: int = 0,
    config: SequenceConfig = DEFAULT_CONFIG,
    workers: int = 1,
    progress: Callable[[int], None] | None = None,
    mano: str | os.PathLike[str] | None = None,
) -> Path:
    """Write ``n_train`` training (labels only), ``n_val`` validation and ``n_eval``
    evaluation sequences (videos and labels) of ``frames`` frames into ``out`` (layout: the
    module docstring).

    ``out`` must not exist or be an empty folder. ``workers``: processes (each sequence is
    drawn and written by one). ``progress`` is called with 1 after each sequence. ``mano``: a
    MANO ``.pkl`` / ``.npz`` (``None``: the procedural hand). Returns ``out``.
    """
    out = Path(out)
    counts = {"training": n_train, "validation": n_val, "evaluation": n_eval}
    _check_request(out, counts, frames, seed, workers)
    mano = None if mano is None else str(mano)
    with partial_folder(out) as tmp:
        sequences = sum(counts.values())
        need = sequences * frames * VERTEX_LABEL_BYTES  # the vertex labels alone
        check_free_space(out, tmp, need, f"{sequences} sequences of {frames} frames")
        _hand_model(mano)  # a bad MANO file is refused before any process starts
        for split in SPLITS:
            (tmp / split).mkdir()
        job = _Job(seed, frames, config, mano, tmp)
        tasks = [(split, i) for split in SPLITS for i in range(counts[split])]
        for _ in _written(job, tasks, workers):
            if progress is not None:
                progress(1)
        manifest = {
            "seed": seed,
            "fps": config.fps,
            "width": config.width,
            "height": config.height,
            "frames": frames,
            "scene": asdict(config),
            "splits": {split: [f"{i:05d}" for i in range(counts[split])] for split in SPLITS},
        }
        write_json(tmp / "sequences.json", manifest, pretty=True)
    return out


def _written(job: _Job, tasks: list[tuple[str, int]], workers: int) -> Iterator[None]:
    """Write every task's sequence here or in ``workers`` processes; yield after each."""
    workers = min(workers, len(tasks))
    if workers <= 1:
        for task in tasks:
            job.write(*task)
            yield
        return
    with contextlib.closing(in_processes(_Job.write, job, tasks, workers, _worker_init)) as done:
        for _ in done:
            yield


def _worker_init() -> None:
    """Start a writing process: the stop-signal policy of pool workers, one torch thread."""
    import torch

    signals.pool_worker_init()
    torch.set_num_threads(1)
