"""``handuq track``: every hand through a video, fused over time with its covariance.

Example::

    handuq track clip.mp4 --out tracks/
    handuq track frames/ --fps 60 --smoother causal --checkpoint run/last.ckpt --out tracks/

The default checkpoint, ``handuq-wide-synth-tree`` (the kinematic tree fine-tuned on the
shipped backbone by ``make demo``), has seen synthetic hands only. Per video, ``STEM.jsonl``
(one line per frame), ``STEM.json`` (the tracks), ``STEM_overlay.mp4`` and ``STEM_sigma.png``
(:mod:`handuq.inference.track_output`; schema in ``docs/predict.md``).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from handuq.commands.arguments import add_choice, add_flag, path_text
from handuq.errors import HandUQError
from handuq.inference.limits import DEFAULT_MAX_PIXELS
from handuq.weights import DEFAULT_CHECKPOINT

HELP = "follow every hand through a video and fuse it over time with its covariance"


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if not 1 <= value <= 10**6:
        raise argparse.ArgumentTypeError(f"expected an integer in [1, 1000000], got {value}")
    return value


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(value) and 0 < value <= 1e6):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "inputs",
        nargs="+",
        type=path_text,
        metavar="VIDEO_OR_FRAMES_FOLDER",
        help="video files (mp4, mkv, webm, avi, mov, ...) or folders of frames",
    )
    parser.add_argument("--out", type=path_text, required=True, help="output folder")
    parser.add_argument(
        "--checkpoint",
        type=path_text,
        default=DEFAULT_CHECKPOINT,
        help=f"a handuq uncertainty checkpoint (default {DEFAULT_CHECKPOINT}, trained on "
        "synthetic hands only)",
    )
    add_choice(
        parser,
        "--smoother",
        ("offline", "causal", "none"),
        "offline: Rauch-Tung-Striebel over each whole track (default); causal: each frame from "
        "the frames up to it (live use); none: the model's per-frame output",
    )
    parser.add_argument(
        "--max-hands", type=_positive_int, default=2, help="most hands tracked at once (default 2)"
    )
    parser.add_argument(
        "--detect-every",
        type=_positive_int,
        default=10,
        help="frames between detection rounds (default 10)",
    )
    add_flag(
        parser, "--full-covariance", "also write each hand's 63x63 and fused 60x60 covariances"
    )
    add_flag(parser, "--no-overlay", "no overlay video")
    parser.add_argument(
        "--fps",
        type=_positive_float,
        help="frame rate of a frames folder (default 30), or a video's override",
    )
    parser.add_argument(
        "--intrinsics",
        type=_positive_float,
        nargs=4,
        metavar=("FX", "FY", "CX", "CY"),
        help="the camera (default: HaMeR's for the frame size)",
    )
    parser.add_argument(
        "--max-pixels",
        type=_positive_int,
        default=DEFAULT_MAX_PIXELS,
        help="largest frame (width x height), checked before decoding",
    )
    parser.add_argument("--device", default="cpu", help="torch device (cpu, cuda, ...)")
    add_flag(parser, "--quiet", "no progress bar")


def run(args: argparse.Namespace) -> int:
    from handuq.fileio import check_writable_folder

    check_writable_folder(args.out)
    for name in args.inputs:
        if not Path(name).exists():
            raise HandUQError(f"{name}: file not found")
    import numpy as np

    from handuq.inference.detect import HandDetector
    from handuq.inference.images import Predictor
    from handuq.inference.track_output import track_video
    from handuq.inference.tracker import default_motion
    from handuq.weights import resolve_checkpoint

    K = None
    if args.intrinsics is not None:
        fx, fy, cx, cy = args.intrinsics
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    predictor = Predictor.from_checkpoint(
        resolve_checkpoint(args.checkpoint), device=args.device, max_pixels=args.max_pixels
    )
    detector = HandDetector(max_hands=args.max_hands)
    motion = default_motion("causal" if args.smoother == "causal" else "offline")
    settings = {"checkpoint": str(args.checkpoint), "max_hands": args.max_hands,
                "detect_every": args.detect_every}  # fmt: skip
    for name in args.inputs:
        paths = track_video(
            name, predictor, detector, motion, args.out, smoother=args.smoother,
            max_hands=args.max_hands, detect_every=args.detect_every, K=K,
            full_covariance=args.full_covariance, overlay=not args.no_overlay, fps=args.fps,
            max_pixels=args.max_pixels, progress=not args.quiet, settings=settings,
        )  # fmt: skip
        print(f"{name}: wrote {', '.join(p.name for p in paths.values())}")
    return 0
