"""The procedural hand's skeleton: frame, proportions and rest joints (MANO's right hand).

Convention:
    metres; MANO's frame: fingers along -x (``DISTAL``), back of the hand +y (``DORSAL``),
    thumb side +z (``RADIAL``); the middle-finger MCP at the origin, the wrist at +x.

Hand length (wrist crease to middle fingertip) ``HAND_LENGTH_M`` = 0.185 m, the adult mean
(Greiner 1991, US Army anthropometric survey: men 19.4 cm, women 17.9 cm). Segment lengths
are fractions of hand length after the joint-centre coefficients of Buchholz, Armstrong &
Goldstein (1992), "Anthropometric data for describing the kinematics of the human hand",
Ergonomics 35(3) (``SEGMENT_RATIOS``; the fingertip ends the distal segment).
``BONE_LENGTH_RANGES_M`` are the accepted rest lengths, the nominal values +-15 %.
"""

from __future__ import annotations

from functools import cache

import numpy as np

from handuq.topology import MANO_FINGER_JOINTS, NUM_MANO_JOINTS

__all__ = [
    "BONE_LENGTH_RANGES_M",
    "DISTAL",
    "DORSAL",
    "HAND_LENGTH_M",
    "PALM_FINGERS",
    "RADIAL",
    "SEGMENT_RATIOS",
    "TIP_ORDER",
    "WRIST_M",
    "digit_chains",
    "digit_direction",
    "hand_point",
    "rest_skeleton",
]

HAND_LENGTH_M = 0.185

TIP_ORDER = ("thumb", "index", "middle", "ring", "little")  # order of FINGERTIP_VERTEX_IDS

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
PALM_FINGERS = ("index", "middle", "ring", "little")  # radial to ulnar

_NOMINAL_SEGMENT_M = {
    digit: tuple(r * HAND_LENGTH_M for r in ratios) for digit, ratios in SEGMENT_RATIOS.items()
}
DISTAL = np.array([-1.0, 0.0, 0.0])  # unit vectors of the hand in MANO's frame
DORSAL = np.array([0.0, 1.0, 0.0])
RADIAL = np.array([0.0, 0.0, 1.0])
# the wrist, placed so that the middle-finger MCP is at the origin
WRIST_M = -HAND_LENGTH_M * (
    _BASE_JOINT_HL["middle"][0] * DISTAL + _BASE_JOINT_HL["middle"][2] * RADIAL
)


def hand_point(distal: float, dorsal: float, radial: float) -> np.ndarray:
    """The point ``(3,)`` at these offsets (m) from the wrist along the hand's axes."""
    return WRIST_M + distal * DISTAL + dorsal * DORSAL + radial * RADIAL


def digit_direction(digit: str) -> np.ndarray:
    """Unit rest direction ``(3,)`` of a digit (the fingers fan out; the thumb is abducted)."""
    radial_deg, palmar_deg = _DIGIT_ANGLES_DEG[digit]
    a, b = np.deg2rad(radial_deg), np.deg2rad(palmar_deg)
    return np.cos(b) * (np.cos(a) * DISTAL + np.sin(a) * RADIAL) - np.sin(b) * DORSAL


@cache
def digit_chains() -> dict[str, np.ndarray]:
    """Per digit, its rest joints ``(4, 3)``: base (MCP; thumb CMC), two joints, the tip."""
    chains = {}
    for digit in MANO_FINGER_JOINTS:
        base = hand_point(*(HAND_LENGTH_M * c for c in _BASE_JOINT_HL[digit]))
        direction = digit_direction(digit)
        lengths = np.cumsum([0.0, *_NOMINAL_SEGMENT_M[digit]])
        chains[digit] = base + lengths[:, None] * direction
        chains[digit].setflags(write=False)
    return chains


def rest_skeleton() -> tuple[np.ndarray, np.ndarray]:
    """Rest joints ``(16, 3)`` in MANO order and fingertips ``(5, 3)`` (thumb..little), m."""
    joints = np.zeros((NUM_MANO_JOINTS, 3))
    joints[0] = WRIST_M
    chains = digit_chains()
    for digit, ids in MANO_FINGER_JOINTS.items():
        joints[list(ids)] = chains[digit][:3]
    tips = np.stack([chains[d][3] for d in TIP_ORDER])
    return joints, tips


def _bone_ranges() -> dict[str, tuple[float, float]]:
    ranges = {}
    chains = digit_chains()
    for digit in TIP_ORDER:
        base_len = float(np.linalg.norm(chains[digit][0] - WRIST_M))
        names = ("base", "1", "2", "3")
        for name, length in zip(names, (base_len, *_NOMINAL_SEGMENT_M[digit]), strict=True):
            ranges[f"{digit}_{name}"] = (0.85 * length, 1.15 * length)
    return ranges


#: Accepted rest bone lengths (m) by ``f"{digit}_{segment}"``, segment ``base`` (wrist to the
#: digit's first joint), ``1``, ``2``, ``3`` (to the tip): the nominal length +-15 %.
BONE_LENGTH_RANGES_M: dict[str, tuple[float, float]] = _bone_ranges()
