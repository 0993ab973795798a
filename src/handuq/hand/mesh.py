"""The procedural hand's surface: a closed genus-0 triangle mesh built from rings.

The palm is a rounded box of 28-vertex cross-sections from a capped stump just proximal of
the wrist to the finger webs; its distal ring is split into four cells (one per finger) by
three web edges; each finger is a tube of elliptical rings zipped to its cell and closed by
a rounded cap whose apex is the fingertip; the thumb tube is zipped into a hole on the
palm's radial-palmar side over the thumb CMC. With MANO's 1538 faces a closed genus-0 mesh
has exactly 771 vertices (Euler: V - 3F/2 + F = 2); the stump cap's inner ring takes up the
difference, so that the count is exact.
"""

from __future__ import annotations

from functools import cache

import numpy as np

from handuq.hand.skeleton import (
    DISTAL,
    DORSAL,
    PALM_FINGERS,
    RADIAL,
    WRIST_M,
    digit_chains,
    digit_direction,
    hand_point,
)
from handuq.topology import NUM_FACES

__all__ = ["DIGIT_RING", "surface"]

# Skin half-width at the base and at the tip (m); thickness is _THICKNESS x width.
_DIGIT_HALF_WIDTH_M: dict[str, tuple[float, float]] = {
    "index": (0.0095, 0.0076),
    "middle": (0.0098, 0.0078),
    "ring": (0.0092, 0.0073),
    "little": (0.0080, 0.0064),
    "thumb": (0.0120, 0.0088),
}
_THICKNESS = 0.85


class _MeshBuilder:
    """Vertices with their digit label, faces, and loops zipped by angle around an axis."""

    def __init__(self) -> None:
        self.points: list[np.ndarray] = []
        self.labels: list[str] = []
        self.faces: list[tuple[int, int, int]] = []

    def add(self, point: np.ndarray, label: str) -> int:
        self.points.append(np.asarray(point, dtype=np.float64))
        self.labels.append(label)
        return len(self.points) - 1

    def quad(self, a: int, b: int, c: int, d: int) -> None:
        self.faces.append((a, b, c))
        self.faces.append((a, c, d))

    def fan(self, loop: list[int], apex: int) -> None:
        for i in range(len(loop)):
            self.faces.append((loop[i], loop[(i + 1) % len(loop)], apex))

    def zip(
        self, loop_a: list[int], loop_b: list[int], center: np.ndarray, axis: np.ndarray
    ) -> None:
        """Triangulate the band between two closed loops, merging them by angle about axis."""
        ref = np.cross(axis, DORSAL if abs(axis @ DORSAL) < 0.9 else RADIAL)
        ref /= np.linalg.norm(ref)
        ref2 = np.cross(axis, ref)

        def ordered(loop: list[int]) -> tuple[list[int], np.ndarray]:
            rel = np.stack([self.points[i] for i in loop]) - center
            angles = np.unwrap(np.arctan2(rel @ ref2, rel @ ref))
            if angles[-1] < angles[0]:
                loop, angles = loop[::-1], angles[::-1]
            angles = np.mod(angles, 2 * np.pi)
            start = int(np.argmin(angles))
            loop = loop[start:] + loop[:start]
            angles = np.concatenate([angles[start:], angles[:start]])
            angles = np.unwrap(angles)
            if np.any(np.diff(angles) <= 0):
                raise RuntimeError("loop is not star-shaped about the zip axis")
            return loop, angles

        a, ang_a = ordered(loop_a)
        b, ang_b = ordered(loop_b)
        ang_a = np.append(ang_a, ang_a[0] + 2 * np.pi)
        ang_b = np.append(ang_b, ang_b[0] + 2 * np.pi)
        i = j = 0
        na, nb = len(a), len(b)
        while i < na or j < nb:
            if j >= nb or (i < na and ang_a[i + 1] <= ang_b[j + 1]):
                self.faces.append((a[i % na], a[(i + 1) % na], b[j % nb]))
                i += 1
            else:
                self.faces.append((a[i % na], b[(j + 1) % nb], b[j % nb]))
                j += 1


_PALM_COLUMNS = 13  # dorsal and palmar rows; finger cells span 3 columns each
_PALM_RING = 2 * _PALM_COLUMNS + 2  # + an ulnar and a radial side vertex
_PALM_RINGS = 10
_STUMP_DISTAL_M = -0.012  # the palm starts 12 mm proximal of the wrist joint
DIGIT_RING = 10
_DIGIT_STEP_M = 0.0115
_THUMB_HOLE_RINGS = 4  # rings spanned by the thumb hole on the radial-palmar side


def _ring_index(column: int, dorsal: bool) -> int:
    return column if dorsal else 2 * _PALM_COLUMNS - column


def _palm_layout() -> tuple[np.ndarray, np.ndarray]:
    """Columns (distal, radial) ``(13, 2)`` m at the stump and at the finger webs."""
    chains = digit_chains()
    center = {d: chains[d][0] for d in PALM_FINGERS}
    half = {d: _DIGIT_HALF_WIDTH_M[d][0] for d in PALM_FINGERS}
    radial = [(center[d] - WRIST_M) @ RADIAL for d in PALM_FINGERS]
    distal = [(center[d] - WRIST_M) @ DISTAL for d in PALM_FINGERS]
    bounds = [radial[0] + half["index"]]
    bounds += [(radial[k] + radial[k + 1]) / 2 for k in range(3)]
    bounds += [radial[3] - half["little"]]
    end = np.zeros((_PALM_COLUMNS, 2))
    for k in range(4):
        for j in range(4):
            c = 3 * k + j
            end[c, 1] = bounds[k] + (bounds[k + 1] - bounds[k]) * j / 3
            cell_distal = distal[k] + 0.006
            if j == 0 and k > 0:
                end[c, 0] = (end[c, 0] + cell_distal) / 2
            else:
                end[c, 0] = cell_distal
    stump_half_width = 0.028
    stump = np.stack(
        [
            np.full(_PALM_COLUMNS, _STUMP_DISTAL_M),
            np.linspace(0.92 * stump_half_width, -0.92 * stump_half_width, _PALM_COLUMNS),
        ],
        axis=1,
    )
    return stump, end


def _palm_ring(s: float, stump: np.ndarray, end: np.ndarray) -> list[np.ndarray]:
    """The palm cross-section at ``s`` in [0, 1] (stump to webs), in ring order."""
    cols = (1 - s) * stump + s * end
    half_dorsal = 0.016 - 0.005 * s
    half_palmar = 0.0175 - 0.0045 * s + 0.002 * np.sin(np.pi * s)
    side_out = 0.004 + 0.002 * np.sin(np.pi * s)
    radial_edge, ulnar_edge = cols[0, 1] + side_out, cols[-1, 1] - side_out
    middle, half_span = (radial_edge + ulnar_edge) / 2, (radial_edge - ulnar_edge) / 2
    ring: list[np.ndarray] = [np.zeros(3)] * _PALM_RING

    def rounded(radial: float) -> float:
        u = min(abs(radial - middle) / half_span, 1.0)
        return (1 - u**4) ** 0.25

    for c in range(_PALM_COLUMNS):
        distal, radial = cols[c]
        ring[_ring_index(c, True)] = hand_point(distal, half_dorsal * rounded(radial), radial)
        ring[_ring_index(c, False)] = hand_point(distal, -half_palmar * rounded(radial), radial)
    ring[_PALM_COLUMNS] = hand_point(cols[-1, 0] - 0.002, -0.001, ulnar_edge)
    ring[2 * _PALM_COLUMNS + 1] = hand_point(cols[0, 0] - 0.002, -0.001, radial_edge)
    return ring


def _digit_frame(digit: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    axis = digit_direction(digit)
    up = DORSAL - (DORSAL @ axis) * axis
    up /= np.linalg.norm(up)
    return axis, up, np.cross(axis, up)


def _digit_rings(digit: str, start_m: float) -> list[list[np.ndarray]]:
    """Rings of a digit tube from ``start_m`` along its axis to the tip cap (apex excluded)."""
    chain = digit_chains()[digit]
    axis, up, side = _digit_frame(digit)
    length = float(np.linalg.norm(chain[3] - chain[0]))
    joints_t = [float(np.linalg.norm(chain[k] - chain[0])) for k in (1, 2)]
    w_base, w_tip = _DIGIT_HALF_WIDTH_M[digit]
    cap = w_tip * _THICKNESS  # cap length along the axis

    def half_width(t: float) -> float:
        w = w_base + (w_tip - w_base) * t / length
        return w * (1 + 0.05 * sum(np.exp(-(((t - tj) / 0.006) ** 2)) for tj in joints_t))

    body_end = length - cap
    count = max(2, round((body_end - start_m) / _DIGIT_STEP_M) + 1)
    stations = [(t, 1.0) for t in np.linspace(start_m, body_end, count)]
    stations += [(body_end + cap * np.cos(a), np.sin(a)) for a in np.deg2rad([55.0, 28.0])]
    phis = 2 * np.pi * np.arange(DIGIT_RING) / DIGIT_RING
    rings = []
    for t, shrink in stations:
        w = half_width(min(t, body_end)) * shrink
        center = chain[0] + t * axis
        rings.append(
            [center + w * np.cos(p) * side + _THICKNESS * w * np.sin(p) * up for p in phis]
        )
    return rings


def _loop_normal(points: np.ndarray) -> np.ndarray:
    """Unit normal of a closed polygon (Newell's method)."""
    nxt = np.roll(points, -1, axis=0)
    normal = np.cross(points, nxt).sum(axis=0)
    return normal / np.linalg.norm(normal)


def _add_digit(
    mesh: _MeshBuilder, digit: str, base_loop: list[int], start_m: float
) -> tuple[int, list[int]]:
    """Add a digit tube zipped to ``base_loop``; returns the apex id and the last ring."""
    chain = digit_chains()[digit]
    axis = digit_direction(digit)
    previous = base_loop
    base_points = np.stack([mesh.points[i] for i in base_loop])
    previous_center = base_points.mean(axis=0)
    base_normal = _loop_normal(base_points)
    zip_axis = axis + np.sign(base_normal @ axis) * base_normal
    for ring in _digit_rings(digit, start_m):
        ids = [mesh.add(p, digit) for p in ring]
        center = np.mean(ring, axis=0)
        mesh.zip(previous, ids, (center + previous_center) / 2, zip_axis / np.linalg.norm(zip_axis))
        previous, previous_center, zip_axis = ids, center, axis
    apex = mesh.add(chain[3], digit)
    mesh.fan(previous, apex)
    return apex, previous


def _orient_consistently(faces: np.ndarray) -> np.ndarray:
    """Flip faces so that every shared edge is traversed in opposite directions."""
    faces = faces.copy()
    edge_faces: dict[tuple[int, int], list[int]] = {}
    for f, tri in enumerate(faces):
        for k in range(3):
            a, b = int(tri[k]), int(tri[(k + 1) % 3])
            edge_faces.setdefault((min(a, b), max(a, b)), []).append(f)
    done = np.zeros(len(faces), dtype=bool)
    for seed in range(len(faces)):
        if done[seed]:
            continue
        done[seed] = True
        stack = [seed]
        while stack:
            f = stack.pop()
            tri = faces[f]
            directed = {(int(tri[k]), int(tri[(k + 1) % 3])) for k in range(3)}
            for a, b in directed:
                for g in edge_faces[(min(a, b), max(a, b))]:
                    if done[g]:
                        continue
                    other = faces[g]
                    other_directed = {(int(other[k]), int(other[(k + 1) % 3])) for k in range(3)}
                    if (a, b) in other_directed:
                        faces[g] = other[::-1]
                    done[g] = True
                    stack.append(g)
    return faces


def _signed_volume(points: np.ndarray, faces: np.ndarray) -> float:
    a, b, c = points[faces[:, 0]], points[faces[:, 1]], points[faces[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


@cache
def surface() -> tuple[np.ndarray, np.ndarray, tuple[str, ...], dict[str, list[int]]]:
    """Surface points (771, 3), faces (1538, 3), labels, and marker vertices per digit."""
    mesh = _MeshBuilder()
    stump, end = _palm_layout()
    chains = digit_chains()
    # Thumb hole: the palm rings around where the thumb axis leaves the radial side.
    thumb_axis = digit_direction("thumb")
    thumb_exit_distal = (chains["thumb"][0] - WRIST_M) @ DISTAL + 0.010
    s_values = np.linspace(0.0, 1.0, _PALM_RINGS) ** 0.9
    ring_distal = (1 - s_values) * stump[0, 0] + s_values * end[0, 0]
    hole_first = int(np.argmin(np.abs(ring_distal - thumb_exit_distal))) - 1
    hole_rings = range(hole_first, hole_first + _THUMB_HOLE_RINGS)
    hole_slots = [_ring_index(1, False), _ring_index(0, False), 2 * _PALM_COLUMNS + 1, 0]
    interior = {(i, slot) for i in hole_rings[1:-1] for slot in hole_slots[1:-1]}

    rings: list[list[int]] = []
    for i, s in enumerate(s_values):
        points = _palm_ring(float(s), stump, end)
        rings.append(
            [-1 if (i, k) in interior else mesh.add(p, "palm") for k, p in enumerate(points)]
        )
    skip = {(i, hole_slots[k]) for i in hole_rings[:-1] for k in range(3)}
    for i in range(_PALM_RINGS - 1):
        for k in range(_PALM_RING):
            if (i, k) in skip:
                continue
            k2 = (k + 1) % _PALM_RING
            mesh.quad(rings[i][k], rings[i][k2], rings[i + 1][k2], rings[i + 1][k])
    hole = [rings[hole_rings[0]][slot] for slot in hole_slots]
    hole += [rings[i][hole_slots[-1]] for i in hole_rings[1:-1]]
    hole += [rings[hole_rings[-1]][slot] for slot in hole_slots[::-1]]
    hole += [rings[i][hole_slots[0]] for i in list(hole_rings[1:-1])[::-1]]

    markers: dict[str, list[int]] = {}
    # Finger cells on the distal ring.
    last = rings[-1]
    for k, digit in enumerate(PALM_FINGERS):
        cols = range(3 * k, 3 * k + 4)
        cell = [last[_ring_index(c, True)] for c in cols]
        if k == 3:
            cell.append(last[_PALM_COLUMNS])
        cell += [last[_ring_index(c, False)] for c in reversed(cols)]
        if k == 0:
            cell.append(last[2 * _PALM_COLUMNS + 1])
        base = chains[digit][0]
        start = float((np.mean([mesh.points[i] for i in cell], axis=0) - base) @ DISTAL) + 0.005
        apex, cap_ring = _add_digit(mesh, digit, cell, start)
        markers[digit] = [apex, *cap_ring]
    # Thumb tube.
    base = chains["thumb"][0]
    hole_center = np.mean([mesh.points[i] for i in hole], axis=0)
    start = float((hole_center - base) @ thumb_axis) + 0.006
    apex, cap_ring = _add_digit(mesh, "thumb", hole, start)
    markers["thumb"] = [apex, *cap_ring]
    # Stump cap: ring 0 -> a smaller inner ring -> centre vertex. Its size makes V = 771.
    used = NUM_FACES // 2 + 2
    inner_count = used - len(mesh.points) - 1
    if not 3 <= inner_count <= _PALM_RING:
        raise RuntimeError(f"procedural mesh budget off: inner cap ring of {inner_count}")
    ring0 = np.stack([mesh.points[i] for i in rings[0]])
    centre = ring0.mean(axis=0) - 0.004 * DISTAL
    params = np.arange(inner_count) * _PALM_RING / inner_count
    inner = []
    for p in params:
        k0 = int(np.floor(p))
        frac = p - k0
        q = (1 - frac) * ring0[k0] + frac * ring0[(k0 + 1) % _PALM_RING]
        inner.append(mesh.add(centre + 0.55 * (q - centre) - 0.004 * DISTAL, "palm"))
    centre_id = mesh.add(centre - 0.007 * DISTAL, "palm")
    mesh.zip(rings[0], inner, centre, -DISTAL)
    mesh.fan(inner, centre_id)

    points = np.stack(mesh.points)
    faces = _orient_consistently(np.asarray(mesh.faces, dtype=np.int64))
    if _signed_volume(points, faces) < 0:
        faces = faces[:, ::-1].copy()
    return points, faces, tuple(mesh.labels), markers
