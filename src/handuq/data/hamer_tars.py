"""HaMeR's training tars read in place: an index of the tar headers, one item per hand.

HaMeR's training data are webdataset shards, ``dataset_tars/<name>/{000000..000130}.tar``:
per image a ``<key>.jpg`` and a pickled ``<key>.data.pyd`` holding a *list* of dicts, one per
hand in the image (a ``<key>.detection.npz`` of masks, in some sets, is not read: HaMeR's
losses do not read the masks either). :class:`HamerTarDataset` is a map-style dataset over
them: it scans every shard's 512-byte tar headers (name, data offset, size; nothing is
extracted), reads each small ``.data.pyd`` once to validate it and to run HaMeR's filters
(:class:`HamerFilters`, ``low1.yaml``'s values by default), and keeps, per surviving hand,
where its image and labels lie. Item ``i`` reads those bytes by offset through a file handle
each process opens for itself, so DataLoader workers, DDP ranks and a resumed run read the
same hand for the same index. ``.data.pyd`` is unpickled only by
:class:`handuq.safe_load.RestrictedUnpickler` with :data:`~handuq.safe_load.NUMPY_GLOBALS`:
a tar cannot run code.

A ``root`` is a shard pattern as HaMeR writes it (``.../{000000..000130}.tar``: brace ranges
and lists, :func:`expand_braces`), a folder (its ``*.tar``, sorted) or one ``.tar``. Items are
in shard order, then tar order, then the order of the hands in ``data.pyd``.

Convention: the sample dict is :mod:`handuq.data.dataset`'s (``docs/ARCHITECTURE.md``), built
with the same crop, augmentation and left-hand mirroring as
:class:`~handuq.data.dataset.HandDataset`; the tars differ in what they label:

- ``joints_2d_crop (21, 2)``: HaMeR's ``keypoints_2d`` pixels mapped into the crop and
  normalised to ``[-0.5, 0.5]`` (the 2-D loss's target), ``mask_joints_2d (21,)`` their
  confidences after ``suppress_kp_conf_thresh`` (zero below it): HaMeR's 2-D loss weights
  each joint by its confidence and so does :func:`handuq.training.pose_losses.keypoint_2d_l1`.
  ``joints_2d_px (21, 2)``: the same pixels in the full (mirrored, for a left hand) image.
- ``joints_m (21, 3)``: HaMeR's ``keypoints_3d`` in metres, OpenPose order. They are *not* in
  the image's camera frame: their axes are the camera's (HaMeR rotates them with the crop and
  mirrors them with the image, as done here) but their origin is arbitrary, so only
  root-relative (:func:`~handuq.training.pose_losses.keypoint_3d_l1`) or translation-free
  (the uncertainty target) uses are meaningful. ``mask_joints_3d (21,)`` is the 4th column,
  the 3-D confidence (0 in the sets without 3-D labels).
- ``mano_global_orient (3,)``, ``mano_hand_pose (45,)``: ``hand_pose[:3]``, ``hand_pose[3:]``,
  axis-angle, the full pose (``flat_hand_mean=True``, as HaMeR's MANO layer reads rotation
  matrices); ``mano_betas (10,)``. ``has_mano ()``: HaMeR's ``has_hand_pose`` after the
  filters (the flag of the orientation and pose terms), ``has_betas ()`` its ``has_betas``
  (the flag of the betas term; with ``betas_reg``, 1 for every hand, the betas of those
  without them 0).
- The crop box is HaMeR's: centre ``center``, side ``max(scale) * 200`` px (HaMeR's training
  config sets no ``BBOX_SHAPE``, so the box is not grown to the ViT's aspect), then the
  augmentation's shift and scale.
- ``K (3, 3)``: the tars have no intrinsics; this is HaMeR's nominal camera of the full image
  (focal ``5000 / 256 * max(W, H)`` px, principal point at the centre), for the contract's
  sake; training does not read it. ``vertices_m`` is zeros with ``has_vertices = 0``.
- Left hands (``right == 0``) are mirrored into right hands, image and labels, as
  :class:`HandDataset` and HaMeR do (a random flip, off in HaMeR's configs, would toggle it).

Refused, each as one :class:`~handuq.errors.InputError` line naming the tar and the member:
a pickle global off the allow-list, a truncated tar or one without its end-of-archive block,
a bad tar header, a ``.jpg`` without its ``.data.pyd`` or the reverse, a hand with a missing
key, a wrong shape or a NaN or infinite label (HaMeR's loss would turn any of them into NaN:
every label is multiplied by its mask, and ``0 * NaN`` is NaN), a label that is not numbers
(text such as ``'1.0'``, an object, an integer beyond float64), a magnitude beyond
:data:`MAX_LABEL`, a box ``scale`` not > 0 or a flag outside ``[0, 1]``. An unreadable JPEG is met
only when read; like :class:`HandDataset`, the next readable item is returned instead
(``on_corrupt="skip"``) or the error raised (``"raise"``).
"""

from __future__ import annotations

import io
import os
import re
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import IO, Any

import numpy as np
import torch

from handuq.data.augment import (
    Augmentation,
    AugmentConfig,
    flip_axis_angle,
    rotate_axis_angle_z,
    rotation_z,
)
from handuq.data.crop import apply_affine, normalise_crop_points
from handuq.data.dataset import (
    DEFAULT_AUGMENT,
    NO_AUGMENTATION,
    CropDataset,
    augmented_crop,
    load_rgb,
)
from handuq.data.hamer_filters import HamerFilters, check_filters
from handuq.errors import InputError, check_each
from handuq.geometry import focal_length_px
from handuq.safe_load import NUMPY_GLOBALS, RefusedGlobalError, RestrictedUnpickler
from handuq.topology import NUM_BETAS, NUM_JOINTS, NUM_MANO_JOINTS, NUM_VERTICES

__all__ = [
    "HamerFilters",
    "HamerHand",
    "HamerTarDataset",
    "TarIndex",
    "clean_hand",
    "drop_reason",
    "expand_braces",
    "hand_sample",
    "index_shards",
    "parse_hands",
    "scan_tar",
    "shard_paths",
]

BLOCK = 512  # tar's header and padding unit
IMAGE_EXTS = ("jpg", "jpeg", "png")  # HaMeR reads any of them as the sample's image
LABELS_EXT = "data.pyd"
MAX_LABELS_BYTES = 16 * 2**20  # a data.pyd holds a few kB per hand
MAX_IMAGE_BYTES = 2**28  # a training JPEG is well under a megabyte
MAX_NAME_BYTES = 2**16  # a long name or pax record: a path, not data
MAX_SHARDS = 100_000  # a brace pattern expanding beyond this is a typo
OPEN_SHARDS = 32  # file handles each process keeps open (HaMeR's mix has ~2,200 shards)
POSE_DIM = 3 * NUM_MANO_JOINTS  # hand_pose (48,): global orientation, then 15 joints
BOX_UNIT_PX = 200.0  # HaMeR's scale is the box side / 200
MAX_LABEL = 1e6  # no data.pyd number is larger: pixels, metres, radians, betas, confidences
_KEY_EXT = re.compile(r"^((?:.*/|)[^./]+)\.([^/]*)$")  # webdataset's key / extension split
_RANGE = re.compile(r"^(-?\d+)\.\.(-?\d+)$")


# ---------------------------------------------------------------- filters
DEFAULT_FILTERS = HamerFilters()


@dataclass(frozen=True)
class HamerHand:
    """One hand of a ``data.pyd``, validated (float64 arrays).

    ``keypoints_2d (21, 3)``: full-image pixels, then confidence; ``keypoints_3d (21, 4)``:
    metres (camera axes, arbitrary origin), then confidence; ``center_px (2,)`` box centre;
    ``scale (2,)`` box width and height / 200; ``hand_pose (48,)`` axis-angle, global
    orientation first; ``betas (10,)``; ``right``; ``has_hand_pose``, ``has_betas`` (0 or 1 in
    HaMeR's data); ``reprojection_loss`` from ``extra_info["fitting_loss"]``, else ``None``.
    """

    keypoints_2d: np.ndarray
    keypoints_3d: np.ndarray
    center_px: np.ndarray
    scale: np.ndarray
    hand_pose: np.ndarray
    betas: np.ndarray
    right: bool
    has_hand_pose: float
    has_betas: float
    reprojection_loss: float | None


def clean_hand(hand: HamerHand, filters: HamerFilters) -> HamerHand:
    """HaMeR's label maps (``suppress_*``, ``poses_betas_simultaneous``, ``betas_reg``), in
    its order (``betas_reg`` comes after its selections, which do not read the betas)."""
    keypoints, has_pose, has_betas = hand.keypoints_2d, hand.has_hand_pose, hand.has_betas
    betas = hand.betas
    if filters.suppress_kp_conf_thresh > 0:
        low = keypoints[:, 2] < filters.suppress_kp_conf_thresh
        keypoints = keypoints.copy()
        keypoints[low, 2] = 0.0
    if filters.suppress_betas_thresh > 0 and has_betas:
        if np.any(np.abs(hand.betas) > filters.suppress_betas_thresh):
            has_betas = 0.0
    if filters.poses_betas_simultaneous:
        has_pose = has_betas = float(has_pose > 0 and has_betas > 0)
    if filters.betas_reg and not has_betas > 0:
        has_betas, betas = 1.0, np.zeros_like(hand.betas)
    return replace(
        hand, keypoints_2d=keypoints, has_hand_pose=has_pose, has_betas=has_betas, betas=betas
    )


def drop_reason(hand: HamerHand, filters: HamerFilters) -> str | None:
    """The name of the first of HaMeR's selections that drops ``hand`` (cleaned by
    :func:`clean_hand`), in its order, or ``None`` when the hand is kept."""
    if filters.filter_no_poses and not hand.has_hand_pose > 0:
        return "filter_no_poses"
    if filters.filter_num_kp > 0:
        confident = int(np.sum(hand.keypoints_2d[:, 2] > filters.filter_num_kp_thresh))
        if not confident > filters.filter_num_kp:
            return "filter_num_kp"
    if filters.filter_reproj_thresh > 0 and hand.reprojection_loss is not None:
        if not hand.reprojection_loss < filters.filter_reproj_thresh:  # NaN: dropped, as HaMeR
            return "filter_reproj_thresh"
    if filters.filter_min_bbox_size > 0:
        if not hand.scale.min() * BOX_UNIT_PX > filters.filter_min_bbox_size:
            return "filter_min_bbox_size"
    return None


# ---------------------------------------------------------------- data.pyd
_SHAPES: dict[str, tuple[int, ...]] = {
    "keypoints_2d": (NUM_JOINTS, 3),
    "keypoints_3d": (NUM_JOINTS, 4),
    "center": (2,),
    "hand_pose": (POSE_DIM,),
    "betas": (NUM_BETAS,),
}
_FLAGS = ("right", "has_hand_pose", "has_betas")


def _numbers(value: Any, what: str, kinds: str = "iuf") -> np.ndarray:
    """``value`` as float64 when it holds real numbers of dtype kinds ``kinds`` (``b`` for the
    flags): text (``'1.0'``), objects and integers beyond float64 are refused, not converted."""
    try:
        array = np.asarray(value)
    except (TypeError, ValueError, OverflowError):  # ragged lists
        raise ValueError(f"{what}: expected numbers, got {type(value).__name__}") from None
    if array.dtype.kind not in kinds:
        raise ValueError(f"{what}: expected numbers, got {_described(value, array)}")
    return array.astype(np.float64)


def _described(value: Any, array: np.ndarray) -> str:
    if isinstance(value, int) and not isinstance(value, bool):
        return "an integer beyond float64"  # numpy holds it as an object
    if isinstance(value, np.ndarray):
        return f"an array of dtype {value.dtype}"
    return f"{type(value).__name__} of dtype {array.dtype}"


def _range_problem(arrays: dict[str, np.ndarray]) -> str | None:
    """What in a hand's finite ``arrays`` is out of range, or ``None``: any magnitude beyond
    :data:`MAX_LABEL`, a box ``scale`` not > 0 (a negative one would crop a mirrored box), a
    flag outside ``[0, 1]``."""
    for name, array in arrays.items():
        if np.abs(array).max() > MAX_LABEL:
            value = array.reshape(-1)[np.argmax(np.abs(array))]
            return f"{name}: {value:.3g} is beyond +-{MAX_LABEL:g} (no label is that large)"
    if not (arrays["scale"] > 0).all():
        return f"scale: {arrays['scale'].min():g} is not > 0 (the box's side / {BOX_UNIT_PX:g})"
    for name in _FLAGS:
        if not 0 <= arrays[name].item() <= 1:
            return f"{name}: {arrays[name].item():g} is not in [0, 1]"
    return None


def _reprojection_loss(extra: Any) -> float | None:
    """``extra_info["fitting_loss"]["reprojection_loss"]`` (the dict sits in a 0-d object
    array in HaMeR's tars), or ``None``; NaN stays NaN (HaMeR's filter drops it)."""
    if not isinstance(extra, dict) or "fitting_loss" not in extra:
        return None
    losses = extra["fitting_loss"]
    if isinstance(losses, np.ndarray) and losses.shape == () and losses.dtype == object:
        losses = losses.item()
    if not isinstance(losses, dict):
        raise ValueError(f"extra_info.fitting_loss: expected a dict, got {type(losses).__name__}")
    if losses.get("reprojection_loss") is None:
        return None
    value = _numbers(losses["reprojection_loss"], "extra_info.fitting_loss.reprojection_loss")
    if value.size != 1:
        raise ValueError(
            f"extra_info.fitting_loss.reprojection_loss: expected one number, got {value.shape}"
        )
    return float(value.reshape(()))


def _hand(record: Any) -> HamerHand:
    if not isinstance(record, dict):
        raise ValueError(f"expected a dict, got {type(record).__name__}")
    missing = [k for k in (*_SHAPES, "scale", *_FLAGS) if k not in record]
    if missing:
        raise ValueError(f"no {', '.join(missing)}")
    arrays = {name: _numbers(record[name], name) for name in (*_SHAPES, "scale")}
    arrays.update({name: _numbers(record[name], name, kinds="biuf") for name in _FLAGS})
    for name, shape in _SHAPES.items():
        if arrays[name].shape != shape:
            raise ValueError(f"{name}: expected shape {shape}, got {arrays[name].shape}")
    if arrays["scale"].size not in (1, 2):
        raise ValueError(f"scale: expected shape (2,) or one number, got {arrays['scale'].shape}")
    for name in _FLAGS:
        if arrays[name].size != 1:
            raise ValueError(f"{name}: expected one number, got shape {arrays[name].shape}")
    if not np.isfinite(np.concatenate([a.reshape(-1) for a in arrays.values()])).all():
        bad = next(name for name, a in arrays.items() if not np.isfinite(a).all())
        count = int(np.sum(~np.isfinite(arrays[bad])))
        raise ValueError(f"{bad}: {count} NaN or infinite values")
    if (problem := _range_problem(arrays)) is not None:
        raise ValueError(problem)
    scale = arrays["scale"].reshape(-1)
    return HamerHand(
        keypoints_2d=arrays["keypoints_2d"],
        keypoints_3d=arrays["keypoints_3d"],
        center_px=arrays["center"],
        scale=scale if scale.size == 2 else np.repeat(scale, 2),
        hand_pose=arrays["hand_pose"],
        betas=arrays["betas"],
        right=arrays["right"].item() != 0,
        has_hand_pose=arrays["has_hand_pose"].item(),
        has_betas=arrays["has_betas"].item(),
        reprojection_loss=_reprojection_loss(record.get("extra_info")),
    )


def parse_hands(payload: bytes, tar: str | os.PathLike[str], member: str) -> list[HamerHand]:
    """The validated hands of one ``data.pyd``'s bytes (restricted unpickler, numpy only).

    Raises:
        InputError: naming ``tar`` and ``member``: a refused global, a broken pickle, not a
            list of hand dicts, a missing key, a wrong shape, a NaN or infinite value.
    """
    try:
        records = RestrictedUnpickler(io.BytesIO(payload), NUMPY_GLOBALS, encoding="latin1").load()
    except RefusedGlobalError as error:
        raise InputError(tar, f"{member}: {error}") from None
    except Exception as error:  # noqa: BLE001 - any unpickling failure is bad input
        problem = f"not a readable pickle ({type(error).__name__}: {error})"
        raise InputError(tar, f"{member}: {problem}") from None
    if not isinstance(records, list):
        raise InputError(
            tar, f"{member}: expected a list of hand dicts, got {type(records).__name__}"
        )
    return check_each(tar, f"{member}: hand", records, _hand)


# ---------------------------------------------------------------- shards and tar headers
def expand_braces(pattern: str) -> list[str]:
    """Shell-style brace expansion as HaMeR's ``braceexpand``: ``{000000..000130}`` (ranges,
    zero-padded to the wider end when either end has a leading zero, descending when the
    first end is larger) and ``{a,b}`` (lists), nested and repeated; other braces stay.
    More than :data:`MAX_SHARDS` names: :class:`InputError`, before they are built."""
    try:
        return _expand(pattern)
    except ValueError as error:
        raise InputError(pattern, str(error)) from None


def _expand(pattern: str) -> list[str]:
    start = pattern.find("{")
    while start >= 0:
        depth, commas = 0, []
        for end in range(start, len(pattern)):
            char = pattern[end]
            depth += (char == "{") - (char == "}")
            if char == "," and depth == 1:
                commas.append(end)
            if depth == 0:
                break
        else:
            return [pattern]  # unbalanced: no expansion, as the shell
        body, head, tail = pattern[start + 1 : end], pattern[:start], pattern[end + 1 :]
        if commas:
            cuts = [start, *commas, end]
            options = [pattern[a + 1 : b] for a, b in zip(cuts, cuts[1:], strict=False)]
        elif match := _RANGE.match(body):
            options = _range(match.group(1), match.group(2))
        else:
            start = pattern.find("{", start + 1)  # a literal brace: look further
            continue
        heads = [h for option in options for h in _expand(head + option)]
        tails = _expand(tail)
        if len(heads) * len(tails) > MAX_SHARDS:
            raise ValueError(f"expands to more than {MAX_SHARDS} names")
        return [h + t for h in heads for t in tails]
    return [pattern]


def _range(first: str, last: str) -> list[str]:
    a, b = int(first), int(last)
    if abs(b - a) >= MAX_SHARDS:
        raise ValueError(f"expands to more than {MAX_SHARDS} names")
    padded = any(len(s.lstrip("-")) > 1 and s.lstrip("-").startswith("0") for s in (first, last))
    width = max(len(first), len(last)) if padded else 0
    step = 1 if b >= a else -1
    return [f"{n:0{width}d}" for n in range(a, b + step, step)]


def shard_paths(root: str | os.PathLike[str]) -> list[Path]:
    """The shards of a dataset: a brace pattern's files (in its order), a folder's ``*.tar``
    (sorted) or one ``.tar`` file. A missing shard, an empty folder: :class:`InputError`."""
    text = os.fspath(root)
    if "{" in text:
        paths = [Path(p) for p in expand_braces(text)]
        for path in paths:
            if not path.is_file():
                raise InputError(path, f"shard not found (from the pattern {text})")
        return paths
    path = Path(text)
    if path.is_dir():
        paths = sorted(p for p in path.glob("*.tar") if p.is_file())
        if not paths:
            raise InputError(path, "no .tar shards in this folder")
        return paths
    if path.is_file():
        return [path]
    raise InputError(path, "no such shard, folder or shard pattern")


@dataclass(frozen=True)
class TarMember:
    """A regular file in a tar: its ``name`` and its bytes ``[offset, offset + size)``."""

    name: str
    offset: int
    size: int


def _read_at(handle: IO[bytes], offset: int, size: int) -> bytes:
    """``size`` bytes at ``offset`` (fewer at the end of the file), by ``pread``: the
    descriptor's file position, which a fork shares, is neither read nor moved."""
    return os.pread(handle.fileno(), size, offset)


def _header_number(field: bytes) -> int:
    if field[:1] == b"\x80":  # GNU base-256 for values beyond the octal field
        return int.from_bytes(field[1:], "big")
    text = field.split(b"\0", 1)[0].strip()
    return int(text, 8) if text else 0


_HIGH_BYTES = bytes(range(128, 256))


def _checksum(header: bytes, signed: bool = False) -> int:
    """The header's byte sum with its checksum field read as spaces (tar allows the bytes
    unsigned or signed)."""
    total = sum(header) - sum(header[148:156]) + 8 * ord(" ")
    if signed:
        high = len(header) - len(header.translate(None, _HIGH_BYTES))
        high -= 8 - len(header[148:156].translate(None, _HIGH_BYTES))
        total -= 256 * high
    return total


def _pax_records(data: bytes) -> dict[str, str]:
    """``"LEN key=value\\n"`` records of a pax extended header."""
    records, position = {}, 0
    while position < len(data) and data[position : position + 1] not in (b"", b"\0"):
        space = data.index(b" ", position)
        length = int(data[position:space])
        if length <= space - position:
            raise ValueError("a pax record shorter than its length field")
        key, _, value = data[space + 1 : position + length - 1].partition(b"=")
        records[key.decode("utf-8")] = value.decode("utf-8", "surrogateescape")
        position += length
    return records


def scan_tar(path: str | os.PathLike[str]) -> list[TarMember]:
    """The regular files of an uncompressed tar, from its headers alone (ustar, GNU long
    names, pax ``path`` and ``size``); their bytes are not read.

    Raises:
        InputError: naming the tar: a bad header checksum (not an uncompressed tar, or a
            damaged one), a member whose bytes run past the end of the file, a file that ends
            without tar's end-of-archive block (truncated), an unreadable file.
    """
    members: list[TarMember] = []
    try:
        with open(path, "rb", buffering=0) as handle:
            file_size = os.fstat(handle.fileno()).st_size
            offset, long_name, pax = 0, None, {}
            while True:
                header = _read_at(handle, offset, BLOCK)
                if len(header) < BLOCK:
                    if offset == 0 and not header:
                        raise InputError(path, "an empty file, not a tar")
                    where = "without an end-of-archive block" if not header else "inside a header"
                    raise InputError(path, f"truncated: the file ends {where} at byte {offset}")
                if header == bytes(BLOCK):
                    return members
                try:
                    stored = _header_number(header[148:156])
                    size = _header_number(header[124:136])
                except ValueError:
                    stored, size = -1, 0
                if stored != _checksum(header) and stored != _checksum(header, signed=True):
                    raise InputError(
                        path,
                        f"bad tar header at byte {offset} (checksum): not an uncompressed tar, "
                        "or a damaged one",
                    )
                kind, data = header[156:157], offset + BLOCK
                if "size" in pax:
                    size = int(pax["size"])
                    if size < 0:
                        raise ValueError(f"a negative size {size}")
                if data + size > file_size:
                    raise InputError(
                        path,
                        f"truncated: a member's {size} bytes at byte {data} run past the end of "
                        f"the file ({file_size} bytes)",
                    )
                if kind in (b"x", b"L"):
                    if size > MAX_NAME_BYTES:
                        raise InputError(path, f"a {size}-byte tar extended header at {offset}")
                    payload = _read_at(handle, data, size)
                    if kind == b"L":
                        long_name = payload.split(b"\0", 1)[0].decode("utf-8", "surrogateescape")
                    else:
                        pax = _pax_records(payload)
                elif kind in (b"0", b"\0", b"7"):
                    name = pax.get("path", long_name)
                    if name is None:
                        name = header[:100].split(b"\0", 1)[0].decode("utf-8", "surrogateescape")
                        if header[257:263] == b"ustar\0" and header[345] != 0:
                            prefix = header[345:500].split(b"\0", 1)[0]
                            name = f"{prefix.decode('utf-8', 'surrogateescape')}/{name}"
                    members.append(TarMember(name, data, size))
                if kind not in (b"x", b"L", b"g"):
                    long_name, pax = None, {}
                offset = data + -(-size // BLOCK) * BLOCK
    except OSError as error:
        raise InputError(path, f"cannot read the tar ({error.strerror or error})") from None
    except ValueError as error:
        raise InputError(path, f"bad tar extended header ({error})") from None


@dataclass(frozen=True)
class _Sample:
    key: str
    members: dict[str, TarMember]


def _samples(path: Path, members: list[TarMember]) -> Iterator[_Sample]:
    """webdataset's grouping: consecutive members sharing a key (the name up to the first dot
    of its base name) form one sample; names without an extension are skipped."""
    current: _Sample | None = None
    for member in members:
        match = _KEY_EXT.match(member.name)
        if match is None:
            continue
        key, ext = match.group(1), match.group(2)
        if current is None or current.key != key:
            if current is not None:
                yield current
            current = _Sample(key, {})
        if ext in current.members:
            raise InputError(path, f"{member.name}: a second member of the same name")
        current.members[ext] = member
    if current is not None:
        yield current


# ---------------------------------------------------------------- the index
@dataclass(frozen=True)
class TarIndex:
    """Where every kept hand lies: ``S`` images, ``N`` hands (numpy arrays, so forked loader
    workers share them without copying).

    ``shards``: the tar paths; per image: ``keys (S,)`` bytes, ``shard (S,)``,
    ``image_offset``, ``image_size``, ``image_ext (S,)`` (index into :data:`IMAGE_EXTS`),
    ``labels_offset``, ``labels_size``; per hand: ``item_image (N,)`` its image,
    ``item_hand (N,)`` its place in the ``data.pyd`` list. ``counts``: images, hands, kept, and
    the hands each selection dropped.
    """

    shards: tuple[str, ...]
    keys: np.ndarray
    shard: np.ndarray
    image_offset: np.ndarray
    image_size: np.ndarray
    image_ext: np.ndarray
    labels_offset: np.ndarray
    labels_size: np.ndarray
    item_image: np.ndarray
    item_hand: np.ndarray
    counts: dict[str, int]

    def __len__(self) -> int:
        return len(self.item_image)

    def head(self, count: int) -> TarIndex:
        """The index of the first ``count`` hands only."""
        return replace(self, item_image=self.item_image[:count], item_hand=self.item_hand[:count])


def index_shards(paths: Sequence[str | os.PathLike[str]], filters: HamerFilters) -> TarIndex:
    """Scan each shard's headers, read and validate every ``data.pyd`` and keep the hands that
    HaMeR's ``filters`` keep (:func:`clean_hand`, then :func:`drop_reason`).

    Raises:
        InputError: a bad tar (:func:`scan_tar`), an image without its ``data.pyd`` or the
            reverse, a ``data.pyd`` over :data:`MAX_LABELS_BYTES` or an image over
            :data:`MAX_IMAGE_BYTES`, a bad ``data.pyd``
            (:func:`parse_hands`).
        ValueError: filters handuq cannot run (:func:`~handuq.data.hamer_filters.check_filters`).
    """
    check_filters(filters)
    rows: list[tuple[int, int, int, int, int, int]] = []  # one per image, as TarIndex's
    keys: list[bytes] = []
    items: list[tuple[int, int]] = []  # (image, hand)
    counts = {"images": 0, "hands": 0, "kept": 0}
    for shard_number, path in enumerate(map(Path, paths)):
        members = scan_tar(path)
        with open(path, "rb", buffering=0) as handle:
            for sample in _samples(path, members):
                labels, image, ext = _partners(path, sample)
                for member, limit in ((labels, MAX_LABELS_BYTES), (image, MAX_IMAGE_BYTES)):
                    if member.size > limit:
                        raise InputError(
                            path, f"{member.name}: {member.size} bytes, more than {limit}"
                        )
                hands = parse_hands(_read_at(handle, labels.offset, labels.size), path, labels.name)
                counts["hands"] += len(hands)
                for k, hand in enumerate(hands):
                    reason = drop_reason(clean_hand(hand, filters), filters)
                    if reason is None:
                        items.append((len(keys), k))
                    else:
                        counts[reason] = counts.get(reason, 0) + 1
                keys.append(sample.key.encode("utf-8", "surrogateescape"))
                rows.append(
                    (shard_number, image.offset, image.size, ext, labels.offset, labels.size)
                )
    counts["images"], counts["kept"] = len(keys), len(items)
    columns = np.array(rows, dtype=np.int64).reshape(-1, 6).T
    item_columns = np.array(items, dtype=np.int64).reshape(-1, 2).T
    return TarIndex(
        shards=tuple(os.fspath(p) for p in paths),
        keys=np.array(keys, dtype=bytes),
        shard=columns[0].astype(np.int32),
        image_offset=columns[1],
        image_size=columns[2],
        image_ext=columns[3].astype(np.int8),
        labels_offset=columns[4],
        labels_size=columns[5],
        item_image=item_columns[0],
        item_hand=item_columns[1].astype(np.int32),
        counts=counts,
    )


def _partners(path: Path, sample: _Sample) -> tuple[TarMember, TarMember, int]:
    """``(data.pyd, image, image extension's index in IMAGE_EXTS)`` of a sample; either
    member missing is an :class:`InputError`."""
    ext = next((i for i, e in enumerate(IMAGE_EXTS) if e in sample.members), None)
    labels = sample.members.get(LABELS_EXT)
    if labels is None:
        what = (
            f"{sample.key}.{IMAGE_EXTS[ext]} has no"
            if ext is not None
            else f"{sample.key} has neither an image nor a"
        )
        raise InputError(path, f"{what} {sample.key}.{LABELS_EXT} partner")
    if ext is None:
        raise InputError(path, f"{labels.name} has no image partner ({sample.key}.jpg)")
    return labels, sample.members[IMAGE_EXTS[ext]], ext


# ---------------------------------------------------------------- the sample dict
def hand_sample(
    hand: HamerHand,
    image: np.ndarray,
    crop_size: int,
    index: int,
    aug: Augmentation = NO_AUGMENTATION,
) -> dict[str, torch.Tensor]:
    """The sample dict of one cleaned hand and its ``image (H, W, 3)`` uint8 (conventions in
    the module docstring)."""
    height, width = image.shape[:2]
    flip = (not hand.right) != aug.flip
    box_size_px = float(hand.scale.max() * BOX_UNIT_PX)
    img, M, center, box_size = augmented_crop(
        image, hand.center_px, box_size_px, crop_size, aug, flip
    )
    points_px = hand.keypoints_2d[:, :2]
    joints_2d_crop = normalise_crop_points(apply_affine(points_px, M), crop_size)
    joints_m = hand.keypoints_3d[:, :3]
    orient, pose = hand.hand_pose[:3], hand.hand_pose[3:]
    focal = float(focal_length_px(max(width, height)))
    K = np.array([[focal, 0.0, (width - 1) / 2], [0.0, focal, (height - 1) / 2], [0.0, 0.0, 1.0]])
    if flip:
        joints_m = joints_m * np.array([-1.0, 1.0, 1.0])
        orient, pose = flip_axis_angle(orient), flip_axis_angle(pose)
        points_px = np.stack([width - 1.0 - points_px[:, 0], points_px[:, 1]], axis=1)
        center = np.array([width - 1.0 - center[0], center[1]])
    if aug.rot_deg != 0.0:
        joints_m = joints_m @ rotation_z(aug.rot_deg)
        orient = rotate_axis_angle_z(orient, aug.rot_deg)
    has_mano, has_betas = float(hand.has_hand_pose > 0), float(hand.has_betas > 0)
    return {
        "img": torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1), dtype=np.float32)),
        "joints_m": _f32(joints_m),
        "joints_2d_px": _f32(points_px),
        "joints_2d_crop": _f32(joints_2d_crop),
        "vertices_m": torch.zeros(NUM_VERTICES, 3),
        "mano_global_orient": _f32(orient),
        "mano_hand_pose": _f32(pose),
        "mano_betas": _f32(hand.betas),
        "K": _f32(K),
        "box_center_px": _f32(center),
        "box_size_px": torch.tensor(box_size, dtype=torch.float32),
        "is_right": torch.tensor(float(hand.right)),
        "mask_joints_3d": _f32(hand.keypoints_3d[:, 3]),
        "mask_joints_2d": _f32(hand.keypoints_2d[:, 2]),
        "has_vertices": torch.tensor(0.0),
        "has_mano": torch.tensor(has_mano),
        "has_betas": torch.tensor(has_betas),
        "index": torch.tensor(index, dtype=torch.int64),
    }


def _f32(array: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(array, dtype=np.float32))


# ---------------------------------------------------------------- the dataset
class HamerTarDataset(CropDataset):
    """The hands of one HaMeR dataset's tars that pass ``filters``, as sample dicts.

    Args:
        root: a brace pattern, a folder of ``.tar`` shards or one shard (:func:`shard_paths`).
        crop_size: side of the square crop in pixels (256 for HaMeR).
        train: draw HaMeR's augmentation, seeded by ``(seed, epoch, index)``.
        augment: augmentation factors (HaMeR's by default).
        seed: augmentation seed.
        filters: HaMeR's filters (``low1.yaml``'s by default).
        subset: the first ``subset`` hands only.
        on_corrupt: ``"skip"`` (an unreadable image: the next readable item instead, counted in
            ``skipped`` and in a warning) or ``"raise"``.

    The index is built here, in the constructing process (``index.counts`` says what the
    filters dropped); file handles are opened on first read in each process, at most
    :data:`OPEN_SHARDS` at a time, and are not pickled.
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        crop_size: int = 256,
        train: bool = False,
        augment: AugmentConfig = DEFAULT_AUGMENT,
        seed: int = 0,
        filters: HamerFilters = DEFAULT_FILTERS,
        subset: int | None = None,
        on_corrupt: str = "skip",
    ) -> None:
        super().__init__(crop_size, train, augment, seed, on_corrupt)
        self.root = os.fspath(root)
        index = index_shards(shard_paths(root), filters)
        if len(index) == 0:
            raise InputError(
                root,
                f"no hand is left after HaMeR's filters ({index.counts['hands']} hands in "
                f"{index.counts['images']} images; dropped: "
                f"{_dropped(index.counts) or 'none'})",
            )
        self.index = index if subset is None else index.head(subset)
        self.filters = filters
        self.synthetic = False
        self._handles: OrderedDict[int, IO[bytes]] = OrderedDict()
        self._pid = os.getpid()

    def __len__(self) -> int:
        return len(self.index)

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_handles"] = OrderedDict()  # each process opens its own
        return state

    def __del__(self) -> None:
        self._close()

    def _close(self) -> None:
        for handle in getattr(self, "_handles", {}).values():
            handle.close()  # in a forked child, its own copy of the descriptor
        self._handles = OrderedDict()

    def _read(self, shard: int, offset: int, size: int) -> bytes:
        if os.getpid() != self._pid:  # forked (a loader worker): open descriptors of its own
            self._close()
            self._pid = os.getpid()
        handle = self._handles.get(shard)
        if handle is None:
            if len(self._handles) >= OPEN_SHARDS:
                self._handles.popitem(last=False)[1].close()
            path = self.index.shards[shard]
            try:
                handle = open(path, "rb", buffering=0)  # noqa: SIM115 - kept open, closed above
            except OSError as error:
                raise InputError(path, f"cannot open ({error.strerror or error})") from None
            self._handles[shard] = handle
        self._handles.move_to_end(shard)
        data = _read_at(handle, offset, size)
        if len(data) != size:
            raise InputError(self.index.shards[shard], f"shorter than indexed at byte {offset}")
        return data

    def key(self, i: int) -> str:
        """The tar key (``<key>.jpg``) of item ``i``'s image."""
        return self.index.keys[self.index.item_image[i]].decode("utf-8", "surrogateescape")

    def hand(self, i: int) -> HamerHand:
        """Item ``i``'s labels, cleaned by the filters, before cropping."""
        image = int(self.index.item_image[i])
        shard = int(self.index.shard[image])
        payload = self._read(
            shard, int(self.index.labels_offset[image]), int(self.index.labels_size[image])
        )
        member = f"{self.key(i)}.{LABELS_EXT}"
        hands = parse_hands(payload, self.index.shards[shard], member)
        return clean_hand(hands[int(self.index.item_hand[i])], self.filters)

    def image(self, i: int) -> np.ndarray:
        """Item ``i``'s full image ``(H, W, 3)`` uint8."""
        image = int(self.index.item_image[i])
        shard = int(self.index.shard[image])
        payload = self._read(
            shard, int(self.index.image_offset[image]), int(self.index.image_size[image])
        )
        member = f"{self.key(i)}.{IMAGE_EXTS[self.index.image_ext[image]]}"
        return load_rgb(self.index.shards[shard], sample=i, data=payload, member=member)

    def read_image(self, i: int) -> np.ndarray:
        return self.image(i)

    def build_sample(self, i: int, image: np.ndarray, aug: Augmentation) -> dict[str, torch.Tensor]:
        return hand_sample(self.hand(i), image, self.crop_size, i, aug)


def _dropped(counts: dict[str, int]) -> str:
    return ", ".join(f"{n} by {name}" for name, n in counts.items() if name.startswith("filter_"))
