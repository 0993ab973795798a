"""``report.md``: the metrics of one or more methods laid out like the paper's tables."""

from __future__ import annotations

import math

__all__ = ["render_report"]

_POSE_COLUMNS = (
    ("PA-MPJPE ↓", "pa_mpjpe_mm", 1),
    ("PA-MPVPE ↓", "pa_mpvpe_mm", 1),
    ("F@5 ↑", "f_at_5mm", 3),
    ("F@15 ↑", "f_at_15mm", 3),
    ("AUC_J ↑", "auc_j", 3),
    ("AUC_V ↑", "auc_v", 3),
    ("MPJPE ↓", "mpjpe_mm", 1),
)
_UNCERTAINTY_COLUMNS = (
    ("AUSC ↓", "ausc", 0),
    ("AUSE ↓", "ause", 1),
    ("Pearson's ρ ↑", "pearson", 3),
    ("Spearman's ρ ↑", "spearman", 3),
    ("ρ within joints ↑", "pearson_within_joint", 3),
)


def _number(value: object, digits: int) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{value:.{digits}f}"


def _with_ci(metrics: dict, key: str, digits: int) -> str:
    text = _number(metrics.get(key), digits)
    interval = metrics.get("ci", {}).get(key)
    if interval and text != "-":
        text += f" [{_number(interval[0], digits)}, {_number(interval[1], digits)}]"
    return text


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return lines + ["| " + " | ".join(row) + " |" for row in rows]


def _calibration_rows(name: str, block: dict, levels: list[str]) -> list[str]:
    return [
        name,
        _number(block.get("nll"), 1),
        *[_number(block["coverage"][level], 3) for level in levels],
        _number(block.get("calibration_error"), 3),
    ]


def render_report(results: dict[str, dict], settings: dict[str, object]) -> str:
    """Markdown for ``{method name: metrics dict}`` evaluated with ``settings`` (dataset,
    alignment, bootstrap, seed, ...): pose table (paper Table 2), uncertainty table (Table 3),
    calibration table, and recalibration before/after where requested."""
    lines = ["# handuq evaluation", ""]
    lines += [f"- {key}: `{value}`" for key, value in settings.items()]
    n = {m.get("n_samples") for m in results.values()}
    lines += [f"- samples: {', '.join(str(v) for v in sorted(n))}", ""]

    pose_cols = [c for c in _POSE_COLUMNS if any(c[1] in m for m in results.values())]
    if any("sc_tr_mpjpe_mm" in m for m in results.values()):
        pose_cols.append(("ST-MPJPE ↓", "sc_tr_mpjpe_mm", 1))
    lines += ["## 3-D pose (errors in mm)", ""]
    rows = [[name] + [_number(m.get(k), d) for _, k, d in pose_cols] for name, m in results.items()]
    lines += _table(["Method"] + [c[0] for c in pose_cols], rows) + [""]

    with_unc = {name: m for name, m in results.items() if "ausc" in m}
    if with_unc:
        lines += ["## Uncertainty (paper protocol; 95 % bootstrap intervals in brackets)", ""]
        rows = [
            [name] + [_with_ci(m, k, d) for _, k, d in _UNCERTAINTY_COLUMNS]
            for name, m in with_unc.items()
        ]
        lines += _table(["Method"] + [c[0] for c in _UNCERTAINTY_COLUMNS], rows) + [""]
        scalar_only = [name for name, m in with_unc.items() if "nll" not in m]
        if scalar_only:
            lines += [
                f"Scalar uncertainties ({', '.join(scalar_only)}) allow only the sorting "
                "metrics; NLL and coverage need a predicted distribution (.npz).",
                "",
            ]

    with_dist = {name: m for name, m in results.items() if "nll" in m}
    if with_dist:
        levels = list(next(iter(with_dist.values()))["coverage"])
        header = ["Method", "NLL (nats/hand) ↓"] + [f"cov@{lv}" for lv in levels] + ["cal. err ↓"]
        lines += ["## Calibration (per-joint 3-D ellipsoids, χ²(3))", ""]
        rows = [_calibration_rows(name, m, levels) for name, m in with_dist.items()]
        lines += _table(header, rows) + [""]
        for name, m in with_dist.items():
            recal = m.get("recalibration")
            if not recal:
                continue
            lines += [
                f"### Recalibration of {name}",
                "",
                f"Scale fitted by maximum likelihood on {recal['n_calibration']} hands, "
                f"applied to the other {recal['n_test']}: global c = {recal['scale']:.4g}.",
                "",
            ]
            stages = (("before", "before"), ("global c", "after_global"),
                      ("per joint c_j", "after_per_joint"))  # fmt: skip
            header = ["Test split", "NLL ↓"] + [f"cov@{lv}" for lv in levels] + ["cal. err ↓"]
            header += ["AUSE ↓", "Pearson's ρ ↑"]
            rows = [
                _calibration_rows(label, recal[key], levels)
                + [_number(recal[key]["ause"], 1), _number(recal[key]["pearson"], 3)]
                for label, key in stages
            ]
            lines += _table(header, rows) + [""]
    return "\n".join(lines)
