"""HO3D (v2) loader and challenge submission writer.

Layout (HO3D v2's release)::

    ROOT/train.txt, ROOT/evaluation.txt              lines "SEQ/ID"
    ROOT/{train,evaluation}/SEQ/rgb/ID.png (.jpg)
    ROOT/{train,evaluation}/SEQ/meta/ID.pkl          handPose (48,), handTrans (3,),
                                                     handBeta (10,), camMat (3, 3),
                                                     handJoints3D (21, 3) train / (3,) root in
                                                     evaluation, handBoundingBox (4,) evaluation

HO3D's camera frame is OpenGL's (the hand lies along -z; :mod:`handuq.geometry` converts):
coordinates are multiplied by ``diag(1, -1, -1)`` and the global orientation is
pre-multiplied by the same matrix; joints are reordered from HO3D's order (16 MANO joints, then
the tips) to OpenPose's. ``handPose`` is the full pose (``flat_hand_mean=True``). Meta pickles
are read with :func:`handuq.safe_load.unpickle` (plain numpy only; no code runs).
"""

from __future__ import annotations

import os
import zipfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from handuq.data.sample import RawSample, check_split
from handuq.errors import InputError
from handuq.fileio import SMALL_BYTES, atomic_path, json_bytes, open_bounded
from handuq.geometry import OPENGL_TO_OPENCV, handuq_to_ho3d_points, ho3d_to_handuq_points
from handuq.safe_load import unpickle
from handuq.topology import NUM_JOINTS, NUM_VERTICES

__all__ = [
    "HO3D",
    "HO3D_SPLITS",
    "ho3d_prediction_lists",
    "read_meta",
    "write_ho3d_submission",
]

HO3D_SPLITS = ("train", "evaluation")


def read_meta(path: str | os.PathLike[str]) -> dict:
    """Read one meta ``.pkl`` with the restricted unpickler; errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "meta file not found")
    meta = unpickle(path)
    if not isinstance(meta, dict):
        raise InputError(path, f"expected a dict, got {type(meta).__name__}")
    return meta


def _meta_array(meta: dict, key: str, shape: tuple[int, ...], path: Path) -> np.ndarray:
    value = meta.get(key)
    if value is None:
        raise InputError(path, f"missing key {key!r}")
    array = np.asarray(value, dtype=np.float64)
    if array.size != int(np.prod(shape)):
        raise InputError(path, f"{key!r} must have shape {shape}, got {array.shape}")
    return array.reshape(shape)


class HO3D(Sequence[RawSample]):
    """HO3D v2 frames of one split as :class:`RawSample` (OpenCV frame, OpenPose order).

    ``subset``: ``None``, the first ``n`` frames, or frame positions in the split's list.
    Evaluation frames carry no 3-D joints (only the root is released with the split), so
    their ``joints_m`` is ``None`` and their box is ``handBoundingBox``.
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        split: str = "train",
        subset: int | Sequence[int] | None = None,
    ) -> None:
        self.split = check_split(split, HO3D_SPLITS)
        self.root = Path(root)
        list_path = self.root / f"{split}.txt"
        if not list_path.exists():
            raise InputError(list_path, "split list not found")
        with open_bounded(list_path, SMALL_BYTES) as handle:
            try:
                text = handle.read().decode("utf-8")
            except UnicodeDecodeError as error:
                raise InputError(list_path, f"not UTF-8 text ({error.reason})") from None
        lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
        frames = []
        for number, line in enumerate(lines):
            parts = line.split("/")
            if len(parts) != 2:
                raise InputError(list_path, f"line {number + 1}: expected 'SEQ/ID', got {line!r}")
            frames.append((parts[0], parts[1]))
        if subset is not None:
            ids = range(min(subset, len(frames))) if isinstance(subset, int) else subset
            frames = [frames[i] for i in ids]
        self.frames = frames

    def __len__(self) -> int:
        return len(self.frames)

    def image_path(self, i: int) -> Path:
        """The rgb image of frame ``i`` (``.png`` in v2, ``.jpg`` accepted)."""
        seq, frame = self.frames[i]
        folder = self.root / self.split / seq / "rgb"
        png = folder / f"{frame}.png"
        return (
            png
            if png.exists() or not (folder / f"{frame}.jpg").exists()
            else folder / f"{frame}.jpg"
        )

    def __getitem__(self, i: int) -> RawSample:  # type: ignore[override]
        if not -len(self) <= i < len(self):
            raise IndexError(i)
        i = i % len(self)
        seq, frame = self.frames[i]
        path = self.root / self.split / seq / "meta" / f"{frame}.pkl"
        meta = read_meta(path)
        K = _meta_array(meta, "camMat", (3, 3), path)
        pose = _meta_array(meta, "handPose", (48,), path)
        betas = _meta_array(meta, "handBeta", (10,), path)
        orient_gl = Rotation.from_rotvec(pose[:3]).as_matrix()
        orient = Rotation.from_matrix(np.diag(OPENGL_TO_OPENCV) @ orient_gl).as_rotvec()
        sample = RawSample(
            image_path=self.image_path(i),
            K=K,
            index=i,
            mano_global_orient=orient,
            mano_hand_pose=pose[3:],
            mano_betas=betas,
            is_right=True,
        )
        joints = meta.get("handJoints3D")
        if joints is not None and np.asarray(joints).size == NUM_JOINTS * 3:
            sample.joints_m = ho3d_to_handuq_points(
                _meta_array(meta, "handJoints3D", (NUM_JOINTS, 3), path)
            )
        if meta.get("handBoundingBox") is not None:
            sample.box_xyxy = _meta_array(meta, "handBoundingBox", (4,), path)
        elif sample.joints_m is None:
            raise InputError(path, "frame has neither 'handJoints3D' (21, 3) nor 'handBoundingBox'")
        return sample


def ho3d_prediction_lists(
    xyz_list: Sequence[np.ndarray], verts_list: Sequence[np.ndarray]
) -> list[list[list]]:
    """``[xyz, verts]`` nested lists in HO3D's joint order and OpenGL frame (``pred.json``)."""
    xyz = [
        handuq_to_ho3d_points(np.asarray(j, dtype=np.float64).reshape(NUM_JOINTS, 3))
        for j in xyz_list
    ]
    verts = [
        handuq_to_ho3d_points(np.asarray(v, dtype=np.float64).reshape(NUM_VERTICES, 3), False)
        for v in verts_list
    ]
    return [[x.tolist() for x in xyz], [v.tolist() for v in verts]]


def write_ho3d_submission(
    xyz_list: Sequence[np.ndarray],
    verts_list: Sequence[np.ndarray],
    path_zip: str | os.PathLike[str],
) -> Path:
    """Write the HO3D challenge submission: a zip holding ``pred.json = [xyz, verts]``.

    Args:
        xyz_list: per frame ``(21, 3)`` joints in handuq's convention (OpenPose order,
            OpenCV camera frame, metres), in the order of ``evaluation.txt``.
        verts_list: per frame ``(778, 3)`` vertices, same convention.
        path_zip: the zip to write (atomically).

    The file holds HO3D's order and OpenGL frame, as the challenge server expects.
    """
    if len(xyz_list) != len(verts_list):
        raise ValueError(f"xyz_list has {len(xyz_list)} frames but verts_list {len(verts_list)}")
    payload = json_bytes(ho3d_prediction_lists(xyz_list, verts_list))
    with atomic_path(path_zip) as tmp, zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as archive:
        archive.writestr("pred.json", payload)
    return Path(path_zip)
