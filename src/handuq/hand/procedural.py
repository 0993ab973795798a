"""A deterministic procedural right hand in MANO's own format: a stand-in, not MANO.

:func:`procedural_mano` returns a :class:`~handuq.hand.mano_io.ManoData` with exactly the keys
and shapes of ``MANO_RIGHT.pkl``, so that the loader, the smplx layer, the renderer and the
datasets run unchanged on a machine without the licensed model.

Convention (MANO's right hand, rest pose = flat hand):
    metres; fingers point along -x, the palm faces -y (back of the hand +y), the thumb is on
    the +z side; the middle-finger MCP joint is at the origin and the wrist at +x, as in MANO.
    Joints in MANO order (wrist; index 1-3; middle 4-6; little 7-9; ring 10-12; thumb 13-15);
    joint rotations in the parent frame, axis-angle; flexion of a finger is a positive
    rotation about its flexion axis (+z for the four fingers), which curls it towards -y.

Skeleton: hand length (wrist crease to middle fingertip) ``HAND_LENGTH_M`` = 0.185 m, the
adult mean (about 18-19 cm: Greiner 1991, US Army anthropometric survey: men 19.4 cm,
women 17.9 cm). Segment lengths are fractions of hand length after the joint-centre
segment coefficients of Buchholz, Armstrong & Goldstein (1992), "Anthropometric data for
describing the kinematics of the human hand", Ergonomics 35(3) (``SEGMENT_RATIOS``; the
fingertip is the end of the distal segment). MCP positions across the palm give a knuckle
span of about 6 cm and the MCP arc (middle most distal, little most proximal).
``BONE_LENGTH_RANGES_M`` documents the accepted rest lengths (+-15 % of the nominal values).

Surface: one closed, consistently oriented triangle mesh of genus 0 built from rings:
the palm is a rounded box of 28-vertex cross-sections from a capped stump just proximal of
the wrist to the finger webs; its distal ring is split into four cells (one per finger) by
three web edges; each finger is a tube of elliptical rings zipped to its cell and closed by
a rounded cap whose apex is the fingertip vertex; the thumb tube is zipped into a hole on the
palm's radial-palmar side over the thumb CMC. A closed genus-0 triangulation with
F = 1538 faces has exactly V = F/2 + 2 = 771 vertices (Euler: V - 3F/2 + F = 2), so the
remaining 7 of MANO's 778 vertices are interior points on the palm's mid-plane that no face
uses (MANO's own mesh is open at the wrist instead). Fingertip apexes are the vertices
``topology.FINGERTIP_VERTEX_IDS``; the tip conventions of FreiHAND (555, 672) and HO3D
(333, 444) are vertices of the tip cap next to the apex.

Rigging: ``J_regressor`` rows are non-negative convex combinations of nearby surface
vertices that reproduce the skeleton joints exactly in the rest pose. Skinning weights are a
smooth partition of unity along each finger's chain (logistic steps of 5 mm at each
joint, so they sum to 1 by construction); palm vertices follow the wrist and, near the
knuckles and the thenar, blend into the proximal finger and thumb bones. ``posedirs`` are
zero (no pose correctives). ``shapedirs``: ten documented displacement fields
(``SHAPE_DIRECTIONS``) per unit beta.

Pose subspace (``hands_components``, ``hands_mean``): a synergy model of correlated finger
motion, stated as a covariance over the 45 axis-angle values of the 15 articulated joints
(``synergy_covariance``): a whole-hand grasp (all fingers flex together, DIP = 2/3 PIP, the
coupling of Rijpkema & Girard 1991), a radial-to-ulnar flexion gradient, proximal versus
distal flexion (hook versus flat grip), thumb opposition with a pinch component of index and
middle, coordinated spread (abduction), independent flexion of each finger, and a small
isotropic floor. Its eigenvectors, sorted by variance, are the orthonormal rows of
``hands_components`` (like MANO's PCA basis) and ``pose_component_std`` their standard
deviations. ``hands_mean`` is a mildly flexed relaxed hand.
"""

from __future__ import annotations

from functools import cache

import numpy as np

from handuq.hand.mano_io import ManoData
from handuq.topology import (
    FINGERTIP_VERTEX_IDS,
    FREIHAND_FINGERTIP_VERTEX_IDS,
    HO3D_FINGERTIP_VERTEX_IDS,
    NUM_BETAS,
    NUM_FACES,
    NUM_MANO_JOINTS,
    NUM_VERTICES,
)

__all__ = [
    "BONE_LENGTH_RANGES_M",
    "HAND_LENGTH_M",
    "MANO_FINGER_JOINTS",
    "SEGMENT_RATIOS",
    "SHAPE_DIRECTIONS",
    "flexion_axes",
    "pose_component_std",
    "procedural_mano",
    "rest_skeleton",
    "synergy_covariance",
]

HAND_LENGTH_M = 0.185

# Digits in MANO's joint order; the thumb's first joint is its CMC.
MANO_FINGER_JOINTS: dict[str, tuple[int, int, int]] = {
    "index": (1, 2, 3),
    "middle": (4, 5, 6),
    "little": (7, 8, 9),
    "ring": (10, 11, 12),
    "thumb": (13, 14, 15),
}
_TIP_ORDER = ("thumb", "index", "middle", "ring", "little")  # order of FINGERTIP_VERTEX_IDS

# Buchholz et al. (1992), joint-centre segment lengths / hand length. Fingers: proximal,
# middle, distal phalanx (MCP-PIP, PIP-DIP, DIP-tip); thumb: metacarpal, proximal, distal
# (CMC-MCP, MCP-IP, IP-tip).
SEGMENT_RATIOS: dict[str, tuple[float, float, float]] = {
    "thumb": (0.251, 0.196, 0.158),
    "index": (0.265, 0.143, 0.097),
    "middle": (0.277, 0.170, 0.108),
    "ring": (0.259, 0.165, 0.107),
    "little": (0.206, 0.117, 0.093),
}
# Base joint (MCP; thumb CMC) in hand lengths from the wrist: (distal, dorsal, radial).
_BASE_JOINT_HL: dict[str, tuple[float, float, float]] = {
    "index": (0.425, 0.0, 0.140),
    "middle": (0.445, 0.0, 0.025),
    "ring": (0.415, 0.0, -0.075),
    "little": (0.370, 0.0, -0.170),
    "thumb": (0.130, -0.055, 0.130),
}
# Rest direction of each digit: (angle towards radial, angle towards palmar), degrees.
_DIGIT_ANGLES_DEG: dict[str, tuple[float, float]] = {
    "index": (5.0, 0.0),
    "middle": (0.0, 0.0),
    "ring": (-5.0, 0.0),
    "little": (-11.0, 0.0),
    "thumb": (42.0, 12.0),
}
# Skin half-width at the base and at the tip (m); thickness is _THICKNESS x width.
_DIGIT_HALF_WIDTH_M: dict[str, tuple[float, float]] = {
    "index": (0.0095, 0.0076),
    "middle": (0.0098, 0.0078),
    "ring": (0.0092, 0.0073),
    "little": (0.0080, 0.0064),
    "thumb": (0.0120, 0.0088),
}
_THICKNESS = 0.85
_PALM_FINGERS = ("index", "middle", "ring", "little")  # radial to ulnar

_NOMINAL_SEGMENT_M = {
    digit: tuple(r * HAND_LENGTH_M for r in ratios) for digit, ratios in SEGMENT_RATIOS.items()
}
#: Accepted rest bone lengths (m): the nominal segment +-15 %, per (parent, child) in the
#: 21-joint OpenPose order; the wrist-to-base bones use the base joint distance.
BONE_LENGTH_RANGES_M: dict[str, tuple[float, float]] = {}


def _hand_axes() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit vectors (distal, dorsal, radial) of the hand in MANO's frame."""
    return np.array([-1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0])


_DISTAL, _DORSAL, _RADIAL = _hand_axes()
# the middle-finger MCP at the origin
_WRIST = -HAND_LENGTH_M * (
    _BASE_JOINT_HL["middle"][0] * _DISTAL + _BASE_JOINT_HL["middle"][2] * _RADIAL
)


def _hand_point(distal: float, dorsal: float, radial: float) -> np.ndarray:
    return _WRIST + distal * _DISTAL + dorsal * _DORSAL + radial * _RADIAL


def _digit_direction(digit: str) -> np.ndarray:
    radial_deg, palmar_deg = _DIGIT_ANGLES_DEG[digit]
    a, b = np.deg2rad(radial_deg), np.deg2rad(palmar_deg)
    return np.cos(b) * (np.cos(a) * _DISTAL + np.sin(a) * _RADIAL) - np.sin(b) * _DORSAL


@cache
def _skeleton() -> dict[str, np.ndarray]:
    chains = {}
    for digit in MANO_FINGER_JOINTS:
        base = _hand_point(*(HAND_LENGTH_M * c for c in _BASE_JOINT_HL[digit]))
        direction = _digit_direction(digit)
        lengths = np.cumsum([0.0, *_NOMINAL_SEGMENT_M[digit]])
        chains[digit] = base + lengths[:, None] * direction  # base, j2, j3, tip
    return chains


def rest_skeleton() -> tuple[np.ndarray, np.ndarray]:
    """Rest joints ``(16, 3)`` in MANO order and fingertips ``(5, 3)`` (thumb..little), m."""
    joints = np.zeros((NUM_MANO_JOINTS, 3))
    joints[0] = _WRIST
    chains = _skeleton()
    for digit, ids in MANO_FINGER_JOINTS.items():
        joints[list(ids)] = chains[digit][:3]
    tips = np.stack([chains[d][3] for d in _TIP_ORDER])
    return joints, tips


def _bone_ranges() -> dict[str, tuple[float, float]]:
    ranges = {}
    chains = _skeleton()
    for digit in _TIP_ORDER:
        base_len = float(np.linalg.norm(chains[digit][0] - _WRIST))
        names = ("base", "1", "2", "3")
        for name, length in zip(names, (base_len, *_NOMINAL_SEGMENT_M[digit]), strict=True):
            ranges[f"{digit}_{name}"] = (0.85 * length, 1.15 * length)
    return ranges


BONE_LENGTH_RANGES_M.update(_bone_ranges())


# ----------------------------------------------------------------------------------- mesh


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

    def zip(self, loop_a: list[int], loop_b: list[int], center: np.ndarray, axis: np.ndarray):
        """Triangulate the band between two closed loops, merging them by angle about axis."""
        ref = np.cross(axis, _DORSAL if abs(axis @ _DORSAL) < 0.9 else _RADIAL)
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
_DIGIT_RING = 10
_DIGIT_STEP_M = 0.0115
_THUMB_HOLE_RINGS = 4  # rings spanned by the thumb hole on the radial-palmar side


def _ring_index(column: int, dorsal: bool) -> int:
    return column if dorsal else 2 * _PALM_COLUMNS - column


def _palm_layout() -> tuple[np.ndarray, np.ndarray]:
    """Column (distal, radial) at the stump and at the finger webs: (2, 13, 2) m."""
    chains = _skeleton()
    center = {d: chains[d][0] for d in _PALM_FINGERS}
    half = {d: _DIGIT_HALF_WIDTH_M[d][0] for d in _PALM_FINGERS}
    radial = [(center[d] - _WRIST) @ _RADIAL for d in _PALM_FINGERS]
    distal = [(center[d] - _WRIST) @ _DISTAL for d in _PALM_FINGERS]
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
        ring[_ring_index(c, True)] = _hand_point(distal, half_dorsal * rounded(radial), radial)
        ring[_ring_index(c, False)] = _hand_point(distal, -half_palmar * rounded(radial), radial)
    ring[_PALM_COLUMNS] = _hand_point(cols[-1, 0] - 0.002, -0.001, ulnar_edge)
    ring[2 * _PALM_COLUMNS + 1] = _hand_point(cols[0, 0] - 0.002, -0.001, radial_edge)
    return ring


def _digit_frame(digit: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    axis = _digit_direction(digit)
    up = _DORSAL - (_DORSAL @ axis) * axis
    up /= np.linalg.norm(up)
    return axis, up, np.cross(axis, up)


def _digit_rings(digit: str, start_m: float) -> list[list[np.ndarray]]:
    """Rings of a digit tube from ``start_m`` along its axis to the tip cap (apex excluded)."""
    chain = _skeleton()[digit]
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
    phis = 2 * np.pi * np.arange(_DIGIT_RING) / _DIGIT_RING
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
    chain = _skeleton()[digit]
    axis = _digit_direction(digit)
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
def _surface() -> tuple[np.ndarray, np.ndarray, tuple[str, ...], dict[str, list[int]]]:
    """Surface points (771, 3), faces (1538, 3), labels, and marker vertices per digit."""
    mesh = _MeshBuilder()
    stump, end = _palm_layout()
    chains = _skeleton()
    # Thumb hole: the palm rings around where the thumb axis leaves the radial side.
    thumb_axis = _digit_direction("thumb")
    thumb_exit_distal = (chains["thumb"][0] - _WRIST) @ _DISTAL + 0.010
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
    for k, digit in enumerate(_PALM_FINGERS):
        cols = range(3 * k, 3 * k + 4)
        cell = [last[_ring_index(c, True)] for c in cols]
        if k == 3:
            cell.append(last[_PALM_COLUMNS])
        cell += [last[_ring_index(c, False)] for c in reversed(cols)]
        if k == 0:
            cell.append(last[2 * _PALM_COLUMNS + 1])
        base = chains[digit][0]
        start = float((np.mean([mesh.points[i] for i in cell], axis=0) - base) @ _DISTAL) + 0.005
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
    centre = ring0.mean(axis=0) - 0.004 * _DISTAL
    params = np.arange(inner_count) * _PALM_RING / inner_count
    inner = []
    for p in params:
        k0 = int(np.floor(p))
        frac = p - k0
        q = (1 - frac) * ring0[k0] + frac * ring0[(k0 + 1) % _PALM_RING]
        inner.append(mesh.add(centre + 0.55 * (q - centre) - 0.004 * _DISTAL, "palm"))
    centre_id = mesh.add(centre - 0.007 * _DISTAL, "palm")
    mesh.zip(rings[0], inner, centre, -_DISTAL)
    mesh.fan(inner, centre_id)

    points = np.stack(mesh.points)
    faces = _orient_consistently(np.asarray(mesh.faces, dtype=np.int64))
    if _signed_volume(points, faces) < 0:
        faces = faces[:, ::-1].copy()
    return points, faces, tuple(mesh.labels), markers


# ------------------------------------------------------------------------------- rigging


def _logistic(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1 + np.tanh(0.5 * x))


def _chain_arclength(points: np.ndarray, digit: str) -> tuple[np.ndarray, np.ndarray]:
    """Arc length of the nearest point of the chain polyline wrist-base-j2-j3-tip, and the
    joint positions along it (S1, S2, S3)."""
    chain = np.concatenate([_WRIST[None], _skeleton()[digit]])
    seg = np.diff(chain, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    offsets = np.concatenate([[0.0], np.cumsum(seg_len)])
    best_d = np.full(len(points), np.inf)
    best_s = np.zeros(len(points))
    for k in range(len(seg)):
        t = np.clip((points - chain[k]) @ seg[k] / seg_len[k] ** 2, 0.0, 1.0)
        d = np.linalg.norm(points - (chain[k] + t[:, None] * seg[k]), axis=1)
        better = d < best_d
        best_d[better], best_s[better] = d[better], offsets[k] + t[better] * seg_len[k]
    return best_s, offsets[1:4]


_STEP_WIDTH_M = 0.005  # logistic scale of each joint's weight transition
# The thumb's CMC lies deep in the thenar: its transition is centred where the thumb
# leaves the palm, and wider.
_THUMB_CMC_STEP = (0.012, 0.007)  # (offset beyond the CMC, logistic scale), m


def _chain_weights(points: np.ndarray, digit: str) -> np.ndarray:
    """(N, 16) weights: a partition of unity along the chain (logistic steps at joints)."""
    s, joints_s = _chain_arclength(points, digit)
    centres = list(joints_s)
    widths = [_STEP_WIDTH_M] * 3
    if digit == "thumb":
        centres[0] += _THUMB_CMC_STEP[0]
        widths[0] = _THUMB_CMC_STEP[1]
    steps = [_logistic((s - c) / w) for c, w in zip(centres, widths, strict=True)]
    weights = np.zeros((len(points), NUM_MANO_JOINTS))
    ids = (0, *MANO_FINGER_JOINTS[digit])
    bounds = [np.ones(len(points)), *steps, np.zeros(len(points))]
    for k, joint in enumerate(ids):
        weights[:, joint] = bounds[k] - bounds[k + 1]
    return weights


def _digit_mixture(points: np.ndarray, labels: tuple[str, ...]) -> np.ndarray:
    """(N, 5) soft assignment of each vertex to the digits (``MANO_FINGER_JOINTS`` order)."""
    digits = list(MANO_FINGER_JOINTS)
    mix = np.zeros((len(points), len(digits)))
    chains = _skeleton()
    palm_radial = np.array([(chains[d][0] - _WRIST) @ _RADIAL for d in _PALM_FINGERS])
    thumb = chains["thumb"]
    seg = thumb[1] - thumb[0]
    t = np.clip((points - thumb[0]) @ seg / (seg @ seg), 0.0, 1.0)
    thumb_dist = np.linalg.norm(points - (thumb[0] + t[:, None] * seg), axis=1)
    thumb_blend = np.exp(-((thumb_dist / 0.018) ** 2))
    for v, label in enumerate(labels):
        if label != "palm":
            mix[v, digits.index(label)] = 1.0
            continue
        radial = (points[v] - _WRIST) @ _RADIAL
        # interpolate between the two nearest fingers by radial position
        r = np.clip(radial, palm_radial[-1], palm_radial[0])
        k = int(np.clip(np.searchsorted(-palm_radial, -r) - 1, 0, 2))
        frac = (palm_radial[k] - r) / (palm_radial[k] - palm_radial[k + 1])
        mix[v, digits.index(_PALM_FINGERS[k])] += (1 - frac) * (1 - thumb_blend[v])
        mix[v, digits.index(_PALM_FINGERS[k + 1])] += frac * (1 - thumb_blend[v])
        mix[v, digits.index("thumb")] += thumb_blend[v]
    return mix


def _skinning_weights(points: np.ndarray, mix: np.ndarray) -> np.ndarray:
    weights = np.zeros((len(points), NUM_MANO_JOINTS))
    for k, digit in enumerate(MANO_FINGER_JOINTS):
        weights += mix[:, k : k + 1] * _chain_weights(points, digit)
    return weights / weights.sum(axis=1, keepdims=True)


def _regressor_row(points: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Non-negative weights (sum 1) over nearby ``points`` whose combination is ``target``."""
    order = np.argsort(np.linalg.norm(points - target, axis=1))
    for count in (12, 20, 30, 45, 70):
        active = list(order[:count])
        while len(active) >= 4:
            a = np.vstack([points[active].T, np.ones(len(active))])  # (4, n)
            w0 = np.full(len(active), 1.0 / len(active))
            b = np.append(target, 1.0)
            w = w0 + a.T @ np.linalg.solve(a @ a.T, b - a @ w0)
            if w.min() >= 0:
                row = np.zeros(len(points))
                row[active] = w
                return row
            active.pop(int(np.argmin(w)))
    raise RuntimeError("joint outside the convex hull of its neighbouring vertices")


# ------------------------------------------------------------------------------- shape


#: Shape directions, per unit beta (about one standard deviation of adult hands).
SHAPE_DIRECTIONS: tuple[str, ...] = (
    "size: uniform scale about the wrist, +5 %",
    "width: scale across the hand (z), +5 %",
    "finger length: digits beyond the MCP / thumb CMC lengthen, +6 %",
    "palm length: the palm lengthens and the digits move with it, +5 %",
    "finger thickness: digit cross-sections grow, +8 %",
    "palm thickness: palm depth (y) grows, +8 %",
    "thumb length: thumb beyond the CMC lengthens, +6 %",
    "little finger length: little finger beyond the MCP lengthens, +8 %",
    "digit ratio: index lengthens and ring shortens, +-5 %",
    "fleshiness: skin moves away from the skeleton, +6 %",
)


def _softplus(x: np.ndarray, width: float = 0.003) -> np.ndarray:
    return width * np.logaddexp(0.0, x / width)


def _shapedirs(points: np.ndarray, mix: np.ndarray, labels: tuple[str, ...]) -> np.ndarray:
    n = len(points)
    dirs = np.zeros((n, 3, NUM_BETAS))
    rel = points - _WRIST
    digits = list(MANO_FINGER_JOINTS)
    chains = _skeleton()
    is_palm = np.array([label in ("palm", "interior") for label in labels], dtype=float)
    dirs[:, :, 0] = 0.05 * rel
    dirs[:, 2, 1] = 0.05 * rel[:, 2]

    def beyond_base(digit: str, gain: float) -> np.ndarray:
        s, joints_s = _chain_arclength(points, digit)
        axis = _digit_direction(digit)
        return gain * _softplus(s - joints_s[0])[:, None] * axis

    def along_palm(digit: str, gain: float) -> np.ndarray:
        s, joints_s = _chain_arclength(points, digit)
        meta = chains[digit][0] - _WRIST
        meta /= np.linalg.norm(meta)
        capped = joints_s[0] - _softplus(joints_s[0] - s)
        return gain * np.maximum(capped, 0.0)[:, None] * meta

    def radial_offset(digit: str) -> np.ndarray:
        chain = chains[digit]
        axis = _digit_direction(digit)
        off = points - chain[0]
        return off - (off @ axis)[:, None] * axis

    for k, digit in enumerate(digits):
        m = mix[:, k : k + 1]
        if digit != "thumb":
            dirs[:, :, 2] += m * beyond_base(digit, 0.06)
            dirs[:, :, 3] += m * along_palm(digit, 0.05)
        dirs[:, :, 4] += m * (1 - is_palm[:, None]) * 0.08 * radial_offset(digit)
        dirs[:, :, 9] += m * 0.06 * radial_offset(digit)
    thumb_mix = mix[:, digits.index("thumb") : digits.index("thumb") + 1]
    dirs[:, :, 6] = thumb_mix * beyond_base("thumb", 0.06)
    little = mix[:, digits.index("little") : digits.index("little") + 1]
    dirs[:, :, 7] = little * beyond_base("little", 0.08)
    index = mix[:, digits.index("index") : digits.index("index") + 1]
    ring = mix[:, digits.index("ring") : digits.index("ring") + 1]
    dirs[:, :, 8] = index * beyond_base("index", 0.05) - ring * beyond_base("ring", 0.05)
    dirs[:, 1, 5] = 0.08 * is_palm * rel[:, 1]
    return dirs


# --------------------------------------------------------------------------------- pose


def flexion_axes() -> np.ndarray:
    """(15, 3, 3) per articulated joint (MANO order): rows flexion, abduction, twist axes.

    Flexion curls the digit towards the palm (fingers: +z); abduction turns it within the
    palm plane towards the thumb (fingers: +y); twist is about the bone.
    """
    axes = np.zeros((NUM_MANO_JOINTS - 1, 3, 3))
    for digit, ids in MANO_FINGER_JOINTS.items():
        bone = _digit_direction(digit)
        if digit == "thumb":
            motion = -0.5 * _DORSAL - 0.85 * _RADIAL  # thumb pad towards the palm's centre
        else:
            motion = -_DORSAL
        motion = motion - (motion @ bone) * bone
        motion /= np.linalg.norm(motion)
        flex = np.cross(bone, motion)
        abduct = np.cross(bone, flex)
        for joint in ids:
            axes[joint - 1] = np.stack([flex, abduct, bone])
    return axes


def _pose_vector(per_joint: dict[int, tuple[float, float, float]]) -> np.ndarray:
    """45-d axis-angle from (flexion, abduction, twist) angles per MANO joint id."""
    axes = flexion_axes()
    pose = np.zeros((NUM_MANO_JOINTS - 1, 3))
    for joint, angles in per_joint.items():
        pose[joint - 1] = np.asarray(angles) @ axes[joint - 1]
    return pose.reshape(-1)


_FLEX_PROFILE = (1.0, 1.1, 0.73)  # MCP, PIP, DIP (DIP about 2/3 of PIP)
_FINGER_ORDER = ("index", "middle", "ring", "little")


def _finger_flexion(gains: dict[str, float], profile=_FLEX_PROFILE) -> np.ndarray:
    per_joint = {}
    for digit, gain in gains.items():
        for joint, p in zip(MANO_FINGER_JOINTS[digit], profile, strict=True):
            per_joint[joint] = (gain * p, 0.0, 0.0)
    return _pose_vector(per_joint)


def _synergies() -> list[tuple[float, np.ndarray]]:
    """(std, 45-d direction) of each synergy: the std is in rad of a joint with gain 1."""
    t1, t2, t3 = MANO_FINGER_JOINTS["thumb"]
    grasp = _finger_flexion({"index": 0.9, "middle": 1.0, "ring": 1.05, "little": 1.1})
    grasp += _pose_vector({t1: (0.4, 0.2, 0.0), t2: (0.5, 0.0, 0.0), t3: (0.6, 0.0, 0.0)})
    gradient = _finger_flexion({"index": -1.0, "middle": -0.35, "ring": 0.35, "little": 1.0})
    hook = _finger_flexion({d: 1.0 for d in _FINGER_ORDER}, profile=(1.0, -0.8, -0.55))
    opposition = _pose_vector({t1: (0.8, 0.6, 0.4), t2: (0.4, 0.0, 0.0), t3: (0.3, 0.0, 0.0)})
    opposition += _finger_flexion({"index": 0.2, "middle": 0.1})
    spread = _pose_vector(
        {
            MANO_FINGER_JOINTS["index"][0]: (0.0, 1.0, 0.0),
            MANO_FINGER_JOINTS["middle"][0]: (0.0, 0.2, 0.0),
            MANO_FINGER_JOINTS["ring"][0]: (0.0, -0.5, 0.0),
            MANO_FINGER_JOINTS["little"][0]: (0.0, -1.0, 0.0),
            t1: (0.0, 0.8, 0.0),
        }
    )
    synergies = [(0.45, grasp), (0.25, gradient), (0.25, hook), (0.3, opposition), (0.12, spread)]
    synergies += [(0.2, _finger_flexion({d: 1.0}, profile=(0.8, 1.0, 0.67))) for d in _FINGER_ORDER]
    synergies.append((0.2, _pose_vector({t3: (1.0, 0.0, 0.0), t2: (0.5, 0.0, 0.0)})))
    return synergies


_ISOTROPIC_STD = 0.03


def synergy_covariance() -> np.ndarray:
    """(45, 45) covariance (rad^2) of the 45 axis-angle values under the synergy model."""
    cov = _ISOTROPIC_STD**2 * np.eye(3 * (NUM_MANO_JOINTS - 1))
    for std, direction in _synergies():
        cov += std**2 * np.outer(direction, direction)
    return cov


@cache
def _pose_basis() -> tuple[np.ndarray, np.ndarray]:
    values, vectors = np.linalg.eigh(synergy_covariance())
    order = np.argsort(values)[::-1]
    values, vectors = values[order], vectors[:, order]
    signs = np.sign(vectors[np.argmax(np.abs(vectors), axis=0), np.arange(vectors.shape[1])])
    return vectors.T * signs[:, None], np.sqrt(values)


def pose_component_std() -> np.ndarray:
    """(45,) standard deviation (rad) of each row of ``hands_components`` under the model."""
    return _pose_basis()[1].copy()


def _hands_mean() -> np.ndarray:
    relaxed = _finger_flexion(
        {"index": 0.18, "middle": 0.22, "ring": 0.26, "little": 0.3}, profile=(1.0, 1.3, 0.9)
    )
    t1, t2, t3 = MANO_FINGER_JOINTS["thumb"]
    return relaxed + _pose_vector({t1: (0.1, 0.1, 0.0), t2: (0.1, 0.0, 0.0), t3: (0.15, 0.0, 0.0)})


# ------------------------------------------------------------------------------ assembly


def _interior_points(count: int) -> np.ndarray:
    distal = np.linspace(0.01, 0.07, count)
    return np.stack([_hand_point(d, 0.0, 0.003) for d in distal])


def _vertex_order(total: int, markers: dict[str, list[int]]) -> np.ndarray:
    """Old vertex id for each new id: tip apexes and tip-convention vertices at their ids."""
    fixed: dict[int, int] = {}
    for digit, new_id in zip(_TIP_ORDER, FINGERTIP_VERTEX_IDS, strict=True):
        fixed[new_id] = markers[digit][0]
    cap = {d: markers[d][1:] for d in markers}
    extra = {d: [] for d in _TIP_ORDER}
    for table in (FREIHAND_FINGERTIP_VERTEX_IDS, HO3D_FINGERTIP_VERTEX_IDS):
        for digit, new_id in zip(_TIP_ORDER, table, strict=True):
            if new_id not in fixed:
                # the palmar vertex of the last cap ring, then its neighbours
                slot = (3 * _DIGIT_RING // 4 + len(extra[digit])) % _DIGIT_RING
                fixed[new_id] = cap[digit][slot]
                extra[digit].append(new_id)
    taken = set(fixed.values())
    rest = iter(v for v in range(total) if v not in taken)
    return np.array([fixed[i] if i in fixed else next(rest) for i in range(total)])


@cache
def _build() -> ManoData:
    surface, faces, labels, markers = _surface()
    interior = _interior_points(NUM_VERTICES - len(surface))
    points = np.concatenate([surface, interior])
    labels = labels + ("interior",) * len(interior)
    mix = _digit_mixture(points, tuple("palm" if lab == "interior" else lab for lab in labels))
    weights = _skinning_weights(points, mix)
    joints, _ = rest_skeleton()
    regressor = np.stack([_regressor_row(surface, j) for j in joints])
    regressor = np.concatenate([regressor, np.zeros((NUM_MANO_JOINTS, len(interior)))], axis=1)
    shapedirs = _shapedirs(points, mix, labels)

    order = _vertex_order(len(points), markers)
    new_id = np.empty_like(order)
    new_id[order] = np.arange(len(order))
    parents = np.array([4294967295, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14])
    components, _ = _pose_basis()
    return ManoData(
        v_template=points[order],
        f=new_id[faces],
        J_regressor=regressor[:, order],
        weights=weights[order],
        kintree_table=np.stack([parents, np.arange(NUM_MANO_JOINTS)]).astype(np.int64),
        shapedirs=shapedirs[order],
        posedirs=np.zeros((NUM_VERTICES, 3, 9 * (NUM_MANO_JOINTS - 1))),
        hands_components=components,
        hands_mean=_hands_mean(),
    )


def procedural_mano() -> ManoData:
    """The procedural right hand as MANO-format arrays (deterministic; cached, read-only)."""
    data = _build()
    for array in data.as_dict().values():
        array.setflags(write=False)
    return data
