"""``handuq demo``: the paper's study end to end on the embedded defaults.

Example::

    handuq demo --preset quick --out runs/demo
"""

from __future__ import annotations

import argparse
import shlex
import sys

from handuq.commands.arguments import add_flag
from handuq.demo.presets import DEMO_PRESETS

HELP = "reproduce the paper's study end to end on the embedded defaults"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--preset",
        choices=tuple(DEMO_PRESETS),
        default="quick",
        help="sizes and schedules: "
        + "; ".join(f"{p.name}: {p.expected}" for p in DEMO_PRESETS.values()),
    )
    parser.add_argument("--out", default="runs/demo", help="output folder (default runs/demo)")
    parser.add_argument("--seed", type=int, default=0, help="seed of data, training and bootstrap")
    parser.add_argument(
        "--mano", default=None, help="MANO_RIGHT.pkl or .npz to use instead of the procedural hand"
    )
    add_flag(parser, "--no-progress", "no progress bars")


def run(args: argparse.Namespace) -> int:
    from handuq.demo.run import run_demo
    from handuq.training.config import check_seed

    check_seed("--seed", args.seed)  # before any data is made, as train and synth do

    command = "handuq " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv else ""
    run_demo(
        args.preset,
        args.out,
        seed=args.seed,
        mano=args.mano,
        progress=not args.no_progress,
        command=command.strip() or f"handuq demo --preset {args.preset} --out {args.out}",
    )
    return 0
