"""The one image reader: any image file PIL opens to ``(H, W, 3)`` uint8 RGB, upright.

Every command reads its images here (``predict`` and ``track``'s photos and frames through
:func:`handuq.inference.inputs.load_image`, the datasets' images through
:func:`handuq.data.dataset.load_rgb`). Each mode is brought to 8 bits by its real range, not
clipped at 255:

- ``1`` (bilevel): 0 or 255; ``L``, ``P``, ``RGB``, ``CMYK``, ``YCbCr``, ``LAB``, ``HSV``:
  PIL's conversion;
- alpha (``LA``, ``La``, ``PA``, ``RGBA``, ``RGBa``, a palette's transparency) is dropped: the
  colour as stored (premultiplied modes unpremultiplied first), as OpenCV's reader gives it;
- 16-bit integer (``I;16``, ``I;16B``, ...): ``round(v * 255 / 65535)``;
- 32-bit integer (``I``): read as 16-bit, values 0..65535 (how PIL holds a 16-bit file in this
  mode); other values are refused, their range being unknown;
- 32-bit float (``F``): the range is ``[0, 1]`` if its largest value is at most 1, else
  ``[0, 255]`` or ``[0, 65535]``, the first that holds it; NaN, infinities, negative values
  and values over 65535 are refused.

The EXIF orientation (tag 274, values 2..8) is applied, so a photo stored sideways is returned
as it is shown. An undecodable file, and a mode without a conversion to RGB (none that PIL
13 opens), raise :class:`InputError` naming the file.
"""

from __future__ import annotations

import io
import os
import struct
import warnings
from collections.abc import Callable

import numpy as np
from PIL import Image, ImageOps, UnidentifiedImageError

from handuq.errors import InputError
from handuq.fileio import open_regular_file

__all__ = ["read_rgb", "rgb_array"]

ORIENTATION_TAG = 274  # EXIF's Orientation: 1 upright, 2..8 mirrored and/or turned
WIDE_INT_MAX = 65535  # the largest value of an ``I`` (32-bit integer) image read as 16-bit
FLOAT_RANGES = (1.0, 255.0, 65535.0)  # an ``F`` image's range: the first holding its maximum
_UNPREMULTIPLIED = {"La": "LA", "RGBa": "RGBA"}
# what PIL raises for a damaged file (KeyError: a plugin meeting a raw mode it does not know)
_DECODE_ERRORS = (OSError, SyntaxError, ValueError, EOFError, struct.error, KeyError)


def read_rgb(
    path: str | os.PathLike[str],
    data: bytes | None = None,
    member: str = "",
    sample: int | None = None,
    check_size: Callable[[int, int], None] | None = None,
) -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB of the image file ``path`` (a regular file) or, given ``data``,
    of those bytes (the ``member`` of the archive ``path``); its first frame, upright.

    ``check_size(width, height)`` is called with the size in the header, before the pixels are
    decoded (it raises to refuse). PIL's warnings about odd files are not printed. An unreadable
    file or mode raises :class:`InputError` naming ``path`` (and ``member``) and ``sample``;
    PIL's ``DecompressionBombError`` (an image too large for PIL to open) is left to the caller,
    which knows the limit to name.
    """
    where = f"{member}: " if member else ""
    if data is None:
        try:
            handle = open_regular_file(path)
        except InputError as error:
            raise InputError(path, error.problem, sample=sample) from None
    else:
        handle = io.BytesIO(data)
    with handle, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            with Image.open(handle) as image:
                if check_size is not None:
                    check_size(*image.size)
                return rgb_array(image, path, sample, member)
        except UnidentifiedImageError:
            raise InputError(
                path, f"{where}not an image file (PIL knows no such format)", sample=sample
            ) from None
        except _DECODE_ERRORS as error:
            raise InputError(path, f"{where}cannot read image ({error})", sample=sample) from None


def rgb_array(
    image: Image.Image,
    path: str | os.PathLike[str] | None = None,
    sample: int | None = None,
    member: str = "",
) -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB of a PIL image of any mode, its EXIF orientation applied (see
    the module's docstring); 16/32-bit or float values out of their range raise
    :class:`InputError` naming ``path`` (and ``member``) and ``sample``, a mode PIL cannot
    convert to RGB its ``ValueError``."""
    if image.getexif().get(ORIENTATION_TAG, 1) in range(2, 9):
        image = ImageOps.exif_transpose(image)
    mode = _UNPREMULTIPLIED.get(image.mode, image.mode)
    if mode != image.mode:
        image = image.convert(mode)
    if mode.startswith("I;16") or mode in ("I", "F"):
        values = np.asarray(image)
        try:
            grey = _wide_to_8bit(values, mode)
        except ValueError as error:
            where = f"{member}: " if member else ""
            raise InputError(path, f"{where}{mode} image {error}", sample=sample) from None
        return np.repeat(grey[..., None], 3, axis=-1)
    return np.asarray(image.convert("RGB"))


def _wide_to_8bit(values: np.ndarray, mode: str) -> np.ndarray:
    """``(H, W)`` uint8 of the ``(H, W)`` values of a 16-bit, 32-bit integer or float image
    scaled from its range (module docstring); :class:`ValueError` for values out of it."""
    if mode == "F":
        if not np.isfinite(values).all():
            raise ValueError("has NaN or infinite values")
        low, high = float(values.min()), float(values.max())
        if low < 0 or high > FLOAT_RANGES[-1]:
            raise ValueError(f"has values {low:g}..{high:g}, outside 0..{FLOAT_RANGES[-1]:g}")
        top = next(top for top in FLOAT_RANGES if high <= top)
        return np.rint(values.astype(np.float32) * np.float32(255 / top)).astype(np.uint8)
    if mode == "I":
        low, high = int(values.min()), int(values.max())
        if low < 0 or high > WIDE_INT_MAX:
            raise ValueError(f"has values {low}..{high}, outside 0..{WIDE_INT_MAX} (16-bit)")
    wide = values.astype(np.uint32)
    return ((wide * 255 + WIDE_INT_MAX // 2) // WIDE_INT_MAX).astype(np.uint8)
