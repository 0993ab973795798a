"""Aleatoric corruption of rendered hands, with per-sample ground truth of its severity.

Why: the paper models input-dependent (aleatoric) noise whose errors are correlated between
joints. A clean synthetic render has neither. Each corruption here removes image evidence in a
way that a network cannot undo, and the structure of what is removed follows the hand:

* occluders (textured ellipses and capsules in front of the hand) cover a finger from a
  random joint to its tip, or a part of the palm, so the joints of one finger lose evidence
  together (errors correlated along the finger);
* motion blur (a linear kernel of random direction) smears every joint, most of all the thin
  fingertips;
* low light (a gain below 1 and a gamma) and sensor noise (signal-dependent Gaussian, stronger
  in the dark as in a real sensor) reduce the contrast of the whole hand.

Every sample draws one overall ``severity`` in ``[0, 1]`` (0 for a share of clean samples);
each component is switched on with a probability that grows with it, and its strength scales
with it. The drawn parameters are returned as :class:`Corruption` so that reports can slice
errors by them. Images are ``(H, W, 3)`` float32 in ``[0, 1]``; pixel centres as in
:mod:`handuq.data.render`.
"""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass, field

import numpy as np

from handuq.topology import FINGER_JOINTS, NUM_JOINTS

__all__ = [
    "Corruption",
    "apply_corruption",
    "joint_visibility",
    "tissue_tolerance",
    "sample_corruption",
]

# Palm parts an occluder may cover: wrist with the thumb base, the whole metacarpal row, the
# radial half (index/middle bases) and the ulnar half (ring/little bases).
PALM_PARTS: tuple[tuple[int, ...], ...] = ((0, 1, 5), (5, 9, 13, 17), (0, 5, 9), (0, 13, 17))
MAX_BLUR_PX_AT_224 = 14.0
MAX_NOISE_SIGMA = 0.08
MIN_LIGHT_GAIN = 0.25
NOISE_BANK_SIZE = 1 << 21
TISSUE_FACTOR = 2.0
TISSUE_MARGIN_M = 0.005
TISSUE_NEIGHBOURS = 8


@dataclass
class Corruption:
    """The drawn corruption of one sample.

    ``occluders``: list of dicts with ``kind`` ("finger" | "palm"), ``joints`` (the joints it
    targets), ``width_px`` (the capsule's radius, px) and ``colour``; ``blur_px`` kernel
    length (0: none) at ``blur_angle_rad``; ``noise_sigma`` in image units; ``light_gain``
    (1: none) and ``gamma``.
    """

    severity: float
    occluders: list[dict] = field(default_factory=list)
    blur_px: float = 0.0
    blur_angle_rad: float = 0.0
    noise_sigma: float = 0.0
    light_gain: float = 1.0
    gamma: float = 1.0

    def summary(self) -> dict:
        """JSON-ready scalars: severity and the strength of each component."""
        record = asdict(self)
        record["occluders"] = [
            {"kind": o["kind"], "joints": [int(j) for j in o["joints"]]} for o in self.occluders
        ]
        return record


def sample_corruption(
    rng: np.random.Generator,
    size_px: int,
    clean_fraction: float = 0.25,
    max_severity: float = 1.0,
    occluder_scale: float = 1.0,
) -> Corruption:
    """Draw the corruption of one sample (severity, then each component given it).

    ``occluder_scale`` multiplies every occluder's radius (the draws are the same whatever its
    value): at 1 a finger occluder about covers the finger, at 2 it often reaches the
    neighbouring finger too.
    """
    if rng.random() < clean_fraction:
        return Corruption(severity=0.0)
    severity = float(max_severity * rng.beta(1.3, 1.3))
    scale = size_px / 224.0
    occluders = []
    n_occ = rng.binomial(3, min(1.0, 0.25 + 0.6 * severity))
    for _ in range(n_occ):
        colour = rng.random(3).tolist()
        if rng.random() < 0.7:
            finger = FINGER_JOINTS[tuple(FINGER_JOINTS)[rng.integers(0, 5)]]
            start = int(rng.integers(0, 4))
            joints = list(finger[start:])
            width = float(rng.uniform(6, 16) * scale * (0.6 + severity) * occluder_scale)
            occluders.append(
                {"kind": "finger", "joints": joints, "width_px": width, "colour": colour}
            )
        else:
            joints = list(PALM_PARTS[rng.integers(0, len(PALM_PARTS))])
            width = float(rng.uniform(10, 24) * scale * (0.6 + severity) * occluder_scale)
            occluders.append(
                {"kind": "palm", "joints": joints, "width_px": width, "colour": colour}
            )
    blur = rng.random() < 0.2 + 0.6 * severity
    dark = rng.random() < 0.2 + 0.6 * severity
    return Corruption(
        severity=severity,
        occluders=occluders,
        blur_px=float(severity * rng.uniform(0.3, 1.0) * MAX_BLUR_PX_AT_224 * scale)
        if blur
        else 0.0,
        blur_angle_rad=float(rng.uniform(0, np.pi)),
        noise_sigma=float(MAX_NOISE_SIGMA * severity * rng.uniform(0.2, 1.0)),
        light_gain=float(1.0 - (1.0 - MIN_LIGHT_GAIN) * severity * rng.uniform(0.3, 1.0))
        if dark
        else 1.0,
        gamma=float(1.0 + 0.6 * severity * rng.random()) if dark else 1.0,
    )


def _capsule_mask(points_px: np.ndarray, radius_px: float, size_hw: tuple[int, int]) -> np.ndarray:
    """``(H, W)`` bool: pixels within ``radius_px`` of the polyline through ``points_px (N, 2)``."""
    height, width = size_hw
    lo = np.floor(points_px.min(0) - radius_px).astype(int)
    hi = np.ceil(points_px.max(0) + radius_px).astype(int)
    x0, y0 = max(lo[0], 0), max(lo[1], 0)
    x1, y1 = min(hi[0], width - 1), min(hi[1], height - 1)
    mask = np.zeros((height, width), dtype=bool)
    if x1 < x0 or y1 < y0:
        return mask
    yy = np.arange(y0, y1 + 1, dtype=np.float32)[:, None]
    xx = np.arange(x0, x1 + 1, dtype=np.float32)[None, :]
    dist2 = np.full((y1 - y0 + 1, x1 - x0 + 1), np.inf, dtype=np.float32)
    pts = np.asarray(points_px, dtype=np.float32)
    ends = zip(pts[:-1], pts[1:], strict=True) if len(pts) > 1 else [(pts[0], pts[0])]
    for (ax, ay), (bx, by) in ends:
        abx, aby = bx - ax, by - ay
        dx, dy = xx - ax, yy - ay
        t = np.clip((dx * abx + dy * aby) / max(abx * abx + aby * aby, 1e-12), 0.0, 1.0)
        dist2 = np.minimum(dist2, (dx - t * abx) ** 2 + (dy - t * aby) ** 2)
    mask[y0 : y1 + 1, x0 : x1 + 1] = dist2 <= radius_px**2
    return mask


@functools.cache
def _noise_bank() -> np.ndarray:
    """A fixed bank of standard normals (float32), the same in every process."""
    return np.random.default_rng(20_240_607).standard_normal(NOISE_BANK_SIZE, dtype=np.float32)


def _gaussian_noise(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Standard normal noise of ``shape``: a slice of the bank at a random offset (the bank is
    generated once, so each image costs a copy instead of ``prod(shape)`` normal draws)."""
    size = int(np.prod(shape))
    bank = _noise_bank()
    if size > bank.size:
        return rng.standard_normal(shape, dtype=np.float32)
    start = int(rng.integers(0, bank.size - size + 1))
    return bank[start : start + size].reshape(shape)


def _motion_blur(image: np.ndarray, length_px: float, angle_rad: float) -> np.ndarray:
    """Average of ``image`` shifted along a line of ``length_px`` (edge pixels repeated)."""
    taps = max(int(round(length_px)), 1)
    if taps <= 1:
        return image
    height, width = image.shape[:2]
    pad = taps
    padded = np.pad(image, ((pad, pad), (pad, pad), (0, 0)), mode="edge")
    out = np.zeros_like(image)
    for t in np.linspace(-0.5, 0.5, taps) * length_px:
        dx, dy = int(round(t * np.cos(angle_rad))), int(round(t * np.sin(angle_rad)))
        out += padded[pad + dy : pad + dy + height, pad + dx : pad + dx + width]
    return out / taps


def apply_corruption(
    image: np.ndarray,
    corruption: Corruption,
    joints_2d_px: np.ndarray,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Apply ``corruption`` to ``image (H, W, 3)``; returns the image and the occluder mask.

    Occluders are placed along the targeted joints ``joints_2d_px (21, 2)`` (a finger
    capsule from the first targeted joint to the tip, a palm capsule through its joints), then
    light, blur and noise act on the whole image. The mask ``(H, W)`` bool marks occluder
    pixels (used by :func:`joint_visibility`).
    """
    size_hw = image.shape[:2]
    out = np.array(image, dtype=np.float32, copy=True)
    occ_mask = np.zeros(size_hw, dtype=bool)
    for occ in corruption.occluders:
        pts = np.asarray(joints_2d_px)[occ["joints"]]
        mask = _capsule_mask(pts, occ["width_px"], size_hw)
        shade = 0.75 + 0.25 * rng.random()
        texture = np.asarray(occ["colour"], dtype=np.float32) * shade
        grain = rng.standard_normal((int(mask.sum()), 3), dtype=np.float32)
        out[mask] = texture + np.float32(0.08) * grain
        occ_mask |= mask
    if corruption.light_gain < 1.0:
        gain, gamma = np.float32(corruption.light_gain), np.float32(corruption.gamma)
        out = gain * np.clip(out, 0.0, 1.0) ** gamma
    if corruption.blur_px >= 2.0:
        out = _motion_blur(out, corruption.blur_px, corruption.blur_angle_rad)
    if corruption.noise_sigma > 0.0:
        sigma = np.float32(corruption.noise_sigma) * (0.5 + np.sqrt(np.clip(out, 0.0, 1.0)))
        out = out + sigma * _gaussian_noise(rng, out.shape)
    return np.clip(out, 0.0, 1.0).astype(np.float32), occ_mask


def tissue_tolerance(joints_m: np.ndarray, vertices_m: np.ndarray) -> np.ndarray:
    """Per-joint self-occlusion margin ``(21,)`` m: ``2 r + 5 mm``.

    ``r`` is the mean distance from the joint to its 8 nearest surface vertices, the local
    radius of the tissue around it (a finger's radius at its joints, the cap at a tip, more
    at the wrist): the surface over a joint lies at most about ``r`` in front of it, any
    other part of the hand in front of it at least about its own diameter further.
    """
    dist = np.sqrt(((joints_m[:, None] - vertices_m[None]) ** 2).sum(-1))
    k = min(TISSUE_NEIGHBOURS, dist.shape[1])
    radius = np.partition(dist, k - 1, axis=1)[:, :k].mean(1)
    return TISSUE_FACTOR * radius + TISSUE_MARGIN_M


def joint_visibility(
    joints_m: np.ndarray,
    joints_2d_px: np.ndarray,
    depth_m: np.ndarray,
    occluder_mask: np.ndarray,
    tolerance_m: float | np.ndarray,
) -> np.ndarray:
    """Per-joint visibility ``(21,)`` bool.

    A joint is visible when its pixel lies in the image, no occluder covers it, and the hand's
    z-buffer there is not more than ``tolerance_m`` (scalar or ``(21,)``, see
    :func:`tissue_tolerance`) in front of it: joints lie inside the surface, so the surface
    over the joint itself is always somewhat in front; a part of the hand in front of it is
    further.
    """
    height, width = depth_m.shape
    cols = np.rint(joints_2d_px[:, 0]).astype(int)
    rows = np.rint(joints_2d_px[:, 1]).astype(int)
    inside = (cols >= 0) & (cols < width) & (rows >= 0) & (rows < height)
    tolerance = np.broadcast_to(np.asarray(tolerance_m, dtype=np.float64), (NUM_JOINTS,))
    visible = np.zeros(NUM_JOINTS, dtype=bool)
    r, c = rows[inside], cols[inside]
    front_ok = depth_m[r, c] >= joints_m[inside, 2] - tolerance[inside]
    visible[inside] = (~occluder_mask[r, c]) & front_ok
    return visible
