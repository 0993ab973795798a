"""``handuq predict``: 3-D hands with uncertainty for images, as JSON and PNG overlays.

Example::

    handuq predict photos/ --checkpoint run/last.ckpt --boxes boxes.json --out predictions/

For each image ``<stem>.json`` (a list of hands, schema in ``docs/predict.md``) and
``<stem>.png`` (skeleton, per-joint 2-D uncertainty ellipses, colourbar). A bad image or box
prints one line naming the file and the rest are still processed; the failures are listed at
the end and the exit code is 2. An unavailable ``--device`` or an output folder that cannot be
written is refused (one line, exit code 2) before the checkpoint is read.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from handuq.errors import HandUQError, InputError

HELP = "3-D hands with uncertainty for images: JSON and overlays"

_IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".gif")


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


_positive = _float_type("_positive", lambda value: value > 0, "a positive number")
_probability = _float_type("_probability", lambda value: 0 < value < 1, "a probability in (0, 1)")


def check_device(name: str) -> None:
    """Refuse, in one line, a torch device that is malformed or not available here."""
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
    parser.add_argument(
        "inputs",
        nargs="+",
        metavar="IMAGES_OR_FOLDER",
        help="image files, or folders whose image files are all predicted",
    )
    parser.add_argument("--checkpoint", required=True, help="a handuq checkpoint (.ckpt)")
    parser.add_argument(
        "--boxes",
        help="JSON: image file name -> hands (see docs/predict.md); "
        "images it does not name use the whole image as one right hand",
    )
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument(
        "--full-covariance",
        action="store_true",
        help="also write each hand's 63x63 covariance (cov_m2)",
    )
    parser.add_argument("--device", default="cpu", help="torch device (cpu, cuda, cuda:1, ...)")
    parser.add_argument(
        "--rescale-factor",
        type=_positive,
        default=2.0,
        help="HaMeR's box expansion (2.0 for tight hand boxes, 2.5 for detector boxes)",
    )
    parser.add_argument(
        "--confidence",
        type=_probability,
        default=0.95,
        help="probability mass inside each overlay ellipse (default 0.95)",
    )
    parser.add_argument("--no-overlay", action="store_true", help="write the JSON files only")


def _is_image_name(path: Path) -> bool:
    return (
        path.is_file() and not path.name.startswith(".") and path.suffix.lower() in _IMAGE_SUFFIXES
    )


def collect_images(inputs: list[str]) -> tuple[list[Path], list[str]]:
    """Image paths from files and folders (a folder's files with image suffixes, sorted).

    Returns the paths and one failure line per input that names nothing to read.
    """
    paths, failures = [], []
    for name in inputs:
        path = Path(name)
        if path.is_dir():
            found = sorted(p for p in path.iterdir() if _is_image_name(p))
            if not found:
                failures.append(str(InputError(path, "folder holds no image files")))
            paths.extend(found)
        elif path.exists():
            paths.append(path)
        else:
            failures.append(str(InputError(path, "no such file or folder")))
    return paths, failures


def read_boxes(path: str | Path) -> dict[str, dict[str, Any]]:
    """Read ``boxes.json``: ``{image name: [hand, ...] | {"hands": [...], "K": 3x3}}``.

    A hand is ``{"box": [x0, y0, x1, y1], "is_right": true}`` or ``[x0, y0, x1, y1(, is_right)]``.
    Returns ``{name: {"hands": [...], "K": array | None}}``; malformed files raise
    :class:`InputError` naming the file.
    """
    from handuq.fileio import read_json

    data = read_json(path)
    if not isinstance(data, dict):
        raise InputError(path, "expected an object {image name: hands}")
    entries = {}
    for name, entry in data.items():
        if isinstance(entry, list):
            entry = {"hands": entry}
        if not isinstance(entry, dict) or not isinstance(entry.get("hands"), list):
            raise InputError(
                path, f"entry {name!r}: expected a list of hands or {{'hands': [...]}}"
            )
        K = entry.get("K")
        if K is not None:
            K = np.asarray(K, dtype=np.float64)
            if K.shape != (3, 3) or not np.all(np.isfinite(K)):
                raise InputError(path, f"entry {name!r}: K must be a finite 3x3 matrix")
        entries[str(name)] = {"hands": entry["hands"], "K": K}
    return entries


def _entry_for(image: Path, boxes: dict[str, dict[str, Any]]) -> tuple[str | None, dict | None]:
    for key in (str(image), image.name, image.stem):
        if key in boxes:
            return key, boxes[key]
    return None, None


def _fail(failures: list[str], line: str) -> None:
    failures.append(line)
    print(f"handuq predict: error: {line}", file=sys.stderr)


def run(args: argparse.Namespace) -> int:
    from handuq.fileio import check_writable_folder, write_json
    from handuq.inference.images import Predictor, load_image
    from handuq.inference.overlay import OverlayHand, save_overlay

    check_device(args.device)
    check_writable_folder(args.out)
    boxes = read_boxes(args.boxes) if args.boxes else {}
    predictor = Predictor.from_checkpoint(
        args.checkpoint, device=args.device, rescale_factor=args.rescale_factor
    )
    images, missing = collect_images(args.inputs)
    failures: list[str] = []
    for line in missing:
        _fail(failures, line)
    out = Path(args.out)
    used_keys: set[str] = set()
    written: dict[str, Path] = {}
    hands_total = 0
    for image_path in images:
        try:
            stem = image_path.stem
            if stem in written:
                raise InputError(
                    image_path, f"output name {stem}.json is already used by {written[stem]}"
                )
            key, entry = _entry_for(image_path, boxes)
            if key is not None:
                used_keys.add(key)
            rgb = load_image(image_path)
            hands_in = None if entry is None else entry["hands"]
            K = None if entry is None else entry["K"]
            try:
                [hands] = predictor.predict(
                    [rgb], boxes=[hands_in], K=K, full_covariance=args.full_covariance
                )
            except InputError as error:  # boxes of an array image: name the image file
                raise InputError(image_path, error.problem) from None
            write_json(out / f"{stem}.json", [hand.to_json() for hand in hands])
            if not args.no_overlay:
                overlay = [
                    OverlayHand(h.joints_2d_px, h.joint_cov_2d_px2, h.uncertainty_m2) for h in hands
                ]
                save_overlay(out / f"{stem}.png", rgb, overlay, confidence=args.confidence)
            written[stem] = image_path
            hands_total += len(hands)
        except HandUQError as error:
            _fail(failures, str(error))
    for key in sorted(set(boxes) - used_keys):
        _fail(failures, str(InputError(args.boxes, f"entry {key!r} names no input image")))
    print(f"wrote {len(written)} image(s), {hands_total} hand(s) to {out}")
    if failures:
        print(f"handuq predict: {len(failures)} failure(s):", file=sys.stderr)
        for line in failures:
            print(f"  {line}", file=sys.stderr)
        return 2
    return 0
