"""What a demo run leaves behind: its files below the output folder, and its result.

Output folder ``OUT`` (default ``runs/demo``)::

    OUT/demo_settings.json              the settings the stages were made with
    OUT/data/                           synthetic FreiHAND-layout data (training + evaluation)
    OUT/features/training.pt            the frozen backbone's features of the training crops
    OUT/runs/<variant>/                 Lightning run folders (logs, step checkpoints)
    OUT/checkpoints/<variant>.ckpt      each fine-tuned model
    OUT/eval/<variant>/metrics.json     the evaluation toolkit's metrics of the held-out split,
    OUT/eval/<variant>/curves.npz       its curves (sparsification, PCK, calibration),
    OUT/eval/<variant>/predictions.npz  and the predicted and true joints (+ covariances)
    OUT/eval/ours/shared_weight.json    whether the paper's W learnt anything (its controls)
    OUT/video/data/                     synthetic videos with labels (training, validation,
                                        evaluation: ``handuq.data.sequences``)
    OUT/video/tracks/<method>/          each method's fused held-out tracks (``handuq track``'s
                                        ``NAME.jsonl``, ``NAME.json``, ``NAME_sigma.png``)
    OUT/video/study.json                the video study: every method's scores, the fitted
                                        settings and motion models, the figure's track
    OUT/video/overlay.mp4               that track's video with the offline fusion's hands
    OUT/report.md, OUT/figures/         the paper's tables and figures from this run (with
                                        ``video_track.png`` and ``video_overlay.gif``)
    OUT/summary.json                    gates, constants and the command that made it
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from handuq.data.dataset import HandDataset
from handuq.data.freihand import FreiHAND
from handuq.demo.presets import DemoPreset
from handuq.demo.video import METHODS
from handuq.inference.track_output import TrackOutputs

__all__ = [
    "DemoLayout",
    "DemoResult",
    "GateResult",
    "eval_dataset",
    "load_curves",
    "load_predictions",
    "video_names",
]


@dataclass(frozen=True)
class DemoLayout:
    """The paths of a demo run's files below ``out`` (see the module docstring)."""

    out: Path

    @property
    def settings(self) -> Path:
        return self.out / "demo_settings.json"

    @property
    def data(self) -> Path:
        return self.out / "data"

    @property
    def features(self) -> Path:
        return self.out / "features" / "training.pt"

    def run_dir(self, variant: str) -> Path:
        return self.out / "runs" / variant

    def checkpoint(self, variant: str) -> Path:
        return self.out / "checkpoints" / f"{variant}.ckpt"

    def eval_dir(self, variant: str) -> Path:
        return self.out / "eval" / variant

    def metrics(self, variant: str) -> Path:
        return self.eval_dir(variant) / "metrics.json"

    def curves(self, variant: str) -> Path:
        return self.eval_dir(variant) / "curves.npz"

    def predictions(self, variant: str) -> Path:
        return self.eval_dir(variant) / "predictions.npz"

    def shared_weight(self, variant: str) -> Path:
        return self.eval_dir(variant) / "shared_weight.json"

    @property
    def video(self) -> Path:
        return self.out / "video"

    @property
    def video_data(self) -> Path:
        return self.video / "data"

    @property
    def video_tracks(self) -> Path:
        """The folder of :func:`handuq.demo.video.study`'s ``out``: one folder per method."""
        return self.video / "tracks"

    @property
    def video_study(self) -> Path:
        return self.video / "study.json"

    @property
    def video_overlay(self) -> Path:
        return self.video / "overlay.mp4"

    @property
    def video_track_figure(self) -> Path:
        return self.figures / "video_track.png"

    @property
    def video_gif(self) -> Path:
        return self.figures / "video_overlay.gif"

    def video_track_files(self, method: str, name: str) -> list[Path]:
        """The files :func:`handuq.demo.video.study` writes for ``method`` and held-out video
        ``name`` (:class:`~handuq.inference.track_output.TrackOutputs`' names)."""
        outputs = TrackOutputs(self.video_tracks / method, name, (0, 0), 0.0, {},
                               full_covariance=True, overlay=False)  # fmt: skip
        return list(outputs.paths.values())

    @property
    def report(self) -> Path:
        return self.out / "report.md"

    @property
    def figures(self) -> Path:
        return self.out / "figures"

    @property
    def summary(self) -> Path:
        return self.out / "summary.json"

    def files(self, variants: list[str], shared_weight: list[str], videos: int) -> list[Path]:
        """Every file a run of ``variants`` writes at a fixed path (the figures and the video
        data aside), with ``shared_weight.json`` for those of ``shared_weight`` and the tracks
        of ``videos`` held-out videos."""
        per_variant = (self.checkpoint, self.metrics, self.curves, self.predictions)
        files = [self.settings, self.features, self.report, self.summary]
        files += [path(variant) for variant in variants for path in per_variant]
        files += [self.shared_weight(variant) for variant in shared_weight]
        files += [self.video_study, self.video_overlay]
        return files + [
            path for method in METHODS for name in video_names(videos)
            for path in self.video_track_files(method, name)
        ]  # fmt: skip


def video_names(count: int) -> list[str]:
    """The names of ``count`` sequences of a split, as :mod:`handuq.data.sequences` names
    them."""
    return [f"{index:05d}" for index in range(count)]


@dataclass(frozen=True)
class GateResult:
    """One quality gate: the measured ``value``, its ``threshold`` (each ``None`` where the run
    measured nothing) and the rule in words."""

    name: str
    value: float | None
    threshold: float | None
    passed: bool
    rule: str


@dataclass
class DemoResult:
    """A finished run: its metrics per variant, the constants (keys of
    :func:`~handuq.evaluation.baselines.constant_pose_baselines`), gates and stage times, and
    the backbone's manifest (``None`` for a backbone given as a path) and the video study's
    ``video/study.json`` (``None`` where it did not run)."""

    out: Path
    preset: DemoPreset
    metrics: dict[str, dict]
    baselines: dict[str, float]
    gates: list[GateResult]
    seconds: dict[str, float] = field(default_factory=dict)
    backbone_manifest: dict | None = None
    video: dict | None = None

    @property
    def layout(self) -> DemoLayout:
        return DemoLayout(self.out)


def eval_dataset(data_root: Path, crop_size: int) -> HandDataset:
    """The held-out split of the demo's data, as the models see it (``crop_size`` px)."""
    return HandDataset(FreiHAND(data_root, split="evaluation"), crop_size=crop_size)


def load_predictions(layout: DemoLayout, variant: str) -> dict[str, np.ndarray]:
    """``variant``'s saved arrays: ``joints_m``, ``gt_joints_m`` ``(N, 21, 3)``,
    ``joint_cov_m2 (N, 21, 3, 3)`` and ``cov_m2 (N, 63, 63)`` (float64) for a model with
    uncertainty, and ``extra_*`` side labels
    of the synthetic data (``extra_visibility (N, 21)``, ``extra_severity (N,)``)."""
    return _load_npz(layout.predictions(variant))


def load_curves(layout: DemoLayout, variant: str) -> dict[str, np.ndarray]:
    """``variant``'s curves from :func:`~handuq.evaluation.evaluate.evaluate_method`."""
    return _load_npz(layout.curves(variant))


def _load_npz(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as data:
        return {key: data[key] for key in data.files}
