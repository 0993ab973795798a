"""Hand crops with HaMeR's box rule, as an explicit 2x3 affine map.

Convention:
    Pixel centres sit at integer coordinates (``x = col``, ``y = row``), as in
    ``cv2.warpAffine``. A crop of ``crop_size`` px is defined by a square box (centre
    ``center_px (2,)``, side ``box_size_px``) in the full image; the affine ``M (2, 3)`` maps
    full-image pixels to crop pixels::

        p_crop = crop_size / 2 + (crop_size / box_size_px) * R(rot)^T (p - center_px)

    (HaMeR's ``gen_trans_from_patch_cv``: the box's centre lands on pixel ``crop_size / 2``, a
    rotation ``rot_deg`` turns the box, so the image content turns by ``-rot_deg``). Crop
    coordinates are normalised like HaMeR's keypoints: ``p_crop / crop_size - 0.5`` in
    ``[-0.5, 0.5]``. An optional horizontal flip of the full image (``x -> W - 1 - x``) is
    applied before the box, as HaMeR flips the image before cropping.

The box rule (HaMeR's ``ViTDetDataset`` and ``expand_to_aspect_ratio``): the tight box of the
2-D joints (or a given box) is scaled by ``rescale_factor`` (2.0 for keypoint boxes as in
HaMeR's demo, 2.5 for detector boxes), grown to the ViT's aspect ``192 x 256`` (w x h), and the
square side is the larger of the two.
"""

from __future__ import annotations

import numpy as np

from handuq.compiled import kernel

__all__ = [
    "HAMER_ASPECT_WH",
    "apply_affine",
    "box_from_points",
    "crop_affine",
    "expand_to_aspect_ratio",
    "hamer_box",
    "normalise_crop_points",
    "warp_affine",
]

HAMER_ASPECT_WH = (192, 256)


def box_from_points(points_px: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """Tight box ``(4,)`` x0, y0, x1, y1 around ``points_px (N, 2)`` (only ``valid`` ones)."""
    pts = np.asarray(points_px, dtype=np.float64)
    if valid is not None and np.any(valid):
        pts = pts[np.asarray(valid, dtype=bool)]
    return np.concatenate([pts.min(0), pts.max(0)])


def expand_to_aspect_ratio(
    size_wh: np.ndarray, aspect_wh: tuple[int, int] | None = HAMER_ASPECT_WH
) -> np.ndarray:
    """Grow a box ``(w, h)`` (never shrink) to the aspect ``aspect_wh`` (HaMeR's rule)."""
    w, h = float(size_wh[0]), float(size_wh[1])
    if aspect_wh is None:
        return np.array([w, h])
    w_t, h_t = aspect_wh
    if h / w < h_t / w_t:
        return np.array([w, max(w * h_t / w_t, h)])
    return np.array([max(h * w_t / h_t, w), h])


def hamer_box(
    box_xyxy: np.ndarray,
    rescale_factor: float = 2.0,
    aspect_wh: tuple[int, int] | None = HAMER_ASPECT_WH,
) -> tuple[np.ndarray, float]:
    """``(center_px (2,), box_size_px)`` of HaMeR's square crop box for ``box_xyxy (4,)``."""
    box = np.asarray(box_xyxy, dtype=np.float64)
    center = (box[:2] + box[2:]) / 2.0
    size = expand_to_aspect_ratio(rescale_factor * (box[2:] - box[:2]), aspect_wh)
    return center, float(max(size.max(), 1.0))


def crop_affine(
    center_px: np.ndarray,
    box_size_px: float,
    crop_size: int,
    rot_deg: float = 0.0,
    flip_width: int | None = None,
) -> np.ndarray:
    """The ``(2, 3)`` map from full-image pixels to crop pixels (see module docstring).

    ``flip_width``: when given, the full image (of that width) is first mirrored,
    ``x -> flip_width - 1 - x``; ``center_px`` is in the *unflipped* image.
    """
    c = np.asarray(center_px, dtype=np.float64).copy()
    flip = np.eye(3)
    if flip_width is not None:
        flip = np.array([[-1.0, 0.0, flip_width - 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
        c[0] = flip_width - 1.0 - c[0]
    rad = np.deg2rad(rot_deg)
    rot = np.array([[np.cos(rad), -np.sin(rad)], [np.sin(rad), np.cos(rad)]])
    linear = (crop_size / box_size_px) * rot.T
    M = np.eye(3)
    M[:2, :2] = linear
    M[:2, 2] = crop_size / 2.0 - linear @ c
    return (M @ flip)[:2]


def apply_affine(points: np.ndarray, M: np.ndarray) -> np.ndarray:
    """Map ``points (*, N, 2)`` with ``M (2, 3)``."""
    return points @ np.asarray(M)[:, :2].T + np.asarray(M)[:, 2]


def normalise_crop_points(points_crop_px: np.ndarray, crop_size: int) -> np.ndarray:
    """Crop pixels to HaMeR's normalised coordinates ``p / crop_size - 0.5``."""
    return points_crop_px / crop_size - 0.5


def warp_affine(image: np.ndarray, M: np.ndarray, out_size: int, border: float = 0.0) -> np.ndarray:
    """Bilinear ``cv2.warpAffine`` equivalent: ``out[y, x] = image(M^-1 [x, y, 1])``.

    ``image (H, W, C)`` any numeric dtype; returns ``(out_size, out_size, C)`` float32; samples
    outside the image read ``border``. Source positions are computed in float64, the
    interpolation in float32 (a compiled kernel, :func:`_warp_kernel`).
    """
    src = np.ascontiguousarray(image, dtype=np.float32)
    if src.ndim != 3:
        raise ValueError(f"image: expected (H, W, C), got shape {src.shape}")
    full = np.vstack([np.asarray(M, dtype=np.float64), [0.0, 0.0, 1.0]])
    inv = np.ascontiguousarray(np.linalg.inv(full)[:2])
    return _warp_kernel(src, inv, int(out_size), np.float32(border))


@kernel()
def _warp_kernel(src: np.ndarray, inv: np.ndarray, out_size: int, border: np.float32) -> np.ndarray:
    """Bilinear samples of ``src (H, W, C)`` float32 at ``inv @ [x, y, 1]`` for each output
    pixel; taps outside the image read ``border``, and so does every pixel whose source
    position lies more than one pixel outside it."""
    height, width, channels = src.shape
    out = np.empty((out_size, out_size, channels), dtype=np.float32)
    one = np.float32(1.0)
    for y in range(out_size):
        for x in range(out_size):
            sx = inv[0, 0] * x + inv[0, 1] * y + inv[0, 2]
            sy = inv[1, 0] * x + inv[1, 1] * y + inv[1, 2]
            if sx < -1 or sx > width or sy < -1 or sy > height:
                for c in range(channels):
                    out[y, x, c] = border
                continue
            x0 = int(np.floor(sx))
            y0 = int(np.floor(sy))
            fx = np.float32(sx - x0)
            fy = np.float32(sy - y0)
            w00 = (one - fx) * (one - fy)
            w01 = fx * (one - fy)
            w10 = (one - fx) * fy
            w11 = fx * fy
            inside_y0 = 0 <= y0 < height
            inside_y1 = 0 <= y0 + 1 < height
            inside_x0 = 0 <= x0 < width
            inside_x1 = 0 <= x0 + 1 < width
            for c in range(channels):
                t00 = src[y0, x0, c] if inside_y0 and inside_x0 else border
                t01 = src[y0, x0 + 1, c] if inside_y0 and inside_x1 else border
                t10 = src[y0 + 1, x0, c] if inside_y1 and inside_x0 else border
                t11 = src[y0 + 1, x0 + 1, c] if inside_y1 and inside_x1 else border
                out[y, x, c] = t00 * w00 + t01 * w01 + t10 * w10 + t11 * w11
    return out
