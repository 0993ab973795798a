"""The procedural hand: MANO's format, a closed mesh around its skeleton, a sane rig."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from handuq.hand import procedural
from handuq.hand.procedural import (
    BONE_LENGTH_RANGES_M,
    MANO_FINGER_JOINTS,
    flexion_axes,
    pose_component_std,
    procedural_mano,
    rest_skeleton,
    synergy_covariance,
)
from handuq.topology import BONES, FINGERTIP_VERTEX_IDS, JOINT_NAMES, MANO_TO_OPENPOSE

# Shapes and dtype kinds of MANO_RIGHT.pkl.
MANO_SHAPES = {
    "v_template": (778, 3),
    "f": (1538, 3),
    "J_regressor": (16, 778),
    "weights": (778, 16),
    "kintree_table": (2, 16),
    "shapedirs": (778, 3, 10),
    "posedirs": (778, 3, 135),
    "hands_components": (45, 45),
    "hands_mean": (45,),
}


@pytest.fixture(scope="module")
def hand():
    return procedural_mano()


def _winding_number(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Generalised winding number (Jacobson et al. 2013): solid angles summed / 4 pi."""
    out = []
    for p in points:
        a, b, c = (vertices[faces[:, k]] - p for k in range(3))
        la, lb, lc = (np.linalg.norm(x, axis=1) for x in (a, b, c))
        det = np.einsum("ij,ij->i", a, np.cross(b, c))
        den = (
            la * lb * lc
            + np.einsum("ij,ij->i", a, b) * lc
            + np.einsum("ij,ij->i", b, c) * la
            + np.einsum("ij,ij->i", c, a) * lb
        )
        out.append(2 * np.arctan2(det, den).sum() / (4 * np.pi))
    return np.array(out)


def _openpose_joints(hand) -> np.ndarray:
    joints16 = hand.J_regressor @ hand.v_template
    tips = hand.v_template[list(FINGERTIP_VERTEX_IDS)]
    return np.concatenate([joints16, tips])[list(MANO_TO_OPENPOSE)]


def test_keys_shapes_and_dtypes_match_mano(hand):
    arrays = hand.as_dict()
    assert {k: v.shape for k, v in arrays.items()} == MANO_SHAPES
    for key, value in arrays.items():
        kind = "i" if key in ("f", "kintree_table") else "f"
        assert value.dtype.kind == kind, key
    assert np.isfinite(np.concatenate([v.ravel() for v in arrays.values()])).all()
    parents = hand.kintree_table[0]
    assert parents[0] == 4294967295  # MANO's "no parent"
    assert list(parents[1:]) == [0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14]


def test_generator_is_deterministic(hand):
    rebuilt = procedural._build.__wrapped__()
    for key, value in hand.as_dict().items():
        np.testing.assert_array_equal(getattr(rebuilt, key), value, err_msg=key)


def test_mesh_is_a_closed_oriented_genus_zero_surface(hand):
    faces = hand.f
    used = np.unique(faces)
    undirected = Counter()
    directed = Counter()
    for tri in faces:
        for k in range(3):
            a, b = int(tri[k]), int(tri[(k + 1) % 3])
            undirected[(min(a, b), max(a, b))] += 1
            directed[(a, b)] += 1
    assert set(undirected.values()) == {2}  # every edge shared by exactly two faces
    assert set(directed.values()) == {1}  # ... traversed in opposite directions
    assert len(used) - len(undirected) + len(faces) == 2  # Euler characteristic
    assert len(used) == 771  # F/2 + 2; the other 7 of 778 are interior points
    assert all(len(set(tri)) == 3 for tri in faces.tolist())
    # vertex links are single cycles (a manifold, not two cones glued at a vertex)
    for v in used[::7]:
        ring = []
        for t in faces[(faces == v).any(axis=1)].tolist():
            k = t.index(v)
            ring.append((t[(k + 1) % 3], t[(k + 2) % 3]))
        nxt = dict(ring)
        start, cycle = ring[0][0], 1
        cur = nxt[start]
        while cur != start:
            cur, cycle = nxt[cur], cycle + 1
        assert cycle == len(ring)
    v = hand.v_template
    a, b, c = v[faces[:, 0]], v[faces[:, 1]], v[faces[:, 2]]
    volume_m3 = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0
    assert 2e-4 < volume_m3 < 6e-4  # outward normals; adult hands hold 300-500 ml
    area = np.linalg.norm(np.cross(b - a, c - a), axis=1) / 2
    assert area.min() > 1e-6  # > 1 mm^2: no degenerate triangles


def test_unused_vertices_lie_inside(hand):
    unused = np.setdiff1d(np.arange(778), np.unique(hand.f))
    assert len(unused) == 7
    winding = _winding_number(hand.v_template[unused], hand.v_template, hand.f)
    np.testing.assert_allclose(winding, 1.0, atol=1e-6)


def test_joints_inside_the_surface_and_tips_on_it(hand):
    joints = _openpose_joints(hand)
    inner = [j for j in range(21) if not JOINT_NAMES[j].endswith("_tip")]
    assert len(inner) == 16
    winding = _winding_number(joints[inner], hand.v_template, hand.f)
    np.testing.assert_allclose(winding, 1.0, atol=1e-6)
    # every interior joint at least 3 mm from the skin (nearest vertex)
    dist = np.linalg.norm(joints[inner, None] - hand.v_template[np.unique(hand.f)], axis=2)
    assert dist.min(axis=1).min() > 0.003
    # the tips are the mesh's extreme points along their digit
    skeleton, tip_points = rest_skeleton()
    for k, digit in enumerate(("thumb", "index", "middle", "ring", "little")):
        dip = skeleton[MANO_FINGER_JOINTS[digit][2]]
        axis = (tip_points[k] - dip) / np.linalg.norm(tip_points[k] - dip)
        near = np.linalg.norm(hand.v_template - tip_points[k], axis=1) < 0.012
        reach = np.where(near, (hand.v_template - dip) @ axis, -np.inf)
        assert np.argmax(reach) == FINGERTIP_VERTEX_IDS[k]


def test_regressor_reproduces_the_skeleton(hand):
    assert (hand.J_regressor >= 0).all()
    np.testing.assert_allclose(hand.J_regressor.sum(axis=1), 1.0, atol=1e-12)
    joints, tips = rest_skeleton()
    np.testing.assert_allclose(hand.J_regressor @ hand.v_template, joints, atol=1e-12)
    np.testing.assert_array_equal(hand.v_template[list(FINGERTIP_VERTEX_IDS)], tips)


def test_frame_is_mano_right_hand(hand):
    joints = _openpose_joints(hand)
    wrist, middle_tip = joints[0], joints[12]
    assert middle_tip[0] < wrist[0] - 0.15  # fingers along -x
    assert np.linalg.norm(joints[9]) < 1e-12  # middle MCP at the origin, near MANO's
    # thumb on +z, little finger on -z; palm facing -y (thumb CMC palmar of the wrist)
    assert joints[4][2] > joints[8][2] > joints[12][2] > joints[16][2] > joints[20][2]
    assert joints[1][1] < wrist[1]
    # right hand: (distal x thumb-side) points out of the back of the hand (+y)
    distal = joints[9] - wrist
    radial = joints[5] - joints[17]
    assert np.cross(distal, radial)[1] > 0


def test_hand_length_and_bone_lengths_in_documented_ranges(hand):
    joints = _openpose_joints(hand)
    assert 0.18 <= np.linalg.norm(joints[12] - joints[0]) <= 0.19
    # documented ranges by (digit, segment): base = wrist -> first joint, then 1..3
    digits = ("thumb", "index", "middle", "ring", "little")
    for parent, child in BONES:
        digit = digits[(child - 1) // 4]
        segment = ("base", "1", "2", "3")[(child - 1) % 4]
        low, high = BONE_LENGTH_RANGES_M[f"{digit}_{segment}"]
        length = np.linalg.norm(joints[child] - joints[parent])
        assert low <= length <= high, (digit, segment, length)
    # Buchholz et al. (1992) ratios to hand length, restated: middle 0.277/0.170/0.108
    hand_length = np.linalg.norm(joints[12] - joints[0])
    middle = [np.linalg.norm(joints[c] - joints[c - 1]) / hand_length for c in (10, 11, 12)]
    np.testing.assert_allclose(middle, [0.277, 0.170, 0.108], atol=0.002)


def test_skinning_weights_are_a_smooth_partition_of_unity(hand):
    w = hand.weights
    assert (w >= 0).all()
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-12)
    edges = np.concatenate([hand.f[:, [0, 1]], hand.f[:, [1, 2]], hand.f[:, [2, 0]]])
    jump = np.abs(w[edges[:, 0]] - w[edges[:, 1]]).sum(axis=1)
    # neighbours never switch bones outright (a full switch is 2); rings are ~1 cm apart
    assert jump.max() < 1.6 and np.percentile(jump, 99) < 1.2
    # fingertips follow their distal bone; the palm centre follows the wrist
    for k, digit in enumerate(("thumb", "index", "middle", "ring", "little")):
        assert w[FINGERTIP_VERTEX_IDS[k], MANO_FINGER_JOINTS[digit][2]] > 0.95
    palm_centre = np.argmin(np.linalg.norm(hand.v_template - [0.04, -0.02, 0.0], axis=1))
    assert w[palm_centre, 0] > 0.9


def test_pose_basis_is_orthonormal_and_from_the_synergy_model(hand):
    comps = hand.hands_components
    np.testing.assert_allclose(comps @ comps.T, np.eye(45), atol=1e-12)
    std = pose_component_std()
    assert (np.diff(std) < 0).all() and std[-1] > 0
    # distinct eigenvalues, separated well beyond float64 round-off: a unique basis
    assert (-np.diff(std**2)).min() > 1e-9 * std[0] ** 2
    cov = synergy_covariance()
    np.testing.assert_allclose(comps @ cov @ comps.T, np.diag(std**2), atol=1e-12)
    # the first component is the whole-hand grasp: it flexes every finger joint one way
    axes = flexion_axes()
    flexion = np.einsum("jk,jk->j", comps[0].reshape(15, 3), axes[:, 0])
    fingers = [j - 1 for d in ("index", "middle", "ring", "little") for j in MANO_FINGER_JOINTS[d]]
    assert (np.sign(flexion[fingers]) == np.sign(flexion[fingers[0]])).all()
    # the relaxed mean pose flexes every finger joint a little (0..0.5 rad)
    mean_flexion = np.einsum("jk,jk->j", hand.hands_mean.reshape(15, 3), axes[:, 0])
    assert (mean_flexion[fingers] > 0.05).all() and (mean_flexion < 0.5).all()


def test_flexion_axes_curl_fingers_towards_the_palm():
    axes = flexion_axes()
    np.testing.assert_allclose(
        np.einsum("jab,jcb->jac", axes, axes), np.tile(np.eye(3), (15, 1, 1)), atol=1e-12
    )
    np.testing.assert_allclose(np.linalg.det(axes), 1.0, atol=1e-12)
    index_flex = axes[MANO_FINGER_JOINTS["index"][0] - 1, 0]
    np.testing.assert_allclose(index_flex, [0.0, 0.0, 1.0], atol=0.1)


def test_shape_directions_change_what_they_document(hand):
    def joints_for(beta: np.ndarray) -> np.ndarray:
        v = hand.v_template + hand.shapedirs @ beta
        tips = v[list(FINGERTIP_VERTEX_IDS)]
        return np.concatenate([hand.J_regressor @ v, tips])[list(MANO_TO_OPENPOSE)]

    rest = joints_for(np.zeros(10))

    def unit(k: int) -> np.ndarray:
        return joints_for(np.eye(10)[k])

    def length(j, a, b):
        return np.linalg.norm(j[a] - j[b])

    np.testing.assert_allclose(length(unit(0), 12, 0) / length(rest, 12, 0), 1.05, atol=1e-3)
    assert length(unit(1), 5, 17) / length(rest, 5, 17) > 1.03  # knuckle span
    ratio_finger = length(unit(2), 12, 9) / length(rest, 12, 9)
    ratio_palm = length(unit(2), 9, 0) / length(rest, 9, 0)
    assert ratio_finger > 1.04 and abs(ratio_palm - 1) < 0.01
    assert length(unit(3), 9, 0) / length(rest, 9, 0) > 1.03
    assert length(unit(6), 4, 1) / length(rest, 4, 1) > 1.04  # thumb
    assert length(unit(7), 20, 17) / length(rest, 20, 17) > 1.05  # little finger
    assert length(unit(8), 8, 5) > length(rest, 8, 5) and length(unit(8), 16, 13) < length(
        rest, 16, 13
    )
