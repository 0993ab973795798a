"""Helpers to run ``handuq train`` in a subprocess and read its checkpoints."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import torch

from handuq.models.checkpoint import read_checkpoint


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
        "model.num_samples": 4,
    }
    values.update(extra)
    return [f"{k}={v}" for k, v in values.items()]


def train_command(out: Path, overrides: list[str], *flags: str) -> list[str]:
    args = [sys.executable, "-m", "handuq.cli", "train", "--preset", "tiny", "--out", str(out)]
    for override in overrides:
        args += ["--set", override]
    return args + list(flags)


def subprocess_env() -> dict[str, str]:
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONWARNINGS="ignore")
    env.pop("LOCAL_RANK", None)
    return env


def run_train(out: Path, overrides: list[str], *flags: str, timeout: float = 240) -> None:
    result = subprocess.run(
        train_command(out, overrides, *flags),
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert result.returncode == 0, result.stderr[-4000:]


def model_weights(checkpoint: Path) -> dict[str, torch.Tensor]:
    """The ``model.*`` tensors of a checkpoint (without the fixed MANO buffers)."""
    state = read_checkpoint(checkpoint)["state_dict"]
    return {k: v for k, v in state.items() if k.startswith("model.") and ".hand_layer." not in k}


def global_step(checkpoint: Path) -> int:
    return int(read_checkpoint(checkpoint)["global_step"])
