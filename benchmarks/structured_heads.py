"""Correlation-aware heads side by side on the quick demo's cached features and held-out hands.

Run from the repository root on the folder of a finished ``make demo`` (its data, backbone
features and Diagonal / Deterministic variants are reused; each candidate is fine-tuned and
evaluated into the same folder, as the demo's own variants are)::

    .venv/bin/python benchmarks/structured_heads.py --out runs/demo

Prints one Markdown table: for every candidate and the demo's reference variants, the pose
errors, the NLL of the 20 root-relative joints under the full covariance, the per-joint and
derived-quantity (bone and fingertip vectors) 95 % coverage, the bone vectors' sqrt(det)
against Diagonal's, Pearson's rho within joints, the paper's AUSC and AUSE (all 21 joints, and
joints 1-20 only), and the head's parameters against Diagonal's.
Candidates already trained in OUT are read back, not retrained.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from handuq.demo.layout import DemoLayout, load_predictions
from handuq.demo.presets import Variant, get_demo_preset
from handuq.demo.run import evaluate_stage, train_stage, variant_config
from handuq.evaluation.uncertainty import (
    CORRELATION_JOINTS,
    area_under,
    joint_errors_mm,
    pool,
    sparsification_curve,
)
from handuq.topology import OUT_DIM
from handuq.uncertainty.parameter_table import measured_count

STOP = (("nll", "exact"), ("uncertainty_pose_gradient", False))
CANDIDATES: tuple[Variant, ...] = (
    Variant("cand_ours_exact_stop", "ours", loss=STOP, label="Ours, exact NLL, pose grad. stopped"),
    Variant("cand_low_rank_4", "low_rank", loss=STOP),
    Variant("cand_low_rank_16", "low_rank_16", loss=STOP),
    Variant("cand_tree_pose_stopped", "kinematic_tree", loss=STOP,
            label="Kinematic tree, pose grad. stopped"),
    Variant("kinematic_tree", "kinematic_tree", loss=(("nll", "exact"),)),
)  # fmt: skip
REFERENCES = ("deterministic", "diagonal", "full", "ours", "ours_exact_nll")


def _cell(value: object, digits: int) -> str:
    return "-" if value is None else f"{float(value):.{digits}f}"


def ausc_ause_below_wrist(layout: DemoLayout, name: str) -> tuple[float, float] | None:
    """The paper's AUSC and AUSE over joints 1-20 only: the protocol pools all 21, the wrist
    among them, whose root-aligned error is zero."""
    arrays = load_predictions(layout, name)
    if "joint_cov_m2" not in arrays:
        return None
    error = pool(joint_errors_mm(arrays["gt_joints_m"], arrays["joints_m"]), CORRELATION_JOINTS)
    trace = pool(np.trace(arrays["joint_cov_m2"], axis1=-2, axis2=-1), CORRELATION_JOINTS)
    ausc = area_under(sparsification_curve(error, trace))
    return ausc, ausc - area_under(sparsification_curve(error, error))


def row(name: str, label: str, head: str, metrics: dict, diagonal: dict) -> list[str]:
    """One table row of ``metrics`` (``metrics.json`` of the variant), ratios to Diagonal's."""
    corr = metrics.get("correlation") or {}
    derived = corr.get("derived", {})
    bones, tips = derived.get("bones", {}), derived.get("fingertips", {})
    reference = (diagonal.get("correlation") or {}).get("derived", {}).get("bones", {})
    ratio = None
    if bones.get("sharpness_sqrt_det") and reference.get("sharpness_sqrt_det"):
        ratio = bones["sharpness_sqrt_det"] / reference["sharpness_sqrt_det"]
    params = measured_count(head, 1024, OUT_DIM) / measured_count("diagonal", 1024, OUT_DIM)
    return [
        label,
        _cell(metrics.get("pa_mpjpe_mm"), 2),
        _cell(metrics.get("mpjpe_mm"), 2),
        _cell(corr.get("nll_full"), 1),
        _cell((metrics.get("coverage") or {}).get("0.95"), 3),
        _cell((bones.get("coverage") or {}).get("0.95"), 3),
        _cell((tips.get("coverage") or {}).get("0.95"), 3),
        _cell(ratio, 2),
        _cell(metrics.get("pearson_within_joint"), 3),
        _cell(metrics.get("ausc"), 1),
        _cell(metrics.get("ause"), 1),
        _cell(params, 2) if head != "deterministic" else "-",
    ]


HEADER = ("Head", "PA-MPJPE", "RR-MPJPE", "NLL full", "cov@95 joints", "cov@95 bones",
          "cov@95 tips", "bone sqrt det / Diagonal", "rho within joints", "AUSC", "AUSE",
          "AUSC, AUSE (joints 1-20)", "params / Diagonal")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="a finished quick demo folder")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--train-only", action="store_true", help="train, do not evaluate")
    args = parser.parse_args()
    preset = get_demo_preset("quick")
    layout = DemoLayout(args.out)
    for variant in CANDIDATES:
        config = variant_config(
            variant, preset, layout.data, layout.features, args.seed, None, False
        )
        train_stage(config, layout.run_dir(variant.name), layout.checkpoint(variant.name))
    if args.train_only:
        return
    metrics = {
        v: evaluate_stage(layout, v, preset, args.seed, False)
        for v in (*REFERENCES, *(c.name for c in CANDIDATES))
    }
    heads = {**{v: v for v in REFERENCES}, "ours_exact_nll": "ours"}
    labels = {v: v for v in REFERENCES}
    for c in CANDIDATES:
        heads[c.name], labels[c.name] = c.head, c.display
    print("| " + " | ".join(HEADER) + " |")
    print("|" + "---|" * len(HEADER))
    for name, values in metrics.items():
        cells = row(name, labels[name], heads[name], values, metrics["diagonal"])
        below = ausc_ause_below_wrist(layout, name)
        cells.insert(-1, "-" if below is None else f"{below[0]:.1f}, {below[1]:.1f}")
        print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
