"""The step-keyed training order: DDP shards, exact resume, permutations per pass."""

from __future__ import annotations

import pytest
import torch

from handuq.training.sampling import PassIndexed, ShardSampler, StepSampler


def _batches(sampler: StepSampler) -> list[list[int]]:
    order = list(sampler)
    size = sampler.local_batch
    return [order[i : i + size] for i in range(0, len(order), size)]


@pytest.mark.parametrize("world_size", [2, 4])
def test_ranks_together_read_the_single_process_batch(world_size):
    single = _batches(StepSampler(10, num_steps=9, global_batch=4, seed=3))
    shards = [
        _batches(StepSampler(10, 9, 4, rank=r, world_size=world_size, seed=3))
        for r in range(world_size)
    ]
    for step, batch in enumerate(single):
        # rank r holds the r-th contiguous slice of the global batch
        assert sum((shard[step] for shard in shards), []) == batch


def test_resume_yields_the_tail_of_the_uninterrupted_order():
    full = _batches(StepSampler(7, num_steps=12, global_batch=3, seed=1))
    resumed = StepSampler(7, num_steps=12, global_batch=3, seed=1, start=5)
    assert _batches(resumed) == full[5:]
    assert len(resumed) == 12 * 3  # the whole run, so the Trainer's counters keep their meaning


def test_each_pass_is_a_permutation_with_virtual_indices():
    n = 6
    order = list(StepSampler(n, num_steps=6, global_batch=3, seed=0))  # 18 = 3 passes
    for p in range(3):
        chunk = order[p * n : (p + 1) * n]
        assert sorted(chunk) == [p * n + i for i in range(n)]
    assert order[:n] != order[n : 2 * n] and [i - n for i in order[n : 2 * n]] != order[:n]


def test_seed_changes_the_order_and_global_order_matches_iteration():
    a = StepSampler(20, 4, 5, seed=0)
    assert list(a) != list(StepSampler(20, 4, 5, seed=1))
    assert a.global_order(0, 20).tolist() == list(a)
    longer = StepSampler(20, 8, 5, seed=0)  # 40 positions: two passes
    assert longer.global_order(17, 6).tolist() == list(longer)[17:23]


def test_bad_arguments():
    with pytest.raises(ValueError, match="divisible"):
        StepSampler(10, 5, global_batch=3, world_size=2)
    with pytest.raises(ValueError, match="num_items"):
        StepSampler(0, 5, 2)


@pytest.mark.parametrize(("n", "world_size"), [(10, 3), (9, 3), (1, 2)])
def test_shards_cover_every_index_with_equal_lengths(n, world_size):
    shards = [list(ShardSampler(n, r, world_size)) for r in range(world_size)]
    assert len({len(s) for s in shards}) == 1
    assert set(sum(shards, [])) == set(range(n))


class _Recorder(torch.utils.data.Dataset):
    def __init__(self) -> None:
        self.epoch = -1

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return 5

    def __getitem__(self, i: int) -> tuple[int, int]:
        return self.epoch, i


def test_pass_indexed_maps_virtual_indices_to_pass_and_item():
    data = PassIndexed(_Recorder())
    assert data[13] == (2, 3) and data[4] == (0, 4) and len(data) == 5
