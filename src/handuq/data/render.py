"""CPU mesh renderer: vectorised z-buffer rasterisation with Lambert shading.

Convention:
    Camera frame is OpenCV's (x right, y down, z forward, metres). A point ``X`` projects to
    pixel ``u = K @ X / X_z`` (:func:`handuq.geometry.project_points`); pixel ``(row, col)``
    has its centre at ``(x = col, y = row)`` (the convention of ``cv2.warpAffine``), so a
    pixel covers ``[col - 0.5, col + 0.5)``.
    Images are ``(H, W, 3)`` float32 RGB in ``[0, 1]``.

Rasterisation enumerates, for every triangle at once, the pixel centres of its bounding box
(``np.repeat`` over box sizes), keeps those inside the triangle by screen-space barycentric
coordinates, interpolates ``1/z`` (perspective correct) and resolves the z-buffer with one
``np.minimum.at`` over the fragments' pixels. Triangles are two-sided unless a face mask
culls the back faces (:func:`facing_camera`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from PIL import Image

from handuq.geometry import project_points

__all__ = [
    "Raster",
    "SKIN_TONES_RGB",
    "rasterize",
    "face_normals",
    "facing_camera",
    "outward_sign",
    "rasterize_naive",
    "render_mesh",
    "vertex_normals",
    "procedural_background",
]

# Base skin albedos (linear-ish RGB in [0, 1]) from light to dark, jittered per sample.
SKIN_TONES_RGB = np.array(
    [
        (0.96, 0.80, 0.69),
        (0.92, 0.72, 0.59),
        (0.85, 0.64, 0.50),
        (0.76, 0.55, 0.42),
        (0.63, 0.44, 0.32),
        (0.50, 0.34, 0.24),
        (0.36, 0.24, 0.17),
    ],
    dtype=np.float32,
)
_NEAR_M = 1e-3
_MAX_FRAGMENTS = 4_000_000


@dataclass
class Raster:
    """Result of :func:`rasterize` for an ``(H, W)`` image.

    ``face_id (H, W)`` int64, -1 where empty; ``depth_m (H, W)`` float64, ``inf`` where empty;
    ``bary (H, W, 3)`` float64 perspective-correct barycentric weights of the visible face.
    """

    face_id: np.ndarray
    depth_m: np.ndarray
    bary: np.ndarray

    @property
    def mask(self) -> np.ndarray:
        """``(H, W)`` bool: pixels covered by the mesh."""
        return self.face_id >= 0


def _empty_raster(height: int, width: int) -> Raster:
    return Raster(
        face_id=np.full((height, width), -1, dtype=np.int64),
        depth_m=np.full((height, width), np.inf),
        bary=np.zeros((height, width, 3)),
    )


def rasterize(
    vertices_m: np.ndarray,
    faces: np.ndarray,
    K: np.ndarray,
    size_hw: tuple[int, int],
    face_mask: np.ndarray | None = None,
) -> Raster:
    """Z-buffer rasterise a triangle mesh.

    Args:
        vertices_m: ``(V, 3)`` camera-frame vertices (OpenCV, metres).
        faces: ``(F, 3)`` vertex indices.
        K: ``(3, 3)`` intrinsics.
        size_hw: ``(H, W)`` image size in pixels.
        face_mask: ``(F,)`` bool, the faces to draw (``None``: all). Back-face culling is
            ``face_mask=facing_camera(vertices_m, faces)``: exact for a closed mesh, half
            the work.
    """
    height, width = size_hw
    raster = _empty_raster(height, width)
    verts = np.asarray(vertices_m, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    z_v = verts[:, 2]
    uv = project_points(verts, K)
    tri_uv = uv[faces]  # (F, 3, 2)
    tri_z = z_v[faces]  # (F, 3)
    x0, x1, x2 = tri_uv[:, 0, 0], tri_uv[:, 1, 0], tri_uv[:, 2, 0]
    y0, y1, y2 = tri_uv[:, 0, 1], tri_uv[:, 1, 1], tri_uv[:, 2, 1]
    area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
    xmin = np.maximum(np.ceil(tri_uv[..., 0].min(1)), 0)
    xmax = np.minimum(np.floor(tri_uv[..., 0].max(1)), width - 1)
    ymin = np.maximum(np.ceil(tri_uv[..., 1].min(1)), 0)
    ymax = np.minimum(np.floor(tri_uv[..., 1].max(1)), height - 1)
    keep = (np.abs(area) > 1e-12) & (tri_z.min(1) > _NEAR_M) & (xmax >= xmin) & (ymax >= ymin)
    if face_mask is not None:
        keep &= np.asarray(face_mask, dtype=bool)
    tri = np.nonzero(keep)[0]
    if tri.size == 0:
        return raster
    xmin, ymin = xmin[tri], ymin[tri]
    box_w = (xmax[tri] - xmin + 1).astype(np.int32)
    counts = box_w * (ymax[tri] - ymin + 1).astype(np.int32)
    total = int(counts.sum())
    if total > _MAX_FRAGMENTS:
        raise ValueError(f"mesh covers {total} candidate pixels (> {_MAX_FRAGMENTS}); too close")
    # Per triangle, affine maps from the box offset (dx, dy) to l1, l2 and 1/z:
    # l = a * dx + b * dy + c, with the box corner folded into c.
    inv_area = 1.0 / area[tri]
    ox, oy = x0[tri] - xmin, y0[tri] - ymin
    e1x, e1y = (x1[tri] - x0[tri]), (y1[tri] - y0[tri])
    e2x, e2y = (x2[tri] - x0[tri]), (y2[tri] - y0[tri])
    a1, b1 = e2y * inv_area, -e2x * inv_area
    a2, b2 = -e1y * inv_area, e1x * inv_area
    c1 = -(a1 * ox + b1 * oy)
    c2 = -(a2 * ox + b2 * oy)
    iz = 1.0 / tri_z[tri]
    dz1, dz2 = iz[:, 1] - iz[:, 0], iz[:, 2] - iz[:, 0]
    coef = np.stack(
        [
            a1,
            b1,
            c1,
            a2,
            b2,
            c2,
            dz1 * a1 + dz2 * a2,
            dz1 * b1 + dz2 * b2,
            iz[:, 0] + dz1 * c1 + dz2 * c2,
        ],
        axis=1,
    )
    frag = np.repeat(np.arange(tri.size, dtype=np.int32), counts)
    offset = np.arange(total, dtype=np.int32) - (np.cumsum(counts) - counts)[frag]
    bw = box_w[frag]
    dy = offset // bw
    dx = (offset - dy * bw).astype(np.float64)
    dy = dy.astype(np.float64)
    c = coef[frag]
    l1 = c[:, 0] * dx + c[:, 1] * dy + c[:, 2]
    l2 = c[:, 3] * dx + c[:, 4] * dy + c[:, 5]
    eps = -1e-9
    inside = (l1 >= eps) & (l2 >= eps) & (l1 + l2 <= 1.0 - eps)
    if not inside.any():
        return raster
    c, frag, dx, dy, l1, l2 = (
        c[inside],
        frag[inside],
        dx[inside],
        dy[inside],
        l1[inside],
        l2[inside],
    )
    depth = 1.0 / (c[:, 6] * dx + c[:, 7] * dy + c[:, 8])
    pix = (ymin[frag] + dy).astype(np.int64) * width + (xmin[frag] + dx).astype(np.int64)
    zbuf = np.full(height * width, np.inf)
    np.minimum.at(zbuf, pix, depth)
    # Exact ties (shared edges and vertices): writing in reverse leaves the lowest face id.
    win = np.flatnonzero(depth == zbuf[pix])[::-1]
    win_pix = pix[win]
    lam = np.stack([1.0 - l1[win] - l2[win], l1[win], l2[win]], axis=1)
    persp = lam * iz[frag[win]] * depth[win, None]
    raster.face_id.reshape(-1)[win_pix] = tri[frag[win]]
    raster.depth_m.reshape(-1)[win_pix] = depth[win]
    raster.bary.reshape(-1, 3)[win_pix] = persp
    return raster


def face_normals(vertices_m: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unnormalised face normals ``(F, 3)``: ``(v1 - v0) x (v2 - v0)`` (twice the area)."""
    tri = np.asarray(vertices_m, dtype=np.float64)[faces]
    return np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])


def outward_sign(
    vertices_m: np.ndarray, faces: np.ndarray, normals: np.ndarray | None = None
) -> float:
    """+1 if the right-hand face normals point out of the mesh, else -1.

    The sign of the enclosed volume, ``sum_f (v0_f - c) . n_f`` (divergence theorem, ``c`` the
    vertex mean, which keeps an open mesh such as MANO's close to its closed volume).
    """
    verts = np.asarray(vertices_m, dtype=np.float64)
    normals = face_normals(verts, faces) if normals is None else normals
    volume = ((verts[faces[:, 0]] - verts.mean(0)) * normals).sum()
    return 1.0 if volume >= 0 else -1.0


def facing_camera(
    vertices_m: np.ndarray, faces: np.ndarray, normals: np.ndarray | None = None
) -> np.ndarray:
    """``(F,)`` bool: faces whose outward normal points towards the camera at the origin."""
    verts = np.asarray(vertices_m, dtype=np.float64)
    normals = face_normals(verts, faces) if normals is None else normals
    sign = outward_sign(verts, faces, normals)
    return sign * (normals * verts[faces[:, 0]]).sum(1) < 0


def rasterize_naive(
    vertices_m: np.ndarray, faces: np.ndarray, K: np.ndarray, size_hw: tuple[int, int]
) -> Raster:
    """Slow reference of :func:`rasterize`: a per-triangle loop over its bounding box."""
    height, width = size_hw
    raster = _empty_raster(height, width)
    verts = np.asarray(vertices_m, dtype=np.float64)
    uv = project_points(verts, K)
    for f, (a, b, c) in enumerate(np.asarray(faces)):
        (xa, ya), (xb, yb), (xc, yc) = uv[a], uv[b], uv[c]
        za, zb, zc = verts[a, 2], verts[b, 2], verts[c, 2]
        area = (xb - xa) * (yc - ya) - (xc - xa) * (yb - ya)
        if abs(area) <= 1e-12 or min(za, zb, zc) <= _NEAR_M:
            continue
        for row in range(
            max(int(np.ceil(min(ya, yb, yc))), 0),
            min(int(np.floor(max(ya, yb, yc))), height - 1) + 1,
        ):
            for col in range(
                max(int(np.ceil(min(xa, xb, xc))), 0),
                min(int(np.floor(max(xa, xb, xc))), width - 1) + 1,
            ):
                w1 = ((col - xa) * (yc - ya) - (xc - xa) * (row - ya)) / area
                w2 = ((xb - xa) * (row - ya) - (col - xa) * (yb - ya)) / area
                w0 = 1.0 - w1 - w2
                if min(w0, w1, w2) < -1e-9:
                    continue
                depth = 1.0 / (w0 / za + w1 / zb + w2 / zc)
                if depth < raster.depth_m[row, col]:
                    raster.depth_m[row, col] = depth
                    raster.face_id[row, col] = f
                    raster.bary[row, col] = np.array([w0 / za, w1 / zb, w2 / zc]) * depth
    return raster


def vertex_normals(
    vertices_m: np.ndarray, faces: np.ndarray, normals: np.ndarray | None = None
) -> np.ndarray:
    """Area-weighted unit vertex normals ``(V, 3)`` (right-hand rule of the face winding)."""
    verts = np.asarray(vertices_m, dtype=np.float64)
    face_n = face_normals(verts, faces) if normals is None else normals
    out = np.zeros_like(verts)
    for axis in range(3):
        weights = np.repeat(face_n[:, axis], 3)
        out[:, axis] = np.bincount(faces.reshape(-1), weights, minlength=len(verts))
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)


def render_mesh(
    vertices_m: np.ndarray,
    faces: np.ndarray,
    K: np.ndarray,
    background: np.ndarray,
    albedo_rgb: np.ndarray,
    light_dir: np.ndarray,
    ambient: float = 0.35,
) -> tuple[np.ndarray, Raster]:
    """Render a Lambert-shaded mesh over ``background (H, W, 3)``.

    Args:
        albedo_rgb: ``(3,)`` one colour or ``(V, 3)`` per-vertex colours in ``[0, 1]``.
        light_dir: ``(3,)`` direction *towards* the light, camera frame.
        ambient: ambient fraction; the diffuse term has weight ``1 - ambient``.

    Returns:
        ``image (H, W, 3)`` float32 in ``[0, 1]`` and the :class:`Raster`.
    """
    height, width = background.shape[:2]
    verts = np.asarray(vertices_m, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    face_n = face_normals(verts, faces)
    sign = outward_sign(verts, faces, face_n)
    front = facing_camera(verts, faces, face_n)
    raster = rasterize(verts, faces, K, (height, width), face_mask=front)
    image = np.array(background, dtype=np.float32, copy=True)
    flat = raster.face_id.reshape(-1)
    pix = np.flatnonzero(flat >= 0)
    if pix.size == 0:
        return image, raster
    albedo = np.asarray(albedo_rgb, dtype=np.float32)
    per_vertex = albedo.ndim == 2
    attrs = (sign * vertex_normals(verts, faces, face_n)).astype(np.float32)
    if per_vertex:
        attrs = np.concatenate([attrs, albedo], axis=1)
    w = raster.bary.reshape(-1, 3)[pix].astype(np.float32)
    a = np.einsum("pk,pkc->pc", w, attrs[faces[flat[pix]]])
    n = a[:, :3]
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    light = np.asarray(light_dir, dtype=np.float32)
    light = light / np.linalg.norm(light)
    shade = ambient + (1.0 - ambient) * np.clip(n @ light, 0.0, None)
    colour = a[:, 3:] if per_vertex else albedo[None]
    image.reshape(-1, 3)[pix] = np.clip(colour * shade[:, None], 0.0, 1.0)
    return image, raster


def _upsample(grid: np.ndarray, size_hw: tuple[int, int]) -> np.ndarray:
    """Bilinear resize of a 2-D float grid to ``size_hw`` (PIL, float32)."""
    image = Image.fromarray(np.ascontiguousarray(grid, dtype=np.float32), mode="F")
    return np.asarray(image.resize((size_hw[1], size_hw[0]), Image.BILINEAR))


def procedural_background(rng: np.random.Generator, size_hw: tuple[int, int]) -> np.ndarray:
    """A textured background ``(H, W, 3)`` float32: gradient, multi-scale noise and patterns.

    Two random colours are mixed by a texture made of a linear gradient, two octaves of value
    noise and a fine grain (drawn on coarse grids and upsampled) and, half of the time,
    oriented stripes or a checkerboard at full resolution, so that a network cannot segment
    the hand by colour or smoothness alone.
    """
    height, width = size_hw
    colours = rng.random((2, 3)).astype(np.float32)
    coarse = 16
    gy, gx = np.mgrid[0:coarse, 0:coarse] / (coarse - 1)
    angle = rng.uniform(0, 2 * np.pi)
    texture = 0.35 * (np.cos(angle) * gx + np.sin(angle) * gy)
    texture += 0.4 * _upsample(rng.random((int(rng.integers(2, 6)),) * 2), (coarse, coarse))
    texture += 0.25 * rng.random((coarse, coarse))
    t = _upsample(texture, size_hw)
    t = t + 0.15 * _upsample(rng.random((max(height // 4, 2), max(width // 4, 2))), size_hw)
    pattern = rng.integers(0, 4)
    if pattern in (1, 2):
        scale = 1.0 / max(height, width)
        yy = np.arange(height, dtype=np.float32)[:, None] * scale
        xx = np.arange(width, dtype=np.float32)[None, :] * scale
        if pattern == 1:
            freq = rng.uniform(8, 40)
            phi = rng.uniform(0, 2 * np.pi)
            t = t + 0.3 * np.sin(np.float32(freq * np.pi) * (np.cos(phi) * xx + np.sin(phi) * yy))
        else:
            freq = rng.uniform(4, 16)
            t = t + 0.25 * (((xx * freq).astype(int) + (yy * freq).astype(int)) % 2)
    t = t - t.min()
    t /= max(float(t.max()), 1e-6)
    return colours[0] + (colours[1] - colours[0]) * t[..., None].astype(np.float32)
