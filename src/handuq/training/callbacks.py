"""Checkpointing: atomic writes, ``step-K`` files plus ``last.ckpt``, and a save on a stop signal.

Every checkpoint is written to a temporary file beside its target and renamed over it
(:func:`handuq.fileio.atomic_path`), so a crash or ``kill -9`` leaves the previous file
intact. A stop signal (SIGINT, SIGTERM or SIGHUP) reaches Lightning as SIGTERM
(:func:`handuq.signals.deferred`), whose handling stops the loop at the end of the current step
by raising ``SIGTERMException``; :class:`SaveOnSigterm` writes ``last.ckpt`` at that point (all
ranks reach it together), so ``--resume`` continues from the exact step; the command then
exits ``128 + signum``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
from lightning.fabric.plugins.io.torch_io import TorchCheckpointIO
from lightning.pytorch.callbacks import Callback, ModelCheckpoint
from lightning.pytorch.utilities.exceptions import SIGTERMException

from handuq.fileio import atomic_path
from handuq.safe_load import read_checkpoint

__all__ = [
    "LAST_CHECKPOINT",
    "AtomicCheckpointIO",
    "SaveOnSigterm",
    "step_checkpoints",
]

LAST_CHECKPOINT = "last.ckpt"


class AtomicCheckpointIO(TorchCheckpointIO):
    """``torch.save`` into a temporary file in the target folder, then rename it over the target;
    reads go through handuq's safe checkpoint reader."""

    def save_checkpoint(
        self,
        checkpoint: dict[str, Any],
        path: str | os.PathLike[str],
        storage_options: Any | None = None,
    ) -> None:
        with atomic_path(path) as tmp:
            super().save_checkpoint(checkpoint, tmp, storage_options=storage_options)

    def load_checkpoint(
        self,
        path: str | os.PathLike[str],
        map_location: Any | None = None,
        weights_only: bool | None = None,
    ) -> dict[str, Any]:
        """Read a checkpoint to resume from with handuq's safe reader (no code from the file
        runs, whatever its format): :func:`handuq.safe_load.read_checkpoint`."""
        return read_checkpoint(path, map_location if map_location is not None else "cpu")


def step_checkpoints(folder: str | os.PathLike[str], every_n_steps: int) -> ModelCheckpoint:
    """``step-000123.ckpt`` every ``every_n_steps`` optimiser steps (all kept) and ``last.ckpt``.

    Written in ``on_train_batch_end``, after
    :meth:`~handuq.training.module.HandPoseLightning.optimizer_step` checked that the update
    left the weights finite; nothing is saved on an exception (Lightning's default), so the
    weights a ``NonFiniteWeightsError`` stopped on reach no file.
    """
    checkpoint = ModelCheckpoint(
        dirpath=folder,
        filename="step-{step:06d}",
        auto_insert_metric_name=False,
        every_n_train_steps=every_n_steps,
        save_top_k=-1,
        save_last=True,
        save_on_train_epoch_end=False,
        # a resumed run overwrites its own last.ckpt, also from a folder it was copied to
        enable_version_counter=False,
    )
    checkpoint.CHECKPOINT_NAME_LAST = Path(LAST_CHECKPOINT).stem
    return checkpoint


class SaveOnSigterm(Callback):
    """On a stop signal (Lightning stops after the current step), write ``folder/last.ckpt``."""

    def __init__(self, folder: str | os.PathLike[str]) -> None:
        self.folder = Path(folder)
        self.saved: Path | None = None

    def on_exception(
        self, trainer: pl.Trainer, pl_module: pl.LightningModule, exception: BaseException
    ) -> None:
        if isinstance(exception, SIGTERMException):
            self.saved = self.folder / LAST_CHECKPOINT
            trainer.save_checkpoint(self.saved, weights_only=False)
