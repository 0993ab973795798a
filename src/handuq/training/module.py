"""The LightningModule: a thin wrapper that trains a :class:`handuq.models.HandPoseModel`.

``L = L_DETER + lambda_NLL L_NLL + lambda_MSE L_MSE`` (paper Eq. 7): HaMeR's deterministic
terms (:mod:`handuq.training.pose_losses`) plus
:class:`handuq.uncertainty.losses.UncertaintyLoss`, all
summed over the batch. Train, validation and test share :meth:`HandPoseLightning.step`.

Distributed training: every loss is a sum over the *global* batch, so each rank's loss is
multiplied by the world size before DDP averages the gradients; N processes then take the same
step as one process with the whole batch.

Randomness: the Monte Carlo draws of the uncertainty loss use a generator, and the global RNG
(drop-path) is reseeded, from ``(seed, global_step, rank)`` at every step, so a resumed run
draws exactly what the uninterrupted run drew.

Non-finite values: the loss is checked before each update (:class:`NonFiniteLossError`) and
the trainable parameters right after it (:class:`NonFiniteWeightsError`), each with one
reduction across ranks, so no checkpoint is written from NaN or infinite weights.

Run: ``handuq train --preset tiny --set data.train.0.root=DATA --out RUN`` (``docs/training.md``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import lightning.pytorch as pl
import numpy as np
import torch
from lightning.pytorch.core.optimizer import LightningOptimizer
from torch import Tensor
from torch.func import functional_call

from handuq.errors import HandUQError
from handuq.models.checkpoint import handuq_metadata, model_spec
from handuq.models.rotation import axis_angle_to_rotmat
from handuq.topology import NUM_HAND_POSE_JOINTS
from handuq.training import metrics
from handuq.training.config import RunConfig, config_to_dict
from handuq.training.pose_losses import (
    PoseDiscriminator,
    deterministic_losses,
    discriminator_loss,
    generator_adversarial_loss,
)
from handuq.uncertainty.heads import trainable_parameters
from handuq.uncertainty.losses import UncertaintyLoss

__all__ = [
    "HandPoseLightning",
    "NonFiniteLossError",
    "NonFiniteWeightsError",
    "lr_factor",
    "step_seed",
    "uncertainty_target",
]


# mocap hands per image of the batch: HaMeR's TRAIN.NUM_TRAIN_SAMPLES (its mocap loader draws
# NUM_TRAIN_SAMPLES x BATCH_SIZE hands a step)
MOCAP_PER_IMAGE = 2


class NonFiniteLossError(HandUQError):
    """The training loss became NaN or infinite; the run stopped before the bad update."""


class NonFiniteWeightsError(HandUQError):
    """An optimiser update made a trainable parameter NaN or infinite (e.g. an overflowing lr);
    the run stopped before any checkpoint held it."""


def uncertainty_target(pred_joints_m: Tensor, gt_joints_m: Tensor, mask: Tensor) -> Tensor:
    """``(B, 21, 3)``: the ground truth translated onto the prediction's centroid.

    The distribution's mean is the MANO output in the model frame, while the labels are in
    the camera frame: compared as they are, every residual would hold the whole camera
    translation. The translation is taken out (over the annotated joints, ``mask (B, 21)``,
    without gradient), so the uncertainty models the hand's articulation and shape error, the
    part the evaluation protocol scores. The centroid rather than the wrist: aligning the
    wrists would make the wrist's residual zero by construction and its likelihood unbounded.
    """
    weight = mask.to(gt_joints_m.dtype)[..., None]
    count = weight.sum(dim=1, keepdim=True).clamp_min(1.0)
    shift = ((pred_joints_m.detach() - gt_joints_m) * weight).sum(dim=1, keepdim=True) / count
    return gt_joints_m + shift


def lr_factor(step: int, total_steps: int, warmup_steps: int, min_ratio: float) -> float:
    """The cosine schedule's multiple of ``optim.lr`` at ``step``: ``(step + 1) / warmup`` during
    the warm-up, then ``min + (1 - min) (1 + cos(pi t)) / 2`` with ``t`` going from 0 after the
    warm-up to 1 at ``total_steps``."""
    if step < warmup_steps:
        return (step + 1) / warmup_steps
    t = min((step - warmup_steps) / max(total_steps - warmup_steps, 1), 1.0)
    return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * t))


def step_seed(seed: int, step: int, rank: int) -> int:
    """A 63-bit seed for ``(seed, step, rank)``, decorrelated by NumPy's SeedSequence."""
    state = np.random.SeedSequence([seed, step, rank]).generate_state(2, dtype=np.uint32)
    return int(state[0]) << 31 | int(state[1]) >> 1


class HandPoseLightning(pl.LightningModule):
    """Trains ``model`` with the losses of ``config.loss`` and AdamW of ``config.optim``.

    Args:
        model: a :class:`handuq.models.HandPoseModel` (its state dict keys are saved with the
            prefix ``model.``).
        config: the resolved run config, saved in every checkpoint's ``handuq`` entry.
    """

    def __init__(self, model: torch.nn.Module, config: RunConfig) -> None:
        super().__init__()
        self.model = model
        self.config = config
        loss = config.loss
        self.uncertainty_loss = UncertaintyLoss(
            lambda_nll=loss.lambda_nll,
            lambda_mse=loss.lambda_mse,
            num_samples=loss.num_samples,
            mse=loss.mse,
            nll=loss.nll,
            pose_gradient=loss.uncertainty_pose_gradient,
        )
        self.discriminator = PoseDiscriminator() if loss.adversarial > 0 else None
        self._generator: torch.Generator | None = None
        self._val_outputs: list[dict[str, Tensor]] = []

    # ----------------------------------------------------------------- optimisation
    def configure_optimizers(self) -> Any:
        """AdamW over every trainable parameter: backbone, pose head, uncertainty head, W
        (the uncertainty head at ``optim.head_lr_scale`` times the rate); with
        ``optim.schedule: cosine``, its per-step learning-rate factor (:func:`lr_factor`)."""
        optim = self.config.optim
        head = trainable_parameters(self.model.uncertainty_head)
        in_head = {id(p) for p in head}
        rest = [p for p in trainable_parameters(self) if id(p) not in in_head]
        groups = [{"params": rest}]
        if head:
            groups.append({"params": head, "lr": optim.lr * optim.head_lr_scale})
        optimizer = torch.optim.AdamW(
            groups, lr=optim.lr, weight_decay=optim.weight_decay, betas=tuple(optim.betas)
        )
        if optim.schedule == "constant":
            return optimizer
        total = self.config.trainer.max_steps
        scheduler = torch.optim.lr_scheduler.LambdaLR(
            optimizer, lambda step: lr_factor(step, total, optim.warmup_steps, optim.min_lr_ratio)
        )
        return {
            "optimizer": optimizer,
            "lr_scheduler": {"scheduler": scheduler, "interval": "step"},
        }

    def configure_gradient_clipping(
        self,
        optimizer: torch.optim.Optimizer,
        gradient_clip_val: float | None = None,
        gradient_clip_algorithm: str | None = None,
    ) -> None:
        if self.config.optim.grad_clip > 0:
            self.clip_gradients(optimizer, self.config.optim.grad_clip, "norm")

    def optimizer_step(
        self,
        epoch: int,
        batch_idx: int,
        optimizer: torch.optim.Optimizer | LightningOptimizer,
        optimizer_closure: Callable[[], Any] | None = None,
    ) -> None:
        """The optimiser's step, then :meth:`check_finite_weights`.

        It runs inside the training batch: before ``on_train_batch_end`` (where ModelCheckpoint
        writes ``step-K.ckpt`` and ``last.ckpt``), before validation and before the run's
        final save, so no checkpoint can hold the weights of an update that overflowed.
        """
        super().optimizer_step(epoch, batch_idx, optimizer, optimizer_closure)
        self.check_finite_weights()

    def check_finite_weights(self) -> None:
        """Raise :class:`NonFiniteWeightsError` unless every trainable parameter is finite on
        every rank (one reduction; names the step and up to three bad tensors)."""
        named = [(name, p) for name, p in self.named_parameters() if p.requires_grad]
        finite = torch.stack([p.detach().isfinite().all() for _, p in named]).all()
        if self.trainer.strategy.reduce_boolean_decision(bool(finite.item()), all=True):
            return
        bad = [name for name, p in named if not p.detach().isfinite().all()]
        where = f"{len(bad)} of {len(named)} tensors, e.g. {', '.join(bad[:3])}" if bad else ""
        raise NonFiniteWeightsError(
            f"non-finite weights after the optimiser update at step {self.global_step} "
            f"({where or 'on another rank'}); the run stopped before saving them, so no "
            "checkpoint in the run folder holds them (too large an optim.lr?)"
        )

    # ----------------------------------------------------------------- the shared step
    def _loss_generator(self, device: torch.device) -> torch.Generator:
        if self._generator is None or self._generator.device != device:
            self._generator = torch.Generator(device=device)
        return self._generator

    def _adversarial(self, output: Any, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """Generator and discriminator terms in one backward pass.

        The generator's term reads the discriminator through detached parameters, and the
        discriminator's term reads detached predictions, so one optimiser step equals HaMeR's
        two (its discriminator uses the same AdamW settings). Real samples: the mocap hands
        of the batch (``mocap_hand_pose (M, 45)``, ``mocap_betas (M, 10)``, from
        ``data.mocap``) where present, else the batch's own MANO targets (hands with
        ``has_mano``); ``loss.discriminator_norm`` divides their part by ``M`` (``real``) or
        by the image batch (``batch``, the release).
        """
        assert self.discriminator is not None
        batch_size = output.hand_pose.shape[0]
        pose = output.hand_pose.reshape(batch_size, NUM_HAND_POSE_JOINTS, 3, 3)
        betas = output.betas.reshape(batch_size, -1)
        frozen = {name: p.detach() for name, p in self.discriminator.named_parameters()}
        generator = generator_adversarial_loss(
            functional_call(self.discriminator, frozen, (pose, betas))
        )
        if "mocap_hand_pose" in batch:
            real_axis_angle, real_betas = batch["mocap_hand_pose"], batch["mocap_betas"]
        else:
            real = batch["has_mano"] > 0.5
            real_axis_angle, real_betas = batch["mano_hand_pose"][real], batch["mano_betas"][real]
        scores_fake = self.discriminator(pose.detach(), betas.detach())
        scores_real = scores_fake[:0]  # no real hands: the fake part alone
        if len(real_axis_angle):
            real_pose = axis_angle_to_rotmat(
                real_axis_angle.to(pose.dtype).reshape(-1, NUM_HAND_POSE_JOINTS, 3)
            )
            scores_real = self.discriminator(real_pose, real_betas.to(pose.dtype))
        per_batch = self.config.loss.discriminator_norm == "batch"
        disc = discriminator_loss(scores_fake, scores_real, batch_size if per_batch else None)
        return {"adversarial": generator, "discriminator": disc}

    def step(self, batch: dict[str, Tensor], stage: str) -> tuple[Tensor, Any, dict[str, Tensor]]:
        """Forward pass and every loss term; returns ``(loss, model output, terms)``."""
        if "context" in batch:  # a frozen backbone's cached features
            output = self.model.forward_heads(batch["context"])
        else:
            output = self.model(batch["img"])
        terms = {
            f"deter/{name}": value
            for name, value in deterministic_losses(output, batch, self.config.loss).items()
        }
        generator = None
        if stage == "train":
            generator = self._loss_generator(output.joints_m.device)
            generator.manual_seed(
                step_seed(self.config.trainer.seed, self.global_step, self.global_rank)
            )
        mask = batch["mask_joints_3d"]
        target = batch["joints_m"]
        if self.config.loss.uncertainty_target == "centroid":
            target = uncertainty_target(output.joints_m, target, mask)
        uncertainty = self.uncertainty_loss(output.distribution, target, mask, generator=generator)
        terms.update({f"uncertainty/{name}": value for name, value in uncertainty.items()})
        loss = terms["deter/loss"] + terms["uncertainty/loss"]
        if self.discriminator is not None and stage == "train":
            adversarial = self._adversarial(output, batch)
            terms.update({f"adv/{name}": value for name, value in adversarial.items()})
            loss = loss + self.config.loss.adversarial * (
                adversarial["adversarial"] + adversarial["discriminator"]
            )
        terms["loss"] = loss
        batch_size = output.joints_m.shape[0]
        for name, value in terms.items():  # per hand; the total on the progress bar
            self.log(
                f"{stage}/{name}",
                value.detach() / batch_size,
                batch_size=batch_size,
                sync_dist=stage != "train",
                prog_bar=name == "loss",
            )
        return loss, output, terms

    def on_train_batch_start(self, batch: Any, batch_idx: int) -> None:
        torch.manual_seed(step_seed(self.config.trainer.seed, self.global_step, self.global_rank))
        if self.config.model.freeze_backbone:
            self.model.backbone.eval()  # batch-norm statistics stay the backbone's

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        if self.discriminator is not None:
            batch = {**batch, **self._mocap_hands(len(batch["joints_m"]))}
        loss, _, terms = self.step(batch, "train")
        finite = bool(torch.isfinite(loss).item())
        if not self.trainer.strategy.reduce_boolean_decision(finite, all=True):
            bad = sorted(name for name, value in terms.items() if not torch.isfinite(value))
            raise NonFiniteLossError(
                f"non-finite training loss at step {self.global_step} (terms: "
                f"{', '.join(bad) or 'on another rank'}); the run stopped before this update, "
                "the last checkpoint in the run folder is intact"
            )
        return loss * self.trainer.world_size

    def _mocap_hands(self, batch_size: int) -> dict[str, Tensor]:
        """The discriminator's real hands of this step from ``data.mocap``: ``MOCAP_PER_IMAGE``
        per image of this rank's batch, a function of ``(seed, step, rank)`` (so a resumed run
        draws the same), as ``mocap_hand_pose (M, 45)`` and ``mocap_betas (M, 10)``; none
        without a mocap set."""
        mocap = getattr(self.trainer.datamodule, "mocap", None)
        if mocap is None:
            return {}
        drawn = mocap.batch(
            MOCAP_PER_IMAGE * batch_size, self.config.trainer.seed, self.global_step,
            self.global_rank, self.trainer.world_size,
        )  # fmt: skip
        return {
            "mocap_hand_pose": drawn["hand_pose"].to(self.device),
            "mocap_betas": drawn["betas"].to(self.device),
        }

    def validation_step(self, batch: dict[str, Tensor], batch_idx: int) -> None:
        _, output, _ = self.step(batch, "val")
        self._collect(batch, output)

    def test_step(self, batch: dict[str, Tensor], batch_idx: int) -> None:
        _, output, _ = self.step(batch, "test")
        self._collect(batch, output)

    # ----------------------------------------------------------------- evaluation
    def _collect(self, batch: dict[str, Tensor], output: Any) -> None:
        record = {
            "position": batch["position"].detach(),
            "pred_joints_m": output.joints_m.detach().float(),
            "gt_joints_m": batch["joints_m"].detach().float(),
        }
        if output.distribution is not None:
            record["uncertainty_m2"] = output.distribution.uncertainty.detach().float()
        self._val_outputs.append(record)

    def _evaluate(self, stage: str) -> None:
        records, self._val_outputs = self._val_outputs, []
        if not records:
            return
        merged = {key: torch.cat([r[key] for r in records]) for key in records[0]}
        gathered = self.all_gather(merged)
        arrays = {
            key: value.reshape(-1, *merged[key].shape[1:]).cpu().numpy()
            for key, value in gathered.items()
        }
        # the validation sampler pads the last shard with repeats: keep each sample once
        _, first = np.unique(arrays.pop("position"), return_index=True)
        values = metrics.validation_metrics(
            arrays["pred_joints_m"][first].astype(np.float64),
            arrays["gt_joints_m"][first].astype(np.float64),
            None if "uncertainty_m2" not in arrays else arrays["uncertainty_m2"][first],
        )
        self.log_dict(
            {f"{stage}/{k}": float(v) for k, v in values.items()},
            sync_dist=False,
            rank_zero_only=False,
            prog_bar=stage == "val",
        )

    def on_validation_epoch_end(self) -> None:
        self._evaluate("val")

    def on_test_epoch_end(self) -> None:
        self._evaluate("test")

    # ----------------------------------------------------------------- checkpoints
    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Add the ``handuq`` entry that :func:`handuq.models.load_model` reads."""
        checkpoint["handuq"] = handuq_metadata(model_spec(self.model), config_to_dict(self.config))
