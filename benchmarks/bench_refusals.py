"""How long a refusal of a bad config or a bad image takes, side by side with the interpreter's
start and with importing torch: each command run ``--repeats`` times, the median and the ratio
to ``handuq --version``.

    .venv/bin/python benchmarks/bench_refusals.py --repeats 7
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HANDUQ = str(Path(sys.executable).with_name("handuq"))


def _cases(folder: Path) -> dict[str, list[str]]:
    (folder / "text.png").write_text("not an image")
    out = str(folder / "out")
    return {
        "handuq --version (the floor)": [HANDUQ, "--version"],
        "python -c 'import torch' (what a refusal must not pay)": [
            sys.executable, "-c", "import torch",
        ],
        "train --set optim.lr=nan": [HANDUQ, "train", "--set", "optim.lr=nan", "--out", out],
        "train --set model.head=nope": [HANDUQ, "train", "--set", "model.head=nope", "--out", out],
        "pretrain --set trainer.seed=-1": [
            HANDUQ, "pretrain", "--set", "trainer.seed=-1", "--out", out,
        ],
        "predict text.png (not an image)": [HANDUQ, "predict", str(folder / "text.png"),
                                            "--out", out],
    }  # fmt: skip


def _seconds(argv: list[str], expect: int) -> float:
    started = time.perf_counter()
    result = subprocess.run(argv, capture_output=True, text=True, timeout=300)
    seconds = time.perf_counter() - started
    if result.returncode != expect:
        raise SystemExit(f"{argv}: exit {result.returncode}, expected {expect}: {result.stderr}")
    return seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        cases = _cases(Path(tmp))
        times: dict[str, list[float]] = {name: [] for name in cases}
        for _ in range(args.repeats):  # interleaved, so that drift hits every case alike
            for name, argv in cases.items():
                expect = 0 if "version" in name or "import torch" in name else 2
                times[name].append(_seconds(argv, expect))
    floor = statistics.median(times["handuq --version (the floor)"])
    print(f"{os.cpu_count()} CPUs, Python {sys.version.split()[0]}, {args.repeats} runs each\n")
    print("| command | median s | min s | x the floor |")
    print("|---|---|---|---|")
    for name, seconds in times.items():
        median = statistics.median(seconds)
        print(f"| {name} | {median:.2f} | {min(seconds):.2f} | {median / floor:.1f} |")


if __name__ == "__main__":
    main()
