"""Reading evaluation inputs: ground truth, ``pred.json`` and predicted uncertainty, validated.

Convention:
    Everything returned is in handuq's convention: OpenPose joint order, OpenCV camera frame,
    metres (covariances in m^2), float64. For ``dataset="ho3d"`` every input file (ground truth,
    predictions, uncertainty, ``.npz`` covariances included) is read in HO3D's convention
    (its joint order, OpenGL frame) and converted. Bad input raises
    :class:`handuq.errors.InputError` naming the file, the sample and the problem.

Formats:
    ground truth ``DIR/evaluation_xyz.json`` (list of 21 x 3) and ``DIR/evaluation_verts.json``
    (list of 778 x 3); predictions ``pred.json`` = ``[xyz_list, verts_list]``; uncertainty as the
    paper release's JSON (``[[u_0, u_1, ...]]``, a list holding one list with 21 numbers per
    sample) or ``.npz`` with ``cov (N, 63, 63)``, a lower Cholesky factor of it
    ``cov_tril`` (``C = L L^T``) or of the precision ``precision_tril`` (``C^-1 = L L^T``),
    or ``joint_cov (N, 21, 3, 3)`` (or one of the three and ``joint_cov``, its 3x3 joint
    blocks: they must agree, :func:`_check_agreement`), and ``pred_sha256``: the SHA-256 (hex)
    of the bytes of the ``pred.json`` the covariances belong to (``handuq infer`` writes it; a
    different prediction file is refused, and so is an archive without the entry unless
    ``unpaired`` is given). A head with a vertex Gaussian adds its wrist-relative blocks
    ``vertex_cov (N, 778, 3, 3)``, and with the full covariance its factor ``vertex_factor
    (N, 2334, R)`` and isotropic noise ``vertex_noise (N,)`` (``Sigma = F F^T + s^2 I``; the
    blocks must agree with them).

Checked at read time, naming the file and the sample: JSON numbers only where numbers belong
(``true``, strings and ``null`` are refused, not read as 1, a number or NaN), finite values,
coordinates within :data:`COORDINATE_LIMIT_M` of the camera (a larger one is a unit mistake or
garbage, and would overflow the squared errors), at least one sample, uncertainties and
variances > 0 and at most :data:`VARIANCE_LIMIT_M2`.
"""

from __future__ import annotations

import array
import json
import os
import sys
import zipfile
from dataclasses import dataclass
from itertools import chain
from pathlib import Path

import numpy as np
from scipy.linalg import solve_triangular

from handuq import signals
from handuq.errors import InputError
from handuq.evaluation.calibration import joint_blocks
from handuq.fileio import DATA_BYTES, open_npz, read_json, sha256_file
from handuq.geometry import (
    OPENGL_TO_OPENCV,
    flip_covariance,
    flip_factor,
    ho3d_to_handuq_covariance,
    ho3d_to_handuq_points,
)
from handuq.topology import HO3D_TO_OPENPOSE, JOINT_DIM, NUM_JOINTS, NUM_VERTICES, OUT_DIM

__all__ = [
    "COORDINATE_LIMIT_M",
    "DATASETS",
    "FULL_KEYS",
    "GT_JOINTS_FILE",
    "GT_VERTICES_FILE",
    "PRED_SHA256_KEY",
    "PredictedUncertainty",
    "VERTEX_KEYS",
    "VertexUncertainty",
    "load_ground_truth",
    "load_inputs",
    "load_predictions",
    "load_uncertainty",
]

DATASETS = ("freihand", "ho3d")
GT_JOINTS_FILE = "evaluation_xyz.json"
GT_VERTICES_FILE = "evaluation_verts.json"
_SYMMETRY_RTOL = 1e-6
# joint_cov and a full covariance in one file: float32 rounding apart at most (of the largest entry)
_AGREEMENT_RTOL = 1e-5
# the .npz entries of a full distribution, (N, 63, 63) each, at most one in a file: the
# covariance, its lower Cholesky factor, the lower Cholesky factor of the precision
FULL_KEYS = ("cov", "cov_tril", "precision_tril")
# the .npz entries of a vertex Gaussian (wrist-relative): its blocks (N, 778, 3, 3), and
# optionally its factor (N, 2334, R) with its isotropic noise (N,), Sigma = F F^T + s^2 I
VERTEX_KEYS = ("vertex_cov", "vertex_factor", "vertex_noise")
# each entry's shape after N (None: any size)
_ENTRY_SHAPES: dict[str, tuple[int | None, ...]] = {
    **{key: (OUT_DIM, OUT_DIM) for key in FULL_KEYS},
    "joint_cov": (NUM_JOINTS, JOINT_DIM, JOINT_DIM),
    "vertex_cov": (NUM_VERTICES, JOINT_DIM, JOINT_DIM),
    "vertex_factor": (JOINT_DIM * NUM_VERTICES, None),
    "vertex_noise": (),
}
# the .npz entry naming, by its SHA-256, the pred.json file the covariances belong to
PRED_SHA256_KEY = "pred_sha256"
# no hand is this far from a camera, m: a larger coordinate is a unit mistake or garbage
COORDINATE_LIMIT_M = 100.0
VARIANCE_LIMIT_M2 = COORDINATE_LIMIT_M**2
_NUMBER_TYPES = (int, float)  # what a JSON number parses to (a bool is not one)
_PLURALS = {"vertex": "vertices"}


@dataclass(frozen=True)
class VertexUncertainty:
    """A Gaussian over the 778 vertices relative to the wrist, per hand: its blocks
    ``cov_m2 (N, 778, 3, 3)`` and, where kept, its factor ``factor_m (N, 2334, R)`` and
    isotropic noise ``noise_m2 (N,)`` (``Sigma = F F^T + s^2 I``)."""

    cov_m2: np.ndarray
    factor_m: np.ndarray | None = None
    noise_m2: np.ndarray | None = None


@dataclass(frozen=True)
class PredictedUncertainty:
    """One method's uncertainty. ``scalar (N, 21)`` always (the trace of each joint's block
    for a Gaussian, m^2); ``joint_cov (N, 21, 3, 3)`` when a distribution was given (the
    blocks of ``cov`` for a full one); ``cov (N, 63, 63)`` only for a full covariance.
    ``paired``: the file's ``pred_sha256`` was checked against the prediction file.
    ``vertices``: the vertex Gaussian of a file that has one (``vertex_cov``)."""

    scalar: np.ndarray
    joint_cov: np.ndarray | None = None
    cov: np.ndarray | None = None
    paired: bool = False
    vertices: VertexUncertainty | None = None

    @property
    def has_distribution(self) -> bool:
        return self.joint_cov is not None


def _points(items: object, path: Path, count: int, what: str) -> np.ndarray:
    """``items`` (a list of ``count x 3`` lists of numbers) as ``(N, count, 3)`` float64,
    validated (finite, within :data:`COORDINATE_LIMIT_M`)."""
    nouns = ("joint" if count == NUM_JOINTS else "vertex", "coordinate")
    array = _numbers(items, path, (count, JOINT_DIM), what, nouns)
    far = (np.abs(array.reshape(len(array), -1)) > COORDINATE_LIMIT_M).any(axis=1)
    if far.any():
        index = int(np.argmax(far))
        value = array[index].flat[int(np.argmax(np.abs(array[index]) > COORDINATE_LIMIT_M))]
        raise InputError(
            path,
            f"{what}: coordinate {value:.3g} is beyond +-{COORDINATE_LIMIT_M:g} m "
            "(coordinates are in metres)",
            index,
        )
    return array


def _numbers(
    items: object, path: Path, shape: tuple[int, ...], what: str, nouns: tuple[str, ...]
) -> np.ndarray:
    """The one place where JSON arrays become float arrays: ``items``, a non-empty list of
    samples each nested as ``shape`` of JSON numbers, as ``(N, *shape)`` finite float64.

    Anything else raises :class:`InputError` naming the sample and, by ``nouns`` (``joint``,
    ``coordinate``), the entry: a wrong length, a ``true`` (``np.asarray([True])`` would be
    ``[1.0]``), a string, a ``null`` or a list where a number belongs, a NaN or an infinity.
    """
    if not isinstance(items, list):
        raise InputError(path, f"expected a list of {what}, got {type(items).__name__}")
    if not items:
        raise InputError(path, f"{what}: no samples (an empty list)")
    array = _flat_numbers(items, shape)
    if array is None:
        for index, item in enumerate(items):
            problem = _nesting_problem(item, shape, nouns)
            if problem is not None:
                raise InputError(path, f"{what}: {problem}", index)
        raise InputError(path, f"{what}: not a list of {_shape_text(shape)} numbers")
    _check_finite(array, path, what)
    return array


def _flat_numbers(items: list, shape: tuple[int, ...]) -> np.ndarray | None:
    """``items`` as ``(N, *shape)`` float64 when it is exactly lists nested as ``shape`` down
    to JSON numbers, else None (the caller then finds the offending sample).

    The lengths of each level are checked first (at C speed, ``set(map(len, ...))``), so the
    counts cannot mislead; then one ``array.array("d", ...)`` over the chained innermost lists
    (about twice as fast as ``np.array`` on nested lists: no shape discovery), which refuses a
    string, a ``null`` or a list where a number belongs, as ``np.fromiter`` does not; a bool,
    which it reads as 0 or 1, is looked for among the values that are 0 or 1.
    """
    level = items
    try:
        for size in shape[:-1]:
            if set(map(len, level)) != {size}:
                return None
            level = list(chain.from_iterable(level))
        if set(map(len, level)) != {shape[-1]}:
            return None
        flat = np.frombuffer(array.array("d", chain.from_iterable(level)), dtype=np.float64)
    except (TypeError, OverflowError):  # no len(), not a real number, beyond float64
        return None
    for index in np.flatnonzero((flat == 0.0) | (flat == 1.0)):
        if type(level[index // shape[-1]][index % shape[-1]]) is bool:
            return None
    return flat.reshape(len(items), *shape)


def _shape_text(shape: tuple[int, ...]) -> str:
    return " x ".join(map(str, shape))


def _nesting_problem(
    item: object, shape: tuple[int, ...], nouns: tuple[str, ...], where: tuple[int, ...] = ()
) -> str | None:
    """What makes one sample other than lists nested as ``shape`` down to JSON numbers (the
    first such entry, named by ``nouns``), or None. ``where``: the indices down to ``item``."""
    place = ", ".join(f"{noun} {index}" for noun, index in zip(nouns, where, strict=False))
    depth = len(where)
    if depth == len(shape):
        if type(item) not in _NUMBER_TYPES:
            return f"{place}: {_shown(item)} is not a number"
        if type(item) is int and abs(item) > sys.float_info.max:
            return f"{place}: {_shown(item)} is too large a number"
        return None
    if type(item) is not list or len(item) != shape[depth]:
        plural = _PLURALS.get(nouns[depth], nouns[depth] + "s")
        got = f"has {len(item)} {plural}" if type(item) is list else f"is {_shown(item)}"
        return f"expected {_shape_text(shape)} numbers; {place or 'the sample'} {got}"
    for index, entry in enumerate(item):
        problem = _nesting_problem(entry, shape, nouns, (*where, index))
        if problem is not None:
            return problem
    return None


def _shown(value: object) -> str:
    """``value`` as JSON, shortened to 40 characters."""
    text = json.dumps(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _check_finite(array: np.ndarray, path: Path, what: str) -> None:
    bad = ~np.isfinite(array.reshape(len(array), -1)).all(axis=1)
    if bad.any():
        raise InputError(path, f"{what}: NaN or infinite value", int(np.argmax(bad)))


def _convert(points: np.ndarray, dataset: str, joints: bool) -> np.ndarray:
    return ho3d_to_handuq_points(points, joints) if dataset == "ho3d" else points


def _check_dataset(dataset: str) -> None:
    if dataset not in DATASETS:
        raise ValueError(f"dataset must be one of {DATASETS}, got {dataset!r}")


def load_ground_truth(gt_dir: str | os.PathLike[str], dataset: str = "freihand"):
    """``(joints (N, 21, 3), vertices (N, 778, 3))`` from ``gt_dir``'s two evaluation files."""
    _check_dataset(dataset)
    gt_dir = Path(gt_dir)
    if gt_dir.exists() and not gt_dir.is_dir():  # a file, a FIFO, a device: named itself
        raise InputError(gt_dir, f"not a folder (of {GT_JOINTS_FILE} and {GT_VERTICES_FILE})")
    joints_path, vertices_path = gt_dir / GT_JOINTS_FILE, gt_dir / GT_VERTICES_FILE
    joints = _points(read_json(joints_path), joints_path, NUM_JOINTS, "joints")
    vertices = _points(read_json(vertices_path), vertices_path, NUM_VERTICES, "vertices")
    if len(vertices) != len(joints):
        raise InputError(
            vertices_path, f"{len(vertices)} samples, but {joints_path.name} has {len(joints)}"
        )
    return _convert(joints, dataset, True), _convert(vertices, dataset, False)


def load_predictions(
    path: str | os.PathLike[str], dataset: str = "freihand", num_hands: int | None = None
):
    """``(joints (N, 21, 3), vertices (N, 778, 3))`` from ``pred.json`` = ``[xyz, verts]``;
    with ``num_hands``, ``N`` must be that number of hands."""
    _check_dataset(dataset)
    path = Path(path)
    data = read_json(path)
    if not isinstance(data, list) or len(data) != 2:
        raise InputError(path, "expected [xyz_list, verts_list] (a list of two lists)")
    joints = _points(data[0], path, NUM_JOINTS, "joints")
    vertices = _points(data[1], path, NUM_VERTICES, "vertices")
    if len(vertices) != len(joints):
        raise InputError(path, f"{len(joints)} joint sets but {len(vertices)} vertex sets")
    if num_hands is not None and len(joints) != num_hands:
        raise InputError(path, f"{len(joints)} samples, but the ground truth has {num_hands}")
    return _convert(joints, dataset, True), _convert(vertices, dataset, False)


def _scalar_uncertainty(path: Path, dataset: str) -> np.ndarray:
    data = read_json(path)
    if not isinstance(data, list) or len(data) != 1 or not isinstance(data[0], list):
        raise InputError(
            path, "expected the release format: a list holding one list of 21 numbers per sample"
        )
    values = _numbers(data[0], path, (NUM_JOINTS,), "uncertainty", ("joint",))
    if (found := _out_of_variance_range(values)) is not None:
        index, joint, problem = found
        raise InputError(path, f"uncertainty: joint {joint}: {problem}", index)
    return values[:, list(HO3D_TO_OPENPOSE)] if dataset == "ho3d" else values


def _out_of_variance_range(variances: np.ndarray) -> tuple[int, int, str] | None:
    """The first ``(sample, column, problem)`` of ``variances (M, K)`` (m^2) that is not > 0 or
    is beyond :data:`VARIANCE_LIMIT_M2`, or ``None``."""
    for bad, problem in (
        (variances <= 0, "is not > 0"),
        (variances > VARIANCE_LIMIT_M2, f"m^2 is beyond ({COORDINATE_LIMIT_M:g} m)^2"),
    ):
        if bad.any():
            index = int(np.argmax(bad.any(axis=1)))
            column = int(np.argmax(bad[index]))
            return index, column, f"{variances[index, column]:.3g} {problem}"
    return None


def _check_covariance(
    cov: np.ndarray, path: Path, key: str, group: int = 1, point: str = "joint"
) -> np.ndarray:
    """Validate ``cov (M, d, d)``: finite, symmetric, variances > 0 and at most
    :data:`VARIANCE_LIMIT_M2`, positive definite.

    ``group`` matrices make one sample (21 for per-joint blocks, 778 for per-vertex ones);
    errors name the sample and the ``point`` (joint or vertex).
    """

    def fail(index: int, problem: str) -> InputError:
        where = f" ({point} {index % group})" if group > 1 else ""
        return InputError(path, f"{key}{where}: {problem}", index // group)

    bad = ~np.isfinite(cov.reshape(len(cov), -1)).all(axis=1)
    if bad.any():
        raise fail(int(np.argmax(bad)), "NaN or infinite value")
    asym = np.abs(cov - np.swapaxes(cov, -1, -2)).max(axis=(1, 2))
    scale = np.abs(cov).max(axis=(1, 2))
    bad = asym > _SYMMETRY_RTOL * scale
    if bad.any():
        index = int(np.argmax(bad))
        raise fail(index, f"covariance is not symmetric (max |C - C^T| = {asym[index]:.3g})")
    if (found := _out_of_variance_range(np.diagonal(cov, axis1=-2, axis2=-1))) is not None:
        index, dim, problem = found
        raise fail(index, f"variance of coordinate {dim}: {problem}")
    cov = 0.5 * (cov + np.swapaxes(cov, -1, -2))
    try:
        np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        smallest = np.linalg.eigvalsh(cov)[:, 0]
        index = int(np.argmin(smallest))
        problem = f"covariance is not positive definite (smallest eigenvalue {smallest[index]:.3g})"
        raise fail(index, problem) from None
    return cov


def _covariance_from_factor(factor: np.ndarray, path: Path, key: str) -> np.ndarray:
    """``C (N, 63, 63)`` from lower Cholesky factors ``L``: ``L L^T`` for ``cov_tril``,
    ``(L L^T)^-1 = L^-T L^-1`` for ``precision_tril`` (``solve_triangular``). ``L`` must be
    finite, lower triangular up to ``1e-6 max|L|`` (the rest is dropped) with a positive
    diagonal; errors name the sample."""
    _check_finite(factor, path, key)
    upper = np.abs(np.triu(factor, 1)).max(axis=(1, 2))
    bad = upper > _SYMMETRY_RTOL * np.abs(factor).max(axis=(1, 2))
    if bad.any():
        index = int(np.argmax(bad))
        problem = (
            f"{key}: not lower triangular (max |L_ij| above the diagonal = {upper[index]:.3g})"
        )
        raise InputError(path, problem, index)
    diagonal = np.diagonal(factor, axis1=-2, axis2=-1)
    bad = (diagonal <= 0).any(axis=1)
    if bad.any():
        index = int(np.argmax(bad))
        dim = int(np.argmax(diagonal[index] <= 0))
        raise InputError(path, f"{key}: diagonal entry {dim} is not positive", index)
    low = np.tril(factor)
    with np.errstate(over="ignore", invalid="ignore"):  # an overflow is refused by the caller
        if key == "cov_tril":
            return low @ np.swapaxes(low, -1, -2)
        inverse = np.empty_like(low)  # L^-1, hand by hand
        for index, one in enumerate(low):
            inverse[index] = solve_triangular(one, np.eye(len(one)), lower=True)
        return np.swapaxes(inverse, -1, -2) @ inverse


def _check_pairing(path: Path, recorded: np.ndarray, pred_path: Path) -> None:
    """Refuse ``path`` when its ``pred_sha256`` entry is not the digest of ``pred_path``."""
    if recorded.ndim != 0 or recorded.dtype.kind != "U":
        raise InputError(path, f"{PRED_SHA256_KEY}: expected a hex string, got {recorded!r}")
    if str(recorded) != sha256_file(pred_path):
        raise InputError(
            path,
            f"{PRED_SHA256_KEY} does not match {pred_path}: the two files come from different runs",
        )


def _covariance_array(arrays: dict[str, np.ndarray], key: str, path: Path) -> np.ndarray:
    """Entry ``key`` as float64 of its shape (:data:`_ENTRY_SHAPES`), real numbers only."""
    expected = _ENTRY_SHAPES[key]
    if arrays[key].dtype.kind not in "fiu":  # a bool, complex or string array is no covariance
        raise InputError(path, f"{key}: expected real numbers, got dtype {arrays[key].dtype}")
    values = np.asarray(arrays[key], dtype=np.float64)
    fits = values.ndim == 1 + len(expected) and all(
        size is None or size == got for size, got in zip(expected, values.shape[1:], strict=True)
    )
    if not fits:
        shape = ", ".join(["N", *("R" if size is None else str(size) for size in expected)])
        raise InputError(path, f"{key}: expected shape ({shape}), got {values.shape}")
    return values


def _check_agreement(
    path: Path, key: str, blocks: np.ndarray, other_key: str, other: np.ndarray, point: str
) -> None:
    """A file giving a distribution (``key``, its 3x3 blocks ``(N, P, 3, 3)``) and the blocks
    ``other_key`` must give one: the two may differ by rounding (:data:`_AGREEMENT_RTOL` of the
    sample's largest entry), not more."""
    if len(blocks) != len(other):
        raise InputError(
            path, f"{key} has {len(blocks)} samples but {other_key} {len(other)}: give one"
        )
    difference = np.abs(blocks - other).max(axis=(1, 2, 3))
    scale = np.maximum(np.abs(blocks).max(axis=(1, 2, 3)), np.abs(other).max(axis=(1, 2, 3)))
    bad = np.flatnonzero(difference > _AGREEMENT_RTOL * scale)
    if len(bad):
        i = int(bad[0])
        raise InputError(
            path,
            f"{other_key} contradicts the 3x3 {point} blocks of {key} (they differ by up to "
            f"{difference[i]:.3g} m^2): give one distribution",
            sample=i,
        )


def _vertex_uncertainty(
    arrays: dict[str, np.ndarray], path: Path, dataset: str
) -> VertexUncertainty | None:
    """The file's vertex Gaussian (:data:`VERTEX_KEYS`), checked, or ``None`` without one:
    ``vertex_cov`` valid 3x3 blocks; ``vertex_factor`` and ``vertex_noise`` given together,
    finite, the noise > 0 and at most :data:`VARIANCE_LIMIT_M2`, and agreeing with the blocks."""
    given = [key for key in VERTEX_KEYS if key in arrays]
    if not given:
        return None
    if "vertex_cov" not in given:
        raise InputError(path, f"{given[0]} without vertex_cov (N, {NUM_VERTICES}, 3, 3)")
    if ("vertex_factor" in given) != ("vertex_noise" in given):
        raise InputError(path, "vertex_factor and vertex_noise come together: give both or neither")
    values = _covariance_array(arrays, "vertex_cov", path)
    count = len(values)
    flat = values.reshape(count * NUM_VERTICES, JOINT_DIM, JOINT_DIM)
    blocks = _check_covariance(flat, path, "vertex_cov", NUM_VERTICES, "vertex")
    blocks = blocks.reshape(values.shape)
    factor = noise = None
    if "vertex_factor" in given:
        factor = _covariance_array(arrays, "vertex_factor", path)
        noise = _covariance_array(arrays, "vertex_noise", path)
        _check_finite(factor, path, "vertex_factor")
        if len(noise) != len(factor):
            raise InputError(
                path, f"vertex_factor has {len(factor)} samples but vertex_noise {len(noise)}"
            )
        if (found := _out_of_variance_range(noise[:, None])) is not None:
            raise InputError(path, f"vertex_noise: {found[2]}", found[0])
        per_vertex = factor.reshape(len(factor), NUM_VERTICES, JOINT_DIM, -1)
        eye = np.eye(JOINT_DIM)
        with np.errstate(over="ignore", invalid="ignore"):  # an overflow disagrees below
            implied = per_vertex @ np.swapaxes(per_vertex, -1, -2)
            implied = implied + noise[:, None, None, None] * eye
        _check_agreement(path, "vertex_factor", implied, "vertex_cov", blocks, "vertex")
    if dataset == "ho3d":
        blocks = flip_covariance(blocks, OPENGL_TO_OPENCV)
        if factor is not None:
            factor = flip_factor(factor, OPENGL_TO_OPENCV)
    return VertexUncertainty(blocks, factor, noise)


def _distribution_uncertainty(
    path: Path, dataset: str, pred_path: Path | None, unpaired: bool
) -> PredictedUncertainty:
    keys = (*FULL_KEYS, "joint_cov", *VERTEX_KEYS, PRED_SHA256_KEY)
    try:
        with open_npz(path, DATA_BYTES) as archive:
            arrays = {key: archive[key] for key in keys if key in archive.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as error:
        raise InputError(path, f"not a readable .npz archive ({error})") from None
    paired = pred_path is not None and PRED_SHA256_KEY in arrays
    if paired:
        _check_pairing(path, arrays[PRED_SHA256_KEY], pred_path)
    elif pred_path is not None and not unpaired:
        raise InputError(
            path,
            f"no {PRED_SHA256_KEY} entry: nothing shows that it belongs to {pred_path}; add "
            f"the SHA-256 of that file's bytes as {PRED_SHA256_KEY} (handuq infer writes it) "
            "or give --unpaired to evaluate the two unchecked",
        )
    full = [k for k in FULL_KEYS if k in arrays]
    if not full and "joint_cov" not in arrays:
        raise InputError(
            path,
            "expected an array named 'cov', 'cov_tril' or 'precision_tril' (N, 63, 63) or "
            "'joint_cov' (N, 21, 3, 3)",
        )
    if len(full) > 1:
        raise InputError(path, f"holds both {full[0]} and {full[1]}: give one distribution")
    cov, blocks = None, None
    if full:
        key = full[0]
        values = _covariance_array(arrays, key, path)
        if key != "cov":
            values = _covariance_from_factor(values, path, key)
        cov = _check_covariance(values, path, key)
        blocks = joint_blocks(cov)
    if "joint_cov" in arrays:
        values = _covariance_array(arrays, "joint_cov", path)
        n = len(values)
        flat = values.reshape(n * NUM_JOINTS, JOINT_DIM, JOINT_DIM)
        checked = _check_covariance(flat, path, "joint_cov", group=NUM_JOINTS)
        checked = checked.reshape(n, NUM_JOINTS, JOINT_DIM, JOINT_DIM)
        if blocks is None:
            blocks = checked
        else:
            _check_agreement(path, full[0], blocks, "joint_cov", checked, "joint")
    if dataset == "ho3d":
        cov = None if cov is None else ho3d_to_handuq_covariance(cov)
        blocks = ho3d_to_handuq_covariance(blocks)
    vertices = _vertex_uncertainty(arrays, path, dataset)
    if vertices is not None and len(vertices.cov_m2) != len(blocks):
        raise InputError(
            path, f"vertex_cov has {len(vertices.cov_m2)} samples but the joints {len(blocks)}"
        )
    scalar = np.trace(blocks, axis1=-2, axis2=-1)
    return PredictedUncertainty(scalar, blocks, cov, paired, vertices)


def load_uncertainty(
    path: str | os.PathLike[str],
    dataset: str = "freihand",
    num_hands: int | None = None,
    pred_path: str | os.PathLike[str] | None = None,
    unpaired: bool = False,
) -> PredictedUncertainty:
    """Read a release-format ``.json`` (scalars only: sorting metrics) or an ``.npz`` with
    covariances (full distributions: NLL and coverage too).

    With ``num_hands``, the file must hold that number of hands. With ``pred_path``, an
    ``.npz`` must record the digest of that prediction file's bytes (``pred_sha256``); with
    ``unpaired`` too, one without the entry is accepted unchecked (``paired`` is then False).
    """
    _check_dataset(dataset)
    path = Path(path)
    if path.suffix.lower() == ".npz":
        result = _distribution_uncertainty(
            path, dataset, None if pred_path is None else Path(pred_path), unpaired
        )
    else:
        result = PredictedUncertainty(scalar=_scalar_uncertainty(path, dataset))
    if num_hands is not None and len(result.scalar) != num_hands:
        raise InputError(
            path, f"{len(result.scalar)} samples, but the predictions have {num_hands}"
        )
    return result


def _load_in_worker(job: tuple) -> tuple:
    """Run one loader in a worker process; an :class:`InputError` comes back as data (its
    custom constructor does not survive pickling)."""
    loader, args = job
    try:
        return "ok", loader(*args)
    except InputError as error:
        return "error", (error.path, error.problem, error.sample)


def load_inputs(
    gt_dir: str | os.PathLike[str],
    pred_paths: list[str | os.PathLike[str]],
    dataset: str = "freihand",
    processes: int | None = None,
) -> tuple[tuple[np.ndarray, np.ndarray], list[tuple[np.ndarray, np.ndarray]]]:
    """Ground truth and every prediction file, in this process or in worker processes.

    With ``processes > 1`` each file set goes to its own worker process (at most one per file
    set); the default (``None`` or 1) parses in this process (why: the parse timings in
    ``benchmarks/RESULTS_evaluation.md``). Same results and errors as
    :func:`load_ground_truth` and :func:`load_predictions` (sample counts checked against the
    ground truth).
    """
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    _check_dataset(dataset)
    jobs = [(load_ground_truth, (gt_dir, dataset))]
    jobs += [(load_predictions, (path, dataset)) for path in pred_paths]
    workers = min(len(jobs), processes or 1)
    if workers > 1:
        with ProcessPoolExecutor(
            workers, mp_context=get_context("fork"), initializer=signals.pool_worker_init
        ) as pool:
            results = list(pool.map(_load_in_worker, jobs))
    else:
        results = [_load_in_worker(job) for job in jobs]
    for status, value in results:
        if status == "error":
            raise InputError(value[0], value[1], value[2])
    gt = results[0][1]
    preds = [value for _, value in results[1:]]
    for path, (joints, _) in zip(pred_paths, preds, strict=True):
        if len(joints) != len(gt[0]):
            raise InputError(path, f"{len(joints)} samples, but the ground truth has {len(gt[0])}")
    return gt, preds
