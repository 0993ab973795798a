"""Pre-training on rendered hands with a learning curve, and export of the result.

:func:`pretrain` is :func:`handuq.training.run.train` plus a
:class:`~handuq.training.curve.LearningCurve` whose constants are fitted on the first
:data:`BASELINE_HANDS` training hands of the run's rendered set (their labels only: no pixel
is rendered for them) and scored on its validation hands.

:func:`export_pretrained` writes a run's checkpoint as a weights-only handuq checkpoint with
its manifest (what ``handuq.weights`` ships), measuring :func:`heldout_metrics` on hands
drawn with :data:`HELDOUT_SEED`, a seed no training or validation set of the run uses.

A run that starts from ``model.init_checkpoint`` records, when it starts, what it starts
from in ``RUN/lineage.json`` (:func:`init_lineage`: the file's sha256 and, where a manifest
describes it, the stages that made it), so that the export lists every stage behind the
weights even when the starting file has been replaced since (as when a stage continues the
shipped weights and is exported over them). A manifest names that file by the project's names,
never by this machine's (:func:`portable_checkpoint_name`).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import torch

from handuq.data.rendered import RenderedHands
from handuq.errors import InputError
from handuq.evaluation.baselines import constant_pose_baselines
from handuq.training.config import RunConfig, config_to_dict, load_config
from handuq.training.curve import LearningCurve, checkpoint_hours, read_curve
from handuq.training.datamodule import build_dataset
from handuq.training.run import CONFIG_FILE, train

__all__ = [
    "BASELINE_HANDS",
    "HELDOUT_SEED",
    "LINEAGE_FILE",
    "export_pretrained",
    "heldout_metrics",
    "init_lineage",
    "portable_checkpoint_name",
    "pretrain",
    "rendered_baselines",
]

BASELINE_HANDS = 4096
HELDOUT_SEED = 20_261_217  # held-out hands of a manifest: a seed no run trains on
LINEAGE_FILE = "lineage.json"
STAGE_KEYS = (
    "command", "checkpoint", "init_checkpoint_sha256", "seed", "steps", "distinct_hands_seen",
    "wall_hours", "cpu_hours", "config",
)  # fmt: skip


def _rendered(config: RunConfig, group: str) -> RenderedHands:
    datasets = getattr(config.data, group)
    if len(datasets) != 1 or datasets[0].kind != "rendered":
        raise InputError(None, f"pre-training needs exactly one rendered dataset in data.{group}")
    # labels only: the crop size changes no joint
    return build_dataset(
        datasets[0], crop_size=datasets[0].image_px, train=False, seed=config.trainer.seed,
        mano=config.model.mano, default_hands=BASELINE_HANDS,
    )  # fmt: skip


def rendered_baselines(config: RunConfig) -> dict[str, float]:
    """The constants of the run's rendered data (mm): fitted on the training hands, scored on
    the validation hands."""
    train_joints = _rendered(config, "train").joints_m(BASELINE_HANDS)
    return constant_pose_baselines(train_joints, _rendered(config, "val").joints_m())


def pretrain(config: RunConfig, out_dir: str | os.PathLike[str], resume: bool = False) -> Path:
    """Train ``config`` into ``out_dir`` with the learning curve; returns ``last.ckpt``.

    A fresh run with ``model.init_checkpoint`` writes ``out_dir/lineage.json``
    (:func:`init_lineage`) when training starts."""
    callbacks: list[pl.Callback] = []
    if config.model.init_checkpoint and not resume:
        lineage = init_lineage(config.model.init_checkpoint)
        callbacks.append(_WriteOnFitStart(Path(out_dir) / LINEAGE_FILE, lineage))
    baselines = rendered_baselines(config)
    callbacks.append(LearningCurve(
        out_dir, baselines, config.data.batch_size,
        title=f"{config.model.preset}, scene {config.data.train[0].scene}, "
        f"batch {config.data.batch_size}, lr {config.optim.lr:g}",
    ))  # fmt: skip
    return train(config, Path(out_dir), resume=resume, callbacks=callbacks)


class _WriteOnFitStart(pl.Callback):
    """Writes ``obj`` as JSON to ``path`` when a fit starts, after the run's checks passed."""

    def __init__(self, path: Path, obj: Any) -> None:
        self.path, self.obj = path, obj

    def on_fit_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        from handuq.fileio import write_json

        if trainer.is_global_zero:
            write_json(self.path, self.obj, pretty=True)


def init_lineage(init_checkpoint: str | os.PathLike[str]) -> dict[str, Any]:
    """What a run starting from ``init_checkpoint`` (a path or a shipped name) starts from:
    ``{"init_checkpoint", "sha256", "stages"}``. ``stages`` are the stages of the manifest
    beside the file (``X.json`` for ``X.ckpt``; a shipped name's manifest) when its ``sha256``
    is the file's (a manifest without ``stages`` is one stage), else ``None``: a history
    handuq does not know."""
    from handuq.fileio import read_json, sha256_file
    from handuq.weights import resolve_checkpoint

    path = resolve_checkpoint(init_checkpoint)
    if not path.is_file():
        raise InputError(path, "no such checkpoint (model.init_checkpoint)")
    sha256 = sha256_file(path)
    stages = None
    manifest_path = path.with_suffix(".json")
    if manifest_path.is_file():
        try:
            described = read_json(manifest_path)
        except InputError:  # not a manifest: the history is unknown
            described = None
        if isinstance(described, dict) and described.get("sha256") == sha256:
            stages = described.get("stages") or [_stage(described, 1)]
    return {"init_checkpoint": str(init_checkpoint), "sha256": sha256, "stages": stages}


def portable_checkpoint_name(
    checkpoint: str | None, root: str | os.PathLike[str] | None = None
) -> str | None:
    """``checkpoint`` (a ``model.init_checkpoint``) as a manifest names it, by the project's
    names rather than this machine's: a shipped checkpoint by its name (also when given as its
    file), a relative path as it is, an absolute path inside ``root`` (default: the working
    directory, the repository root for its ``make`` targets) relative to it, any other by its
    file name (the manifest's ``init_checkpoint_sha256`` names the file exactly)."""
    from handuq.weights import SHIPPED_DIR, shipped_names

    if checkpoint is None or checkpoint in shipped_names():
        return checkpoint
    path = Path(checkpoint)
    if path.suffix == ".ckpt" and path.stem in shipped_names():
        if path.resolve() == (SHIPPED_DIR / path.name).resolve():
            return path.stem
    if not path.is_absolute():
        return checkpoint
    base = Path(os.path.abspath(Path.cwd() if root is None else root))
    try:
        return Path(os.path.abspath(path)).relative_to(base).as_posix()
    except ValueError:
        return path.name


def _stage(manifest: dict[str, Any], number: int) -> dict[str, Any]:
    return {"stage": number, **{k: manifest[k] for k in STAGE_KEYS if k in manifest}}


def heldout_metrics(
    model: torch.nn.Module,
    num_hands: int = 200,
    seed: int = HELDOUT_SEED,
    scene: str = "front",
    image_px: int = 128,
    batch_size: int = 50,
) -> dict[str, Any]:
    """PA-MPJPE and root-relative MPJPE (mm) of ``model`` on ``num_hands`` freshly rendered
    evaluation hands of ``seed`` and ``scene``, beside the constants (fitted on that seed's
    first :data:`BASELINE_HANDS` training hands) and the ratios to them."""
    from handuq.evaluation.pose import pose_metrics
    from handuq.inference.datasets import predict_dataset

    hands = RenderedHands(
        num_hands, seed=seed, split="evaluation", image_px=image_px, crop_size=model.crop_size,
        scene=scene,
    )  # fmt: skip
    predictions = predict_dataset(model, hands, batch_size=batch_size)
    pose = pose_metrics(predictions.gt_joints_m, predictions.joints_m)["metrics"]
    train_joints = RenderedHands(BASELINE_HANDS, seed=seed, scene=scene).joints_m()
    baselines = constant_pose_baselines(train_joints, predictions.gt_joints_m)
    pa, rr = float(pose["pa_mpjpe_mm"]), float(pose["mpjpe_mm"])
    return {
        "hands": num_hands, "seed": seed, "split": "evaluation", "scene": scene,
        "image_px": image_px, "pa_mpjpe_mm": round(pa, 3), "mpjpe_mm": round(rr, 3),
        **{k: round(v, 3) for k, v in baselines.items()},
        "pa_ratio": round(pa / baselines["procrustes_mean_pa_mpjpe_mm"], 4),
        "mpjpe_ratio": round(rr / baselines["mean_pose_mpjpe_mm"], 4),
    }  # fmt: skip


def export_pretrained(
    checkpoint: str | os.PathLike[str],
    out: str | os.PathLike[str],
    heldout_hands: int = 200,
) -> dict[str, Any]:
    """Write ``out`` (weights only) and ``out`` with ``.json`` (its manifest) from a run's
    ``checkpoint``; returns the manifest. The run folder is the checkpoint's grandparent
    (``RUN/checkpoints/x.ckpt``): its ``config.yaml``, ``curve.csv`` and ``lineage.json``
    fill the manifest.

    The manifest's ``command`` reproduces the weights: the run's resolved ``config`` (also in
    the manifest) with its ``trainer.max_steps`` (the length of its schedule), whose
    ``checkpoint`` of step ``steps`` they are; interruptions and resumes do not change them
    (the sample order, augmentation and every random draw are functions of seed and step).
    ``stages`` lists every run behind the weights, this one last, each with its command,
    config, seed, steps and hours; a stage's ``model.init_checkpoint`` is the file of sha256
    ``init_checkpoint_sha256``, the export of the stage before it. ``total_steps`` and
    ``total_cpu_hours`` sum them."""
    from handuq.fileio import read_json, sha256_file, write_json
    from handuq.models import load_model, save_model_checkpoint
    from handuq.safe_load import read_checkpoint

    checkpoint, out = Path(checkpoint), Path(out)
    run_dir = checkpoint.parent.parent
    if not (run_dir / CONFIG_FILE).is_file():
        raise InputError(
            checkpoint, f"not in a run folder: no {run_dir / CONFIG_FILE} (give RUN/checkpoints/"
            "NAME.ckpt of a handuq pretrain run)",
        )  # fmt: skip
    config = load_config(run_dir / CONFIG_FILE, [])
    lineage = read_json(run_dir / LINEAGE_FILE) if (run_dir / LINEAGE_FILE).is_file() else None
    max_steps = config.trainer.max_steps  # the schedule's length, whatever step is exported
    state = read_checkpoint(checkpoint)
    if not isinstance(state, dict) or not isinstance(state.get("global_step"), int):
        raise InputError(checkpoint, "not a training checkpoint: it holds no global_step")
    step = state["global_step"]
    model = load_model(checkpoint).eval()
    recorded = config_to_dict(config)  # what the weights came from, by the project's names
    recorded["model"]["init_checkpoint"] = portable_checkpoint_name(config.model.init_checkpoint)
    save_model_checkpoint(model, out, config=recorded)
    rows = [r for r in read_curve(run_dir / "curve.csv") if r["step"] <= step]
    hours = checkpoint_hours(state, rows)
    train_data = config.data.train[0]
    with torch.no_grad():
        heldout = heldout_metrics(model, heldout_hands, scene=train_data.scene,
                                  image_px=train_data.image_px)  # fmt: skip
        freihand = heldout_metrics(model, heldout_hands, scene="freihand",
                                   image_px=train_data.image_px)  # fmt: skip
    manifest = {
        "name": out.stem,
        "file": out.name,
        "sha256": sha256_file(out),
        "bytes": out.stat().st_size,
        "command": f"handuq pretrain --config CONFIG --out RUN --max-steps {max_steps}",
        "checkpoint": f"RUN/checkpoints/{checkpoint.name}",
        **({"init_checkpoint_sha256": lineage["sha256"]} if lineage else {}),
        "config": recorded,
        "model": {"preset": config.model.preset, "head": config.model.head},
        "seed": config.trainer.seed,
        "steps": step,
        "batch_size": config.data.batch_size,
        "distinct_hands_seen": step * config.data.batch_size,
        "training_data": {"kind": train_data.kind, "scene": train_data.scene,
                          "image_px": train_data.image_px, "split": train_data.split},
        "wall_hours": hours,
        "cpu_hours": None if hours is None else round(hours * (os.cpu_count() or 1), 3),
        "heldout": heldout,
        "heldout_freihand_views": freihand,
        "curve": rows[-1] if rows else None,
    }  # fmt: skip
    stages = list(lineage["stages"] or []) if lineage else []
    manifest["stages"] = [*stages, _stage(manifest, len(stages) + 1)]
    manifest["total_steps"] = sum(int(stage["steps"]) for stage in manifest["stages"])
    hours = [stage.get("cpu_hours") for stage in manifest["stages"]]
    manifest["total_cpu_hours"] = None if None in hours else round(sum(hours), 3)
    write_json(out.with_suffix(".json"), manifest, pretty=True)
    return manifest
