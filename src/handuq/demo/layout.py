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
    OUT/report.md, OUT/figures/         the paper's tables and figures from this run
    OUT/summary.json                    gates, constants and the command that made it
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from handuq.data.dataset import HandDataset
from handuq.data.freihand import FreiHAND
from handuq.demo.presets import DemoPreset

__all__ = [
    "DemoLayout",
    "DemoResult",
    "GateResult",
    "eval_dataset",
    "load_curves",
    "load_predictions",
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
    def report(self) -> Path:
        return self.out / "report.md"

    @property
    def figures(self) -> Path:
        return self.out / "figures"

    @property
    def summary(self) -> Path:
        return self.out / "summary.json"

    def files(self, variants: list[str], shared_weight: list[str]) -> list[Path]:
        """Every file a run of ``variants`` writes at a fixed path (the figures aside), with
        ``shared_weight.json`` for those of ``shared_weight``."""
        per_variant = (self.checkpoint, self.metrics, self.curves, self.predictions)
        files = [self.settings, self.features, self.report, self.summary]
        files += [path(variant) for variant in variants for path in per_variant]
        return files + [self.shared_weight(variant) for variant in shared_weight]


@dataclass(frozen=True)
class GateResult:
    """One quality gate: the measured ``value``, its ``threshold`` and the rule in words."""

    name: str
    value: float
    threshold: float
    passed: bool
    rule: str


@dataclass
class DemoResult:
    """A finished run: its metrics per variant, the constants (keys of
    :func:`~handuq.evaluation.baselines.constant_pose_baselines`), gates and stage times, and
    the backbone's manifest (``None`` for a backbone given as a path)."""

    out: Path
    preset: DemoPreset
    metrics: dict[str, dict]
    baselines: dict[str, float]
    gates: list[GateResult]
    seconds: dict[str, float] = field(default_factory=dict)
    backbone_manifest: dict | None = None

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
