"""The ``silent-values`` class: Values that must be refused, not accepted silently (strings for
numbers, negative scales, contradicting files)."""

from __future__ import annotations

import functools

import numpy as np

from .cases import Case, Fx, case, npz_bytes, put
from .commands import evaluate_argv
from .fixtures import fixture_joint_cov, fixture_sha
from .messages import hamer_case, hamer_hand


def full_cov(joint_cov: np.ndarray) -> np.ndarray:
    """``(N, 63, 63)``: the blocks ``joint_cov (N, 21, 3, 3)`` on the diagonal, zero between
    joints."""
    n = len(joint_cov)
    cov = np.zeros((n, 21, 3, 21, 3))
    for j in range(21):
        cov[:, j, :, j, :] = joint_cov[:, j]
    return cov.reshape(n, 63, 63)


def uncertainty_npz(root: str, kind: str) -> bytes:
    """The fixture's covariances as ``cov`` and ``joint_cov`` together: agreeing
    (``agree``), ``joint_cov`` doubled for one sample (``contradict``), or ``cov`` with
    ``cov_tril`` (``two full``)."""
    blocks = fixture_joint_cov(root)
    cov = full_cov(blocks)
    sha = np.array(fixture_sha(root))
    if kind == "two full":
        return npz_bytes(cov=cov, cov_tril=np.linalg.cholesky(cov), pred_sha256=sha)
    if kind == "contradict":
        blocks = blocks.copy()
        blocks[1] *= 2.0
    return npz_bytes(cov=cov, joint_cov=blocks, pred_sha256=sha)


def silent_values_cases(fx: Fx) -> list[Case]:
    k = "silent-values"
    text = np.full((21, 3), "1.0")
    good = hamer_hand()
    cases = [
        hamer_case("keypoints_2d as strings ('1.0')", k, keypoints_2d=text),
        hamer_case("keypoints_2d as a list of strings", k,
                   keypoints_2d=[[str(v) for v in row] for row in good["keypoints_2d"]]),
        hamer_case("keypoints_3d as bytes", k, keypoints_3d=np.full((21, 4), b"1")),
        hamer_case("betas as bools", k, betas=np.ones(10, dtype=bool)),
        hamer_case("center as an object array", k, center=np.array([48.0, None], dtype=object)),
        hamer_case("has_betas = '1'", k, has_betas="1"),
        hamer_case("has_betas = 2", k, has_betas=np.float32(2)),
        hamer_case("has_hand_pose = -1", k, has_hand_pose=np.float32(-1)),
        hamer_case("right = 5", k, right=5),
        hamer_case("a negative box scale", k, scale=np.array([-0.2, -0.2], dtype=np.float32)),
        hamer_case("one negative scale number", k, scale=-0.2),
        hamer_case("scale of mixed sign", k, scale=np.array([0.2, -0.2])),
        hamer_case("reprojection_loss = '1.0'", k,
                   extra_info={"fitting_loss": {"reprojection_loss": "1.0"}}),
        hamer_case("flags as Python bools and ints (valid)", k, expect="ok",
                   right=True, has_hand_pose=1, has_betas=np.bool_(True)),
    ]  # fmt: skip
    for kind, expect in (("agree", "ok"), ("contradict", "refuse"), ("two full", "refuse")):
        cases.append(
            case(
                f"evaluate --uncertainty with cov and joint_cov that {kind}"
                if kind != "two full"
                else "evaluate --uncertainty with cov and cov_tril",
                k,
                evaluate_argv(fx, "{C}/out", unc="{C}/unc.npz"),
                setup=put("unc.npz", functools.partial(uncertainty_npz, fx.root, kind)),
                expect=expect,
                timeout=300.0,
            )
        )
    return cases
