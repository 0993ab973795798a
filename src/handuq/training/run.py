"""``train(config, out_dir) -> Path``: one training run with Lightning, used by the CLI and demo.

Run folder layout::

    OUT/config.yaml                    the resolved run config (a resume must match it)
    OUT/checkpoints/step-000500.ckpt   every ``trainer.checkpoint_every_steps`` steps
    OUT/checkpoints/last.ckpt          the latest state (also on a stop signal, and at the end)
    OUT/tensorboard/version_N/         TensorBoard events (one version per launch)
    OUT/csv/version_N/metrics.csv      the same scalars as CSV

Scale-out is Lightning's: ``trainer.devices``, ``trainer.num_nodes``, ``trainer.strategy``
(``ddp``) and ``trainer.precision`` (``auto`` = ``bf16-mixed`` on GPUs) go to the Trainer.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shlex
import signal
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import torch
from lightning.fabric.utilities.exceptions import MisconfigurationException
from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger

from handuq import signals
from handuq.errors import InputError, quiet_loggers
from handuq.fileio import check_output_path, check_writable_folder
from handuq.models import HandPoseModel, build_model
from handuq.models.checkpoint import init_from_checkpoint, read_handuq_checkpoint
from handuq.safe_load import read_checkpoint
from handuq.training.callbacks import (
    LAST_CHECKPOINT,
    AtomicCheckpointIO,
    SaveOnSigterm,
    step_checkpoints,
)
from handuq.training.config import (
    CONFIG_FILE,
    RunConfig,
    config_from_dict,
    config_to_dict,
    load_config,
    save_config,
)
from handuq.training.datamodule import HandDataModule
from handuq.training.module import HandPoseLightning

__all__ = [
    "CONFIG_FILE",
    "RESUME_MAY_CHANGE",
    "SIGTERM_EXIT_CODE",
    "build_trainer",
    "check_resumed_config",
    "checkpoint_folder",
    "check_resumable",
    "initial_model",
    "resume_checkpoint",
    "stop_report",
    "start_uncertainty_decoder_from_pose_decoder",
    "train",
]

# What a resumed run may change: extending it keeps the sample order (seed and step only).
RESUME_MAY_CHANGE = ("trainer.max_steps", "trainer.progress_bar")
SIGTERM_EXIT_CODE = 128 + signal.SIGTERM  # a run stopped by SIGTERM is unfinished: not 0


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


def check_resumable(path: str | os.PathLike[str]) -> None:
    """Refuse (:class:`InputError`) a file that is not a handuq training checkpoint: one with
    handuq's metadata, the model's weights, the optimiser's state and the global step."""
    checkpoint = read_handuq_checkpoint(path, hint="cannot resume from it")
    missing = [k for k in ("state_dict", "optimizer_states", "global_step") if k not in checkpoint]
    if missing:
        raise InputError(path, f"a training checkpoint needs {', '.join(missing)}; cannot resume")


def _flatten(value: Any, prefix: str = "") -> dict[str, Any]:
    """``{dotted key: leaf}`` of a plain config dict (list items by index)."""
    if isinstance(value, dict):
        items = value.items()
    elif isinstance(value, list):
        items = ((str(i), v) for i, v in enumerate(value))
    else:
        return {prefix: value}
    flat: dict[str, Any] = {}
    for key, item in items:
        flat.update(_flatten(item, f"{prefix}.{key}" if prefix else key))
    return flat


def _shown(flat: dict[str, Any], key: str) -> str:
    """The value of ``key`` in a flattened config as the refusal prints it."""
    return repr(flat[key]) if key in flat else "absent"


def _saved_config(out_dir: Path, checkpoint: Path) -> tuple[Path, RunConfig]:
    """The config the run in ``out_dir`` was trained with and the file it was read from:
    ``OUT/config.yaml``, else the ``handuq`` entry of the checkpoint it resumes from."""
    path = out_dir / CONFIG_FILE
    if path.is_file():
        return path, load_config(path)
    state = read_checkpoint(checkpoint)
    entry = state.get("handuq") if isinstance(state, dict) else None
    values = entry.get("config") if isinstance(entry, dict) else None
    if not isinstance(values, dict):
        raise InputError(
            checkpoint, f"holds no run config and {path} is missing: cannot check the resumed one"
        )
    return checkpoint, config_from_dict(values, str(checkpoint))


def check_resumed_config(
    config: RunConfig, out_dir: str | os.PathLike[str], checkpoint: str | os.PathLike[str]
) -> None:
    """Refuse to resume the run in ``out_dir`` from ``checkpoint`` with another config.

    The config is compared with ``OUT/config.yaml`` (else with the one ``checkpoint`` holds);
    only the keys of :data:`RESUME_MAY_CHANGE` may differ, and ``trainer.max_steps`` only under
    a constant learning rate (a schedule is laid out over it). Raises :class:`InputError` naming
    that file and listing each differing dotted key with both values.
    """
    source, saved_config = _saved_config(Path(out_dir), Path(checkpoint))
    saved = _flatten(config_to_dict(saved_config))
    given = _flatten(config_to_dict(config))
    may_change = set(RESUME_MAY_CHANGE)
    if saved_config.optim.schedule != "constant":
        may_change.discard("trainer.max_steps")  # the schedule is laid out over max_steps
    keys = sorted((saved.keys() | given.keys()) - may_change)
    differing = [
        f"{key} (saved {_shown(saved, key)}, given {_shown(given, key)})"
        for key in keys
        if key not in saved or key not in given or saved[key] != given[key]
    ]
    if differing:
        raise InputError(
            source,
            f"the resumed config differs from this run's in {', '.join(differing)}; resume with "
            f"the saved config (only {' and '.join(sorted(may_change))} may change) or train "
            "into a new run folder",
        )


def stop_report(command: str, out_dir: str | os.PathLike[str]) -> str:
    """The line ``handuq COMMAND`` prints when a stop signal ended its run after a step: the
    signal, the step, the checkpoint and the command that resumes it."""
    last = checkpoint_folder(out_dir) / LAST_CHECKPOINT
    step = read_checkpoint(last)["global_step"]
    resume = f"handuq {command} --out {shlex.quote(str(out_dir))} --resume"
    name = signals.signal_name(signals.received() or signal.SIGTERM)
    return f"handuq {command}: stopped by {name} at step {step}; saved {last}; resume: {resume}"


def build_trainer(
    config: RunConfig, out_dir: str | os.PathLike[str], callbacks: Sequence[pl.Callback] = ()
) -> pl.Trainer:
    """The Lightning Trainer of a run: loggers, checkpoints, devices, precision; ``callbacks``
    are added to the run's own."""
    trainer_config = config.trainer
    try:
        return _trainer(config, Path(out_dir), callbacks)
    except MisconfigurationException as error:  # devices this machine lacks, and the like
        raise InputError(
            None, f"Lightning cannot train with trainer.accelerator={trainer_config.accelerator}"
            f", devices={trainer_config.devices}, num_nodes={trainer_config.num_nodes}, "
            f"strategy={trainer_config.strategy} here: {error}",
        ) from None  # fmt: skip


def _trainer(config: RunConfig, out: Path, callbacks: Sequence[pl.Callback]) -> pl.Trainer:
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
            *callbacks,
        ],
        plugins=[AtomicCheckpointIO()],
    )


def start_uncertainty_decoder_from_pose_decoder(model: HandPoseModel, missing: list[str]) -> bool:
    """Copy the pose decoder's weights into the uncertainty decoder when the checkpoint the
    model was initialised from lacked it (``missing``: the keys it lacked, ``model.*``-less);
    returns whether it copied. The two decoders have one shape."""
    decoder = model.uncertainty_head.transformer
    if decoder is None:
        return False
    keys = {f"uncertainty_head.transformer.{name}" for name in decoder.state_dict()}
    if not keys <= set(missing):
        return False
    decoder.load_state_dict(model.mano_head.transformer.state_dict())
    return True


def initial_model(config: RunConfig, load_init_checkpoint: bool = True) -> HandPoseModel:
    """The model a fresh run of ``config`` starts from: the global RNG seeded with
    ``trainer.seed``, the model built, ``model.init_checkpoint`` loaded (unless
    ``load_init_checkpoint`` is false) and ``model.uncertainty_init`` applied, the backbone
    frozen as asked. Deterministic, so ``initial_model(config)`` replays a run's
    initialisation exactly (e.g. the paper's ``W`` before training)."""
    pl.seed_everything(config.trainer.seed, workers=True, verbose=False)
    model = build_model(
        config.model.preset,
        head=config.model.head,
        hand_layer=config.model.mano,
    )
    if config.model.init_checkpoint and load_init_checkpoint:
        missing = init_from_checkpoint(model, config.model.init_checkpoint)
        if config.model.uncertainty_init == "pose_decoder":
            start_uncertainty_decoder_from_pose_decoder(model, missing)
    if config.model.freeze_backbone:
        model.backbone.requires_grad_(False)  # out of the optimiser; its weights stay as loaded
    return model


def train(
    config: RunConfig,
    out_dir: str | os.PathLike[str],
    resume: bool = False,
    datamodule: HandDataModule | None = None,
    callbacks: Sequence[pl.Callback] = (),
) -> Path:
    """Train as ``config`` says, in the run folder ``out_dir``; returns ``checkpoints/last.ckpt``.

    Args:
        config: the resolved run config (written to ``out_dir/config.yaml``).
        out_dir: the run folder; must not hold a run unless ``resume``.
        resume: continue from ``checkpoints/last.ckpt`` (weights, optimiser, step, sample order);
            ``config`` must equal the run's (``out_dir/config.yaml``, else the checkpoint's)
            but in :data:`RESUME_MAY_CHANGE`.
        datamodule: the data (default: :meth:`HandDataModule.from_config`).
        callbacks: extra Lightning callbacks (e.g. a :class:`~handuq.training.curve.LearningCurve`).

    Raises:
        InputError: a fresh run into a folder that holds one, a resume without a checkpoint
            or with another config.
        NonFiniteLossError: the loss became NaN or infinite (the last checkpoint is kept).
        NonFiniteWeightsError: an update made a weight NaN or infinite (no checkpoint holds it).
        SIGTERMException: a stop signal (:mod:`handuq.signals`: SIGINT, SIGTERM or SIGHUP;
            :func:`handuq.signals.received` names it) stopped the run after a step;
            ``last.ckpt`` holds that step.
    """
    out = Path(out_dir)
    last = checkpoint_folder(out) / LAST_CHECKPOINT
    start = resume_checkpoint(out) if resume else None
    if start is not None:
        check_resumable(start)
    if resume:
        check_resumed_config(config, out, start)
    elif checkpoint_folder(out).is_dir() and any(checkpoint_folder(out).iterdir()):
        raise InputError(out, "already holds a run; pass --resume to continue it")
    check_writable_folder(out)
    check_output_path(out / CONFIG_FILE)  # a file or nothing, before Lightning starts
    model = initial_model(config, load_init_checkpoint=not resume)
    module = HandPoseLightning(model, config)
    if datamodule is None:
        datamodule = HandDataModule.from_config(config, crop_size=model.crop_size)
    with _quiet_lightning():
        trainer = build_trainer(config, out, callbacks)
        try:  # after every check, so that a refused run leaves no folder behind
            checkpoint_folder(out).mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise InputError(out, f"cannot create the run folder ({error.strerror})") from None
        if trainer.is_global_zero:
            save_config(config, out / CONFIG_FILE)
        with signals.deferred():  # a stop signal ends the loop after the current step
            trainer.fit(module, datamodule=datamodule, ckpt_path=start)
    trainer.save_checkpoint(last, weights_only=False)
    return last


# Lightning's (and PIL's) warnings about what handuq does on purpose
_LIGHTNING_NOISE = (
    # PIL's DecompressionBombWarning, 2 lines: a large training photo is read like any other
    # (PIL itself refuses one over twice its limit); forked loader workers inherit the filter
    r".*Image size \(\d+ pixels\) exceeds limit",
    ".*resuming from a checkpoint that ended",  # the sampler resumes from the global step
    ".*smaller than the logging interval",  # handuq logs every log_every_steps steps itself
    ".*Total length of .* across ranks is zero",  # data.val = [], no validation
    r".*isinstance\(treespec, LeafSpec\)",  # Lightning's own code under a newer torch
)


# Lightning's information lines: the devices it found, tips, why it stopped; the signal
# connector's "[rank: 0] Received SIGTERM: 15" before handuq's own stop line
_LIGHTNING_LOGGERS = (
    "lightning.pytorch.utilities.rank_zero",
    "lightning.pytorch.trainer.connectors.signal_connector",
)


@contextlib.contextmanager
def _quiet_lightning() -> Iterator[None]:
    """Keep the information lines of :data:`_LIGHTNING_LOGGERS` and the warnings of
    :data:`_LIGHTNING_NOISE` off stderr, so that an error is the one line it should be;
    Lightning's other warnings are shown after a run that succeeds
    (:func:`handuq.errors.held_warnings`)."""
    with quiet_loggers(_LIGHTNING_LOGGERS, logging.WARNING), warnings.catch_warnings():
        for message in _LIGHTNING_NOISE:
            warnings.filterwarnings("ignore", message=message)
        yield
