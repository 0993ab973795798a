"""Where a hand's image patch went between two frames: normalised cross-correlation (NCC).

The tracker moves each hand's crop box with this, not with the model's own 2-D joints: a model
trained on crops centred on the hand (as handuq's and HaMeR's are, from the hand's own box)
largely echoes the crop it is given, so its projected joints follow the crop more than the hand
(``docs/predict.md``, "Hands in video", measured).

Method: the previous frame's patch inside the box (grey, reduced by block means so that its
longer side is at most :data:`TEMPLATE_PX`) is compared with every placement in a window of the
current frame ``SEARCH_SCALE`` times the box's size around it; the placement of the highest NCC

    NCC(u) = sum_x (T(x) - mean T) (S(x + u) - mean S_u) / (|T - mean T| |S_u - mean S_u|)

moves the box (to a sub-pixel peak, a parabola through its neighbours). The correlation is done
with FFTs and the window sums with integral images, ``O(A log A)`` in the window's area ``A``.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.signal import fftconvolve

__all__ = ["SEARCH_SCALE", "TEMPLATE_PX", "follow_patch", "grey"]

TEMPLATE_PX = 40
SEARCH_SCALE = 2.0


def grey(rgb: np.ndarray) -> np.ndarray:
    """``(H, W)`` float32 luminance in [0, 1] of ``rgb (H, W, 3)`` uint8 (ITU-R 601)."""
    return (rgb @ np.array([0.299, 0.587, 0.114], dtype=np.float32)) / np.float32(255.0)


def _cut(image: np.ndarray, x0: int, y0: int, x1: int, y1: int) -> np.ndarray:
    """``image[y0:y1, x0:x1]``, zero outside the image."""
    out = np.zeros((y1 - y0, x1 - x0), dtype=np.float32)
    height, width = image.shape
    sx0, sy0, sx1, sy1 = max(x0, 0), max(y0, 0), min(x1, width), min(y1, height)
    if sx1 > sx0 and sy1 > sy0:
        out[sy0 - y0 : sy1 - y0, sx0 - x0 : sx1 - x0] = image[sy0:sy1, sx0:sx1]
    return out


def _reduce(patch: np.ndarray, factor: int) -> np.ndarray:
    """Means of ``factor x factor`` blocks (the patch's sides are multiples of ``factor``)."""
    if factor == 1:
        return patch
    height, width = patch.shape
    return patch.reshape(height // factor, factor, width // factor, factor).mean(axis=(1, 3))


def _window_sums(image: np.ndarray, h: int, w: int) -> np.ndarray:
    """Sums of every ``h x w`` window of ``image`` (valid placements), by an integral image."""
    integral = np.pad(image, ((1, 0), (1, 0))).cumsum(0).cumsum(1)
    return integral[h:, w:] - integral[:-h, w:] - integral[h:, :-w] + integral[:-h, :-w]


def _ncc(search: np.ndarray, template: np.ndarray) -> np.ndarray:
    """NCC of ``template (h, w)`` at every valid placement in ``search``."""
    h, w = template.shape
    t = template - template.mean()
    t_norm = np.sqrt((t * t).sum())
    numerator = fftconvolve(search, t[::-1, ::-1], mode="valid")
    sums = _window_sums(search, h, w)
    squares = _window_sums(search * search, h, w)
    variance = np.clip(squares - sums * sums / (h * w), 0.0, None)
    return numerator / np.maximum(np.sqrt(variance) * t_norm, 1e-9)


def _subpixel(values: np.ndarray, i: int) -> float:
    if 0 < i < len(values) - 1:
        left, mid, right = values[i - 1], values[i], values[i + 1]
        denominator = left - 2.0 * mid + right
        if denominator < 0.0:
            return float(np.clip(0.5 * (left - right) / denominator, -0.5, 0.5))
    return 0.0


def follow_patch(
    previous_grey: np.ndarray, current_grey: np.ndarray, box_xyxy_px: np.ndarray
) -> tuple[np.ndarray, float]:
    """``(box (4,), score)``: ``box_xyxy_px`` moved to where its patch of ``previous_grey``
    lies in ``current_grey`` (both ``(H, W)``, :func:`grey`), and the NCC there (1 for the
    same patch; near 0 when nothing matches). Only the part of the box inside the image is
    the template (so a box leaving the image is not held by the image's border); the window
    is zero outside the image."""
    box = np.asarray(box_xyxy_px, dtype=np.float64)
    image_h, image_w = previous_grey.shape
    visible = np.array([max(box[0], 0.0), max(box[1], 0.0), min(box[2], image_w),
                        min(box[3], image_h)])  # fmt: skip
    width, height = visible[2] - visible[0], visible[3] - visible[1]
    if width < 2.0 or height < 2.0:
        return box, 0.0
    factor = max(1, math.ceil(max(box[2] - box[0], box[3] - box[1]) / TEMPLATE_PX))
    x0, y0 = int(math.floor(visible[0])), int(math.floor(visible[1]))
    tw = max(2, int(width // factor))
    th = max(2, int(height // factor))
    template = _reduce(_cut(previous_grey, x0, y0, x0 + tw * factor, y0 + th * factor), factor)
    mx = max(1, round((SEARCH_SCALE - 1.0) * tw / 2.0))  # margins in reduced pixels
    my = max(1, round((SEARCH_SCALE - 1.0) * th / 2.0))
    sx0, sy0 = x0 - mx * factor, y0 - my * factor
    search = _reduce(
        _cut(current_grey, sx0, sy0, sx0 + (tw + 2 * mx) * factor, sy0 + (th + 2 * my) * factor),
        factor,
    )
    if template.std() < 1e-6:
        return box, 0.0
    ncc = _ncc(search, template)
    row, col = np.unravel_index(int(np.argmax(ncc)), ncc.shape)
    dy = row + _subpixel(ncc[:, col], row) - my
    dx = col + _subpixel(ncc[row, :], col) - mx
    # a block's mean sits at its centre: the same offset in the template and the window
    shift = factor * np.array([dx, dy])
    return box + np.tile(shift, 2), float(ncc[row, col])
