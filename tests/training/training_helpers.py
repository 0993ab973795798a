"""Helpers to run ``handuq train`` / ``handuq pretrain`` in a subprocess and read their output."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import torch

from handuq.safe_load import read_checkpoint


def base_overrides(root: Path, **extra: object) -> list[str]:
    """A few-step tiny run on the synthetic set, no validation, no progress bar."""
    values = {
        "data.train.0.root": root,
        "data.train.0.subset": 16,
        "data.val": "[]",
        "data.batch_size": 4,
        "trainer.max_steps": 6,
        "trainer.checkpoint_every_steps": 2,
        "trainer.log_every_steps": 1,
        "trainer.progress_bar": "false",
        "trainer.accelerator": "cpu",
        "loss.num_samples": 4,
    }
    values.update(extra)
    return [f"{k}={v}" for k, v in values.items()]


def cli_command(command: str, out: Path, overrides: list[str], *flags: str) -> list[str]:
    """``python -m handuq.cli COMMAND --out OUT --set ...`` plus ``flags``."""
    args = [sys.executable, "-m", "handuq.cli", command, "--out", str(out)]
    for override in overrides:
        args += ["--set", override]
    return args + list(flags)


def train_command(out: Path, overrides: list[str], *flags: str) -> list[str]:
    return cli_command("train", out, overrides, "--preset", "tiny", *flags)


def subprocess_env() -> dict[str, str]:
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONWARNINGS="ignore")
    env.pop("LOCAL_RANK", None)
    return env


def train_process(
    out: Path, overrides: list[str], *flags: str, timeout: float = 240
) -> subprocess.CompletedProcess[str]:
    """Run ``handuq train`` to its end, whatever its exit code."""
    return subprocess.run(
        train_command(out, overrides, *flags),
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def run_train(out: Path, overrides: list[str], *flags: str, timeout: float = 240) -> None:
    result = train_process(out, overrides, *flags, timeout=timeout)
    assert result.returncode == 0, result.stderr[-4000:]


def start_and_signal(
    command: list[str], out: Path, signum: int, group: bool = False
) -> subprocess.Popen[str]:
    """Start ``command``; send ``signum`` once ``OUT/checkpoints/last.ckpt`` exists (after its
    first checkpoint) and wait for the process to end. ``group``: signal its whole process
    group (loader workers included), as a cluster scheduler or ``kill -- -PGID`` does."""
    process = subprocess.Popen(
        command,
        env=subprocess_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=group,
    )
    first = out / "checkpoints" / "last.ckpt"
    deadline = time.monotonic() + 240
    while not first.exists():
        assert process.poll() is None, process.communicate()[1][-4000:]
        assert time.monotonic() < deadline, "no checkpoint appeared"
        time.sleep(0.02)
    if group:
        os.killpg(process.pid, signum)
    else:
        process.send_signal(signum)
    process.wait(timeout=240)
    return process


def model_weights(checkpoint: Path) -> dict[str, torch.Tensor]:
    """The ``model.*`` tensors of a checkpoint (without the fixed MANO buffers)."""
    state = read_checkpoint(checkpoint)["state_dict"]
    return {k: v for k, v in state.items() if k.startswith("model.") and ".hand_layer." not in k}


def global_step(checkpoint: Path) -> int:
    return int(read_checkpoint(checkpoint)["global_step"])


def logged_steps(out: Path) -> list[int]:
    """The optimiser steps whose ``train/loss`` the run's latest launch logged (its
    ``csv/version_N/metrics.csv``): the steps that launch really ran."""
    versions = sorted((out / "csv").glob("version_*"), key=lambda p: int(p.name.split("_")[1]))
    with (versions[-1] / "metrics.csv").open(newline="") as handle:
        return [int(row["step"]) for row in csv.DictReader(handle) if row["train/loss"]]


def non_finite_tensors(checkpoint: Path) -> list[str]:
    """Paths (``state_dict/model.x``, ``optimizer_states/0/state/3/exp_avg``) of the NaN or
    infinite floating-point tensors of a checkpoint's weights and optimiser state (not of its
    callbacks' state: ModelCheckpoint keeps an infinite ``kth_value`` when nothing is
    monitored)."""

    def walk(value: Any, path: str) -> list[str]:
        if isinstance(value, torch.Tensor):
            bad = value.is_floating_point() and not bool(torch.isfinite(value).all())
            return [path] if bad else []
        if isinstance(value, dict):
            items = value.items()
        elif isinstance(value, list | tuple):
            items = enumerate(value)
        else:
            return []
        return [p for key, item in items for p in walk(item, f"{path}/{key}" if path else str(key))]

    state = read_checkpoint(checkpoint)
    return walk({key: state[key] for key in ("state_dict", "optimizer_states")}, "")
