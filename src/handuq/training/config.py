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
import os
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from handuq.errors import InputError
from handuq.fileio import atomic_open

__all__ = [
    "DATASET_KINDS",
    "PRESETS",
    "DataConfig",
    "DatasetConfig",
    "LossConfig",
    "ModelConfig",
    "OptimConfig",
    "RunConfig",
    "TrainerConfig",
    "apply_overrides",
    "config_from_dict",
    "config_to_dict",
    "load_config",
    "preset_config",
    "save_config",
]

DATASET_KINDS = ("freihand", "ho3d", "synthetic")


@dataclass
class ModelConfig:
    """Which model to build (:func:`handuq.models.build_model`) and where its weights start."""

    preset: str = "tiny"
    head: str = "ours"
    num_samples: int = 25
    mano: str | None = None  # MANO .pkl/.npz; None: the procedural hand
    init_checkpoint: str | None = None  # a handuq checkpoint (e.g. imported HaMeR weights)


@dataclass
class DatasetConfig:
    """One dataset of a training or validation mix; ``weight`` is its share of the mix.

    ``synthetic`` is the FreiHAND loader on a folder written by ``handuq synth``.
    """

    kind: str = "synthetic"
    root: str = ""
    split: str = "training"  # FreiHAND/synthetic: training|evaluation; HO3D: train|evaluation
    weight: float = 1.0
    subset: int | None = None  # the first n annotations only


@dataclass
class DataConfig:
    """Datasets and loading. ``batch_size`` is the global batch (over all devices and nodes)."""

    train: list[DatasetConfig] = field(default_factory=lambda: [DatasetConfig()])
    val: list[DatasetConfig] = field(default_factory=list)
    batch_size: int = 8
    val_batch_size: int = 16
    num_workers: int = 0
    max_val_samples: int | None = None
    augment: bool = True  # HaMeR's augmentation of the training crops


@dataclass
class OptimConfig:
    """AdamW over every trainable parameter; ``grad_clip`` 0 disables clipping."""

    lr: float = 1e-4
    weight_decay: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.999)
    grad_clip: float = 0.0


@dataclass
class LossConfig:
    """HaMeR's deterministic loss weights (summed over the batch) and the uncertainty terms.

    ``adversarial`` > 0 adds HaMeR's pose discriminator (off by default).
    """

    keypoints_3d: float = 0.05
    keypoints_2d: float = 0.01
    global_orient: float = 0.001
    hand_pose: float = 0.001
    betas: float = 0.0005
    adversarial: float = 0.0
    lambda_nll: float = 5e-4
    lambda_mse: float = 5e-4
    mse: str = "mc"
    nll: str = "paper"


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


def _tiny() -> RunConfig:
    """A few minutes on a laptop CPU: the tiny model on a synthetic set (tests, smoke runs)."""
    return RunConfig(
        preset="tiny",
        model=ModelConfig(preset="tiny", num_samples=8),
        data=DataConfig(batch_size=8, val_batch_size=16),
        optim=OptimConfig(lr=1e-3, weight_decay=1e-4),
        trainer=TrainerConfig(max_steps=200, val_every_steps=100, checkpoint_every_steps=100),
    )


def _small() -> RunConfig:
    """The CPU demo: the small model, a longer schedule."""
    return RunConfig(
        preset="small",
        model=ModelConfig(preset="small", num_samples=25),
        data=DataConfig(batch_size=16, val_batch_size=32),
        optim=OptimConfig(lr=3e-4, weight_decay=1e-4),
        trainer=TrainerConfig(max_steps=2000, val_every_steps=500, checkpoint_every_steps=500),
    )


def _paper() -> RunConfig:
    """The paper's recipe (Sec. 4.1): fine-tune HaMeR for 550k steps with AdamW.

    lr 1e-6, weight decay 1e-4, betas (0.9, 0.999), batch 64, N = 25,
    lambda_NLL = lambda_MSE = 5e-4, HaMeR's other settings; ``model.init_checkpoint`` (HaMeR
    weights imported with ``handuq import-checkpoint``) and the dataset roots must be set.
    """
    return RunConfig(
        preset="paper",
        model=ModelConfig(preset="hamer", head="ours", num_samples=25),
        data=DataConfig(
            train=[DatasetConfig(kind="freihand", root="", split="training")],
            val=[DatasetConfig(kind="freihand", root="", split="evaluation")],
            batch_size=64,
            val_batch_size=64,
            num_workers=8,
        ),
        optim=OptimConfig(lr=1e-6, weight_decay=1e-4, betas=(0.9, 0.999)),
        loss=LossConfig(lambda_nll=5e-4, lambda_mse=5e-4),
        trainer=TrainerConfig(
            max_steps=550_000,
            val_every_steps=10_000,
            checkpoint_every_steps=10_000,
            log_every_steps=100,
        ),
    )


PRESETS: dict[str, typing.Callable[[], RunConfig]] = {
    "tiny": _tiny,
    "small": _small,
    "paper": _paper,
}


def preset_config(name: str) -> RunConfig:
    """A fresh copy of preset ``name``; raises ``ValueError`` listing the valid names."""
    if name not in PRESETS:
        raise ValueError(f"unknown training preset {name!r}; valid: {', '.join(PRESETS)}")
    return PRESETS[name]()


def config_to_dict(config: RunConfig) -> dict[str, Any]:
    """Plain YAML/JSON-ready dict (tuples become lists)."""

    def plain(value: Any) -> Any:
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        if isinstance(value, list | tuple):
            return [plain(v) for v in value]
        return value

    return plain(dataclasses.asdict(config))


def _coerce(hint: Any, value: Any, where: str, source: str | None) -> Any:
    """Convert ``value`` to the type ``hint``; raise InputError naming the key ``where``."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(hint)
        if value is None or (isinstance(value, str) and value.lower() in ("none", "null")):
            if type(None) in options:
                return None
        problems = []
        for option in options:
            if option is type(None):
                continue
            try:
                return _coerce(option, value, where, source)
            except InputError as error:
                problems.append(error.problem)
        raise InputError(source, "; ".join(problems))
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise InputError(source, f"{where}: expected a mapping, got {value!r}")
        return _dataclass_from_dict(hint, value, where, source)
    if origin is list:
        (item,) = typing.get_args(hint)
        if not isinstance(value, list | tuple):
            raise InputError(source, f"{where}: expected a list, got {value!r}")
        return [_coerce(item, v, f"{where}.{i}", source) for i, v in enumerate(value)]
    if origin is tuple:
        items = typing.get_args(hint)
        if isinstance(value, str):
            value = yaml.safe_load(value)
        if not isinstance(value, list | tuple) or len(value) != len(items):
            raise InputError(source, f"{where}: expected {len(items)} values, got {value!r}")
        pairs = enumerate(zip(items, value, strict=True))
        return tuple(_coerce(t, v, f"{where}.{i}", source) for i, (t, v) in pairs)
    if hint is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("true", "1", "yes")
        raise InputError(source, f"{where}: expected true or false, got {value!r}")
    if hint in (int, float):
        if isinstance(value, bool):
            raise InputError(source, f"{where}: expected a number, got {value!r}")
        try:
            number = hint(value) if hint is float else int(str(value), 10)
        except (TypeError, ValueError):
            raise InputError(source, f"{where}: expected {hint.__name__}, got {value!r}") from None
        return number
    if hint is str:
        if not isinstance(value, str | int | float) or isinstance(value, bool):
            raise InputError(source, f"{where}: expected a string, got {value!r}")
        return str(value)
    raise TypeError(f"unsupported config type {hint!r} at {where}")


def _dataclass_from_dict(cls: type, values: dict[str, Any], where: str, source: str | None) -> Any:
    hints = typing.get_type_hints(cls)
    unknown = sorted(set(values) - set(hints))
    if unknown:
        prefix = f"{where}." if where else ""
        raise InputError(
            source,
            f"unknown config key {prefix}{unknown[0]}; valid keys: {', '.join(hints)}",
        )
    kwargs = {
        name: _coerce(hints[name], value, f"{where}.{name}" if where else name, source)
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


def config_from_dict(values: dict[str, Any], source: str | None = None) -> RunConfig:
    """Resolve a (partial) config dict: its ``preset`` (default ``tiny``) updated by the rest.

    Unknown keys and values of the wrong type raise :class:`InputError` naming the key.
    """
    if not isinstance(values, dict):
        raise InputError(source, f"a run config must be a mapping, got {type(values).__name__}")
    name = values.get("preset", "tiny")
    if name not in PRESETS:
        raise InputError(source, f"unknown preset {name!r}; valid: {', '.join(PRESETS)}")
    resolved = _merge(config_to_dict(preset_config(name)), values)
    config = _dataclass_from_dict(RunConfig, resolved, "", source)
    _validate(config, source)
    return config


def _validate(config: RunConfig, source: str | None) -> None:
    for group in ("train", "val"):
        for i, dataset in enumerate(getattr(config.data, group)):
            if dataset.kind not in DATASET_KINDS:
                raise InputError(
                    source,
                    f"data.{group}.{i}.kind: unknown dataset kind {dataset.kind!r}; "
                    f"valid: {', '.join(DATASET_KINDS)}",
                )
            if dataset.weight <= 0:
                raise InputError(source, f"data.{group}.{i}.weight must be > 0")
    if not config.data.train:
        raise InputError(source, "data.train: at least one training dataset is required")
    positive = {
        "data.batch_size": config.data.batch_size,
        "data.val_batch_size": config.data.val_batch_size,
        "trainer.max_steps": config.trainer.max_steps,
        "trainer.val_every_steps": config.trainer.val_every_steps,
        "trainer.checkpoint_every_steps": config.trainer.checkpoint_every_steps,
        "trainer.log_every_steps": config.trainer.log_every_steps,
        "trainer.devices": config.trainer.devices,
        "trainer.num_nodes": config.trainer.num_nodes,
        "model.num_samples": config.model.num_samples,
    }
    for key, value in positive.items():
        if value <= 0:
            raise InputError(source, f"{key} must be > 0, got {value}")
    world = config.trainer.devices * config.trainer.num_nodes
    if config.data.batch_size % world:
        raise InputError(
            source,
            f"data.batch_size ({config.data.batch_size}) is the global batch and must be "
            f"divisible by devices x num_nodes ({world})",
        )


def _parse_override(text: str) -> tuple[list[str], Any]:
    if "=" not in text:
        raise InputError(None, f"override {text!r} is not of the form key=value")
    key, raw = text.split("=", 1)
    parts = key.strip().split(".")
    if not all(parts):
        raise InputError(None, f"override {text!r}: empty key")
    value = yaml.safe_load(raw) if raw.strip() else ""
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
                    raise InputError(None, f"override {text!r}: no list item {part!r}")
                key = int(part)
                if key == len(node):
                    node.append(dataclasses.asdict(DatasetConfig()))
            elif isinstance(node, dict) and part in node:
                key = part
            else:
                valid = ", ".join(node) if isinstance(node, dict) else "none"
                raise InputError(None, f"override {text!r}: unknown key {part!r}; valid: {valid}")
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
    an unknown key or a value of the wrong type.
    """
    values: dict[str, Any] = {}
    source = None if path is None else str(path)
    if path is not None:
        try:
            text = Path(path).read_text()
        except OSError as error:
            raise InputError(path, f"cannot read the run config: {error.strerror}") from None
        try:
            values = yaml.safe_load(text) or {}
        except yaml.YAMLError as error:
            raise InputError(path, f"not valid YAML: {error}") from None
        if not isinstance(values, dict):
            raise InputError(path, "a run config must be a YAML mapping")
    overrides = list(overrides or [])
    for text in [o for o in overrides if o.split("=", 1)[0].strip() == "preset"]:
        values["preset"] = _parse_override(text)[1]
        overrides.remove(text)
    if preset is not None:
        values["preset"] = preset
    name = values.get("preset", "tiny")
    if name not in PRESETS:
        raise InputError(source, f"unknown preset {name!r}; valid: {', '.join(PRESETS)}")
    full = _merge(config_to_dict(preset_config(name)), values)
    return config_from_dict(apply_overrides(full, overrides), source)


def save_config(config: RunConfig, path: str | os.PathLike[str]) -> None:
    """Write the resolved config as YAML, atomically."""
    with atomic_open(path, "w") as handle:
        yaml.safe_dump(config_to_dict(config), handle, sort_keys=False)
