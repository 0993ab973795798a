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
from handuq.evaluation.correlation import FINGERTIPS, bone_lengths_m
from handuq.evaluation.pose import M_TO_MM
from handuq.evaluation.uncertainty import (
    CORRELATION_JOINTS,
    area_under,
    joint_errors_mm,
    pool,
    sparsification_curve,
)
from handuq.evaluation.vertices import vertex_blocks, vertex_metrics, vertex_residual_m
from handuq.hand.tangent import TANGENT_DIM
from handuq.models.checkpoint import load_model
from handuq.topology import JOINT_PARENTS, OUT_DIM
from handuq.uncertainty.gaussian import diagonal_blocks
from handuq.uncertainty.heads.mano_tangent import (
    LINEAR_MAX_STD_RAD,
    STATE_DIM,
    ManoTangentGaussian,
    state_factor,
)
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
    Variant("cand_mano_tangent_energy", "mano_tangent", loss=(("nll", "energy"),),
            label="MANO tangent, tree scale, energy score"),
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
          "AUSC, AUSE (joints 1-20)", "draws' bone spread (mm)", "cov@95 vertices",
          "NLL mesh", "params / Diagonal")  # fmt: skip


SEEDED = (  # what --seed S retrains, as seedS_<name>: the references and the recommended head
    Variant("deterministic", "deterministic"),
    Variant("diagonal", "diagonal"),
    Variant("full", "full"),
    Variant("kinematic_tree", "kinematic_tree", loss=(("nll", "exact"),)),
    Variant("cand_mano_tangent", "mano_tangent", loss=(("nll", "exact"),)),
)
DRAWS = 32  # draws per held-out hand for the bone-length spread
CHI2_3_95 = 7.814727903251178  # chi2(3).ppf(0.95)


def held_out_draws(layout: DemoLayout, name: str) -> dict[str, float]:
    """One pass of ``name``'s checkpoint over the held-out hands: the bone lengths' std over
    :data:`DRAWS` draws of one prediction (mm, mean over bones and hands; draws of the joints'
    Gaussian, or whole MANO hands for a head that has them), the true hands' across the set,
    and for a MANO tangent head its vertex metrics (:func:`vertex_metrics`) and the share of
    hands whose moments are drawn (a rotation std above :data:`LINEAR_MAX_STD_RAD`)."""
    model = load_model(layout.checkpoint(name)).eval()
    loader = DataLoader(eval_dataset(layout.data, model.crop_size), batch_size=32)
    gen = torch.Generator().manual_seed(0)
    spreads, truths, residuals, blocks, factors, noises, stds = [], [], [], [], [], [], []
    gaps: dict[str, float] = {}
    with torch.no_grad():
        for batch in loader:
            out = model(batch["img"])
            dist = out.distribution
            if isinstance(dist, ManoTangentGaussian):
                draws = dist.hands((DRAWS,), generator=gen)[0]
                mesh = dist.to(torch.float64).vertex_gaussian()
                residuals.append(
                    vertex_residual_m(
                        batch["vertices_m"].numpy(),
                        batch["joints_m"].numpy(),
                        out.vertices_m.numpy(),
                        out.joints_m.numpy(),
                    )
                )
                factor, noise = mesh.cov_factor.numpy(), mesh.log_var[:, 0].exp().numpy()
                blocks.append(vertex_blocks(factor, noise))
                factors.append(factor)
                noises.append(noise)
                scale = dist.tangent_scale[:, :48]
                stds.append(scale.square().sum(-1).amax(-1).sqrt())
                if not gaps:
                    gaps.update(moment_gaps(dist.to(torch.float64)))
            else:
                draws = dist.rsample((DRAWS,), generator=gen)
            spreads.append(M_TO_MM * bone_lengths_m(draws.double().numpy()).std(0, ddof=1))
            truths.append(M_TO_MM * bone_lengths_m(batch["joints_m"].double().numpy()))
    result = {
        "spread_mm": float(np.concatenate(spreads).mean()),
        "truth_mm": float(np.concatenate(truths).std(0, ddof=1).mean()),
    }
    if residuals:
        rank = max(f.shape[-1] for f in factors)
        padded = [np.pad(f, ((0, 0), (0, 0), (0, rank - f.shape[-1]))) for f in factors]
        vertices = vertex_metrics(np.concatenate(residuals), np.concatenate(blocks),
                                  np.concatenate(padded), np.concatenate(noises))  # fmt: skip
        rotation_std = torch.cat(stds)
        result.update(
            vertex_coverage=vertices["coverage"]["0.95"],
            vertex_calibration=vertices["calibration_error"],
            nll_mesh=vertices["nll_mesh"],
            vertex_ausc=vertices["ausc"],
            vertex_ause=vertices["ause"],
            vertex_rho=vertices["pearson_within_vertex"],
            drawn_share=float((rotation_std > LINEAR_MAX_STD_RAD).double().mean()),
            rotation_std_deg=float(torch.rad2deg(rotation_std).median()),
            **gaps,
        )
    return result


def moment_gaps(dist: ManoTangentGaussian, draws: int = 2000) -> dict[str, float]:
    """The moments the head uses and its linearisation against :data:`draws` fresh draws
    through MANO, at the predicted levels of one batch of held-out hands: the median over
    hands of each trace over the draws' (second moment about the predicted hand), and the
    share of the draws (with the joint noise) inside each one's per-joint 95 % ellipsoid."""
    pose, scale, batch = dist.pose.to(torch.float64), dist.tangent_scale, dist.batch_size
    eps = torch.randn(draws, batch, STATE_DIM, generator=torch.Generator().manual_seed(1),
                      dtype=torch.float64)  # fmt: skip
    state = torch.einsum("bij,sbj->sbi", scale, eps).flatten(0, 1)
    moved = pose.repeat(draws).moved_joints(state[:, :TANGENT_DIM]) + state[:, None, TANGENT_DIM:]
    centre = pose.moved_joints(torch.zeros(batch, TANGENT_DIM, dtype=torch.float64))
    offsets = moved.reshape(draws, batch, -1) - centre.flatten(1)  # (S, B, 63)
    second = torch.einsum("sbi,sbj->bij", offsets, offsets) / draws
    noise = dist.log_var.exp()
    noisy = offsets + noise.sqrt() * torch.randn(
        offsets.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(2)
    )
    linear = state_factor(pose, scale, linear_only=True)
    result = {}
    for label, factor in (("used", dist.joint_factor), ("linear", linear)):
        cov = factor @ factor.mT
        ratio = torch.diagonal(cov, dim1=-2, dim2=-1).sum(-1) / torch.diagonal(
            second, dim1=-2, dim2=-1).sum(-1)  # fmt: skip
        result[f"trace_{label}_over_draws"] = float(ratio.median())
        blocks = diagonal_blocks(cov + torch.diag_embed(noise))  # (B, 21, 3, 3)
        chol = torch.linalg.cholesky(blocks)
        per_joint = noisy.reshape(draws, batch, 21, 3, 1)
        z = torch.linalg.solve_triangular(chol, per_joint, upper=False).squeeze(-1)
        inside = z.square().sum(-1) <= CHI2_3_95
        result[f"draws_in_{label}_95"] = float(inside[..., 1:].double().mean())
    return result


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
    references = [r for r in REFERENCES if layout.checkpoint(r).is_file()]
    names = (
        (*references, *(v.name for v in variants)) if args.seed == 0 else [v.name for v in variants]
    )
    metrics = {v: evaluate_stage(layout, v, preset, args.seed, False) for v in names}
    heads = {**{v: v for v in REFERENCES}, "ours_exact_nll": "ours"}
    labels = {v: v for v in REFERENCES}
    for v in variants:
        heads[v.name], labels[v.name] = v.head, v.display if args.seed == 0 else v.name
    diagonal = metrics["diagonal" if args.seed == 0 else f"seed{args.seed}_diagonal"]
    truth, mesh_notes = float("nan"), []
    print("| " + " | ".join(HEADER) + " |")
    print("|" + "---|" * len(HEADER))
    for name, values in metrics.items():
        cells = row(name, labels[name], heads[name], values, diagonal)
        below = ausc_ause_below_wrist(layout, name)
        cells.insert(-1, "-" if below is None else f"{below[0]:.1f}, {below[1]:.1f}")
        draws = {} if heads[name] == "deterministic" else held_out_draws(layout, name)
        cells.insert(-1, _cell(draws.get("spread_mm"), 2))
        cells.insert(-1, _cell(draws.get("vertex_coverage"), 3))
        cells.insert(-1, _cell(draws.get("nll_mesh"), 0))
        print("| " + " | ".join(cells) + " |")
        truth = draws.get("truth_mm", truth)
        if "drawn_share" in draws:
            mesh_notes.append(f"{labels[name]}: " + ", ".join(
                f"{key} {value:.3f}" for key, value in draws.items()))  # fmt: skip
    print(f"The held-out hands' true bone lengths spread by {truth:.2f} mm")
    for note in mesh_notes:
        print(note)
    if args.seed == 0:
        bones, tips = residual_correlations(layout)
        print(f"Diagonal's residuals: joint and parent correlate {bones:.2f},"
              f" fingertips {tips:.2f}")  # fmt: skip


if __name__ == "__main__":
    main()
