"""Renderer: vectorised rasteriser against the per-pixel loop, projection, shading."""

from __future__ import annotations

import numpy as np
import pytest

from handuq.data.render import (
    facing_camera,
    outward_sign,
    procedural_background,
    rasterize,
    rasterize_naive,
    render_mesh,
    vertex_normals,
)
from handuq.geometry import project_points

K = np.array([[90.0, 0.0, 23.5], [0.0, 95.0, 24.0], [0.0, 0.0, 1.0]])


def _ellipsoid(radii, centre, n=10):
    th = np.linspace(0.0, np.pi, n)
    ph = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    v = np.stack(
        [
            np.outer(np.sin(th), np.cos(ph)),
            np.outer(np.sin(th), np.sin(ph)),
            np.outer(np.cos(th), np.ones_like(ph)),
        ],
        -1,
    ).reshape(-1, 3)
    faces = []
    for i in range(n - 1):
        for j in range(n):
            a, b = i * n + j, i * n + (j + 1) % n
            faces += [(a, b, a + n), (b, b + n, a + n)]
    return v * np.asarray(radii) + np.asarray(centre), np.array(faces)


def _scene():
    v1, f1 = _ellipsoid((0.03, 0.05, 0.02), (0.0, 0.0, 0.5))
    v2, f2 = _ellipsoid((0.02, 0.02, 0.02), (0.02, 0.01, 0.45))  # in front, overlapping
    return np.vstack([v1, v2]), np.vstack([f1, f2 + len(v1)])


def test_rasterize_matches_naive_loop():
    verts, faces = _scene()
    fast = rasterize(verts, faces, K, (48, 50))
    slow = rasterize_naive(verts, faces, K, (48, 50))
    assert fast.mask.sum() > 100
    # Pixels on shared edges may go to either neighbour; coverage must agree almost everywhere.
    assert (fast.mask != slow.mask).mean() < 0.01
    both = fast.mask & slow.mask
    np.testing.assert_allclose(fast.depth_m[both], slow.depth_m[both], atol=1e-4)
    same_face = both & (fast.face_id == slow.face_id)
    assert same_face.sum() > 0.97 * both.sum()
    np.testing.assert_allclose(fast.bary[same_face], slow.bary[same_face], atol=1e-9)


def test_zbuffer_keeps_nearest_surface():
    verts, faces = _scene()
    raster = rasterize(verts, faces, K, (48, 50))
    front_ids = raster.face_id >= 180  # the front ellipsoid's faces come after the first 180
    centre = project_points(np.array([[0.02, 0.01, 0.45]]), K)[0]
    row, col = int(round(centre[1])), int(round(centre[0]))
    assert front_ids[row, col]
    assert raster.depth_m[row, col] == pytest.approx(0.43, abs=2e-3)


def test_barycentric_depth_reconstructs_surface_point():
    verts, faces = _scene()
    raster = rasterize(verts, faces, K, (48, 50))
    rows, cols = np.nonzero(raster.mask)
    points = (verts[faces[raster.face_id[rows, cols]]] * raster.bary[rows, cols, :, None]).sum(1)
    np.testing.assert_allclose(points[:, 2], raster.depth_m[rows, cols], atol=1e-9)
    uv = project_points(points, K)
    np.testing.assert_allclose(uv, np.stack([cols, rows], 1), atol=1e-6)


def test_empty_when_behind_camera_or_outside():
    verts, faces = _scene()
    assert not rasterize(verts * np.array([1, 1, -1]), faces, K, (48, 50)).mask.any()
    assert not rasterize(verts + np.array([5.0, 0, 0]), faces, K, (48, 50)).mask.any()


def test_lambert_shading_and_background():
    verts, faces = _ellipsoid((0.05, 0.05, 0.05), (0.0, 0.0, 0.5), n=24)
    background = np.full((48, 48, 3), 0.25, dtype=np.float32)
    albedo = np.array([0.8, 0.6, 0.4])
    image, raster = render_mesh(verts, faces, K, background, albedo, np.array([0, 0, -1.0]), 0.2)
    np.testing.assert_array_equal(image[~raster.mask], 0.25)
    row, col = int(round(K[1, 2])), int(round(K[0, 2]))
    # Sphere centre faces the light head-on: shade = ambient + (1 - ambient) * ~1.
    np.testing.assert_allclose(image[row, col], albedo, atol=0.02)
    assert image[raster.mask].mean() < albedo.mean()


def test_vertex_normals_of_sphere_point_outwards():
    verts, faces = _ellipsoid((1.0, 1.0, 1.0), (0.0, 0.0, 0.0), n=16)
    normals = vertex_normals(verts, faces)
    cos = np.abs((normals * verts).sum(1))
    assert np.all(cos > 0.95)


def test_background_is_deterministic_and_textured():
    a = procedural_background(np.random.default_rng(3), (32, 40))
    b = procedural_background(np.random.default_rng(3), (32, 40))
    assert a.shape == (32, 40, 3) and a.dtype == np.float32
    np.testing.assert_array_equal(a, b)
    assert a.std() > 0.01 and 0.0 <= a.min() and a.max() <= 1.0


@pytest.mark.parametrize("winding", [1, -1])
def test_backface_culling_changes_nothing_on_closed_meshes(winding):
    verts, faces = _scene()
    faces = faces[:, ::winding].copy()
    assert outward_sign(verts, faces) == -winding  # the test mesh winds inwards
    full = rasterize(verts, faces, K, (48, 50))
    front = facing_camera(verts, faces)
    assert 0.3 < front.mean() < 0.7
    culled = rasterize(verts, faces, K, (48, 50), face_mask=front)
    assert (full.mask != culled.mask).mean() < 0.01
    both = full.mask & culled.mask
    np.testing.assert_allclose(full.depth_m[both], culled.depth_m[both], atol=1e-4)
