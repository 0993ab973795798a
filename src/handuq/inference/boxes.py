"""A boxes file: the hands (and the camera) of each image, given instead of detected.

Example::

    from handuq.inference.boxes import boxes_for, read_boxes
    from handuq.inference.images import Predictor

    boxes = read_boxes("boxes.json")
    _, given = boxes_for("photos/a.jpg", boxes)
    [hands] = Predictor.from_checkpoint("run/last.ckpt").predict(
        ["photos/a.jpg"], boxes=[given.hands], K=given.K
    )

Format (``docs/predict.md``): ``{image name: [hand, ...] | {"hands": [hand, ...], "K": 3x3}}``,
a hand ``{"box": [x0, y0, x1, y1], "is_right": true}`` or ``[x0, y0, x1, y1(, is_right)]``
(:func:`handuq.inference.images.hand_box`, full-image pixels), ``K`` a pinhole matrix in pixels
(:func:`handuq.inference.images.check_intrinsics`). An image is named by its path as given,
its file name or its stem (:func:`boxes_for`). The whole file is checked when it is read; the
first problem raises :class:`~handuq.errors.InputError` naming the file, the entry and the box
(``handuq predict`` prints it as it is, hence the messages name its ``--max-hands``).
"""

from __future__ import annotations

import os
import reprlib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from handuq.errors import InputError, check_each
from handuq.fileio import SMALL_BYTES, read_json
from handuq.inference.inputs import HandBox, check_intrinsics, hand_box
from handuq.inference.limits import DEFAULT_MAX_HANDS

__all__ = ["ImageBoxes", "boxes_for", "read_boxes"]


@dataclass(frozen=True)
class ImageBoxes:
    """One image's entry: ``hands``, its checked boxes in the file's order, and ``K``, its
    ``(3, 3)`` float64 intrinsics in pixels, or ``None`` where the file gives none."""

    hands: list[HandBox]
    K: np.ndarray | None


def read_boxes(
    path: str | os.PathLike[str], max_hands: int = DEFAULT_MAX_HANDS
) -> dict[str, ImageBoxes]:
    """Read and check all of the boxes file ``path`` (see the module docstring); an image has
    at most ``max_hands`` hands. Returns ``{image name: ImageBoxes}``."""
    data = read_json(path, max_bytes=SMALL_BYTES)
    if not isinstance(data, dict):
        raise InputError(path, "expected an object {image name: hands}")
    return {str(key): _read_entry(path, str(key), entry, max_hands) for key, entry in data.items()}


def _read_entry(path: str | os.PathLike[str], name: str, entry: Any, max_hands: int) -> ImageBoxes:
    """One checked entry of the boxes file (see :func:`read_boxes`)."""
    where = f"entry {reprlib.repr(name)}"
    if isinstance(entry, list):
        entry = {"hands": entry}
    if (
        not isinstance(entry, dict)
        or not isinstance(entry.get("hands"), list)
        or not set(entry) <= {"hands", "K"}
    ):
        raise InputError(path, f"{where}: expected a list of hands or {{'hands': [...], 'K': ...}}")
    hands = entry["hands"]
    if len(hands) > max_hands:
        raise InputError(
            path, f"{where}: {len(hands)} hands, more than --max-hands {max_hands} (raise it with "
            f"--max-hands {len(hands)})",
        )  # fmt: skip
    checked = check_each(path, f"{where}: box", hands, hand_box)
    try:
        K = None if entry.get("K") is None else check_intrinsics(entry["K"])
    except ValueError as error:
        raise InputError(path, f"{where}: {error}") from None
    return ImageBoxes(checked, K)


def boxes_for(
    image: str | os.PathLike[str], boxes: Mapping[str, ImageBoxes]
) -> tuple[str | None, ImageBoxes | None]:
    """The entry of ``boxes`` naming ``image`` (by its path as given, else its file name, else
    its stem) and its key; ``(None, None)`` when none does."""
    image = Path(image)
    for key in (str(image), image.name, image.stem):
        if key in boxes:
            return key, boxes[key]
    return None, None
