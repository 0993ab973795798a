"""The demo's presets (sizes and schedules) and the variants it trains.

The paper fine-tunes HaMeR for 550k steps at lr 1e-6 on 2.7M images; a CPU cannot, so the
demo pre-trains a small model on synthetic data and fine-tunes each variant for a short
schedule at a larger learning rate. The loss weights are the paper's (lambda_NLL =
lambda_MSE = 5e-4, with HaMeR's batch-summed deterministic losses).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from handuq.data.synth import SceneConfig

__all__ = ["DEMO_PRESETS", "VARIANTS", "DemoPreset", "Variant", "get_demo_preset"]


@dataclass(frozen=True)
class Variant:
    """One trained model of the study: a head kind and its loss options."""

    name: str
    head: str
    num_samples: int = 25
    nll: str = "paper"
    mse: str = "mc"
    label: str = ""

    @property
    def display(self) -> str:
        return self.label or self.name


VARIANTS: tuple[Variant, ...] = (
    Variant("deterministic", "deterministic", label="Deterministic"),
    Variant("diagonal", "diagonal", label="Diagonal"),
    Variant("full", "full", label="Full"),
    Variant("ours", "ours", label="Ours"),
    Variant("ours_wo_linear", "ours_wo_linear", label="Ours w/o linear layer"),
    Variant("ours_n1", "ours", num_samples=1, label="Ours, N = 1"),
    Variant("ours_n5", "ours", num_samples=5, label="Ours, N = 5"),
    Variant("ours_n10", "ours", num_samples=10, label="Ours, N = 10"),
    Variant("ours_exact_nll", "ours", nll="exact", label="Ours, exact NLL (beyond the paper)"),
)  # fmt: skip


@dataclass(frozen=True)
class DemoPreset:
    """Sizes and schedules of one demo run.

    Attributes:
        n_train, n_eval: synthetic training and held-out samples; image_px: their size.
        scene: what the synthetic data draws (views, pose prior, clean share).
        model_preset: a :data:`handuq.models.PRESETS` name.
        batch_size: the training batch; pretrain_steps / finetune_steps: optimiser steps.
        pretrain_lr / finetune_lr: AdamW learning rates.
        bootstrap: bootstrap replicates for the confidence intervals.
        enforce_gates: fail the run when a quality gate fails; otherwise the gates are
            printed and reported (``tiny`` is too short to learn; ``quick`` does not meet the
            pose gate on a CPU budget: see the README and benchmarks/RESULTS_learnability.md).
        expected: the documented wall time on a 2-core CPU (or the GPU for ``full``).
        workers: processes rendering the synthetic data; data_workers: loader processes
            feeding the training (one overlaps JPEG decoding and cropping with the model).
        qualitative: held-out hands in the qualitative panel.
    """

    name: str
    n_train: int
    n_eval: int
    image_px: int
    model_preset: str
    batch_size: int
    pretrain_steps: int
    finetune_steps: int
    pretrain_lr: float
    finetune_lr: float
    bootstrap: int
    enforce_gates: bool
    expected: str
    workers: int = 2
    data_workers: int = 1
    qualitative: int = 4
    scene: SceneConfig = field(default_factory=SceneConfig)


# Hands seen from the front, fingers up: a model trained from scratch for a few CPU minutes
# learns no articulation when it must also untangle FreiHAND-like views (measured by
# benchmarks/probe_learnability.py, results in benchmarks/RESULTS_learnability.md).
QUICK_SCENE = SceneConfig(in_plane_deg=0.0, tilt_std_deg=0.0, back_view_rate=0.0)

DEMO_PRESETS: dict[str, DemoPreset] = {
    "tiny": DemoPreset(
        name="tiny", n_train=96, n_eval=48, image_px=96, model_preset="tiny", batch_size=16,
        pretrain_steps=12, finetune_steps=4, pretrain_lr=1e-3, finetune_lr=3e-4, bootstrap=50,
        enforce_gates=False, expected="about 1 minute on 2 CPU cores", qualitative=2,
    ),
    "quick": DemoPreset(
        name="quick", n_train=3000, n_eval=600, image_px=128, model_preset="tiny", batch_size=32,
        pretrain_steps=1400, finetune_steps=140, pretrain_lr=5e-4, finetune_lr=3e-4,
        bootstrap=500, enforce_gates=False, expected="at most 15 minutes on 2 CPU cores",
        scene=QUICK_SCENE,
    ),
    "full": DemoPreset(
        name="full", n_train=32560, n_eval=3960, image_px=224, model_preset="small",
        batch_size=64, pretrain_steps=30000, finetune_steps=5000, pretrain_lr=3e-4,
        finetune_lr=5e-5, bootstrap=1000, enforce_gates=True,
        expected="sized for one GPU; not yet timed (no GPU has been lent to this project)",
        workers=8, qualitative=8,
    ),
}  # fmt: skip


def get_demo_preset(name: str) -> DemoPreset:
    """The preset called ``name``; ``ValueError`` lists the valid names."""
    if name not in DEMO_PRESETS:
        raise ValueError(f"unknown demo preset {name!r}; valid presets: {', '.join(DEMO_PRESETS)}")
    return DEMO_PRESETS[name]
