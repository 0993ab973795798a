"""``handuq synth``: a synthetic dataset in FreiHAND's layout, rendered on the CPU.

Example::

    handuq synth --out data/synth --n 2000 --n-eval 400 --seed 0 --workers 2
"""

from __future__ import annotations

import argparse

from tqdm import tqdm

from handuq.data.synth import generate_dataset

HELP = "generate a synthetic dataset in FreiHAND's layout"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's options."""
    parser.add_argument("--out", required=True, help="output folder (must not exist or be empty)")
    parser.add_argument("--n", type=int, required=True, help="number of training samples")
    parser.add_argument("--n-eval", type=int, default=0, help="number of evaluation samples")
    parser.add_argument("--seed", type=int, default=0, help="random seed (same seed, same bytes)")
    parser.add_argument("--size", type=int, default=224, help="image side in pixels")
    parser.add_argument("--workers", type=int, default=1, help="processes to render with")
    parser.add_argument("--mano", default=None, help="MANO .pkl/.npz (default: procedural hand)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Render the dataset and print where it is."""
    with tqdm(total=args.n + args.n_eval, unit="img", disable=args.quiet) as bar:
        out = generate_dataset(
            args.out,
            n_train=args.n,
            n_eval=args.n_eval,
            seed=args.seed,
            size_px=args.size,
            workers=args.workers,
            mano=args.mano,
            progress=bar.update,
        )
    print(f"wrote {args.n} training and {args.n_eval} evaluation samples to {out}")
    return 0
