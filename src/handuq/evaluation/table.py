"""The metric columns of every report, defined once, and Markdown tables of them.

A :class:`Metric` names its key in ``metrics.json`` (:func:`~handuq.evaluation.evaluate`), how
it is written (name, unit, decimals) and which way is better; ``handuq evaluate``'s report and
the demo's report build their tables from these.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

__all__ = [
    "AUSE",
    "CALIBRATION_ERROR",
    "COVERAGE_DIGITS",
    "NLL",
    "PEARSON",
    "POSE_METRICS",
    "ST_MPJPE",
    "UNCERTAINTY_METRICS",
    "Metric",
    "coverage_label",
    "format_number",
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


def format_with_interval(metrics: dict, key: str, digits: int) -> str:
    """``value [lo, hi]``: ``metrics[key]`` with its bootstrap interval ``metrics["ci"][key]``
    when there is one."""
    value = metrics.get(key)
    text = format_number(value, digits)
    interval = metrics.get("ci", {}).get(key)
    if value is not None and interval is not None and len(interval) == 2:
        text += f" [{format_number(interval[0], digits)}, {format_number(interval[1], digits)}]"
    return text


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A Markdown table of ``rows`` (cells as text) under ``header``."""
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)
