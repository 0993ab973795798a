"""The demo's presets (sizes and schedules) and the variants it trains.

Every variant is fine-tuned from a backbone (the shipped ``handuq-wide-synth`` by default), as
the paper fine-tunes HaMeR's release. ``tiny`` and ``quick`` run on a CPU with the backbone
frozen and its features computed once, each uncertainty decoder starting as a copy of the
pose decoder and the uncertainty heads learning at ``head_lr_scale`` times the rate; ``full``
fine-tunes the whole model and is sized for one GPU. The loss weights are the paper's. Why
these settings: ``benchmarks/RESULTS_demo_heads.md``.

The variants: the heads of the study (:data:`STUDY_HEADS`, each with the loss options it trains
with and the name its tables give it) and the paper's ablations of its head (:data:`ABLATIONS`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from handuq.data.scenes import SCENES, SceneConfig
from handuq.registry import lookup
from handuq.uncertainty.heads import HEADS, recommended_kind
from handuq.uncertainty.loss_settings import NUM_SAMPLES

__all__ = [
    "DEMO_PRESETS",
    "SHIPPED_BACKBONE",
    "VARIANTS",
    "VIDEO_CHECKPOINTS",
    "ABLATIONS",
    "MAIN_HEADS",
    "RECOMMENDED",
    "STUDY_HEADS",
    "UNCERTAINTY_HEADS",
    "DemoPreset",
    "Variant",
    "VideoSizes",
    "get_demo_preset",
]

SHIPPED_BACKBONE = "handuq-wide-synth"


@dataclass(frozen=True)
class Variant:
    """One trained model of the study: a head kind and its loss options.

    ``loss`` holds :class:`handuq.training.config.LossConfig` fields (``nll``, ``mse``,
    ``uncertainty_pose_gradient``); ``num_samples`` is its ``loss.num_samples``.
    """

    name: str
    head: str
    num_samples: int = NUM_SAMPLES
    loss: tuple[tuple[str, object], ...] = ()
    label: str = ""  # how the tables and figures name it
    ablation: bool = False  # an ablation of another head: in the ablation tables only

    @property
    def display(self) -> str:
        return self.label or self.name

    @property
    def loss_options(self) -> dict[str, object]:
        return dict(self.loss)


# the heads the study trains, in its tables' order, each with its loss options
STUDY_HEADS: tuple[Variant, ...] = (
    Variant("deterministic", "deterministic", label="Deterministic"),
    Variant("diagonal", "diagonal", label="Diagonal"),
    Variant("full", "full", label="Full"),
    Variant("ours", "ours", label="Ours (paper)"),
    Variant("ours_wo_linear", "ours_wo_linear", label="Ours w/o W", ablation=True),
    Variant("kinematic_tree", "kinematic_tree", loss=(("nll", "exact"),), label="Kinematic tree"),
    Variant("mano_tangent", "mano_tangent", loss=(("nll", "exact"),), label="MANO tangent"),
)
# the paper's ablations of its head: the number of samples (Table 7), and its exact NLL
ABLATIONS: tuple[Variant, ...] = (
    Variant("ours_n1", "ours", num_samples=1, label="Ours, N = 1"),
    Variant("ours_n5", "ours", num_samples=5, label="Ours, N = 5"),
    Variant("ours_n10", "ours", num_samples=10, label="Ours, N = 10"),
    Variant("ours_exact_nll", "ours", loss=(("nll", "exact"),),
            label="Ours, exact NLL (beyond the paper)"),
)  # fmt: skip
VARIANTS: tuple[Variant, ...] = STUDY_HEADS + ABLATIONS
RECOMMENDED = recommended_kind()  # the variant the demo's correlation gates read
# the study's heads with an uncertainty, and those of them in the main tables and figures
UNCERTAINTY_HEADS: tuple[str, ...] = tuple(
    v.name for v in STUDY_HEADS if HEADS[v.head].predicts_uncertainty
)
MAIN_HEADS: tuple[str, ...] = tuple(
    v.name for v in STUDY_HEADS if v.name in UNCERTAINTY_HEADS and not v.ablation
)
# the checkpoints of the video study (handuq.demo.video.METHODS' names) -> the demo's variants
VIDEO_CHECKPOINTS: dict[str, str] = {"tree": "kinematic_tree", "diagonal": "diagonal"}


@dataclass(frozen=True)
class VideoSizes:
    """The synthetic videos of the "Hands in video" stage
    (:func:`handuq.data.sequences.generate_sequences`, its default design: 640 x 480 at 30 fps).

    Attributes:
        n_train: training sequences (labels only: the motion prior's true trajectories);
        n_val: validation videos (each fusion's observation model and the baselines'
            settings); n_eval: held-out videos (the table); frames: frames per sequence.
    """

    n_train: int
    n_val: int
    n_eval: int
    frames: int


@dataclass(frozen=True)
class DemoPreset:
    """Sizes and schedules of one demo run.

    Every variant starts from ``backbone``, as the paper's start from HaMeR's release: a
    shipped checkpoint's name (:mod:`handuq.weights`) or a checkpoint path; the demo never
    pre-trains.

    Attributes:
        n_train, n_eval: synthetic training and held-out samples; image_px: their size.
        scene: what the synthetic data draws (views, pose prior, clean share, occluders):
            the backbone's training views (``front``), 30 % of the images corrupted with
            occluders of twice the radius (``front-occluded``).
        backbone: the checkpoint every variant is fine-tuned from.
        freeze_backbone: keep the backbone fixed; its features are then computed once per
            image and the fine-tunes train only the decoders and heads on them.
        batch_size: the training batch; finetune_steps: optimiser steps per variant;
        finetune_lr: AdamW learning rate; head_lr_scale: the uncertainty head's rate over it
            (``optim.head_lr_scale``).
        uncertainty_init: where each head's uncertainty decoder starts
            (``model.uncertainty_init``: ``fresh`` or ``pose_decoder``).
        bootstrap: bootstrap replicates for the confidence intervals.
        enforce_gates: fail the run when a quality gate fails (``tiny`` is too short to
            learn and only reports them).
        expected: the expected wall time, or the hardware the preset is sized for.
        workers: processes rendering the synthetic data; data_workers: loader processes
            feeding the training.
        qualitative: held-out hands in the qualitative panel.
        video: the synthetic videos of the "Hands in video" stage.
    """

    name: str
    n_train: int
    n_eval: int
    image_px: int
    batch_size: int
    finetune_steps: int
    finetune_lr: float
    bootstrap: int
    enforce_gates: bool
    expected: str
    video: VideoSizes
    backbone: str = SHIPPED_BACKBONE
    freeze_backbone: bool = True
    head_lr_scale: float = 1.0
    uncertainty_init: str = "fresh"
    workers: int = 2
    data_workers: int = 0
    qualitative: int = 4
    scene: SceneConfig = field(default_factory=lambda: SCENES["front-occluded"])


DEMO_PRESETS: dict[str, DemoPreset] = {
    "tiny": DemoPreset(
        name="tiny", n_train=128, n_eval=64, image_px=128, batch_size=16, finetune_steps=10,
        finetune_lr=3e-4, bootstrap=50, enforce_gates=False,
        expected="about 2 minutes on 2 CPU cores", qualitative=2,
        video=VideoSizes(n_train=4, n_val=1, n_eval=1, frames=30),
        head_lr_scale=10.0, uncertainty_init="pose_decoder",
    ),
    "quick": DemoPreset(
        name="quick", n_train=6000, n_eval=600, image_px=128, batch_size=32,
        finetune_steps=800, finetune_lr=1e-4, bootstrap=500, enforce_gates=True,
        expected="at most 15 minutes on 2 CPU cores",
        video=VideoSizes(n_train=20, n_val=4, n_eval=4, frames=90),
        head_lr_scale=10.0, uncertainty_init="pose_decoder",
    ),
    "full": DemoPreset(
        name="full", n_train=32560, n_eval=3960, image_px=128, batch_size=64,
        finetune_steps=20000, finetune_lr=5e-5, bootstrap=1000, enforce_gates=True,
        expected="sized for one GPU (the whole model fine-tuned)",
        video=VideoSizes(n_train=40, n_val=10, n_eval=16, frames=150),
        freeze_backbone=False, workers=8, data_workers=4, qualitative=8,
    ),
}  # fmt: skip


def get_demo_preset(name: str) -> DemoPreset:
    """The preset called ``name``; ``ValueError`` lists the valid names."""
    return lookup(DEMO_PRESETS, name, "demo preset")
