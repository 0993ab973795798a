"""``handuq synth``: a synthetic dataset in FreiHAND's layout, rendered on the CPU.

Example::

    handuq synth --out data/synth --n 2000 --n-eval 400 --seed 0 --workers 2
    handuq synth --out data/easy --n 2000 --in-plane-deg 0 --back-view-rate 0 --clean-fraction 1

The scene options (defaults: :class:`handuq.data.synth.SceneConfig`) set how hard the data is.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, fields

from tqdm import tqdm

from handuq.data.synth import SceneConfig, generate_dataset
from handuq.errors import HandUQError

HELP = "generate a synthetic dataset in FreiHAND's layout"


@dataclass(frozen=True)
class _Number:
    """An integer option: ``flag``, its :func:`generate_dataset` ``keyword``, ``default``
    (``None``: required), the ``least`` value accepted and its help."""

    flag: str
    keyword: str
    default: int | None
    least: int
    help: str

    @property
    def dest(self) -> str:
        """The option's name in the parsed arguments."""
        return self.flag.removeprefix("--").replace("-", "_")


_NUMBERS = (
    _Number("--n", "n_train", None, 0, "number of training samples"),
    _Number("--n-eval", "n_eval", 0, 0, "number of evaluation samples"),
    _Number("--seed", "seed", 0, 0, "random seed (same seed, same bytes)"),
    _Number("--size", "size_px", 224, 32, "image side in pixels"),
    _Number("--workers", "workers", 1, 1, "processes to render with"),
)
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
    for option in _NUMBERS:
        parser.add_argument(
            option.flag, type=int, required=option.default is None, default=option.default,
            help=option.help,
        )  # fmt: skip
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
    for option in _NUMBERS:
        value = getattr(args, option.dest)
        if value < option.least:
            raise HandUQError(f"{option.flag} must be at least {option.least}, got {value}")
    if args.n + args.n_eval == 0:
        raise HandUQError("--n and --n-eval are both 0: nothing to render")
    try:
        scene = SceneConfig(**{name: getattr(args, name) for name in SCENE_HELP})
    except ValueError as error:
        raise HandUQError(f"--{str(error).replace('_', '-')}") from None
    with tqdm(total=args.n + args.n_eval, unit="img", disable=args.quiet) as bar:
        out = generate_dataset(
            args.out,
            **{option.keyword: getattr(args, option.dest) for option in _NUMBERS},
            mano=args.mano,
            progress=bar.update,
            scene=scene,
        )
    print(f"wrote {args.n} training and {args.n_eval} evaluation samples to {out}")
    return 0
