"""Synthetic hands rendered on demand: an endless supply of distinct training images.

:class:`RenderedHands` is a torch dataset whose item ``i`` is the synthetic generator's
sample ``i`` of ``split`` (:func:`handuq.data.synth.render_scenes`, seeded by
``(seed, split, i)``), rendered in the loader worker that asks for it, JPEG-coded at the
generator's quality and cropped as :class:`handuq.data.dataset.HandDataset` crops a file.
So item ``i`` is the same hand, view and corruption as image ``i`` of
``handuq synth --seed SEED`` with the same scene and size; nothing is written to disk, and
a pre-training can draw millions of hands without reusing one. Its scene is a
:class:`~handuq.data.scenes.SceneConfig` or a name of :data:`handuq.data.scenes.SCENES`.
"""

from __future__ import annotations

import io
import os

import numpy as np
import torch
from PIL import Image
from torch.utils.data import Dataset

from handuq.data.augment import AugmentConfig, sample_augmentation
from handuq.data.dataset import DEFAULT_AUGMENT, NO_AUGMENTATION, make_sample
from handuq.data.freihand import split_mano_params
from handuq.data.sample import RawSample, check_split
from handuq.data.scenes import SceneConfig, get_scene
from handuq.data.synth import JPEG_QUALITY, SPLIT_CODES, render_scenes, scene_joints

__all__ = ["RenderedHands"]


class RenderedHands(Dataset):
    """``num_hands`` synthetic hands of ``split``, rendered when read.

    Args:
        num_hands: the dataset's length (distinct hands).
        seed: the generator's seed (``handuq synth --seed``).
        split: ``"training"`` or ``"evaluation"`` (disjoint draws).
        image_px: side of the rendered image; crop_size: side of the crop.
        scene: a :class:`SceneConfig` or a name of :data:`handuq.data.scenes.SCENES`.
        mano: a MANO ``.pkl`` / ``.npz`` path, or ``None`` for the procedural hand.
        train: draw HaMeR's augmentation per item, seeded by ``(seed, epoch, i)``.
        augment: the augmentation factors.
    """

    def __init__(
        self,
        num_hands: int,
        seed: int = 0,
        split: str = "training",
        image_px: int = 128,
        crop_size: int = 128,
        scene: SceneConfig | str = "freihand",
        mano: str | os.PathLike[str] | None = None,
        train: bool = False,
        augment: AugmentConfig = DEFAULT_AUGMENT,
    ) -> None:
        if num_hands <= 0:
            raise ValueError(f"num_hands must be positive, got {num_hands}")
        check_split(split, SPLIT_CODES)
        if image_px < 32:
            raise ValueError(f"image_px must be at least 32, got {image_px}")
        self.num_hands = int(num_hands)
        self.seed = int(seed)
        self.split = split
        self.image_px = int(image_px)
        self.crop_size = int(crop_size)
        self.scene = get_scene(scene) if isinstance(scene, str) else scene
        self.mano = None if mano is None else str(mano)
        self.train = train
        self.augment = augment
        self.epoch = 0
        self.synthetic = True
        self._hand: tuple | None = None  # (layer, mano data), built in the reading process

    def set_epoch(self, epoch: int) -> None:
        """Change the augmentation draw (the hands themselves do not change)."""
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return self.num_hands

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_hand"] = None  # each worker builds its own hand layer
        return state

    def _hand_model(self) -> tuple:
        if self._hand is None:
            from handuq.hand import HandLayer, load_mano, procedural_mano

            data = procedural_mano() if self.mano is None else load_mano(self.mano)
            self._hand = (HandLayer(data, flat_hand_mean=True), data)
        return self._hand

    def _rng(self, i: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, SPLIT_CODES[self.split], int(i)])

    def joints_m(self, count: int | None = None, chunk: int = 256) -> np.ndarray:
        """``(count, 21, 3)`` camera-frame joints (m) of hands ``0 .. count - 1`` (default:
        all), the labels of their items, computed without rendering a pixel."""
        count = len(self) if count is None else min(int(count), len(self))
        layer, data = self._hand_model()
        parts = []
        for start in range(0, count, chunk):
            rngs = [self._rng(i) for i in range(start, min(start + chunk, count))]
            parts.append(scene_joints(layer, data, rngs, self.image_px, self.scene))
        return np.concatenate(parts) if parts else np.zeros((0, 21, 3))

    def raw(self, i: int) -> tuple[RawSample, np.ndarray]:
        """Item ``i`` before cropping: its record and ``image (S, S, 3)`` uint8 (JPEG-coded)."""
        return self.raw_many([i])[0]

    def raw_many(self, indices: list[int]) -> list[tuple[RawSample, np.ndarray]]:
        """:meth:`raw` of several items, posed by one batched hand-model call."""
        for i in indices:
            if not 0 <= i < len(self):
                raise IndexError(f"hand {i} out of range for {len(self)} hands")
        layer, data = self._hand_model()
        rendered = render_scenes(
            layer, data, [self._rng(i) for i in indices], self.image_px, self.scene
        )
        return [
            self._record(i, image, record)
            for i, (image, record) in zip(indices, rendered, strict=True)
        ]

    def _record(self, i: int, image: np.ndarray, record: dict) -> tuple[RawSample, np.ndarray]:
        buffer = io.BytesIO()
        Image.fromarray(image).save(buffer, format="JPEG", quality=JPEG_QUALITY)
        buffer.seek(0)
        with Image.open(buffer) as decoded:
            image = np.asarray(decoded.convert("RGB"))
        orient, _, betas, _ = split_mano_params(record["mano"][0])
        raw = RawSample(
            image_path=f"<rendered {self.split} hand {i}, seed {self.seed}>",  # type: ignore[arg-type]
            K=record["K"],
            index=i,
            joints_m=record["xyz"],
            vertices_m=record["verts"],
            mano_global_orient=orient,
            mano_hand_pose=record["hand_pose"],
            mano_betas=betas,
            visibility=record["visibility"],
            severity=float(record["corruption"]["severity"]),
        )
        return raw, image

    def _sample(self, i: int, raw: RawSample, image: np.ndarray) -> dict[str, torch.Tensor]:
        if self.train:
            rng = np.random.default_rng([self.seed, self.epoch, int(i)])
            aug = sample_augmentation(rng, self.augment)
        else:
            aug = NO_AUGMENTATION
        return make_sample(raw, image, self.crop_size, aug, synthetic=True)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        raw, image = self.raw(int(i))
        return self._sample(int(i), raw, image)

    def __getitems__(self, indices: list[int]) -> list[dict[str, torch.Tensor]]:
        """A whole batch (the loader calls this): the same items as ``[self[i] for i in
        indices]``, with the hand model run once for the batch."""
        indices = [int(i) for i in indices]
        return [
            self._sample(i, *pair) for i, pair in zip(indices, self.raw_many(indices), strict=True)
        ]
