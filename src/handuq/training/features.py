"""Fine-tuning on a frozen backbone: image features computed once, read back as a dataset.

With ``model.freeze_backbone`` the backbone's weights do not change, so its output for an
un-augmented crop is the same at every step. :func:`extract_features` runs it once over a
dataset and writes ``FILE.pt``: ``context (N, T, C)`` float32 (the tokens the decoders read,
:meth:`handuq.models.HandPoseModel.forward_features`) beside every label the losses read.
:class:`FeatureDataset` yields those samples with ``context`` in place of ``img``; the
training module then runs only the decoders, MANO and the losses
(:meth:`~handuq.models.HandPoseModel.forward_heads`). The file is read with
``torch.load(weights_only=True)``: tensors only, nothing that can run code.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
from torch.utils.data import DataLoader, Dataset

from handuq.errors import InputError
from handuq.fileio import DATA_BYTES, atomic_path, open_bounded

__all__ = ["LABEL_KEYS", "FeatureDataset", "extract_features"]

#: what the losses and the validation read besides the image
LABEL_KEYS = (
    "joints_m", "joints_2d_crop", "mano_global_orient", "mano_hand_pose", "mano_betas",
    "mask_joints_3d", "mask_joints_2d", "has_mano", "index",
)  # fmt: skip


@torch.no_grad()
def extract_features(
    model: torch.nn.Module, dataset: Dataset, path: str | os.PathLike[str], batch_size: int = 64
) -> Path:
    """Write the backbone's tokens for every sample of ``dataset`` (no augmentation) and their
    labels to ``path``, atomically; returns ``path``."""
    was_training = model.training
    model.eval()
    parts: dict[str, list[torch.Tensor]] = {}
    for batch in DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=0):
        parts.setdefault("context", []).append(model.forward_features(batch["img"]).float())
        for key in LABEL_KEYS:
            parts.setdefault(key, []).append(batch[key])
    model.train(was_training)
    arrays = {key: torch.cat(value) for key, value in parts.items()}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        torch.save(arrays, tmp)
    return path


class FeatureDataset(Dataset):
    """The samples of a :func:`extract_features` file: ``context (T, C)`` and the labels."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        with open_bounded(self.path, DATA_BYTES) as handle:
            try:
                arrays = torch.load(handle, map_location="cpu", weights_only=True)
            except Exception as error:  # noqa: BLE001 - any failure means "not a feature file"
                raise InputError(self.path, f"not a readable feature file ({error})") from None
        if not isinstance(arrays, dict):
            raise InputError(self.path, "not a feature file (it holds no dict of tensors)")
        missing = [k for k in ("context", *LABEL_KEYS) if k not in arrays]
        if missing:
            raise InputError(self.path, f"feature file lacks {', '.join(missing)}")
        sizes = {len(arrays[k]) for k in ("context", *LABEL_KEYS)}
        if len(sizes) != 1:
            raise InputError(self.path, f"feature file entries differ in length: {sorted(sizes)}")
        self.arrays = {k: arrays[k] for k in ("context", *LABEL_KEYS)}
        self.synthetic = False

    def __len__(self) -> int:
        return len(self.arrays["context"])

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return {key: value[i] for key, value in self.arrays.items()}
