"""The run configuration: typed dataclasses, one YAML file per run, dotted command-line overrides.

A run is described by one :class:`RunConfig`. It starts from a named preset (``tiny``, ``small``
or ``paper``), is updated from a YAML file (any subset of the keys; ``preset: NAME`` at the top
picks the base) and then from overrides such as ``optim.lr=1e-5`` or ``data.train.0.root=PATH``.
The resolved config is written to the run folder (``config.yaml``) and into every checkpoint.

Example YAML::

    preset: paper
    model: {init_checkpoint: hamer_imported.ckpt}
    data:
      train: [{kind: freihand, root: /data/FreiHAND_pub_v2}]
      val: [{kind: freihand, root: /data/FreiHAND_pub_v2, split: evaluation}]
"""

from __future__ import annotations

import copy
import dataclasses
import math
import os
import reprlib
import types
import typing
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import yaml

from handuq.data.hamer_filters import HamerFilters, check_filters
from handuq.errors import InputError
from handuq.fileio import atomic_open, parse_yaml, read_yaml
from handuq.registry import lookup
from handuq.topology import NUM_JOINTS
from handuq.uncertainty.head_kinds import head_kinds, recommended_head, release_heads
from handuq.uncertainty.loss_settings import LAMBDA_MSE, LAMBDA_NLL, NLL_FORMS, NUM_SAMPLES

__all__ = [
    "ACCELERATORS",
    "DATASET_KINDS",
    "MAX_NUM_SAMPLES",
    "PRECISIONS",
    "TRAINING_PRESETS",
    "DataConfig",
    "DatasetConfig",
    "LossConfig",
    "ModelConfig",
    "OptimConfig",
    "RunConfig",
    "TrainerConfig",
    "apply_overrides",
    "check_seed",
    "config_from_dict",
    "config_to_dict",
    "from_format_1",
    "load_config",
    "preset_config",
    "save_config",
]

# a bad value as its message shows it: a few items and characters, however large the value
_SHOWN = reprlib.Repr()
_SHOWN.maxlevel, _SHOWN.maxlist, _SHOWN.maxdict, _SHOWN.maxstring, _SHOWN.maxother = 3, 6, 6, 80, 80
_shown = _SHOWN.repr

# Monte Carlo draws per hand: a step holds batch x N x 63 of them (the paper's N is 25)
MAX_NUM_SAMPLES = 10_000
DATASET_KINDS = ("freihand", "ho3d", "synthetic", "rendered", "features", "hamer_tar")
LR_SCHEDULES = ("constant", "cosine")
UNCERTAINTY_INITS = ("fresh", "pose_decoder")
UNCERTAINTY_TARGETS = ("centroid", "none")
# dataset kinds whose loaders give 3-D joints in the camera frame (hamer_tar: as HaMeR stored them)
CAMERA_FRAME_KINDS = ("freihand", "ho3d", "synthetic", "rendered", "features")
DISCRIMINATOR_NORMS = ("real", "batch")
# Lightning's precisions (and its aliases 32, 16, bf16, 64); auto: bf16-mixed on GPUs
PRECISIONS = (
    "auto", "32-true", "bf16-mixed", "16-mixed", "bf16-true", "16-true", "64-true",
    "32", "16", "bf16", "64",
)  # fmt: skip
ACCELERATORS = ("auto", "cpu", "gpu", "cuda", "mps")
SEED_LIMIT = 2**32  # NumPy's and Lightning's seeds are unsigned 32-bit
COUNT_LIMIT = 2**31  # counts (batch sizes, steps, workers) are below torch's 32-bit index range


CONFIG_FILE = "config.yaml"  # a run folder's resolved config
# trainer.strategy values accepted without importing Lightning (its registry has each of them)
COMMON_STRATEGIES = ("auto", "ddp", "ddp_spawn", "ddp_fork", "ddp_notebook", "fsdp", "deepspeed",
                     "single_device")  # fmt: skip


@dataclass
class ModelConfig:
    """Which model to build (:func:`handuq.models.build_model`) and where its weights start."""

    preset: str = "tiny"
    head: str = field(default_factory=recommended_head)  # the paper preset: "ours"
    mano: str | None = None  # MANO .pkl/.npz; None: the procedural hand
    init_checkpoint: str | None = None  # a handuq checkpoint or a shipped name (handuq.weights)
    freeze_backbone: bool = False  # train the decoders and heads only
    # where an uncertainty decoder that init_checkpoint lacks starts: "fresh" (the paper's
    # release) or "pose_decoder" (a copy of the pose decoder's weights)
    uncertainty_init: str = "fresh"


@dataclass
class DatasetConfig:
    """One dataset of a training or validation mix; ``weight`` is its share of the mix.

    ``synthetic`` is the FreiHAND loader on a folder written by ``handuq synth``;
    ``features`` a file of a frozen backbone's features (:mod:`handuq.training.features`,
    ``root`` is the file; needs ``model.freeze_backbone``);
    ``rendered`` draws ``hands`` synthetic hands of ``split`` in the loader workers
    (:class:`handuq.data.rendered.RenderedHands`, seeded by ``trainer.seed``, ``image_px``
    images of the named ``scene``); it needs no ``root``. ``hands: 0`` means one distinct
    hand per training sample of the run (``max_steps x batch_size``).
    ``hamer_tar`` reads one of HaMeR's training sets in place, one item per hand
    (:class:`handuq.data.hamer_tars.HamerTarDataset`): ``root`` is a shard pattern as HaMeR
    writes it (``dataset_tars/freihand-train/{000000..000130}.tar``), a folder of ``.tar``
    shards or one shard, filtered by ``data.hamer_filters``.
    """

    kind: str = "synthetic"
    root: str = ""
    split: str = "training"  # FreiHAND/synthetic/rendered: training|evaluation; HO3D: train|...
    weight: float = 1.0
    subset: int | None = None  # the first n annotations only
    hands: int = 0  # rendered: how many distinct hands
    image_px: int = 128  # rendered: image side
    scene: str = "freihand"  # rendered: a name of handuq.data.scenes.SCENES


@dataclass
class DataConfig:
    """Datasets and loading. ``batch_size`` is the global batch (over all devices and nodes).

    ``root_dir``: when set, relative dataset roots and the ``mocap`` path are read below it
    (HaMeR's ``hamer_training_data`` folder for the ``paper`` preset). ``mocap``: HaMeR's
    mocap ``.npz`` (``hand_pose (N, 48)``, ``betas (N, 10)``), the real hands of the pose
    discriminator (:class:`handuq.data.mocap.MocapPoses`); empty: none.
    """

    train: list[DatasetConfig] = field(default_factory=lambda: [DatasetConfig()])
    val: list[DatasetConfig] = field(default_factory=list)
    batch_size: int = 8
    val_batch_size: int = 16
    num_workers: int = 0
    max_val_samples: int | None = None
    augment: bool = True  # HaMeR's augmentation of the training crops
    root_dir: str = ""
    mocap: str = ""
    hamer_filters: HamerFilters = field(default_factory=HamerFilters)


@dataclass
class OptimConfig:
    """AdamW over every trainable parameter; ``grad_clip`` 0 disables clipping.

    ``schedule``: ``constant`` (``lr`` throughout) or ``cosine`` (``lr`` after a linear warm-up
    of ``warmup_steps``, then down to ``lr * min_lr_ratio`` at ``trainer.max_steps``); both are
    functions of the step alone, so a resumed run follows them exactly. The uncertainty head
    (its decoder, readout and ``W``) learns at ``lr * head_lr_scale``, under the same schedule.
    """

    lr: float = 1e-4
    weight_decay: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.999)
    grad_clip: float = 0.0
    schedule: str = "constant"
    warmup_steps: int = 0
    min_lr_ratio: float = 0.0
    head_lr_scale: float = 1.0


@dataclass
class LossConfig:
    """HaMeR's deterministic loss weights (summed over the batch) and the uncertainty terms.

    ``adversarial`` > 0 adds HaMeR's pose discriminator (off by default); its real hands are
    ``data.mocap`` where set, else the batch's own MANO targets, and ``discriminator_norm``
    divides the real part by the number of ``real`` hands or by the image ``batch`` (the
    release). ``num_samples`` is ``N``, the Monte Carlo draws per hand of the sample MSE
    (``mse: mc``). ``nll``: ``paper`` (the equations), ``exact`` or ``release`` (the release's
    code; :class:`handuq.uncertainty.losses.UncertaintyLoss`). ``uncertainty_target``: the
    3-D target of the NLL and the sample MSE, ``centroid`` (moved onto the prediction's
    centroid, :func:`handuq.training.module.uncertainty_target`) or ``none`` (as labelled, the
    release). ``uncertainty_pose_gradient: false`` stops the uncertainty terms' gradient into
    the pose: the pose then trains on the deterministic losses alone.
    """

    keypoints_3d: float = 0.05
    keypoints_2d: float = 0.01
    global_orient: float = 0.001
    hand_pose: float = 0.001
    betas: float = 0.0005
    adversarial: float = 0.0
    lambda_nll: float = LAMBDA_NLL
    lambda_mse: float = LAMBDA_MSE
    num_samples: int = NUM_SAMPLES
    mse: str = "mc"
    nll: str = "paper"
    uncertainty_target: str = "centroid"
    discriminator_norm: str = "real"
    uncertainty_pose_gradient: bool = True


@dataclass
class TrainerConfig:
    """Lightning Trainer settings; ``precision: auto`` is bf16-mixed on GPUs, 32-true on CPU."""

    max_steps: int = 200
    val_every_steps: int = 100
    checkpoint_every_steps: int = 100
    log_every_steps: int = 10
    accelerator: str = "auto"
    devices: int = 1
    num_nodes: int = 1
    strategy: str = "auto"
    precision: str = "auto"
    seed: int = 0
    deterministic: bool = False
    progress_bar: bool = True


@dataclass
class RunConfig:
    """Everything a training run needs; ``preset`` records the base it was resolved from."""

    preset: str = "tiny"
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)


def _cpu_preset(
    name: str, batch_size: int, lr: float, max_steps: int, every: int, loss: LossConfig
) -> RunConfig:
    """A CPU run of the model preset ``name`` on the default (synthetic) data: validation
    batches of twice ``batch_size``, AdamW at ``lr`` with weight decay 1e-4, ``max_steps``
    steps, validated and checkpointed every ``every`` steps."""
    return RunConfig(
        preset=name,
        model=ModelConfig(preset=name),
        data=DataConfig(batch_size=batch_size, val_batch_size=2 * batch_size),
        optim=OptimConfig(lr=lr, weight_decay=1e-4),
        loss=loss,
        trainer=TrainerConfig(
            max_steps=max_steps, val_every_steps=every, checkpoint_every_steps=every
        ),
    )


def _tiny() -> RunConfig:
    """A few minutes on a laptop CPU: the tiny model on a synthetic set (tests, smoke runs)."""
    return _cpu_preset("tiny", 8, lr=1e-3, max_steps=200, every=100, loss=LossConfig(num_samples=8))


def _small() -> RunConfig:
    """The CPU demo: the small model, a longer schedule."""
    return _cpu_preset("small", 16, lr=3e-4, max_steps=2000, every=500, loss=LossConfig())


def _paper() -> RunConfig:
    """The paper's recipe (Sec. 4.1): fine-tune HaMeR for 550k steps with AdamW.

    lr 1e-6, weight decay 1e-4, betas (0.9, 0.999), batch 64, N = 25,
    lambda_NLL = lambda_MSE = 5e-4, HaMeR's other settings; ``model.init_checkpoint`` (HaMeR
    weights imported with ``handuq import-checkpoint``) and the dataset roots must be set.
    """
    return RunConfig(
        preset="paper",
        model=ModelConfig(preset="hamer", head="ours"),
        data=DataConfig(  # HaMeR's mix_all, its shards as datasets_tar.yaml lists them
            train=[
                DatasetConfig(
                    kind="hamer_tar",
                    root=f"dataset_tars/{name}/{{000000..{last:06d}}}.tar",
                    weight=weight,
                )
                for name, last, weight in (
                    ("freihand-train", 130, 0.25),
                    ("interhand26m-train", 1056, 0.25),
                    ("mtc-train", 306, 0.1),
                    ("rhd-train", 41, 0.05),
                    ("cocow-train", 36, 0.1),
                    ("halpe-train", 22, 0.05),
                    ("mpiinzsl-train", 15, 0.05),
                    ("ho3d-train", 83, 0.05),
                    ("h2o3d-train", 60, 0.05),
                    ("dex-train", 406, 0.05),
                )
            ],
            val=[],
            mocap="freihand_mocap.npz",
            batch_size=64,
            val_batch_size=64,
            num_workers=8,
        ),
        optim=OptimConfig(lr=1e-6, weight_decay=1e-4, betas=(0.9, 0.999)),
        loss=LossConfig(
            lambda_nll=5e-4,
            lambda_mse=5e-4,
            adversarial=5e-4,
            nll="release",
            uncertainty_target="none",
            discriminator_norm="batch",
        ),
        trainer=TrainerConfig(
            max_steps=550_000,
            val_every_steps=10_000,
            checkpoint_every_steps=10_000,
            log_every_steps=100,
        ),
    )


PRETRAIN_HANDS = 2**21  # distinct rendered hands: 65,536 steps of 32 without a repeat


def _pretrain() -> RunConfig:
    """Pre-training of a CPU model on hands rendered on the fly (``handuq pretrain``).

    The deterministic ``tiny-cnn`` model, HaMeR's losses with the MANO rotation terms ten
    times HaMeR's weight (the rendered hands carry exact MANO parameters), AdamW at a constant
    lr, batch 32 of distinct hands of the ``front`` scene rendered by two loader workers and
    not augmented, validated on 500 held-out rendered hands every 1,000 steps, checkpointed
    every 500 steps. Why not augmented: ``benchmarks/pretrain_notes.md``.
    """
    return RunConfig(
        preset="pretrain",
        model=ModelConfig(preset="tiny-cnn", head="deterministic"),
        data=DataConfig(
            train=[DatasetConfig(kind="rendered", split="training", hands=PRETRAIN_HANDS,
                                 scene="front")],
            val=[DatasetConfig(kind="rendered", split="evaluation", hands=500, scene="front")],
            batch_size=32,
            val_batch_size=50,
            num_workers=2,
            augment=False,
        ),
        optim=OptimConfig(lr=5e-4, weight_decay=1e-4),
        loss=LossConfig(global_orient=0.01, hand_pose=0.01),
        trainer=TrainerConfig(
            max_steps=60_000, val_every_steps=1_000, checkpoint_every_steps=500,
            log_every_steps=50, progress_bar=False,
        ),
    )  # fmt: skip


TRAINING_PRESETS: dict[str, RunConfig] = {
    "tiny": _tiny(),
    "small": _small(),
    "paper": _paper(),
    "pretrain": _pretrain(),
}


def check_seed(flag: str, seed: int) -> None:
    """Refuse a command's ``flag`` seed outside train's range ``[0, SEED_LIMIT)``, in one line."""
    if not 0 <= seed < SEED_LIMIT:
        raise InputError(None, f"{flag} must be in [0, {SEED_LIMIT - 1}], got {seed}")


def preset_config(name: str) -> RunConfig:
    """A fresh copy of preset ``name``; raises ``ValueError`` listing the valid names."""
    return copy.deepcopy(lookup(TRAINING_PRESETS, name, "training preset"))


def config_to_dict(config: RunConfig) -> dict[str, Any]:
    """Plain YAML/JSON-ready dict (tuples become lists)."""

    def plain(value: Any) -> Any:
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        if isinstance(value, list | tuple):
            return [plain(v) for v in value]
        return value

    return plain(dataclasses.asdict(config))


class _BadValue(Exception):
    """A wrong config value: ``keys`` (dotted) are the values involved, ``problem`` says why.

    Raised while resolving a config and turned into an :class:`InputError` by
    :meth:`_Origin.error`, which names the file or the override the value came from.
    """

    def __init__(self, keys: Sequence[str], problem: str) -> None:
        super().__init__(problem)
        self.keys = tuple(keys)
        self.problem = problem


def _related(a: str, b: str) -> bool:
    """Whether dotted keys ``a`` and ``b`` are equal or one holds the other."""
    return a == b or a.startswith(b + ".") or b.startswith(a + ".")


@dataclass(frozen=True)
class _Origin:
    """Where a config's values came from: an optional file, then ``key=value`` overrides."""

    path: str | None = None
    overrides: tuple[str, ...] = ()

    def error(self, bad: _BadValue) -> InputError:
        """``bad`` naming the last override that set one of its keys (or a parent or child of
        one), else the file."""
        for text in reversed(self.overrides):
            key = text.split("=", 1)[0].strip()
            if any(_related(key, k) for k in bad.keys):
                return InputError(None, f"override {_shown(text)}: {bad.problem}")
        return InputError(self.path, bad.problem)


def _coerce(hint: Any, value: Any, where: str) -> Any:
    """Convert ``value`` to the type ``hint``; raise :class:`_BadValue` naming the key ``where``."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):  # ``X | None``, the config's only unions
        (option,) = (t for t in typing.get_args(hint) if t is not type(None))
        if value is None or (isinstance(value, str) and value.lower() in ("none", "null")):
            return None
        return _coerce(option, value, where)
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise _BadValue([where], f"{where}: expected a mapping, got {_shown(value)}")
        return _dataclass_from_dict(hint, value, where)
    if origin is list:
        (item,) = typing.get_args(hint)
        if not isinstance(value, list | tuple):
            raise _BadValue([where], f"{where}: expected a list, got {_shown(value)}")
        return [_coerce(item, v, f"{where}.{i}") for i, v in enumerate(value)]
    if origin is tuple:
        items = typing.get_args(hint)
        if isinstance(value, str):
            value = parse_yaml(value, where)
        if not isinstance(value, list | tuple) or len(value) != len(items):
            raise _BadValue([where], f"{where}: expected {len(items)} values, got {_shown(value)}")
        pairs = enumerate(zip(items, value, strict=True))
        return tuple(_coerce(t, v, f"{where}.{i}") for i, (t, v) in pairs)
    if hint is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("true", "1", "yes")
        raise _BadValue([where], f"{where}: expected true or false, got {_shown(value)}")
    if hint in (int, float):
        if isinstance(value, bool):
            raise _BadValue([where], f"{where}: expected a number, got {_shown(value)}")
        try:
            number = hint(value) if hint is float else int(str(value), 10)
        except (TypeError, ValueError):
            raise _BadValue(
                [where], f"{where}: expected {hint.__name__}, got {_shown(value)}"
            ) from None
        return number
    if hint is str:
        if not isinstance(value, str | int | float) or isinstance(value, bool):
            raise _BadValue([where], f"{where}: expected a string, got {_shown(value)}")
        return str(value)
    raise TypeError(f"unsupported config type {hint!r} at {where}")


def _dataclass_from_dict(cls: type, values: dict[str, Any], where: str) -> Any:
    hints = typing.get_type_hints(cls)
    unknown = sorted(set(values) - set(hints))
    if unknown:
        key = f"{where}.{unknown[0]}" if where else unknown[0]
        raise _BadValue([key], f"unknown config key {key}; valid keys: {', '.join(hints)}")
    kwargs = {
        name: _coerce(hints[name], value, f"{where}.{name}" if where else name)
        for name, value in values.items()
    }
    return cls(**kwargs)


def _merge(base: dict[str, Any], update: dict[str, Any]) -> dict[str, Any]:
    """Recursive dict update; lists are replaced as a whole."""
    merged = copy.deepcopy(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = _merge(merged[key], value)
        else:
            merged[key] = copy.deepcopy(value)
    return merged


def from_format_1(values: dict[str, Any]) -> dict[str, Any]:
    """A config dict of format 1 in today's layout: ``model.num_samples`` is ``loss.num_samples``.

    Format 1 is the layout of run configs (``config.yaml``, the ``config`` of checkpoints with
    ``format_version`` 1) that held ``N`` in the model section; a dict without that key is
    returned as it is.
    """
    model = values.get("model")
    if not isinstance(model, dict) or "num_samples" not in model:
        return values
    upgraded = copy.deepcopy(values)
    num_samples = upgraded["model"].pop("num_samples")
    loss = upgraded.setdefault("loss", {})
    if isinstance(loss, dict):
        loss.setdefault("num_samples", num_samples)
    return upgraded


def config_from_dict(values: dict[str, Any], source: str | None = None) -> RunConfig:
    """Resolve a (partial) config dict: its ``preset`` (default ``tiny``) updated by the rest.

    Format 1 dicts are read too (:func:`from_format_1`). Unknown keys, values of the wrong
    type and values out of range (:func:`_validate`) raise :class:`InputError` naming
    ``source`` and the key.
    """
    if not isinstance(values, dict):
        raise InputError(source, f"a run config must be a mapping, got {type(values).__name__}")
    values = from_format_1(values)
    return _resolve(_over_preset(values, source), _Origin(source))


def _over_preset(values: dict[str, Any], source: str | None) -> dict[str, Any]:
    """The full config dict of ``values``' preset (default ``tiny``) updated by ``values``.

    A complete config (every section: a run's ``config.yaml``) needs no preset beneath it, so
    its ``preset`` may be a label of its own (the demo's ``demo-quick``)."""
    name = values.get("preset", "tiny")
    sections = {f.name for f in dataclasses.fields(RunConfig)} - {"preset"}
    if sections <= values.keys() and name not in TRAINING_PRESETS:
        name = "tiny"
    try:
        preset = preset_config(name)
    except ValueError as error:
        raise InputError(source, str(error)) from None
    return _merge(config_to_dict(preset), values)


def _resolve(values: dict[str, Any], origin: _Origin) -> RunConfig:
    """The typed, validated config of a full config dict; errors name where the value came from."""
    try:
        config = _dataclass_from_dict(RunConfig, values, "")
        _validate(config)
    except _BadValue as bad:
        raise origin.error(bad) from None
    return config


def _datasets(config: RunConfig) -> list[tuple[str, DatasetConfig]]:
    """``(dotted key, dataset)`` of every training and validation dataset."""
    data = config.data
    return [(f"data.train.{i}", d) for i, d in enumerate(data.train)] + [
        (f"data.val.{i}", d) for i, d in enumerate(data.val)
    ]


def _choices(config: RunConfig) -> dict[str, tuple[str, str, Sequence[str]]]:
    """``key -> (what it names, value, valid values)`` for every key with a fixed set of values."""
    from handuq.data.scenes import SCENES
    from handuq.models.presets import MODEL_PRESETS

    strategies: Sequence[str] = COMMON_STRATEGIES
    if config.trainer.strategy not in strategies:  # the rest only Lightning knows, by importing it
        from lightning.pytorch.strategies import StrategyRegistry

        strategies = ("auto", *StrategyRegistry.available_strategies())
    choices = {
        "model.preset": ("model preset", config.model.preset, tuple(MODEL_PRESETS)),
        "model.head": ("head kind", config.model.head, head_kinds()),
        "loss.mse": ("MSE estimator", config.loss.mse, ("mc", "closed_form")),
        "loss.nll": ("NLL", config.loss.nll, NLL_FORMS),
        "loss.uncertainty_target": (
            "uncertainty target",
            config.loss.uncertainty_target,
            UNCERTAINTY_TARGETS,
        ),
        "loss.discriminator_norm": (
            "discriminator normalisation",
            config.loss.discriminator_norm,
            DISCRIMINATOR_NORMS,
        ),
        "trainer.precision": ("precision", config.trainer.precision, PRECISIONS),
        "trainer.accelerator": ("accelerator", config.trainer.accelerator, ACCELERATORS),
        "trainer.strategy": ("strategy", config.trainer.strategy, strategies),
        "optim.schedule": ("schedule", config.optim.schedule, LR_SCHEDULES),
        "model.uncertainty_init": (
            "uncertainty decoder start",
            config.model.uncertainty_init,
            UNCERTAINTY_INITS,
        ),
    }
    for where, dataset in _datasets(config):
        choices[f"{where}.kind"] = ("dataset kind", dataset.kind, DATASET_KINDS)
        if dataset.kind == "rendered":
            choices[f"{where}.scene"] = ("scene", dataset.scene, tuple(SCENES))
    return choices


def _ranges(config: RunConfig) -> list[tuple[str, Any, bool, str]]:
    """``(key, value, whether it is in range, the range)`` for every number with a range."""
    data, optim, trainer = config.data, config.optim, config.trainer
    positive = [
        ("data.batch_size", data.batch_size), ("data.val_batch_size", data.val_batch_size),
        ("trainer.max_steps", trainer.max_steps),
        ("trainer.val_every_steps", trainer.val_every_steps),
        ("trainer.checkpoint_every_steps", trainer.checkpoint_every_steps),
        ("trainer.log_every_steps", trainer.log_every_steps),
        ("trainer.devices", trainer.devices), ("trainer.num_nodes", trainer.num_nodes),
    ]  # fmt: skip
    optional = [("data.max_val_samples", data.max_val_samples)]
    finite_positive = [("optim.lr", optim.lr), ("optim.head_lr_scale", optim.head_lr_scale)]
    non_negative = [("data.num_workers", data.num_workers)]
    non_negative += [("optim.warmup_steps", optim.warmup_steps)]
    finite_non_negative = [
        ("optim.weight_decay", optim.weight_decay), ("optim.grad_clip", optim.grad_clip),
    ] + [
        (f"loss.{name}", getattr(config.loss, name))
        for name, hint in typing.get_type_hints(LossConfig).items() if hint is float
    ]  # fmt: skip
    filters = data.hamer_filters
    finite_non_negative += [
        (f"data.hamer_filters.{name}", getattr(filters, name))
        for name, hint in typing.get_type_hints(HamerFilters).items() if hint is float
    ]  # fmt: skip
    for where, dataset in _datasets(config):
        finite_positive.append((f"{where}.weight", dataset.weight))
        optional.append((f"{where}.subset", dataset.subset))
        if dataset.kind == "rendered":
            non_negative.append((f"{where}.hands", dataset.hands))
    top = COUNT_LIMIT - 1
    rules = [(k, v, 0 < v < COUNT_LIMIT, f"in [1, {top}]") for k, v in positive]
    rules += [
        (k, v, v is None or 0 < v < COUNT_LIMIT, f"in [1, {top}] or null") for k, v in optional
    ]
    rules += [(k, v, 0 <= v < COUNT_LIMIT, f"in [0, {top}]") for k, v in non_negative]
    rules += [(k, v, math.isfinite(v) and v > 0, "a finite number > 0") for k, v in finite_positive]
    rules += [
        (k, v, math.isfinite(v) and v >= 0, "a finite number >= 0") for k, v in finite_non_negative
    ]
    rules += [(f"optim.betas.{i}", b, 0 <= b < 1, "in [0, 1)") for i, b in enumerate(optim.betas)]
    rules += [
        ("optim.min_lr_ratio", optim.min_lr_ratio, 0 <= optim.min_lr_ratio <= 1, "in [0, 1]"),
        ("loss.num_samples", config.loss.num_samples,
         0 < config.loss.num_samples <= MAX_NUM_SAMPLES, f"in [1, {MAX_NUM_SAMPLES}]"),
        ("data.hamer_filters.filter_num_kp", filters.filter_num_kp,
         0 <= filters.filter_num_kp < NUM_JOINTS, f"in [0, {NUM_JOINTS - 1}]"),
        ("trainer.seed", trainer.seed, 0 <= trainer.seed < SEED_LIMIT,
         f"in [0, {SEED_LIMIT - 1}]"),
    ]  # fmt: skip
    for where, dataset in _datasets(config):
        if dataset.kind == "rendered":
            rules.append((f"{where}.image_px", dataset.image_px, dataset.image_px >= 32, ">= 32"))
    return rules


def _validate(config: RunConfig) -> None:
    """Raise :class:`_BadValue` for the first value of ``config`` that training would refuse
    (or silently mistrain with), before any of it starts."""
    for key, (what, value, valid) in _choices(config).items():
        if value not in valid:
            raise _BadValue([key], f"{key}: unknown {what} {value!r}; valid: {', '.join(valid)}")
    if not config.data.train:
        raise _BadValue(["data.train"], "data.train: at least one training dataset is required")
    try:  # the data layer's own refusal, named as a config key
        check_filters(config.data.hamer_filters)
    except ValueError as error:
        raise _BadValue(["data.hamer_filters"], f"data.hamer_filters.{error}") from None
    if config.loss.uncertainty_target == "none":
        for where, dataset in _datasets(config):
            if dataset.kind in CAMERA_FRAME_KINDS:
                raise _BadValue(
                    ["loss.uncertainty_target", f"{where}.kind"],
                    f"loss.uncertainty_target: none compares the prediction (MANO's frame) with "
                    f"the labels as they are, but {where} ({dataset.kind}) labels joints in the "
                    "camera frame: every residual would hold the camera translation; use "
                    "centroid",
                )
    if config.loss.nll == "release":
        if config.model.head not in release_heads():
            heads = ", ".join(release_heads())
            raise _BadValue(
                ["loss.nll", "model.head"],
                f"loss.nll: release needs a head of the paper's release ({heads}), "
                f"not {config.model.head!r}",
            )
    for key, value, ok, requirement in _ranges(config):
        if not ok:
            raise _BadValue([key], f"{key} must be {requirement}, got {value}")
    data, trainer = config.data, config.trainer
    world = trainer.devices * trainer.num_nodes
    if data.batch_size % world:
        raise _BadValue(
            ["data.batch_size", "trainer.devices", "trainer.num_nodes"],
            f"data.batch_size ({data.batch_size}) is the global batch and must be "
            f"divisible by devices x num_nodes ({world})",
        )


def _parse_override(text: str) -> tuple[list[str], Any]:
    if "=" not in text:
        raise InputError(None, f"override {_shown(text)} is not of the form key=value")
    key, raw = text.split("=", 1)
    parts = key.strip().split(".")
    if not all(parts):
        raise InputError(None, f"override {_shown(text)}: empty key")
    value = parse_yaml(raw, f"override {_shown(text)}") if raw.strip() else ""
    return parts, value


def apply_overrides(values: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply ``key.sub=value`` overrides to a full config dict (see :func:`config_to_dict`).

    List items are addressed by index (``data.train.0.root=PATH``; the next free index appends
    a default dataset). Values are parsed as YAML scalars and converted to the key's type when
    the config is resolved, so ``optim.lr=1e-5`` and ``optim.betas=[0.9,0.99]`` both work.
    """
    result = copy.deepcopy(values)
    for text in overrides:
        parts, value = _parse_override(text)
        node: Any = result
        for depth, part in enumerate(parts):
            key: str | int
            if isinstance(node, list):
                if not part.isdigit() or int(part) > len(node):
                    raise InputError(None, f"override {_shown(text)}: no list item {part!r}")
                key = int(part)
                if key == len(node):
                    node.append(dataclasses.asdict(DatasetConfig()))
            elif isinstance(node, dict) and part in node:
                key = part
            else:
                valid = ", ".join(node) if isinstance(node, dict) else "none"
                raise InputError(
                    None, f"override {_shown(text)}: unknown key {part!r}; valid: {valid}"
                )
            if depth == len(parts) - 1:
                node[key] = value
            else:
                node = node[key]
    return result


def load_config(
    path: str | os.PathLike[str] | None = None,
    overrides: list[str] | None = None,
    preset: str | None = None,
) -> RunConfig:
    """Resolve a run config: a preset, updated by an optional YAML file, then by overrides.

    The preset is ``preset`` if given, else an override ``preset=NAME``, else the file's
    ``preset`` key, else ``tiny``. Raises :class:`InputError` for a missing or malformed file,
    an unknown key, a value of the wrong type or out of range (e.g. ``model.head: banana``,
    ``optim.lr: nan``); it names the override that set the value, else the file.
    """
    values: dict[str, Any] = {}
    source = None if path is None else str(path)
    if path is not None:
        values = read_yaml(path)
        if values is None:
            values = {}
        if not isinstance(values, dict):
            raise InputError(path, "a run config must be a YAML mapping")
        values = from_format_1(values)
    overrides = list(overrides or [])
    for text in [o for o in overrides if o.split("=", 1)[0].strip() == "preset"]:
        values["preset"] = _parse_override(text)[1]
        overrides.remove(text)
    if preset is not None:
        values["preset"] = preset
    full = _over_preset(values, source)
    return _resolve(apply_overrides(full, overrides), _Origin(source, tuple(overrides)))


def save_config(config: RunConfig, path: str | os.PathLike[str]) -> None:
    """Write the resolved config as YAML, atomically."""
    with atomic_open(path, "w") as handle:
        yaml.safe_dump(config_to_dict(config), handle, sort_keys=False)
