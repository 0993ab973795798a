"""``report.md``: the metrics of one or more methods laid out like the paper's tables."""

from __future__ import annotations

from handuq.evaluation.table import (
    AUSE,
    CALIBRATION_ERROR,
    COVERAGE_DIGITS,
    NLL,
    PEARSON,
    POSE_METRICS,
    ST_MPJPE,
    UNCERTAINTY_METRICS,
    correlation_table,
    coverage_label,
    format_number,
    markdown_table,
)

__all__ = ["render_report"]

REFERENCE_NAME = "diagonal"  # the method the correlation table's sqrt det ratios refer to


def _calibration_cells(name: str, block: dict, levels: list[str]) -> list[str]:
    return [
        name,
        format_number(block.get("nll"), NLL.digits),
        *[format_number(block["coverage"][level], COVERAGE_DIGITS) for level in levels],
        format_number(block.get("calibration_error"), CALIBRATION_ERROR.digits),
    ]


def _correlation_section(results: dict[str, dict]) -> list[str]:
    """The section "where correlation pays": :func:`correlation_table`, with ratios to the
    first method named ``diagonal`` (any case) when there is one."""
    reference = next((name for name in results if name.lower() == REFERENCE_NAME), None)
    header, rows = correlation_table(results, reference)
    return [
        "## Where correlation pays (root-relative joints; 95 % bootstrap intervals in brackets)",
        "",
        markdown_table(header, rows),
        "",
        "NLL full: the 20 root-relative joints under their full covariance; NLL blocks: the "
        "same joints with the cross-joint covariances dropped. Per map: coverage of each "
        "quantity's ellipsoid (χ²(g), g = 3 for the built-in maps), its calibration error, "
        "and the mean √det of a quantity's covariance (lower is sharper; for g = 3 the 95 % "
        "ellipsoid's volume is 4/3 π χ²₃(0.95)^1.5 ≈ 91.5 times it). Bone-length std: of "
        "hands sampled from the prediction, beside the ground truth's across hands.",
        "",
    ]


def render_report(results: dict[str, dict], settings: dict[str, object]) -> str:
    """Markdown for ``{method name: metrics dict}`` evaluated with ``settings`` (dataset,
    alignment, bootstrap, seed, ...): pose table (paper Table 2), uncertainty table (Table 3),
    calibration table, recalibration before/after where requested, and "where correlation
    pays" (cross-joint metrics) for methods with a predicted distribution."""
    lines = ["# handuq evaluation", ""]
    lines += [f"- {key}: `{value}`" for key, value in settings.items()]
    n = {m.get("n_samples") for m in results.values()}
    lines += [f"- samples: {', '.join(str(v) for v in sorted(n))}", ""]

    pose = [c for c in (*POSE_METRICS, ST_MPJPE) if any(c.key in m for m in results.values())]
    lines += ["## 3-D pose (errors in mm)", ""]
    rows = [
        [name] + [format_number(m.get(c.key), c.digits) for c in pose]
        for name, m in results.items()
    ]
    lines += [markdown_table(["Method"] + [c.header for c in pose], rows), ""]

    with_unc = {name: m for name, m in results.items() if "ausc" in m}
    if with_unc:
        lines += ["## Uncertainty (paper protocol; 95 % bootstrap intervals in brackets)", ""]
        rows = [[name] + [c.cell(m) for c in UNCERTAINTY_METRICS] for name, m in with_unc.items()]
        lines += [markdown_table(["Method"] + [c.header for c in UNCERTAINTY_METRICS], rows), ""]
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
        coverage = [coverage_label(level) for level in levels]
        header = ["Method", NLL.header, *coverage, CALIBRATION_ERROR.header]
        lines += ["## Calibration (per-joint 3-D ellipsoids, χ²(3))", ""]
        rows = [_calibration_cells(name, m, levels) for name, m in with_dist.items()]
        lines += [markdown_table(header, rows), ""]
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
            header = ["Test split", NLL.header, *coverage, CALIBRATION_ERROR.header]
            header += [AUSE.header, PEARSON.header]
            rows = [
                _calibration_cells(label, recal[key], levels)
                + [
                    format_number(recal[key]["ause"], AUSE.digits),
                    format_number(recal[key]["pearson"], PEARSON.digits),
                ]  # fmt: skip
                for label, key in stages
            ]
            lines += [markdown_table(header, rows), ""]
    if any("correlation" in m for m in results.values()):
        lines += _correlation_section(results)
    return "\n".join(lines)
