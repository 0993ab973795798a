"""``handuq synth``: a synthetic dataset in FreiHAND's layout, rendered on the CPU.

Example::

    handuq synth --out data/synth --n 2000 --n-eval 400 --seed 0 --workers 2
    handuq synth --out data/easy --n 2000 --in-plane-deg 0 --back-view-rate 0 --clean-fraction 1
    handuq synth --out data/video --sequences 200 --n-val 8 --n-eval 8 --frames 300 --workers 2

The scene options (defaults: :class:`handuq.data.scenes.SceneConfig`) set how hard the data is.
``--sequences N`` writes synthetic video instead (:mod:`handuq.data.sequences`): ``N``
training sequences (labels only), ``--n-val`` validation and ``--n-eval`` evaluation sequences
(videos and labels) of ``--frames`` frames at ``--fps``, ``--width`` x ``--height``.
"""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass, fields

from tqdm import tqdm

from handuq.commands.arguments import add_flag, options_of
from handuq.data.scenes import SceneConfig
from handuq.data.synth import MAX_SIZE_PX, MIN_SIZE_PX, generate_dataset
from handuq.errors import HandUQError
from handuq.fileio import check_writable_folder
from handuq.training.config import SEED_LIMIT

HELP = "generate a synthetic dataset in FreiHAND's layout"


def _usable_cpus() -> int:
    """The CPUs this process may run on (its affinity where the system has one)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


@dataclass(frozen=True)
class _Number:
    """An integer option: ``flag``, its :func:`generate_dataset` ``keyword``, ``default``
    (``None``: required), the ``least`` and ``most`` values accepted (``None``: no bound),
    the reason for ``most`` and the help."""

    flag: str
    keyword: str
    default: int | None
    least: int
    help: str
    most: int | None = None
    why_most: str = ""

    @property
    def dest(self) -> str:
        """The option's name in the parsed arguments."""
        return self.flag.removeprefix("--").replace("-", "_")

    def check(self, value: int) -> None:
        """Raise :class:`HandUQError` for a value outside the option's range."""
        if self.most is None and value < self.least:
            raise HandUQError(f"{self.flag} must be at least {self.least}, got {value}")
        if self.most is not None and not self.least <= value <= self.most:
            why = f" ({self.why_most})" if self.why_most else ""
            raise HandUQError(
                f"{self.flag} must be in [{self.least}, {self.most}]{why}, got {value}"
            )


_NUMBERS = (
    _Number("--n", "n_train", None, 0, "number of training samples"),
    _Number("--n-eval", "n_eval", 0, 0, "number of evaluation samples"),
    _Number("--seed", "seed", 0, 0, "random seed (same seed, same bytes)", SEED_LIMIT - 1),
    _Number("--size", "size_px", 224, MIN_SIZE_PX, "image side in pixels", MAX_SIZE_PX),
    _Number("--workers", "workers", 1, 1, "processes to render with, at most one per CPU",
            _usable_cpus(), "the CPUs this process may use"),
)  # fmt: skip
SCENE_HELP = {
    "pose_scale": "size of the pose prior",
    "in_plane_deg": "turn about the optical axis, uniform in +- this",
    "tilt_std_deg": "std of the tilt out of the image plane",
    "back_view_rate": "share of hands seen from the back",
    "clean_fraction": "share of images without aleatoric corruption",
    "occluder_scale": "multiplies the occluders' radii",
}
# the options of --sequences mode: flag -> (default, help); their ranges are checked in
# _run_sequences (the counts) and by SequenceConfig (the video's fps and size)
_SEQUENCE_NUMBERS = {
    "--n-val": (0, "number of validation sequences (videos and labels)"),
    "--frames": (90, "frames per sequence"),
    "--fps": (30, "frames per second"),
    "--width": (640, "frame width in pixels (even)"),
    "--height": (480, "frame height in pixels (even)"),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's options."""
    parser.add_argument("--out", required=True, help="output folder (must not exist or be empty)")
    for option in _NUMBERS:
        required = " (required without --sequences)" if option.default is None else ""
        parser.add_argument(
            option.flag, type=int, default=option.default, help=option.help + required
        )
    parser.add_argument("--mano", default=None, help="MANO .pkl/.npz (default: procedural hand)")
    add_flag(parser, "--quiet", "no progress bar")
    options = parser.add_argument_group("scene (how hard the data is)")
    for item in fields(SceneConfig):
        options.add_argument(
            "--" + item.name.replace("_", "-"), type=float, default=item.default,
            help=SCENE_HELP[item.name],
        )  # fmt: skip
    video = parser.add_argument_group("synthetic video (--sequences)")
    video.add_argument(
        "--sequences", type=int, default=None, metavar="N",
        help="write N training sequences of video labels (and --n-val, --n-eval videos) "
        "instead of images",
    )  # fmt: skip
    for flag, (default, help_text) in _SEQUENCE_NUMBERS.items():
        video.add_argument(flag, type=int, default=None, help=f"{help_text} (default {default})")


def _dest(flag: str) -> str:
    return flag.removeprefix("--").replace("-", "_")


def run(args: argparse.Namespace) -> int:
    """Render the dataset (or, with ``--sequences``, the videos) and print where it is."""
    if args.sequences is not None:
        return _run_sequences(args)
    for flag in _SEQUENCE_NUMBERS:
        if getattr(args, _dest(flag)) is not None:
            raise HandUQError(f"{flag} applies to --sequences only")
    if args.n is None:
        raise HandUQError("the following arguments are required: --n (or --sequences)")
    for option in _NUMBERS:
        option.check(getattr(args, option.dest))
    if args.n + args.n_eval == 0:
        raise HandUQError("--n and --n-eval are both 0: nothing to render")
    try:
        scene = SceneConfig(**options_of(args, *SCENE_HELP))
    except ValueError as error:
        raise HandUQError(f"--{str(error).replace('_', '-')}") from None
    check_writable_folder(args.out)  # before the progress bar is drawn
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


def _run_sequences(args: argparse.Namespace) -> int:
    """``--sequences N``: write synthetic video (:func:`generate_sequences`)."""
    from handuq.data.sequences import MAX_FRAMES, SequenceConfig, generate_sequences

    if args.n is not None:
        raise HandUQError("--n counts images; with --sequences give the training sequences there")
    if args.size != 224:
        raise HandUQError("--size applies to images; give --width and --height with --sequences")
    for name in SCENE_HELP:
        default = next(f.default for f in fields(SceneConfig) if f.name == name)
        if getattr(args, name) != default:
            raise HandUQError(f"--{name.replace('_', '-')} applies to images, not --sequences")
    numbers = {
        flag: default if getattr(args, _dest(flag)) is None else getattr(args, _dest(flag))
        for flag, (default, _) in _SEQUENCE_NUMBERS.items()
    }
    counts = {"--sequences": args.sequences, "--n-val": numbers["--n-val"], "--n-eval": args.n_eval}
    for flag, value in counts.items():
        if value < 0:
            raise HandUQError(f"{flag} must be at least 0, got {value}")
    if not 2 <= numbers["--frames"] <= MAX_FRAMES:
        raise HandUQError(f"--frames must be in [2, {MAX_FRAMES}], got {numbers['--frames']}")
    for option in _NUMBERS:
        if option.flag in ("--seed", "--workers"):
            option.check(getattr(args, option.dest))
    total = sum(counts.values())
    if total == 0:
        raise HandUQError("--sequences, --n-val and --n-eval are all 0: nothing to write")
    try:
        config = SequenceConfig(
            fps=numbers["--fps"], width=numbers["--width"], height=numbers["--height"]
        )
    except ValueError as error:
        raise HandUQError(f"--{error}") from None
    check_writable_folder(args.out)
    with tqdm(total=total, unit="seq", disable=args.quiet) as bar:
        out = generate_sequences(
            args.out,
            args.sequences,
            numbers["--n-val"],
            args.n_eval,
            frames=numbers["--frames"],
            config=config,
            progress=bar.update,
            **options_of(args, "seed", "workers", "mano"),
        )
    print(
        f"wrote {args.sequences} training, {numbers['--n-val']} validation and {args.n_eval} "
        f"evaluation sequences of {numbers['--frames']} frames to {out}"
    )
    return 0
