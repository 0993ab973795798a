"""The procedural hand's pose subspace: a synergy model of correlated finger motion.

Convention:
    45-d axis-angle of the 15 articulated joints in MANO order, parent frames, radians.
    Per joint, ``flexion_axes`` gives the flexion axis (curls the digit towards the palm;
    +z for the four fingers), the abduction axis (towards the thumb within the palm plane)
    and the twist axis (the bone).

The model is a covariance (``synergy_covariance``) of a whole-hand grasp (all fingers flex
together, DIP = 2/3 PIP: Rijpkema & Girard 1991), a radial-to-ulnar flexion gradient,
proximal versus distal flexion (hook versus flat grip), thumb opposition with a pinch of
index and middle, coordinated spread, each finger alone, the thumb tip, and a small
independent floor; each synergy's std is in radians of a joint with gain 1. Its eigenvectors,
sorted by variance, are the orthonormal rows of ``hands_components`` (like MANO's PCA
basis); ``pose_component_std`` are their standard deviations. ``hands_mean`` is a relaxed,
mildly flexed hand.
"""

from __future__ import annotations

from functools import cache

import numpy as np

from handuq.hand.skeleton import DORSAL, RADIAL, digit_direction
from handuq.topology import MANO_FINGER_JOINTS, NUM_MANO_JOINTS

__all__ = ["flexion_axes", "hands_mean", "pose_basis", "pose_component_std", "synergy_covariance"]


def flexion_axes() -> np.ndarray:
    """(15, 3, 3) per articulated joint (MANO order): rows flexion, abduction, twist axes.

    Flexion curls the digit towards the palm (fingers: +z); abduction turns it within the
    palm plane towards the thumb (fingers: +y); twist is about the bone.
    """
    axes = np.zeros((NUM_MANO_JOINTS - 1, 3, 3))
    for digit, ids in MANO_FINGER_JOINTS.items():
        bone = digit_direction(digit)
        if digit == "thumb":
            motion = -0.5 * DORSAL - 0.85 * RADIAL  # thumb pad towards the palm's centre
        else:
            motion = -DORSAL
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


# A small independent floor on every value, graded from 0.035 to 0.025 rad so that no two
# eigenvalues coincide and the basis is unique (an exactly isotropic floor would leave the
# eigenvectors of its 34-dimensional eigenspace to the LAPACK build).
_FLOOR_STD = np.linspace(0.035, 0.025, 3 * (NUM_MANO_JOINTS - 1))


def synergy_covariance() -> np.ndarray:
    """(45, 45) covariance (rad^2) of the 45 axis-angle values under the synergy model."""
    cov = np.diag(_FLOOR_STD**2)
    for std, direction in _synergies():
        cov += std**2 * np.outer(direction, direction)
    return cov


@cache
def pose_basis() -> tuple[np.ndarray, np.ndarray]:
    values, vectors = np.linalg.eigh(synergy_covariance())
    order = np.argsort(values)[::-1]
    values, vectors = values[order], vectors[:, order]
    signs = np.sign(vectors[np.argmax(np.abs(vectors), axis=0), np.arange(vectors.shape[1])])
    return vectors.T * signs[:, None], np.sqrt(values)


def pose_component_std() -> np.ndarray:
    """(45,) standard deviation (rad) of each row of ``hands_components`` under the model."""
    return pose_basis()[1].copy()


def hands_mean() -> np.ndarray:
    relaxed = _finger_flexion(
        {"index": 0.18, "middle": 0.22, "ring": 0.26, "little": 0.3}, profile=(1.0, 1.3, 0.9)
    )
    t1, t2, t3 = MANO_FINGER_JOINTS["thumb"]
    return relaxed + _pose_vector({t1: (0.1, 0.1, 0.0), t2: (0.1, 0.0, 0.0), t3: (0.15, 0.0, 0.0)})
