"""The paper's Table 1: each head's parameter count, the paper's formula beside our measured one.

``d_f`` is the feature size the head reads, ``d_o`` the output size (63 = 21 joints x 3).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from handuq.registry import lookup
from handuq.uncertainty.heads import HEAD_KINDS, HEADS, make_head, parameter_count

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
    """Table 1's formula for ``kind`` and its value (weights only, no biases); for a head
    beyond the paper, its own formula in the same terms."""
    return lookup(HEADS, kind, "head kind").formula(d_f, d_o)


def measured_count(kind: str, d_f: int, d_o: int) -> int:
    """Parameters of ``make_head(kind, d_f, out_dim=d_o)`` with its mean readout.

    The head is built on the ``meta`` device, so no memory is allocated (Full at 2334
    outputs would need 11 GB).
    """
    with torch.device("meta"):
        head = make_head(kind, d_f, regress_mean=True, out_dim=d_o)
    return parameter_count(head.parameters())


def table_rows(d_f: int, d_o: int, kinds: tuple[str, ...] = HEAD_KINDS) -> list[ParamsRow]:
    """The rows of Table 1 of ``kinds`` (every registered head by default) for features ``d_f``
    and outputs ``d_o``; a head that cannot take ``d_o`` outputs is left out."""
    rows = []
    for kind in kinds:
        formula, paper = paper_formula(kind, d_f, d_o)
        try:
            count = measured_count(kind, d_f, d_o)
        except ValueError:
            continue
        rows.append(ParamsRow(kind, formula, paper, count, HEADS[kind].parameter_note))
    return rows


def millions(count: int) -> str:
    """``count`` in millions as Table 1 writes it: ``0.133M``."""
    return f"{count / 1e6:.3f}M"
