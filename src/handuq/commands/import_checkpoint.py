"""``handuq import-checkpoint FILE.ckpt --out MODEL.ckpt``: convert HaMeR / release weights."""

from __future__ import annotations

import argparse
import sys

from handuq.heads import HEAD_KINDS

HELP = "import a HaMeR or paper-release checkpoint"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", metavar="FILE.ckpt", help="HaMeR or paper-release checkpoint")
    parser.add_argument("--out", required=True, metavar="MODEL.ckpt", help="handuq checkpoint")
    parser.add_argument("--preset", default="hamer", help="target model sizes (default: hamer)")
    parser.add_argument(
        "--head",
        choices=HEAD_KINDS,
        default=None,
        help="uncertainty head; default: the one in FILE (plain HaMeR: deterministic); "
        "a plain HaMeR checkpoint takes any head, freshly initialised",
    )
    parser.add_argument("--num-samples", type=int, default=25, help="Monte Carlo samples N")
    parser.add_argument(
        "--no-strict",
        dest="strict",
        action="store_false",
        help="initialise missing or mismatched tensors fresh instead of refusing",
    )


def run(args: argparse.Namespace) -> int:
    from handuq.models.checkpoint import CheckpointImportError, import_checkpoint
    from handuq.models.presets import PRESETS

    if args.preset not in PRESETS:
        print(f"unknown --preset {args.preset!r}; valid: {', '.join(PRESETS)}", file=sys.stderr)
        return 2
    try:
        report = import_checkpoint(
            args.checkpoint,
            args.out,
            preset=args.preset,
            head=args.head,
            num_samples=args.num_samples,
            strict=args.strict,
        )
    except CheckpointImportError as error:
        print(error.report.format(), file=sys.stderr)
        raise
    print(report.format())
    print(f"wrote {args.out}")
    return 0
