"""The one definition of the reports' metric columns, and their cells."""

import math

from handuq.evaluation.table import (
    NLL,
    POSE_METRICS,
    UNCERTAINTY_METRICS,
    coverage_label,
    format_number,
    format_with_interval,
    markdown_table,
)


def test_headers_carry_unit_and_direction():
    assert POSE_METRICS[0].header == "PA-MPJPE (mm) ↓"
    assert UNCERTAINTY_METRICS[2].header == "Pearson's ρ ↑"
    assert NLL.label == "NLL (nats/hand)"
    assert [coverage_label(level) for level in ("0.5", "0.68", "0.99")] == [
        "cov@50%", "cov@68%", "cov@99%",
    ]  # fmt: skip
    keys = [m.key for m in (*POSE_METRICS, *UNCERTAINTY_METRICS)]
    assert len(set(keys)) == len(keys)


def test_cells():
    assert format_number(None, 2) == "-"
    assert format_number(math.nan, 2) == "nan"
    assert format_number(3, 1) == "3.0"
    metrics = {"ausc": 600.04, "ause": None, "ci": {"ausc": [590.0, 610.5], "ause": [1.0, 2.0]}}
    assert format_with_interval(metrics, "ausc", 1) == "600.0 [590.0, 610.5]"
    assert format_with_interval(metrics, "ause", 1) == "-"  # no interval without a value
    assert UNCERTAINTY_METRICS[0].cell(metrics) == "600.0 [590.0, 610.5]"
    assert format_with_interval({"pearson": 0.5}, "pearson", 3) == "0.500"


def test_markdown_table():
    assert markdown_table(("a", "b"), [["1", "2"]]) == "| a | b |\n|---|---|\n| 1 | 2 |"
