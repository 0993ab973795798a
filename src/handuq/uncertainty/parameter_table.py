"""The paper's Table 1: each head's parameter count, the paper's formula beside our measured one.

``d_f`` is the feature size the head reads, ``d_o`` the output size (63 = 21 joints x 3).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from handuq.uncertainty.heads import HEAD_KINDS, make_head, parameter_count

__all__ = ["ParamsRow", "millions", "measured_count", "paper_formula", "table_rows"]


@dataclass(frozen=True)
class ParamsRow:
    """One row of Table 1: the paper's count and our head's (mean readout included)."""

    kind: str
    formula: str
    paper_count: int
    measured_count: int
    note: str


def paper_formula(kind: str, d_f: int, d_o: int) -> tuple[str, int]:
    """Table 1's formula for ``kind`` and its value (weights only, no biases)."""
    formulas = {
        "deterministic": ("d_f d_o", d_f * d_o),
        "diagonal": ("2 d_f d_o", 2 * d_f * d_o),
        "full": ("d_f (d_o + d_o^2)", d_f * (d_o + d_o**2)),
        "ours": ("2 d_f d_o + d_o^2", 2 * d_f * d_o + d_o**2),
        "ours_wo_linear": ("2 d_f d_o", 2 * d_f * d_o),
    }
    return formulas[kind]


def measured_count(kind: str, d_f: int, d_o: int) -> int:
    """Parameters of ``make_head(kind, d_f, out_dim=d_o)`` with its mean readout.

    The head is built on the ``meta`` device, so no memory is allocated (Full at 2334
    outputs would need 11 GB).
    """
    with torch.device("meta"):
        head = make_head(kind, d_f, regress_mean=True, out_dim=d_o)
    return parameter_count(head.parameters())


def table_rows(d_f: int, d_o: int) -> list[ParamsRow]:
    """Every registered head's row of Table 1 for features ``d_f`` and outputs ``d_o``."""
    notes = {
        "deterministic": "",
        "diagonal": "",
        "full": (
            f"fewer than the formula: a Cholesky factor needs d_o(d_o+1)/2 ="
            f" {d_o * (d_o + 1) // 2} outputs, not d_o^2 = {d_o**2}"
        ),
        "ours": "W (d_o x d_o) shared over the batch, no bias",
        "ours_wo_linear": "ablation, not in Table 1 (W = I)",
    }
    rows = []
    for kind in HEAD_KINDS:
        formula, paper = paper_formula(kind, d_f, d_o)
        rows.append(ParamsRow(kind, formula, paper, measured_count(kind, d_f, d_o), notes[kind]))
    return rows


def millions(count: int) -> str:
    """``count`` in millions as Table 1 writes it: ``0.133M``."""
    return f"{count / 1e6:.3f}M"
