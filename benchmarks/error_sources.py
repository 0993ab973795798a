"""Where a demo run's remaining pose error comes from, read from its saved predictions.

Run from the repository root on a finished demo folder::

    .venv/bin/python benchmarks/error_sources.py runs/demo

It reads ``OUT/eval/deterministic/predictions.npz`` and ``OUT/eval/diagonal/predictions.npz``
(held-out hands of the synthetic data, with the generator's side labels) and prints, as
Markdown: the deterministic model's PA-MPJPE on clean and on corrupted images and the RMS of
its Procrustes-aligned error along the camera's x, y and z axes next to the Procrustes-mean
constant's; then Pearson's rho within joints (root-aligned error, the demo's uncertainty
metric) of Diagonal's predicted uncertainty and of three oracle scores that read the ground
truth: the joint's occlusion (1 - visibility), the image's corruption severity, and the
distance of the true root-relative joint from its mean over the held-out hands; last, the same
rho of Diagonal's predicted uncertainty with its error under three alignments: the wrists
matched (the protocol's), the centroids matched (the translation the uncertainty loss takes
out, :func:`handuq.training.module.uncertainty_target`), and the wrists matched and then the
best rotation about the wrist.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from handuq.evaluation.align import procrustes_align
from handuq.evaluation.pose import M_TO_MM, point_errors
from handuq.evaluation.uncertainty import joint_errors_mm, pearson_within_joint


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("demo", type=Path, help="a finished demo output folder")
    args = parser.parse_args()
    det = np.load(args.demo / "eval" / "deterministic" / "predictions.npz")
    diag = np.load(args.demo / "eval" / "diagonal" / "predictions.npz")
    gt_m, pred_m = det["gt_joints_m"], det["joints_m"]
    severity = det["extra_severity"]

    delta_mm = (procrustes_align(gt_m, pred_m) - gt_m) * M_TO_MM
    constant = np.broadcast_to(gt_m.mean(0), gt_m.shape)
    delta_constant_mm = (procrustes_align(gt_m, constant) - gt_m) * M_TO_MM
    clean = severity == 0
    print(f"Held-out hands: {len(gt_m)} ({int(clean.sum())} clean images).\n")
    print("| | PA-MPJPE, clean (mm) | PA-MPJPE, corrupted (mm) | RMS x | RMS y | RMS z (depth) |")
    print("|---|---|---|---|---|---|")
    for label, delta in (
        ("deterministic", delta_mm),
        ("Procrustes-mean constant", delta_constant_mm),
    ):
        pa = np.linalg.norm(delta, axis=-1).mean(1)
        rms = np.sqrt((delta**2).mean((0, 1)))
        print(f"| {label} | {pa[clean].mean():.2f} | {pa[~clean].mean():.2f} | "
              + " | ".join(f"{v:.2f}" for v in rms) + " |")  # fmt: skip

    error_mm = joint_errors_mm(diag["gt_joints_m"], diag["joints_m"], "root")
    root_relative = gt_m - gt_m[:, :1]
    scores = {
        "Diagonal's predicted uncertainty (trace)": np.trace(
            diag["joint_cov_m2"], axis1=-2, axis2=-1
        ),
        "oracle: occlusion (1 - visibility)": 1.0 - diag["extra_visibility"],
        "oracle: corruption severity": np.repeat(diag["extra_severity"][:, None], 21, 1),
        "oracle: distance of the true joint from its mean": np.linalg.norm(
            root_relative - root_relative.mean(0), axis=-1
        ),
    }
    print("\n| score | rho within joints with Diagonal's root-aligned error |")
    print("|---|---|")
    for label, score in scores.items():
        print(f"| {label} | {pearson_within_joint(error_mm, score):.3f} |")

    trace = scores["Diagonal's predicted uncertainty (trace)"]
    gt_d, pred_d = diag["gt_joints_m"], diag["joints_m"]
    gt_centred, pred_centred = (
        gt_d - gt_d.mean(1, keepdims=True),
        pred_d - pred_d.mean(1, keepdims=True),
    )
    gt_rooted, pred_rooted = gt_d - gt_d[:, :1], pred_d - pred_d[:, :1]
    errors_mm = {
        "wrists matched (the protocol's root alignment)": error_mm,
        "centroids matched (the target of the uncertainty loss)": M_TO_MM
        * point_errors(gt_centred, pred_centred),
        "wrists matched, then the best rotation about the wrist": M_TO_MM
        * point_errors(gt_rooted, _rotated_onto(gt_rooted, pred_rooted)),
    }
    print("\n| Diagonal's error, aligned with | mean error, joints 1-20 (mm) "
          "| rho within joints with its predicted uncertainty |")  # fmt: skip
    print("|---|---|---|")
    for label, error in errors_mm.items():
        print(f"| {label} | {error[:, 1:].mean():.2f} | {pearson_within_joint(error, trace):.3f} |")


def _rotated_onto(gt_m: np.ndarray, pred_m: np.ndarray) -> np.ndarray:
    """``pred_m (N, 21, 3)`` turned about the origin by the rotation (no reflection) that
    brings it closest to ``gt_m`` in the least-squares sense (Kabsch)."""
    u, _, vt = np.linalg.svd(np.einsum("nki,nkj->nij", pred_m, gt_m))
    sign = np.sign(np.linalg.det(np.einsum("nij,njk->nik", u, vt)))
    vt[:, -1] *= sign[:, None]
    rotation = np.einsum("nij,njk->nik", u, vt)  # pred @ rotation ~ gt
    return pred_m @ rotation


if __name__ == "__main__":
    main()
