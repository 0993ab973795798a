"""``handuq import-checkpoint FILE.ckpt --out MODEL.ckpt``: convert HaMeR / release weights.

Prints the import report (every tensor mapped, ignored for a stated reason, or listed as
missing / unexpected / shape-mismatched); a strict import with problems prints it to stderr,
then the one-line error, and exits with code 2.
"""

from __future__ import annotations

import argparse
import sys

from handuq.commands.arguments import options_of
from handuq.models.hamer_import import CheckpointImportError, import_checkpoint
from handuq.models.presets import MODEL_PRESETS

HELP = "import a HaMeR or paper-release checkpoint"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", metavar="FILE.ckpt", help="HaMeR or paper-release checkpoint")
    parser.add_argument("--out", required=True, metavar="MODEL.ckpt", help="handuq checkpoint")
    parser.add_argument(
        "--preset", choices=list(MODEL_PRESETS), default="hamer", help="target model sizes"
    )
    parser.add_argument(
        "--head",
        default=None,
        metavar="KIND",
        help="uncertainty head kind (`handuq params` lists them); default: the one in FILE "
        "(plain HaMeR: deterministic); a plain HaMeR checkpoint takes any head, freshly "
        "initialised",
    )
    parser.add_argument(
        "--no-strict",
        dest="strict",
        action="store_false",
        help="initialise missing or mismatched tensors fresh instead of refusing",
    )


def run(args: argparse.Namespace) -> int:
    try:
        options = options_of(args, "preset", "head", "strict")
        report = import_checkpoint(args.checkpoint, args.out, **options)
    except CheckpointImportError as error:
        print(error.report.format(), file=sys.stderr)
        raise
    print(report.format())
    print(f"wrote {args.out}")
    return 0
