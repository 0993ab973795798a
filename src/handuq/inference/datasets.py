"""Run a model over a dataset and collect its predictions as arrays for the evaluation toolkit.

Convention:
    Predicted joints and vertices are placed in the dataset's camera frame with HaMeR's
    crop-to-full camera (:func:`handuq.geometry.cam_crop_to_full`: the weak-perspective crop
    camera, the crop box and the image intrinsics ``K``); the depth is HaMeR's, so only the
    aligned metrics are meaningful, as in the FreiHAND and HO3D protocols. A translation does
    not change a covariance. Covariances are in m^2. The datasets mirror left hands into right
    ones; predictions and labels of left hands are mirrored back
    (:func:`handuq.geometry.mirror_points_x`, :func:`handuq.geometry.mirror_covariance_x`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset
from tqdm.auto import tqdm

from handuq.geometry import mirror_points_x
from handuq.inference.outputs import hands_from_output
from handuq.models import HandPoseModel

__all__ = ["DatasetPredictions", "predict_dataset"]


@dataclass
class DatasetPredictions:
    """Predictions and labels for ``N`` samples (float64 arrays).

    Attributes:
        joints_m: ``(N, 21, 3)`` predicted joints, camera frame; vertices_m: ``(N, 778, 3)``.
        joint_cov_m2: ``(N, 21, 3, 3)`` per-joint covariance blocks, or ``None``
            (deterministic model).
        cov_m2: ``(N, 63, 63)`` full covariances when asked for, else ``None``.
        gt_joints_m: ``(N, 21, 3)``; gt_vertices_m: ``(N, 778, 3)``.
        index: ``(N,)`` the dataset's sample indices.
        extras: per-sample side labels the dataset provides (``visibility (N, 21)``,
            ``severity (N,)`` for synthetic data).
        vertex_cov_m2: ``(N, 778, 3, 3)`` each vertex's covariance relative to the wrist
            (a head with a vertex Gaussian), else ``None``; vertex_factor_m ``(N, 2334, R)``
            and vertex_noise_m2 ``(N,)``: its factor and noise with the full covariance.
    """

    joints_m: np.ndarray
    vertices_m: np.ndarray
    joint_cov_m2: np.ndarray | None
    cov_m2: np.ndarray | None
    gt_joints_m: np.ndarray
    gt_vertices_m: np.ndarray
    index: np.ndarray
    extras: dict[str, np.ndarray]
    vertex_cov_m2: np.ndarray | None = None
    vertex_factor_m: np.ndarray | None = None
    vertex_noise_m2: np.ndarray | None = None

    @property
    def uncertainty_m2(self) -> np.ndarray | None:
        """``(N, 21)`` the trace of each joint's block (the paper's per-joint uncertainty)."""
        if self.joint_cov_m2 is None:
            return None
        return np.trace(self.joint_cov_m2, axis1=-2, axis2=-1)

    def first_non_finite(self) -> tuple[int, str] | None:
        """``(sample index, array name)`` of the first sample whose prediction (joints,
        vertices or covariance) holds a NaN or an infinity, else ``None``."""
        predicted = {
            "joints_m": self.joints_m,
            "vertices_m": self.vertices_m,
            "joint_cov_m2": self.joint_cov_m2,
            "cov_m2": self.cov_m2,
            "vertex_cov_m2": self.vertex_cov_m2,
            "vertex_factor_m": self.vertex_factor_m,
        }
        bad = {
            name: ~np.isfinite(values.reshape(len(values), -1)).all(axis=1)
            for name, values in predicted.items()
            if values is not None
        }
        first = min(
            ((int(np.argmax(rows)), name) for name, rows in bad.items() if rows.any()),
            key=lambda item: item[0],  # the first sample; at a tie, the order above
            default=None,
        )
        return None if first is None else (int(self.index[first[0]]), first[1])


_EXTRA_KEYS = ("visibility", "severity")


@torch.no_grad()
def predict_dataset(
    model: HandPoseModel,
    dataset: Dataset,
    batch_size: int = 32,
    device: str | torch.device = "cpu",
    full_covariance: bool = False,
    progress: bool = False,
    description: str = "predict",
) -> DatasetPredictions:
    """Run ``model`` in eval mode over every sample of ``dataset`` (handuq's sample dicts)."""
    model = model.to(device).eval()
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=0)
    parts: dict[str, list[np.ndarray]] = {}

    def add(key: str, value: torch.Tensor) -> None:
        parts.setdefault(key, []).append(value.detach().to("cpu", torch.float64).numpy())

    for batch in tqdm(loader, desc=description, disable=not progress, leave=False):
        output = model(batch["img"].to(device))
        # the dataset mirrors left hands into right ones; the outputs are mirrored back
        hands = hands_from_output(
            output, batch["box_center_px"], batch["box_size_px"], batch["K"],
            batch["is_right"] >= 0.5, full_covariance,
        )  # fmt: skip
        left = (batch["is_right"] < 0.5).to(device)
        add("joints_m", hands.joints_m)
        add("vertices_m", hands.vertices_m)
        add("gt_joints_m", mirror_points_x(batch["joints_m"].to(device), left))
        add("gt_vertices_m", mirror_points_x(batch["vertices_m"].to(device), left))
        parts.setdefault("index", []).append(batch["index"].numpy())
        for key in _EXTRA_KEYS:
            if key in batch:
                add(key, batch[key])
        if hands.joint_cov_m2 is not None:
            add("joint_cov_m2", hands.joint_cov_m2)
        for key in ("cov_m2", "vertex_cov_m2", "vertex_factor_m", "vertex_noise_m2"):
            if getattr(hands, key) is not None:
                add(key, getattr(hands, key))
    if "vertex_factor_m" in parts:  # batches whose moments are drawn have more columns
        rank = max(part.shape[-1] for part in parts["vertex_factor_m"])
        parts["vertex_factor_m"] = [
            part if part.shape[-1] == rank
            else np.pad(part, ((0, 0), (0, 0), (0, rank - part.shape[-1])))
            for part in parts["vertex_factor_m"]
        ]  # fmt: skip
    arrays = {key: np.concatenate(values) for key, values in parts.items()}
    return DatasetPredictions(
        joints_m=arrays["joints_m"],
        vertices_m=arrays["vertices_m"],
        joint_cov_m2=arrays.get("joint_cov_m2"),
        cov_m2=arrays.get("cov_m2"),
        gt_joints_m=arrays["gt_joints_m"],
        gt_vertices_m=arrays["gt_vertices_m"],
        index=arrays["index"],
        extras={key: arrays[key] for key in _EXTRA_KEYS if key in arrays},
        vertex_cov_m2=arrays.get("vertex_cov_m2"),
        vertex_factor_m=arrays.get("vertex_factor_m"),
        vertex_noise_m2=arrays.get("vertex_noise_m2"),
    )
