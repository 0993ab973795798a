"""``handuq convert-mano IN.pkl OUT.npz``: a pickle-free copy of a MANO model.

The input is read with the restricted unpickler of :mod:`handuq.hand.mano_io` (no chumpy,
nothing executed); the output loads with ``numpy.load(OUT, allow_pickle=False)``.
"""

from __future__ import annotations

import argparse

HELP = "convert a MANO pickle into a pickle-free .npz"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", metavar="IN.pkl", help="MANO_RIGHT.pkl / MANO_LEFT.pkl (or .npz)")
    parser.add_argument("output", metavar="OUT.npz", help="pickle-free output file")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from handuq.errors import InputError
    from handuq.hand import load_mano, save_mano_npz

    if Path(args.output).suffix.lower() != ".npz":
        raise InputError(args.output, "the output must be a .npz file")
    data = load_mano(args.input)
    path = save_mano_npz(data, args.output)
    print(f"wrote {path} ({len(data.v_template)} vertices, {len(data.f)} faces)")
    return 0
