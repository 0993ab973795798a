"""A deterministic procedural right hand in MANO's own format: a stand-in, not MANO.

:func:`procedural_mano` returns a :class:`~handuq.hand.mano_io.ManoData` with exactly the keys
and shapes of ``MANO_RIGHT.pkl``, so that the loader, the smplx layer, the renderer and the
datasets run unchanged on a machine without the licensed model. The parts:

- :mod:`handuq.hand.skeleton`: MANO's right-hand frame and rest pose (flat hand; fingers
  along -x, palm facing -y, thumb on +z), adult proportions (hand length 0.185 m, segment
  ratios of Buchholz et al. 1992) and the documented bone-length ranges;
- :mod:`handuq.hand.mesh`: a closed, consistently oriented genus-0 surface of 771 vertices
  and MANO's 1538 faces (Euler forces V = F/2 + 2); the remaining 7 of MANO's 778 vertices
  are interior points on the palm's mid-plane that no face uses (MANO's own mesh is open at
  the wrist instead). The fingertip apexes are ``topology.FINGERTIP_VERTEX_IDS``; FreiHAND's
  (555, 672) and HO3D's (333, 444) tip vertices are on the tip caps next to them;
- :mod:`handuq.hand.synergy`: ``hands_components`` and ``hands_mean`` from a synergy model
  of correlated finger motion.

Rigging (here): ``J_regressor`` rows are non-negative convex combinations of nearby surface
vertices that reproduce the skeleton joints exactly in the rest pose. Skinning weights are a
smooth partition of unity along each digit's chain (logistic steps of 5 mm at each joint, so
they sum to 1 by construction; the thumb's CMC step sits where the thumb leaves the palm);
palm vertices follow the wrist and, near the knuckles and the thenar, blend into the
proximal finger and thumb bones. ``posedirs`` are zero (no pose correctives). ``shapedirs``
are ten displacement fields per unit beta (``SHAPE_DIRECTIONS``).
"""

from __future__ import annotations

from functools import cache

import numpy as np

from handuq.hand.mano_io import ManoData
from handuq.hand.mesh import DIGIT_RING, surface
from handuq.hand.skeleton import (
    BONE_LENGTH_RANGES_M,
    HAND_LENGTH_M,
    PALM_FINGERS,
    RADIAL,
    SEGMENT_RATIOS,
    TIP_ORDER,
    WRIST_M,
    digit_chains,
    digit_direction,
    hand_point,
    rest_skeleton,
)
from handuq.hand.synergy import (
    flexion_axes,
    hands_mean,
    pose_basis,
    pose_component_std,
    synergy_covariance,
)
from handuq.topology import (
    FINGERTIP_VERTEX_IDS,
    FREIHAND_FINGERTIP_VERTEX_IDS,
    HO3D_FINGERTIP_VERTEX_IDS,
    MANO_FINGER_JOINTS,
    NUM_BETAS,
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

# ------------------------------------------------------------------------------- rigging


def _logistic(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1 + np.tanh(0.5 * x))


def _chain_arclength(points: np.ndarray, digit: str) -> tuple[np.ndarray, np.ndarray]:
    """Arc length of the nearest point of the chain polyline wrist-base-j2-j3-tip, and the
    joint positions along it (S1, S2, S3)."""
    chain = np.concatenate([WRIST_M[None], digit_chains()[digit]])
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
    chains = digit_chains()
    palm_radial = np.array([(chains[d][0] - WRIST_M) @ RADIAL for d in PALM_FINGERS])
    thumb = chains["thumb"]
    seg = thumb[1] - thumb[0]
    t = np.clip((points - thumb[0]) @ seg / (seg @ seg), 0.0, 1.0)
    thumb_dist = np.linalg.norm(points - (thumb[0] + t[:, None] * seg), axis=1)
    thumb_blend = np.exp(-((thumb_dist / 0.018) ** 2))
    for v, label in enumerate(labels):
        if label != "palm":
            mix[v, digits.index(label)] = 1.0
            continue
        radial = (points[v] - WRIST_M) @ RADIAL
        # interpolate between the two nearest fingers by radial position
        r = np.clip(radial, palm_radial[-1], palm_radial[0])
        k = int(np.clip(np.searchsorted(-palm_radial, -r) - 1, 0, 2))
        frac = (palm_radial[k] - r) / (palm_radial[k] - palm_radial[k + 1])
        mix[v, digits.index(PALM_FINGERS[k])] += (1 - frac) * (1 - thumb_blend[v])
        mix[v, digits.index(PALM_FINGERS[k + 1])] += frac * (1 - thumb_blend[v])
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
    rel = points - WRIST_M
    digits = list(MANO_FINGER_JOINTS)
    chains = digit_chains()
    is_palm = np.array([label in ("palm", "interior") for label in labels], dtype=float)
    dirs[:, :, 0] = 0.05 * rel
    dirs[:, 2, 1] = 0.05 * rel[:, 2]

    def beyond_base(digit: str, gain: float) -> np.ndarray:
        s, joints_s = _chain_arclength(points, digit)
        axis = digit_direction(digit)
        return gain * _softplus(s - joints_s[0])[:, None] * axis

    def along_palm(digit: str, gain: float) -> np.ndarray:
        s, joints_s = _chain_arclength(points, digit)
        meta = chains[digit][0] - WRIST_M
        meta /= np.linalg.norm(meta)
        capped = joints_s[0] - _softplus(joints_s[0] - s)
        return gain * np.maximum(capped, 0.0)[:, None] * meta

    def radial_offset(digit: str) -> np.ndarray:
        chain = chains[digit]
        axis = digit_direction(digit)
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


# ------------------------------------------------------------------------------ assembly


def _interior_points(count: int) -> np.ndarray:
    distal = np.linspace(0.01, 0.07, count)
    return np.stack([hand_point(d, 0.0, 0.003) for d in distal])


def _vertex_order(total: int, markers: dict[str, list[int]]) -> np.ndarray:
    """Old vertex id for each new id: tip apexes and tip-convention vertices at their ids."""
    fixed: dict[int, int] = {}
    for digit, new_id in zip(TIP_ORDER, FINGERTIP_VERTEX_IDS, strict=True):
        fixed[new_id] = markers[digit][0]
    cap = {d: markers[d][1:] for d in markers}
    extra = {d: [] for d in TIP_ORDER}
    for table in (FREIHAND_FINGERTIP_VERTEX_IDS, HO3D_FINGERTIP_VERTEX_IDS):
        for digit, new_id in zip(TIP_ORDER, table, strict=True):
            if new_id not in fixed:
                # the palmar vertex of the last cap ring, then its neighbours
                slot = (3 * DIGIT_RING // 4 + len(extra[digit])) % DIGIT_RING
                fixed[new_id] = cap[digit][slot]
                extra[digit].append(new_id)
    taken = set(fixed.values())
    rest = iter(v for v in range(total) if v not in taken)
    return np.array([fixed[i] if i in fixed else next(rest) for i in range(total)])


@cache
def _build() -> ManoData:
    skin, faces, labels, markers = surface()
    interior = _interior_points(NUM_VERTICES - len(skin))
    points = np.concatenate([skin, interior])
    labels = labels + ("interior",) * len(interior)
    mix = _digit_mixture(points, tuple("palm" if lab == "interior" else lab for lab in labels))
    weights = _skinning_weights(points, mix)
    joints, _ = rest_skeleton()
    regressor = np.stack([_regressor_row(skin, j) for j in joints])
    regressor = np.concatenate([regressor, np.zeros((NUM_MANO_JOINTS, len(interior)))], axis=1)
    shapedirs = _shapedirs(points, mix, labels)

    order = _vertex_order(len(points), markers)
    new_id = np.empty_like(order)
    new_id[order] = np.arange(len(order))
    parents = np.array([4294967295, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14])
    components, _ = pose_basis()
    return ManoData(
        v_template=points[order],
        f=new_id[faces],
        J_regressor=regressor[:, order],
        weights=weights[order],
        kintree_table=np.stack([parents, np.arange(NUM_MANO_JOINTS)]).astype(np.int64),
        shapedirs=shapedirs[order],
        posedirs=np.zeros((NUM_VERTICES, 3, 9 * (NUM_MANO_JOINTS - 1))),
        hands_components=components,
        hands_mean=hands_mean(),
    )


def procedural_mano() -> ManoData:
    """The procedural right hand as MANO-format arrays (deterministic; cached, read-only)."""
    data = _build()
    for array in data.as_dict().values():
        array.setflags(write=False)
    return data
