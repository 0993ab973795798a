"""PNG overlays of predicted hands: skeleton, per-joint 2-D uncertainty ellipses, legend, and
optionally the mesh, each triangle coloured by its vertices' uncertainty.

Each joint's ellipse is the ``confidence`` region of its projected Gaussian
(:func:`handuq.geometry.project_covariance`, :func:`handuq.geometry.covariance_to_ellipse`).
Joints and ellipses are coloured by the joint's uncertainty, shown as ``sqrt(trace Sigma_j)`` in
millimetres (the square root of the paper's per-joint uncertainty); one colour scale is shared by
all hands in the image and explained by a colourbar. A hand with an :class:`OverlayMesh` has its
mesh drawn under the skeleton (far triangles first), each triangle coloured by the mean over its
three vertices of ``sqrt(trace Sigma_v)`` on the same scale. Drawing uses matplotlib's Agg canvas
directly (no pyplot state), so it is safe to call from any thread. The canvas is bounded
whatever the image's size and aspect: the image is drawn at most ``_MAX_SIDE_PX`` on its longer
side (Agg and the PNG encoder take about 100 bytes per canvas pixel).
"""

from __future__ import annotations

import io
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.cm import ScalarMappable
from matplotlib.collections import PolyCollection
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from matplotlib.patches import Polygon
from PIL import Image

from handuq.fileio import atomic_open
from handuq.geometry import covariance_to_ellipse
from handuq.topology import BONES, NUM_JOINTS, ROOT_JOINT

__all__ = [
    "OverlayHand",
    "OverlayMesh",
    "ellipse_polygon",
    "far_first_triangles",
    "render_overlay",
    "save_overlay",
]

_ELLIPSE_POINTS = 64
_COLORMAP = "viridis"
_BONE_COLOR = "white"
_DPI = 100
_MIN_HEIGHT_PX = 480
_MAX_SIDE_PX = 2048
_MIN_CANVAS_HEIGHT_PX = 120  # room for the colourbar; a flatter image is centred vertically
_MESH_ALPHA = 0.6


@dataclass
class OverlayMesh:
    """A hand's mesh for the overlay: ``vertices_2d_px (V, 2)`` projections, ``depth_m (V,)``
    their depth along the camera axis (any offset), ``faces (F, 3)`` vertex ids and
    ``sigma_m (V,)`` each vertex's ``sqrt(trace Sigma_v)`` (m)."""

    vertices_2d_px: np.ndarray
    depth_m: np.ndarray
    faces: np.ndarray
    sigma_m: np.ndarray


@dataclass
class OverlayHand:
    """What the overlay draws for one hand.

    ``joints_2d_px (21, 2)`` pixels; ``joint_cov_2d_px2 (21, 2, 2)`` projected covariances
    (px^2); ``uncertainty_m2 (21,)`` per-joint trace of the 3-D covariance (m^2);
    ``is_right``: its side, written beside its wrist (``None``: not written); ``mesh``: its
    mesh coloured by uncertainty (``None``: not drawn).
    """

    joints_2d_px: np.ndarray
    joint_cov_2d_px2: np.ndarray
    uncertainty_m2: np.ndarray
    is_right: bool | None = None
    mesh: OverlayMesh | None = None


def ellipse_polygon(
    center_px: np.ndarray, cov_px2: np.ndarray, confidence: float, num_points: int = _ELLIPSE_POINTS
) -> np.ndarray:
    """``(num_points, 2)`` points on the boundary of a 2-D Gaussian's ``confidence`` ellipse.

    The boundary is ``{x : (x - c)^T Sigma^-1 (x - c) = q}``, ``q`` the chi-square (2 dof)
    quantile of ``confidence``.
    """
    semi_axes, angle = covariance_to_ellipse(
        torch.as_tensor(cov_px2, dtype=torch.float64), confidence
    )
    major, minor = semi_axes.tolist()
    c, s = math.cos(float(angle)), math.sin(float(angle))
    t = np.linspace(0.0, 2.0 * math.pi, num_points, endpoint=False)
    along, across = major * np.cos(t), minor * np.sin(t)
    return np.stack(
        [center_px[0] + c * along - s * across, center_px[1] + s * along + c * across], axis=-1
    )


def _uncertainty_mm(hand: OverlayHand) -> np.ndarray:
    return 1e3 * np.sqrt(np.clip(np.asarray(hand.uncertainty_m2, dtype=np.float64), 0.0, None))


def save_overlay(
    path: str | os.PathLike[str],
    image_rgb: np.ndarray,
    hands: Sequence[OverlayHand],
    confidence: float = 0.95,
) -> None:
    """Write :func:`render_overlay` of ``hands`` over ``image_rgb`` as a PNG to ``path``,
    atomically."""
    png = render_overlay(image_rgb, hands, confidence)
    with atomic_open(path, "wb") as handle:
        handle.write(png)


def _drawing_scale(width: int, height: int) -> float:
    """Canvas pixels per image pixel: images under 480 px high are enlarged to 480 px, and the
    longer side is never drawn over ``_MAX_SIDE_PX`` px (a large image is reduced)."""
    return min(max(1.0, _MIN_HEIGHT_PX / height), _MAX_SIDE_PX / max(width, height))


def render_overlay(
    image_rgb: np.ndarray, hands: Sequence[OverlayHand], confidence: float = 0.95
) -> bytes:
    """The PNG bytes of ``hands`` drawn over ``image_rgb (H, W, 3) uint8``.

    The image keeps its aspect, scaled by :func:`_drawing_scale`; a colourbar to its right maps
    colour to ``sqrt(trace Sigma_j)`` (mm). An image without hands is drawn with an empty
    legend. The canvas is at most ``1.2 * _MAX_SIDE_PX + 100`` by ``_MAX_SIDE_PX`` pixels.
    """
    if image_rgb.ndim != 3 or image_rgb.shape[2] != 3 or min(image_rgb.shape[:2]) < 1:
        raise ValueError(f"image_rgb must have shape (H, W, 3), got {image_rgb.shape}")
    height, width = image_rgb.shape[:2]
    values_mm = [_uncertainty_mm(hand) for hand in hands]
    meshes_mm = [_mesh_mm(hand.mesh) for hand in hands if hand.mesh is not None]
    pooled = np.concatenate([*values_mm, *meshes_mm]) if values_mm else np.zeros(1)
    norm = Normalize(
        vmin=float(pooled.min()), vmax=max(float(pooled.max()), float(pooled.min()) + 1e-6)
    )
    mappable = ScalarMappable(norm=norm, cmap=_COLORMAP)

    scale = _drawing_scale(width, height)
    image_w, image_h = scale * width, scale * height
    bar_px = max(100.0, image_w / 5)
    total_w = image_w + bar_px
    total_h = max(image_h, _MIN_CANVAS_HEIGHT_PX)
    figure = Figure(figsize=(total_w / _DPI, total_h / _DPI), dpi=_DPI)
    FigureCanvasAgg(figure)
    margin = (total_h - image_h) / 2 / total_h
    axes = figure.add_axes((0.0, margin, image_w / total_w, image_h / total_h))
    axes.imshow(
        _reduced(image_rgb, scale),
        interpolation="nearest",
        extent=(-0.5, width - 0.5, height - 0.5, -0.5),
    )
    axes.set_xlim(-0.5, width - 0.5)
    axes.set_ylim(height - 0.5, -0.5)
    axes.set_axis_off()
    line_width = max(1.0, min(image_w, image_h) / 250)
    for hand in hands:
        if hand.mesh is not None:
            axes.add_collection(_mesh_collection(hand.mesh, mappable))
    for hand, hand_mm in zip(hands, values_mm, strict=True):
        joints = np.asarray(hand.joints_2d_px, dtype=np.float64)
        if joints.shape != (NUM_JOINTS, 2):
            raise ValueError(f"joints_2d_px must have shape ({NUM_JOINTS}, 2), got {joints.shape}")
        for parent, child in BONES:
            axes.plot(*joints[[parent, child]].T, color=_BONE_COLOR, linewidth=line_width)
        colors = mappable.to_rgba(hand_mm)
        for joint in range(NUM_JOINTS):
            outline = ellipse_polygon(joints[joint], hand.joint_cov_2d_px2[joint], confidence)
            axes.add_patch(
                Polygon(
                    outline, closed=True, fill=False, edgecolor=colors[joint], linewidth=line_width
                )
            )
        axes.scatter(*joints.T, c=colors, s=(2.5 * line_width) ** 2, zorder=3)
        if hand.is_right is not None:
            axes.annotate(
                "right" if hand.is_right else "left",
                joints[ROOT_JOINT],
                xytext=(0, -3 * line_width),
                textcoords="offset points",
                ha="center",
                va="top",
                color="black",
                fontsize=max(7.0, 4 * line_width),
                bbox={"boxstyle": "round", "facecolor": "white", "alpha": 0.8, "linewidth": 0},
                zorder=4,
            )

    bar_axes = figure.add_axes(
        ((image_w + 0.1 * bar_px) / total_w, 0.1, 0.15 * bar_px / total_w, 0.8)
    )
    colorbar = figure.colorbar(mappable, cax=bar_axes)
    points = "joint and vertex" if meshes_mm else "joint"
    colorbar.set_label(f"sqrt(trace) per {points}, mm  ({confidence:.0%} ellipses)", fontsize=8)
    colorbar.ax.tick_params(labelsize=7)
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=_DPI)
    return buffer.getvalue()


def _mesh_mm(mesh: OverlayMesh) -> np.ndarray:
    """``(F,)`` each triangle's colour value: its vertices' mean sigma (mm)."""
    sigma = np.asarray(mesh.sigma_m, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.min() < 0 or faces.max() >= len(sigma):
        raise ValueError(f"faces must be (F, 3) ids below {len(sigma)}, got shape {faces.shape}")
    return 1e3 * np.clip(sigma, 0.0, None)[faces].mean(axis=1)


def _mesh_collection(mesh: OverlayMesh, mappable: ScalarMappable) -> PolyCollection:
    """The mesh's triangles, far ones first, filled by their colour value."""
    vertices = np.asarray(mesh.vertices_2d_px, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if vertices.shape != (len(mesh.sigma_m), 2) or len(mesh.depth_m) != len(vertices):
        raise ValueError(
            f"vertices_2d_px, depth_m and sigma_m must describe the same {len(mesh.sigma_m)} "
            f"vertices, got {vertices.shape} and {np.shape(mesh.depth_m)}"
        )
    triangles, far_first = far_first_triangles(vertices, mesh.depth_m, faces)
    colors = mappable.to_rgba(_mesh_mm(mesh)[far_first], alpha=_MESH_ALPHA)
    return PolyCollection(triangles, facecolors=colors, edgecolors="none", zorder=1)


def far_first_triangles(
    vertices_px: np.ndarray, depth_m: np.ndarray, faces: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """A mesh's triangles ``(F, 3, 2)`` in the order a painter draws them, the farthest (by
    the mean depth of its three vertices) first, and that order ``(F,)`` of the faces."""
    faces = np.asarray(faces, dtype=np.int64)
    order = np.argsort(-np.asarray(depth_m, dtype=np.float64)[faces].mean(axis=1))
    return np.asarray(vertices_px, dtype=np.float64)[faces[order]], order


def _reduced(image_rgb: np.ndarray, scale: float) -> np.ndarray:
    """The image resampled (box filter) to its drawn size when that is smaller, so that
    matplotlib never resamples more pixels than the canvas has; else the image itself."""
    if scale >= 1.0:
        return image_rgb
    height, width = image_rgb.shape[:2]
    size = (max(1, round(scale * width)), max(1, round(scale * height)))
    return np.asarray(Image.fromarray(image_rgb).resize(size, Image.Resampling.BOX))
