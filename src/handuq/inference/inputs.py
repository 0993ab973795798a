"""What a prediction takes, checked: images (paths, arrays and PIL images, read to 8-bit RGB
and held to the limits of :mod:`handuq.inference.limits`), hand boxes (:class:`HandBox`) and
camera intrinsics. NumPy and PIL only, so that ``predict`` refuses a bad image or box before it
imports torch or loads a model."""

from __future__ import annotations

import math
import numbers
import os
import reprlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Union

import numpy as np
from PIL import Image

from handuq.data.image_io import read_rgb, rgb_array
from handuq.errors import InputError
from handuq.inference.limits import (
    DEFAULT_MAX_PIXELS,
    MAX_ASPECT_RATIO,
    MAX_DECODABLE_PIXELS,
    MIN_SIDE_PX,
)

__all__ = [
    "MAX_BOX_PER_IMAGE_SIDE",
    "MAX_COORDINATE_PX",
    "HandBox",
    "ImageInput",
    "check_box_in_image",
    "check_intrinsics",
    "hand_box",
    "load_image",
]

ImageInput = Union[str, os.PathLike, np.ndarray, Image.Image]  # noqa: UP007 - runtime alias


def load_image(
    image: ImageInput, index: int | None = None, max_pixels: int = DEFAULT_MAX_PIXELS
) -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB from a path, an array or a PIL image.

    Arrays must be ``(H, W, 3)`` uint8 (RGB); ``(H, W)`` greyscale and ``(H, W, 4)`` RGBA are
    converted; files and PIL images of any mode are brought to 8-bit RGB by their real range
    and turned upright by their EXIF orientation (:mod:`handuq.data.image_io`). Every image must
    have at most ``max_pixels`` pixels, sides of at least ``MIN_SIDE_PX`` and an aspect ratio of
    at most ``MAX_ASPECT_RATIO``; a file's size is checked from its header, before it is decoded.
    Files that are not regular files holding a readable image, and images of another size,
    raise :class:`InputError` naming the file (or, for arrays and PIL images, ``index`` as the
    sample).
    """
    if isinstance(image, Image.Image):
        _check_size(*image.size, max_pixels, None, index)
        return rgb_array(image, sample=index)
    if isinstance(image, np.ndarray):
        if image.dtype != np.uint8:
            raise InputError(None, f"image array must be uint8, got {image.dtype}", sample=index)
        if image.ndim == 2:
            image = np.repeat(image[..., None], 3, axis=-1)
        if image.ndim != 3 or image.shape[2] not in (3, 4):
            raise InputError(
                None, f"image array must be (H, W, 3) RGB, got shape {image.shape}", sample=index
            )
        _check_size(image.shape[1], image.shape[0], max_pixels, None, index)
        return np.ascontiguousarray(image[..., :3])
    return _read_image_file(image, max_pixels)


def _read_image_file(path: str | os.PathLike[str], max_pixels: int) -> np.ndarray:
    """Decode an image file (its first frame, upright) to ``(H, W, 3)`` uint8 RGB by the one
    reader (:func:`handuq.data.image_io.read_rgb`); the size is checked from the header
    first."""
    try:
        return read_rgb(path, check_size=lambda w, h: _check_size(w, h, max_pixels, path, None))
    except Image.DecompressionBombError:
        raise InputError(
            path, f"image of more than {MAX_DECODABLE_PIXELS} pixels, over the limit of "
            f"{max_pixels} pixels (--max-pixels)",
        ) from None  # fmt: skip


def _check_size(
    width: int, height: int, max_pixels: int, where: str | os.PathLike | None, index: int | None
) -> None:
    """Refuse an image of more than ``max_pixels``, a side under ``MIN_SIDE_PX`` or an aspect
    ratio over ``MAX_ASPECT_RATIO``."""
    size = f"{width}x{height} image"
    if width * height > max_pixels:
        problem = (
            f"{size} has {width * height} pixels, over the limit of {max_pixels} (--max-pixels)"
        )
    elif min(width, height) < MIN_SIDE_PX:
        problem = f"{size}: a side under {MIN_SIDE_PX} px"
    elif max(width, height) > MAX_ASPECT_RATIO * min(width, height):
        problem = f"{size}: an aspect ratio over {MAX_ASPECT_RATIO}:1"
    else:
        return
    raise InputError(where, problem, sample=index)


MAX_COORDINATE_PX = 1e6
MAX_BOX_PER_IMAGE_SIDE = 4  # a box's sides: at most this many times the image's longer side


@dataclass(frozen=True)
class HandBox:
    """A hand to predict: ``box_xyxy_px (4,)`` = x0, y0, x1, y1 in full-image pixels.

    Raises :class:`ValueError` unless the four are numbers (booleans are not) within
    ``MAX_COORDINATE_PX`` of the origin with ``x1 > x0`` and ``y1 > y0``, and ``is_right`` is
    a boolean. The coordinates are stored as a tuple of floats.
    """

    box_xyxy_px: tuple[float, float, float, float]
    is_right: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.is_right, (bool, np.bool_)):
            raise ValueError(f"is_right must be true or false, got {reprlib.repr(self.is_right)}")
        object.__setattr__(self, "is_right", bool(self.is_right))
        object.__setattr__(self, "box_xyxy_px", _box_coordinates(self.box_xyxy_px))


def _is_real(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def _numbers(values: Any, shape: tuple[int, ...], expected: str) -> np.ndarray:
    """``values`` (nested sequences or an array) as a float64 array of ``shape``; other shapes
    and entries that are not real numbers (booleans, strings, ``None``) raise
    :class:`ValueError` saying what was ``expected``. An integer beyond the float range is
    ``inf``."""
    try:
        cells = np.asarray(values, dtype=object)
    except ValueError:  # ragged nesting numpy cannot lay out
        cells = np.empty(0, dtype=object)
    if cells.shape != shape or not all(_is_real(v) for v in cells.flat):
        raise ValueError(f"expected {expected}, got {reprlib.repr(values)}")
    return np.array([_float(v) for v in cells.flat], dtype=np.float64).reshape(shape)


def _float(value: numbers.Real) -> float:
    try:
        return float(value)
    except OverflowError:
        return math.inf if value > 0 else -math.inf


def _box_text(box: np.ndarray | Sequence[float]) -> str:
    return "[" + ", ".join(f"{v:g}" for v in box) + "]"


def _box_coordinates(values: Any) -> tuple[float, float, float, float]:
    """The four coordinates of a box as floats, checked (see :class:`HandBox`)."""
    box = _numbers(values, (4,), "4 numbers [x0, y0, x1, y1]")
    if not np.all(np.abs(box) <= MAX_COORDINATE_PX):  # NaN fails too
        raise ValueError(
            f"{_box_text(box)} has a coordinate that is not finite or beyond "
            f"+-{MAX_COORDINATE_PX:g} px"
        )
    x0, y0, x1, y1 = box.tolist()
    if x1 <= x0 or y1 <= y0:
        raise ValueError(
            f"{_box_text(box)} has a zero or negative width or height (needs x1 > x0 and y1 > y0)"
        )
    return x0, y0, x1, y1


def hand_box(hand: HandBox | Sequence[Any] | Mapping[str, Any]) -> HandBox:
    """A :class:`HandBox` from one, from ``[x0, y0, x1, y1(, is_right)]`` or from
    ``{"box": [...], "is_right": bool}``; raises :class:`ValueError` saying what is wrong."""
    if isinstance(hand, HandBox):
        return hand
    if isinstance(hand, Mapping):
        if "box" not in hand or not set(hand) <= {"box", "is_right"}:
            raise ValueError(
                "a hand is {'box': [x0, y0, x1, y1], 'is_right': true|false}, got keys "
                + reprlib.repr(sorted(map(str, hand)))
            )
        return HandBox(hand["box"], hand.get("is_right", True))
    if isinstance(hand, (list, tuple)) and len(hand) == 5:
        return HandBox(hand[:4], hand[4])
    return HandBox(hand)


def check_intrinsics(K: Any) -> np.ndarray:
    """``K`` as a ``(3, 3)`` float64 pinhole matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``.

    Raises :class:`ValueError` unless it is a 3x3 matrix of finite numbers (booleans are not)
    with that last row, no skew (:func:`handuq.geometry.cam_crop_to_full` assumes none) and
    positive focal lengths.
    """
    matrix = _numbers(K, (3, 3), "K as a 3x3 matrix of numbers")
    if not np.all(np.isfinite(matrix)):
        raise ValueError(f"K must be finite, got {matrix.tolist()}")
    if matrix[2].tolist() != [0.0, 0.0, 1.0]:
        raise ValueError(f"K's last row must be [0, 0, 1], got {_box_text(matrix[2])}")
    if matrix[0, 1] != 0 or matrix[1, 0] != 0:
        raise ValueError(f"K must have no skew (K[0][1] = K[1][0] = 0), got {matrix.tolist()}")
    if not (matrix[0, 0] > 0 and matrix[1, 1] > 0):
        raise ValueError(
            f"K's focal lengths must be positive, got fx = {matrix[0, 0]:g}, fy = {matrix[1, 1]:g}"
        )
    return matrix


def check_box_in_image(box: HandBox, image_rgb: np.ndarray) -> None:
    """A box must overlap the image (``[-0.5, W - 0.5] x [-0.5, H - 0.5]``) and its sides be
    at most ``MAX_BOX_PER_IMAGE_SIDE`` times the image's longer side; :class:`ValueError`."""
    height, width = image_rgb.shape[:2]
    x0, y0, x1, y1 = box.box_xyxy_px
    text = _box_text(box.box_xyxy_px)
    if x1 <= -0.5 or y1 <= -0.5 or x0 >= width - 0.5 or y0 >= height - 0.5:
        raise ValueError(f"{text} lies outside the {width}x{height} image")
    if max(x1 - x0, y1 - y0) > MAX_BOX_PER_IMAGE_SIDE * max(width, height):
        raise ValueError(
            f"{text} is over {MAX_BOX_PER_IMAGE_SIDE} times the size of the {width}x{height} image"
        )
