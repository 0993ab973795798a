"""Writers of small evaluation inputs in the real layouts (FreiHAND, HO3D, release JSON, npz)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from handuq.topology import OPENPOSE_TO_HO3D


def to_ho3d(points: np.ndarray, joints: bool) -> np.ndarray:
    """handuq (OpenPose order, OpenCV) -> HO3D (its order, OpenGL: y and z negated)."""
    if joints:
        points = points[:, list(OPENPOSE_TO_HO3D)]
    return points * np.array([1.0, -1.0, -1.0])


def write_gt(folder: Path, joints, vertices, dataset: str = "freihand") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    if dataset == "ho3d":
        joints, vertices = to_ho3d(joints, True), to_ho3d(vertices, False)
    (folder / "evaluation_xyz.json").write_text(json.dumps(np.asarray(joints).tolist()))
    (folder / "evaluation_verts.json").write_text(json.dumps(np.asarray(vertices).tolist()))
    return folder


def write_pred(path: Path, joints, vertices, dataset: str = "freihand") -> Path:
    if dataset == "ho3d":
        joints, vertices = to_ho3d(joints, True), to_ho3d(vertices, False)
    path.write_text(json.dumps([np.asarray(joints).tolist(), np.asarray(vertices).tolist()]))
    return path


def write_release_uncertainty(path: Path, scalar, dataset: str = "freihand") -> Path:
    scalar = np.asarray(scalar)
    if dataset == "ho3d":
        scalar = scalar[:, list(OPENPOSE_TO_HO3D)]
    path.write_text(json.dumps([scalar.tolist()]))
    return path
