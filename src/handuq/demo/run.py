"""The demo's stages. Every stage writes atomically and is skipped when its output exists.

Every variant is fine-tuned from the preset's backbone (the shipped ``handuq-wide-synth``):
with ``freeze_backbone`` the backbone's features of the training crops are computed once and
each variant trains its decoders and heads on them (:mod:`handuq.training.features`).

The last stage, "Hands in video", tracks synthetic videos with the Diagonal and kinematic-tree
checkpoints and fuses them over time with every method of :data:`handuq.demo.video.METHODS`.

The files a run writes are laid out in :mod:`handuq.demo.layout`.
"""

from __future__ import annotations

import math
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from handuq.data.dataset import HandDataset
from handuq.data.freihand import FreiHAND
from handuq.data.sequences import VIDEO_SPLITS, generate_sequences
from handuq.data.synth import generate_dataset
from handuq.demo.figures import plot_video_track, write_overlay
from handuq.demo.layout import DemoLayout, DemoResult, GateResult, eval_dataset, load_predictions
from handuq.demo.presets import (
    RECOMMENDED,
    VARIANTS,
    VIDEO_CHECKPOINTS,
    DemoPreset,
    Variant,
    get_demo_preset,
)
from handuq.demo.report import write_report
from handuq.demo.shared_weight import shared_weight_report
from handuq.demo.video import (
    METHODS,
    VideoTracks,
    scored_output,
    study,
    track_split,
    track_trace,
)
from handuq.errors import HandUQError
from handuq.evaluation.baselines import constant_pose_baselines
from handuq.evaluation.evaluate import VertexUncertainty, evaluate_method
from handuq.evaluation.table import format_number
from handuq.evaluation.uncertainty import joint_errors_mm
from handuq.fileio import (
    atomic_path,
    check_output_path,
    check_writable_folder,
    read_json,
    write_json,
    write_npz,
)
from handuq.inference.datasets import DatasetPredictions, predict_dataset
from handuq.inference.detect import HandDetector
from handuq.inference.images import Predictor
from handuq.models import load_model
from handuq.models.checkpoint import checkpoint_model_spec
from handuq.training.config import (
    DataConfig,
    DatasetConfig,
    LossConfig,
    ModelConfig,
    OptimConfig,
    RunConfig,
    TrainerConfig,
)
from handuq.training.features import extract_features
from handuq.training.run import initial_model, train
from handuq.uncertainty.heads import HEADS
from handuq.weights import manifest, shipped_names

__all__ = ["QualityGateError", "check_gates", "run_demo", "variant_config", "video_gates"]

RECALIBRATION_FRACTION = 0.5  # share of held-out hands that fit the covariance scale
GATE_POSE_RATIO = 0.6  # a model that sees: at most 0.6 x each constant's error
GATE_WITHIN_JOINT_RHO = 0.3
GATE_BONE_COVERAGE = (0.90, 0.98)  # the recommended head's bone-vector 95 % coverage
# the video study's fusion that its gates, figure and overlay read, and that fusion's 95 %
# coverage of the wrist-relative joints
VIDEO_FUSION = "kalman_full_offline"
GATE_VIDEO_COVERAGE = (0.85, 0.99)


class QualityGateError(HandUQError):
    """A quality gate of the demo failed (the report is still written)."""


def _changed_keys(previous: dict, settings: dict, prefix: str = "") -> list[str]:
    """The dotted names of the entries of ``settings`` that differ from ``previous``, down to
    the innermost dictionaries (``preset.scene.clean_fraction``)."""
    changed = []
    for key in sorted(settings.keys() | previous.keys()):
        old, new = previous.get(key), settings.get(key)
        if isinstance(old, dict) and isinstance(new, dict):
            changed += _changed_keys(old, new, f"{prefix}{key}.")
        elif old != new:
            changed.append(prefix + key)
    return changed


def check_settings(layout: DemoLayout, settings: dict) -> None:
    """Record the run's settings in ``OUT``; refuse to reuse stages made with other ones."""
    path = layout.settings
    if path.is_file():
        previous = read_json(path)
        if previous != settings:
            changed = _changed_keys(previous, settings)
            raise HandUQError(
                f"{layout.out}: holds a demo run with other settings ({', '.join(changed)}); "
                "choose another --out or remove it"
            )
        return
    write_json(path, settings, pretty=True)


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
    variant: Variant,
    preset: DemoPreset,
    data_root: Path,
    features: Path | None,
    seed: int,
    mano: str | None,
    progress: bool,
) -> RunConfig:
    """The run config of one variant's fine-tune from the preset's backbone: on the cached
    ``features`` of the training crops when given (frozen backbone), else on the images."""
    steps = preset.finetune_steps
    backbone = checkpoint_model_spec(preset.backbone)
    train_set = (
        DatasetConfig(kind="synthetic", root=str(data_root), split="training")
        if features is None
        else DatasetConfig(kind="features", root=str(features))
    )
    return RunConfig(
        preset=f"demo-{preset.name}",
        model=ModelConfig(
            preset=backbone["preset"],
            head=variant.head,
            mano=mano,
            init_checkpoint=preset.backbone,
            freeze_backbone=preset.freeze_backbone,
            uncertainty_init=preset.uncertainty_init,
        ),
        data=DataConfig(
            train=[train_set],
            val=[],
            batch_size=preset.batch_size,
            num_workers=preset.data_workers,
            augment=features is None,
        ),
        optim=OptimConfig(lr=preset.finetune_lr, head_lr_scale=preset.head_lr_scale),
        loss=LossConfig(num_samples=variant.num_samples, **variant.loss_options),
        trainer=TrainerConfig(
            max_steps=steps,
            val_every_steps=steps,
            checkpoint_every_steps=max(steps // 4, 50),
            log_every_steps=max(min(steps // 10, 50), 1),
            seed=seed,
            progress_bar=progress,
        ),
    )


def features_stage(preset: DemoPreset, data_root: Path, path: Path) -> Path:
    """The frozen backbone's features of the un-augmented training crops (computed once)."""
    if path.is_file():
        return path
    model = load_model(preset.backbone)
    dataset = HandDataset(FreiHAND(data_root, split="training"), crop_size=model.crop_size)
    return extract_features(model, dataset, path)


def train_stage(config: RunConfig, run_dir: Path, checkpoint: Path) -> Path:
    """Train into ``run_dir`` (resuming an interrupted run) and publish ``checkpoint``."""
    if checkpoint.is_file():
        return checkpoint
    resume = (run_dir / "checkpoints").is_dir() and any((run_dir / "checkpoints").glob("*.ckpt"))
    last = train(config, run_dir, resume=resume)
    with atomic_path(checkpoint) as tmp:
        shutil.copyfile(last, tmp)
    return checkpoint


def _uncertainty_input(predictions: DatasetPredictions) -> np.ndarray | None:
    return predictions.cov_m2 if predictions.cov_m2 is not None else predictions.joint_cov_m2


def vertex_uncertainty(predictions: DatasetPredictions) -> VertexUncertainty | None:
    """The predictions' vertex Gaussian for :func:`evaluate_method`, where the head has one."""
    if predictions.vertex_cov_m2 is None:
        return None
    return VertexUncertainty(
        predictions.vertex_cov_m2, predictions.vertex_factor_m, predictions.vertex_noise_m2
    )


def evaluate_stage(
    layout: DemoLayout, variant: str, preset: DemoPreset, seed: int, progress: bool
) -> dict:
    """Predict the held-out split with ``variant``'s checkpoint and write its metrics, curves
    and arrays."""
    metrics_path = layout.metrics(variant)
    if metrics_path.is_file():
        return read_json(metrics_path)
    model = load_model(layout.checkpoint(variant))
    dataset = eval_dataset(layout.data, model.crop_size)
    predictions = predict_dataset(
        model, dataset, batch_size=64, full_covariance=True, progress=progress,
        description=f"evaluate {variant}",
    )  # fmt: skip
    result = evaluate_method(
        predictions.gt_joints_m, predictions.gt_vertices_m, predictions.joints_m,
        predictions.vertices_m, _uncertainty_input(predictions), dataset="freihand",
        bootstrap=preset.bootstrap, seed=seed, recalibrate_fraction=RECALIBRATION_FRACTION,
        vertex_uncertainty=vertex_uncertainty(predictions),
    )  # fmt: skip
    arrays = {
        "joints_m": predictions.joints_m,
        "gt_joints_m": predictions.gt_joints_m,
        **{f"extra_{k}": v for k, v in predictions.extras.items()},
    }
    if predictions.joint_cov_m2 is not None:
        arrays["joint_cov_m2"] = predictions.joint_cov_m2
    if predictions.cov_m2 is not None:
        arrays["cov_m2"] = predictions.cov_m2
    for path, payload in (
        (layout.predictions(variant), arrays),
        (layout.curves(variant), result.curves),
    ):
        write_npz(path, payload)
    write_json(metrics_path, result.metrics, pretty=True)
    return result.metrics


def shared_weight_stage(
    layout: DemoLayout, variant: str, config: RunConfig, control: str = "diagonal"
) -> dict:
    """Write ``variant``'s :func:`~handuq.demo.shared_weight.shared_weight_report`: its trained
    ``W`` against the run's initial one (replayed from ``config``), with ``control``'s
    variances through both."""
    path = layout.shared_weight(variant)
    if path.is_file():
        return read_json(path)
    weight = load_model(layout.checkpoint(variant)).uncertainty_head.readout.weight
    initial = initial_model(config).uncertainty_head.readout.weight
    arrays = load_predictions(layout, control)
    variance = np.diagonal(arrays["cov_m2"], axis1=-2, axis2=-1)
    error_mm = joint_errors_mm(arrays["gt_joints_m"], arrays["joints_m"], "root")
    report = shared_weight_report(
        weight.detach().double().numpy(), initial.detach().double().numpy(), variance, error_mm
    )
    write_json(path, report, pretty=True)
    return report


def constant_baselines_mm(data_root: Path) -> dict[str, float]:
    """:func:`handuq.evaluation.baselines.constant_pose_baselines` of the demo's data: fitted
    on the training split, scored on the held-out one (mm)."""
    return constant_pose_baselines(
        FreiHAND(data_root, split="training").joints_m,
        FreiHAND(data_root, split="evaluation").joints_m,
    )


def _finite(value: object) -> bool:
    if isinstance(value, dict):
        return all(_finite(v) for v in value.values())
    if isinstance(value, list):
        return all(_finite(v) for v in value)
    if isinstance(value, float):
        return math.isfinite(value)
    return True


def _correlation_gates(metrics: dict[str, dict]) -> list[GateResult]:
    """The recommended head's correlation gates: its NLL of the 20 root-relative joints under
    the full covariance below Diagonal's, and its bone vectors' 95 % coverage within
    :data:`GATE_BONE_COVERAGE`."""
    if RECOMMENDED not in metrics:
        return []
    correlation = metrics[RECOMMENDED].get("correlation") or {}
    gates = []
    reference = (metrics.get("diagonal", {}).get("correlation") or {}).get("nll_full")
    if reference is not None:
        value = float(correlation.get("nll_full", float("nan")))
        gates.append(
            GateResult(
                f"{RECOMMENDED} full-covariance NLL", value, float(reference),
                value < reference, f"< Diagonal's {reference:.1f}",
            )
        )  # fmt: skip
    low, high = GATE_BONE_COVERAGE
    bones = correlation.get("derived", {}).get("bones", {}).get("coverage", {})
    value = float(bones.get("0.95", float("nan")))
    gates.append(
        GateResult(
            f"{RECOMMENDED} bone-vector coverage at 95 %", value, low, low <= value <= high,
            f"in [{low}, {high}]",
        )
    )  # fmt: skip
    return gates


def check_gates(metrics: dict[str, dict], baselines: dict[str, float]) -> list[GateResult]:
    """The demo's quality gates, computed from this run's numbers: the deterministic model
    sees (PA-MPJPE and root-relative MPJPE at most :data:`GATE_POSE_RATIO` of the constants'),
    Diagonal's uncertainty ranks the hands at each joint, the recommended head's correlations
    pay (:func:`_correlation_gates`), and every metric is finite."""
    gates = []
    if "deterministic" in metrics:
        for key, constant, label in (
            ("pa_mpjpe_mm", "procrustes_mean_pa_mpjpe_mm", "the Procrustes-mean constant"),
            ("mpjpe_mm", "mean_pose_mpjpe_mm", "the mean training pose"),
        ):
            value = float(metrics["deterministic"][key])
            limit = GATE_POSE_RATIO * baselines[constant]
            gates.append(
                GateResult(
                    f"deterministic {key}", value, limit, value <= limit,
                    f"<= {GATE_POSE_RATIO} x {label}'s {baselines[constant]:.2f} mm",
                )
            )  # fmt: skip
    if "diagonal" in metrics:
        value = float(metrics["diagonal"].get("pearson_within_joint", float("nan")))
        gates.append(
            GateResult(
                "diagonal rho within joints", value, GATE_WITHIN_JOINT_RHO,
                value >= GATE_WITHIN_JOINT_RHO, f">= {GATE_WITHIN_JOINT_RHO}",
            )
        )  # fmt: skip
    gates += _correlation_gates(metrics)
    for name, values in metrics.items():
        finite = _finite(values)
        gates.append(
            GateResult(f"{name}: finite metrics", float(finite), 1.0, finite, "all finite")
        )
    return gates


def video_data_stage(
    layout: DemoLayout, preset: DemoPreset, seed: int, mano: str | None, progress: bool
) -> Path:
    """The synthetic videos (:func:`handuq.data.sequences.generate_sequences`, atomic) unless
    they are there."""
    root, sizes = layout.video_data, preset.video
    if (root / "sequences.json").is_file():
        return root
    total = sizes.n_train + sizes.n_val + sizes.n_eval
    with tqdm(total=total, desc="synthetic videos", unit="seq", disable=not progress) as bar:
        generate_sequences(
            root, sizes.n_train, sizes.n_val, sizes.n_eval, frames=sizes.frames, seed=seed,
            workers=preset.workers, progress=bar.update, mano=mano,
        )  # fmt: skip
    return root


def track_videos(
    layout: DemoLayout, seq_root: Path, preset: DemoPreset, progress: bool
) -> dict[str, dict[str, list[VideoTracks]]]:
    """Every validation and held-out video tracked without fusion by each checkpoint of
    :data:`VIDEO_CHECKPOINTS` (:func:`handuq.demo.video.track_split`)."""
    detector = HandDetector(max_hands=2)
    total = len(VIDEO_CHECKPOINTS) * (preset.video.n_val + preset.video.n_eval)
    tracked: dict[str, dict[str, list[VideoTracks]]] = {}
    with tqdm(total=total, desc="track videos", unit="video", disable=not progress) as bar:
        for key, variant in VIDEO_CHECKPOINTS.items():
            predictor = Predictor.from_checkpoint(layout.checkpoint(variant))
            tracked[key] = {
                split: track_split(
                    predictor, detector, seq_root, split, progress=lambda _: bar.update()
                )
                for split in VIDEO_SPLITS
            }
    return tracked


def video_stage(
    layout: DemoLayout, preset: DemoPreset, seed: int, mano: str | None, progress: bool
) -> dict:
    """Hands in video: the videos tracked, every method of :data:`METHODS` fitted and scored
    (:func:`handuq.demo.video.study`, its tracks in ``OUT/video/tracks``), one held-out
    track's figure and overlay (:data:`VIDEO_FUSION`); ``OUT/video/study.json`` last."""
    path = layout.video_study
    if path.is_file():
        return read_json(path)
    seq_root = video_data_stage(layout, preset, seed, mano, progress)
    tracked = track_videos(layout, seq_root, preset, progress)
    with tqdm(total=len(METHODS), desc="fuse and score", disable=not progress) as bar:
        result = study(seq_root, tracked, layout.video_tracks, progress=lambda _: bar.update(),
                       workers=preset.workers)  # fmt: skip
    videos = tracked[METHODS[VIDEO_FUSION][0]]["evaluation"]
    trace = track_trace(seq_root, videos, VIDEO_FUSION, result.motions[VIDEO_FUSION])
    figures: dict[str, Path] = {}
    if trace is not None:
        figures["track"] = plot_video_track(trace.to_dict(), layout.video_track_figure)
        video = seq_root / "evaluation" / f"{trace.video}.mp4"
        write_overlay(video, trace.fused.frames, layout.video_overlay, layout.video_gif)
        figures["overlay"] = layout.video_gif
    summary = {
        "fps": read_json(seq_root / "sequences.json")["fps"],
        "sizes": asdict(preset.video),
        "checkpoints": VIDEO_CHECKPOINTS,
        "metrics": result.metrics,
        "settings": result.settings,
        "motions": {method: motion.to_dict() for method, motion in result.motions.items()},
        "track": None if trace is None else trace.to_dict(),
        "figures": {key: str(p.relative_to(layout.out)) for key, p in figures.items()},
    }
    write_json(path, summary, pretty=True)
    return summary


def video_gates(metrics: dict[str, dict]) -> list[GateResult]:
    """The video study's gates on its pooled held-out ``metrics`` (per method, as
    :func:`handuq.evaluation.tracks.evaluate_tracks` pools them): :data:`VIDEO_FUSION`'s
    RR-MPJPE below the per-frame output's, and its fused 95 % coverage of the wrist-relative
    joints within :data:`GATE_VIDEO_COVERAGE`. A value not measured (no hand scored) fails."""
    fused = scored_output(metrics.get(VIDEO_FUSION) or {})
    error = (fused.get("rr_mpjpe_mm") or {}).get("all")
    reference = (scored_output(metrics.get("per_frame") or {}).get("rr_mpjpe_mm") or {}).get("all")
    coverage = ((fused.get("coverage") or {}).get("wrist_relative") or {}).get("joint_pooled")
    low, high = GATE_VIDEO_COVERAGE
    return [
        GateResult(
            f"{VIDEO_FUSION} RR-MPJPE", error, reference,
            error is not None and reference is not None and error < reference,
            f"< per frame's {format_number(reference, 2)} mm",
        ),
        GateResult(
            f"{VIDEO_FUSION} fused joint coverage at 95 %", coverage, low,
            coverage is not None and low <= coverage <= high, f"in [{low}, {high}]",
        ),
    ]  # fmt: skip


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
    preset = get_demo_preset(preset) if isinstance(preset, str) else preset
    out = Path(out)
    layout = DemoLayout(out)
    check_writable_folder(out)  # the folder and each fixed file, before any work
    shared = [variant.name for variant in VARIANTS if HEADS[variant.head].has_shared_weight]
    variants = [variant.name for variant in VARIANTS]
    for path in layout.files(variants, shared, preset.video.n_eval):
        check_output_path(path)
    out.mkdir(parents=True, exist_ok=True)
    check_settings(layout, {"preset": asdict(preset), "seed": seed, "mano": mano})
    seconds: dict[str, float] = {}
    started = time.perf_counter()

    def stage(name: str) -> Callable[[], None]:
        begin = time.perf_counter()
        log(f"[demo] {name}")
        return lambda: seconds.__setitem__(name, round(time.perf_counter() - begin, 1))

    done = stage("data")
    data_root = ensure_data(layout.data, preset, seed, mano, progress)
    done()
    features = None
    if preset.freeze_backbone:
        done = stage("backbone features")
        features = features_stage(preset, data_root, layout.features)
        done()
    metrics: dict[str, dict] = {}
    configs: dict[str, RunConfig] = {}
    for variant in VARIANTS:
        done = stage(f"fine-tune and evaluate {variant.name}")
        config = variant_config(variant, preset, data_root, features, seed, mano, progress)
        train_stage(config, layout.run_dir(variant.name), layout.checkpoint(variant.name))
        metrics[variant.name] = evaluate_stage(layout, variant.name, preset, seed, progress)
        configs[variant.name] = config
        done()
    done = stage("what the shared W learnt")
    for name in shared:
        metrics[name]["shared_weight"] = shared_weight_stage(layout, name, configs[name])
    done()
    done = stage("hands in video")
    video = video_stage(layout, preset, seed, mano, progress)
    done()
    baselines = constant_baselines_mm(data_root)
    gates = check_gates(metrics, baselines) + video_gates(video["metrics"])
    seconds["total"] = round(time.perf_counter() - started, 1)
    result = DemoResult(
        out, preset, metrics, baselines, gates, seconds, backbone_manifest(preset.backbone),
        video,
    )  # fmt: skip
    done = stage("report")
    write_report(result, seed=seed, command=command)
    done()
    for gate in gates:
        verdict = "PASS" if gate.passed else "FAIL"
        value = "-" if gate.value is None else f"{gate.value:.4g}"
        log(f"[gate] {verdict} {gate.name} = {value} ({gate.rule})")
    if any(not g.passed for g in gates if g.name.endswith("finite metrics")):
        raise QualityGateError(f"a variant produced non-finite metrics (see {layout.report})")
    failed = [g.name for g in gates if not g.passed]
    if failed and preset.enforce_gates:
        raise QualityGateError(
            f"{len(failed)} quality gate(s) failed: {'; '.join(failed)} (see {layout.report})"
        )
    log(f"[demo] report: {layout.report} ({seconds['total']:.0f} s)")
    return result


def backbone_manifest(backbone: str) -> dict | None:
    """The shipped backbone's manifest, or ``None`` for a backbone given as a path."""
    return manifest(backbone) if backbone in shipped_names() else None
