"""How hard is the synthetic data for a small learner on a CPU budget? A learnability probe.

Run from the repository root (about 3 minutes per variant on 2 idle CPU cores)::

    .venv/bin/python benchmarks/probe_learnability.py --work runs/probe \\
        --out benchmarks/RESULTS_learnability.md

For each :class:`handuq.data.scenes.SceneConfig` variant it renders ``--n-train`` /
``--n-eval`` hands (reused when the folder exists), crops them as training does
(:class:`handuq.data.dataset.HandDataset`, no augmentation), shrinks the crops to
``--probe-px`` and trains a small CNN (0.69 M parameters: five conv blocks, batch norm,
global pooling; AdamW, one-cycle learning rate) for ``--steps`` steps of 32 to regress
the hand's first :data:`~handuq.data.synth.NUM_PCA` pose-prior coefficients, standardised.
Reported on the held-out hands: the R^2 of the three largest coefficients, the share of the
prior's pose variance explained (R^2 weighted by each coefficient's variance in rad^2) and
the PA-MPJPE of the hand posed with the predicted coefficients (true view and shape), next
to the same for the training mean of the coefficients (a constant). The demo's first gate
asks for a PA-MPJPE at most half of the mean training pose's; this probe tells how far from
that a learner of the demo's size gets when only the data changes. It measures the data,
not handuq's model: the probe is deliberately not HaMeR.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from handuq.data.dataset import HandDataset
from handuq.data.freihand import FreiHAND
from handuq.data.scenes import SceneConfig
from handuq.data.synth import NUM_PCA, generate_dataset
from handuq.evaluation.pose import pose_metrics
from handuq.fileio import atomic_open
from handuq.hand import HandLayer, procedural_mano

VARIANTS: dict[str, SceneConfig] = {
    "default (FreiHAND-like)": SceneConfig(),
    "no corruption": SceneConfig(clean_fraction=1.0),
    "front, upright": SceneConfig(in_plane_deg=0.0, tilt_std_deg=0.0, back_view_rate=0.0),
    "front, upright, no corruption": SceneConfig(
        in_plane_deg=0.0, tilt_std_deg=0.0, back_view_rate=0.0, clean_fraction=1.0
    ),
    "front, upright, no corruption, twice the pose prior": SceneConfig(
        pose_scale=2.0, in_plane_deg=0.0, tilt_std_deg=0.0, back_view_rate=0.0, clean_fraction=1.0
    ),
}


def _block(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, 2, 1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(),
        nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(),
    )  # fmt: skip


def probe_net(outputs: int, width: int = 32) -> nn.Sequential:
    """Five conv blocks (the first four halve the side), global average pooling, a linear map."""
    w = width
    return nn.Sequential(
        _block(3, w), _block(w, 2 * w), _block(2 * w, 3 * w), _block(3 * w, 4 * w),
        nn.Conv2d(4 * w, 6 * w, 3, 1, 1), nn.ReLU(),
        nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(6 * w, outputs),
    )  # fmt: skip


def load_split(root: Path, split: str, probe_px: int) -> dict[str, torch.Tensor]:
    """Crops shrunk to ``probe_px`` and the labels the probe needs, for one split."""
    dataset = HandDataset(FreiHAND(root, split=split), crop_size=128, train=False)
    items = [dataset[i] for i in range(len(dataset))]
    keys = ("img", "joints_m", "mano_global_orient", "mano_hand_pose", "mano_betas")
    data = {k: torch.stack([item[k] for item in items]) for k in keys}
    data["img"] = F.interpolate(data["img"], size=probe_px, mode="area")
    return data


def run_variant(
    root: Path, scene: SceneConfig, args: argparse.Namespace
) -> dict[str, float | list[float]]:
    if not (root / "evaluation_xyz.json").exists():
        generate_dataset(root, args.n_train, args.n_eval, seed=args.seed, size_px=128,
                         workers=2, scene=scene)  # fmt: skip
    train, held_out = (load_split(root, s, args.probe_px) for s in ("training", "evaluation"))
    mano = procedural_mano()
    rows = torch.tensor(np.asarray(mano.hands_components)[:NUM_PCA], dtype=torch.float32)
    mean_pose = torch.tensor(np.asarray(mano.hands_mean), dtype=torch.float32)

    def coefficients(data: dict[str, torch.Tensor]) -> torch.Tensor:
        return torch.linalg.lstsq(rows.T, (data["mano_hand_pose"] - mean_pose).T).solution.T

    c_train, c_eval = coefficients(train), coefficients(held_out)
    mu, sd = c_train.mean(0), c_train.std(0)
    torch.manual_seed(args.seed)
    net = probe_net(NUM_PCA)
    optimiser = torch.optim.AdamW(net.parameters(), 1e-3, weight_decay=1e-4)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, 2e-3, total_steps=args.steps,
                                                   pct_start=0.15)  # fmt: skip
    target = (c_train - mu) / sd
    start = time.perf_counter()
    for _ in range(args.steps):
        index = torch.randint(0, len(target), (32,))
        loss = F.mse_loss(net(train["img"][index]), target[index])
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        schedule.step()
    seconds = time.perf_counter() - start
    net.eval()
    with torch.no_grad():
        predicted = torch.cat(
            [net(held_out["img"][i : i + 100]) for i in range(0, len(c_eval), 100)]
        )
    predicted = predicted * sd + mu
    r2 = 1 - ((predicted - c_eval) ** 2).mean(0) / c_eval.var(0)
    explained = float((r2 * c_train.var(0)).sum() / c_train.var(0).sum())
    layer = HandLayer(mano, flat_hand_mean=True)

    def pa_mpjpe_mm(coeffs: torch.Tensor) -> float:
        with torch.no_grad():
            joints = layer.forward_axis_angle(
                held_out["mano_global_orient"], mean_pose + coeffs @ rows, held_out["mano_betas"]
            ).joints_m
        gt = held_out["joints_m"] - held_out["joints_m"][:, :1]
        joints = joints - joints[:, :1]
        return float(
            pose_metrics(gt.double().numpy(), joints.double().numpy())["metrics"]["pa_mpjpe_mm"]
        )

    return {
        "r2_top3": [round(float(v), 2) for v in r2[:3]],
        "explained": round(explained, 3),
        "pa_probe_mm": round(pa_mpjpe_mm(predicted), 2),
        "pa_constant_mm": round(pa_mpjpe_mm(mu.expand_as(c_eval)), 2),
        "train_s": round(seconds, 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", default="runs/probe", help="folder for the rendered variants")
    parser.add_argument("--out", default=None, help="markdown file to write the table to")
    parser.add_argument("--n-train", type=int, default=3000)
    parser.add_argument("--n-eval", type=int, default=300)
    parser.add_argument("--probe-px", type=int, default=64)
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(2)
    load = os.getloadavg()[0]
    lines = [
        "| Data (SceneConfig) | R^2 of coefficients 1-3 | pose variance explained |"
        " PA-MPJPE probe / constant (mm) | ratio | training s |",
        "|---|---|---|---|---|---|",
    ]
    for k, (name, scene) in enumerate(VARIANTS.items()):
        result = run_variant(Path(args.work) / f"variant{k}", scene, args)
        ratio = result["pa_probe_mm"] / result["pa_constant_mm"]
        lines.append(
            f"| {name}: `{scene.describe()}` | {result['r2_top3']} | {result['explained']:.3f} |"
            f" {result['pa_probe_mm']} / {result['pa_constant_mm']} | {ratio:.2f} |"
            f" {result['train_s']} |"
        )
        print(lines[-1], flush=True)
    command = " ".join(["python", "benchmarks/probe_learnability.py", *sys.argv[1:]])
    header = (
        f"# Learnability probe\n\nCommand: `{command}`\n\n"
        f"Machine: {platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__}; load"
        f" {load:.1f} at the start. {args.n_train} training / {args.n_eval} held-out hands per"
        f" variant at 128 px, probe input {args.probe_px} px, {args.steps} steps of 32, seed"
        f" {args.seed}.\n\n"
    )
    text = header + "\n".join(lines) + "\n"
    if args.out:
        with atomic_open(args.out, "w") as handle:
            handle.write(text)
    print(text)


if __name__ == "__main__":
    main()
