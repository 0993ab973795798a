"""``handuq params``: the paper's Table 1, formula and value beside our heads' measured count.

Example::

    handuq params --in-features 1024 --out-dim 63
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import torch

from handuq.errors import InputError
from handuq.topology import JOINT_DIM, OUT_DIM
from handuq.uncertainty.heads import HEAD_KINDS, make_head, parameter_count

HELP = "print the paper's Table 1: parameters of each uncertainty head"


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


def _millions(count: int) -> str:
    return f"{count / 1e6:.3f}M"


def format_table(rows: list[ParamsRow], d_f: int, d_o: int) -> str:
    """Plain-text table; measured counts include biases (+d_o per Linear readout)."""
    header = ("kind", "paper formula", "paper", "measured", "measured (exact)", "note")
    body = [
        (r.kind, r.formula, _millions(r.paper_count), _millions(r.measured_count),
         f"{r.measured_count:,}", r.note)
        for r in rows
    ]  # fmt: skip
    widths = [max(len(line[i]) for line in [header, *body]) for i in range(len(header))]
    lines = [f"Table 1 (d_f = {d_f}, d_o = {d_o}); measured = our head incl. biases"]
    for line in [header, *body]:
        lines.append(
            "  ".join(cell.ljust(w) for cell, w in zip(line, widths, strict=True)).rstrip()
        )
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--in-features", type=int, default=1024, help="d_f (default 1024)")
    parser.add_argument(
        "--out-dim", type=int, default=OUT_DIM, help=f"d_o, a multiple of 3 (default {OUT_DIM})"
    )


def run(args: argparse.Namespace) -> int:
    if args.in_features < 1:
        raise InputError(None, f"--in-features must be positive, got {args.in_features}")
    if args.out_dim < JOINT_DIM or args.out_dim % JOINT_DIM:
        raise InputError(None, f"--out-dim must be a positive multiple of 3, got {args.out_dim}")
    print(format_table(table_rows(args.in_features, args.out_dim), args.in_features, args.out_dim))
    return 0
