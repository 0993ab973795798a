"""Hands tracked through synthetic videos (``handuq track``) scored against their labels.

Inputs::

    SEQ_ROOT/sequences.json      {"fps", "splits": {"training": [names], "validation": [...],
                                 "evaluation": [...]}, ...}: the manifest of ``handuq synth``
    SEQ_ROOT/{split}/{name}.npz  one video's labels (:data:`LABEL_SHAPES`; ``T`` frames, ``Hn``
                                 hands), read with ``allow_pickle=False``
    TRACKS/{name}.jsonl          ``handuq track``'s lines, one per frame from frame 0:
                                 ``{"frame", "time_s", "hands": [hand, ...]}``; the lines may stop
                                 before the video's end (a stopped run: the frames present are
                                 scored, and counted)

Per frame, predicted and true hands are matched by the rule of
:func:`~handuq.evaluation.temporal.identity_metrics` (box IoU >= 0.3, CLEAR-MOT): a predicted
hand's box is the tight box of its ``joints_2d_px``, a true hand's its ``box_xyxy_px``. Every
matched (frame, hand) pair is scored for two *outputs*: ``raw``, the model's per-frame
``joints_m`` with ``joint_cov_m2`` (and ``cov_m2`` with ``--full-covariance``), and ``fused``,
``fused_joints_m`` with ``fused_joint_cov_m2`` (and ``fused_rel_cov_m2``), where the file has
them. A *segment* is a true hand's run of consecutive frames matched to one predicted track.

Convention:
    Errors in mm; accelerations and jitter in mm/frame^2 at the video's frame rate (``fps``,
    reported beside them). Per-frame values pool by concatenation over segments and videos,
    every scored frame weighing the same (:mod:`handuq.evaluation.temporal`). Wrist-relative
    joints are joints 1-20 minus joint 0, flat joint-major ``(60,)``. Coverage is at the
    nominal level :data:`COVERAGE_LEVEL`, in two frames that answer different questions:
    ``wrist_relative`` (joints 1-20 and the 20 bones, from the full covariance of the
    wrist-relative joints: ``fused_rel_cov_m2``, or ``A cov_m2 A^T``; only where the file
    holds them) and ``camera_frame`` (the 21 joints in the camera frame, from the 3 x 3 blocks
    ``joint_cov_m2`` / ``fused_joint_cov_m2``: the wrist's own uncertainty included, no bones,
    since blocks carry no cross-joint covariance).
"""

from __future__ import annotations

import json
import math
import os
import re
import zipfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from itertools import count
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from handuq.errors import InputError
from handuq.evaluation.calibration import joint_mahalanobis_sq
from handuq.evaluation.io import COORDINATE_LIMIT_M
from handuq.evaluation.table import format_number, markdown_table
from handuq.evaluation.temporal import (
    IOU_THRESHOLD,
    FrameHands,
    IdentityMetrics,
    _match_frame,
    acceleration_error_mm,
    bone_length_spread_mm,
    frame_pa_mpjpe_mm,
    frame_rr_mpjpe_mm,
    identity_metrics,
    jitter_mm,
    present_frames,
    track_coverage,
)
from handuq.evaluation.uncertainty import CORRELATION_JOINTS
from handuq.fileio import (
    DATA_BYTES,
    SMALL_BYTES,
    RepeatedKey,
    npy_header,
    open_regular_file,
    read_json,
    unique_keys,
)
from handuq.topology import (
    JOINT_DIM,
    NUM_JOINTS,
    OUT_DIM,
    ROOT_JOINT,
    SEQUENCE_LABEL_SHAPES,
)

__all__ = [
    "COVERAGE_LEVEL",
    "LABEL_SHAPES",
    "MANIFEST_FILE",
    "OUTPUTS",
    "evaluate_tracks",
    "load_sequence_labels",
    "tracks_report",
    "wrist_relative_map",
]

MANIFEST_FILE = "sequences.json"
COVERAGE_LEVEL = 0.95
MAX_LINE_BYTES = SMALL_BYTES  # a frame of two hands with --full-covariance is about 0.4 MB
# the labels of one video (topology.SEQUENCE_LABEL_SHAPES, as handuq.data.sequences writes
# them), its track ids of any integer kind
LABEL_SHAPES: dict[str, tuple[tuple[int | str, ...], str]] = {
    **SEQUENCE_LABEL_SHAPES,
    "track_id": (("Hn",), "iu"),
}
_SCORED_LABELS = ("time_s", "K", "track_id", "is_right", "present", "joints_m", "box_xyxy_px",
                  "corrupted")  # fmt: skip
# output -> its keys: joints (21, 3), 3 x 3 blocks (21, 3, 3), full covariance (raw: 63 x 63
# camera frame; fused: 60 x 60 wrist-relative)
OUTPUTS: dict[str, tuple[str, str, str]] = {
    "raw": ("joints_m", "joint_cov_m2", "cov_m2"),
    "fused": ("fused_joints_m", "fused_joint_cov_m2", "fused_rel_cov_m2"),
}
_REQUIRED_HAND_KEYS = ("track_id", "side", "is_right", "detected", "box_xyxy_px", "K",
                       "joints_m", "joint_cov_m2", "joints_2d_px")  # fmt: skip
_REL = tuple(CORRELATION_JOINTS)  # joints 1-20
_REL_DIM = len(_REL) * JOINT_DIM  # 60
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")  # a sequence name is a file name, no path
_SYMMETRY_RTOL = 1e-6
_VARIANCE_LIMIT_M2 = COORDINATE_LIMIT_M**2


def wrist_relative_map() -> np.ndarray:
    """``A (60, 63)``: the flat wrist-relative joints 1-20 (joint-major) as a linear map of the
    flat camera-frame joints, ``x_j - x_0``; a covariance ``C (63, 63)`` maps to
    ``A C A^T (60, 60)``."""
    a = np.zeros((_REL_DIM, OUT_DIM))
    for k, joint in enumerate(_REL):
        for c in range(JOINT_DIM):
            a[JOINT_DIM * k + c, JOINT_DIM * joint + c] = 1.0
            a[JOINT_DIM * k + c, JOINT_DIM * ROOT_JOINT + c] = -1.0
    return a


_A = wrist_relative_map()


# ---------------------------------------------------------------- labels and the manifest


def _shape_text(shape: Sequence[int]) -> str:
    return " x ".join(map(str, shape)) if len(shape) else "a scalar"


def _member_headers(archive: Any, path: Path) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """``{name: (shape, dtype)}`` of every ``.npy`` member of an open ``np.load`` archive,
    from the headers alone (no array is read)."""
    headers = {}
    for member in archive.zip.namelist():
        name = member[:-4] if member.endswith(".npy") else member
        with archive.zip.open(member) as stream:
            try:
                headers[name] = npy_header(stream, name)
            except ValueError as error:
                raise InputError(path, str(error)) from None
    return headers


def _check_headers(path: Path, headers: dict[str, tuple[tuple[int, ...], np.dtype]]) -> None:
    missing = [name for name in LABEL_SHAPES if name not in headers]
    if missing:
        raise InputError(path, f"missing label arrays: {', '.join(missing)}")
    for name in ("time_s", "track_id"):
        if len(headers[name][0]) != 1:
            raise InputError(path, f"{name}: expected a 1-D array, got shape {headers[name][0]}")
    sizes = {"T": headers["time_s"][0][0], "Hn": headers["track_id"][0][0]}
    for name, (shape, kinds) in LABEL_SHAPES.items():
        got, dtype = headers[name]
        expected = tuple(sizes[d] if isinstance(d, str) else d for d in shape)
        if got != expected:
            raise InputError(
                path, f"{name}: expected shape {expected} (T, Hn from time_s, track_id), got {got}"
            )
        if dtype.kind not in kinds:
            raise InputError(path, f"{name}: expected dtype kind {kinds!r}, got {dtype}")


def load_sequence_labels(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """The labels of one video that the scoring reads (``time_s, K, track_id, is_right,
    present, joints_m, box_xyxy_px, corrupted``), float64 where floats.

    Every array of :data:`LABEL_SHAPES` must be in the ``.npz`` with its shape and dtype kind
    (checked from the headers, before any array is read); then ``time_s`` must be finite and
    increasing, ``K`` finite, the track ids unique, and joints (within
    ``COORDINATE_LIMIT_M``) and boxes finite wherever a hand is present. Anything else raises
    :class:`InputError` naming the file.
    """
    path = Path(path)
    with open_regular_file(path) as handle:
        size = os.fstat(handle.fileno()).st_size
        if size > DATA_BYTES:
            raise InputError(
                path, f"{size} bytes, more than the {DATA_BYTES} a label file may hold"
            )
        if handle.read(2) != b"PK":  # np.load would try anything else as a pickle
            raise InputError(path, "not an .npz archive (a zip file) of sequence labels")
        handle.seek(0)
        try:
            archive = np.load(handle, allow_pickle=False)
            with archive:
                _check_headers(path, _member_headers(archive, path))
                labels = {name: archive[name] for name in _SCORED_LABELS}
        except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as error:
            raise InputError(path, f"not a readable .npz of sequence labels ({error})") from None
    _check_label_values(path, labels)
    return {
        name: array.astype(np.float64) if array.dtype.kind == "f" else array
        for name, array in labels.items()
    }


def _check_label_values(path: Path, labels: dict[str, np.ndarray]) -> None:
    time_s, present = labels["time_s"], labels["present"]
    if not len(time_s):
        raise InputError(path, "time_s: no frames")
    if not np.isfinite(time_s).all() or (np.diff(time_s) <= 0).any():
        raise InputError(path, "time_s: not finite and strictly increasing")
    if not np.isfinite(labels["K"]).all():
        raise InputError(path, "K: NaN or infinite values")
    ids = labels["track_id"]
    if len(np.unique(ids)) != len(ids):
        raise InputError(path, f"track_id: ids not unique ({ids.tolist()})")
    joints, boxes = labels["joints_m"][present], labels["box_xyxy_px"][present]
    if not (np.isfinite(joints).all() and (np.abs(joints) <= COORDINATE_LIMIT_M).all()):
        raise InputError(
            path, f"joints_m: NaN, infinite or beyond {COORDINATE_LIMIT_M} m where present"
        )
    if not np.isfinite(boxes).all() or (boxes[:, 2:] < boxes[:, :2]).any():
        raise InputError(path, "box_xyxy_px: not finite x_min, y_min, x_max, y_max where present")


def _read_manifest(
    seq_root: Path, split: str, names: Sequence[str] | None
) -> tuple[float, list[str]]:
    """The frame rate and the sequence names to score, from ``SEQ_ROOT/sequences.json``."""
    path = seq_root / MANIFEST_FILE
    manifest = read_json(path, SMALL_BYTES)
    if not isinstance(manifest, dict) or not isinstance(manifest.get("splits"), dict):
        raise InputError(path, 'expected an object with "fps" and "splits"')
    fps = manifest.get("fps")
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not 0 < fps < math.inf:
        raise InputError(path, f"fps: expected a positive number, got {fps!r}")
    splits = manifest["splits"]
    if split not in splits:
        raise InputError(path, f"no split {split!r} (splits: {', '.join(map(str, splits))})")
    listed = splits[split]
    if not isinstance(listed, list) or not all(
        isinstance(n, str) and _NAME.match(n) for n in listed
    ):
        raise InputError(path, f"splits.{split}: expected a list of sequence names")
    if names is None:
        names = listed
    else:
        for name in names:
            if name not in listed:
                raise InputError(path, f"sequence {name!r} is not in the {split} split")
    if not names:
        raise InputError(path, f"the {split} split holds no sequences")
    return float(fps), list(names)


# ---------------------------------------------------------------- predictions


@dataclass
class _Hand:
    """One predicted hand of one frame, parsed and checked."""

    track_id: int
    is_right: bool
    box_px: np.ndarray  # (4,) tight box of joints_2d_px
    joints_m: dict[str, np.ndarray]  # output -> (21, 3)
    blocks_m2: dict[str, np.ndarray]  # output -> (21, 3, 3)
    rel_cov_m2: dict[str, np.ndarray]  # output -> (60, 60), wrist-relative joints 1-20


class _Bad(Exception):
    """A problem of one value of a line, completed with the file and the line by the reader."""


def _numbers(value: Any, shape: tuple[int, ...], key: str, limit: float | None) -> np.ndarray:
    """``value`` as a float64 array of ``shape``: JSON numbers only (no booleans, strings or
    nulls), finite, and within ``limit`` in absolute value when given."""
    try:
        items = np.array(value, dtype=object)
    except ValueError:
        items = np.empty(0, dtype=object)
    if items.shape != shape:
        raise _Bad(f"{key}: expected {_shape_text(shape)} numbers")
    flat = items.ravel()
    if not {type(item) for item in flat} <= {int, float}:
        raise _Bad(f"{key}: a value that is not a number (null, a boolean, a string)")
    try:
        array = flat.astype(np.float64).reshape(shape)
    except OverflowError:
        raise _Bad(f"{key}: a number too large") from None
    if not np.isfinite(array).all():
        raise _Bad(f"{key}: NaN or infinite value")
    if limit is not None and (np.abs(array) > limit).any():
        raise _Bad(f"{key}: a value beyond {limit:g} (a unit mistake?)")
    return array


def _covariance(value: Any, shape: tuple[int, ...], key: str) -> np.ndarray:
    """A covariance (or a stack of ``d x d`` ones), m^2: symmetric (within 1e-6 of its
    largest entry, then symmetrised) with variances in (0, (100 m)^2]."""
    cov = _numbers(value, shape, key, None)
    transposed = np.swapaxes(cov, -1, -2)
    if np.abs(cov - transposed).max() > _SYMMETRY_RTOL * np.abs(cov).max():
        raise _Bad(f"{key}: not symmetric")
    variances = np.diagonal(cov, axis1=-2, axis2=-1)
    if (variances <= 0).any() or (variances > _VARIANCE_LIMIT_M2).any():
        raise _Bad(f"{key}: a variance not in (0, {_VARIANCE_LIMIT_M2:g}] m^2")
    return 0.5 * (cov + transposed)


def _flag(hand: dict, key: str) -> bool:
    if not isinstance(hand[key], bool):
        raise _Bad(f"{key}: expected true or false, got {hand[key]!r}")
    return hand[key]


def _parse_hand(hand: Any) -> _Hand:
    if not isinstance(hand, dict):
        raise _Bad("expected an object")
    missing = [key for key in _REQUIRED_HAND_KEYS if key not in hand]
    if missing:
        raise _Bad(f"missing keys: {', '.join(missing)}")
    track_id = hand["track_id"]
    if type(track_id) is not int:
        raise _Bad(f"track_id: expected an integer, got {track_id!r}")
    if hand["side"] not in ("right", "left"):
        raise _Bad(f'side: expected "right" or "left", got {hand["side"]!r}')
    is_right = _flag(hand, "is_right")
    if is_right != (hand["side"] == "right"):
        raise _Bad(f"is_right {str(is_right).lower()} contradicts side {hand['side']!r}")
    _flag(hand, "detected")
    _numbers(hand["box_xyxy_px"], (4,), "box_xyxy_px", None)
    _numbers(hand["K"], (3, 3), "K", None)
    points_px = _numbers(hand["joints_2d_px"], (NUM_JOINTS, 2), "joints_2d_px", None)
    parsed = _Hand(track_id, is_right, np.concatenate([points_px.min(0), points_px.max(0)]),
                   {}, {}, {})  # fmt: skip
    block_shape = (NUM_JOINTS, JOINT_DIM, JOINT_DIM)
    for output, (joints_key, blocks_key, full_key) in OUTPUTS.items():
        if joints_key not in hand:
            for key in (blocks_key, full_key):
                if key in hand:
                    raise _Bad(f"{key} without {joints_key}")
            continue
        if blocks_key not in hand and (output == "raw" or full_key in hand):
            raise _Bad(f"{joints_key} without {blocks_key}")
        joints = _numbers(hand[joints_key], (NUM_JOINTS, JOINT_DIM), joints_key,
                          COORDINATE_LIMIT_M)  # fmt: skip
        parsed.joints_m[output] = joints
        if blocks_key in hand:  # fused joints may come without a covariance (a smoother's)
            parsed.blocks_m2[output] = _covariance(hand[blocks_key], block_shape, blocks_key)
        if full_key in hand:
            if output == "raw":
                cov = _covariance(hand[full_key], (OUT_DIM, OUT_DIM), full_key)
                parsed.rel_cov_m2[output] = _A @ cov @ _A.T
            else:
                parsed.rel_cov_m2[output] = _covariance(hand[full_key], (_REL_DIM, _REL_DIM),
                                                        full_key)  # fmt: skip
    return parsed


def _parse_line(line: bytes, frame: int, time_s: np.ndarray, tolerance_s: float) -> list[_Hand]:
    try:
        record = json.loads(line.decode("utf-8"), object_pairs_hook=unique_keys)
    except UnicodeDecodeError as error:
        raise _Bad(f"not UTF-8 text (byte {error.start})") from None
    except json.JSONDecodeError as error:
        raise _Bad(f"not valid JSON ({error.msg})") from None
    except RecursionError:
        raise _Bad("not valid JSON (nested too deeply)") from None
    except RepeatedKey as error:
        raise _Bad(f"the key {error.key!r} appears twice in one object") from None
    if not isinstance(record, dict):
        raise _Bad('expected an object {"frame", "time_s", "hands"}')
    missing = [key for key in ("frame", "time_s", "hands") if key not in record]
    if missing:
        raise _Bad(f"missing keys: {', '.join(missing)}")
    if type(record["frame"]) is not int or record["frame"] != frame:
        raise _Bad(f"frame: expected {frame} (lines in frame order from 0), got "
                   f"{record['frame']!r}")  # fmt: skip
    if frame >= len(time_s):
        raise _Bad(f"frame {frame} beyond the {len(time_s)} frames of the labels")
    when = _numbers(record["time_s"], (), "time_s", None)
    if abs(float(when) - time_s[frame]) > tolerance_s:
        raise _Bad(f"time_s {float(when):g} is not the labels' {time_s[frame]:g} s of frame "
                   f"{frame}: another video's predictions?")  # fmt: skip
    if not isinstance(record["hands"], list):
        raise _Bad("hands: expected a list")
    hands = []
    for index, hand in enumerate(record["hands"]):
        try:
            hands.append(_parse_hand(hand))
        except _Bad as error:
            raise _Bad(f"hand {index}: {error}") from None
    ids = [hand.track_id for hand in hands]
    if len(set(ids)) != len(ids):
        raise _Bad(f"hands: track ids not unique in the frame ({ids})")
    return hands


def _read_frames(path: Path, time_s: np.ndarray, fps: float) -> Iterator[tuple[int, list[_Hand]]]:
    """``(line number, hands)`` of each line of a ``.jsonl`` file, read within bounds (the
    file's size, each line's); a problem raises :class:`InputError` naming the file and line."""
    with open_regular_file(path) as handle:
        size = os.fstat(handle.fileno()).st_size
        if size > DATA_BYTES:
            raise InputError(path, f"{size} bytes, more than the {DATA_BYTES} this file may hold")
        for number in count(1):
            try:
                line = handle.readline(MAX_LINE_BYTES + 1)
            except OSError as error:
                raise InputError(path, f"line {number}: cannot read ({error.strerror})") from None
            if not line:
                return
            if len(line) > MAX_LINE_BYTES:
                raise InputError(path, f"line {number}: longer than {MAX_LINE_BYTES} bytes")
            try:
                hands = _parse_line(line, number - 1, time_s, 0.5 / fps)
            except _Bad as error:
                raise InputError(path, f"line {number}: {error}") from None
            yield number, hands


# ---------------------------------------------------------------- scoring


@dataclass
class _Coverage:
    """Coverage hit counts of one output in one frame (``wrist_relative``,
    ``camera_frame``) over ``num_hands`` scored hands: per joint, and per bone where the
    covariance allows."""

    source: str
    joint_hits: np.ndarray
    bone_hits: np.ndarray | None
    num_hands: int = 0

    def add(self, other: _Coverage) -> None:
        self.joint_hits = self.joint_hits + other.joint_hits
        if self.bone_hits is not None and other.bone_hits is not None:
            self.bone_hits = self.bone_hits + other.bone_hits
        self.num_hands += other.num_hands

    def summary(self) -> dict[str, Any]:
        n = self.num_hands
        shares = self.joint_hits / n if n else np.full(len(self.joint_hits), np.nan)
        out: dict[str, Any] = {
            "source": self.source,
            "num_hands": n,
            "joint_pooled": _number(shares.mean()),
            "joint": [_number(v) for v in shares],
        }
        if self.bone_hits is not None:
            bones = self.bone_hits / n if n else np.full(len(self.bone_hits), np.nan)
            out.update(bone_pooled=_number(bones.mean()), bone=[_number(v) for v in bones])
        return out


_SOURCES = {
    ("raw", "wrist_relative"): "cov_m2 mapped to the wrist-relative joints (A cov A^T)",
    ("fused", "wrist_relative"): "fused_rel_cov_m2",
    ("raw", "camera_frame"): "joint_cov_m2 (3 x 3 blocks, camera frame)",
    ("fused", "camera_frame"): "fused_joint_cov_m2 (3 x 3 blocks, camera frame)",
}


@dataclass
class _Output:
    """One output's scores over one or several videos, before they are summarised."""

    rr_mm: list[np.ndarray] = field(default_factory=list)  # per matched pair
    pa_mm: list[np.ndarray] = field(default_factory=list)
    corrupted: list[np.ndarray] = field(default_factory=list)
    accel_mm: list[np.ndarray] = field(default_factory=list)  # per frame of each segment
    jitter_mm: list[np.ndarray] = field(default_factory=list)
    spread_mm: list[tuple[float, int]] = field(default_factory=list)  # per segment, weight
    num_segments: int = 0
    coverage: dict[str, _Coverage] = field(default_factory=dict)

    def add(self, other: _Output) -> None:
        for name in ("rr_mm", "pa_mm", "corrupted", "accel_mm", "jitter_mm", "spread_mm"):
            getattr(self, name).extend(getattr(other, name))
        self.num_segments += other.num_segments
        for frame, cov in other.coverage.items():
            if frame in self.coverage:
                self.coverage[frame].add(cov)
            else:
                self.coverage[frame] = _Coverage(cov.source, cov.joint_hits.copy(),
                                                 None if cov.bone_hits is None
                                                 else cov.bone_hits.copy(),
                                                 cov.num_hands)  # fmt: skip


@dataclass
class _Scored:
    """One video's (or several pooled) scores."""

    num_frames: int
    num_frames_scored: int
    identity: IdentityMetrics
    outputs: dict[str, _Output]
    gt_jitter_mm: list[np.ndarray]
    gt_spread_mm: list[tuple[float, int]]


@dataclass
class _Pair:
    frame: int
    hand: int  # index into the labels' hands
    track_id: int
    corrupted: bool
    gt_joints_m: np.ndarray
    joints_m: dict[str, np.ndarray]  # output -> (21, 3), the predicted hand's


def _hits(gt_joints_m: np.ndarray, hand: _Hand, output: str, where: str) -> dict[str, _Coverage]:
    """Coverage hits of one matched hand's output: ``camera_frame`` always,
    ``wrist_relative`` where the hand has the full covariance."""
    if output not in hand.blocks_m2:
        return {}
    joints, blocks = hand.joints_m[output], hand.blocks_m2[output]
    bound = stats.chi2.ppf(COVERAGE_LEVEL, JOINT_DIM)
    try:
        m2 = joint_mahalanobis_sq((joints - gt_joints_m)[None], blocks[None])[0]
    except np.linalg.LinAlgError:
        raise _Bad(f"{where}: {OUTPUTS[output][1]}: a block not positive definite") from None
    hits = {"camera_frame": _Coverage(_SOURCES[output, "camera_frame"],
                                      (m2 <= bound).astype(np.int64), None, 1)}  # fmt: skip
    if output in hand.rel_cov_m2:
        rel = joints[list(_REL)] - joints[ROOT_JOINT]
        try:
            result = track_coverage(gt_joints_m[None], rel[None], hand.rel_cov_m2[output][None],
                                    COVERAGE_LEVEL)  # fmt: skip
        except ValueError:
            raise _Bad(f"{where}: {OUTPUTS[output][2]}: not positive definite for a joint or "
                       "bone") from None  # fmt: skip
        hits["wrist_relative"] = _Coverage(
            _SOURCES[output, "wrist_relative"], np.rint(result.joint).astype(np.int64),
            np.rint(result.bone).astype(np.int64), 1,
        )  # fmt: skip
    return hits


def _segments(pairs: list[_Pair]) -> list[list[int]]:
    """Indices of ``pairs`` (in frame order) per segment: a true hand's consecutive frames
    matched to one predicted track."""
    segments: list[list[int]] = []
    last: dict[int, int] = {}  # true hand -> its current segment's index
    for index, pair in enumerate(pairs):
        current = last.get(pair.hand)
        if current is not None:
            previous = pairs[segments[current][-1]]
            if previous.frame == pair.frame - 1 and previous.track_id == pair.track_id:
                segments[current].append(index)
                continue
        last[pair.hand] = len(segments)
        segments.append([index])
    return segments


def _spread(joints_m: np.ndarray) -> tuple[float, int] | None:
    """A segment's bone-length spread and its weight (present frames); none under 2 frames."""
    frames = int(present_frames(joints_m).sum())
    return (bone_length_spread_mm(joints_m), frames) if frames >= 2 else None


def _score_pairs(pairs: list[_Pair], outputs_seen: set[str]) -> tuple[dict, list, list]:
    """Per-pair and per-segment scores of each output seen, and the truth's own."""
    gt = np.array([pair.gt_joints_m for pair in pairs]).reshape(-1, NUM_JOINTS, JOINT_DIM)
    corrupted = np.array([pair.corrupted for pair in pairs], dtype=bool)
    segments = _segments(pairs)
    nan_hand = np.full((NUM_JOINTS, JOINT_DIM), np.nan)
    scores: dict[str, _Output] = {}
    for output in OUTPUTS:
        if output not in outputs_seen:
            continue
        pred = np.array([pair.joints_m.get(output, nan_hand) for pair in pairs])
        pred = pred.reshape(gt.shape)
        score = _Output(num_segments=len(segments))
        has = present_frames(pred)
        score.rr_mm.append(frame_rr_mpjpe_mm(gt, pred)[has])
        score.pa_mm.append(frame_pa_mpjpe_mm(gt, pred)[has])
        score.corrupted.append(corrupted[has])
        for segment in segments:
            score.accel_mm.append(acceleration_error_mm(gt[segment], pred[segment]))
            score.jitter_mm.append(jitter_mm(pred[segment]))
            if (spread := _spread(pred[segment])) is not None:
                score.spread_mm.append(spread)
        scores[output] = score
    gt_jitter = [jitter_mm(gt[segment]) for segment in segments]
    gt_spread = [s for segment in segments if (s := _spread(gt[segment])) is not None]
    return scores, gt_jitter, gt_spread


def _score_video(labels: dict[str, np.ndarray], path: Path, fps: float) -> _Scored:
    present, boxes = labels["present"], labels["box_xyxy_px"]
    gt_frames: list[FrameHands] = []
    pred_frames: list[FrameHands] = []
    pairs: list[_Pair] = []
    outputs_seen: set[str] = set()
    coverage: dict[str, dict[str, _Coverage]] = {}
    last_match: dict[int, int] = {}
    for number, hands in _read_frames(path, labels["time_s"], fps):
        t = number - 1
        on = np.flatnonzero(present[t])
        gt = FrameHands(labels["track_id"][on], labels["is_right"][on], boxes[t, on])
        pred = FrameHands(
            np.array([hand.track_id for hand in hands], dtype=np.int64),
            np.array([hand.is_right for hand in hands], dtype=bool),
            np.array([hand.box_px for hand in hands]).reshape(-1, 4),
        )
        gt_frames.append(gt)
        pred_frames.append(pred)
        for hand in hands:
            outputs_seen.update(hand.joints_m)
        for i, j in _match_frame(gt, pred, last_match, IOU_THRESHOLD):
            last_match[int(gt.ids[i])] = int(pred.ids[j])
            h, hand = int(on[i]), hands[j]
            pair = _Pair(t, h, hand.track_id, bool(labels["corrupted"][t, h]),
                         labels["joints_m"][t, h], hand.joints_m)  # fmt: skip
            pairs.append(pair)
            for output in hand.joints_m:
                try:
                    hits = _hits(pair.gt_joints_m, hand, output, f"hand {j}")
                except _Bad as error:
                    raise InputError(path, f"line {number}: {error}") from None
                for frame, cov in hits.items():
                    target = coverage.setdefault(output, {})
                    if frame in target:
                        target[frame].add(cov)
                    else:
                        target[frame] = cov
    identity = identity_metrics(gt_frames, pred_frames, IOU_THRESHOLD)
    scores, gt_jitter, gt_spread = _score_pairs(pairs, outputs_seen)
    for output, score in scores.items():
        score.coverage = coverage.get(output, {})
    return _Scored(len(labels["time_s"]), len(gt_frames), identity, scores, gt_jitter, gt_spread)


# ---------------------------------------------------------------- summaries


def _number(value: float) -> float | None:
    """A JSON-ready float: ``None`` where undefined (NaN)."""
    value = float(value)
    return value if math.isfinite(value) else None


def _mean(parts: list[np.ndarray]) -> float | None:
    values = np.concatenate(parts) if parts else np.empty(0)
    values = values[np.isfinite(values)]
    return _number(values.mean()) if len(values) else None


def _weighted(spreads: list[tuple[float, int]]) -> float | None:
    spreads = [(v, w) for v, w in spreads if math.isfinite(v)]
    if not spreads:
        return None
    values, weights = np.array(spreads).T
    return _number(np.average(values, weights=weights))


def _output_summary(score: _Output) -> dict[str, Any]:
    rr = np.concatenate(score.rr_mm) if score.rr_mm else np.empty(0)
    pa = np.concatenate(score.pa_mm) if score.pa_mm else np.empty(0)
    corrupted = np.concatenate(score.corrupted) if score.corrupted else np.empty(0, bool)
    groups = {"all": np.ones(len(rr), bool), "corrupted": corrupted, "clean": ~corrupted}
    coverage: dict[str, Any] = {"level": COVERAGE_LEVEL}
    for frame in ("wrist_relative", "camera_frame"):
        cov = score.coverage.get(frame)
        coverage[frame] = None if cov is None else cov.summary()
    return {
        "num_hands": {name: int(mask.sum()) for name, mask in groups.items()},
        "rr_mpjpe_mm": {name: _mean([rr[mask]]) for name, mask in groups.items()},
        "pa_mpjpe_mm": {name: _mean([pa[mask]]) for name, mask in groups.items()},
        "accel_error_mm": _mean(score.accel_mm),
        "jitter_mm": _mean(score.jitter_mm),
        "bone_length_spread_mm": _weighted(score.spread_mm),
        "num_segments": score.num_segments,
        "coverage": coverage,
    }


def _identity_summary(identity: IdentityMetrics) -> dict[str, Any]:
    counts = {name: getattr(identity, name) for name in IdentityMetrics.__dataclass_fields__}
    return {**counts, "mota": _number(identity.mota),
            "side_error_rate": _number(identity.side_error_rate)}  # fmt: skip


def _pool(scored: list[_Scored]) -> _Scored:
    fields_ = IdentityMetrics.__dataclass_fields__
    identity = IdentityMetrics(
        **{name: sum(getattr(s.identity, name) for s in scored) for name in fields_}
    )
    outputs: dict[str, _Output] = {}
    for s in scored:
        for output, score in s.outputs.items():
            outputs.setdefault(output, _Output()).add(score)
    return _Scored(
        num_frames=sum(s.num_frames for s in scored),
        num_frames_scored=sum(s.num_frames_scored for s in scored),
        identity=identity,
        outputs={output: outputs[output] for output in OUTPUTS if output in outputs},
        gt_jitter_mm=[part for s in scored for part in s.gt_jitter_mm],
        gt_spread_mm=[part for s in scored for part in s.gt_spread_mm],
    )


def _summary(scored: _Scored) -> dict[str, Any]:
    return {
        "num_frames": scored.num_frames,
        "num_frames_scored": scored.num_frames_scored,
        "identity": _identity_summary(scored.identity),
        "raw": _output_summary(scored.outputs["raw"]) if "raw" in scored.outputs else None,
        "fused": _output_summary(scored.outputs["fused"]) if "fused" in scored.outputs else None,
        "gt": {
            "jitter_mm": _mean(scored.gt_jitter_mm),
            "bone_length_spread_mm": _weighted(scored.gt_spread_mm),
        },  # fmt: skip
    }


def evaluate_tracks(
    seq_root: str | os.PathLike[str],
    split: str,
    tracks_dir: str | os.PathLike[str],
    names: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Score ``handuq track``'s outputs for the videos of one split against their labels.

    ``seq_root``: the folder of ``sequences.json`` and ``{split}/{name}.npz``; ``tracks_dir``:
    ``{name}.jsonl`` per video; ``names``: the videos to score (default: every one of the
    split). Every prediction file must exist (checked first); each file is checked as it is
    read, and a broken line or a label file of the wrong shape raises :class:`InputError`
    naming it (and the line).

    Returns a JSON-ready dict (``None`` where a value is undefined): ``split``, ``fps``,
    ``iou_threshold``, ``coverage_level``, ``pooled`` (every video's frames together, plus
    ``num_sequences`` and ``incomplete``: the videos whose lines stop early) and ``sequences``
    (``{name: ...}``, each with ``complete``). A block holds ``num_frames``,
    ``num_frames_scored``, ``identity`` (the counts of
    :class:`~handuq.evaluation.temporal.IdentityMetrics`, ``mota``, ``side_error_rate``),
    ``raw`` and ``fused`` (``None`` when no hand has that output): ``num_hands``,
    ``rr_mpjpe_mm`` and ``pa_mpjpe_mm`` (each ``all``, ``corrupted``, ``clean``: the truth's
    ``corrupted`` flag), ``accel_error_mm`` and ``jitter_mm`` (mm/frame^2, over segments),
    ``bone_length_spread_mm`` (segments of 2 frames or more, weighted by their frames),
    ``num_segments``, ``coverage`` (``level``; ``wrist_relative`` and ``camera_frame``, each
    ``None`` where the file lacks the covariance: ``source``, ``num_hands``, ``joint``,
    ``joint_pooled`` and, wrist-relative only, ``bone``, ``bone_pooled``); and ``gt`` (the
    truth's own ``jitter_mm`` and ``bone_length_spread_mm`` over the same segments).
    """
    seq_root, tracks_dir = Path(seq_root), Path(tracks_dir)
    fps, names = _read_manifest(seq_root, split, names)
    paths = {name: tracks_dir / f"{name}.jsonl" for name in names}
    for name, path in paths.items():
        if not path.exists() and not path.is_symlink():
            raise InputError(path, f"no predictions for sequence {name} of the {split} split")
    per_video: dict[str, _Scored] = {}
    for name, path in paths.items():
        labels = load_sequence_labels(seq_root / split / f"{name}.npz")
        per_video[name] = _score_video(labels, path, fps)
    sequences = {}
    for name, scored in per_video.items():
        sequences[name] = {
            **_summary(scored),
            "complete": scored.num_frames_scored == scored.num_frames,
        }
    pooled = {
        **_summary(_pool(list(per_video.values()))),
        "num_sequences": len(per_video),
        "incomplete": [name for name, s in sequences.items() if not s["complete"]],
    }
    return {
        "dataset": "sequences",
        "split": split,
        "fps": fps,
        "iou_threshold": IOU_THRESHOLD,
        "coverage_level": COVERAGE_LEVEL,
        "pooled": pooled,
        "sequences": sequences,
    }


# ---------------------------------------------------------------- report


def _cell(value: float | None, digits: int = 2) -> str:
    return format_number(value, digits)


def _output_row(label: str, block: dict | None) -> list[str]:
    if block is None:
        return [label, "0", *["-"] * 12]
    coverage = block["coverage"]
    rel, cam = coverage["wrist_relative"] or {}, coverage["camera_frame"] or {}
    return [
        label,
        str(block["num_hands"]["all"]),
        *(_cell(block["rr_mpjpe_mm"][group]) for group in ("all", "corrupted", "clean")),
        *(_cell(block["pa_mpjpe_mm"][group]) for group in ("all", "corrupted", "clean")),
        _cell(block["accel_error_mm"]),
        _cell(block["jitter_mm"]),
        _cell(block["bone_length_spread_mm"]),
        _cell(rel.get("joint_pooled"), 3),
        _cell(rel.get("bone_pooled"), 3),
        _cell(cam.get("joint_pooled"), 3),
    ]


def tracks_report(metrics: dict[str, Any]) -> str:
    """The Markdown report of :func:`evaluate_tracks`' result: the pooled raw and fused rows
    beside the truth's own jitter and spread, the identity counts, and one row per video."""
    pooled, level = metrics["pooled"], f"{metrics['coverage_level'] * 100:g}%"
    lines = [
        f"# Tracked videos: {metrics['split']} split",
        "",
        f"{pooled['num_sequences']} videos, {pooled['num_frames_scored']} of "
        f"{pooled['num_frames']} frames scored, {metrics['fps']:g} fps; hands matched by box "
        f"IoU >= {metrics['iou_threshold']:g}. Errors in mm over the matched hands "
        "(corrupted / clean: the labels' flag); acceleration error and jitter in mm/frame² "
        "over each hand's consecutive matched frames.",
    ]
    if pooled["incomplete"]:
        stopped = ", ".join(
            f"{name} ({metrics['sequences'][name]['num_frames_scored']} of "
            f"{metrics['sequences'][name]['num_frames']})"
            for name in pooled["incomplete"]
        )
        lines += ["", f"Stopped runs, scored up to their last line: {stopped}."]
    header = ["output", "hands", "RR-MPJPE (mm)", "corrupted", "clean", "PA-MPJPE (mm)",
              "corrupted", "clean", "accel. error (mm/frame²)", "jitter (mm/frame²)",
              "bone spread (mm)", f"cov@{level} joints", f"cov@{level} bones",
              f"cov@{level} joints (camera)"]  # fmt: skip
    truth = ["truth", "-", *["-"] * 7, _cell(pooled["gt"]["jitter_mm"]),
             _cell(pooled["gt"]["bone_length_spread_mm"]), "-", "-", "-"]  # fmt: skip
    rows = [_output_row("raw", pooled["raw"]), _output_row("fused", pooled["fused"]), truth]
    lines += ["", markdown_table(header, rows), ""]
    lines.append(
        f"cov@{level} joints and bones: wrist-relative joints 1-20 and bone vectors under the "
        "full covariance (raw: cov_m2 as A cov Aᵀ; fused: fused_rel_cov_m2), `-` where the "
        "file has none (track with --full-covariance); camera: the 21 joints under their "
        "3 x 3 blocks."
    )
    identity = pooled["identity"]
    keys = ("matches", "misses", "false_hands", "id_switches", "side_flips", "side_errors")
    lines += ["", markdown_table([*(k.replace("_", " ") for k in keys), "MOTA"],
                                 [[*(str(identity[k]) for k in keys),
                                   _cell(identity["mota"], 3)]])]  # fmt: skip
    rows = []
    for name, block in metrics["sequences"].items():
        rows.append([
            name, f"{block['num_frames_scored']} / {block['num_frames']}",
            *(_cell((block[o] or {}).get("rr_mpjpe_mm", {}).get("all")) for o in OUTPUTS),
            str(block["identity"]["id_switches"]), str(block["identity"]["misses"]),
            str(block["identity"]["false_hands"]),
        ])  # fmt: skip
    header = ["video", "frames", "RR-MPJPE raw", "RR-MPJPE fused", "id switches", "misses",
              "false hands"]  # fmt: skip
    lines += ["", markdown_table(header, rows)]
    return "\n".join(lines)
