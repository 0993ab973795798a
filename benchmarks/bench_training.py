"""Training throughput (images/s) of every head variant, tiny and small presets, on this machine.

Each variant trains through the real Lightning loop (``handuq.training.run.build_trainer``) on a
synthetic set; the first steps are warm-up, the rest are timed, in rounds interleaved over the
heads. On a shared CPU the wall time mostly measures the other processes, so the main figure
is images per CPU-second of this process (the median step's ``time.process_time``; use
``--threads 1``); the fastest step's wall-clock rate is shown beside it. Costs are relative to
the deterministic head of the same preset, measured in the same run.

    .venv/bin/python benchmarks/bench_training.py --threads 1 --out benchmarks/RESULTS_training.md
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import lightning.pytorch as pl
import torch

from handuq.data.synth import generate_dataset
from handuq.models import build_model
from handuq.training.config import load_config
from handuq.training.datamodule import HandDataModule
from handuq.training.module import HandPoseLightning
from handuq.training.run import build_trainer
from handuq.uncertainty.heads import HEAD_KINDS


class StepTimer(pl.Callback):
    """Wall time and this process's CPU time of each training step after ``warmup`` steps."""

    def __init__(self, warmup: int) -> None:
        self.warmup = warmup
        self.wall: list[float] = []
        self.cpu: list[float] = []
        self._start = (0.0, 0.0)

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:  # noqa: ANN001
        self._start = (time.perf_counter(), time.process_time())

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:  # noqa: ANN001
        if batch_idx >= self.warmup:
            self.wall.append(time.perf_counter() - self._start[0])
            self.cpu.append(time.process_time() - self._start[1])


def step_times(
    preset: str, head: str, root: Path, batch: int, steps: int, warmup: int
) -> StepTimer:
    overrides = [
        f"model.preset={preset}",
        f"model.head={head}",
        f"data.train.0.root={root}",
        f"data.batch_size={batch}",
        f"trainer.max_steps={steps + warmup}",
        f"trainer.checkpoint_every_steps={steps + warmup}",
        "trainer.accelerator=" + ("gpu" if torch.cuda.is_available() else "cpu"),
        "trainer.progress_bar=false",
    ]
    config = load_config(None, overrides, preset="tiny")
    pl.seed_everything(0, verbose=False)
    model = build_model(preset, head=head)
    module = HandPoseLightning(model, config)
    data = HandDataModule.from_config(config, crop_size=model.crop_size)
    timer = StepTimer(warmup)
    with tempfile.TemporaryDirectory() as out:
        trainer = build_trainer(config, out)
        trainer.callbacks.append(timer)
        trainer.fit(module, datamodule=data)
    return timer


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=["tiny", "small"])
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--steps", type=int, default=8, help="timed steps per variant")
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds over the heads")
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--out", type=Path, help="append a Markdown table here")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        root = generate_dataset(Path(tmp) / "synth", n_train=64, size_px=128)
        rows = []
        for preset in args.presets:
            wall: dict[str, list[float]] = {h: [] for h in HEAD_KINDS}
            cpu: dict[str, list[float]] = {h: [] for h in HEAD_KINDS}
            for _ in range(args.rounds):  # interleaved, so load changes hit every head alike
                for h in HEAD_KINDS:
                    timer = step_times(preset, h, root, args.batch, args.steps, args.warmup)
                    wall[h] += timer.wall
                    cpu[h] += timer.cpu
            cpu_rate = {h: args.batch / statistics.median(t) for h, t in cpu.items()}
            wall_rate = {h: args.batch / min(t) for h, t in wall.items()}
            for head in HEAD_KINDS:
                cost = cpu_rate["deterministic"] / cpu_rate[head]
                rows.append((preset, head, cpu_rate[head], wall_rate[head], cost))
    device = (
        torch.cuda.get_device_name()
        if torch.cuda.is_available()
        else platform.processor() or platform.machine()
    )
    lines = [
        f"## Training throughput ({time.strftime('%Y-%m-%d')})",
        "",
        f"Machine: {platform.node()}, {device}, {torch.get_num_threads()} torch threads, "
        f"torch {torch.__version__}, Python {platform.python_version()}. Batch {args.batch}, "
        f"{args.rounds} x {args.steps} timed steps per head (rounds interleaved over the "
        f"heads, {args.warmup} warm-up steps each), float32, one process.",
        f"Command: `{' '.join([Path(sys.executable).name, *sys.argv])}`",
        "",
        "| preset | head | images per CPU-second | images/s (wall, best step) "
        "| cost vs deterministic (CPU) |",
        "|---|---|---:|---:|---:|",
        *[f"| {p} | {h} | {r:.1f} | {w:.1f} | {c:.2f}x |" for p, h, r, w, c in rows],
        "",
    ]
    text = "\n".join(lines)
    print(text)
    if args.out is not None:
        with args.out.open("a") as handle:
            handle.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
