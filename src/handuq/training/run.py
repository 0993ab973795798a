"""``train(config, out_dir) -> Path``: one training run with Lightning, used by the CLI and demo.

Run folder layout::

    OUT/config.yaml                    the resolved run config
    OUT/checkpoints/step-000500.ckpt   every ``trainer.checkpoint_every_steps`` steps
    OUT/checkpoints/last.ckpt          the latest state (also written on SIGTERM and at the end)
    OUT/tensorboard/version_N/         TensorBoard events (one version per launch)
    OUT/csv/version_N/metrics.csv      the same scalars as CSV

Scale-out is Lightning's: ``trainer.devices``, ``trainer.num_nodes``, ``trainer.strategy``
(``ddp``) and ``trainer.precision`` (``auto`` = ``bf16-mixed`` on GPUs) go to the Trainer.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import lightning.pytorch as pl
import torch
from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger

from handuq.errors import InputError
from handuq.models import build_model
from handuq.models.checkpoint import (
    HAND_LAYER_PREFIX,
    MODEL_PREFIX,
    model_state_dict,
    read_checkpoint,
)
from handuq.training.callbacks import (
    LAST_CHECKPOINT,
    AtomicCheckpointIO,
    SaveOnSigterm,
    step_checkpoints,
)
from handuq.training.config import RunConfig, save_config
from handuq.training.datamodule import HandDataModule
from handuq.training.module import HandPoseLightning

__all__ = [
    "CONFIG_FILE",
    "build_trainer",
    "checkpoint_folder",
    "init_from_checkpoint",
    "resume_checkpoint",
    "train",
]

CONFIG_FILE = "config.yaml"


def checkpoint_folder(out_dir: str | os.PathLike[str]) -> Path:
    """Where a run folder keeps its checkpoints."""
    return Path(out_dir) / "checkpoints"


def _precision(config: RunConfig) -> str:
    precision = config.trainer.precision
    if precision != "auto":
        return precision
    on_gpu = config.trainer.accelerator in ("auto", "gpu", "cuda") and torch.cuda.is_available()
    return "bf16-mixed" if on_gpu else "32-true"


def resume_checkpoint(out_dir: str | os.PathLike[str]) -> Path:
    """The checkpoint ``--resume`` continues from: ``last.ckpt``, else the latest ``step-*``.

    (A crash between writing ``step-K.ckpt`` and ``last.ckpt`` leaves only the former.)
    """
    folder = checkpoint_folder(out_dir)
    if (folder / LAST_CHECKPOINT).is_file():
        return folder / LAST_CHECKPOINT
    steps = sorted(folder.glob("step-*.ckpt"))
    if not steps:
        raise InputError(folder, "no checkpoint to resume from")
    return steps[-1]


def init_from_checkpoint(model: torch.nn.Module, path: str | os.PathLike[str]) -> list[str]:
    """Load the ``model.*`` weights of a handuq checkpoint into ``model``; returns missing keys.

    Keys the checkpoint lacks (e.g. the uncertainty head when starting from plain HaMeR) keep
    their fresh initialisation. Unexpected keys or shape mismatches raise :class:`InputError`.
    """
    checkpoint = read_checkpoint(path)
    if not isinstance(checkpoint, dict) or "handuq" not in checkpoint:
        raise InputError(
            path, "not a handuq checkpoint (import HaMeR weights with handuq import-checkpoint)"
        )
    weights = {
        key[len(MODEL_PREFIX) :]: value
        for key, value in checkpoint.get("state_dict", {}).items()
        if key.startswith(MODEL_PREFIX) and not key.startswith(MODEL_PREFIX + HAND_LAYER_PREFIX)
    }
    own = model_state_dict(model)
    unexpected = sorted(set(weights) - set(own))
    mismatched = sorted(
        key for key in set(weights) & set(own) if weights[key].shape != own[key].shape
    )
    if unexpected or mismatched:
        problems = [f"unexpected keys: {', '.join(unexpected[:5])}"] if unexpected else []
        problems += [
            f"{key}: checkpoint {tuple(weights[key].shape)} vs model {tuple(own[key].shape)}"
            for key in mismatched[:5]
        ]
        raise InputError(path, "does not fit the model: " + "; ".join(problems))
    result = model.load_state_dict(weights, strict=False)
    return sorted(result.missing_keys)


def build_trainer(config: RunConfig, out_dir: str | os.PathLike[str]) -> pl.Trainer:
    """The Lightning Trainer of a run: loggers, checkpoints, devices, precision."""
    out = Path(out_dir)
    folder = checkpoint_folder(out)
    trainer_config = config.trainer
    return pl.Trainer(
        default_root_dir=out,
        accelerator=trainer_config.accelerator,
        devices=trainer_config.devices,
        num_nodes=trainer_config.num_nodes,
        strategy=trainer_config.strategy,
        precision=_precision(config),
        max_steps=trainer_config.max_steps,
        max_epochs=-1,
        val_check_interval=min(trainer_config.val_every_steps, trainer_config.max_steps),
        check_val_every_n_epoch=None,
        num_sanity_val_steps=0,
        log_every_n_steps=trainer_config.log_every_steps,
        deterministic=trainer_config.deterministic,
        enable_progress_bar=trainer_config.progress_bar,
        enable_model_summary=False,
        use_distributed_sampler=False,  # HandDataModule shards by global step itself
        logger=[
            TensorBoardLogger(out, name="tensorboard", default_hp_metric=False),
            CSVLogger(out, name="csv"),
        ],
        callbacks=[
            step_checkpoints(folder, trainer_config.checkpoint_every_steps),
            SaveOnSigterm(folder),
        ],
        plugins=[AtomicCheckpointIO()],
    )


def train(
    config: RunConfig,
    out_dir: str | os.PathLike[str],
    resume: bool = False,
    datamodule: HandDataModule | None = None,
) -> Path:
    """Train as ``config`` says, in the run folder ``out_dir``; returns ``checkpoints/last.ckpt``.

    Args:
        config: the resolved run config (written to ``out_dir/config.yaml``).
        out_dir: the run folder; must not hold a run unless ``resume``.
        resume: continue from ``checkpoints/last.ckpt`` (weights, optimiser, step, sample order).
        datamodule: the data (default: :meth:`HandDataModule.from_config`).

    Raises:
        InputError: a fresh run into a folder that holds one, a resume without a checkpoint.
        NonFiniteLossError: the loss became NaN or infinite (the last checkpoint is kept).
    """
    out = Path(out_dir)
    last = checkpoint_folder(out) / LAST_CHECKPOINT
    start = resume_checkpoint(out) if resume else None
    if not resume and checkpoint_folder(out).is_dir() and any(checkpoint_folder(out).iterdir()):
        raise InputError(out, "already holds a run; pass --resume to continue it")
    pl.seed_everything(config.trainer.seed, workers=True, verbose=False)
    model = build_model(
        config.model.preset,
        head=config.model.head,
        num_samples=config.model.num_samples,
        hand_layer=config.model.mano,
    )
    if config.model.init_checkpoint and not resume:
        init_from_checkpoint(model, config.model.init_checkpoint)
    module = HandPoseLightning(model, config)
    if datamodule is None:
        datamodule = HandDataModule.from_config(config, crop_size=model.crop_size)
    trainer = build_trainer(config, out)
    if trainer.is_global_zero:
        save_config(config, out / CONFIG_FILE)
    with warnings.catch_warnings():
        # The sampler resumes from the global step, so a mid-epoch resume is exact.
        warnings.filterwarnings("ignore", message=".*resuming from a checkpoint that ended")
        trainer.fit(module, datamodule=datamodule, ckpt_path=start)
    trainer.save_checkpoint(last, weights_only=False)
    return last
