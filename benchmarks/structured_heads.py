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
Candidates already trained in OUT are read back, not retrained. ``--seed S`` retrains the
references (Deterministic, Diagonal, Full) and the recommended head at fine-tune seed ``S`` on
the same data and features (as ``seedS_<name>``) and prints their rows::

    .venv/bin/python benchmarks/structured_heads.py --out runs/demo --seed 1
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from handuq.demo.layout import DemoLayout, eval_dataset, load_predictions
from handuq.demo.presets import Variant, get_demo_preset
from handuq.demo.run import evaluate_stage, train_stage, variant_config
from handuq.evaluation.correlation import FINGERTIPS
from handuq.evaluation.uncertainty import (
    CORRELATION_JOINTS,
    area_under,
    joint_errors_mm,
    pool,
    sparsification_curve,
)
from handuq.models.checkpoint import load_model
from handuq.topology import JOINT_PARENTS, OUT_DIM
from handuq.uncertainty.parameter_table import measured_count

STOP = (("nll", "exact"), ("uncertainty_pose_gradient", False))
CANDIDATES: tuple[Variant, ...] = (
    Variant("cand_ours_exact_stop", "ours", loss=STOP, label="Ours, exact NLL, pose grad. stopped"),
    Variant("cand_low_rank_4", "low_rank", loss=STOP, label="Low rank (R = 4) + diagonal"),
    Variant("cand_low_rank_16", "low_rank_16", loss=STOP, label="Low rank (R = 16) + diagonal"),
    Variant("cand_tree_pose_stopped", "kinematic_tree", loss=STOP,
            label="Kinematic tree, pose grad. stopped"),
    Variant("kinematic_tree", "kinematic_tree", loss=(("nll", "exact"),), label="Kinematic tree"),
    Variant("cand_mano_tangent", "mano_tangent", loss=(("nll", "exact"),),
            label="MANO tangent, tree scale"),
    Variant("cand_mano_tangent_full", "mano_tangent_full", loss=(("nll", "exact"),),
            label="MANO tangent, dense scale"),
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
          "AUSC, AUSE (joints 1-20)", "draws' bone spread (mm)", "params / Diagonal")  # fmt: skip


SEEDED = (  # what --seed S retrains, as seedS_<name>: the references and the recommended head
    Variant("deterministic", "deterministic"),
    Variant("diagonal", "diagonal"),
    Variant("full", "full"),
    Variant("kinematic_tree", "kinematic_tree", loss=(("nll", "exact"),)),
    Variant("cand_mano_tangent", "mano_tangent", loss=(("nll", "exact"),)),
)
DRAWS = 32  # draws per held-out hand for the bone-length spread


def _bone_lengths_mm(joints_m: torch.Tensor) -> torch.Tensor:
    """``(..., 21, 3)`` -> ``(..., 20)`` bone lengths (mm)."""
    bones = [(p, c) for c, p in enumerate(JOINT_PARENTS) if p >= 0]
    return 1000 * torch.stack([(joints_m[..., c, :] - joints_m[..., p, :]).norm(dim=-1)
                               for p, c in bones], dim=-1)  # fmt: skip


def draw_bone_spread_mm(layout: DemoLayout, name: str) -> tuple[float, float]:
    """The bone lengths' std over :data:`DRAWS` draws of one prediction (mm, mean over bones
    and held-out hands) for ``name``'s checkpoint, and that of the true hands across the
    held-out set: draws of the joints' Gaussian, or whole MANO hands for a head that has them
    (:meth:`ManoTangentGaussian.hands`)."""
    model = load_model(layout.checkpoint(name)).eval()
    dataset = eval_dataset(layout.data, model.crop_size)
    loader = DataLoader(dataset, batch_size=32)
    spreads, truths = [], []
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for batch in loader:
            dist = model(batch["img"]).distribution
            if hasattr(dist, "hands"):
                draws = dist.hands((DRAWS,), generator=gen)[0]
            else:
                draws = dist.rsample((DRAWS,), generator=gen)
            spreads.append(_bone_lengths_mm(draws.double()).std(0))
            truths.append(_bone_lengths_mm(batch["joints_m"].double()))
    truth = torch.cat(truths).std(0).mean()
    return float(torch.cat(spreads).mean()), float(truth)


def residual_correlations(layout: DemoLayout, name: str = "diagonal") -> tuple[float, float]:
    """Mean Pearson correlation, same axis, of ``name``'s wrist-relative residuals: of a joint
    and its parent (parents other than the wrist), and of two fingertips."""
    arrays = load_predictions(layout, name)
    pred, gt = arrays["joints_m"], arrays["gt_joints_m"]
    r = (pred - pred[:, :1]) - (gt - gt[:, :1])
    pairs = [(p, c) for c, p in enumerate(JOINT_PARENTS) if p > 0]
    tips = [(a, b) for i, a in enumerate(FINGERTIPS) for b in FINGERTIPS[i + 1 :]]
    return tuple(
        float(
            np.mean([np.corrcoef(r[:, a, x], r[:, b, x])[0, 1] for a, b in group for x in range(3)])
        )  # fmt: skip
        for group in (pairs, tips)
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="a finished quick demo folder")
    parser.add_argument(
        "--seed", type=int, default=0,
        help="another fine-tune seed: retrain the references and the recommended head as "
        "seedS_<name> in OUT (the data and features stay the demo's)",
    )  # fmt: skip
    parser.add_argument("--train-only", action="store_true", help="train, do not evaluate")
    parser.add_argument(
        "--only", default="", help="comma-separated candidate names: train and print these only"
    )
    args = parser.parse_args()
    preset = get_demo_preset("quick")
    layout = DemoLayout(args.out)
    if args.seed == 0:
        variants = CANDIDATES
    else:
        variants = tuple(replace(v, name=f"seed{args.seed}_{v.name}") for v in SEEDED)
    if args.only:
        wanted = args.only.split(",")
        variants = tuple(v for v in variants if v.name.removeprefix(f"seed{args.seed}_") in wanted)
    for variant in variants:
        config = variant_config(
            variant, preset, layout.data, layout.features, args.seed, None, False
        )
        train_stage(config, layout.run_dir(variant.name), layout.checkpoint(variant.name))
    if args.train_only:
        return
    names = (
        (*REFERENCES, *(v.name for v in variants)) if args.seed == 0 else [v.name for v in variants]
    )
    metrics = {v: evaluate_stage(layout, v, preset, args.seed, False) for v in names}
    heads = {**{v: v for v in REFERENCES}, "ours_exact_nll": "ours"}
    labels = {v: v for v in REFERENCES}
    for v in variants:
        heads[v.name], labels[v.name] = v.head, v.display if args.seed == 0 else v.name
    diagonal = metrics["diagonal" if args.seed == 0 else f"seed{args.seed}_diagonal"]
    print("| " + " | ".join(HEADER) + " |")
    print("|" + "---|" * len(HEADER))
    for name, values in metrics.items():
        cells = row(name, labels[name], heads[name], values, diagonal)
        below = ausc_ause_below_wrist(layout, name)
        cells.insert(-1, "-" if below is None else f"{below[0]:.1f}, {below[1]:.1f}")
        spread = None
        if heads[name] != "deterministic":
            spread, truth = draw_bone_spread_mm(layout, name)
        cells.insert(-1, _cell(spread, 2))
        print("| " + " | ".join(cells) + " |")
    print(f"The held-out hands' true bone lengths spread by {truth:.2f} mm")
    if args.seed == 0:
        bones, tips = residual_correlations(layout)
        print(f"Diagonal's residuals: joint and parent correlate {bones:.2f},"
              f" fingertips {tips:.2f}")  # fmt: skip


if __name__ == "__main__":
    main()
