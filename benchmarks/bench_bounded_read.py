"""What the bounds of ``handuq.fileio.read_json`` and ``read_yaml`` cost, and what they save.

1. **Cost on honest data**: a FreiHAND challenge-size vertex file (3,960 hands x 778 vertices x
   3, written as ``handuq infer`` writes it) read by :func:`handuq.fileio.read_json` (size from
   the file system, the bracket-depth scan of the bytes, then orjson) against the bare parse
   (``orjson.loads`` of the same bytes, garbage collector paused as in handuq), alternately
   in pairs; the scan alone is timed too.
2. **Time on hostile files**: JSON nested 10,000 deep, JSON with a repeated key, a 25 MB YAML
   config, a YAML config nested 10,000 deep and a 1 MiB YAML config (the largest accepted):
   how long each takes to be refused (or read).

    .venv/bin/python benchmarks/bench_bounded_read.py [--repeats K] [--hands N]

Files go to a temporary folder, deleted afterwards. Every row carries the 1-minute load
average (the machine is shared).
"""

from __future__ import annotations

import argparse
import gc
import os
import platform
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import orjson

from handuq.errors import InputError
from handuq.fileio import _depth, _structure, json_bytes, read_json, read_yaml


def _seconds(call: Callable[[], object]) -> float:
    start = time.perf_counter()
    call()
    return time.perf_counter() - start


def _bare_parse(path: Path) -> object:
    data = path.read_bytes()
    gc.disable()
    try:
        return orjson.loads(data)
    finally:
        gc.enable()


def _refused(call: Callable[[], object]) -> str:
    try:
        call()
    except InputError as error:
        return "refused: " + str(error).split(": ", 1)[1][:70]
    return "read"


def honest_rows(folder: Path, hands: int, repeats: int) -> list[str]:
    vertices = np.random.default_rng(0).normal(scale=0.05, size=(hands, 778, 3))
    path = folder / "evaluation_verts.json"
    path.write_bytes(json_bytes(vertices.round(6)))
    megabytes = path.stat().st_size / 1e6
    data = path.read_bytes()
    rows = []
    for pair in range(repeats):
        bounded = _seconds(lambda: read_json(path))
        bare = _seconds(lambda: _bare_parse(path))
        scan = _seconds(lambda: _depth(_structure(data)))
        rows.append(
            f"| {pair + 1} | {megabytes:.0f} MB | {bounded:.2f} s | {bare:.2f} s | "
            f"{bounded / bare:.3f}x | {scan:.3f} s | {os.getloadavg()[0]:.1f} |"
        )
    return rows


def hostile_rows(folder: Path) -> list[str]:
    files = {
        "JSON nested 10,000 deep": ("deep.json", b"[" * 10_000 + b"]" * 10_000, read_json),
        "JSON, a key twice": ("twice.json", b'{"is_right": true, "is_right": false}', read_json),
        "YAML config of 25 MB": ("big.yaml", b"junk: [" + b"1, " * 8_333_333 + b"1]\n", read_yaml),
        "YAML config nested 10,000 deep": (
            "deep.yaml", b"optim: " + b"[" * 10_000 + b"]" * 10_000 + b"\n", read_yaml
        ),
        "YAML config of 1 MiB (accepted)": (
            "max.yaml", b"junk: [" + b"1, " * 349_520 + b"1]\n", read_yaml
        ),
    }  # fmt: skip
    rows = []
    for what, (name, content, reader) in files.items():
        path = folder / name
        path.write_bytes(content)
        start = time.perf_counter()
        outcome = _refused(lambda reader=reader, path=path: reader(path))
        seconds = time.perf_counter() - start
        rows.append(f"| {what} | {len(content) / 1e6:.2f} MB | {seconds:.3f} s | {outcome} |")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--hands", type=int, default=3960)
    args = parser.parse_args()
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores")
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        print("| pair | file | read_json (bounded) | bare orjson | ratio | scan alone | load |")
        print("|---|---|---|---|---|---|---|")
        print("\n".join(honest_rows(folder, args.hands, args.repeats)))
        print()
        print("| hostile file | size | time | outcome |")
        print("|---|---|---|---|")
        print("\n".join(hostile_rows(folder)))


if __name__ == "__main__":
    main()
