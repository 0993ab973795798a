"""The one definition of the reports' metric columns, and their cells."""

import math

from handuq.evaluation.table import (
    NLL,
    POSE_METRICS,
    UNCERTAINTY_METRICS,
    correlation_table,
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


def _correlation_block(nll_full, sqrt_det, assumed=False):
    derived = {"group": 3, "coverage": {"0.68": 0.6, "0.95": 0.9}, "calibration_error": 0.05,
               "sharpness_sqrt_det": sqrt_det,
               "ci": {"coverage": {"0.95": [0.85, 0.93]}}}  # fmt: skip
    samples = {"sample_bone_length_std_mm": 1.5, "gt_bone_length_std_mm": 2.25}
    block = {"cross_covariance": "assumed zero" if assumed else "predicted", "nll_blocks": 80.0,
             "derived": {"bones": derived}, "samples": samples}  # fmt: skip
    if nll_full is not None:
        block.update(nll_full=70.0, ci={"nll_full": [69.0, 71.0]})
    return {"correlation": block}


def test_correlation_table():
    by_label = {"full": _correlation_block(70.0, 50.0), "scalar": {"nll": 1.0},
                "diagonal": _correlation_block(None, 200.0, assumed=True)}  # fmt: skip
    header, rows = correlation_table(by_label, "diagonal")
    assert header[:3] == ["Method", "NLL full (nats/hand, 20 joints) ↓",
                          "NLL blocks (nats/hand, 20 joints) ↓"]  # fmt: skip
    assert header[3:8] == ["bones cov@68%", "bones cov@95%", "bones cal. error ↓",
                           "bones √det (mm^3)", "bones √det / diagonal"]  # fmt: skip
    assert rows == [
        ["full", "70.0 [69.0, 71.0]", "80.0", "0.600", "0.900 [0.850, 0.930]", "0.050", "50.0",
         "0.250", "1.50", "2.25"],
        ["diagonal (cross-cov. assumed zero)", "-", "80.0", "0.600", "0.900 [0.850, 0.930]",
         "0.050", "200.0", "1.000", "1.50", "2.25"],
    ]  # fmt: skip
    header, rows = correlation_table(by_label)
    assert len(header) == 9 and all(len(row) == 9 for row in rows)


def test_a_head_with_a_mesh_adds_the_vertex_columns_in_millimetres():
    """The mesh's 95 % coverage, calibration error and NLL; the NLL in metres becomes the one
    in millimetres by 2334 ln 1000 (the density of 2334 coordinates in mm^-2334); "-" for a
    head without a vertex Gaussian."""
    mesh = _correlation_block(70.0, 50.0)
    mesh["vertices"] = {"coverage": {"0.95": 0.9512}, "calibration_error": 0.0321,
                        "nll_mesh": -15000.0}  # fmt: skip
    by_label = {"mano": mesh, "diagonal": _correlation_block(None, 200.0, assumed=True)}
    header, rows = correlation_table(by_label, "diagonal")
    assert header[-3:] == ["vertices cov@95%", "vertices cal. error ↓", "NLL mesh (mm)"]
    assert rows[0][-3:] == ["0.951", "0.032", f"{-15000.0 + 2334 * math.log(1000.0):.0f}"]
    assert rows[0][-3:][2] == "1123"
    assert rows[1][-3:] == ["-", "-", "-"]
    header, _ = correlation_table({"diagonal": by_label["diagonal"]})
    assert "NLL mesh (mm)" not in header
