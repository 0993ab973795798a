"""FreiHAND loader (also reads the synthetic data :mod:`handuq.data.synth` writes).

Layout (FreiHAND v2)::

    ROOT/training_{xyz,K,mano,verts,scale}.json      32,560 annotations
    ROOT/training/rgb/%08d.jpg                        130,240 images: id = idx + 32,560 k,
                                                      k = 0..3 the four colour versions
    ROOT/evaluation_{xyz,K,mano,verts,scale}.json     3,960 annotations (released GT)
    ROOT/evaluation/rgb/%08d.jpg                      3,960 images
    ROOT/{split}_synth.json                           synthetic data only: visibility, severity

Per annotation: ``xyz (21, 3)`` metres, OpenCV camera frame, OpenPose order; ``K (3, 3)``;
``verts (778, 3)``; ``mano (1, 61)`` = 48 pose (3 global + 45 articulated axis-angle, relative
to MANO's mean pose, i.e. ``flat_hand_mean=False``), 10 shape, 3 translation. The loader adds
``hands_mean`` so :class:`RawSample` carries the full pose. All hands are right hands.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from handuq.data.jsonio import read_array_list
from handuq.data.sample import RawSample, check_split
from handuq.errors import InputError
from handuq.fileio import read_json
from handuq.topology import NUM_BETAS, NUM_HAND_POSE_JOINTS, NUM_JOINTS, NUM_VERTICES

__all__ = [
    "EVAL_ANNOTATIONS",
    "FreiHAND",
    "MANO_PARAMS",
    "SPLITS",
    "TRAIN_ANNOTATIONS",
    "TRAIN_VERSIONS",
    "split_mano_params",
]

TRAIN_ANNOTATIONS = 32_560
TRAIN_VERSIONS = 4
EVAL_ANNOTATIONS = 3_960
SPLITS = ("training", "evaluation")
MANO_PARAMS = 3 + 3 * NUM_HAND_POSE_JOINTS + NUM_BETAS + 3  # 61


def split_mano_params(mano_61: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(*, 61)`` -> orient ``(*, 3)``, pose ``(*, 45)``, betas ``(*, 10)``, trans ``(*, 3)``."""
    pose_end = 3 + 3 * NUM_HAND_POSE_JOINTS
    return (
        mano_61[..., :3],
        mano_61[..., 3:pose_end],
        mano_61[..., pose_end : pose_end + NUM_BETAS],
        mano_61[..., pose_end + NUM_BETAS :],
    )


def _count_images(folder: Path) -> int:
    if not folder.is_dir():
        raise InputError(folder, "image folder not found")
    with os.scandir(folder) as entries:
        return sum(1 for e in entries if e.name.endswith(".jpg"))


class FreiHAND(Sequence[RawSample]):
    """FreiHAND annotations as :class:`RawSample` records, version-major (FreiHAND's id order).

    Args:
        root: the dataset folder.
        split: ``"training"`` or ``"evaluation"``.
        versions: colour versions to include (``(0,)`` the original green-screen composites,
            ``"all"``: every version whose images exist; evaluation has only version 0).
        subset: ``None`` (all), an int ``n`` (the first ``n`` annotations) or annotation ids.
        hands_mean: ``(45,)`` MANO mean pose added to the stored pose (``None``: the embedded
            procedural hand's, which the synthetic generator uses; pass the real model's
            ``hands_mean`` for the real dataset).
        expected_count: if given, the number of annotations the files must hold (e.g.
            :data:`TRAIN_ANNOTATIONS`).
        with_vertices: read ``{split}_verts.json`` (the real training file is about 0.5 GB of
            JSON and takes a few GB of memory while it is parsed; ``False`` skips it).
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        split: str = "training",
        versions: Sequence[int] | str = (0,),
        subset: int | Sequence[int] | None = None,
        hands_mean: np.ndarray | None = None,
        expected_count: int | None = None,
        with_vertices: bool = True,
    ) -> None:
        self.split = check_split(split, SPLITS)
        self.root = Path(root)
        xyz_path = self.root / f"{split}_xyz.json"
        self.joints_m = read_array_list(xyz_path, (NUM_JOINTS, 3), expected_count)
        n = len(self.joints_m)
        self.K = read_array_list(self.root / f"{split}_K.json", (3, 3), n)
        verts_path = self.root / f"{split}_verts.json"
        self.vertices_m = (
            read_array_list(verts_path, (NUM_VERTICES, 3), n)
            if with_vertices and verts_path.exists()
            else None
        )
        mano_path = self.root / f"{split}_mano.json"
        self.mano = read_array_list(mano_path, (MANO_PARAMS,), n) if mano_path.exists() else None
        if hands_mean is None and self.mano is not None:
            from handuq.hand import procedural_mano

            hands_mean = procedural_mano().hands_mean
        self.hands_mean = None if hands_mean is None else np.asarray(hands_mean, dtype=np.float64)
        self.visibility, self.severity = self._read_synth_side_file(n)
        self.image_dir = self.root / split / "rgb"
        n_images = _count_images(self.image_dir)
        if versions == "all":
            versions = tuple(range(max(n_images // max(n, 1), 1)))
        versions = tuple(int(v) for v in versions)
        needed = n * (max(versions, default=0) + 1)
        if not versions or min(versions) < 0 or n_images < needed:
            raise InputError(
                self.image_dir, f"versions {versions} need {needed} images, found {n_images}"
            )
        if subset is None:
            ids = np.arange(n)
        elif isinstance(subset, int):
            ids = np.arange(min(subset, n))
        else:
            ids = np.asarray(subset, dtype=np.int64)
            if ids.size and (ids.min() < 0 or ids.max() >= n):
                raise InputError(
                    xyz_path, f"subset ids must lie in [0, {n}), got {ids.min()}..{ids.max()}"
                )
        self.num_annotations = n
        self._items = [(int(a), k) for k in versions for a in ids]

    def _read_synth_side_file(self, n: int) -> tuple[np.ndarray | None, np.ndarray | None]:
        path = self.root / f"{self.split}_synth.json"
        if not path.exists():
            return None, None
        side = read_json(path)
        try:
            visibility = np.asarray(side["visibility"], dtype=bool)
            severity = np.asarray(side["severity"], dtype=np.float64)
        except (KeyError, TypeError, ValueError):
            raise InputError(
                path, "expected 'visibility' (N, 21) and 'severity' (N,) lists"
            ) from None
        if visibility.shape != (n, NUM_JOINTS) or severity.shape != (n,):
            raise InputError(path, f"expected {n} entries of 21 visibilities and a severity")
        return visibility, severity

    def __len__(self) -> int:
        return len(self._items)

    def __getitem__(self, i: int) -> RawSample:  # type: ignore[override]
        if not -len(self) <= i < len(self):
            raise IndexError(i)
        a, k = self._items[i]
        image_id = a + self.num_annotations * k
        sample = RawSample(
            image_path=self.image_dir / f"{image_id:08d}.jpg",
            K=self.K[a],
            index=image_id,
            joints_m=self.joints_m[a],
            vertices_m=None if self.vertices_m is None else self.vertices_m[a],
            is_right=True,
        )
        if self.mano is not None:
            orient, pose, betas, _ = split_mano_params(self.mano[a])
            sample.mano_global_orient = orient
            sample.mano_hand_pose = pose + self.hands_mean
            sample.mano_betas = betas
        if self.visibility is not None:
            sample.visibility = self.visibility[a]
            sample.severity = float(self.severity[a])
        return sample
