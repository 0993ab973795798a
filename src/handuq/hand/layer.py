"""The hand layer: MANO skinning through smplx, 21 joints in the OpenPose order.

Convention:
    Rotations are in MANO's parent-relative joint frames. :meth:`HandLayer.forward` takes
    rotation matrices (``pose2rot=False``: the pose is used as given, no mean is added).
    :meth:`HandLayer.forward_axis_angle` takes MANO axis-angle parameters; with
    ``flat_hand_mean=False`` (FreiHAND's ``training_mano.json``: ``pose = mano[:48]`` is the
    offset from ``hands_mean``, as in FreiHAND's own ``HandModel(use_mean_pose=True)``) the
    model's ``hands_mean`` is added to ``hand_pose`` first; with ``flat_hand_mean=True``
    (HO3D's ``handPose``) it is used as is. Joints are the 16 MANO joints, then the fingertip
    vertices ``tip_vertex_ids`` (thumb, index, middle, ring, little), permuted with
    ``topology.MANO_TO_OPENPOSE``. Metres.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import smplx
import torch
from smplx.lbs import batch_rodrigues
from smplx.utils import Struct
from torch import nn

from handuq.errors import InputError
from handuq.hand.mano_io import ManoData, load_mano, save_mano_npz
from handuq.hand.procedural import procedural_mano
from handuq.topology import (
    FINGERTIP_VERTEX_IDS,
    MANO_TO_OPENPOSE,
    NUM_BETAS,
    NUM_HAND_POSE_JOINTS,
)

__all__ = ["HandLayer", "HandOutput", "build_hand_layer", "default_mano_path"]

_CACHE_ENV = "HANDUQ_CACHE"


@dataclass
class HandOutput:
    """Posed hand: ``joints_m (B, 21, 3)`` in the OpenPose order, ``vertices_m (B, 778, 3)``."""

    joints_m: torch.Tensor
    vertices_m: torch.Tensor


def default_mano_path(cache_dir: str | os.PathLike[str] | None = None) -> Path:
    """Path of the procedural hand as ``.npz``, written once (atomically) into the cache.

    The cache folder is ``cache_dir``, else ``$HANDUQ_CACHE``, else ``~/.cache/handuq``; the
    file name carries a digest of the arrays, so a changed generator never reads a stale file.
    """
    folder = Path(cache_dir or os.environ.get(_CACHE_ENV) or Path.home() / ".cache" / "handuq")
    data = procedural_mano()
    digest = hashlib.sha256()
    for key, value in data.as_dict().items():
        digest.update(key.encode())
        digest.update(np.ascontiguousarray(value).tobytes())
    path = folder / f"procedural_mano_{digest.hexdigest()[:12]}.npz"
    if not path.is_file():
        save_mano_npz(data, path)
    return path


def _resolve(mano: ManoData | str | os.PathLike[str] | None) -> ManoData:
    if mano is None:
        return procedural_mano()
    if isinstance(mano, ManoData):
        return mano
    return load_mano(mano)


class HandLayer(nn.Module):
    """MANO (``smplx.MANOLayer`` with ``data_struct``, no PCA) returning :class:`HandOutput`.

    Args:
        mano: the model arrays, a ``.pkl`` / ``.npz`` MANO file, or ``None`` for the
            procedural hand.
        flat_hand_mean: in :meth:`forward_axis_angle`, ``False`` adds ``hands_mean`` to the
            pose (FreiHAND), ``True`` does not (HO3D).
        tip_vertex_ids: the five fingertip vertices (thumb..little) appended to the joints.

    The layer has no parameters and an empty ``state_dict``: the MANO arrays are
    non-persistent buffers.
    """

    def __init__(
        self,
        mano: ManoData | str | os.PathLike[str] | None = None,
        flat_hand_mean: bool = False,
        tip_vertex_ids: Sequence[int] = FINGERTIP_VERTEX_IDS,
    ) -> None:
        super().__init__()
        data = _resolve(mano)
        self.flat_hand_mean = flat_hand_mean
        with contextlib.redirect_stdout(io.StringIO()):  # smplx prints a 10-betas notice
            self.mano = smplx.MANOLayer(
                model_path="",
                data_struct=Struct(**{k: np.array(v) for k, v in data.as_dict().items()}),
                is_rhand=True,
                use_pca=False,
                flat_hand_mean=True,
                num_betas=NUM_BETAS,
                create_body_pose=False,
            )
        # The model's arrays move with .to() but stay out of state_dict: a licensed MANO
        # never ends up in a checkpoint, and the layer is rebuilt from its file instead.
        for module in self.mano.modules():
            for name, buffer in list(module.named_buffers(recurse=False)):
                delattr(module, name)
                module.register_buffer(name, buffer, persistent=False)
        self.register_buffer(
            "hands_mean", torch.tensor(data.hands_mean, dtype=torch.float32), persistent=False
        )
        self.register_buffer(
            "tip_vertex_ids", torch.tensor(list(tip_vertex_ids), dtype=torch.long), persistent=False
        )
        self.register_buffer(
            "openpose_order", torch.tensor(MANO_TO_OPENPOSE, dtype=torch.long), persistent=False
        )

    @property
    def faces(self) -> torch.Tensor:
        """Triangle vertex ids, LongTensor ``(1538, 3)``."""
        return self.mano.faces_tensor

    def forward(
        self,
        global_orient: torch.Tensor,
        hand_pose: torch.Tensor,
        betas: torch.Tensor,
        transl: torch.Tensor | None = None,
    ) -> HandOutput:
        """Pose the hand from rotation matrices.

        Args:
            global_orient: ``(B, 1, 3, 3)`` wrist rotation.
            hand_pose: ``(B, 15, 3, 3)`` joint rotations in MANO order.
            betas: ``(B, 10)`` shape.
            transl: optional ``(B, 3)`` translation (m) added to joints and vertices.
        """
        batch = global_orient.shape[0]
        _check_shape("global_orient", global_orient, (batch, 1, 3, 3))
        _check_shape("hand_pose", hand_pose, (batch, NUM_HAND_POSE_JOINTS, 3, 3))
        _check_shape("betas", betas, (batch, NUM_BETAS))
        if transl is not None:
            _check_shape("transl", transl, (batch, 3))
        dtype = self.mano.shapedirs.dtype
        out = self.mano(
            betas=betas.to(dtype),
            global_orient=global_orient.to(dtype),
            hand_pose=hand_pose.to(dtype),
            transl=None if transl is None else transl.to(dtype),
        )
        tips = out.vertices.index_select(1, self.tip_vertex_ids)
        joints = torch.cat([out.joints, tips], dim=1).index_select(1, self.openpose_order)
        return HandOutput(joints_m=joints, vertices_m=out.vertices)

    def forward_axis_angle(
        self,
        global_orient: torch.Tensor,
        hand_pose: torch.Tensor,
        betas: torch.Tensor,
        transl: torch.Tensor | None = None,
    ) -> HandOutput:
        """Pose the hand from MANO axis-angle parameters.

        Args:
            global_orient: ``(B, 3)`` wrist axis-angle (rad).
            hand_pose: ``(B, 45)`` the 15 joints' axis-angle; ``hands_mean`` is added unless
                ``flat_hand_mean``.
            betas: ``(B, 10)``; transl: optional ``(B, 3)`` m.
        """
        batch = global_orient.shape[0]
        _check_shape("global_orient", global_orient, (batch, 3))
        _check_shape("hand_pose", hand_pose, (batch, 3 * NUM_HAND_POSE_JOINTS))
        if not self.flat_hand_mean:
            hand_pose = hand_pose + self.hands_mean.to(hand_pose.dtype)
        rotmats = batch_rodrigues(torch.cat([global_orient, hand_pose], dim=1).reshape(-1, 3))
        rotmats = rotmats.reshape(batch, 1 + NUM_HAND_POSE_JOINTS, 3, 3)
        return self(rotmats[:, :1], rotmats[:, 1:], betas, transl)


def _check_shape(name: str, tensor: torch.Tensor, expected: tuple[int, ...]) -> None:
    if tuple(tensor.shape) != expected:
        raise ValueError(f"{name}: expected shape {expected}, got {tuple(tensor.shape)}")


def build_hand_layer(mano_path: str | os.PathLike[str] | None, **kwargs) -> HandLayer:
    """The hand layer for a ``--mano PATH`` option (``None``: the procedural hand).

    Raises :class:`~handuq.errors.InputError` for a missing or unreadable file.
    """
    if mano_path is not None and not Path(mano_path).is_file():
        raise InputError(mano_path, "MANO model file not found (pass --mano MANO_RIGHT.pkl)")
    return HandLayer(mano_path, **kwargs)
