"""The metric columns of every report, defined once, and Markdown tables of them.

A :class:`Metric` names its key in ``metrics.json`` (:func:`~handuq.evaluation.evaluate`), how
it is written (name, unit, decimals) and which way is better; ``handuq evaluate``'s report and
the demo's report build their tables from these.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from handuq.evaluation.pose import M_TO_MM
from handuq.topology import NUM_VERTICES

__all__ = [
    "AUSE",
    "CALIBRATION_ERROR",
    "CORRELATION_LEVELS",
    "COVERAGE_DIGITS",
    "NLL",
    "NLL_BLOCKS",
    "NLL_FULL",
    "PEARSON",
    "POSE_METRICS",
    "ST_MPJPE",
    "UNCERTAINTY_METRICS",
    "Metric",
    "correlation_table",
    "coverage_label",
    "format_number",
    "format_value_interval",
    "format_with_interval",
    "markdown_table",
]


@dataclass(frozen=True)
class Metric:
    """One metric column: ``key`` in a metrics dict, ``name`` and ``unit`` for its header,
    ``digits`` decimals, and ``lower_is_better`` (``True``: an error, ``False``: a score)."""

    key: str
    name: str
    unit: str
    digits: int
    lower_is_better: bool

    @property
    def label(self) -> str:
        """``name (unit)``: ``PA-MPJPE (mm)``."""
        return f"{self.name} ({self.unit})" if self.unit else self.name

    @property
    def header(self) -> str:
        """The label with the better direction: ``PA-MPJPE (mm) ↓``."""
        return f"{self.label} {'↓' if self.lower_is_better else '↑'}"

    def cell(self, metrics: dict) -> str:
        """This metric of ``metrics``, with its bootstrap interval when ``metrics["ci"]`` has
        one; ``-`` where it is missing."""
        return format_with_interval(metrics, self.key, self.digits)


PA_MPJPE = Metric("pa_mpjpe_mm", "PA-MPJPE", "mm", 2, True)
PA_MPVPE = Metric("pa_mpvpe_mm", "PA-MPVPE", "mm", 2, True)
F_AT_5 = Metric("f_at_5mm", "F@5", "", 3, False)
F_AT_15 = Metric("f_at_15mm", "F@15", "", 3, False)
AUC_J = Metric("auc_j", "AUC_J", "", 3, False)
AUC_V = Metric("auc_v", "AUC_V", "", 3, False)
MPJPE = Metric("mpjpe_mm", "MPJPE", "mm, root-rel.", 2, True)
ST_MPJPE = Metric("sc_tr_mpjpe_mm", "ST-MPJPE", "mm", 2, True)  # HO3D's scale-translation one
POSE_METRICS = (PA_MPJPE, PA_MPVPE, F_AT_5, F_AT_15, AUC_J, AUC_V, MPJPE)

AUSC = Metric("ausc", "AUSC", "", 1, True)
AUSE = Metric("ause", "AUSE", "", 2, True)
PEARSON = Metric("pearson", "Pearson's ρ", "", 3, False)
SPEARMAN = Metric("spearman", "Spearman's ρ", "", 3, False)
PEARSON_WITHIN_JOINT = Metric("pearson_within_joint", "ρ within joints", "", 3, False)
UNCERTAINTY_METRICS = (AUSC, AUSE, PEARSON, SPEARMAN, PEARSON_WITHIN_JOINT)

NLL = Metric("nll", "NLL", "nats/hand", 1, True)
CALIBRATION_ERROR = Metric("calibration_error", "cal. error", "", 3, True)
COVERAGE_DIGITS = 3

# the correlation block (handuq.evaluation.correlation): NLLs of the 20 root-relative joints
NLL_FULL = Metric("nll_full", "NLL full", "nats/hand, 20 joints", 1, True)
NLL_BLOCKS = Metric("nll_blocks", "NLL blocks", "nats/hand, 20 joints", 1, True)
CORRELATION_LEVELS = ("0.68", "0.95")  # the coverage columns of correlation_table
_SQRT_DET_DIGITS, _RATIO_DIGITS, _BONE_DIGITS = 1, 3, 2


def coverage_label(level: str) -> str:
    """The column of the coverage at nominal ``level`` (a key of ``metrics["coverage"]``,
    ``"0.68"``): ``cov@68%``."""
    return f"cov@{float(level) * 100:g}%"


def format_number(value: float | None, digits: int) -> str:
    """``value`` with ``digits`` decimals; ``-`` for ``None``, ``nan`` / ``inf`` as such."""
    if value is None:
        return "-"
    value = float(value)
    return f"{value:.{digits}f}" if math.isfinite(value) else str(value)


def format_value_interval(value: float | None, interval: Sequence | None, digits: int) -> str:
    """``value [lo, hi]``; ``value`` alone without an interval, ``-`` without a value."""
    text = format_number(value, digits)
    if value is not None and interval is not None and len(interval) == 2:
        text += f" [{format_number(interval[0], digits)}, {format_number(interval[1], digits)}]"
    return text


def format_with_interval(metrics: dict, key: str, digits: int) -> str:
    """``value [lo, hi]``: ``metrics[key]`` with its bootstrap interval ``metrics["ci"][key]``
    when there is one."""
    return format_value_interval(metrics.get(key), metrics.get("ci", {}).get(key), digits)


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A Markdown table of ``rows`` (cells as text) under ``header``."""
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def _map_cells(block: dict | None, reference: dict | None, with_ratio: bool) -> list[str]:
    """One map's cells: cov@68, cov@95 (with its interval), calibration error, sqrt det and,
    ``with_ratio``, the ratio of sqrt dets to the ``reference`` method's; ``-`` where missing."""
    block = block or {}
    coverage = block.get("coverage", {})
    ci = block.get("ci", {}).get("coverage", {})
    cells = [format_number(coverage.get(level), COVERAGE_DIGITS) for level in CORRELATION_LEVELS]
    level = CORRELATION_LEVELS[-1]
    cells[-1] = format_value_interval(coverage.get(level), ci.get(level), COVERAGE_DIGITS)
    sqrt_det = block.get("sharpness_sqrt_det")
    cells += [
        format_number(block.get("calibration_error"), CALIBRATION_ERROR.digits),
        format_number(sqrt_det, _SQRT_DET_DIGITS),
    ]
    if with_ratio:
        base = (reference or {}).get("sharpness_sqrt_det")
        ratio = sqrt_det / base if sqrt_det is not None and base else None
        cells.append(format_number(ratio, _RATIO_DIGITS))
    return cells


def _vertex_cells(vertices: dict | None) -> list[str]:
    """The mesh's cells of :func:`correlation_table`: 95 % coverage, calibration error, NLL."""
    if vertices is None:
        return ["-", "-", "-"]
    nll = vertices.get("nll_mesh")
    cells = [format_number(vertices["coverage"]["0.95"], COVERAGE_DIGITS),
             format_number(vertices["calibration_error"], CALIBRATION_ERROR.digits)]  # fmt: skip
    # nats in metres -> in millimetres: the density of 2334 coordinates is 1000^-2334 as large
    in_mm = None if nll is None else nll + 3 * NUM_VERTICES * math.log(M_TO_MM)
    return [*cells, "-" if in_mm is None else format_number(in_mm, 0)]


def correlation_table(
    metrics_by_label: dict[str, dict], reference_label: str | None = None
) -> tuple[list[str], list[list[str]]]:
    """``(header, rows)`` of "where correlation pays" for ``{label: metrics dict}``.

    One row per label whose metrics hold a ``correlation`` block (labels of block-diagonal
    predictions are marked "cross-cov. assumed zero"): the NLL of the 20 root-relative joints
    under the full covariance and under its per-joint blocks (with bootstrap intervals where
    present), then for each derived map (in the order they first appear) the coverage at 68 %
    and 95 %, the calibration error, the mean ``sqrt det`` of a quantity's covariance
    (``mm^g``) and, when ``reference_label`` has a block, its ratio to that method's; then the
    bone-length std of samples from the prediction beside the ground truth's across hands;
    last, where any method has a ``vertices`` block (a head with a vertex Gaussian), the
    per-vertex coverage at 95 %, its calibration error and the NLL of the whole mesh (nats per
    hand, mm; "-" for the others). Feed the result to :func:`markdown_table`.
    """
    blocks = {
        label: m["correlation"] for label, m in metrics_by_label.items() if "correlation" in m
    }
    groups: dict[str, int] = {}  # map name -> dimension of its quantities, in first-seen order
    for block in blocks.values():
        for name, derived in block["derived"].items():
            groups.setdefault(name, derived["group"])
    reference = blocks.get(reference_label) if reference_label is not None else None
    with_ratio = reference is not None
    header = ["Method", NLL_FULL.header, NLL_BLOCKS.header]
    for name, group in groups.items():
        header += [f"{name} {coverage_label(level)}" for level in CORRELATION_LEVELS]
        header += [f"{name} {CALIBRATION_ERROR.header}", f"{name} √det (mm^{group})"]
        header += [f"{name} √det / {reference_label}"] if with_ratio else []
    header += ["bone-length std, samples (mm)", "bone-length std, GT (mm)"]
    meshes = any("vertices" in metrics_by_label[label] for label in blocks)
    if meshes:
        header += ["vertices cov@95%", f"vertices {CALIBRATION_ERROR.header}", "NLL mesh (mm)"]
    rows = []
    for label, block in blocks.items():
        assumed = block["cross_covariance"] == "assumed zero"
        row = [f"{label} (cross-cov. assumed zero)" if assumed else label]
        row += [format_with_interval(block, m.key, m.digits) for m in (NLL_FULL, NLL_BLOCKS)]
        for name in groups:
            ref = reference["derived"].get(name) if with_ratio else None
            row += _map_cells(block["derived"].get(name), ref, with_ratio)
        samples = block["samples"]
        row += [
            format_number(samples[key], _BONE_DIGITS)
            for key in ("sample_bone_length_std_mm", "gt_bone_length_std_mm")
        ]
        if meshes:
            row += _vertex_cells(metrics_by_label[label].get("vertices"))
        rows.append(row)
    return header, rows
