"""CPU mesh renderer: vectorised z-buffer rasterisation with Lambert shading.

Convention:
    Camera frame is OpenCV's (x right, y down, z forward, metres). A point ``X`` projects to
    pixel ``u = K @ X / X_z``; pixel ``(row, col)`` has its centre at ``(x = col, y = row)``
    (the convention of ``cv2.warpAffine``), so a pixel covers ``[col - 0.5, col + 0.5)``.
    Images are ``(H, W, 3)`` float32 RGB in ``[0, 1]``.

Rasterisation enumerates, for every triangle at once, the pixel centres of its bounding box
(``np.repeat`` over box sizes), keeps those inside the triangle by screen-space barycentric
coordinates, interpolates ``1/z`` (perspective correct) and resolves the z-buffer with one sort
of the fragments by ``pixel + normalised depth``. Triangles are two-sided; no culling.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "Raster",
    "SKIN_TONES_RGB",
    "project_points",
    "rasterize",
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


def project_points(points_m: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Project ``points_m (*, N, 3)`` (camera frame) with ``K (3, 3)`` to pixels ``(*, N, 2)``."""
    uvw = points_m @ np.asarray(K, dtype=np.float64).T
    return uvw[..., :2] / uvw[..., 2:3]


def _empty_raster(height: int, width: int) -> Raster:
    return Raster(
        face_id=np.full((height, width), -1, dtype=np.int64),
        depth_m=np.full((height, width), np.inf),
        bary=np.zeros((height, width, 3)),
    )


def rasterize(
    vertices_m: np.ndarray, faces: np.ndarray, K: np.ndarray, size_hw: tuple[int, int]
) -> Raster:
    """Z-buffer rasterise a triangle mesh.

    Args:
        vertices_m: ``(V, 3)`` camera-frame vertices (OpenCV, metres).
        faces: ``(F, 3)`` vertex indices.
        K: ``(3, 3)`` intrinsics.
        size_hw: ``(H, W)`` image size in pixels.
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
    tri = np.nonzero(keep)[0]
    if tri.size == 0:
        return raster
    xmin, ymin = xmin[tri], ymin[tri]
    box_w = (xmax[tri] - xmin + 1).astype(np.int64)
    counts = box_w * (ymax[tri] - ymin + 1).astype(np.int64)
    total = int(counts.sum())
    if total > _MAX_FRAGMENTS:
        raise ValueError(f"mesh covers {total} candidate pixels (> {_MAX_FRAGMENTS}); too close")
    # Per triangle, the affine maps pixel -> (l1, l2, 1/z): l = a * x + b * y + c.
    inv_area = 1.0 / area[tri]
    x0, y0 = x0[tri], y0[tri]
    e1x, e1y = (x1[tri] - x0), (y1[tri] - y0)
    e2x, e2y = (x2[tri] - x0), (y2[tri] - y0)
    a1, b1 = e2y * inv_area, -e2x * inv_area
    a2, b2 = -e1y * inv_area, e1x * inv_area
    c1 = -(a1 * x0 + b1 * y0)
    c2 = -(a2 * x0 + b2 * y0)
    iz = 1.0 / tri_z[tri]
    az = (iz[:, 1] - iz[:, 0]) * a1 + (iz[:, 2] - iz[:, 0]) * a2
    bz = (iz[:, 1] - iz[:, 0]) * b1 + (iz[:, 2] - iz[:, 0]) * b2
    cz = iz[:, 0] + (iz[:, 1] - iz[:, 0]) * c1 + (iz[:, 2] - iz[:, 0]) * c2
    frag = np.repeat(np.arange(tri.size), counts)
    offset = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
    bw = box_w[frag]
    dy, dx = np.divmod(offset, bw)
    px = xmin[frag] + dx
    py = ymin[frag] + dy
    l1 = a1[frag] * px + b1[frag] * py + c1[frag]
    l2 = a2[frag] * px + b2[frag] * py + c2[frag]
    eps = -1e-9
    inside = (l1 >= eps) & (l2 >= eps) & (l1 + l2 <= 1.0 - eps)
    if not inside.any():
        return raster
    frag, px, py, l1, l2 = frag[inside], px[inside], py[inside], l1[inside], l2[inside]
    depth = 1.0 / (az[frag] * px + bz[frag] * py + cz[frag])
    pix = py.astype(np.int64) * width + px.astype(np.int64)
    order = np.argsort(pix + depth / (depth.max() * 1.0001))
    pix_sorted = pix[order]
    first = np.ones(order.size, dtype=bool)
    first[1:] = pix_sorted[1:] != pix_sorted[:-1]
    win = order[first]
    win_pix = pix[win]
    lam = np.stack([1.0 - l1[win] - l2[win], l1[win], l2[win]], axis=1)
    persp = lam * iz[frag[win]] * depth[win, None]
    raster.face_id.reshape(-1)[win_pix] = tri[frag[win]]
    raster.depth_m.reshape(-1)[win_pix] = depth[win]
    raster.bary.reshape(-1, 3)[win_pix] = persp
    return raster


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


def vertex_normals(vertices_m: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals ``(V, 3)`` of a mesh."""
    verts = np.asarray(vertices_m, dtype=np.float64)
    tri = verts[faces]
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals = np.zeros_like(verts)
    for k in range(3):
        for axis in range(3):
            normals[:, axis] += np.bincount(faces[:, k], face_n[:, axis], minlength=len(verts))
    return normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)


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
    raster = rasterize(vertices_m, faces, K, (height, width))
    image = np.array(background, dtype=np.float32, copy=True)
    rows, cols = np.nonzero(raster.mask)
    if rows.size == 0:
        return image, raster
    face_vid = np.asarray(faces)[raster.face_id[rows, cols]]  # (P, 3)
    w = raster.bary[rows, cols]  # (P, 3)
    normals = vertex_normals(vertices_m, faces)
    n = (normals[face_vid] * w[..., None]).sum(1)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    # Two-sided: orient each normal towards the camera (view ray from the pixel's 3-D point).
    point = (np.asarray(vertices_m, dtype=np.float64)[face_vid] * w[..., None]).sum(1)
    n *= -np.sign((n * point).sum(1, keepdims=True) + 1e-12)
    light = np.asarray(light_dir, dtype=np.float64)
    light = light / np.linalg.norm(light)
    shade = ambient + (1.0 - ambient) * np.clip(n @ light, 0.0, None)
    albedo = np.asarray(albedo_rgb, dtype=np.float64)
    colour = (albedo[face_vid] * w[..., None]).sum(1) if albedo.ndim == 2 else albedo[None]
    image[rows, cols] = np.clip(colour * shade[:, None], 0.0, 1.0).astype(np.float32)
    return image, raster


def _smooth_noise(rng: np.random.Generator, size_hw: tuple[int, int], cells: int) -> np.ndarray:
    """Bilinearly upsampled ``cells x cells`` uniform noise, ``(H, W)`` in ``[0, 1]``."""
    height, width = size_hw
    grid = rng.random((cells + 1, cells + 1))
    gy = np.linspace(0, cells, height, endpoint=False)
    gx = np.linspace(0, cells, width, endpoint=False)
    iy, ix = gy.astype(int), gx.astype(int)
    fy, fx = (gy - iy)[:, None], (gx - ix)[None, :]
    top = grid[iy][:, ix] * (1 - fx) + grid[iy][:, ix + 1] * fx
    bottom = grid[iy + 1][:, ix] * (1 - fx) + grid[iy + 1][:, ix + 1] * fx
    return top * (1 - fy) + bottom * fy


def procedural_background(rng: np.random.Generator, size_hw: tuple[int, int]) -> np.ndarray:
    """A textured background ``(H, W, 3)`` float32: gradient, multi-scale noise and stripes.

    Two random colours are mixed by a texture made of a linear gradient, two octaves of value
    noise and, half of the time, oriented stripes or a checkerboard, so that a network cannot
    segment the hand by colour alone.
    """
    height, width = size_hw
    colours = rng.random((2, 3))
    yy, xx = np.mgrid[0:height, 0:width] / max(height, width)
    angle = rng.uniform(0, 2 * np.pi)
    texture = 0.35 * (np.cos(angle) * xx + np.sin(angle) * yy)
    texture += 0.4 * _smooth_noise(rng, size_hw, int(rng.integers(2, 6)))
    texture += 0.25 * _smooth_noise(rng, size_hw, int(rng.integers(12, 32)))
    pattern = rng.integers(0, 4)
    if pattern == 1:
        freq = rng.uniform(8, 40)
        phi = rng.uniform(0, 2 * np.pi)
        texture += 0.3 * np.sin(freq * (np.cos(phi) * xx + np.sin(phi) * yy) * np.pi)
    elif pattern == 2:
        freq = rng.uniform(4, 16)
        texture += 0.25 * (((xx * freq).astype(int) + (yy * freq).astype(int)) % 2)
    t = np.clip(texture - texture.min(), 0, None)
    t /= max(t.max(), 1e-6)
    image = colours[0] * (1 - t[..., None]) + colours[1] * t[..., None]
    return image.astype(np.float32)
