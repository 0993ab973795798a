"""Synthetic photos with known hands, for measuring a hand detector
(:mod:`handuq.inference.detect`; scored by :mod:`handuq.evaluation.detection`).

Each scene is a ``size_px x size_px`` textured background
(:func:`handuq.data.render.procedural_background`) with 0, 1 or 2 rendered hands pasted at
random positions and scales. A hand is the synthetic generator's hand
(:func:`handuq.data.synth.sample_parameters`: pose prior, FreiHAND-like view, skin tone,
light), rendered alone, cut out by its silhouette, scaled so that its longer side is a uniform
fraction (``min_fill`` to ``max_fill``) of the image side, and pasted; a left hand is the
rendered right hand mirrored. Two hands of one scene do not overlap.

Each :class:`SceneHand` carries its truth: the tight box of its silhouette, the tight box of
its 21 projected joints, its side, and its view, ``"palm"`` or ``"back"`` when the palm's normal
is within 60 degrees of the direction to the camera or away from it, ``"edge"`` in between.
The procedural hand's palm and back look much alike, so a mirrored right palm is also a
plausible right back: only the side of a hand whose view is known *and shown* is decidable,
and a detector's side is scored on palm views (see ``benchmarks/bench_detect.py``).

Example::

    from handuq.data.detection_scenes import detection_scenes

    scenes = detection_scenes(24, seed=7)
    scenes[0].image_rgb, scenes[0].hands  # (512, 512, 3) uint8, tuple of SceneHand
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from PIL import Image

from handuq.data.render import procedural_background, render_mesh
from handuq.data.scenes import SceneConfig
from handuq.data.synth import sample_parameters
from handuq.geometry import project_points

__all__ = [
    "DetectionScene",
    "SceneHand",
    "detection_scenes",
    "render_hand",
]

RENDER_PX = 320  # a hand is rendered at this size, then scaled to its place
PALM_VIEW_COS = 0.5  # |cos| of the palm normal to the camera ray beyond which a view is known
_INDEX_MCP, _LITTLE_MCP = 5, 17  # OpenPose order (handuq.topology.JOINT_NAMES)
_PLACEMENT_TRIES = 50


@dataclass(frozen=True)
class SceneHand:
    """One pasted hand: ``box_xyxy_px`` its silhouette's tight box, ``joints_box_xyxy_px`` the
    tight box of its 21 joints (both ``(x0, y0, x1, y1)``, pixel centres at integers),
    ``joints_2d_px (21, 2)``, ``is_right``, ``view`` (``"palm"``, ``"back"`` or ``"edge"``)."""

    box_xyxy_px: tuple[float, float, float, float]
    joints_box_xyxy_px: tuple[float, float, float, float]
    joints_2d_px: np.ndarray
    is_right: bool
    view: str


@dataclass(frozen=True)
class DetectionScene:
    """``image_rgb (S, S, 3)`` uint8 and its hands."""

    image_rgb: np.ndarray
    hands: tuple[SceneHand, ...]


@dataclass(frozen=True)
class _Cutout:
    rgb: np.ndarray  # (h, w, 3) float32 in [0, 1], the silhouette's box
    mask: np.ndarray  # (h, w) bool
    joints_px: np.ndarray  # (21, 2) in the cutout's pixels
    view: str


def _view(joints_m: np.ndarray) -> str:
    """``"palm"``, ``"back"`` or ``"edge"`` from a right hand's camera-frame joints (21, 3):
    the palm normal ``(index MCP - wrist) x (little MCP - wrist)`` against the ray to the
    camera at the origin."""
    wrist = joints_m[0]
    normal = np.cross(joints_m[_INDEX_MCP] - wrist, joints_m[_LITTLE_MCP] - wrist)
    to_camera = -joints_m[[0, _INDEX_MCP, _LITTLE_MCP]].mean(0)
    cos = float(normal @ to_camera / (np.linalg.norm(normal) * np.linalg.norm(to_camera)))
    if cos >= PALM_VIEW_COS:
        return "palm"
    if cos <= -PALM_VIEW_COS:
        return "back"
    return "edge"


def render_hand(
    layer: object, mano: object, rng: np.random.Generator, scene: SceneConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """Render one right hand alone: ``(rgb (R, R, 3) float32, mask (R, R) bool, joints_px
    (21, 2), view)`` at ``R = RENDER_PX``; ``layer`` a :class:`handuq.hand.HandLayer` over
    ``mano`` with ``flat_hand_mean=True``."""
    import torch

    params = sample_parameters(rng, mano.hands_components, mano.hands_mean, RENDER_PX, scene)
    with torch.no_grad():
        out = layer.forward_axis_angle(  # type: ignore[attr-defined]
            torch.tensor(params.global_orient[None], dtype=torch.float32),
            torch.tensor(params.hand_pose[None], dtype=torch.float32),
            torch.tensor(params.betas[None], dtype=torch.float32),
        )
    joints = out.joints_m[0].double().numpy()
    verts = out.vertices_m[0].double().numpy()
    extent = max(np.ptp(verts[:, 0]), np.ptp(verts[:, 1]), 1e-3)
    depth = params.K[0, 0] * extent / (0.8 * RENDER_PX)
    shift = depth * np.linalg.solve(params.K, [params.K[0, 2], params.K[1, 2], 1.0])
    shift = shift - verts.mean(0)
    joints, verts = joints + shift, verts + shift
    albedo = np.clip(params.tone * (1.0 + 0.04 * rng.standard_normal((len(verts), 1))), 0, 1)
    blank = np.zeros((RENDER_PX, RENDER_PX, 3), dtype=np.float32)
    faces = np.asarray(mano.f, dtype=np.int64)
    rgb, raster = render_mesh(verts, faces, params.K, blank, albedo, params.light_dir)
    return rgb, raster.mask, project_points(joints, params.K), _view(joints)


def _cutout(layer: object, mano: object, rng: np.random.Generator, scene: SceneConfig) -> _Cutout:
    rgb, mask, joints_px, view = render_hand(layer, mano, rng, scene)
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    r0, r1, c0, c1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
    return _Cutout(rgb[r0:r1, c0:c1], mask[r0:r1, c0:c1], joints_px - [c0, r0], view)


def _resized(cut: _Cutout, scale: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The cutout scaled by ``scale``: ``(rgb, alpha (h, w) float32, joints_px)``."""
    height, width = cut.mask.shape
    size = (max(1, round(width * scale)), max(1, round(height * scale)))
    rgb = np.stack(
        [
            np.asarray(Image.fromarray(cut.rgb[..., c], mode="F").resize(size, Image.BILINEAR))
            for c in range(3)
        ],
        axis=-1,
    )
    alpha = np.asarray(
        Image.fromarray(cut.mask.astype(np.float32), mode="F").resize(size, Image.BILINEAR)
    )
    ratio = np.array([size[0] / width, size[1] / height])
    return rgb, np.clip(alpha, 0.0, 1.0), (cut.joints_px + 0.5) * ratio - 0.5


def _tight_box(points_or_mask: np.ndarray) -> tuple[float, float, float, float]:
    if points_or_mask.dtype == bool:
        rows, cols = np.flatnonzero(points_or_mask.any(1)), np.flatnonzero(points_or_mask.any(0))
        return float(cols[0]), float(rows[0]), float(cols[-1]), float(rows[-1])
    x0, y0 = points_or_mask.min(0)
    x1, y1 = points_or_mask.max(0)
    return float(x0), float(y0), float(x1), float(y1)


def _overlaps(a: tuple[int, int, int, int], b: tuple[int, int, int, int]) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def detection_scenes(
    count: int,
    seed: int = 0,
    size_px: int = 512,
    min_fill: float = 0.1,
    max_fill: float = 0.6,
    hands_per_image: tuple[int, ...] = (0, 1, 2),
    scene: SceneConfig | None = None,
) -> list[DetectionScene]:
    """``count`` scenes (see the module docstring); scene ``i`` depends only on ``(seed, i)``.

    Each scene draws its number of hands uniformly from ``hands_per_image`` and each hand's
    side uniformly; ``scene`` is the hand generator's view and pose config (default: its
    defaults with no corruption, since occluders and blur are drawn on whole images).
    """
    from handuq.hand import HandLayer, procedural_mano

    mano = procedural_mano()
    layer = HandLayer(mano, flat_hand_mean=True)
    scene = scene or SceneConfig()
    scenes = []
    for i in range(count):
        rng = np.random.default_rng([seed, i])
        image = procedural_background(rng, (size_px, size_px))
        placed: list[tuple[int, int, int, int]] = []
        hands = []
        for _ in range(int(rng.choice(hands_per_image))):
            cut = _cutout(layer, mano, rng, scene)
            is_right = bool(rng.random() < 0.5)
            fill = rng.uniform(min_fill, max_fill)
            rgb, alpha, joints = _resized(cut, fill * size_px / max(cut.mask.shape))
            if not is_right:
                rgb, alpha = rgb[:, ::-1], alpha[:, ::-1]
                joints = joints * [-1.0, 1.0] + [alpha.shape[1] - 1.0, 0.0]
            height, width = alpha.shape
            for _ in range(_PLACEMENT_TRIES):
                x, y = (
                    int(rng.integers(0, size_px - width + 1)),
                    int(rng.integers(0, size_px - height + 1)),
                )
                where = (x, y, x + width, y + height)
                if not any(_overlaps(where, other) for other in placed):
                    break
            else:
                continue
            placed.append(where)
            window = image[y : y + height, x : x + width]
            window[:] = alpha[..., None] * rgb + (1.0 - alpha[..., None]) * window
            mask = np.zeros((size_px, size_px), dtype=bool)
            mask[y : y + height, x : x + width] = alpha >= 0.5
            joints_px = joints + [x, y]
            hands.append(
                SceneHand(_tight_box(mask), _tight_box(joints_px), joints_px, is_right, cut.view)
            )
        pixels = np.rint(np.clip(image, 0.0, 1.0) * 255.0).astype(np.uint8)
        scenes.append(DetectionScene(pixels, tuple(hands)))
    return scenes
