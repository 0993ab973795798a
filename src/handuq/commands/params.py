"""``handuq params``: the paper's Table 1, formula and value beside our heads' measured count.

Example::

    handuq params --in-features 1024 --out-dim 63
"""

from __future__ import annotations

import argparse

from handuq.errors import InputError
from handuq.topology import JOINT_DIM, OUT_DIM
from handuq.uncertainty.parameter_table import ParamsRow, millions, table_rows

HELP = "print the paper's Table 1: parameters of each uncertainty head"


def format_table(rows: list[ParamsRow], d_f: int, d_o: int) -> str:
    """Plain-text table; measured counts include biases (+d_o per Linear readout)."""
    header = ("kind", "paper formula", "paper", "measured", "measured (exact)", "note")
    body = [
        (r.kind, r.formula, millions(r.paper_count), millions(r.measured_count),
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
