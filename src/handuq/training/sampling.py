"""Samplers that make training order a pure function of ``(seed, step)``, for exact resume and DDP.

:class:`StepSampler` lays out the whole run as one global sequence of samples: pass ``p`` over
the ``n`` items is a permutation drawn from ``seed + p``, and global batch ``k`` is positions
``[k G, (k + 1) G)`` of that sequence, for the global batch size ``G``. It yields *virtual*
indices ``p n + i`` so the dataset (see :class:`PassIndexed`) can vary its augmentation by
pass. Rank ``r`` of ``R`` reads the ``r``-th contiguous slice of ``G / R`` samples of each
global batch. So the union of the ranks' step-``k`` batches is the same set for
every world size, and a run resumed at step ``k`` continues where it stopped.
"""

from __future__ import annotations

from collections.abc import Iterator

import torch
from torch import Tensor
from torch.utils.data import Dataset, Sampler

__all__ = ["PassIndexed", "ShardSampler", "StepSampler"]


class StepSampler(Sampler[int]):
    """This rank's sample indices for steps ``start, ..., num_steps - 1`` of the global order.

    Args:
        num_items: dataset length ``n``.
        num_steps: total optimiser steps of the run.
        global_batch: samples per step over all ranks (divisible by ``world_size``).
        rank, world_size: this process's place.
        seed: the run's seed.
        start: the first step to yield (the resumed global step).

    ``len()`` is always the full run, ``num_steps * global_batch / world_size``, so the
    Trainer's batch counters keep their meaning after a resume.
    """

    def __init__(
        self,
        num_items: int,
        num_steps: int,
        global_batch: int,
        rank: int = 0,
        world_size: int = 1,
        seed: int = 0,
        start: int = 0,
    ) -> None:
        if num_items <= 0:
            raise ValueError(f"num_items: expected > 0, got {num_items}")
        if global_batch % world_size:
            raise ValueError(
                f"global_batch ({global_batch}) must be divisible by world_size ({world_size})"
            )
        self.num_items = num_items
        self.num_steps = num_steps
        self.global_batch = global_batch
        self.local_batch = global_batch // world_size
        self.rank = rank
        self.seed = seed
        self.start = start

    def _pass_order(self, index: int) -> Tensor:
        generator = torch.Generator().manual_seed(self.seed + index)
        return torch.randperm(self.num_items, generator=generator) + index * self.num_items

    def global_order(self, first: int, count: int) -> Tensor:
        """Virtual indices at positions ``first .. first + count - 1`` of the global sequence."""
        chunks = []
        position = first
        while position < first + count:
            index, offset = divmod(position, self.num_items)
            take = min(self.num_items - offset, first + count - position)
            chunks.append(self._pass_order(index)[offset : offset + take])
            position += take
        return torch.cat(chunks) if chunks else torch.empty(0, dtype=torch.long)

    def __iter__(self) -> Iterator[int]:
        order: Tensor | None = None
        order_pass = -1
        for step in range(self.start, self.num_steps):
            first = step * self.global_batch + self.rank * self.local_batch
            for position in range(first, first + self.local_batch):
                index, offset = divmod(position, self.num_items)
                if index != order_pass:
                    order, order_pass = self._pass_order(index), index
                yield int(order[offset])

    def __len__(self) -> int:
        return self.num_steps * self.local_batch


class ShardSampler(Sampler[int]):
    """Every ``world_size``-th index from ``rank``, padded with repeats to equal shard lengths.

    The evaluation removes the repeats by sample index after gathering the shards.
    """

    def __init__(self, num_items: int, rank: int = 0, world_size: int = 1) -> None:
        self.num_items = num_items
        self.rank = rank
        self.world_size = world_size
        self.shard = -(-num_items // world_size)

    def __iter__(self) -> Iterator[int]:
        for i in range(self.shard):
            yield (self.rank + i * self.world_size) % self.num_items

    def __len__(self) -> int:
        return self.shard


def _set_epoch(dataset: object, epoch: int) -> None:
    if hasattr(dataset, "set_epoch"):
        dataset.set_epoch(epoch)
    for child in getattr(dataset, "datasets", ()):
        _set_epoch(child, epoch)


class PassIndexed(Dataset):
    """Reads virtual index ``p n + i`` as item ``i`` of ``dataset`` with augmentation epoch ``p``.

    ``set_epoch(p)`` is called on the dataset (and on the members of a mix) before each read,
    so the augmentation of an item depends only on ``(seed, pass, index)``.
    """

    def __init__(self, dataset: Dataset) -> None:
        self.dataset = dataset
        self.num_items = len(dataset)

    def __len__(self) -> int:
        return self.num_items

    def __getitem__(self, index: int) -> dict[str, Tensor]:
        epoch, item = divmod(int(index), self.num_items)
        _set_epoch(self.dataset, epoch)
        return self.dataset[item]

    def __getitems__(self, indices: list[int]) -> list[dict[str, Tensor]]:
        """A batch; passed on whole to a dataset with ``__getitems__`` when it lies in one pass."""
        epochs = {int(i) // self.num_items for i in indices}
        if len(epochs) == 1 and hasattr(self.dataset, "__getitems__"):
            _set_epoch(self.dataset, epochs.pop())
            return self.dataset.__getitems__([int(i) % self.num_items for i in indices])
        return [self[i] for i in indices]
