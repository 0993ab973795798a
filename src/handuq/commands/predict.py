"""``handuq predict``: 3-D hands with uncertainty for images, as JSON and PNG overlays.

Example::

    handuq predict photos/ --checkpoint run/last.ckpt --out predictions/
    handuq predict photos/ --checkpoint run/last.ckpt --boxes boxes.json --out predictions/

Without ``--boxes`` (or for an image it does not name) every hand of the image is found, with its
side, by :class:`handuq.inference.detect.HandDetector` (up to ``--max-hands``; an image without
hands gives an empty list); ``--whole-image`` instead makes the whole image one right hand.
For each image ``<stem>.json`` (a list of hands, schema in ``docs/predict.md``) and
``<stem>.png`` (skeleton, per-joint 2-D uncertainty ellipses, colourbar), both or neither.
With ``--mesh`` (a head with a vertex Gaussian) the overlay draws each hand's mesh under its
skeleton, each triangle coloured by its vertices' ``sqrt(trace Sigma_v)``.

Before the checkpoint is read, one line and exit code 2 refuse: an unavailable ``--device``, an
output folder that cannot be written, and a ``--boxes`` file with any problem (checked whole
by :func:`handuq.inference.boxes.read_boxes`: its structure, each box's types and coordinates,
``K``, at most ``--max-hands`` hands per image). The detector and the checkpoint are loaded for
the first image that can be read, so images that cannot are refused without either (and
without torch: well under a second). Then each image is one unit: an unreadable
file (a dangling or looping symbolic link, a FIFO, not an image), an image over
``--max-pixels`` (checked from its header, before decoding) or degenerate, a box outside its
image, outputs that would overwrite an input, a hand predicted behind the camera or a NaN
prediction, any error while predicting or writing it: one line naming the image, and the other
images are still predicted. The failures are listed again at the end and the exit code is 2.
"""

from __future__ import annotations

import argparse
import os
import reprlib
import sys
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

from handuq.commands.arguments import add_flag, path_text
from handuq.errors import HandUQError, InputError, printable
from handuq.weights import DEFAULT_CHECKPOINT

if TYPE_CHECKING:
    import numpy as np

    from handuq.inference.boxes import ImageBoxes
    from handuq.inference.detect import HandDetector
    from handuq.inference.images import Predictor

HELP = "3-D hands with uncertainty for images: JSON and overlays"

_IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".gif")
MAX_RESCALE_FACTOR = 10.0
_UNUSED_KEYS_SHOWN = 5


def _float_type(
    name: str, accepts: Callable[[float], bool], expected: str
) -> Callable[[str], float]:
    """An argparse ``type`` (``name`` in argparse's messages): the float of the text if
    ``accepts`` it, else an error saying it ``expected`` something else."""

    def parse(text: str) -> float:
        value = float(text)
        if not accepts(value):
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text}")
        return value

    parse.__name__ = name
    return parse


_rescale = _float_type(
    "_rescale",
    lambda value: 0 < value <= MAX_RESCALE_FACTOR,
    f"a number in (0, {MAX_RESCALE_FACTOR:g}]",
)
_probability = _float_type("_probability", lambda value: 0 < value < 1, "a probability in (0, 1)")


def _int_type(name: str, low: int, high: int) -> Callable[[str], int]:
    """An argparse ``type``: the integer of the text if it lies in ``[low, high]``."""

    def parse(text: str) -> int:
        value = int(text)
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(
                f"expected an integer from {low} to {high}, got {text}"
            )
        return value

    parse.__name__ = name
    return parse


def check_device(name: str) -> None:
    """Refuse, in one line, a torch device that is malformed or not available here."""
    if name == "cpu":  # always there; torch is imported only for another device
        return
    import torch

    try:
        device = torch.device(name)
    except RuntimeError as error:
        raise HandUQError(f"--device {name!r}: {error}") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise HandUQError(f"--device {name!r}: CUDA is not available on this machine")
    if (
        device.type == "cuda"
        and device.index is not None
        and device.index >= torch.cuda.device_count()
    ):
        raise HandUQError(f"--device {name!r}: only {torch.cuda.device_count()} CUDA device(s)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from handuq.inference.limits import (
        DEFAULT_MAX_HANDS,
        DEFAULT_MAX_PIXELS,
        MAX_DECODABLE_PIXELS,
        MIN_SIDE_PX,
    )

    parser.add_argument(
        "inputs",
        nargs="+",
        type=path_text,
        metavar="IMAGES_OR_FOLDER",
        help="image files, or folders whose image files are all predicted",
    )
    parser.add_argument(
        "--checkpoint",
        type=path_text,
        default=DEFAULT_CHECKPOINT,
        help=f"a handuq uncertainty checkpoint (.ckpt; default {DEFAULT_CHECKPOINT}, the "
        "demo's kinematic tree, trained on synthetic hands only)",
    )
    parser.add_argument(
        "--boxes",
        type=path_text,
        help="JSON: image file name -> hands (see docs/predict.md); "
        "the hands of images it does not name are detected",
    )
    add_flag(
        parser,
        "--whole-image",
        "no detection: an image --boxes does not name is one right hand, the whole image",
    )
    parser.add_argument("--out", type=path_text, required=True, help="output folder")
    add_flag(parser, "--full-covariance", "also write each hand's 63x63 covariance (cov_m2)")
    parser.add_argument("--device", default="cpu", help="torch device (cpu, cuda, cuda:1, ...)")
    parser.add_argument(
        "--rescale-factor",
        type=_rescale,
        default=2.0,
        help="HaMeR's box expansion (2.0 for tight hand boxes, 2.5 for detector boxes)",
    )
    parser.add_argument(
        "--confidence",
        type=_probability,
        default=0.95,
        help="probability mass inside each overlay ellipse (default 0.95)",
    )
    add_flag(parser, "--no-overlay", "write the JSON files only")
    add_flag(
        parser,
        "--mesh",
        "draw each hand's mesh in the overlay, coloured by its vertices' uncertainty (a head "
        "with a vertex Gaussian: mano_tangent, mano_tangent_full)",
    )
    parser.add_argument(
        "--max-pixels",
        type=_int_type("_max_pixels", MIN_SIDE_PX**2, MAX_DECODABLE_PIXELS),
        default=DEFAULT_MAX_PIXELS,
        help=f"largest image (width x height) read, checked before decoding "
        f"(default {DEFAULT_MAX_PIXELS})",
    )
    parser.add_argument(
        "--max-hands",
        type=_int_type("_max_hands", 1, 10**6),
        default=DEFAULT_MAX_HANDS,
        help=f"most hands one image may have in --boxes, and most hands detected "
        f"(default {DEFAULT_MAX_HANDS})",
    )


def _is_image_name(path: Path) -> bool:
    return not path.name.startswith(".") and path.suffix.lower() in _IMAGE_SUFFIXES


def collect_images(inputs: list[str]) -> tuple[list[Path], list[str]]:
    """Image paths from files and folders (a folder's entries with image suffixes, sorted).

    Whatever is not a folder is an image to read: the reader
    (:func:`handuq.inference.inputs.load_image`) says what is wrong with a missing file, a
    dangling or looping symbolic link, a FIFO. Returns the paths and one failure line per
    folder that cannot be listed or holds no image files.
    """
    paths, failures = [], []
    for name in inputs:
        path = Path(name)
        if not path.is_dir():
            paths.append(path)
            continue
        try:
            found = sorted(p for p in path.iterdir() if _is_image_name(p))
        except OSError as error:
            failures.append(str(InputError(path, f"cannot list the folder ({error.strerror})")))
            continue
        if not found:
            failures.append(str(InputError(path, "folder holds no image files")))
        paths.extend(found)
    return paths, failures


def _fail(failures: list[str], line: str) -> None:
    line = printable(line)
    failures.append(line)
    print(f"handuq predict: error: {line}", file=sys.stderr)


def _image_failure(image: Path, checkpoint: str, error: Exception) -> str:
    """The failure line of one image: a non-finite prediction names the checkpoint, then the
    image; an :class:`InputError` about the image names it already; any other error (an output
    file, memory) is the CLI's one-line report after the image."""
    from handuq.errors import NonFinitePrediction, report_error

    if isinstance(error, NonFinitePrediction):
        return str(InputError(checkpoint, f"{image}: {error.problem}; nothing written"))
    if isinstance(error, InputError) and error.path == str(image):
        return str(error)
    return f"{image}: {report_error(error)}"


def _unused_entries(path: str | Path, keys: list[str]) -> str:
    """One line for the ``boxes.json`` entries that name no input image."""
    if len(keys) == 1:
        return str(InputError(path, f"entry {reprlib.repr(keys[0])} names no input image"))
    shown = ", ".join(reprlib.repr(key) for key in keys[:_UNUSED_KEYS_SHOWN])
    more = len(keys) - _UNUSED_KEYS_SHOWN
    tail = f" and {more} more" if more > 0 else ""
    return str(InputError(path, f"{len(keys)} entries name no input image: {shown}{tail}"))


def _check_output_names(
    image: Path, out: Path, suffixes: tuple[str, ...], written: dict[str, Path]
) -> None:
    """Refuse, before predicting, an image whose outputs (``out/<stem><suffix>``) would
    overwrite another image's or the image itself, or are not regular files
    (:func:`handuq.fileio.check_output_path`)."""
    from handuq.fileio import check_output_path

    stem = image.stem
    if stem in written:
        raise InputError(image, f"output name {stem}.json is already used by {written[stem]}")
    for suffix in suffixes:
        target = out / f"{stem}{suffix}"
        if os.path.realpath(target) == os.path.realpath(image):
            raise InputError(image, f"its output {target} would overwrite the image itself")
        check_output_path(target)


def _predict_image(
    predictor: Predictor,
    detector: HandDetector | None,
    image: Path,
    rgb: np.ndarray,
    entry: ImageBoxes | None,
    out: Path,
    args: argparse.Namespace,
) -> int:
    """Predict one image ``rgb (H, W, 3)`` read from ``image`` (its ``--boxes`` entry, else the
    hands ``detector`` finds, else the whole image) and write ``<stem>.json`` and (unless
    ``--no-overlay``) ``<stem>.png``, both or neither (:func:`handuq.fileio.write_together`);
    returns its number of hands."""
    import numpy as np

    from handuq.fileio import check_finite, json_bytes, write_together
    from handuq.inference.inputs import HandBox
    from handuq.inference.overlay import OverlayHand, OverlayMesh, render_overlay

    found = None if entry is not None or detector is None else detector.detect(rgb)
    if entry is not None:
        boxes = [entry.hands]
    elif found is not None:
        boxes = [[HandBox(d.box_xyxy_px, d.is_right) for d in found]]
    else:
        boxes = None
    try:
        [hands] = predictor.predict(
            [rgb],
            boxes=boxes,
            K=None if entry is None else entry.K,
            full_covariance=args.full_covariance,
        )
        if found is not None:
            hands = [replace(h, detector_score=d.score) for h, d in zip(hands, found, strict=True)]
    except InputError as error:  # the predictor saw an array: name the image file
        raise type(error)(image, error.problem) from None
    png = None
    if not args.no_overlay:
        faces = predictor.model.hand_layer.faces.cpu().numpy() if args.mesh else None
        drawn = [
            OverlayHand(
                h.joints_2d_px,
                h.joint_cov_2d_px2,
                h.uncertainty_m2,
                h.is_right,
                None
                if faces is None
                else OverlayMesh(
                    h.vertices_2d_px,
                    h.vertices_m[:, 2],
                    faces,
                    np.linalg.norm(h.vertex_sigma_m, axis=-1),
                ),
            )  # fmt: skip
            for h in hands
        ]
        png = render_overlay(rgb, drawn, confidence=args.confidence)
    json_path = out / f"{image.stem}.json"
    records = [hand.to_json() for hand in hands]
    check_finite(records, json_path)
    overlay = {} if png is None else {out / f"{image.stem}.png": png}
    write_together({**overlay, json_path: json_bytes(records)})  # the JSON lands last
    return len(hands)


def _detector(max_hands: int) -> HandDetector:
    """The hand detector (one line and exit 2 when its runtime is not installed)."""
    from handuq.inference.detect import HandDetector

    return HandDetector(max_hands=max_hands)


def run(args: argparse.Namespace) -> int:
    from handuq.fileio import check_writable_folder
    from handuq.inference.boxes import boxes_for, read_boxes
    from handuq.inference.inputs import load_image

    check_device(args.device)
    if args.mesh and args.no_overlay:
        raise HandUQError("--mesh draws the mesh in the overlay: it cannot go with --no-overlay")
    check_writable_folder(args.out)
    boxes = read_boxes(args.boxes, args.max_hands) if args.boxes else {}
    images, unlisted = collect_images(args.inputs)
    # the detector only where an image has no --boxes entry (its runtime is an extra)
    unboxed = any(boxes_for(image, boxes)[1] is None for image in images)
    predictor: Predictor | None = None
    detector: HandDetector | None = None
    failures: list[str] = []
    for line in unlisted:
        _fail(failures, line)
    out = Path(args.out)
    suffixes = (".json",) if args.no_overlay else (".json", ".png")
    used_keys: set[str] = set()
    written: dict[str, Path] = {}
    hands_total = empty = 0
    for image in images:
        key, entry = boxes_for(image, boxes)
        if key is not None:
            used_keys.add(key)
        try:
            _check_output_names(image, out, suffixes, written)
            rgb = load_image(image, max_pixels=args.max_pixels)
        except Exception as error:  # noqa: BLE001 - one line per image; the others go on
            _fail(failures, _image_failure(image, args.checkpoint, error))
            continue
        if predictor is None:  # loaded for the first readable image: a bad one is refused fast
            from handuq.inference.images import Predictor

            detector = _detector(args.max_hands) if unboxed and not args.whole_image else None
            predictor = Predictor.from_checkpoint(
                args.checkpoint,
                device=args.device,
                rescale_factor=args.rescale_factor,
                max_pixels=args.max_pixels,
            )
            if args.mesh and not predictor.covers_vertices:
                raise InputError(
                    args.checkpoint,
                    f"--mesh needs a head with vertex uncertainty (mano_tangent, "
                    f"mano_tangent_full); this checkpoint's head is {predictor.model.head_kind}",
                )
        try:
            hands = _predict_image(predictor, detector, image, rgb, entry, out, args)
            hands_total += hands
            empty += hands == 0
            written[image.stem] = image
        except Exception as error:  # noqa: BLE001 - one line per image; the others go on
            _fail(failures, _image_failure(image, args.checkpoint, error))
    unused = sorted(set(boxes) - used_keys)
    if unused:
        _fail(failures, _unused_entries(args.boxes, unused))
    no_hand = f" ({empty} without a hand)" if empty else ""
    print(printable(f"wrote {len(written)} image(s), {hands_total} hand(s){no_hand} to {out}"))
    if failures:
        print(f"handuq predict: {len(failures)} failure(s):", file=sys.stderr)
        for line in failures:
            print(f"  {line}", file=sys.stderr)
        return 2
    return 0
