"""HaMeR with an uncertainty head: ViT backbone -> MANO decoder -> hand layer, plus a second
decoder whose token is read out as a :class:`~handuq.uncertainty.gaussian.JointGaussian`.

Data flow for ``img (B, 3, crop, crop)``::

    img[:, :, :, m:-m]  (crop x 3/4 crop, m = crop / 8)      # HaMeR's x[:, :, :, 32:-32]
      -> backbone (ViT)          features (B, C, Hp, Wp) -> context (B, Hp*Wp, C)
      -> mano_head               global_orient, hand_pose (rotmats), betas, cam (s, tx, ty)
      -> hand_layer (MANO)       joints_m (B, 21, 3), vertices_m (B, 778, 3)
      -> camera                  cam_t (B, 3), joints_2d_crop (B, 21, 2)
    context -> uncertainty_head  decoder token (B, D) -> head(token, mean=joints_m, pose)

Convention (HaMeR's camera): the crop camera has focal length ``f = 5000 * crop / 256`` px and
its principal point at the crop centre (:func:`handuq.geometry.focal_length_px`), and the
weak-perspective ``(s, tx, ty)`` becomes the translation ``cam_t = (tx, ty, 2 f / (crop * s +
1e-9))`` (:func:`handuq.geometry.crop_translation`). ``joints_2d_crop`` is the
perspective projection of ``joints_m + cam_t`` in crop widths from the centre (about
``[-0.5, 0.5]`` inside the crop), i.e. with focal ``f / crop``. MANO, the camera and the
uncertainty readout run in the parameters' dtype with autocast disabled, as HaMeR runs MANO
in float32 under mixed precision.
"""

from __future__ import annotations

from dataclasses import dataclass
from os import PathLike

import torch
from torch import nn

from handuq.geometry import crop_translation, focal_length_px
from handuq.hand import HandLayer, build_hand_layer
from handuq.hand.tangent import HandPose
from handuq.models.config import ArchitectureConfig
from handuq.models.convnet import ConvNet
from handuq.models.decoder import TransformerDecoder
from handuq.models.mano_head import ManoHead, ManoParams, mean_pose_rot6d
from handuq.models.vit import ViT
from handuq.uncertainty.gaussian import JointGaussian
from handuq.uncertainty.heads import UncertaintyHead, make_head, recommended_kind

__all__ = [
    "HandPoseModel",
    "ModelOutput",
    "UncertaintyDecoderHead",
    "build_backbone",
    "build_mano_head",
    "build_uncertainty_head",
]


@dataclass(frozen=True)
class ModelOutput:
    """Everything :meth:`HandPoseModel.forward` predicts for ``B`` crops.

    Attributes:
        joints_m: ``(B, 21, 3)`` MANO joints, OpenPose order, model frame (metres).
        vertices_m: ``(B, 778, 3)`` MANO vertices, model frame.
        joints_2d_crop: ``(B, 21, 2)`` projected joints in crop widths from the crop centre.
        cam: ``(B, 3)`` weak-perspective ``(s, tx, ty)``.
        cam_t: ``(B, 3)`` camera translation, metres (``joints_m + cam_t`` is camera frame).
        global_orient: ``(B, 1, 3, 3)``; hand_pose: ``(B, 15, 3, 3)``; betas: ``(B, 10)``.
        distribution: the uncertainty over ``joints_m`` (its mean is ``joints_m``), or
            ``None`` for the deterministic head.
    """

    joints_m: torch.Tensor
    vertices_m: torch.Tensor
    joints_2d_crop: torch.Tensor
    cam: torch.Tensor
    cam_t: torch.Tensor
    global_orient: torch.Tensor
    hand_pose: torch.Tensor
    betas: torch.Tensor
    distribution: JointGaussian | None


class UncertaintyDecoderHead(nn.Module):
    """A decoder of the pose decoder's shape whose token feeds an uncertainty ``readout``.

    A readout that predicts no uncertainty (``deterministic``) gets no decoder (``decoder``
    ``None``) and the head returns ``None``; it holds no tensors then.
    """

    def __init__(self, decoder: TransformerDecoder | None, readout: UncertaintyHead) -> None:
        super().__init__()
        self.transformer = decoder
        self.readout = readout

    def forward(
        self, context: torch.Tensor, mean: torch.Tensor, pose: HandPose
    ) -> JointGaussian | None:
        """``context (B, N, C)``, ``mean (B, 21, 3)`` and the MANO poses it came from -> the
        distribution around ``mean``."""
        if self.transformer is None:
            return None
        token = self.transformer(context)
        with torch.autocast(device_type=mean.device.type, enabled=False):
            _, distribution = self.readout(token.to(mean.dtype), mean, pose)
        return distribution


def _decoder(config: ArchitectureConfig) -> TransformerDecoder:
    return TransformerDecoder(
        dim=config.decoder_dim,
        depth=config.decoder_depth,
        heads=config.decoder_heads,
        dim_head=config.decoder_dim_head,
        mlp_dim=config.decoder_mlp_dim,
        context_dim=config.embed_dim,
        dropout=config.decoder_dropout,
    )


def build_backbone(config: ArchitectureConfig) -> ViT | ConvNet:
    """The backbone of ``config`` (the model's ``backbone``): its ViT or its ConvNet."""
    if config.backbone == "cnn":
        return ConvNet(config.embed_dim, width=config.cnn_width)
    return ViT(
        config.image_hw,
        config.patch_size,
        config.embed_dim,
        config.depth,
        config.num_heads,
        config.mlp_dim,
        config.drop_path_rate,
    )


def build_mano_head(config: ArchitectureConfig, hands_mean: torch.Tensor | None = None) -> ManoHead:
    """The MANO regressor of ``config`` (the model's ``mano_head``), starting from the pose
    ``hands_mean (45,)`` (axis-angle; ``None``: flat hand)."""
    return ManoHead(_decoder(config), config.decoder_dim, mean_pose_rot6d(hands_mean))


def build_uncertainty_head(config: ArchitectureConfig, head: str) -> UncertaintyDecoderHead:
    """The uncertainty decoder and readout of kind ``head`` (no decoder for a readout that
    predicts no uncertainty)."""
    readout = make_head(head, config.decoder_dim, regress_mean=False)
    decoder = _decoder(config) if readout.predicts_uncertainty else None
    return UncertaintyDecoderHead(decoder, readout)


class HandPoseModel(nn.Module):
    """HaMeR plus an uncertainty head; the sizes come from ``config`` (see :mod:`.presets`).

    Args:
        config: the sizes.
        head: uncertainty head kind, one of :data:`handuq.uncertainty.heads.HEAD_KINDS`;
            ``None``: the recommended one (:func:`~handuq.uncertainty.heads.recommended_kind`).
        hand_layer: a :class:`HandLayer`, a MANO file path, or ``None`` (procedural hand).
        preset: the preset name, recorded in checkpoints.
    """

    def __init__(
        self,
        config: ArchitectureConfig,
        head: str | None = None,
        hand_layer: HandLayer | str | PathLike[str] | None = None,
        preset: str | None = None,
    ) -> None:
        super().__init__()
        self.config = config
        self.preset = preset
        self.head_kind = recommended_kind() if head is None else head
        self.mano_path = None if isinstance(hand_layer, HandLayer | None) else str(hand_layer)
        if not isinstance(hand_layer, HandLayer):
            hand_layer = build_hand_layer(hand_layer)
        self.backbone = build_backbone(config)
        self.mano_head = build_mano_head(config, hand_layer.hands_mean)
        self.uncertainty_head = build_uncertainty_head(config, self.head_kind)
        self.hand_layer = hand_layer.requires_grad_(False)  # MANO is fixed, never trained

    @property
    def crop_size(self) -> int:
        return self.config.crop_size

    @property
    def predicts_uncertainty(self) -> bool:
        """Whether ``forward`` returns a distribution (every head but ``deterministic``)."""
        return self.uncertainty_head.readout.predicts_uncertainty

    def forward_features(self, img: torch.Tensor) -> torch.Tensor:
        """``img (B, 3, crop, crop)`` -> image feature tokens ``context (B, Hp * Wp, C)``."""
        crop = self.config.crop_size
        if img.dim() != 4 or tuple(img.shape[1:]) != (3, crop, crop):
            raise ValueError(f"img: expected shape (B, 3, {crop}, {crop}), got {tuple(img.shape)}")
        margin = self.config.column_margin
        features = self.backbone(img[:, :, :, margin:-margin])
        return features.flatten(2).transpose(1, 2)

    def forward_heads(self, context: torch.Tensor) -> ModelOutput:
        """Image feature tokens ``context (B, N, C)`` -> :class:`ModelOutput`."""
        params: ManoParams = self.mano_head(context)
        dtype = self.mano_head.init_cam.dtype
        with torch.autocast(device_type=context.device.type, enabled=False):
            cam = params.cam.to(dtype)
            hand = self.hand_layer(
                params.global_orient.to(dtype), params.hand_pose.to(dtype), params.betas.to(dtype)
            )
            cam_t, joints_2d_crop = self._camera(cam, hand.joints_m)
        pose = HandPose(
            self.hand_layer,
            params.global_orient.to(dtype),
            params.hand_pose.to(dtype),
            params.betas.to(dtype),
        )
        distribution = self.uncertainty_head(context, hand.joints_m, pose)
        return ModelOutput(
            joints_m=hand.joints_m,
            vertices_m=hand.vertices_m,
            joints_2d_crop=joints_2d_crop,
            cam=cam,
            cam_t=cam_t,
            global_orient=pose.global_orient,
            hand_pose=pose.hand_pose,
            betas=pose.betas,
            distribution=distribution,
        )

    def forward(self, img: torch.Tensor) -> ModelOutput:
        """``img (B, 3, crop, crop)`` ImageNet-normalised RGB crops -> :class:`ModelOutput`."""
        return self.forward_heads(self.forward_features(img))

    def _camera(
        self, cam: torch.Tensor, joints_m: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``cam (B, 3)``, ``joints_m (B, J, 3)`` -> ``cam_t (B, 3)``, ``joints_2d_crop (B, J, 2)``.

        HaMeR's perspective projection with focal ``f / crop`` and the centre at 0.
        """
        crop = self.config.crop_size
        focal = focal_length_px(crop)
        cam_t = crop_translation(cam, focal, crop)
        points = joints_m + cam_t[:, None]
        joints_2d_crop = (focal / crop) * points[..., :2] / points[..., 2:]
        return cam_t, joints_2d_crop
