"""``handuq synth``: a synthetic dataset in FreiHAND's layout, rendered on the CPU.

Example::

    handuq synth --out data/synth --n 2000 --n-eval 400 --seed 0 --workers 2
    handuq synth --out data/easy --n 2000 --in-plane-deg 0 --back-view-rate 0 --clean-fraction 1

The scene options (defaults: :class:`handuq.data.synth.SceneConfig`) set how hard the data is.
"""

from __future__ import annotations

import argparse
from dataclasses import fields

from tqdm import tqdm

from handuq.data.synth import SceneConfig, generate_dataset
from handuq.errors import HandUQError

HELP = "generate a synthetic dataset in FreiHAND's layout"
SCENE_HELP = {
    "pose_scale": "size of the pose prior",
    "in_plane_deg": "turn about the optical axis, uniform in +- this",
    "tilt_std_deg": "std of the tilt out of the image plane",
    "back_view_rate": "share of hands seen from the back",
    "clean_fraction": "share of images without aleatoric corruption",
    "occluder_scale": "multiplies the occluders' radii",
}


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
    options = parser.add_argument_group("scene (how hard the data is)")
    for item in fields(SceneConfig):
        options.add_argument(
            "--" + item.name.replace("_", "-"), type=float, default=item.default,
            help=SCENE_HELP[item.name],
        )  # fmt: skip


def run(args: argparse.Namespace) -> int:
    """Render the dataset and print where it is."""
    for flag, value, least in (("--n", args.n, 0), ("--n-eval", args.n_eval, 0),
                               ("--size", args.size, 32), ("--workers", args.workers, 1),
                               ("--seed", args.seed, 0)):  # fmt: skip
        if value < least:
            raise HandUQError(f"{flag} must be at least {least}, got {value}")
    if args.n + args.n_eval == 0:
        raise HandUQError("--n and --n-eval are both 0: nothing to render")
    try:
        scene = SceneConfig(**{name: getattr(args, name) for name in SCENE_HELP})
    except ValueError as error:
        raise HandUQError(f"--{str(error).replace('_', '-')}") from None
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
            scene=scene,
        )
    print(f"wrote {args.n} training and {args.n_eval} evaluation samples to {out}")
    return 0
