"""Small webdataset tars in the layout of HaMeR's training data, written by the tests.

HaMeR's ``dataset_tars/<name>/NNNNNN.tar`` hold, per image, ``<key>.jpg`` and
``<key>.data.pyd``: a pickled *list* of dicts, one per hand (``keypoints_2d (21, 3)`` pixels
and confidence, ``keypoints_3d (21, 4)`` metres and confidence, ``center (2,)`` px, ``scale
(2,)`` box size / 200, ``hand_pose (48,)``, ``betas (10,)``, ``right``, ``has_hand_pose``,
``has_betas``, ``extra_info`` with ``fitting_loss`` a 0-d object array holding a dict).

The images encode their own pixel coordinates (red = x, green = y, for images up to 256 px),
so a test can read where a crop pixel came from. ``extra_info["case"]`` names each hand so a
test can say which hands a filter keeps.

``benchmarks/bench_hamer_tars.py`` loads this module by its path to write its set.
"""

from __future__ import annotations

import io
import pickle
import tarfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from handuq.topology import NUM_JOINTS


def coordinate_image(width: int, height: int, blue: int = 128) -> np.ndarray:
    """``(H, W, 3)`` uint8: red = column, green = row (each modulo 256), constant blue."""
    cols, rows = np.meshgrid(np.arange(width), np.arange(height))
    return np.stack([cols % 256, rows % 256, np.full_like(cols, blue)], axis=-1).astype(np.uint8)


def jpeg_bytes(image: np.ndarray, quality: int = 95) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="JPEG", quality=quality)
    return buffer.getvalue()


def hand(
    rng: np.random.Generator,
    center_px: Sequence[float] = (48.0, 40.0),
    box_px: float = 40.0,
    right: bool = True,
    case: str = "good",
    conf_2d: np.ndarray | float = 1.0,
    conf_3d: float = 1.0,
    has_hand_pose: float = 1.0,
    has_betas: float = 1.0,
    betas: np.ndarray | None = None,
    reprojection_loss: float | None = 100.0,
    scale: np.ndarray | None = None,
) -> dict[str, Any]:
    """One hand's ``data.pyd`` dict as HaMeR writes it: 2-D joints inside the square box of
    side ``box_px`` about ``center_px``, ``scale = box_px / 200`` (unless given)."""
    center = np.asarray(center_px, dtype=np.float32)
    xy = center + rng.uniform(-0.45, 0.45, (NUM_JOINTS, 2)) * box_px
    conf = np.broadcast_to(np.asarray(conf_2d, dtype=np.float32), (NUM_JOINTS,))
    joints = rng.uniform(-0.08, 0.08, (NUM_JOINTS, 3)) + np.array([0.0, 0.0, 0.1])
    extra: dict[str, Any] = {"case": case}
    if reprojection_loss is not None:
        extra["fitting_loss"] = np.array({"reprojection_loss": np.float64(reprojection_loss)})
    return {
        "keypoints_2d": np.concatenate([xy, conf[:, None]], axis=1).astype(np.float32),
        "keypoints_3d": np.concatenate([joints, np.full((NUM_JOINTS, 1), conf_3d)], axis=1).astype(
            np.float32
        ),
        "center": center,
        "scale": (
            np.full(2, box_px / 200.0, dtype=np.float32) if scale is None else np.asarray(scale)
        ),
        "hand_pose": rng.normal(0.0, 0.3, 48).astype(np.float32),
        "betas": (
            rng.normal(0.0, 0.5, 10).astype(np.float32) if betas is None else np.asarray(betas)
        ),
        "right": np.float32(right),
        "has_hand_pose": np.float32(has_hand_pose),
        "has_betas": np.float32(has_betas),
        "extra_info": extra,
    }


@dataclass
class TarSample:
    """One image of a shard: its key, its members' bytes by extension (``jpg``, ``data.pyd``,
    anything else), in the order they are written."""

    key: str
    members: dict[str, bytes] = field(default_factory=dict)


def sample(key: str, hands: list[dict[str, Any]], image: np.ndarray | None = None) -> TarSample:
    """A sample with a ``.jpg`` (a 96 x 80 coordinate image by default) and a ``.data.pyd``."""
    image = coordinate_image(96, 80) if image is None else image
    return TarSample(key, {"jpg": jpeg_bytes(image), "data.pyd": pickle.dumps(hands)})


def write_tar(path: Path, samples: Sequence[TarSample]) -> Path:
    """A webdataset shard: each sample's members ``<key>.<ext>`` one after the other."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with tarfile.open(path, "w") as tar:
        for item in samples:
            for ext, payload in item.members.items():
                info = tarfile.TarInfo(f"{item.key}.{ext}")
                info.size = len(payload)
                info.mode = 0o444
                tar.addfile(info, io.BytesIO(payload))
    return path


def write_shards(folder: Path, shards: Sequence[Sequence[TarSample]]) -> list[Path]:
    """Shards ``000000.tar``, ``000001.tar``, ... in ``folder``, as HaMeR names them."""
    return [write_tar(folder / f"{i:06d}.tar", samples) for i, samples in enumerate(shards)]


def random_shards(
    folder: Path, num_shards: int, samples_per_shard: int, seed: int = 0, image_px: int = 128
) -> list[Path]:
    """Shards of valid samples, one or two hands each (left and right), every hand kept by
    HaMeR's default filters: a set for timing and training runs."""
    rng = np.random.default_rng(seed)
    image = jpeg_bytes(coordinate_image(image_px, image_px))
    shards = []
    for s in range(num_shards):
        samples = []
        for i in range(samples_per_shard):
            hands = [
                hand(
                    rng,
                    center_px=rng.uniform(0.35, 0.65, 2) * image_px,
                    box_px=float(rng.uniform(0.3, 0.5) * image_px),
                    right=bool(rng.integers(0, 2)),
                )
                for _ in range(1 + int(rng.integers(0, 2)))
            ]
            item = TarSample(f"{s:03d}{i:05d}", {"jpg": image, "data.pyd": pickle.dumps(hands)})
            samples.append(item)
        shards.append(samples)
    return write_shards(folder, shards)
