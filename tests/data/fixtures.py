"""Small datasets in the real layouts, written into a temporary folder by the tests."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
from PIL import Image

from handuq.topology import NUM_JOINTS, NUM_VERTICES


def random_hand(rng: np.random.Generator, depth_m: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Joints ``(21, 3)`` and vertices ``(778, 3)`` around a point ``depth_m`` ahead (OpenCV)."""
    centre = np.array([0.0, 0.0, depth_m])
    joints = centre + rng.uniform(-0.05, 0.05, (NUM_JOINTS, 3))
    verts = centre + rng.uniform(-0.06, 0.06, (NUM_VERTICES, 3))
    return joints, verts


def write_freihand(
    root: Path, n: int, versions: int = 1, split: str = "training", size: int = 64, seed: int = 0
) -> dict[str, np.ndarray]:
    """A FreiHAND-layout folder with ``n`` annotations and ``n * versions`` images."""
    import json

    rng = np.random.default_rng(seed)
    xyz, verts = zip(*(random_hand(rng) for _ in range(n)), strict=True)
    K = np.stack([np.array([[120.0, 0, 31.5], [0, 118.0, 32.0], [0, 0, 1]]) for _ in range(n)])
    mano = rng.normal(0, 0.3, (n, 1, 61))
    data = {"xyz": np.stack(xyz), "verts": np.stack(verts), "K": K, "mano": mano}
    root.mkdir(parents=True, exist_ok=True)
    for key, value in data.items():
        (root / f"{split}_{key}.json").write_text(json.dumps(value.tolist()))
    rgb = root / split / "rgb"
    rgb.mkdir(parents=True, exist_ok=True)
    for image_id in range(n * versions):
        pixels = rng.integers(0, 256, (size, size, 3), dtype=np.uint8)
        Image.fromarray(pixels).save(rgb / f"{image_id:08d}.jpg", quality=90)
    return data


def write_ho3d(root: Path, seed: int = 0) -> dict[str, dict]:
    """An HO3D v2 folder: 2 train frames (SEQA), 1 evaluation frame (SEQB); metas by key."""
    rng = np.random.default_rng(seed)
    metas: dict[str, dict] = {}
    frames = {"train": [("SEQA", "0000"), ("SEQA", "0001")], "evaluation": [("SEQB", "0000")]}
    for split, items in frames.items():
        (root / f"{split}.txt").parent.mkdir(parents=True, exist_ok=True)
        (root / f"{split}.txt").write_text("".join(f"{s}/{f}\n" for s, f in items))
        for seq, frame in items:
            joints_gl = rng.uniform(-0.05, 0.05, (NUM_JOINTS, 3)) + np.array([0.0, 0.0, -0.6])
            meta = {
                "handPose": rng.normal(0, 0.3, 48),
                "handTrans": rng.normal(0, 0.1, 3),
                "handBeta": rng.normal(0, 1, 10),
                "camMat": np.array([[614.0, 0, 320.0], [0, 614.0, 240.0], [0, 0, 1]]),
                "objName": "003_cracker_box",
            }
            if split == "train":
                meta["handJoints3D"] = joints_gl
            else:
                meta["handJoints3D"] = joints_gl[0]
                meta["handBoundingBox"] = np.array([250.0, 180.0, 390.0, 330.0])
            for folder in ("meta", "rgb"):
                (root / split / seq / folder).mkdir(parents=True, exist_ok=True)
            with open(root / split / seq / "meta" / f"{frame}.pkl", "wb") as handle:
                pickle.dump(meta, handle)
            pixels = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
            Image.fromarray(pixels).save(root / split / seq / "rgb" / f"{frame}.png")
            metas[f"{split}/{seq}/{frame}"] = meta
    return metas
