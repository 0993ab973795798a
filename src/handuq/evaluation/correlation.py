"""Metrics that see cross-joint correlation: linear maps of the joints (bones, grasp aperture,
finger centroids), their calibration and sharpness, the full-covariance NLL beside the
per-joint one, and the bone lengths of hands sampled from the prediction.

Convention:
    ``residual_m (N, 21, 3)`` is prediction minus ground truth in metres, in the camera frame or
    any frame that differs from it by one translation per hand (root-aligned, say);
    ``cov_m2 (N, 63, 63)`` the predicted joint-major covariance in m^2 (build a block-diagonal
    one with :func:`block_diagonal` when only per-joint blocks are predicted). Every metric is
    taken on root-relative joints: the residual ``A r`` (``r_j - r_0``) with covariance
    ``A C A^T`` (:func:`root_frame_cov`), so the result does not depend on which of those frames
    the residual came in. A map ``(Q, g, 63)`` holds ``Q`` quantities of dimension ``g``:
    quantity ``q`` of a joint vector ``x (63,)`` is ``M_q x (g,)``, its residual ``M_q A r`` and
    its covariance ``M_q A C A^T M_q^T``. NLLs are nats per hand with coordinates in
    millimetres (the density in m divided by ``1000^d``); everything runs in float64.
"""

from __future__ import annotations

import io
import os
import warnings
import zipfile
from itertools import combinations
from pathlib import Path

import numpy as np
from scipy import stats

from handuq.errors import InputError
from handuq.evaluation.bootstrap import bootstrap_intervals
from handuq.evaluation.calibration import (
    COVERAGE_LEVELS,
    LOG_2PI,
    calibration_error,
    gaussian_nll,
    joint_blocks,
    root_relative_covariance,
)
from handuq.evaluation.pose import M_TO_MM
from handuq.evaluation.uncertainty import CORRELATION_JOINTS
from handuq.fileio import SMALL_BYTES, open_bounded, open_npz, read_npy
from handuq.topology import BONES, FINGER_JOINTS, JOINT_DIM, NUM_JOINTS, OUT_DIM

__all__ = [
    "DERIVED_MAPS",
    "FINGERTIPS",
    "NUM_SAMPLES",
    "block_diagonal",
    "block_nll",
    "bone_lengths_m",
    "bone_map",
    "correlation_metrics",
    "derived_metrics",
    "finger_centroid_map",
    "fingertip_map",
    "full_nll",
    "load_map",
    "root_frame_cov",
    "sample_bone_lengths",
    "sample_joints_m",
]

FINGERTIPS: tuple[int, ...] = tuple(joints[-1] for joints in FINGER_JOINTS.values())
NUM_SAMPLES = 64  # joint vectors drawn per hand by sample_bone_lengths
_SAMPLE_CHUNK = 256  # hands per batch of samples (bounds the memory of the draws)
_BLOCK_CHUNK_VALUES = 2**22  # float64 values of M C per batch of hands (32 MiB)
_LOG_MM = float(np.log(M_TO_MM))
_MAP_SUFFIXES = (".npy", ".npz", ".txt", ".csv")
MAP_LIMIT = 1e6  # a map's weights, at most: M C M^T stays far from float64's overflow
MAP_BYTES = SMALL_BYTES  # 16 MiB: 30,000 rows as text, 33,000 as float64


def _point_map(weights: np.ndarray) -> np.ndarray:
    """``(Q, 3, 63)``: quantity ``q`` is ``sum_j weights[q, j] x_j``, coordinate by coordinate."""
    eye = np.eye(JOINT_DIM)
    return np.einsum("qj,cd->qcjd", weights, eye).reshape(len(weights), JOINT_DIM, OUT_DIM)


def _difference_map(pairs: list[tuple[int, int]]) -> np.ndarray:
    """``(len(pairs), 3, 63)``: ``x_b - x_a`` for each joint pair ``(a, b)``."""
    weights = np.zeros((len(pairs), NUM_JOINTS))
    for q, (a, b) in enumerate(pairs):
        weights[q, b], weights[q, a] = 1.0, -1.0
    return _point_map(weights)


def bone_map() -> np.ndarray:
    """The 20 bone vectors ``x_child - x_parent`` (``topology.BONES``), ``(20, 3, 63)``."""
    return _difference_map(list(BONES))


def fingertip_map() -> np.ndarray:
    """The 10 fingertip-to-fingertip vectors ``x_tj - x_ti`` over the pairs ``i < j`` of the tips
    (4, 8, 12, 16, 20), ``(10, 3, 63)``: the grasp aperture."""
    return _difference_map(list(combinations(FINGERTIPS, 2)))


def finger_centroid_map() -> np.ndarray:
    """The 5 finger centroids (mean of each finger's 4 joints, ``topology.FINGER_JOINTS``),
    ``(5, 3, 63)``."""
    weights = np.zeros((len(FINGER_JOINTS), NUM_JOINTS))
    for q, joints in enumerate(FINGER_JOINTS.values()):
        weights[q, list(joints)] = 1.0 / len(joints)
    return _point_map(weights)


def _read_only(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array


DERIVED_MAPS: dict[str, np.ndarray] = {
    "bones": _read_only(bone_map()),
    "fingertips": _read_only(fingertip_map()),
    "finger_centroids": _read_only(finger_centroid_map()),
}


def _rank_problem(map_: np.ndarray) -> str | None:
    """Why quantities of ``map_ (Q, g, 63)`` would have a singular covariance, or None.

    In the root frame the wrist's residual is zero, so quantity ``q``'s covariance is positive
    definite (for a positive definite ``C``) exactly when its rows restricted to joints 1-20
    are linearly independent.
    """
    group = map_.shape[1]
    ranks = np.linalg.matrix_rank(map_[..., JOINT_DIM:])
    bad = np.flatnonzero(ranks < group)
    if not len(bad):
        return None
    q = int(bad[0])
    return (
        f"quantity {q} (rows {q * group}-{q * group + group - 1}) has rank {ranks[q]} < {group} "
        "on the joints relative to the wrist: its covariance would be singular"
    )


def _read_map(path: Path) -> np.ndarray:
    """The numbers of the map file ``path``, a regular file of at most :data:`MAP_BYTES`."""
    suffix = path.suffix.lower()
    if suffix == ".npy":
        return read_npy(path, MAP_BYTES)
    if suffix == ".npz":
        with open_npz(path, MAP_BYTES) as archive:
            if "map" not in archive.files:
                raise InputError(path, f"expected an array named 'map', found {archive.files}")
            return archive["map"]
    with (
        open_bounded(path, MAP_BYTES) as raw,
        io.TextIOWrapper(raw, encoding="utf-8") as handle,
        warnings.catch_warnings(),
    ):  # comma- or whitespace-separated
        warnings.simplefilter("ignore")  # "input contained no data": refused by the caller
        return np.loadtxt((line.replace(",", " ") for line in handle), ndmin=2)


def load_map(path: str | os.PathLike[str], group: int = JOINT_DIM) -> np.ndarray:
    """A user's map of the joint vector from ``path``: ``(M / group, group, 63)`` float64.

    The file holds ``(M, 63)`` numbers, ``M`` a multiple of ``group`` (each ``group`` rows make
    one quantity, in metres like the joints): ``.npy`` (read without pickle), ``.npz`` with an
    array ``map``, or ``.txt`` / ``.csv`` text (comma- or whitespace-separated, ``#``
    comments). ``(Q, group, 63)`` arrays are read as they are. Raises
    :class:`~handuq.errors.InputError` naming the file, the problem and the row: a NaN or
    infinite weight, or one beyond :data:`MAP_LIMIT` (``1e300``: the covariances would overflow).
    """
    if group < 1:
        raise ValueError(f"group must be >= 1, got {group}")
    path = Path(path)
    if path.suffix.lower() not in _MAP_SUFFIXES:
        raise InputError(path, f"unknown map format; expected one of {', '.join(_MAP_SUFFIXES)}")
    try:
        values = _read_map(path)
    except FileNotFoundError:
        raise InputError(path, "file not found") from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as error:
        raise InputError(path, f"cannot read the map ({error})") from None
    if values.dtype.kind not in "biuf":
        raise InputError(path, f"expected a numeric array, got dtype {values.dtype}")
    if values.size == 0:
        raise InputError(path, "no rows (an empty map)")
    if values.ndim == 3 and values.shape[1] == group:
        values = values.reshape(-1, values.shape[2])
    if values.ndim != 2 or values.shape[1] != OUT_DIM or len(values) == 0:
        raise InputError(path, f"expected a map of shape (M, {OUT_DIM}), got {values.shape}")
    bad = ~np.isfinite(values).all(axis=1)
    if bad.any():
        raise InputError(path, f"row {int(np.argmax(bad))}: NaN or infinite value")
    large = np.abs(values).max(axis=1) > MAP_LIMIT
    if large.any():
        row = int(np.argmax(large))
        value = values[row, np.argmax(np.abs(values[row]))]
        raise InputError(path, f"row {row}: {value:.3g} is beyond +-{MAP_LIMIT:g}")
    if len(values) % group:
        raise InputError(path, f"{len(values)} rows are not a multiple of the group size {group}")
    map_ = values.astype(np.float64).reshape(-1, group, OUT_DIM)
    problem = _rank_problem(map_)
    if problem:
        raise InputError(path, problem)
    return map_


def block_diagonal(joint_cov_m2: np.ndarray) -> np.ndarray:
    """The joint-major ``(N, 63, 63)`` covariance with the blocks ``joint_cov_m2 (N, 21, 3, 3)``
    on its diagonal and zero cross-joint covariance."""
    blocks = np.asarray(joint_cov_m2, dtype=np.float64)
    out = np.zeros((len(blocks), NUM_JOINTS, JOINT_DIM, NUM_JOINTS, JOINT_DIM))
    j = np.arange(NUM_JOINTS)
    out[:, j, :, j, :] = blocks.transpose(1, 0, 2, 3)
    return out.reshape(len(blocks), OUT_DIM, OUT_DIM)


def root_frame_cov(cov_m2: np.ndarray) -> np.ndarray:
    """``A C A^T (N, 63, 63)``: the covariance of ``r_j - r_0``; entry by entry
    ``(C_ab - C_xb) - (C_ay - C_xy)`` with ``x``, ``y`` the wrist coordinates of ``a``'s and
    ``b``'s axes, so the wrist's rows and columns are exactly zero."""
    rel = root_relative_covariance(cov_m2)
    rel[:, :JOINT_DIM, :JOINT_DIM] = 0.0  # the wrist's own block too
    return rel


def _root_residual(residual_m: np.ndarray) -> np.ndarray:
    r = np.asarray(residual_m, dtype=np.float64)
    return r - r[:, :1]


def _root_nll(
    residual_m: np.ndarray, cov_m2: np.ndarray, joints: tuple[int, ...], blocks: bool
) -> np.ndarray:
    if not joints or 0 in joints:
        raise ValueError(f"joints must be a non-empty subset of 1-20, got {joints}")
    r, c = _root_residual(residual_m), root_frame_cov(cov_m2)
    if blocks:
        nll = gaussian_nll(r, joint_cov=joint_blocks(c), joints=joints)
    else:
        nll = gaussian_nll(r, cov=c, joints=joints)
    return nll + JOINT_DIM * len(joints) * _LOG_MM


def full_nll(
    residual_m: np.ndarray, cov_m2: np.ndarray, joints: tuple[int, ...] = CORRELATION_JOINTS
) -> np.ndarray:
    """NLL per hand ``(N,)``, nats, mm, of the root-relative ``joints`` (default 1-20) under
    their full joint covariance (the ``60 x 60`` sub-block of ``A C A^T``)."""
    return _root_nll(residual_m, cov_m2, joints, blocks=False)


def block_nll(
    residual_m: np.ndarray, cov_m2: np.ndarray, joints: tuple[int, ...] = CORRELATION_JOINTS
) -> np.ndarray:
    """As :func:`full_nll` with the cross-joint covariances dropped: the sum over ``joints`` of
    each joint's 3-D NLL under its ``3 x 3`` block of ``A C A^T``."""
    return _root_nll(residual_m, cov_m2, joints, blocks=True)


def _whiten(values: np.ndarray, cov: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray]:
    """``(v^T S^-1 v, log det S)`` of ``values (..., d)`` under ``cov (..., d, d)`` (Cholesky)."""
    try:
        chol = np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        where = np.unravel_index(np.argmin(np.linalg.eigvalsh(cov)[..., 0]), cov.shape[:-2])
        raise ValueError(
            f"{what}: covariance of hand {where[0]} is not positive definite"
        ) from None
    z = np.linalg.solve(chol, values[..., None])[..., 0]
    logdet = 2.0 * np.log(np.diagonal(chol, axis1=-2, axis2=-1)).sum(axis=-1)
    return (z * z).sum(axis=-1), logdet


def _map_summary(
    residual_m: np.ndarray,
    rel_cov: np.ndarray,
    name: str,
    map_: np.ndarray,
    levels: tuple[float, ...],
    counts: np.ndarray | None,
    reference: dict[str, float] | None,
) -> dict[str, object]:
    """One map's entry of :func:`derived_metrics` (``rel_cov`` is ``A C A^T``)."""
    map_ = np.asarray(map_, dtype=np.float64)
    if map_.ndim != 3 or map_.shape[2] != OUT_DIM or not len(map_):
        raise ValueError(f"map {name!r}: expected shape (Q, g, {OUT_DIM}), got {map_.shape}")
    problem = _rank_problem(map_)
    if problem:
        raise ValueError(f"map {name!r}: {problem}")
    n = len(residual_m)
    q, g, _ = map_.shape
    flat = map_.reshape(q * g, OUT_DIM)
    values = _root_residual(residual_m).reshape(n, OUT_DIM) @ flat.T  # (N, Q g)
    rank = int(np.linalg.matrix_rank(flat[:, JOINT_DIM:]))
    if q * g <= OUT_DIM:  # the whole (N, Q g, Q g) covariance is small, and read by the NLL
        cov = flat @ rel_cov @ flat.T
        split = cov.reshape(n, q, g, q, g)
        blocks = split[:, np.arange(q), :, np.arange(q), :].transpose(1, 0, 2, 3)
    else:  # rank <= 60 < Q g: no NLL, so only the diagonal blocks are formed
        blocks = _diagonal_blocks(map_, rel_cov)
    m2, logdet = _whiten(values.reshape(n, q, g), blocks, f"map {name!r}")
    half_logdet_mm = 0.5 * logdet + g * _LOG_MM  # log sqrt det, in mm^g
    covered = {level: m2 <= stats.chi2.ppf(level, g) for level in levels}
    observed = {level: float(hits.mean()) for level, hits in covered.items()}
    nll = None
    if rank == q * g:
        joint_m2, joint_logdet = _whiten(values, cov, f"map {name!r} (all quantities)")
        nll = 0.5 * (joint_m2 + joint_logdet + q * g * LOG_2PI) + q * g * _LOG_MM
    sqrt_det = float(np.exp(half_logdet_mm).mean())
    out: dict[str, object] = {
        "num_quantities": q,
        "group": g,
        "rank": rank,
        "nll": None if nll is None else float(nll.mean()),
        "coverage": {f"{level:g}": value for level, value in observed.items()},
        "calibration_error": calibration_error(observed),
        "mean_mahalanobis_sq": float(m2.mean()),
        "sharpness_sqrt_det": sqrt_det,
        "sharpness_sqrt_det_geometric": float(np.exp(half_logdet_mm.mean())),
    }
    if reference is not None and name in reference:
        out["sharpness_ratio"] = sqrt_det / reference[name]
    if counts is not None:
        ci = bootstrap_intervals(counts, nll=nll, covered=covered)
        ci["coverage"] = {f"{level:g}": value for level, value in ci["coverage"].items()}
        out["ci"] = ci
    return out


def _diagonal_blocks(map_: np.ndarray, rel_cov: np.ndarray) -> np.ndarray:
    """``M_q C M_q^T (N, Q, g, g)`` of ``map_ (Q, g, 63)`` and ``rel_cov (N, 63, 63)``, a chunk
    of hands at a time: the memory grows with the blocks, not with ``(Q g)^2``."""
    q, g, _ = map_.shape
    flat = map_.reshape(q * g, OUT_DIM)
    blocks = np.empty((len(rel_cov), q, g, g))
    step = max(1, _BLOCK_CHUNK_VALUES // (q * g * OUT_DIM))
    for start in range(0, len(rel_cov), step):
        half = (flat @ rel_cov[start : start + step]).reshape(-1, q, g, OUT_DIM)  # M_q C
        blocks[start : start + step] = np.einsum("nqgk,qhk->nqgh", half, map_)
    return blocks


def derived_metrics(
    residual_m: np.ndarray,
    cov_m2: np.ndarray,
    maps: dict[str, np.ndarray],
    levels: tuple[float, ...] = COVERAGE_LEVELS,
    reference: dict[str, float] | None = None,
    counts: np.ndarray | None = None,
) -> dict[str, dict[str, object]]:
    """Calibration and sharpness of each map's quantities, ``{map name: metrics}``.

    For a map of ``Q`` quantities of dimension ``g`` (residual ``v_q = M_q A r``, covariance
    ``S_q = M_q A C A^T M_q^T``): ``coverage`` (level -> fraction of (hand, quantity) pairs
    with ``v_q^T S_q^-1 v_q <= chi2(g).ppf(level)``), ``calibration_error`` (mean over the
    levels of ``|observed - nominal|``), ``mean_mahalanobis_sq`` (``g`` when calibrated),
    ``nll`` (nats per hand, mm, under the joint ``(g Q x g Q)`` covariance of all quantities;
    ``None`` when they are linearly dependent, ``rank`` < ``g Q``, as the 10 fingertip pairs
    of 5 tips are), ``sharpness_sqrt_det`` (mean over hands and quantities of
    ``sqrt det S_q`` in ``mm^g``), ``sharpness_sqrt_det_geometric`` (``exp`` of the mean
    ``log sqrt det S_q``), ``sharpness_ratio`` (``sharpness_sqrt_det / reference[name]``, where
    ``reference`` maps names to another method's ``sharpness_sqrt_det``) and, given bootstrap
    ``counts (B, N)``, ``ci`` with 95 % intervals of ``nll``, ``coverage`` and
    ``calibration_error`` (hands resampled with their quantities).
    """
    rel_cov = root_frame_cov(cov_m2)
    return {
        name: _map_summary(residual_m, rel_cov, name, map_, levels, counts, reference)
        for name, map_ in maps.items()
    }


def bone_lengths_m(joints_m: np.ndarray) -> np.ndarray:
    """Lengths ``(..., 20)`` of the bones of ``joints_m (..., 21, 3)`` (``topology.BONES``)."""
    parent, child = np.asarray(BONES).T
    return np.linalg.norm(joints_m[..., child, :] - joints_m[..., parent, :], axis=-1)


def sample_joints_m(
    mean_m: np.ndarray, cov_m2: np.ndarray, num_samples: int, rng: np.random.Generator
) -> np.ndarray:
    """``num_samples`` draws ``(N, S, 21, 3)`` from ``N(mean_m (N, 21, 3), cov_m2 (N, 63, 63))``
    through the symmetric square root ``V diag(sqrt(max(w, 0))) V^T`` of ``C = V diag(w) V^T``
    (``eigh``), so singular and slightly indefinite covariances work."""
    w, v = np.linalg.eigh(np.asarray(cov_m2, dtype=np.float64))
    root = (v * np.sqrt(np.clip(w, 0.0, None))[:, None, :]) @ np.swapaxes(v, -1, -2)
    n = len(mean_m)
    z = rng.standard_normal((n, num_samples, OUT_DIM))
    draws = np.asarray(mean_m, dtype=np.float64).reshape(n, 1, OUT_DIM) + z @ root
    return draws.reshape(n, num_samples, NUM_JOINTS, JOINT_DIM)


def sample_bone_lengths(
    mean_m: np.ndarray,
    cov_m2: np.ndarray,
    gt_joints_m: np.ndarray,
    num_samples: int = NUM_SAMPLES,
    seed: int = 0,
) -> dict[str, object]:
    """Whether hands drawn from the prediction are hands: the spread of their bone lengths.

    Draws ``num_samples`` joint vectors per hand (:func:`sample_joints_m`,
    ``numpy.random.default_rng(seed)``, hands in chunks of 256) and returns, in mm:
    ``sample_bone_length_std_mm`` (mean over hands and bones of the std over the samples),
    ``gt_bone_length_std_mm`` (mean over bones of the ground truth's std across hands),
    ``pred_bone_length_error_mm`` (mean of ``|length(mean) - length(gt)|``), ``joint_std_mm``
    (mean over hands and joints 1-20 of ``sqrt(trace(A C A^T)_jj / 3)``) and
    ``bone_length_std_over_joint_std``. Stds are population stds (``ddof=0``). Independent
    per-joint noise gives a bone-length std near ``sqrt(2)`` times the joint std; children
    that move with their parent give a small one.
    """
    rng = np.random.default_rng(seed)
    spread = []
    for start in range(0, len(mean_m), _SAMPLE_CHUNK):
        part = slice(start, start + _SAMPLE_CHUNK)
        draws = sample_joints_m(mean_m[part], cov_m2[part], num_samples, rng)
        spread.append(bone_lengths_m(draws).std(axis=1))
    gt_lengths = bone_lengths_m(np.asarray(gt_joints_m, dtype=np.float64))
    pred_lengths = bone_lengths_m(np.asarray(mean_m, dtype=np.float64))
    blocks = joint_blocks(root_frame_cov(cov_m2))[:, list(CORRELATION_JOINTS)]
    joint_std = np.sqrt(np.trace(blocks, axis1=-2, axis2=-1) / JOINT_DIM).mean() * M_TO_MM
    sample_std = float(np.concatenate(spread).mean() * M_TO_MM)
    with np.errstate(invalid="ignore", divide="ignore"):  # NaN for a zero joint spread
        ratio = float(np.float64(sample_std) / joint_std)
    return {
        "num_samples": num_samples,
        "seed": seed,
        "sample_bone_length_std_mm": sample_std,
        "gt_bone_length_std_mm": float(gt_lengths.std(axis=0).mean() * M_TO_MM),
        "pred_bone_length_error_mm": float(np.abs(pred_lengths - gt_lengths).mean() * M_TO_MM),
        "joint_std_mm": float(joint_std),
        "bone_length_std_over_joint_std": ratio,
    }


def correlation_metrics(
    gt_joints_m: np.ndarray,
    pred_joints_m: np.ndarray,
    cov_m2: np.ndarray,
    *,
    cross_covariance: bool = True,
    maps: dict[str, np.ndarray] | None = None,
    levels: tuple[float, ...] = COVERAGE_LEVELS,
    counts: np.ndarray | None = None,
    seed: int = 0,
) -> dict[str, object]:
    """The ``correlation`` block of ``metrics.json`` for joints ``(N, 21, 3)`` in metres.

    ``cov_m2 (N, 63, 63)``: the predicted covariance, or with ``cross_covariance=False`` the
    block-diagonal one of predicted per-joint blocks (then ``cross_covariance`` reads
    ``"assumed zero"`` and ``nll_full`` is left out). Holds ``nll_full`` and ``nll_blocks``
    (means of :func:`full_nll`, :func:`block_nll`), ``derived`` (:func:`derived_metrics` of
    :data:`DERIVED_MAPS` and the user's ``maps``), ``samples`` (:func:`sample_bone_lengths`
    with ``seed``) and, given bootstrap ``counts (B, N)``, ``ci`` of the two NLLs.
    """
    maps = maps or {}
    taken = sorted(set(maps) & set(DERIVED_MAPS))
    if taken:
        raise ValueError(f"map names {taken} are taken by the built-in maps {list(DERIVED_MAPS)}")
    residual = np.asarray(pred_joints_m, dtype=np.float64) - gt_joints_m
    nll = {"nll_full": full_nll(residual, cov_m2)} if cross_covariance else {}
    nll["nll_blocks"] = block_nll(residual, cov_m2)
    block: dict[str, object] = {
        "cross_covariance": "predicted" if cross_covariance else "assumed zero",
        **{key: float(value.mean()) for key, value in nll.items()},
        "derived": derived_metrics(
            residual, cov_m2, {**DERIVED_MAPS, **maps}, levels, counts=counts
        ),
        "samples": sample_bone_lengths(pred_joints_m, cov_m2, gt_joints_m, seed=seed),
    }
    if counts is not None:
        block["ci"] = {key: bootstrap_intervals(counts, nll=v)["nll"] for key, v in nll.items()}
    return block
