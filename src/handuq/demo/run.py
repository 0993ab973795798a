"""The demo's stages. Every stage writes atomically and is skipped when its output exists.

Output folder ``OUT`` (default ``runs/demo``)::

    OUT/data/                       synthetic FreiHAND-layout data (training + evaluation)
    OUT/runs/<variant>/             Lightning run folders (logs, step checkpoints)
    OUT/checkpoints/<variant>.ckpt  each trained model (``pretrain`` is the deterministic start)
    OUT/eval/<variant>/metrics.json the evaluation toolkit's metrics (+ curves.npz, predictions.npz)
    OUT/report.md, OUT/figures/     the paper's tables and figures from this run
    OUT/summary.json                gates, baseline and the command that made it
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from handuq.data.dataset import HandDataset
from handuq.data.freihand import FreiHAND
from handuq.data.synth import generate_dataset
from handuq.demo.presets import VARIANTS, DemoPreset, Variant, get_demo_preset
from handuq.distributions import DEFAULT_NUM_SAMPLES
from handuq.errors import HandUQError
from handuq.evaluation.align import procrustes_align
from handuq.evaluation.evaluate import evaluate_method
from handuq.evaluation.pose import pose_metrics
from handuq.fileio import atomic_path, write_json_atomic
from handuq.inference import DatasetPredictions, predict_dataset
from handuq.models import load_model
from handuq.training.config import (
    DataConfig,
    DatasetConfig,
    LossConfig,
    ModelConfig,
    OptimConfig,
    RunConfig,
    TrainerConfig,
)
from handuq.training.run import train

__all__ = ["DemoResult", "GateResult", "QualityGateError", "run_demo", "variant_config"]

PRETRAIN = "pretrain"
RECALIBRATION_FRACTION = 0.5  # share of held-out hands that fit the covariance scale


class QualityGateError(HandUQError):
    """A quality gate of the demo failed (the report is still written)."""


@dataclass(frozen=True)
class GateResult:
    name: str
    value: float
    threshold: float
    passed: bool
    rule: str


@dataclass
class DemoResult:
    out: Path
    preset: DemoPreset
    metrics: dict[str, dict]
    baseline_pa_mpjpe_mm: float
    gates: list[GateResult]
    seconds: dict[str, float] = field(default_factory=dict)
    procrustes_baseline_pa_mpjpe_mm: float = math.nan


SETTINGS_FILE = "demo_settings.json"


def check_settings(out: Path, settings: dict) -> None:
    """Record the run's settings in ``OUT``; refuse to reuse stages made with other ones."""
    path = out / SETTINGS_FILE
    if path.is_file():
        previous = json.loads(path.read_text())
        if previous != settings:
            changed = sorted(k for k in settings if previous.get(k) != settings[k])
            raise HandUQError(
                f"{out}: holds a demo run with other settings ({', '.join(changed)}); "
                "choose another --out or remove it"
            )
        return
    write_json_atomic(path, settings)


def _data_complete(root: Path) -> bool:
    return all((root / f"{split}_xyz.json").is_file() for split in ("training", "evaluation"))


def ensure_data(
    root: Path, preset: DemoPreset, seed: int, mano: str | None, progress: bool
) -> Path:
    """Generate the synthetic data unless a complete copy is there (generation is atomic)."""
    if _data_complete(root):
        return root
    if root.exists():
        raise HandUQError(f"{root}: exists but is not a complete demo dataset; remove it")
    total = preset.n_train + preset.n_eval
    with tqdm(total=total, desc="synthetic data", unit="img", disable=not progress) as bar:
        generate_dataset(
            root, preset.n_train, preset.n_eval, seed=seed, size_px=preset.image_px,
            workers=preset.workers, mano=mano, progress=bar.update, scene=preset.scene,
        )  # fmt: skip
    return root


def variant_config(
    variant: Variant | None,
    preset: DemoPreset,
    data_root: Path,
    seed: int,
    mano: str | None,
    init_checkpoint: Path | None,
    progress: bool,
) -> RunConfig:
    """The run config of the pre-training (``variant=None``) or of one variant's fine-tune."""
    steps = preset.pretrain_steps if variant is None else preset.finetune_steps
    head = "deterministic" if variant is None else variant.head
    loss = LossConfig() if variant is None else LossConfig(nll=variant.nll, mse=variant.mse)
    return RunConfig(
        preset=f"demo-{preset.name}",
        model=ModelConfig(
            preset=preset.model_preset,
            head=head,
            num_samples=DEFAULT_NUM_SAMPLES if variant is None else variant.num_samples,
            mano=mano,
            init_checkpoint=None if init_checkpoint is None else str(init_checkpoint),
        ),
        data=DataConfig(
            train=[DatasetConfig(kind="synthetic", root=str(data_root), split="training")],
            val=[],
            batch_size=preset.batch_size,
            num_workers=preset.data_workers,
        ),
        optim=OptimConfig(lr=preset.pretrain_lr if variant is None else preset.finetune_lr),
        loss=loss,
        trainer=TrainerConfig(
            max_steps=steps,
            val_every_steps=steps,
            checkpoint_every_steps=max(steps // 4, 1),
            log_every_steps=max(min(steps // 10, 50), 1),
            seed=seed,
            progress_bar=progress,
        ),
    )


def train_stage(config: RunConfig, run_dir: Path, checkpoint: Path) -> Path:
    """Train into ``run_dir`` (resuming an interrupted run) and publish ``checkpoint``."""
    if checkpoint.is_file():
        return checkpoint
    resume = (run_dir / "checkpoints").is_dir() and any((run_dir / "checkpoints").glob("*.ckpt"))
    last = train(config, run_dir, resume=resume)
    with atomic_path(checkpoint) as tmp:
        shutil.copyfile(last, tmp)
    return checkpoint


def eval_dataset(data_root: Path, crop_size: int) -> HandDataset:
    return HandDataset(FreiHAND(data_root, split="evaluation"), crop_size=crop_size)


def _uncertainty_input(predictions: DatasetPredictions) -> np.ndarray | None:
    return predictions.cov_m2 if predictions.cov_m2 is not None else predictions.joint_cov_m2


def evaluate_stage(
    checkpoint: Path, data_root: Path, out_dir: Path, preset: DemoPreset, seed: int, progress: bool
) -> dict:
    """Predict the held-out split with ``checkpoint`` and write its metrics, curves, arrays."""
    metrics_path = out_dir / "metrics.json"
    if metrics_path.is_file():
        return json.loads(metrics_path.read_text())
    model = load_model(checkpoint)
    dataset = eval_dataset(data_root, model.crop_size)
    predictions = predict_dataset(
        model, dataset, batch_size=64, full_covariance=True, progress=progress,
        description=f"evaluate {out_dir.name}",
    )  # fmt: skip
    result = evaluate_method(
        predictions.gt_joints_m, predictions.gt_vertices_m, predictions.joints_m,
        predictions.vertices_m, _uncertainty_input(predictions), dataset="freihand",
        bootstrap=preset.bootstrap, seed=seed, recalibrate_fraction=RECALIBRATION_FRACTION,
    )  # fmt: skip
    arrays = {
        "joints_m": predictions.joints_m,
        "gt_joints_m": predictions.gt_joints_m,
        **{f"extra_{k}": v for k, v in predictions.extras.items()},
    }
    if predictions.joint_cov_m2 is not None:
        arrays["joint_cov_m2"] = predictions.joint_cov_m2
    out_dir.mkdir(parents=True, exist_ok=True)
    for name, payload in (("predictions.npz", arrays), ("curves.npz", result.curves)):
        with atomic_path(out_dir / name) as tmp:
            with open(tmp, "wb") as handle:
                np.savez(handle, **payload)
    write_json_atomic(metrics_path, result.metrics)
    return result.metrics


def constant_baselines_mm(data_root: Path) -> tuple[float, float]:
    """PA-MPJPE (mm) on the held-out split of two predictors that ignore the image: the mean
    training pose (root-relative, in the camera frame: the gate's reference) and the
    :func:`procrustes_mean_pose` of the training poses (what a model that reads nothing of the
    articulation can reach)."""
    train_joints = FreiHAND(data_root, split="training").joints_m
    eval_joints = FreiHAND(data_root, split="evaluation").joints_m
    mean_pose = (train_joints - train_joints[:, :1]).mean(axis=0)
    return (
        _constant_pa_mpjpe_mm(mean_pose, eval_joints),
        _constant_pa_mpjpe_mm(procrustes_mean_pose(train_joints), eval_joints),
    )


def procrustes_mean_pose(joints_m: np.ndarray, iterations: int = 10) -> np.ndarray:
    """Generalised Procrustes mean ``(J, 3)`` of poses ``(N, J, 3)``: every pose rotated,
    scaled and translated onto the current mean (no reflections), then averaged; repeated
    ``iterations`` times from the first pose. Unlike the plain mean, it does not blur the hand
    over its global orientations."""
    mean = joints_m[0] - joints_m[0].mean(axis=0)
    for _ in range(iterations):
        mean = procrustes_align(joints_m, mean, fix_reflection=True).mean(axis=0)
        mean = mean - mean.mean(axis=0)
    return mean


def _constant_pa_mpjpe_mm(pose_m: np.ndarray, eval_joints_m: np.ndarray) -> float:
    prediction = np.broadcast_to(pose_m, eval_joints_m.shape)
    return float(pose_metrics(prediction, eval_joints_m)["metrics"]["pa_mpjpe_mm"])


def _finite(value: object) -> bool:
    if isinstance(value, dict):
        return all(_finite(v) for v in value.values())
    if isinstance(value, list):
        return all(_finite(v) for v in value)
    if isinstance(value, float):
        return math.isfinite(value)
    return True


def check_gates(metrics: dict[str, dict], baseline_mm: float) -> list[GateResult]:
    """The demo's quality gates, computed from this run's numbers."""
    gates = []
    if "deterministic" in metrics:
        value = float(metrics["deterministic"]["pa_mpjpe_mm"])
        gates.append(
            GateResult(
                "deterministic PA-MPJPE (mm)", value, baseline_mm / 2, value <= baseline_mm / 2,
                f"<= half the mean-pose predictor's {baseline_mm:.2f} mm",
            )
        )  # fmt: skip
    if "diagonal" in metrics:
        value = float(metrics["diagonal"].get("pearson", float("nan")))
        gates.append(GateResult("diagonal Pearson's rho", value, 0.3, value >= 0.3, ">= 0.3"))
    for name, values in metrics.items():
        finite = _finite(values)
        gates.append(
            GateResult(f"{name}: finite metrics", float(finite), 1.0, finite, "all finite")
        )
    return gates


def run_demo(
    preset: str | DemoPreset = "quick",
    out: str | os.PathLike[str] = "runs/demo",
    seed: int = 0,
    mano: str | None = None,
    progress: bool = True,
    command: str = "",
    log: Callable[[str], None] = print,
) -> DemoResult:
    """Run every stage of the demo into ``out`` and write its report.

    Raises:
        QualityGateError: a gate failed with ``preset.enforce_gates`` (after the report).
    """
    from handuq.demo.report import write_report

    preset = get_demo_preset(preset) if isinstance(preset, str) else preset
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    check_settings(out, {"preset": asdict(preset), "seed": seed, "mano": mano})
    seconds: dict[str, float] = {}
    started = time.perf_counter()

    def stage(name: str) -> Callable[[], None]:
        begin = time.perf_counter()
        log(f"[demo] {name}")
        return lambda: seconds.__setitem__(name, round(time.perf_counter() - begin, 1))

    done = stage("data")
    data_root = ensure_data(out / "data", preset, seed, mano, progress)
    done()
    checkpoints = out / "checkpoints"
    done = stage("pre-train the deterministic model")
    pretrain = train_stage(
        variant_config(None, preset, data_root, seed, mano, None, progress),
        out / "runs" / PRETRAIN,
        checkpoints / f"{PRETRAIN}.ckpt",
    )
    done()
    metrics: dict[str, dict] = {}
    for variant in VARIANTS:
        done = stage(f"fine-tune and evaluate {variant.name}")
        config = variant_config(variant, preset, data_root, seed, mano, pretrain, progress)
        checkpoint = train_stage(
            config, out / "runs" / variant.name, checkpoints / f"{variant.name}.ckpt"
        )
        metrics[variant.name] = evaluate_stage(
            checkpoint, data_root, out / "eval" / variant.name, preset, seed, progress
        )
        done()
    baseline, procrustes_baseline = constant_baselines_mm(data_root)
    gates = check_gates(metrics, baseline)
    seconds["total"] = round(time.perf_counter() - started, 1)
    result = DemoResult(out, preset, metrics, baseline, gates, seconds, procrustes_baseline)
    done = stage("report")
    write_report(result, seed=seed, command=command)
    done()
    for gate in gates:
        verdict = "PASS" if gate.passed else "FAIL"
        log(f"[gate] {verdict} {gate.name} = {gate.value:.4g} ({gate.rule})")
    if any(not g.passed for g in gates if g.name.endswith("finite metrics")):
        raise QualityGateError(f"a variant produced non-finite metrics (see {out / 'report.md'})")
    failed = [g.name for g in gates if not g.passed]
    if failed and preset.enforce_gates:
        raise QualityGateError(
            f"{len(failed)} quality gate(s) failed: {'; '.join(failed)} (see {out / 'report.md'})"
        )
    log(f"[demo] report: {out / 'report.md'} ({seconds['total']:.0f} s)")
    return result


def load_predictions(out: Path, variant: str) -> dict[str, np.ndarray]:
    with np.load(out / "eval" / variant / "predictions.npz") as data:
        return {k: data[k] for k in data.files}


def load_curves(out: Path, variant: str) -> dict[str, np.ndarray]:
    with np.load(out / "eval" / variant / "curves.npz") as data:
        return {k: data[k] for k in data.files}
