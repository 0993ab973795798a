"""Alignments before an error is measured: root, Procrustes (FreiHAND), scale-translation (HO3D).

Convention:
    Point sets are ``(..., P, 3)`` arrays in any one length unit; every function is batched over
    the leading axes and computes in float64. ``pred`` is always moved onto ``gt``.
"""

from __future__ import annotations

import numpy as np

from handuq.topology import FINGER_JOINTS, ROOT_JOINT

__all__ = ["ALIGNMENTS", "align", "procrustes_align", "root_align", "scale_translation_align"]

ALIGNMENTS = ("root", "none", "procrustes")
MIDDLE_MCP = FINGER_JOINTS["middle"][0]  # the joint HO3D scales by (its index 4 in HO3D's order)
_NORM_EPS = 1e-8  # added to each Frobenius norm, as the FreiHAND evaluation does


def root_align(points: np.ndarray, root: int = ROOT_JOINT) -> np.ndarray:
    """``points (..., P, 3)`` translated so that point ``root`` is at the origin."""
    points = np.asarray(points, dtype=np.float64)
    return points - points[..., root : root + 1, :]


def procrustes_align(pred: np.ndarray, gt: np.ndarray, fix_reflection: bool = False) -> np.ndarray:
    """Similarity-align ``pred (..., P, 3)`` onto ``gt (..., P, 3)``, the FreiHAND way.

    Both sets are centred and divided by their Frobenius norm (+1e-8), giving ``p`` and ``g``;
    with ``g^T p = U S V^T``, ``R = U V^T`` and ``s = sum(S)`` (what
    ``scipy.linalg.orthogonal_procrustes(g, p)`` returns), the result is
    ``(p @ R^T) * s * |gt - mean_gt| + mean_gt``. The official protocol lets ``det(R) = -1``
    (a reflection) win; ``fix_reflection=True`` forces a rotation instead, as HaMeR's training
    metric does: ``R = U diag(1, 1, d) V^T`` and ``s = S_1 + S_2 + d S_3`` with
    ``d = sign(det(U V^T))``.
    """
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    mean_gt = gt.mean(axis=-2, keepdims=True)
    mean_pred = pred.mean(axis=-2, keepdims=True)
    g = gt - mean_gt
    p = pred - mean_pred
    norm_gt = np.sqrt(np.einsum("...ij,...ij->...", g, g))[..., None, None] + _NORM_EPS
    norm_pred = np.sqrt(np.einsum("...ij,...ij->...", p, p))[..., None, None] + _NORM_EPS
    # SVD of g^T p for the normalised sets, formed without normalising the (large) sets
    cross = (np.swapaxes(g, -1, -2) @ p) / (norm_gt * norm_pred)
    u, singular, vt = np.linalg.svd(cross)  # (..., 3, 3)
    if fix_reflection:
        d = np.sign(np.linalg.det(u @ vt))
        d = np.where(d == 0, 1.0, d)
        u = u.copy()
        u[..., :, 2] *= d[..., None]
        singular = singular.copy()
        singular[..., 2] *= d
    rotation = u @ vt
    factor = singular.sum(axis=-1)[..., None, None] * norm_gt / norm_pred
    return _rotate(p, rotation * factor) + mean_gt


def _rotate(points: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """``points (..., P, 3) @ rotation (..., 3, 3)^T``, computed as ``(rotation @ points^T)^T``:
    numpy's batched ``matmul`` is much faster with the long axis last."""
    return np.swapaxes(rotation @ np.swapaxes(points, -1, -2), -1, -2)


def scale_translation_align(
    pred_joints: np.ndarray,
    gt_joints: np.ndarray,
    root: int = ROOT_JOINT,
    scale_joint: int = MIDDLE_MCP,
) -> np.ndarray:
    """HO3D's scale-translation alignment of ``pred_joints (..., 21, 3)`` onto ``gt_joints``.

    The prediction is divided by its wrist-to-middle-MCP length (when that is positive),
    multiplied by the ground truth's, and translated so that the wrists coincide. Indices are
    in handuq's OpenPose order (middle MCP = 9, HO3D's own index 4).
    """
    pred = np.asarray(pred_joints, dtype=np.float64)
    gt = np.asarray(gt_joints, dtype=np.float64)
    pred_bone = np.linalg.norm(pred[..., scale_joint, :] - pred[..., root, :], axis=-1)
    gt_bone = np.linalg.norm(gt[..., scale_joint, :] - gt[..., root, :], axis=-1)
    divisor = np.where(pred_bone > 0, pred_bone, 1.0)[..., None, None]
    scaled = pred / divisor * gt_bone[..., None, None]
    return scaled - scaled[..., root : root + 1, :] + gt[..., root : root + 1, :]


def align(pred: np.ndarray, gt: np.ndarray, alignment: str) -> tuple[np.ndarray, np.ndarray]:
    """``(pred, gt)`` in the frame named by ``alignment`` (one of :data:`ALIGNMENTS`).

    ``root``: both translated so that joint 0 is at the origin; ``none``: unchanged;
    ``procrustes``: ``pred`` similarity-aligned onto ``gt`` (official, reflections allowed).
    """
    if alignment == "root":
        return root_align(pred), root_align(gt)
    if alignment == "none":
        return np.asarray(pred, dtype=np.float64), np.asarray(gt, dtype=np.float64)
    if alignment == "procrustes":
        return procrustes_align(pred, gt), np.asarray(gt, dtype=np.float64)
    raise ValueError(f"alignment must be one of {ALIGNMENTS}, got {alignment!r}")
