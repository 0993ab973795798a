"""Alignments before an error is measured: root, Procrustes (FreiHAND), scale-translation (HO3D).

Convention:
    Point sets are ``(..., P, 3)`` arrays in any one length unit; every function is batched over
    the leading axes and computes in float64. ``pred`` is always moved onto ``gt``; both
    come in the order ``(gt, pred)``.
"""

from __future__ import annotations

import numba
import numpy as np

from handuq.compiled import kernel
from handuq.topology import FINGER_JOINTS, ROOT_JOINT

__all__ = ["ALIGNMENTS", "align", "procrustes_align", "root_align", "scale_translation_align"]

ALIGNMENTS = ("root", "none", "procrustes")
MIDDLE_MCP = FINGER_JOINTS["middle"][0]  # the joint HO3D scales by (its index 4 in HO3D's order)
_NORM_EPS = 1e-8  # added to each Frobenius norm, as the FreiHAND evaluation does


def root_align(points: np.ndarray, root: int = ROOT_JOINT) -> np.ndarray:
    """``points (..., P, 3)`` translated so that point ``root`` is at the origin."""
    points = np.asarray(points, dtype=np.float64)
    return points - points[..., root : root + 1, :]


def procrustes_align(gt: np.ndarray, pred: np.ndarray, fix_reflection: bool = False) -> np.ndarray:
    """Similarity-align ``pred (..., P, 3)`` onto ``gt (..., P, 3)``, the FreiHAND way.

    Both sets are centred and divided by their Frobenius norm (+1e-8), giving ``p`` and ``g``;
    with ``g^T p = U S V^T``, ``R = U V^T`` and ``s = sum(S)`` (what
    ``scipy.linalg.orthogonal_procrustes(g, p)`` returns), the result is
    ``(p @ R^T) * s * |gt - mean_gt| + mean_gt``. The official protocol lets ``det(R) = -1``
    (a reflection) win; ``fix_reflection=True`` forces a rotation instead, as HaMeR's training
    metric does: ``R = U diag(1, 1, d) V^T`` and ``s = S_1 + S_2 + d S_3`` with
    ``d = sign(det(U V^T))``.
    """
    pred, gt = np.broadcast_arrays(np.asarray(pred, np.float64), np.asarray(gt, np.float64))
    if pred.ndim < 2 or pred.shape[-1] != 3:
        raise ValueError(f"pred and gt must be (..., P, 3), got {pred.shape}")
    flat_pred = np.ascontiguousarray(pred.reshape(-1, *pred.shape[-2:]))
    flat_gt = np.ascontiguousarray(gt.reshape(-1, *gt.shape[-2:]))
    mean_gt, mean_pred, norm_gt, norm_pred, cross = _centred_moments(flat_pred, flat_gt)
    norm_gt, norm_pred = norm_gt + _NORM_EPS, norm_pred + _NORM_EPS
    # SVD of g^T p for the normalised sets, formed without normalising the (large) sets
    u, singular, vt = np.linalg.svd(cross / (norm_gt * norm_pred)[:, None, None])  # (B, 3, 3)
    if fix_reflection:
        d = np.sign(np.linalg.det(u @ vt))
        d = np.where(d == 0, 1.0, d)
        u = u.copy()
        u[..., :, 2] *= d[..., None]
        singular = singular.copy()
        singular[..., 2] *= d
    factor = singular.sum(axis=-1) * norm_gt / norm_pred
    transform = np.ascontiguousarray((u @ vt) * factor[:, None, None])
    return _similarity(flat_pred, mean_pred, transform, mean_gt).reshape(pred.shape)


@kernel(parallel=True)
def _centred_moments(pred, gt):
    """For ``(B, P, 3)`` sets: the means ``(B, 3)`` of ``gt`` and ``pred``, the Frobenius norms
    ``(B,)`` of the centred sets ``g`` and ``p``, and ``g^T p (B, 3, 3)``. Scalar loops only
    (array expressions inside ``prange`` multiply the compile time)."""
    b, n, _ = pred.shape
    mean_gt, mean_pred = np.zeros((b, 3)), np.zeros((b, 3))
    norm_gt, norm_pred = np.empty(b), np.empty(b)
    cross = np.empty((b, 3, 3))
    for s in numba.prange(b):
        g, p, mg, mp = gt[s], pred[s], mean_gt[s], mean_pred[s]
        for i in range(n):
            for a in range(3):
                mg[a] += g[i, a]
                mp[a] += p[i, a]
        for a in range(3):
            mg[a] /= n
            mp[a] /= n
        c = np.zeros((3, 3))
        sg = sp = 0.0
        for i in range(n):
            x, y, z = g[i, 0] - mg[0], g[i, 1] - mg[1], g[i, 2] - mg[2]
            u, v, w = p[i, 0] - mp[0], p[i, 1] - mp[1], p[i, 2] - mp[2]
            sg += x * x + y * y + z * z
            sp += u * u + v * v + w * w
            c[0, 0] += x * u
            c[0, 1] += x * v
            c[0, 2] += x * w
            c[1, 0] += y * u
            c[1, 1] += y * v
            c[1, 2] += y * w
            c[2, 0] += z * u
            c[2, 1] += z * v
            c[2, 2] += z * w
        for r in range(3):
            for q in range(3):
                cross[s, r, q] = c[r, q]
        norm_gt[s], norm_pred[s] = np.sqrt(sg), np.sqrt(sp)
    return mean_gt, mean_pred, norm_gt, norm_pred, cross


@kernel(parallel=True)
def _similarity(pred, mean_pred, transform, mean_gt):
    """``(pred - mean_pred) @ transform^T + mean_gt`` per set of ``pred (B, P, 3)``."""
    out = np.empty_like(pred)
    for s in numba.prange(pred.shape[0]):
        m, shift, target = transform[s], mean_pred[s], mean_gt[s]
        for i in range(pred.shape[1]):
            x, y, z = pred[s, i, 0] - shift[0], pred[s, i, 1] - shift[1], pred[s, i, 2] - shift[2]
            for r in range(3):
                out[s, i, r] = m[r, 0] * x + m[r, 1] * y + m[r, 2] * z + target[r]
    return out


def scale_translation_align(
    gt_joints: np.ndarray,
    pred_joints: np.ndarray,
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


def align(gt: np.ndarray, pred: np.ndarray, alignment: str) -> tuple[np.ndarray, np.ndarray]:
    """``(gt, pred)`` in the frame named by ``alignment`` (one of :data:`ALIGNMENTS`).

    ``root``: both translated so that joint 0 is at the origin; ``none``: unchanged;
    ``procrustes``: ``pred`` similarity-aligned onto ``gt`` (official, reflections allowed).
    """
    if alignment == "root":
        return root_align(gt), root_align(pred)
    if alignment == "none":
        return np.asarray(gt, dtype=np.float64), np.asarray(pred, dtype=np.float64)
    if alignment == "procrustes":
        return np.asarray(gt, dtype=np.float64), procrustes_align(gt, pred)
    raise ValueError(f"alignment must be one of {ALIGNMENTS}, got {alignment!r}")
