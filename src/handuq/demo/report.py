"""The demo's ``report.md``: the paper's tables from this run's numbers, and its figures.

Every number is read from ``OUT/eval/<variant>/metrics.json`` of the same run; the report names
the command and seed that produced it and compares each of the paper's claims with our result.
"""

from __future__ import annotations

import math
import platform
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from handuq.commands.params import table_rows
from handuq.demo.presets import VARIANTS
from handuq.fileio import atomic_open, write_json
from handuq.topology import OUT_DIM
from handuq.uncertainty.losses import LAMBDA_MSE, LAMBDA_NLL

if TYPE_CHECKING:
    from handuq.demo.run import DemoResult

__all__ = ["claims", "markdown_table", "write_report"]

_BY_NAME = {v.name: v for v in VARIANTS}
PAPER_TABLE_2 = {  # FreiHAND: AUSC, AUSE, Pearson (paper Table 2)
    "diagonal": (655, 54.6, 0.393),
    "full": (648, 47.6, 0.453),
    "ours": (642, 42.2, 0.569),
}


def _fmt(value: object, digits: int = 3) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        if not math.isfinite(value):
            return str(value)
        return f"{value:.{digits}f}"
    return str(value)


def _ci(metrics: dict, key: str, digits: int) -> str:
    """``value [lo, hi]`` with the bootstrap interval when there is one."""
    value = metrics.get(key)
    interval = metrics.get("ci", {}).get(key)
    text = _fmt(value, digits)
    if isinstance(interval, list) and len(interval) == 2:
        text += f" [{_fmt(interval[0], digits)}, {_fmt(interval[1], digits)}]"
    return text


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def _label(name: str) -> str:
    return _BY_NAME[name].display if name in _BY_NAME else name


def _uncertainty_rows(metrics: dict[str, dict], names: Sequence[str]) -> list[list[str]]:
    return [
        [
            _label(n),
            _ci(metrics[n], "ausc", 1),
            _ci(metrics[n], "ause", 2),
            _ci(metrics[n], "pearson", 3),
            _ci(metrics[n], "spearman", 3),
            _ci(metrics[n], "pearson_within_joint", 3),
        ]
        for n in names
        if n in metrics
    ]


_UNCERTAINTY_HEADER = (
    "Method", "AUSC (lower)", "AUSE (lower)", "Pearson rho", "Spearman rho", "rho within joints",
)  # fmt: skip
_POSE_KEYS = (
    ("pa_mpjpe_mm", "PA-MPJPE (mm)", 2),
    ("pa_mpvpe_mm", "PA-MPVPE (mm)", 2),
    ("f_at_5mm", "F@5", 3),
    ("f_at_15mm", "F@15", 3),
    ("auc_j", "AUC_J", 3),
    ("auc_v", "AUC_V", 3),
    ("mpjpe_mm", "MPJPE (mm, root-rel.)", 2),
)


def _pose_rows(metrics: dict[str, dict], names: Sequence[str]) -> list[list[str]]:
    return [
        [_label(n), *(_fmt(metrics[n].get(k), d) for k, _, d in _POSE_KEYS)]
        for n in names
        if n in metrics
    ]


def _calibration_rows(metrics: dict[str, dict]) -> list[list[str]]:
    rows = []
    for name, m in metrics.items():
        recal = m.get("recalibration")
        if not recal:
            continue
        before, after = recal["before"], recal["after_global"]
        per_joint = recal["after_per_joint"]
        rows.append(
            [
                _label(name),
                _fmt(before["nll"], 1),
                _fmt(before["coverage"].get("0.68"), 3),
                _fmt(before["coverage"].get("0.95"), 3),
                _fmt(before["calibration_error"], 3),
                _fmt(recal["scale"], 3),
                _fmt(after["nll"], 1),
                _fmt(after["coverage"].get("0.68"), 3),
                _fmt(after["coverage"].get("0.95"), 3),
                _fmt(after["calibration_error"], 3),
                _fmt(per_joint["calibration_error"], 3),
            ]
        )
    return rows


_CALIBRATION_HEADER = (
    "Method", "NLL (nats/hand)", "cov@68%", "cov@95%", "cal. error", "fitted scale s",
    "NLL after", "cov@68% after", "cov@95% after", "cal. error after",
    "cal. error after (per joint)",
)  # fmt: skip


def _better(a: float, b: float, lower_is_better: bool) -> bool:
    return a < b if lower_is_better else a > b


def claims(metrics: dict[str, dict]) -> list[tuple[str, str, bool | None]]:
    """The paper's claims checked against this run: ``(claim, our numbers, holds)``."""
    results: list[tuple[str, str, bool | None]] = []

    def compare(claim: str, winner: str, others: Sequence[str]) -> None:
        if winner not in metrics or any(o not in metrics for o in others):
            results.append((claim, "not run", None))
            return
        checks, parts = [], []
        for key, lower in (("ausc", True), ("ause", True), ("pearson", False)):
            w = float(metrics[winner][key])
            vs = [float(metrics[o][key]) for o in others]
            checks.append(all(_better(w, v, lower) for v in vs))
            parts.append(f"{key} {w:.3g} vs " + ", ".join(f"{v:.3g}" for v in vs))
        results.append((claim, "; ".join(parts), all(checks)))

    compare("Ours beats Diagonal and Full on AUSC, AUSE and Pearson (Table 2)", "ours",
            ("diagonal", "full"))  # fmt: skip
    compare("The linear layer W improves uncertainty (Table 4)", "ours", ("ours_wo_linear",))
    compare("N = 25 samples beats N = 1 (Table 7)", "ours", ("ours_n1",))
    if "ours" in metrics and "deterministic" in metrics:
        ours = float(metrics["ours"]["pa_mpjpe_mm"])
        det = float(metrics["deterministic"]["pa_mpjpe_mm"])
        results.append(
            (
                "Uncertainty modelling keeps pose accuracy: Ours within 5 % of Deterministic "
                "PA-MPJPE (Table 3)",
                f"{ours:.2f} mm vs {det:.2f} mm",
                ours <= 1.05 * det,
            )
        )
    return results


def _head_parameter_rows() -> list[list[str]]:
    return [
        [r.kind, r.formula, f"{r.paper_count / 1e6:.3f}M", f"{r.measured_count / 1e6:.3f}M", r.note]
        for r in table_rows(1024, OUT_DIM)
    ]


def _errors_and_traces(out: Path, name: str) -> tuple[np.ndarray, np.ndarray, dict] | None:
    """``name``'s root-aligned joint errors ``(N, 21)`` mm, covariance traces ``(N, 21)`` m^2
    and its saved arrays; ``None`` without predictions or covariances."""
    from handuq.demo.run import load_predictions
    from handuq.evaluation.uncertainty import joint_errors_mm

    try:
        arrays = load_predictions(out, name)
    except FileNotFoundError:
        return None
    if "joint_cov_m2" not in arrays:
        return None
    error = joint_errors_mm(arrays["joints_m"], arrays["gt_joints_m"], "root")
    return error, np.trace(arrays["joint_cov_m2"], axis1=-2, axis2=-1), arrays


def _slices(out: Path, names: Sequence[str]) -> list[list[str]]:
    """Mean error and uncertainty of visible vs occluded joints (synthetic side labels)."""
    rows = []
    for name in names:
        loaded = _errors_and_traces(out, name)
        if loaded is None or "extra_visibility" not in loaded[2]:
            continue
        error_mm, trace, arrays = loaded
        error, sigma = error_mm[:, 1:], 1e3 * np.sqrt(trace)[:, 1:]
        visible = arrays["extra_visibility"][:, 1:] > 0.5
        cells = [_label(name)]
        for mask in (visible, ~visible):
            cells += [_fmt(float(error[mask].mean()) if mask.any() else None, 2),
                      _fmt(float(sigma[mask].mean()) if mask.any() else None, 2)]  # fmt: skip
        rows.append(cells)
    return rows


def per_joint_constant_pearson(out: Path, name: str) -> float | None:
    """The paper's pooled rho of ``name``'s uncertainty replaced by its per-joint means over
    the held-out hands (what an uncertainty that depends only on the joint scores)."""
    from handuq.evaluation.uncertainty import pearson

    loaded = _errors_and_traces(out, name)
    if loaded is None:
        return None
    error, trace, _ = loaded
    return pearson(error, np.broadcast_to(trace.mean(axis=0), trace.shape))


def _protocol(result: DemoResult) -> str:
    preset = result.preset
    frozen = (
        "with the backbone frozen (its features of the training crops computed once; the pose"
        " decoder, MANO head and uncertainty head trained on them, no augmentation)"
        if preset.freeze_backbone
        else "with every weight trained (HaMeR's augmentation)"
    )
    return (
        f"Protocol: every variant fine-tuned from the backbone `{preset.backbone}` {frozen} for"
        f" {preset.finetune_steps} steps (batch {preset.batch_size}, AdamW lr"
        f" {preset.finetune_lr:g}; lambda_NLL = {LAMBDA_NLL:g}, lambda_MSE = {LAMBDA_MSE:g})."
    )


def _backbone_lines(result: DemoResult) -> list[str]:
    """What the backbone's manifest says it measured, on these views and on FreiHAND-like
    ones (empty for a backbone given as a path)."""
    manifest = result.backbone_manifest
    if manifest is None:
        return []
    lines = [
        f"The backbone `{manifest['name']}` was pre-trained for {manifest['steps']} steps on"
        f" {manifest['distinct_hands_seen']} distinct rendered hands (scene"
        f" `{manifest['training_data']['scene']}`; `benchmarks/RESULTS_pretrain.md`). On"
        " held-out rendered hands its manifest gives:",
        "",
    ]
    rows = []
    for key, label in (("heldout", "its training views"), ("heldout_freihand_views",
                                                              "FreiHAND-like views")):  # fmt: skip
        m = manifest.get(key)
        if m:
            rows.append([label, str(m["hands"]), _fmt(m["pa_mpjpe_mm"], 2),
                         _fmt(m["procrustes_mean_pa_mpjpe_mm"], 2), _fmt(m["pa_ratio"], 2),
                         _fmt(m["mpjpe_mm"], 2), _fmt(m["mean_pose_mpjpe_mm"], 2),
                         _fmt(m["mpjpe_ratio"], 2)])  # fmt: skip
    header = ("Views", "Hands", "PA-MPJPE", "Procrustes mean", "ratio", "RR-MPJPE",
              "mean pose", "ratio")  # fmt: skip
    return [*lines, markdown_table(header, rows), ""]


def _constant_row(label: str, prefix: str, baselines: dict[str, float]) -> list[str]:
    values = {"pa_mpjpe_mm": baselines.get(f"{prefix}_pa_mpjpe_mm")}
    if prefix == "mean_pose":
        values["mpjpe_mm"] = baselines.get("mean_pose_mpjpe_mm")
    return [label] + [
        "-" if values.get(key) is None else _fmt(values[key], 2) for key, _, _ in _POSE_KEYS
    ]


def write_report(
    result: DemoResult,
    seed: int,
    command: str,
    figures: Callable[[Path, int], dict[str, str]] | None = None,
) -> Path:
    """Write ``OUT/report.md``, the figures and ``OUT/summary.json``; returns the report path."""
    from handuq.demo.figures import make_figures

    out, metrics, preset = result.out, result.metrics, result.preset
    figure_paths = (figures or make_figures)(out, preset.qualitative)
    names_unc = ("diagonal", "full", "ours", "ours_exact_nll")
    lines = [
        f"# handuq demo report (preset `{preset.name}`)",
        "",
        f"Produced by `{command or 'handuq demo'}` with seed {seed} on"
        f" {platform.node() or 'this machine'} ({platform.machine()},"
        f" {torch.get_num_threads()} torch threads), in {result.seconds.get('total', 0.0):.0f} s."
        " Every number below comes from this run. Data: the synthetic FreiHAND-layout set"
        f" ({preset.n_train} training, {preset.n_eval} held-out hands, {preset.image_px} px)"
        f" rendered from the procedural hand, scene: {preset.scene.describe()}. "
        + _protocol(result)
        + " Brackets are bootstrap 95 % intervals over hands. These are synthetic-data numbers:"
        " they test the method's behaviour, not the paper's FreiHAND values.",
        "",
        *_backbone_lines(result),
        "## The paper's claims on this run",
        "",
        markdown_table(
            ("Claim", "Our numbers", "Holds here?"),
            [[c, n, {True: "yes", False: "**no**", None: "-"}[h]] for c, n, h in claims(metrics)],
        ),
        "",
        "## Table 1: parameters of each head (d_f = 1024, d_o = 63)",
        "",
        markdown_table(
            ("Head", "Formula", "Paper", "Ours (measured)", "Note"), _head_parameter_rows()
        ),
        "",
        "## Table 2: uncertainty estimation",
        "",
        markdown_table(_UNCERTAINTY_HEADER, _uncertainty_rows(metrics, names_unc)),
        "",
        "Paper (FreiHAND, for orientation only): "
        + "; ".join(f"{_label(k)} {a} / {b} / {c}" for k, (a, b, c) in PAPER_TABLE_2.items())
        + ". AUSC and AUSE are in mm x percent (Simpson's rule over x = 2..100 %)."
        " Rho within joints (beyond the paper) is the mean over joints 1-20 of each joint's"
        " Pearson rho across hands: the paper's rho pools the joints, so an uncertainty that"
        " depends only on the joint (fingertips above knuckles, as their errors are) already"
        " scores well on it; this one does not reward that. Diagonal's uncertainty replaced"
        " by its per-joint means over the held-out hands scores a pooled rho of"
        f" {_fmt(per_joint_constant_pearson(out, 'diagonal'), 3)}.",
        "",
        "## Table 3: 3D hand pose estimation",
        "",
        markdown_table(
            ("Method", *(label for _, label, _ in _POSE_KEYS)),
            [
                *_pose_rows(metrics, ("deterministic", "diagonal", "full", "ours")),
                _constant_row("Mean training pose", "mean_pose", result.baselines),
                _constant_row(
                    "Procrustes mean of the training poses", "procrustes_mean", result.baselines
                ),  # fmt: skip
            ],
        ),
        "",
        "The two constant predictors: the mean training pose (root-relative, in the camera frame:"
        " the root-relative gate's reference) and the Procrustes mean (each pose rotated and"
        " scaled onto the mean before averaging), which is what a model that reads nothing of"
        " the articulation from the image can reach under Procrustes alignment (the PA-MPJPE"
        " gate's reference).",
        "",
        "## Tables 4 and 5: ablation without the linear layer",
        "",
        markdown_table(_UNCERTAINTY_HEADER, _uncertainty_rows(metrics, ("ours_wo_linear", "ours"))),
        "",
        markdown_table(
            ("Method", *(label for _, label, _ in _POSE_KEYS)),
            _pose_rows(metrics, ("ours_wo_linear", "ours")),
        ),
        "",
        "## Table 7: number of samples N",
        "",
        markdown_table(
            ("N", *_UNCERTAINTY_HEADER[1:]),
            [
                [str(_BY_NAME[n].num_samples), *_uncertainty_rows(metrics, (n,))[0][1:]]
                for n in ("ours_n1", "ours_n5", "ours_n10", "ours")
                if n in metrics
            ],
        ),
        "",
        "## Calibration (beyond the paper)",
        "",
        "NLL of the ground truth (nats per hand, 20 joints relative to the wrist, mm units),"
        " coverage of the per-joint 95 % / 68 % ellipsoids (chi-square, 3 dof) and the"
        " calibration error (mean |observed - nominal| over 50/68/90/95/99 %), on a held-out half,"
        " before and after scaling every covariance by one scalar s fitted by maximum likelihood"
        " on the other half (and, last column, one s per joint).",
        "",
        markdown_table(_CALIBRATION_HEADER, _calibration_rows(metrics)),
        "",
        "## Visible and occluded joints (synthetic side labels)",
        "",
        "Mean error and mean predicted sigma = sqrt(trace Sigma_j), mm, joints 1-20.",
        "",
        markdown_table(
            ("Method", "error, visible", "sigma, visible", "error, occluded", "sigma, occluded"),
            _slices(out, ("diagonal", "full", "ours", "ours_wo_linear")),
        ),
        "",
        "## Quality gates",
        "",
        markdown_table(
            ("Gate", "Value", "Rule", "Result"),
            [
                [g.name, _fmt(g.value, 3), g.rule, "pass" if g.passed else "**FAIL**"]
                for g in result.gates
            ],
        ),  # fmt: skip
        "",
        "## Figures",
        "",
        *[f"![{title}]({path})\n" for title, path in figure_paths.items()],
        "## Stage times (s)",
        "",
        markdown_table(("Stage", "Seconds"), [[k, _fmt(v, 1)] for k, v in result.seconds.items()]),
        "",
    ]
    report = out / "report.md"
    with atomic_open(report) as handle:
        handle.write("\n".join(lines))
    write_json(
        out / "summary.json",
        {
            "command": command,
            "seed": seed,
            "preset": preset.name,
            "backbone": preset.backbone,
            "freeze_backbone": preset.freeze_backbone,
            "constants_mm": result.baselines,
            "gates": [vars(g) for g in result.gates],
            "seconds": result.seconds,
            "claims": [{"claim": c, "numbers": n, "holds": h} for c, n, h in claims(metrics)],
        },
        pretty=True,
    )
    return report
