"""Hand topology constants, defined once for the whole package.

Convention:
    Joints are the 21 FreiHAND / OpenPose joints: 0 wrist; thumb 1-4; index 5-8; middle 9-12;
    ring 13-16; little 17-20 (each finger from its base to its tip). Coordinates are metres.
    The flattened joint vector is joint-major: ``[x0, y0, z0, x1, y1, z1, ...]`` (``OUT_DIM``).
"""

from __future__ import annotations

NUM_JOINTS = 21
JOINT_DIM = 3
OUT_DIM = NUM_JOINTS * JOINT_DIM  # 63
NUM_VERTICES = 778
VERTEX_OUT_DIM = NUM_VERTICES * JOINT_DIM  # 2334
NUM_FACES = 1538
NUM_MANO_JOINTS = 16
NUM_HAND_POSE_JOINTS = NUM_MANO_JOINTS - 1  # 15 articulated joints below the wrist
NUM_BETAS = 10
ROOT_JOINT = 0

JOINT_NAMES: tuple[str, ...] = (
    "wrist",
    "thumb_mcp", "thumb_pip", "thumb_dip", "thumb_tip",
    "index_mcp", "index_pip", "index_dip", "index_tip",
    "middle_mcp", "middle_pip", "middle_dip", "middle_tip",
    "ring_mcp", "ring_pip", "ring_dip", "ring_tip",
    "little_mcp", "little_pip", "little_dip", "little_tip",
)  # fmt: skip

FINGERS: tuple[str, ...] = ("thumb", "index", "middle", "ring", "little")
FINGER_JOINTS: dict[str, tuple[int, int, int, int]] = {
    name: (1 + 4 * i, 2 + 4 * i, 3 + 4 * i, 4 + 4 * i) for i, name in enumerate(FINGERS)
}
# Parent of each OpenPose joint (wrist is its own root: -1).
JOINT_PARENTS: tuple[int, ...] = (
    -1, 0, 1, 2, 3, 0, 5, 6, 7, 0, 9, 10, 11, 0, 13, 14, 15, 0, 17, 18, 19,
)  # fmt: skip
BONES: tuple[tuple[int, int], ...] = tuple(
    (parent, child) for child, parent in enumerate(JOINT_PARENTS) if parent >= 0
)

# MANO's 16 joints: wrist; index 1-3; middle 4-6; little 7-9; ring 10-12; thumb 13-15 (each
# digit from its base; the thumb's first joint is its CMC).
MANO_FINGER_JOINTS: dict[str, tuple[int, int, int]] = {
    name: (1 + 3 * i, 2 + 3 * i, 3 + 3 * i)
    for i, name in enumerate(("index", "middle", "little", "ring", "thumb"))
}
# Parent of each of MANO's 16 joints (the wrist is the root: -1), parents before children.
MANO_PARENTS: tuple[int, ...] = (-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14)
# Fingertip vertex ids appended after them, in the order thumb, index, middle, ring, little.
FINGERTIP_VERTEX_IDS: tuple[int, int, int, int, int] = (744, 320, 443, 554, 671)  # smplx / HaMeR
FREIHAND_FINGERTIP_VERTEX_IDS: tuple[int, int, int, int, int] = (744, 320, 443, 555, 672)
HO3D_FINGERTIP_VERTEX_IDS: tuple[int, int, int, int, int] = (744, 333, 444, 555, 672)
# Index into [16 MANO joints, 5 tips] giving the OpenPose order above.
MANO_TO_OPENPOSE: tuple[int, ...] = (
    0, 13, 14, 15, 16, 1, 2, 3, 17, 4, 5, 6, 18, 10, 11, 12, 19, 7, 8, 9, 20,
)  # fmt: skip
# HO3D's order is [16 MANO joints, tips]; OPENPOSE_TO_HO3D[i] is the OpenPose joint at HO3D slot i.
OPENPOSE_TO_HO3D: tuple[int, ...] = (
    0, 5, 6, 7, 9, 10, 11, 17, 18, 19, 13, 14, 15, 1, 2, 3, 4, 8, 12, 16, 20,
)  # fmt: skip
# HO3D_TO_OPENPOSE[k] is the HO3D slot holding OpenPose joint k (the inverse permutation).
HO3D_TO_OPENPOSE: tuple[int, ...] = tuple(OPENPOSE_TO_HO3D.index(k) for k in range(NUM_JOINTS))

# A synthetic video's label arrays (written by handuq.data.sequences, read by
# handuq.evaluation.tracks): name -> (shape, with "T" frames and "Hn" hands; numpy dtype kind).
SEQUENCE_LABEL_SHAPES: dict[str, tuple[tuple[int | str, ...], str]] = {
    "time_s": (("T",), "f"),
    "K": ((3, 3), "f"),
    "track_id": (("Hn",), "i"),
    "is_right": (("Hn",), "b"),
    "present": (("T", "Hn"), "b"),
    "joints_m": (("T", "Hn", NUM_JOINTS, JOINT_DIM), "f"),
    "vertices_m": (("T", "Hn", NUM_VERTICES, JOINT_DIM), "f"),
    "box_xyxy_px": (("T", "Hn", 4), "f"),
    "visibility": (("T", "Hn", NUM_JOINTS), "b"),
    "severity": (("T", "Hn"), "f"),
    "occluded": (("T", "Hn"), "b"),
    "blur_px": (("T",), "f"),
    "corrupted": (("T", "Hn"), "b"),
    "mano_pose": (("T", "Hn", JOINT_DIM * (1 + NUM_HAND_POSE_JOINTS)), "f"),
    "betas": (("Hn", NUM_BETAS), "f"),
}
