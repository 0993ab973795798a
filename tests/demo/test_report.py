"""The demo's report: its template's sections, the paper's claims, the per-joint constant."""

import re
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from handuq.demo.layout import DemoResult, GateResult
from handuq.demo.presets import SHIPPED_BACKBONE, VARIANTS, get_demo_preset
from handuq.demo.report import claims, per_joint_constant_pearson, render_report
from handuq.weights import manifest

SECTIONS = [
    "The paper's claims on this run",
    "Table 1: parameters of each head (d_f = 1024, d_o = 63)",
    "Table 2: uncertainty estimation",
    "Table 3: 3D hand pose estimation",
    "Tables 4 and 5: ablation without the linear layer",
    "Table 7: number of samples N",
    "Calibration (beyond the paper)",
    "Where correlation pays (beyond the paper)",
    "Visible and occluded joints (synthetic side labels)",
    "Hands in video",
    "Quality gates",
    "Figures",
    "Stage times (s)",
]


def _metrics(rng: np.random.Generator, uncertainty: bool) -> dict:
    pose = {k: float(rng.uniform(5, 20)) for k in ("pa_mpjpe_mm", "pa_mpvpe_mm", "mpjpe_mm")}
    pose |= {k: float(rng.uniform()) for k in ("f_at_5mm", "f_at_15mm", "auc_j", "auc_v")}
    if not uncertainty:
        return pose
    calibration = {"nll": 300.0, "coverage": {"0.68": 0.7, "0.95": 0.9}, "calibration_error": 0.1}
    keys = ("ausc", "ause", "pearson", "spearman", "pearson_within_joint")
    return pose | {
        **{k: float(rng.uniform()) for k in keys},
        "ci": {"ausc": [1.0, 2.0], "pearson": [0.1, 0.2]},
        **calibration,
        "recalibration": {"before": calibration, "after_global": calibration,
                          "after_per_joint": calibration, "scale": 0.5},
    }  # fmt: skip


def _result(out: Path, with_manifest: bool = True) -> DemoResult:
    rng = np.random.default_rng(0)
    metrics = {v.name: _metrics(rng, v.head != "deterministic") for v in VARIANTS}
    baselines = {"mean_pose_pa_mpjpe_mm": 17.0, "mean_pose_mpjpe_mm": 26.0,
                 "procrustes_mean_pa_mpjpe_mm": 17.5}  # fmt: skip
    gates = [GateResult("diagonal rho within joints", 0.04, 0.3, False, ">= 0.3")]
    return DemoResult(out, get_demo_preset("tiny"), metrics, baselines, gates,
                      {"data": 2.0, "total": 148.5},
                      manifest(SHIPPED_BACKBONE) if with_manifest else None)  # fmt: skip


def test_the_report_template_fills_every_section(tmp_path):
    """Catches: a section or a placeholder lost from the template ``report.md``."""
    figures = {"PCK curves": "figures/pck.png"}
    report = render_report(_result(tmp_path), 3, "handuq demo --preset tiny", figures)
    assert re.findall(r"^## (.*)$", report, re.M) == SECTIONS
    assert "$" not in report and report.endswith("| total | 148.5 |\n")
    assert report.startswith("# handuq demo report (preset `tiny`)\n\nProduced by `handuq demo")
    assert "with seed 3 on" in report and "in 148 s." in report
    assert f"fine-tuned from the backbone `{SHIPPED_BACKBONE}` with the backbone frozen" in report
    shipped = manifest(SHIPPED_BACKBONE)
    hands = sum(stage["distinct_hands_seen"] for stage in shipped["stages"])
    assert (f"The backbone `{SHIPPED_BACKBONE}` was pre-trained for {shipped['total_steps']} steps"
            f" in {len(shipped['stages'])} stage(s) on {hands} distinct") in report  # fmt: skip
    assert "| FreiHAND-like views |" in report
    assert "\n\n![PCK curves](figures/pck.png)\n\n## Stage times (s)\n" in report
    for variant in VARIANTS:
        assert f"| {variant.display} |" in report
    without = render_report(_result(tmp_path, with_manifest=False), 3, "", {})
    assert "The backbone `" not in without and "FreiHAND-like views" not in without
    assert "## Figures\n\n## Stage times (s)\n" in without
    assert re.findall(r"^## (.*)$", without, re.M) == SECTIONS


def test_per_joint_constant_pearson_by_hand(demo_out):
    with np.load(demo_out / "eval" / "diagonal" / "predictions.npz") as data:
        pred, gt, cov = data["joints_m"], data["gt_joints_m"], data["joint_cov_m2"]
    error = np.linalg.norm((pred - pred[:, :1]) - (gt - gt[:, :1]), axis=-1) * 1000.0
    level = np.trace(cov, axis1=-2, axis2=-1).mean(axis=0)  # (21,) per-joint mean
    pooled_e = error[:, 1:].T.ravel()
    pooled_u = np.repeat(level[1:], len(error))
    expected = stats.pearsonr(pooled_e, pooled_u).statistic
    assert per_joint_constant_pearson(demo_out, "diagonal") == pytest.approx(expected, rel=1e-9)
    assert per_joint_constant_pearson(demo_out, "deterministic") is None  # no covariance
    report = (demo_out / "report.md").read_text()
    assert f"scores a pooled rho of {expected:.3f}" in report and "ρ within joints ↑" in report


def test_claims_compare_our_numbers():
    row = {"ausc": 600.0, "ause": 40.0, "pearson": 0.6, "pa_mpjpe_mm": 6.0}
    worse = {"ausc": 650.0, "ause": 50.0, "pearson": 0.4, "pa_mpjpe_mm": 6.0}
    metrics = {"ours": row, "diagonal": worse, "full": dict(worse, pearson=0.7)}
    verdicts = {c: h for c, _, h in claims(metrics)}
    table2 = next(c for c in verdicts if "Table 2" in c)
    assert verdicts[table2] is False  # Full's Pearson is higher
    assert next(h for c, h in verdicts.items() if "Table 4" in c) is None  # ablation not run


def test_the_main_tables_list_every_main_head_of_the_study(tmp_path):
    """Tables 2 and 3 hold every head of the study with an uncertainty that is not an
    ablation, the registry's recommended one included, and no ablation."""
    from handuq.demo.presets import MAIN_HEADS, RECOMMENDED, STUDY_HEADS
    from handuq.uncertainty.heads import HEADS

    assert RECOMMENDED in MAIN_HEADS
    assert set(MAIN_HEADS) == {
        v.name for v in STUDY_HEADS if HEADS[v.head].predicts_uncertainty and not v.ablation
    }
    labels = {v.name: v.display for v in STUDY_HEADS}
    report = render_report(_result(tmp_path), 3, "", {})
    table_2 = report.split("## Table 2")[1].split("## Table 3")[0]
    table_3 = report.split("## Table 3")[1].split("## Tables 4 and 5")[0]
    for kind in MAIN_HEADS:
        assert f"| {labels[kind]} |" in table_2 and f"| {labels[kind]} |" in table_3
    assert f"| {labels['ours_wo_linear']} |" not in table_2
