"""The demo's whole fine-tune step per head, side by side: CPU time against Diagonal's.

Run from the repository root on a finished quick demo (its cached backbone features)::

    .venv/bin/python benchmarks/bench_step.py --features runs/demo/features/training.pt

A step is what :meth:`handuq.training.module.HandPoseLightning.step` computes for a batch of
the quick preset (32 cached feature maps of the shipped backbone): the pose decoder, MANO, the
uncertainty decoder and head, HaMeR's deterministic losses and the head's uncertainty loss with
the options it trains with in the study, then ``backward()`` and one AdamW update of the
decoders and heads (Lightning's logging left out). Every head is built once, warmed up, then
timed in ``--repeats`` interleaved passes (the order reversed on every other pass) on one
thread, by ``time.process_time``; a head's figure is its median step, and its ratio to
Diagonal's is taken within each pass and its median reported.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import torch

from handuq.demo.presets import SHIPPED_BACKBONE, VARIANTS, Variant, get_demo_preset
from handuq.demo.run import variant_config
from handuq.registry import lookup
from handuq.training.config import LossConfig
from handuq.training.features import FeatureDataset
from handuq.training.module import uncertainty_target
from handuq.training.pose_losses import deterministic_losses
from handuq.training.run import initial_model
from handuq.uncertainty.heads import HEADS, trainable_parameters
from handuq.uncertainty.losses import UncertaintyLoss


def make_step(name: str, features: str, batch: dict[str, torch.Tensor]):
    """A closure running one training step of variant ``name`` on ``batch``."""
    variant = next((v for v in VARIANTS if v.name == name), None)
    if variant is None:  # a registered head outside the study: as structured_heads.py trains it
        lookup(HEADS, name, "head kind")
        variant = Variant(name, name, loss=(("nll", "exact"), ("uncertainty_pose_gradient", False)))
    preset = get_demo_preset("quick")
    config = variant_config(variant, preset, features, features, 0, None, False)
    model = initial_model(config).train()
    model.backbone.eval()
    loss = LossConfig(num_samples=variant.num_samples, **variant.loss_options)
    uncertainty = UncertaintyLoss(
        num_samples=loss.num_samples, nll=loss.nll, mse=loss.mse,
        pose_gradient=loss.uncertainty_pose_gradient,
    )  # fmt: skip
    optimizer = torch.optim.AdamW(trainable_parameters(model), lr=1e-6)
    generator = torch.Generator().manual_seed(0)

    def step() -> None:
        optimizer.zero_grad(set_to_none=True)
        output = model.forward_heads(batch["context"])
        total = deterministic_losses(output, batch, loss)["loss"]
        mask = batch["mask_joints_3d"]
        target = uncertainty_target(output.joints_m, batch["joints_m"], mask)
        total = total + uncertainty(output.distribution, target, mask, generator)["loss"]
        total.backward()
        optimizer.step()

    return step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--features", required=True, help="a demo's features/training.pt")
    parser.add_argument(
        "--heads",
        nargs="+",
        default=["deterministic", "diagonal", "full", "ours", "kinematic_tree"],
    )
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=30)
    args = parser.parse_args()
    torch.set_num_threads(1)
    dataset = FeatureDataset(args.features)
    batch_size = get_demo_preset("quick").batch_size
    batch = {k: v[:batch_size] for k, v in dataset.arrays.items()}
    steps = {name: make_step(name, args.features, batch) for name in args.heads}
    for step in steps.values():
        for _ in range(args.warmup):
            step()
    times: dict[str, list[float]] = {name: [] for name in steps}
    ratios: dict[str, list[float]] = {name: [] for name in steps}
    for rep in range(args.repeats):
        order = list(steps) if rep % 2 == 0 else list(reversed(steps))
        this_pass = {}
        for name in order:
            begin = time.process_time()
            steps[name]()
            this_pass[name] = time.process_time() - begin
        for name, seconds in this_pass.items():
            times[name].append(seconds)
            ratios[name].append(seconds / this_pass["diagonal"])
    print(
        f"machine: {platform.node()} ({platform.machine()}), 1 torch thread, "
        f"batch {batch_size}, backbone {SHIPPED_BACKBONE} features, {args.repeats} passes"
    )
    print("| Head | median step (ms CPU) | ratio to Diagonal (median of passes) |")
    print("|---|---|---|")
    for name in steps:
        print(
            f"| {name} | {1e3 * statistics.median(times[name]):.1f} |"
            f" {statistics.median(ratios[name]):.3f} |"
        )


if __name__ == "__main__":
    main()
