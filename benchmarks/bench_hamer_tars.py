"""What reading HaMeR's training tars in place costs: the index, and one item.

A set in HaMeR's layout (``<key>.jpg`` + ``<key>.data.pyd``, one or two hands per image,
left and right, 256 px JPEGs) is written by ``tests/data/hamer_tar_files.py`` (loaded by its
path) into a temporary folder, then timed, each ``--repeats`` times (the median is shown):

1. **headers**: :func:`handuq.data.hamer_tars.scan_tar` over every shard, against Python's
   ``tarfile`` iterating the same members (why handuq parses the 512-byte headers itself);
2. **index**: :func:`~handuq.data.hamer_tars.index_shards` (headers, then every ``data.pyd``
   read, unpickled by the restricted unpickler, validated and filtered with ``low1.yaml``'s
   filters), per 1000 images and per 1000 hands, and what that means for HaMeR's mix
   (2.72 M hands);
3. **item**: ``HamerTarDataset[i]`` with HaMeR's augmentation at 256 px (read by offset,
   JPEG decode, labels, crop), in one process.

    .venv/bin/python benchmarks/bench_hamer_tars.py [--images N] [--shards K] [--repeats R]

The set's files stay in the page cache (a warm read, as on a second epoch); every row
carries the 1-minute load average (the machine is shared).
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import platform
import statistics
import sys
import tarfile
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType

from handuq.data.hamer_tars import HamerFilters, HamerTarDataset, index_shards, scan_tar

# hands in HaMeR's ten training sets: the sum of datasets_tar.yaml's epoch sizes
HAMER_HANDS = 2_720_872


def _fixture_writer() -> ModuleType:
    path = Path(__file__).resolve().parents[1] / "tests" / "data" / "hamer_tar_files.py"
    spec = importlib.util.spec_from_file_location("hamer_tar_files", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def _median_seconds(call: Callable[[], object], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def _tarfile_members(paths: list[Path]) -> int:
    count = 0
    for path in paths:
        with tarfile.open(path, "r:") as tar:
            count += sum(1 for _ in tar)
    return count


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=1344, help="images (about 1.5 hands each)")
    parser.add_argument("--shards", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--items", type=int, default=300, help="items timed")
    args = parser.parse_args()
    writer = _fixture_writer()
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores")
    with tempfile.TemporaryDirectory() as folder:
        paths = writer.random_shards(
            Path(folder), args.shards, args.images // args.shards, image_px=256
        )
        members = sum(len(scan_tar(p)) for p in paths)
        index = index_shards(paths, HamerFilters())
        images, hands = index.counts["images"], index.counts["hands"]
        size_mb = sum(p.stat().st_size for p in paths) / 1e6
        print(f"set: {len(paths)} shards, {images} images, {hands} hands, {members} members, "
              f"{size_mb:.1f} MB")  # fmt: skip
        print()
        print("| what | time | per 1000 images | per 1000 hands | load |")
        print("|---|---|---|---|---|")
        rows = [
            ("headers: scan_tar", lambda: [scan_tar(p) for p in paths]),
            ("headers: tarfile", lambda: _tarfile_members(paths)),
            ("index: headers + data.pyd + filters", lambda: index_shards(paths, HamerFilters())),
        ]
        per_hand = {}
        for name, call in rows:
            seconds = _median_seconds(call, args.repeats)
            per_hand[name] = seconds / hands
            print(f"| {name} | {seconds:.3f} s | {1000 * seconds / images:.3f} s | "
                  f"{1000 * seconds / hands:.3f} s | {os.getloadavg()[0]:.1f} |")  # fmt: skip
        dataset = HamerTarDataset(paths[0].parent, crop_size=256, train=True)
        count = min(args.items, len(dataset))
        dataset[0]  # open the first shard
        seconds = _median_seconds(lambda: [dataset[i] for i in range(count)], args.repeats)
        print(f"| item: HamerTarDataset[i], 256 px, augmented | {seconds:.3f} s for {count} | - | "
              f"{1000 * seconds / count:.3f} s | {os.getloadavg()[0]:.1f} |")  # fmt: skip
        full = per_hand["index: headers + data.pyd + filters"] * HAMER_HANDS
        print()
        print(f"index of HaMeR's ten sets ({HAMER_HANDS:,} hands) at this rate, one process: "
              f"~{full / 60:.0f} min (each DDP rank builds its own)")  # fmt: skip


if __name__ == "__main__":
    main()
