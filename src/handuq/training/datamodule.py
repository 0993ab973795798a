"""The LightningDataModule: FreiHAND, HO3D, synthetic and HaMeR's tar sets, alone or as a
weighted mix, and HaMeR's mocap hands for the pose discriminator.

Training batches follow :class:`~handuq.training.sampling.StepSampler`: the order is a function
of ``(seed, step)`` only, sharded over the ranks by slices of each global batch, and a resumed
run starts at the restored global step. Validation shards the set over the ranks
(:class:`~handuq.training.sampling.ShardSampler`); each sample carries its ``position`` in the
validation set so the gathered shards can be de-duplicated.

Mocap (``data.mocap``): :attr:`HandDataModule.mocap` is a
:class:`~handuq.data.mocap.MocapPoses` (or ``None``); the LightningModule draws the real
hands of a step with ``mocap.batch(count, seed, global_step, rank, world_size)``, a function
of those numbers alone, so a resumed run draws what the uninterrupted run drew.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence

import lightning.pytorch as pl
import torch
from torch import Tensor
from torch.utils.data import ConcatDataset, DataLoader, Dataset, Subset

from handuq import signals
from handuq.data.dataset import HandDataset, MixedDataset
from handuq.data.freihand import FreiHAND
from handuq.data.hamer_filters import HamerFilters
from handuq.data.ho3d import HO3D
from handuq.data.mocap import MocapPoses
from handuq.errors import InputError
from handuq.training.config import DatasetConfig, RunConfig
from handuq.training.sampling import PassIndexed, ShardSampler, StepSampler

__all__ = ["HandDataModule", "Positioned", "build_dataset", "resolve_path"]


def _hands_mean(mano: str | None) -> object:
    if mano is None:
        return None
    from handuq.hand import load_mano

    return load_mano(mano).hands_mean


def resolve_path(path: str, root_dir: str) -> str:
    """``path`` below ``root_dir`` when it is relative and ``root_dir`` is set (``data.root_dir``),
    else ``path`` as it is."""
    if not root_dir or not path or os.path.isabs(path):
        return path
    return os.path.join(root_dir, path)


def build_dataset(
    dataset: DatasetConfig,
    crop_size: int,
    train: bool,
    seed: int = 0,
    mano: str | None = None,
    key: str = "data.train.0",
    default_hands: int = 1,
    root_dir: str = "",
    hamer_filters: HamerFilters | None = None,
) -> Dataset:
    """One configured dataset as a :class:`HandDataset` of ``crop_size`` crops (a
    :class:`~handuq.data.hamer_tars.HamerTarDataset` for ``hamer_tar``).

    ``train``: draw HaMeR's augmentation for each item.
    ``mano``: the MANO file whose ``hands_mean`` FreiHAND's stored poses are relative to
    (``None``: the procedural hand, which ``handuq synth`` uses). ``key`` names the dataset's
    config entry in error messages. ``default_hands``: the length of a ``rendered`` set that
    says ``hands: 0``. ``root_dir``: the folder a relative ``root`` is read below.
    ``hamer_filters``: HaMeR's filters of a ``hamer_tar`` set (default ``low1.yaml``'s).
    """
    dataset = dataclasses.replace(dataset, root=resolve_path(dataset.root, root_dir))
    if dataset.kind == "rendered":
        from handuq.data.rendered import RenderedHands

        return RenderedHands(
            dataset.hands or default_hands, seed=seed, split=dataset.split,
            image_px=dataset.image_px, crop_size=crop_size, scene=dataset.scene, mano=mano,
            train=train,
        )  # fmt: skip
    if dataset.kind == "features" and dataset.root:
        from handuq.training.features import FeatureDataset

        return FeatureDataset(dataset.root)
    if not dataset.root:
        raise InputError(None, f"the {dataset.kind} dataset needs a folder: set {key}.root")
    if dataset.kind == "hamer_tar":
        from handuq.data.hamer_tars import HamerTarDataset

        filters = hamer_filters or HamerFilters()
        return HamerTarDataset(
            dataset.root, crop_size=crop_size, train=train, seed=seed, filters=filters,
            subset=dataset.subset,
        )  # fmt: skip
    if dataset.kind in ("freihand", "synthetic"):
        source: Sequence = FreiHAND(
            dataset.root, split=dataset.split, subset=dataset.subset, hands_mean=_hands_mean(mano)
        )
    elif dataset.kind == "ho3d":
        source = HO3D(dataset.root, split=dataset.split, subset=dataset.subset)
    else:
        raise ValueError(f"unknown dataset kind {dataset.kind!r}")
    return HandDataset(source, crop_size=crop_size, train=train, seed=seed)


class Positioned(Dataset):
    """Adds ``position ()`` int64, the item's place in this dataset, to each sample."""

    def __init__(self, dataset: Dataset) -> None:
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> dict[str, Tensor]:
        sample = dict(self.dataset[index])
        sample["position"] = torch.tensor(index, dtype=torch.int64)
        return sample


class HandDataModule(pl.LightningDataModule):
    """Training and validation loaders over ready datasets.

    Args:
        train_dataset: a dataset yielding the sample dict (a mix is a :class:`MixedDataset`).
        val_dataset: the validation dataset, or None.
        batch_size: the *global* batch (split evenly over the ranks).
        val_batch_size: per-rank validation batch.
        max_steps: optimiser steps of the run (the length of the training order).
        seed: the order's seed.
        num_workers: loader worker processes.
        mocap: HaMeR's mocap hands (``data.mocap``), read by the LightningModule, or None.
    """

    def __init__(
        self,
        train_dataset: Dataset,
        val_dataset: Dataset | None,
        batch_size: int,
        val_batch_size: int,
        max_steps: int,
        seed: int = 0,
        num_workers: int = 0,
        mocap: MocapPoses | None = None,
    ) -> None:
        super().__init__()
        self.train_dataset = train_dataset
        self.val_dataset = None if val_dataset is None else Positioned(val_dataset)
        self.batch_size = batch_size
        self.val_batch_size = val_batch_size
        self.max_steps = max_steps
        self.seed = seed
        self.num_workers = num_workers
        self.mocap = mocap

    @classmethod
    def from_config(cls, config: RunConfig, crop_size: int) -> HandDataModule:
        """Build the datasets of ``config.data`` (training ones augmented) at ``crop_size``."""
        data, seed, mano = config.data, config.trainer.seed, config.model.mano
        run_samples = config.trainer.max_steps * data.batch_size
        where = {"root_dir": data.root_dir, "hamer_filters": data.hamer_filters}
        train_sets = [
            build_dataset(
                d, crop_size, data.augment, seed, mano, f"data.train.{i}", run_samples, **where
            )
            for i, d in enumerate(data.train)
        ]
        if len(train_sets) == 1:
            train: Dataset = train_sets[0]
        else:
            train = MixedDataset(train_sets, [d.weight for d in data.train], seed=seed)
        val: Dataset | None = None
        if data.val:
            val_sets = [
                build_dataset(d, crop_size, False, seed, mano, f"data.val.{i}", 1000, **where)
                for i, d in enumerate(data.val)
            ]
            val = val_sets[0] if len(val_sets) == 1 else ConcatDataset(val_sets)
            if data.max_val_samples is not None:
                val = Subset(val, range(min(data.max_val_samples, len(val))))
        return cls(
            train,
            val,
            batch_size=data.batch_size,
            val_batch_size=data.val_batch_size,
            max_steps=config.trainer.max_steps,
            seed=seed,
            num_workers=data.num_workers,
            mocap=MocapPoses(resolve_path(data.mocap, data.root_dir)) if data.mocap else None,
        )

    def _rank(self) -> tuple[int, int]:
        trainer = self.trainer
        return (0, 1) if trainer is None else (trainer.global_rank, trainer.world_size)

    def train_dataloader(self) -> DataLoader:
        rank, world = self._rank()
        start = 0 if self.trainer is None else self.trainer.global_step
        sampler = StepSampler(
            len(self.train_dataset),
            num_steps=self.max_steps,
            global_batch=self.batch_size,
            rank=rank,
            world_size=world,
            seed=self.seed,
            start=start,
        )
        return DataLoader(
            PassIndexed(self.train_dataset),
            batch_size=sampler.local_batch,
            sampler=sampler,
            num_workers=self.num_workers,
            drop_last=True,
            persistent_workers=self.num_workers > 0,
            worker_init_fn=signals.loader_worker_init,
        )

    def val_dataloader(self) -> DataLoader | list:
        if self.val_dataset is None:
            return []
        rank, world = self._rank()
        return DataLoader(
            self.val_dataset,
            batch_size=self.val_batch_size,
            sampler=ShardSampler(len(self.val_dataset), rank, world),
            num_workers=self.num_workers,
            worker_init_fn=signals.loader_worker_init,
        )

    def test_dataloader(self) -> DataLoader | list:
        return self.val_dataloader()
