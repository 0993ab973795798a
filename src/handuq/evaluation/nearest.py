"""Exact fixed-radius coverage between two point sets per sample, compiled with numba.

Convention:
    ``pred (N, V, 3)`` and ``gt (N, V, 3)`` are finite float64 point sets; sample ``n`` of one
    is only compared with sample ``n`` of the other. ``radii`` are ascending, in the points'
    unit. A point is *covered* at radius ``r`` when a point of the other set is strictly closer
    than ``r``, the distance computed as ``sqrt((dx*dx + dy*dy) + dz*dz)`` in float64: the
    sum that ``point_errors`` and ``scipy.spatial.cKDTree`` form, so every decision is theirs.

Method, per sample (samples in parallel): each set is bucketed into a 2-D grid over its two
widest axes, with cells as wide as the smallest radius (at most ``_MAX_CELLS`` per axis), by a
counting sort, so that every row of cells is one contiguous run of points. A query checks the
rows and columns of cells its radius reaches and stops at the first point within the radius.
Cheap settlements come first: point ``i`` of one set within ``r`` of point ``i`` of the other
covers both, the point a predicted point was found next to is covered too, and a point covered
at a smaller radius is covered at every larger one.

Exactness: a candidate counts only if its squared distance is below :func:`squared_bound`,
which is the same decision as ``sqrt(d2) < r``. A point whose squared distance passes is
closer than ``r (1 + 1e-15)`` along each axis; the cell range of a query is widened by
``_CELL_MARGIN`` cells on each side, far more than the rounding of any cell coordinate
(about 1e-13 cells), so no such point is ever outside the cells checked.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np

from handuq.compiled import kernel

__all__ = ["coverage_masks", "squared_bound"]

_MAX_CELLS = 64  # per grid axis: bounds a grid's size whatever the sets' extent and unit
_CELL_MARGIN = 1e-6  # cells added to each side of a query's range; far above rounding


def squared_bound(radius: float) -> float:
    """The smallest float64 ``b`` with ``sqrt(b) >= radius``: for any float64 ``d2 >= 0``,
    ``sqrt(d2) < radius`` exactly when ``d2 < b`` (the rounded square root is monotone)."""
    b = float(radius) * float(radius)
    while b > 0 and math.sqrt(b) >= radius:
        b = float(np.nextafter(b, 0.0))
    while math.sqrt(b) < radius:
        b = float(np.nextafter(b, np.inf))
    return b


class _Grid(NamedTuple):
    """Points ``(V, 3)`` bucketed over axes ``axis0`` (columns) and ``axis1`` (rows): cell
    ``(row, col)`` holds sorted points ``start[row * cols + col]`` to the next start."""

    axis0: int
    axis1: int
    low0: float
    low1: float
    inverse_width: float
    cols: int
    rows: int
    start: np.ndarray  # (rows * cols + 1,) int64
    order: np.ndarray  # (V,) int64: original index of each sorted point
    x: np.ndarray  # (V,) float64, sorted by cell
    y: np.ndarray
    z: np.ndarray


@kernel()
def _build_grid(points, width):
    v = points.shape[0]
    low = np.empty(3)
    extent = np.empty(3)
    for a in range(3):
        lo = points[0, a]
        hi = points[0, a]
        for i in range(1, v):
            lo = min(lo, points[i, a])
            hi = max(hi, points[i, a])
        low[a] = lo
        extent[a] = hi - lo
    narrowest = 0
    for a in range(1, 3):
        if extent[a] < extent[narrowest]:
            narrowest = a
    axis0 = 1 if narrowest == 0 else 0
    axis1 = 1 if narrowest == 2 else 2
    width = max(width, extent[axis0] / _MAX_CELLS, extent[axis1] / _MAX_CELLS)
    inverse = 1.0 / width
    cols = min(int(extent[axis0] * inverse) + 1, _MAX_CELLS + 1)
    rows = min(int(extent[axis1] * inverse) + 1, _MAX_CELLS + 1)
    cell = np.empty(v, np.int64)
    start = np.zeros(rows * cols + 1, np.int64)
    for i in range(v):
        col = min(int((points[i, axis0] - low[axis0]) * inverse), cols - 1)
        row = min(int((points[i, axis1] - low[axis1]) * inverse), rows - 1)
        cell[i] = row * cols + col
        start[cell[i] + 1] += 1
    for c in range(rows * cols):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    order = np.empty(v, np.int64)
    xs, ys, zs = np.empty(v), np.empty(v), np.empty(v)
    for i in range(v):
        k = fill[cell[i]]
        fill[cell[i]] = k + 1
        order[k] = i
        xs[k], ys[k], zs[k] = points[i, 0], points[i, 1], points[i, 2]
    return _Grid(
        axis0, axis1, low[axis0], low[axis1], inverse, cols, rows, start, order, xs, ys, zs
    )


@kernel()
def _cell_range(coordinate, low, inverse, reach, cells):
    """First and last cell (clipped to ``[0, cells)``) within ``reach`` cells of a coordinate;
    ``first > last`` when none is. Both are clamped as floats first: ``int`` of a float beyond
    the int64 range is undefined."""
    c = (coordinate - low) * inverse
    first = math.floor(min(max(c - reach - _CELL_MARGIN, -1.0), float(cells)))
    last = math.floor(max(min(c + reach + _CELL_MARGIN, float(cells)), -1.0))
    return max(int(first), 0), min(int(last), cells - 1)


@kernel()
def _first_within(point, grid, radius, bound):
    """Sorted index of a grid point with squared distance ``< bound`` to ``point (3,)``
    (the radius' :func:`squared_bound`), or -1 if there is none."""
    reach = radius * grid.inverse_width
    col0, col1 = _cell_range(point[grid.axis0], grid.low0, grid.inverse_width, reach, grid.cols)
    row0, row1 = _cell_range(point[grid.axis1], grid.low1, grid.inverse_width, reach, grid.rows)
    if col0 > col1:  # beside every column: ``start`` would be read past its end
        return -1
    qx, qy, qz = point[0], point[1], point[2]
    for row in range(row0, row1 + 1):
        for j in range(grid.start[row * grid.cols + col0], grid.start[row * grid.cols + col1 + 1]):
            dx, dy, dz = grid.x[j] - qx, grid.y[j] - qy, grid.z[j] - qz
            if dx * dx + dy * dy + dz * dz < bound:
                return j
    return -1


@kernel(parallel=True)
def _coverage(pred, gt, radii, bounds, pred_found, gt_found):
    n, v, _ = pred.shape
    for s in numba.prange(n):
        p, g = pred[s], gt[s]
        gt_grid, pred_grid = _build_grid(g, radii[0]), _build_grid(p, radii[0])
        paired = np.empty(v)
        for i in range(v):
            dx, dy, dz = p[i, 0] - g[i, 0], p[i, 1] - g[i, 1], p[i, 2] - g[i, 2]
            paired[i] = dx * dx + dy * dy + dz * dz
        for t in range(len(radii)):
            p_hit, g_hit = pred_found[t, s], gt_found[t, s]
            for i in range(v):
                close = paired[i] < bounds[t]
                p_hit[i] = close or (t > 0 and pred_found[t - 1, s, i])
                g_hit[i] = close or (t > 0 and gt_found[t - 1, s, i])
            for i in range(v):
                if not p_hit[i]:
                    j = _first_within(p[i], gt_grid, radii[t], bounds[t])
                    if j >= 0:
                        p_hit[i] = True
                        g_hit[gt_grid.order[j]] = True
            for i in range(v):
                if not g_hit[i] and _first_within(g[i], pred_grid, radii[t], bounds[t]) >= 0:
                    g_hit[i] = True


def coverage_masks(
    gt: np.ndarray, pred: np.ndarray, radii: tuple[float, ...]
) -> tuple[np.ndarray, np.ndarray]:
    """``(gt_covered, pred_covered)``, each ``(T, N, V)`` bool: has point ``(n, i)`` of that set
    a point of the other set's sample ``n`` strictly closer than ``radii[t]``.

    ``gt``, ``pred``: ``(N, V, 3)``, finite; ``radii``: ``T`` positive radii, ascending.
    """
    pred = np.ascontiguousarray(pred, dtype=np.float64)
    gt = np.ascontiguousarray(gt, dtype=np.float64)
    if pred.shape != gt.shape or pred.ndim != 3 or pred.shape[-1] != 3:
        raise ValueError(f"gt and pred must both be (N, V, 3), got {gt.shape} and {pred.shape}")
    radii_array = np.asarray(radii, dtype=np.float64)
    if radii_array.ndim != 1 or not (radii_array > 0).all() or (np.diff(radii_array) < 0).any():
        raise ValueError(f"radii must be positive and ascending, got {radii}")
    if not (np.isfinite(pred).all() and np.isfinite(gt).all()):
        raise ValueError("pred and gt must be finite")
    bounds = np.array([squared_bound(r) for r in radii_array], dtype=np.float64)
    n, v, _ = pred.shape
    pred_found = np.zeros((len(radii_array), n, v), dtype=np.bool_)
    gt_found = np.zeros((len(radii_array), n, v), dtype=np.bool_)
    if n and v and len(radii_array):
        _coverage(pred, gt, radii_array, bounds, pred_found, gt_found)
    return gt_found, pred_found
